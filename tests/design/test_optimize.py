"""Adam design loop: analytic optimal gain, early stopping, best restore, divergence handling."""

import math

import control
import numpy as np
import pytest
import scipy.optimize
import torch

from flowctl._validation import SimulationDiverged
from flowctl.design import (
    MLPPolicy,
    OptimizeResult,
    TorchDiscreteController,
    optimize,
    simulate_closed_loop,
    wake_cost,
)

torch.set_num_threads(1)
F64 = torch.float64

# scalar plant dq/dt = -q + a with y_fb = z = q, cost J(k) = int (q^2 + r a^2) dt, a = k q.
# Continuous time: q = q0 e^{(k-1)t}, J = q0^2 (1 + r k^2) / (2 (1 - k)) for k < 1, minimised
# where r k^2 - 2 r k - 1 = 0, i.e. k* = 1 - sqrt(1 + 1/r) (= the LQR gain -B^T P / r).
R_WEIGHT, Q0, H, T_END = 1.0, 1.0, 0.05, 5.0
PLANT = control.ss([[-1.0]], [[1.0]], [[1.0], [1.0]], [[0.0], [0.0]])


def _rk4_poly(x):
    return 1 + x + x**2 / 2 + x**3 / 6 + x**4 / 24


def _discrete_cost(k, lam, h=H):
    """Trapezoidal cost of the sampled geometric trajectory q_n = q0 lam^n, n = 0..N."""
    N = round(T_END / h)
    s = (1 - lam ** (2 * (N + 1))) / (1 - lam**2)
    return (1 + R_WEIGHT * k**2) * Q0**2 * h * (s - (1 + lam ** (2 * N)) / 2)


def _k_continuous_discretised(h):
    """Exact optimum of the discretised problem (RK4 of dq/dt = (k - 1) q, trapezoid)."""
    return scipy.optimize.minimize_scalar(
        lambda k: _discrete_cost(k, _rk4_poly((k - 1) * h), h), bounds=(-2.0, 0.5),
        method="bounded", options={"xatol": 1e-12}).x


def _run(feedback, k0, steps, lr):
    ctrl = TorchDiscreteController([k0], [], H)

    def loss():
        res = simulate_closed_loop(PLANT, ctrl, q0=[Q0], t_end=T_END, dt=H, feedback=feedback)
        return wake_cost(res.z[0, :, 0], math.sqrt(R_WEIGHT) * res.a[0, :, 0], res.dt_record)

    return ctrl, optimize(ctrl, loss, lr=lr, max_steps=steps)


def test_optimal_gain_continuous_feedback_matches_analytic():
    k_star = 1 - math.sqrt(1 + 1 / R_WEIGHT)
    k_d = _k_continuous_discretised(H)
    # the discretised optimum tends to the analytic one at second order (trapezoidal rule)
    ratio = (k_d - k_star) / (_k_continuous_discretised(H / 2) - k_star)
    assert abs(ratio - 4.0) < 0.3
    assert abs(k_d - k_star) < 2e-3
    ctrl, res = _run("continuous", -0.2, 100, 0.01)
    assert isinstance(res, OptimizeResult) and res.n_steps == 100
    k = float(ctrl.b.detach()[0])
    assert abs(k - k_d) < 1e-4
    assert res.best_loss == pytest.approx(_discrete_cost(k, _rk4_poly((k - 1) * H)), rel=1e-10)
    assert res.best_loss == min(res.history)


def test_optimal_gain_sampled_feedback_matches_discrete_optimum():
    # zero-order hold: one RK4 step gives q+ = (P + Q k) q with P = R(-h), Q the held-input term
    P = _rk4_poly(-H)
    Q = H * (1 - H / 2 + H**2 / 6 - H**3 / 24)
    k_d = scipy.optimize.minimize_scalar(
        lambda k: _discrete_cost(k, P + Q * k), bounds=(-2.0, 0.5), method="bounded",
        options={"xatol": 1e-12}).x
    ctrl, res = _run("zoh", -0.2, 100, 0.01)
    assert abs(float(ctrl.b.detach()[0]) - k_d) < 1e-4
    # the hold costs O(h) against the continuous law
    assert abs(k_d - (1 - math.sqrt(2))) < 0.05


