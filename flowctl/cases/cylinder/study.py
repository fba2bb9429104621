"""``flowctl study cylinder``: the seed's square-cylinder controller-design study, end to end.

Reproduces section 4 of the seed on our solver:

1. an uncontrolled episode (75 time units; ``C_D0`` = its mean drag) and a seeded random-input
   episode (open loop) for a first linear ROM;
2. SS-ROM: the 47 sensors' u (plus u1..u4, which are not grid points; see
   :mod:`.study_rom`), mean-subtracted, OpInf for ``A, B``;
3. the opposition controller ``a = K (u1 - u2)`` designed on the linear ROM: gain sweep,
   the ROM's stability bound (eigenvalues of ``A + B K C_p``), the chosen gain with a
   margin, checked in the CFD (the chosen gain and one above the bound);
4. ``D_0`` = [uncontrolled, opposition], OpInf ``A, B`` on it, the NODE correction trained on
   it (linear vs NODE prediction of up1, up2 against the CFD), then the adaptive ROM-based RL
   loop (:func:`flowctl.design.adaptive.adaptive_loop`) with the seed's MLP policy, wake cost
   and CFD deployments, in each configured mode;
5. POD-ROM: two-stage POD (6 + 20 modes), OpInf, accuracy; optionally its adaptive loop;
6. TD3/SAC (:mod:`flowctl.cases.cylinder.study_drl`, when present);
7. report (Markdown + HTML), figures (PNG + PDF), tables (Markdown + CSV), ``metrics.json``.

Every CFD run, fit and loop is a :class:`flowctl.runstore.RunStore` step whose key hashes the
configuration sections it depends on (``--resume`` reuses them); each adaptive loop and the
DRL comparison resume through their own store sub-directories.

Deviations from the seed (configurable, stated in the report): the NODE correction is
trained once on ``D_0`` (``node.epochs``, the seed's ``M`` of episode 0) and the adaptive
loops of all modes start from that model (their own ``rom_epochs`` then warm-start it); the
NODE's output scale ``k`` is set from the OpInf residual (``node.k_rel`` times its r.m.s.
per state) instead of the seed's 3e-4 in its units; the drag metric window is the seed's
``30 < t < 45`` (the mean over the whole controlled window is reported beside it); OpInf's
ridge parameter is chosen among candidates by the multi-start rollout error; the opposition
gain's ROM prediction starts from the CFD state at the switch-on.

Measured on the default grid (shared 2-core machine): a 75-unit CFD episode 19-29 s; C_D0 =
1.474; OpInf ROMs 0.1 s; NODE epoch on D0 0.33 s (62 epochs to the 15 % rule); adaptive
episodes 43-68 s open loop, 105-163 s closed loop; the whole default study about 21 min.
"""

from __future__ import annotations

import copy
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from flowctl.cases.cylinder import study_flow as sf
from flowctl.cases.cylinder import study_rom as sr
from flowctl.config import load_config
from flowctl.runstore import RunStore, atomic_write_text, config_key, write_json

__all__ = ["DEFAULTS", "RANGES", "SEED_RESULTS", "load_study_config", "main", "run_study"]

#: the seed's best drag reductions (section 4.2-4.4), in %
SEED_RESULTS = {"SS-ROM open_loop": 6.7, "SS-ROM closed_loop": 7.2, "SS-ROM mixed": 7.2,
                "POD-ROM open_loop": 5.7, "POD-ROM mixed": 6.2, "SAC": 2.3, "TD3": 0.0}
MODES = ("open_loop", "closed_loop", "mixed")

DEFAULTS: dict[str, Any] = {
    # preset: the validated case grid; q_max 0 = the preset's jet bound; cache_dir "" = the
    # case's default cache ($FLOWCTL_CACHE or ~/.cache/flowctl)
    "flow": {"preset": "default", "q_max": 0.0, "cache_dir": "", "startup_max_time": 150.0},
    "run": {"progress": True},
    # seed: 75 time units, control from 30, drag metric over 30 < t < 45
    "episode": {"duration": 75.0, "t_on": 30.0, "metric_t0": 30.0, "metric_t1": 45.0},
    "random": {"amplitude_rel": 0.5, "hold": 1.0, "seed": 0},
    # sample_dt 0 = the control period; t_start: first sample of the ROM trajectories (20:
    # 55 time units, about the seed's eight shedding periods of its initial datasets)
    "rom": {"sample_dt": 0.18, "t_start": 20.0},
    # reg_rel: candidate relative ridge parameters of OpInf; the one with the smallest
    # multi-start rollout error over val_horizon (one shedding period ~ 6.8) is used
    "ss_rom": {"components": "u", "reg_rel": [1.0e-6, 1.0e-5, 1.0e-4, 1.0e-3, 1.0e-2],
               "val_horizon": 7.0, "val_stride": 2.0},
    # geometric sweep of |K| from k_min to k_max, both signs; margin: chosen / bound (seed
    # 80 / 85); over: the gain checked above the bound, over x bound (seed 85 / 80)
    "gain": {"n": 41, "k_min": 1.0e-3, "k_max": 1.0e3, "margin": 0.94, "over": 1.06,
             "tol": 0.0},
    # epochs: the seed's M = 2000 of episode 0 lowered to 300 for a 2-core machine
    "node": {"hidden": [128, 128, 128], "activation": "relu", "k_rel": 3.0, "epochs": 300,
             "lr": 1.0e-4, "early_stop": 60, "stop_rel": 0.15, "seed": 0},
    "policy": {"hidden": [128, 128], "activation": "tanh", "seed": 0, "last_layer_gain": 1.0},
    # rom_epochs: the seed's M = 500 of later episodes lowered to 100 (the loop starts from
    # the NODE trained on D0, so the first entry is a warm start too); policy_steps: seed.
    # rom_lr: 1e-3 (seed 1e-4 with 5x the epochs): at 1e-4, 100 epochs left the loss on each
    # new dataset ~20x that on D0 and the ROM over-optimistic about new policies;
    # policy_lr (the seed gives none): 3e-4, at 1e-3 Adam's first steps overshot and later
    # episodes redeployed the same policy. Measured on the default grid, open loop, 5
    # episodes, best drag reduction (rom_lr, policy_lr): 2.8 % (1e-4, 1e-3), 1.2 % (1e-4,
    # 3e-4), 1.3 % (3e-4, 3e-4), 3.1 % (1e-3, 1e-3), 3.2 % (1e-3, 3e-4), 0.8 % (1e-3, 1e-4);
    # details in the preset
    "adaptive": {"enabled": True, "modes": ["open_loop", "mixed"], "episodes": 5,
                 "open_loop_episodes": 2, "rom_epochs": [100, 100], "policy_steps": [150, 50],
                 "rom_lr": 1.0e-3, "policy_lr": 3.0e-4, "stop_rel": 0.15,
                 # windows W of the 15 % rule (epochs, steps; the seed names none); 0 = the
                 # loop's default, a fifth of the episode's budget (20 / 10 here, which
                 # stopped most updates after one window: best OL episode 1.1 % on the
                 # default grid against 2.8 % with 50 / 25, at rom_lr 1e-4, policy_lr 1e-3)
                 "rom_window": 50, "policy_window": 25, "max_datasets": 6,
                 "stabilized": False, "gamma_crit": 0.05, "lambda_rep": 1.0, "tau": 0.1,
                 "grid": 21, "seed": 0},
    "pod": {"enabled": True, "r_a": 6, "r_c": 20,
            "reg_rel": [1.0e-6, 1.0e-5, 1.0e-4, 1.0e-3, 1.0e-2], "adaptive": False,
            "modes": ["open_loop", "mixed"]},
    # episodes: the seed ran 100+ per algorithm; 10 here (about 3 min of CFD each)
    "drl": {"enabled": True, "algorithms": ["td3", "sac"], "episodes": 10,
            "reward": "performance", "episode_duration": 45.0, "seed": 0},
}

