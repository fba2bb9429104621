"""``flowctl study cylinder``: the paper's square-cylinder controller-design study, end to end.

Reproduces section 4 of the paper on our solver, and ranks every method by the drag its best
controller sustains:

1. an uncontrolled episode (``C_D0`` = its mean drag), the state at the switch-on
   (:func:`.study_flow.switch_on_state`) and a seeded random-input episode (open loop, to
   ``rom.t_end``) for a first linear ROM;
2. SS-ROM: the 47 sensors' u (plus u1..u4, which are not grid points; see
   :mod:`.study_rom`), mean-subtracted, OpInf for ``A, B``;
3. the opposition controller ``a = K (u1 - u2)`` designed on the linear ROM: gain sweep,
   the ROM's stability bound (eigenvalues of ``A + B K C_p``), the chosen gain with a
   margin, checked in the CFD (the chosen gain and one above the bound); then the CFD-side
   reference: the opposition gain and the linear law ``a = k1 y1 + k2 y2`` searched in the
   CFD without a ROM (:mod:`.study_reference`);
4. ``D_0`` = [uncontrolled, opposition], OpInf ``A, B`` on it, the NODE correction trained on
   it (linear vs NODE prediction of up1, up2 against the CFD), then the adaptive ROM-based RL
   loop (:func:`flowctl.design.adaptive.adaptive_loop`) with the paper's MLP policy, the wake
   cost (by default its fluctuation part, ``adaptive.cost``; the paper's cost also charges
   the change of the mean wake that a drag-reducing control makes) and CFD deployments, in
   each configured mode; each episode's ROM is scored on the
   deployment it had not seen (:mod:`flowctl.design.adaptive_diagnostics`);
   optionally (``[pressure]``, paper appendix D) the same loop on wall-pressure feedback
   ``[p1 - p4, p2 - p3]`` through a map ``g(q_r)`` trained by supervised learning
   (:mod:`.study_pressure`), and (``[architectures]``, appendix C) the NODE against LSTM and
   Transformer residuals and a NODE without the linear part on held-out data
   (:mod:`.study_architectures`);
5. POD-ROM: two-stage POD (6 + 20 modes), OpInf, accuracy; optionally its adaptive loops
   (``pod.stabilized``: with the stabilised training of the paper's appendix);
6. TD3/SAC (:mod:`flowctl.cases.cylinder.study_drl`);
7. the steady base flow (the floor), and the final evaluation of each method's best
   controller: saved to ``controllers/<method>.pt``, reloaded, run to
   ``episode.final_duration``;
8. report (Markdown + HTML), figures (PNG + PDF), tables (Markdown + CSV), ``metrics.json``.

Drag figures: every CFD evaluation gives ``C_D / C_D0`` over the paper's window
(``metric_t0 < t < metric_t1``, 30-45), over the whole controlled part, and over the
sustained window ``sustained_t0 < t < sustained_t1`` (80-130: after the transient). The
adaptive loops rank their episodes by the sustained figure; the study ranks methods by the
sustained figure of the final evaluation (``sustained_t0 < t < final_duration``).

Every CFD run, fit and loop is a :class:`flowctl.runstore.RunStore` step whose key hashes the
configuration sections it depends on (``--resume`` reuses them); each adaptive loop and the
DRL comparison resume through their own store sub-directories.

Deviations from the paper (configurable, stated in the report): the NODE correction is
trained once on ``D_0`` (``node.epochs``, the paper's ``M`` of episode 0) and the adaptive
loops of all modes start from that model (their own ``rom_epochs`` then warm-start it); the
NODE's output scale ``k`` is set from the OpInf residual (``node.k_rel`` times its r.m.s.
per state) instead of the paper's 3e-4 in its units; episodes run to 130 (the paper: 75) for
the sustained window, the ROMs see the paper's 75; OpInf's ridge parameter is chosen among
candidates by the multi-start rollout error; the opposition gain's ROM prediction starts
from the CFD state at the switch-on.
"""

from __future__ import annotations

from typing import Any

from flowctl.cases._study import StudyContext, StudySpec, entry_points
from flowctl.cases.cylinder import study_flow as sf
from flowctl.cases.cylinder import study_pipeline as sp
from flowctl.cases.cylinder.study_report import PAPER_RESULTS, CylinderResults, write_outputs
from flowctl.config import load_config

__all__ = ["DEFAULTS", "RANGES", "PAPER_RESULTS", "SPEC", "load_study_config", "main",
           "pipeline", "run_study"]

