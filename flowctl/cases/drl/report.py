"""Outputs of the DRL study: learning curves with seed bands, the sample-efficiency figure
(PNG + PDF), tables (Markdown + CSV), report.md, report.html and metrics.json."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from flowctl.cases.drl.config import run_names
from flowctl.cases.drl.efficiency import (
    NOT_REACHED,
    best_drl,
    cylinder_methods,
    efficiency_ratio,
    efficiency_table,
    group_curves,
    run_curve,
)
from flowctl.report import Report
from flowctl.runstore import write_json
from flowctl.tables import write_table

__all__ = ["write_outputs", "method_label", "compare_rows", "speed_rows"]

_IMPL = {"flowctl": "ours", "sb3": "SB3"}


def method_label(impl: str, algo: str, reward: str) -> str:
    """Label of a method (all seeds of one implementation, algorithm and reward).

    Parameters
    ----------
    impl, algo, reward : str

    Returns
    -------
    str
        e.g. ``'SAC (ours), reward sensors'``.
    """
    return f"{algo.upper()} ({_IMPL[impl]}), reward {reward}"


def _f(x: Any) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def _collect(cfg: dict, res: Any) -> dict[str, Any]:
    """Per run: the episode series and the curve; per method: the seed statistics."""
    ref = res.reference[1]
    rref = {k: _f(v) for k, v in ref["reference_return"].items()}
    runs: dict[str, Any] = {}
    methods: dict[str, Any] = {}
    for impl, algo, reward, seed in run_names(cfg):
        tag = f"{impl}_{algo}_{reward}_s{seed}"
        chunks = res.runs[tag]
        metas = [m for _, m in chunks]
        returns = np.concatenate([np.asarray(a["returns"], float) for a, _ in chunks])
        mean_cd = np.concatenate([np.asarray(a["mean_cd"], float) for a, _ in chunks])
        lengths = np.concatenate([np.asarray(a["lengths"], float) for a, _ in chunks])
        updates = [int(m["updates"]) for m in metas]
        new_updates = np.diff([0] + updates)
        runs[tag] = {
            "implementation": impl, "algo": algo, "reward": reward, "seed": seed,
            "returns": returns.tolist(),
            "normalized_returns": (returns / abs(rref[reward])).tolist(),
            "mean_cd_over_cd0": (mean_cd / _f(ref["cd0"])).tolist(),
            "lengths": lengths.tolist(), "curve": run_curve(metas),
            "best_episode": int(metas[-1]["best_episode"]),
            "evaluations": [m["eval"] for m in metas],
            "training_cfd_units": float(sum(_f(m["cfd_units"]) for m in metas)),
            "evaluation_cfd_units": float(sum(_f(m["eval_units"]) for m in metas)),
            "solver_s": float(sum(_f(m["solver_s"]) for m in metas)),
            "update_s": float(sum(_f(m["update_s"]) for m in metas)),
            "updates": int(updates[-1]), "episodes": int(returns.size),
            # steps simulated by the invocations whose wall times are kept (a chunk resumed
            # midway timed only its own episodes)
            "steps_run": int(sum(int(m.get("env_steps_run", 0)) for m in metas)),
            "mean_length": float(np.mean(lengths)) if lengths.size else math.nan,
            "updates_per_s_chunks": [float(n / _f(m["update_s"])) if _f(m["update_s"]) > 0
                                     else math.nan for n, m in zip(new_updates, metas)],
        }
        methods.setdefault(method_label(impl, algo, reward), []).append(tag)
    return {"runs": runs, "methods": methods, "cd0": _f(ref["cd0"]), "r_ref": rref}


def compare_rows(data: dict[str, Any], cfg: dict) -> list[dict[str, Any]]:
    """Ours against SB3 per algorithm and reward: do the seed ranges overlap?

    Two measures: the best sustained drag reduction reached, and the mean normalised
    return of the last ``min(10, episodes)`` episodes. "differ" means the ranges over
    seeds (minimum to maximum) of the two implementations do not overlap.

    Parameters
    ----------
    data : dict
        :func:`_collect` output.
    cfg : dict

    Returns
    -------
    list of dict
    """
    rows = []
    tr = cfg["training"]
    if not {"flowctl", "sb3"} <= set(tr["implementations"]):
        return rows
    tail = min(10, tr["episodes"])
    for algo in tr["algorithms"]:
        for reward in tr["rewards"]:
            vals: dict[str, dict[str, list[float]]] = {}
            for impl in ("flowctl", "sb3"):
                tags = data["methods"][method_label(impl, algo, reward)]
                rs = [data["runs"][t] for t in tags]
                vals[impl] = {
                    "best": [_f(r["curve"]["best"][-1]) for r in rs],
                    "tail": [float(np.mean(r["normalized_returns"][-tail:])) for r in rs]}
            row: dict[str, Any] = {"algorithm": algo.upper(), "reward": reward}
            for what in ("best", "tail"):
                a, b = np.asarray(vals["flowctl"][what]), np.asarray(vals["sb3"][what])
                a, b = a[np.isfinite(a)], b[np.isfinite(b)]
                name = "best_dr_pct" if what == "best" else f"last{tail}_norm_return"
                scale = 100.0 if what == "best" else 1.0
                row[f"{name}_ours"] = (f"{scale * np.mean(a):.3g} [{scale * a.min():.3g}, "
                                       f"{scale * a.max():.3g}]" if a.size else "n/a")
                row[f"{name}_sb3"] = (f"{scale * np.mean(b):.3g} [{scale * b.min():.3g}, "
                                      f"{scale * b.max():.3g}]" if b.size else "n/a")
                overlap = a.size and b.size and a.min() <= b.max() and b.min() <= a.max()
                if min(a.size, b.size) < 2:
                    row[f"{name}_verdict"] = "n/a (fewer than two seeds)"
                else:
                    row[f"{name}_verdict"] = "within seed spread" if overlap else "differ"
            rows.append(row)
    return rows


def speed_rows(data: dict[str, Any]) -> list[dict[str, Any]]:
    """Per implementation and algorithm: CFD seconds per episode, updates per second.

    Parameters
    ----------
    data : dict
        :func:`_collect` output.

    Returns
    -------
    list of dict
        ``implementation``, ``algorithm``, ``episodes``, ``cfd_s_per_episode`` (wall seconds
        in the flow solver per training episode), ``updates_per_s`` (gradient updates per
        wall second of the rest of training: updates, action selection, checkpoints),
        ``train_s_per_episode``.
    """
    rows = []
    keys = sorted({(r["implementation"], r["algo"]) for r in data["runs"].values()})
    for impl, algo in keys:
        rs = [r for r in data["runs"].values() if (r["implementation"], r["algo"]) == (impl, algo)]
        steps = sum(r["steps_run"] for r in rs)
        length = float(np.mean([r["mean_length"] for r in rs]))
        ep = steps / length if length > 0 else 0.0
        sol = sum(r["solver_s"] for r in rs)
        upd_s = sum(r["update_s"] for r in rs)
        # one gradient update per step timed (the warm-up steps of learning_starts aside)
        n_upd = min(sum(r["updates"] for r in rs), steps)
        rows.append({"implementation": _IMPL[impl], "algorithm": algo.upper(),
                     "episodes_timed": ep,
                     "cfd_s_per_episode": sol / ep if ep else math.nan,
                     "updates_per_s": n_upd / upd_s if upd_s > 0 else math.nan,
                     "train_s_per_episode": (sol + upd_s) / ep if ep else math.nan})
    return rows


def _style(label: str) -> dict[str, Any]:
    col = {"TD3": "tab:orange", "SAC": "tab:green"}[label.split(" ")[0]]
    return {"color": col, "ls": "-" if "(ours)" in label else "--"}


def _fig_learning(root: Path, data: dict, cfg: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from flowctl.plots import save_figure

    rewards = cfg["training"]["rewards"]
    fig, axes = plt.subplots(2, len(rewards), figsize=(5.2 * len(rewards), 6.4), squeeze=False)
    for j, reward in enumerate(rewards):
        for label, tags in data["methods"].items():
            if not label.endswith(f"reward {reward}"):
                continue
            st = _style(label)
            for i, key in enumerate(("normalized_returns", "mean_cd_over_cd0")):
                n = min(len(data["runs"][t][key]) for t in tags)
                y = np.array([data["runs"][t][key][:n] for t in tags], float)
                ep = np.arange(1, n + 1)
                ax = axes[i, j]
                ax.plot(ep, np.nanmedian(y, axis=0), lw=1.3, label=label.split(", ")[0], **st)
                ax.fill_between(ep, np.nanmin(y, axis=0), np.nanmax(y, axis=0),
                                color=st["color"], alpha=0.12 if st["ls"] == "-" else 0.06,
                                lw=0)
        axes[0, j].axhline(-1.0, color="tab:blue", lw=0.8, label="no control")
        axes[0, j].set_title(f"reward '{reward}'", fontsize=10)
        axes[0, j].set_ylabel(r"$R / |R_{\mathrm{ref}}|$ (median, band: seed range)")
        axes[1, j].axhline(1.0, color="0.3", lw=0.8, ls=":")
        axes[1, j].set_ylabel(r"episode-mean $C_D / C_{D0}$")
        axes[1, j].set_xlabel("training episode")
        for ax in axes[:, j]:
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, root / "figures" / "learning_curves", dpi=130)


def _fig_efficiency(root: Path, groups: dict, cyl: dict | None, thresholds: list) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from flowctl.plots import save_figure

    fig, ax = plt.subplots(figsize=(10.0, 4.6))
    for label, g in groups.items():
        st = _style(label)
        if "sensors" in label:
            st["marker"], st["ms"] = "o", 3
        x = np.asarray(g["units"])
        ax.plot(x, 100 * np.asarray(g["median"]), lw=1.2, label=label, **st)
        ax.fill_between(x, 100 * np.asarray(g["low"]), 100 * np.asarray(g["high"]),
                        color=st["color"], alpha=0.08, lw=0)
    if cyl is not None:
        for k, (name, c) in enumerate(cyl["methods"].items()):
            col = f"C{(k + 3) % 10}"
            if c["kind"] == "adaptive":
                ax.step(c["units"], 100 * np.asarray(c["best"]), where="post", color=col, lw=2,
                        marker="s", ms=4, label=f"adaptive ROM loop: {name}")
            else:
                ax.plot(c["units"], 100 * np.asarray(c["best"]), "*", color=col, ms=11,
                        label=name)
    for th in thresholds:
        ax.axhline(100 * th, color="0.5", lw=0.7, ls=":")
    if cyl is not None and cyl["adaptive_best"] is not None:
        ax.axhline(100 * cyl["adaptive_best"], color="0.3", lw=0.9, ls="--",
                   label="adaptive loop's best")
    # the axis follows the medians and the loops, not the seed bands: one seed's early
    # policy can raise the drag by tens of % and would squeeze every curve into a line
    lines = [100 * v for g in groups.values() for v in g["median"] if math.isfinite(v)]
    if cyl is not None:
        lines += [100 * v for c in cyl["methods"].values() for v in c["best"]
                  if math.isfinite(v)]
    if lines:
        lo, hi = min(min(lines), 0.0), max(max(lines), *(100 * th for th in thresholds), 0.0)
        pad = 0.1 * (hi - lo) + 0.5
        ax.set_ylim(lo - pad, hi + pad)
    ax.set_xscale("log")
    ax.set_xlabel("CFD time units consumed (D/U; training episodes, log)")
    ax.set_ylabel("best sustained drag reduction so far (%)")
    ax.set_title("sample efficiency (DRL: median over seeds, band: seed range)", fontsize=10)
    ax.grid(True, alpha=0.3, which="both")
    # beside the axes: inside, a dozen entries hide the curves they name
    ax.legend(fontsize=6.5, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    return save_figure(fig, root / "figures" / "sample_efficiency", dpi=130)


def write_outputs(root: Path, cfg: dict, origin: str, case: Any, res: Any, info: dict
                  ) -> dict[str, Any]:
    """Write figures, tables, report.md/html and metrics.json of the DRL study.

    Parameters
    ----------
    root : pathlib.Path
        Run directory.
    cfg : dict
        The merged configuration.
    origin : str
        Where the configuration came from.
    case : CylinderConfig
        The flow case.
    res : flowctl.cases.drl.pipeline.DRLResults
        The reference step, every run's chunks and the chunk ends (read by field name).
    info : dict
        Wall times, flow times, reused and computed steps.

    Returns
    -------
    dict
        The content of ``metrics.json``.
    """
    data = _collect(cfg, res)
    cmp_cfg = cfg["compare"]
    cyl = cylinder_methods(cmp_cfg["cylinder_run"]) if cmp_cfg["cylinder_run"] else None
    thresholds = [float(t) for t in cmp_cfg["thresholds"]]
    # the adaptive best is a column whenever there is one (also a best at or below zero,
    # which every method reaches at once; a falsy test would drop it from the groups only)
    best = None if cyl is None else cyl["adaptive_best"]
    all_th = thresholds + ([best] if best is not None else [])

    def seed_groups(ths: list[float]) -> dict[str, Any]:
        return {label: group_curves([data["runs"][t]["curve"] for t in tags], ths)
                for label, tags in data["methods"].items()}

    # the toolbox's goal: the best DRL result reached with 20x fewer CFD units by the loop;
    # that result is a threshold too, known only once the groups' seed medians are
    groups = seed_groups(all_th)
    top = best_drl(groups)
    if top is not None:
        groups = seed_groups(all_th + [top[1]])
    table = efficiency_table(groups, cyl, thresholds, None if top is None else top[1])
    ratio = efficiency_ratio(table, cyl, top)
    cmp_rows = compare_rows(data, cfg)
    spd = speed_rows(data)
    tables = root / "tables"
    write_table(table, tables / "sample_efficiency")
    write_table(cmp_rows or [{"comparison": "needs both implementations"}],
                tables / "ours_vs_sb3")
    write_table(spd, tables / "speed")
    fig_l = _fig_learning(root, data, cfg)
    fig_e = _fig_efficiency(root, groups, cyl, thresholds)
    train_units = sum(r["training_cfd_units"] for r in data["runs"].values())
    eval_units = sum(r["evaluation_cfd_units"] for r in data["runs"].values())
    tr, ev = cfg["training"], cfg["evaluation"]
    metrics: dict[str, Any] = {
        "origin": origin, "grid": cfg["flow"]["preset"], "dt": case.dt,
        "control_period": case.control_period, "q_max": case.q_max,
        "cd0": data["cd0"], "reference_return": data["r_ref"],
        "sustained_window": [ev["t0"], ev["duration"]],
        "episodes": tr["episodes"], "episode_duration": tr["episode_duration"],
        "seeds": tr["seeds"], "sample_efficiency": table,
        "sample_efficiency_thresholds": thresholds, "sample_efficiency_ratio": ratio,
        "adaptive_best_drag_reduction": None if cyl is None else cyl["adaptive_best"],
        "cylinder_run": None if cyl is None else {"source": cyl["source"], "grid": cyl["grid"],
                                                  "episode_duration": cyl["episode_duration"]},
        "methods": {label: {"tags": data["methods"][label], **g} for label, g in groups.items()},
        "ours_vs_sb3": cmp_rows, "speed": spd,
        "runs": data["runs"],
        "training_cfd_units": train_units, "evaluation_cfd_units": eval_units,
        "wall_time_s": info["wall_s"], "wall_time_total_s": info["wall_total_s"],
        "flow_time_units": info["flow_time_all"], "flow_time_units_new": info["flow_time_new"],
        "steps_computed": info["computed"], "steps_reused": info["reused"],
    }
    write_json(root / "metrics.json", metrics)

    R = Report("Model-free DRL on the square-cylinder wake: TD3 and SAC, ours and SB3", root)
    R.text(f"Configuration: {origin}; grid '{cfg['flow']['preset']}' (dt = {case.dt:g}, "
           f"control period {case.control_period:g}, |Q| <= {case.q_max:g}). "
           f"{len(data['runs'])} training runs ({', '.join(tr['algorithms'])} x "
           f"{', '.join(tr['implementations'])} x rewards {', '.join(tr['rewards'])} x seeds "
           f"{tr['seeds']}), {tr['episodes']} episodes of {tr['episode_duration']:g} D/U each, "
           f"stored every {tr['chunk']} episodes. Wall time {info['wall_s']:.0f} s this "
           f"invocation, {info['wall_total_s']:.0f} s over all invocations; "
           f"{train_units:.0f} CFD time units of training and {eval_units:.0f} of "
           f"evaluation ({info['flow_time_new']:.0f} computed now).")
    R.text(f"Sustained metric (as the cylinder study): after each chunk the policy of the "
           f"best training episode so far runs deterministically from the developed state "
           f"for {ev['duration']:g} D/U; its mean C_D over {ev['t0']:g} < t < "
           f"{ev['duration']:g} over that of no control (C_D0 = {data['cd0']:.4f}) gives the "
           f"drag reduction. CFD time units on the x axis are the training episodes' only.")
    R.heading("Sample efficiency")
    R.figure(fig_e, "Best sustained drag reduction against CFD time units consumed (DRL: "
                    "median over seeds, band: seed range, cut at the axis).")
    if cyl is None:
        R.text("No cylinder study run directory configured (compare.cylinder_run): the "
               "adaptive loop and the CFD-side search are not in the figure and table.")
    else:
        same = cyl["grid"] == cfg["flow"]["preset"]
        R.text(f"Adaptive loop and CFD-side search from {cyl['source']} (grid "
               f"'{cyl['grid']}', episodes of {cyl['episode_duration']:g} D/U, its own "
               f"sustained window)." + ("" if same else " That grid differs from this "
                                        "study's: the drag reductions are not strictly "
                                        "comparable."))
    goals = ", ".join(f"{100 * th:g} %" for th in thresholds)
    if best is not None:
        goals += f", the adaptive loop's best ({100 * best:.3g} %)"
    if top is not None:
        goals += f" and the best DRL result ({top[0]}: {100 * top[1]:.3g} %)"
    R.table(table, caption=f"CFD time units each method needs to reach {goals} of sustained "
                           "drag reduction (DRL: training units, median over seeds, "
                           f"'{NOT_REACHED}' when fewer than half the seeds reach it; adaptive "
                           "loop and CFD-side search: their design units, start-up runs "
                           "included).")
    if ratio is not None:
        if ratio["ratio"] is not None:
            R.text(f"The best DRL result, {100 * ratio['best_drl_drag_reduction']:.3g} % "
                   f"({ratio['best_drl_method']}, median over seeds), took "
                   f"{ratio['drl_cfd_units']:.0f} CFD time units; the adaptive loop "
                   f"({ratio['adaptive_method']}) reached it in "
                   f"{ratio['adaptive_cfd_units']:.0f}: {ratio['ratio']:.1f} times fewer "
                   "(the toolbox's goal: at least 20).")
        else:
            R.text(f"No adaptive loop of the cylinder run reached the best DRL result, "
                   f"{100 * ratio['best_drl_drag_reduction']:.3g} % "
                   f"({ratio['best_drl_method']}, median over seeds).")
    R.heading("Learning curves, ours and stable-baselines3")
    R.figure(fig_l, "Normalised return and episode-mean drag per training episode: median "
                    "over seeds (solid: ours, dashed: SB3), band: seed range.")
    if cmp_rows:
        R.table(cmp_rows, caption="Ours against SB3: 'differ' when the seed ranges do not "
                                  "overlap.")
    R.text("Differences left between the two implementations (same env, episode seeds, "
           "hyperparameters and network sizes): SAC's update order (SB3: temperature, "
           "critics, then the actor on actions drawn before the critic step; ours: critics, "
           "actor on a fresh draw, temperature), SB3's first gradient update one step later "
           "(it trains once num_timesteps > learning_starts), and the random streams (SB3 "
           "draws from the global random/numpy/torch generators, ours from generators of its "
           "own seeded per run).")
    R.text("Why ours is kept beside SB3: its checkpoint after every episode holds networks, "
           "optimisers, the replay buffer and every RNG state, so a run killed in the middle "
           "of a chunk continues with the numbers of an uninterrupted run; SB3's save() holds "
           "neither the replay buffer nor the RNG states, and this study restores SB3 only at "
           "chunk boundaries by saving them itself (a killed SB3 chunk restarts from its "
           "first episode). Ours draws from generators of its own, so runs sharing a process "
           "do not disturb each other, and it needs no optional extra. Speed: table below.")
    R.heading("Speed")
    R.table(spd, caption="Wall seconds in the flow solver per training episode and gradient "
                         "updates per wall second of the rest of training, on this machine.")
    R.write()
    return metrics
