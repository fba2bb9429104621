"""The steps of the cylinder study (:mod:`flowctl.cases.cylinder.study`): CFD, SS-ROM, gain.

:func:`pipeline` runs the study's steps on the study framework's
:class:`flowctl.steps.StepRunner` (each step keyed by the configuration sections it depends
on, :func:`flowctl.cases.cylinder.study_flow.section_key`) and returns the
:class:`~flowctl.cases.cylinder.study_report.CylinderResults` the report is written from.
Independent work runs as executor tasks (:meth:`~flowctl.steps.StepRunner.batch`): the
uncontrolled and random-input episodes; the opposition gain's two CFD checks; then, in one
batch, the CFD-side reference search, the adaptive loops of every mode on the SS-ROM and the
POD-ROM, each DRL algorithm and the steady base flow; and the final evaluations.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from flowctl.cases._study import StudyContext
from flowctl.cases.cylinder import study_architectures as sa
from flowctl.cases.cylinder import study_flow as sf
from flowctl.cases.cylinder import study_loops as sl
from flowctl.cases.cylinder import study_pressure as spr
from flowctl.cases.cylinder import study_reference as srf
from flowctl.cases.cylinder import study_rom as sr
from flowctl.cases.cylinder.study_report import CylinderResults
from flowctl.runstore import RunStore
from flowctl.steps import Task, pickled, unpickled

__all__ = ["drl_task", "pipeline"]


# ----------------------------------------------------------------------------- pipeline
def drl_task(case: Any, algorithm: str, episodes: int, reward: str, episode_duration: float,
             seed: int, store_dir: Path, resume: bool, progress: bool, controllers_dir: Path
             ) -> tuple[dict, dict]:
    """One DRL algorithm's training (:func:`~flowctl.cases.cylinder.study_drl.run_drl_comparison`)
    as an executor task.

    Parameters
    ----------
    case : CylinderConfig
    algorithm : {'td3', 'sac'}
    episodes : int
        Training episodes.
    reward : {'performance', 'sensors'}
    episode_duration : float
        Episode length (D/U).
    seed : int
        Seed of the agent and the environment.
    store_dir : Path
        The comparison's store (checkpoints after every episode).
    resume : bool
        Reuse stored episodes.
    progress : bool
        Progress bar.
    controllers_dir : Path
        Where the best policy is saved.

    Returns
    -------
    arrays : dict
        The comparison's result for this algorithm (:func:`flowctl.steps.pickled`).
    meta : dict
        Empty (the runner adds the wall time; the DRL episodes are not counted as the
        study's CFD time).
    """
    import torch

    from flowctl.cases.cylinder.study_drl import run_drl_comparison

    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        out = run_drl_comparison(
            case, algorithms=[algorithm], episodes=episodes, reward=reward,
            episode_duration=episode_duration, seed=seed,
            store=RunStore(store_dir, resume=resume), progress=progress,
            controllers_dir=controllers_dir)
    finally:
        torch.set_num_threads(n_threads)
    return pickled(out), {}


def _merge_drl(parts: list[dict[str, Any]], algorithms: list[str]) -> dict[str, Any]:
    """One comparison's result from the per-algorithm ones (shared reference episode)."""
    out = {k: v for k, v in parts[0].items() if k not in algorithms}
    out["settings"] = dict(parts[0]["settings"], algorithms=list(algorithms),
                           agent_kwargs={k: v for p in parts
                                         for k, v in p["settings"]["agent_kwargs"].items()})
    for alg, part in zip(algorithms, parts):
        out[alg] = part[alg]
    return out


def pipeline(ctx: StudyContext) -> CylinderResults:
    """Run every step of the study (see :mod:`flowctl.cases.cylinder.study`).

    Parameters
    ----------
    ctx : StudyContext
        Configuration, the validated case (``ctx.case``), run directory and step runner.

    Returns
    -------
    CylinderResults
        The results the report is written from.
    """
    from flowctl.node import NODEStateSpace

    cfg, case, R, root, resume = ctx.cfg, ctx.case, ctx.runner, ctx.root, ctx.resume

    def key(*sections: str, extra: Any = None) -> str:
        return sf.section_key(cfg, *sections, extra=extra)

    ep = cfg["episode"]
    dur, t_on = ep["duration"], ep["t_on"]
    h = cfg["rom"]["sample_dt"]
    rom_every = int(round(h / case.dt))
    t_start = cfg["rom"]["t_start"]
    # the ROM trajectories (and the ROM cost) end at t_end; the episode runs on for the
    # sustained drag
    t_end = float(cfg["rom"]["t_end"] or dur)
    progress = bool(cfg["run"]["progress"])
    q_max = float(case.q_max)
    pod_on = bool(cfg["pod"]["enabled"])
    res: dict[str, Any] = {"case": case.to_dict(), "rom_dt": h}

    def log(msg: str) -> None:
        if progress:
            print(f"[cylinder study] {msg}", flush=True)

    # ---- 0. developed state (cached on disk by the case)
    dev = sf.ensure_developed(case, startup_max_time=cfg["flow"]["startup_max_time"],
                              progress=progress)
    res["developed"] = dev
    k_flow = ("flow", "episode", "rom")

    # ---- 1. uncontrolled and random-input episodes, the state at the switch-on (the
    # evaluations that need no ROM data start there), as executor tasks
    log("CFD: uncontrolled and random-input episodes")
    on_path = root / "data" / "state_switch_on.npz"
    # the random-input episode feeds only the first ROM: it ends with the ROM window
    n_steps = int(round(t_end / case.dt))
    rnd = cfg["random"]
    b1 = R.batch([
        Task("cfd_uncontrolled", sf.run_episode, (case, dur),
             {"t_on": t_on, "rom_every": rom_every, "snapshots": pod_on,
              "label": "uncontrolled"}, key=key(*k_flow, extra=pod_on)),
        Task("cfd_switch_on_state", _switch_on_step, (case, t_on, on_path), files=(on_path,),
             key=key("flow", "episode")),
        Task("cfd_random", sf.run_episode, (case, t_end),
             {"t_on": t_on, "rom_every": rom_every, "label": "random",
              "inputs": sf.random_inputs(n_steps, case.dt, t_on,
                                         amplitude=rnd["amplitude_rel"] * q_max,
                                         hold=rnd["hold"], seed=rnd["seed"])},
             key=key(*k_flow, "random"))], "CFD episodes")
    unc, unc_m = b1["cfd_uncontrolled"]
    if unc_m.get("diverged"):
        raise RuntimeError(f"the uncontrolled episode diverged: {unc_m['diverged']}")
    cd0 = float(np.mean(unc["cd_full"]))
    res["state_on"] = str(on_path)
    ran, ran_m = b1["cfd_random"]
    if ran_m.get("diverged"):
        raise RuntimeError(f"the random-input episode diverged: {ran_m['diverged']}")
    res.update(cd0=cd0, unc=unc, unc_meta=unc_m, random=ran, random_meta=ran_m)
    res["cd0_metric_window"] = sf.mean_cd(unc["t_full"], unc["cd_full"], ep["metric_t0"],
                                          ep["metric_t1"])

    # ---- 2. SS-ROM layout, mean and the first linear ROM (uncontrolled + random)
    lay = sr.ss_layout(cfg["ss_rom"]["components"])
    xbar = sr.ss_state(unc, lay).mean(axis=0)
    y_bar = lay["C_fb"] @ xbar
    ss_q = sl.SSState(lay, xbar)

    def opinf_step(runs: list[dict], regs: list[float], state: Callable) -> tuple[dict, dict]:
        ws = [sl.window(r, t_start, t_end) for r in runs]
        trajs = [(state(r)[w], np.asarray(r["q"], float)[w], h) for r, w in zip(runs, ws)]
        return sr.opinf_selected(trajs, regs, cfg, h)

    k_ss = (*k_flow, "random", "ss_rom")
    log("SS-ROM: OpInf on uncontrolled + random")
    rom0, rom0_m = R.step("ssrom_random", opinf_step, [unc, ran], cfg["ss_rom"]["reg_rel"],
                          ss_q, key=key(*k_ss))
    res.update(layout=lay, rom0=rom0, rom0_meta=rom0_m, y_bar=y_bar)

    # ---- 3. opposition controller on the linear ROM
    g = cfg["gain"]
    mags = np.geomspace(g["k_min"], g["k_max"], g["n"])
    gains = np.concatenate([-mags[::-1], [0.0], mags])
    # the ROM predicts each closed loop from the CFD's state at the switch-on over the
    # controlled window (a rollout from t_start would add the linear ROM's own drift of the
    # uncontrolled limit cycle, which is not what a gain changes)
    q_unc = ss_q(unc)
    win = sl.window(unc, t_on, t_end)
    q0 = q_unc[win][0]
    n_rom = int(win.sum())
    i_on = 0

    def design(A: np.ndarray, B: np.ndarray) -> tuple[dict, dict]:
        sw = sr.gain_sweep(A, B, lay["C_p"], gains, q0, h, n_rom, i_on, lay["C_perf"])
        J = np.where(np.isfinite(sw["J"]), sw["J"], np.inf)
        J0 = float(J[gains.size // 2])
        # the sign that lowers the wake cost is the opposition side; the bound is the gain on
        # that side where the loop becomes less damped than without control
        i_best = int(np.argmin(J))
        k_best = float(gains[i_best])
        sign = 1.0 if k_best >= 0 else -1.0
        level = max(g["tol"], float(sw["abscissa"][gains.size // 2]))
        side = (np.sign(gains) == sign) & (np.abs(gains) > abs(k_best))
        beyond = gains[side & (sw["abscissa"] > level)]
        bound, criterion = float("nan"), "none"
        if k_best != 0.0 and sr.spectral_abscissa(A, B, lay["C_p"], k_best) < level \
                and beyond.size:
            k_far = float(beyond[np.argmin(np.abs(beyond))])
            bound = sr.stability_bound(A, B, lay["C_p"], k_best, k_far, tol=g["tol"])
            criterion = "eigenvalues"
        elif k_best != 0.0:
            # the ROM is never more damped than without control (a linear fit of a growing
            # or saturated oscillation can be unstable itself): the bound is then the gain at
            # which the predicted wake cost exceeds the uncontrolled one
            worse = gains[side & ~(J <= J0)]
            if worse.size:
                lo, hi = float(k_best), float(worse[np.argmin(np.abs(worse))])

                def cost(k: float) -> float:
                    v = sr.gain_sweep(A, B, lay["C_p"], np.array([k]), q0, h, n_rom, i_on,
                                      lay["C_perf"])["J"][0]
                    return float(v) if np.isfinite(v) else np.inf

                for _ in range(40):
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if cost(mid) <= J0 else (lo, mid)
                bound, criterion = 0.5 * (lo + hi), "wake cost above the uncontrolled"
        if np.isfinite(bound):
            k_choice = g["margin"] * bound
            k_over = g["over"] * bound
        else:
            k_choice, k_over = k_best, 2.0 * k_best
        # the chosen gain never beyond the best of the sweep by cost when that is smaller
        ok = (np.sign(gains) == sign) & (np.abs(gains) <= abs(k_choice))
        J_choice = float(sr.gain_sweep(A, B, lay["C_p"], np.array([k_choice]), q0, h, n_rom,
                                       i_on, lay["C_perf"])["J"][0])
        picks = np.array([0.0, 0.5 * k_choice, 0.75 * k_choice, k_choice, k_over])
        pk = sr.gain_sweep(A, B, lay["C_p"], picks, q0, h, n_rom, i_on, lay["C_perf"])
        return ({"gains": gains, "abscissa": sw["abscissa"], "J": sw["J"], "up": sw["up"],
                 "pick_gains": picks, "pick_up": pk["up"], "pick_J": pk["J"]},
                {"K_best_sweep": k_best, "K_bound": bound, "K": float(k_choice),
                 "K_over": float(k_over), "J0": J0, "J_K": J_choice,
                 "J_best_sweep": float(J[i_best]), "level": level,
                 "bound_criterion": criterion,
                 "n_stable_side": int(ok.sum())})

    sweep, sweep_m = R.step("gain_sweep", design, rom0["A"], rom0["B"],
                            key=key(*k_ss, "gain"))

    def robust_step() -> tuple[dict, dict]:
        # the same design on ROMs fitted to shifted and trimmed data windows: a bound that
        # moves much between them is fragile (parts in 10^4 of the data changed it by 2x
        # between two machines); the gain is chosen from the smallest bound
        rows = []
        for s0 in g["window_shifts"]:
            for e0 in g["window_trims"]:
                ws = [sl.window(r, t_start + s0, t_end - e0) for r in (unc, ran)]
                trajs = [(ss_q(r)[w], np.asarray(r["q"], float)[w], h)
                         for r, w in zip((unc, ran), ws)]
                fit, fm = sr.opinf_selected(trajs, cfg["ss_rom"]["reg_rel"], cfg, h)
                _, dm = design(fit["A"], fit["B"])
                rows.append([s0, e0, dm["K_bound"], dm["K"], fm["reg_rel"]])
        arr = np.array(rows, float)
        sign = 1.0 if sweep_m["K"] >= 0 else -1.0
        # a window whose ROM puts the opposition side at the other sign has no bound on
        # this side: it is counted, not used
        same = np.isfinite(arr[:, 2]) & (np.sign(arr[:, 2]) == sign)
        b = np.abs(arr[same, 2])
        k_rob = sign * g["margin"] * float(b.min()) if b.size else float(sweep_m["K"])
        return ({"windows": arr}, {
            "K_robust": k_rob, "n_windows": int(arr.shape[0]), "n_bounded": int(b.size),
            "n_other_sign": int(np.sum(np.isfinite(arr[:, 2]) & ~same)),
            "K_bound_min": float(b.min()) if b.size else float("nan"),
            "K_bound_median": float(np.median(b)) if b.size else float("nan"),
            "K_bound_max": float(b.max()) if b.size else float("nan")})

    K = float(sweep_m["K"])
    res["gain_robust"] = None
    if g["robust"]:
        rob, rob_m = R.step("gain_robust", robust_step, key=key(*k_ss, "gain"))
        res["gain_robust"] = {**rob_m, "windows": rob["windows"]}
        K = float(rob_m["K_robust"])
    res["K_chosen"] = K
    log(f"opposition gain K = {K:.4g} (ROM bound {sweep_m['K_bound']:.4g})")

    def gain_ctrl(k: float) -> Any:
        return sf.FeedbackWrapper(sr.ClippedGain(k, q_max), y_bar)

    k_g = (*k_ss, "gain")
    b2 = R.batch([
        Task("cfd_opposition", sf.run_episode, (case, dur),
             {"t_on": t_on, "rom_every": rom_every, "controller": gain_ctrl(K),
              "snapshots": pod_on, "label": f"K = {K:.4g}"}, key=key(*k_g, extra=pod_on)),
        Task("cfd_over_bound", sf.run_episode, (case, dur),
             {"t_on": t_on, "rom_every": rom_every, "controller": gain_ctrl(sweep_m["K_over"]),
              "label": f"K = {sweep_m['K_over']:.4g}", "state": on_path, "t_state": t_on},
             key=key(*k_g))], "CFD checks of the opposition gain")
    opp, opp_m = b2["cfd_opposition"]
    over, over_m = b2["cfd_over_bound"]
    if opp_m.get("diverged"):
        raise RuntimeError(f"the opposition controller K = {K:.4g} diverged in the CFD: "
                           f"{opp_m['diverged']}")
    res.update(sweep=sweep, sweep_meta=sweep_m, opp=opp, opp_meta=opp_m, over=over,
               over_meta=over_m)

    # (the paper's window, the whole controlled part, the sustained window)
    metric_of = sl.EpisodeMetric(cd0, ep)

    res["opp_metric"] = metric_of(opp)
    res["over_metric"] = metric_of(over) if not over_m.get("diverged") else (np.inf,) * 3

    # ---- 4. D0, OpInf on D0, NODE
    log("SS-ROM: OpInf on D0 = [uncontrolled, opposition]")
    k_d0 = (*k_g, "node")
    rom1, rom1_m = R.step("ssrom_d0", opinf_step, [unc, opp], cfg["ss_rom"]["reg_rel"], ss_q,
                          key=key(*k_g))
    opp_policy = sr.ClippedGain(K, q_max)
    d0_trajs = [sl.rom_trajectory(unc, ss_q, t_start, t_end, t_on),
                sl.rom_trajectory(opp, ss_q, t_start, t_end, t_on, opp_policy)]
    nd = cfg["node"]
    log("SS-ROM: NODE correction on D0")
    node_path = root / "data" / "node_ss.pt"
    # a resumed run whose model file went missing trains it again
    node_arr, node_m = R.step("node_ss", sl.node_step, nd, rom1, d0_trajs, node_path, progress,
                              files=(str(node_path),), key=key(*k_d0))
    node_ss = NODEStateSpace.load(node_m["path"])
    lin_ss = sl.make_node(nd, rom1["A"], rom1["B"], rom1["residual_rms"])
    acc = {}
    for nm, tr in (("uncontrolled", d0_trajs[0]), ("opposition", d0_trajs[1])):
        acc[nm] = {"linear": sr.rom_accuracy(lin_ss, tr, lay["C_perf"]),
                   "node": sr.rom_accuracy(node_ss, tr, lay["C_perf"]), "t": tr.t}
    res.update(rom1=rom1, rom1_meta=rom1_m, node=node_arr, node_meta=node_m, accuracy=acc)

    # ---- 4b. the residual-model comparison of appendix C, on the random-input run (held
    # out: none of the models is trained on it)
    res["architectures"] = None
    if cfg["architectures"]["enabled"]:
        log("SS-ROM: NODE vs LSTM / Transformer residuals vs no linear part (appendix C)")
        test = sl.rom_trajectory(ran, ss_q, t_start, t_end, t_on)
        _, arch_m = R.step("architectures", sa.architecture_comparison, cfg["architectures"],
                           nd, rom1, node_ss, d0_trajs, test, lay["C_perf"],
                           key=key(*k_d0, "architectures"))
        res["architectures"] = arch_m

    # ---- 5. POD-ROM: basis, OpInf and its NODE here; its loops in the batch below
    res["pod"], spec_pod = None, None
    if pod_on:
        log("POD-ROM: two-stage POD, OpInf")
        res["pod"], spec_pod = sl.pod_models(cfg, R, key, root, unc, opp, opp_policy, t_on,
                                             t_end, y_bar, res["opp_metric"], log)

    # ---- the independent work, one executor task each: the CFD-side reference (the same
    # law class searched in the CFD, no ROM), the adaptive loops of every mode on each ROM,
    # the DRL algorithms and the steady base flow (the floor)
    tasks: list[Task] = []
    if cfg["reference"]["enabled"]:
        log("CFD-side reference: opposition gain and linear law searched in the CFD")
        up_mean = np.asarray(unc["up"], float).mean(axis=0)
        up_ref = (up_mean, sf.cfd_wake_cost(unc, up_mean, t_on, t_end), t_end)
        tasks.append(Task("cfd_reference", srf.reference_task,
                          (case, cfg, root, resume, cd0, y_bar, on_path, rom_every, K),
                          {"up_ref": up_ref}, key=key(*k_g, "reference")))
    spec_ss = {"name": "SS-ROM", "model": node_ss, "state": ss_q, "C_fb": lay["C_fb"],
               "C_perf": lay["C_perf"], "d0": d0_trajs, "unc": unc, "prefix": "ss",
               "opp_metric": res["opp_metric"], "t_end": t_end}
    loops: list[tuple[str, str]] = []   # (result name, task name)
    loop_specs = []
    if cfg["adaptive"]["enabled"]:
        loop_specs += [(spec_ss, m) for m in cfg["adaptive"]["modes"]]
    res["pressure"] = None
    if cfg["pressure"]["enabled"] and cfg["adaptive"]["enabled"]:
        spec_p, res["pressure"] = _pressure_spec(cfg, R, key, root, spec_ss, unc, opp, ran,
                                                 ss_q, opp_policy, t_start, t_end, log)
        loop_specs += [(spec_p, m) for m in cfg["pressure"]["modes"]]
    if spec_pod is not None:
        loop_specs += [(spec_pod, m) for m in cfg["pod"]["modes"]]
    for spec, mode in loop_specs:
        name = f"{spec['name']} {mode}"
        task = f"loop_{spec['prefix']}_{mode}"
        log(f"adaptive loop {name}")
        loops.append((name, task))
        extra_sec = ("pressure",) if spec.get("feedback_kind", "diff") == "pressure" else ()
        tasks.append(Task(task, sl.adaptive_task,
                          (cfg, case, root, resume, spec, mode, cd0, y_bar, metric_of,
                           rom_every, q_max),
                          key=key(*k_d0, "policy", "adaptive", "pod", *extra_sec,
                                  extra={"mode": mode, "rom": spec["prefix"]})))
    d = cfg["drl"]
    if d["enabled"]:
        log(f"DRL comparison {d['algorithms']}, {d['episodes']} episodes")
        for alg in d["algorithms"]:
            tasks.append(Task(f"drl_{alg}", drl_task,
                              (case, alg, int(d["episodes"]), d["reward"],
                               float(d["episode_duration"]), int(d["seed"]), root / "drl",
                               resume, progress, root / "controllers" / "drl"),
                              key=key("flow", "drl")))
    log("steady base flow (selective frequency damping)")
    tasks.append(Task("base_flow", srf.base_flow_step, (case,), key=key("flow")))
    # longest first, so that the workers finish together: DRL, the loops that train in
    # closed loop (the ROM with the policy inside: ~2.5x an open-loop epoch), the open-loop
    # loops, the CFD search, the base flow (default preset on 2 workers: the mixed loop
    # ~600 s, the open-loop loop ~360 s, the search ~340 s, the base flow ~45 s)
    def rank(t: Task) -> int:
        if t.name.startswith("drl_"):
            return 0
        if t.name.startswith("loop_"):
            return 2 if t.name.endswith("_open_loop") else 1
        return 3 if t.name == "cfd_reference" else 4

    tasks.sort(key=rank)
    b3 = R.batch(tasks, "reference, adaptive loops, DRL, base flow")

    res["reference"] = unpickled(b3["cfd_reference"][0]) if "cfd_reference" in b3 else None
    res["adaptive"] = {}
    res["adaptive_status"] = "disabled in the configuration"
    if cfg["adaptive"]["enabled"]:
        res["adaptive_status"] = "ran"
    # a task reused from the store ran nothing in this invocation
    reused = set(R.store.reused)
    for name, task in loops:
        run = unpickled(b3[task][0])
        if task in reused:
            run["deployments_run"] = 0
        if name.startswith("POD-ROM"):
            res["pod"]["adaptive"][name] = run
        else:
            res["adaptive"][name] = run
    res["drl"] = None
    res["drl_status"] = "disabled in the configuration"
    if d["enabled"]:
        algs = list(d["algorithms"])
        parts = [unpickled(b3[f"drl_{a}"][0]) for a in algs]
        for a, part in zip(algs, parts):
            if f"drl_{a}" in reused:
                part[a]["env_steps_run"] = 0
        res["drl"] = _merge_drl(parts, algs)
        res["drl_wall_s"] = float(sum(b3[f"drl_{a}"][1]["wall_s"] for a in algs))
        res["drl_status"] = "ran"
    bf_m = b3["base_flow"][1]
    res["base_flow"] = {**bf_m, "cd_over_cd0": float(bf_m["cd"]) / cd0}

    # ---- 6b. the flow's optimum along each loop's gain ray (a few CFD runs per loop)
    if int(cfg["adaptive"]["gain_search"]) > 0:
        all_loops = dict(res["adaptive"])
        if res.get("pod"):
            all_loops.update(res["pod"].get("adaptive", {}))
        gs_tasks = [Task(f"gain_search_{srf.slug(name)}", srf.gain_search_task,
                         (case, cfg, root, resume, cd0, on_path, rom_every, name, run),
                         key=key(*k_d0, "policy", "adaptive", "pod", "pressure",
                                 extra={"loop": name, "best": run["best_index"]}))
                    for name, run in all_loops.items()
                    if run.get("policy") is not None and run["best_index"] >= 0]
        if gs_tasks:
            log("the flow's optimum along each loop's gain ray (golden section in the CFD)")
            b_gs = R.batch(gs_tasks, "gain searches")
            for name, run in all_loops.items():
                t = f"gain_search_{srf.slug(name)}"
                if t in b_gs:
                    run["gain_search"] = unpickled(b_gs[t][0])

    # ---- 7. the final evaluations of each method's best controller, as executor tasks
    methods = srf.best_controllers(res, K, q_max)
    runs = R.batch(srf.final_tasks(case, cfg, root, on_path, rom_every, methods),
                   "final evaluations")
    res["final"] = srf.final_evaluations(cfg, root, cd0, methods, runs)
    return CylinderResults(**res)


def _pressure_spec(cfg: dict, R: Any, key: Callable[..., str], root: Path, spec_ss: dict,
                   unc: dict, opp: dict, ran: dict, ss_q: Any, opp_policy: Any,
                   t_start: float, t_end: float, log: Callable[[str], None]
                   ) -> tuple[dict, dict]:
    """The wall-pressure loops' ROM (paper appendix D): the SS-ROM, a map g(q_r) of its
    state to ``[p1 - p4, p2 - p3]`` trained on D0 and the random-input run (the ends of the
    runs held out), the
    opposition dataset's law seen through the velocity rows (the loop's feedback matrix
    is the identity: the law acts on ``g(q)``)."""
    import dataclasses

    log("wall-pressure feedback: the map g(q_r) by supervised learning")
    path = root / "data" / "pressure_map.pt"
    arr, meta = R.step("pressure_map", spr.pressure_map_step, cfg["pressure"],
                       [unc, opp, ran], unc, ss_q, t_start, t_end, path, files=(str(path),),
                       key=key("flow", "episode", "rom", "random", "ss_rom", "gain",
                               "pressure"))
    g = spr.load_pressure_map(meta["path"])
    r = spec_ss["C_fb"].shape[1]
    d0 = spec_ss["d0"]
    d0_p = [d0[0], dataclasses.replace(d0[1], policy=spr.MappedPolicy(spec_ss["C_fb"],
                                                                        opp_policy))]
    spec = {**spec_ss, "name": "SS-ROM pressure", "prefix": "ssp", "C_fb": np.eye(r),
            "d0": d0_p, "policy_map": g, "feedback_kind": "pressure",
            "y_bar": np.asarray(arr["y_bar"], float), "fb_std": np.asarray(arr["fb_std"], float)}
    info = {"map": dict(meta), "y_bar": np.asarray(arr["y_bar"], float),
            "fb_std": np.asarray(arr["fb_std"], float), "modes": list(cfg["pressure"]["modes"])}
    return spec, info


def _switch_on_step(case: Any, t_on: float, path: Path) -> tuple[dict, dict]:
    """The developed flow's state at the switch-on, written to ``path``, as a step."""
    return {}, sf.switch_on_state(case, t_on, path)
