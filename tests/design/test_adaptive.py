"""Tests of the adaptive ROM-based RL loop on a toy nonlinear "environment".

The environment is a Stuart-Landau oscillator with one actuator, observed fully (q = state):

    dq1/dt = s q1 - w q2 - |q|^2 q1,      dq2/dt = w q1 + s q2 - |q|^2 q2 + a,

with s = 0.5, w = 1: an unstable focus at 0 and a stable limit cycle of radius sqrt(s). Runs
start on the limit cycle; the policy acts from t_on. The ROM's linear part is deliberately
imperfect, as an OpInf model of limit-cycle data would be: it has the right structure but no
growth rate (s = 0), a 10 % low frequency and a misaligned B, so only the NODE term can
account for the gap. J_FOM is the mean of |q|^2 over the controlled window divided by that of
the uncontrolled run (1 for no control, 0 for instant suppression).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from flowctl._validation import SimulationDiverged
from flowctl.design.adaptive import (
    AdaptiveResult,
    Deployment,
    StabilizedTraining,
    adaptive_loop,
    ensemble_disagreement,
    holdout_split,
    repulsive_penalty,
    sampling_grid,
    select_datasets,
)
from flowctl.design.policies import MLPPolicy
from flowctl.node import NODEStateSpace, Trajectory
from flowctl.runstore import RunStore

torch.set_num_threads(1)

SIGMA, OMEGA = 0.5, 1.0
B_TRUE = np.array([0.0, 1.0])
H, SUBSTEPS, T_END, T_ON = 0.25, 2, 20.0, 6.0
T = np.round(np.arange(0.0, T_END + 1e-9, H), 12)
Q0 = np.array([math.sqrt(SIGMA), 0.0])  # on the limit cycle
WINDOW = T >= T_ON - 1e-9
FEEDBACK = np.eye(2)
A_ROM = np.array([[0.0, -0.9], [0.9, 0.0]])
B_ROM = np.array([[0.2], [0.8]])
K_OPP = np.array([[0.0, -0.4]])  # a = K q: damping of q2 ("opposition control")


def _rhs(q: np.ndarray, a: float) -> np.ndarray:
    r2 = q @ q
    return np.array([SIGMA * q[0] - OMEGA * q[1] - r2 * q[0],
                     OMEGA * q[0] + SIGMA * q[1] - r2 * q[1]]) + B_TRUE * a


def _run(policy) -> tuple[np.ndarray, np.ndarray]:
    """RK4 of the true system, the policy evaluated at every stage from T_ON on."""
    def act(x: np.ndarray, time: float) -> float:
        if policy is None or time < T_ON - 1e-9:
            return 0.0
        if isinstance(policy, np.ndarray):
            return float((policy @ x)[0])
        with torch.no_grad():
            return float(policy(torch.as_tensor(x[None], dtype=torch.float64))[0, 0])

    dt = H / SUBSTEPS
    q = Q0.copy()
    qs, acts = [q.copy()], []
    for j in range(T.size - 1):
        acts.append(act(q, T[j]))
        for s in range(SUBSTEPS):
            ts = T[j] + s * dt
            k1 = _rhs(q, act(q, ts))
            k2 = _rhs(q + 0.5 * dt * k1, act(q + 0.5 * dt * k1, ts))
            k3 = _rhs(q + 0.5 * dt * k2, act(q + 0.5 * dt * k2, ts))
            k4 = _rhs(q + dt * k3, act(q + dt * k3, ts))
            q = q + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        if not np.all(np.isfinite(q)) or np.abs(q).max() > 1e3:
            raise SimulationDiverged("toy system diverged", time=float(T[j + 1]))
        qs.append(q.copy())
    acts.append(act(q, T[-1]))
    return np.array(qs), np.array(acts)[:, None]


Q_UNC, A_UNC = _run(None)
E_UNC = float(np.mean(np.sum(Q_UNC[WINDOW] ** 2, 1)))


def _metric(q: np.ndarray) -> float:
    return float(np.mean(np.sum(q[WINDOW] ** 2, 1)) / E_UNC)


class CountingDeploy:
    """The environment: deploy(policy, episode) with a call log."""

    def __init__(self) -> None:
        self.calls: list[int] = []
        self.policies: list[torch.nn.Module] = []

    def __call__(self, policy, episode):
        self.calls.append(episode)
        self.policies.append(policy)
        q, a = _run(policy)
        return Deployment(Trajectory(t=T, q=q, a=a, t_on=T_ON), _metric(q), True,
                          {"episode": episode})


def _initial_data() -> list[Deployment]:
    q_op, a_op = _run(K_OPP)
    return [Deployment(Trajectory(t=T, q=Q_UNC, a=A_UNC, t_on=T_ON), _metric(Q_UNC)),
            Deployment(Trajectory(t=T, q=q_op, a=a_op, t_on=T_ON, policy=K_OPP), _metric(q_op))]


_WT = torch.as_tensor(WINDOW, dtype=torch.float64)


def rom_cost(q: torch.Tensor, a: torch.Tensor, t: np.ndarray) -> torch.Tensor:
    """Mean |q|^2 over the controlled window (+ a small actuation penalty)."""
    e = ((q ** 2).sum(-1) * _WT).sum(-1) / _WT.sum()
    u = ((a[..., 0] ** 2) * _WT).sum(-1) / _WT.sum()
    return (e + 1e-3 * u).mean()


def _fresh() -> tuple[NODEStateSpace, MLPPolicy]:
    return (NODEStateSpace(A_ROM, B_ROM, hidden=(16, 16), k=0.5, seed=0),
            MLPPolicy(2, 1, hidden=(16, 16), seed=0, last_layer_gain=0.1))


SETTINGS = dict(feedback=FEEDBACK, mode="mixed", open_loop_episodes=1, rom_epochs=(40, 15),
                policy_steps=(20, 10), rom_lr=3e-3, policy_lr=1e-2, rom_window=5,
                policy_window=4, seed=0)


def _loop(deploy, episodes: int, **kw) -> AdaptiveResult:
    model, policy = _fresh()
    return adaptive_loop(deploy, model, policy, rom_cost, _initial_data(),
                         episodes=episodes, **{**SETTINGS, **kw})


def _reference_run(K: np.ndarray) -> np.ndarray:
    """The toy under ``a = K q`` from T_ON, by scipy's RK45 at rtol 1e-12, sampled on T."""
    from scipy.integrate import solve_ivp

    def f(t: float, q: np.ndarray) -> np.ndarray:
        return _rhs(q, float((K @ q)[0]) if t >= T_ON - 1e-9 else 0.0)

    kw = dict(rtol=1e-12, atol=1e-13, dense_output=True)
    s1 = solve_ivp(f, (0.0, T_ON), Q0, **kw)
    s2 = solve_ivp(f, (T_ON, T_END), s1.y[:, -1], **kw)
    return np.array([s1.sol(t) if t < T_ON - 1e-9 else s2.sol(t) for t in T])


