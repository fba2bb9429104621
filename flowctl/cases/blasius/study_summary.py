"""Summaries of the Blasius study against the flow optimum (:mod:`.study_optimum`).

The distance of a design to the optimum of its order, the ``flow_optimum`` entries of
``metrics.json``, the flow runs each method used and the report's paragraphs on them.
"""

from __future__ import annotations

import numpy as np


def _fmt(x: object, digits: int = 4) -> str:
    if x is None:
        return "-"
    if isinstance(x, str):
        return x
    x = float(x)
    if not np.isfinite(x):
        return str(x)
    return f"{x:.{digits}g}"


def distance_to_optimum(row: dict, optimum: dict[int, float]) -> float | None:
    """``design / optimum - 1`` of a controller row against the flow optimum of its order.

    Parameters
    ----------
    row : dict
        ``order``, ``stable_in_flow``, ``h2_normalized_flow`` of a controller.
    optimum : dict
        Flow optimum (normalised H2, stable in the flow) of each order.

    Returns
    -------
    float or None
        The relative distance (inf for a loop unstable in the flow); None where the order
        has no optimum or the controller was not run.
    """
    n = row.get("order")
    if n not in optimum or row.get("stable_in_flow") is None:
        return None
    if not row["stable_in_flow"]:
        return float("inf")
    return float(row["h2_normalized_flow"]) / float(optimum[n]) - 1.0


def order_paragraphs(rows: list[dict], orders: list[int],
                      episodes: dict[int, list[dict]] | None = None) -> str:
    """The report's paragraph per controller order: the designs against the flow optimum.

    Parameters
    ----------
    rows : list of dict
        Controller rows of the report.
    orders : list of int
        Controller orders.
    episodes : dict of int to list of dict, optional
        Episodes of the ROM loop per order.

    Returns
    -------
    str
        The text.
    """
    by = {r["name"]: r for r in rows}
    out = []
    for n in orders:
        o = by.get(f"flow optimum K{n}")
        if o is None or not o["stable_in_flow"]:
            continue
        cands = [(by[m]["h2_normalized_flow"], m) for m in (f"ERA+systune K{n}",
                                                            f"ROM design K{n}")
                 if m in by and by[m]["stable_in_flow"]]
        if not cands:
            out.append(f"Order {n}: no design is stable in the flow; the optimum is "
                       f"{_fmt(o['h2_normalized_flow'])}.")
            continue
        h, m = min(cands)
        out.append(f"Order {n}: the flow optimum is {_fmt(o['h2_normalized_flow'])}; closest "
                   f"is {m} at {_fmt(h)} ({100 * (h / o['h2_normalized_flow'] - 1):+.2f} %)"
                   + "; ".join([""] + [f"{mm} {_fmt(hh)}" for hh, mm in cands if mm != m])
                   + ".")
        ep = (episodes or {}).get(n, [])
        if ep:
            raw = ep[0]["h2_rom_design"]
            acc = [r["accepted_fraction"] for r in ep]
            out.append(f"The ROM design of one pass (the paper's method) gives {_fmt(raw)} in "
                       f"the flow; the fractions of its move the flow accepted per episode: "
                       f"{acc}" + (" (none: the ROMs' step lowers the cost in the design "
                                   "band but raises the H2 norm off it)" if max(acc) == 0
                                   else "") + ".")
    return " ".join(out)


def optimum_text(opt: list[dict], cfg: dict) -> str:
    """The report's paragraph on the flow optimum search.

    Parameters
    ----------
    opt : list of dict
        One row per order of the flow optimum.
    cfg : dict
        The study configuration.

    Returns
    -------
    str
        The text.
    """
    if not opt:
        return "Flow optimum: disabled in this configuration."
    o = cfg["optimum"]
    how = ("every evaluation the exact closed loop of the flow's two measured open-loop "
           "impulse responses (the flow is linear and the controllers act at the sample "
           "time of its Markov parameters, so no model enters), the optimum then run in "
           "the flow" if o["evaluate"] == "markov" else
           "every evaluation a closed-loop impulse response simulated in the flow")
    parts = [f"Flow optimum of each order by direct search ({how}); order 0 by a scan "
             f"refined until the gain is located to {100 * o['rel_tol']:g} %, higher orders "
             f"by CMA-ES ({o['max_evals']} evaluations, restarted from the best point at the "
             f"relative scales {o['step_rel']}) from the designs of the order and the "
             f"optimum of the order below, polished by a pattern search "
             f"({o['polish_evals']} evaluations); a loop whose response does not decay is "
             "infeasible."]
    for r in opt:
        parts.append(f"Order {r['order']}: H2/H2,0 = {_fmt(r['h2_normalized_flow'])} in the "
                     f"flow (search value {_fmt(r['h2_search'], 8)}), b = "
                     f"{[float(f'{x:.6g}') for x in r['b']]}, a = "
                     f"{[float(f'{x:.6g}') for x in r['a']]}, {r['evaluations']} evaluations, "
                     f"{r['flow_runs']} flow runs, {r['flow_time']:.0f} flow time units "
                     f"({r['message']}).")
    return " ".join(parts)


