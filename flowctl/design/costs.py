"""The paper's closed-loop costs, differentiable in torch (trapezoidal time integrals).

* Blasius (paper section 3.3, eqs. for J1, J2 and J): ``J1 = int u_p^2 dt`` and
  ``J2 = (int u_p dt)^2`` over the last ``n`` periods ``[t1 - nT, t1]`` of the horizon,
  ``J = sum_ROMs J1 + alpha ReLU(J2 - J2_th)`` (alpha = 1e3, J2_th = 1e-5);
* cylinder wake (paper section 4.1): ``J = int_{t0}^{t_end} (u_p1^2 + u_p2^2) dt``;
* broadband (:class:`LoopH2`): the squared normalised H2 norm ``||T_zw||^2 / ||G_zw||^2`` of a
  fixed-order controller's closed loop on a state-space plant, the whole unit circle at
  once. A design on frequency-specific ROMs sees the loop only at their frequencies; this
  term adds what the loop does everywhere else.

Signals are sampled uniformly with spacing ``dt`` along their last axis (for a
:class:`~flowctl.design.closed_loop.ClosedLoopResult`: ``res.z[..., j]`` with
``dt = res.dt_record``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from flowctl._validation import (
    SimulationDiverged,
    as_finite_array,
    check_choice,
    finite_real,
    nonneg_int,
    positive,
)

__all__ = ["LoopH2", "blasius_cost", "j1_j2", "wake_cost", "window_weights"]


def _signal(u: Any, name: str) -> torch.Tensor:
    if not isinstance(u, torch.Tensor):
        raw = np.asarray(u) if not isinstance(u, (str, bytes)) else None
        if raw is None or raw.dtype.kind in "USOb":
            raise TypeError(f"{name} must be a numeric array or tensor, got "
                            f"{type(u).__name__}")
        u = torch.as_tensor(raw.astype(float), dtype=torch.float64)
    elif u.dtype == torch.bool or u.is_complex():
        raise TypeError(f"{name} must be a real tensor, got dtype {u.dtype}")
    if u.ndim < 1 or u.shape[-1] < 2:
        raise ValueError(f"{name} must have at least 2 samples along its last axis, got shape "
                         f"{tuple(u.shape)}")
    # A cost of a diverged run would be NaN/inf with NaN gradients; stop with the error the
    # simulation itself raises instead, so optimize() treats it as a divergence.
    with torch.no_grad():
        finite = torch.isfinite(u)
        if not bool(finite.all()):
            bad = int(finite.numel() - int(finite.sum()))
            raise SimulationDiverged(f"{name} holds {bad} non-finite value(s): the simulation "
                                     "behind this cost diverged", where=name)
    return u


def window_weights(n_t: int, dt: float, n_intervals: torch.Tensor) -> torch.Tensor:
    """Trapezoidal weights over the last ``n_intervals`` sample intervals.

    Parameters
    ----------
    n_t : int
        Number of samples.
    dt : float
        Sample spacing.
    n_intervals : torch.Tensor of int, shape (...)
        Window length in intervals per signal, ``1 <= n_intervals <= n_t - 1``.

    Returns
    -------
    torch.Tensor, shape (..., n_t)
        ``sum(w * u, -1)`` is the trapezoidal integral of ``u`` over the window.

    Raises
    ------
    TypeError, ValueError
        If ``n_t`` is not an integer >= 2, ``dt`` not finite and > 0, or a window length
        is not an integer in ``[1, n_t - 1]``.
    """
    n_t = nonneg_int(n_t, "n_t", minimum=2)
    dt = positive(dt, "dt")
    n_intervals = torch.as_tensor(n_intervals)
    if n_intervals.is_floating_point() or n_intervals.dtype == torch.bool:
        raise TypeError(f"n_intervals must hold integers, got dtype {n_intervals.dtype}")
    if n_intervals.numel() and (int(n_intervals.min()) < 1 or int(n_intervals.max()) > n_t - 1):
        raise ValueError(f"n_intervals must lie in [1, n_t - 1] = [1, {n_t - 1}]")
    idx = torch.arange(n_t)
    start = (n_t - 1 - n_intervals).unsqueeze(-1)
    w = (idx >= start).to(torch.float64) * dt
    w = w - 0.5 * dt * (idx == start).to(torch.float64)
    w[..., -1] = 0.5 * dt
    return w


def j1_j2(u_p: Any, dt: float, *, period: Any, n_periods: int = 4
          ) -> tuple[torch.Tensor, torch.Tensor]:
    """The paper's performance and stability metrics over the last ``n`` periods.

    ``J1 = int_{t1 - nT}^{t1} u_p^2 dt`` and ``J2 = (int_{t1 - nT}^{t1} u_p dt)^2`` with
    ``t1`` the last sample, by the trapezoidal rule. The window start is the sample nearest
    to ``t1 - nT`` (``round(nT/dt)`` intervals): choose ``dt`` dividing ``T`` for the exact
    window.

    Parameters
    ----------
    u_p : tensor or array_like, shape (..., n_t)
        Performance-sensor signal sampled every ``dt``.
    dt : float
        Sample spacing (time units of the flow), ``> 0``.
    period : float or tensor, broadcastable to ``u_p.shape[:-1]``
        Period ``T`` of the disturbance; per ROM for frequency-specific ROMs (e.g. ``(K,)``).
    n_periods : int, optional
        ``n`` (paper: 4).

    Returns
    -------
    J1, J2 : torch.Tensor, shape u_p.shape[:-1]
        In (signal units)^2 x time and (signal units x time)^2.

    Raises
    ------
    ValueError
        Fewer than 2 samples, ``dt`` or ``period`` not positive, or a window longer than
        the signal.
    SimulationDiverged
        If ``u_p`` holds NaN/inf (a diverged simulation).
    """
    u = _signal(u_p, "u_p")
    dt = positive(dt, "dt")
    n_periods = nonneg_int(n_periods, "n_periods", minimum=1)
    if isinstance(period, torch.Tensor):
        T = period.detach().to(torch.float64)
        if not bool(torch.isfinite(T).all()):
            raise ValueError("period contains non-finite values (NaN or inf)")
    else:
        T = torch.as_tensor(as_finite_array(period, "period"), dtype=torch.float64)
    if not bool(torch.all(T > 0)):
        raise ValueError("period must be > 0")
    try:
        T = torch.broadcast_to(T, u.shape[:-1])
    except RuntimeError as exc:
        raise ValueError(f"period of shape {tuple(T.shape)} does not broadcast to the "
                         f"signals' leading shape {tuple(u.shape[:-1])}") from exc
    n_int = torch.round(n_periods * T / dt).to(torch.long)
    n_t = u.shape[-1]
    if int(n_int.max()) > n_t - 1 or int(n_int.min()) < 1:
        raise ValueError(f"the window of n_periods * period spans {int(n_int.max())} intervals "
                         f"of dt but the signal has only {n_t - 1}; lengthen the horizon")
    w = window_weights(n_t, dt, n_int).to(u.dtype)
    J1 = (w * u * u).sum(-1)
    J2 = (w * u).sum(-1) ** 2
    return J1, J2


def blasius_cost(u_p: Any, dt: float, *, period: Any, n_periods: int = 4, alpha: float = 1e3,
                 j2_th: float = 1e-5) -> torch.Tensor:
    """The paper's Blasius cost ``J = sum_i [J1_i + alpha ReLU(J2_i - J2_th)]``.

    Parameters
    ----------
    u_p : tensor, shape (K, n_t) or (..., n_t)
        Performance-sensor signals of the K frequency-specific ROMs (any leading shape; all
        are summed).
    dt : float
        Sample spacing.
    period : float or tensor broadcastable to ``u_p.shape[:-1]``
        TS-wave period of each ROM (``2 pi / omega``).
    n_periods : int, optional
        Window length in periods (paper: 4).
    alpha : float, optional
        Weight of the stability penalty (paper: 1e3), ``>= 0``.
    j2_th : float, optional
        Threshold on ``J2`` (paper: 1e-5), ``>= 0``.

    Returns
    -------
    torch.Tensor, shape ()
        The scalar cost.

    Raises
    ------
    ValueError, SimulationDiverged
        As :func:`j1_j2`; also for a negative ``alpha`` or ``j2_th``.
    """
    alpha = positive(alpha, "alpha", strict=False)
    j2_th = positive(j2_th, "j2_th", strict=False)
    J1, J2 = j1_j2(u_p, dt, period=period, n_periods=n_periods)
    return (J1 + alpha * torch.relu(J2 - j2_th)).sum()


def wake_cost(u_p1: Any, u_p2: Any, dt: float, t0: float | None = None, *,
              t_first: float = 0.0, reduction: str = "sum",
              centered: bool = False) -> torch.Tensor:
    """The paper's wake cost ``J = int_{t0}^{t_end} (u_p1^2 + u_p2^2) dt`` (trapezoidal).

    With ``centered`` each signal is taken about its own mean over the window,
    ``J = int (u_p1 - <u_p1>)^2 + (u_p2 - <u_p2>)^2 dt`` with ``<.>`` the same trapezoidal
    average: the fluctuation only. The paper's signals are velocities minus the
    *uncontrolled* mean, so its cost also charges a control that moves the mean wake (e.g.
    the steady symmetric flow, the drag's physical limit, has no shedding but a nonzero
    paper cost); the centred cost is zero for any steady flow.

    Parameters
    ----------
    u_p1, u_p2 : tensor, shape (..., n_t)
        The two performance-sensor signals, sampled every ``dt`` from ``t_first``.
    dt : float
        Sample spacing.
    t0 : float, optional
        Start of the cost window (snapped to the nearest sample); default: the first sample.
    t_first : float, optional
        Time of the first sample (default 0; e.g. ``res.t[0]``).
    reduction : {'sum', 'none'}, optional
        Sum over the leading dimensions (default) or keep them.
    centered : bool, optional
        Subtract each signal's window mean first (default False: the paper's cost).

    Returns
    -------
    torch.Tensor
        Shape () for 'sum', ``u_p1.shape[:-1]`` for 'none'.

    Raises
    ------
    ValueError
        Shapes that differ, ``dt`` not positive, ``t0`` outside the record, or an unknown
        ``reduction``.
    SimulationDiverged
        If a signal holds NaN/inf (a diverged simulation).
    """
    u1 = _signal(u_p1, "u_p1")
    u2 = _signal(u_p2, "u_p2")
    if u1.shape != u2.shape:
        raise ValueError(f"u_p1 and u_p2 must have the same shape, got {tuple(u1.shape)} and "
                         f"{tuple(u2.shape)}")
    dt = positive(dt, "dt")
    check_choice(reduction, "reduction", ("sum", "none"))
    t_first = finite_real(t_first, "t_first")
    n_t = u1.shape[-1]
    i0 = 0 if t0 is None else int(round((finite_real(t0, "t0") - t_first) / dt))
    if not 0 <= i0 <= n_t - 2:
        raise ValueError(f"t0={t0} must lie in [t_first, last sample) of the signals")
    w = window_weights(n_t, dt, torch.tensor(n_t - 1 - i0)).to(u1.dtype)
    if not isinstance(centered, (bool, np.bool_)):
        raise TypeError(f"centered must be a bool, got {type(centered).__name__}")
    if centered:
        span = w.sum()
        u1 = u1 - (w * u1).sum(-1, keepdim=True) / span
        u2 = u2 - (w * u2).sum(-1, keepdim=True) / span
    J = (w * (u1 * u1 + u2 * u2)).sum(-1)
    return J.sum() if reduction == "sum" else J


class _LoopH2Function(torch.autograd.Function):
    """``||T_zw||^2 / ||G_zw||^2`` with the analytic gradient of the fixed-order problem."""

    @staticmethod
    def forward(ctx: Any, theta: torch.Tensor, problem: Any, norm0: float) -> torch.Tensor:
        J, grad = problem.cost(theta.detach().cpu().numpy().astype(float))
        ctx.save_for_backward(torch.as_tensor(grad / norm0, dtype=theta.dtype))
        return torch.as_tensor(J / norm0, dtype=theta.dtype)

    @staticmethod
    def backward(ctx: Any, g: torch.Tensor) -> tuple[torch.Tensor, None, None]:
        (grad,) = ctx.saved_tensors
        return g * grad, None, None


class LoopH2:
    """Broadband closed-loop cost of a fixed-order controller on a discrete plant (torch).

    ``LoopH2(plant, order)(b, a)`` is ``(||T_zw||_2 / ||G_zw||_2)^2``, the squared normalised
    H2 norm of the loop ``a = K(z) y_fb`` with ``K = B(z^-1) / A(z^-1)`` (docs/conventions.md)
    from ``w`` to ``z``: the closed-loop energy of the impulse response relative to the
    uncontrolled one. It is the frequency-domain H2 integral of
    :func:`flowctl.design.fixed_order_h2` (trapezoidal on the unit circle, exact to
    round-off for a loop with spectral radius at most ``1 - margin``) with its analytic
    gradient, differentiable in ``b`` and ``a`` by autograd. At a loop that is not stable
    the integral is a finite continuation, not the norm: :meth:`spectral_radius` says which.

    Parameters
    ----------
    plant : control.StateSpace
        Discrete plant, inputs ``[w, a]``, outputs ``[y_fb, z]``, stable (sample time = the
        controller's).
    order : int
        Controller order n.
    margin : float, optional
        Stability margin that sets the frequency grid (see :func:`fixed_order_h2`).

    Attributes
    ----------
    h2_open_loop : float
        ``||G_zw||_2`` (discrete).
    """

    def __init__(self, plant: Any, order: int, *, margin: float = 1e-3) -> None:
        from flowctl.design._fixed_order import FixedOrderProblem
        from flowctl.design._plant_loop import plant_data
        from flowctl.norms import h2_norm

        order = nonneg_int(order, "order")
        margin = positive(margin, "margin")
        if margin >= 1.0:
            raise ValueError(f"margin must lie in (0, 1), got {margin}")
        A, B, C, D, _ = plant_data(plant)
        self.order = order
        self.problem = FixedOrderProblem(A, B, C, D, order, margin)
        self.h2_open_loop = float(h2_norm(plant[1, 0]))
        if not (np.isfinite(self.h2_open_loop) and self.h2_open_loop > 0):
            raise ValueError("plant must be stable with a nonzero w -> z response")

    def _theta(self, b: Any, a: Any) -> torch.Tensor:
        bt = b if isinstance(b, torch.Tensor) else torch.as_tensor(
            as_finite_array(b, "b", ndim=1), dtype=torch.float64)
        at = a if isinstance(a, torch.Tensor) else torch.as_tensor(
            np.asarray(a, float).reshape(-1), dtype=torch.float64)
        if bt.numel() != self.order + 1 or at.numel() != self.order:
            raise ValueError(f"b and a must have {self.order + 1} and {self.order} entries, "
                             f"got {bt.numel()} and {at.numel()}")
        theta = torch.cat([bt.reshape(-1), at.reshape(-1)]).to(torch.float64)
        if not bool(torch.isfinite(theta).all()):
            raise ValueError("b and a must be finite")
        return theta

    def __call__(self, b: Any, a: Any) -> torch.Tensor:
        """The squared normalised H2 norm of the loop.

        Parameters
        ----------
        b : tensor or array_like, shape (n+1,)
            Numerator ``[b0, ..., bn]``.
        a : tensor or array_like, shape (n,)
            Denominator ``[a1, ..., an]`` without the leading 1.

        Returns
        -------
        torch.Tensor, shape ()
            ``(||T_zw|| / ||G_zw||)^2`` (dimensionless), differentiable in ``b`` and ``a``.
        """
        theta = self._theta(b, a)
        return _LoopH2Function.apply(theta, self.problem, self.h2_open_loop ** 2)

    def spectral_radius(self, b: Any, a: Any) -> float:
        """Largest closed-loop eigenvalue modulus of the loop (< 1: stable).

        Parameters
        ----------
        b : tensor or array_like, shape (n+1,)
            Numerator.
        a : tensor or array_like, shape (n,)
            Denominator without the leading 1.

        Returns
        -------
        float
            The spectral radius (1e6 for an ill-posed loop).
        """
        theta = self._theta(b, a).detach().numpy()
        return float(self.problem.rho(theta, gradient=False)[0])