def _j_rom(model: NODEStateSpace, policy: torch.nn.Module) -> float:
    with torch.no_grad():
        q, a = model.simulate(Q_UNC[0], T, A_UNC, policy=policy, feedback=FEEDBACK, t_on=T_ON,
                              return_actuation=True)
        return float(rom_cost(q[None], a[None], T))


@pytest.fixture(scope="module")
def run4():
    deploy = CountingDeploy()
    return _loop(deploy, 4), deploy


# --------------------------------------------------------------------------------------------
# dataset selection
# --------------------------------------------------------------------------------------------
def test_select_datasets_seed_rule():
    m = [1.0, 0.9, 0.5, 0.7, 0.3, 0.8, 0.6, 0.95]
    # uncontrolled 0, previous 7, best four of the rest: 4 (0.3), 2, 6, 3 (0.7)
    assert select_datasets(m) == [0, 2, 3, 4, 6, 7]
    assert select_datasets(m[:3]) == [0, 1, 2]
    assert select_datasets(m, max_datasets=2) == [0, 7]
    assert select_datasets(m, max_datasets=1) == [0]
    assert select_datasets([1.0]) == [0]
    # an unstable previous dataset is replaced by the most recent stable one (6)
    stable = [True] * 7 + [False]
    assert select_datasets(m, stable=stable) == [0, 2, 3, 4, 5, 6]
    # dangerous ones (4 and 7) are excluded; the most recent good (6) replaces the previous
    dangerous = [False] * 8
    dangerous[4] = dangerous[7] = True
    assert select_datasets(m, dangerous=dangerous) == [0, 1, 2, 3, 5, 6]
    # a non-finite metric is never used
    assert select_datasets([1.0, math.inf, 0.5]) == [0, 2]