def optimum_metrics(res: dict, by: dict[str, dict]) -> list[dict]:
    """The ``flow_optimum`` list of ``metrics.json``: one entry per order.

    Parameters
    ----------
    res : dict
        Pipeline results (``optimum``: per order the search step's arrays and meta).
    by : dict
        Controller rows by name (:func:`controller_rows`).

    Returns
    -------
    list of dict
        ``order``, ``h2_normalized_flow`` (measured by the closed-loop run in the flow),
        ``h2_search`` (the search evaluator's value), ``b``, ``a``, ``flow_runs`` (the
        search's own closed-loop flow runs plus the verifying run), ``flow_time`` (their
        flow time units), ``evaluations``, ``evaluator``, ``stable_in_flow``, ``message``.
    """
    out = []
    for n, (arr, meta) in sorted(res.get("optimum", {}).items()):
        row = by.get(f"flow optimum K{n}", {})
        clir = res["b3"].get(f"clir_optimum_K{n}")
        verify_t = float(clir[1].get("flow_time", 0.0)) if clir is not None else 0.0
        out.append({"order": n, "h2_normalized_flow": row.get("h2_normalized_flow"),
                    "stable_in_flow": row.get("stable_in_flow"),
                    "h2_search": meta.get("h2_search"),
                    "b": [float(x) for x in np.ravel(arr["b"])],
                    "a": [float(x) for x in np.ravel(arr["a"])],
                    "flow_runs": int(meta.get("flow_runs", 0)) + (clir is not None),
                    "flow_time": float(meta.get("flow_time", 0.0)) + verify_t,
                    "evaluations": int(meta.get("evaluations", 0)),
                    "evaluator": meta.get("evaluator"), "message": meta.get("message"),
                    "bracket": meta.get("bracket")})
    return out


def flow_run_counts(res: dict) -> dict[str, dict]:
    """Flow runs each method's design used (the checking closed-loop runs not counted).

    Parameters
    ----------
    res : dict
        Pipeline results.

    Returns
    -------
    dict
        Per method ``runs`` (int) and ``what`` (text).
    """
    n_f = len(res["Fs"])
    ep = [r for v in res.get("episodes", {}).values() for r in v]
    deployed = sum(int(r["flow_runs"]) for r in ep)
    out = {"ERA + systune": {"runs": 2, "what": "open-loop impulse responses from w and a"},
           "ROM design": {"runs": 2 + 2 * n_f + deployed,
                          "what": f"the two impulse responses (ERA-ROM for the initial K0), "
                                  f"{n_f} developed uncontrolled and {n_f} controlled "
                                  f"sine runs; {len(ep)} episodes accepted by the H2 "
                                  "from the impulse responses"
                                  + (f", {deployed} deployments of the adaptive loop with "
                                     "refitted ROMs" if deployed else "")}}
    for n, (_, meta) in sorted(res.get("optimum", {}).items()):
        ev = meta.get("evaluator")
        runs = 2 + int(meta.get("flow_runs", 0)) if ev == "markov" else int(meta["flow_runs"])
        what = (f"{meta.get('evaluations')} evaluations "
                + ("from the two open-loop impulse responses (exact for the linear flow)"
                   if ev == "markov" else "as closed-loop runs in the flow"))
        out[f"flow optimum K{n}"] = {"runs": runs, "what": what}
    return out


