"""Sensor position judged by the flow's H2 at neighbouring probes, on a plant with known loops.

The plant is a three-state discrete system whose Markov parameters follow from its matrices
(flowctl.cases.blasius.study_rom.era_markov); a "probe" is another output row. Its closed
loops are checked against python-control's interconnection (the same rule the study uses
in the flow).
"""

import control as ct
import numpy as np
import pytest

from flowctl.cases.blasius import study_sensor as ss
from flowctl.cases.blasius.study_rom import era_markov
from flowctl.norms import h2_norm

DT = 1.0
N = 400


def _plant(cy: list[float]) -> ct.StateSpace:
    # x1: the disturbance's mode, x2: actuator mode; z sees x1; y_fb = cy . x
    A = np.array([[0.9, 0.0, 0.0], [0.0, 0.5, 0.0], [0.3, 0.4, 0.7]])
    B = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    C = np.array([cy, [0.0, 0.0, 1.0]])
    return ct.ss(A, B, C, np.zeros((2, 2)), DT)


def _cfg() -> dict:
    return {"impulse": {"sample_dt": DT}, "h2": {"tail_tol": 1e-3},
            "optimum": {"scan_points": 21, "scan_span": 4.0, "rel_tol": 0.01, "max_evals": 60,
                        "polish_evals": 60, "popsize": 0, "step_rel": [0.2], "seed": 0}}


def test_positions_skip_the_wall_and_keep_the_original_first():
    pos, lab = ss.neighbour_positions((10.0, 1.0), 2.0, 0.6, moved=[(11.0, 1.2)])
    assert lab[0] == "original" and tuple(pos[0]) == (10.0, 1.0)
    assert "y-2" not in lab and "y-1" in lab          # 1 - 2 * 0.6 < 0: below the wall
    assert lab[-1] == "moved 0" and tuple(pos[-1]) == (11.0, 1.2)
    with pytest.raises(ValueError, match="hx and hy"):
        ss.neighbour_positions((10.0, 1.0), 0.0, 0.6)


def test_probe_markov_replaces_the_feedback_row():
    Y = era_markov(_plant([0.0, 0.0, 1.0]), N)
    Yb = era_markov(_plant([1.0, 0.0, 0.0]), N)
    Yp = ss.probe_markov(Y, Yb[0, 0], Yb[0, 1])
    np.testing.assert_array_equal(Yp[0], Yb[0])
    np.testing.assert_array_equal(Yp[1], Y[1])
    with pytest.raises(ValueError, match="y_w and y_a"):
        ss.probe_markov(Y, Yb[0, 0][:-1], Yb[0, 1])


def test_a_better_probe_is_found_and_the_original_is_optimal_among_copies():
    # the original sensor sees z itself (x3, the sum of both paths); the probe that sees
    # the disturbance mode x1 alone (feed-forward information, no actuator path) lets
    # an order-0 gain cancel more: its re-tuned H2 must be lower
    Y = era_markov(_plant([0.0, 0.0, 1.0]), N)
    good = era_markov(_plant([1.0, 0.0, 0.05]), N)
    probes_w = {"probes": np.array([[0.0, 1.0], [1.0, 1.0], [2.0, 1.0]]),
                "y_probe": np.stack([Y[0, 0], good[0, 0], Y[0, 0]])}
    probes_a = {"probes": probes_w["probes"],
                "y_probe": np.stack([Y[0, 1], good[0, 1], Y[0, 1]])}
    labels = ["original", "x+1", "x-1"]
    k = -0.2
    arr, meta = ss.step_sensor_neighbours(Y, probes_w, probes_a, labels,
                                          {"K0": (0, [k], [])}, {0: ([k], [])}, _cfg())
    # the fixed controller at the original position: the closed loop a = k y_fb built
    # from the plant's matrices, its H2 by Lyapunov (flowctl.norms.h2_norm)
    P = _plant([0.0, 0.0, 1.0])
    A = P.A + k * P.B[:, 1:2] @ P.C[0:1]
    Tz = ct.ss(A, P.B[:, 0:1], P.C[1:2], 0, DT)
    h_ref = h2_norm(Tz) / h2_norm(P[1, 0])
    assert arr["h2_fixed"][0, 0] == pytest.approx(h_ref, rel=1e-6)
    assert arr["h2_fixed"][0, 0] == pytest.approx(arr["h2_fixed"][2, 0], rel=1e-12)
    assert arr["h2_tuned"][1, 0] < arr["h2_tuned"][0, 0]
    assert meta["best"]["0"]["label"] == "x+1"
    assert meta["best"]["0"]["original_optimal"] is False
    # without the better probe the original (tied with its copy) is optimal
    arr2, meta2 = ss.step_sensor_neighbours(
        Y, {"probes": probes_w["probes"][[0, 2]], "y_probe": probes_w["y_probe"][[0, 2]]},
        {"probes": probes_a["probes"][[0, 2]], "y_probe": probes_a["y_probe"][[0, 2]]},
        ["original", "x-1"], {"K0": (0, [k], [])}, {0: ([k], [])}, _cfg())
    assert meta2["best"]["0"]["original_optimal"] is True


def test_move_positions_lie_on_the_line_of_each_move():
    pos, lab = ss.move_positions((10.0, 1.0), {2: (12.0, 2.0), 0: (9.0, 1.0)}, [0.5, 1.0])
    assert lab == ["K0 move 0.5", "K0 move 1", "K2 move 0.5", "K2 move 1"]
    np.testing.assert_allclose(pos, [[9.5, 1.0], [9.0, 1.0], [11.0, 1.5], [12.0, 2.0]])