def test_select_datasets_bad_arguments():
    with pytest.raises(ValueError, match="max_datasets"):
        select_datasets([1.0, 0.5], max_datasets=0)
    with pytest.raises(ValueError, match="reference"):
        select_datasets([1.0, 0.5], reference=2)
    with pytest.raises(ValueError, match="stable"):
        select_datasets([1.0, 0.5], stable=[True])
    with pytest.raises(ValueError, match="metrics"):
        select_datasets([])
    with pytest.raises(TypeError, match="max_datasets"):
        select_datasets([1.0], max_datasets=2.5)


# --------------------------------------------------------------------------------------------
# repulsive penalty (analytic)
# --------------------------------------------------------------------------------------------
class _Linear(torch.nn.Module):
    """a = w * y_1 (ignores y_2)."""

    def __init__(self, w: float) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.tensor([w], dtype=torch.float64))

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        return self.w * y[:, :1]


def test_sampling_grid_spans_feature_range():
    tr1 = Trajectory(t=[0.0, 1.0], q=[[-1.0, 0.0], [0.5, 2.0]])
    tr2 = Trajectory(t=[0.0, 1.0], q=[[1.0, -2.0], [0.0, 0.0]])
    X = sampling_grid([tr1, tr2], FEEDBACK, grid=21)
    assert X.shape == (441, 2)
    np.testing.assert_allclose(np.unique(X[:, 0]), np.linspace(-1, 1, 21), atol=1e-15)
    np.testing.assert_allclose(np.unique(X[:, 1]), np.linspace(-2, 2, 21), atol=1e-15)
    # a feedback map is applied: y = q1 - q2
    Xd = sampling_grid([tr1, tr2], [[1.0, -1.0]], grid=5)
    np.testing.assert_allclose(Xd[:, 0], np.linspace(-1.5, 3.0, 5))


def test_repulsive_penalty_formula():
    X = sampling_grid([Trajectory(t=[0.0, 1.0], q=[[-1.0, -2.0], [1.0, 2.0]])], FEEDBACK, 21)
    # mean of x1^2 over linspace(-1, 1, 21): 2 * sum_{i=1}^{10} (i/10)^2 / 21 = 7.7 / 21
    c = 7.7 / 21
    w_bad, lam, tau = 0.7, 2.0, 0.1
    bad = _Linear(w_bad)
    with torch.no_grad():
        bad_out = bad(torch.as_tensor(X))[None]
    # at the dangerous policy: d = 0, penalty = lambda
    p0 = repulsive_penalty(_Linear(w_bad), bad_out, X, lambda_rep=lam, tau=tau)
    assert float(p0.detach()) == pytest.approx(lam, rel=1e-14)
    # near it: d = (dw)^2 c
    near = _Linear(w_bad + 0.3)
    p = repulsive_penalty(near, bad_out, X, lambda_rep=lam, tau=tau)
    d = 0.09 * c
    assert float(p.detach()) == pytest.approx(lam * math.exp(-(d / tau) ** 2), rel=1e-12)
    assert float(p.detach()) > 0.1 * lam
    # gradient: dP/dw = P * (-2 d / tau^2) * 2 dw c
    p.backward()
    grad = float(p.detach()) * (-2 * d / tau ** 2) * 2 * 0.3 * c
    assert float(near.w.grad) == pytest.approx(grad, rel=1e-10)
    # far away the repulsion vanishes; with two dangerous policies the potentials add up
    far = repulsive_penalty(_Linear(w_bad + 3.0), bad_out, X, lambda_rep=lam, tau=tau)
    assert 0.0 <= float(far.detach()) < 1e-12
    two = repulsive_penalty(_Linear(w_bad), torch.cat([bad_out, bad_out]), X, lambda_rep=lam,
                            tau=tau)
    assert float(two.detach()) == pytest.approx(2 * lam, rel=1e-14)
    assert float(repulsive_penalty(near, bad_out[:0], X)) == 0.0


