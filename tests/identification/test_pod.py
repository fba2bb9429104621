"""POD and two-stage POD on snapshot sets with known decompositions."""

import numpy as np
import pytest

from flowctl.identification.pod import POD, two_stage_pod


def w_orthonormal(rng, n, k, w=None):
    """n x k matrix with V^T W V = I."""
    x = rng.standard_normal((n, k))
    if w is None:
        return np.linalg.qr(x)[0]
    sw = np.sqrt(w)
    return np.linalg.qr(sw[:, None] * x)[0] / sw[:, None]


def temporal(rng, m, k):
    """m x k orthonormal columns, each orthogonal to the ones vector (zero mean in time)."""
    x = rng.standard_normal((m, k))
    x -= x.mean(axis=0)
    return np.linalg.qr(x)[0]


def known_snapshots(rng, n, m, s, w=None):
    phi = w_orthonormal(rng, n, len(s), w)
    psi = temporal(rng, m, len(s))
    mean = rng.standard_normal(n)
    return mean[:, None] + (phi * s) @ psi.T, mean, phi


def aligned(modes, ref):
    """modes with each column's sign flipped to match ref."""
    signs = np.sign(np.sum(modes * ref, axis=0))
    return modes * signs


@pytest.mark.parametrize("method", ["svd", "snapshots"])
@pytest.mark.parametrize("weighted", [False, True])
def test_known_decomposition(rng, method, weighted):
    n, m = 300, 25
    s = np.array([10.0, 5.0, 2.0, 1.0, 0.5])
    w = rng.uniform(0.5, 2.0, n) if weighted else None
    q, mean, phi = known_snapshots(rng, n, m, s, w)
    pod = POD(q, weights=w, method=method)
    assert pod.method == method
    np.testing.assert_allclose(pod.mean, mean, atol=1e-12)
    assert pod.rank == 5 and pod.numerical_rank == 5
    np.testing.assert_allclose(pod.singular_values[:5], s, rtol=1e-10)
    assert pod.singular_values.shape == (m,)
    np.testing.assert_allclose(pod.energies[:5], s**2 / np.sum(s**2), rtol=1e-10)
    np.testing.assert_allclose(pod.energies.sum(), 1.0, rtol=1e-14)
    np.testing.assert_allclose(pod.cumulative_energy[-1], 1.0, rtol=1e-14)
    np.testing.assert_allclose(aligned(pod.modes, phi * (1 if w is None else w[:, None])),
                               phi, atol=1e-9)
    wm = pod.modes if w is None else w[:, None] * pod.modes
    np.testing.assert_allclose(pod.modes.T @ wm, np.eye(5), atol=1e-12)
    # snapshots lie in the span: exact reconstruction, and the coefficients are s * psi
    qr = pod.project(q)
    np.testing.assert_allclose(pod.reconstruct(qr), q, atol=1e-10)
    np.testing.assert_allclose(qr @ qr.T, np.diag(s**2), atol=1e-9)


def test_weighted_modes_are_l2_functions_on_nonuniform_grid(rng):
    # q(x, t) = a1(t) sin(pi x) + a2(t) sin(2 pi x) on a stretched grid of [0, 1]. With
    # trapezoid weights the POD modes approximate the L2(0,1)-orthonormal functions
    # sqrt(2) sin(k pi x); without weights the grid clustering distorts them.
    xi = np.linspace(0.0, 1.0, 801)
    x = xi**2  # clustered near x = 0
    w = np.empty_like(x)
    dx = np.diff(x)
    w[1:-1] = 0.5 * (dx[1:] + dx[:-1])
    w[0], w[-1] = 0.5 * dx[0], 0.5 * dx[-1]
    t = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    q = 3.0 * np.outer(np.sin(np.pi * x), np.cos(t)) + np.outer(np.sin(2 * np.pi * x), np.sin(t))
    ref = np.sqrt(2) * np.stack([np.sin(np.pi * x), np.sin(2 * np.pi * x)], axis=1)
    pod = POD(q, rank=2, weights=w, subtract_mean=False)
    np.testing.assert_array_equal(pod.mean, 0.0)
    err_w = np.max(np.abs(aligned(pod.modes, ref) - ref))
    # the error is the quadrature error of <sin(pi x), sin(2 pi x)>_W over the energy gap;
    # on this smoothly stretched grid it is far below the O(h^2) bound (h^2 ~ 1e-5)
    assert err_w < 1e-8
    pod_u = POD(q, rank=2, subtract_mean=False)
    scale = np.sqrt(np.sum(pod_u.modes[:, 0] ** 2 * w))  # best L2 rescaling of mode 1
    err_u = np.max(np.abs(aligned(pod_u.modes[:, :1] / scale, ref[:, :1]) - ref[:, :1]))
    assert err_u > 1e-2


