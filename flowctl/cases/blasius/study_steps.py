"""Steps of the Blasius study (:mod:`.study`): designs, model fits, flow verdicts.

Each ``step_*`` function takes plain data and returns ``(arrays, meta)`` for
:meth:`flowctl.runstore.RunStore.save`; the study runs them through its step runner.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flowctl._validation import SimulationDiverged
from flowctl.cases.blasius import study_rom as sr
from flowctl.cases.blasius.config import BlasiusConfig
from flowctl.cases.blasius.reference import PAPER_H2 as PAPER_H2  # noqa: F401 - re-exported
from flowctl.cases.blasius.reference import PAPER_SENSOR as PAPER_SENSOR  # noqa: F401
from flowctl.cases.blasius.study_verdict import flow_stability  # noqa: F401 - re-exported

#: Weight of the ERA-ROM's broadband closed-loop energy in the ROM design's cost relative
#: to the band cost of the frequency-specific ROMs (``design.broadband``).
BROADBAND_WEIGHT = 10.0


# ----------------------------------------------------------------------------- helpers
def controller_spec(b: Any, a: Any, dt: float) -> dict:
    """A fixed-order controller as the JSON spec a flow run accepts.

    Parameters
    ----------
    b, a : array_like
        Numerator and denominator coefficients (``a`` without its leading 1).
    dt : float
        Sample time of the controller.

    Returns
    -------
    dict
        ``{"kind": "tf", "b": [...], "a": [...], "dt": dt}``.
    """
    return {"kind": "tf", "b": [float(x) for x in np.ravel(b)],
            "a": [float(x) for x in np.ravel(a)], "dt": float(dt)}


# ----------------------------------------------------------------------------- steps
def step_era(Y: np.ndarray, cfg: dict) -> tuple[dict, dict]:
    """The ERA-ROM of the impulse responses, with its fit diagnostics.

    Parameters
    ----------
    Y : numpy.ndarray
        Markov parameters, shape ``(n_out, n_in, N)``.
    cfg : dict
        The study configuration.

    Returns
    -------
    arrays : dict
        Arrays to store.
    meta : dict
        JSON metadata to store.
    """
    res = sr.era_model(Y, cfg["impulse"]["sample_dt"], cfg["era"]["n_states"],
                       cfg["era"]["stride"])
    s = res["sys"]
    arrays = {"A": s.A, "B": s.B, "C": s.C, "D": s.D, "hsv": res["hsv"], "Y_era": res["Y_era"],
              "fit_error_channels": res["fit_error_channels"]}
    return arrays, {"fit_error": res["fit_error"], "n_states": res["n_states"],
                    "n_requested": res["n_requested"], "n_cap": res["n_cap"],
                    "n_era": res["n_era"], "n_dropped": res["n_dropped"], "rho": res["rho"]}


def era_plant(arr: dict, dt: float) -> Any:
    """The ERA-ROM stored by :func:`step_era` as a discrete state-space plant.

    Parameters
    ----------
    arr : dict
        The ERA step's arrays (``A``, ``B``, ``C``, ``D``).
    dt : float
        Sample time.

    Returns
    -------
    control.StateSpace
        The discrete plant ``[w, a] -> [y_fb, z]``.
    """
    import control

    return control.ss(arr["A"], arr["B"], arr["C"], arr["D"], dt)


def step_baseline(era_arr: dict, cfg: dict, order: int) -> tuple[dict, dict]:
    """The ERA + systune-style fixed-order H2 baseline of one order.

    Parameters
    ----------
    era_arr : dict
        The ERA step's arrays (``A``, ``B``, ``C``, ``D``) of the ERA-ROM.
    cfg : dict
        The study configuration.
    order : int
        Controller order.

    Returns
    -------
    arrays : dict
        Arrays to store.
    meta : dict
        JSON metadata to store.
    """
    from flowctl.design import fixed_order_h2

    plant = era_plant(era_arr, cfg["impulse"]["sample_dt"])
    b = cfg["baseline"]
    try:
        res = fixed_order_h2(plant, order, starts=b["starts"], seed=b["seed"],
                             max_iter=b["max_iter"])
    except RuntimeError as exc:
        return {"b": np.zeros(order + 1), "a": np.zeros(order)}, {
            "ok": False, "error": str(exc), "order": order}
    return {"b": res.b, "a": res.a}, {"ok": True, "h2_rom": res.h2,
                                      "h2_rom_open": res.h2_open_loop,
                                      "rho": res.spectral_radius, "status": res.status,
                                      "order": order, "design_wall_s": res.wall_time}


def step_h2opt(era_arr: dict, cfg: dict) -> tuple[dict, dict]:
    """The H2-optimal bound on the ERA-ROM, the regularisation raised until it solves.

    Parameters
    ----------
    era_arr : dict
        The ERA step's arrays (``A``, ``B``, ``C``, ``D``) of the ERA-ROM.
    cfg : dict
        The study configuration.

    Returns
    -------
    arrays : dict
        Arrays to store.
    meta : dict
        JSON metadata to store.
    """
    from flowctl.controllers import LTIController
    from flowctl.design import h2_optimal

    plant = era_plant(era_arr, cfg["impulse"]["sample_dt"])
    errors = []
    # the regularisation rho makes the Riccati equations regular; the default 1e-6 can be
    # too small for an ERA-ROM with lightly damped modes, so larger values are tried in turn
    # (the bound then is that of a slightly penalised problem; rho is reported)
    for rho in (1e-6, 1e-4, 1e-2):
        try:
            res = h2_optimal(plant, rho=rho)
            break
        except Exception as exc:  # noqa: BLE001 - the bound is reported as missing, not fatal
            errors.append(f"rho={rho:g}: {type(exc).__name__}: {exc}")
    else:
        return {}, {"ok": False, "error": "; ".join(errors)}
    K = LTIController(res.controller)
    s = K.sys
    return {"A": s.A, "B": s.B, "C": s.C, "D": s.D}, {
        "ok": True, "h2_rom": res.h2, "h2_rom_open": res.h2_open_loop,
        "rho": res.spectral_radius, "order": int(s.A.shape[0]), "regularisation": rho,
        "failed_tries": errors}


def step_kp_era(era_arr: dict, cfg: dict, Re: float) -> tuple[dict, dict]:
    """The proportional gain chosen on the ERA-ROM at the single-frequency F.

    Parameters
    ----------
    era_arr : dict
        The ERA step's arrays (``A``, ``B``, ``C``, ``D``) of the ERA-ROM.
    cfg : dict
        The study configuration.
    Re : float
        Reynolds number of the inlet displacement thickness.

    Returns
    -------
    arrays : dict
        Arrays to store.
    meta : dict
        JSON metadata to store.
    """
    plant = era_plant(era_arr, cfg["impulse"]["sample_dt"])
    r = sr.kp_on_era(plant, cfg["single"]["F"], Re)
    return {}, r


def step_rom(runs: list[dict], cfg: dict) -> tuple[dict, dict]:
    """The OpInf-ROM of the given flow runs and its eigenvalues.

    Parameters
    ----------
    runs : list of dict
        Flow runs with snapshots.
    cfg : dict
        The study configuration.

    Returns
    -------
    arrays : dict
        Arrays to store.
    meta : dict
        JSON metadata to store.
    """
    rom = sr.fit_rom(runs, cfg["snapshots"]["every"], cfg["rom"]["reg_rel"])
    eig = np.linalg.eigvals(rom["A"])
    return {"A": rom["A"], "B": rom["B"], "C": rom["C"], "eig": eig}, {
        "residual": rom["residual"], "reg": list(rom["reg"]),
        "max_real_eig": float(np.max(eig.real))}


def uncontrolled_ref(dev: dict, F: float, Re: float, dt: float, n_periods: int
                      ) -> tuple[float, float]:
    """(A_ref, J1_ref) of z_p from the uncontrolled window (whole periods).

    Parameters
    ----------
    dev : dict
        The uncontrolled flow run (its ``z_p`` record).
    F : float
        Nondimensional frequency of the forcing.
    Re : float
        Reynolds number.
    dt : float
        Sample time of ``z_p``.
    n_periods : int
        Periods of the cost window.

    Returns
    -------
    A_ref : float
        Amplitude of ``z_p``.
    J1_ref : float
        Energy of ``z_p`` over ``n_periods`` periods.
    """
    z = np.asarray(dev["z_p"], float)
    T = 2 * np.pi / (F * Re)
    m = int(np.floor(z.size * dt / T) * T / dt) or z.size
    zz = z[-m:]
    return float(np.max(np.abs(zz))), float(n_periods * T * np.mean(zz ** 2))


def initial_state(run: dict) -> np.ndarray:
    """The ROM state at the start of control of a flow run.

    Parameters
    ----------
    run : dict
        A flow run with the projected states ``Q_ctrl``.

    Returns
    -------
    numpy.ndarray
        The state, shape ``(n,)``.
    """
    return np.asarray(run["Q_ctrl"][:, 0], float)


def step_design(roms: list[dict], q0: np.ndarray, b0: Any, a0: Any, cfg: dict,
                 periods: np.ndarray, scales: np.ndarray, era_arr: dict | None = None
                 ) -> tuple[dict, dict]:
    """The gradient design of the fixed-order controller through the OpInf-ROMs.

    With ``era_arr`` and ``design.broadband > 0`` the band cost of the OpInf-ROMs gains the
    broadband closed-loop energy of the ERA-ROM (:func:`.study_rom.design_controller`).

    Parameters
    ----------
    roms : list of dict
        One OpInf-ROM per design frequency.
    q0 : numpy.ndarray
        Initial ROM states, one row per ROM.
    b0, a0 : array_like
        Starting controller coefficients.
    cfg : dict
        The study configuration.
    periods : numpy.ndarray
        Forcing period of each ROM.
    scales : numpy.ndarray
        Normalisation of each ROM's cost.
    era_arr : dict, optional
        The ERA step's arrays: the broadband model of the cost.

    Returns
    -------
    arrays : dict
        Arrays to store.
    meta : dict
        JSON metadata to store.
    """
    import torch

    from flowctl.design.costs import LoopH2

    torch.set_num_threads(1)
    d = cfg["design"]
    cdt = cfg["impulse"]["sample_dt"]
    n_steps = int(round(cfg["timeline"]["t_after"] / d["rom_dt"]))
    weight = float(d.get("broadband", BROADBAND_WEIGHT))
    bb = (LoopH2(era_plant(era_arr, cdt), np.asarray(b0).size - 1)
          if era_arr is not None and weight > 0 else None)
    res = sr.design_controller(roms, q0, b0, a0, cdt, d["rom_dt"],
                               n_steps, periods, scales, n_periods=d["n_periods"],
                               alpha=d["alpha"], j2_th=d["j2_th"], lr_b_rel=d["lr_b_rel"],
                               lr_a=d["lr_a"], max_steps=d["max_steps"], seed=d["seed"],
                               broadband=bb, broadband_weight=weight)
    return {"b": res["b"], "a": res["a"], "history": res["history"], "b0": np.ravel(b0),
            "a0": np.ravel(a0)}, {"J0": res["J0"], "J": res["J"], "stopped": res["stopped"],
                                  "J_band": res["J_band"], "J_unc": res["J_unc"],
                                  "h2_broadband": res["h2_broadband"],
                                  "broadband_weight": weight if bb is not None else 0.0,
                                  "designed": bool(res.get("designed", True))}


def step_sensor(roms: list[dict], runs: list[dict], q0: np.ndarray, b0: Any, a0: Any,
                 cfg: dict, flow: BlasiusConfig, periods: np.ndarray, scales: np.ndarray,
                 train_controller: bool = True) -> tuple[dict, dict]:
    """The joint design of the sensor position and the controller on the OpInf-ROMs.

    Parameters
    ----------
    roms : list of dict
        One OpInf-ROM per design frequency.
    runs : list of dict
        The flow runs the ROMs came from (their modes and grid).
    q0 : numpy.ndarray
        Initial ROM states, one row per ROM.
    b0, a0 : array_like
        Starting controller coefficients.
    cfg : dict
        The study configuration.
    flow : BlasiusConfig
        The flow configuration (the sensor's position).
    periods : numpy.ndarray
        Forcing period of each ROM.
    scales : numpy.ndarray
        Normalisation of each ROM's cost.
    train_controller : bool, optional
        True (default): position and controller together (the paper's appendix B); False:
        the position alone, the controller held at ``(b0, a0)``.

    Returns
    -------
    arrays : dict
        Arrays to store.
    meta : dict
        JSON metadata to store.
    """
    import torch

    from flowctl.design import TorchDiscreteController, optimize_sensor_and_controller

    torch.set_num_threads(1)
    d = cfg["design"]
    xy = np.asarray(runs[0]["xy_u"], float)
    sig = np.array(cfg["sensor"]["sigma"], float)
    widened = False
    if cfg["sensor"]["widen_to_grid"]:
        # grid spacing of the u points around the sensor: a Gaussian narrower than it
        # is a nearest-point selector whose gradient in the position vanishes
        x0, y0 = flow.sensor_y
        xs, ys = np.unique(xy[:, 0]), np.unique(xy[:, 1])
        hx = float(np.min(np.diff(xs)[np.argsort(np.abs(xs[:-1] - x0))[:2]]))
        hy = float(np.min(np.diff(ys)[np.argsort(np.abs(ys[:-1] - y0))[:2]]))
        new = np.maximum(sig, [hx, hy])
        widened = bool(np.any(new > sig))
        sig = new
    K = TorchDiscreteController(b0, a0, cfg["impulse"]["sample_dt"], dt_sim=d["rom_dt"])
    A = np.stack([r["A"] for r in roms])
    B = np.stack([r["B"] for r in roms])
    Cz = np.stack([r["C"][1:2] / s for r, s in zip(roms, scales)])
    V = np.stack([np.asarray(r["modes_u"], float) for r in runs])
    n_steps = int(round(cfg["timeline"]["t_after"] / d["rom_dt"]))
    lr_b = d["lr_b_rel"] * max(float(np.max(np.abs(b0))), 1e-12)
    try:
        res = optimize_sensor_and_controller(
            A, B, V, xy, np.array(flow.sensor_y, float), K, C_z=Cz, q0=q0, period=periods,
            t_end=n_steps * d["rom_dt"], dt=d["rom_dt"],
            sigma=(float(sig[0]), float(sig[1])), n_periods=d["n_periods"],
            alpha=d["alpha"], j2_th=d["j2_th"], lr=lr_b,
            lr_position=cfg["sensor"]["lr_position"], max_steps=cfg["sensor"]["max_steps"],
            seed=d["seed"], train_controller=bool(train_controller))
    except SimulationDiverged as exc:
        # the start diverges on the ROMs (e.g. an undesigned start whose own poles lie
        # outside the unit circle): nothing to co-optimise from; the sensor stays put and
        # the step says why
        pos0 = np.array(flow.sensor_y, float)
        return {"b": np.ravel(b0).astype(float), "a": np.ravel(a0).astype(float),
                "position": pos0, "position0": pos0, "displacement": np.zeros(2),
                "history": np.zeros(0)}, {
            "J0": float("nan"), "J": float("nan"), "sigma": sig.tolist(), "widened": widened,
            "diverged": f"not co-optimised: the start diverges on the ROMs ({exc})"}
    return {"b": res.b, "a": res.a, "position": res.position, "position0": res.position0,
            "displacement": res.displacement, "history": np.asarray(res.history, float)}, {
        "J0": res.initial_loss, "J": res.best_loss, "sigma": sig.tolist(), "widened": widened}


def band_errors(era_arr: dict, cdt: float, k0: dict, roms: list[dict], runs: list[dict],
                 q0s: np.ndarray, Fs: np.ndarray, refs: list, flow: BlasiusConfig, cfg: dict
                 ) -> list[dict]:
    """A/A_ref of z_p under the baseline K0 at each design F: flow, ERA-ROM, OpInf-ROM.

    The flow value is the amplitude over the last ``n_periods`` of the controlled run over
    the uncontrolled amplitude; the ERA-ROM's is the steady closed-loop gain ratio
    ``|G_zw,cl| / |G_zw|`` at ``omega = F Re``; the OpInf-ROM's is its simulated amplitude with
    K0 over its own without control. Their differences are the models' errors in the band
    the design targets.

    Parameters
    ----------
    era_arr : dict
        The ERA step's arrays (``A``, ``B``, ``C``, ``D``) of the ERA-ROM.
    cdt : float
        Controller sample time.
    k0 : dict
        The baseline controller's arrays (``b``, ``a``).
    roms : list of dict
        One OpInf-ROM per design frequency.
    runs : list of dict
        The flow runs under K0, one per frequency.
    q0s : numpy.ndarray
        Initial ROM states, one row per ROM.
    Fs : numpy.ndarray
        The design frequencies.
    refs : list
        ``(A_ref, J1_ref)`` of each uncontrolled run.
    flow : BlasiusConfig
        The flow configuration.
    cfg : dict
        The study configuration.

    Returns
    -------
    list of dict
        One row per frequency.
    """
    sys_ = era_plant(era_arr, cdt)
    k = float(np.ravel(k0["b"])[0])
    d = cfg["design"]
    n_rom = int(round(cfg["timeline"]["t_after"] / d["rom_dt"]))
    out = []
    for i, F in enumerate(Fs):
        T = 2 * np.pi / (F * flow.Re)
        m = int(round(d["n_periods"] * T / flow.dt))
        zf = np.asarray(runs[i]["z_p"], float)
        flow_ratio = float(np.max(np.abs(zf[-m:])) / refs[i][0])
        z = np.exp(1j * F * flow.Re * cdt)
        A, B, C = (np.asarray(x, float) for x in (sys_.A, sys_.B, sys_.C))
        G = C @ np.linalg.solve(z * np.eye(A.shape[0]) - A, B)
        era_ratio = float(abs(G[1, 0] + G[1, 1] * k * G[0, 0] / (1 - k * G[0, 1]))
                          / abs(G[1, 0]))
        zr = sr.rom_sweep(roms[i], q0s[i], np.array([0.0, k]), cdt, d["rom_dt"], n_rom)
        mr = int(round(d["n_periods"] * T / d["rom_dt"]))
        rom_ratio = float(np.max(np.abs(zr[1, -mr:])) / np.max(np.abs(zr[0, -mr:])))
        out.append({"F": float(F), "flow": flow_ratio, "ERA-ROM": era_ratio,
                    "OpInf-ROM": rom_ratio, "ERA error": era_ratio - flow_ratio,
                    "OpInf error": rom_ratio - flow_ratio})
    return out


def period_growth(z: np.ndarray, dt: float, T: float) -> float:
    """Amplitude of the last period over that of the period before (> 1: growing).

    Parameters
    ----------
    z : numpy.ndarray
        The signal, shape ``(N,)``.
    dt : float
        Its sample time.
    T : float
        The period.

    Returns
    -------
    float
        The ratio; ``inf`` for a short or non-finite record.
    """
    m = int(round(T / dt))
    if z.size < 2 * m or not np.all(np.isfinite(z[-2 * m:])):
        return float("inf")
    prev = float(np.max(np.abs(z[-2 * m:-m])))
    return float(np.max(np.abs(z[-m:])) / prev) if prev > 0 else float("inf")


def sweep_metrics(z: np.ndarray, dt: float, T: float, n_per: int, scale: float
                   ) -> dict[str, np.ndarray]:
    """Window metrics (J1, J2, A) of each swept signal; ``inf`` where it diverged.

    Parameters
    ----------
    z : numpy.ndarray
        Signals, shape ``(n, N)``.
    dt : float
        Sample time.
    T : float
        Forcing period.
    n_per : int
        Periods of the window.
    scale : float
        Cost normalisation.

    Returns
    -------
    dict of str to numpy.ndarray
        ``J1``, ``J2``, ``A``, each shape ``(n,)``.
    """
    out = {"J1": [], "J2": [], "A": []}
    for zi in z:
        if np.all(np.isfinite(zi)):
            m = sr.window_metrics(zi, dt, T, n_per, scale)
        else:
            m = {"J1": np.inf, "J2": np.inf, "A": np.inf}
        for k in out:
            out[k].append(m[k])
    return {k: np.asarray(v, float) for k, v in out.items()}


def step_h2_family(era_arr: dict, Y: np.ndarray, cfg: dict) -> tuple[dict, dict]:
    """H2-optimal controllers of the ERA-ROM with growing robustness, judged in the flow.

    The regularisation ``rho`` of :func:`flowctl.design.h2_optimal` is a control penalty
    and a sensor noise scaled by the plant's gains: raising it trades the model's optimum
    for a lower-gain, better-damped controller that tolerates model error (the
    loop-transfer-recovery direction). Every ``h2.rho_family`` value is designed on the
    ERA-ROM and its closed loop evaluated exactly in the flow from the measured open-loop
    responses (:func:`flowctl.cases.blasius.study_optimum.closed_loop_from_controller_ss`);
    the best one stable in the flow is returned (then run in the flow by the study).

    Parameters
    ----------
    era_arr : dict
        The ERA step's arrays (``A``, ``B``, ``C``, ``D``) of the ERA-ROM.
    Y : numpy.ndarray
        The flow's Markov parameters, shape ``(n_out, n_in, N)``.
    cfg : dict
        The study configuration.

    Returns
    -------
    arrays : dict
        Arrays to store.
    meta : dict
        JSON metadata to store.
    """
    from flowctl.cases.blasius import study_optimum as so
    from flowctl.controllers import LTIController
    from flowctl.design import h2_optimal

    plant = era_plant(era_arr, cfg["impulse"]["sample_dt"])
    cdt, tol = cfg["impulse"]["sample_dt"], cfg["h2"]["tail_tol"]
    rows, best = [], None
    for rho in cfg["h2"]["rho_family"]:
        try:
            res = h2_optimal(plant, rho=float(rho))
        except Exception as exc:  # noqa: BLE001 - a failed design is a row of the table
            rows.append({"rho": float(rho), "h2_rom": None, "h2_flow": None,
                         "stable_in_flow": None, "error": f"{type(exc).__name__}: {exc}"})
            continue
        s = LTIController(res.controller).sys
        z, _ = so.closed_loop_from_controller_ss(Y, s.A, s.B, s.C, s.D)
        h, ok, _ = so.h2_verdict(z[0], Y[1, 0], cdt, tol)
        rows.append({"rho": float(rho), "h2_rom": float(res.h2 / res.h2_open_loop),
                     "h2_flow": h, "stable_in_flow": ok, "error": None})
        if ok and (best is None or h < best[0]):
            best = (h, float(rho), s)
    if best is None:
        return {}, {"ok": False, "rows": rows, "error": "no controller of the family is "
                    "stable in the flow"}
    h, rho, s = best
    return {"A": s.A, "B": s.B, "C": s.C, "D": s.D}, {
        "ok": True, "rho": rho, "h2_search": h, "order": int(s.A.shape[0]), "rows": rows}
