"""Figures, tables, report and ``metrics.json`` of the cylinder study (:mod:`.study`).

Figures are written as PNG and PDF (matplotlib, Agg), tables as Markdown and CSV; the report
is Markdown plus one self-contained HTML page (:class:`flowctl.report.Report`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flowctl.cases._study import ResultFields, RunInfo, StudyContext
from flowctl.cases.cylinder import study_report_appendix as sra
from flowctl.cases.cylinder import study_summary as ss
from flowctl.cases.cylinder.reference import PAPER_RESULTS
from flowctl.runstore import write_json
from flowctl.tables import write_table

__all__ = ["CylinderResults", "write_outputs", "episode_rows", "paper_rows", "PAPER_RESULTS"]



#: A stored step as the runner returns it: (arrays, meta).
Step = tuple[dict[str, Any], dict[str, Any]]


@dataclass(frozen=True)
class CylinderResults(ResultFields):
    """What the cylinder study's pipeline hands to the report (:func:`write_outputs`).

    CFD runs are the arrays of :func:`flowctl.cases.cylinder.study_flow.run_episode`
    (``t``, ``q``, ``t_full``, ``cd_full``, ...) with their metadata beside; drag figures
    are ``C_D / C_D0`` over (the paper's window, the controlled part, the sustained window).

    Attributes
    ----------
    case : dict
        The flow configuration (``CylinderConfig.to_dict``).
    rom_dt : float
        ROM sample interval (D/U).
    developed : dict
        The developed state (its file and SHA-256).
    state_on : str
        The switch-on state's file.
    cd0, cd0_metric_window : float
        Uncontrolled mean drag over the episode and over the paper's window.
    unc, random, opp, over : dict
        The uncontrolled, random-input, opposition and above-the-bound CFD runs.
    unc_meta, random_meta, opp_meta, over_meta : dict
        Their metadata.
    layout : dict
        The SS-ROM layout (:func:`flowctl.cases.cylinder.study_rom.ss_layout`).
    rom0, rom1 : dict
        OpInf on uncontrolled + random and on D0 (``A``, ``B``, ``residual_rms``).
    rom0_meta, rom1_meta : dict
        Their fit metadata.
    y_bar : ndarray, shape (2,)
        Uncontrolled mean of the feedback.
    sweep, sweep_meta : dict
        The opposition gain's sweep on the ROM and its design (``K``, ``K_bound``, ...).
    gain_robust : dict or None
        The gain from the shifted and trimmed data windows.
    K_chosen : float
        The opposition gain run in the CFD.
    opp_metric, over_metric : tuple of float
        Drag figures of the opposition and above-the-bound runs.
    node, node_meta : dict
        The NODE correction's training record and metadata (``path``).
    accuracy : dict
        Linear and NODE predictions of up against the CFD, by run.
    pod : dict or None
        The POD-ROM part (basis, ROM, output maps, accuracy, ``adaptive`` loops).
    reference : dict or None
        The CFD-side reference search.
    adaptive : dict
        The SS-ROM's adaptive loops by name (``'SS-ROM open_loop'``, ...).
    adaptive_status, drl_status : str
        ``'ran'`` or why not.
    drl : dict or None
        The TD3/SAC comparison.
    base_flow : dict
        The steady base flow's drag (``cd``, ``cd_over_cd0``, ``converged``, ...).
    final : dict
        Each method's final evaluation by method name.
    drl_wall_s : float or None
        Wall time of the DRL training (s), None without it.
    pressure : dict or None
        The wall-pressure feedback (paper appendix D): the map g(q_r)'s scores (``map``),
        the feedback's offset and scale, the modes of its loops (in ``adaptive``).
    architectures : dict or None
        The residual-model comparison of appendix C (held-out prediction errors).
    """

    case: dict[str, Any]
    rom_dt: float
    developed: dict[str, Any]
    state_on: str
    cd0: float
    unc: dict[str, Any]
    unc_meta: dict[str, Any]
    random: dict[str, Any]
    random_meta: dict[str, Any]
    cd0_metric_window: float
    layout: dict[str, Any]
    rom0: dict[str, Any]
    rom0_meta: dict[str, Any]
    y_bar: np.ndarray
    sweep: dict[str, Any]
    sweep_meta: dict[str, Any]
    gain_robust: dict[str, Any] | None
    K_chosen: float
    opp: dict[str, Any]
    opp_meta: dict[str, Any]
    over: dict[str, Any]
    over_meta: dict[str, Any]
    opp_metric: tuple[float, float, float]
    over_metric: tuple[float, float, float]
    rom1: dict[str, Any]
    rom1_meta: dict[str, Any]
    node: dict[str, Any]
    node_meta: dict[str, Any]
    accuracy: dict[str, Any]
    pod: dict[str, Any] | None
    reference: dict[str, Any] | None
    adaptive: dict[str, Any]
    adaptive_status: str
    drl: dict[str, Any] | None
    drl_status: str
    base_flow: dict[str, Any]
    final: dict[str, Any]
    drl_wall_s: float | None = None
    pressure: dict[str, Any] | None = None
    architectures: dict[str, Any] | None = None


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, stem: Path) -> Path:
    from flowctl.plots import save_figure

    return save_figure(fig, stem)


def _f(x: Any) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return float("nan")
    return v


def _all_loops(res: CylinderResults) -> dict[str, Any]:
    """Every adaptive loop of the run, SS-ROM and POD-ROM, by name."""
    loops = dict(res.adaptive)
    if res.pod:
        loops.update(res.pod.get("adaptive", {}))
    return loops


# ----------------------------------------------------------------------------- tables
def episode_rows(res: CylinderResults) -> list[dict[str, Any]]:
    """Per-episode drag of every adaptive loop: ``loop, episode, mode, CD/CD0, reduction``.

    Parameters
    ----------
    res : CylinderResults
        Results of the study pipeline.

    Returns
    -------
    list of dict
    """
    rows = []
    loops = _all_loops(res)
    for name, run in loops.items():
        for e in run["episodes"]:
            m = e["metric"]
            rows.append({"loop": name, "episode": e["index"], "training_mode": e["mode"],
                         "CD_over_CD0_sustained": m, "sustained_reduction_pct": 100 * (1 - m)
                         if np.isfinite(m) else float("nan"),
                         "CD_over_CD0_paper_window": _f(
                             e["info"].get("deploy", {}).get("metric_paper_window", np.nan)),
                         "CD_over_CD0_full_window": _f(
                             e["info"].get("deploy", {}).get("metric_full_window", np.nan)),
                         "stable": e["stable"], "dangerous": e["dangerous"],
                         "rom_epochs": len(e["rom_loss"]), "policy_steps": len(e["policy_loss"]),
                         "wall_s": e["wall_time"]})
    return rows


def paper_rows(res: CylinderResults) -> list[dict[str, Any]]:
    """Best drag reduction of each method against the paper's numbers (section 4).

    ``drag_reduction_pct`` is measured in the paper's window ``30 < t < 45`` like the paper's
    numbers (final evaluation of the best controller where there is one);
    ``sustained_pct`` is the sustained figure the study ranks by.

    Parameters
    ----------
    res : CylinderResults
        Results of the study pipeline.

    Returns
    -------
    list of dict
    """
    ours: dict[str, tuple[float, float, str]] = {}
    for name, f in res.final.items():
        ours[name] = (100 * (1 - f["paper"]), 100 * (1 - f["sustained"]), f["note"])
    rows = []
    for name in sorted(set(ours) | set(PAPER_RESULTS)):
        v, vs, note = ours.get(name, (float("nan"), float("nan"), "not run"))
        rows.append({"method": name, "drag_reduction_pct": v, "sustained_pct": vs,
                     "where": note, "paper_pct": PAPER_RESULTS.get(name, float("nan"))})
    return rows


def _robust_text(res: CylinderResults, cfg: dict) -> str:
    rb = res.gain_robust
    if not rb:
        return "The gain is taken from this one ROM (gain.robust off)."
    return (f"The same design on ROMs of {rb['n_windows']} shifted/trimmed data windows "
            f"(start + {cfg['gain']['window_shifts']}, end - {cfg['gain']['window_trims']} "
            f"time units) gives bounds {rb['K_bound_min']:.4g} .. {rb['K_bound_max']:.4g} "
            f"(median {rb['K_bound_median']:.4g}; {rb['n_bounded']} bounded on the "
            f"opposition side, {rb.get('n_other_sign', 0)} with the opposition side at the "
            f"other sign); the gain is {cfg['gain']['margin']:g} x the smallest, so that "
            "every window's ROM is stable with it.")


# ----------------------------------------------------------------------------- figures
def _fig_gain(root: Path, res: CylinderResults, cfg: dict) -> Path:
    plt = _plt()
    sw, sm = res.sweep, res.sweep_meta
    gains = np.asarray(sw["gains"], float)
    t = np.asarray(res.unc["t"], float)
    t = t[t >= cfg["episode"]["t_on"] - 1e-9]
    fig, ax = plt.subplots(2, 2, figsize=(12, 7.5))
    K, Kb = res.K_chosen, sm["K_bound"]
    sign = np.sign(K) if K != 0 else 1.0
    if "pick_up" in sw:
        pg, pu = np.asarray(sw["pick_gains"], float), np.asarray(sw["pick_up"], float)
    else:   # a run directory written before the picks were stored
        idx = [int(np.argmin(np.abs(gains - k))) for k in (0.0, 0.5 * K, 0.75 * K, K)]
        pg, pu = gains[idx], np.asarray(sw["up"], float)[idx]
    for j, k in enumerate(pg):
        over = np.isfinite(Kb) and abs(k) > abs(Kb)
        ax[0, 0].plot(t[: pu.shape[1]], pu[j, :, 1], lw=1, ls="--" if over else "-",
                      label=f"K = {k:.3g}" + (" (above the bound)" if over else ""))
    # the linear ROM of the limit cycle may grow: scale to the recorded CFD amplitude
    up_unc = np.asarray(res.unc["up"], float)[:, 1]
    lim = 3.0 * float(np.max(np.abs(up_unc - up_unc.mean())))
    ax[0, 0].set_ylim(-lim, lim)
    ax[0, 0].axvline(cfg["episode"]["t_on"], color="k", ls=":", lw=0.8)
    ax[0, 0].set(xlabel="t", ylabel="u'_p2 (ROM)", title="(a) linear ROM, a = K (u1 - u2)")
    ax[0, 0].legend(fontsize=8)
    mags = np.abs(gains)
    side = (np.sign(gains) == sign) & (mags > 0)
    ax[0, 1].semilogx(mags[side], np.asarray(sw["abscissa"])[side], ".-", label="max Re eig")
    ax[0, 1].axhline(sm["level"], color="k", lw=0.8, ls=":")
    if np.isfinite(Kb):
        ax[0, 1].axvline(abs(Kb), color="r", lw=1, label=f"bound |K| = {abs(Kb):.3g}")
    ax[0, 1].axvline(abs(K), color="g", lw=1, label=f"chosen |K| = {abs(K):.3g}")
    ax[0, 1].set(xlabel="|K| (sign of the opposition side)", ylabel="spectral abscissa",
                 title="(b) ROM loop stability")
    ax2 = ax[0, 1].twinx()
    J = np.asarray(sw["J"], float)
    ax2.semilogx(mags[side], np.where(np.isfinite(J[side]), J[side] / sm["J0"], np.nan),
                 "c--", lw=1)
    ax2.set_ylabel("ROM wake cost J / J(K=0)", color="c")
    ax2.set_yscale("log")
    ax[0, 1].legend(fontsize=8, loc="upper left")
    for arr, meta, lab in ((res.unc, res.unc_meta, "uncontrolled"),
                           (res.opp, res.opp_meta, f"K = {K:.3g}"),
                           (res.over, res.over_meta, f"K = {sm['K_over']:.3g}")):
        if arr["t_full"].size > 1:
            ax[1, 0].plot(arr["t_full"], arr["cd_full"], lw=0.8, label=lab)
        else:
            ax[1, 0].plot([], [], label=f"{lab}: {meta.get('diverged')}")
    ax[1, 0].axvline(cfg["episode"]["t_on"], color="k", ls=":", lw=0.8)
    ax[1, 0].set(xlabel="t", ylabel="C_D", title="(c) CFD drag histories")
    ax[1, 0].legend(fontsize=8)
    for arr, lab in ((res.opp, f"K = {K:.3g}"), (res.over, f"K = {sm['K_over']:.3g}")):
        if arr["t_full"].size > 1:
            ax[1, 1].plot(arr["t_full"], arr["q_full"], lw=0.8, label=lab)
    ax[1, 1].set(xlabel="t", ylabel="jet Q", title="(d) CFD actuation")
    ax[1, 1].legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, root / "figures" / "opposition_gain")


def _fig_accuracy(root: Path, acc: dict, stem: str, title: str, keys: tuple[str, ...],
                  offset: np.ndarray | None = None) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(2, 2, figsize=(12, 6.5), sharex=True)
    for i, nm in enumerate(("uncontrolled", "opposition")):
        a = acc[nm]
        t = np.asarray(a["t"], float)
        ref = a["linear"]["ref"]
        for j in range(2):
            axx = ax[j, i]
            axx.plot(t, ref[:, j], "k", lw=1.2, label="CFD")
            for key in keys:
                if key not in a:
                    continue
                p = a[key].get("pred")
                if p is not None:
                    err = a[key].get("rel_error")
                    lab = key if err is None else f"{key} (rel. error {err:.2f})"
                    axx.plot(t, p[:, j], lw=0.9, ls="--" if key == "linear" else "-", label=lab)
            axx.set(ylabel=f"u'_p{j + 1}", title=f"{nm}, up{j + 1}")
            if j == 0:
                axx.legend(fontsize=7)
    for axx in ax[1]:
        axx.set_xlabel("t")
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, root / "figures" / stem)


def _fig_episodes(root: Path, res: CylinderResults, cfg: dict) -> Path | None:
    loops = _all_loops(res)
    if not loops:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, run in loops.items():
        idx = [e["index"] for e in run["episodes"]]
        m = [e["metric"] if np.isfinite(e["metric"]) else np.nan for e in run["episodes"]]
        ax.plot(idx, m, "o-", label=name)
        bad = [i for i, e in zip(idx, run["episodes"]) if not e["stable"]]
        if bad:
            ax.plot(bad, [1.0] * len(bad), "rx")
    ax.axhline(1.0, color="k", lw=0.8, label="uncontrolled")
    ax.axhline(res.opp_metric[2], color="grey", ls="--", lw=0.8, label="opposition K")
    ax.set(xlabel="episode", ylabel=f"mean C_D / C_D0 ({cfg['episode']['sustained_t0']:g} < t "
           f"< {cfg['episode']['sustained_t1']:g})", title="Sustained drag per episode")
    ax.legend(fontsize=8)
    return _save(fig, root / "figures" / "episodes_drag")


def _fig_losses(root: Path, res: CylinderResults) -> list[Path]:
    plt = _plt()
    out = []
    loops = _all_loops(res)
    for name, run in loops.items():
        fig, ax = plt.subplots(1, 2, figsize=(12, 4))
        for e in run["episodes"]:
            if e["rom_loss"]:
                ax[0].semilogy(e["rom_loss"], lw=1, label=f"ep {e['index']} ({e['mode']})")
            if e["policy_loss"]:
                ax[1].plot(e["policy_loss"], lw=1, label=f"ep {e['index']}")
        ax[0].set(xlabel="epoch", ylabel="ROM loss", title=f"{name}: ROM update")
        ax[1].set(xlabel="step", ylabel="J_ROM / J_ROM,unc", title=f"{name}: policy update")
        for a in ax:
            a.legend(fontsize=7)
        out.append(_save(fig, root / "figures" / f"losses_{name.replace(' ', '_')}"))
    return out


def _best_loop(res: CylinderResults) -> tuple[str, dict] | None:
    loops = _all_loops(res)
    ok = [(n, r) for n, r in loops.items() if np.isfinite(r["best_metric"])]
    if not ok:
        return None
    return min(ok, key=lambda nr: nr[1]["best_metric"])


def _fig_best(root: Path, res: CylinderResults, cfg: dict) -> list[Path]:
    best = _best_loop(res)
    if best is None or best[1]["best_cfd"] is None:
        return []
    plt = _plt()
    name, run = best
    out = []
    cfd = run["best_cfd"]
    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    ax[0].plot(res.unc["t_full"], res.unc["cd_full"], "k", lw=0.8, label="uncontrolled")
    ax[0].plot(res.opp["t_full"], res.opp["cd_full"], color="grey", lw=0.8,
               label="opposition K")
    ax[0].plot(cfd["t_full"], cfd["cd_full"], "r", lw=1,
               label=f"{name} episode {run['best_index']}")
    ax[0].axhline(res.cd0, color="k", ls=":", lw=0.8)
    ax[0].axvline(cfg["episode"]["t_on"], color="k", ls=":", lw=0.8)
    ax[0].set(ylabel="C_D", title="Drag of the best controller")
    ax[0].legend(fontsize=8)
    ax[1].plot(cfd["t_full"], cfd["q_full"], "r", lw=0.8)
    ax[1].set(xlabel="t", ylabel="jet Q")
    out.append(_save(fig, root / "figures" / "best_drag"))
    s = run["surface"]
    if s is not None:
        fig = plt.figure(figsize=(12, 5))
        ax3 = fig.add_subplot(1, 2, 1, projection="3d")
        ax3.plot_surface(s["Y1"], s["Y2"], s["A"], cmap="viridis", alpha=0.7, lw=0)
        on = np.asarray(s["t"]) >= cfg["episode"]["t_on"] - 1e-9
        n = min(len(s["y"]), len(s["a"]))
        ax3.plot(s["y"][:n][on[:n], 0], s["y"][:n][on[:n], 1], s["a"][:n][on[:n]], "r", lw=0.8)
        if np.any(on[:n]):
            i0 = int(np.argmax(on[:n]))
            ax3.scatter([s["y"][i0, 0]], [s["y"][i0, 1]], [s["a"][i0]], color="r", s=30)
        ax3.set(xlabel="y1 = u1 - u2", ylabel="y2 = u3 - u4", zlabel="a = Q",
                title="learned law a = pi(y1, y2) and closed loop")
        ax2 = fig.add_subplot(1, 2, 2)
        cs = ax2.contourf(s["Y1"], s["Y2"], s["A"], 21, cmap="viridis")
        fig.colorbar(cs, ax=ax2, label="a = Q")
        ax2.plot(s["y"][:n][on[:n], 0], s["y"][:n][on[:n], 1], "r", lw=0.6)
        ax2.set(xlabel="y1 (mean-subtracted)", ylabel="y2", title="top view")
        out.append(_save(fig, root / "figures" / "control_law"))
    return out


def _fig_pod(root: Path, pod: dict) -> Path:
    acc = pod["accuracy"]
    keys = ("projection", "linear", "node")
    return _fig_accuracy(root, acc, "pod_rom_accuracy",
                         f"POD-ROM (r_a = {pod['basis_meta']['r_a']}, r_c = "
                         f"{pod['basis_meta']['r_c']}): up1, up2 from the coefficients", keys)


# ----------------------------------------------------------------------------- outputs
def write_outputs(ctx: StudyContext, res: CylinderResults, info: RunInfo) -> dict[str, Any]:
    """Write figures, tables, ``report.md``/``report.html`` and ``metrics.json``.

    Parameters
    ----------
    ctx : StudyContext
        Run directory (``ctx.root``), configuration (``ctx.cfg``, ``ctx.origin``) and the
        flow configuration (``ctx.case``, a CylinderConfig).
    res : CylinderResults
        Results of the study pipeline.
    info : RunInfo
        Wall and CFD time, reused and computed steps.

    Returns
    -------
    dict
        The metrics written to ``metrics.json``.
    """
    from flowctl.report import Report

    root, cfg, origin, case = Path(ctx.root), ctx.cfg, ctx.origin, ctx.case
    tables = root / "tables"
    sm = res.sweep_meta
    ep_rows = episode_rows(res)
    s_rows = paper_rows(res)
    figs: dict[str, Any] = {"gain": _fig_gain(root, res, cfg),
                            "ss_accuracy": _fig_accuracy(
                                root, res.accuracy, "ss_rom_accuracy",
                                "SS-ROM on D0: linear (OpInf) vs NODE-corrected, against the CFD",
                                ("linear", "node")),
                            "episodes": _fig_episodes(root, res, cfg),
                            "losses": _fig_losses(root, res), "best": _fig_best(root, res, cfg)}
    if res.pod:
        figs["pod"] = _fig_pod(root, res.pod)
    m_rows = ss.method_rows(res)
    ranked = [r["method"] for r in m_rows if r["controller"]]
    figs["final"] = ss.fig_final(root, res, cfg, _save)
    figs["flow"] = ss.fig_flow_field(root, res, case, ranked[0] if ranked else None,
                                     cfg["episode"]["t_on"], _save)
    h_rows = ss.heldout_rows(_all_loops(res))
    r_rows = ss.reference_rows(res.reference)
    drl_figs: list[Path] = []
    drl_status = res.drl_status
    if res.drl:
        from flowctl.cases.cylinder.study_drl import drl_figures

        try:
            got = drl_figures(res.drl, root / "figures")
            drl_figs = [Path(p) for p in (got.values() if isinstance(got, dict) else got or [])]
        except Exception as exc:  # noqa: BLE001 - a figure failure must not lose the study
            drl_status = f"ran; figures failed: {type(exc).__name__}: {exc}"

    acc = res.accuracy
    rom_rows = [
        {"model": "SS-ROM OpInf (uncontrolled + random)", "r": res.rom0["A"].shape[0],
         "reg_rel": res.rom0_meta["reg_rel"],
         "rollout_error": res.rom0_meta["rollout_error"],
         "residual": res.rom0_meta["residual"],
         "max_real_eig": res.rom0_meta["max_real_eig"]},
        {"model": "SS-ROM OpInf (D0)", "r": res.rom1["A"].shape[0],
         "reg_rel": res.rom1_meta["reg_rel"],
         "rollout_error": res.rom1_meta["rollout_error"],
         "residual": res.rom1_meta["residual"],
         "max_real_eig": res.rom1_meta["max_real_eig"],
         "up_error_linear_unc": acc["uncontrolled"]["linear"]["rel_error"],
         "up_error_node_unc": acc["uncontrolled"]["node"]["rel_error"],
         "up_error_linear_opp": acc["opposition"]["linear"]["rel_error"],
         "up_error_node_opp": acc["opposition"]["node"]["rel_error"]}]
    pod = res.pod
    if pod:
        pa = pod["accuracy"]
        row = {"model": "POD-ROM OpInf (D0)", "r": pod["rom"]["A"].shape[0],
               "reg_rel": pod["rom_meta"]["reg_rel"],
               "rollout_error": pod["rom_meta"]["rollout_error"],
               "residual": pod["rom_meta"]["residual"],
               "max_real_eig": pod["rom_meta"]["max_real_eig"],
               "up_error_linear_unc": pa["uncontrolled"]["linear"]["rel_error"],
               "up_error_linear_opp": pa["opposition"]["linear"]["rel_error"]}
        if "node" in pa["uncontrolled"]:
            row["up_error_node_unc"] = pa["uncontrolled"]["node"]["rel_error"]
            row["up_error_node_opp"] = pa["opposition"]["node"]["rel_error"]
        rom_rows.append(row)
    wall_rows = [{"step": k, "wall_s": v} for k, v in info.step_wall.items()]
    for name, run in _all_loops(res).items():
        # the episodes' own wall times (a resumed loop reuses them)
        wall_rows.append({"step": f"adaptive loop {name}",
                          "wall_s": float(sum(e["wall_time"] for e in run["episodes"]))})
    if res.drl:
        for alg in ("td3", "sac"):
            if alg in res.drl:
                wall_rows.append({"step": f"DRL {alg.upper()} training",
                                  "wall_s": _f(res.drl[alg].get("wall_time"))})
    write_table(ep_rows or [{"loop": "none"}], tables / "episodes")
    write_table(s_rows, tables / "paper_comparison")
    write_table(rom_rows, tables / "roms")
    write_table(wall_rows, tables / "wall_times")
    write_table(m_rows, tables / "methods")
    write_table(h_rows or [{"loop": "none"}], tables / "heldout")
    if r_rows:
        write_table(r_rows, tables / "cfd_reference")

    flow_time = info.flow_time_all   # every CFD run, the adaptive loops' included
    drl = res.drl
    drl_metrics = None
    if drl:
        drl_metrics = {"cd0": _f(drl.get("cd0")), "reference_return": _f(
            drl.get("reference_return"))}
        for alg in ("td3", "sac"):
            if alg in drl:
                d = drl[alg]
                drl_metrics[alg] = {k: d.get(k) for k in ("best_episode", "best_drag_reduction",
                                                          "wall_time", "env_steps",
                                                          "env_steps_run")}
                drl_metrics[alg]["normalized_returns"] = list(
                    np.asarray(d.get("normalized_returns", []), float))
                drl_metrics[alg]["mean_cd"] = list(np.asarray(d.get("mean_cd", []), float))
    metrics: dict[str, Any] = {
        "origin": origin, "grid": cfg["flow"]["preset"], "dt": case.dt,
        "control_period": case.control_period, "q_max": case.q_max, "rom_dt": res.rom_dt,
        "cd0": res.cd0, "cd0_metric_window": res.cd0_metric_window,
        "ss_rom": {"r": res.layout["r"], "augmented": res.layout["augmented"],
                   "opinf_residual_random": res.rom0_meta["residual"],
                   "opinf_residual_d0": res.rom1_meta["residual"],
                   "node_epochs_run": res.node_meta["epochs_run"],
                   "node_epoch_s": res.node_meta["epoch_s"],
                   "node_loss_first": float(res.node["loss"][0]),
                   "node_loss_best": float(res.node_meta["best_loss"]),
                   "up_rel_error": {nm: {k: acc[nm][k]["rel_error"] for k in ("linear", "node")}
                                    for nm in ("uncontrolled", "opposition")}},
        "opposition": {"K": res.K_chosen, "K_nominal": sm["K"],
                       "K_bound_rom": sm["K_bound"], "K_over": sm["K_over"],
                       "robust": None if not res.gain_robust else {
                           k: v for k, v in res.gain_robust.items() if k != "windows"},
                       "K_best_sweep": sm["K_best_sweep"],
                       "rom_J_ratio_K": sm["J_K"] / sm["J0"] if sm["J0"] > 0 else None,
                       "cfd_CD_over_CD0": res.opp_metric[0],
                       "cfd_CD_over_CD0_full_window": res.opp_metric[1],
                       "cfd_CD_over_CD0_sustained": res.opp_metric[2],
                       "cfd_over_CD_over_CD0": res.over_metric[0],
                       "cfd_over_diverged": res.over_meta.get("diverged")},
        "adaptive_status": res.adaptive_status,
        "ranked_by": ss.RANKED_BY, "ranking": ranked,
        "methods": ss.method_metrics(res),
        "steady_flow_floor": None if not res.base_flow else {
            "cd": res.base_flow["cd"], "cd_over_cd0": res.base_flow["cd_over_cd0"],
            "drag_reduction": 1.0 - res.base_flow["cd_over_cd0"],
            "converged": res.base_flow["converged"],
            "state_file": res.base_flow.get("file"), "state_sha256": res.base_flow.get("sha256")},
        "cfd_reference": None if not res.reference else {
            "gain": res.reference["gain"], "linear": res.reference["linear"],
            "n_cfd": res.reference["n_cfd"], "cfd_time_units": res.reference["flow_time"],
            "cost_alignment_spearman": res.reference.get("cost_alignment")},
        "sustained_window": [cfg["episode"]["sustained_t0"], cfg["episode"]["sustained_t1"]],
        "final_sustained_window": [cfg["episode"]["sustained_t0"],
                                   cfg["episode"]["final_duration"]],
        "adaptive": {name: {"metrics": [e["metric"] for e in run["episodes"]],
                            "metrics_paper_window": [
                                _f(e["info"].get("deploy", {}).get("metric_paper_window"))
                                for e in run["episodes"]],
                            "heldout": [e.get("heldout") for e in run["episodes"]],
                            "modes": [e["mode"] for e in run["episodes"]],
                            "stable": [e["stable"] for e in run["episodes"]],
                            "best_index": run["best_index"], "best_metric": run["best_metric"],
                            "best_drag_reduction": 1 - run["best_metric"],
                            "deployments_run": run["deployments_run"],
                            "gain_search": None if run.get("gain_search") is None else {
                                "scale": run["gain_search"]["scale"],
                                "sustained_drag_reduction":
                                    1.0 - run["gain_search"]["sustained"],
                                "scales": [r["scale"] for r in
                                           run["gain_search"]["evaluations"]],
                                "sustained_drag_reductions": [
                                    1.0 - r["sustained"] for r in
                                    run["gain_search"]["evaluations"]],
                                "cfd_time_units": run["gain_search"]["flow_time"]},
                            "wall_s": run["wall_s"]} for name, run in _all_loops(res).items()},
        "pod": None if not pod else {
            "r_a": pod["basis_meta"]["r_a"], "r_c": pod["basis_meta"]["r_c"],
            "n_dof": pod["basis_meta"]["n_dof"], "opinf_residual": pod["rom_meta"]["residual"],
            "output_map_residual_up": pod["res_perf"], "output_map_residual_fb": pod["res_fb"],
            "up_rel_error_linear": {nm: pod["accuracy"][nm]["linear"]["rel_error"]
                                    for nm in ("uncontrolled", "opposition")},
            "adaptive_status": pod.get("adaptive_status", "ran" if pod["adaptive"] else
                                       "disabled in the configuration")},
        "drl_status": drl_status, "drl": drl_metrics,
        "paper_comparison": s_rows,
        "wall_time_s": info.wall_s, "wall_time_total_s": info.wall_total_s,
        "flow_time_units": flow_time, "flow_time_units_new": info.flow_time_new,
        "developed_state": res.developed,
        "steps_computed": info.computed, "steps_reused": info.reused,
        **sra.appendix_metrics(res),
    }
    write_json(root / "metrics.json", metrics)

    # ---- report
    R = Report("Square-cylinder wake: adaptive ROM-based RL (paper section 4)", root)
    R.text(f"Configuration: {origin} (grid preset '{cfg['flow']['preset']}', dt = {case.dt}, "
           f"control period {case.control_period}, |Q| <= {case.q_max}). Wall time "
           f"{info.wall_s:.0f} s this invocation ({info.wall_total_s:.0f} s over all "
           f"invocations), {flow_time:.0f} CFD time units in all runs "
           f"({info.flow_time_new:.0f} computed now); steps reused: {len(info.reused)}.")
    R.text(ss.provenance_text(res))
    ep = cfg["episode"]
    R.heading("Ranking by sustained drag")
    R.text(f"Ranked by the {ss.RANKED_BY}: {ep['sustained_t0']:g} < t < "
           f"{ep['final_duration']:g}, control from t = {ep['t_on']:g}. The paper's window "
           f"{ep['metric_t0']:g} < t < {ep['metric_t1']:g} ends {ep['metric_t1'] - ep['t_on']:g} "
           "time units after the switch-on, while the drag is still falling; its figure is "
           "given beside. During the design every CFD evaluation is scored on "
           f"{ep['sustained_t0']:g} < t < {ep['sustained_t1']:g} (episodes of "
           f"{ep['duration']:g} time units). design_cfd_time: CFD time units of the runs the "
           "method's design used (the uncontrolled run included); final_cfd_time: the final "
           "evaluation. The steady base flow is the floor: no shedding at all. Each "
           "controller reruns with `c = load_controller(path); simulate(T, controller=c, "
           f"config=c.config, control_start={ep['t_on']:g})`.")
    R.table(m_rows, caption="Methods by sustained drag reduction (%), final evaluation")
    if figs["final"] is not None:
        R.figure(figs["final"], "Final evaluations: C_D/C_D0 of each method's best controller")
    if figs["flow"] is not None:
        R.figure(figs["flow"], "Vorticity: uncontrolled and best controlled wake")
    if r_rows:
        ref = res.reference
        R.text(f"CFD-side reference (no ROM): {ref['n_cfd']} CFD evaluations, "
               f"{ref['flow_time']:.0f} CFD time units; golden-section search of the "
               f"opposition gain over 0 < |K| < {ref['k_max']:g}, then Nelder-Mead on "
               "(k1, k2) from the best gain. wake_cost_ratio: the ROMs' objective (wake cost "
               "of up1, up2 over the ROM window) measured in each run, over the uncontrolled "
               "one; its rank correlation with the sustained drag reduction over these laws "
               f"(Spearman) is {res.reference.get('cost_alignment', float('nan')):.3g}.")
        R.table(r_rows, caption="CFD-side search: every evaluation (sustained window)")
    g_rows = ss.gain_search_rows(_all_loops(res))
    if g_rows:
        ad = cfg["adaptive"]
        R.text("The flow's optimum along each loop's gain ray: the loop's best law scaled, "
               f"Q = g pi(y), run in the CFD at {ad['gain_search']} points of a golden-section "
               f"search over {ad['gain_range'][0]:g} <= g <= {ad['gain_range'][1]:g} (g = 1: "
               "the loop's own deployment). It measures how far the ROM's choice of the "
               "law's amplitude is from the flow's best for the same shape; the method rows "
               "'... + CFD gain' are these laws, their design CFD time includes the search.")
        write_table(g_rows, tables / "gain_search")
        R.table(g_rows, caption="Gain-ray search in the CFD (sustained window of each run)")
    R.heading("1. Uncontrolled flow")
    R.text(f"C_D0 = {res.cd0:.4f} (mean over the {cfg['episode']['duration']:g}-unit "
           f"uncontrolled episode; {res.cd0_metric_window:.4f} over the metric window "
           f"{cfg['episode']['metric_t0']:g} < t < {cfg['episode']['metric_t1']:g}).")
    R.heading("2. SS-ROM")
    lay = res.layout
    R.text(f"State: the streamwise velocity ('{lay['components']}') at the 47 sensors of the "
           f"0.45 <= x <= 2.5, |y| <= 0.75 grid, mean-subtracted; up1, up2 are grid points; "
           f"not on the grid and added to the state: {', '.join(lay['augmented']) or 'none'} "
           f"(r = {lay['r']}). OpInf (6th-order derivatives); the relative ridge parameter is "
           f"chosen among {cfg['ss_rom']['reg_rel']} by the multi-start rollout error over "
           f"{cfg['ss_rom']['val_horizon']:g} time units: {res.rom0_meta['reg_rel']:g} "
           f"(uncontrolled + random, rollout error {res.rom0_meta['rollout_error']:.3g}), "
           f"{res.rom1_meta['reg_rel']:g} (D0, {res.rom1_meta['rollout_error']:.3g}).")
    R.table(rom_rows, caption="ROMs: OpInf residual, spectral abscissa, relative error of the "
            "open-loop prediction of up1, up2 over the record")
    R.heading("3. Opposition controller a = K (u1 - u2)")
    kb = sm["K_bound"]
    R.text(f"Designed on the linear ROM (uncontrolled + random input). The wake cost falls "
           f"with |K| on the opposition side (sign {np.sign(sm['K']):+.0f}) up to "
           f"K = {sm['K_best_sweep']:.4g} on the sweep; the ROM bound is K = {kb:.4g} "
           f"(criterion: {sm.get('bound_criterion')}; paper: unstable above 85 in its "
           f"units); on this ROM K = {sm['K']:.4g} (= {cfg['gain']['margin']:g} x bound; paper: "
           f"80). {_robust_text(res, cfg)} Chosen K = {res.K_chosen:.4g}, "
           f"ROM wake cost {sm['J_K'] / sm['J0']:.3g} x uncontrolled. CFD: C_D/C_D0 = "
           f"{res.opp_metric[0]:.4f} (drag reduction {100 * (1 - res.opp_metric[0]):.2f} "
           f"%) with K, and with K = {sm['K_over']:.4g} above the bound: "
           + (f"diverged ({res.over_meta['diverged']}), as the paper's K = 85 did."
              if res.over_meta.get("diverged")
              else f"C_D/C_D0 = {res.over_metric[0]:.4f}: unlike the paper's K = 85 it did "
                   f"not diverge, so the linear ROM's bound does not carry over to the CFD "
                   f"here (the linear ROM of the limit cycle is itself unstable, spectral "
                   f"abscissa {sm['level']:.3g} without control)."))
    R.figure(figs["gain"], "Opposition control: ROM sweep, stability bound, CFD drag")
    R.heading("4. NODE correction and adaptive loops (SS-ROM)")
    nm = res.node_meta
    R.text(f"NODE trained on D0 = [uncontrolled, opposition] (open loop): {nm['epochs_run']} "
           f"epochs ({nm['epoch_s']:.3g} s each), loss {res.node['loss'][0]:.4g} -> "
           f"{nm['best_loss']:.4g}; relative up error linear vs NODE: uncontrolled "
           f"{acc['uncontrolled']['linear']['rel_error']:.3g} vs "
           f"{acc['uncontrolled']['node']['rel_error']:.3g}, opposition "
           f"{acc['opposition']['linear']['rel_error']:.3g} vs "
           f"{acc['opposition']['node']['rel_error']:.3g}. The adaptive loops start from this "
           "model.")
    R.figure(figs["ss_accuracy"], "Linear vs NODE-corrected SS-ROM against the CFD (up1, up2)")
    ad = cfg["adaptive"]
    t_cost = float(ad.get("cost_t0", 0.0)) or float(ep["t_on"])
    R.text(f"Adaptive loop: {res.adaptive_status}. The policy's cost on the ROM: "
           + ("the fluctuation of up1, up2 about their own mean over the window, "
              "int (up - <up>)^2 dt (adaptive.cost = 'fluctuation'; the paper's "
              "int up^2 dt, up the velocity minus its uncontrolled mean, also charges a "
              "change of the mean wake, which a drag-reducing control makes)"
              if ad.get("cost") == "fluctuation" else
              "the paper's int (up1^2 + up2^2) dt, up the velocity minus its uncontrolled "
              "mean (adaptive.cost = 'paper')")
           + f", from t = {t_cost:g} to the end of the ROM horizon.")
    if ep_rows:
        R.table(ep_rows, caption="Per-episode drag C_D/C_D0 of every loop (sustained window "
                "and the paper's)")
    if h_rows:
        R.text("Held-out check of the ROM: the ROM of episode k (trained before deployment k) "
               "predicts deployment k's CFD data, which it has not seen: relative error of "
               "up1, up2 in open loop from the recorded actuation, and the ROM cost it "
               "predicted for the deployed policy over the cost measured in the CFD (below 1: "
               "the ROM was over-optimistic).")
        R.table(h_rows, caption="ROM on the next (held-out) deployment")
    if figs["episodes"] is not None:
        R.figure(figs["episodes"], "Mean drag per episode (paper figure: OL vs mixed)")
    for p in figs["losses"]:
        R.figure(p, "ROM and policy losses per episode")
    for p in figs["best"]:
        R.figure(p, p.stem.replace("_", " "))
    R.heading("5. POD-ROM")
    if pod:
        R.text(f"Two-stage POD of the uncontrolled and opposition snapshots: r_a = "
               f"{pod['basis_meta']['r_a']}, r_c = {pod['basis_meta']['r_c']}, "
               f"{pod['basis_meta']['n_dof']} velocity values per snapshot, base = uncontrolled "
               f"mean; up and the feedback from the coefficients by least squares (residual "
               f"{pod['res_perf']:.3g} and {pod['res_fb']:.3g}). Adaptive loop: "
               f"{metrics['pod']['adaptive_status']}.")
        R.figure(figs["pod"], "POD-ROM accuracy at up1, up2")
    else:
        R.text("POD-ROM disabled in this configuration.")
    R.heading("6. Model-free DRL (TD3, SAC)")
    R.text(f"DRL comparison: {drl_status}."
           + (f" {cfg['drl']['episodes']} episodes of {cfg['drl']['episode_duration']:g} "
              f"time units per algorithm, reward '{cfg['drl']['reward']}'; the drag "
              "reduction is that of the best episode's mean C_D over the whole episode "
              "(the environment's own episodes, not the 30 < t < 45 window of the loops), and "
              "their CFD time is not in the total above." if drl_metrics else ""))
    if drl_metrics:
        R.table([{"algorithm": a.upper(), **{k: drl_metrics[a][k] for k in
                                             ("best_episode", "best_drag_reduction",
                                              "wall_time", "env_steps")}}
                 for a in ("td3", "sac") if a in drl_metrics], caption="DRL baselines")
    for p in drl_figs:
        if Path(p).suffix == ".png" and Path(p).exists():
            R.figure(p, Path(p).stem.replace("_", " "))
    sra.write_appendix_sections(R, res, tables, _all_loops(res))
    R.heading("7. Against the paper")
    R.table(s_rows, caption="Best drag reduction (%) against the paper's")
    R.table(wall_rows, caption="Wall times (s)")
    R.heading("Configuration")
    R.text("The full configuration is in config.toml; every number above was produced by it.")
    R.write()
    return metrics
