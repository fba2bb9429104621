"""CFD-units bookkeeping of the DRL study: the env clock, the curves and the table."""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from flowctl.cases.drl.agents import CFDClock, EpisodeSeeds
from flowctl.cases.drl.efficiency import (
    NOT_REACHED,
    best_drl,
    best_so_far,
    cylinder_methods,
    efficiency_ratio,
    efficiency_table,
    group_curves,
    run_curve,
    units_to_reach,
)
from flowctl.design.drl.common import episode_seed


class _Clocked(gym.Env):
    """Each reset reports a lead-in of ``seed % 3`` units; steps do nothing."""

    observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self) -> None:
        self.seeds: list[int | None] = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.seeds.append(seed)
        return np.zeros(1, np.float32), {"lead_in": float(seed % 3) if seed is not None else 0.0}

    def step(self, action):
        return np.zeros(1, np.float32), 0.0, False, False, {}


def test_clock_counts_lead_in_and_control_periods():
    inner = _Clocked()
    env = CFDClock(EpisodeSeeds(inner, seed=7, first_episode=3), time_per_step=0.09)
    expected = 0.0
    for k in range(3):
        env.reset(seed=123)          # ignored: the episode index fixes the seed
        for _ in range(500):
            env.step(np.zeros(1, np.float32))
        expected += episode_seed(7, 3 + k) % 3 + 500 * 0.09
    assert inner.seeds == [episode_seed(7, k) for k in (3, 4, 5)]
    assert env.steps == 1500
    assert env.units == pytest.approx(expected, rel=1e-12)


def test_best_so_far_skips_nan_and_units_to_reach():
    best = best_so_far([math.nan, 0.01, math.nan, 0.005, 0.03, 0.02])
    assert np.isnan(best[0])
    assert best[1:].tolist() == [0.01, 0.01, 0.01, 0.03, 0.03]
    units = [45.0, 90.0, 135.0, 180.0, 225.0, 270.0]
    assert units_to_reach(units, best, 0.02) == 225.0
    assert units_to_reach(units, best, 0.01) == 90.0
    assert units_to_reach(units, best, 0.04) is None
    with pytest.raises(ValueError, match="same length"):
        units_to_reach(units[:2], best, 0.02)


def test_run_curve_sums_training_units_only():
    chunks = [{"cfd_units": 450.0, "eval_units": 100.0, "eval": {"drag_reduction": 0.01}},
              {"cfd_units": 450.0, "eval_units": 0.0, "eval": {"drag_reduction": "nan"}},
              {"cfd_units": 449.1, "eval_units": 100.0, "eval": {"drag_reduction": 0.025}}]
    c = run_curve(chunks)
    assert c["units"] == [450.0, 900.0, 1349.1]
    assert c["best"] == [0.01, 0.01, 0.025]


def test_group_median_counts_not_reached_as_late():
    curves = [{"units": [10.0, 20.0, 30.0], "best": [0.0, 0.03, 0.05]},
              {"units": [10.0, 20.0, 30.0], "best": [0.01, 0.01, 0.02]},
              {"units": [10.0, 20.0, 30.0], "best": [0.05, 0.05, 0.05]}]
    g = group_curves(curves, [0.02, 0.04])
    assert g["reach"]["0.02"] == [20.0, 30.0, 10.0]
    assert g["reach_median"]["0.02"] == 20.0
    assert g["reach"]["0.04"] == [30.0, None, 10.0]
    assert g["reach_median"]["0.04"] == 30.0      # two of three seeds reach it
    g2 = group_curves(curves[1:2] + curves[1:2] + curves[2:], [0.04])
    assert g2["reach_median"]["0.04"] is None     # one of three
    assert g["median"] == [0.01, 0.03, 0.05]
    assert g["final_best"] == [0.05, 0.02, 0.05]


def _cylinder_run(tmp_path):
    metrics = {"grid": "tiny",
               "adaptive": {"ss-rom_open_loop": {"metrics": [0.99, 0.96, 0.97]}},
               "methods": {"ss-rom_open_loop": {"design_cfd_time_units": 150.0,
                                                "best_sustained_drag_reduction": 0.035},
                           "linear law (CFD search)": {"design_cfd_time_units": 330.0,
                                                       "best_sustained_drag_reduction": 0.03}}}
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    (tmp_path / "config.json").write_text(json.dumps({"config": {"episode": {"duration": 30.0}}}))
    return tmp_path


def test_cylinder_methods_and_table(tmp_path):
    cyl = cylinder_methods(_cylinder_run(tmp_path))
    loop = cyl["methods"]["ss-rom_open_loop"]
    # start-up runs: 150 - 3 episodes x 30 = 60 units, then one episode each
    assert loop["units"] == [90.0, 120.0, 150.0]
    assert loop["best"] == pytest.approx([0.01, 0.04, 0.04])
    assert cyl["adaptive_best"] == pytest.approx(0.04)
    assert cyl["methods"]["linear law (CFD search)"]["units"] == [330.0]
    drl = {"units": [450.0, 900.0], "best": [0.01, 0.045]}
    groups = {"SAC (ours), reward sensors": group_curves([drl], [0.02, 0.04, 0.04])}
    rows = {r["method"]: r for r in efficiency_table(groups, cyl, [0.02, 0.04])}
    assert rows["SAC (ours), reward sensors"]["cfd_units_to_2pct"] == 900.0
    assert rows["SAC (ours), reward sensors"]["cfd_units_to_adaptive_best"] == 900.0
    assert rows["ss-rom_open_loop"]["cfd_units_to_2pct"] == 120.0
    assert rows["ss-rom_open_loop"]["cfd_units_to_4pct"] == 120.0
    assert rows["linear law (CFD search)"]["cfd_units_to_2pct"] == 330.0
    assert rows["linear law (CFD search)"]["cfd_units_to_4pct"] == NOT_REACHED


