"""The cylinder study (`flowctl study cylinder`): config checks, building blocks, quick preset."""

import json
import math
import sys

import numpy as np
import pytest
import torch

from flowctl.cases.cylinder import study
from flowctl.cases.cylinder import study_flow as sf
from flowctl.cases.cylinder import study_rom as sr

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


# ----------------------------------------------------------------------------- configuration
@pytest.mark.parametrize("source, key", [
    ({"bogus": 1}, "bogus"),
    ({"node": {"epochz": 3}}, "node.epochz"),
    ({"node": {"epochs": 0}}, "node.epochs"),
    ({"episode": {"t_on": 140.0}}, "episode.t_on"),                # after the end
    ({"episode": {"sustained_t0": 20.0}}, "episode.sustained_t0"),  # before the control
    ({"episode": {"final_duration": 100.0}}, "episode.final_duration"),  # < duration
    ({"rom": {"t_end": 20.0}}, "rom.t_end"),                       # before the control
    ({"reference": {"n_gain": 0}}, "reference.n_gain"),
    ({"episode": {"metric_t0": 10.0}}, "episode.metric_t0"),       # before the control
    ({"rom": {"sample_dt": 0.1}}, "rom.sample_dt"),                # not k x 0.09
    ({"adaptive": {"modes": ["sideways"]}}, "adaptive.modes"),
    ({"adaptive": {"rom_epochs": [10]}}, "adaptive.rom_epochs"),
    ({"flow": {"preset": "huge"}}, "preset"),
    ({"drl": {"algorithms": ["ppo"]}}, "drl.algorithms"),
    ({"gain": {"margin": 1.5}}, "gain.margin"),
    ({"adaptive": {"disagreement_weight": 1.0}}, "adaptive.disagreement_weight"),  # 1 model
    ({"adaptive": {"ensemble": 11}}, "adaptive.ensemble"),
    ({"adaptive": {"proximal_weight": -0.5}}, "adaptive.proximal_weight"),
    ({"adaptive": {"cost": "drag"}}, "adaptive.cost"),
    ({"adaptive": {"cost_t0": 10.0}}, "adaptive.cost_t0"),          # before the control
    ({"adaptive": {"gain_search": -1}}, "adaptive.gain_search"),
    ({"adaptive": {"gain_search": 2.5}}, "adaptive.gain_search"),
    ({"adaptive": {"gain_range": [2.0, 0.5]}}, "adaptive.gain_range"),
    ({"adaptive": {"gain_range": [0.0, 2.0]}}, "adaptive.gain_range"),
    ({"adaptive": {"gain_range": [0.5, float("nan")]}}, "adaptive.gain_range"),
    ({"node": {"validation": 0.2}}, "node.validation"),              # without patience
    ({"pressure": {"enabled": True}, "adaptive": {"enabled": False}}, "pressure.enabled"),
    ({"pressure": {"modes": ["sideways"]}}, "pressure.modes"),
    ({"pressure": {"holdout": 0.9}}, "pressure.holdout"),
    ({"architectures": {"d_model": 10, "heads": 4}}, "architectures.heads"),
    ({"pod": {"stabilized": "yes"}}, "pod.stabilized"),
    ({"adaptive": {"patience": 5}}, "adaptive.validation"),          # without a split
    ({"node": {"validation": float("nan"), "patience": 3}}, "node.validation"),
])
def test_bad_config_rejected_before_any_run(tmp_path, monkeypatch, source, key):
    calls = []
    monkeypatch.setattr(sf, "run_episode", lambda *a, **k: calls.append(a))
    out = tmp_path / "run"
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        study.run_study(source, out)
    assert not out.exists() and calls == []


