"""Tests of the classical H2 baselines: fixed-order IPOPT design and the H2-optimal bound.

Known answers used:
* a first-order plant with a perfect state measurement, ``x+ = al x + bw w + ba a``,
  ``y = z = x``: the closed loop with gain k is ``x+ = (al + ba k) x + bw w``, so
  ``||G_zw||_2^2 = bw^2 / (1 - (al + ba k)^2)``, minimised by the dead-beat gain
  ``k = -al / ba`` with ``||G_zw||_2 = |bw|`` -- no causal controller can do better since
  ``x_1 = bw w_0`` whatever ``a_0`` is;
* for order 0 on a 6-state plant, a fine grid search of the exact ``h2_norm`` over the
  stabilising gain interval;
* finite differences of the exact ``h2_norm`` for the optimiser's gradient and Hessian and
  of the eigenvalues for the constraint's gradient;
* stationarity of the (regularised) H2 cost at the H2-optimal controller.
"""

from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.linalg

from flowctl.controllers import discrete_controller
from flowctl.design.baselines import (
    DesignResult,
    _FixedOrderProblem,
    _plant_data,
    closed_loop,
    embed_order,
    fixed_order_h2,
    h2_optimal,
)
from flowctl.norms import h2_norm


def _rot(r: float, phi: float) -> np.ndarray:
    c, s = np.cos(phi), np.sin(phi)
    return r * np.array([[c, -s], [s, c]])


def resonant_plant(seed: int = 2, dt: float = 0.1, with_d: bool = False) -> control.StateSpace:
    """6-state stable plant: three resonances (radius 0.97, 0.9, 0.8) in a random
    orthogonal basis. For seed 2 a static gain cuts ||G_zw|| by ~1/3 at an interior optimum
    of the stabilising interval (about -0.12 < k < 0.108)."""
    rng = np.random.default_rng(seed)
    A = scipy.linalg.block_diag(_rot(0.97, 0.25), _rot(0.9, 0.6), _rot(0.8, 1.2))
    T = np.linalg.qr(rng.standard_normal((6, 6)))[0]
    A = T.T @ A @ T
    B = rng.standard_normal((6, 2))
    C = rng.standard_normal((2, 6))
    D = np.array([[0.3, 0.8], [-0.2, 0.5]]) if with_d else np.zeros((2, 2))
    return control.ss(A, B, C, D, dt)


def scalar_plant(al: float = 0.8, bw: float = 0.7, ba: float = 1.3) -> control.StateSpace:
    return control.ss([[al]], [[bw, ba]], [[1.0], [1.0]], np.zeros((2, 2)), 0.05)


def h2_gain(plant: control.StateSpace, k: float) -> float:
    return h2_norm(closed_loop(plant, k)[1, 0])


def rho_gain(plant: control.StateSpace, k: float) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(closed_loop(plant, k).A))))


# ------------------------------------------------------------------------------------------
# closed_loop
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("with_d", [False, True])
def test_closed_loop_frequency_response(with_d):
    """G_zw and G_yw of the loop equal the LFT formulas on the unit circle (D terms too)."""
    plant = resonant_plant(with_d=with_d)
    K = discrete_controller([0.05, -0.02, 0.01], [-0.5, 0.2], plant.dt)
    cl = closed_loop(plant, K)
    assert (cl.ninputs, cl.noutputs, cl.nstates) == (1, 2, 8)
    for th in (0.1, 0.7, 2.0, 3.0):
        zz = np.exp(1j * th)
        G = plant(zz)
        k = K(zz)
        s = 1.0 / (1.0 - G[0, 1] * k)
        T = cl(zz)
        np.testing.assert_allclose(T[1, 0], G[1, 0] + G[1, 1] * k * s * G[0, 0], rtol=1e-10)
        np.testing.assert_allclose(T[0, 0], s * G[0, 0], rtol=1e-10)


def test_closed_loop_static_gain_and_ill_posed():
    plant = resonant_plant()
    A, B, C, D, _ = _plant_data(plant)
    cl = closed_loop(plant, -0.05)
    np.testing.assert_allclose(cl.A, A + B[:, 1:] * (-0.05) @ C[:1], atol=1e-14)
    pd = resonant_plant(with_d=True)                 # D_ya = 0.8
    with pytest.raises(ValueError, match="ill-posed"):
        closed_loop(pd, 1.0 / 0.8)