# --------------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------------
def test_loop_improves_on_uncontrolled_and_opposition(run4):
    res, deploy = run4
    metrics = [r.metric for r in res.episodes]
    assert res.datasets[0].metric == pytest.approx(1.0)
    opp = res.datasets[1].metric
    # known answer: the opposition run integrated independently (scipy's adaptive RK45 to
    # rtol 1e-12) gives 0.651511; the toy's RK4 at h/2 = 0.125 agrees to 2.5e-6 relative
    assert opp == pytest.approx(_metric(_reference_run(K_OPP)), rel=1e-4)
    # measured 0.2804 (4 episodes, seed 0); asserted with a 15 % margin for library round-off
    assert res.best.metric < 0.32
    assert res.best.metric < opp
    assert res.best.metric == min(metrics)
    assert deploy.calls == [0, 1, 2, 3]
    assert len(res.datasets) == 2 + 4
    assert [r.mode for r in res.episodes] == ["open_loop"] + ["closed_loop"] * 3
    # the returned policy holds the best parameters: redeploying it gives the best metric
    for k, v in res.best.policy_state.items():
        torch.testing.assert_close(res.policy.state_dict()[k], v, rtol=0, atol=0)
    q, _ = _run(res.policy)
    assert _metric(q) == pytest.approx(res.best.metric, rel=1e-12)
    # deploy gets frozen copies, never the trained object
    assert all(p is not res.policy for p in deploy.policies)
    assert not any(p.requires_grad for pol in deploy.policies for p in pol.parameters())


def test_dataset_selection_inside_loop(run4):
    res, _ = run4
    for r in res.episodes:
        n = 2 + r.index
        expected = select_datasets([d.metric for d in res.datasets[:n]])
        assert r.datasets == expected
        assert len(r.datasets) <= 6


def test_rom_update_lowers_loss_on_collected_data(run4):
    res, _ = run4
    rec = res.episodes[0]
    trajs = [res.datasets[i].trajectory for i in rec.datasets]
    model, _ = _fresh()
    before = model.loss(trajs, mode="open_loop").sum()
    model.load_state_dict(rec.model_state)
    after = model.loss(trajs, mode="open_loop").sum()
    # measured after / before = 0.185; asserted < 0.25 (35 % margin)
    assert after < 0.25 * before
    # the recorded epoch losses are the same quantity (first epoch: the initial model)
    assert rec.rom_loss[0] == pytest.approx(before, rel=1e-10)
    assert min(rec.rom_loss) == pytest.approx(after, rel=1e-10)
    # later episodes too (mixed: closed-loop losses from episode 2): each update made
    # progress on its own data and the stored model is the updated one, not the previous
    for prev, r in zip(res.episodes[:-1], res.episodes[1:]):
        assert min(r.rom_loss) < 0.99 * r.rom_loss[0], (r.index, r.rom_loss[:3])
        assert any(not torch.equal(prev.model_state[k], r.model_state[k])
                   for k in r.model_state)


def test_policy_update_lowers_rom_cost(run4):
    res, _ = run4
    rec = res.episodes[0]
    model, policy0 = _fresh()
    model.load_state_dict(rec.model_state)
    j0 = _j_rom(model, policy0)
    assert rec.policy_loss[0] == pytest.approx(j0, rel=1e-10)
    policy1 = MLPPolicy(2, 1, hidden=(16, 16))
    policy1.load_state_dict(rec.policy_state)
    j1 = _j_rom(model, policy1)
    # measured j1 / j0 = 0.093; asserted < 0.13 (40 % margin)
    assert j1 < 0.13 * j0

    assert j1 == pytest.approx(min(rec.policy_loss), rel=1e-10)


