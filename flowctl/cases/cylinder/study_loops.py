"""Adaptive ROM-based RL loops and the POD-ROM part of the cylinder study, as executor tasks.

Called by :func:`flowctl.cases.cylinder.study_pipeline.pipeline`. Every loop is one
top-level task (:func:`adaptive_task`) whose inputs are plain data (the ROM, its
trajectories, picklable state maps and metrics), so :meth:`flowctl.steps.StepRunner.batch`
runs the loops of all modes and ROMs side by side on local processes or a Dask cluster;
each loop resumes through its own store sub-directory of the run (the shared run
directory), and its result comes back to the client, which stores it.
"""

from __future__ import annotations

import copy
import time
from pathlib import Path
from typing import Any

import numpy as np

from flowctl.cases.cylinder import study_flow as sf
from flowctl.cases.cylinder import study_rom as sr
from flowctl.runstore import RunStore
from flowctl.steps import pickled

__all__ = ["EpisodeMetric", "PODState", "SSState", "adaptive_run", "adaptive_task",
           "make_node", "node_step", "pod_models", "rom_trajectory", "window"]


def window(arr: dict, t_start: float, t_end: float = np.inf) -> np.ndarray:
    """Mask of the samples of ``arr`` in ``t_start <= t <= t_end`` (the ROM trajectories).

    Parameters
    ----------
    arr : dict
        A CFD run with ``t`` (N,).
    t_start, t_end : float
        The window (D/U).

    Returns
    -------
    ndarray of bool, shape (N,)
    """
    t = np.asarray(arr["t"], float)
    return (t >= t_start - 1e-9) & (t <= t_end + 1e-9)


class SSState:
    """The SS-ROM state of a CFD run: the sensors' values minus the uncontrolled mean.

    Parameters
    ----------
    layout : dict
        :func:`flowctl.cases.cylinder.study_rom.ss_layout`.
    xbar : ndarray, shape (r,)
        The uncontrolled mean of the state.
    """

    def __init__(self, layout: dict, xbar: np.ndarray) -> None:
        self.layout = layout
        self.xbar = np.asarray(xbar, float)

    def __call__(self, arr: dict) -> np.ndarray:
        """The state samples of a CFD run.

        Parameters
        ----------
        arr : dict
            The CFD run (its sensor samples).

        Returns
        -------
        ndarray, shape (N, r)
        """
        return sr.ss_state(arr, self.layout) - self.xbar


class PODState:
    """The POD-ROM state of a CFD run: its snapshots' coefficients on the POD modes.

    Parameters
    ----------
    modes : ndarray, shape (n_dof, r)
    mean : ndarray, shape (n_dof,)
    """

    def __init__(self, modes: np.ndarray, mean: np.ndarray) -> None:
        self.modes = np.asarray(modes, float)
        self.mean = np.asarray(mean, float)

    @staticmethod
    def truncated(arr: dict) -> dict:
        """``arr`` with its samples cut to its snapshots (they share the stride; the last
        sample may lack a snapshot).

        Parameters
        ----------
        arr : dict
            A CFD run with ``snapshots`` (n_dof, n).

        Returns
        -------
        dict
        """
        n = np.asarray(arr["snapshots"]).shape[1]
        return {**arr, "t": np.asarray(arr["t"])[:n], "q": np.asarray(arr["q"])[:n],
                "u": np.asarray(arr["u"])[:n], "up": np.asarray(arr["up"])[:n],
                "feedback": np.asarray(arr["feedback"])[:n]}

    def coefficients(self, arr: dict) -> np.ndarray:
        """The POD coefficients of the snapshots of a CFD run.

        Parameters
        ----------
        arr : dict
            The CFD run with ``snapshots`` (n_dof, n).

        Returns
        -------
        ndarray, shape (n, r)
        """
        return (self.modes.T @ (np.asarray(arr["snapshots"], float)
                                - self.mean[:, None])).T

    def __call__(self, arr: dict) -> np.ndarray:
        """The state samples of a (not yet truncated) CFD run.

        Parameters
        ----------
        arr : dict
            The CFD run with ``snapshots``.

        Returns
        -------
        ndarray, shape (n, r)
        """
        return self.coefficients(self.truncated(arr))


