"""``flowctl study blasius``: the paper's Blasius controller-design study, end to end.

Reproduces section 3 and appendices A and B of the paper on our solver:

1. impulse responses of the flow and the ERA-ROM (fit error);
2. the single-frequency problem at F = 4.5e-5: K_p designed on the ERA-ROM, flow run with
   control switched on mid-run, two-stage POD (4 + 20 modes) and OpInf-ROM, J1/J_ref, J2
   and A/A_ref against K_p from the ERA-ROM, the OpInf-ROM after episodes 1 and 2, and the
   flow, including an unstable gain's time history;
3. ERA + systune-style baselines of order 0, 1, 2 (:func:`flowctl.design.fixed_order_h2`);
4. nine frequency-specific OpInf-ROMs from flow runs with the order-0 baseline, gradient
   design of K0, K1, K2 on them at the ROM step with bilinear resampling, the cost joined by
   the ERA-ROM's broadband closed-loop energy (``design.broadband``: the OpInf-ROMs see the
   loop only at their own frequency), episode by episode with each step checked in the flow;
   each order starts from the best deployed of its ERA + systune design and the order below's
   design embedded in it (:mod:`.study_starts`), and a start the first ROMs cannot hold is
   deployed and the ROMs refitted with its data first (:mod:`.study_adaptive`);
5. closed-loop impulse responses w -> z_p in the flow for every controller (and the
   H2-optimal bound of the ERA-ROM), normalised H2 table beside the paper's, Bode plots;
6. perturbation-energy fields and r.m.s. u at y = 1;
7. sensor placement co-optimisation (appendix B), verified in the flow, and the flow H2 at
   the sensor's neighbouring positions (two probe impulse responses, :mod:`.study_sensor`);
8. a report (Markdown + self-contained HTML) and 9. ``metrics.json``.

Every flow run and design is a :class:`flowctl.runstore.RunStore` step (``--resume``
reuses finished steps). Independent flow runs are tasks of the executor of ``[run]``
(:mod:`flowctl.executor`: worker processes here, or a Dask cluster).

Deviations from the paper, all configurable and stated in the report: the controller/ERA
sample time is the solver step (the paper's 0.0558 is not commensurate with our validated
step); the ROM step is 2.8 (the paper's 50 x 0.0558 = 2.79, rounded to a multiple of our
step); the study's time line is shortened (control on at 2016 instead of
2790, horizon t1 = t_on + 1512 instead of 5000) to fit the time budget; the POD uses
the Euclidean inner product of the (u, v) values on the box; the ERA order is capped at
the data's Hankel rank (our linear flow's responses decay to round-off: on the default
grid 165 singular values lie above 1e-10 of the largest, fewer than the paper's 400) and
near-neutral modes with negligible residues are removed
(:func:`flowctl.cases.blasius.study_rom.drop_spurious_modes`); the costs' signals are
scaled by the uncontrolled amplitude (:mod:`flowctl.cases.blasius.study_rom`); the paper's
Gaussian sensor widths are widened to the grid spacing (``sensor.widen_to_grid``).

Measured on the default grid (2-core machine, nothing else running, from an empty run
directory): the whole study 644 s wall (93,772 flow time units); the two open-loop impulse
responses (3430 samples each, in parallel) 23 s each; ERA 0.15 s (106 states, fit error
6.4e-3); the ERA + systune baselines of orders 0 / 1 / 2 1.0 / 36 / 30 s; the H2-optimal
controller 0.4 s and its rho family 2.9 s; the flow optima of orders 1 and 2 16 s each;
the re-tuning at the sensor positions 10 / 29 / 18 s (orders 0 / 1 / 2, in parallel).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from flowctl.cases._study import StudyContext, StudySpec, entry_points
from flowctl.cases.blasius import study_flow as sf
from flowctl.cases.blasius import study_rom as sr
from flowctl.cases.blasius import study_sensor as ssn
from flowctl.cases.blasius.config import BlasiusConfig
from flowctl.cases.blasius.study_adaptive import refit_design
from flowctl.cases.blasius.study_report import BlasiusResults, write_outputs
from flowctl.cases.blasius.study_starts import step_choose_start
from flowctl.cases.blasius.study_steps import (  # noqa: F401 - re-exported
    PAPER_H2,
    PAPER_SENSOR,
    band_errors,
    controller_spec,
    era_plant,
    flow_stability,
    initial_state,
    period_growth,
    step_baseline,
    step_design,
    step_era,
    step_h2_family,
    step_h2opt,
    step_kp_era,
    step_rom,
    step_sensor,
    sweep_metrics,
    uncontrolled_ref,
)
from flowctl.config import load_config
from flowctl.design.baselines import embed_order
from flowctl.runstore import config_key
from flowctl.steps import StepRunner

__all__ = ["DEFAULTS", "RANGES", "PAPER_H2", "SPEC", "load_study_config", "main", "pipeline",
           "run_study"]

DEFAULTS: dict[str, Any] = {
    "flow": BlasiusConfig().to_dict(),
    # executor "local": worker processes here; "dask": a Dask cluster, scheduler "" starts
    # a local one of `workers` processes, else the scheduler's address (tcp://HOST:PORT)
    "run": {"workers": 2, "progress": True, "chunk": 500.0, "executor": "local",
            "scheduler": ""},
    # sample_dt 0 = the solver step flow.dt (also the controllers' and the ERA-ROM's step)
    # t_end: the open-loop response w -> z_p has 1.5e-7 of its energy in the last 10 % at
    # 2000 on the default grid; 2400 leaves room for slower closed loops
    "impulse": {"sample_dt": 0.0, "t_end": 2400.0},
    "era": {"n_states": 400, "stride": 10},
    "baseline": {"orders": [0, 1, 2], "starts": 8, "seed": 0, "max_iter": 200},
    "timeline": {"t_on": 2016.0, "t_unc": 280.0, "t_after": 1512.0, "amplitude": 1.0e-4},
    "snapshots": {"x_range": [350.0, 650.0], "y_range": [0.0, 8.0], "every": 2.8},
    "rom": {"r_a": 4, "r_c": 20, "reg_rel": 1.0e-8},
    "single": {"F": 4.5e-5, "kp_factor_max": 2.5, "n_kp": 11,
               "flow_kp_factors": [0.5, 1.0, 1.5]},
    "design": {"F_min": 4.5e-5, "F_step": 5.6e-6, "n_F": 9, "rom_dt": 2.8, "n_periods": 4,
               "alpha": 1.0e3, "j2_th": 1.0e-5, "lr_b_rel": 0.01, "lr_a": 2.0e-4,
               "max_steps": 60, "seed": 0, "broadband": 10.0,
               # signal scale of the band cost: "common" divides every ROM's u_p by the
               # largest uncontrolled amplitude of the band, so that the band cost weighs
               # each frequency by its share of the uncontrolled energy as the H2 norm does;
               # "per_frequency" by each frequency's own amplitude (every frequency counts
               # alike, the normalisation of the single-frequency problem)
               "band_scale": "common",
               # refit: the paper's adaptive loop with refitted ROMs (study_adaptive), each
               # of refit_episodes episodes deploying the controller at every design
               # frequency (n_F flow runs), adding the data and refitting the ROMs before the
               # redesign: "all" orders, "unseen" only the orders whose start the first ROMs
               # (the order-0 baseline's data) cannot hold, "off" none (those ROMs
               # throughout). guard: the next deployment is the step towards the design that
               # the flow's H2 accepts (design.fractions)
               "refit": "unseen", "refit_episodes": 1, "guard": True,
               # adaptive episodes (design on the ROMs, deploy, accept the step by the
               # flow's H2 at these fractions of the move); 0 episodes: the paper's one pass
               "episodes": 3, "fractions": [0.125, 0.25, 0.5, 0.75, 1.0]},
    # rho_family: regularisations of the H2-optimal controllers of the ERA-ROM judged in
    # the flow for the stable bound (larger = more robust, lower gain); measured on the
    # default grid: rho <= 0.07 unstable in the flow, 0.1 gives 0.250, 0.2 0.284, 1.1 0.467,
    # 3 0.705
    "h2": {"tail_tol": 1.0e-3, "bound": True,
           "rho_family": [1.0e-2, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 1.1, 1.25,
                          1.5, 2.0, 3.0]},
    # the flow optimum of each order (study_optimum): 'markov' evaluates the closed loop
    # exactly from the flow's measured open-loop Markov parameters (linear flow), 'flow'
    # by closed-loop runs in the flow; order 0 by a scan to rel_tol, higher orders by CMA-ES
    # (max_evals) and a pattern-search polish (polish_evals)
    "optimum": {"enabled": True, "evaluate": "markov", "scan_points": 21, "scan_span": 4.0,
                "rel_tol": 0.01, "max_evals": 900, "polish_evals": 200, "popsize": 0,
                "step_rel": [0.2, 0.02, 0.002], "seed": 0},
    # 2.8 (like rom_dt and the snapshots) is a multiple of the solver steps 0.2, 0.4 and 0.7
    "energy": {"x_range": [350.0, 700.0], "y_range": [0.0, 6.0], "every": 2.8},
    "sensor": {"enabled": True, "sigma": [0.06, 0.006], "widen_to_grid": True,
               "lr_position": 0.02, "max_steps": 30},
}

RANGES: dict[str, tuple[float | None, float | None]] = {
    "run.workers": (1, 64), "run.chunk": (1.0, None),
    "impulse.sample_dt": (0.0, None), "impulse.t_end": (10.0, None),
    "era.n_states": (1, 2000), "era.stride": (1, 1000),
    "baseline.orders": (0, 8), "baseline.starts": (1, 100), "baseline.seed": (0, None),
    "baseline.max_iter": (1, 10000),
    "timeline.t_on": (1.0, None), "timeline.t_unc": (1.0, None),
    "timeline.t_after": (1.0, None), "timeline.amplitude": (1e-12, 1e6),
    "snapshots.every": (1e-6, None),
    "rom.r_a": (1, 200), "rom.r_c": (1, 400), "rom.reg_rel": (0.0, 1.0),
    "single.F": (1e-6, 1e-3), "single.kp_factor_max": (0.1, 100.0), "single.n_kp": (3, 201),
    "single.flow_kp_factors": (-100.0, 100.0),
    "design.F_min": (1e-6, 1e-3), "design.F_step": (0.0, 1e-3), "design.n_F": (1, 50),
    "design.rom_dt": (1e-6, None), "design.n_periods": (1, 100), "design.alpha": (0.0, None),
    "design.j2_th": (0.0, None), "design.lr_b_rel": (0.0, 10.0), "design.lr_a": (0.0, 1.0),
    "design.max_steps": (1, 100000), "design.seed": (0, None),
    "design.episodes": (0, 100), "design.refit_episodes": (0, 100),
    "design.broadband": (0.0, 1e6), "design.fractions": (0.0, 10.0),
    "h2.tail_tol": (0.0, 1.0), "h2.rho_family": (0.0, 1e6),
    "optimum.scan_points": (3, 1001), "optimum.scan_span": (0.1, 1000.0),
    "optimum.rel_tol": (1e-6, 0.5), "optimum.max_evals": (0, 100000),
    "optimum.polish_evals": (0, 100000), "optimum.popsize": (0, 1000),
    "optimum.step_rel": (1e-6, 10.0), "optimum.seed": (0, None),
    "energy.every": (1e-6, None),
    "sensor.sigma": (1e-9, None), "sensor.lr_position": (0.0, 100.0),
    "sensor.max_steps": (1, 100000),
}


# ----------------------------------------------------------------------------- config
def _multiple(value: float, step: float, key: str, step_name: str) -> int:
    k = int(round(value / step))
    if k < 1 or abs(value / step - k) > 1e-6 * max(1.0, value / step):
        raise ValueError(f"config key {key!r} = {value} must be a positive multiple of "
                         f"{step_name} = {step}")
    return k


def load_study_config(source: Any = None) -> tuple[dict[str, Any], str, BlasiusConfig]:
    """Load and check a Blasius study configuration; nothing runs.

    Parameters
    ----------
    source : None, str, path or mapping
        None (defaults), a TOML file, a preset name (``'quick'``, ``'default'``) or a mapping.

    Returns
    -------
    config : dict
        The merged configuration.
    origin : str
        Where it came from.
    flow : BlasiusConfig
        The validated flow configuration.

    Raises
    ------
    ValueError
        Unknown key, wrong type, value out of range or inconsistent time line, naming the
        dotted key.
    """
    cfg, origin = load_config(source, DEFAULTS, prefix="blasius", ranges=RANGES)
    try:
        flow = BlasiusConfig.from_dict(cfg["flow"])
    except (ValueError, TypeError) as exc:
        raise ValueError(f"config table 'flow': {exc}") from exc
    dt = flow.dt
    if cfg["impulse"]["sample_dt"] == 0.0:
        cfg["impulse"]["sample_dt"] = float(dt)
    cdt = cfg["impulse"]["sample_dt"]
    _multiple(cdt, dt, "impulse.sample_dt", "flow.dt")
    rom_dt = cfg["design"]["rom_dt"]
    _multiple(rom_dt, dt, "design.rom_dt", "flow.dt")
    _multiple(cfg["snapshots"]["every"], dt, "snapshots.every", "flow.dt")
    _multiple(cfg["energy"]["every"], dt, "energy.every", "flow.dt")
    tl = cfg["timeline"]
    _multiple(tl["t_on"], cfg["snapshots"]["every"], "timeline.t_on", "snapshots.every")
    _multiple(tl["t_unc"], cfg["snapshots"]["every"], "timeline.t_unc", "snapshots.every")
    _multiple(tl["t_after"], rom_dt, "timeline.t_after", "design.rom_dt")
    _multiple(tl["t_after"], cfg["snapshots"]["every"], "timeline.t_after", "snapshots.every")
    if tl["t_unc"] >= tl["t_on"]:
        raise ValueError("config key 'timeline.t_unc' must be < timeline.t_on")
    Fs = design_frequencies(cfg)
    flow.check_frequency(np.concatenate([Fs, [cfg["single"]["F"]]]))
    T_max = 2 * np.pi / (min(Fs.min(), cfg["single"]["F"]) * flow.Re)
    if cfg["design"]["n_periods"] * T_max > tl["t_after"]:
        raise ValueError("config key 'timeline.t_after' is shorter than design.n_periods "
                         f"periods of the lowest frequency ({T_max:.1f} each)")
    if tl["t_unc"] < T_max:
        raise ValueError(f"config key 'timeline.t_unc' must cover a period ({T_max:.1f})")
    for key, rng in (("snapshots", cfg["snapshots"]), ("energy", cfg["energy"])):
        xr, yr = rng["x_range"], rng["y_range"]
        if len(xr) != 2 or len(yr) != 2 or xr[0] >= xr[1] or yr[0] >= yr[1]:
            raise ValueError(f"config keys '{key}.x_range'/'{key}.y_range' must be (lo, hi)")
        if xr[1] > flow.L_phys or yr[1] > flow.H:
            raise ValueError(f"config key '{key}.x_range' must lie in the physical region")
    xr, yr = cfg["snapshots"]["x_range"], cfg["snapshots"]["y_range"]
    for name in ("sensor_y", "sensor_z"):
        x, y = getattr(flow, name)
        if not (xr[0] < x < xr[1] and yr[0] < y < yr[1]):
            raise ValueError(f"config key 'snapshots.x_range' must contain flow.{name}")
    if cfg["optimum"]["evaluate"] not in ("markov", "flow"):
        raise ValueError("config key 'optimum.evaluate' must be 'markov' or 'flow', got "
                         f"{cfg['optimum']['evaluate']!r}")
    if cfg["optimum"]["evaluate"] == "markov" and flow.nonlinear:
        raise ValueError("config key 'optimum.evaluate' = 'markov' needs a linear flow "
                         "(flow.nonlinear = false): use 'flow'")
    if cfg["design"]["refit"] not in ("off", "unseen", "all"):
        raise ValueError("config key 'design.refit' must be 'off', 'unseen' or 'all', got "
                         f"{cfg['design']['refit']!r}")
    if cfg["design"]["band_scale"] not in ("common", "per_frequency"):
        raise ValueError("config key 'design.band_scale' must be 'common' or "
                         f"'per_frequency', got {cfg['design']['band_scale']!r}")
    if 0 not in cfg["baseline"]["orders"]:
        raise ValueError("config key 'baseline.orders' must contain 0 (the initial controller)")
    if len(cfg["sensor"]["sigma"]) != 2:
        raise ValueError("config key 'sensor.sigma' must be [sigma_x, sigma_y]")
    if cfg["rom"]["r_a"] > int(round(tl["t_unc"] / cfg["snapshots"]["every"])):
        raise ValueError("config key 'rom.r_a' exceeds the number of uncontrolled snapshots")
    return cfg, origin, flow


def design_frequencies(cfg: dict[str, Any]) -> np.ndarray:
    """The frequencies of the frequency-specific ROMs, ``F_min + k F_step``, k < n_F.

    Parameters
    ----------
    cfg : dict
        Study configuration.

    Returns
    -------
    ndarray, shape (n_F,)
    """
    d = cfg["design"]
    return d["F_min"] + d["F_step"] * np.arange(d["n_F"])


# ----------------------------------------------------------------------------- the study
def pipeline(ctx: StudyContext) -> BlasiusResults:
    """Every step of the study in order (the module docstring), on the framework's runner.

    Parameters
    ----------
    ctx : StudyContext
        Configuration, flow configuration (``ctx.case``), run directory and step runner.

    Returns
    -------
    BlasiusResults
        What the report is written from.
    """
    states = ctx.root / "data" / "states"
    states.mkdir(parents=True, exist_ok=True)
    return BlasiusResults(**_pipeline(ctx.cfg, ctx.case, ctx.runner, states,
                                      resume=ctx.resume))


def _pipeline(cfg: dict, flow: BlasiusConfig, R: StepRunner, states: Path, *, resume: bool = False
              ) -> dict[str, Any]:
    fd = flow.to_dict()
    Re = flow.Re
    cdt = cfg["impulse"]["sample_dt"]
    tl = cfg["timeline"]
    amp = tl["amplitude"]
    snap = {"x_range": cfg["snapshots"]["x_range"], "y_range": cfg["snapshots"]["y_range"],
            "every": cfg["snapshots"]["every"]}
    energy = {"x_range": cfg["energy"]["x_range"], "y_range": cfg["energy"]["y_range"],
              "every": cfg["energy"]["every"]}
    chunk = cfg["run"]["chunk"]
    # short chunks for the closed-loop impulse responses: a diverging loop keeps its history
    # up to the last finished chunk as evidence
    ir_chunk = min(chunk, 100.0)
    Fs = design_frequencies(cfg)
    F1 = cfg["single"]["F"]
    # the single-frequency problem gets its own developed state unless it is a design F
    dev_F = list(Fs) + ([] if np.any(np.isclose(Fs, F1, rtol=1e-9)) else [F1])
    i1 = int(np.argmin(np.abs(np.asarray(dev_F) - F1)))
    h2 = cfg["h2"]

    def dev_paths(i: int) -> tuple[str, str]:
        return str(states / f"dev_F{i}_state.npz"), str(states / f"dev_F{i}_unc.npy")

    # ---- batch 1: open-loop impulse responses and the developed uncontrolled sine runs
    t_ir = cfg["impulse"]["t_end"]
    # the open-loop response from w is also the uncontrolled closed loop of the H2 table
    tasks = [("impulse_w", sf.run_impulse, (fd, 0, t_ir, cdt),
              {"energy": energy, "chunk": ir_chunk}, ()),
             ("impulse_a", sf.run_impulse, (fd, 1, t_ir, cdt), {"chunk": chunk}, ())]
    for i, F in enumerate(dev_F):
        sp, up = dev_paths(i)
        tasks.append((f"developed_F{i}", sf.run_developed,
                      (fd, float(F), amp, tl["t_on"], tl["t_unc"], snap, sp, up),
                      {"chunk": chunk}, (sp, up)))
    b1 = R.batch(tasks, "flow runs 1/4 (impulse, developed)")
    Y = np.stack([b1["impulse_w"][0]["y"], b1["impulse_a"][0]["y"]], axis=1)

    # ---- ERA, initial gain, baselines, bound
    era_arr, era_meta = R.step("era", step_era, Y, cfg)
    kp_meta = R.step("kp_era", step_kp_era, era_arr, cfg, Re)[1]
    kp_era = float(kp_meta["kp"])
    orders = sorted(set(cfg["baseline"]["orders"]))
    # the order-0 baseline first (the ROMs' data are taken with it); the higher orders'
    # fixed-order designs (minutes each) run as tasks beside the flow runs of batch 2
    baselines = {0: R.step("baseline_K0", step_baseline, era_arr, cfg, 0)}
    if not baselines[0][1].get("ok"):
        raise RuntimeError(f"the order-0 baseline failed: {baselines[0][1].get('error')}")
    bound = R.step("h2_optimal", step_h2opt, era_arr, cfg) if h2["bound"] else None
    robust = R.step("h2_robust", step_h2_family, era_arr, Y, cfg) if h2["bound"] else None
    k0 = baselines[0][0]

    # ---- batch 2: controlled runs with the baseline K0 (nine ROMs) and episode 1 (K_p ERA)
    tasks = []
    for i, F in enumerate(Fs):
        sp, up = dev_paths(i)
        tasks.append((f"controlled_F{i}", sf.run_controlled,
                      (fd, float(F), amp, tl["t_after"], snap, sp, up,
                       controller_spec(k0["b"], k0["a"], cdt)),
                      {"r_a": cfg["rom"]["r_a"], "r_c": cfg["rom"]["r_c"], "chunk": chunk,
                       "save_basis": str(states / f"basis_F{i}.npy")},
                      (str(states / f"basis_F{i}.npy"),)))
    sp1, up1 = dev_paths(i1)
    basis1 = str(states / "episode1_basis.npy")
    tasks.append(("episode1", sf.run_controlled,
                  (fd, F1, amp, tl["t_after"], snap, sp1, up1, controller_spec([kp_era], [], cdt)),
                  {"r_a": cfg["rom"]["r_a"], "r_c": cfg["rom"]["r_c"], "chunk": chunk,
                   "save_basis": basis1}, ()))
    for n in orders[1:]:
        tasks.append((f"baseline_K{n}", step_baseline, (era_arr, cfg, n), {}, ()))
    if baselines[0][1].get("ok"):
        arr = baselines[0][0]
        tasks.append(("clir_baseline_K0", sf.run_impulse,
                      (fd, 0, t_ir, cdt, controller_spec(arr["b"], arr["a"], cdt)),
                      {"energy": energy, "chunk": ir_chunk}, ()))
    if bound is not None and bound[1].get("ok"):
        ba = bound[0]
        tasks.append(("clir_h2_optimal", sf.run_impulse,
                      (fd, 0, t_ir, cdt,
                       {"kind": "ss", "A": ba["A"], "B": ba["B"], "C": ba["C"], "D": ba["D"],
                        "dt": cdt}), {"energy": energy, "chunk": ir_chunk}, ()))
    if robust is not None and robust[1].get("ok"):
        ra = robust[0]
        tasks.append(("clir_h2_robust", sf.run_impulse,
                      (fd, 0, t_ir, cdt,
                       {"kind": "ss", "A": ra["A"], "B": ra["B"], "C": ra["C"], "D": ra["D"],
                        "dt": cdt}), {"energy": energy, "chunk": ir_chunk}, ()))
    b2 = R.batch(tasks, "flow runs 2/4 (ROM data, baselines)")
    for n in orders[1:]:
        baselines[n] = b2[f"baseline_K{n}"]
    ep1 = b2["episode1"]
    if ep1[1].get("diverged"):
        raise RuntimeError(f"episode 1 (K_p = {kp_era:g}) diverged in the flow: "
                           f"{ep1[1]['diverged']}")

    # ---- single-frequency problem: ROM of episode 1, sweeps
    d = cfg["design"]
    n_rom = int(round(tl["t_after"] / d["rom_dt"]))
    n_per = d["n_periods"]
    T1 = 2 * np.pi / (F1 * Re)
    dev1 = b1[f"developed_F{i1}"][0]
    Aref1, Jref1 = uncontrolled_ref(dev1, F1, Re, flow.dt, n_per)
    scale1 = Aref1 * n_per * T1   # signal scale of the costs (study_rom docstring)
    rom1, rom1_meta = R.step("rom_episode1", step_rom, [ep1[0]], cfg)
    kps = kp_era * np.linspace(0.0, cfg["single"]["kp_factor_max"], cfg["single"]["n_kp"])
    q01 = initial_state(ep1[0])

    def rom_metrics(rom: dict) -> dict:
        z = sr.rom_sweep(rom, q01, kps, cdt, d["rom_dt"], n_rom)
        return sweep_metrics(z, d["rom_dt"], T1, n_per, scale1)

    sweep_rom1 = rom_metrics(rom1)
    # episode 2 gain: the best gain of the episode-1 ROM on the scan (cost J of the paper)
    Jcost = sweep_rom1["J1"] + d["alpha"] * np.maximum(sweep_rom1["J2"] - d["j2_th"], 0.0)
    Jcost = np.where(np.isfinite(Jcost), Jcost, np.inf)
    kp_ep2 = float(kps[int(np.argmin(Jcost))])
    # the unstable case: the first gain of the scan at which the episode-1 ROM predicts
    # growth (J1 above twice its uncontrolled value and J2 above the threshold)
    j1r = sweep_rom1["J1"] / sweep_rom1["J1"][0]
    unstable_rom = [k for k, a, j2 in zip(kps, j1r, sweep_rom1["J2"])
                    if not (a <= 2.0) and not (j2 <= d["j2_th"])]
    kp_unstable = float(unstable_rom[0]) if unstable_rom else float(kps[-1])
    flow_kps = sorted({float(kp_era * f) for f in cfg["single"]["flow_kp_factors"]}
                      | {kp_unstable})

    # ---- batch 3: episode 2, flow K_p sweep, closed-loop IR of the designs (after design)
    tasks = [("episode2", sf.run_controlled,
              (fd, F1, amp, tl["t_after"], snap, sp1, up1, controller_spec([kp_ep2], [], cdt)),
              {"r_a": cfg["rom"]["r_a"], "r_c": cfg["rom"]["r_c"], "chunk": chunk,
               "basis_path": basis1}, (basis1,))]
    for j, k in enumerate(flow_kps):
        tasks.append((f"flow_kp{j}", sf.run_kp, (fd, F1, amp, tl["t_after"], sp1, k, cdt),
                      {"chunk": min(chunk, 200.0)}, ()))

    # nine frequency-specific ROMs (baseline K0 data) and the gradient designs
    runs = [b2[f"controlled_F{i}"][0] for i in range(len(Fs))]
    for i in range(len(Fs)):
        if b2[f"controlled_F{i}"][1].get("diverged"):
            raise RuntimeError(f"the order-0 baseline diverged in the flow at F = {Fs[i]:.3g}; "
                               "no ROM data")
    roms = [R.step(f"rom_F{i}", step_rom, [runs[i]], cfg)[0] for i in range(len(Fs))]
    periods = 2 * np.pi / (Fs * Re)
    refs = [uncontrolled_ref(b1[f"developed_F{i}"][0], Fs[i], Re, flow.dt, n_per)
            for i in range(len(Fs))]
    a_refs = np.array([r[0] for r in refs])
    if d["band_scale"] == "common":
        a_refs = np.full_like(a_refs, a_refs.max())
    scales = a_refs * n_per * periods
    q0s = np.stack([initial_state(r) for r in runs])
    designs: dict[int, tuple[dict, dict]] = {}
    episodes: dict[int, list[dict]] = {}
    prev = None
    starts: dict[int, tuple[dict, dict]] = {}
    # the ROMs each order's design ended on (refitted ones for the refit orders): the
    # sensor co-optimisation of that order starts from them
    design_roms: dict[int, list[dict]] = {}
    for n in sorted(set(cfg["baseline"]["orders"])):
        # candidates: the ERA + systune design of the order and the best design of the
        # order below embedded in this one (the same closed loop: a stable start)
        base = baselines[n]
        cands = [("ERA+systune", base[0]["b"], base[0]["a"])] if base[1].get("ok") else []
        if prev is not None:
            cands.append((f"embedded ROM design K{prev[0]}",
                          *embed_order(prev[1]["b"], prev[1]["a"], n)))
        # with refitted ROMs the start is deployed before the first design, so the ROMs of
        # the order-0 data need not hold its loop
        starts[n] = R.step(f"start_K{n}", step_choose_start, Y, n, cands, roms, q0s, cfg,
                           era_arr, rom_check=d["refit"] == "off")
        b0, a0 = starts[n][0]["b"], starts[n][0]["a"]
        if d["refit"] == "all" or (d["refit"] == "unseen"
                                   and not starts[n][1]["rom_bounded"]):
            designs[n], episodes[n], design_roms[n] = refit_design(
                cfg, fd, R, Y, n, b0, a0, runs, roms, q0s, periods, scales, states, era_arr)
        else:
            designs[n], episodes[n] = _adaptive_design(cfg, fd, R, Y, n, b0, a0, roms, q0s,
                                                       periods, scales, era_arr)
            design_roms[n] = roms
        designs[n][1]["start"] = starts[n][1]["start"]
        designs[n][1]["start_candidates"] = starts[n][1]["candidates"]
        prev = (n, designs[n][0])
    optimum = _flow_optimum(cfg, fd, R, states, Y, baselines, designs, resume)
    for n in orders[1:]:
        arr, meta = baselines[n]
        if meta.get("ok"):
            tasks.append((f"clir_baseline_K{n}", sf.run_impulse,
                          (fd, 0, t_ir, cdt, controller_spec(arr["b"], arr["a"], cdt)),
                          {"energy": energy, "chunk": ir_chunk}, ()))
    for n, (arr, meta) in optimum.items():
        if meta.get("ok"):
            tasks.append((f"clir_optimum_K{n}", sf.run_impulse,
                          (fd, 0, t_ir, cdt, controller_spec(arr["b"], arr["a"], cdt)),
                          {"energy": energy, "chunk": ir_chunk}, ()))
    for n, (arr, _) in designs.items():
        tasks.append((f"clir_design_K{n}", sf.run_impulse,
                      (fd, 0, t_ir, cdt, controller_spec(arr["b"], arr["a"], cdt)),
                      {"energy": energy, "chunk": ir_chunk}, ()))
    b3 = R.batch(tasks, "flow runs 3/4 (episode 2, K_p sweep, designs)")
    ep2 = b3["episode2"]
    rom2, rom2_meta = R.step("rom_episode2", step_rom, [ep1[0], ep2[0]], cfg) \
        if not ep2[1].get("diverged") else (None, None)

    # ---- sensor placement (appendix B) and batch 4: the moved sensors in the flow
    sensors: dict[int, tuple[dict, dict]] = {}
    sensors_pos: dict[int, tuple[dict, dict]] = {}   # the position alone, controller held
    tasks = []
    if cfg["sensor"]["enabled"]:
        for n, (arr, _) in designs.items():
            sensors[n] = R.step(f"sensor_K{n}", step_sensor, design_roms[n], runs, q0s,
                                arr["b"], arr["a"], cfg, flow, periods, scales)
            sensors_pos[n] = R.step(f"sensor_position_K{n}", step_sensor, design_roms[n],
                                    runs, q0s, arr["b"], arr["a"], cfg, flow, periods,
                                    scales, False)
            pos = sensors[n][0]["position"]
            fmoved = dict(fd, sensor_y=[float(pos[0]), float(pos[1])])
            tasks.append((f"clir_sensor_K{n}", sf.run_impulse,
                          (fmoved, 0, t_ir, cdt,
                           controller_spec(sensors[n][0]["b"], sensors[n][0]["a"], cdt)),
                          {"chunk": ir_chunk}, ()))
    probe_labels: list[str] = []
    n_neigh = 0
    # the co-optimised moves are accepted by the flow at these fractions (as the designs)
    fracs = sorted({float(f) for f in d["fractions"] if 0.0 < f < 1.0} | {1.0})
    if cfg["sensor"]["enabled"]:
        # open-loop responses at the sensor's neighbours, the moved positions and the
        # positions part of the way there: the flow H2 of every position without a
        # closed-loop run each (study_sensor)
        hx, hy = ssn.local_spacing(np.asarray(runs[0]["xy_u"], float), *flow.sensor_y)
        probe_pos, probe_labels = ssn.neighbour_positions(
            flow.sensor_y, hx, hy, [sensors[n][0]["position"] for n in sorted(sensors)],
            [ssn.move_label(n, 1.0) for n in sorted(sensors)])
        n_neigh = len(probe_labels)
        for move, steps in (("joint", sensors), ("position", sensors_pos)):
            part_pos, part_labels = ssn.move_positions(
                flow.sensor_y, {n: steps[n][0]["position"] for n in sorted(steps)}, fracs,
                move)
            keep = [i for i, lab in enumerate(part_labels) if lab not in probe_labels]
            probe_pos = np.concatenate([probe_pos, part_pos[keep]])
            probe_labels = probe_labels + [part_labels[i] for i in keep]
        for j, name in ((0, "probes_w"), (1, "probes_a")):
            tasks.append((name, sf.run_probe_impulse, (fd, j, t_ir, cdt, probe_pos), {}, ()))
    b4 = R.batch(tasks, "flow runs 4/4 (moved sensors)") if tasks else {}
    sensor_accept: dict[int, tuple[dict, dict]] = {}
    if probe_labels:
        for n in sorted(sensors):
            sensor_accept[n] = R.step(
                f"sensor_accept_K{n}", ssn.step_sensor_accept, Y, b4["probes_w"][0],
                b4["probes_a"][0], probe_labels, n, designs[n][0]["b"], designs[n][0]["a"],
                {"joint": (sensors[n][0]["b"], sensors[n][0]["a"]),
                 "position": (designs[n][0]["b"], designs[n][0]["a"])}, fracs, cfg)
    neighbours = None
    if probe_labels and optimum:
        ctrl = {f"ROM design K{n}": (n, arr["b"], arr["a"]) for n, (arr, _) in designs.items()}
        ctrl.update({f"ROM design K{n} + moved sensor": (n, arr["b"], arr["a"])
                     for n, (arr, _) in sensors.items()})
        opt_start = {n: (arr["b"], arr["a"]) for n, (arr, meta) in optimum.items()
                     if meta.get("ok")}
        # the neighbours and the whole moves only (the controllers are re-tuned at each)
        pw, pa = ({"probes": np.asarray(b4[k][0]["probes"])[:n_neigh],
                   "y_probe": np.asarray(b4[k][0]["y_probe"])[:n_neigh]}
                  for k in ("probes_w", "probes_a"))
        # one task per order (each re-tunes its order at every position), run in parallel
        # and joined into one table; the controllers as they are go with the first
        tasks = [(f"sensor_neighbours_K{n}", ssn.step_sensor_neighbours,
                  (Y, pw, pa, probe_labels[:n_neigh], ctrl if j == 0 else {},
                   {n: opt_start[n]}, cfg), {}, ())
                 for j, n in enumerate(sorted(opt_start))]
        if tasks:
            parts = R.batch(tasks, "sensor positions: re-tuning")
            neighbours = ssn.merge_neighbours([parts[t[0]] for t in tasks])

    # ---- model error in the design band: amplitude ratio with the baseline K0 at each F
    band = band_errors(era_arr, cdt, k0, roms, runs, q0s, Fs, refs, flow, cfg)

    # ---- ERA-ROM sweep of the single-frequency problem (for the figure)
    era_sys = era_plant(era_arr, cdt)
    z_era = sr.era_sweep(era_sys, F1, amp, Re, tl["t_on"], tl["t_after"], kps)
    sweep_era = sweep_metrics(z_era, cdt, T1, n_per, scale1)
    sweep_rom2 = rom_metrics(rom2) if rom2 is not None else None
    flow_sweep = []
    for j, k in enumerate(flow_kps):
        arr, meta = b3[f"flow_kp{j}"]
        z = np.asarray(arr["z_p"], float)
        row = {"kp": k, "diverged": meta.get("diverged"), "t": arr["t"], "z": z,
               "growth": period_growth(z, flow.dt, T1)}
        need = int(round(tl["t_after"] / flow.dt))
        if not meta.get("diverged") and z.size >= need - 1:
            row.update(sr.window_metrics(z, flow.dt, T1, n_per, scale1))
        else:
            row.update(J1=np.inf, J2=np.inf, A=np.inf)
        flow_sweep.append(row)
    # time history of the unstable case from the ROMs
    zu = {name: sr.rom_sweep(rm, q01, np.array([kp_unstable]), cdt, d["rom_dt"], n_rom)[0]
          for name, rm in (("OpInf-ROM episode 1", rom1), ("OpInf-ROM episode 2", rom2))
          if rm is not None}
    zu["ERA-ROM"] = sr.era_sweep(era_sys, F1, amp, Re, tl["t_on"], tl["t_after"],
                                 np.array([kp_unstable]))[0]

    return {"Y": Y, "b1": b1, "b2": b2, "b3": b3, "b4": b4, "era": (era_arr, era_meta),
            "kp_era": kp_meta, "kp_ep2": kp_ep2, "kp_unstable": kp_unstable, "kps": kps,
            "baselines": baselines, "bound": bound, "robust": robust, "designs": designs,
            "sensors": sensors, "sensor_accept": sensor_accept, "sensors_position": sensors_pos,
            "optimum": optimum, "episodes": episodes,
            "roms": roms, "rom1": rom1, "rom2": rom2, "rom1_meta": rom1_meta,
            "rom2_meta": rom2_meta, "Fs": Fs, "F1": F1, "T1": T1,
            "Aref1": Aref1, "Jref1": Jref1, "scale1": scale1, "sweep_era": sweep_era,
            "sweep_rom1": sweep_rom1, "sweep_rom2": sweep_rom2, "flow_sweep": flow_sweep,
            "z_unstable": zu, "dev1": dev1, "ep1": ep1, "ep2": ep2, "refs": refs,
            "scales": scales, "periods": periods, "band": band,
            "sensor_neighbours": neighbours}


def _adaptive_design(cfg: dict, fd: dict, R: Any, Y: np.ndarray, n: int, b0: Any, a0: Any,
                     roms: list, q0s: np.ndarray, periods: np.ndarray, scales: np.ndarray,
                     era_arr: dict | None = None) -> tuple[tuple[dict, dict], list[dict]]:
    """The ROM design of one order as episodes: design on the ROMs, deploy, accept by the flow.

    Episode e designs (Adam on the frequency-specific ROMs and, with ``design.broadband``,
    the ERA-ROM's broadband closed-loop energy) from the controller deployed in episode
    e - 1 and accepts the best step towards the design measured in the flow
    (:func:`flowctl.cases.blasius.study_optimum.step_flow_line_search`, a guard: an episode
    records ``safeguard_fired`` when the flow cut the move back); it stops when the flow
    accepts no step. ``design.episodes = 0`` gives the paper's single pass.
    """
    from flowctl.cases.blasius import study_optimum as so

    first = R.step(f"design_K{n}", step_design, roms, q0s, b0, a0, cfg, periods, scales,
                   era_arr)
    n_ep = int(cfg["design"]["episodes"])
    if n_ep == 0 or not first[1].get("designed", True):
        return first, []   # the paper's single pass, or no start to design from
    x_cur = np.concatenate([np.ravel(b0), np.ravel(a0)]).astype(float)
    arr, meta = first
    hist: list[dict] = []
    for e in range(1, n_ep + 1):
        if e > 1:
            b_c, a_c = so.split_coefficients(x_cur, n)
            arr, meta = R.step(f"design_K{n}_ep{e}", step_design, roms, q0s, b_c, a_c, cfg,
                               periods, scales, era_arr)
        x_rom = np.concatenate([np.ravel(arr["b"]), np.ravel(arr["a"])])
        ls_arr, ls_meta = R.step(f"accept_K{n}_ep{e}", so.step_flow_line_search, Y, n, x_cur,
                                 x_rom, cfg, fd)
        h_rom = float(ls_arr["h2"][np.argmin(np.abs(ls_arr["lam"] - 1.0))])
        hist.append({"order": n, "episode": e, "h2_deployed": ls_meta["h2_from"],
                     "h2_rom_design": h_rom, "accepted_fraction": ls_meta["lam"],
                     "h2_accepted": ls_meta["h2"], "rom_cost": [meta["J0"], meta["J"]],
                     "flow_runs": ls_meta["flow_runs"],
                     # the guard did work: the flow cut the ROMs' move back to a better point
                     "safeguard_fired": bool(ls_meta["lam"] < 1.0
                                             and ls_meta["h2"] < h_rom * (1.0 - 1e-9))})
        x_cur = np.concatenate([np.ravel(ls_arr["b"]), np.ravel(ls_arr["a"])])
        if ls_meta["lam"] == 0.0:
            break   # the flow accepts no step along the ROMs' direction: converged
    b, a = so.split_coefficients(x_cur, n)
    out = ({"b": b, "a": a, "history": first[0]["history"], "b0": np.ravel(b0),
            "a0": np.ravel(a0), "b_onepass": first[0]["b"], "a_onepass": first[0]["a"]},
           {"J0": first[1]["J0"], "J": first[1]["J"],
            "stopped": f"{first[1]['stopped']}; {len(hist)} episode(s) accepted by the flow"})
    return out, hist


def _flow_optimum(cfg: dict, fd: dict, R: Any, states: Path, Y: np.ndarray,
                  baselines: dict, designs: dict, resume: bool
                  ) -> dict[int, tuple[dict, dict]]:
    """The flow optimum of every order, each order started from its designs and the optimum
    of the order below (one RunStore step per order; evaluations saved batch by batch)."""
    from flowctl.cases.blasius import study_optimum as so

    if not cfg["optimum"]["enabled"]:
        return {}
    out: dict[int, tuple[dict, dict]] = {}
    key = config_key(cfg)
    lower = None
    for n in sorted(set(cfg["baseline"]["orders"])):
        cands = [(designs[n][0]["b"], designs[n][0]["a"])]
        if baselines[n][1].get("ok"):
            cands.append((baselines[n][0]["b"], baselines[n][0]["a"]))
        starts = so.starts_for_order(n, cands, lower)
        out[n] = R.step(f"flow_optimum_K{n}", so.step_flow_optimum, Y, n, starts, cfg, fd,
                        str(states / f"flow_optimum_K{n}_evals.npz"), resume, key)
        if out[n][1].get("ok"):
            lower = (out[n][0]["b"], out[n][0]["a"])
    return out


#: The Blasius study on the study framework (:mod:`flowctl.cases._study`).
SPEC = StudySpec("blasius", load_study_config, pipeline, write_outputs,
                 units="flow time units")

#: its public entry points (``flowctl study NAME`` calls ``main``)
run_study, main = entry_points(SPEC, __name__)