def band_table(Y: np.ndarray, res: dict, dt: float, Re: float) -> list[dict]:
    """|G_zw,cl / G_zw| in the flow below, in and above the design band, per controller.

    From the exact closed loops of the flow's measured open-loop responses
    (:func:`flowctl.cases.blasius.study_optimum.closed_loop_from_markov`): where a design
    trades amplification off the band for attenuation in it.

    Parameters
    ----------
    Y : ndarray, shape (2, 2, N)
        The flow's Markov parameters.
    res : dict
        Pipeline results (``Fs``, ``baselines``, ``designs``, ``optimum``).
    dt : float
        Sample time.
    Re : float
        Reynolds number (``omega = F Re``).

    Returns
    -------
    list of dict
        One row per controller: ``controller`` and the ratio at each frequency ``F``.
    """
    from flowctl.cases.blasius.study_optimum import closed_loop_from_markov

    Fs = np.asarray(res["Fs"], float)
    step = float(Fs[1] - Fs[0]) if Fs.size > 1 else 0.25 * float(Fs[0])
    F = np.concatenate([Fs[0] * np.array([0.25, 0.5, 0.75]), Fs,
                        Fs[-1] + step * np.arange(1, 4)])
    k = np.arange(Y.shape[2])
    E = np.exp(-1j * np.outer(F * Re * dt, k))
    g0 = np.abs(E @ Y[1, 0])
    ctrl = []
    for n in sorted(res["designs"]):
        if res["baselines"][n][1].get("ok"):
            ctrl.append((f"ERA+systune K{n}", res["baselines"][n][0]))
        arr = res["designs"][n][0]
        if "b_onepass" in arr:
            ctrl.append((f"ROM design K{n}, one pass",
                         {"b": arr["b_onepass"], "a": arr["a_onepass"]}))
        ctrl.append((f"ROM design K{n}", arr))
        if n in res.get("optimum", {}) and res["optimum"][n][1].get("ok"):
            ctrl.append((f"flow optimum K{n}", res["optimum"][n][0]))
    rows = []
    for name, c in ctrl:
        z, _ = closed_loop_from_markov(Y, np.ravel(c["b"])[None], np.ravel(c["a"])[None])
        row: dict = {"controller": name}
        for f, v in zip(F, np.abs(E @ z[0]) / g0):
            tag = " (band)" if np.any(np.isclose(f, Fs, rtol=1e-9)) else ""
            row[f"F = {f:.3g}{tag}"] = float(v)
        rows.append(row)
    return rows


def margin_columns(rows: list[dict], plant: object) -> None:
    """Add gain and phase margins on the ERA-ROM loop to every fixed-order controller row.

    The margins are :func:`flowctl.margins.loop_margins` of ``L = -K G_ya`` with ``G_ya``
    the ERA-ROM's actuator-to-feedback-sensor channel: how far the controller's gain and
    phase may drift before the loop *of the model* loses stability (the flow column says
    whether the flow's own loop is stable). Rows without coefficients (the uncontrolled
    flow, state-space controllers) and rows of a moved sensor (whose loop is not the
    ERA-ROM's: its feedback row belongs to the original position) get None.

    Parameters
    ----------
    rows : list of dict
        Controller rows with ``b``, ``a`` (lists or None) and ``sample_time``; updated in
        place with ``gain_margin`` (ratio; inf where the loop has no phase crossover),
        ``phase_margin`` (degrees; inf without a gain crossover) and ``margins_stable``
        (the model's closed loop is stable).
    plant : control.StateSpace
        The ERA-ROM, inputs ``[w, a]``, outputs ``[y_fb, z]``, at the controllers' sample
        time.

    Returns
    -------
    None
    """
    from flowctl.controllers import discrete_controller
    from flowctl.margins import loop_margins

    for r in rows:
        r.update(gain_margin=None, phase_margin=None, margins_stable=None)
        b, a = r.get("b"), r.get("a")
        if b is None or not np.any(np.asarray(b, float)) or "moved sensor" in r["name"]:
            continue
        K = discrete_controller(np.asarray(b, float), np.asarray(a, float),
                                float(r["sample_time"]))
        try:
            m = loop_margins(plant, K)
        except (ValueError, TypeError):   # an ill-posed loop (poles at infinity)
            continue
        r.update(gain_margin=float(m.gain_margin), phase_margin=float(m.phase_margin),
                 margins_stable=bool(m.closed_loop_stable))


def margins_cell(row: dict | None) -> str:
    """``'GM x, PM y deg'`` of a controller row with margins (:func:`margin_columns`).

    Parameters
    ----------
    row : dict or None
        Controller row.

    Returns
    -------
    str
        The margins on the ERA-ROM loop, ``'-'`` where there are none.
    """
    if row is None or row.get("gain_margin") is None:
        return "-"
    gm, pm = row["gain_margin"], row["phase_margin"]
    if row.get("margins_stable") is False:
        return "unstable on the ERA-ROM"
    return f"GM {_fmt(gm, 3)}, PM {_fmt(pm, 3)} deg"