class EpisodeMetric:
    """``C_D / C_D0`` of a CFD run over the paper's window, the controlled part, the
    sustained window (:func:`flowctl.cases.cylinder.study_flow.episode_metrics`).

    Parameters
    ----------
    cd0 : float
        Uncontrolled mean drag.
    episode : dict
        The ``[episode]`` table (windows).
    """

    def __init__(self, cd0: float, episode: dict) -> None:
        self.cd0 = float(cd0)
        self.episode = dict(episode)

    def __call__(self, arr: dict) -> tuple[float, float, float]:
        """The three drag figures of a CFD run.

        Parameters
        ----------
        arr : dict
            The CFD run (``t_full``, ``cd_full``).

        Returns
        -------
        tuple of float
            ``C_D / C_D0`` over the paper's window, the whole controlled part, the
            sustained window.
        """
        d = sf.episode_metrics(np.asarray(arr["t_full"], float),
                               np.asarray(arr["cd_full"], float), self.cd0, self.episode)
        return d["paper"], d["controlled"], d["sustained"]


def rom_trajectory(arr: dict, state: Any, t_start: float, t_end: float, t_on: float,
                   policy: Any = None) -> Any:
    """A CFD run on the ROM window as a :class:`flowctl.node.Trajectory`.

    Parameters
    ----------
    arr : dict
        The CFD run (``t``, ``q``).
    state : callable
        CFD run -> ROM state samples (N, r).
    t_start, t_end : float
        The ROM window (D/U).
    t_on : float
        Control switch-on (D/U).
    policy : torch.nn.Module, optional
        The law that ran (closed-loop training).

    Returns
    -------
    flowctl.node.Trajectory
    """
    from flowctl.node import Trajectory

    w = window(arr, t_start, t_end)
    return Trajectory(t=np.asarray(arr["t"], float)[w], q=state(arr)[w],
                      a=np.asarray(arr["q"], float)[w].reshape(-1, 1), policy=policy,
                      t_on=t_on)


def make_node(nd: dict, A: np.ndarray, B: np.ndarray, resid: np.ndarray) -> Any:
    """The NODE state-space model of ``[node]`` on a linear ROM, its output scale from the
    OpInf residual.

    Parameters
    ----------
    nd : dict
        The ``[node]`` table.
    A : ndarray, shape (r, r)
    B : ndarray, shape (r, 1)
    resid : ndarray, shape (r,)
        OpInf residual r.m.s. per state.

    Returns
    -------
    flowctl.node.NODEStateSpace
    """
    from flowctl.node import NODEStateSpace

    k = nd["k_rel"] * np.maximum(resid, 1e-12 * max(float(np.max(resid)), 1e-300))
    return NODEStateSpace(A, B, hidden=tuple(nd["hidden"]), activation=nd["activation"],
                          k=k, seed=nd["seed"])


def node_step(nd: dict, rom: dict, trajs: list, path: Path, progress: bool
              ) -> tuple[dict, dict]:
    """Train the NODE correction of a linear ROM on ``trajs``; save it to ``path``.

    Parameters
    ----------
    nd : dict
        The ``[node]`` table.
    rom : dict
        The linear ROM (``A``, ``B``, ``residual_rms``).
    trajs : list of Trajectory
        Training data.
    path : Path
        Where the trained model is saved.
    progress : bool
        Progress bar.

    Returns
    -------
    arrays, meta : dict
        Loss history and the linear / NODE losses; epochs run, wall time, ``path``.
    """
    from flowctl.design.adaptive import holdout_split

    model = make_node(nd, rom["A"], rom["B"], rom["residual_rms"])
    linear_loss = model.loss(trajs)
    if float(nd.get("validation", 0.0)) > 0:
        # early stopping on the held-out end of each trajectory, not on the training loss
        heads, tails = zip(*(holdout_split(tr, float(nd["validation"])) for tr in trajs))
        hist = model.fit(list(heads), mode="open_loop", epochs=nd["epochs"], lr=nd["lr"],
                         early_stop=None, validation=list(tails),
                         patience=int(nd["patience"]), stop_rel=nd["stop_rel"],
                         seed=nd["seed"], progress=progress)
    else:
        hist = model.fit(trajs, mode="open_loop", epochs=nd["epochs"], lr=nd["lr"],
                         early_stop=nd["early_stop"], stop_rel=nd["stop_rel"],
                         seed=nd["seed"], progress=progress)
    model.save(path)
    return ({"loss": np.asarray(hist.loss, float), "linear_loss": linear_loss,
             "node_loss": model.loss(trajs)},
            {"epochs_run": hist.epochs_run, "stopped_early": hist.stopped_early,
             "fit_wall_s": hist.wall_time, "best_loss": hist.best_loss,
             "epoch_s": hist.wall_time / max(hist.epochs_run, 1), "path": str(path)})