RANGES: dict[str, tuple[float | None, float | None]] = {
    "flow.q_max": (0.0, 10.0), "flow.startup_max_time": (1.0, None),
    "episode.duration": (1e-6, None), "episode.t_on": (0.0, None),
    "episode.metric_t0": (0.0, None), "episode.metric_t1": (0.0, None),
    "random.amplitude_rel": (0.0, 10.0), "random.hold": (1e-6, None), "random.seed": (0, None),
    "rom.sample_dt": (0.0, None), "rom.t_start": (0.0, None),
    "ss_rom.reg_rel": (0.0, 1.0), "ss_rom.val_horizon": (1e-6, None),
    "ss_rom.val_stride": (1e-6, None),
    "gain.n": (3, 10001), "gain.k_min": (1e-12, None), "gain.k_max": (1e-12, None),
    "gain.margin": (1e-3, 1.0), "gain.over": (1.0, 100.0), "gain.tol": (0.0, None),
    "node.hidden": (1, 4096), "node.k_rel": (1e-6, 1e6), "node.epochs": (1, 10**6),
    "node.lr": (1e-12, 1.0), "node.early_stop": (1, 10**6), "node.stop_rel": (1e-9, 1.0),
    "node.seed": (0, None),
    "policy.hidden": (1, 4096), "policy.seed": (0, None), "policy.last_layer_gain": (0.0, 1e3),
    "adaptive.episodes": (1, 1000), "adaptive.open_loop_episodes": (0, 1000),
    "adaptive.rom_epochs": (1, 10**6), "adaptive.policy_steps": (1, 10**6),
    "adaptive.rom_lr": (1e-12, 1.0), "adaptive.policy_lr": (1e-12, 1.0),
    "adaptive.stop_rel": (1e-9, 1.0), "adaptive.max_datasets": (2, 1000),
    "adaptive.rom_window": (0, 10**6), "adaptive.policy_window": (0, 10**6),
    "adaptive.gamma_crit": (-1.0, 1.0), "adaptive.lambda_rep": (0.0, None),
    "adaptive.tau": (1e-12, None), "adaptive.grid": (2, 1001), "adaptive.seed": (0, None),
    "pod.r_a": (1, 500), "pod.r_c": (1, 500), "pod.reg_rel": (0.0, 1.0),
    "drl.episodes": (1, 100000), "drl.episode_duration": (1e-6, None), "drl.seed": (0, None),
}