MODES = ("open_loop", "closed_loop", "mixed")

DEFAULTS: dict[str, Any] = {
    # preset: the validated case grid; q_max 0 = the preset's jet bound; cache_dir "" = the
    # case's default cache ($FLOWCTL_CACHE or ~/.cache/flowctl)
    "flow": {"preset": "default", "q_max": 0.0, "cache_dir": "", "startup_max_time": 150.0},
    # executor / scheduler: see flowctl.executor ("local" or "dask"; "" = a local cluster
    # of `workers` processes); workers: processes for the independent loops and runs (1 =
    # one after another in this process). 2, one per core of a 2-core machine: the default
    # preset measured there from an empty run directory and case cache, 1915 s with 1
    # worker (the mixed loop, the open-loop loop and the CFD search one after another)
    "run": {"progress": True, "workers": 2, "executor": "local", "scheduler": ""},
    # seed: control from 30, drag metric over 30 < t < 45 (the transient). Episodes run to
    # 130 so that every CFD evaluation also gives the sustained drag over 80 < t < 130 (50
    # time units, ending 100 after the switch-on), the figure the study ranks by; the final
    # evaluation of each method's best controller runs to final_duration (sustained window
    # sustained_t0 < t < final_duration)
    "episode": {"duration": 130.0, "t_on": 30.0, "metric_t0": 30.0, "metric_t1": 45.0,
                "sustained_t0": 80.0, "sustained_t1": 130.0, "final_duration": 180.0},
    "random": {"amplitude_rel": 0.5, "hold": 1.0, "seed": 0},
    # sample_dt 0 = the control period; t_start: first sample of the ROM trajectories (20:
    # 55 time units, about the paper's eight shedding periods of its initial datasets)
    # t_end: last sample of the ROM trajectories (75: the paper's episode; 0 = the episode's
    # end); the ROM cost of the policy update covers t_start..t_end
    "rom": {"sample_dt": 0.18, "t_start": 20.0, "t_end": 75.0},
    # reg_rel: candidate relative ridge parameters of OpInf; the one with the smallest
    # multi-start rollout error over val_horizon (one shedding period ~ 6.8) is used
    "ss_rom": {"components": "u", "reg_rel": [1.0e-6, 1.0e-5, 1.0e-4, 1.0e-3, 1.0e-2],
               "val_horizon": 7.0, "val_stride": 2.0},
    # geometric sweep of |K| from k_min to k_max, both signs; margin: chosen / bound (seed
    # 80 / 85); over: the gain checked above the bound, over x bound (paper 85 / 80)
    # robust: the same design on ROMs of shifted (window_shifts, time units from t_start)
    # and trimmed (window_trims, before t_end) data windows; the gain is margin x the
    # smallest bound on the nominal opposition side (the spread is reported)
    "gain": {"n": 41, "k_min": 1.0e-3, "k_max": 1.0e3, "margin": 0.94, "over": 1.06,
             "tol": 0.0, "robust": True, "window_shifts": [0.0, 5.0, 10.0],
             "window_trims": [0.0, 5.0]},
    # epochs: the paper's M = 2000 of episode 0 lowered to 300 for a 2-core machine
    "node": {"hidden": [128, 128, 128], "activation": "relu", "k_rel": 3.0, "epochs": 300,
             "lr": 1.0e-4, "early_stop": 60, "stop_rel": 0.15, "seed": 0,
             # held-out early stopping: the last share 'validation' of each trajectory is
             # kept out of training and the fit stops after 'patience' epochs without a
             # better held-out loss (0 = the training-loss rule above)
             "validation": 0.0, "patience": 0},
    "policy": {"hidden": [128, 128], "activation": "tanh", "seed": 0, "last_layer_gain": 1.0},
    # rom_epochs: the paper's M = 500 of later episodes lowered to 100 (the loop starts from
    # the NODE trained on D0, so the first entry is a warm start too); policy_steps: the paper's.
    # rom_lr: 1e-3 (paper 1e-4 with 5x the epochs): at 1e-4, 100 epochs left the loss on each
    # new dataset ~20x that on D0 and the ROM over-optimistic about new policies;
    # policy_lr (the paper gives none): 3e-4, at 1e-3 Adam's first steps overshot and later
    # episodes redeployed the same policy. Measured on the default grid, open loop, 5
    # episodes, best drag reduction (rom_lr, policy_lr): 2.8 % (1e-4, 1e-3), 1.2 % (1e-4,
    # 3e-4), 1.3 % (3e-4, 3e-4), 3.1 % (1e-3, 1e-3), 3.2 % (1e-3, 3e-4), 0.8 % (1e-3, 1e-4);
    # details in the preset
    "adaptive": {"enabled": True, "modes": ["open_loop", "mixed"], "episodes": 5,
                 "open_loop_episodes": 2, "rom_epochs": [100, 100], "policy_steps": [150, 50],
                 "rom_lr": 1.0e-3, "policy_lr": 3.0e-4, "stop_rel": 0.15,
                 # windows W of the 15 % rule (epochs, steps; the paper names none); 0 = the
                 # loop's default, a fifth of the episode's budget (20 / 10 here, which
                 # stopped most updates after one window: best OL episode 1.1 % on the
                 # default grid against 2.8 % with 50 / 25, at rom_lr 1e-4, policy_lr 1e-3)
                 "rom_window": 50, "policy_window": 25, "max_datasets": 6,
                 "stabilized": False, "gamma_crit": 0.05, "lambda_rep": 1.0, "tau": 0.1,
                 "grid": 21, "seed": 0,
                 # held-out early stopping of the ROM update (0 = the 15 % rule) and an
                 # ensemble of NODEs whose disagreement penalises the policy (1 = one model);
                 # off: not yet shown to raise the drag reduction in CFD
                 "validation": 0.0, "patience": 0, "ensemble": 1, "disagreement_weight": 0.0,
                 # a trust region on each later policy update (flowctl.design.adaptive_loop
                 # proximal_weight; 0 = off, the paper's loop)
                 "proximal_weight": 0.0,
                 # the policy's cost on the ROM: "paper" int (up1^2 + up2^2) dt with up the
                 # velocity minus its uncontrolled mean; "fluctuation" the same about the
                 # window's own mean (flowctl.design.wake_cost centered=True), which does not
                 # charge a control for moving the mean wake. The paper's cost is not least
                 # at the drag's physical limit: on the default grid the steady symmetric
                 # flow has up = 0.313 at both sensors against the uncontrolled mean 0.71,
                 # a paper cost rate 2.1x the uncontrolled flow's (0.311 vs 0.145); the
                 # fluctuation cost is 0 there. Measured on the default grid (final
                 # evaluation 80-180, 5 episodes): open loop 6.86 % against 6.27 % with the
                 # paper's cost, mixed 6.74 % against 6.12 % (details in the preset).
                 # cost_t0: start of its window (0 = episode.t_on, the paper's)
                 "cost": "fluctuation", "cost_t0": 0.0,
                 # the flow's optimum along the gain ray of each loop's best law,
                 # Q = g pi(y): CFD runs of a golden-section search of g over gain_range
                 # (0 = off); g = 1 is the loop's own deployment and competes. The ROM's
                 # cost over the paper's horizon is flat in g where the sustained drag is
                 # not: on the default grid the open-loop loop's best law scaled by 1, 1.25,
                 # 1.5, 1.75 gives 6.86, 7.17, 7.34, 4.86 % sustained (80-180), its CFD
                 # wake cost over 30-75 0.328, 0.316, 0.342, 0.440 of the uncontrolled one
                 # and the ROM's 0.432, 0.428, 0.476, 0.563, but over 80-130 0.139, 0.110,
                 # 0.106, 0.219: the amplitude that holds the shedding down longest is
                 # invisible on the horizon the ROM can predict
                 "gain_search": 3, "gain_range": [0.5, 2.0]},
    "pod": {"enabled": True, "r_a": 6, "r_c": 20,
            "reg_rel": [1.0e-6, 1.0e-5, 1.0e-4, 1.0e-3, 1.0e-2], "adaptive": False,
            "modes": ["open_loop", "mixed"], "stabilized": False},
    # the CFD-side reference (no ROM): the opposition gain a = K (u1 - u2) by a bounded
    # scalar search over 0 < |K| < k_max (sign of the ROM's opposition gain), then the linear
    # law a = k1 y1 + k2 y2 by Nelder-Mead from (K, 0); n_gain / n_linear CFD evaluations
    # of the sustained drag, each from the switch-on state
    "reference": {"enabled": True, "k_max": 0.5, "n_gain": 5, "n_linear": 5},
    "pressure": {"enabled": False, "modes": ["open_loop", "mixed"], "hidden": [64, 64],
                 "epochs": 2000, "lr": 1.0e-3, "seed": 0, "holdout": 0.25},
    "architectures": {"enabled": False, "epochs": 300, "lr": 1.0e-3, "window": 10,
                      "lstm_hidden": 128, "lstm_layers": 2, "d_model": 128, "layers": 2,
                      "ff": 256, "heads": 4, "seed": 0},
    # episodes: the paper ran 100+ per algorithm; 10 here (about 3 min of CFD each); off by
    # default to keep the default study near 30 minutes, on in the 'full' and 'quick' presets
    "drl": {"enabled": False, "algorithms": ["td3", "sac"], "episodes": 10,
            "reward": "performance", "episode_duration": 45.0, "seed": 0},
}