def design_text(res: object, cfg: dict) -> str:
    """The report's paragraph on the ROM design's cost and whether the flow's guard fired.

    Parameters
    ----------
    res : BlasiusResults
        Pipeline results (``designs``, ``episodes``).
    cfg : dict
        The study configuration.

    Returns
    -------
    str
        The text.
    """
    w = float(cfg["design"].get("broadband", 0.0))
    parts = []
    if w > 0:
        parts.append(
            "The ROM design's cost: the paper's band cost on the frequency-specific "
            f"OpInf-ROMs plus {w:g} x its uncontrolled value times (H2/H2,0)^2 of the loop "
            "on the ERA-ROM (design.broadband): the OpInf-ROMs are fitted to runs forced "
            "at their own frequency and see the loop nowhere else, so a dynamic controller "
            "designed on them alone places gain (and lightly damped poles) off the band "
            "unseen, and the H2 norm in the flow pays; the ERA-ROM of the two impulse "
            "responses sees the whole band of frequencies. A step whose loop the ERA-ROM "
            "calls unstable is refused.")
    else:
        parts.append("The ROM design's cost is the paper's band cost alone "
                     "(design.broadband = 0).")
    d = cfg["design"]
    if d.get("band_scale", "common") == "common":
        parts.append(
            "The band cost divides every ROM's u_p by the largest uncontrolled amplitude of "
            "the band (design.band_scale = 'common'), so that each design frequency counts "
            "by its share of the uncontrolled energy, as in the H2 norm; divided by each "
            "frequency's own amplitude ('per_frequency') every frequency counts alike, and "
            "the weakly amplified upper band, where a gain that is H2-optimal amplifies the "
            "wave, drives the design to a lower gain than the flow's optimum.")
    parts.append(
        "Each order starts from the candidate with the lowest flow H2 when deployed among "
        "those the ROMs keep bounded and the ERA-ROM calls stable: the ERA + systune design "
        "of the order, or the design of the order below embedded in it with cancelling "
        "pole/zero pairs at the origin (the same closed loop, so a stable start).")
    refit = d.get("refit", "off")
    if refit != "off":
        which = ("every order" if refit == "all" else
                 "the orders whose start the first ROMs cannot hold (their loop diverges on "
                 "them)")
        parts.append(
            f"Adaptive loop with refitted ROMs for {which} (design.refit = '{refit}', "
            f"{d.get('refit_episodes', 1)} episode(s)): each episode deploys the controller in "
            "the flow at every design frequency, adds the closed-loop data to that "
            "frequency's OpInf-ROM, refits it and redesigns from the deployed controller; "
            "the start is deployed first, so a start whose poles the first ROMs cannot see "
            "is taught to them by its own data.")
    for n, ep in sorted(getattr(res, "episodes", {}).items()):
        if not ep:
            continue
        fired = [r["episode"] for r in ep if r.get("safeguard_fired")]
        parts.append(f"Order {n}: one pass {_fmt(ep[0]['h2_rom_design'])} in the flow, "
                     f"after {len(ep)} episode(s) {_fmt(ep[-1]['h2_accepted'])}; the flow's "
                     "guard " + (f"cut the ROMs' move back in episode(s) {fired}"
                                 if fired else "did not fire (every accepted step was the "
                                 "ROMs' whole move or no move)") + ".")
    return " ".join(parts)