def test_resume_reuses_finished_episodes(run4, tmp_path):
    ref, _ = run4
    store = tmp_path / "run"
    d3 = CountingDeploy()
    r3 = _loop(d3, 3, store=store)
    assert d3.calls == [0, 1, 2]
    d4 = CountingDeploy()
    r4 = _loop(d4, 4, store=store)
    assert d4.calls == [3]
    assert len(r4.episodes) == 4 and len(r4.datasets) == 6
    # the resumed run equals the uninterrupted one
    assert [r.metric for r in r4.episodes] == [r.metric for r in ref.episodes]
    assert [r.metric for r in r3.episodes] == [r.metric for r in ref.episodes[:3]]
    d_again = CountingDeploy()
    again = _loop(d_again, 4, store=RunStore(store, resume=True))
    assert d_again.calls == []
    assert again.best.metric == r4.best.metric == ref.best.metric
    assert again.best.index == ref.best.index
    for k, v in r4.policy.state_dict().items():
        torch.testing.assert_close(again.policy.state_dict()[k], v, rtol=0, atol=0)
        torch.testing.assert_close(ref.policy.state_dict()[k], v, rtol=0, atol=0)
    for k, v in r4.model.state_dict().items():
        torch.testing.assert_close(again.model.state_dict()[k], v, rtol=0, atol=0)
    np.testing.assert_array_equal(again.datasets[-1].trajectory.q, r4.datasets[-1].trajectory.q)
    # other settings are not reused: a loop setting, the environment's settings given as
    # key_extra, and a policy setting that is not a weight (its output bound)
    d_other = CountingDeploy()
    _loop(d_other, 1, store=store, policy_lr=2e-2)
    assert d_other.calls == [0]
    d_env = CountingDeploy()
    _loop(d_env, 1, store=store, key_extra={"episode_duration": 99.0})
    assert d_env.calls == [0]
    d_bound = CountingDeploy()
    model, policy = _fresh()
    policy.bound = 0.5
    adaptive_loop(d_bound, model, policy, rom_cost, _initial_data(), episodes=1,
                  store=store, **SETTINGS)
    assert d_bound.calls == [0]


def test_unstable_deployments_are_recorded_and_never_best():
    class Flaky(CountingDeploy):
        def __call__(self, policy, episode):
            if episode == 1:
                self.calls.append(episode)
                raise SimulationDiverged("blew up", time=3.0)
            dep = super().__call__(policy, episode)
            if episode == 2:  # an unusable run that reports a perfect metric
                return Deployment(dep.trajectory, 0.0, False, {})
            return dep

    deploy = Flaky()
    res = _loop(deploy, 3, rom_epochs=(20, 5), policy_steps=(10, 3))
    assert deploy.calls == [0, 1, 2]
    e0, e1, e2 = res.episodes
    assert e1.metric == math.inf and not e1.stable and e1.dangerous
    assert "blew up" in e1.info["deploy"]["error"]
    assert res.datasets[3].trajectory is None
    assert e2.metric == math.inf and not e2.stable
    assert 3 not in e2.datasets  # the diverged run is not trained on
    assert e2.datasets == [0, 1, 2]
    assert res.best is e0
    assert math.isfinite(e0.metric)


def test_no_stable_episode_gives_no_best():
    def always_fails(policy, episode):
        raise SimulationDiverged("diverged")

    model, policy = _fresh()
    theta0 = {k: v.clone() for k, v in policy.state_dict().items()}
    res = adaptive_loop(always_fails, model, policy, rom_cost, _initial_data(), episodes=1,
                        **{**SETTINGS, "rom_epochs": (3, 3), "policy_steps": (3, 3)})
    assert res.best is None
    for k, v in theta0.items():
        torch.testing.assert_close(res.policy.state_dict()[k], v, rtol=0, atol=0)


def test_stabilized_training_excludes_and_repels_dangerous_policy():
    class Dangerous(CountingDeploy):
        def __call__(self, policy, episode):
            dep = super().__call__(policy, episode)
            if episode == 0:  # a controlled run with a 2 % improvement only: dangerous
                return Deployment(dep.trajectory, 0.98, True, {})
            return dep

    stab = StabilizedTraining(gamma_crit=0.05, lambda_rep=0.5, tau=0.05, grid=11)
    res = _loop(Dangerous(), 2, rom_epochs=(20, 5), policy_steps=(10, 10), stabilized=stab,
                progress=True)
    e0, e1 = res.episodes
    assert e0.dangerous and e0.stable
    assert res.datasets[0].metric == pytest.approx(1.0)  # the uncontrolled reference
    assert 2 not in e1.datasets and e1.datasets == [0, 1]
    # restarted from theta_0 (no stable predecessor) with one dangerous policy repelled
    assert e1.info["policy_init"] is None and e1.info["n_repelled"] == 1
    model, policy0 = _fresh()
    model.load_state_dict(e1.model_state)
    X = sampling_grid([res.datasets[0].trajectory, res.datasets[1].trajectory], FEEDBACK, 11)
    bad = MLPPolicy(2, 1, hidden=(16, 16))
    bad.load_state_dict(e0.policy_state)
    with torch.no_grad():
        Xt = torch.as_tensor(X)
        d = float(((policy0(Xt) - bad(Xt)) ** 2).sum(-1).mean())
    rep = 0.5 * math.exp(-(d / 0.05) ** 2)
    assert rep > 0.1  # the repulsion is a sizeable part of the loss at theta_0
    expected = _j_rom(model, policy0) + rep
    assert e1.policy_loss[0] == pytest.approx(expected, rel=1e-10)
    assert e1.stable and not e1.dangerous
    assert res.best is e1


