"""The Blasius study (`flowctl study blasius`): config checks, building blocks, quick preset."""

import json
import sys

import control
import numpy as np
import pytest

from flowctl.cases.blasius import study
from flowctl.cases.blasius import study_flow as sf
from flowctl.cases.blasius import study_optimum as so
from flowctl.cases.blasius import study_report as rep
from flowctl.cases.blasius import study_rom as sr

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


# ----------------------------------------------------------------------------- configuration
@pytest.mark.parametrize("source, key", [
    ({"bogus": 1}, "bogus"),
    ({"era": {"n_statez": 10}}, "era.n_statez"),
    ({"era": {"n_states": 0}}, "era.n_states"),
    ({"design": {"n_F": 0}}, "design.n_F"),
    ({"design": {"rom_dt": 0.3}}, "design.rom_dt"),          # not a multiple of flow.dt
    ({"timeline": {"t_after": 100.8}}, "timeline.t_after"),  # shorter than 4 periods
    ({"flow": {"dx": -1.0}}, "dx"),
    ({"flow": {"sensor_y": [800.0, 1.0]}}, "sensor_y"),
    ({"snapshots": {"x_range": [460.0, 650.0]}}, "snapshots.x_range"),  # misses y_fb
    ({"single": {"n_kp": "many"}}, "single.n_kp"),
])
def test_bad_config_rejected_before_any_run(tmp_path, monkeypatch, source, key):
    calls = []
    monkeypatch.setattr(sf, "run_impulse", lambda *a, **k: calls.append(a))
    out = tmp_path / "run"
    with pytest.raises(ValueError, match=key.replace(".", r"\.").replace("[", r"\[")):
        study.run_study(source, out)
    assert not out.exists() and calls == []