def sensor_neighbour_rows(res: object) -> tuple[list[dict], str]:
    """The table and paragraph of the sensor positions measured in the flow.

    Parameters
    ----------
    res : BlasiusResults
        Pipeline results (``sensor_neighbours``: the step of
        :func:`flowctl.cases.blasius.study_sensor.step_sensor_neighbours`, or None).

    Returns
    -------
    rows : list of dict
        One per position: label, x, y, the flow H2 of each controller as it is and of the
        controller of each order re-tuned to the position.
    text : str
        Which position is best for each order, and whether the original is.
    """
    step = getattr(res, "sensor_neighbours", None)
    if step is None:
        return [], ""
    arr, meta = step
    rows = []
    for i, lab in enumerate(meta["labels"]):
        row: dict = {"position": lab, "x": float(arr["positions"][i, 0]),
                     "y": float(arr["positions"][i, 1])}
        for c, name in enumerate(meta["controllers"]):
            row[name] = float(arr["h2_fixed"][i, c])
        for j, n in enumerate(meta["orders"]):
            row[f"K{n} re-tuned"] = float(arr["h2_tuned"][i, j])
        rows.append(row)
    parts = ["Sensor position judged in the flow: the feedback sensor at its original "
             "position, one and two grid cells away in x and y, and at each co-optimised "
             "position; H2/H2,0 of each controller as it is and of the controller of each "
             "order re-tuned to the position (exact closed loops of two open-loop impulse "
             "responses that record every position)."]
    for n, b in sorted(meta["best"].items(), key=lambda kv: int(kv[0])):
        if b["original_optimal"]:
            parts.append(f"Order {n}: the original position is the best of those measured "
                         f"(re-tuned {_fmt(b['h2_original'])}; no neighbour better by more "
                         "than 0.1 %).")
        else:
            xy = tuple(round(v, 4) for v in b["position"])
            parts.append(f"Order {n}: position {b['label']} {xy} is better, "
                         f"{_fmt(b['h2'])} re-tuned against {_fmt(b['h2_original'])} at "
                         "the original.")
    return rows, " ".join(parts)


def verdict_text(rows: list[dict], res: object) -> str:
    """The report's comparison of the ROM designs and the baselines in the flow.

    Parameters
    ----------
    rows : list of dict
        Controller rows of the report.
    res : BlasiusResults
        Pipeline results (``designs``).

    Returns
    -------
    str
        The text (empty without designs).
    """
    by = {r["name"]: r for r in rows}
    parts = []
    for n in sorted(res.designs):
        d, b = by.get(f"ROM design K{n}"), by.get(f"ERA+systune K{n}")
        if d is None or b is None or d["stable_in_flow"] is None:
            continue
        dv = d["h2_normalized_flow"] if d["stable_in_flow"] else float("inf")
        bv = b["h2_normalized_flow"] if b["stable_in_flow"] else float("inf")
        if dv < bv:
            parts.append(f"order {n}: the ROM design wins ({_fmt(dv)} vs {_fmt(bv)})")
        elif bv < dv:
            parts.append(f"order {n}: the ERA + systune baseline wins ({_fmt(bv)} vs "
                         f"{_fmt(dv)})")
        else:
            parts.append(f"order {n}: tie ({_fmt(dv)})")
    bnd = by.get("H2-optimal (ERA-ROM)")
    if bnd is not None:
        if bnd["stable_in_flow"] is None:
            verdict = "not available"
        else:
            verdict = _fmt(bnd["h2_normalized_flow"]) if bnd["stable_in_flow"] else "unstable"
        parts.append(f"H2-optimal bound of the ERA-ROM in the flow: {verdict} "
                     f"({bnd['evidence']})")
    return "Comparison in the flow: " + "; ".join(parts) + "." if parts else ""