def test_closed_loop_bad_controller():
    plant = resonant_plant()
    with pytest.raises(ValueError, match="dt"):
        closed_loop(plant, discrete_controller([1.0], [], 0.2))
    with pytest.raises(ValueError, match="continuous"):
        closed_loop(plant, control.tf([1.0], [1.0, 1.0]))
    with pytest.raises(ValueError, match="SISO"):
        closed_loop(plant, control.ss([[0.5]], [[1.0, 1.0]], [[1.0]], [[0.0, 0.0]], 0.1))
    with pytest.raises(TypeError):
        closed_loop(plant, "gain")


# ------------------------------------------------------------------------------------------
# fixed_order_h2
# ------------------------------------------------------------------------------------------

def test_order0_scalar_plant_analytic():
    """Dead-beat gain k = -al/ba and ||G_zw|| = |bw| (see module docstring)."""
    res = fixed_order_h2(scalar_plant(), 0, starts=4)
    np.testing.assert_allclose(res.b, [-0.8 / 1.3], rtol=1e-6)
    np.testing.assert_allclose(res.h2, 0.7, rtol=1e-9)
    assert res.spectral_radius < 1e-5


def test_order0_unstable_plant_analytic():
    """An unstable plant (al = 1.2): the zero controller is no start, random stabilising
    draws are; the optimum is still the dead-beat gain with ||G_zw|| = |bw|."""
    res = fixed_order_h2(scalar_plant(al=1.2), 0, starts=3)
    assert all(s["kind"] == "random" for s in res.starts_info)
    np.testing.assert_allclose(res.b, [-1.2 / 1.3], rtol=1e-6)
    np.testing.assert_allclose(res.h2, 0.7, rtol=1e-9)
    assert res.h2_open_loop == np.inf
    opt = h2_optimal(scalar_plant(al=1.2))
    np.testing.assert_allclose(opt.h2, 0.7, rtol=1e-9)


def test_static_plant_feedthrough_only():
    """No states: z = (1 + 0.7 k 0.5 / (1 - 0.3 k)) w vanishes at k = -20 (D_ya = 0.3)."""
    plant = control.ss(np.zeros((0, 0)), np.zeros((0, 2)), np.zeros((2, 0)),
                       np.array([[0.5, 0.3], [1.0, 0.7]]), 0.1)
    res = fixed_order_h2(plant, 0, starts=2)
    np.testing.assert_allclose(res.b, [-20.0], rtol=1e-8)
    assert res.h2 < 1e-10 and res.spectral_radius == 0.0


def test_infeasible_margin_raises():
    """A mode the loop cannot move (uncontrollable from a) at radius 0.9996 > 1 - margin:
    no start meets the margin, so the design refuses instead of returning that loop."""
    A = np.diag([0.9996, 0.5])
    B = np.array([[1.0, 0.0], [1.0, 1.0]])
    C = np.array([[1.0, 1.0], [1.0, 1.0]])
    plant = control.ss(A, B, C, np.zeros((2, 2)), 0.1)
    with pytest.raises(RuntimeError, match="margin"):
        fixed_order_h2(plant, 0, starts=2, margin=1e-3)
    res = fixed_order_h2(plant, 0, starts=2, margin=3e-4)       # feasible with less margin
    assert 0.9996 - 1e-12 <= res.spectral_radius <= 0.9997 + 1e-9


