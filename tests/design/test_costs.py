"""The paper's costs J1, J2, the Blasius cost and the wake cost against analytic integrals."""

import math

import numpy as np
import pytest
import torch

from flowctl.design import blasius_cost, j1_j2, wake_cost

F64 = torch.float64


def test_j1_j2_sinusoid_with_offset():
    # u = c + A sin(w t + phi) over the last 4 periods: J1 = (c^2 + A^2/2) 4T, J2 = (4 c T)^2;
    # the trapezoidal rule is exact (to round-off) for trigonometric terms over whole periods
    T, dt, c, amp = 2.0, 0.01, 0.1, 0.7
    t = torch.arange(0, 13.0 + dt / 2, dt, dtype=F64)
    u = c + amp * torch.sin(2 * math.pi / T * t + 0.4)
    J1, J2 = j1_j2(u, dt, period=T, n_periods=4)
    assert float(J1) == pytest.approx((c**2 + amp**2 / 2) * 4 * T, rel=1e-12)
    assert float(J2) == pytest.approx((4 * c * T) ** 2, rel=1e-10)


def test_j1_j2_trapezoid_error_is_the_known_one():
    # u = t on [t1 - nT, t1]: J2 exact for a linear integrand; J1 = int t^2 has the
    # trapezoidal error (b - a) h^2 / 6 exactly
    dt, T, n = 0.05, 1.0, 3
    t = torch.arange(0, 5.0 + dt / 2, dt, dtype=F64)
    J1, J2 = j1_j2(t, dt, period=T, n_periods=n)
    a, b = 2.0, 5.0
    assert float(J2) == pytest.approx(((b**2 - a**2) / 2) ** 2, rel=1e-12)
    assert float(J1) == pytest.approx((b**3 - a**3) / 3 + (b - a) * dt**2 / 6, rel=1e-12)


def test_per_rom_periods_and_blasius_cost():
    dt = 0.01
    t = torch.arange(0, 10.0 + dt / 2, dt, dtype=F64)
    periods = torch.tensor([1.0, 1.25, 2.0], dtype=F64)
    u = torch.stack([0.2 + torch.sin(2 * math.pi / T * t) for T in periods])      # (3, n_t)
    J1, J2 = j1_j2(u, dt, period=periods, n_periods=4)
    for k, T in enumerate(periods.tolist()):
        J1k, J2k = j1_j2(u[k], dt, period=T, n_periods=4)
        assert float(J1[k]) == pytest.approx(float(J1k), rel=1e-14)
        assert float(J1k) == pytest.approx((0.04 + 0.5) * 4 * T, rel=1e-12)
        assert float(J2k) == pytest.approx((0.2 * 4 * T) ** 2, rel=1e-10)
    alpha, th = 1e3, 1.0
    J = blasius_cost(u, dt, period=periods, alpha=alpha, j2_th=th)
    expected = sum(float(J1[k]) + alpha * max(float(J2[k]) - th, 0.0) for k in range(3))
    assert float(J) == pytest.approx(expected, rel=1e-13)
    # the penalty is only active above the threshold: J2 = 0.64, 1.0, 2.56
    assert float(blasius_cost(u, dt, period=periods, alpha=alpha, j2_th=10.0)) == pytest.approx(
        float(J1.sum()), rel=1e-13)


def test_costs_are_differentiable():
    dt = 0.1
    x = torch.tensor(0.5, dtype=F64, requires_grad=True)
    t = torch.arange(0, 4.0 + dt / 2, dt, dtype=F64)
    u = x * torch.cos(t)
    J = blasius_cost(u[None], dt, period=1.0, n_periods=2, alpha=0.0)
    J.backward()
    assert float(x.grad) == pytest.approx(2 * float(J.detach()) / 0.5, rel=1e-12)


def test_wake_cost():
    # sin^2 + cos^2 = 1: the integral is the window length, for any rule
    dt = 0.05
    t = torch.arange(0, 75.0 + dt / 2, dt, dtype=F64)
    u1, u2 = torch.sin(t), torch.cos(t)
    assert float(wake_cost(u1, u2, dt)) == pytest.approx(75.0, rel=1e-12)
    assert float(wake_cost(u1, u2, dt, t0=30.0)) == pytest.approx(45.0, rel=1e-12)
    batch = torch.stack([u1, 2 * u1])
    per = wake_cost(batch, torch.stack([u2, 2 * u2]), dt, t0=30.0, reduction="none")
    np.testing.assert_allclose(per.numpy(), [45.0, 180.0], rtol=1e-12)
    # the window start is relative to the first sample time
    assert float(wake_cost(u1, u2, dt, t0=40.0, t_first=10.0)) == pytest.approx(45.0)