def sensor_rows(res: object, by: dict[str, dict], paper: dict
                ) -> tuple[list[dict], str, list[dict]]:
    """The sensor co-optimisation's table, its verdict per order and its metrics entries.

    Parameters
    ----------
    res : BlasiusResults
        Pipeline results (``sensors``, ``sensor_accept``, ``sensor_neighbours``).
    by : dict of str to dict
        Controller rows of the report by name (``h2_normalized_flow``).
    paper : dict of int to (float, float, (float, float))
        The paper's initial and optimised H2 and displacement per order.

    Returns
    -------
    rows : list of dict
        One per order: the design's flow H2 at the original sensor, the ROMs' whole move
        in the flow (closed-loop run), the fraction of it the flow accepted and its H2.
    text : str
        Per order whether the move pays in the flow and, where it does not, whether the
        design is best at the original position among the measured neighbours.
    metrics : list of dict
        The ``sensor`` entries of ``metrics.json``.
    """
    accept = getattr(res, "sensor_accept", None) or {}
    pos_only = getattr(res, "sensors_position", None) or {}
    nb = getattr(res, "sensor_neighbours", None)
    rows, parts, out = [], [], []
    for n, (arr, meta) in sorted(res.sensors.items()):
        d = by.get(f"ROM design K{n}")
        m = by.get(f"ROM design K{n} + moved sensor")
        acc = accept.get(n)
        sb, sa, sd = paper.get(n, (None, None, (None, None)))
        j_ratio = (float(meta["J"]) / float(meta["J0"])
                   if np.isfinite(float(meta["J0"])) and float(meta["J0"]) else None)
        row = {"controller": f"order {n}",
               "H2/H2,0 initial sensor": d["h2_normalized_flow"] if d else None,
               "H2/H2,0 optimised sensor (flow)": m["h2_normalized_flow"] if m else None,
               "H2/H2,0 position only (flow)": (acc[1]["h2_full"].get("position")
                                                if acc else None),
               "accepted": (f"{acc[1]['move'] or 'none'} {acc[1]['lam']:g}" if acc else None),
               "H2/H2,0 accepted (flow)": acc[1]["h2"] if acc else None,
               "dx": float(arr["displacement"][0]), "dy": float(arr["displacement"][1]),
               "ROM J/J0": j_ratio, "paper initial": sb, "paper optimised": sa,
               "paper (dx, dy)": f"({sd[0]}, {sd[1]})"}
        rows.append(row)
        entry = {"order": n, "position0": arr["position0"].tolist(),
                 "position": arr["position"].tolist(),
                 "displacement": arr["displacement"].tolist(), "sigma": meta["sigma"],
                 "sigma_widened": meta["widened"]}
        if n in pos_only:
            entry["position_only"] = np.asarray(pos_only[n][0]["position"]).tolist()
        if acc:
            entry.update(accepted_move=acc[1]["move"], accepted_fraction=acc[1]["lam"],
                         position_accepted=np.asarray(acc[0]["position"]).tolist(),
                         b_accepted=np.asarray(acc[0]["b"]).tolist(),
                         a_accepted=np.asarray(acc[0]["a"]).tolist(),
                         h2_normalized_flow_initial=acc[1]["h2_from"],
                         h2_normalized_flow_moved=acc[1]["h2_full"].get("joint"),
                         h2_normalized_flow_position_only=acc[1]["h2_full"].get("position"),
                         h2_normalized_flow_accepted=acc[1]["h2"], move_pays=acc[1]["pays"])
        if meta.get("diverged"):
            parts.append(f"Order {n}: joint move {meta['diverged']}.")
        if acc:
            whole = ", ".join(f"{m} {_fmt(v)}" for m, v in acc[1]["h2_full"].items())
            if acc[1]["pays"]:
                xy = tuple(round(float(v), 4) for v in acc[0]["position"])
                parts.append(f"Order {n}: the co-optimisation pays in the flow: "
                             f"{_fmt(acc[1]['lam'])} of the {acc[1]['move']} move accepted, "
                             f"sensor at {xy}, H2/H2,0 {_fmt(acc[1]['h2_from'])} -> "
                             f"{_fmt(acc[1]['h2'])} (whole moves: {whole}).")
            else:
                parts.append(f"Order {n}: no fraction of the ROMs' moves lowers the flow H2 "
                             f"(whole moves: {whole}; the design {_fmt(acc[1]['h2_from'])}); "
                             "the sensor stays.")
        if nb is not None and not (acc and acc[1]["pays"]):
            narr, nmeta = nb
            name = f"ROM design K{n}"
            if name in nmeta["controllers"]:
                c = nmeta["controllers"].index(name)
                h = np.asarray(narr["h2_fixed"], float)[:, c]
                labels = nmeta["labels"]
                cand = [i for i, lab in enumerate(labels) if " move " not in lab]
                k = min(cand, key=lambda i: h[i])
                best_here = bool(h[k] >= h[0] * (1 - 1e-9))
                entry["original_optimal_for_design"] = best_here
                parts.append(
                    f"For the design as it is the original position is the best of the "
                    f"measured neighbours ({_fmt(h[0])}; next best {labels[k] if k else '-'})."
                    if best_here else
                    f"For the design as it is, neighbour {labels[k]} is better "
                    f"({_fmt(h[k])} against {_fmt(h[0])} at the original).")
        out.append(entry)
    text = ("Two moves come from the ROMs, the paper's joint move of position and "
            "controller and the position alone with the designed controller held (the "
            "frequency-specific ROMs see the loop only in the band, so a controller they "
            "retune can lose off the band what it gains in it); the flow accepts the best "
            "point at the fractions of the designs' steps along either, the design at the "
            "original position included, each point the exact closed loop of the probe "
            "impulse responses there. " + " ".join(parts)) if parts else ""
    return rows, text, out