def test_methods_agree_and_auto_choice(rng):
    q = rng.standard_normal((2000, 40)) @ np.diag(np.logspace(0, -3, 40)) @ \
        rng.standard_normal((40, 40))
    a = POD(q, rank=10, method="svd")
    b = POD(q, rank=10)
    assert b.method == "snapshots"  # n > 4 m
    assert POD(q[:150], rank=3).method == "svd"
    np.testing.assert_allclose(b.singular_values[:10], a.singular_values[:10], rtol=1e-8)
    np.testing.assert_allclose(aligned(b.modes, a.modes), a.modes, atol=1e-7)


def test_snapshots_method_orthonormal_with_wide_dynamic_range(rng):
    s = np.logspace(0, -5, 12)
    q, _, _ = known_snapshots(rng, 5000, 30, s)
    pod = POD(q, method="snapshots", rank=12)
    np.testing.assert_allclose(pod.modes.T @ pod.modes, np.eye(12), atol=1e-13)


def test_rank_by_energy_and_count(rng):
    s = np.array([4.0, 2.0, 1.0, 1.0])
    q, _, _ = known_snapshots(rng, 100, 20, s)
    e = s**2 / np.sum(s**2)  # 16/22, 4/22, 1/22, 1/22
    assert POD(q, energy=e[0]).rank == 1
    assert POD(q, energy=e[0] + 1e-3).rank == 2
    assert POD(q, energy=e[:3].sum()).rank == 3
    assert POD(q, energy=1.0).rank == 4
    assert POD(q, rank=2).rank == 2
    assert POD(q).rank == 4


def test_project_is_weighted_orthogonal_projection(rng):
    n, m = 200, 15
    w = rng.uniform(0.1, 1.0, n)
    q, _, _ = known_snapshots(rng, n, m, np.array([3.0, 2.0, 1.0]), w)
    pod = POD(q, weights=w)
    x = rng.standard_normal(n)
    xr = pod.project(x)
    assert xr.shape == (3,)
    resid = x - pod.reconstruct(xr)
    np.testing.assert_allclose(pod.modes.T @ (w * resid), 0.0, atol=1e-12)
    xs = rng.standard_normal((n, 4))
    np.testing.assert_allclose(pod.project(xs)[:, 2], pod.project(xs[:, 2]), atol=1e-14)


def test_pod_bad_input(rng):
    q, _, _ = known_snapshots(rng, 50, 10, np.array([2.0, 1.0]))
    bad = q.copy()
    bad[3, 4] = np.nan
    with pytest.raises(ValueError, match="snapshots contains"):
        POD(bad)
    with pytest.raises(ValueError, match="snapshots must have ndim"):
        POD(q[:, 0])
    with pytest.raises(ValueError, match="numerical rank"):
        POD(q, rank=3)
    with pytest.raises(ValueError, match="energy"):
        POD(q, energy=1.5)
    with pytest.raises(ValueError, match="rank or energy"):
        POD(q, rank=1, energy=0.5)
    with pytest.raises(ValueError, match="weights must have shape"):
        POD(q, weights=np.ones(49))
    with pytest.raises(ValueError, match="positive"):
        POD(q, weights=-np.ones(50))
    with pytest.raises(ValueError, match="method"):
        POD(q, method="eig")
    pod = POD(q)
    with pytest.raises(ValueError, match="q must have 50 rows"):
        pod.project(np.ones(49))
    with pytest.raises(ValueError, match="q_r must have 2 rows"):
        pod.reconstruct(np.ones(3))
    with pytest.raises(ValueError, match="no variation"):
        POD(np.ones((5, 4)))


