"""The CFD-side reference, the steady-flow floor and the final evaluations of the cylinder study.

* :func:`cfd_reference`: the best law of the ROM-designed class found directly in the CFD,
  without a ROM. First the opposition gain ``a = K (u1 - u2)`` by a golden-section search
  over ``0 < |K| < reference.k_max`` (the sign of the ROM's opposition gain), then the
  linear law ``a = k1 y1 + k2 y2`` by Nelder-Mead from ``(K, 0)``; every evaluation is one
  CFD episode from the switch-on state, scored by its sustained drag. Its CFD time units
  are what the ROM-based loop must beat the law at.
* :func:`gain_search_task`: the flow's own optimum along a designed law's gain ray,
  ``Q = g pi(y)``, by a golden-section search of ``g`` in the CFD: how far the ROM's choice of
  the law's amplitude is from the flow's best for the same law shape, and what a few CFD
  runs add to a ROM design.
* :func:`base_flow_step`: the steady symmetric flow (selective frequency damping,
  :func:`flowctl.cases.cylinder.base_flow`), the physical floor of drag reduction.
* :func:`best_controllers` and :func:`final_evaluations`: each method's best controller is
  written to ``controllers/<method>.pt`` (:func:`~flowctl.cases.cylinder.save_controller`),
  loaded back (:func:`~flowctl.cases.cylinder.load_controller`) and run for
  ``episode.final_duration`` time units; the sustained drag of that long run is the figure
  the study ranks methods by.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from flowctl.cases.cylinder import study_flow as sf
from flowctl.cases.cylinder.controllers import (
    CylinderController,
    LinearFeedback,
    load_controller,
    save_controller,
)
from flowctl.runstore import RunStore, file_sha256
from flowctl.steps import StepRunner, Task, pickled

__all__ = ["golden_section", "cfd_reference", "reference_task", "gain_search_task",
           "base_flow_step", "base_flow_path", "best_controllers", "final_task", "final_tasks",
           "final_evaluations", "slug"]

_GOLD = (math.sqrt(5.0) - 1.0) / 2.0


@contextlib.contextmanager
def _one_torch_thread() -> Iterator[None]:
    """One torch thread inside (an executor task beside others on the same cores)."""
    import torch

    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n_threads)


def slug(name: str) -> str:
    """File-name form of a method name (``'SS-ROM open_loop'`` -> ``'ss-rom_open_loop'``).

    Parameters
    ----------
    name : str

    Returns
    -------
    str
    """
    keep = [c.lower() if c.isalnum() or c in "-_" else "_" for c in name.strip()]
    return "".join(keep).strip("_") or "method"


def golden_section(f: Any, lo: float, hi: float, n: int) -> tuple[float, float, list]:
    """Minimise a unimodal ``f`` on ``[lo, hi]`` with exactly ``n`` evaluations (golden section).

    Parameters
    ----------
    f : callable
        ``f(x) -> float`` (``inf`` allowed: a diverged run).
    lo, hi : float
        The interval, ``lo < hi``.
    n : int
        Number of evaluations, ``>= 1`` (the first two at the golden points).

    Returns
    -------
    x_best, f_best : float
        The best point evaluated and its value.
    history : list of (x, f(x))
        Every evaluation in order.
    """
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise ValueError(f"the interval must satisfy lo < hi, got [{lo}, {hi}]")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    hist: list[tuple[float, float]] = []

    def ev(x: float) -> float:
        v = float(f(x))
        hist.append((float(x), v))
        return v

    a, b = float(lo), float(hi)
    c, d = b - _GOLD * (b - a), a + _GOLD * (b - a)
    fc = ev(c)
    if n >= 2:
        fd = ev(d)
        for _ in range(n - 2):
            if fc <= fd:   # the minimum lies in [a, d]
                b, d, fd = d, c, fc
                c = b - _GOLD * (b - a)
                fc = ev(c)
            else:
                a, c, fc = c, d, fd
                d = a + _GOLD * (b - a)
                fd = ev(d)
    x_best, f_best = min(hist, key=lambda p: (p[1], p[0]))
    return x_best, f_best, hist


def _episode_key(cfg: dict, gains: Any, y_bar: np.ndarray) -> str:
    return sf.section_key(cfg, "flow", "episode",
                          extra={"law": "linear", "k": [float(g) for g in gains],
                                 "y_bar": [float(v) for v in y_bar]})


def reference_task(case: Any, cfg: dict[str, Any], root: Path, resume: bool, cd0: float,
                   y_bar: np.ndarray, state_on: Path, rom_every: int, K_rom: float,
                   up_ref: tuple[Any, float, float] | None = None) -> tuple[dict, dict]:
    """:func:`cfd_reference` as an executor task (one torch thread), its result as a step.

    Its CFD evaluations are steps of the run directory's store, written by the task (the
    run directory must be shared on a cluster, as for the adaptive loops' episodes).

    Parameters
    ----------
    case : CylinderConfig
    cfg : dict
        Study configuration.
    root : Path
        Run directory.
    resume : bool
        Reuse stored evaluations.
    cd0 : float
        Uncontrolled mean drag.
    y_bar : ndarray, shape (2,)
        Feedback offset (the uncontrolled mean).
    state_on : Path
        The switch-on state's file.
    rom_every : int
        Solver steps per ROM sample.
    K_rom : float
        The ROM-designed opposition gain.
    up_ref : tuple, optional
        ``(up_mean (2,), J0, t_end)``: the uncontrolled mean of up1, up2, the uncontrolled
        wake cost over ``t_on < t < t_end`` and ``t_end`` (the ROM window's end); with it
        every evaluation also reports its wake cost over the same window relative to J0
        (:func:`flowctl.cases.cylinder.study_flow.cfd_wake_cost`).

    Returns
    -------
    arrays : dict
        The result of :func:`cfd_reference` (:func:`flowctl.steps.pickled`).
    meta : dict
        ``flow_time`` (all evaluations), ``flow_time_computed`` (those run now),
        ``substeps_computed``, ``substeps_reused`` (their step names).
    """
    store = RunStore(root, resume=resume)
    progress = bool(cfg["run"]["progress"])

    def log(msg: str) -> None:
        if progress:
            print(f"[cylinder study] {msg}", flush=True)

    # the evaluations run one after another here (each depends on the last)
    with _one_torch_thread(), StepRunner(store, "", restore_nonfinite=True) as R:
        ctx = {"case": case, "runner": R, "cfg": cfg, "cd0": cd0, "y_bar": y_bar,
               "state_on": state_on, "rom_every": rom_every, "log": log, "up_ref": up_ref}
        ref = cfd_reference(ctx, K_rom=K_rom)
        new = R.flow_time_new
    return pickled(ref), {"flow_time": ref["flow_time"], "flow_time_computed": float(new),
                          "substeps_computed": list(store.computed),
                          "substeps_reused": list(store.reused)}


def cfd_reference(ctx: dict[str, Any], *, K_rom: float) -> dict[str, Any]:
    """Search the opposition gain and the linear law directly in the CFD (module docstring).

    Parameters
    ----------
    ctx : dict
        ``case``, ``runner`` (a StepRunner: every evaluation is a step of it), ``cfg``,
        ``cd0``, ``y_bar`` (feedback offset, shape (2,)), ``state_on`` (the switch-on
        state's file), ``rom_every``, ``log``, optionally ``up_ref`` (see
        :func:`reference_task`).
    K_rom : float
        The opposition gain designed on the ROM (its sign fixes the searched side).

    Returns
    -------
    dict
        ``evaluations`` (list of dicts: ``k1``, ``k2``, ``stage``, the metrics of
        :func:`flowctl.cases.cylinder.study_flow.episode_metrics`, ``flow_time``),
        ``gain`` (best opposition gain and its metrics), ``linear`` (best ``(k1, k2)`` and
        its metrics), ``n_cfd`` (distinct CFD runs), ``flow_time`` (their CFD time units);
        with ``up_ref`` each evaluation's ``wake_cost_ratio`` and ``cost_alignment`` (the
        Spearman rank correlation over the evaluations between the sustained drag
        reduction and the wake cost's reduction: 1 when the ROMs' objective ranks these
        laws exactly as the sustained drag does; NaN with fewer than three).
    """
    from scipy.optimize import minimize

    case, R, cfg = ctx["case"], ctx["runner"], ctx["cfg"]
    ep, rc = cfg["episode"], cfg["reference"]
    y_bar = np.asarray(ctx["y_bar"], float)
    cd0 = float(ctx["cd0"])
    sign = 1.0 if K_rom >= 0 else -1.0
    seen: dict[tuple[float, float], dict[str, Any]] = {}
    order: list[dict[str, Any]] = []

    def evaluate(k1: float, k2: float, stage: str) -> float:
        k = (round(float(k1), 12), round(float(k2), 12))
        if k in seen:
            return seen[k]["sustained"]
        key = _episode_key(cfg, k, y_bar)
        name = "cfdref_" + hashlib.sha256(key.encode()).hexdigest()[:12]
        law = sf.FeedbackWrapper(LinearFeedback(list(k), case.q_max), y_bar)
        arr, meta = R.step(name, lambda: sf.run_episode(
            case, ep["duration"], t_on=ep["t_on"], rom_every=ctx["rom_every"], controller=law,
            state=ctx["state_on"], t_state=ep["t_on"], label=f"CFD reference k = {k}"),
            key=key)
        m = sf.episode_metrics(np.asarray(arr["t_full"], float),
                               np.asarray(arr["cd_full"], float), cd0, ep)
        row = {"k1": k[0], "k2": k[1], "stage": stage, **m,
               "flow_time": float(meta.get("flow_time", 0.0)),
               "diverged": meta.get("diverged")}
        up_ref = ctx.get("up_ref")
        if up_ref is not None:
            up_mean, J0, t_end = up_ref
            row["wake_cost_ratio"] = sf.cfd_wake_cost(arr, up_mean, ep["t_on"], t_end) / J0
        seen[k] = row
        order.append(row)
        ctx["log"](f"  CFD reference {stage} k = ({k[0]:.4g}, {k[1]:.4g}): sustained "
                   f"C_D/C_D0 = {m['sustained']:.4f}")
        return m["sustained"]

    k_max = float(rc["k_max"])
    x_g, _, _ = golden_section(lambda x: evaluate(sign * x, 0.0, "gain"), 0.0, k_max,
                               int(rc["n_gain"]))
    K_cfd = sign * x_g
    if int(rc["n_linear"]) > 0:
        d = 0.25 * max(abs(K_cfd), 0.05 * k_max)
        simplex = np.array([[K_cfd, 0.0], [K_cfd + sign * d, 0.0], [K_cfd, d]])
        budget = {"left": int(rc["n_linear"])}

        def f2(x: np.ndarray) -> float:
            k = (round(float(x[0]), 12), round(float(x[1]), 12))
            if k not in seen:
                if budget["left"] <= 0:
                    return math.inf   # the budget is spent: no more CFD runs
                budget["left"] -= 1
            v = evaluate(x[0], x[1], "linear")
            return v if np.isfinite(v) else 1e6

        minimize(f2, simplex[0], method="Nelder-Mead",
                 options={"initial_simplex": simplex, "maxfev": 3 * int(rc["n_linear"]) + 3,
                          "xatol": 1e-4, "fatol": 1e-5})
    finite = [r for r in order if np.isfinite(r["sustained"])]
    gain_rows = [r for r in finite if r["stage"] == "gain"]
    best_gain = min(gain_rows, key=lambda r: r["sustained"]) if gain_rows else None
    best_lin = min(finite, key=lambda r: r["sustained"]) if finite else None
    align = float("nan")
    pairs = [(r["sustained"], r["wake_cost_ratio"]) for r in finite
             if np.isfinite(r.get("wake_cost_ratio", np.nan))]
    if len(pairs) >= 3:
        from scipy.stats import spearmanr

        sus, wc = np.array(pairs).T
        align = float(spearmanr(1.0 - sus, 1.0 - wc)[0])
    return {"evaluations": order, "gain": best_gain, "linear": best_lin,
            "cost_alignment": align,
            "n_cfd": len(order), "flow_time": float(sum(r["flow_time"] for r in order)),
            "flow_time_gain": float(sum(r["flow_time"] for r in order if r["stage"] == "gain")),
            "k_max": k_max}


def gain_search_task(case: Any, cfg: dict[str, Any], root: Path, resume: bool, cd0: float,
                     state_on: Path, rom_every: int, name: str, run: dict[str, Any]
                     ) -> tuple[dict, dict]:
    """The flow's optimum along the gain ray of a loop's best law, as an executor task.

    The law ``Q = clip(g pi(y - y_bar), -q_max, q_max)`` with the loop's best policy ``pi``
    is run in the CFD (one episode from the switch-on state per ``g``, scored by its
    sustained drag) at the ``adaptive.gain_search`` points of a golden-section search over
    ``adaptive.gain_range``; ``g = 1`` (the loop's own deployment) is known and competes.
    The runs are steps of the store ``gain_search_<loop>`` of the run directory.

    Parameters
    ----------
    case : CylinderConfig
    cfg : dict
        Study configuration.
    root : Path
        Run directory.
    resume : bool
        Reuse stored evaluations.
    cd0 : float
        Uncontrolled mean drag.
    state_on : Path
        The switch-on state's file.
    rom_every : int
        Solver steps per ROM sample.
    name : str
        The loop's method name (e.g. ``'SS-ROM open_loop'``).
    run : dict
        The loop's result (:func:`flowctl.cases.cylinder.study_loops.adaptive_run`):
        ``policy``, ``y_bar``, ``feedback``, ``best_metric``, ``best_index``.

    Returns
    -------
    arrays : dict
        Pickled ``evaluations`` (list of dicts: ``scale``, the metrics of
        :func:`flowctl.cases.cylinder.study_flow.episode_metrics`, ``flow_time``), ``scale``
        (the best ``g``, 1.0 when no searched point beats the loop's own), ``sustained``
        (its sustained ``C_D / C_D0``), ``flow_time`` (CFD time units of the search).
    meta : dict
        ``flow_time``, ``flow_time_computed``, ``n_cfd``.
    """
    import copy

    ep, ad = cfg["episode"], cfg["adaptive"]
    fb = str(run.get("feedback", "diff"))
    ccfg = case.replace(feedback=fb)
    law = CylinderController(run["policy"], np.asarray(run["y_bar"], float), feedback=fb,
                             q_max=case.q_max, method=name)
    ckey = _controller_key(law)
    store = RunStore(root / f"gain_search_{slug(name)}", resume=resume)
    rows: list[dict[str, Any]] = []
    with _one_torch_thread(), StepRunner(store, "", restore_nonfinite=True) as R:
        def evaluate(g: float) -> float:
            g = round(float(g), 12)
            lg = copy.copy(law)
            lg.action_scale = g
            key = sf.section_key(cfg, "flow", "episode",
                                 extra={"controller": ckey, "scale": g})
            arr, meta = R.step(f"scale_{g:.6f}", lambda: sf.run_episode(
                ccfg, ep["duration"], t_on=ep["t_on"], rom_every=rom_every,
                controller=lg, state=state_on, t_state=ep["t_on"],
                label=f"{name} x {g:.4g}"), key=key)
            m = sf.episode_metrics(np.asarray(arr["t_full"], float),
                                   np.asarray(arr["cd_full"], float), float(cd0), ep)
            rows.append({"scale": g, **m, "flow_time": float(meta.get("flow_time", 0.0)),
                         "diverged": meta.get("diverged")})
            return m["sustained"]

        lo, hi = (float(v) for v in ad["gain_range"])
        golden_section(evaluate, lo, hi, int(ad["gain_search"]))
        new = R.flow_time_new
    best = min(rows, key=lambda r: (r["sustained"], abs(r["scale"] - 1.0)))
    scale, sus = best["scale"], best["sustained"]
    if not sus < float(run["best_metric"]):
        scale, sus = 1.0, float(run["best_metric"])
    flow = float(sum(r["flow_time"] for r in rows))
    return (pickled({"evaluations": rows, "scale": float(scale), "sustained": float(sus),
                     "flow_time": flow}),
            {"flow_time": flow, "flow_time_computed": float(new), "n_cfd": len(rows)})


def base_flow_step(case: Any) -> tuple[dict, dict]:
    """The steady symmetric base flow's drag (cached on disk by the case), as a RunStore step.

    Parameters
    ----------
    case : CylinderConfig

    Returns
    -------
    arrays : dict
        Empty.
    meta : dict
        ``cd``, ``cl``, ``converged``, ``residual``, ``sfd_time`` (time units of the
        selective-frequency-damping integration), ``file`` and ``sha256`` (the cached base
        flow's file name and the hex SHA-256 of its bytes; None if no file was written).
    """
    from flowctl.cases.cylinder.flow import base_flow

    bf = base_flow(case)
    path = base_flow_path(case)
    return {}, {"cd": float(bf.cd), "cl": float(bf.cl), "converged": bool(bf.converged),
                "residual": float(bf.residual), "sfd_time": float(bf.time),
                "file": path.name, "sha256": file_sha256(path) if path.is_file() else None}


def base_flow_path(case: Any) -> Path:
    """The case-cache file of the steady base flow of ``case``.

    :func:`flowctl.cases.cylinder.flow.base_flow` names its cache file by the flow hash
    with the selective-frequency-damping keys; the same name is built here so that the
    study can say which base flow its floor rests on.

    Parameters
    ----------
    case : CylinderConfig

    Returns
    -------
    pathlib.Path
        ``case.cache_path() / 'cylinder_base_<hash>.npz'``.
    """
    key = case.flow_hash("sfd_chi", "sfd_delta", "sfd_tol", "sfd_max_time")
    return case.cache_path() / f"cylinder_base_{key}.npz"


def best_controllers(res: dict[str, Any], K: float, q_max: float) -> dict[str, dict[str, Any]]:
    """Each method's best controller and the CFD time units its design used.

    Parameters
    ----------
    res : dict
        Results of the study pipeline so far.
    K : float
        The ROM-designed opposition gain.
    q_max : float
        Jet bound.

    Returns
    -------
    dict
        Method name -> ``policy`` (torch module or controller file), ``y_bar``,
        ``feedback``, ``action_scale``, ``design_flow_time`` (CFD time units of the
        method's design and training runs), ``deploy`` (the CFD run of the same law during
        the design, for the reproduction check, or None), ``note``.
    """
    from flowctl.cases.cylinder.study_rom import ClippedGain

    y_bar = np.asarray(res["y_bar"], float)
    t_unc = float(res["unc_meta"]["flow_time"])
    t_rom = t_unc + float(res["random_meta"]["flow_time"]) + float(res["opp_meta"]["flow_time"])
    out: dict[str, dict[str, Any]] = {
        "opposition (ROM)": {"policy": ClippedGain(K, q_max), "y_bar": y_bar,
                             "feedback": "diff", "action_scale": 1.0,
                             "design_flow_time": t_rom, "deploy": res["opp"],
                             "note": f"K = {K:.4g}"}}
    ref = res.get("reference")
    if ref and ref.get("gain") is not None:
        g, lin = ref["gain"], ref["linear"]
        out["opposition (CFD search)"] = {
            "policy": LinearFeedback([g["k1"], 0.0], q_max), "y_bar": y_bar, "feedback": "diff",
            "action_scale": 1.0, "design_flow_time": t_unc + ref["flow_time_gain"],
            "deploy": None, "note": f"K = {g['k1']:.4g}"}
        out["linear law (CFD search)"] = {
            "policy": LinearFeedback([lin["k1"], lin["k2"]], q_max), "y_bar": y_bar,
            "feedback": "diff", "action_scale": 1.0, "design_flow_time": t_unc + ref["flow_time"],
            "deploy": None, "note": f"k = ({lin['k1']:.4g}, {lin['k2']:.4g})"}
    loops = dict(res.get("adaptive", {}))
    if res.get("pod"):
        loops.update(res["pod"].get("adaptive", {}))
    for name, run in loops.items():
        if run.get("policy") is None or run["best_index"] < 0:
            continue
        d0 = t_unc + float(res["opp_meta"]["flow_time"]) + float(res["random_meta"]["flow_time"])
        out[name] = {"policy": run["policy"],
                     "y_bar": np.asarray(run.get("y_bar", y_bar), float),
                     "feedback": run.get("feedback", "diff"),
                     "action_scale": 1.0, "design_flow_time": d0 + float(run["flow_time"]),
                     "deploy": run.get("best_cfd"), "note": f"episode {run['best_index']}"}
        gs = run.get("gain_search")
        if gs is not None:
            out[f"{name} + CFD gain"] = {
                "policy": run["policy"], "y_bar": np.asarray(run.get("y_bar", y_bar), float),
                "feedback": run.get("feedback", "diff"), "action_scale": float(gs["scale"]),
                "design_flow_time": d0 + float(run["flow_time"]) + float(gs["flow_time"]),
                "deploy": None,
                "note": f"episode {run['best_index']}, g = {gs['scale']:.4g}"}
    drl = res.get("drl") or {}
    for alg in ("td3", "sac"):
        d = drl.get(alg)
        if d and d.get("controller") and Path(d["controller"]).exists():
            dur = float(drl["settings"]["episode_duration"])
            out[alg.upper()] = {"policy": Path(d["controller"]), "y_bar": None,
                                "feedback": "raw", "action_scale": q_max,
                                "design_flow_time": dur * (len(d["returns"]) + 1),
                                "deploy": None, "note": f"episode {d['best_episode']}"}
    return out


def _controller_key(c: Any) -> str:
    h = hashlib.sha256()
    for name, v in sorted(c.net.state_dict().items()):
        h.update(name.encode())
        h.update(np.ascontiguousarray(v.detach().cpu().numpy()).tobytes())
    h.update(np.asarray(c.y_bar, float).tobytes())
    h.update(f"{c.feedback}|{c.q_max!r}|{c.action_scale!r}".encode())
    return h.hexdigest()


def final_task(ccfg: Any, controller: Path, duration: float, t_on: float, rom_every: int,
               state_on: Path, label: str, save_state: Path) -> tuple[dict, dict]:
    """One final evaluation as an executor task: the saved controller reloaded, one CFD run.

    Parameters
    ----------
    ccfg : CylinderConfig
        The case with the controller's feedback.
    controller : Path
        The saved controller (:func:`~flowctl.cases.cylinder.save_controller`).
    duration : float
        ``episode.final_duration`` (D/U).
    t_on : float
        Switch-on; the run starts from the switch-on state there.
    rom_every : int
        Solver steps per ROM sample.
    state_on : Path
        The switch-on state's file.
    label : str
        Progress label.
    save_state : Path
        Where the final flow state is written (for a picture).

    Returns
    -------
    arrays, meta : dict
        :func:`flowctl.cases.cylinder.study_flow.run_episode`.
    """
    with _one_torch_thread():
        return sf.run_episode(ccfg, duration, t_on=t_on, rom_every=rom_every,
                              controller=load_controller(controller), state=state_on,
                              t_state=t_on, label=label, save_state=save_state)


def final_tasks(case: Any, cfg: dict[str, Any], root: Path, state_on: Path, rom_every: int,
                methods: dict[str, dict[str, Any]]) -> list[Task]:
    """Save each method's best controller; the final evaluations as :class:`Task` s.

    Parameters
    ----------
    case : CylinderConfig
    cfg : dict
        Study configuration.
    root : Path
        Run directory (controllers go to ``controllers/<method>.pt``).
    state_on : Path
        The switch-on state's file.
    rom_every : int
        Solver steps per ROM sample.
    methods : dict
        From :func:`best_controllers`.

    Returns
    -------
    list of Task
        One per method, named ``final_<method>``, keyed by the flow, the episode and the
        controller's parameters.
    """
    ep = cfg["episode"]
    tasks = []
    for name, m in methods.items():
        path = root / "controllers" / f"{slug(name)}.pt"
        if isinstance(m["policy"], Path):
            c = load_controller(m["policy"])
            save_controller(path, c, q_max=c.q_max, method=name)
        else:
            save_controller(path, m["policy"], y_bar=m["y_bar"], q_max=case.q_max,
                            feedback=m["feedback"], action_scale=m["action_scale"],
                            method=name, config=case.replace(feedback=m["feedback"]),
                            info={"note": m["note"]})
        c = load_controller(path)
        key = sf.section_key(cfg, "flow", "episode", extra={"controller": _controller_key(c)})
        tasks.append(Task(f"final_{slug(name)}", final_task,
                          (case.replace(feedback=c.feedback), path, ep["final_duration"],
                           ep["t_on"], rom_every, state_on, f"final {name}",
                           root / "data" / f"final_state_{slug(name)}.npz"), key=key))
    return tasks


def final_evaluations(cfg: dict[str, Any], root: Path, cd0: float,
                      methods: dict[str, dict[str, Any]],
                      runs: dict[str, tuple[dict, dict]]) -> dict[str, dict[str, Any]]:
    """The final evaluations' figures from their runs (:func:`final_tasks`).

    Parameters
    ----------
    cfg : dict
        Study configuration.
    root : Path
        Run directory.
    cd0 : float
        Uncontrolled mean drag.
    methods : dict
        From :func:`best_controllers`.
    runs : dict
        The final runs by step name, ``final_<method>``.

    Returns
    -------
    dict
        Method name -> ``controller`` (path relative to the run directory), the final
        metrics (:func:`~flowctl.cases.cylinder.study_flow.episode_metrics` with
        ``final=True``), ``flow_time`` (of the final run), ``design_flow_time``,
        ``reproduction_max_abs`` (max ``|C_D|`` difference to the design-time run of the
        same law over their common time, or None), ``t``/``cd`` (the drag history), ``note``,
        ``diverged``, ``state`` (final state file for a picture).
    """
    ep = cfg["episode"]
    out: dict[str, dict[str, Any]] = {}
    for name, m in methods.items():
        rel = Path("controllers") / f"{slug(name)}.pt"
        state_path = root / "data" / f"final_state_{slug(name)}.npz"
        arr, meta = runs[f"final_{slug(name)}"]
        t, cd = np.asarray(arr["t_full"], float), np.asarray(arr["cd_full"], float)
        met = sf.episode_metrics(t, cd, float(cd0), ep, final=True)
        repro = None
        dep = m.get("deploy")
        if dep is not None and np.all(np.isfinite(cd)):
            td, cdd = np.asarray(dep["t_full"], float), np.asarray(dep["cd_full"], float)
            # the same law from the same state at the switch-on: the drag must agree
            common = (td >= ep["t_on"] + 1e-9) & (td <= min(t[-1], td[-1]))
            idx = np.searchsorted(t, td[common] - 1e-9)
            ok = (idx < t.size)
            if np.any(ok):
                repro = float(np.max(np.abs(cd[idx[ok]] - cdd[common][ok])))
        out[name] = {"controller": str(rel), **met, "flow_time": float(meta.get("flow_time", 0)),
                     "design_flow_time": float(m["design_flow_time"]),
                     "reproduction_max_abs": repro, "t": t, "cd": cd, "note": m["note"],
                     "diverged": meta.get("diverged"),
                     "state": str(state_path) if state_path.exists() else None,
                     "q_last": float(np.asarray(arr.get("q_full", [0.0]))[-1])}
    return out
