"""Classical H2 baselines: the paper's "ERA + systune" fixed-order design and the H2 bound.

The paper (section "H2 controller optimisation" and appendix A) tunes fixed-order discrete
controllers ``K_n(z) = (b0 + ... + bn z^-n) / (1 + a1 z^-1 + ... + an z^-n)`` on a 400-state
ERA model with MATLAB's ``systune`` (8 random starts, closed-loop stability enforced) to
minimise the H2 norm of the closed loop from the upstream disturbance ``w`` to the
downstream sensor ``z``. :func:`fixed_order_h2` is that baseline in CasADi/IPOPT;
:func:`h2_optimal` is the full-order H2-optimal output-feedback controller for the same
plant and signals, the bound no linear controller with that sensor and actuator beats.

Plant convention (docs/conventions.md): a discrete ``control.StateSpace`` with inputs
``[w, a]`` and outputs ``[y_fb, z]``::

    x+   = A x + Bw w + Ba a
    y_fb = Cy x + Dyw w + Dya a
    z    = Cz x + Dzw w + Dza a

and the controller acts as ``a = K(z) y_fb`` (positive feedback, no extra minus sign).
H2 norms are the discrete ones of :func:`flowctl.norms.h2_norm`, ``sqrt(sum_k h_k^2)`` over
the Markov parameters (the paper's impulse-response value is this divided by ``sqrt(dt)``).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import control
import numpy as np
import scipy.linalg

from flowctl._validation import (
    as_finite_array,
    check_same_dt,
    in_range,
    nonneg_int,
    positive,
    warn_leading_one,
)
from flowctl.controllers import controller_coefficients, discrete_controller
from flowctl.design._fixed_order import FixedOrderProblem, NumpyFunction, random_start
from flowctl.design._plant_loop import (  # noqa: F401  (closed_loop is public here)
    closed_loop,
    loop_matrices,
    plant_data,
    spectral_radius,
)
from flowctl.norms import h2_norm

__all__ = ["DesignResult", "closed_loop", "embed_order", "fixed_order_h2", "h2_optimal"]

# The former private names, still imported by the tests.
_FixedOrderProblem = FixedOrderProblem
_plant_data = plant_data


@dataclass
class DesignResult:
    """Outcome of a controller design on a ``[w, a] -> [y_fb, z]`` plant.

    Attributes
    ----------
    controller : control.TransferFunction or control.StateSpace
        The discrete controller ``a = K(z) y_fb`` (sample time of the plant). A
        ``TransferFunction`` in the paper's appendix-A form for :func:`fixed_order_h2`, a
        ``StateSpace`` of the plant's order for :func:`h2_optimal`.
    b : ndarray, shape (order + 1,) or None
        Numerator ``[b0, ..., bn]`` (None for :func:`h2_optimal`).
    a : ndarray, shape (order,) or None
        Denominator ``[a1, ..., an]`` without the leading 1 (None for :func:`h2_optimal`).
    h2 : float
        ``flowctl.norms.h2_norm`` of the closed loop ``w -> z`` (discrete, dt-free).
    spectral_radius : float
        Largest eigenvalue modulus of the closed-loop state matrix (< 1: stable).
    status : str
        Solver status: IPOPT's return status of the best start, or ``'riccati'``.
    order : int
        Controller order (number of controller states).
    method : str
        ``'fixed_order_h2'`` or ``'h2_optimal'``.
    h2_open_loop : float
        ``h2_norm`` of ``w -> z`` without control (``inf`` for an unstable plant); the
        paper's normalised H2 is ``h2 / h2_open_loop``.
    starts_info : list of dict
        Per start (fixed-order design): ``kind`` ('zero', 'x0' or 'random'), the starting
        ``b_start``, ``a_start`` and final ``b``, ``a``, ``h2`` (frequency-domain value at
        the final point, ``inf`` if that point misses the margin), ``spectral_radius``,
        ``status`` and ``iterations``. Empty for :func:`h2_optimal`, which stores its
        regularisation in ``info``.
    wall_time : float
        Wall-clock time of the design, seconds.
    info : dict
        Method-specific extras (grid size, regularisation weights, ...).
    """

    controller: control.TransferFunction | control.StateSpace
    b: np.ndarray | None
    a: np.ndarray | None
    h2: float
    spectral_radius: float
    status: str
    order: int
    method: str
    h2_open_loop: float
    starts_info: list[dict] = field(default_factory=list)
    wall_time: float = 0.0
    info: dict = field(default_factory=dict)


def fixed_order_h2(plant: control.StateSpace, order: int, *, starts: int = 8, seed: int = 0,
                   margin: float = 1e-3, max_iter: int = 300, x0: Any = None,
                   tol: float = 1e-10) -> DesignResult:
    """Fixed-order discrete controller minimising the closed-loop H2 norm ``w -> z``.

    The paper's "ERA + systune" baseline (appendix A): ``a = K_n(z) y_fb`` with
    ``K_n(z) = (b0 + b1 z^-1 + ... + bn z^-n) / (1 + a1 z^-1 + ... + an z^-n)``, the
    ``2 n + 1`` coefficients tuned by IPOPT (through CasADi) from several random stabilising
    starts, with closed-loop stability as a constraint.

    *Stability constraint: the spectral radius with a margin,*
    ``max |eig(A_cl)| <= 1 - margin``. It is the definition of discrete stability itself
    (a Lyapunov certificate ``P = A P A^T + Q`` would need a bound on ``P`` with no natural
    scale, and the H2 Gramian alone misses closed-loop modes that ``w`` does not excite or
    ``z`` does not see); the margin keeps the optimum a finite distance inside the stable
    set, where the frequency-domain cost below is exact to round-off. Its gradient comes
    from the left/right eigenvectors of the dominant eigenvalue; where two eigenvalues of
    different modulus swap dominance it is non-smooth, which IPOPT tolerates in practice.
    IPOPT gets the exact Hessian of the cost and no curvature of the constraint (its second
    derivatives would need every eigenvector); that affects its steps, not its KKT test.
    Trial points with an unstable loop are reported to IPOPT as evaluation errors, so it
    cuts its step back there: iterates stay stable (the zone between 1 - margin and 1 is
    left to the constraint), which keeps starts from wandering off into the unstable
    region and cut the eigenvalue solves several-fold in our tests.
    A start's final point counts only if its spectral radius is <= 1 - margin / 2 (IPOPT
    meets the constraint up to its tolerance; the points in between are still stable and
    the cost there still exact to ~exp(-32)).

    *Cost and its growth with the plant order N.* The plant's four frequency responses are
    computed once on ``M`` points of the unit circle (``M`` a power of two >= 64 / margin,
    at least 4096; modal form, O(N^3 + N M)). The H2 cost and its analytic gradient are then
    the trapezoidal rule of the H2 integral, O(M n) per evaluation (Hessian O(M n^2)),
    independent of N and exact to round-off at every point meeting the constraint
    (aliasing error ~ ``(1 - margin)^M <= exp(-64)``). The constraint costs one
    (N + n)-dimensional eigenvalue problem and one complex LU per new point,
    O((N + n)^3): with N = 400 about 0.07 s on one idle core, which dominates; the total is
    O(N^3 + starts * iterations * (N + n)^3), i.e. cubic in the plant order.

    Parameters
    ----------
    plant : control.StateSpace
        Discrete plant (numeric ``dt``) with inputs ``[w, a]`` and outputs ``[y_fb, z]``
        (e.g. the paper's 400-state ERA model), N states, any ``D``.
    order : int
        Controller order n >= 0 (0: static gain ``a = b0 y_fb``).
    starts : int, optional
        Number of starts (default 8, as in the paper). The zero controller and ``x0`` are
        among them when they stabilise (spectral radius < 1); the rest are random
        stabilising controllers (stable poles of radius 0.5 .. 0.998, clustered towards
        ``z = 1``, peak loop gain ``|K G_ya|`` log-uniform in [0.05, 3]; draws whose
        closed loop violates the margin are rejected).
    seed : int, optional
        Seed of the random starts.
    margin : float, optional
        Stability margin in (0, 1): the closed-loop spectral radius is kept <= 1 - margin.
    max_iter : int, optional
        IPOPT iteration limit per start.
    x0 : tuple (b, a) or control.TransferFunction, optional
        An extra start, e.g. a previous design; ``b`` of length n + 1, ``a`` of length n.
    tol : float, optional
        IPOPT's convergence tolerance on the normalised problem.

    Returns
    -------
    DesignResult
        ``controller`` (``control.TransferFunction`` of :func:`flowctl.discrete_controller`
        with the plant's dt), ``b`` (n + 1,), ``a`` (n,), ``h2`` = ``flowctl.norms.h2_norm``
        of the closed loop ``w -> z``, ``spectral_radius`` (<= 1 - margin up to IPOPT's
        tolerance, never above 1 - margin / 2), ``status`` (IPOPT return status of the best
        start), ``starts_info``, ``wall_time`` and ``info`` (``n_grid``,
        ``frequency_response`` route, ``n_eigen_solves``, ``h2_frequency_domain``).

    Raises
    ------
    TypeError
        If ``plant`` is not a ``StateSpace`` or ``order``/``starts``/``seed`` is not an
        integer.
    ValueError
        If ``plant`` lacks the ``[w, a] / [y_fb, z]`` structure or is continuous, ``order``
        < 0, ``starts`` < 1, ``margin`` not in (0, 1), or ``x0`` has the wrong shape or
        another sample time than the plant.
    RuntimeError
        If no random draw stabilises the loop with the margin, or no start converges to a
        controller meeting it: an unstable loop is never returned.
    """
    t_start = time.perf_counter()
    A, B, C, D, dt = plant_data(plant)
    order = nonneg_int(order, "order")
    starts = nonneg_int(starts, "starts", minimum=1)
    seed = nonneg_int(seed, "seed")
    max_iter = nonneg_int(max_iter, "max_iter", minimum=1)
    margin = in_range(margin, "margin", 0.0, 1.0, low_open=True, high_open=True)
    tol = positive(tol, "tol")
    theta_x0 = None
    if x0 is not None:
        if isinstance(x0, (control.TransferFunction, control.StateSpace)):
            # a start at another sample time is another controller: its coefficients
            # would be read as if they were sampled at the plant's dt
            check_same_dt(x0.dt, dt, "x0", "the plant")
            bx, ax = controller_coefficients(x0)
        else:
            try:
                if isinstance(x0, (str, bytes)):
                    raise TypeError
                bx, ax = x0
            except (TypeError, ValueError) as exc:
                raise TypeError("x0 must be a pair (b, a) or a control.TransferFunction") \
                    from exc
        bx = as_finite_array(bx, "x0 b", ndim=(0, 1)).ravel()
        ax = as_finite_array(ax, "x0 a", ndim=(0, 1)).ravel()
        if bx.size != order + 1 or ax.size != order:
            hint = (" (is the leading 1 of the denominator included in a? a is [a1, ..., an] "
                    "without it)" if ax.size == order + 1 and ax[0] == 1.0 else "")
            raise ValueError(f"x0 must have b of length {order + 1} and a of length {order} "
                             f"for order {order}, got {bx.size} and {ax.size}{hint}")
        warn_leading_one(ax, "x0 a")
        theta_x0 = np.concatenate([bx, ax])

    prob = FixedOrderProblem(A, B, C, D, order, margin)
    n_par = prob.n_par
    bound = 1.0 - margin
    accept = 1.0 - 0.5 * margin
    rng = np.random.default_rng(seed)
    peak_ya = float(np.max(np.abs(prob.Gya)))
    gain_scale = 1.0 / peak_ya if peak_ya > 0 else 1.0

    candidates: list[tuple[str, np.ndarray]] = []
    zero = np.zeros(n_par)
    # x0 and the zero controller only need to stabilise: IPOPT restores the margin.
    if theta_x0 is not None and prob.rho(theta_x0, gradient=False)[0] < 1.0:
        candidates.append(("x0", theta_x0))
    if prob.rho(zero, gradient=False)[0] < 1.0:
        candidates.append(("zero", zero))
    draws = 0
    while len(candidates) < starts and draws < 50 * starts:
        draws += 1
        th = random_start(prob, rng, gain_scale)
        if prob.rho(th, gradient=False)[0] <= bound:
            candidates.append(("random", th))
    candidates = candidates[:starts]
    if not candidates:
        raise RuntimeError(f"no stabilising start found in {draws} random draws (closed-loop "
                           f"spectral radius <= 1 - margin = {bound:g}); the plant may have "
                           "a mode the loop cannot move with modulus above that bound, try a "
                           "smaller margin")

    # Scaling: controller gains relative to 1/|G_ya|peak, cost relative to the zero loop.
    xscale = np.concatenate([np.full(order + 1, gain_scale), np.ones(order)])
    J_ref = prob.cost(zero)[0]
    if not np.isfinite(J_ref) or J_ref <= 0:
        J_ref = max(prob.cost(candidates[0][1])[0], 1e-300)

    def f_scaled(xs: np.ndarray) -> tuple[float, np.ndarray]:
        # An unstable trial point is an evaluation error (NaN) for IPOPT, which then cuts
        # its step back: iterates stay stable, and a start cannot wander off into the
        # unstable region, where the frequency-domain J is only the L2 norm on the circle.
        # The eigenvalues are cached, so this costs no extra solve.
        th = xs * xscale
        r = prob.rho(th, gradient=False)[0]
        if r >= 1.0:
            return np.nan, np.full(n_par, np.nan)
        J, g = prob.cost(th)
        if r <= accept and J < visited[0]:
            visited[:] = [J, th.copy(), r]
        return J / J_ref, g * xscale / J_ref

    def g_scaled(xs: np.ndarray) -> tuple[float, np.ndarray]:
        r, g = prob.rho(xs * xscale)
        return r, g * xscale

    def h_scaled(xs: np.ndarray) -> np.ndarray:
        return prob.hessian(xs * xscale) * np.outer(xscale, xscale) / J_ref

    f_cb = NumpyFunction("h2cost", n_par, f_scaled, h_scaled)
    g_cb = NumpyFunction("rho", n_par, g_scaled,
                         value=lambda xs: prob.rho(xs * xscale, gradient=False)[0])
    xs_sym = ca.MX.sym("theta", n_par)
    nlp = {"x": xs_sym, "f": f_cb(xs_sym), "g": g_cb(xs_sym)}
    opts = {"print_time": False, "show_eval_warnings": False, "ipopt.print_level": 0,
            "ipopt.sb": "yes", "ipopt.max_iter": max_iter, "ipopt.tol": tol,
            "ipopt.acceptable_tol": 1e-7, "ipopt.constr_viol_tol": 1e-9,
            "ipopt.mu_strategy": "adaptive"}
    solver = ca.nlpsol("fixed_order_h2", "ipopt", nlp, opts)

    info: list[dict] = []
    best = None
    # the best acceptable point a start evaluated. Where IPOPT stops without
    # converging (its iteration budget, a non-smooth constraint), its last iterate is an
    # accident of the path, and the path of a non-converging run depends on the machine's
    # rounding; the best point visited can only improve on it and moves far less with it.
    visited: list[Any] = []   # [J, theta, spectral radius], reset for each start
    for kind, th0 in candidates:
        status, iters = "error", 0
        visited[:] = [np.inf, None, np.inf]
        try:
            sol = solver(x0=th0 / xscale, lbg=-np.inf, ubg=bound)
            th = np.asarray(sol["x"], dtype=float).ravel() * xscale
            st = solver.stats()
            status = str(st.get("return_status", "unknown"))
            iters = int(st.get("iter_count", 0))
        except RuntimeError as exc:          # IPOPT/CasADi failure on this start
            status = f"error: {exc}"
            th = th0.copy()
        r = prob.rho(th, gradient=False)[0] if np.all(np.isfinite(th)) else np.inf
        J = prob.cost(th)[0] if r <= accept else np.inf
        if visited[0] < J:
            J, th, r = visited
        h2f = float(np.sqrt(J)) if np.isfinite(J) else np.inf
        b_f, a_f = prob.split(th)
        info.append({"kind": kind, "b_start": prob.split(th0)[0].copy(),
                     "a_start": prob.split(th0)[1].copy(), "b": b_f.copy(), "a": a_f.copy(),
                     "h2": h2f, "spectral_radius": float(r), "status": status,
                     "iterations": iters})
        if np.isfinite(h2f) and (best is None or h2f < best[0]):
            best = (h2f, th, status, r)
    if best is None:
        raise RuntimeError(f"none of the {len(candidates)} starts converged to a controller "
                           f"with closed-loop spectral radius <= 1 - margin ({bound:g}); "
                           f"statuses: {[s['status'] for s in info]}")
    h2f, th, status, r = best
    b, a = prob.split(th)
    controller = discrete_controller(b, a, dt)
    Acl, Bcl, Ccl, Dcl = prob.matrices(th)
    r_exact = spectral_radius(Acl)
    if r_exact >= 1.0:         # cannot happen after the acceptance test; never return it
        raise RuntimeError("internal error: the selected controller does not stabilise")
    h2 = h2_norm(control.ss(Acl, Bcl, Ccl[1:], Dcl[1:], dt))
    if abs(h2 - h2f) > 1e-6 * max(h2, 1e-6 * np.sqrt(J_ref)):
        warnings.warn(f"frequency-domain H2 ({h2f:.10g}) and exact H2 ({h2:.10g}) differ; the "
                      "plant's frequency response may be inaccurate", RuntimeWarning,
                      stacklevel=2)
    return DesignResult(
        controller=controller, b=b.copy(), a=a.copy(), h2=float(h2),
        spectral_radius=r_exact, status=status, order=order, method="fixed_order_h2",
        h2_open_loop=_open_loop_h2(A, B, C, D, dt), starts_info=info,
        wall_time=time.perf_counter() - t_start,
        info={"n_grid": prob.M, "frequency_response": prob.fr_method,
              "n_eigen_solves": prob.n_eig, "h2_frequency_domain": h2f,
              "margin": margin, "random_draws": draws})


def embed_order(b: Any, a: Any, order: int) -> tuple[np.ndarray, np.ndarray]:
    """A fixed-order controller written as one of a higher order, with the same transfer function.

    ``K_n(z) = (b0 + ... + bn z^-n) / (1 + a1 z^-1 + ... + an z^-n)`` is multiplied by
    ``z^-m / z^-m`` (m = ``order - n``): ``b`` and ``a`` gain m trailing zeros, i.e. m poles
    and m zeros at the origin that cancel exactly. The embedded controller gives the same
    closed loop as the original (same impulse response, same stability), so a design of a
    higher order can start from the best design of a lower one, whose loop is known to be
    stable, instead of from a start that may not be (a fixed-order H2 design of the higher
    order may have poles outside the unit circle).

    Parameters
    ----------
    b : array_like, shape (n + 1,)
        Numerator coefficients ``b0 .. bn`` (finite).
    a : array_like, shape (n,)
        Denominator coefficients ``a1 .. an`` without the leading 1 (finite).
    order : int
        The order to embed in, ``>= n``.

    Returns
    -------
    b_out : ndarray, shape (order + 1,)
    a_out : ndarray, shape (order,)

    Raises
    ------
    TypeError
        Coefficients that are not numbers, an ``order`` that is not an int.
    ValueError
        Non-finite coefficients, ``len(b) != len(a) + 1`` or ``order < n``.
    """
    b = np.atleast_1d(as_finite_array(b, "b")).ravel()
    a = np.atleast_1d(as_finite_array(a, "a")).ravel() if np.size(a) else np.zeros(0)
    if b.size != a.size + 1:
        raise ValueError(f"b must have len(a) + 1 coefficients, got {b.size} and {a.size}")
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)):
        raise TypeError(f"order must be an int, got {type(order).__name__}")
    if order < a.size:
        raise ValueError(f"order must be >= the controller's order {a.size}, got {order}")
    m = int(order) - a.size
    return np.concatenate([b, np.zeros(m)]), np.concatenate([a, np.zeros(m)])


def _open_loop_h2(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray,
                  dt: float) -> float:
    return h2_norm(control.ss(A, B[:, :1], C[1:], D[1:, :1], dt))


# --------------------------------------------------------------------------------------
# full-order H2-optimal controller
# --------------------------------------------------------------------------------------

def h2_optimal(plant: control.StateSpace, *, rho: float | None = None) -> DesignResult:
    """Full-order discrete H2-optimal output-feedback controller (current-estimator form).

    Minimises ``||G_zw||_2`` over all causal linear controllers ``a_k = (K y)_k``, where
    ``a_k`` may use ``y_k`` (the controller has direct feedthrough, as the fixed-order
    ``K_n`` with ``b0 != 0``). It is the standard discrete H2 / LQG solution with the
    "current" filter (e.g. Chen & Francis, *Optimal Sampled-Data Control Systems*, 1995,
    ch. 6; Zhou, Doyle & Glover, *Robust and Optimal Control*, 1996, ch. 21), derived for
    the generalised plant::

        x+ = A x + B1 wb + B2 a,   zb = C1 x + D11 wb + D12 a,   y~ = C2 x + D21 wb

    with ``y~ = y_fb - Dya a`` (the loop shift below), ``B2 = Ba``, ``C2 = Cy`` and the
    regularised channels ``wb = [w; v]``, ``zb = [z; ra a]``::

        B1 = [Bw, 0], D21 = [Dyw, sv], C1 = [Cz; 0], D12 = [Dza; ra],
        D11 = [[Dzw, 0], [0, 0]].

    *Regularisation.* ``z`` carries no control penalty and ``y_fb`` usually no independent
    noise, so both Riccati equations are singular (``D12^T D12`` and ``D21 D21^T`` may
    vanish). A control weight ``ra = rho ||G_za||_2`` and a sensor noise ``sv = rho
    ||G_yw||_2`` (dimensionless ``rho`` scaled by the plant's own gains; 1 if a gain is 0 or
    infinite) make them regular; the returned ``h2`` is evaluated on the *unregularised*
    plant and tends to the infimum as ``rho -> 0`` (shown in the tests). ``rho = 0`` is
    allowed: SciPy's extended-pencil DARE solver handles ``R = 0`` as long as
    ``R + B^T X B`` is invertible, but it may fail or be ill-conditioned on large plants.

    *Formulas.* Control Riccati (``a = F x + F0 w`` is the full-information optimum, with
    ``X`` the cost-to-go)::

        X  = DARE(A, B2, C1^T C1, D12^T D12, S = C1^T D12),  R2 = D12^T D12 + B2^T X B2
        F  = -R2^-1 (B2^T X A + D12^T C1),                    F0 = -R2^-1 (B2^T X B1 + D12^T D11)

    Filter Riccati (``Y`` the one-step prediction error covariance)::

        Y  = DARE(A^T, C2^T, B1 B1^T, D21 D21^T, S = B1 D21^T), R1 = D21 D21^T + C2 Y C2^T
        Lc = Y C2^T R1^-1   (state update),   Lw = D21^T R1^-1   (estimate of wb_k)

    With the innovation ``e_k = y~_k - C2 xh_k``: ``x_{k|k} = xh_k + Lc e_k``,
    ``w_{k|k} = Lw e_k``, ``a_k = F x_{k|k} + F0 w_{k|k}`` and ``xh_{k+1} = A x_{k|k} +
    B1 w_{k|k} + B2 a_k``. With ``Mk = F Lc + F0 Lw`` and ``Lp = A Lc + B1 Lw`` the
    controller ``y~ -> a`` is ``(A + B2 F - (B2 Mk + Lp) C2, B2 Mk + Lp, F - Mk C2, Mk)``.
    Finally the loop shift ``a = K~ (y_fb - Dya a)`` gives ``K = K~ / (1 + Dya K~)``.

    Parameters
    ----------
    plant : control.StateSpace
        Discrete plant (numeric ``dt``), inputs ``[w, a]``, outputs ``[y_fb, z]``, N states.
    rho : float, optional
        Regularisation weight >= 0 (default 1e-6: ``h2`` agrees with the ``rho = 0`` value
        to 1e-9 relative on the test plants, and on the 400-state benchmark plant
        ``rho = 1e-4`` is already within 1.2e-13 of it, while the Riccati equations stay
        regular).

    Returns
    -------
    DesignResult
        ``controller``: discrete ``control.StateSpace`` of order N (``a = K y_fb``);
        ``h2`` = ``h2_norm`` of the closed loop ``w -> z`` on the original plant;
        ``spectral_radius``; ``status='riccati'``; ``order`` = N; ``b = a = None``;
        ``info`` with ``rho``, the absolute weights ``control_weight`` and ``sensor_noise``,
        and the Riccati solutions' residuals.

    Raises
    ------
    TypeError, ValueError
        For a plant without the 2x2 ``[w, a] / [y_fb, z]`` structure, a continuous plant or
        a negative ``rho``.
    RuntimeError
        If a Riccati equation has no stabilising solution (e.g. ``(A, Ba)`` not
        stabilisable, ``(Cy, A)`` not detectable, or ``rho = 0`` too singular) or the
        resulting loop is not stable.
    """
    t_start = time.perf_counter()
    A, B, C, D, dt = plant_data(plant)
    rho = 1e-6 if rho is None else positive(rho, "rho", strict=False)
    n = A.shape[0]
    Bw, Ba = B[:, :1], B[:, 1:]
    Cy, Cz = C[:1], C[1:]
    Dyw, Dya, Dzw, Dza = D[0, 0], D[0, 1], D[1, 0], D[1, 1]

    def gain(Bj: np.ndarray, Ci: np.ndarray, dij: float) -> float:
        g = h2_norm(control.ss(A, Bj, Ci, [[dij]], dt))
        return g if np.isfinite(g) and g > 0 else 1.0

    ra = rho * gain(Ba, Cz, Dza)
    sv = rho * gain(Bw, Cy, Dyw)
    B1 = np.hstack([Bw, np.zeros((n, 1))])
    D21 = np.array([[Dyw, sv]])
    C1 = np.vstack([Cz, np.zeros((1, n))])
    D12 = np.array([[Dza], [ra]])
    D11 = np.array([[Dzw, 0.0], [0.0, 0.0]])
    B2, C2 = Ba, Cy
    try:
        X = scipy.linalg.solve_discrete_are(A, B2, C1.T @ C1, D12.T @ D12, s=C1.T @ D12)
        Y = scipy.linalg.solve_discrete_are(A.T, C2.T, B1 @ B1.T, D21 @ D21.T, s=B1 @ D21.T)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise RuntimeError(f"no stabilising solution of the H2 Riccati equations (rho={rho:g}):"
                           f" {exc}. The plant may not be stabilisable from a / detectable "
                           "from y_fb, or the problem is too singular; try a larger rho")\
            from exc
    R2 = D12.T @ D12 + B2.T @ X @ B2
    F = -np.linalg.solve(R2, B2.T @ X @ A + D12.T @ C1)
    F0 = -np.linalg.solve(R2, B2.T @ X @ B1 + D12.T @ D11)
    R1 = D21 @ D21.T + C2 @ Y @ C2.T
    Lc = np.linalg.solve(R1.T, (Y @ C2.T).T).T
    Lw = np.linalg.solve(R1.T, D21).T
    Mk = F @ Lc + F0 @ Lw
    Lp = A @ Lc + B1 @ Lw
    Bt = B2 @ Mk + Lp
    Ak, Bk, Ck, Dk = A + B2 @ F - Bt @ C2, Bt, F - Mk @ C2, Mk
    if Dya != 0.0:
        # a = K~ (y - Dya a)  =>  a = s (Ck xk + Dk y), s = 1 / (1 + Dk Dya)
        s = 1.0 / (1.0 + Dk[0, 0] * Dya)
        Ak, Bk, Ck, Dk = Ak - Bk * (Dya * s) @ Ck, Bk * (1.0 - Dya * s * Dk[0, 0]), s * Ck, s * Dk
    controller = control.ss(Ak, Bk, Ck, Dk, dt)
    Acl, Bcl, Ccl, Dcl = loop_matrices(A, B, C, D, Ak, Bk, Ck, Dk)
    r = spectral_radius(Acl)
    if not r < 1.0:
        raise RuntimeError(f"the H2-optimal loop is not stable (spectral radius {r:.6g}); "
                           f"the Riccati solutions are inaccurate at rho={rho:g}")
    h2 = h2_norm(control.ss(Acl, Bcl, Ccl[1:], Dcl[1:], dt))
    res_x = np.linalg.norm(A.T @ X @ A - X - (A.T @ X @ B2 + C1.T @ D12)
                           @ np.linalg.solve(R2, B2.T @ X @ A + D12.T @ C1) + C1.T @ C1)
    return DesignResult(
        controller=controller, b=None, a=None, h2=float(h2), spectral_radius=r,
        status="riccati", order=n, method="h2_optimal",
        h2_open_loop=_open_loop_h2(A, B, C, D, dt), starts_info=[],
        wall_time=time.perf_counter() - t_start,
        info={"rho": rho, "control_weight": ra, "sensor_noise": sv,
              "control_riccati_residual": float(res_x / max(np.linalg.norm(X), 1e-300))})