def test_two_stage_pod_span_and_orthonormality(rng):
    n = 400
    w = rng.uniform(0.2, 1.5, n)
    basis = w_orthonormal(rng, n, 5, w)
    phi_a, phi_c = basis[:, :3], basis[:, 3:]
    mean = rng.standard_normal(n)
    q_unc = mean[:, None] + (phi_a * [5.0, 3.0, 1.0]) @ temporal(rng, 30, 3).T
    # controlled snapshots: the uncontrolled structures plus two new ones and a mean shift
    # along phi_c[:, 0] (kept because the residual is not mean-subtracted again)
    coef_a = rng.standard_normal((3, 20))
    coef_c = np.vstack([0.8 + 0.3 * rng.standard_normal(20), 0.5 * rng.standard_normal(20)])
    q_ctrl = mean[:, None] + phi_a @ coef_a + phi_c @ coef_c
    tp = two_stage_pod(q_unc, q_ctrl, 3, 2, weights=w)
    assert tp.r_a == 3 and tp.r_c == 2 and tp.rank == 5 and tp.modes.shape == (n, 5)
    np.testing.assert_allclose(tp.mean, mean, atol=1e-12)
    np.testing.assert_array_equal(tp.modes[:, :3], tp.modes_unc)
    np.testing.assert_array_equal(tp.modes[:, 3:], tp.modes_ctrl)
    np.testing.assert_allclose(tp.modes_unc, POD(q_unc, rank=3, weights=w).modes, atol=1e-12)
    gram = tp.modes.T @ (w[:, None] * tp.modes)
    assert np.max(np.abs(gram - np.eye(5))) < 1e-10
    # V_c spans the control-induced directions, so both sets are reconstructed exactly
    np.testing.assert_allclose(tp.reconstruct(tp.project(q_ctrl)), q_ctrl, atol=1e-10)
    np.testing.assert_allclose(tp.reconstruct(tp.project(q_unc)), q_unc, atol=1e-10)
    proj_c = phi_c.T @ (w[:, None] * tp.modes_ctrl)  # 2 x 2 rotation
    np.testing.assert_allclose(proj_c.T @ proj_c, np.eye(2), atol=1e-10)


def test_two_stage_orthonormal_when_controlled_data_nearly_in_first_span(rng):
    # residual nearly parallel to V_a: Gram-Schmidt twice + Cholesky-QR must still give
    # an orthonormal basis to 1e-10
    n = 300
    basis = w_orthonormal(rng, n, 4)
    q_unc = (basis[:, :2] * [4.0, 2.0]) @ temporal(rng, 20, 2).T
    q_ctrl = basis[:, :2] @ rng.standard_normal((2, 15)) + 1e-6 * basis[:, 2:] @ \
        rng.standard_normal((2, 15))
    tp = two_stage_pod(q_unc, q_ctrl, 2, 2)
    assert np.max(np.abs(tp.modes.T @ tp.modes - np.eye(4))) < 1e-10


def test_two_stage_bad_input(rng):
    q = rng.standard_normal((30, 10))
    with pytest.raises(ValueError, match="Q_ctrl must have 30 rows"):
        two_stage_pod(q, q[:20], 2, 2)
    with pytest.raises(ValueError, match="r_a"):
        two_stage_pod(q, q, 0, 2)
    with pytest.raises(ValueError, match="Q_ctrl contains"):
        two_stage_pod(q, np.full((30, 4), np.inf), 2, 2)


