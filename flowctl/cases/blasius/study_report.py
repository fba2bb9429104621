"""Figures, tables, report and ``metrics.json`` of the Blasius study (:mod:`.study`).

Figures are written as PNG and PDF (matplotlib, Agg), tables as Markdown and CSV; the report
is Markdown plus one self-contained HTML page (:class:`flowctl.report.Report`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flowctl.cases._study import ResultFields, RunInfo, StudyContext
from flowctl.cases.blasius.reference import PAPER_H2, PAPER_SENSOR
from flowctl.cases.blasius.study_episodes import fig_episodes
from flowctl.cases.blasius.study_steps import era_plant
from flowctl.cases.blasius.study_summary import (
    band_table,
    design_text,
    distance_to_optimum,
    flow_run_counts,
    margin_columns,
    margins_cell,
    optimum_metrics,
    optimum_text,
    order_paragraphs,
    sensor_neighbour_rows,
    sensor_rows,
    verdict_text,
)
from flowctl.runstore import write_json
from flowctl.tables import write_table

__all__ = ["BlasiusResults", "write_outputs", "controller_rows", "distance_to_optimum"]


#: A stored step as the runner returns it: (arrays, meta).
Step = tuple[dict[str, Any], dict[str, Any]]


@dataclass(frozen=True)
class BlasiusResults(ResultFields):
    """What the Blasius study's pipeline hands to the report (:func:`write_outputs`).

    Steps are ``(arrays, meta)`` as stored (:class:`flowctl.steps.StepRunner`); batches are
    dicts of steps by name. Time in delta*_0/U, frequencies F = omega / Re.

    Attributes
    ----------
    Y : ndarray, shape (2, 2, N)
        The flow's Markov parameters, outputs [y_fb, z_p] by inputs [w, a].
    b1, b2, b3, b4 : dict of str to Step
        The four batches of flow runs (impulse/developed; controlled, episode 1, baselines'
        closed loops; episode 2, K_p sweep, designs' closed loops; moved sensors).
    era : Step
        The ERA-ROM (``Y_era``, ``fit_error_channels``; meta ``n_states``, ``fit_error``).
    kp_era, kp_ep2, kp_unstable, kps : dict, float, float, ndarray (n_kp,)
        The gain designed on the ERA-ROM (``kp``, ``ratio``), episode 2's gain, the first
        gain the episode-1 ROM predicts unstable, the gains of the single-frequency scan.
    baselines, designs, sensors, optimum : dict of int to Step
        ERA + systune baselines, ROM designs, sensor co-optimisations, flow optima by order.
    bound, robust : Step or None
        The H2-optimal controller of the ERA-ROM and its robust (regularised) member.
    episodes, roms : dict of int to list of dict, list of dict
        The adaptive design's episodes by order; the frequency-specific OpInf-ROMs.
    rom1, rom2, rom1_meta, rom2_meta : dict or None
        The OpInf-ROMs after episodes 1 and 2 and their fits (None: episode 2 diverged).
    Fs : ndarray, shape (n_F,)
        Design frequencies.
    F1, T1, Aref1, Jref1, scale1 : float
        The single-frequency problem: frequency, period, uncontrolled amplitude and cost,
        signal scale.
    sweep_era, sweep_rom1, sweep_rom2 : dict or None
        ``J1``, ``J2``, ``A`` against ``kps`` on the ERA-ROM and the episode-1 and -2 ROMs.
    flow_sweep : list of dict
        The flow runs of the K_p sweep (``kp``, ``t``, ``z``, ``J1``, ``J2``, ``A``,
        ``growth``, ``diverged``).
    z_unstable : dict of str to ndarray
        z_p at the unstable gain predicted by each model.
    dev1, ep1, ep2 : dict, Step
        The developed run and episodes 1 and 2 of the single-frequency problem.
    refs, scales, periods : list of (A_ref, J_ref), ndarray (n_F,), ndarray (n_F,)
        The uncontrolled flow's amplitude and cost, cost scales, periods at each design F.
    band : list of dict
        A/A_ref under K0 at the design frequencies: flow, ERA-ROM, OpInf-ROMs.
    sensor_neighbours : Step or None
        Flow H2 at the sensor's neighbouring positions (:mod:`.study_sensor`).
    sensor_accept, sensors_position : dict of int to Step, optional
        Per order the point of the sensor moves the flow accepted, and the ROMs' move of
        the position alone (controller held).
    """

    Y: np.ndarray
    b1: dict[str, Step]
    b2: dict[str, Step]
    b3: dict[str, Step]
    b4: dict[str, Step]
    era: Step
    kp_era: dict[str, Any]
    kp_ep2: float
    kp_unstable: float
    kps: np.ndarray
    baselines: dict[int, Step]
    bound: Step | None
    robust: Step | None
    designs: dict[int, Step]
    sensors: dict[int, Step]
    optimum: dict[int, Step]
    episodes: dict[int, list[dict[str, Any]]]
    roms: list[dict[str, Any]]
    rom1: dict[str, Any]
    rom2: dict[str, Any] | None
    rom1_meta: dict[str, Any]
    rom2_meta: dict[str, Any] | None
    Fs: np.ndarray
    F1: float
    T1: float
    Aref1: float
    Jref1: float
    scale1: float
    sweep_era: dict[str, Any]
    sweep_rom1: dict[str, Any]
    sweep_rom2: dict[str, Any] | None
    flow_sweep: list[dict[str, Any]]
    z_unstable: dict[str, np.ndarray]
    dev1: dict[str, Any]
    ep1: Step
    ep2: Step
    refs: list[tuple[float, float]]
    scales: np.ndarray
    periods: np.ndarray
    band: list[dict[str, Any]]
    sensor_neighbours: Step | None = None
    sensor_accept: dict[int, Step] | None = None
    sensors_position: dict[int, Step] | None = None


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, stem: Path) -> Path:
    from flowctl.plots import save_figure

    return save_figure(fig, stem)


def _fmt(x: Any, digits: int = 4) -> str:
    if x is None:
        return "-"
    if isinstance(x, str):
        return x
    x = float(x)
    if not np.isfinite(x):
        return str(x)
    return f"{x:.{digits}g}"


# ----------------------------------------------------------------------------- controllers
def controller_rows(cfg: dict, res: BlasiusResults) -> tuple[list[dict], np.ndarray]:
    """Every controller's flow verdict: normalised H2 and stability from its impulse response.

    Parameters
    ----------
    cfg : dict
        Study configuration.
    res : BlasiusResults
        Results of the study pipeline.

    Returns
    -------
    rows : list of dict
        One per controller: ``name``, ``method``, ``order``, ``sample_time``, ``b``, ``a``,
        ``h2_normalized_flow``, ``stable_in_flow``, ``evidence``, ``tail_share``, ``z``.
    z_unc : ndarray, shape (N,)
        The uncontrolled impulse response of z_p.
    """
    from flowctl.cases.blasius.study_verdict import flow_stability
    from flowctl.norms import normalized_h2

    cdt = cfg["impulse"]["sample_dt"]
    tol = cfg["h2"]["tail_tol"]
    unc_arr, unc_meta = res.b1["impulse_w"]
    z_unc = np.asarray(unc_arr["y"][1], float)
    rows = []

    def add(name: str, method: str, order: int, b: Any, a: Any, run: Any) -> None:
        row: dict[str, Any] = {"name": name, "method": method, "order": order,
                               "sample_time": cdt,
                               "b": None if b is None else [float(x) for x in np.ravel(b)],
                               "a": None if a is None else [float(x) for x in np.ravel(a)]}
        if run is None:
            row.update(h2_normalized_flow=None, stable_in_flow=None, evidence="not run",
                       tail_share=None, z=None)
        else:
            arr, meta = run
            z = np.asarray(arr["y"][1], float)
            st = flow_stability(z, meta.get("diverged"), tol)
            h = (normalized_h2(z, z_unc, cdt, on_tail="ignore") * np.sqrt(1.0 + st["extra"])
                 if st["stable"] else float("inf"))
            row.update(h2_normalized_flow=h, stable_in_flow=st["stable"], evidence=st["evidence"],
                       tail_share=st["tail_share"], z=z)
        rows.append(row)

    add("uncontrolled", "none", 0, None, None, res.b1["impulse_w"])
    clir = {**res.b2, **res.b3, **res.b4}
    for n, (arr, meta) in sorted(res.baselines.items()):
        if meta.get("ok"):
            add(f"ERA+systune K{n}", "fixed_order_h2 on the ERA-ROM", n, arr["b"], arr["a"],
                clir.get(f"clir_baseline_K{n}"))
        else:
            rows.append({"name": f"ERA+systune K{n}", "method": "fixed_order_h2 on the ERA-ROM",
                         "order": n, "sample_time": cdt, "b": None, "a": None,
                         "h2_normalized_flow": None, "stable_in_flow": None,
                         "evidence": f"design failed: {meta.get('error')}", "tail_share": None,
                         "z": None})
    for n, (arr, _) in sorted(res.designs.items()):
        add(f"ROM design K{n}", "Adam on the frequency-specific OpInf-ROMs", n, arr["b"],
            arr["a"], clir.get(f"clir_design_K{n}"))
    if res.bound is not None and res.bound[1].get("ok"):
        add("H2-optimal (ERA-ROM)", "h2_optimal, full order", int(res.bound[1]["order"]),
            None, None, clir.get("clir_h2_optimal"))
    elif res.bound is not None:
        rows.append({"name": "H2-optimal (ERA-ROM)", "method": "h2_optimal, full order",
                     "order": None, "sample_time": cdt, "b": None, "a": None,
                     "h2_normalized_flow": None, "stable_in_flow": None,
                     "evidence": f"design failed: {res.bound[1].get('error')}",
                     "tail_share": None, "z": None})
    rob = res.robust
    if rob is not None and rob[1].get("ok"):
        add("H2-optimal robust (ERA-ROM)", f"h2_optimal, rho = {rob[1]['rho']:g}, the best "
            "of the family stable in the flow", int(rob[1]["order"]), None, None,
            clir.get("clir_h2_robust"))
    for n, (arr, meta) in sorted(res.optimum.items()):
        if meta.get("ok"):
            add(f"flow optimum K{n}", f"direct search in the flow ({meta['evaluator']})", n,
                arr["b"], arr["a"], clir.get(f"clir_optimum_K{n}"))
    for n, (arr, _) in sorted(res.sensors.items()):
        add(f"ROM design K{n} + moved sensor", "Adam on controller and sensor position", n,
            arr["b"], arr["a"], clir.get(f"clir_sensor_K{n}"))
    opt = {r["order"]: r["h2_normalized_flow"] for r in rows
           if r["name"].startswith("flow optimum") and r["stable_in_flow"]}
    for r in rows:
        r["distance_to_flow_optimum"] = distance_to_optimum(r, opt)
    return rows, z_unc


# ----------------------------------------------------------------------------- figures
def _fig_impulse(root: Path, res: BlasiusResults, cdt: float) -> Path:
    plt = _plt()
    Y, Ye = res.Y, res.era[0]["Y_era"]
    t = np.arange(Y.shape[-1]) * cdt
    fig, axs = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    for j, inp in enumerate(("w", "a")):
        for i, outp in enumerate(("y_fb", "z_p")):
            ax = axs[i, j]
            ax.plot(t, Y[i, j], "k-", lw=1.2, label="flow")
            ax.plot(t, Ye[i, j], "r--", lw=1.0, label="ERA-ROM")
            ax.set_title(f"{inp} -> {outp}")
            if i == 1:
                ax.set_xlabel("t")
    axs[0, 0].legend()
    fig.suptitle("Impulse responses (Markov parameters): flow vs ERA-ROM")
    return _save(fig, root / "figures" / "impulse_responses")


def _fig_kp(root: Path, res: BlasiusResults, cfg: dict) -> Path:
    plt = _plt()
    kps = res.kps
    fig, axs = plt.subplots(2, 2, figsize=(11, 8), layout="constrained")
    models = [("ERA-ROM", res.sweep_era, "b-o"), ("OpInf-ROM episode 1", res.sweep_rom1,
                                                      "g-s")]
    if res.sweep_rom2 is not None:
        models.append(("OpInf-ROM episode 2", res.sweep_rom2, "m-^"))
    fl = res.flow_sweep
    kf = np.array([r["kp"] for r in fl])
    j1f = np.array([r["J1"] for r in fl], float)
    j2f = np.array([r["J2"] for r in fl], float)
    af = np.array([r["A"] for r in fl], float)
    for name, sw, sty in models:
        J1ref = sw["J1"][0]
        A_ref = sw["A"][0]
        axs[0, 0].plot(kps, sw["J1"] / J1ref, sty, ms=4, label=name)
        axs[0, 1].semilogy(kps, np.maximum(sw["J2"], 1e-16), sty, ms=4, label=name)
        axs[1, 1].plot(kps, sw["A"] / A_ref, sty, ms=4, label=name)
    # flow: J_ref and A_ref from the uncontrolled run (scaled units: J1_ref = 0.5 A^2/A^2...)
    jref_flow = res.Jref1 / (res.scale1 ** 2)
    axs[0, 0].plot(kf, j1f / jref_flow, "k*", ms=10, label="flow")
    axs[0, 1].semilogy(kf, np.maximum(j2f, 1e-16), "k*", ms=10, label="flow")
    axs[1, 1].plot(kf, af / res.Aref1, "k*", ms=10, label="flow")
    axs[0, 1].axhline(cfg["design"]["j2_th"], color="gray", ls=":", label="J2_th")
    axs[0, 0].set_ylabel("J1 / J_ref")
    axs[0, 1].set_ylabel("J2 (scaled)")
    axs[1, 1].set_ylabel("A / A_ref")
    for ax in (axs[0, 0], axs[0, 1], axs[1, 1]):
        ax.set_xlabel("K_p")
        ax.set_ylim(bottom=0 if ax is not axs[0, 1] else None)
        ax.legend(fontsize=7)
    for ax in (axs[0, 0], axs[1, 1]):
        ax.set_ylim(0, 3)
    ax = axs[1, 0]
    ku = res.kp_unstable
    t_on = cfg["timeline"]["t_on"]
    for r in fl:
        if np.isclose(r["kp"], ku):
            ax.plot(r["t"], r["z"], "k-", lw=1.2, label="flow")
    rom_dt = cfg["design"]["rom_dt"]
    cdt = cfg["impulse"]["sample_dt"]
    for name, z in res.z_unstable.items():
        dt = cdt if name == "ERA-ROM" else rom_dt
        ax.plot(t_on + dt * np.arange(len(z)), z, "--", lw=1.0, label=name)
    ax.set_title(f"z_p at K_p = {ku:.4g} (predicted unstable)")
    ax.set_xlabel("t")
    zf = [r["z"] for r in fl if np.isclose(r["kp"], ku)]
    if zf and zf[0].size:
        lim = 5 * max(np.max(np.abs(zf[0])), 1e-300)
        ax.set_ylim(-lim, lim)
    ax.legend(fontsize=7)
    fig.suptitle(f"Single-frequency problem, F = {res.F1:.3g}: ROM accuracy against K_p")
    return _save(fig, root / "figures" / "kp_sweep")


def _fig_bode(root: Path, rows: list[dict], names: list[str], stem: str, title: str,
              cdt: float, Re: float) -> Path | None:
    from flowctl.plots import bode

    # only loops that are stable in the flow have a frequency response to draw
    sel = [r for r in rows if r["name"] in names and r["stable_in_flow"]
           and r["z"] is not None and r["z"].size > 1 and np.all(np.isfinite(r["z"]))]
    if not sel:
        return None
    F = np.logspace(np.log10(1e-5), np.log10(3e-4), 300)
    fig = bode([r["z"] for r in sel], labels=[r["name"] for r in sel], freq="F", Re=Re,
               dt=cdt, omega=F * Re, title=title)
    return _save(fig, root / "figures" / stem)


def _fig_ir(root: Path, rows: list[dict], cdt: float) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, 4.5))
    for r in rows:
        if r["z"] is None or r["z"].size < 2 or "moved" in r["name"]:
            continue
        z = r["z"]
        ax.plot(np.arange(z.size) * cdt, z, lw=1.0, label=r["name"])
    ax.set_xlabel("t")
    ax.set_ylabel("z_p")
    ax.set_title("Closed-loop impulse responses w -> z_p in the flow")
    zu = rows[0]["z"]
    lim = 1.5 * np.max(np.abs(zu))
    ax.set_ylim(-lim, lim)
    ax.legend(fontsize=7, ncol=2)
    return _save(fig, root / "figures" / "closed_loop_impulse")


def _energy_on_u(arr: dict) -> tuple[np.ndarray, np.ndarray]:
    from scipy.interpolate import griddata

    xy_u, xy_v = np.asarray(arr["xy_u"]), np.asarray(arr["xy_v"])
    ev_u = griddata(xy_v, np.asarray(arr["ev"]), xy_u, method="linear")
    bad = ~np.isfinite(ev_u)
    if np.any(bad):
        ev_u[bad] = griddata(xy_v, np.asarray(arr["ev"]), xy_u[bad], method="nearest")
    return xy_u, np.asarray(arr["eu"]) + ev_u


def _cell_areas(xy: np.ndarray) -> np.ndarray:
    xs, ys = np.unique(xy[:, 0]), np.unique(xy[:, 1])
    hx = np.gradient(xs) if xs.size > 1 else np.ones(1)
    hy = np.gradient(ys) if ys.size > 1 else np.ones(1)
    return hx[np.searchsorted(xs, xy[:, 0])] * hy[np.searchsorted(ys, xy[:, 1])]


def _energy(root: Path, res: BlasiusResults, cfg: dict, flow: Any, best: dict | None, cdt: float
            ) -> tuple[list[Path], dict]:
    plt = _plt()
    unc = res.b1["impulse_w"][0]
    clir = {**res.b2, **res.b3}
    fields = [("uncontrolled", unc)]
    if best is not None:
        key = "clir_design_K" + best["name"].split("K")[-1]
        if key in clir and "eu" in clir[key][0]:
            fields.append((best["name"], clir[key][0]))
    out: dict[str, Any] = {}
    paths = []
    fig, axs = plt.subplots(len(fields), 1, figsize=(10, 2.8 * len(fields)), squeeze=False,
                            layout="constrained")
    xa = float(flow.forcing_a[1])
    totals = {}
    vmax = None
    for ax, (name, arr) in zip(axs[:, 0], fields):
        xy, e = _energy_on_u(arr)
        e = e / cdt ** 2   # per unit white-noise intensity (pulse area cdt)
        if vmax is None:
            vmax = float(np.max(e))
        tc = ax.tricontourf(xy[:, 0], xy[:, 1], e, levels=np.linspace(0, vmax, 21),
                            extend="max")
        fig.colorbar(tc, ax=ax)
        ax.set_title(f"time-averaged perturbation energy e = u^2 + v^2: {name}")
        ax.set_ylabel("y")
        w = _cell_areas(xy) * (xy[:, 0] >= xa)
        totals[name] = float(np.sum(w * e))
    axs[-1, 0].set_xlabel("x")
    paths.append(_save(fig, root / "figures" / "energy_fields"))
    if len(fields) == 2:
        out["energy_reduction_downstream_of_actuator"] = 1.0 - totals[fields[1][0]] / \
            totals["uncontrolled"]
    # r.m.s. u at y = 1 against x for every controller with an energy record
    fig, ax = plt.subplots(figsize=(9, 3.8))
    xy_u = np.asarray(unc["xy_u"])
    ys = np.unique(xy_u[:, 1])
    y1 = ys[np.argmin(np.abs(ys - 1.0))]
    line = np.abs(xy_u[:, 1] - y1) < 1e-12
    order = np.argsort(xy_u[line, 0])
    names = [("uncontrolled", "impulse_w", res.b1)]
    names += [(f"ERA+systune K{n}", f"clir_baseline_K{n}", clir) for n in res.baselines]
    names += [(f"ROM design K{n}", f"clir_design_K{n}", clir) for n in res.designs]
    for label, key, src in names:
        if key not in src or "eu" not in src[key][0]:
            continue
        eu = np.asarray(src[key][0]["eu"])
        if not np.all(np.isfinite(eu)) or np.max(eu) > 1e6 * np.max(unc["eu"]):
            continue
        ax.semilogy(xy_u[line, 0][order], np.sqrt(eu[line][order]) / cdt, lw=1.0, label=label)
    ax.set_xlabel("x")
    ax.set_ylabel(f"r.m.s. u at y = {y1:.3g}")
    ax.axvline(xa, color="gray", ls=":")
    ax.legend(fontsize=7)
    ax.set_title("r.m.s. streamwise velocity at y = 1 (unit white noise in w)")
    paths.append(_save(fig, root / "figures" / "rms_u_y1"))
    out["y_line"] = float(y1)
    return paths, out


def _fig_losses(root: Path, res: BlasiusResults) -> Path:
    plt = _plt()
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, steps in ((axs[0], res.designs), (axs[1], res.sensors)):
        for n, (arr, _) in sorted(steps.items()):
            h = np.asarray(arr["history"], float)
            if h.size:   # an undesigned start has no history
                ax.plot(h / h[0], label=f"K{n}")
    axs[0].set_title("controller design on the nine ROMs: J / J0")
    axs[1].set_title("sensor + controller co-optimisation: J / J0")
    for ax in axs:
        ax.set_xlabel("Adam step")
        ax.legend()
    return _save(fig, root / "figures" / "design_losses")


# ----------------------------------------------------------------------------- outputs
def write_outputs(ctx: StudyContext, res: BlasiusResults, info: RunInfo) -> dict[str, Any]:
    """Write figures, tables, the report and ``metrics.json``; return the metrics.

    Parameters
    ----------
    ctx : StudyContext
        Run directory (``ctx.root``), configuration (``ctx.cfg``, ``ctx.origin``) and the
        flow configuration (``ctx.case``, a BlasiusConfig).
    res : BlasiusResults
        Pipeline results.
    info : RunInfo
        Wall and flow time, reused and computed steps.

    Returns
    -------
    dict
        The metrics written to ``metrics.json``.
    """
    from flowctl.report import Report

    root, cfg, origin, flow = Path(ctx.root), ctx.cfg, ctx.origin, ctx.case
    cdt = cfg["impulse"]["sample_dt"]
    Re = flow.Re
    rows, z_unc = controller_rows(cfg, res)
    margin_columns(rows, era_plant(res.era[0], cdt))   # gain/phase margins on the ERA-ROM
    by = {r["name"]: r for r in rows}
    figs: dict[str, Path | None] = {}
    figs["impulse"] = _fig_impulse(root, res, cdt)
    figs["kp"] = _fig_kp(root, res, cfg)
    orders = sorted(res.designs)
    figs["bode_a"] = _fig_bode(root, rows, ["uncontrolled", "ERA+systune K0", "ROM design K0"],
                               "bode_proportional", "G_zw: uncontrolled and proportional "
                               "controllers", cdt, Re)
    figs["bode_b"] = _fig_bode(root, rows, [f"ROM design K{n}" for n in orders]
                               + ["uncontrolled", "H2-optimal (ERA-ROM)"], "bode_designs",
                               "G_zw: designed controllers and the H2-optimal bound", cdt, Re)
    figs["bode_c"] = _fig_bode(root, rows, [f"ROM design K{n}" for n in orders]
                               + [f"ROM design K{n} + moved sensor" for n in orders],
                               "bode_sensor", "G_zw: initial and optimised sensor position",
                               cdt, Re)
    figs["bode_opt"] = _fig_bode(root, rows, ["uncontrolled"] + [
        f"{m} K{n}" for n in orders for m in ("flow optimum", "ERA+systune", "ROM design")],
        "bode_optimum", "G_zw: flow optimum and designs of each order", cdt, Re)
    figs["ir"] = _fig_ir(root, rows, cdt)
    stable_designs = [r for r in rows if r["name"].startswith("ROM design")
                      and "moved" not in r["name"] and r["stable_in_flow"]]
    best = min(stable_designs, key=lambda r: r["h2_normalized_flow"]) if stable_designs else None
    energy_paths, energy = _energy(root, res, cfg, flow, best, cdt)
    figs["losses"] = _fig_losses(root, res)
    figs["episodes"] = fig_episodes(root, res.episodes, res.optimum)

    # ---- tables
    tdir = root / "tables"
    h2rows = []
    for n in orders:
        b = by.get(f"ERA+systune K{n}")
        d = by.get(f"ROM design K{n}")
        paper_b, paper_d = PAPER_H2.get(n, ("-", None))

        def dist(r: dict | None) -> str:
            v = None if r is None else r.get("distance_to_flow_optimum")
            if v is None:
                return "-"
            return f"{100 * v:+.2f} %" if np.isfinite(v) else "unstable"

        def cell(r: dict | None) -> str:
            if r is None:
                return "-"
            if r["stable_in_flow"] is None:
                return r["evidence"]
            return _fmt(r["h2_normalized_flow"]) if r["stable_in_flow"] else "unstable"

        o = by.get(f"flow optimum K{n}")
        h2rows.append({"controller": f"order {n}", "flow optimum": cell(o),
                       "ERA + systune (ours)": cell(b), "ERA + systune to optimum": dist(b),
                       "ERA + systune (paper)": paper_b, "ROM design (ours)": cell(d),
                       "ROM design to optimum": dist(d), "ROM design (paper)": _fmt(paper_d),
                       "margins ERA + systune": margins_cell(b),
                       "margins ROM design": margins_cell(d)})
    for name, label in (("H2-optimal (ERA-ROM)", "H2-optimal bound"),
                        ("H2-optimal robust (ERA-ROM)", "stable bound: H2-optimal robust")):
        if (r := by.get(name)) is not None:   # state-space controllers: one value each
            h2rows.append(dict.fromkeys(h2rows[0], "-") | {
                "controller": f"{label} (order {r['order']})", "ERA + systune (ours)": cell(r)})
    write_table(h2rows, tdir / "h2_table", title="Normalised H2 norms H2/H2,0 of G_zw (flow)")
    ctab = [{"controller": r["name"], "order": r["order"],
             "H2/H2,0 (flow)": r["h2_normalized_flow"], "stable in flow": r["stable_in_flow"],
             "evidence": r["evidence"], "gain margin (ERA-ROM)": r["gain_margin"],
             "phase margin (ERA-ROM, deg)": r["phase_margin"],
             "b": "-" if r["b"] is None else " ".join(f"{x:.6g}" for x in r["b"]),
             "a": "-" if r["a"] is None else " ".join(f"{x:.6g}" for x in r["a"])}
            for r in rows]
    write_table(ctab, tdir / "controllers", title="Controllers and their flow verdicts")
    srows, stext, smetrics = sensor_rows(res, by, PAPER_SENSOR)
    if srows:
        write_table(srows, tdir / "sensor_table", title="Sensor placement (appendix B)")
    nrows, ntext = sensor_neighbour_rows(res)
    if nrows:
        write_table(nrows, tdir / "sensor_neighbours", title="H2/H2,0 at sensor positions")
    era_meta = res.era[1]
    fit = res.era[0]["fit_error_channels"]
    mrows = [{"model": "ERA-ROM", "states": era_meta["n_states"],
              "fit error": era_meta["fit_error"],
              "w->y_fb": fit[0, 0], "w->z_p": fit[1, 0], "a->y_fb": fit[0, 1],
              "a->z_p": fit[1, 1]}]
    write_table(mrows, tdir / "era_fit", title="ERA-ROM fit (relative L2 error of the "
                "Markov parameters)")
    romrows = []
    for i, F in enumerate(res.Fs):
        arr, meta = res.b2[f"controlled_F{i}"]
        romrows.append({"F": float(F), "POD energy captured": meta.get("energy", {}).get(
            "captured"), "A_ref (z_p)": res.refs[i][0]})
    write_table(romrows, tdir / "frequency_roms", title="Frequency-specific ROMs")
    write_table(res.band, tdir / "band_errors", title="A/A_ref of z_p under the baseline "
                "K0 at the design frequencies: flow against the two models")
    kprows = []
    for name, sw in (("ERA-ROM", res.sweep_era), ("OpInf-ROM episode 1", res.sweep_rom1),
                     ("OpInf-ROM episode 2", res.sweep_rom2)):
        if sw is None:
            continue
        for k, j1, j2, A in zip(res.kps, sw["J1"], sw["J2"], sw["A"]):
            kprows.append({"model": name, "K_p": float(k), "J1/J_ref": j1 / sw["J1"][0],
                           "J2": j2, "A/A_ref": A / sw["A"][0]})
    jref = res.Jref1 / res.scale1 ** 2
    for r in res.flow_sweep:
        kprows.append({"model": "flow", "K_p": r["kp"], "J1/J_ref": r["J1"] / jref,
                       "J2": r["J2"], "A/A_ref": r["A"] / res.Aref1,
                       "note": ("diverged" if r["diverged"] else
                                f"last/previous period amplitude {r['growth']:.3g}")})
    write_table(kprows, tdir / "kp_sweep", title="Single-frequency problem against K_p")

    flow_runs = flow_run_counts(res)
    btab = band_table(res.Y, res, cdt, Re)
    write_table(btab, tdir / "band_response", title="|G_zw,cl / G_zw| in the flow against F")
    ep_rows = [dict(r, rom_cost=" -> ".join(f"{c:.4g}" for c in r["rom_cost"]))
               for n in orders for r in res.episodes.get(n, [])]
    if ep_rows:
        write_table(ep_rows, tdir / "design_episodes", title="ROM design per episode (flow "
                    "H2/H2,0)")
    write_table([{"method": k, "flow runs": v["runs"], "what": v["what"]}
                 for k, v in flow_runs.items()], tdir / "flow_runs",
                title="Flow runs each method used")
    # ---- metrics.json
    flow_time = float(info.flow_time_all)
    metrics = {
        "study": "blasius", "config_origin": origin,
        "band_errors": res.band,
        "wall_time_s": float(info.wall_total_s),
        "wall_time_this_invocation_s": float(info.wall_s),
        "flow_time_units": flow_time,
        "flow_time_units_this_invocation": float(info.flow_time_new),
        "era_fit_error": float(era_meta["fit_error"]),
        "era_n_states": int(era_meta["n_states"]),
        "kp_era": float(res.kp_era["kp"]), "kp_episode2": float(res.kp_ep2),
        "controllers": [{k: v for k, v in r.items() if k != "z"} for r in rows],
        "flow_optimum": optimum_metrics(res, by),
        "flow_runs": flow_runs,
        "design_episodes": ep_rows,
        # the start of each order's ROM design and the candidates it was chosen from
        "design_starts": [{"order": n, "start": meta.get("start"),
                           "candidates": meta.get("start_candidates", [])}
                          for n, (_, meta) in sorted(res.designs.items())],
        "energy": energy,
        "sensor": smetrics,
        "sensor_neighbours": {"positions": nrows, "best": (res.sensor_neighbours or ({}, {}))[1]
                              .get("best")},
        "safeguard_fired": {str(n): any(r.get("safeguard_fired") for r in ep)
                            for n, ep in sorted(res.episodes.items())},
        "steps_reused": info.reused, "steps_computed": info.computed,
    }
    write_json(root / "metrics.json", metrics)

    # ---- report
    R = Report("Blasius boundary layer: ROM-based controller design vs ERA + systune", root)
    R.text(f"Configuration: {origin} (written to config.toml). Wall time of the study "
           f"{info.wall_total_s:.1f} s (this invocation {info.wall_s:.1f} s); flow time "
           f"simulated {flow_time:.0f} time units "
           f"(delta*_0/U), {info.flow_time_new:.0f} of them in this invocation; steps reused "
           f"from a previous run: {len(info.reused)}, computed: {len(info.computed)}.")
    R.text(f"Grid: {flow.L_phys:g} x {flow.H:g} physical region (sponge to x = {flow.L:g}), "
           f"dx = {flow.dx:g}, dy_min = {flow.dy_min:g}, dt = {flow.dt:g}; sensors y_fb at "
           f"{tuple(flow.sensor_y)}, z_p at {tuple(flow.sensor_z)}, actuator at x = "
           f"{flow.forcing_a[1]:g}. Controller and ERA sample time {cdt:g} (the paper's 0.0558 is "
           f"not commensurate with our validated solver step); ROM step "
           f"{cfg['design']['rom_dt']:g} (the paper's 50 x 0.0558 = 2.79).")
    R.heading("1. Impulse responses and the ERA-ROM")
    R.text(f"ERA with {era_meta['n_states']} states (requested {era_meta['n_requested']}, "
           f"the paper's 400; {era_meta['n_cap']} Hankel singular values above 1e-10 of the "
           f"largest; order lowered until the realisation is stable; "
           f"{era_meta.get('n_dropped', 0)} near-neutral modes with negligible residues "
           f"removed; spectral radius {era_meta['rho']:.6f}), Hankel stride "
           f"{cfg['era']['stride']}, from "
           f"{res.Y.shape[-1]} Markov parameters; relative L2 fit error "
           f"{era_meta['fit_error']:.3e} over all four channels.")
    R.table(mrows, caption="ERA-ROM fit")
    R.figure(figs["impulse"], "Impulse responses of the flow and of the ERA-ROM")
    R.heading(f"2. Single-frequency problem (F = {res.F1:.3g})")
    e1 = res.ep1[1].get("energy", {})
    kp_list = ", ".join(f"{r['kp']:.4g}" for r in res.flow_sweep)
    R.text(f"Proportional gain designed on the ERA-ROM (minimum steady |G_zw,cl| at F among "
           f"stabilising gains): K_p = {res.kp_era['kp']:.5g} (paper: -191 on its scaling); "
           f"ERA-ROM amplitude ratio {res.kp_era['ratio']:.3g}. Control switched on at "
           f"t = {cfg['timeline']['t_on']:g}; two-stage POD with {cfg['rom']['r_a']} + "
           f"{cfg['rom']['r_c']} modes on {cfg['snapshots']['x_range']} x "
           f"{cfg['snapshots']['y_range']} captures {e1.get('captured', float('nan')):.6f} "
           f"of the snapshot energy (paper: > 0.9999). OpInf-ROM fit residuals: episode 1 "
           f"{_fmt(res.rom1_meta.get('residual'))}, episode 2 "
           f"{_fmt((res.rom2_meta or {}).get('residual'))}; episode-2 gain (best of the "
           f"episode-1 ROM on the scan): "
           f"K_p = {res.kp_ep2:.5g}. Flow runs at K_p = "
           f"{kp_list}; the gain "
           f"{res.kp_unstable:.4g} is the first of the scan the episode-1 ROM predicts "
           f"unstable (J1 > 2 J_ref and J2 > J2_th). J1 and J2 are of u_p / (A_ref n T), "
           f"A_ref the flow's uncontrolled"
           f" amplitude, so that J2_th = {cfg['design']['j2_th']:g} is dimensionless.")
    for r in res.flow_sweep:
        R.text(f"Flow, K_p = {r['kp']:.5g}: J1/J_ref = {_fmt(r['J1'] / jref)}, J2 = "
               f"{_fmt(r['J2'])}, A/A_ref = {_fmt(r['A'] / res.Aref1)}, amplitude of the "
               f"last period over the one before {_fmt(r['growth'])}"
               + (f", diverged at t = {r['diverged'].get('time')}" if r["diverged"] else ""))
    R.figure(figs["kp"], "J1/J_ref, J2, A/A_ref against K_p from the ERA-ROM, the OpInf-ROM "
             "after episodes 1 and 2 and the flow; time history at the unstable gain")
    R.heading("3.-5. Baselines, designs and the H2 table")
    for n, (arr, meta) in sorted(res.baselines.items()):
        if meta.get("ok"):
            R.text(f"ERA + systune K{n}: b = {np.round(arr['b'], 6).tolist()}, a = "
                   f"{np.round(arr['a'], 6).tolist()}; on the ERA-ROM H2/H2,0 = "
                   f"{meta['h2_rom'] / meta['h2_rom_open']:.4g}, spectral radius "
                   f"{meta['rho']:.6f}, IPOPT {meta['status']}.")
        else:
            R.text(f"ERA + systune K{n}: design failed ({meta.get('error')}).")
    for n, (arr, meta) in sorted(res.designs.items()):
        start = meta.get("start")
        why = "; ".join(f"{c['name']} {c['h2_flow']:.4g} in the flow"
                        + ("" if c["feasible"] else f", refused: {c['why']}")
                        for c in meta.get("start_candidates", []))
        head = f"ROM design K{n} (start: {start}; candidates: {why}) " if start else \
            f"ROM design K{n} "
        R.text(head + f"(from b = {np.round(arr['b0'], 6).tolist()}, a = "
               f"{np.round(arr['a0'], 6).tolist()}): b = {np.round(arr['b'], 6).tolist()}, "
               f"a = {np.round(arr['a'], 6).tolist()}; ROM cost {float(meta['J0']):.4g} -> "
               f"{float(meta['J']):.4g} ({meta['stopped']}).")
    R.text(design_text(res, cfg))
    R.table(h2rows, caption="Normalised H2 norms H2/H2,0 of G_zw, measured in the flow; "
            "distance to the flow optimum = design / optimum - 1")
    R.text(optimum_text(metrics["flow_optimum"], cfg))
    if ep_rows:
        R.text("The ROM design as the paper's adaptive loop, episode by episode: Adam on the "
               "frequency-specific OpInf-ROMs from the deployed controller, then the step "
               "towards the ROM design accepted by the flow's H2 (the best of the fractions "
               f"{cfg['design']['fractions']} of the move, 0 = keep the deployed controller).")
        R.table(ep_rows, caption="ROM design per episode: flow H2/H2,0 of the deployed "
                "controller, of the raw ROM design and of the accepted step")
        if figs.get("episodes") is not None:
            R.figure(figs["episodes"], "Flow H2/H2,0 of the ROM designs per episode against "
                     "the flow optimum of their order")
    R.text(order_paragraphs(rows, orders, res.episodes))
    R.text("Where the designs act: |G_zw,cl / G_zw| in the flow (exact closed loops of the "
           "measured open-loop responses) below, in and above the design band. The "
           "frequency-specific ROMs are right in the band (the one-pass ROM design does "
           "attenuate there in the flow); what they cannot see is the amplification their "
           "design causes off the band, which the H2 norm counts.")
    R.table(btab, caption="|G_zw,cl / G_zw| in the flow against F; (band) = design "
            "frequencies")
    rob = res.robust
    if rob is not None:
        R.text("Stable bound: the H2-optimal controller of the ERA-ROM (full order) with the "
               "regularisation rho raised (control penalty and sensor noise scaled by the "
               "plant's gains) until it survives the model error; each member judged by its "
               "exact closed loop in the flow, the best stable one run in the flow.")
        R.table(rob[1]["rows"], caption="H2-optimal controllers of the ERA-ROM against rho: "
                "H2/H2,0 on the ERA-ROM and in the flow")
    R.table([{"method": k, "flow runs": v["runs"], "what": v["what"]}
             for k, v in flow_runs.items()], caption="Flow runs each method used (the "
            "closed-loop runs that check every controller in the flow not counted)")
    if figs["bode_opt"] is not None:
        R.figure(figs["bode_opt"], "Bode magnitude of G_zw: the flow optimum and the designs "
                 "of each order")
    R.table(ctab, caption="All controllers: flow verdicts with their evidence")
    R.text(verdict_text(rows, res))
    errs = np.array([[b["ERA error"], b["OpInf error"]] for b in res.band])
    R.text("Why one method beats the other: the models' error in the design band. With the "
           "baseline K0 in the loop, the amplitude ratio A/A_ref of z_p at each design "
           "frequency in the flow against the ERA-ROM (steady closed-loop gain) and the "
           "frequency-specific OpInf-ROM (simulated); r.m.s. error ERA-ROM "
           f"{np.sqrt(np.mean(errs[:, 0] ** 2)):.3g}, OpInf-ROMs "
           f"{np.sqrt(np.mean(errs[:, 1] ** 2)):.3g}. The OpInf-ROMs see only their own "
           "frequency: a dynamic controller designed on them is blind to what it does "
           "elsewhere (e.g. at low frequency, where K1 and K2 have their poles), which the "
           "flow's impulse response tests.")
    R.table(res.band, caption="A/A_ref under K0 in the design band: flow, ERA-ROM, "
            "OpInf-ROMs")
    for key in ("bode_a", "bode_b"):
        if figs[key] is not None:
            R.figure(figs[key], "Bode magnitude of G_zw from the flow's impulse responses")
    R.figure(figs["ir"], "Closed-loop impulse responses w -> z_p in the flow")
    R.figure(figs["losses"], "Loss histories of the gradient designs")
    R.heading("6. Perturbation energy")
    if "energy_reduction_downstream_of_actuator" in energy:
        R.text(f"Best designed controller: {best['name']}; the time-averaged perturbation "
               f"energy (unit white noise in w, from the impulse response by Parseval) "
               f"downstream of the actuator is reduced by "
               f"{100 * energy['energy_reduction_downstream_of_actuator']:.2f} % (paper: "
               f"96.01 % with its K2).")
    else:
        R.text("No stable designed controller: no energy comparison.")
    for p in energy_paths:
        R.figure(p, p.stem.replace("_", " "))
    R.heading("7. Sensor placement (appendix B)")
    if srows:
        R.table(srows, caption="H2/H2,0 before and after the co-optimisation, sensor "
                "displacement; the paper's values beside")
        sig = res.sensors[orders[0]][1]["sigma"]
        R.text(f"Gaussian sensor widths used: {sig} (paper: {cfg['sensor']['sigma']})"
               + (". The paper's widths are below our grid spacing at the sensor, where the "
                  "Gaussian is a nearest-point selector with no gradient in its position, so "
                  "they were widened to the spacing (sensor.widen_to_grid)."
                  if res.sensors[orders[0]][1]["widened"] else "."))
        if stext:
            R.text(stext)
        if figs["bode_c"] is not None:
            R.figure(figs["bode_c"], "G_zw with the initial and the optimised sensor position")
        if nrows:
            R.text(ntext)
            R.table(nrows, caption="H2/H2,0 in the flow at the sensor positions")
    else:
        R.text("Sensor placement disabled in this configuration.")
    R.heading("Configuration")
    R.text("The full configuration is in config.toml; every number above was produced by it.")
    R.write()
    return metrics