def test_stop_converged_ends_the_loop():
    # with a 99 % threshold no update counts as progress: the loop stops after episode 1
    deploy = CountingDeploy()
    res = _loop(deploy, 4, rom_epochs=(6, 3), policy_steps=(4, 3), stop_rel=0.99,
                stop_converged=True)
    assert deploy.calls == [0, 1]
    assert len(res.episodes) == 2


def test_stabilized_is_dangerous_rule():
    s = StabilizedTraining(gamma_crit=0.05)
    assert s.is_dangerous(0.97, 1.0)
    assert not s.is_dangerous(0.94, 1.0)
    assert s.is_dangerous(0.5, 1.0, stable=False)
    assert s.is_dangerous(math.inf, 1.0)


def test_bad_arguments_raise():
    deploy = CountingDeploy()
    model, policy = _fresh()
    data = _initial_data()

    def call(**kw):
        args = dict(deploy=deploy, model=model, policy=policy, rom_cost=rom_cost,
                    initial_data=data)
        args.update({k: v for k, v in kw.items() if k in args})
        rest = {**SETTINGS, **{k: v for k, v in kw.items() if k not in args}}
        return adaptive_loop(args["deploy"], args["model"], args["policy"], args["rom_cost"],
                             args["initial_data"], **rest)

    with pytest.raises(ValueError, match="mode"):
        call(mode="sideways")
    with pytest.raises(ValueError, match="episodes"):
        call(episodes=0)
    with pytest.raises(ValueError, match="rom_epochs"):
        call(rom_epochs=(0, 5))
    with pytest.raises(TypeError, match="policy_steps"):
        call(policy_steps=(5,))
    with pytest.raises(ValueError, match="feedback"):
        call(feedback=np.eye(3))
    with pytest.raises(TypeError, match="initial_data"):
        call(initial_data=[])
    with pytest.raises(TypeError, match="deploy"):
        call(deploy=3)
    with pytest.raises(TypeError, match="model"):
        call(model="rom")
    with pytest.raises(TypeError, match="stabilized"):
        call(stabilized={"gamma_crit": 0.05})
    with pytest.raises(TypeError, match="store"):
        call(store=5)
    with pytest.raises(ValueError, match="rom_lr"):
        call(rom_lr=-1.0)
    with pytest.raises(ValueError, match="fit_kwargs"):
        call(fit_kwargs={"epochs": 3})
    with pytest.raises(ValueError, match="tau"):
        StabilizedTraining(tau=0.0)
    with pytest.raises(ValueError, match="gamma_crit"):
        StabilizedTraining(gamma_crit=1.5)
    with pytest.raises(TypeError, match="metric"):
        Deployment(None, "good")
    with pytest.raises(TypeError, match="trajectory"):
        Deployment(np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="rom_validation"):
        call(rom_validation=1.0)
    with pytest.raises(ValueError, match="rom_validation"):
        call(rom_validation=float("nan"))
    with pytest.raises(ValueError, match="ensemble"):
        call(ensemble=0)
    with pytest.raises(ValueError, match="disagreement_weight"):
        call(disagreement_weight=1.0)          # needs an ensemble
    with pytest.raises(ValueError, match="disagreement_weight"):
        call(ensemble=2, disagreement_weight=-1.0)
    with pytest.raises(ValueError, match="fit_kwargs"):
        call(fit_kwargs={"patience": 3})
    assert deploy.calls == []