def low_rank_plus_noise(rng, n, m, w=None):
    """Rank-30 snapshots with singular values 0.8^k, noise 1e-6, a mean of 5."""
    s = 0.8 ** np.arange(30)
    phi = w_orthonormal(rng, n, 30, w)
    psi = np.linalg.qr(rng.standard_normal((m, 30)))[0]
    return (phi * s) @ psi.T + 1e-6 * rng.standard_normal((n, m)) + 5.0


@pytest.mark.parametrize("weighted", [False, True])
def test_randomized_agrees_with_exact_svd(rng, weighted):
    n, m, r = 3000, 400, 10
    w = rng.uniform(0.5, 2.0, n) if weighted else None
    q = low_rank_plus_noise(rng, n, m, w)
    ex = POD(q, rank=r, weights=w, method="svd")
    ra = POD(q, rank=r, weights=w, method="randomized", seed=1)
    assert ra.method == "randomized"
    # s_19 / s_0 = 0.8^19 = 0.014: the float32 first iteration passes its check
    # (u32 (s_0 / s_19)^2 = 3e-4 <= 0.1), and the bounds below are those of float64
    assert ra.sketch_dtype == "float32"
    assert ex.sketch_dtype is None
    se = ex.singular_values
    # Subspace iteration with l = 2 r = 20 vectors and 2 applications of Q^T W Q before
    # Rayleigh-Ritz: the Ritz vector of mode j is off by an angle ~ (s_l / s_j)^4 and its
    # Ritz value by ~ (s_l / s_j)^8 relative (Halko, Martinsson & Tropp 2011, sec. 4.5 and
    # thm. 9.2; Saad, Numerical Methods for Large Eigenvalue Problems, thm. 5.2), a lower
    # bound. Here (s_20 / s_9)^8 = 0.8^88 = 3e-9.
    ratio = se[2 * r] / se[:r]
    assert ra.singular_values.shape == (r,)
    rel = ra.singular_values / se[:r] - 1
    assert np.all(np.abs(rel) <= 20 * ratio**8 + 1e-12)
    assert np.all(rel <= 1e-12)
    ww = np.ones(n) if w is None else w
    diff = aligned(ra.modes, ww[:, None] * ex.modes[:, :r]) - ex.modes[:, :r]
    err = np.sqrt(np.sum(ww[:, None] * diff**2, axis=0))
    assert np.all(err <= 10 * ratio**4 + 1e-9)
    np.testing.assert_allclose(ra.modes.T @ (ww[:, None] * ra.modes), np.eye(r), atol=1e-13)
    # energy fractions against the exact total, which the randomized method computes
    # from the data
    np.testing.assert_allclose(ra.total_energy, ex.total_energy, rtol=1e-12)
    np.testing.assert_allclose(ra.energies, ex.energies[:r], rtol=40 * ratio[-1]**8 + 1e-12)
    np.testing.assert_allclose(ra.cumulative_energy[-1], ex.cumulative_energy[r - 1],
                               rtol=1e-8)
    assert ra.cumulative_energy[-1] < 1.0
    np.testing.assert_allclose(ra.mean, ex.mean, rtol=1e-14)
    x = q[:, :7]
    np.testing.assert_allclose(ra.reconstruct(ra.project(x)), ex.reconstruct(ex.project(x)),
                               atol=1e-7)


def steep_then_flat(rng, n, m):
    """Singular values falling 5 decades over 50 modes, then 0.97 per mode: the float32
    first iteration would add an error ~u32 (s_0 / s_l)^2 = 1e3 times the float64 one."""
    s = np.concatenate([np.logspace(0, -5, 50), 1e-5 * 0.97 ** np.arange(150)])
    phi = np.linalg.qr(rng.standard_normal((n, 200)))[0]
    psi = np.linalg.qr(rng.standard_normal((m, 200)))[0]
    return (phi * s) @ psi.T + 3.0