def test_order0_matches_grid_search():
    """Order 0 equals a fine grid search of the exact h2_norm to 0.1 % (gain and h2)."""
    plant = resonant_plant()
    res = fixed_order_h2(plant, 0)                 # defaults: 8 starts, margin 1e-3
    ks = np.linspace(-0.3, 0.3, 601)
    stab = np.array([rho_gain(plant, k) < 1.0 for k in ks])
    h = np.array([h2_gain(plant, k) if s else np.inf for k, s in zip(ks, stab)])
    i = int(np.argmin(h))
    assert 0 < i < ks.size - 1 and np.isfinite(h[i - 1]) and np.isfinite(h[i + 1])
    fine = np.linspace(ks[i - 1], ks[i + 1], 2001)      # resolution 6e-7 in the gain
    hf = np.array([h2_gain(plant, k) for k in fine])
    j = int(np.argmin(hf))
    k_grid, h_grid = fine[j], hf[j]
    assert rho_gain(plant, k_grid) < 1.0 - 1e-3          # the margin is not active here
    assert h_grid < 0.7 * res.h2_open_loop               # a landscape worth optimising
    assert abs(res.b[0] - k_grid) <= 1e-3 * abs(k_grid)
    assert abs(res.h2 - h_grid) <= 1e-3 * h_grid
    assert res.h2 <= h_grid * (1.0 + 1e-12)              # at least as good as the grid
    assert res.status == "Solve_Succeeded"
    assert isinstance(res, DesignResult) and res.method == "fixed_order_h2"
    assert res.controller.dt == plant.dt and res.a.size == 0


@pytest.fixture(scope="module")
def designs():
    plant = resonant_plant()
    out = {o: fixed_order_h2(plant, o, starts=4, seed=1, margin=1e-2) for o in (0, 1, 2)}
    return plant, out


def test_fixed_order_results_consistent_and_stable(designs):
    plant, out = designs
    for order, res in out.items():
        cl = closed_loop(plant, res.controller)
        rho = np.max(np.abs(np.linalg.eigvals(cl.A)))
        assert rho <= 1.0 - 1e-2 + 1e-7, order            # margin met, never unstable
        np.testing.assert_allclose(res.spectral_radius, rho, rtol=1e-12)
        np.testing.assert_allclose(res.h2, h2_norm(cl[1, 0]), rtol=1e-12)
        np.testing.assert_allclose(res.info["h2_frequency_domain"], res.h2, rtol=1e-9)
        assert res.b.shape == (order + 1,) and res.a.shape == (order,)
        assert len(res.starts_info) == 4
        for s in res.starts_info:                           # reported starts are stable
            assert s["spectral_radius"] < 1.0 or not np.isfinite(s["h2"])


def test_higher_orders_no_worse(designs):
    _, out = designs
    assert out[1].h2 <= out[0].h2 * (1 + 1e-9)
    assert out[2].h2 <= out[0].h2 * (1 + 1e-9)
    assert out[2].h2 < 0.9 * out[0].h2            # order 2 actually helps on this plant


def test_h2_optimal_is_a_bound(designs):
    plant, out = designs
    opt = h2_optimal(plant)
    for res in out.values():
        assert opt.h2 <= res.h2 * (1 + 1e-9)
    np.testing.assert_allclose(opt.h2, h2_norm(closed_loop(plant, opt.controller)[1, 0]),
                               rtol=1e-12)


def test_fixed_order_with_feedthrough_plant():
    """Plant D terms (D_ya = 0.8 makes the loop gain depend on b0 rationally)."""
    plant = resonant_plant(with_d=True)
    res = fixed_order_h2(plant, 1, starts=3, margin=1e-2)
    cl = closed_loop(plant, res.controller)
    assert np.max(np.abs(np.linalg.eigvals(cl.A))) < 0.99 + 1e-7
    np.testing.assert_allclose(res.h2, h2_norm(cl[1, 0]), rtol=1e-12)
    np.testing.assert_allclose(res.info["h2_frequency_domain"], res.h2, rtol=1e-9)
    opt = h2_optimal(plant)
    assert opt.h2 <= res.h2 * (1 + 1e-9)
    np.testing.assert_allclose(opt.h2, h2_norm(closed_loop(plant, opt.controller)[1, 0]),
                               rtol=1e-12)


def test_x0_and_seed_reproducible():
    plant = resonant_plant()
    r1 = fixed_order_h2(plant, 1, starts=2, seed=3, margin=1e-2)
    r2 = fixed_order_h2(plant, 1, starts=2, seed=3, margin=1e-2)
    np.testing.assert_array_equal(r1.b, r2.b)
    r3 = fixed_order_h2(plant, 1, starts=2, seed=4, margin=1e-2, x0=(r1.b, r1.a))
    kinds = [s["kind"] for s in r3.starts_info]
    assert "x0" in kinds
    assert r3.h2 <= r1.h2 * (1 + 1e-9)