# --------------------------------------------------------------------------------------------
# held-out early stopping and the NODE ensemble
# --------------------------------------------------------------------------------------------
def test_holdout_split_shares_one_sample():
    tr = _initial_data()[1].trajectory
    head, tail = holdout_split(tr, 0.25)
    n_val = round(0.25 * T.size)
    assert tail.t.size == n_val and head.t.size == T.size - n_val + 1
    assert head.t[-1] == tail.t[0]                  # the tail starts from a recorded state
    np.testing.assert_array_equal(np.concatenate([head.q, tail.q[1:]]), tr.q)
    np.testing.assert_array_equal(np.concatenate([head.a, tail.a[1:]]), tr.a)
    assert tail.policy is tr.policy and tail.t_on == tr.t_on
    for bad in (0.0, 1.0, float("nan")):
        with pytest.raises(ValueError, match="fraction"):
            holdout_split(tr, bad)
    with pytest.raises(TypeError, match="trajectory"):
        holdout_split({"t": T}, 0.2)


def test_ensemble_disagreement_known_answer():
    # two members apart by d everywhere: each is |d|/2 from the mean, variance |d|^2 / 4
    q1 = torch.zeros(2, 5, 3, dtype=torch.float64)
    d = torch.tensor([1.0, 2.0, 2.0], dtype=torch.float64)      # |d|^2 = 9
    D = ensemble_disagreement([q1, q1 + d], scale=3.0)
    assert float(D) == pytest.approx(9.0 / 4.0 / 3.0, rel=1e-15)
    assert float(ensemble_disagreement([q1, q1, q1], 1.0)) == 0.0
    with pytest.raises(ValueError, match="states"):
        ensemble_disagreement([q1], 1.0)
    with pytest.raises(ValueError, match="scale"):
        ensemble_disagreement([q1, q1], 0.0)


def _disagreement(res: AdaptiveResult, k: int) -> float:
    """D of the deployed policy of episode k under that episode's ensemble (uncontrolled start)."""
    rec = res.episodes[k]
    members = []
    for st in [rec.model_state, *rec.ensemble_states]:
        m, pol = _fresh()
        m.load_state_dict(st)
        members.append(m)
    pol.load_state_dict(rec.policy_state)
    scale = float(np.mean(((Q_UNC - Q_UNC.mean(0)) ** 2).sum(-1)))
    with torch.no_grad():
        qs = [m.simulate(Q_UNC[0], T, A_UNC, policy=pol, feedback=FEEDBACK, t_on=T_ON)[None]
              for m in members]
    return float(ensemble_disagreement(qs, scale))


def test_ensemble_with_validation_records_resumes_and_penalises_disagreement(tmp_path):
    kw = dict(ensemble=2, rom_validation=0.25, rom_patience=5)
    store = tmp_path / "ens"
    d = CountingDeploy()
    res = _loop(d, 2, store=store, disagreement_weight=50.0, **kw)
    assert d.calls == [0, 1]
    for rec in res.episodes:
        assert len(rec.ensemble_states) == 1
        info = rec.info
        # held-out early stopping: validation losses recorded, the best one kept
        assert len(info["rom_val_loss"]) == info["rom_epochs_run"]
        assert info["rom_stopped_reason"] in ("patience", "budget")
        assert len(info["ensemble_datasets"]) == 1 and len(info["ensemble_epochs_run"]) == 1
    # bootstrap members are trained on other data than member 0: their weights differ
    w0 = res.episodes[0].model_state
    w1 = res.episodes[0].ensemble_states[0]
    assert any(not torch.equal(w0[k], w1[k]) for k in w0)
    assert len(res.ensemble) == 1
    # resume: nothing redeployed, same result, members restored
    d2 = CountingDeploy()
    again = _loop(d2, 2, store=store, disagreement_weight=50.0, **kw)
    assert d2.calls == []
    assert [r.metric for r in again.episodes] == [r.metric for r in res.episodes]
    for k, v in res.ensemble[0].state_dict().items():
        torch.testing.assert_close(again.ensemble[0].state_dict()[k], v, rtol=0, atol=0)
    # the same ensemble without the penalty (episode 0's ROM update is identical) leaves
    # the policy where the members disagree more
    free = _loop(CountingDeploy(), 1, disagreement_weight=0.0, **kw)
    for k, v in free.episodes[0].model_state.items():
        torch.testing.assert_close(res.episodes[0].model_state[k], v, rtol=0, atol=0)
    assert _disagreement(res, 0) < _disagreement(free, 0)