# ----------------------------------------------------------------------------- config
def load_study_config(source: Any = None) -> tuple[dict[str, Any], str, Any]:
    """Load and check a cylinder study configuration; nothing runs.

    Parameters
    ----------
    source : None, str, path or mapping
        None (defaults), a TOML file, a preset name (``'quick'``, ``'default'``) or a mapping.

    Returns
    -------
    config : dict
        The merged configuration (``rom.sample_dt`` resolved).
    origin : str
        Where it came from.
    case : CylinderConfig
        The validated flow configuration.

    Raises
    ------
    ValueError
        Unknown key, wrong type, value out of range or an inconsistent time line, naming the
        dotted key.
    """
    cfg, origin = load_config(source, DEFAULTS, prefix="cylinder", ranges=RANGES)
    fl = cfg["flow"]
    try:
        case = sf.case_config(fl)
        if fl["cache_dir"]:
            case = case.replace(cache_dir=fl["cache_dir"])
    except (ValueError, TypeError) as exc:
        raise ValueError(f"config table 'flow': {exc}") from exc
    ep = cfg["episode"]
    if not 0.0 < ep["t_on"] < ep["duration"]:
        raise ValueError("config key 'episode.t_on' must lie inside (0, episode.duration)")
    if not ep["t_on"] <= ep["metric_t0"] < ep["metric_t1"] <= ep["duration"]:
        raise ValueError("config keys 'episode.metric_t0'/'episode.metric_t1' must satisfy "
                         "t_on <= metric_t0 < metric_t1 <= duration")
    if cfg["rom"]["sample_dt"] == 0.0:
        cfg["rom"]["sample_dt"] = float(case.control_period)
    k = cfg["rom"]["sample_dt"] / case.control_period
    if abs(k - round(k)) > 1e-6 or round(k) < 1:
        raise ValueError(f"config key 'rom.sample_dt' = {cfg['rom']['sample_dt']} must be a "
                         f"positive multiple of the control period {case.control_period}")
    if not 0.0 <= cfg["rom"]["t_start"] < ep["t_on"]:
        raise ValueError("config key 'rom.t_start' must lie in [0, episode.t_on)")
    if cfg["ss_rom"]["components"] not in ("u", "uv"):
        raise ValueError("config key 'ss_rom.components' must be 'u' or 'uv'")
    if cfg["gain"]["k_min"] >= cfg["gain"]["k_max"]:
        raise ValueError("config key 'gain.k_min' must be < gain.k_max")
    ad = cfg["adaptive"]
    for name in ("adaptive.modes", "pod.modes"):
        sec, key = name.split(".")
        bad = [m for m in cfg[sec][key] if m not in MODES]
        if bad or not cfg[sec][key]:
            raise ValueError(f"config key {name!r} must be a non-empty list of {MODES}, "
                             f"got {cfg[sec][key]!r}")
    for key in ("rom_epochs", "policy_steps"):
        if len(ad[key]) != 2:
            raise ValueError(f"config key 'adaptive.{key}' must be [first, later]")
    if cfg["node"]["activation"] not in ("relu", "tanh", "gelu", "silu", "elu", "softplus"):
        raise ValueError("config key 'node.activation' is not a known activation")
    if cfg["policy"]["activation"] not in ("tanh", "relu"):
        raise ValueError("config key 'policy.activation' must be 'tanh' or 'relu'")
    if cfg["drl"]["reward"] not in ("performance", "sensors"):
        raise ValueError("config key 'drl.reward' must be 'performance' or 'sensors'")
    bad = [a for a in cfg["drl"]["algorithms"] if a not in ("td3", "sac")]
    if bad:
        raise ValueError(f"config key 'drl.algorithms' must list 'td3'/'sac', got {bad}")
    return cfg, origin, case


def _to_toml(cfg: dict, origin: str) -> str:
    from flowctl.config import dump_toml

    return dump_toml(cfg, header=f"flowctl study cylinder: configuration used (from {origin})")


def _opinf_selected(trajs: list, regs: Any, cfg: dict, h: float) -> tuple[dict, dict]:
    """OpInf with the ridge parameter chosen by rollout error (a RunStore step's arrays and
    metadata): ``trajs`` are ``(Q, U, dt)`` as for :func:`flowctl.identification.opinf`."""
    v = cfg["ss_rom"]
    fit = sr.select_opinf(trajs, list(regs), max(2, int(round(v["val_horizon"] / h)) + 1),
                          max(1, int(round(v["val_stride"] / h))))
    eig = np.linalg.eigvals(fit["A"])
    return ({"A": fit["A"], "B": fit["B"], "eig": eig, "residual_rms": fit["residual_rms"],
             "regs": fit["regs"], "rollout_errors": fit["rollout_errors"]},
            {"residual": fit["residual"], "reg": fit["reg"], "reg_rel": fit["reg_rel"],
             "rollout_error": float(np.min(fit["rollout_errors"])),
             "max_real_eig": float(np.max(eig.real))})


# ----------------------------------------------------------------------------- steps
class _Steps:
    """RunStore steps with per-step keys, wall times and the CFD time they cost."""

    def __init__(self, store: RunStore, cfg: dict) -> None:
        self.store = store
        self.cfg = cfg
        self.flow_time_new = 0.0
        self.flow_time_all = 0.0
        self.wall: dict[str, float] = {}

    def key(self, *sections: str, extra: Any = None) -> str:
        return config_key({"sections": {s: self.cfg[s] for s in sections}, "extra": extra})

    def step(self, name: str, key: str, fn: Callable[[], tuple[dict, dict]]
             ) -> tuple[dict, dict]:
        st = self.store
        if st.resume and st.has(name, key):
            arrays, meta, _ = st.load(name)
            st.reused.append(name)
            new = False
        else:
            t0 = time.perf_counter()
            arrays, meta = fn()
            meta = dict(meta)
            meta["wall_s"] = time.perf_counter() - t0
            st.save(name, arrays, meta, key=key)
            st.computed.append(name)
            arrays, meta, _ = st.load(name)
            new = True
        # JSON stores non-finite floats as strings
        meta = {k: float(v) if isinstance(v, str) and v in ("nan", "inf", "-inf") else v
                for k, v in meta.items()}
        ft = float(meta.get("flow_time", 0.0) or 0.0)
        self.flow_time_all += ft
        if new:
            self.flow_time_new += ft
        self.wall[name] = float(meta.get("wall_s", 0.0))
        return arrays, meta


def run_study(config: Any = None, out: str | os.PathLike | None = None, resume: bool = False
              ) -> dict[str, Any]:
    """Run the whole study and write the run directory; returns the metrics.

    Parameters
    ----------
    config : None, str, path or mapping
        See :func:`load_study_config`.
    out : path-like, optional
        Run directory (default ``runs/cylinder``).
    resume : bool
        Reuse finished steps stored in ``out``.

    Returns
    -------
    dict
        The content of ``metrics.json``.
    """
    import torch

    from flowctl.cases.cylinder import study_report as rep

    t_start = time.perf_counter()
    cfg, origin, case = load_study_config(config)   # rejects bad input before any run
    root = Path(out if out is not None else "runs/cylinder")
    root.mkdir(parents=True, exist_ok=True)
    store = RunStore(root, resume=resume)
    atomic_write_text(root / "config.toml", _to_toml(cfg, origin))
    write_json(root / "config.json", {"origin": origin, "config": cfg})
    S = _Steps(store, cfg)
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)   # small dense ops: threads cost more than they give here
    try:
        results = _pipeline(cfg, case, S, root, resume)
    finally:
        torch.set_num_threads(n_threads)
    wall = time.perf_counter() - t_start
    results.update(wall_s=wall, wall_total_s=store.log_invocation(wall),
                   flow_time_new=S.flow_time_new, flow_time_all=S.flow_time_all,
                   reused=list(store.reused), computed=list(store.computed),
                   step_wall=dict(S.wall))
    return rep.write_outputs(root, cfg, origin, case, results)


