"""The feedback sensor's position judged in the flow: H2 at the neighbouring positions.

The sensor co-optimisation of the paper's appendix B moves the feedback sensor along the
gradient of the ROMs' band cost. Whether the move pays is a question for the flow, and
so is whether the original position was already the best one. Both are answered from two
open-loop impulse responses (from w and from a) that record ``u`` at the original sensor,
at its neighbours one and two grid cells away in x and in y, and at every moved position
(:func:`flowctl.cases.blasius.study_flow.run_probe_impulse`): with the feedback sensor at
probe ``i`` the flow's Markov parameters are those of the study with row ``y_fb`` replaced
by the probe's record, and every closed loop at that position follows exactly
(:func:`flowctl.cases.blasius.study_optimum.closed_loop_from_markov`, linear flow). At each
position the study measures the designs' controllers as they are and the controller of
each order re-tuned to that position (order 0 by the optimum's scan, higher orders by a
pattern search from the flow optimum of the original position).

The co-optimised position is accepted by the flow like the ROM designs' steps
(:func:`step_sensor_accept`). Two moves come from the ROMs: the paper's joint move of
position and controller, and the position alone with the controller held at its design (the
frequency-specific ROMs see the loop only in the design band, so a controller they retune
can lose off the band what it gains in it; the design's controller was made with the
broadband term that guards against that). The same probe runs record the positions at
fractions of both moves, and the study keeps the point with the lowest flow H2, the design
at the original position (fraction 0) included. A move the flow refuses is not deployed;
the neighbouring positions then show whether the original position is the best one for
the design.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flowctl._validation import as_finite_array, check_choice, finite_real, nonneg_int

__all__ = ["local_spacing", "merge_neighbours", "move_label", "move_positions",
           "neighbour_positions", "probe_markov", "step_sensor_accept",
           "step_sensor_neighbours"]

# relative H2 difference below which two positions count as equally good: the stopping
# tolerance of the pattern search that re-tunes the controller (study_optimum.search_order)
_SAME = 1e-3


def local_spacing(xy: np.ndarray, x0: float, y0: float) -> tuple[float, float]:
    """Grid spacing of the ``u`` nodes around a point, in x and in y.

    Parameters
    ----------
    xy : ndarray, shape (n, 2)
        Coordinates of ``u`` nodes around the point (e.g. a snapshot box).
    x0, y0 : float
        The point.

    Returns
    -------
    hx, hy : float
        The smaller of the two node spacings nearest the point in each direction.
    """
    xy = as_finite_array(xy, "xy")
    x0, y0 = finite_real(x0, "x0"), finite_real(y0, "y0")
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"xy must have shape (n, 2), got {xy.shape}")
    xs, ys = np.unique(xy[:, 0]), np.unique(xy[:, 1])
    if xs.size < 3 or ys.size < 3:
        raise ValueError("xy must hold at least three node lines in each direction")
    hx = float(np.min(np.diff(xs)[np.argsort(np.abs(xs[:-1] - x0))[:2]]))
    hy = float(np.min(np.diff(ys)[np.argsort(np.abs(ys[:-1] - y0))[:2]]))
    return hx, hy


def neighbour_positions(position: Any, hx: float, hy: float, moved: Any = (),
                        moved_labels: Any = None) -> tuple[np.ndarray, list[str]]:
    """The original position, its neighbours 1 and 2 cells away in x and y, moved positions.

    Parameters
    ----------
    position : array_like, shape (2,)
        The original sensor position ``(x, y)``.
    hx, hy : float
        Cell sizes (positive).
    moved : sequence of array_like, shape (2,)
        Further positions (e.g. the co-optimised ones).
    moved_labels : sequence of str, optional
        Their labels (default ``'moved 0'``, ``'moved 1'``, ...).

    Returns
    -------
    positions : ndarray, shape (p, 2)
        ``positions[0]`` is the original; neighbours below the wall (y <= 0) are left out.
    labels : list of str
        One per position (``'original'``, ``'x+1'``, ..., ``'moved 0'``, ...).
    """
    pos = as_finite_array(position, "position")
    if pos.size != 2:
        raise ValueError(f"position must be (x, y), got {pos.size} values")
    x0, y0 = (float(v) for v in pos.ravel())
    hx, hy = finite_real(hx, "hx"), finite_real(hy, "hy")
    if not (hx > 0 and hy > 0):
        raise ValueError(f"hx and hy must be positive, got {hx}, {hy}")
    moved = [as_finite_array(p, f"moved[{i}]") for i, p in enumerate(moved)]
    for i, p in enumerate(moved):
        if p.size != 2:
            raise ValueError(f"moved[{i}] must be (x, y), got {p.size} values")
    if moved_labels is None:
        moved_labels = [f"moved {i}" for i in range(len(moved))]
    moved_labels = [str(v) for v in moved_labels]
    if len(moved_labels) != len(moved):
        raise ValueError(f"moved_labels must name every moved position: {len(moved)} "
                         f"positions, {len(moved_labels)} labels")
    pts, labels = [(x0, y0)], ["original"]
    for k in (1, 2):
        for sign, tag in ((1, "+"), (-1, "-")):
            pts.append((x0 + sign * k * hx, y0))
            labels.append(f"x{tag}{k}")
            if y0 + sign * k * hy > 0:
                pts.append((x0, y0 + sign * k * hy))
                labels.append(f"y{tag}{k}")
    for p, lab in zip(moved, moved_labels):
        pts.append(tuple(float(v) for v in np.ravel(p)))
        labels.append(lab)
    return np.array(pts, float), labels


#: the candidate moves of the co-optimisation: position and controller together (the
#: paper's appendix B) and the position alone, the controller held at its design
MOVES = ("joint", "position")


def move_label(order: int, fraction: float, move: str = "joint") -> str:
    """Probe label of the position at ``fraction`` of one of order ``order``'s sensor moves.

    Parameters
    ----------
    order : int
        Controller order (>= 0).
    fraction : float
        Fraction of the move.
    move : {'joint', 'position'}
        Which move (:data:`MOVES`).

    Returns
    -------
    str
        ``'K{order} move {fraction:g}'`` (joint) or ``'K{order} position move {fraction:g}'``.
    """
    n = nonneg_int(order, "order")
    lam = finite_real(fraction, "fraction")
    check_choice(move, "move", MOVES)
    return f"K{n} move {lam:g}" if move == "joint" else f"K{n} position move {lam:g}"


def move_positions(position: Any, moved: dict[int, Any], fractions: Any, move: str = "joint"
                   ) -> tuple[np.ndarray, list[str]]:
    """Positions along each order's sensor move, at the given fractions of it.

    Parameters
    ----------
    position : array_like, shape (2,)
        The original sensor position.
    moved : dict of int to array_like, shape (2,)
        Per order the co-optimised position.
    fractions : sequence of float
        Fractions in (0, 1] of each move.
    move : {'joint', 'position'}
        Which move they are (for the labels).

    Returns
    -------
    positions : ndarray, shape (len(moved) * len(fractions), 2)
        Order by order, fraction by fraction.
    labels : list of str
        :func:`move_label` of each.
    """
    p0 = as_finite_array(position, "position").ravel()
    if p0.size != 2:
        raise ValueError(f"position must be (x, y), got {p0.size} values")
    fr = _fractions(fractions)
    pts, labels = [], []
    for n in sorted(moved):
        p1 = as_finite_array(moved[n], f"moved[{n}]").ravel()
        if p1.size != 2:
            raise ValueError(f"moved[{n}] must be (x, y), got {p1.size} values")
        for lam in fr:
            pts.append(p0 + float(lam) * (p1 - p0))
            labels.append(move_label(n, float(lam), move))
    return np.array(pts, float).reshape(-1, 2), labels


def _fractions(fractions: Any) -> np.ndarray:
    fr = as_finite_array(fractions, "fractions", ndim=1)
    if fr.size == 0 or np.any(fr <= 0) or np.any(fr > 1):
        raise ValueError(f"fractions must lie in (0, 1], got {fr.tolist()}")
    return np.sort(fr)


def _probe_records(probes_w: dict, probes_a: dict, labels: list[str]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # positions (p, 2) and the records from w and a (p, N), checked against each other
    pos = as_finite_array(probes_w["probes"], "probes_w['probes']", ndim=2)
    yw = as_finite_array(probes_w["y_probe"], "probes_w['y_probe']", ndim=2)
    ya = as_finite_array(probes_a["y_probe"], "probes_a['y_probe']", ndim=2)
    if yw.shape != ya.shape or yw.shape[0] != pos.shape[0] or len(labels) != pos.shape[0]:
        raise ValueError("probes_w, probes_a and labels must describe the same positions")
    return pos, yw, ya


def step_sensor_accept(Y: np.ndarray, probes_w: dict, probes_a: dict, labels: list[str],
                       order: int, b0: Any, a0: Any, moves: dict[str, tuple[Any, Any]],
                       fractions: Any, cfg: dict) -> tuple[dict, dict]:
    """Study step: the point of the co-optimised sensor moves that the flow accepts.

    At fraction ``lam`` of a move the sensor sits at ``p0 + lam (p1 - p0)`` and the
    controller has the coefficients ``c0 + lam (c1 - c0)``; its flow H2 is the exact
    closed loop of the probe's records there (linear flow). The design as it is at the
    original position (fraction 0) is always a candidate, so the accepted point is never
    worse in the flow than the design.

    Parameters
    ----------
    Y : ndarray, shape (2, 2, N)
        The flow's open-loop Markov parameters (original sensor).
    probes_w, probes_a : dict
        Arrays of :func:`flowctl.cases.blasius.study_flow.run_probe_impulse` from w and a;
        they must hold the positions labelled ``'original'`` and
        ``move_label(order, lam, move)`` for every move and fraction.
    labels : list of str
        Name of each probe position.
    order : int
        Controller order n.
    b0, a0 : array_like, shapes (n + 1,) and (n,)
        The design before the co-optimisation (at the original position).
    moves : dict of str to (array_like, array_like)
        Per move of :data:`MOVES` the co-optimised controller ``(b1, a1)`` at its moved
        position (``(b0, a0)`` for the position move).
    fractions : sequence of float
        Fractions in (0, 1] of each move.
    cfg : dict
        Study configuration (``impulse.sample_dt``, ``h2.tail_tol``).

    Returns
    -------
    arrays : dict
        ``lam`` (k,) with 0 first, ``h2`` (m, k) per move in the order of ``moves`` (inf:
        unstable in the flow), ``position`` (2,), ``b`` (n + 1,), ``a`` (n,) of the
        accepted point.
    meta : dict
        ``moves`` (their names), ``move`` (the accepted one's, '' for fraction 0), ``lam``
        (accepted fraction), ``h2`` (its flow H2/H2,0), ``h2_from`` (fraction 0),
        ``h2_full`` (per move the whole move), ``pays`` (the accepted point is better than
        the design at the original position), ``flow_runs`` (0: the probe runs serve it).
    """
    from flowctl.cases.blasius.study_optimum import markov_cost

    n = nonneg_int(order, "order")
    cdt, tol = cfg["impulse"]["sample_dt"], cfg["h2"]["tail_tol"]
    pos, yw, ya = _probe_records(probes_w, probes_a, labels)
    c0 = np.concatenate([np.ravel(b0), np.ravel(a0)]).astype(float)
    if c0.size != 2 * n + 1:
        raise ValueError(f"b0, a0 must have {n + 1} + {n} coefficients for order {n}, got "
                         f"{c0.size}")
    if not moves:
        raise ValueError("moves must name at least one move")
    names = [check_choice(m, "moves", MOVES) for m in moves]
    c1s = []
    for m in names:
        b1, a1 = moves[m]
        c1 = np.concatenate([np.ravel(b1), np.ravel(a1)]).astype(float)
        if c1.size != 2 * n + 1:
            raise ValueError(f"the {m} move's controller must have {n + 1} + {n} "
                             f"coefficients for order {n}, got {c1.size}")
        c1s.append(c1)
    lams = np.concatenate([[0.0], _fractions(fractions)])
    where = {lab: i for i, lab in enumerate(labels)}
    z_unc = np.asarray(Y[1, 0], float)
    funs: dict[int, Any] = {}

    def index(m: str, lam: float) -> int:
        lab = "original" if lam == 0.0 else move_label(n, lam, m)
        if lab not in where:
            raise ValueError(f"the probes hold no position labelled {lab!r}")
        return where[lab]

    h2 = np.full((len(names), lams.size), np.inf)
    for j, (m, c1) in enumerate(zip(names, c1s)):
        for k, lam in enumerate(lams):
            i = index(m, float(lam))
            if i not in funs:
                funs[i] = markov_cost(probe_markov(Y, yw[i], ya[i]), z_unc, cdt, tol, n)
            h, ok = funs[i]((c0 + lam * (c1 - c0))[None])
            h2[j, k] = h[0] if ok[0] else np.inf
    j, k = np.unravel_index(int(np.argmin(h2)), h2.shape)
    lam = float(lams[k])
    c = c0 + lam * (c1s[j] - c0)
    i = index(names[j], lam)
    return ({"lam": lams, "h2": h2, "position": pos[i].copy(), "b": c[:n + 1],
             "a": c[n + 1:]},
            {"moves": names, "move": names[j] if lam > 0 else "", "lam": lam,
             "h2": float(h2[j, k]), "h2_from": float(h2[0, 0]),
             "h2_full": {m: float(h2[q, -1]) for q, m in enumerate(names)},
             "pays": bool(h2[j, k] < h2[0, 0]), "flow_runs": 0})


def probe_markov(Y: np.ndarray, y_w: np.ndarray, y_a: np.ndarray) -> np.ndarray:
    """The flow's Markov parameters with the feedback sensor replaced by a probe.

    Parameters
    ----------
    Y : ndarray, shape (2, 2, N)
        Markov parameters [y_fb, z_p] x [w, a].
    y_w, y_a : ndarray, shape (N,)
        The probe's records of the impulse responses from w and from a.

    Returns
    -------
    ndarray, shape (2, 2, N)
        ``Y`` with row ``y_fb`` replaced.
    """
    Yp = np.array(as_finite_array(Y, "Y", ndim=3), float, copy=True)
    if Yp.shape[:2] != (2, 2):
        raise ValueError(f"Y must have shape (2, 2, N), got {Yp.shape}")
    y_w, y_a = as_finite_array(y_w, "y_w"), as_finite_array(y_a, "y_a")
    N = Yp.shape[2]
    if np.shape(y_w) != (N,) or np.shape(y_a) != (N,):
        raise ValueError(f"y_w and y_a must have shape ({N},), got {np.shape(y_w)}, "
                         f"{np.shape(y_a)}")
    Yp[0, 0], Yp[0, 1] = y_w, y_a
    return Yp


def step_sensor_neighbours(Y: np.ndarray, probes_w: dict, probes_a: dict, labels: list[str],
                           controllers: dict[str, tuple[int, Any, Any]],
                           optima: dict[int, tuple[Any, Any]], cfg: dict
                           ) -> tuple[dict, dict]:
    """Study step: flow H2 of the controllers and of re-tuned ones at every probe position.

    Parameters
    ----------
    Y : ndarray, shape (2, 2, N)
        The flow's open-loop Markov parameters (original sensor).
    probes_w, probes_a : dict
        Arrays of :func:`flowctl.cases.blasius.study_flow.run_probe_impulse` from w and a
        (``y_probe`` (p, N), ``probes`` (p, 2)).
    labels : list of str
        Name of each probe position.
    controllers : dict of str to (order, b, a)
        Controllers measured as they are at every position (e.g. the ROM designs).
    optima : dict of int to (b, a)
        Per order the flow optimum at the original position: the start of the re-tuning.
    cfg : dict
        Study configuration (``impulse``, ``h2``, ``optimum`` tables).

    Returns
    -------
    arrays : dict
        ``positions`` (p, 2), ``h2_fixed`` (p, c) in the order of ``controllers``,
        ``h2_tuned`` (p, o) in the order of ``sorted(optima)``, ``b_tuned_K{n}``
        (p, n+1), ``a_tuned_K{n}`` (p, n).
    meta : dict
        ``labels``, ``controllers``, ``orders``, ``best`` (per order: label and H2 of the
        best position re-tuned, the original's value and ``original_optimal``: no
        neighbour better by more than the re-tuning's stopping tolerance, 1e-3 relative).
    """
    from flowctl.cases.blasius.study_optimum import markov_cost, search_order

    cdt, tol = cfg["impulse"]["sample_dt"], cfg["h2"]["tail_tol"]
    opt = dict(cfg["optimum"])
    # re-tuning is local: the starts (the optimum at the original position) and a pattern
    # search, no global CMA-ES stage
    opt["max_evals"] = 0
    pos, yw, ya = _probe_records(probes_w, probes_a, labels)
    z_unc = np.asarray(Y[1, 0], float)
    names = list(controllers)
    orders = sorted(optima)
    h_fixed = np.full((pos.shape[0], len(names)), np.inf)
    h_tuned = np.full((pos.shape[0], len(orders)), np.inf)
    tuned: dict[str, np.ndarray] = {}
    for n in orders:
        tuned[f"b_tuned_K{n}"] = np.full((pos.shape[0], n + 1), np.nan)
        tuned[f"a_tuned_K{n}"] = np.full((pos.shape[0], n), np.nan)
    for i in range(pos.shape[0]):
        Yp = probe_markov(Y, yw[i], ya[i])
        for c, name in enumerate(names):
            n, b, a = controllers[name]
            fun = markov_cost(Yp, z_unc, cdt, tol, int(n))
            h, ok = fun(np.concatenate([np.ravel(b), np.ravel(a)])[None])
            h_fixed[i, c] = h[0] if ok[0] else np.inf
        for j, n in enumerate(orders):
            b0, a0 = optima[n]
            start = np.concatenate([np.ravel(b0), np.ravel(a0)])[None]
            r = search_order(markov_cost(Yp, z_unc, cdt, tol, n), n, start, opt)
            if r["x"] is not None:
                h_tuned[i, j] = r["h2"]
                tuned[f"b_tuned_K{n}"][i], tuned[f"a_tuned_K{n}"][i] = r["b"], r["a"]
    best = {}
    rel = _SAME  # within the re-tuning's own stopping tolerance: no better
    for j, n in enumerate(orders):
        k = int(np.argmin(h_tuned[:, j]))
        best[str(n)] = {"label": labels[k], "position": pos[k].tolist(),
                        "h2": float(h_tuned[k, j]), "h2_original": float(h_tuned[0, j]),
                        "original_optimal": bool(h_tuned[k, j] >= h_tuned[0, j] * (1 - rel))}
    arrays = {"positions": pos, "h2_fixed": h_fixed, "h2_tuned": h_tuned, **tuned}
    return arrays, {"labels": list(labels), "controllers": names, "orders": orders,
                    "best": best, "flow_runs": 0}


def merge_neighbours(parts: list[tuple[dict, dict]]) -> tuple[dict, dict]:
    """Join :func:`step_sensor_neighbours` results of the same positions into one.

    Parameters
    ----------
    parts : list of (dict, dict)
        Results for disjoint controllers and orders at the same positions (e.g. one per
        order, computed in parallel).

    Returns
    -------
    (dict, dict)
        As one call with all the controllers and orders would give: ``h2_fixed`` and
        ``h2_tuned`` columns side by side, ``controllers``, ``orders`` and ``best`` joined.
    """
    if not parts:
        raise ValueError("parts must hold at least one result")
    pos = np.asarray(parts[0][0]["positions"], float)
    labels = list(parts[0][1]["labels"])
    arrays: dict[str, np.ndarray] = {"positions": pos}
    names: list[str] = []
    orders: list[int] = []
    best: dict = {}
    fixed, tuned = [], []
    for arr, meta in parts:
        if list(meta["labels"]) != labels or np.shape(arr["positions"]) != pos.shape \
                or not np.array_equal(np.asarray(arr["positions"], float), pos):
            raise ValueError("parts must describe the same positions")
        clash = set(meta["controllers"]) & set(names) or set(meta["orders"]) & set(orders)
        if clash:
            raise ValueError(f"parts must hold disjoint controllers and orders, both hold "
                             f"{sorted(map(str, clash))}")
        names += list(meta["controllers"])
        orders += [int(n) for n in meta["orders"]]
        best.update(meta["best"])
        fixed.append(np.asarray(arr["h2_fixed"], float).reshape(pos.shape[0], -1))
        tuned.append(np.asarray(arr["h2_tuned"], float).reshape(pos.shape[0], -1))
        arrays.update({k: v for k, v in arr.items() if k.startswith(("b_tuned_", "a_tuned_"))})
    arrays["h2_fixed"] = np.concatenate(fixed, axis=1)
    arrays["h2_tuned"] = np.concatenate(tuned, axis=1)
    return arrays, {"labels": labels, "controllers": names, "orders": orders,
                    "best": {k: best[k] for k in sorted(best, key=int)}, "flow_runs": 0}