def adaptive_task(cfg: dict, case: Any, root: Path, resume: bool, spec: dict, mode: str,
                  cd0: float, y_bar: np.ndarray, metric_of: Any, rom_every: int,
                  q_max: float) -> tuple[dict, dict]:
    """:func:`adaptive_run` as an executor task: one torch thread, the result as a step.

    Parameters
    ----------
    cfg, case, root, resume, spec, mode, cd0, y_bar, metric_of, rom_every, q_max
        As for :func:`adaptive_run`.

    Returns
    -------
    arrays : dict
        The loop's result dict (:func:`flowctl.steps.pickled`).
    meta : dict
        ``flow_time`` (CFD time units of all its episodes) and ``flow_time_computed`` (of
        the deployments run by this call; a resumed loop reruns none it has).
    """
    import torch

    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)   # small dense ops: threads cost more than they give here
    try:
        out = adaptive_run(cfg, case, root, resume, spec, mode, cd0, y_bar, metric_of,
                           rom_every, q_max)
    finally:
        torch.set_num_threads(n_threads)
    return pickled(out), {"flow_time": float(out["flow_time"]),
                          "flow_time_computed": float(out["flow_time_run"])}


def adaptive_run(cfg: dict, case: Any, root: Path, resume: bool, spec: dict,
                 mode: str, cd0: float, y_bar: np.ndarray, metric_of: Any,
                 rom_every: int, q_max: float) -> dict[str, Any]:
    """One adaptive ROM-based RL loop (one ROM, one mode) with CFD deployments.

    The deployments' metric (what the loop ranks episodes and datasets by) is the sustained
    drag ``C_D / C_D0`` over ``episode.sustained_t0 < t < episode.sustained_t1``; the paper's
    window and the whole controlled part are in each deployment's ``info``. After the loop,
    each episode's ROM (trained before that deployment) is scored on the deployment's CFD
    data, which it has not seen (:func:`flowctl.design.adaptive_diagnostics.heldout_diagnostics`).

    Parameters
    ----------
    cfg : dict
        Study configuration.
    case : CylinderConfig
    root : Path
        Run directory.
    resume : bool
        Reuse finished episodes.
    spec : dict
        The ROM: ``name``, ``model``, ``state`` (CFD run -> ROM state), ``C_fb``,
        ``C_perf``, ``d0`` (trajectories), ``unc`` (the uncontrolled run), ``prefix``,
        ``opp_metric`` and ``t_end``; for a law on another feedback than ``u1 - u2, u3 -
        u4`` (the wall pressure, paper appendix D) also ``feedback_kind`` (the CFD's
        ``CylinderConfig.feedback``), ``y_bar`` (its uncontrolled mean), ``policy_map``
        (the ROM state -> that feedback, a torch module; ``C_fb`` is then the identity) and
        ``fb_std`` (its uncontrolled standard deviation, the policy's input scale).
    mode : {'open_loop', 'closed_loop', 'mixed'}
    cd0 : float
        Uncontrolled mean drag.
    y_bar : ndarray, shape (2,)
        Uncontrolled mean of the feedback.
    metric_of : callable
        CFD run -> (paper window, controlled, sustained) ``C_D / C_D0``
        (:class:`EpisodeMetric`).
    rom_every : int
        Solver steps per ROM sample.
    q_max : float
        Jet bound.

    Returns
    -------
    dict
        ``episodes`` (with ``heldout`` diagnostics), ``best_index``, ``best_metric``
        (sustained), ``policy`` (the best episode's), ``surface``, ``best_cfd``,
        ``flow_time`` (CFD time units of all episodes), ``flow_time_run`` (of the
        deployments run now), ``J_ref``, ``deployments_run``, ``wall_s``, ``feedback``
        and ``y_bar`` (what the saved law takes and the offset it subtracts),
        ``stabilized`` (whether the stabilised training of the paper's appendix ran).
    """
    import torch

    from flowctl._validation import SimulationDiverged
    from flowctl.cases.cylinder.study_pressure import MappedPolicy, map_error
    from flowctl.design import wake_cost
    from flowctl.design.adaptive import Deployment, StabilizedTraining, adaptive_loop
    from flowctl.design.adaptive_diagnostics import heldout_diagnostics
    from flowctl.design.policies import MLPPolicy
    from flowctl.node import Trajectory

    ep = cfg["episode"]
    ad = cfg["adaptive"]
    pc = cfg["policy"]
    h = cfg["rom"]["sample_dt"]
    t_start = cfg["rom"]["t_start"]
    t_on, dur = ep["t_on"], ep["duration"]
    t_end = float(spec["t_end"])
    state = spec["state"]
    C_perf = torch.as_tensor(spec["C_perf"], dtype=torch.float64)
    name = f"adaptive_{spec['prefix']}_{mode}"
    side = RunStore(root / name / "cfd", resume=True)   # per-episode CFD histories
    flow_time = {"t": 0.0, "calls": 0}
    # the law's feedback in the CFD: u1 - u2, u3 - u4 (paper section 4) or the wall
    # pressure (appendix D), whose ROM counterpart is a map of the state
    fb_kind = str(spec.get("feedback_kind", "diff"))
    y_bar_law = np.asarray(spec.get("y_bar", y_bar), float)
    case_law = case if case.feedback == fb_kind else case.replace(feedback=fb_kind)
    state_map = spec.get("policy_map")

    # J_ROM normalised by the recorded uncontrolled wake cost over the same window, so the
    # policy's learning rate does not depend on the signals' units
    d0 = spec["d0"]
    up_unc = torch.as_tensor(np.asarray(d0[0].q, float) @ spec["C_perf"].T)
    t_rec = np.asarray(d0[0].t, float)
    centered = ad["cost"] == "fluctuation"
    t_cost = float(ad["cost_t0"]) or t_on
    J_ref = float(wake_cost(up_unc[:, 0], up_unc[:, 1], h, t_cost, t_first=float(t_rec[0]),
                            centered=centered))

    def rom_cost(q: torch.Tensor, a: torch.Tensor, t: np.ndarray) -> torch.Tensor:
        up = q @ C_perf.T
        return wake_cost(up[..., 0], up[..., 1], float(t[1] - t[0]), t_cost,
                         t_first=float(t[0]), centered=centered) / (J_ref * max(q.shape[0], 1))

    def law(policy: Any) -> Any:
        # the CFD runs the law on the measured feedback, the ROM on the mapped state
        return policy.policy if isinstance(policy, MappedPolicy) else policy

    def deploy(policy: Any, episode: int) -> Any:
        ctrl = None if policy is None else sf.FeedbackWrapper(law(policy), y_bar_law)
        arr, meta = sf.run_episode(case_law, dur, t_on=t_on, rom_every=rom_every,
                                   controller=ctrl, snapshots=spec["prefix"] == "pod",
                                   label=f"{name} episode {episode}")
        flow_time["t"] += float(meta.get("flow_time", 0.0))
        flow_time["calls"] += 1
        keep = {k: arr[k] for k in ("t_full", "cd_full", "q_full", "t", "feedback", "q")
                if k in arr}
        side.save(f"episode{episode}", keep, meta)
        if meta.get("diverged"):
            raise SimulationDiverged(f"CFD episode {episode} diverged: {meta['diverged']}")
        m, m_all, m_sus = metric_of(arr)
        w = window(arr, t_start, t_end)
        tr = Trajectory(t=np.asarray(arr["t"], float)[w], q=state(arr)[w],
                        a=np.asarray(arr["q"], float)[w].reshape(-1, 1), t_on=t_on)
        info = {"mean_cd": float(m_sus * cd0), "metric_paper_window": float(m),
                "metric_full_window": float(m_all), "drag_reduction": float(1.0 - m_sus),
                "wall_cfd_s": float(meta.get("wall_cfd_s", 0.0))}
        if state_map is not None:
            # the map's error on this deployment's controlled samples: the regime the law
            # explores, which the map's training data hardly covered
            on = np.asarray(arr["t"], float) >= t_on - 1e-9
            info["map_error"] = map_error(state_map, state(arr)[on],
                                          np.asarray(arr["feedback"], float)[on] - y_bar_law)
        return Deployment(trajectory=tr, metric=float(m_sus), stable=bool(np.isfinite(m_sus)),
                          info=info)

    unc_arr = spec["unc"]
    m_unc, m_unc_all, m_unc_sus = metric_of(unc_arr)
    init = [Deployment(trajectory=d0[0], metric=float(m_unc_sus), stable=True,
                       info={"name": "uncontrolled", "metric_paper_window": float(m_unc),
                             "metric_full_window": float(m_unc_all)}),
            Deployment(trajectory=d0[1], metric=float(spec["opp_metric"][2]), stable=True,
                       info={"name": "opposition",
                             "metric_paper_window": float(spec["opp_metric"][0])})]
    if state_map is None:
        fb_std = np.std(np.asarray(d0[0].q, float) @ spec["C_fb"].T, axis=0)
    else:
        fb_std = np.asarray(spec["fb_std"], float)
    policy = MLPPolicy(fb_std.size, 1, hidden=tuple(pc["hidden"]), bound=q_max,
                       activation=pc["activation"], seed=pc["seed"],
                       input_scale=np.maximum(fb_std, 1e-12),
                       last_layer_gain=pc["last_layer_gain"])
    if state_map is not None:
        policy = MappedPolicy(state_map, policy)
    stab = None
    # the stabilised training samples a grid over the loop's feedback features: with a
    # mapped law those are the whole ROM state (grid ** r points), so it is left out there
    # (the POD-ROM loops may have it alone: the paper's appendix applies it to them first)
    stab_on = bool(ad["stabilized"]) or (spec["prefix"] == "pod"
                                         and bool(cfg["pod"].get("stabilized", False)))
    if stab_on and state_map is None:
        stab = StabilizedTraining(gamma_crit=ad["gamma_crit"], lambda_rep=ad["lambda_rep"],
                                  tau=ad["tau"], grid=ad["grid"])
    model = copy.deepcopy(spec["model"])
    t0 = time.perf_counter()
    result = adaptive_loop(
        deploy, model, policy, rom_cost, init, feedback=spec["C_fb"],
        episodes=int(ad["episodes"]), mode=mode,
        open_loop_episodes=int(ad["open_loop_episodes"]),
        rom_epochs=(int(ad["rom_epochs"][0]), int(ad["rom_epochs"][1])),
        policy_steps=(int(ad["policy_steps"][0]), int(ad["policy_steps"][1])),
        rom_lr=float(ad["rom_lr"]), policy_lr=float(ad["policy_lr"]),
        stop_rel=float(ad["stop_rel"]), max_datasets=int(ad["max_datasets"]),
        rom_window=int(ad["rom_window"]) or None, policy_window=int(ad["policy_window"]) or None,
        stabilized=stab, store=RunStore(root / name, resume=resume), seed=int(ad["seed"]),
        progress=bool(cfg["run"]["progress"]),
        rom_validation=float(ad["validation"]) or None,
        rom_patience=int(ad["patience"]) or None,
        ensemble=int(ad["ensemble"]), disagreement_weight=float(ad["disagreement_weight"]),
        proximal_weight=float(ad["proximal_weight"]),
        # what deploy and rom_cost depend on but the loop cannot see: a change recomputes
        key_extra={"flow": case.to_dict(), "episode": dict(ep), "rom": dict(cfg["rom"]),
                   "q_max": q_max, "rom_every": rom_every, "cd0": cd0, "J_ref": J_ref,
                   "y_bar": y_bar_law.tolist(), "feedback_kind": fb_kind,
                   "C_perf": np.asarray(spec["C_perf"], float).tolist(),
                   "cost": str(ad["cost"]), "cost_t0": t_cost})
    wall = time.perf_counter() - t0
    # each episode's ROM on the CFD data of its own deployment (held out from its training)
    diag = heldout_diagnostics(result, spec["model"], rom_cost, spec["C_fb"],
                               [d0[0]], spec["C_perf"], n_init=len(init))
    episodes = []
    for rec, dg in zip(result.episodes, diag):
        cfd = None
        if side.has(f"episode{rec.index}"):
            cfd = side.load(f"episode{rec.index}")[0]
        episodes.append({"index": rec.index, "mode": rec.mode, "metric": float(rec.metric),
                         "stable": bool(rec.stable), "dangerous": bool(rec.dangerous),
                         "rom_loss": list(rec.rom_loss), "policy_loss": list(rec.policy_loss),
                         "datasets": list(rec.datasets), "info": dict(rec.info),
                         "wall_time": float(rec.wall_time), "cfd": cfd, "heldout": dg})
    flow_all = sum(float(e["cfd"]["t_full"][-1] + case.dt) for e in episodes
                   if e["cfd"] is not None and e["cfd"]["t_full"].size > 1)
    best = result.best
    # the learned law on a grid of the feedback plane spanned by the best closed loop
    surf = None
    best_cfd = side.load(f"episode{best.index}")[0] \
        if best is not None and side.has(f"episode{best.index}") else None
    if best_cfd is not None:
        y = np.asarray(best_cfd["feedback"], float) - y_bar_law
        lo, hi = y.min(axis=0), y.max(axis=0)
        pad = 0.1 * np.maximum(hi - lo, 1e-6)
        g1 = np.linspace(lo[0] - pad[0], hi[0] + pad[0], 41)
        g2 = np.linspace(lo[1] - pad[1], hi[1] + pad[1], 41)
        Y1, Y2 = np.meshgrid(g1, g2)
        with torch.no_grad():
            a = law(result.policy)(torch.as_tensor(np.stack([Y1.ravel(), Y2.ravel()], 1),
                                                   dtype=torch.float64)).numpy().reshape(Y1.shape)
        surf = {"Y1": Y1, "Y2": Y2, "A": a, "y": y, "a": np.asarray(best_cfd["q"], float),
                "t": np.asarray(best_cfd["t"], float)}
    return {"episodes": episodes, "best_index": -1 if best is None else int(best.index),
            "best_metric": float("inf") if best is None else float(best.metric),
            "wall_s": wall, "surface": surf, "policy": law(result.policy),
            "feedback": fb_kind, "y_bar": y_bar_law, "stabilized": stab is not None,
            "best_cfd": best_cfd, "flow_time": flow_all, "flow_time_run": flow_time["t"],
            "J_ref": J_ref, "deployments_run": int(flow_time["calls"])}


