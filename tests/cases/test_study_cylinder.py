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
    ({"episode": {"t_on": 80.0}}, "episode.t_on"),                 # after the end
    ({"episode": {"metric_t0": 10.0}}, "episode.metric_t0"),       # before the control
    ({"rom": {"sample_dt": 0.1}}, "rom.sample_dt"),                # not k x 0.09
    ({"adaptive": {"modes": ["sideways"]}}, "adaptive.modes"),
    ({"adaptive": {"rom_epochs": [10]}}, "adaptive.rom_epochs"),
    ({"flow": {"preset": "huge"}}, "preset"),
    ({"drl": {"algorithms": ["ppo"]}}, "drl.algorithms"),
    ({"gain": {"margin": 1.5}}, "gain.margin"),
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
    # the seed's episode: 75 time units, control from 30, drag metric over 30 < t < 45
    assert (cfg_d["episode"]["duration"], cfg_d["episode"]["t_on"]) == (75.0, 30.0)
    assert (cfg_d["episode"]["metric_t0"], cfg_d["episode"]["metric_t1"]) == (30.0, 45.0)
    assert case_d.h_body == 0.05 and case_d.dt == 0.009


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


def test_fit_opinf_recovers_a_known_system():
    rng = np.random.default_rng(3)
    A = np.array([[-0.2, 1.0], [-1.0, -0.2]])
    B = np.array([[0.0], [0.5]])
    h, n = 0.05, 400
    a = 0.3 * np.sin(0.7 * h * np.arange(n)) + 0.1 * rng.standard_normal(1).item()
    # exact samples with the input linear in time between samples would need a first-order
    # hold; a slow sinusoid with fine sampling keeps the 6th-order derivative exact to ~1e-7
    q = sr.linear_rollout(A, B, np.array([1.0, 0.0]), h / 20, 20 * (n - 1) + 1, 0,
                          a=np.repeat(a, 20)[: 20 * (n - 1) + 1])[::20]
    fit = sr.fit_opinf([(q, a, h)], 0.0)
    np.testing.assert_allclose(fit["A"], A, atol=2e-3)
    np.testing.assert_allclose(fit["B"], B, atol=2e-2)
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


def test_quick_study_writes_every_artefact(quick):
    run, m1, _ = quick
    for name in ("report.md", "report.html", "metrics.json", "config.toml", "config.json"):
        assert (run / name).is_file(), name
    for stem in ("opposition_gain", "ss_rom_accuracy", "episodes_drag", "best_drag",
                 "control_law", "pod_rom_accuracy", "losses_SS-ROM_open_loop",
                 "losses_SS-ROM_mixed"):
        for ext in (".png", ".pdf"):
            assert (run / "figures" / (stem + ext)).stat().st_size > 1000, stem + ext
    for stem in ("episodes", "seed_comparison", "roms", "wall_times"):
        assert (run / "tables" / (stem + ".md")).is_file()
        assert (run / "tables" / (stem + ".csv")).is_file()
    with open(run / "config.toml", "rb") as fh:
        assert tomllib.load(fh)["flow"]["preset"] == "tiny"
    text = (run / "report.md").read_text()
    assert "6.7" in text and "7.2" in text   # the seed's numbers beside ours
    assert json.loads((run / "metrics.json").read_text())["cd0"] == pytest.approx(m1["cd0"])


def test_quick_study_metrics_finite_and_consistent(quick):
    _, m, _ = quick
    cfg, _, _ = study.load_study_config("quick")
    # uncontrolled drag of the tiny grid: a bluff body at Re = 100, C_D of order 1-3
    assert 1.0 < m["cd0"] < 3.0
    op = m["opposition"]
    for key in ("K", "K_bound_rom", "K_over", "cfd_CD_over_CD0", "rom_J_ratio_K"):
        assert np.isfinite(op[key]), key
    # the margin: chosen gain = margin x bound, the checked one = over x bound, same sign
    assert op["K"] == pytest.approx(cfg["gain"]["margin"] * op["K_bound_rom"], rel=1e-9)
    assert op["K_over"] == pytest.approx(cfg["gain"]["over"] * op["K_bound_rom"], rel=1e-9)
    # the opposition controller reduces the ROM-predicted wake cost
    assert op["rom_J_ratio_K"] < 1.0
    assert set(m["adaptive"]) == {"SS-ROM open_loop", "SS-ROM mixed", "POD-ROM open_loop"}
    for name, run in m["adaptive"].items():
        assert len(run["metrics"]) == cfg["adaptive"]["episodes"], name
        assert all(np.isfinite(run["metrics"])) and all(run["stable"])
        assert run["best_metric"] == pytest.approx(min(run["metrics"]))
        assert 0.5 < run["best_metric"] < 1.5
    # mixed: open loop in the first open_loop_episodes, closed loop after
    assert m["adaptive"]["SS-ROM mixed"]["modes"] == ["open_loop", "closed_loop"]
    assert m["adaptive"]["SS-ROM open_loop"]["modes"] == ["open_loop", "open_loop"]
    ss = m["ss_rom"]
    assert ss["r"] == 51 and ss["augmented"] == ["u1", "u2", "u3", "u4"]
    assert ss["node_loss_best"] <= ss["node_loss_first"]
    assert m["pod"]["r_a"] == 2 and m["pod"]["r_c"] == 4
    # every CFD run counted: 4 runs before the loops, 2 episodes x 3 loops, all 20 units
    assert m["flow_time_units"] == pytest.approx(20.0 * (4 + 2 * 3), rel=1e-6)
    if m["drl_status"] == "ran":
        assert set(m["drl"]) >= {"td3", "sac"}
        assert len(m["drl"]["sac"]["mean_cd"]) == cfg["drl"]["episodes"]


def test_quick_study_resume_recomputes_nothing(quick):
    _, m1, m2 = quick
    assert m2["steps_computed"] == [] and len(m2["steps_reused"]) == len(m1["steps_computed"])
    assert m2["flow_time_units_new"] == 0.0
    for name, run in m2["adaptive"].items():
        assert run["deployments_run"] == 0, name
        assert run["metrics"] == m1["adaptive"][name]["metrics"]
    if m2["drl_status"] == "ran":
        assert all(m2["drl"][a]["env_steps_run"] == 0 for a in ("td3", "sac"))
    assert m2["cd0"] == m1["cd0"] and m2["opposition"] == m1["opposition"]