def test_heldout_diagnostics_of_an_ensemble():
    """The ensemble's scores are those of its members' mean prediction and mean cost."""
    from types import SimpleNamespace

    from flowctl.design.adaptive_diagnostics import heldout_diagnostics

    exact, pol = _fresh()
    wrong, _ = _fresh()
    with torch.no_grad():
        wrong.net[-1].bias.fill_(0.3)
    with torch.no_grad():
        q, a = exact.simulate(Q_UNC[0], T, A_UNC, policy=pol, feedback=FEEDBACK, t_on=T_ON,
                              return_actuation=True)
    dep = Deployment(Trajectory(t=T, q=q.numpy(), a=a.numpy(), t_on=T_ON), 0.9)
    ro = Trajectory(t=T, q=Q_UNC, a=A_UNC, t_on=T_ON)
    single = [SimpleNamespace(index=k, model_state=m.state_dict(), policy_state=pol.state_dict())
              for k, m in enumerate((exact, wrong))]
    ens = [SimpleNamespace(index=0, model_state=exact.state_dict(),
                           policy_state=pol.state_dict(), ensemble_states=[wrong.state_dict()])]
    d1 = heldout_diagnostics(SimpleNamespace(episodes=single, datasets=[dep, dep], policy=pol),
                             exact, rom_cost, FEEDBACK, [ro], np.eye(2), n_init=0)
    d2 = heldout_diagnostics(SimpleNamespace(episodes=ens, datasets=[dep], policy=pol),
                             exact, rom_cost, FEEDBACK, [ro], np.eye(2), n_init=0)[0]
    assert "heldout_error_ensemble" not in d1[0]
    assert d2["rom_cost_pred"] == d1[0]["rom_cost_pred"]          # member 0 as before
    assert d2["rom_cost_pred_ensemble"] == pytest.approx(
        0.5 * (d1[0]["rom_cost_pred"] + d1[1]["rom_cost_pred"]), rel=1e-14)
    with torch.no_grad():
        p0 = exact.simulate(q[0], T, a=a).numpy()
        p1 = wrong.simulate(q[0], T, a=a).numpy()
    ref = q.numpy()
    expect = np.linalg.norm(0.5 * (p0 + p1) - ref) / np.linalg.norm(ref)
    assert d2["heldout_error_ensemble"] == pytest.approx(expect, rel=1e-12)
    assert d2["heldout_error"] < d2["heldout_error_ensemble"]     # the wrong member drags it
    assert d2["cost_ratio_ensemble"] == pytest.approx(
        d2["rom_cost_pred_ensemble"] / d2["cost_measured"], rel=1e-14)


def _law_change(res: AdaptiveResult, k: int) -> float:
    """Mean squared change of the deployed law from episode k-1 to k on episode k-1's data."""
    _, policy = _fresh()
    X = torch.as_tensor(res.datasets[len(res.datasets) - len(res.episodes) + k - 1]
                        .trajectory.q @ FEEDBACK.T)
    with torch.no_grad():
        policy.load_state_dict(res.episodes[k - 1].policy_state)
        before = policy(X)
        policy.load_state_dict(res.episodes[k].policy_state)
        return float(torch.mean((policy(X) - before) ** 2))


def test_proximal_weight_keeps_the_update_near_the_deployed_law(tmp_path):
    free = _loop(CountingDeploy(), 2)
    held = _loop(CountingDeploy(), 2, proximal_weight=100.0, store=tmp_path / "prox")
    # episode 0 has no deployed law to stay near: identical in both loops
    for k, v in free.episodes[0].policy_state.items():
        torch.testing.assert_close(held.episodes[0].policy_state[k], v, rtol=0, atol=0)
    assert "proximal_scale" not in held.episodes[0].info
    assert held.episodes[1].info["proximal_scale"] > 0
    assert _law_change(held, 1) < 0.1 * _law_change(free, 1)
    # the weight is part of the store's key: another weight recomputes, the same resumes
    d = CountingDeploy()
    _loop(d, 2, proximal_weight=100.0, store=tmp_path / "prox")
    assert d.calls == []
    d = CountingDeploy()
    _loop(d, 2, proximal_weight=10.0, store=tmp_path / "prox")
    assert d.calls == [0, 1]
    with pytest.raises(ValueError, match="proximal_weight"):
        _loop(CountingDeploy(), 1, proximal_weight=-1.0)