def test_mlp_policy_reaches_the_optimal_linear_cost():
    """optimize() on an MLP policy (sampled feedback): its cost falls from ~1.6 J(k_d) to
    within 0.5 % of the best constant gain's J(k_d), and never below the finite-horizon
    optimum over all feedback laws (time-varying LQR by dynamic programming), which a
    stationary nonlinear policy can approach but not beat."""
    P = _rk4_poly(-H)
    Q = H * (1 - H / 2 + H**2 / 6 - H**3 / 24)
    k_d = scipy.optimize.minimize_scalar(
        lambda k: _discrete_cost(k, P + Q * k), bounds=(-2.0, 0.5), method="bounded",
        options={"xatol": 1e-12}).x
    J_d = _discrete_cost(k_d, P + Q * k_d)
    # V_n(q) = p_n q^2 with trapezoid weights h/2 at both ends; a_N only costs, so a_N = 0
    p = H / 2
    for n in range(round(T_END / H) - 1, -1, -1):
        w = 0.5 if n == 0 else 1.0
        p = H * w + p * P**2 - (p * P * Q) ** 2 / (H * w * R_WEIGHT + p * Q**2)
    J_lower = p * Q0**2
    assert J_lower < J_d < 1.01 * J_lower
    pol = MLPPolicy(1, hidden=(16,), bound=2.0, seed=0, last_layer_gain=0.1)

    def loss():
        res = simulate_closed_loop(PLANT, pol, q0=[Q0], t_end=T_END, dt=H)
        return wake_cost(res.z[0, :, 0], math.sqrt(R_WEIGHT) * res.a[0, :, 0], res.dt_record)

    res = optimize(pol, loss, lr=3e-2, max_steps=60)
    assert res.history[0] > 1.3 * J_d
    assert J_lower * (1 - 1e-12) <= res.best_loss <= J_d * (1 + 5e-3)
    assert float(loss().detach()) == pytest.approx(res.best_loss, rel=1e-12)  # best restored


def test_best_parameters_restored_and_history():
    x = torch.tensor([3.0, -2.0], dtype=F64, requires_grad=True)
    res = optimize([x], lambda: (x**2).sum(), lr=0.5, max_steps=40)
    i = int(np.argmin(res.history))
    assert res.best_loss == res.history[i]
    torch.testing.assert_close(x.detach(), res.best_state["0"])
    assert float((x.detach() ** 2).sum()) == pytest.approx(res.best_loss, rel=1e-14)
    assert res.stopped_reason == "max_steps" and res.n_steps == 40


def test_rel_decrease_rule():
    x = torch.tensor([4.0], dtype=F64, requires_grad=True)
    frac, window = 0.15, 5
    res = optimize([x], lambda: (x**2).sum(), lr=0.2, max_steps=500,
                   early_stop=("rel_decrease", frac, window))
    assert res.stopped_reason == "rel_decrease" and res.n_steps < 500
    best = np.minimum.accumulate(res.history)
    k = res.n_steps - 1
    assert best[k - window] - best[k] < frac * abs(best[k - window])
    for j in range(window, k):      # the rule did not fire earlier
        assert best[j - window] - best[j] >= frac * abs(best[j - window])


def test_tol_and_patience_rules():
    x = torch.tensor([1.0], dtype=F64, requires_grad=True)
    res = optimize([x], lambda: (x**2).sum(), lr=1e-3, max_steps=100, early_stop=("tol", 1.0))
    assert res.stopped_reason == "tol" and res.n_steps == 2
    y = torch.tensor([0.0], dtype=F64, requires_grad=True)
    # at the minimum the gradient is zero: the loss never improves after the first step
    res = optimize([y], lambda: (y**2).sum() + 1.0, lr=0.1, max_steps=100, patience=4)
    assert res.stopped_reason == "patience" and res.n_steps == 5


def test_divergence_restores_best_and_halves_lr():
    x = torch.tensor([1.5], dtype=F64, requires_grad=True)

    def loss():
        if float(x.detach()) > 2.0:
            raise SimulationDiverged("too far", time=0.0)
        return ((x - 5.0) ** 2).sum()

    res = optimize([x], loss, lr=0.3, max_steps=60, max_diverged=3)
    assert res.n_diverged >= 1
    assert res.lr_final == pytest.approx(0.3 * 0.5 ** min(res.n_diverged, 3))
    finite = [v for v in res.history if math.isfinite(v)]
    assert res.best_loss == min(finite)
    xv = float(x.detach())
    assert xv <= 2.0 and (xv - 5) ** 2 == pytest.approx(res.best_loss)
    with pytest.raises(SimulationDiverged):
        optimize([x], loss, lr=5.0, max_steps=10, on_diverge="raise")
    z = torch.tensor([3.0], dtype=F64, requires_grad=True)

    def nan_loss():
        return z.sum() * float("nan")

    with pytest.raises(SimulationDiverged):     # nothing to restore at the first evaluation
        optimize([z], nan_loss, max_steps=3)


def test_optimize_bad_input():
    x = torch.tensor([1.0], dtype=F64)
    with pytest.raises(ValueError, match="require grad"):
        optimize([x], lambda: x.sum())
    w = torch.tensor([1.0], dtype=F64, requires_grad=True)
    with pytest.raises(ValueError, match="early_stop"):
        optimize([w], lambda: w.sum(), early_stop=("fifteen",))
    with pytest.raises(ValueError, match="lr"):
        optimize([w], lambda: w.sum(), lr=-1.0)


def test_optimize_leaves_the_global_rng_alone():
    # seeding for stochastic closures happens in a fork: the caller's stream is untouched
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    x = torch.zeros(2, requires_grad=True)
    optimize([x], lambda: ((x - torch.randn(2)) ** 2).sum(), lr=0.1, max_steps=5, seed=7)
    torch.testing.assert_close(torch.rand(3), expected)
