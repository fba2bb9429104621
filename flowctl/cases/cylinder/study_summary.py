"""The method ranking of the cylinder study: sustained drag, CFD cost, held-out ROM scores.

Used by :func:`flowctl.cases.cylinder.study_report.write_outputs`. Methods are ranked by the
sustained drag ``C_D / C_D0`` of the final (long) evaluation of each method's best controller,
reloaded from its controller file; the paper's window ``30 < t < 45`` is given beside it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["method_rows", "method_metrics", "heldout_rows", "reference_rows", "fig_final",
           "fig_flow_field", "provenance_text", "RANKED_BY"]

#: how the study ranks methods (stated in the report and in metrics.json)
RANKED_BY = ("sustained drag: mean C_D/C_D0 of the final evaluation of each method's best "
             "controller (reloaded from controllers/<method>.pt) over sustained_t0 < t < "
             "final_duration")


def _pct(m: float) -> float:
    return 100.0 * (1.0 - m) if np.isfinite(m) else float("nan")


def provenance_text(res: Any) -> str:
    """The report's sentence naming the cached states the results rest on.

    Every episode starts from the developed-shedding state, and the steady-flow floor is the
    cached base flow; both are files of the case cache, which another machine may recompute
    with different round-off, so the report names them by file and SHA-256.

    Parameters
    ----------
    res : CylinderResults
        Results of the study pipeline (``developed``, ``base_flow``).

    Returns
    -------
    str
        Markdown text.
    """
    def name(d: Any) -> str:
        d = d or {}
        if not d.get("file"):
            return "not recorded"
        return f"`{d['file']}` (SHA-256 `{d.get('sha256') or 'no file'}`)"

    return ("Cached states the results rest on (case cache): developed shedding state "
            f"{name(res.developed)}; steady base flow {name(res.base_flow)}.")


def method_rows(res: Any) -> list[dict[str, Any]]:
    """One row per method, best sustained drag reduction first, plus the steady-flow floor.

    Parameters
    ----------
    res : CylinderResults
        Results of the study pipeline (``final``, ``base_flow``).

    Returns
    -------
    list of dict
        ``method``, ``sustained_reduction_pct`` (final run), ``window``,
        ``paper_window_reduction_pct`` (the same run, the paper's window),
        ``design_cfd_time`` (CFD time units of design and training), ``final_cfd_time``,
        ``controller``, ``where``.
    """
    rows = []
    for name, f in res.final.items():
        rows.append({"method": name, "sustained_reduction_pct": _pct(f["sustained"]),
                     "window": f"{f['sustained_t0']:g}-{f['sustained_t1']:g}",
                     "paper_window_reduction_pct": _pct(f["paper"]),
                     "design_cfd_time": f["design_flow_time"], "final_cfd_time": f["flow_time"],
                     "controller": f["controller"], "where": f["note"]})
    rows.sort(key=lambda r: -r["sustained_reduction_pct"]
              if np.isfinite(r["sustained_reduction_pct"]) else np.inf)
    bf = res.base_flow
    if bf:
        rows.append({"method": "steady base flow (floor, no shedding)",
                     "sustained_reduction_pct": _pct(bf["cd_over_cd0"]), "window": "steady",
                     "paper_window_reduction_pct": float("nan"), "design_cfd_time": float("nan"),
                     "final_cfd_time": float("nan"), "controller": "",
                     "where": f"C_D = {bf['cd']:.4f} (SFD, converged {bf['converged']})"})
    return rows


def method_metrics(res: Any) -> dict[str, dict[str, Any]]:
    """``metrics.json`` entries per method (see :func:`method_rows`).

    Parameters
    ----------
    res : CylinderResults

    Returns
    -------
    dict
        Method name -> ``best_sustained_drag_reduction`` (fraction), ``sustained_window``
        ``[t0, t1]``, ``paper_window_drag_reduction``, ``controller``, ``design_cfd_time_units``,
        ``final_cfd_time_units``, ``reproduction_max_abs_cd``.
    """
    out = {}
    for name, f in res.final.items():
        out[name] = {"best_sustained_drag_reduction": 1.0 - f["sustained"],
                     "sustained_window": [f["sustained_t0"], f["sustained_t1"]],
                     "paper_window_drag_reduction": 1.0 - f["paper"],
                     "controller": f["controller"],
                     "design_cfd_time_units": f["design_flow_time"],
                     "final_cfd_time_units": f["flow_time"],
                     "reproduction_max_abs_cd": f["reproduction_max_abs"],
                     "diverged": f["diverged"]}
    return out


def heldout_rows(loops: dict[str, Any]) -> list[dict[str, Any]]:
    """Per loop and episode: the ROM's error on the deployment it had not seen, cost ratio.

    Parameters
    ----------
    loops : dict
        The adaptive loops by name.

    Returns
    -------
    list of dict
    """
    rows = []
    for name, run in loops.items():
        for e in run["episodes"]:
            h = e.get("heldout") or {}
            rows.append({"loop": name, "episode": e["index"], "training_mode": e["mode"],
                         "heldout_up_error": h.get("heldout_error", float("nan")),
                         "rom_cost_predicted": h.get("rom_cost_pred", float("nan")),
                         "cost_measured": h.get("cost_measured", float("nan")),
                         "predicted_over_measured": h.get("cost_ratio", float("nan"))})
    return rows


def gain_search_rows(loops: dict[str, Any]) -> list[dict[str, Any]]:
    """Per loop: its best law at ``g = 1`` and every CFD run of its gain-ray search.

    Parameters
    ----------
    loops : dict
        Loop name -> loop result (with ``gain_search`` when the search ran).

    Returns
    -------
    list of dict
        ``loop``, ``scale`` (``g``), ``sustained_reduction_pct`` (episode's sustained
        window), ``paper_window_reduction_pct``, ``cfd_time``, ``chosen``; empty when no
        loop ran a search.
    """
    rows: list[dict[str, Any]] = []
    for name, run in loops.items():
        gs = run.get("gain_search")
        if gs is None:
            continue
        best = run["episodes"][run["best_index"]]
        pw = best["info"].get("deploy", {}).get("metric_paper_window", float("nan"))
        pts = [{"scale": 1.0, "sustained": float(run["best_metric"]), "paper": float(pw),
                "flow_time": 0.0}] + list(gs["evaluations"])
        for r in sorted(pts, key=lambda r: r["scale"]):
            rows.append({"loop": name, "scale": r["scale"],
                         "sustained_reduction_pct": _pct(r["sustained"]),
                         "paper_window_reduction_pct": _pct(r["paper"]),
                         "cfd_time": r["flow_time"],
                         "chosen": bool(abs(r["scale"] - gs["scale"]) < 1e-12)})
    return rows


def reference_rows(ref: dict[str, Any] | None) -> list[dict[str, Any]]:
    """Every CFD evaluation of the CFD-side search, in order.

    Parameters
    ----------
    ref : dict or None
        :func:`flowctl.cases.cylinder.study_reference.cfd_reference`'s result.

    Returns
    -------
    list of dict
    """
    if not ref:
        return []
    return [{"n": i, "stage": r["stage"], "k1": r["k1"], "k2": r["k2"],
             "sustained_reduction_pct": _pct(r["sustained"]),
             "paper_window_reduction_pct": _pct(r["paper"]),
             "wake_cost_ratio": float(r.get("wake_cost_ratio", float("nan"))),
             "cfd_time": r["flow_time"]}
            for i, r in enumerate(ref["evaluations"])]


def fig_final(root: Path, res: Any, cfg: dict[str, Any], save: Any) -> Path | None:
    """Drag histories of the final evaluations against the uncontrolled and the floor.

    Parameters
    ----------
    root : Path
        Run directory.
    res : CylinderResults
    cfg : dict
    save : callable
        ``save(fig, stem) -> Path``.

    Returns
    -------
    Path or None
    """
    fin = res.final
    if not fin:
        return None
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4.5), layout="constrained")
    ax = fig.subplots()
    cd0 = res.cd0
    ax.plot(res.unc["t_full"], np.asarray(res.unc["cd_full"]) / cd0, "k", lw=0.7,
            label="uncontrolled")
    for name, f in fin.items():
        ax.plot(f["t"], np.asarray(f["cd"]) / cd0, lw=0.8,
                label=f"{name}: {_pct(f['sustained']):.1f} %")
    if res.base_flow:
        ax.axhline(res.base_flow["cd_over_cd0"], color="k", ls="--", lw=0.8,
                   label="steady base flow")
    ep = cfg["episode"]
    ax.axvspan(ep["sustained_t0"], ep["final_duration"], color="0.9", zorder=0,
               label="sustained window")
    ax.axvspan(ep["metric_t0"], ep["metric_t1"], color="0.8", zorder=0, label="paper's window")
    ax.set(xlabel="t (D/U)", ylabel="C_D / C_D0",
           title="Final evaluation of each method's best controller (reloaded)")
    ax.legend(fontsize=7, ncol=2)
    return save(fig, root / "figures" / "final_drag")


def fig_flow_field(root: Path, res: Any, case: Any, best: str | None,
                   t_on: float, save: Any) -> Path | None:
    """Vorticity of the uncontrolled wake and of the best controller's wake at its end.

    Parameters
    ----------
    root : Path
    res : CylinderResults
    case : CylinderConfig
    best : str or None
        The best method's name.
    t_on : float
        Switch-on time (the uncontrolled picture's time).
    save : callable
        ``save(fig, stem) -> Path``.

    Returns
    -------
    Path or None
        None when the renderer or a state is missing.
    """
    try:
        from flowctl.cases.cylinder.render import vorticity_figure
    except ImportError:
        return None
    from flowctl.cases.cylinder.flow import get_case
    from flowctl.cases.solver import SolverState

    fin = res.final
    if best is None or best not in fin or not fin[best].get("state") \
            or not Path(res.state_on).exists():
        return None
    s0 = SolverState.load(res.state_on)
    s1 = SolverState.load(fin[best]["state"])
    grid = get_case(case).grid
    fig = vorticity_figure(grid, [
        {"u": s0.u, "v": s0.v, "title": f"uncontrolled, t = {t_on:g}"},
        {"u": s1.u, "v": s1.v, "q": fin[best]["q_last"],
         "title": f"{best}, t = {float(fin[best]['t'][-1]):.0f}"}], q_max=case.q_max)
    return save(fig, root / "figures" / "flow_field")
