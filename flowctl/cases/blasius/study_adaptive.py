"""The paper's adaptive loop for the Blasius ROM designs: deploy, add the data, refit, redesign.

Each episode deploys the current controller in the flow at every design frequency (a
controlled sine run from the developed state, projected on that frequency's POD basis), adds
the closed-loop data to the data of that frequency's OpInf-ROM, refits the ROM on all of it,
and designs from the deployed controller on the refitted ROMs
(:func:`flowctl.cases.blasius.study_steps.step_design`). The ROMs of the first fit saw only
the loop of the order-0 baseline; a controller whose poles lie where those ROMs are blind
(a pole at the controller's Nyquist frequency, a lightly damped pair off the band) diverges
or grows on them, although its loop is stable in the flow. After its own deployment the
ROMs hold that loop, and the design can move from it.

Every episode records the flow H2 of the deployed controller and of the ROM design (the
exact closed loop of the flow's two open-loop impulse responses, the unguarded design's
value) and the ROMs' residuals; with ``design.guard`` the next deployment is the step
towards the design that the flow accepts
(:func:`flowctl.cases.blasius.study_optimum.step_flow_line_search`), otherwise the design
itself.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from flowctl.cases.blasius import study_flow as sf
from flowctl.cases.blasius import study_optimum as so
from flowctl.cases.blasius import study_rom as sr
from flowctl.cases.blasius.study_steps import controller_spec, step_design, step_rom

__all__ = ["refit_design"]


def refit_design(cfg: dict, fd: dict, R: Any, Y: np.ndarray, n: int, b0: Any, a0: Any,
                 runs0: list[dict], roms0: list[dict], q0s: np.ndarray, periods: np.ndarray,
                 scales: np.ndarray, states: Path, era_arr: dict | None = None
                 ) -> tuple[tuple[dict, dict], list[dict], list[dict]]:
    """The ROM design of one order by the adaptive loop with refitted OpInf-ROMs.

    Parameters
    ----------
    cfg : dict
        Study configuration (``design.refit_episodes`` episodes, ``design.guard``).
    fd : dict
        :class:`flowctl.cases.blasius.config.BlasiusConfig` fields.
    R : flowctl.steps.StepRunner
        The study's runner (each deployment a batch of flow runs, each fit and design a
        step, so ``--resume`` continues by episode).
    Y : ndarray, shape (2, 2, N)
        The flow's open-loop Markov parameters at the controller sample time.
    n : int
        Controller order.
    b0, a0 : array_like, shapes (n + 1,) and (n,)
        The start, deployed in episode 1.
    runs0 : list of dict
        The controlled runs of the first ROM fit, one per design frequency.
    roms0 : list of dict
        The ROMs of the first fit (used when no episode runs).
    q0s : ndarray, shape (K, r)
        ROM states at switch-on (the same developed state and basis in every deployment).
    periods, scales : ndarray, shape (K,)
        Forcing periods and signal scales of the band cost.
    states : pathlib.Path
        Directory of the developed states and POD bases (``dev_F{i}_*``, ``basis_F{i}.npy``).
    era_arr : dict, optional
        The ERA step's arrays (the broadband term of the cost).

    Returns
    -------
    design : (dict, dict)
        Arrays (``b``, ``a``, ``history`` of the last design, ``b0``, ``a0``, ``b_onepass``,
        ``a_onepass``) and meta (``J0``, ``J``, ``stopped``) of the result.
    episodes : list of dict
        Per episode: ``order``, ``episode``, ``h2_deployed``, ``h2_rom_design`` (unguarded),
        ``accepted_fraction``, ``h2_accepted``, ``rom_cost``, ``rom_residual`` (mean over
        the refitted ROMs taken), ``refits_refused`` (the frequencies whose refit was not
        taken: its loop diverged without control or under the deployed controller, so the
        ROM before it stays), ``flow_runs``, ``safeguard_fired``.
    roms : list of dict
        The ROMs the last design was made on (the refitted ones where taken).
    """
    d = cfg["design"]
    tl = cfg["timeline"]
    cdt = cfg["impulse"]["sample_dt"]
    Fs = d["F_min"] + d["F_step"] * np.arange(d["n_F"])
    snap = {"x_range": cfg["snapshots"]["x_range"], "y_range": cfg["snapshots"]["y_range"],
            "every": cfg["snapshots"]["every"]}
    fun = so.markov_cost(Y, Y[1, 0], cdt, cfg["h2"]["tail_tol"], n)

    def flow_h2(x: np.ndarray) -> float:
        h, ok = fun(x[None])
        return float(h[0]) if ok[0] else float("inf")

    x_cur = np.concatenate([np.ravel(b0), np.ravel(a0)]).astype(float)
    data = [[r] for r in runs0]
    roms = list(roms0)
    hist: list[dict] = []
    first: tuple[dict, dict] | None = None
    arr: dict = {}
    meta: dict = {}
    for e in range(1, int(d["refit_episodes"]) + 1):
        b_c, a_c = so.split_coefficients(x_cur, n)
        tasks = []
        for i, F in enumerate(Fs):
            tasks.append((f"deploy_K{n}_ep{e}_F{i}", sf.run_controlled,
                          (fd, float(F), tl["amplitude"], tl["t_after"], snap,
                           str(states / f"dev_F{i}_state.npz"),
                           str(states / f"dev_F{i}_unc.npy"), controller_spec(b_c, a_c, cdt)),
                          {"r_a": cfg["rom"]["r_a"], "r_c": cfg["rom"]["r_c"],
                           "chunk": cfg["run"]["chunk"],
                           "basis_path": str(states / f"basis_F{i}.npy")}, ()))
        got = R.batch(tasks, f"adaptive K{n} episode {e}: deployments")
        for i in range(len(Fs)):
            run, rmeta = got[f"deploy_K{n}_ep{e}_F{i}"]
            if not rmeta.get("diverged"):   # a diverged deployment carries no usable fit data
                data[i].append(run)
        residual = []
        refused = []
        for i in range(len(Fs)):
            rom, rm = R.step(f"refit_K{n}_ep{e}_F{i}", step_rom, data[i], cfg)
            # a refit whose loop diverges without control or under the deployed controller
            # (whose data it was given) is worse than the ROM it replaces: not taken
            if _holds(rom, q0s[i], [(np.zeros(1), np.zeros(0)), (b_c, a_c)], cfg):
                roms[i] = rom
                residual.append(float(rm["residual"]))
            else:
                refused.append(i)
        arr, meta = R.step(f"design_K{n}_refit_ep{e}", step_design, roms, q0s, b_c, a_c, cfg,
                           periods, scales, era_arr)
        if first is None:
            first = (arr, meta)
        x_rom = np.concatenate([np.ravel(arr["b"]), np.ravel(arr["a"])])
        h_dep = flow_h2(x_cur)
        h_rom = flow_h2(x_rom)
        row = {"order": n, "episode": e, "h2_deployed": h_dep, "h2_rom_design": h_rom,
               "rom_cost": [meta["J0"], meta["J"]],
               "rom_residual": float(np.mean(residual)) if residual else float("nan"),
               "refits_refused": refused,
               "designed": bool(meta.get("designed", True)),
               "flow_runs": len(Fs)}
        if d["guard"]:
            ls_arr, ls_meta = R.step(f"accept_K{n}_refit_ep{e}", so.step_flow_line_search,
                                     Y, n, x_cur, x_rom, cfg, fd)
            x_next = np.concatenate([np.ravel(ls_arr["b"]), np.ravel(ls_arr["a"])])
            row.update(accepted_fraction=ls_meta["lam"], h2_accepted=ls_meta["h2"],
                       safeguard_fired=bool(ls_meta["lam"] < 1.0
                                            and ls_meta["h2"] < h_rom * (1.0 - 1e-9)))
        else:
            # unguarded: the design is deployed as it is (a loop unstable in the flow is not:
            # the deployment would diverge; the deployed controller is kept and it says so)
            ok = np.isfinite(h_rom)
            x_next = x_rom if ok else x_cur
            row.update(accepted_fraction=1.0 if ok else 0.0,
                       h2_accepted=h_rom if ok else h_dep, safeguard_fired=not ok)
        hist.append(row)
        x_cur = x_next
    b, a = so.split_coefficients(x_cur, n)
    if first is None:   # no episode: nothing deployed, the start stands
        return ({"b": b, "a": a, "history": np.zeros(0), "b0": np.ravel(b0),
                 "a0": np.ravel(a0), "b_onepass": b, "a_onepass": a},
                {"J0": float("nan"), "J": float("nan"), "stopped": "no episode"}), hist, roms
    out = ({"b": b, "a": a, "history": arr["history"], "b0": np.ravel(b0), "a0": np.ravel(a0),
            "b_onepass": first[0]["b"], "a_onepass": first[0]["a"]},
           {"J0": first[1]["J0"], "J": meta["J"],
            "stopped": f"{meta['stopped']}; {len(hist)} episode(s) with refitted ROMs"})
    return out, hist, roms


def _holds(rom: dict, q0: np.ndarray, controllers: list[tuple[np.ndarray, np.ndarray]],
           cfg: dict) -> bool:
    """Whether a ROM keeps the loop of every controller bounded over the design horizon."""
    from flowctl._validation import SimulationDiverged

    cdt = cfg["impulse"]["sample_dt"]
    rom_dt = cfg["design"]["rom_dt"]
    n_steps = int(round(cfg["timeline"]["t_after"] / rom_dt))
    for b, a in controllers:
        try:
            z = sr.rom_closed_loop_z([rom], np.asarray(q0)[None], b, a, cdt, rom_dt, n_steps)
        except SimulationDiverged:
            return False
        if not bool(np.all(np.isfinite(z.detach().numpy()))):
            return False
    return True
