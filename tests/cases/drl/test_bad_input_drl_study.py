"""Bad-input tables of the drl study's modules (flowctl.cases.drl.*): one table per module,
every public name has rows (or is data). NaN thresholds, non-cumulative or non-finite CFD
units, an empty set of runs, an exploration noise that grows or is NaN, an unknown algorithm
and a chunking that cannot split the episodes are refused naming the argument; before, most
went through silently (a NaN threshold read as "never reached", a NaN sigma drew NaN noise)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from flowctl.cases.drl import agents as A
from flowctl.cases.drl import config as C
from flowctl.cases.drl import efficiency as E
from flowctl.cases.drl import pipeline as P
from flowctl.cases.drl import tasks as T
from tests.bad_input import check, table, uncovered

NAN = float("nan")
#: a cylinder run with one adaptive loop (the shape cylinder_methods returns)
_CYL = {"methods": {"ss-rom_open_loop": {"kind": "adaptive", "units": [1.0], "best": [0.01]}},
        "adaptive_best": 0.01}


class _Env(gym.Env):
    """One step of nothing: obs (1,), action (1,) in [-1, 1]."""

    observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)


CURVE = {"units": [1.0, 2.0], "best": [0.01, 0.02]}

EFFICIENCY = [
    ("best_so_far", lambda: E.best_so_far(["a"]), ValueError, "a"),
    ("units_to_reach", lambda: E.units_to_reach([1.0, 2.0], [0.1, 0.2], NAN), ValueError,
     "threshold"),
    ("units_to_reach", lambda: E.units_to_reach([1.0, 2.0], [0.1, 0.2], "0.1"), TypeError,
     "threshold"),
    ("units_to_reach", lambda: E.units_to_reach([NAN, 2.0], [0.1, 0.2], 0.05), ValueError,
     "units"),
    ("units_to_reach", lambda: E.units_to_reach([3.0, 2.0], [0.1, 0.2], 0.05), ValueError,
     "cumulative"),
    ("units_to_reach", lambda: E.units_to_reach([1.0], [0.1, 0.2], 0.05), ValueError,
     "same length"),
    ("run_curve", lambda: E.run_curve([{"cfd_units": NAN, "eval": {"drag_reduction": 0.1}}]),
     ValueError, r"chunks\[0\]\['cfd_units'\]"),
    ("run_curve", lambda: E.run_curve([{"cfd_units": 5.0, "eval": {"drag_reduction": 0.1}},
                                       {"cfd_units": -5.0, "eval": {"drag_reduction": 0.1}}]),
     ValueError, r"chunks\[1\]\['cfd_units'\]"),
    ("group_curves", lambda: E.group_curves([], [0.01]), ValueError, "curves"),
    ("group_curves", lambda: E.group_curves([CURVE], [0.01, NAN]), ValueError,
     r"thresholds\[1\]"),
    ("cylinder_methods", lambda: E.cylinder_methods("no/such/run"), ValueError, "run_dir"),
    ("efficiency_table", lambda: E.efficiency_table({}, None, [NAN]), ValueError,
     r"thresholds\[0\]"),
    ("efficiency_table", lambda: E.efficiency_table({}, None, [0.02], NAN), ValueError,
     "best_drl"),
    ("best_drl", lambda: E.best_drl([1, 2]), TypeError, "groups"),
    ("best_drl", lambda: E.best_drl({"SAC": {"median": []}}), ValueError, "groups"),
    ("efficiency_ratio", lambda: E.efficiency_ratio([], _CYL, ["SAC", 0.1]), TypeError,
     "drl_best"),
    ("efficiency_ratio", lambda: E.efficiency_ratio([], _CYL, ("SAC", NAN)), ValueError,
     r"drl_best\[1\]"),
    ("efficiency_ratio", lambda: E.efficiency_ratio([], _CYL, ("SAC", 0.1)), ValueError,
     "rows"),
]

TASKS = [
    ("make_case", lambda: T.make_case({"Re": NAN, "cv_box": [0, 1, 0, 1]}), ValueError, "Re"),
    ("make_case", lambda: T.make_case({"Re": "100", "cv_box": [0, 1, 0, 1]}), TypeError, "Re"),
    ("make_env", lambda: T.make_env(T.make_case({"cv_box": [-1.5, 2.5, -1.5, 1.5]}), "bogus",
                                    10.0), ValueError, "reward"),
    ("make_env", lambda: T.make_env(T.make_case({"cv_box": [-1.5, 2.5, -1.5, 1.5]}),
                                    "performance", NAN), ValueError, "episode_duration"),
    ("run_policy", lambda: T.run_policy(T.make_case({"cv_box": [-1.5, 2.5, -1.5, 1.5]}),
                                        "performance", -1.0), ValueError, "episode_duration"),
    ("sustained_ratio", lambda: T.sustained_ratio([1.0, 2.0], [1.4, 1.5], NAN), ValueError,
     "t0"),
    ("sustained_ratio", lambda: T.sustained_ratio([1.0, 2.0], [1.4, 1.5], "0"), TypeError,
     "t0"),
    ("sustained_ratio", lambda: T.sustained_ratio([1.0, 2.0, 3.0], [1.4, 1.5], 0.0),
     ValueError, "same"),
    ("reference_task", lambda: T.reference_task({}), ValueError, "job"),
    ("chunk_task", lambda: T.chunk_task({}), ValueError, "job"),
]

AGENTS = [
    ("DecayingNormalNoise", lambda: A.DecayingNormalNoise(NAN, 0.9, 1), ValueError, "sigma"),
    ("DecayingNormalNoise", lambda: A.DecayingNormalNoise(-0.1, 0.9, 1), ValueError, "sigma"),
    ("DecayingNormalNoise", lambda: A.DecayingNormalNoise(0.1, 1.5, 1), ValueError, "decay"),
    ("DecayingNormalNoise", lambda: A.DecayingNormalNoise(0.1, 0.0, 1), ValueError, "decay"),
    ("DecayingNormalNoise", lambda: A.DecayingNormalNoise(0.1, 0.9, 0), ValueError, "dim"),
    ("DecayingNormalNoise", lambda: A.DecayingNormalNoise("x", 0.9, 1), TypeError, "sigma"),
    ("ours_kwargs", lambda: A.ours_kwargs("ppo", {}), ValueError, "algo"),
    ("sb3_kwargs", lambda: A.sb3_kwargs("ppo", {}), ValueError, "algo"),
    ("policy_hash", lambda: A.policy_hash("x"), TypeError, "module"),
    ("CFDClock", lambda: A.CFDClock("x", 0.1), TypeError, "env"),
    ("EpisodeSeeds", lambda: A.EpisodeSeeds("x", 0), TypeError, "env"),
    ("CFDClock", lambda: A.CFDClock(_Env(), NAN), ValueError, "time_per_step"),
    ("train_chunk", lambda: A.train_chunk(_Env(), implementation="x", algo="td3", hp={},
                                          seed=0, start=0, stop=1, ckpt_in="", ckpt_out="c",
                                          time_per_step=0.1, steps_per_episode=1),
     ValueError, "implementation"),
    ("train_chunk", lambda: A.train_chunk(_Env(), implementation="flowctl", algo="ppo", hp={},
                                          seed=0, start=0, stop=1, ckpt_in="", ckpt_out="c",
                                          time_per_step=0.1, steps_per_episode=1),
     ValueError, "algo"),
    ("train_linear", lambda: A.train_linear(_Env(), implementation="flowctl", algo="td3",
                                            hp={}, seed=0, episodes=0, steps_per_episode=1,
                                            store="s"),
     ValueError, "episodes"),
]

PIPELINE = [
    ("chunk_stops", lambda: P.chunk_stops(10, 0), ValueError, "chunk"),
    ("chunk_stops", lambda: P.chunk_stops(-1, 5), ValueError, "episodes"),
    ("chunk_stops", lambda: P.chunk_stops(10.5, 5), TypeError, "episodes"),
    ("chunk_stops", lambda: P.chunk_stops("10", 5), TypeError, "episodes"),
    ("run_key", lambda: P.run_key({}), ValueError, "cfg"),
]

CONFIG = [
    ("load_study_config", lambda: C.load_study_config({"training": {"episodes": NAN}}),
     ValueError, "training.episodes"),
    ("load_study_config", lambda: C.load_study_config({"td3": {"lr": "0.001"}}), ValueError,
     "td3.lr"),
    ("load_study_config", lambda: C.load_study_config({"evaluation": {"t0": NAN}}),
     ValueError, "evaluation.t0"),
    ("run_names", lambda: C.run_names({}), ValueError, "cfg"),
]

TABLES = {"flowctl.cases.drl.config": CONFIG, "flowctl.cases.drl.efficiency": EFFICIENCY,
          "flowctl.cases.drl.tasks": TASKS, "flowctl.cases.drl.agents": AGENTS,
          "flowctl.cases.drl.pipeline": PIPELINE}
#: public names that take no input of their own (data, result types, entry points tested
#: with the command line in tests/test_cli.py and tests/cases/drl/test_drl_study.py)
EXEMPT = {"flowctl.cases.drl.config": {"DEFAULTS", "RANGES", "ALGORITHMS", "IMPLEMENTATIONS",
                                       "REWARDS"},
          "flowctl.cases.drl.efficiency": {"NOT_REACHED"},
          "flowctl.cases.drl.agents": {"ChunkResult"},
          "flowctl.cases.drl.pipeline": {"run_study", "main", "pipeline", "write_report",
                                         "DRLResults", "SPEC", "SELECTION_KEYS"}}


@pytest.mark.parametrize(("call", "exc", "match"), table(CONFIG))
def test_config(call, exc, match):
    check(call, exc, match)


@pytest.mark.parametrize(("call", "exc", "match"), table(EFFICIENCY))
def test_efficiency(call, exc, match):
    check(call, exc, match)


@pytest.mark.parametrize(("call", "exc", "match"), table(TASKS))
def test_tasks(call, exc, match):
    check(call, exc, match)


@pytest.mark.parametrize(("call", "exc", "match"), table(AGENTS))
def test_agents(call, exc, match):
    check(call, exc, match)


@pytest.mark.parametrize(("call", "exc", "match"), table(PIPELINE))
def test_pipeline(call, exc, match):
    check(call, exc, match)


@pytest.mark.parametrize("module", sorted(TABLES))
def test_every_public_name_has_rows(module):
    assert not uncovered(module, TABLES[module], EXEMPT.get(module, ()))
