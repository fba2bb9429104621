"""The adaptive loop of the Blasius ROM designs (deploy, add the data, refit, redesign).

A three-state linear plant stands in for the flow at one design frequency: an undamped
oscillator (q1, q2: the disturbance wave, seen by the feedback sensor y_fb = q1) and a damped
state q3 driven by the actuation (z = q1 + q3). The first ROM is fitted to a
run without actuation (as a frequency-specific ROM of the flow holds nothing of a loop its
data never saw), so its input operator B is wrong and its prediction of a dynamic
controller's loop is off. The adaptive loop deploys that dynamic controller, adds its run and
refits: the ROM then predicts the loop. The flow runs are replaced by exact simulations of
the plant (monkeypatched), the study's runner by a stub that runs each step inline.
"""

import copy

import numpy as np
import pytest
import scipy.linalg

from flowctl.cases.blasius import study
from flowctl.cases.blasius import study_adaptive as sa
from flowctl.cases.blasius import study_rom as sr

DT = 0.1
OMEGA = 2.0
T_AFTER = 6 * 2 * np.pi / OMEGA
A_TRUE = np.array([[0.0, -OMEGA, 0.0], [OMEGA, 0.0, 0.0], [0.5, 0.0, -0.5]])
B_TRUE = np.array([[0.0], [0.0], [1.0]])
C_TRUE = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 1.0]])
Q0 = np.array([1.0, 0.0, 0.0])