def test_defective_plant_uses_schur_route():
    """A Jordan block defeats the modal frequency response; the Schur back substitution
    takes over and the optimiser's H2 still equals the exact one."""
    A = np.array([[0.9, 1.0, 0.0], [0.0, 0.9, 1.0], [0.0, 0.0, 0.9]])
    B = np.array([[0.0, 1.0], [0.3, 0.0], [1.0, 0.5]])
    C = np.array([[1.0, 0.0, 0.2], [0.0, 1.0, 1.0]])
    plant = control.ss(A, B, C, np.zeros((2, 2)), 0.1)
    res = fixed_order_h2(plant, 0, starts=2, margin=1e-2)
    assert res.info["frequency_response"] == "schur"
    np.testing.assert_allclose(res.info["h2_frequency_domain"], res.h2, rtol=1e-9)
    ks = res.b[0] + np.linspace(-1e-2, 1e-2, 41) * max(abs(res.b[0]), 1e-3)
    hs = [h2_gain(plant, k) for k in ks if rho_gain(plant, k) < 0.99]
    assert res.h2 <= min(hs) * (1 + 1e-9)


@pytest.mark.parametrize("with_d", [False, True])
def test_gradient_and_hessian_match_finite_differences(with_d):
    """The optimiser's J equals the exact h2_norm^2; its gradient and Hessian and the
    constraint gradient match central differences."""
    plant = resonant_plant(with_d=with_d)
    A, B, C, D, dt = _plant_data(plant)
    prob = _FixedOrderProblem(A, B, C, D, 2, 1e-3)
    theta = np.array([0.04, -0.03, 0.01, -0.6, 0.25])

    def exact(th):
        K = discrete_controller(th[:3], th[3:], dt)
        return h2_norm(closed_loop(plant, K)[1, 0]) ** 2

    def rho(th):
        return float(np.max(np.abs(np.linalg.eigvals(prob.matrices(th)[0]))))

    assert rho(theta) < 0.999
    J, g = prob.cost(theta)
    np.testing.assert_allclose(J, exact(theta), rtol=1e-11)
    H = prob.hessian(theta)
    r, gr = prob.rho(theta)
    np.testing.assert_allclose(r, rho(theta), rtol=1e-13)
    g_fd = np.zeros(5)
    gr_fd = np.zeros(5)
    H_fd = np.zeros((5, 5))
    for i in range(5):
        e = np.zeros(5)
        e[i] = 1e-6
        g_fd[i] = (exact(theta + e) - exact(theta - e)) / 2e-6
        gr_fd[i] = (rho(theta + e) - rho(theta - e)) / 2e-6
        H_fd[:, i] = (prob.cost(theta + e)[1] - prob.cost(theta - e)[1]) / 2e-6
    np.testing.assert_allclose(g, g_fd, rtol=1e-6, atol=1e-8 * np.abs(g).max())
    np.testing.assert_allclose(gr, gr_fd, rtol=1e-6, atol=1e-8 * np.abs(gr).max())
    np.testing.assert_allclose(H, H_fd, rtol=1e-5, atol=1e-7 * np.abs(H).max())


# ------------------------------------------------------------------------------------------
# h2_optimal
# ------------------------------------------------------------------------------------------

def test_h2_optimal_scalar_plant_analytic():
    """Perfect state measurement: the bound is |bw|, reached by the dead-beat gain."""
    res = h2_optimal(scalar_plant())
    np.testing.assert_allclose(res.h2, 0.7, rtol=1e-9)
    for th in (0.0, 1.0, 3.0):                     # the controller is the static -al/ba
        np.testing.assert_allclose(res.controller(np.exp(1j * th)), -0.8 / 1.3, rtol=1e-6)
    assert res.order == 1 and res.method == "h2_optimal" and res.b is None