def test_main_returns_2_on_bad_config(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[node]\nepochs = -3\n")
    assert study.main(str(bad), str(tmp_path / "run")) == 2
    assert "node.epochs" in capsys.readouterr().err
    from flowctl.cli import main as cli_main

    assert cli_main(["study", "cylinder", "--config", str(bad), "--out",
                     str(tmp_path / "run")]) == 2
    assert not (tmp_path / "run").exists()


def test_presets_load_and_default_preset_equals_defaults():
    cfg_q, origin, case = study.load_study_config("quick")
    assert origin == "preset:quick" and case.Re == 100.0
    assert cfg_q["flow"]["preset"] == "tiny"
    cfg_d, _, case_d = study.load_study_config("default")
    cfg_0, _, _ = study.load_study_config(None)
    # the shipped default preset only restates the defaults (like the Blasius study)
    assert cfg_d == cfg_0
    # control from 30 and the paper's drag window 30 < t < 45; the sustained window is 50
    # time units long and ends 100 after the switch-on; the ROMs see the paper's 75 units
    ep = cfg_d["episode"]
    assert (ep["duration"], ep["t_on"]) == (130.0, 30.0)
    assert (ep["metric_t0"], ep["metric_t1"]) == (30.0, 45.0)
    assert ep["sustained_t1"] - ep["sustained_t0"] >= 50.0
    assert ep["sustained_t1"] - ep["t_on"] >= 100.0
    assert ep["final_duration"] - ep["sustained_t0"] >= 100.0
    assert cfg_d["rom"]["t_end"] == 75.0
    assert case_d.h_body == 0.05 and case_d.dt == 0.009


def test_tiny_preset_is_the_default_on_the_drl_studys_grid_and_window():
    from flowctl.cases.drl.config import load_study_config as drl_config

    cfg_t, _, case_t = study.load_study_config("tiny")
    cfg_d, _, _ = study.load_study_config("default")
    changed = {(t, k) for t in cfg_d for k in cfg_d[t] if cfg_t[t][k] != cfg_d[t][k]}
    # the grid, and the ROM sampling that must be a multiple of its control period
    assert changed == {("flow", "preset"), ("rom", "sample_dt")}
    assert cfg_t["rom"]["sample_dt"] == 2 * case_t.control_period
    drl, _, drl_case = drl_config("default")
    assert drl["flow"]["preset"] == cfg_t["flow"]["preset"] == "tiny"
    # the adaptive episodes' sustained window is the DRL evaluations' window after switch-on
    ep = cfg_t["episode"]
    assert (ep["sustained_t0"] - ep["t_on"], ep["sustained_t1"] - ep["t_on"]) == (
        drl["evaluation"]["t0"], drl["evaluation"]["duration"])


# ----------------------------------------------------------------------------- building blocks
def test_ss_layout_sensors_on_and_off_the_grid():
    from flowctl.cases.cylinder.geometry import (
        CONTROL_SENSORS,
        PERFORMANCE_SENSORS,
        sensor_grid_47,
    )

    lay = sr.ss_layout("u")
    pts = sensor_grid_47()
    # up1, up2 at (2.5, -+0.75) are grid points (last column, first/last row)
    np.testing.assert_allclose(pts[lay["i_up"]], PERFORMANCE_SENSORS, atol=1e-12)
    # u1..u4 at x = 0.9, 1.4 are not: the grid columns are at 0.906 and 1.361
    assert lay["augmented"] == ["u1", "u2", "u3", "u4"] and lay["r"] == 51
    run = {"s47u": np.arange(47.0)[None, :] * np.ones((3, 1)),
           "u": np.array([[5.0, 2.0, 7.0, 1.0]] * 3), "up": np.zeros((3, 2))}
    q = sr.ss_state(run, lay)
    np.testing.assert_allclose(q @ lay["C_fb"].T, [[3.0, 6.0]] * 3)
    # s47u holds each sensor's index, so the performance rows pick the indices of up1, up2
    np.testing.assert_allclose(q @ lay["C_perf"].T, [lay["i_up"]] * 3)
    lay2 = sr.ss_layout("uv")
    assert lay2["r"] == 98 and lay2["i_up"] == lay["i_up"]
    d = np.hypot(pts[:, None, 0] - CONTROL_SENSORS[None, :, 0],
                 pts[:, None, 1] - CONTROL_SENSORS[None, :, 1])
    assert d.min() > 0.005


def test_linear_rollout_matches_the_exponential():
    # dq/dt = -0.5 q + a, a = 0.2 held: q(t) = 0.4 + (q0 - 0.4) e^{-0.5 t}; then a = K q with
    # K = 0.3: q(t) = q(t_on) e^{-0.2 (t - t_on)}
    A, B, C = np.array([[-0.5]]), np.array([[1.0]]), np.array([[1.0]])
    h, n, i_on = 0.1, 41, 20
    q = sr.linear_rollout(A, B, np.array([1.0]), h, n, i_on, gain=0.3, C_p=C,
                          a=np.full(n, 0.2))[:, 0]
    t = h * np.arange(n)
    q_on = 0.4 + 0.6 * np.exp(-0.5 * t[i_on])
    expect = np.where(t <= t[i_on] + 1e-12, 0.4 + 0.6 * np.exp(-0.5 * t),
                      q_on * np.exp(-0.2 * (t - t[i_on])))
    np.testing.assert_allclose(q, expect, rtol=1e-12)


def test_stability_bound_of_a_known_loop():
    # A + B K C_p = [[-1 + K, 1], [0, -2]]: eigenvalues -1 + K and -2; unstable for K > 1
    A = np.array([[-1.0, 1.0], [0.0, -2.0]])
    B = np.array([[1.0], [0.0]])
    C = np.array([[1.0, 0.0]])
    assert sr.spectral_abscissa(A, B, C, 0.5) == pytest.approx(-0.5)
    assert sr.stability_bound(A, B, C, 0.0, 5.0) == pytest.approx(1.0, abs=1e-12)
    assert math.isnan(sr.stability_bound(A, B, C, 0.0, 0.9))   # K_far still stable


def test_sustained_metric_known_answer():
    # C_D = 1.5 before t = 80, then 1.3 + 0.1 sin(2 pi (t - 80) / 5): ten whole periods in
    # 80 <= t <= 130, sampled uniformly (with both ends, where the sine is zero), so the mean
    # over the window is 1.3 exactly up to round-off; C_D0 = 1.5 -> 1.3 / 1.5
    dt = 0.01
    t = np.arange(0, 13001) * dt
    cd = np.where(t < 80.0 - 1e-9, 1.5, 1.3 + 0.1 * np.sin(2 * np.pi * (t - 80.0) / 5.0))
    assert sf.sustained_metric(t, cd, 1.5, 80.0, 130.0) == pytest.approx(1.3 / 1.5, abs=1e-12)
    # a window that starts in the transient sees part of the 1.5: (10 x 1.5 + 50 x 1.3) / 60
    # samples-weighted, 1000 samples at 1.5 and 5001 in the oscillation
    assert sf.sustained_metric(t, cd, 1.5, 70.0, 130.0) == pytest.approx(
        (1000 * 1.5 + 5001 * 1.3) / 6001 / 1.5, abs=1e-12)
    ep = {"t_on": 30.0, "duration": 130.0, "metric_t0": 30.0, "metric_t1": 45.0,
          "sustained_t0": 80.0, "sustained_t1": 130.0, "final_duration": 130.0}
    m = sf.episode_metrics(t, cd, 1.5, ep)
    assert m["sustained"] == pytest.approx(1.3 / 1.5, abs=1e-12)
    assert m["paper"] == pytest.approx(1.0, abs=1e-12)          # still 1.5 until t = 80
    assert (m["sustained_t0"], m["sustained_t1"]) == (80.0, 130.0)
    with pytest.raises(ValueError, match="cover"):
        sf.sustained_metric(t, cd, 1.5, 80.0, 140.0)
    with pytest.raises(ValueError, match="cd0"):
        sf.sustained_metric(t, cd, float("nan"), 80.0, 130.0)
    cd_bad = cd.copy()
    cd_bad[-5] = np.nan
    assert sf.sustained_metric(t, cd_bad, 1.5, 80.0, 130.0) == float("inf")
    assert sf.episode_metrics(t, cd_bad, 1.5, ep)["sustained"] == float("inf")


def test_golden_section_finds_a_known_minimum():
    from flowctl.cases.cylinder.study_reference import golden_section

    calls = []

    def f(x):
        calls.append(x)
        return (x - 0.3) ** 2

    x, fx, hist = golden_section(f, 0.0, 1.0, 20)
    # 20 evaluations shrink the bracket to 0.618^19 ~ 1.1e-4 of the interval
    assert abs(x - 0.3) < 1.2e-4 and fx == pytest.approx((x - 0.3) ** 2)
    assert len(calls) == 20 and [h[0] for h in hist] == calls
    assert golden_section(f, 0.0, 1.0, 1)[0] == pytest.approx(1 - 0.6180339887498949)
    with pytest.raises(ValueError, match="n must"):
        golden_section(f, 0.0, 1.0, 0)


def _synthetic_gain_flow(monkeypatch, g_best, calls):
    """sf.run_episode replaced by a flow whose sustained drag is least at scale g_best."""
    def run_episode(ccfg, duration, *, t_on, rom_every, controller=None, state=None,
                    t_state=0.0, label="", **kw):
        g = float(controller.action_scale)
        # the controller passed is the loop's law scaled: g times the policy's output
        y = np.array([0.3, -0.2])
        with torch.no_grad():
            a0 = float(controller.net(torch.as_tensor(y - controller.y_bar))[0])
        assert controller(y) == pytest.approx(float(np.clip(g * a0, -0.1, 0.1)))
        calls.append(g)
        t = np.linspace(t_state, duration, 401)
        cd = np.full_like(t, 1.0 - 0.07 + 0.1 * (g - g_best) ** 2)
        cd[t < t_on] = 1.0
        return {"t_full": t, "cd_full": cd}, {"flow_time": duration - t_state}

    monkeypatch.setattr(sf, "run_episode", run_episode)


@pytest.mark.parametrize("g_best, loop_metric, expect", [
    (1.4, 0.95, "searched"),    # the flow's best amplitude is 1.4x the loop's
    (1.0, 0.90, "loop"),        # no searched point beats the loop's own deployment
])
def test_gain_search_finds_the_flows_best_scale(tmp_path, monkeypatch, g_best, loop_metric,
                                                expect):
    from flowctl.cases.cylinder.config import preset
    from flowctl.cases.cylinder.study_reference import best_controllers, gain_search_task
    from flowctl.design.policies import MLPPolicy
    from flowctl.steps import unpickled

    calls: list[float] = []
    _synthetic_gain_flow(monkeypatch, g_best, calls)
    cfg, _, _ = study.load_study_config("quick")
    cfg["adaptive"]["gain_search"] = 8
    cfg["adaptive"]["gain_range"] = [0.5, 2.0]
    ep = cfg["episode"]
    pol = MLPPolicy(2, 1, hidden=(4,), bound=0.1, seed=0, input_scale=[0.2, 0.3])
    run = {"policy": pol, "y_bar": np.array([0.01, -0.02]), "feedback": "diff",
           "best_metric": loop_metric, "best_index": 1}
    args = (preset("tiny"), cfg, tmp_path, True, 1.0, tmp_path / "state.npz", 10,
            "SS-ROM open_loop", run)
    arr, meta = gain_search_task(*args)
    gs = unpickled(arr)
    assert meta["n_cfd"] == len(calls) == 8
    assert gs["flow_time"] == pytest.approx(8 * (ep["duration"] - ep["t_on"]))
    sus = [r["sustained"] for r in gs["evaluations"]]
    assert [r["scale"] for r in gs["evaluations"]] == pytest.approx(calls)
    if expect == "searched":
        # golden section with 8 points brackets 1.4 to 0.618^7 x 1.5 = 0.05
        assert gs["scale"] == pytest.approx(1.4, abs=0.05)
        assert gs["sustained"] == pytest.approx(min(sus))
    else:
        assert gs["scale"] == 1.0 and gs["sustained"] == loop_metric
    # resumed: every run is reused, none is repeated
    calls.clear()
    arr2, meta2 = gain_search_task(*args)
    assert calls == [] and meta2["flow_time_computed"] == 0.0
    assert unpickled(arr2)["scale"] == gs["scale"]
    # the method row: the loop's law at the chosen scale, its CFD time with the search
    res = {"y_bar": run["y_bar"], "unc_meta": {"flow_time": 30.0},
           "random_meta": {"flow_time": 20.0}, "opp_meta": {"flow_time": 30.0},
           "opp": None, "adaptive": {"SS-ROM open_loop": {
               **run, "gain_search": gs, "flow_time": 60.0, "best_cfd": None}}}
    rows = best_controllers(res, 0.1, 0.1)
    row = rows["SS-ROM open_loop + CFD gain"]
    assert row["action_scale"] == gs["scale"] and row["policy"] is pol
    assert row["design_flow_time"] == pytest.approx(
        rows["SS-ROM open_loop"]["design_flow_time"] + gs["flow_time"])


def test_heldout_diagnostics_bookkeeping():
    # each episode's ROM must be scored on that episode's own deployment (data it did not
    # train on): the exact model predicts the cost of data it generated (ratio 1); a
    # perturbed model does not; the initial datasets (another system) must not be used
    from types import SimpleNamespace

    from flowctl.design.adaptive import Deployment
    from flowctl.design.adaptive_diagnostics import heldout_diagnostics
    from flowctl.design.policies import MLPPolicy
    from flowctl.node import NODEStateSpace, Trajectory

    A = np.array([[-0.1, 1.0], [-1.0, -0.1]])
    B = np.array([[0.0], [1.0]])
    fb = np.array([[1.0, 0.0]])
    exact = NODEStateSpace(A, B, hidden=(4,), k=0.5, seed=0)   # zero last layer: linear
    wrong = NODEStateSpace(A, B, hidden=(4,), k=0.5, seed=0)
    with torch.no_grad():
        wrong.net[-1].bias.fill_(0.5)
    pol = MLPPolicy(1, 1, hidden=(4,), bound=0.5, seed=1, last_layer_gain=2.0)
    t = np.arange(0, 201) * 0.05
    t_on = 2.0
    a_pre = np.zeros((t.size, 1))
    ro = Trajectory(t=t, q=np.array([1.0, 0.0]), a=a_pre, t_on=t_on)
    with torch.no_grad():
        q, a = exact.simulate(np.array([1.0, 0.0]), t, a_pre, policy=pol, feedback=fb,
                              t_on=t_on, return_actuation=True)
    dep = Deployment(Trajectory(t=t, q=q.numpy(), a=a.numpy(), t_on=t_on), 0.9)
    other = Deployment(Trajectory(t=t, q=np.cos(t)[:, None] * np.ones(2), a=a_pre), 1.0)

    def cost(qq, aa, tt):
        return (qq[..., 0] ** 2).mean() + 0.0 * aa.sum()

    recs = [SimpleNamespace(index=k, model_state=m.state_dict(), policy_state=pol.state_dict())
            for k, m in enumerate((exact, wrong))]
    res = SimpleNamespace(episodes=recs, datasets=[other, other, dep, dep], policy=pol)
    d = heldout_diagnostics(res, exact, cost, fb, [ro], np.eye(2), n_init=2)
    # not zero: the open-loop replay interpolates the recorded actuation linearly between
    # samples, the closed loop that made the data evaluated the policy at every RK4 stage
    # (measured 3.4e-3; bound 3x that)
    assert d[0]["heldout_error"] < 1e-2
    assert d[0]["cost_ratio"] == pytest.approx(1.0, rel=1e-12)
    assert d[1]["heldout_error"] > 0.05 and abs(d[1]["cost_ratio"] - 1.0) > 0.05
    # with the index shifted the initial (foreign) data would be scored instead
    d_bad = heldout_diagnostics(res, exact, cost, fb, [ro], np.eye(2), n_init=0)
    assert d_bad[0]["heldout_error"] > 0.1
    failed = SimpleNamespace(episodes=recs[:1], policy=pol,
                             datasets=[other, other, Deployment(None, np.inf, False)])
    assert np.isnan(heldout_diagnostics(failed, exact, cost, fb, [ro], np.eye(2),
                                        n_init=2)[0]["heldout_error"])


def test_fit_opinf_recovers_a_known_system():
    rng = np.random.default_rng(3)
    A = np.array([[-0.2, 1.0], [-1.0, -0.2]])
    B = np.array([[0.0], [0.5]])
    h, n = 0.05, 400
    a = 0.3 * np.sin(0.7 * h * np.arange(n)) + 0.1 * rng.standard_normal(1).item()
    # the data are integrated with the input held over each sample interval (zero-order
    # hold), so the state has a kink in its derivative at every sample and the 6th-order
    # finite differences of OpInf are not exact: measured max errors 1.14e-3 (A), 1.29e-3
    # (B), residual 5.3e-3; the bounds are about twice those
    q = sr.linear_rollout(A, B, np.array([1.0, 0.0]), h / 20, 20 * (n - 1) + 1, 0,
                          a=np.repeat(a, 20)[: 20 * (n - 1) + 1])[::20]
    fit = sr.fit_opinf([(q, a, h)], 0.0)
    np.testing.assert_allclose(fit["A"], A, rtol=0, atol=2.5e-3)
    np.testing.assert_allclose(fit["B"], B, rtol=0, atol=2.5e-3)
    assert fit["residual"] < 1e-2


def test_clipped_gain_and_feedback_wrapper():
    g = sr.ClippedGain(2.0, 0.1)
    y = torch.tensor([[0.01, 5.0], [0.2, 0.0], [-1.0, 0.0]], dtype=torch.float64)
    np.testing.assert_allclose(g(y).numpy()[:, 0], [0.02, 0.1, -0.1])
    w = sf.FeedbackWrapper(g, [0.005, 0.0])
    assert w(np.array([0.01, 3.0])) == pytest.approx(0.01)


def test_random_inputs_seeded_bounded_and_off_before_t_on():
    a1 = sf.random_inputs(5000, 0.01, 10.0, amplitude=0.05, hold=1.0, seed=4)
    a2 = sf.random_inputs(5000, 0.01, 10.0, amplitude=0.05, hold=1.0, seed=4)
    a3 = sf.random_inputs(5000, 0.01, 10.0, amplitude=0.05, hold=1.0, seed=5)
    t = 0.01 * np.arange(5000)
    np.testing.assert_array_equal(a1, a2)
    assert not np.array_equal(a1, a3)
    assert np.all(a1[t < 10.0] == 0.0) and np.max(np.abs(a1)) <= 0.05
    assert np.std(a1[t > 11.0]) > 0.01
    # piecewise linear between knots one time unit apart: second differences vanish inside
    d2 = np.abs(np.diff(a1[(t > 10.0)], 2))
    assert np.mean(d2 < 1e-12) > 0.95


def test_output_map_exact_for_linear_signals():
    rng = np.random.default_rng(0)
    Qr = rng.standard_normal((50, 4))
    C = rng.standard_normal((2, 4))
    C_fit, res = sr.output_map(Qr, Qr @ C.T)
    np.testing.assert_allclose(C_fit, C, atol=1e-12)
    assert res < 1e-12


# ----------------------------------------------------------------------------- quick study
@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    root = tmp_path_factory.mktemp("cyl_study")
    mp = pytest.MonkeyPatch()
    mp.setenv("FLOWCTL_CACHE", str(root / "cache"))
    try:
        m1 = study.run_study("quick", root / "run")
        m2 = study.run_study("quick", root / "run", resume=True)
    finally:
        mp.undo()
    return root / "run", m1, m2


def test_quick_study_metrics_equal_the_stored_copy(quick, stored_quick_metrics):
    # tests/data/quick_metrics_cylinder.json: the quick preset's metrics recorded with the
    # study as it was before it moved onto the study framework and its loops became
    # executor tasks (same numbers since)
    stored_quick_metrics("cylinder", quick[1])


def test_quick_study_writes_every_artefact(quick):
    import csv

    run, m1, _ = quick
    for name in ("report.md", "report.html", "metrics.json", "config.toml", "config.json"):
        assert (run / name).is_file(), name
    for stem in ("opposition_gain", "ss_rom_accuracy", "episodes_drag", "best_drag",
                 "control_law", "pod_rom_accuracy", "losses_SS-ROM_open_loop",
                 "losses_SS-ROM_mixed", "final_drag", "flow_field", "drl_training"):
        for ext in (".png", ".pdf"):
            assert (run / "figures" / (stem + ext)).stat().st_size > 1000, stem + ext
    for stem in ("episodes", "paper_comparison", "roms", "wall_times", "methods", "heldout",
                 "cfd_reference", "loop_costs", "pressure_map", "architectures"):
        assert (run / "tables" / (stem + ".md")).is_file()
        assert (run / "tables" / (stem + ".csv")).is_file()
    with open(run / "config.toml", "rb") as fh:
        assert tomllib.load(fh)["flow"]["preset"] == "tiny"
    # the paper's numbers beside ours, as numbers in their rows
    with open(run / "tables" / "paper_comparison.csv") as fh:
        seed = {r["method"]: r for r in csv.DictReader(fh)}
    assert float(seed["SS-ROM open_loop"]["paper_pct"]) == 6.7
    assert float(seed["SS-ROM mixed"]["paper_pct"]) == 7.2
    assert float(seed["SS-ROM pressure mixed"]["paper_pct"]) == 4.9   # paper appendix D
    assert float(seed["SS-ROM open_loop"]["sustained_pct"]) == pytest.approx(
        100 * m1["methods"]["SS-ROM open_loop"]["best_sustained_drag_reduction"], rel=1e-3)
    assert json.loads((run / "metrics.json").read_text())["cd0"] == pytest.approx(m1["cd0"])
    # the methods table is ranked by the sustained figure, the steady flow last
    with open(run / "tables" / "methods.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["method"] for r in rows[:-1]] == m1["ranking"]
    red = [float(r["sustained_reduction_pct"]) for r in rows[:-1]]
    assert red == sorted(red, reverse=True)
    assert rows[-1]["method"].startswith("steady base flow")


def test_quick_study_metrics_finite_and_consistent(quick):
    _, m, _ = quick
    cfg, _, _ = study.load_study_config("quick")
    ep = cfg["episode"]
    # uncontrolled drag of the tiny grid (regression value of this grid: 1.733)
    assert m["cd0"] == pytest.approx(1.733, rel=0.01)
    op = m["opposition"]
    for key in ("K", "K_bound_rom", "K_over", "cfd_CD_over_CD0", "rom_J_ratio_K"):
        assert np.isfinite(op[key]), key
    # the margin: the nominal gain = margin x bound, the checked one = over x bound, same
    # sign; the chosen gain: margin x the smallest bound over the data windows
    assert op["K_nominal"] == pytest.approx(cfg["gain"]["margin"] * op["K_bound_rom"],
                                            rel=1e-9)
    assert op["K_over"] == pytest.approx(cfg["gain"]["over"] * op["K_bound_rom"], rel=1e-9)
    rb = op["robust"]
    assert rb["n_windows"] == len(cfg["gain"]["window_shifts"]) * len(
        cfg["gain"]["window_trims"])
    assert rb["n_bounded"] + rb["n_other_sign"] <= rb["n_windows"]
    assert rb["K_bound_min"] <= abs(op["K_bound_rom"]) <= rb["K_bound_max"]
    assert op["K"] == pytest.approx(np.sign(op["K_nominal"]) * cfg["gain"]["margin"]
                                    * rb["K_bound_min"], rel=1e-9)
    # the opposition controller reduces the ROM-predicted wake cost
    assert op["rom_J_ratio_K"] < 1.0
    assert set(m["adaptive"]) == {"SS-ROM open_loop", "SS-ROM closed_loop", "SS-ROM mixed",
                                  "SS-ROM pressure mixed", "POD-ROM open_loop"}
    for name, run in m["adaptive"].items():
        assert len(run["metrics"]) == cfg["adaptive"]["episodes"], name
        assert all(np.isfinite(run["metrics"])) and all(run["stable"])
        assert run["best_metric"] == pytest.approx(min(run["metrics"]))
        # one held-out score per episode, finite
        assert len(run["heldout"]) == len(run["metrics"])
        assert all(0 < h["heldout_error"] < 1 and 0.5 < h["cost_ratio"] < 2
                   for h in run["heldout"]), name
    # mixed: open loop in the first open_loop_episodes, closed loop after
    assert m["adaptive"]["SS-ROM mixed"]["modes"] == ["open_loop", "closed_loop"]
    assert m["adaptive"]["SS-ROM open_loop"]["modes"] == ["open_loop", "open_loop"]
    assert m["adaptive"]["SS-ROM closed_loop"]["modes"] == ["closed_loop", "closed_loop"]
    assert m["adaptive"]["SS-ROM pressure mixed"]["modes"] == ["open_loop", "closed_loop"]
    ss = m["ss_rom"]
    assert ss["r"] == 51 and ss["augmented"] == ["u1", "u2", "u3", "u4"]
    assert ss["node_loss_best"] <= ss["node_loss_first"]
    assert m["pod"]["r_a"] == 2 and m["pod"]["r_c"] == 4
    # every method reports a sustained figure on the final window, from a controller file;
    # control must do better than nothing: measured on this grid 1.07 % (opposition, CFD
    # search), 1.06 % (opposition, ROM), 0.19-0.27 % (adaptive loops, DRL); the bounds are
    # half (opposition) and a quarter (the others) of those
    methods = m["methods"]
    loops = {"SS-ROM open_loop", "SS-ROM closed_loop", "SS-ROM mixed", "SS-ROM pressure mixed",
             "POD-ROM open_loop"}
    assert set(methods) == {"opposition (ROM)", "opposition (CFD search)",
                            "linear law (CFD search)", "TD3", "SAC", *loops,
                            *(f"{name} + CFD gain" for name in loops)}
    # the gain-ray search of every loop: its points, and the loop's own g = 1 competing
    n_gs = cfg["adaptive"]["gain_search"]
    for name in loops:
        gs = m["adaptive"][name]["gain_search"]
        assert len(gs["scales"]) == n_gs
        lo, hi = cfg["adaptive"]["gain_range"]
        assert all(lo < g < hi for g in gs["scales"])
        best = max([1 - m["adaptive"][name]["best_metric"], *gs["sustained_drag_reductions"]])
        assert gs["sustained_drag_reduction"] == pytest.approx(best, rel=1e-12)
        assert gs["scale"] == 1.0 or gs["scale"] in gs["scales"]
        assert gs["cfd_time_units"] == pytest.approx(n_gs * (ep["duration"] - ep["t_on"]))
    for name, f in methods.items():
        assert f["sustained_window"] == [ep["sustained_t0"], ep["final_duration"]], name
        assert f["diverged"] is None
        if name.startswith("SS-ROM pressure"):
            continue   # checked below: the law through the pressure map is not yet a gain
        assert f["best_sustained_drag_reduction"] > 5e-4, name
    for name in ("opposition (ROM)", "opposition (CFD search)"):
        assert methods[name]["best_sustained_drag_reduction"] > 5e-3, name
    # the CFD search keeps its best law: never worse than its best opposition gain
    ref = m["cfd_reference"]
    assert ref["n_cfd"] == cfg["reference"]["n_gain"] + cfg["reference"]["n_linear"]
    assert ref["linear"]["sustained"] <= ref["gain"]["sustained"]
    assert ref["cfd_time_units"] == pytest.approx(ref["n_cfd"] * (ep["duration"] - ep["t_on"]))
    # the ROMs' objective (wake cost of up1, up2 over the ROM window) measured on the CFD
    # search's laws ranks them close to their sustained drag: Spearman 0.90 measured over
    # the 5 evaluations on this grid (its steps are 0.1); the bound leaves four steps
    assert 0.5 < ref["cost_alignment_spearman"] <= 1.0
    assert 0 < ref["gain"]["wake_cost_ratio"] < 1
    # the steady flow is below every controlled drag (regression value 1.574 on this grid)
    floor = m["steady_flow_floor"]
    assert floor["converged"] and floor["cd"] == pytest.approx(1.574, rel=0.01)
    assert all(floor["drag_reduction"] > f["best_sustained_drag_reduction"]
               for f in methods.values())
    # the reloaded controller reproduces the drag of the loop's own deployment (same law,
    # same state at the switch-on): to round-off
    for name in ("opposition (ROM)", "SS-ROM open_loop", "SS-ROM closed_loop", "SS-ROM mixed",
                 "SS-ROM pressure mixed", "POD-ROM open_loop"):
        assert methods[name]["reproduction_max_abs_cd"] < 1e-9, name
    # CFD time: uncontrolled, switch-on state, random (to t_end), opposition, over-bound
    # check (from the switch-on), 2 episodes x 5 loops, the CFD search, the gain searches
    # of the 5 loops, 15 final evaluations
    d, on = ep["duration"], ep["t_on"]
    expect = (d + on + cfg["rom"]["t_end"] + d + (d - on) + 2 * 5 * d + ref["n_cfd"] * (d - on)
              + 5 * n_gs * (d - on) + 15 * (ep["final_duration"] - on))
    assert m["flow_time_units"] == pytest.approx(expect, rel=1e-6)
    assert set(m["drl"]) >= {"td3", "sac"} and m["drl_status"] == "ran"
    assert len(m["drl"]["sac"]["mean_cd"]) == cfg["drl"]["episodes"]


def test_quick_study_controller_reruns_in_three_lines(quick, monkeypatch):
    from flowctl.cases.cylinder import load_controller, simulate

    run, m, _ = quick
    cfg, _, _ = study.load_study_config("quick")
    ep = cfg["episode"]
    monkeypatch.setenv("FLOWCTL_CACHE", str(run.parent / "cache"))
    c = load_controller(run / m["methods"]["SS-ROM open_loop"]["controller"])
    rec = simulate(ep["final_duration"], controller=c, config=c.config,
                   control_start=ep["t_on"])
    w = (rec.t >= ep["sustained_t0"] - 1e-9) & (rec.t <= ep["final_duration"] + 1e-9)
    assert 1 - rec.cd[w].mean() / m["cd0"] == pytest.approx(
        m["methods"]["SS-ROM open_loop"]["best_sustained_drag_reduction"], abs=1e-9)


def test_quick_study_gain_searched_controller_is_the_loops_law_scaled(quick):
    from flowctl.cases.cylinder import load_controller

    run, m, _ = quick
    name = "SS-ROM open_loop"
    c0 = load_controller(run / m["methods"][name]["controller"])
    cg = load_controller(run / m["methods"][f"{name} + CFD gain"]["controller"])
    assert cg.action_scale == m["adaptive"][name]["gain_search"]["scale"] * c0.action_scale
    y = np.array([[0.05, -0.02], [-0.1, 0.04]]) + c0.y_bar
    np.testing.assert_allclose(cg.actions(y), np.clip(
        cg.action_scale / c0.action_scale * c0.actions(y), -c0.q_max, c0.q_max), rtol=1e-12)


def test_quick_study_resume_recomputes_nothing(quick):
    _, m1, m2 = quick
    assert m2["steps_computed"] == [] and len(m2["steps_reused"]) == len(m1["steps_computed"])
    assert m2["flow_time_units_new"] == 0.0
    for name, run in m2["adaptive"].items():
        assert run["deployments_run"] == 0, name
        assert run["metrics"] == m1["adaptive"][name]["metrics"]
    assert all(m2["drl"][a]["env_steps_run"] == 0 for a in ("td3", "sac"))
    assert m2["cd0"] == m1["cd0"] and m2["opposition"] == m1["opposition"]
    assert m2["methods"] == m1["methods"] and m2["cfd_reference"] == m1["cfd_reference"]


def _loop_tasks(run, root, cfg, case, K):
    """The adaptive loops of two modes on the quick run's SS-ROM data, as executor tasks
    (the pipeline's inputs rebuilt from its stored steps; the NODE left untrained)."""
    from flowctl.cases.cylinder import study_loops as sl
    from flowctl.runstore import RunStore
    from flowctl.steps import Task

    st = RunStore(run)
    unc, opp, rom1 = (st.load(n)[0] for n in ("cfd_uncontrolled", "cfd_opposition", "ssrom_d0"))
    ep, h = cfg["episode"], cfg["rom"]["sample_dt"]
    t_start, t_end = cfg["rom"]["t_start"], cfg["rom"]["t_end"]
    lay = sr.ss_layout(cfg["ss_rom"]["components"])
    xbar = sr.ss_state(unc, lay).mean(axis=0)
    y_bar = lay["C_fb"] @ xbar
    ss_q = sl.SSState(lay, xbar)
    cd0 = float(np.mean(unc["cd_full"]))
    metric_of = sl.EpisodeMetric(cd0, ep)
    d0 = [sl.rom_trajectory(unc, ss_q, t_start, t_end, ep["t_on"]),
          sl.rom_trajectory(opp, ss_q, t_start, t_end, ep["t_on"],
                            sr.ClippedGain(K, case.q_max))]
    spec = {"name": "SS-ROM", "state": ss_q, "C_fb": lay["C_fb"], "C_perf": lay["C_perf"],
            "model": sl.make_node(cfg["node"], rom1["A"], rom1["B"], rom1["residual_rms"]),
            "d0": d0, "unc": unc, "prefix": "ss", "opp_metric": metric_of(opp), "t_end": t_end}
    return [Task(f"loop_ss_{mode}", sl.adaptive_task,
                 (cfg, case, root, False, spec, mode, cd0, y_bar, metric_of,
                  int(round(h / case.dt)), float(case.q_max)))
            for mode in ("open_loop", "closed_loop")]


def test_loops_on_two_dask_workers_equal_the_loops_run_inline(quick, tmp_path, monkeypatch):
    # the adaptive loops are independent executor tasks that carry their inputs and seeds:
    # on a 2-worker LocalCluster they give what they give one after another in this process
    pytest.importorskip("distributed")
    from flowctl.executor import make_executor
    from flowctl.runstore import RunStore
    from flowctl.steps import StepRunner, unpickled

    run, m, _ = quick
    monkeypatch.setenv("FLOWCTL_CACHE", str(run.parent / "cache"))   # workers inherit it
    cfg, _, case = study.load_study_config("quick")
    # one deployment per loop, to the end of the ROM window, a few training steps: the
    # same code path, a short test
    cfg["adaptive"].update(episodes=1, open_loop_episodes=1, rom_epochs=[2, 2],
                           policy_steps=[2, 2])
    cfg["episode"].update(duration=cfg["rom"]["t_end"], sustained_t1=cfg["rom"]["t_end"])
    out = {}
    for kind, workers in (("local", 1), ("dask", 2)):
        root = tmp_path / kind
        tasks = _loop_tasks(run, root, cfg, case, m["opposition"]["K"])
        with StepRunner(RunStore(root), "k", make_executor(kind, workers)) as R:
            assert R.executor.parallel == (kind == "dask")
            out[kind] = {n: unpickled(a) for n, (a, _) in R.batch(tasks, kind).items()}
    for name, loop in out["local"].items():
        other = out["dask"][name]
        assert loop["deployments_run"] == other["deployments_run"] == 1
        for e, f in zip(loop["episodes"], other["episodes"], strict=True):
            # as text: a NaN of the diagnostics equals itself there ("info" holds timings)
            same = [json.dumps(x[k], sort_keys=True, default=repr) for x in (e, f)
                    for k in ("metric", "rom_loss", "policy_loss", "heldout", "datasets")]
            assert same[:5] == same[5:], name
            assert e["info"]["deploy"]["mean_cd"] == f["info"]["deploy"]["mean_cd"], name
            assert np.array_equal(e["cfd"]["cd_full"], f["cfd"]["cd_full"]), name
        for (k, p), (_, q) in zip(loop["policy"].state_dict().items(),
                                  other["policy"].state_dict().items(), strict=True):
            assert torch.equal(p, q), (name, k)
        assert loop["flow_time"] == other["flow_time"] > 0.0


def test_quick_study_names_the_cached_states_it_rests_on(quick):
    from flowctl.cases.cylinder.flow import developed_path
    from flowctl.cases.cylinder.study_flow import case_config
    from flowctl.cases.cylinder.study_reference import base_flow_path
    from flowctl.runstore import file_sha256

    run, m1, m2 = quick
    cfg, _, _ = study.load_study_config("quick")
    case = case_config(cfg["flow"]).replace(cache_dir=str(run.parent / "cache"))
    dev, base = developed_path(case), base_flow_path(case)
    assert dev.is_file() and base.is_file()
    # the hashes are those of the files in the case cache the run used, not of a copy
    assert m1["developed_state"]["file"] == dev.name
    assert m1["developed_state"]["sha256"] == file_sha256(dev)
    assert m1["steady_flow_floor"]["state_file"] == base.name
    assert m1["steady_flow_floor"]["state_sha256"] == file_sha256(base)
    # a resumed run names the same states
    assert m2["developed_state"]["sha256"] == m1["developed_state"]["sha256"]
    assert m2["steady_flow_floor"]["state_sha256"] == m1["steady_flow_floor"]["state_sha256"]
    report = (run / "report.md").read_text()
    assert file_sha256(dev) in report and file_sha256(base) in report
    assert dev.name in report and base.name in report


def test_quick_study_runs_the_paper_appendix_parts(quick, monkeypatch):
    from flowctl.cases.cylinder import load_controller, simulate

    run, m, _ = quick
    cfg, _, _ = study.load_study_config("quick")
    ep = cfg["episode"]
    # appendix D: the pressure map, trained and scored on held-out ends of the runs; its
    # loop's controller takes the wall-pressure feedback and reruns from its file
    pf = m["pressure_feedback"]
    assert pf["loops"] == ["SS-ROM pressure mixed"]
    mp = pf["map"]
    assert mp["epochs"] == cfg["pressure"]["epochs"] and mp["n_test"] > 0
    assert 0 < mp["train_error"] < mp["test_error"] < 1
    # on the tiny grid the network generalises better than a linear map of the 51 states
    # (measured 0.20 against 0.79 held out)
    assert mp["test_error"] < 0.5 * mp["linear_test_error"]
    path = run / m["methods"]["SS-ROM pressure mixed"]["controller"]
    c = load_controller(path)
    assert c.feedback == "pressure" and c.config.feedback == "pressure"
    np.testing.assert_allclose(c.y_bar, pf["y_bar"], rtol=0, atol=0)
    monkeypatch.setenv("FLOWCTL_CACHE", str(run.parent / "cache"))
    rec = simulate(ep["final_duration"], controller=c, config=c.config,
                   control_start=ep["t_on"])
    w = (rec.t >= ep["sustained_t0"] - 1e-9) & (rec.t <= ep["final_duration"] + 1e-9)
    assert 1 - rec.cd[w].mean() / m["cd0"] == pytest.approx(
        pf["best_sustained_drag_reduction"]["SS-ROM pressure mixed"], abs=1e-9)
    for h in m["adaptive"]["SS-ROM pressure mixed"]["heldout"]:
        assert 0 < h["heldout_error"] < 1
    # the map scored again on every deployment's controlled samples, one per episode
    errs = pf["map_error_deployments"]["SS-ROM pressure mixed"]
    assert len(errs) == cfg["adaptive"]["episodes"] and all(0 < e < 1 for e in errs)
    # appendix C: every model scored on the random-input run, which none was trained on;
    # the network without the linear part does not know the dynamics after a few epochs
    # (measured 1.03 against 0.31 for the linear ROM)
    rows = {r["model"]: r for r in m["architectures"]["rows"]}
    assert list(rows) == ["linear OpInf", "NODE on OpInf", "LSTM residual on OpInf",
                          "Transformer residual on OpInf", "NODE without OpInf linear part"]
    assert all(np.isfinite(r["heldout_error"]) for r in rows.values())
    assert rows["NODE without OpInf linear part"]["heldout_error"] > \
        2 * rows["linear OpInf"]["heldout_error"]
    assert rows["LSTM residual on OpInf"]["epochs"] == cfg["architectures"]["epochs"]
    assert rows["NODE on OpInf"]["epochs"] == m["ss_rom"]["node_epochs_run"]
    # the POD-ROM loop ran the stabilised training; the closed-loop-only loop is a loop
    import csv

    with open(run / "tables" / "loop_costs.csv") as fh:
        costs = {r["loop"]: r for r in csv.DictReader(fh)}
    assert set(costs) == set(m["adaptive"])
    assert costs["POD-ROM open_loop"]["stabilized"] == "True"
    assert costs["SS-ROM closed_loop"]["stabilized"] == "False"
    assert all(float(r["wall_s"]) > 0 for r in costs.values())
    report = (run / "report.md").read_text()
    for heading in ("Appendix D: wall-pressure feedback", "Appendix C: residual models",
                    "Cost of the adaptive loops"):
        assert heading in report


def test_cfd_wake_cost_known_answer():
    t = np.linspace(0.0, 4.0, 41)
    up = np.stack([1.0 + np.ones_like(t), 2.0 + t], axis=1)   # deviations 1 and t
    arr = {"t": t, "up": up}
    # int_1^3 (1 + t^2) dt = 2 + (27 - 1) / 3; the trapezoid rule at h = 0.1 adds h^2/6 per
    # unit length of the t^2 part: (3 - 1) * 0.01 / 6
    want = 2.0 + 26.0 / 3.0 + 2.0 * 0.01 / 6.0
    assert sf.cfd_wake_cost(arr, [1.0, 2.0], 1.0, 3.0) == pytest.approx(want, rel=1e-12)
    assert math.isnan(sf.cfd_wake_cost({"t_full": t}, [0.0, 0.0], 1.0, 3.0))   # diverged run
