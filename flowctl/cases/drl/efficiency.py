"""Sample efficiency: best sustained drag reduction against the CFD time units consumed.

The CFD time units of a training run are those its episodes simulated (the uncontrolled
lead-in of each reset plus one control period per step), summed in episode order; the
evaluations that measure the sustained drag of a policy are *not* counted (they measure,
they do not train -- like the cylinder study's final evaluations, reported beside its
design CFD time). After every chunk of episodes a run's curve gains one point: the units
so far and the best sustained drag reduction measured so far.

For the adaptive ROM loop and the CFD-side reference search (read from a cylinder study's
run directory) the units are those of the cylinder study's design runs: per adaptive loop,
its shared start-up runs (uncontrolled, random forcing, opposition; the ``methods`` entry's
``design_cfd_time_units`` less its episodes) plus one episode length per episode, and the
episode's own drag measurement as the curve's value; the CFD-side search is one point.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flowctl._validation import as_finite_array, finite_real, positive

__all__ = ["best_so_far", "units_to_reach", "run_curve", "group_curves", "cylinder_methods",
           "efficiency_table", "best_drl", "efficiency_ratio", "NOT_REACHED"]

NOT_REACHED = "not reached"


def best_so_far(values: Sequence[float]) -> np.ndarray:
    """Running maximum, NaN entries (diverged or unmeasured) skipped.

    Parameters
    ----------
    values : sequence of float, length n

    Returns
    -------
    numpy.ndarray, shape (n,)
        ``out[i] = max(values[:i + 1])`` over the finite entries; NaN before the first.
    """
    out = np.full(len(values), math.nan)
    best = -math.inf
    for i, v in enumerate(values):
        v = float(v)
        if math.isfinite(v) and v > best:
            best = v
        out[i] = best if math.isfinite(best) else math.nan
    return out


def units_to_reach(units: Sequence[float], best: Sequence[float], threshold: float
                   ) -> float | None:
    """The first CFD time units at which ``best`` reaches ``threshold``.

    Parameters
    ----------
    units : sequence of float, length n
        Cumulative CFD time units, nondecreasing.
    best : sequence of float, length n
        Best drag reduction so far (fraction).
    threshold : float
        Drag reduction to reach (fraction).

    Returns
    -------
    float or None
        None when it is never reached.
    """
    if len(units) != len(best):
        raise ValueError(f"units and best must have the same length, got {len(units)} and "
                         f"{len(best)}")
    threshold = finite_real(threshold, "threshold")
    if np.any(np.diff(as_finite_array(units, "units", ndim=1)) < 0):
        raise ValueError("units must be cumulative (nondecreasing)")
    for u, b in zip(units, best):
        if math.isfinite(float(b)) and float(b) >= threshold:
            return float(u)
    return None


def run_curve(chunks: Sequence[Mapping[str, Any]]) -> dict[str, list[float]]:
    """The sample-efficiency curve of one training run from its chunk results.

    Parameters
    ----------
    chunks : sequence of mapping
        In order; each with ``cfd_units`` (training units of the chunk) and ``eval``
        (``drag_reduction``, NaN when the evaluation diverged).

    Returns
    -------
    dict
        ``units`` (cumulative training CFD time units after each chunk),
        ``drag_reduction`` (that chunk's evaluation) and ``best`` (best so far).
    """
    units = np.cumsum([positive(c["cfd_units"], f"chunks[{i}]['cfd_units']", strict=False)
                       for i, c in enumerate(chunks)]).tolist()
    dr = [float(c["eval"]["drag_reduction"]) for c in chunks]
    return {"units": units, "drag_reduction": dr, "best": best_so_far(dr).tolist()}


def group_curves(curves: Sequence[Mapping[str, Sequence[float]]], thresholds: Sequence[float]
                 ) -> dict[str, Any]:
    """Seed statistics of one method's curves (same chunking for every seed).

    Parameters
    ----------
    curves : sequence of mapping
        :func:`run_curve` outputs, one per seed.
    thresholds : sequence of float
        Drag reductions whose first crossing is reported.

    Returns
    -------
    dict
        ``units`` (mean over seeds per chunk), ``median``, ``low``, ``high`` (median,
        minimum and maximum over seeds of the best so far), ``final_best`` (per seed),
        ``reach`` (threshold as text -> per-seed units or None) and ``reach_median``
        (threshold -> median units over seeds, None when fewer than half reach it).
    """
    if not curves:
        raise ValueError("curves must hold at least one run")
    thresholds = [finite_real(th, f"thresholds[{i}]") for i, th in enumerate(thresholds)]
    n = min(len(c["units"]) for c in curves)
    u = np.array([c["units"][:n] for c in curves], float)
    b = np.array([c["best"][:n] for c in curves], float)
    with np.errstate(all="ignore"):
        out: dict[str, Any] = {"units": np.mean(u, axis=0).tolist(),
                               "median": np.nanmedian(b, axis=0).tolist() if n else [],
                               "low": np.nanmin(b, axis=0).tolist() if n else [],
                               "high": np.nanmax(b, axis=0).tolist() if n else [],
                               "final_best": [float(x) for x in b[:, -1]] if n else []}
    out["reach"], out["reach_median"] = {}, {}
    for th in thresholds:
        per = [units_to_reach(c["units"], c["best"], th) for c in curves]
        # the median over seeds, "not reached" counted as infinitely late
        m = float(np.median([math.inf if p is None else p for p in per]))
        med = m if math.isfinite(m) else None
        out["reach"][f"{th:g}"] = per
        out["reach_median"][f"{th:g}"] = med
    return out


def cylinder_methods(run_dir: str | Path) -> dict[str, Any]:
    """The adaptive loops and the CFD-side search of a cylinder study run directory.

    Parameters
    ----------
    run_dir : path-like
        Holds ``metrics.json`` and ``config.json`` of a finished cylinder study.

    Returns
    -------
    dict
        ``methods``: name -> ``units``, ``best`` (lists; cumulative design CFD units and best
        drag reduction so far), ``kind`` (``'adaptive'`` or ``'cfd_search'``),
        ``final_drag_reduction`` (the study's long final evaluation, if any);
        ``adaptive_best`` (the best episode drag reduction of any adaptive loop, or None);
        ``grid`` and ``episode_duration`` of that study; ``source`` (the path).
    """
    root = Path(run_dir)
    if not (root / "metrics.json").is_file():
        raise ValueError(f"run_dir: {str(root)!r} holds no metrics.json of a cylinder study")
    m = json.loads((root / "metrics.json").read_text())
    cfgp = root / "config.json"
    cfg = json.loads(cfgp.read_text())["config"] if cfgp.exists() else {}
    dur = float(cfg.get("episode", {}).get("duration", math.nan))
    methods_m = m.get("methods") or {}
    out: dict[str, Any] = {}
    best_any = None
    for name, run in (m.get("adaptive") or {}).items():
        metrics = [float(x) if x is not None else math.nan for x in run.get("metrics", [])]
        if not metrics or not math.isfinite(dur):
            continue
        dr = [1.0 - x for x in metrics]
        design = methods_m.get(name, {}).get("design_cfd_time_units")
        base = float(design) - dur * len(dr) if design is not None else 0.0
        units = [base + dur * (i + 1) for i in range(len(dr))]
        best = best_so_far(dr).tolist()
        final = methods_m.get(name, {}).get("best_sustained_drag_reduction")
        out[name] = {"units": units, "best": best, "kind": "adaptive",
                     "final_drag_reduction": final}
        finite = [b for b in best if math.isfinite(b)]
        if finite:
            best_any = max(finite) if best_any is None else max(best_any, max(finite))
    for name, mm in methods_m.items():
        if "CFD search" in name and mm.get("design_cfd_time_units") is not None:
            dr = float(mm["best_sustained_drag_reduction"])
            out[name] = {"units": [float(mm["design_cfd_time_units"])], "best": [dr],
                         "kind": "cfd_search", "final_drag_reduction": dr}
    return {"methods": out, "adaptive_best": best_any, "grid": m.get("grid"),
            "episode_duration": dur, "source": str(root)}


def best_drl(groups: Mapping[str, Mapping[str, Any]]) -> tuple[str, float] | None:
    """The DRL method with the largest best drag reduction (median over its seeds).

    Parameters
    ----------
    groups : mapping
        DRL method label -> :func:`group_curves` output.

    Returns
    -------
    (str, float) or None
        Its label and that median (fraction); None when no method has a finite one.
    """
    if not isinstance(groups, Mapping):
        raise TypeError(f"groups must be a mapping of method label to group_curves output, "
                        f"got {type(groups).__name__}")
    best: tuple[str, float] | None = None
    for label, g in groups.items():
        if not isinstance(g, Mapping) or "final_best" not in g:
            raise ValueError(f"groups[{label!r}] must be a group_curves output (with "
                             "'final_best')")
        finals = [float(x) for x in g["final_best"] if math.isfinite(float(x))]
        if not finals:
            continue
        v = float(np.median(finals))
        if best is None or v > best[1]:
            best = (label, v)
    return best


def efficiency_ratio(rows: Sequence[Mapping[str, Any]], cylinder: Mapping[str, Any] | None,
                     drl_best: tuple[str, float] | None) -> dict[str, Any] | None:
    """How many times fewer CFD time units the adaptive loop needs for the best DRL result.

    Parameters
    ----------
    rows : sequence of mapping
        :func:`efficiency_table` output computed with ``best_drl = drl_best[1]`` (it holds
        the column ``cfd_units_to_best_drl``).
    cylinder : mapping or None
        :func:`cylinder_methods` output.
    drl_best : (str, float) or None
        :func:`best_drl` output.

    Returns
    -------
    dict or None
        ``best_drl_method``, ``best_drl_drag_reduction`` (fraction), ``drl_cfd_units`` (that
        method's median units to reach it), ``adaptive_method`` and ``adaptive_cfd_units``
        (the adaptive loop that reaches it first, or None when none does) and ``ratio``
        (``drl_cfd_units / adaptive_cfd_units``, None when the loop does not reach it).
        None without a cylinder run or a DRL result.
    """
    if cylinder is None or drl_best is None:
        return None
    if not isinstance(drl_best, tuple) or len(drl_best) != 2 or not isinstance(drl_best[0],
                                                                                str):
        raise TypeError(f"drl_best must be a (label, drag reduction) pair, got {drl_best!r}")
    finite_real(drl_best[1], "drl_best[1]")
    by = {r["method"]: r for r in rows}
    names = [drl_best[0]] + [n for n, c in cylinder["methods"].items()
                             if c["kind"] == "adaptive"]
    for n in names:
        if "cfd_units_to_best_drl" not in by.get(n, {}):
            raise ValueError(f"rows must hold a row for {n!r} with 'cfd_units_to_best_drl' "
                             "(efficiency_table with best_drl)")
    drl_units = by[drl_best[0]]["cfd_units_to_best_drl"]
    adaptive = [(float(by[n]["cfd_units_to_best_drl"]), n)
                for n, c in cylinder["methods"].items()
                if c["kind"] == "adaptive" and by[n]["cfd_units_to_best_drl"] != NOT_REACHED]
    out: dict[str, Any] = {"best_drl_method": drl_best[0],
                           "best_drl_drag_reduction": drl_best[1],
                           "drl_cfd_units": None if drl_units == NOT_REACHED else drl_units,
                           "adaptive_method": None, "adaptive_cfd_units": None, "ratio": None}
    if adaptive:
        units, name = min(adaptive)
        out["adaptive_method"], out["adaptive_cfd_units"] = name, units
        if out["drl_cfd_units"] is not None and units > 0:
            out["ratio"] = float(out["drl_cfd_units"]) / units
    return out


def efficiency_table(groups: Mapping[str, Mapping[str, Any]], cylinder: Mapping[str, Any] | None,
                     thresholds: Sequence[float], best_drl: float | None = None
                     ) -> list[dict[str, Any]]:
    """One row per method: CFD time units to reach each threshold and the adaptive best.

    Parameters
    ----------
    groups : mapping
        DRL method label -> :func:`group_curves` output computed with ``thresholds`` plus
        the adaptive best (when there is one).
    cylinder : mapping or None
        :func:`cylinder_methods` output.
    thresholds : sequence of float
        The fixed thresholds (fractions).
    best_drl : float or None
        The best DRL result (:func:`best_drl`; ``groups`` computed with it as a threshold
        too): adds the column ``cfd_units_to_best_drl``.

    Returns
    -------
    list of dict
        ``method``, ``seeds``, ``best_drag_reduction_pct`` (median over seeds of the best
        reached), ``cfd_units_to_<p>pct`` per threshold, ``cfd_units_to_adaptive_best`` and
        ``cfd_units_to_best_drl``:
        the median over seeds of the CFD time units (a number) or ``'not reached'``; the
        cylinder study's methods with one "seed".
    """
    thresholds = [finite_real(th, f"thresholds[{i}]") for i, th in enumerate(thresholds)]
    adaptive_best = None if cylinder is None else cylinder.get("adaptive_best")
    cols = [(f"cfd_units_to_{100 * th:g}pct", th) for th in thresholds]
    if adaptive_best is not None:
        cols.append(("cfd_units_to_adaptive_best", adaptive_best))
    if best_drl is not None:
        cols.append(("cfd_units_to_best_drl", finite_real(best_drl, "best_drl")))
    rows = []
    for label, g in groups.items():
        row: dict[str, Any] = {"method": label, "seeds": len(g["final_best"]),
                               "best_drag_reduction_pct": 100 * float(np.median(g["final_best"]))
                               if g["final_best"] else math.nan}
        for col, th in cols:
            v = g["reach_median"].get(f"{th:g}")
            row[col] = NOT_REACHED if v is None else v
        rows.append(row)
    if cylinder is not None:
        for name, c in cylinder["methods"].items():
            finite = [b for b in c["best"] if math.isfinite(b)]
            row = {"method": name, "seeds": 1,
                   "best_drag_reduction_pct": 100 * max(finite) if finite else math.nan}
            for col, th in cols:
                v = units_to_reach(c["units"], c["best"], th)
                row[col] = NOT_REACHED if v is None else v
            rows.append(row)
    return rows