def test_h2_optimal_converges_as_rho_to_zero():
    plant = resonant_plant()
    rhos = [1e-1, 1e-2, 1e-3, 1e-4, 1e-6]
    h = np.array([h2_optimal(plant, rho=r).h2 for r in rhos])
    h0 = h2_optimal(plant, rho=0.0).h2              # singular Riccati equations, R = 0
    assert np.all(np.diff(h) <= 1e-12 * h[0])       # less regularisation, no worse
    gaps = h - h0
    assert gaps[0] > 1e-6 * h0                      # the weights matter when large...
    assert np.all(gaps[1:] <= gaps[:-1] + 1e-12 * h0)
    assert abs(gaps[-1]) <= 1e-9 * h0               # ...and the default has converged
    np.testing.assert_allclose(h2_optimal(plant).h2, h0, rtol=1e-9)


def _regularised_cost(plant, Ak, Bk, Ck, Dk, ra, sv):
    """||[z; ra a]||^2 from [w; v] for a D = 0 plant and y = Cy x + sv v."""
    A, B, C, _, dt = _plant_data(plant)
    Bw, Ba, Cy, Cz = B[:, :1], B[:, 1:], C[:1], C[1:]
    n, m = A.shape[0], Ak.shape[0]
    Acl = np.block([[A + Ba @ Dk @ Cy, Ba @ Ck], [Bk @ Cy, Ak]])
    Bcl = np.block([[Bw, Ba @ Dk * sv], [np.zeros((m, 1)), Bk * sv]])
    Ccl = np.block([[Cz, np.zeros((1, m))], [ra * Dk @ Cy, ra * Ck]])
    Dcl = np.array([[0.0, 0.0], [0.0, ra * sv * Dk[0, 0]]])
    assert n == Acl.shape[0] - m
    return h2_norm(control.ss(Acl, Bcl, Ccl, Dcl, dt)) ** 2


def test_h2_optimal_is_stationary():
    """Directional derivatives of the regularised cost vanish at the optimum (and do not
    at a perturbed controller), for random directions in (Ak, Bk, Ck, Dk)."""
    plant = resonant_plant()
    res = h2_optimal(plant, rho=1e-2)
    ra, sv = res.info["control_weight"], res.info["sensor_noise"]
    K = res.controller
    mats = [np.array(K.A), np.array(K.B), np.array(K.C), np.array(K.D)]
    rng = np.random.default_rng(0)
    J0 = _regularised_cost(plant, *mats, ra, sv)
    eps = 1e-5
    for _ in range(3):
        dirs = [rng.standard_normal(m.shape) for m in mats]
        scale = sum(np.sum(d ** 2) for d in dirs) ** 0.5
        dirs = [d / scale for d in dirs]
        jp = _regularised_cost(plant, *[m + eps * d for m, d in zip(mats, dirs)], ra, sv)
        jm = _regularised_cost(plant, *[m - eps * d for m, d in zip(mats, dirs)], ra, sv)
        assert abs(jp - jm) / (2 * eps) <= 1e-5 * J0
        assert (jp + jm - 2 * J0) >= -1e-12 * J0          # a minimum, not a saddle here
    # the same test fails away from the optimum
    bad = [mats[0], mats[1], mats[2], mats[3] * 1.2]
    jb = _regularised_cost(plant, *bad, ra, sv)
    d = [np.zeros_like(m) for m in mats]
    d[3] = np.ones_like(mats[3])
    jp = _regularised_cost(plant, *[m + eps * x for m, x in zip(bad, d)], ra, sv)
    jm = _regularised_cost(plant, *[m - eps * x for m, x in zip(bad, d)], ra, sv)
    assert abs(jp - jm) / (2 * eps) > 1e-3 * jb


# ------------------------------------------------------------------------------------------
# bad input
# ------------------------------------------------------------------------------------------

def test_bad_plants():
    good = resonant_plant()
    A, B, C, D, dt = _plant_data(good)
    wrong_in = control.ss(A, B[:, :1], C, D[:, :1], dt)
    wrong_out = control.ss(A, B, np.vstack([C, C[:1]]), np.vstack([D, D[:1]]), dt)
    cont = control.ss(A - np.eye(6), B, C, D)
    for fun in (lambda p: fixed_order_h2(p, 0), h2_optimal, lambda p: closed_loop(p, 0.1)):
        with pytest.raises(ValueError, match="2 inputs"):
            fun(wrong_in)
        with pytest.raises(ValueError, match="2 outputs"):
            fun(wrong_out)
        with pytest.raises(ValueError, match="discrete"):
            fun(cont)
        with pytest.raises(TypeError, match="StateSpace"):
            fun(control.tf([1.0], [1.0, 0.5], dt))
        with pytest.raises(TypeError, match="StateSpace"):
            fun(np.eye(2))
        with pytest.raises(ValueError, match="sample time"):
            fun(control.ss(A, B, C, D, True))