def test_best_drl_result_and_the_adaptive_loops_ratio(tmp_path):
    # two DRL methods; the better one's seeds reach their median best (0.03) at 900 and 1350
    # units (median 1350: the third seed never does); the loop reaches 0.03 at 120 units
    cyl = cylinder_methods(_cylinder_run(tmp_path))
    u = [450.0, 900.0, 1350.0]
    td3 = [{"units": u, "best": [0.0, 0.01, 0.01]}]
    sac = [{"units": u, "best": [0.01, 0.03, 0.03]}, {"units": u, "best": [0.0, 0.02, 0.04]},
           {"units": u, "best": [0.0, 0.01, 0.02]}]
    groups = {"TD3 (ours)": group_curves(td3, [0.02]), "SAC (ours)": group_curves(sac, [0.02])}
    top = best_drl(groups)
    assert top == ("SAC (ours)", pytest.approx(0.03))
    groups = {"TD3 (ours)": group_curves(td3, [0.02, top[1]]),
              "SAC (ours)": group_curves(sac, [0.02, top[1]])}
    rows = efficiency_table(groups, cyl, [0.02], top[1])
    by = {r["method"]: r for r in rows}
    assert by["SAC (ours)"]["cfd_units_to_best_drl"] == 1350.0
    assert by["TD3 (ours)"]["cfd_units_to_best_drl"] == NOT_REACHED
    assert by["ss-rom_open_loop"]["cfd_units_to_best_drl"] == 120.0
    assert by["linear law (CFD search)"]["cfd_units_to_best_drl"] == 330.0
    r = efficiency_ratio(rows, cyl, top)
    assert r["adaptive_method"] == "ss-rom_open_loop" and r["adaptive_cfd_units"] == 120.0
    assert r["drl_cfd_units"] == 1350.0 and r["ratio"] == pytest.approx(1350.0 / 120.0)
    # a DRL result the loop never reaches: no ratio; no cylinder run: nothing to compare
    high = ("SAC (ours)", 0.05)
    rows = efficiency_table({"SAC (ours)": group_curves(sac, [0.05])}, cyl, [0.02], 0.05)
    r = efficiency_ratio(rows, cyl, high)
    assert r["ratio"] is None and r["adaptive_method"] is None
    assert efficiency_ratio(rows, None, high) is None
    assert best_drl({}) is None


def test_cylinder_methods_on_a_real_cylinder_run(cylinder_quick_run):
    # the structure a finished cylinder study writes (its quick preset): every adaptive loop
    # and every CFD-side search is found under the names the study gives them, with its
    # design CFD time units, and the table answers 2 %, 4 % and the adaptive best for each
    run, metrics, cfg = cylinder_quick_run
    cyl = cylinder_methods(run)
    dur = cfg["episode"]["duration"]
    assert cyl["grid"] == metrics["grid"] and cyl["episode_duration"] == dur
    adaptive = {k for k, v in cyl["methods"].items() if v["kind"] == "adaptive"}
    searches = {k for k, v in cyl["methods"].items() if v["kind"] == "cfd_search"}
    assert adaptive == set(metrics["adaptive"]) and adaptive
    assert searches == {k for k in metrics["methods"] if "CFD search" in k} and searches
    for name in adaptive:
        loop, src = cyl["methods"][name], metrics["adaptive"][name]
        # one point per deployed episode; the last one is the loop's whole design budget,
        # the first one includes the shared start-up runs
        assert len(loop["units"]) == len(src["metrics"]) == src["deployments_run"]
        assert loop["units"][-1] == pytest.approx(
            metrics["methods"][name]["design_cfd_time_units"], rel=1e-12)
        assert np.diff(loop["units"]) == pytest.approx([dur] * (len(loop["units"]) - 1))
        assert loop["units"][0] > dur
        # the cylinder study's own best of the loop, reached at its best episode
        assert max(loop["best"]) == pytest.approx(src["best_drag_reduction"], rel=1e-12)
        assert loop["best"][src["best_index"]] == pytest.approx(src["best_drag_reduction"],
                                                                rel=1e-12)
    best_loop = max(adaptive, key=lambda k: metrics["adaptive"][k]["best_drag_reduction"])
    assert cyl["adaptive_best"] == metrics["adaptive"][best_loop]["best_drag_reduction"]
    rows = {r["method"]: r for r in efficiency_table({}, cyl, [0.02, 0.04])}
    assert set(rows) == adaptive | searches
    cols = ("cfd_units_to_2pct", "cfd_units_to_4pct", "cfd_units_to_adaptive_best")
    for row in rows.values():
        assert all(c in row for c in cols)
        for c in cols:
            assert row[c] == NOT_REACHED or row[c] > 0
    src = metrics["adaptive"][best_loop]
    assert rows[best_loop]["cfd_units_to_adaptive_best"] == pytest.approx(
        cyl["methods"][best_loop]["units"][src["best_index"]], rel=1e-12)
    for name in searches:
        dr = metrics["methods"][name]["best_sustained_drag_reduction"]
        units = metrics["methods"][name]["design_cfd_time_units"]
        for col, th in zip(cols, (0.02, 0.04, cyl["adaptive_best"])):
            assert rows[name][col] == (units if dr >= th else NOT_REACHED)