def _simulate(b: np.ndarray, a: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """States (3, n + 1) and actuation (n + 1,) of the plant under a = K(z) y_fb, ZOH at DT."""
    Ad = scipy.linalg.expm(A_TRUE * DT)
    Bd = _zoh_input()
    q = Q0.copy()
    us = [0.0] * len(a)                       # past outputs of the controller: a_{k-i}
    yh = [0.0] * (len(b) - 1)                 # past inputs y_{k-i}
    Q, U = [q.copy()], []
    for _ in range(n + 1):
        y = float(C_TRUE[0] @ q)
        u = float(b[0] * y + sum(bi * yi for bi, yi in zip(b[1:], yh))
                  - sum(ai * ui for ai, ui in zip(a, us)))
        U.append(u)
        yh = [y] + yh[:-1] if yh else []
        us = [u] + us[:-1] if us else []
        q = Ad @ q + Bd[:, 0] * u
        Q.append(q.copy())
    return np.array(Q[:-1]).T, np.array(U)


def _zoh_input() -> np.ndarray:
    M = scipy.linalg.expm(np.block([[A_TRUE, B_TRUE], [np.zeros((1, 4))]]) * DT)
    return M[:3, 3:]


def _fake_run(cfg_dict, F, amp, t_after, snap, state_path, unc_path, spec, *, r_a, r_c,
              chunk=500.0, basis_path=None, save_basis=None):
    n = int(round(t_after / DT))
    Q, U = _simulate(np.asarray(spec["b"], float), np.asarray(spec["a"], float), n)
    Qu, _ = _simulate(np.zeros(1), np.zeros(0), n)
    return ({"Q_unc": Qu, "Q_ctrl": Q, "U_ctrl": U, "C": C_TRUE, "z_p": C_TRUE[1] @ Q},
            {"diverged": None, "flow_time": t_after})


class _Runner:
    """The study's StepRunner, inline: every step and task computed, results kept by name."""

    def __init__(self) -> None:
        self.steps: dict[str, tuple[dict, dict]] = {}

    def step(self, name, fn, *args, **kw):
        self.steps[name] = fn(*args, **kw)
        return self.steps[name]

    def batch(self, tasks, desc):
        out = {}
        for name, fn, args, kw, _ in tasks:
            out[name] = self.steps[name] = fn(*args, **kw)
        return out


def _cfg() -> dict:
    cfg = copy.deepcopy(study.DEFAULTS)
    cfg["impulse"]["sample_dt"] = DT
    cfg["snapshots"]["every"] = DT
    cfg["timeline"]["t_after"] = T_AFTER
    F = OMEGA / cfg["flow"]["Re"]
    cfg["design"].update(F_min=F, F_step=0.0, n_F=1, rom_dt=DT, n_periods=2, alpha=0.0,
                         max_steps=10, lr_b_rel=0.05, lr_a=0.01, broadband=0.0, refit="all",
                         refit_episodes=2, guard=False)
    cfg["h2"]["tail_tol"] = 1.0
    return cfg


def _markov(n: int = 400) -> np.ndarray:
    # the "flow's" Markov parameters [y_fb, z] x [w, a]: the plant sampled at DT, w entering
    # the oscillator; every loop of the test counted as decayed (tail_tol 1)
    Ad = scipy.linalg.expm(A_TRUE * DT)
    Bw = np.array([[1.0], [0.0], [0.0]])
    Bd = np.hstack([Bw, _zoh_input()])
    Y = np.zeros((2, 2, n))
    X = Bd.copy()
    for k in range(1, n):
        Y[..., k] = C_TRUE @ X
        X = 0.99 * Ad @ X   # damped so that the loops' responses decay within the record
    return Y


def test_refit_with_the_deployed_loop_corrects_the_rom(monkeypatch, tmp_path):
    monkeypatch.setattr(sa.sf, "run_controlled", _fake_run)
    cfg = _cfg()
    n_steps = int(round(T_AFTER / DT))
    # the first ROM: a run without actuation, so its data hold nothing of the loop (B is
    # left to the ridge)
    run0, _ = _fake_run(None, 0, 0, T_AFTER, None, "", "", {"b": [0.0], "a": []}, r_a=1,
                        r_c=1)
    rom0 = sr.fit_rom([run0], DT, cfg["rom"]["reg_rel"])
    b1, a1 = np.array([-0.3, 0.2]), np.array([-0.5])
    q_true, _ = _simulate(b1, a1, n_steps)
    z_true = C_TRUE[1] @ q_true
    period = 2 * np.pi / OMEGA

    def rom_error(rom: dict) -> float:
        z = sr.rom_closed_loop_z([rom], Q0[None], b1, a1, DT, DT, n_steps).detach().numpy()[0]
        return float(np.linalg.norm(z[:-1] - z_true[: z.size - 1]) / np.linalg.norm(z_true))

    err0 = rom_error(rom0)
    R = _Runner()
    (arr, meta), hist, roms_last = sa.refit_design(
        cfg, {}, R, _markov(), 1, b1, a1, [run0], [rom0], Q0[None], np.array([period]),
        np.array([1.0]), tmp_path, None)
    rom1 = R.steps["refit_K1_ep1_F0"][0]
    # the ROMs returned are those of the last episode's refit (the sensor step starts there)
    last = max(k for k in R.steps if k.startswith("refit_K1_ep") and k.endswith("_F0"))
    assert roms_last[0] is R.steps[last][0]
    err1 = rom_error(rom1)
    # measured: 0.0998 before the refit, 0.0126 after (what remains is the OpInf derivative
    # estimate of the held input); the bounds leave a factor 2 either way
    assert err0 > 0.05
    assert err1 < 0.25 * err0
    np.testing.assert_allclose(rom1["B"], B_TRUE, atol=0.05)
    # two episodes, each n_F = 1 deployment, with the unguarded design's flow H2 recorded
    assert [r["episode"] for r in hist] == [1, 2]
    assert all(r["flow_runs"] == 1 for r in hist)
    assert hist[0]["h2_deployed"] == pytest.approx(
        float(sa.so.markov_cost(_markov(), _markov()[1, 0], DT, 1.0, 1)(
            np.concatenate([b1, a1])[None])[0][0]))
    assert hist[1]["h2_deployed"] == pytest.approx(hist[0]["h2_accepted"])
    assert arr["b"].shape == (2,) and arr["a"].shape == (1,)
    assert "episode(s) with refitted ROMs" in meta["stopped"]