def pod_models(cfg: dict, R: Any, keys: Any, root: Path, unc: dict, opp: dict,
               opp_policy: Any, t_on: float, t_end: float, y_bar: np.ndarray,
               opp_metric: tuple[float, float, float], log: Any
               ) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """POD-ROM (paper 4.3): basis, OpInf, output maps, accuracy, the NODE for its loops.

    Parameters
    ----------
    cfg : dict
        Study configuration.
    R : StepRunner
        The study's step runner.
    keys : callable
        ``keys(*sections, extra=None) -> str``, a step's key from the configuration
        sections it depends on.
    root : Path
        Run directory.
    unc, opp : dict
        The uncontrolled and opposition CFD runs (with snapshots).
    opp_policy : torch.nn.Module
        The opposition law (closed-loop ROM training).
    t_on, t_end : float
        Switch-on and end of the ROM window (D/U).
    y_bar : ndarray, shape (2,)
        Uncontrolled mean of the feedback.
    opp_metric : tuple of float
        The opposition run's ``C_D / C_D0`` (paper window, controlled, sustained).
    log : callable
        Progress messages.

    Returns
    -------
    pod : dict
        ``basis_meta``, ``rom``, ``rom_meta``, ``res_perf``, ``res_fb``, ``accuracy``,
        ``adaptive`` (empty: the loops are filled in by the pipeline), ``energy_unc`` and,
        with ``pod.adaptive``, ``node``, ``node_meta``.
    spec : dict or None
        The ROM of the POD-ROM loops (see :func:`adaptive_run`), None without
        ``pod.adaptive``.
    """
    from flowctl.node import NODEStateSpace

    pc = cfg["pod"]
    h, t_start = cfg["rom"]["sample_dt"], cfg["rom"]["t_start"]
    k_pod = ("flow", "episode", "rom", "random", "ss_rom", "gain", "pod")

    def basis_step() -> tuple[dict, dict]:
        basis = sr.pod_rom(unc["snapshots"], opp["snapshots"], pc["r_a"], pc["r_c"])
        e_a = np.asarray(basis.pod_unc.energy if hasattr(basis.pod_unc, "energy") else [])
        return ({"mean": basis.mean, "modes": basis.modes, "energy_unc": e_a},
                {"r_a": basis.r_a, "r_c": basis.r_c, "n_dof": int(basis.modes.shape[0])})

    basis, basis_m = R.step("pod_basis", basis_step, key=keys(*k_pod))
    pod_q = PODState(basis["modes"], basis["mean"])
    unc_p, opp_p = pod_q.truncated(unc), pod_q.truncated(opp)
    # output maps: up and [u1 - u2, u3 - u4] (both minus the uncontrolled mean)
    Qr = np.concatenate([pod_q.coefficients(unc_p), pod_q.coefficients(opp_p)])
    up_mean = np.asarray(unc["up"], float).mean(axis=0)
    Yp = np.concatenate([np.asarray(unc_p["up"]), np.asarray(opp_p["up"])]) - up_mean
    Yf = np.concatenate([np.asarray(unc_p["feedback"]), np.asarray(opp_p["feedback"])]) - y_bar
    C_perf, res_perf = sr.output_map(Qr, Yp)
    C_fb, res_fb = sr.output_map(Qr, Yf)

    def opinf_pod() -> tuple[dict, dict]:
        trajs = []
        for r in (unc_p, opp_p):
            w = window(r, t_start, t_end)
            trajs.append((pod_q.coefficients(r)[w], np.asarray(r["q"], float)[w], h))
        return sr.opinf_selected(trajs, pc["reg_rel"], cfg, h)

    rom, rom_m = R.step("podrom_d0", opinf_pod, key=keys(*k_pod))
    d0 = [rom_trajectory(unc_p, pod_q.coefficients, t_start, t_end, t_on),
          rom_trajectory(opp_p, pod_q.coefficients, t_start, t_end, t_on, opp_policy)]
    lin = make_node(cfg["node"], rom["A"], rom["B"], rom["residual_rms"])
    acc = {}
    out: dict[str, Any] = {"basis_meta": basis_m, "rom": rom, "rom_meta": rom_m,
                           "res_perf": res_perf, "res_fb": res_fb, "adaptive": {},
                           "energy_unc": basis.get("energy_unc")}
    node = None
    if pc["adaptive"]:
        log("POD-ROM: NODE correction on D0")
        node_arr, node_m = R.step(
            "node_pod", node_step, cfg["node"], rom, d0, root / "data" / "node_pod.pt",
            bool(cfg["run"]["progress"]), key=keys(*k_pod, "node"))
        node = NODEStateSpace.load(node_m["path"])
        out.update(node=node_arr, node_meta=node_m)
    for nm, tr in (("uncontrolled", d0[0]), ("opposition", d0[1])):
        acc[nm] = {"linear": sr.rom_accuracy(lin, tr, C_perf), "t": tr.t}
        if node is not None:
            acc[nm]["node"] = sr.rom_accuracy(node, tr, C_perf)
        # the POD truncation itself: up reconstructed from the exact coefficients
        acc[nm]["projection"] = {"pred": np.asarray(tr.q) @ C_perf.T}
    acc["up_mean"] = up_mean
    out["accuracy"] = acc
    spec = None
    if pc["adaptive"] and node is not None:
        spec = {"name": "POD-ROM", "model": node, "state": pod_q, "C_fb": C_fb,
                "C_perf": C_perf, "d0": d0, "unc": unc, "prefix": "pod",
                "opp_metric": (opp_metric[0], np.nan, opp_metric[2]), "t_end": t_end}
    return out, spec
