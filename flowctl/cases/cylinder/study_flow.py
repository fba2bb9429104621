"""CFD runs of the square-cylinder study (:mod:`flowctl.cases.cylinder.study`).

Every function here runs one episode of the wake on the built-in solver
(:func:`flowctl.cases.cylinder.simulate`) from the cached developed-shedding state and returns
``(arrays, meta)`` for a :class:`flowctl.runstore.RunStore` step: the drag at every solver
step and the sensors, the jet flow rate and the feedback vector sampled every ``rom_every``
solver steps (the sampling of the ROMs), optionally the POD snapshots at the same instants.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from flowctl._validation import SimulationDiverged

__all__ = ["case_config", "ensure_developed", "run_episode", "random_inputs", "mean_cd",
           "FeedbackWrapper"]


def case_config(flow: dict[str, Any]) -> Any:
    """The :class:`~flowctl.cases.cylinder.CylinderConfig` of the study's ``[flow]`` table.

    Parameters
    ----------
    flow : dict
        ``preset`` (``'default'``, ``'fine'``, ``'tiny'``) and ``q_max`` (jet bound, U D; 0 =
        the preset's).

    Returns
    -------
    CylinderConfig
    """
    from flowctl.cases.cylinder.config import preset

    changes: dict[str, Any] = {}
    if float(flow.get("q_max", 0.0)) > 0:
        changes["q_max"] = float(flow["q_max"])
    return preset(str(flow["preset"]), **changes)


def ensure_developed(ccfg: Any, *, startup_max_time: float = 150.0, progress: bool = False
                     ) -> dict[str, Any]:
    """Compute (once, cached on disk) the developed-shedding state the episodes start from.

    The case's start-up run gives up after 40 time units if the flow does not yet admit the
    production step (on the default grid the developed flow admits 0.00927 against
    ``dt = 0.009``); the start-up is run first with a longer limit through the case's public
    ``startup(max_time=...)`` (cached in memory, then used by
    :func:`~flowctl.cases.cylinder.developed_state`), a safety margin for other grids.

    Parameters
    ----------
    ccfg : CylinderConfig
    startup_max_time : float
        Time limit of the start-up run.
    progress : bool
        Print progress.

    Returns
    -------
    dict
        ``cached`` (bool, the state was on disk), ``wall_s``.
    """
    from flowctl.cases.cylinder.flow import developed_path, developed_state, get_case

    t0 = time.perf_counter()
    cached = developed_path(ccfg).exists()
    if not cached:
        get_case(ccfg).startup(max_time=float(startup_max_time))
    developed_state(ccfg, progress=progress)
    return {"cached": cached, "wall_s": time.perf_counter() - t0}


def random_inputs(n_steps: int, dt: float, t_on: float, *, amplitude: float, hold: float,
                  seed: int) -> np.ndarray:
    """A seeded, piecewise-linear random jet signal, zero before ``t_on``.

    Values uniform in ``[-amplitude, amplitude]`` at knots ``hold`` apart, linearly
    interpolated (a band-limited excitation: the shedding period is about 6.7 D/U).

    Parameters
    ----------
    n_steps : int
        Number of solver steps.
    dt : float
        Solver step.
    t_on : float
        Time from which the excitation acts.
    amplitude : float
        Bound of the signal (U D).
    hold : float
        Spacing of the random knots (D/U).
    seed : int
        Seed of the generator.

    Returns
    -------
    ndarray, shape (n_steps,)
        Jet flow rate Q at the start of every step.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n_steps) * dt
    knots = np.arange(t_on, t[-1] + 2 * hold, hold)
    vals = rng.uniform(-amplitude, amplitude, knots.size)
    vals[0] = 0.0   # starts continuously from the uncontrolled flow
    out = np.interp(t, knots, vals)
    out[t < t_on] = 0.0
    return out


class FeedbackWrapper:
    """CFD controller ``Q = policy(y - y_bar)``: the ROMs' feedback is mean-subtracted.

    The ROM state is the sensor vector minus the uncontrolled mean, so its feedback
    ``C_fb q`` is the CFD feedback ``[u1 - u2, u3 - u4]`` minus its uncontrolled mean
    ``y_bar``; a policy designed on the ROM gets the same signal in the CFD.

    Parameters
    ----------
    policy : torch.nn.Module or callable
        ``policy(y)`` on a tensor of shape (n_fb,) returning the actuation.
    y_bar : array_like, shape (n_fb,)
        Offset subtracted from the CFD feedback.
    """

    def __init__(self, policy: Any, y_bar: Any) -> None:
        import torch

        self.policy = policy
        self.y_bar = np.asarray(y_bar, float)
        p0 = next(iter(policy.parameters()), None) if isinstance(policy, torch.nn.Module) \
            else None
        self.dtype = torch.float64 if p0 is None else p0.dtype

    def __call__(self, y: np.ndarray) -> float:
        import torch

        with torch.no_grad():
            out = self.policy(torch.as_tensor(np.asarray(y, float) - self.y_bar,
                                              dtype=self.dtype))
        return float(np.asarray(out.detach().cpu().numpy() if hasattr(out, "detach") else out,
                                float).reshape(-1)[0])