def test_wake_cost_centered_charges_the_fluctuation_only():
    # a mean shift (the paper's cost charges it: (2^2 + 1^2) x 45 on top) is free for the
    # centred cost; over whole periods the window means of sin and cos are 0, so it keeps
    # the fluctuation's integral 45 (2 pi-periodic signals, 45 / (2 pi) periods: the
    # window mean of a partial period is not 0, hence the window of 14 whole periods)
    t0, t1, n = 30.0, 30.0 + 14 * 2 * np.pi, 120001
    dt = t1 / (n - 1)
    t = torch.linspace(0.0, t1, n, dtype=F64)
    u1, u2 = 2.0 + torch.sin(t), -1.0 + torch.cos(t)
    span = t1 - t0
    shifted = float(wake_cost(u1, u2, dt, t0=t0))
    assert shifted == pytest.approx(5.0 * span + span, rel=1e-4)
    assert float(wake_cost(u1, u2, dt, t0=t0, centered=True)) == pytest.approx(span, rel=1e-4)
    # a steady signal has zero centred cost; batches are centred member by member
    steady = torch.stack([torch.full_like(t, 3.0), torch.full_like(t, -2.0)])
    per = wake_cost(steady, steady, dt, t0=t0, reduction="none", centered=True)
    np.testing.assert_allclose(per.numpy(), [0.0, 0.0], atol=1e-9)
    with pytest.raises(TypeError, match="centered"):
        wake_cost(u1, u2, dt, centered="yes")


def test_cost_bad_input():
    u = torch.zeros(101, dtype=F64)
    with pytest.raises(ValueError, match="horizon"):
        j1_j2(u, 0.01, period=0.5, n_periods=4)
    with pytest.raises(ValueError, match="period"):
        j1_j2(u, 0.01, period=-1.0)
    with pytest.raises(ValueError, match="dt"):
        j1_j2(u, 0.0, period=0.1)
    with pytest.raises(ValueError, match="same shape"):
        wake_cost(u, u[:-1], 0.01)
    with pytest.raises(ValueError, match="t0"):
        wake_cost(u, u, 0.01, t0=5.0)


def test_cost_of_a_diverged_signal_raises_instead_of_nan():
    from flowctl._validation import SimulationDiverged

    u = torch.zeros(101, dtype=F64)
    u[70] = float("nan")
    with pytest.raises(SimulationDiverged, match="u_p"):
        blasius_cost(u[None], 0.01, period=0.2, n_periods=4)
    v = torch.zeros(101, dtype=F64)
    v[-1] = float("inf")
    with pytest.raises(SimulationDiverged, match="u_p2"):
        wake_cost(u.nan_to_num(), v, 0.01)


def _loop_plant():
    import control as ct

    rng = np.random.default_rng(0)
    A = np.diag([0.9, 0.8, -0.5])
    A[0, 1] = 0.3
    return ct.ss(A, rng.normal(size=(3, 2)), rng.normal(size=(2, 3)), np.zeros((2, 2)), 0.1)


def test_loop_h2_is_the_closed_loop_energy_ratio_with_its_gradient():
    # the reference is python-control's closed loop of the same controller (Lyapunov H2),
    # the gradient a central difference
    from flowctl.controllers import discrete_controller
    from flowctl.design.baselines import closed_loop
    from flowctl.design.costs import LoopH2
    from flowctl.norms import h2_norm

    P = _loop_plant()
    L = LoopH2(P, 1)
    b = torch.tensor([0.1, -0.05], dtype=F64, requires_grad=True)
    a = torch.tensor([0.2], dtype=F64, requires_grad=True)
    J = L(b, a)
    J.backward()
    cl = closed_loop(P, discrete_controller([0.1, -0.05], [0.2], 0.1))
    assert J.item() == pytest.approx((h2_norm(cl[1, 0]) / h2_norm(P[1, 0])) ** 2, rel=1e-9)
    assert L.spectral_radius(b, a) == pytest.approx(
        np.max(np.abs(np.linalg.eigvals(cl.A))), rel=1e-9)
    e = 1e-6
    for i, (bb, aa) in enumerate([([0.1 + e, -0.05], [0.2]), ([0.1, -0.05 + e], [0.2]),
                                  ([0.1, -0.05], [0.2 + e])]):
        lo = ([0.1 - e, -0.05], [0.2]) if i == 0 else (
            ([0.1, -0.05 - e], [0.2]) if i == 1 else ([0.1, -0.05], [0.2 - e]))
        fd = (float(L(bb, aa)) - float(L(*lo))) / (2 * e)
        g = (b.grad[i] if i < 2 else a.grad[0]).item()
        assert g == pytest.approx(fd, rel=1e-5)
    assert float(LoopH2(P, 0)([0.0], [])) == pytest.approx(1.0, rel=1e-12)


def test_loop_h2_bad_input():
    from flowctl.design.costs import LoopH2

    P = _loop_plant()
    with pytest.raises(TypeError, match="plant"):
        LoopH2("plant", 1)
    with pytest.raises(ValueError, match="margin"):
        LoopH2(P, 1, margin=1.5)
    L = LoopH2(P, 1)
    with pytest.raises(ValueError, match="b and a"):
        L([0.1], [0.2])
    with pytest.raises(ValueError, match="b"):
        L([np.nan, 0.0], [0.2])