def _probe_set(rows: list[list[float]]):
    # probes with the feedback sensor sensing cy . x of the three-state plant
    ys = [era_markov(_plant(cy), N) for cy in rows]
    pos = np.array([[10.0 + i, 1.0] for i in range(len(rows))])
    return ({"probes": pos, "y_probe": np.stack([y[0, 0] for y in ys])},
            {"probes": pos, "y_probe": np.stack([y[0, 1] for y in ys])})


def _h2_gain(cy: list[float], k: float) -> float:
    # the closed loop a = k y_fb from the plant's matrices, H2 by Lyapunov, normalised
    P = _plant(cy)
    Tz = ct.ss(P.A + k * P.B[:, 1:2] @ P.C[0:1], P.B[:, 0:1], P.C[1:2], 0, DT)
    return h2_norm(Tz) / h2_norm(P[1, 0])


def test_the_flow_accepts_the_best_point_of_the_sensor_moves():
    # the joint move goes from the sensor at x3 towards the disturbance mode x1 with the
    # gain changed along; the position move goes the same way with the gain held. At each
    # fraction the exact H2 of that position and gain (brute force by Lyapunov) decides;
    # the step must return the point with the lowest of them
    Y = era_markov(_plant([0.0, 0.0, 1.0]), N)
    rows = [[0.0, 0.0, 1.0], [0.5, 0.0, 0.6], [1.0, 0.0, 0.2]]
    labels = ["original", "K0 move 0.5", "K0 move 1", "K0 position move 0.5",
              "K0 position move 1"]
    pw, pa = _probe_set(rows + rows[1:])
    k0, k1 = -0.2, -0.6
    arr, meta = ss.step_sensor_accept(Y, pw, pa, labels, 0, [k0], [],
                                      {"joint": ([k1], []), "position": ([k0], [])},
                                      [0.5, 1.0], _cfg())
    want = [[_h2_gain(rows[0], k0), _h2_gain(rows[1], 0.5 * (k0 + k1)), _h2_gain(rows[2], k1)],
            [_h2_gain(rows[0], k0), _h2_gain(rows[1], k0), _h2_gain(rows[2], k0)]]
    np.testing.assert_allclose(arr["h2"], want, rtol=1e-6)
    # here half the joint move beats both its ends and the position move (0.394 / 0.724 /
    # 0.574 joint)
    assert np.argmin(want[0]) == 1 and want[0][1] < min(want[1])
    assert meta["move"] == "joint" and meta["lam"] == 0.5 and meta["pays"] is True
    assert meta["h2_from"] == pytest.approx(want[0][0])
    assert meta["h2_full"] == pytest.approx({"joint": want[0][2], "position": want[1][2]})
    np.testing.assert_allclose(arr["position"], pw["probes"][1])
    assert arr["b"][0] == pytest.approx(0.5 * (k0 + k1))
    # moves that only hurt (towards sensors that see less) are refused: fraction 0 kept
    worse = [[0.0, 0.0, 1.0], [0.0, 0.0, 0.7], [0.0, 0.0, 0.3]]
    pw2, pa2 = _probe_set(worse + worse[1:])
    arr2, meta2 = ss.step_sensor_accept(Y, pw2, pa2, labels, 0, [-0.9], [],
                                        {"joint": ([0.5], []), "position": ([-0.9], [])},
                                        [0.5, 1.0], _cfg())
    want2 = [_h2_gain(worse[0], -0.9), _h2_gain(worse[1], -0.2), _h2_gain(worse[2], 0.5)]
    np.testing.assert_allclose(arr2["h2"][0], want2, rtol=1e-6)
    assert want2[0] < min(want2[1:]) and want2[0] < np.min(arr2["h2"][1, 1:])
    assert meta2["lam"] == 0.0 and meta2["move"] == "" and meta2["pays"] is False
    np.testing.assert_allclose(arr2["position"], pw2["probes"][0])
    assert arr2["b"][0] == -0.9


def test_results_per_order_join_into_the_single_call():
    # two orders re-tuned in separate calls (the study runs them in parallel) and joined
    # must equal one call with both
    Y = era_markov(_plant([0.0, 0.0, 1.0]), N)
    pw, pa = _probe_set([[0.0, 0.0, 1.0], [1.0, 0.0, 0.05], [0.5, 0.0, 0.6]])
    labels = ["original", "x+1", "x-1"]
    ctrl = {"K0": (0, [-0.2], []), "K1": (1, [-0.2, 0.05], [-0.3])}
    opt = {0: ([-0.2], []), 1: ([-0.2, 0.05], [-0.3])}
    whole = ss.step_sensor_neighbours(Y, pw, pa, labels, ctrl, opt, _cfg())
    parts = [ss.step_sensor_neighbours(Y, pw, pa, labels, ctrl, {0: opt[0]}, _cfg()),
             ss.step_sensor_neighbours(Y, pw, pa, labels, {}, {1: opt[1]}, _cfg())]
    arr, meta = ss.merge_neighbours(parts)
    assert meta == whole[1]
    assert set(arr) == set(whole[0])
    for k in arr:
        np.testing.assert_array_equal(arr[k], whole[0][k])
    with pytest.raises(ValueError, match="disjoint"):
        ss.merge_neighbours([parts[0], parts[0]])