def test_mixed_precision_falls_back_to_float64_when_it_would_cost_accuracy(rng):
    q = steep_then_flat(rng, 3000, 600)
    mixed = POD(q, rank=40, method="randomized")
    exact = POD(q, rank=40, method="randomized", mixed_precision=False)
    assert mixed.sketch_dtype == "float64" and exact.sketch_dtype == "float64"
    np.testing.assert_array_equal(mixed.modes, exact.modes)
    np.testing.assert_array_equal(mixed.singular_values, exact.singular_values)
    # and the float64 result is the accurate one: against the exact SVD
    se = POD(q, rank=40, method="svd").singular_values
    np.testing.assert_allclose(mixed.singular_values, se[:40], rtol=1e-9)


def test_mixed_precision_matches_float64_accuracy(rng):
    n, m, r = 3000, 600, 15
    q = low_rank_plus_noise(rng, n, m)
    mixed = POD(q, rank=r, method="randomized", seed=2)
    exact = POD(q, rank=r, method="randomized", seed=2, mixed_precision=False)
    ref = POD(q, rank=r, method="svd")
    assert mixed.sketch_dtype == "float32"
    err_mixed = np.abs(mixed.singular_values / ref.singular_values[:r] - 1)
    err_exact = np.abs(exact.singular_values / ref.singular_values[:r] - 1)
    assert np.all(err_mixed <= 1.1 * err_exact + 1e-13)
    d_mixed = np.linalg.norm(aligned(mixed.modes, ref.modes[:, :r]) - ref.modes[:, :r], axis=0)
    d_exact = np.linalg.norm(aligned(exact.modes, ref.modes[:, :r]) - ref.modes[:, :r], axis=0)
    assert np.all(d_mixed <= 1.1 * d_exact + 1e-10)
    with pytest.raises(TypeError, match="mixed_precision"):
        POD(q, rank=r, method="randomized", mixed_precision="yes")


def test_randomized_with_dominant_mean(rng):
    # mean 1e8 >> fluctuations O(1): the mean is subtracted before any product, so nothing
    # cancels and the leading singular values match the exact SVD to ~1e-10 (the data
    # themselves carry only ~8 digits of the fluctuations)
    n, m = 2000, 100
    q = low_rank_plus_noise(rng, n, m) + 1e8
    ex = POD(q, rank=5, method="svd")
    ra = POD(q, rank=5, method="randomized")
    np.testing.assert_allclose(ra.singular_values, ex.singular_values[:5], rtol=1e-8)
    np.testing.assert_allclose(ra.total_energy, ex.total_energy, rtol=1e-10)


def test_randomized_auto_choice_seed_and_errors(rng):
    q = low_rank_plus_noise(rng, 2000, 640)
    pod = POD(q, rank=10)  # min(n, m) = 640 >= 500 and 16 (10 + 10) <= 640
    assert pod.method == "randomized"
    assert POD(q, rank=30).method == "svd"  # 16 * 60 > 640; n <= 4 m
    assert POD(q, energy=0.9).method == "svd"  # energy needs the full spectrum
    again = POD(q, rank=10, seed=0)
    np.testing.assert_array_equal(again.modes, pod.modes)
    with pytest.raises(ValueError, match="needs rank"):
        POD(q, method="randomized")
    with pytest.raises(ValueError, match="needs rank"):
        POD(q, energy=0.5, method="randomized")
    with pytest.raises(TypeError, match="seed"):
        POD(q, rank=2, method="randomized", seed=0.5)
    q_low, _, _ = known_snapshots(rng, 600, 550, np.array([2.0, 1.0]))
    with pytest.raises(ValueError, match="numerical rank"):
        POD(q_low, rank=3, method="randomized")
