"""Bad-input table of flowctl.cases.blasius.study_sensor: NaN, text for numbers and positions
or Markov parameters of the wrong shape are refused naming the argument (before, NaN went
through into the probe positions and the Markov parameters, and a wrong shape failed with
an unpacking or index error)."""

from __future__ import annotations

import numpy as np
import pytest

from flowctl.cases.blasius import study_sensor as S
from tests.bad_input import check, table, uncovered

NAN = float("nan")
XY = np.array([(x, y) for x in np.linspace(0.0, 1.0, 5) for y in np.linspace(0.0, 1.0, 5)])
Y = np.zeros((2, 2, 10))
Z = np.zeros(10)
PROBES = {"probes": np.array([[1.0, 1.0], [NAN, 1.0]]), "y_probe": np.zeros((2, 10))}
FINE = {"probes": np.array([[1.0, 1.0], [1.1, 1.0]]), "y_probe": np.zeros((2, 10))}
CFG = {"impulse": {"sample_dt": 1.0}, "h2": {"tail_tol": 1e-6}, "optimum": {}}

ROWS = [
    ("local_spacing", lambda: S.local_spacing(XY, NAN, 0.5), ValueError, "x0"),
    ("local_spacing", lambda: S.local_spacing(XY, 0.5, "0.5"), TypeError, "y0"),
    ("local_spacing", lambda: S.local_spacing(np.vstack([XY, [NAN, 0.2]]), 0.5, 0.5),
     ValueError, "xy"),
    ("local_spacing", lambda: S.local_spacing(XY[:, :1], 0.5, 0.5), ValueError, "xy"),
    ("neighbour_positions", lambda: S.neighbour_positions([NAN, 1.0], 0.1, 0.1),
     ValueError, "position"),
    ("neighbour_positions", lambda: S.neighbour_positions([1.0, 1.0, 2.0], 0.1, 0.1),
     ValueError, "position"),
    ("neighbour_positions", lambda: S.neighbour_positions([1.0, 1.0], "0.1", 0.1),
     TypeError, "hx"),
    ("neighbour_positions", lambda: S.neighbour_positions([1.0, 1.0], 0.1, -0.1),
     ValueError, "hx and hy"),
    ("neighbour_positions", lambda: S.neighbour_positions([1.0, 1.0], 0.1, 0.1,
                                                          moved=[[NAN, 1.0]]),
     ValueError, r"moved\[0\]"),
    ("neighbour_positions", lambda: S.neighbour_positions([1.0, 1.0], 0.1, 0.1,
                                                          moved=[[1.0, 1.0, 1.0]]),
     ValueError, r"moved\[0\]"),
    ("probe_markov", lambda: S.probe_markov(np.zeros((2, 10)), Z, Z), ValueError, "Y"),
    ("probe_markov", lambda: S.probe_markov(np.zeros((3, 2, 10)), Z, Z), ValueError, "Y"),
    ("probe_markov", lambda: S.probe_markov(Y + NAN, Z, Z), ValueError, "Y"),
    ("probe_markov", lambda: S.probe_markov(Y, Z + NAN, Z), ValueError, "y_w"),
    ("probe_markov", lambda: S.probe_markov(Y, Z, Z[:5]), ValueError, "y_a"),
    ("step_sensor_neighbours", lambda: S.step_sensor_neighbours(Y, PROBES, FINE, ["a", "b"],
                                                                {}, {}, CFG),
     ValueError, "probes_w"),
    ("step_sensor_neighbours", lambda: S.step_sensor_neighbours(Y, FINE, FINE, ["a"], {}, {},
                                                                CFG),
     ValueError, "labels"),
    ("neighbour_positions", lambda: S.neighbour_positions([1.0, 1.0], 0.1, 0.1,
                                                          moved=[[1.0, 1.2]],
                                                          moved_labels=["a", "b"]),
     ValueError, "moved_labels"),
    ("move_label", lambda: S.move_label("1", 0.5), TypeError, "order"),
    ("move_label", lambda: S.move_label(1, NAN), ValueError, "fraction"),
    ("move_positions", lambda: S.move_positions([NAN, 1.0], {0: [1.0, 1.0]}, [0.5]),
     ValueError, "position"),
    ("move_positions", lambda: S.move_positions([1.0, 1.0], {0: [1.0, NAN]}, [0.5]),
     ValueError, r"moved\[0\]"),
    ("move_positions", lambda: S.move_positions([1.0, 1.0], {0: [1.0, 1.2]}, [0.0, 1.0]),
     ValueError, "fractions"),
    ("move_label", lambda: S.move_label(1, 0.5, "other"), ValueError, "move"),
    ("merge_neighbours", lambda: S.merge_neighbours([]), ValueError, "parts"),
    ("step_sensor_accept", lambda: S.step_sensor_accept(Y, FINE, FINE, ["a"], 0, [1.0], [],
                                                        {"joint": ([1.0], [])}, [1.0], CFG),
     ValueError, "labels"),
    ("step_sensor_accept", lambda: S.step_sensor_accept(Y, FINE, FINE, ["a", "b"], 0,
                                                        [1.0, 2.0], [], {}, [1.0], CFG),
     ValueError, "b0, a0"),
    ("step_sensor_accept", lambda: S.step_sensor_accept(Y, FINE, FINE, ["a", "b"], 0, [1.0],
                                                        [], {"joint": ([1.0, 2.0], [])},
                                                        [1.0], CFG),
     ValueError, "joint move"),
    ("step_sensor_accept", lambda: S.step_sensor_accept(Y, FINE, FINE, ["a", "b"], 0, [1.0],
                                                        [], {}, [1.0], CFG),
     ValueError, "moves"),
    ("step_sensor_accept", lambda: S.step_sensor_accept(Y, FINE, FINE, ["a", "b"], 0, [1.0],
                                                        [], {"both": ([1.0], [])}, [1.0],
                                                        CFG),
     ValueError, "moves"),
    ("step_sensor_accept", lambda: S.step_sensor_accept(Y, FINE, FINE, ["a", "b"], 0, [1.0],
                                                        [], {"joint": ([1.0], [])}, [1.5],
                                                        CFG),
     ValueError, "fractions"),
    ("step_sensor_accept", lambda: S.step_sensor_accept(Y, FINE, FINE, ["original", "b"], 0,
                                                        [1.0], [], {"joint": ([1.0], [])},
                                                        [1.0], CFG),
     ValueError, "K0 move 1"),
]


@pytest.mark.parametrize(("call", "exc", "match"), table(ROWS))
def test_bad_input_is_refused_by_name(call, exc, match):
    check(call, exc, match)


def test_every_public_function_has_a_row():
    assert uncovered("flowctl.cases.blasius.study_sensor", ROWS) == set()


def test_good_input_still_passes():
    pts, labels = S.neighbour_positions([1.0, 1.0], 0.1, 0.2, moved=[[1.5, 1.0]])
    assert labels[0] == "original" and labels[-1] == "moved 0"
    np.testing.assert_allclose(pts[-1], [1.5, 1.0])
    assert S.local_spacing(XY, 0.5, 0.5) == (0.25, 0.25)