def test_bad_arguments():
    plant = resonant_plant()
    with pytest.raises(ValueError, match="order"):
        fixed_order_h2(plant, -1)
    with pytest.raises(TypeError, match="order"):
        fixed_order_h2(plant, 1.5)
    with pytest.raises(TypeError, match="order"):
        fixed_order_h2(plant, True)
    with pytest.raises(ValueError, match="starts"):
        fixed_order_h2(plant, 0, starts=0)
    for m in (0.0, 1.0, -0.1):
        with pytest.raises(ValueError, match="margin"):
            fixed_order_h2(plant, 0, margin=m)
    with pytest.raises(ValueError, match="x0"):
        fixed_order_h2(plant, 1, x0=([0.1], []))
    with pytest.raises(ValueError, match="rho"):
        h2_optimal(plant, rho=-1e-3)
    with pytest.raises(ValueError, match="non-finite"):
        fixed_order_h2(control.ss(np.full((1, 1), np.nan), np.ones((1, 2)), np.ones((2, 1)),
                                  np.zeros((2, 2)), 0.1), 0)


def test_embed_order_gives_the_same_closed_loop():
    # the order-1 design of a resonant plant embedded in orders 2 and 4: the closed loop's
    # impulse response w -> z and its poles other than the added ones at the origin are
    # those of the original controller (the cancelling pairs sit at z = 0)
    plant = resonant_plant()
    res = fixed_order_h2(plant, 1, starts=2, seed=0, max_iter=100)
    _, h = control.impulse_response(closed_loop(plant, discrete_controller(res.b, res.a,
                                                                           0.1)),
                                    T=np.arange(300) * 0.1)
    for order in (1, 2, 4):
        b, a = embed_order(res.b, res.a, order)
        assert b.size == order + 1 and a.size == order
        cl = closed_loop(plant, discrete_controller(b, a, 0.1))
        _, he = control.impulse_response(cl, T=np.arange(300) * 0.1)
        np.testing.assert_allclose(he[1], h[1], rtol=0, atol=1e-12 * np.abs(h[1]).max())
        assert h2_norm(cl[1, 0]) == pytest.approx(res.h2, rel=1e-6)
    # a static gain embedded in order 2: b = [k, 0, 0], a = [0, 0]
    b, a = embed_order([-0.3], [], 2)
    np.testing.assert_array_equal(b, [-0.3, 0.0, 0.0])
    np.testing.assert_array_equal(a, [0.0, 0.0])


def test_embed_order_bad_input():
    with pytest.raises(ValueError, match="order"):
        embed_order([1.0, 0.5], [0.2], 0)
    with pytest.raises(ValueError, match="len"):
        embed_order([1.0], [0.2], 2)
    with pytest.raises(ValueError, match="finite"):
        embed_order([np.nan, 0.1], [0.2], 2)
    with pytest.raises(TypeError, match="order"):
        embed_order([1.0], [], 1.5)


def test_a_cut_off_search_returns_the_best_point_it_visited():
    # IPOPT's iterates are not monotone in the cost: on this plant its 16th iterate has an
    # H2 of 5.27 after 3.46 at the 8th. A start stopped by its iteration budget returns the
    # best acceptable point it evaluated, so a larger budget (the same path, continued) can
    # only do better
    plant = resonant_plant(seed=5)
    h2 = [fixed_order_h2(plant, 2, starts=1, seed=1, margin=1e-2, max_iter=m).h2
          for m in (2, 4, 8, 16, 32)]
    assert all(b <= a * (1 + 1e-12) for a, b in zip(h2, h2[1:])), h2
    assert h2[-1] < h2[0]