def mean_cd(t: np.ndarray, cd: np.ndarray, t_from: float, t_to: float) -> float:
    """Time-mean drag over ``t_from <= t <= t_to`` (inf if no finite samples there).

    Parameters
    ----------
    t, cd : ndarray, shape (n,)
    t_from, t_to : float

    Returns
    -------
    float
    """
    m = (t >= t_from - 1e-9) & (t <= t_to + 1e-9)
    if not np.any(m) or not np.all(np.isfinite(cd[m])):
        return float("inf")
    return float(np.mean(cd[m]))


def run_episode(ccfg: Any, duration: float, *, t_on: float, rom_every: int,
                controller: Any = None, inputs: np.ndarray | None = None,
                snapshots: bool = False, label: str = "") -> tuple[dict, dict]:
    """One CFD episode from the developed state, as a RunStore step ``(arrays, meta)``.

    Parameters
    ----------
    ccfg : CylinderConfig
    duration : float
        Episode length (D/U; seed: 75).
    t_on : float
        Control start (seed: 30).
    rom_every : int
        Solver steps between the samples kept for the ROMs (a multiple of the control
        period's steps).
    controller : callable or torch.nn.Module, optional
        Feedback law on ``[u1 - u2, u3 - u4]`` (see :func:`flowctl.cases.cylinder.simulate`).
    inputs : ndarray, shape (n_steps,), optional
        Open-loop jet signal.
    snapshots : bool
        Also keep the (u, v) snapshots of the wake region at the sample instants.
    label : str
        Name used in messages.

    Returns
    -------
    arrays : dict
        ``t_full``, ``cd_full``, ``cl_full`` (every solver step); ``t``, ``s47u``, ``s47v``
        (N, 47), ``u`` (N, 4), ``up`` (N, 2), ``q`` (N,), ``feedback`` (N, 2) at the samples;
        ``snapshots`` (n_dof, N) with ``snapshots``.
    meta : dict
        ``diverged`` (None or text), ``wall_s`` of the integration, ``flow_time``, ``label``.
    """
    from flowctl.cases.cylinder.flow import simulate

    try:
        rec = simulate(duration, controller=controller, config=ccfg, control_start=t_on,
                       inputs=inputs, snapshots=snapshots, snapshot_every=rom_every)
    except (SimulationDiverged, ValueError) as exc:
        # a diverged closed loop is a result (the seed's K = 85 case), not a study failure
        return ({"t_full": np.zeros(1), "cd_full": np.full(1, np.inf),
                 "cl_full": np.full(1, np.inf)},
                {"diverged": f"{type(exc).__name__}: {exc}", "flow_time": float(duration),
                 "label": label, "wall_cfd_s": float("nan")})
    sel = np.arange(0, rec.t.size, rom_every)
    arrays = {"t_full": rec.t, "cd_full": rec.cd, "cl_full": rec.cl, "q_full": rec.q,
              "t": rec.t[sel], "s47u": rec.s47u[sel], "s47v": rec.s47v[sel], "u": rec.u[sel],
              "up": rec.up[sel], "q": rec.q[sel], "feedback": rec.feedback[sel],
              "points47": rec.points47}
    if snapshots and rec.snapshots is not None:
        snap = np.asarray(rec.snapshots)
        st = np.asarray(rec.snapshot_t)
        if snap.shape[0] != st.size:   # (n_dof, n_snap) layout
            snap = snap.T
        # keep the snapshots at the sample instants (same stride, both start at t = 0)
        n = min(st.size, sel.size)
        arrays["snapshots"] = snap[:n].T.astype(np.float64)
        arrays["snapshot_t"] = st[:n]
    finite = bool(np.all(np.isfinite(rec.cd)))
    return arrays, {"diverged": None if finite else "non-finite drag",
                    "flow_time": float(rec.t[-1] + ccfg.dt), "label": label,
                    "wall_cfd_s": float(rec.wall_time)}