# ----------------------------------------------------------------------------- pipeline
def _window(arr: dict, t_start: float) -> np.ndarray:
    return np.asarray(arr["t"], float) >= t_start - 1e-9


def _pipeline(cfg: dict, case: Any, S: _Steps, root: Path, resume: bool) -> dict[str, Any]:
    from flowctl.node import NODEStateSpace, Trajectory

    ep = cfg["episode"]
    dur, t_on = ep["duration"], ep["t_on"]
    h = cfg["rom"]["sample_dt"]
    rom_every = int(round(h / case.dt))
    t_start = cfg["rom"]["t_start"]
    progress = bool(cfg["run"]["progress"])
    q_max = float(case.q_max)
    pod_on = bool(cfg["pod"]["enabled"])
    res: dict[str, Any] = {"case": case.to_dict(), "rom_dt": h}

    def log(msg: str) -> None:
        if progress:
            print(f"[cylinder study] {msg}", flush=True)

    # ---- 0. developed state (cached on disk by the case)
    dev = sf.ensure_developed(case, startup_max_time=cfg["flow"]["startup_max_time"],
                              progress=progress)
    res["developed"] = dev
    k_flow = ("flow", "episode", "rom")

    # ---- 1. uncontrolled and random-input episodes
    log("CFD: uncontrolled episode")
    unc, unc_m = S.step("cfd_uncontrolled", S.key(*k_flow, extra=pod_on),
                        lambda: sf.run_episode(case, dur, t_on=t_on, rom_every=rom_every,
                                               snapshots=pod_on, label="uncontrolled"))
    if unc_m.get("diverged"):
        raise RuntimeError(f"the uncontrolled episode diverged: {unc_m['diverged']}")
    cd0 = float(np.mean(unc["cd_full"]))
    n_steps = int(round(dur / case.dt))
    rnd = cfg["random"]
    log("CFD: random-input episode")
    ran, ran_m = S.step("cfd_random", S.key(*k_flow, "random"),
                        lambda: sf.run_episode(
                            case, dur, t_on=t_on, rom_every=rom_every, label="random",
                            inputs=sf.random_inputs(n_steps, case.dt, t_on,
                                                    amplitude=rnd["amplitude_rel"] * q_max,
                                                    hold=rnd["hold"], seed=rnd["seed"])))
    if ran_m.get("diverged"):
        raise RuntimeError(f"the random-input episode diverged: {ran_m['diverged']}")
    res.update(cd0=cd0, unc=unc, unc_meta=unc_m, random=ran, random_meta=ran_m)
    res["cd0_metric_window"] = sf.mean_cd(unc["t_full"], unc["cd_full"], ep["metric_t0"],
                                          ep["metric_t1"])

    # ---- 2. SS-ROM layout, mean and the first linear ROM (uncontrolled + random)
    lay = sr.ss_layout(cfg["ss_rom"]["components"])
    xbar = sr.ss_state(unc, lay).mean(axis=0)
    y_bar = lay["C_fb"] @ xbar

    def ss_q(arr: dict) -> np.ndarray:
        return sr.ss_state(arr, lay) - xbar

    def opinf_step(runs: list[dict], regs: list[float], state: Callable) -> tuple[dict, dict]:
        trajs = [(state(r)[_window(r, t_start)], np.asarray(r["q"], float)[_window(r, t_start)],
                  h) for r in runs]
        return _opinf_selected(trajs, regs, cfg, h)

    k_ss = (*k_flow, "random", "ss_rom")
    log("SS-ROM: OpInf on uncontrolled + random")
    rom0, rom0_m = S.step("ssrom_random", S.key(*k_ss),
                          lambda: opinf_step([unc, ran], cfg["ss_rom"]["reg_rel"], ss_q))
    res.update(layout=lay, rom0=rom0, rom0_meta=rom0_m, y_bar=y_bar)

    # ---- 3. opposition controller on the linear ROM
    g = cfg["gain"]
    mags = np.geomspace(g["k_min"], g["k_max"], g["n"])
    gains = np.concatenate([-mags[::-1], [0.0], mags])
    # the ROM predicts each closed loop from the CFD's state at the switch-on over the
    # controlled window (a rollout from t_start would add the linear ROM's own drift of the
    # uncontrolled limit cycle, which is not what a gain changes)
    q_unc = ss_q(unc)
    win = _window(unc, t_on)
    q0 = q_unc[win][0]
    n_rom = int(win.sum())
    i_on = 0

    def sweep_step() -> tuple[dict, dict]:
        A, B = rom0["A"], rom0["B"]
        sw = sr.gain_sweep(A, B, lay["C_p"], gains, q0, h, n_rom, i_on, lay["C_perf"])
        J = np.where(np.isfinite(sw["J"]), sw["J"], np.inf)
        J0 = float(J[gains.size // 2])
        # the sign that lowers the wake cost is the opposition side; the bound is the gain on
        # that side where the loop becomes less damped than without control
        i_best = int(np.argmin(J))
        k_best = float(gains[i_best])
        sign = 1.0 if k_best >= 0 else -1.0
        level = max(g["tol"], float(sw["abscissa"][gains.size // 2]))
        side = (np.sign(gains) == sign) & (np.abs(gains) > abs(k_best))
        beyond = gains[side & (sw["abscissa"] > level)]
        bound, criterion = float("nan"), "none"
        if k_best != 0.0 and sr.spectral_abscissa(A, B, lay["C_p"], k_best) < level \
                and beyond.size:
            k_far = float(beyond[np.argmin(np.abs(beyond))])
            bound = sr.stability_bound(A, B, lay["C_p"], k_best, k_far, tol=g["tol"])
            criterion = "eigenvalues"
        elif k_best != 0.0:
            # the ROM is never more damped than without control (a linear fit of a growing
            # or saturated oscillation can be unstable itself): the bound is then the gain at
            # which the predicted wake cost exceeds the uncontrolled one
            worse = gains[side & ~(J <= J0)]
            if worse.size:
                lo, hi = float(k_best), float(worse[np.argmin(np.abs(worse))])

                def cost(k: float) -> float:
                    v = sr.gain_sweep(A, B, lay["C_p"], np.array([k]), q0, h, n_rom, i_on,
                                      lay["C_perf"])["J"][0]
                    return float(v) if np.isfinite(v) else np.inf

                for _ in range(40):
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if cost(mid) <= J0 else (lo, mid)
                bound, criterion = 0.5 * (lo + hi), "wake cost above the uncontrolled"
        if np.isfinite(bound):
            k_choice = g["margin"] * bound
            k_over = g["over"] * bound
        else:
            k_choice, k_over = k_best, 2.0 * k_best
        # the chosen gain never beyond the best of the sweep by cost when that is smaller
        ok = (np.sign(gains) == sign) & (np.abs(gains) <= abs(k_choice))
        J_choice = float(sr.gain_sweep(A, B, lay["C_p"], np.array([k_choice]), q0, h, n_rom,
                                       i_on, lay["C_perf"])["J"][0])
        picks = np.array([0.0, 0.5 * k_choice, 0.75 * k_choice, k_choice, k_over])
        pk = sr.gain_sweep(A, B, lay["C_p"], picks, q0, h, n_rom, i_on, lay["C_perf"])
        return ({"gains": gains, "abscissa": sw["abscissa"], "J": sw["J"], "up": sw["up"],
                 "pick_gains": picks, "pick_up": pk["up"], "pick_J": pk["J"]},
                {"K_best_sweep": k_best, "K_bound": bound, "K": float(k_choice),
                 "K_over": float(k_over), "J0": J0, "J_K": J_choice,
                 "J_best_sweep": float(J[i_best]), "level": level,
                 "bound_criterion": criterion,
                 "n_stable_side": int(ok.sum())})

    sweep, sweep_m = S.step("gain_sweep", S.key(*k_ss, "gain"), sweep_step)
    K = float(sweep_m["K"])
    log(f"opposition gain K = {K:.4g} (ROM bound {sweep_m['K_bound']:.4g})")

    def gain_ctrl(k: float) -> Any:
        return sf.FeedbackWrapper(sr.ClippedGain(k, q_max), y_bar)

    k_g = (*k_ss, "gain")
    opp, opp_m = S.step("cfd_opposition", S.key(*k_g, extra=pod_on),
                        lambda: sf.run_episode(case, dur, t_on=t_on, rom_every=rom_every,
                                               controller=gain_ctrl(K), snapshots=pod_on,
                                               label=f"K = {K:.4g}"))
    over, over_m = S.step("cfd_over_bound", S.key(*k_g),
                          lambda: sf.run_episode(case, dur, t_on=t_on, rom_every=rom_every,
                                                 controller=gain_ctrl(sweep_m["K_over"]),
                                                 label=f"K = {sweep_m['K_over']:.4g}"))
    if opp_m.get("diverged"):
        raise RuntimeError(f"the opposition controller K = {K:.4g} diverged in the CFD: "
                           f"{opp_m['diverged']}")
    res.update(sweep=sweep, sweep_meta=sweep_m, opp=opp, opp_meta=opp_m, over=over,
               over_meta=over_m)

    def metric_of(arr: dict) -> tuple[float, float]:
        m = sf.mean_cd(arr["t_full"], arr["cd_full"], ep["metric_t0"], ep["metric_t1"]) / cd0
        m_all = sf.mean_cd(arr["t_full"], arr["cd_full"], t_on, dur) / cd0
        return m, m_all

    res["opp_metric"] = metric_of(opp)
    res["over_metric"] = metric_of(over) if not over_m.get("diverged") else (np.inf, np.inf)

    # ---- 4. D0, OpInf on D0, NODE
    log("SS-ROM: OpInf on D0 = [uncontrolled, opposition]")
    k_d0 = (*k_g, "node")
    rom1, rom1_m = S.step("ssrom_d0", S.key(*k_g),
                          lambda: opinf_step([unc, opp], cfg["ss_rom"]["reg_rel"], ss_q))
    opp_policy = sr.ClippedGain(K, q_max)

    def traj(arr: dict, state: Callable, policy: Any = None) -> Any:
        w = _window(arr, t_start)
        return Trajectory(t=np.asarray(arr["t"], float)[w], q=state(arr)[w],
                          a=np.asarray(arr["q"], float)[w].reshape(-1, 1), policy=policy,
                          t_on=t_on)

    d0_trajs = [traj(unc, ss_q), traj(opp, ss_q, opp_policy)]
    nd = cfg["node"]

    def make_node(A: np.ndarray, B: np.ndarray, resid: np.ndarray) -> Any:
        k = nd["k_rel"] * np.maximum(resid, 1e-12 * max(float(np.max(resid)), 1e-300))
        return NODEStateSpace(A, B, hidden=tuple(nd["hidden"]), activation=nd["activation"],
                              k=k, seed=nd["seed"])

    def node_step(rom: dict, trajs: list, name: str) -> tuple[dict, dict]:
        model = make_node(rom["A"], rom["B"], rom["residual_rms"])
        linear_loss = model.loss(trajs)
        hist = model.fit(trajs, mode="open_loop", epochs=nd["epochs"], lr=nd["lr"],
                         early_stop=nd["early_stop"], stop_rel=nd["stop_rel"], seed=nd["seed"],
                         progress=progress)
        path = root / "data" / f"{name}.pt"
        model.save(path)
        return ({"loss": np.asarray(hist.loss, float), "linear_loss": linear_loss,
                 "node_loss": model.loss(trajs)},
                {"epochs_run": hist.epochs_run, "stopped_early": hist.stopped_early,
                 "fit_wall_s": hist.wall_time, "best_loss": hist.best_loss,
                 "epoch_s": hist.wall_time / max(hist.epochs_run, 1), "path": str(path)})

    log("SS-ROM: NODE correction on D0")
    node_arr, node_m = S.step("node_ss", S.key(*k_d0), lambda: node_step(rom1, d0_trajs,
                                                                         "node_ss"))
    if not Path(node_m["path"]).exists():   # a resumed run whose model file went missing
        store_fix = S.store.resume
        S.store.resume = False
        node_arr, node_m = S.step("node_ss", S.key(*k_d0),
                                  lambda: node_step(rom1, d0_trajs, "node_ss"))
        S.store.resume = store_fix
    node_ss = NODEStateSpace.load(node_m["path"])
    lin_ss = make_node(rom1["A"], rom1["B"], rom1["residual_rms"])
    acc = {}
    for nm, tr in (("uncontrolled", d0_trajs[0]), ("opposition", d0_trajs[1])):
        acc[nm] = {"linear": sr.rom_accuracy(lin_ss, tr, lay["C_perf"]),
                   "node": sr.rom_accuracy(node_ss, tr, lay["C_perf"]), "t": tr.t}
    res.update(rom1=rom1, rom1_meta=rom1_m, node=node_arr, node_meta=node_m, accuracy=acc)

    # ---- 4b. adaptive loops on the SS-ROM
    spec_ss = {"name": "SS-ROM", "model": node_ss, "state": ss_q, "C_fb": lay["C_fb"],
               "C_perf": lay["C_perf"], "d0": d0_trajs, "unc": unc, "prefix": "ss",
               "opp_metric": res["opp_metric"]}
    res["adaptive"] = {}
    res["adaptive_status"] = "disabled in the configuration"
    if cfg["adaptive"]["enabled"]:
        res["adaptive_status"] = "ran"
        for mode in cfg["adaptive"]["modes"]:
            log(f"adaptive loop SS-ROM, mode {mode}")
            res["adaptive"][f"SS-ROM {mode}"] = _adaptive_run(
                cfg, case, S, root, resume, spec_ss, mode, cd0, y_bar, metric_of,
                rom_every, q_max)

    # ---- 5. POD-ROM
    res["pod"] = None
    if pod_on:
        log("POD-ROM: two-stage POD, OpInf")
        res["pod"] = _pod_part(cfg, case, S, root, resume, unc, opp, opp_policy, traj, h,
                               t_start, cd0, y_bar, metric_of, rom_every, q_max, make_node,
                               node_step, log)

    # ---- 6. TD3 / SAC
    res["drl"] = None
    res["drl_status"] = "disabled in the configuration"
    if cfg["drl"]["enabled"]:
        from flowctl.cases.cylinder.study_drl import run_drl_comparison

        d = cfg["drl"]
        log(f"DRL comparison {d['algorithms']}, {d['episodes']} episodes")
        t0 = time.perf_counter()
        res["drl"] = run_drl_comparison(
            case, algorithms=list(d["algorithms"]), episodes=int(d["episodes"]),
            reward=d["reward"], episode_duration=float(d["episode_duration"]),
            seed=int(d["seed"]), store=RunStore(root / "drl", resume=resume),
            progress=progress)
        res["drl_wall_s"] = time.perf_counter() - t0
        res["drl_status"] = "ran"
    return res


def _adaptive_run(cfg: dict, case: Any, S: _Steps, root: Path, resume: bool, spec: dict,
                  mode: str, cd0: float, y_bar: np.ndarray, metric_of: Callable,
                  rom_every: int, q_max: float) -> dict[str, Any]:
    """One adaptive ROM-based RL loop (one ROM, one mode) with CFD deployments."""
    import torch

    from flowctl._validation import SimulationDiverged
    from flowctl.design import wake_cost
    from flowctl.design.adaptive import Deployment, StabilizedTraining, adaptive_loop
    from flowctl.design.policies import MLPPolicy
    from flowctl.node import Trajectory

    ep = cfg["episode"]
    ad = cfg["adaptive"]
    pc = cfg["policy"]
    h = cfg["rom"]["sample_dt"]
    t_start = cfg["rom"]["t_start"]
    t_on, dur = ep["t_on"], ep["duration"]
    state = spec["state"]
    C_perf = torch.as_tensor(spec["C_perf"], dtype=torch.float64)
    name = f"adaptive_{spec['prefix']}_{mode}"
    side = RunStore(root / name / "cfd", resume=True)   # per-episode CFD histories
    flow_time = {"t": 0.0, "calls": 0}

    # J_ROM normalised by the recorded uncontrolled wake cost over the same window, so the
    # policy's learning rate does not depend on the signals' units
    d0 = spec["d0"]
    up_unc = torch.as_tensor(np.asarray(d0[0].q, float) @ spec["C_perf"].T)
    t_rec = np.asarray(d0[0].t, float)
    J_ref = float(wake_cost(up_unc[:, 0], up_unc[:, 1], h, t_on, t_first=float(t_rec[0])))

    def rom_cost(q: torch.Tensor, a: torch.Tensor, t: np.ndarray) -> torch.Tensor:
        up = q @ C_perf.T
        return wake_cost(up[..., 0], up[..., 1], float(t[1] - t[0]), t_on,
                         t_first=float(t[0])) / (J_ref * max(q.shape[0], 1))

    def deploy(policy: Any, episode: int) -> Any:
        ctrl = None if policy is None else sf.FeedbackWrapper(policy, y_bar)
        arr, meta = sf.run_episode(case, dur, t_on=t_on, rom_every=rom_every,
                                   controller=ctrl, snapshots=spec["prefix"] == "pod",
                                   label=f"{name} episode {episode}")
        flow_time["t"] += float(meta.get("flow_time", 0.0))
        flow_time["calls"] += 1
        keep = {k: arr[k] for k in ("t_full", "cd_full", "q_full", "t", "feedback", "q")
                if k in arr}
        side.save(f"episode{episode}", keep, meta)
        if meta.get("diverged"):
            raise SimulationDiverged(f"CFD episode {episode} diverged: {meta['diverged']}")
        m, m_all = metric_of(arr)
        w = _window(arr, t_start)
        tr = Trajectory(t=np.asarray(arr["t"], float)[w], q=state(arr)[w],
                        a=np.asarray(arr["q"], float)[w].reshape(-1, 1), t_on=t_on)
        return Deployment(trajectory=tr, metric=float(m), stable=bool(np.isfinite(m)),
                          info={"mean_cd": float(m * cd0), "metric_full_window": float(m_all),
                                "drag_reduction": float(1.0 - m),
                                "wall_cfd_s": float(meta.get("wall_cfd_s", 0.0))})

    unc_arr = spec["unc"]
    m_unc, m_unc_all = metric_of(unc_arr)
    init = [Deployment(trajectory=d0[0], metric=float(m_unc), stable=True,
                       info={"name": "uncontrolled", "metric_full_window": float(m_unc_all)}),
            Deployment(trajectory=d0[1], metric=float(spec["opp_metric"][0]), stable=True,
                       info={"name": "opposition"})]
    fb_std = np.std(np.asarray(d0[0].q, float) @ spec["C_fb"].T, axis=0)
    policy = MLPPolicy(spec["C_fb"].shape[0], 1, hidden=tuple(pc["hidden"]), bound=q_max,
                       activation=pc["activation"], seed=pc["seed"],
                       input_scale=np.maximum(fb_std, 1e-12),
                       last_layer_gain=pc["last_layer_gain"])
    stab = None
    if ad["stabilized"]:
        stab = StabilizedTraining(gamma_crit=ad["gamma_crit"], lambda_rep=ad["lambda_rep"],
                                  tau=ad["tau"], grid=ad["grid"])
    model = copy.deepcopy(spec["model"])
    t0 = time.perf_counter()
    result = adaptive_loop(
        deploy, model, policy, rom_cost, init, feedback=spec["C_fb"],
        episodes=int(ad["episodes"]), mode=mode,
        open_loop_episodes=int(ad["open_loop_episodes"]),
        rom_epochs=(int(ad["rom_epochs"][0]), int(ad["rom_epochs"][1])),
        policy_steps=(int(ad["policy_steps"][0]), int(ad["policy_steps"][1])),
        rom_lr=float(ad["rom_lr"]), policy_lr=float(ad["policy_lr"]),
        stop_rel=float(ad["stop_rel"]), max_datasets=int(ad["max_datasets"]),
        rom_window=int(ad["rom_window"]) or None, policy_window=int(ad["policy_window"]) or None,
        stabilized=stab, store=RunStore(root / name, resume=resume), seed=int(ad["seed"]),
        progress=bool(cfg["run"]["progress"]),
        # what deploy and rom_cost depend on but the loop cannot see: a change recomputes
        key_extra={"flow": case.to_dict(), "episode": dict(ep), "rom": dict(cfg["rom"]),
                   "q_max": q_max, "rom_every": rom_every, "cd0": cd0, "J_ref": J_ref,
                   "y_bar": np.asarray(y_bar, float).tolist(),
                   "C_perf": np.asarray(spec["C_perf"], float).tolist()})
    wall = time.perf_counter() - t0
    S.flow_time_new += flow_time["t"]
    episodes = []
    for rec in result.episodes:
        cfd = None
        if side.has(f"episode{rec.index}"):
            cfd = side.load(f"episode{rec.index}")[0]
        episodes.append({"index": rec.index, "mode": rec.mode, "metric": float(rec.metric),
                         "stable": bool(rec.stable), "dangerous": bool(rec.dangerous),
                         "rom_loss": list(rec.rom_loss), "policy_loss": list(rec.policy_loss),
                         "datasets": list(rec.datasets), "info": dict(rec.info),
                         "wall_time": float(rec.wall_time), "cfd": cfd})
    flow_all = sum(float(e["cfd"]["t_full"][-1] + case.dt) for e in episodes
                   if e["cfd"] is not None and e["cfd"]["t_full"].size > 1)
    S.flow_time_all += flow_all
    best = result.best
    # the learned law on a grid of the feedback plane spanned by the best closed loop
    surf = None
    best_cfd = side.load(f"episode{best.index}")[0] \
        if best is not None and side.has(f"episode{best.index}") else None
    if best_cfd is not None:
        y = np.asarray(best_cfd["feedback"], float) - y_bar
        lo, hi = y.min(axis=0), y.max(axis=0)
        pad = 0.1 * np.maximum(hi - lo, 1e-6)
        g1 = np.linspace(lo[0] - pad[0], hi[0] + pad[0], 41)
        g2 = np.linspace(lo[1] - pad[1], hi[1] + pad[1], 41)
        Y1, Y2 = np.meshgrid(g1, g2)
        with torch.no_grad():
            a = result.policy(torch.as_tensor(np.stack([Y1.ravel(), Y2.ravel()], 1),
                                              dtype=torch.float64)).numpy().reshape(Y1.shape)
        surf = {"Y1": Y1, "Y2": Y2, "A": a, "y": y, "a": np.asarray(best_cfd["q"], float),
                "t": np.asarray(best_cfd["t"], float)}
    return {"episodes": episodes, "best_index": -1 if best is None else int(best.index),
            "best_metric": float("inf") if best is None else float(best.metric),
            "wall_s": wall, "surface": surf,
            "best_cfd": best_cfd, "flow_time": flow_all, "J_ref": J_ref,
            "deployments_run": int(flow_time["calls"])}


def _pod_part(cfg: dict, case: Any, S: _Steps, root: Path, resume: bool, unc: dict, opp: dict,
              opp_policy: Any, traj: Callable, h: float, t_start: float, cd0: float,
              y_bar: np.ndarray, metric_of: Callable, rom_every: int, q_max: float,
              make_node: Callable, node_step: Callable, log: Callable) -> dict[str, Any]:
    """POD-ROM (seed 4.3): basis, OpInf, output maps, accuracy, optional adaptive loops."""
    from flowctl.node import NODEStateSpace

    pc = cfg["pod"]
    k_pod = ("flow", "episode", "rom", "random", "ss_rom", "gain", "pod")

    def basis_step() -> tuple[dict, dict]:
        basis = sr.pod_rom(unc["snapshots"], opp["snapshots"], pc["r_a"], pc["r_c"])
        e_a = np.asarray(basis.pod_unc.energy if hasattr(basis.pod_unc, "energy") else [])
        return ({"mean": basis.mean, "modes": basis.modes, "energy_unc": e_a},
                {"r_a": basis.r_a, "r_c": basis.r_c, "n_dof": int(basis.modes.shape[0])})

    basis, basis_m = S.step("pod_basis", S.key(*k_pod), basis_step)
    V, mean = np.asarray(basis["modes"], float), np.asarray(basis["mean"], float)

    def pod_q(arr: dict) -> np.ndarray:
        return (V.T @ (np.asarray(arr["snapshots"], float) - mean[:, None])).T

    def pod_trunc(arr: dict) -> dict:
        # snapshots and samples share the stride; the last sample may lack a snapshot
        n = np.asarray(arr["snapshots"]).shape[1]
        return {**arr, "t": np.asarray(arr["t"])[:n], "q": np.asarray(arr["q"])[:n],
                "u": np.asarray(arr["u"])[:n], "up": np.asarray(arr["up"])[:n],
                "feedback": np.asarray(arr["feedback"])[:n]}

    unc_p, opp_p = pod_trunc(unc), pod_trunc(opp)
    # output maps: up and [u1 - u2, u3 - u4] (both minus the uncontrolled mean)
    Qr = np.concatenate([pod_q(unc_p), pod_q(opp_p)])
    up_mean = np.asarray(unc["up"], float).mean(axis=0)
    Yp = np.concatenate([np.asarray(unc_p["up"]), np.asarray(opp_p["up"])]) - up_mean
    Yf = np.concatenate([np.asarray(unc_p["feedback"]), np.asarray(opp_p["feedback"])]) - y_bar
    C_perf, res_perf = sr.output_map(Qr, Yp)
    C_fb, res_fb = sr.output_map(Qr, Yf)

    def opinf_pod() -> tuple[dict, dict]:
        trajs = []
        for r in (unc_p, opp_p):
            w = _window(r, t_start)
            trajs.append((pod_q(r)[w], np.asarray(r["q"], float)[w], h))
        return _opinf_selected(trajs, pc["reg_rel"], cfg, h)

    rom, rom_m = S.step("podrom_d0", S.key(*k_pod), opinf_pod)
    d0 = [traj(unc_p, pod_q), traj(opp_p, pod_q, opp_policy)]
    lin = make_node(rom["A"], rom["B"], rom["residual_rms"])
    acc = {}
    out: dict[str, Any] = {"basis_meta": basis_m, "rom": rom, "rom_meta": rom_m,
                           "res_perf": res_perf, "res_fb": res_fb, "adaptive": {},
                           "energy_unc": basis.get("energy_unc")}
    node = None
    if pc["adaptive"]:
        log("POD-ROM: NODE correction on D0")
        node_arr, node_m = S.step("node_pod", S.key(*k_pod, "node"),
                                  lambda: node_step(rom, d0, "node_pod"))
        node = NODEStateSpace.load(node_m["path"])
        out.update(node=node_arr, node_meta=node_m)
    for nm, tr in (("uncontrolled", d0[0]), ("opposition", d0[1])):
        acc[nm] = {"linear": sr.rom_accuracy(lin, tr, C_perf), "t": tr.t}
        if node is not None:
            acc[nm]["node"] = sr.rom_accuracy(node, tr, C_perf)
        # the POD truncation itself: up reconstructed from the exact coefficients
        acc[nm]["projection"] = {"pred": np.asarray(tr.q) @ C_perf.T}
    acc["up_mean"] = up_mean
    out["accuracy"] = acc
    if pc["adaptive"] and node is not None:
        m_opp = metric_of(opp)[0]
        spec = {"name": "POD-ROM", "model": node, "state": lambda a: pod_q(pod_trunc(a)),
                "C_fb": C_fb, "C_perf": C_perf, "d0": d0, "unc": unc, "prefix": "pod",
                "opp_metric": (m_opp, np.nan)}
        for mode in pc["modes"]:
            log(f"adaptive loop POD-ROM, mode {mode}")
            out["adaptive"][f"POD-ROM {mode}"] = _adaptive_run(
                cfg, case, S, root, resume, spec, mode, cd0, y_bar, metric_of, rom_every, q_max)
    return out


def main(config: Any = None, out: str | os.PathLike | None = None, resume: bool = False) -> int:
    """Command-line entry of ``flowctl study cylinder``.

    Parameters
    ----------
    config : None, str or path
        TOML file or preset name.
    out : path-like, optional
        Run directory (default ``runs/cylinder``).
    resume : bool
        Reuse finished steps.

    Returns
    -------
    int
        Exit code: 0 on success, 2 for a rejected configuration.
    """
    from flowctl.cases._study_main import study_main

    return study_main("cylinder", load_study_config, run_study, config, out, resume,
                      units="CFD time units")