def test_main_returns_2_on_bad_config(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[era]\nstride = -3\n")
    assert study.main(str(bad), str(tmp_path / "run")) == 2
    assert "era.stride" in capsys.readouterr().err
    from flowctl.cli import main as cli_main

    assert cli_main(["study", "blasius", "--config", str(bad), "--out",
                     str(tmp_path / "run")]) == 2
    assert "era.stride" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_defaults_are_the_seed_parameters_and_toml_round_trips(tmp_path):
    cfg, origin, flow = study.load_study_config(None)
    assert origin == "defaults"
    assert cfg["era"]["n_states"] == 400 and cfg["baseline"]["starts"] == 8
    assert cfg["rom"]["r_a"] == 4 and cfg["rom"]["r_c"] == 20
    assert cfg["snapshots"]["x_range"] == [350.0, 650.0]
    assert cfg["single"]["F"] == 4.5e-5 and cfg["design"]["alpha"] == 1e3
    assert cfg["design"]["j2_th"] == 1e-5 and cfg["design"]["n_periods"] == 4
    assert cfg["sensor"]["sigma"] == [0.06, 0.006]
    # nine frequencies from 4.5e-5 to 9e-5 in steps of 5.6e-6 (paper sec. 3.4)
    F = study.design_frequencies(cfg)
    assert F.size == 9 and F[0] == 4.5e-5 and abs(F[-1] - 8.98e-5) < 1e-12
    assert cfg["impulse"]["sample_dt"] == flow.dt
    # the written config.toml reads back to the same configuration
    path = tmp_path / "config.toml"
    from flowctl.config import dump_toml

    path.write_text(dump_toml(cfg, header=f"configuration used (from {origin})"))
    cfg2, _, _ = study.load_study_config(str(path))
    assert cfg2 == cfg
    with open(path, "rb") as fh:
        assert tomllib.load(fh)["era"]["n_states"] == 400


def test_presets_load():
    cfg, origin, flow = study.load_study_config("quick")
    assert origin == "preset:quick" and flow.dx == 2.0 and cfg["design"]["n_F"] == 3
    cfg_d, origin_d, _ = study.load_study_config("default")
    cfg_0, _, _ = study.load_study_config(None)
    assert origin_d == "preset:default" and cfg_d == cfg_0


# ----------------------------------------------------------------------------- building blocks
def test_sine_steps_are_exact_step_averages():
    F, Re, dt, amp = 4.5e-5, 1000.0, 0.4, 2.0
    w = sf.sine_steps(F, amp, Re, 10.0, dt, 50)
    om = F * Re
    t = 10.0 + dt * np.arange(50)
    # midpoint-rule reference of (1/dt) int amp sin(om t) over each step, 2000 points
    s = (np.arange(2000) + 0.5) / 2000 * dt
    ref = amp * np.mean(np.sin(om * (t[:, None] + s[None, :])), axis=1)
    np.testing.assert_allclose(w, ref, rtol=0, atol=1e-9)


def test_flow_stability_verdicts():
    t = np.arange(4000) * 0.5
    decaying = np.exp(-t / 100.0) * np.sin(0.05 * t)
    growing = np.exp(t / 500.0) * np.sin(0.05 * t)
    v = study.flow_stability(decaying, None, 1e-3)
    assert v["stable"] and v["tail_share"] < 1e-6 and v["growth"] < 1
    v = study.flow_stability(growing, None, 1e-3)
    assert not v["stable"] and v["growth"] > 1 and "tail energy share" in v["evidence"]
    v = study.flow_stability(decaying, {"time": 12.0}, 1e-3)
    assert not v["stable"] and "diverged" in v["evidence"]
    # slow but decaying: stable, and the geometric tail beyond the record is the exact
    # remainder of a pure exponential (energy ratio per window g, sum g^k = g / (1 - g))
    slow = np.exp(-t / 2000.0)
    v = study.flow_stability(slow, None, 1e-3)
    e = slow ** 2
    exact = e[-1] * np.exp(-1.0 / 2000.0) / (1 - np.exp(-1.0 / 2000.0)) / e.sum()
    assert v["stable"] and v["extra"] == pytest.approx(exact, rel=0.01)
    assert not study.flow_stability(np.sin(0.05 * t), None, 1e-3)["stable"]   # persistent
    # small in the record (share below the limit) but growing at its end: unstable
    hidden = np.exp(-t / 30.0) + 1e-5 * np.exp((t - t[-1]) / 300.0)
    v = study.flow_stability(hidden, None, 1e-3)
    assert v["tail_share"] < 1e-3 and v["growth"] > 1 and not v["stable"]
    # decayed to round-off: the window ratio there is noise, the verdict stable
    assert study.flow_stability(np.exp(-t / 20.0), None, 1e-3)["stable"]


def _plant(seed=0, n=6, dt=0.5):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    return control.ss(A, rng.standard_normal((n, 2)), rng.standard_normal((2, n)),
                      np.zeros((2, 2)), dt)


def _markov(P, N):
    A, B, C = (np.asarray(x, float) for x in (P.A, P.B, P.C))
    Y = np.zeros((2, 2, N))
    M = B.copy()
    for k in range(1, N):
        Y[:, :, k] = C @ M
        M = A @ M
    return Y


def _simulate_loop(P, b, a, N, K=None):
    """Closed loop a = K(z) y of a discrete plant, by stepping both state spaces."""
    from flowctl.controllers import discrete_controller

    K = control.ss(discrete_controller(b, a, P.dt)) if K is None else K
    A, B, C = (np.asarray(x, float) for x in (P.A, P.B, P.C))
    x, xk, z = np.zeros(A.shape[0]), np.zeros(K.nstates), np.zeros(N)
    for k in range(N):
        y = C @ x
        u = float((K.C @ xk).sum() + K.D[0, 0] * y[0])
        xk = K.A @ xk + K.B[:, 0] * y[0]
        z[k] = y[1]
        x = A @ x + B @ np.array([1.0 if k == 0 else 0.0, u])
    return z


def test_closed_loop_from_markov_is_the_simulated_loop():
    P = _plant(seed=4)
    Y = _markov(P, 300)
    b = np.array([[0.2, -0.1, 0.05], [-0.3, 0.0, 0.1]])
    a = np.array([[0.3, -0.2], [-0.5, 0.06]])
    z, u = so.closed_loop_from_markov(Y, b, a)
    for i in range(2):
        ref = _simulate_loop(P, b[i], a[i], 300)
        np.testing.assert_allclose(z[i], ref, rtol=0, atol=1e-12 * np.max(np.abs(ref)))
    # order 0 and a loop without control give the open loop
    z0, _ = so.closed_loop_from_markov(Y, np.zeros((1, 1)), np.zeros((1, 0)))
    np.testing.assert_array_equal(z0[0], Y[1, 0])
    with pytest.raises(ValueError, match="Y must have shape"):
        so.closed_loop_from_markov(Y[0], b, a)
    with pytest.raises(ValueError, match="do not match"):
        so.closed_loop_from_markov(Y, b, a[:, :1])


def test_closed_loop_of_an_unstable_controller_in_a_stable_loop():
    # the H2-optimal controller of this plant has a pole at 1.073 (the loop is stable): its
    # impulse response grows like 1.073^k, e^70 over the record, so the loop cannot be had
    # from the controller's Markov parameters; stepped as a state space it is exact
    from flowctl.controllers import LTIController
    from flowctl.design import h2_optimal

    P = _plant(seed=11, n=4)
    N = 1000
    K = LTIController(h2_optimal(P, rho=0.01).controller).sys
    assert np.max(np.abs(np.linalg.eigvals(K.A))) > 1.07
    z, u = so.closed_loop_from_controller_ss(_markov(P, N), K.A, K.B, K.C, K.D)
    ref = _simulate_loop(P, None, None, N, K=K)
    assert np.max(np.abs(ref[-100:])) < 1e-6 * np.max(np.abs(ref))     # the loop decays
    np.testing.assert_allclose(z[0], ref, rtol=0, atol=1e-11 * np.max(np.abs(ref)))
    assert z.shape == u.shape == (1, N)
    # a low-order controller gives the loop of closed_loop_from_markov
    b, a = np.array([0.2, -0.1, 0.05]), np.array([0.3, -0.2])
    from flowctl.controllers import discrete_controller
    K2 = control.ss(discrete_controller(b, a, P.dt))
    z2, _ = so.closed_loop_from_controller_ss(_markov(P, 300), K2.A, K2.B, K2.C, K2.D)
    z1, _ = so.closed_loop_from_markov(_markov(P, 300), b[None], a[None])
    np.testing.assert_allclose(z2, z1, rtol=0, atol=1e-12 * np.max(np.abs(z1)))
    with pytest.raises(ValueError, match="SISO"):
        so.closed_loop_from_controller_ss(_markov(P, 300), K2.A, np.ones((2, 2)), K2.C, K2.D)


def test_search_treats_a_growing_response_as_infeasible():
    t = np.arange(2000) * 0.5
    z_unc = np.exp(-t / 50.0) * np.sin(0.1 * t)
    # a slowly growing response from a tiny amplitude has far less energy in the record
    # than the uncontrolled one: as a cost it would be the best; it must be infeasible
    growing = 1e-3 * np.exp(t / 400.0) * np.sin(0.1 * t)
    h, ok, v = so.h2_verdict(growing, z_unc, 0.5, 1e-3)
    assert not ok and h == float("inf") and v["growth"] > 1
    assert np.sum(growing ** 2) < np.sum(z_unc ** 2)
    h, ok, _ = so.h2_verdict(z_unc, z_unc, 0.5, 1e-3)
    assert ok and h == pytest.approx(1.0, rel=1e-12)


def test_search_order_beats_its_starts_on_a_small_plant():
    P = _plant(seed=2)
    Y = _markov(P, 400)
    fun = so.markov_cost(Y, Y[1, 0], 0.5, 1e-3, 1)
    starts = so.starts_for_order(1, [(np.array([0.05, 0.0]), np.array([0.0]))],
                                 (np.array([-0.05]), np.array([])))
    # the lower-order optimum padded with zeros is the same controller
    np.testing.assert_array_equal(starts, [[-0.05, 0.0, 0.0], [0.05, 0.0, 0.0]])
    c0, ok0 = fun(starts)
    opt = dict(study.DEFAULTS["optimum"], max_evals=200, polish_evals=60)
    r = so.search_order(fun, 1, starts, opt)
    c, ok = fun(r["x"][None])
    assert ok[0] and c[0] == r["h2"] and r["h2"] < np.min(c0[ok0]) * 0.999
    np.testing.assert_array_equal(np.concatenate([r["b"], r["a"]]), r["x"])


def test_distance_to_the_flow_optimum():
    opt = {0: 0.5, 1: 0.4}
    row = {"order": 0, "stable_in_flow": True, "h2_normalized_flow": 0.7}
    assert rep.distance_to_optimum(row, opt) == pytest.approx(0.4, rel=1e-15)
    assert rep.distance_to_optimum(dict(row, order=1), opt) == pytest.approx(0.75, rel=1e-15)
    assert rep.distance_to_optimum(dict(row, stable_in_flow=False), opt) == float("inf")
    assert rep.distance_to_optimum(dict(row, order=2), opt) is None
    assert rep.distance_to_optimum(dict(row, stable_in_flow=None), opt) is None


def test_kp_on_era_matches_a_brute_force_scan():
    sys_ = _plant(3)
    F, Re = 0.3, 1.0
    r = sr.kp_on_era(sys_, F, Re)
    assert r["rho"] < 1.0
    z = np.exp(1j * F * Re * sys_.dt)
    G = sys_.C @ np.linalg.solve(z * np.eye(6) - sys_.A, sys_.B)
    ks = np.linspace(-20, 20, 40001)
    mag = np.abs(G[1, 0] + G[1, 1] * ks * G[0, 0] / (1 - ks * G[0, 1]))
    Acl = sys_.A[None] + ks[:, None, None] * np.outer(sys_.B[:, 1], sys_.C[0])[None]
    ok = np.max(np.abs(np.linalg.eigvals(Acl)), axis=1) <= 1.0 - 1e-3   # the same margin
    best = np.min(mag[ok])
    assert r["rho"] <= 1.0 - 1e-3
    # the optimum lies on the margin here; the scan's step is 1e-3
    assert r["ratio"] * abs(G[1, 0]) <= best * (1 + 1e-4)


def test_era_markov_reproduces_python_control():
    sys_ = _plant(1)
    Y = sr.era_markov(sys_, 30)
    _, h = control.impulse_response(sys_, T=np.arange(30) * sys_.dt)
    np.testing.assert_allclose(Y, h * sys_.dt, atol=1e-12)   # conventions: dt * yout


def test_fit_rom_recovers_a_tiny_input_operator():
    # dq/dt = A q + B a with |a| ~ 1e-5 |q|: a common ridge parameter would shrink B away;
    # the block-wise relative ridge recovers it (known A, B)
    A = np.array([[-0.01, 0.05], [-0.05, -0.01]])
    B = np.array([[2.0e4], [-1.0e4]])
    dt, n = 0.5, 4000
    t = np.arange(n) * dt
    a = 1e-5 * (np.sin(0.031 * t) + 0.5 * np.cos(0.017 * t))
    from scipy.integrate import solve_ivp

    sol = solve_ivp(lambda tt, q: A @ q + B[:, 0] * 1e-5 * (np.sin(0.031 * tt) + 0.5 *
                    np.cos(0.017 * tt)), (0, t[-1]), [1.0, 0.0], t_eval=t, rtol=1e-11,
                    atol=1e-13)
    # an uncontrolled window (free response, a = 0) and a forced one, as in the study
    run = {"Q_unc": _free(A, np.array([0.0, 1.0]), dt, 400), "Q_ctrl": sol.y, "U_ctrl": a,
           "C": np.eye(2)}
    rom = sr.fit_rom([run], dt, 1e-8)
    np.testing.assert_allclose(rom["A"], A, atol=2e-5)
    np.testing.assert_allclose(rom["B"], B, rtol=2e-3)


def _free(A, q0, dt, n):
    import scipy.linalg

    M = scipy.linalg.expm(A * dt)
    out = [q0]
    for _ in range(n - 1):
        out.append(M @ out[-1])
    return np.array(out).T


def test_window_metrics_of_a_pure_sine():
    T, dt, amp = 140.0, 0.5, 3.0
    t = np.arange(0, 1400 + dt / 2, dt)
    z = amp * np.sin(2 * np.pi * t / T)
    scale = amp * 4 * T
    m = sr.window_metrics(z, dt, T, 4, scale)
    # int (amp sin)^2 over 4 periods = 2 T amp^2
    assert m["J1"] == pytest.approx(2 * T * amp ** 2 / scale ** 2, rel=1e-4)
    assert m["J2"] < 1e-12 and m["A"] == pytest.approx(amp, rel=1e-3)


# ----------------------------------------------------------------------------- quick preset
@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("blasius_quick")
    metrics = study.run_study("quick", out)
    return out, metrics


def test_quick_study_metrics_equal_the_stored_copy(quick_run, stored_quick_metrics):
    # tests/data/quick_metrics_blasius.json: the quick preset's metrics recorded with the
    # study as it was before it moved onto the study framework (same numbers since)
    stored_quick_metrics("blasius", quick_run[1])


def test_quick_study_writes_every_artefact(quick_run):
    out, metrics = quick_run
    for name in ("config.toml", "config.json", "report.md", "report.html", "metrics.json"):
        assert (out / name).is_file(), name
    cfg, origin, _ = study.load_study_config(str(out / "config.toml"))
    assert cfg == json.loads((out / "config.json").read_text())["config"]
    for step in ("impulse_w", "impulse_a", "era", "baseline_K0", "h2_optimal", "developed_F0",
                 "controlled_F0", "episode1", "episode2", "rom_F0", "rom_episode1",
                 "design_K0", "design_K1", "design_K2", "clir_design_K0", "clir_baseline_K0",
                 "flow_kp0", "sensor_K0", "clir_sensor_K0", "flow_optimum_K0",
                 "flow_optimum_K2", "clir_optimum_K1", "accept_K1_ep1", "h2_robust",
                 "clir_h2_robust", "probes_w", "probes_a", "sensor_neighbours_K0",
                 "sensor_neighbours_K2", "sensor_position_K1", "sensor_accept_K2"):
        assert (out / "data" / f"{step}.npz").is_file(), step
        assert (out / "data" / f"{step}.json").is_file(), step
    for fig in ("impulse_responses", "kp_sweep", "bode_proportional", "bode_designs",
                "bode_sensor", "closed_loop_impulse", "energy_fields", "rms_u_y1",
                "design_losses", "bode_optimum", "design_episodes"):
        for ext in ("png", "pdf"):
            assert (out / "figures" / f"{fig}.{ext}").stat().st_size > 1000, (fig, ext)
    for tab in ("h2_table", "controllers", "sensor_table", "era_fit", "frequency_roms",
                "kp_sweep", "flow_runs", "design_episodes", "band_response",
                "sensor_neighbours"):
        for ext in ("md", "csv"):
            assert (out / "tables" / f"{tab}.{ext}").is_file(), (tab, ext)
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 9
    md = (out / "report.md").read_text()
    assert "0.4616" in md and "0.3578" in md and "0.1956" in md   # the paper's values beside
    assert "Wall time of the study" in md and "flow time" in md
    m = json.loads((out / "metrics.json").read_text())
    for k in ("wall_time_s", "flow_time_units", "era_fit_error", "controllers",
              "safeguard_fired", "sensor_neighbours", "design_starts"):
        assert k in m
    # margins on the ERA-ROM loop beside every fixed-order controller
    h2csv = (out / "tables" / "h2_table.csv").read_text().splitlines()[0]
    assert "margins ERA + systune" in h2csv and "margins ROM design" in h2csv
    assert {"gain_margin", "phase_margin"} <= set(m["controllers"][1])
    # the probe at the original sensor position is the flow's own feedback sensor, bit for bit
    from flowctl.runstore import RunStore

    st = RunStore(out, resume=True)
    for probe, imp in (("probes_w", "impulse_w"), ("probes_a", "impulse_a")):
        np.testing.assert_array_equal(st.load(probe)[0]["y_probe"][0], st.load(imp)[0]["y"][0])
    assert m["flow_time_units"] > 5000
    names = [c["name"] for c in m["controllers"]]
    for n in ("uncontrolled", "ERA+systune K0", "ROM design K0", "ROM design K1",
              "ROM design K2", "H2-optimal (ERA-ROM)"):
        assert n in names
    for c in m["controllers"]:
        for k in ("name", "method", "order", "sample_time", "b", "a", "h2_normalized_flow",
                  "stable_in_flow"):
            assert k in c
        if c["stable_in_flow"] is False:   # unstable controllers are reported with evidence
            assert c["evidence"] and c["h2_normalized_flow"] == "inf"


def test_quick_study_numbers(quick_run):
    out, metrics = quick_run
    from flowctl.norms import normalized_h2
    from flowctl.runstore import RunStore

    by = {c["name"]: c for c in metrics["controllers"]}
    assert by["uncontrolled"]["h2_normalized_flow"] == pytest.approx(1.0)
    k0 = by["ROM design K0"]
    assert k0["stable_in_flow"] is True
    assert 0.0 < k0["h2_normalized_flow"] < 1.0
    # the reported value is the paper's H2/H2,0 of the stored flow responses
    st = RunStore(out, resume=True)
    z = st.load("clir_design_K0")[0]["y"][1]
    z0 = st.load("impulse_w")[0]["y"][1]
    cdt = json.loads((out / "config.json").read_text())["config"]["impulse"]["sample_dt"]
    assert normalized_h2(z, z0, cdt) == pytest.approx(k0["h2_normalized_flow"], rel=1e-12)
    # the ERA-ROM reproduces the flow's Markov parameters (paper's appendix-A figure)
    assert metrics["era_fit_error"] < 1e-2


def test_quick_study_flow_optimum(quick_run):
    out, m = quick_run
    by = {c["name"]: c for c in m["controllers"]}
    opt = {o["order"]: o for o in m["flow_optimum"]}
    assert sorted(opt) == [0, 1, 2]
    for n, o in opt.items():
        for k in ("order", "h2_normalized_flow", "b", "a", "flow_runs", "flow_time"):
            assert k in o
        assert len(o["b"]) == n + 1 and len(o["a"]) == n and o["stable_in_flow"] is True
        # the search's evaluator is the flow's exact closed loop: the verifying flow run of
        # the optimum gives the same H2 to round-off
        assert o["h2_normalized_flow"] == pytest.approx(o["h2_search"], rel=1e-9)
        assert o["flow_runs"] == 1 and o["flow_time"] > 0
        # no design of the order beats the optimum (each was a start of its search)
        for name in (f"ERA+systune K{n}", f"ROM design K{n}"):
            assert o["h2_normalized_flow"] <= by[name]["h2_normalized_flow"] * (1 + 1e-9)
            assert by[name]["distance_to_flow_optimum"] == pytest.approx(
                by[name]["h2_normalized_flow"] / o["h2_normalized_flow"] - 1, rel=1e-12)
    # the order-n search starts from the order n-1 optimum (the same controller, padded)
    assert opt[2]["h2_normalized_flow"] <= opt[1]["h2_normalized_flow"] * (1 + 1e-12)
    assert opt[1]["h2_normalized_flow"] <= opt[0]["h2_normalized_flow"] * (1 + 1e-12)
    # the stable bound: stable in the flow and no worse than the best fixed order
    rb = by["H2-optimal robust (ERA-ROM)"]
    assert rb["stable_in_flow"] is True
    assert rb["h2_normalized_flow"] <= min(o["h2_normalized_flow"] for o in opt.values())
    # regression values of the quick preset (measured with this code, 2-core machine): a
    # change of the flow's numerics or of the searches shows here, not only in a band
    assert opt[0]["h2_normalized_flow"] == pytest.approx(0.971969, rel=1e-4)
    assert opt[1]["h2_normalized_flow"] == pytest.approx(0.919343, rel=1e-3)
    assert opt[2]["h2_normalized_flow"] == pytest.approx(0.891688, rel=1e-3)
    assert rb["h2_normalized_flow"] == pytest.approx(0.537525, rel=1e-3)
    lo, hi = opt[0]["bracket"]
    assert lo <= opt[0]["b"][0] <= hi and 0.5 * (hi - lo) <= 0.01 * abs(opt[0]["b"][0])
    csv = (out / "tables" / "h2_table.csv").read_text().splitlines()
    assert "flow optimum" in csv[0] and "ROM design to optimum" in csv[0]


def test_quick_study_rom_design_is_no_worse_than_its_baseline(quick_run):
    _, m = quick_run
    by = {c["name"]: c for c in m["controllers"]}
    ep = m["design_episodes"]
    assert ep, "the adaptive episodes ran"
    opt = {o["order"]: o["h2_normalized_flow"] for o in m["flow_optimum"]}
    starts = {s["order"]: s for s in m["design_starts"]}
    for n in (0, 1, 2):
        d, b = by[f"ROM design K{n}"], by[f"ERA+systune K{n}"]
        assert d["stable_in_flow"] is True
        assert d["h2_normalized_flow"] <= b["h2_normalized_flow"] * 1.01
        rows = [r for r in ep if r["order"] == n]
        # episode 1 deploys the start: the feasible candidate with the lowest flow H2 (the
        # ERA + systune design or the order below's design embedded), named in the metrics
        feasible = [c for c in starts[n]["candidates"] if c["feasible"]]
        assert starts[n]["start"] == min(feasible, key=lambda c: c["h2_flow"])["name"]
        assert rows[0]["h2_deployed"] == pytest.approx(
            min(c["h2_flow"] for c in feasible), rel=1e-9)
        if n > 0:
            assert [c["name"] for c in starts[n]["candidates"]] == [
                "ERA+systune", f"embedded ROM design K{n - 1}"]
        # every accepted step lowers (or keeps) the flow H2; the ROM design itself (one
        # pass, before the flow's guard) is within 1 % of the baseline and 2 % of the flow
        # optimum: the cost (band weighted like the H2 norm, broadband term), not the
        # guard, keeps it there
        assert rows[0]["h2_rom_design"] <= b["h2_normalized_flow"] * 1.01
        assert rows[0]["h2_rom_design"] <= opt[n] * 1.02
        for r in rows:
            assert r["h2_accepted"] <= r["h2_deployed"]
        assert d["h2_normalized_flow"] == pytest.approx(rows[-1]["h2_accepted"], rel=1e-9)
    # control must pay: the ERA + systune K2 measured 0.9011 on this preset; the ROM design
    # of order 2 must beat no control (1) by at least half that gain (0.95)
    assert by["ROM design K2"]["h2_normalized_flow"] <= 0.95


def test_quick_study_resume_recomputes_nothing(quick_run):
    out, first = quick_run
    again = study.run_study("quick", out, resume=True)
    assert again["steps_computed"] == []
    assert again["flow_time_units_this_invocation"] == 0.0
    assert again["flow_time_units"] == pytest.approx(first["flow_time_units"])
    # the study's wall time includes the first invocation
    assert again["wall_time_s"] == pytest.approx(first["wall_time_s"]
                                                 + again["wall_time_this_invocation_s"])
    a = {c["name"]: c["h2_normalized_flow"] for c in first["controllers"]}
    b = {c["name"]: c["h2_normalized_flow"] for c in again["controllers"]}
    assert a == b


def test_flow_evaluator_agrees_with_the_markov_evaluator_on_the_coarse_grid():
    # the two evaluators of the flow optimum: closed-loop runs in the flow, and the exact
    # closed loop of the flow's measured open-loop responses; on a short record of the
    # coarse grid (every loop counted as decayed: tail_tol 1) they agree to round-off
    cfg, _, flow = study.load_study_config("quick")
    fd, dt = flow.to_dict(), cfg["impulse"]["sample_dt"]
    t_end = 150.0
    Y = np.stack([sf.run_impulse(fd, j, t_end, dt)[0]["y"] for j in (0, 1)], axis=1)
    z_unc = Y[1, 0]
    X = np.array([[5e-4, -5.7e-4, 0.999], [2e-3, 0.0, 0.0], [0.5, 0.0, 0.0]])
    hm, okm = so.markov_cost(Y, z_unc, dt, 1.0, 1)(X)
    fun = so.flow_cost(fd, z_unc, Y.shape[2], dt, 1.0, 1, 1)
    hf, okf = fun(X)
    np.testing.assert_array_equal(okm, okf)
    # measured: 3e-11 at the two small gains, 1.5e-8 at the gain 0.5, which amplifies the
    # solver's round-off (its H2 is 1.22, the loop is strongly excited)
    np.testing.assert_allclose(hf[:2], hm[:2], rtol=1e-9)
    np.testing.assert_allclose(hf[2], hm[2], rtol=1e-7)
    assert hm[2] > 1.2
    assert fun.runs == 3