RANGES: dict[str, tuple[float | None, float | None]] = {
    "run.workers": (1, 64),
    "flow.q_max": (0.0, 10.0), "flow.startup_max_time": (1.0, None),
    "episode.duration": (1e-6, None), "episode.t_on": (0.0, None),
    "episode.metric_t0": (0.0, None), "episode.metric_t1": (0.0, None),
    "episode.sustained_t0": (0.0, None), "episode.sustained_t1": (0.0, None),
    "episode.final_duration": (1e-6, None), "rom.t_end": (0.0, None),
    "reference.k_max": (1e-9, None), "reference.n_gain": (1, 1000),
    "reference.n_linear": (0, 1000),
    "random.amplitude_rel": (0.0, 10.0), "random.hold": (1e-6, None), "random.seed": (0, None),
    "rom.sample_dt": (0.0, None), "rom.t_start": (0.0, None),
    "ss_rom.reg_rel": (0.0, 1.0), "ss_rom.val_horizon": (1e-6, None),
    "ss_rom.val_stride": (1e-6, None),
    "gain.n": (3, 10001), "gain.k_min": (1e-12, None), "gain.k_max": (1e-12, None),
    "gain.margin": (1e-3, 1.0), "gain.over": (1.0, 100.0), "gain.tol": (0.0, None),
    "gain.window_shifts": (0.0, None), "gain.window_trims": (0.0, None),
    "node.hidden": (1, 4096), "node.k_rel": (1e-6, 1e6), "node.epochs": (1, 10**6),
    "node.lr": (1e-12, 1.0), "node.early_stop": (1, 10**6), "node.stop_rel": (1e-9, 1.0),
    "node.seed": (0, None), "node.validation": (0.0, 0.5), "node.patience": (0, 10**6),
    "policy.hidden": (1, 4096), "policy.seed": (0, None), "policy.last_layer_gain": (0.0, 1e3),
    "adaptive.episodes": (1, 1000), "adaptive.open_loop_episodes": (0, 1000),
    "adaptive.rom_epochs": (1, 10**6), "adaptive.policy_steps": (1, 10**6),
    "adaptive.rom_lr": (1e-12, 1.0), "adaptive.policy_lr": (1e-12, 1.0),
    "adaptive.stop_rel": (1e-9, 1.0), "adaptive.max_datasets": (2, 1000),
    "adaptive.rom_window": (0, 10**6), "adaptive.policy_window": (0, 10**6),
    "adaptive.gamma_crit": (-1.0, 1.0), "adaptive.lambda_rep": (0.0, None),
    "adaptive.tau": (1e-12, None), "adaptive.grid": (2, 1001), "adaptive.seed": (0, None),
    "adaptive.validation": (0.0, 0.5), "adaptive.patience": (0, 10**6),
    "adaptive.ensemble": (1, 10), "adaptive.disagreement_weight": (0.0, None),
    "adaptive.proximal_weight": (0.0, None),
    "adaptive.cost_t0": (0.0, None),
    "pod.r_a": (1, 500), "pod.r_c": (1, 500), "pod.reg_rel": (0.0, 1.0),
    "pressure.hidden": (1, 4096), "pressure.epochs": (1, 10**6), "pressure.lr": (1e-12, 1.0),
    "pressure.seed": (0, None), "pressure.holdout": (0.05, 0.5),
    "architectures.epochs": (1, 10**6), "architectures.lr": (1e-12, 1.0),
    "architectures.window": (1, 1000), "architectures.lstm_hidden": (1, 4096),
    "architectures.lstm_layers": (1, 16), "architectures.d_model": (1, 4096),
    "architectures.layers": (1, 16), "architectures.ff": (1, 16384),
    "architectures.heads": (1, 64), "architectures.seed": (0, None),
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
    if not ep["t_on"] <= ep["sustained_t0"] < ep["sustained_t1"] <= ep["duration"] \
            <= ep["final_duration"]:
        raise ValueError("config keys 'episode.sustained_t0'/'episode.sustained_t1'/"
                         "'episode.final_duration' must satisfy t_on <= sustained_t0 < "
                         "sustained_t1 <= duration <= final_duration")
    t_end = cfg["rom"]["t_end"]
    if t_end != 0.0 and not ep["t_on"] < t_end <= ep["duration"]:
        raise ValueError("config key 'rom.t_end' must be 0 or lie in (t_on, duration]")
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
    t_e = cfg["rom"]["t_end"] or ep["duration"]
    for key in ("window_shifts", "window_trims"):
        if not cfg["gain"][key]:
            raise ValueError(f"config key 'gain.{key}' must not be empty")
    if t_e - max(cfg["gain"]["window_trims"]) - cfg["rom"]["t_start"] \
            - max(cfg["gain"]["window_shifts"]) <= cfg["ss_rom"]["val_horizon"]:
        raise ValueError("config keys 'gain.window_shifts'/'gain.window_trims' leave data "
                         "windows no longer than ss_rom.val_horizon")
    ad = cfg["adaptive"]
    for name in ("adaptive.modes", "pod.modes", "pressure.modes"):
        sec, key = name.split(".")
        bad = [m for m in cfg[sec][key] if m not in MODES]
        if bad or not cfg[sec][key]:
            raise ValueError(f"config key {name!r} must be a non-empty list of {MODES}, "
                             f"got {cfg[sec][key]!r}")
    if ad["cost_t0"] and not ep["t_on"] <= ad["cost_t0"] < (cfg["rom"]["t_end"]
                                                             or ep["duration"]):
        raise ValueError("config key 'adaptive.cost_t0' must be 0 (episode.t_on) or lie in "
                         "[episode.t_on, rom.t_end)")
    if ad["cost"] not in ("paper", "fluctuation"):
        raise ValueError("config key 'adaptive.cost' must be 'paper' or 'fluctuation', got "
                         f"{ad['cost']!r}")
    if isinstance(ad["gain_search"], bool) or not isinstance(ad["gain_search"], int) \
            or ad["gain_search"] < 0:
        raise ValueError("config key 'adaptive.gain_search' must be an integer >= 0, got "
                         f"{ad['gain_search']!r}")
    gr = ad["gain_range"]
    if not (isinstance(gr, (list, tuple)) and len(gr) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in gr)
            and 0.0 < gr[0] < gr[1] < float("inf")):
        raise ValueError("config key 'adaptive.gain_range' must be [lo, hi] with "
                         f"0 < lo < hi, got {gr!r}")
    if ad["disagreement_weight"] > 0 and ad["ensemble"] < 2:
        raise ValueError("config key 'adaptive.disagreement_weight' > 0 needs "
                         "'adaptive.ensemble' >= 2")
    for sec in ("node", "adaptive"):
        if (cfg[sec]["validation"] > 0) != (cfg[sec]["patience"] > 0):
            raise ValueError(f"config keys '{sec}.validation' and '{sec}.patience' go "
                             "together: both 0 or both positive")
    for key in ("rom_epochs", "policy_steps"):
        if len(ad[key]) != 2:
            raise ValueError(f"config key 'adaptive.{key}' must be [first, later]")
    if cfg["pressure"]["enabled"] and not ad["enabled"]:
        raise ValueError("config key 'pressure.enabled' needs 'adaptive.enabled': the "
                         "wall-pressure loops are adaptive loops on the SS-ROM")
    arch = cfg["architectures"]
    if arch["d_model"] % arch["heads"]:
        raise ValueError("config key 'architectures.heads' must divide architectures.d_model")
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


def pipeline(ctx: StudyContext) -> CylinderResults:
    """:func:`flowctl.cases.cylinder.study_pipeline.pipeline` with one torch thread.

    Parameters
    ----------
    ctx : StudyContext
        Configuration, the validated case, run directory and step runner.

    Returns
    -------
    CylinderResults
    """
    import torch

    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)   # small dense ops: threads cost more than they give here
    try:
        return sp.pipeline(ctx)
    finally:
        torch.set_num_threads(n_threads)


#: The cylinder study on the study framework (:mod:`flowctl.cases._study`); each step is
#: keyed by the configuration sections it depends on (study_flow.section_key)
SPEC = StudySpec("cylinder", load_study_config, pipeline, write_outputs,
                 units="CFD time units", restore_nonfinite=True)

#: its public entry points (``flowctl study NAME`` calls ``main``)
run_study, main = entry_points(SPEC, __name__)
