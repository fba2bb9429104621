"""The paper's adaptive ROM-based reinforcement learning loop (section 2.3, section 4.2, appendix).

One episode ``k`` of :func:`adaptive_loop`, in the order of the project's contract
(docs/adaptive-api.md), which is the paper's pseudo-code with the initial data ``D_0`` given:

(c) **ROM update**: only the NODE term ``F_omega`` of the model is trained (``A``, ``B`` stay
    frozen, the model's own :meth:`~flowctl.node.ResidualStateSpace.fit`) on at most six
    datasets (:func:`select_datasets`), in open-loop or closed-loop mode;
(d) **policy update**: Adam on ``J_ROM`` through differentiable closed-loop rollouts of the
    ROM (:func:`flowctl.design.optimize`), warm-started;
(e) **deployment** of a frozen copy of the policy in the environment (``deploy``), which
    returns the new dataset and ``J_FOM``;
(b) **aggregation** of the dataset.

The best stable episode's policy is returned. With :class:`StabilizedTraining` the paper's
appendix "Stabilized adaptive ROM-based RL training" is active: dangerous datasets are left
out of the ROM update, the policy restarts from the most recent stable one, and a Gaussian
repulsion from the dangerous policies (:func:`repulsive_penalty`) is added to ``J_ROM``.

This module knows no flow: the environment is the ``deploy`` callable.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import math
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from flowctl._validation import SimulationDiverged, as_finite_array, nonneg_int, positive
from flowctl.design._adaptive_data import (
    ensemble_disagreement,
    holdout_split,
    module_dtype,
    repulsive_penalty,
    sampling_grid,
    select_datasets,
)
from flowctl.design._adaptive_rom import ensemble_cost, perturbed_copy, update_members
from flowctl.design._adaptive_types import (
    AdaptiveResult,
    DeployFn,
    Deployment,
    EpisodeRecord,
    StabilizedTraining,
)
from flowctl.design.optimize import optimize
from flowctl.node import ResidualStateSpace, Trajectory
from flowctl.runstore import RunStore, config_key

__all__ = [
    "AdaptiveResult",
    "Deployment",
    "EpisodeRecord",
    "StabilizedTraining",
    "adaptive_loop",
    "ensemble_disagreement",
    "holdout_split",
    "repulsive_penalty",
    "sampling_grid",
    "select_datasets",
]

# The moved names keep this module as theirs: it names them in pickles and in the API docs.
for _obj in (AdaptiveResult, Deployment, EpisodeRecord, StabilizedTraining, repulsive_penalty,
             sampling_grid, select_datasets, ensemble_disagreement, holdout_split):
    _obj.__module__ = __name__
del _obj

_MODES = ("open_loop", "closed_loop", "mixed")
_STORE_FORMAT = 1


# --------------------------------------------------------------------------------------------
# internals
# --------------------------------------------------------------------------------------------
def _state_copy(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _frozen_copy(policy: torch.nn.Module, state: dict[str, torch.Tensor] | None = None
                 ) -> torch.nn.Module:
    pc = copy.deepcopy(policy)
    if state is not None:
        pc.load_state_dict(state)
    for p in pc.parameters():
        p.requires_grad_(False)
    return pc.eval()


def _module_settings(mod: torch.nn.Module) -> str:
    """The non-weight settings of a module: its structure (``repr`` shows the layers and
    activations), its plain attributes (a policy's ``bound``, a model's ``dt``,
    ``max_abs``) and, for a ROM, its own configuration."""
    plain = {k: v for k, v in sorted(vars(mod).items())
             if not k.startswith("_") and k != "training"
             and isinstance(v, (bool, int, float, str, tuple, list))}
    parts = [type(mod).__module__, type(mod).__qualname__, repr(mod), repr(plain)]
    config = getattr(mod, "_config", None)
    if callable(config):
        parts.append(repr(config()))
    return "\n".join(parts)


def _fingerprint(*modules: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for mod in modules:
        h.update(_module_settings(mod).encode())
        for k, v in mod.state_dict().items():
            h.update(k.encode())
            h.update(np.ascontiguousarray(v.detach().cpu().numpy()).tobytes())
    return h.hexdigest()[:16]


def _data_fingerprint(data: Sequence[Deployment]) -> str:
    h = hashlib.sha256()
    for d in data:
        h.update(repr((d.metric, d.stable)).encode())
        tr = d.trajectory
        if tr is not None:
            for arr in (tr.t, tr.q, tr.a):
                if arr is not None:
                    h.update(np.ascontiguousarray(np.asarray(arr, dtype=float)).tobytes())
            h.update(repr(tr.t_on).encode())
            if isinstance(tr.policy, torch.nn.Module):
                h.update(_fingerprint(tr.policy).encode())
            elif tr.policy is not None and not callable(tr.policy):
                h.update(np.ascontiguousarray(np.asarray(tr.policy, dtype=float)).tobytes())
            elif tr.policy is not None:
                # a plain callable cannot be hashed by content: its identity is all we have
                h.update(repr(getattr(tr.policy, "__qualname__", type(tr.policy))).encode())
    return h.hexdigest()[:16]


def _budget_pair(value: Any, name: str) -> tuple[int, int]:
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        value = (value, value)
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise TypeError(f"{name} must be a pair (first episode, later episodes) of ints, "
                        f"got {value!r}")
    return (nonneg_int(value[0], f"{name}[0]", minimum=1),
            nonneg_int(value[1], f"{name}[1]", minimum=1))


def _training_trajectory(dep: Deployment, policy: Any, m: int, n_fb: int, mode: str
                         ) -> Trajectory:
    """The dataset as a training trajectory; in closed loop with the policy that produced it.

    A dataset without a policy (the uncontrolled run) is driven by its recorded actuation over
    the whole rollout in closed-loop mode: a zero gain switched on after the last sample.
    """
    tr = dep.trajectory
    if mode == "open_loop":
        return dataclasses.replace(tr, policy=None)
    pol = policy if policy is not None else tr.policy
    if pol is None:
        t = np.asarray(tr.t, dtype=float)
        return dataclasses.replace(tr, policy=np.zeros((m, n_fb)),
                                   t_on=float(t[-1] + (t[-1] - t[0])))
    return dataclasses.replace(tr, policy=pol)


class _RolloutGroups:
    """Policy-update rollouts stacked by time grid: one batched closed-loop simulation each."""

    def __init__(self, rollouts: Sequence[Trajectory], model: ResidualStateSpace) -> None:
        groups: dict[Any, list[tuple[np.ndarray, np.ndarray | None]]] = {}
        grids: dict[Any, tuple[np.ndarray, float | None]] = {}
        for i, tr in enumerate(rollouts):
            if not isinstance(tr, Trajectory):
                raise TypeError(f"rollouts[{i}] must be a Trajectory, got {type(tr).__name__}")
            t = as_finite_array(tr.t, f"rollouts[{i}].t", ndim=1)
            q = as_finite_array(tr.q, f"rollouts[{i}].q", ndim=(1, 2))
            q0 = q[0] if q.ndim == 2 else q
            if q0.shape != (model.r,):
                raise ValueError(f"rollouts[{i}].q must have {model.r} columns, got {q.shape}")
            a = None
            if tr.a is not None:
                a = as_finite_array(tr.a, f"rollouts[{i}].a", ndim=(1, 2)).reshape(t.size, -1)
                if a.shape[1] != model.m:
                    raise ValueError(f"rollouts[{i}].a must have shape ({t.size}, {model.m}), "
                                     f"got {a.shape}")
            elif tr.t_on is not None and tr.t_on > t[0]:
                raise ValueError(f"rollouts[{i}].a is required before t_on")
            key = (t.size, float(t[0]), float(t[-1]), tr.t_on, a is None)
            groups.setdefault(key, []).append((q0, a))
            grids[key] = (t, None if tr.t_on is None else float(tr.t_on))
        if not groups:
            raise ValueError("rollouts must not be empty")
        dev = model.A.device
        self.items = []
        for key, members in groups.items():
            t, t_on = grids[key]
            q0 = torch.tensor(np.stack([mm[0] for mm in members]), dtype=torch.float64,
                              device=dev)
            a = None if key[-1] else torch.tensor(np.stack([mm[1] for mm in members]),
                                                  dtype=torch.float64, device=dev)
            self.items.append((q0, t, a, t_on))

    def cost(self, members: Sequence[ResidualStateSpace], policy: torch.nn.Module,
             feedback: np.ndarray, rom_cost: Callable[..., torch.Tensor],
             weight: float = 0.0, scale: float = 1.0) -> torch.Tensor:
        return ensemble_cost(self.items, members, policy, feedback, rom_cost, weight, scale)


def _save_episode(store: RunStore, key: str, rec: EpisodeRecord, dep: Deployment) -> None:
    arrays: dict[str, Any] = {
        "rom_loss": np.asarray(rec.rom_loss, dtype=float),
        "policy_loss": np.asarray(rec.policy_loss, dtype=float),
    }
    arrays.update({f"policy.{k}": v.cpu().numpy() for k, v in rec.policy_state.items()})
    arrays.update({f"model.{k}": v.cpu().numpy() for k, v in rec.model_state.items()})
    for j, st in enumerate(rec.ensemble_states, start=1):
        arrays.update({f"ens{j}.{k}": v.cpu().numpy() for k, v in st.items()})
    tr = dep.trajectory
    traj_meta = None
    if tr is not None:
        arrays["traj.t"] = np.asarray(tr.t, dtype=float)
        arrays["traj.q"] = np.asarray(tr.q, dtype=float)
        if tr.a is not None:
            arrays["traj.a"] = np.asarray(tr.a, dtype=float)
        traj_meta = {"t_on": tr.t_on}
    meta = {
        "format": _STORE_FORMAT, "index": rec.index, "mode": rec.mode, "metric": rec.metric,
        "stable": rec.stable, "dangerous": rec.dangerous, "datasets": rec.datasets,
        "info": rec.info, "wall_time": rec.wall_time, "trajectory": traj_meta,
        "n_ensemble": len(rec.ensemble_states),
        "deploy": {"metric": dep.metric, "stable": dep.stable, "info": dep.info},
    }
    store.save(f"adaptive_episode_{rec.index:04d}", arrays, meta, key=key)


def _load_episode(store: RunStore, k: int) -> tuple[EpisodeRecord, Deployment]:
    arrays, meta, _ = store.load(f"adaptive_episode_{k:04d}")

    def sub(prefix: str) -> dict[str, torch.Tensor]:
        return {name[len(prefix):]: torch.from_numpy(np.array(v)) for name, v in arrays.items()
                if name.startswith(prefix)}

    tr = None
    if meta["trajectory"] is not None:
        tr = Trajectory(t=arrays["traj.t"], q=arrays["traj.q"], a=arrays.get("traj.a"),
                        t_on=meta["trajectory"]["t_on"])
    dmeta = meta["deploy"]
    dep = Deployment(tr, float(dmeta["metric"]), bool(dmeta["stable"]), dict(dmeta["info"]))
    rec = EpisodeRecord(
        index=int(meta["index"]), mode=str(meta["mode"]), metric=float(meta["metric"]),
        stable=bool(meta["stable"]), dangerous=bool(meta["dangerous"]),
        rom_loss=[float(v) for v in arrays["rom_loss"]],
        policy_loss=[float(v) for v in arrays["policy_loss"]],
        policy_state=sub("policy."), datasets=[int(i) for i in meta["datasets"]],
        info=dict(meta["info"]), wall_time=float(meta["wall_time"]),
        model_state=sub("model."),
        ensemble_states=[sub(f"ens{j}.") for j in range(1, int(meta.get("n_ensemble", 0)) + 1)])
    return rec, dep


# --------------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------------
def adaptive_loop(
    deploy: DeployFn,
    model: ResidualStateSpace,
    policy: torch.nn.Module,
    rom_cost: Callable[[torch.Tensor, torch.Tensor, np.ndarray], torch.Tensor],
    initial_data: Sequence[Deployment],
    *,
    feedback: Any,
    episodes: int = 6,
    mode: str = "mixed",
    open_loop_episodes: int = 2,
    rom_epochs: tuple[int, int] = (2000, 500),
    policy_steps: tuple[int, int] = (150, 50),
    rom_lr: float = 1e-4,
    policy_lr: float = 1e-3,
    stop_rel: float | None = 0.15,
    rom_window: int | None = None,
    policy_window: int | None = None,
    max_datasets: int = 6,
    rollouts: Sequence[Trajectory] | None = None,
    stabilized: StabilizedTraining | None = None,
    store: str | os.PathLike | RunStore | None = None,
    seed: int = 0,
    progress: bool = False,
    stop_converged: bool = False,
    fit_kwargs: dict[str, Any] | None = None,
    optimize_kwargs: dict[str, Any] | None = None,
    key_extra: Any = None,
    rom_validation: float | None = None,
    rom_patience: int | None = None,
    ensemble: int = 1,
    disagreement_weight: float = 0.0,
    proximal_weight: float = 0.0,
) -> AdaptiveResult:
    """Run the paper's adaptive ROM-based RL loop (section 2.3; settings of section 4.2).

    Episode ``k``: (c) ROM update of the NODE term on :func:`select_datasets` of the data so
    far (``rom_epochs[0]`` epochs in episode 0, ``rom_epochs[1]`` later, warm-started),
    (d) policy update by Adam on ``J_ROM`` through closed-loop ROM rollouts
    (``policy_steps[0]`` / ``[1]`` steps, warm-started), (e) ``deploy(frozen copy, k)``,
    (b) aggregation. Both updates stop early by the paper's 15 % rule: after at least ``W``
    epochs/steps, stop once the loss improved by less than ``stop_rel`` over the last ``W``.
    A deployment that raises :class:`~flowctl._validation.SimulationDiverged`, returns
    ``stable=False`` or a non-finite metric is recorded as unstable (metric ``inf``), never
    used for ROM training and never the best; the loop goes on. A ROM update whose training
    rollout diverges is undone, a policy update that diverges at its first evaluation is
    skipped (later divergences halve the step, see :func:`flowctl.design.optimize`); both are
    noted in the record's ``info``.

    Parameters
    ----------
    deploy : callable
        ``deploy(policy, episode) -> Deployment``: runs a frozen deep copy of the policy
        (``a = policy(feedback @ q)``) in the environment from ``t_on`` on.
    model : flowctl.node.ResidualStateSpace
        The ROM, e.g. a :class:`~flowctl.node.NODEStateSpace` around the OpInf ``A, B``;
        trained in place (``A, B`` frozen).
    policy : torch.nn.Module
        The policy ``pi_theta``: ``y_fb`` (B, n_fb) -> ``a`` (B, m), e.g.
        :class:`~flowctl.design.MLPPolicy`; trained in place, returned with the best episode's
        parameters. Its parameters at the call are ``theta_0``; each policy update starts
        from the previous episode's deployed policy (the paper's warm start, also after an
        unstable deployment), with ``stabilized`` from the most recent non-dangerous one
        (``theta_0`` if there is none).
    rom_cost : callable
        ``rom_cost(q, a, t) -> scalar tensor``, ``J_ROM`` to minimise, with ``q`` (B, N, r)
        the ROM states, ``a`` (B, N, m) the applied actuation and ``t`` (N,) the sample times
        (numpy) of one group of rollouts; summed over groups of different time grids.
    initial_data : sequence of Deployment
        ``D_0``, the uncontrolled run first (its metric is the reference of the stabilized
        rule), e.g. ``[uncontrolled, opposition control]``; every entry needs a trajectory.
        For closed-loop ROM training the policy of a controlled initial dataset is taken from
        ``trajectory.policy`` (e.g. the gain matrix (m, n_fb)); one without is driven by its
        recorded actuation throughout.
    feedback : array_like, shape (n_fb, r)
        Feedback map ``C_fb``: ``y_fb = C_fb q`` is the policy input (cylinder:
        ``[u1 - u2, u3 - u4]``).
    episodes : int
        Number of episodes ``K``, ``>= 1``.
    mode : {'open_loop', 'closed_loop', 'mixed'}
        ROM-training mode; ``'mixed'``: open loop in the first ``open_loop_episodes``
        episodes, closed loop after (paper, section 4.2).
    open_loop_episodes : int
        See ``mode`` (paper: 2), ``>= 0``.
    rom_epochs : (int, int)
        ``M`` in episode 0 and in later ones (paper: 2000, 500).
    policy_steps : (int, int)
        ``N`` in episode 0 and in later ones (paper: 150, 50).
    rom_lr, policy_lr : float
        Adam learning rates of the two updates (paper: 1e-4 for the ROM).
    stop_rel : float or None
        Threshold of the 15 % rule for both updates; ``None``: run the full budgets.
    rom_window, policy_window : int, optional
        Windows ``W`` of that rule (epochs, steps). The paper gives none; default a fifth of
        the episode's budget (400/100 epochs, 30/10 steps at the paper's sizes).
    max_datasets : int
        Most datasets in a ROM update (paper: 6 = uncontrolled + previous + best four),
        ``>= 1``.
    rollouts : sequence of Trajectory, optional
        ROM rollouts of the policy update: ``q[0]`` (or ``q`` of shape (r,)) is the initial
        state, ``t`` (N,) the sample times, ``a`` the actuation before ``t_on``. Default: the
        trajectory of ``initial_data[0]`` with its ``t_on``.
    stabilized : StabilizedTraining, optional
        Switch on the stabilized training (see :class:`StabilizedTraining`).
    store : path-like or flowctl.runstore.RunStore, optional
        Run directory: each finished episode is written atomically (policy and model state
        dicts, trajectory arrays, record as JSON); a rerun with the same store and settings
        reuses every finished episode without deploying again and gives the same result. A
        path opens ``RunStore(path, resume=True)``; a ``RunStore`` is used with its own
        ``resume`` flag. Episodes stored with other settings or initial states are recomputed.
    seed : int
        Base seed: episode ``k`` seeds its ROM update and policy update with ``seed + k``.
    progress : bool
        Show a tqdm bar over episodes.
    stop_converged : bool
        Another reading of the paper's 15 % sentence: also stop the *loop* after an episode
        (``k >= 1``) in which both the ROM update and the policy update lowered their loss by
        less than ``stop_rel`` (default False: run all episodes).
    fit_kwargs : dict, optional
        Extra keyword arguments of ``model.fit`` (e.g. ``segment``, ``grad_clip``, ``dt``).
    optimize_kwargs : dict, optional
        Extra keyword arguments of :func:`flowctl.design.optimize` (e.g. ``max_grad_norm``).
    key_extra : JSON-able, optional
        Settings of ``deploy`` and ``rom_cost`` that the loop cannot see (the environment's
        configuration, the cost window, the sensors): they enter the ``store`` key, so a
        rerun after changing them recomputes the episodes instead of reusing stale ones.
        The model's and policy's structure, settings and weights are always in the key;
        ``deploy`` and ``rom_cost`` themselves are not (callables cannot be hashed by
        content).
    rom_validation : float, optional
        Held-out early stopping of the ROM update: this share (0 < f < 1) of every
        selected trajectory's samples, at its end, is kept out of training
        (:func:`holdout_split`), and training stops once the loss there has not improved
        for ``rom_patience`` epochs, keeping the parameters that were best on it. It
        replaces the 15 % rule on the training loss for the ROM (the policy keeps it), so
        ``rom_epochs`` can be the paper's budgets. ``None`` (default): off.
    rom_patience : int, optional
        Patience (epochs) of that rule; default ``rom_window``, else a fifth of the
        episode's budget.
    ensemble : int
        Number ``K`` of ROMs (the paper's future work; default 1, the paper's loop). Member 0
        is ``model`` trained on the selected datasets; members 1 .. K-1 start as copies of
        ``model`` with their weights perturbed by 10 % of each tensor's rms and are trained
        on bootstrap resamples of the datasets (their own seeds). The
        policy update minimises the members' mean ``J_ROM`` (plus the disagreement term).
        Each ROM update and policy step costs about K times as much.
    disagreement_weight : float
        Weight ``w >= 0`` of the ensemble's spread in the policy's cost,
        ``J = mean_j J_ROM,j + w D`` with ``D`` :func:`ensemble_disagreement` of the
        members' rollouts normalised by the mean squared deviation of
        ``initial_data[0]``'s recorded states from their mean (``D = 1``: the members
        disagree by as much as the uncontrolled flow fluctuates). Needs ``ensemble >= 2``
        when > 0.
    proximal_weight : float
        Weight ``w >= 0`` of a trust region on the policy update of episodes ``k >= 1`` (not
        in the paper): ``J = J_ROM + w J_ROM(pi_0) P`` with ``pi_0`` the update's start and
        ``P = mean (pi(y) - pi_0(y))^2 / mean pi_0(y)^2`` over the feedback samples of the
        last deployment, so a change of the law as large as the law itself costs as much
        as its predicted cost. The ROM is fitted where the flow went under ``pi_0``; the term
        keeps the update near there. Default 0: off.

    Returns
    -------
    AdaptiveResult
        Records, all datasets, the best stable episode, the model and the best policy.
    """
    # ----- arguments ----------------------------------------------------------------------
    if not callable(deploy):
        raise TypeError(f"deploy must be callable, got {type(deploy).__name__}")
    if not isinstance(model, ResidualStateSpace):
        raise TypeError(f"model must be a flowctl.node.ResidualStateSpace, got "
                        f"{type(model).__name__}")
    if not isinstance(policy, torch.nn.Module):
        raise TypeError(f"policy must be a torch.nn.Module, got {type(policy).__name__}")
    if not any(p.requires_grad for p in policy.parameters()):
        raise ValueError("policy has no trainable parameters")
    if not callable(rom_cost):
        raise TypeError(f"rom_cost must be callable, got {type(rom_cost).__name__}")
    if isinstance(initial_data, Deployment) or not isinstance(initial_data, Sequence) \
            or not initial_data:
        raise TypeError("initial_data must be a non-empty sequence of Deployment")
    for i, d in enumerate(initial_data):
        if not isinstance(d, Deployment):
            raise TypeError(f"initial_data[{i}] must be a Deployment, got {type(d).__name__}")
        if d.trajectory is None:
            raise ValueError(f"initial_data[{i}] has no trajectory")
    fb = as_finite_array(feedback, "feedback", ndim=2)
    if fb.shape[1] != model.r:
        raise ValueError(f"feedback must have shape (n_fb, {model.r}), got {fb.shape}")
    n_fb = fb.shape[0]
    episodes = nonneg_int(episodes, "episodes", minimum=1)
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
    open_loop_episodes = nonneg_int(open_loop_episodes, "open_loop_episodes")
    rom_epochs = _budget_pair(rom_epochs, "rom_epochs")
    policy_steps = _budget_pair(policy_steps, "policy_steps")
    rom_lr = positive(rom_lr, "rom_lr")
    policy_lr = positive(policy_lr, "policy_lr")
    if stop_rel is not None:
        stop_rel = positive(stop_rel, "stop_rel")
    if rom_window is not None:
        rom_window = nonneg_int(rom_window, "rom_window", minimum=1)
    if policy_window is not None:
        policy_window = nonneg_int(policy_window, "policy_window", minimum=1)
    max_datasets = nonneg_int(max_datasets, "max_datasets", minimum=1)
    if stabilized is not None and not isinstance(stabilized, StabilizedTraining):
        raise TypeError(f"stabilized must be a StabilizedTraining or None, got "
                        f"{type(stabilized).__name__}")
    seed = nonneg_int(seed, "seed")
    if rom_validation is not None:
        rom_validation = positive(rom_validation, "rom_validation")
        if rom_validation >= 1:
            raise ValueError(f"rom_validation must be in (0, 1), got {rom_validation}")
    if rom_patience is not None:
        rom_patience = nonneg_int(rom_patience, "rom_patience", minimum=1)
    ensemble = nonneg_int(ensemble, "ensemble", minimum=1)
    disagreement_weight = positive(disagreement_weight, "disagreement_weight", strict=False)
    if disagreement_weight > 0 and ensemble < 2:
        raise ValueError("disagreement_weight > 0 needs ensemble >= 2")
    proximal_weight = positive(proximal_weight, "proximal_weight", strict=False)
    fit_kwargs = dict(fit_kwargs or {})
    optimize_kwargs = dict(optimize_kwargs or {})
    reserved = {"mode", "epochs", "lr", "feedback", "early_stop", "stop_rel", "seed",
                "progress", "policy", "validation", "patience"}
    if reserved & set(fit_kwargs):
        raise ValueError(f"fit_kwargs must not set {sorted(reserved & set(fit_kwargs))}")
    reserved_opt = {"lr", "max_steps", "early_stop", "seed", "progress"}
    if reserved_opt & set(optimize_kwargs):
        raise ValueError(f"optimize_kwargs must not set "
                         f"{sorted(reserved_opt & set(optimize_kwargs))}")
    metric_ref = initial_data[0].metric
    if stabilized is not None and not (math.isfinite(metric_ref) and metric_ref > 0):
        raise ValueError("stabilized training needs a finite metric > 0 of initial_data[0] "
                         f"(the uncontrolled reference), got {metric_ref}")
    if rollouts is None:
        tr0 = initial_data[0].trajectory
        rollouts = [Trajectory(t=tr0.t, q=tr0.q, a=tr0.a, t_on=tr0.t_on)]
    groups = _RolloutGroups(rollouts, model)
    if isinstance(store, (str, os.PathLike)):
        store = RunStore(store, resume=True)
    elif store is not None and not isinstance(store, RunStore):
        raise TypeError(f"store must be a path, a RunStore or None, got {type(store).__name__}")

    # ----- state --------------------------------------------------------------------------
    theta0 = _state_copy(policy)
    key = ""
    if store is not None:
        key = config_key({
            "format": _STORE_FORMAT, "mode": mode, "open_loop_episodes": open_loop_episodes,
            "rom_epochs": rom_epochs, "policy_steps": policy_steps, "rom_lr": rom_lr,
            "policy_lr": policy_lr, "stop_rel": stop_rel, "rom_window": rom_window,
            "policy_window": policy_window, "max_datasets": max_datasets,
            "stabilized": None if stabilized is None else dataclasses.asdict(stabilized),
            "seed": seed, "feedback": fb.tolist(), "model": type(model).__name__,
            "policy": type(policy).__name__, "start": _fingerprint(model, policy),
            "data": _data_fingerprint(initial_data), "fit_kwargs": repr(sorted(
                fit_kwargs.items())), "optimize_kwargs": repr(sorted(optimize_kwargs.items())),
            "rollouts": _data_fingerprint([Deployment(tr, 0.0) for tr in rollouts]),
            "extra": key_extra,
            # only when set, so that stores written before these options still resume
            **({"rom_options": {"validation": rom_validation, "patience": rom_patience,
                                "ensemble": ensemble, "weight": disagreement_weight}}
               if (rom_validation is not None or ensemble > 1) else {}),
            **({"proximal_weight": proximal_weight} if proximal_weight > 0 else {}),
        })
    members = [model] + [perturbed_copy(model, [seed, j]) for j in range(1, ensemble)]
    q_rec = np.asarray(initial_data[0].trajectory.q, dtype=float)
    spread_scale = float(np.mean(((q_rec - q_rec.mean(axis=0)) ** 2).sum(axis=-1))) \
        if q_rec.ndim == 2 else 0.0
    if disagreement_weight > 0 and not spread_scale > 0:
        raise ValueError("disagreement_weight > 0 needs initial_data[0].trajectory.q that "
                         "varies in time (its spread normalises the disagreement)")
    n_init = len(initial_data)
    datasets: list[Deployment] = list(initial_data)
    ds_policies: list[Any] = [None] * n_init  # policy that produced each dataset (CL training)
    records: list[EpisodeRecord] = []
    resuming = store is not None and store.resume

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=episodes, desc="adaptive loop")
    try:
        for k in range(episodes):
            name = f"adaptive_episode_{k:04d}"
            if resuming and store.has(name, key):
                rec, dep = _load_episode(store, k)
                model.load_state_dict(rec.model_state)
                for mem, st in zip(members[1:], rec.ensemble_states):
                    mem.load_state_dict(st)
                policy.load_state_dict(rec.policy_state)
                records.append(rec)
                datasets.append(dep)
                ds_policies.append(_frozen_copy(policy, rec.policy_state))
                store.reused.append(name)
            else:
                resuming = False  # later episodes depend on this one: recompute them all
                rec, dep, pcopy = _episode(
                    k, deploy=deploy, members=members, policy=policy, rom_cost=rom_cost,
                    datasets=datasets, ds_policies=ds_policies, records=records,
                    n_init=n_init, fb=fb, n_fb=n_fb, mode=mode,
                    open_loop_episodes=open_loop_episodes, rom_epochs=rom_epochs,
                    policy_steps=policy_steps, rom_lr=rom_lr, policy_lr=policy_lr,
                    stop_rel=stop_rel, rom_window=rom_window, policy_window=policy_window,
                    max_datasets=max_datasets, groups=groups, stabilized=stabilized,
                    metric_ref=metric_ref, theta0=theta0, seed=seed,
                    fit_kwargs=fit_kwargs, optimize_kwargs=optimize_kwargs,
                    rom_validation=rom_validation, rom_patience=rom_patience,
                    weight=disagreement_weight, spread_scale=spread_scale,
                    proximal_weight=proximal_weight)
                records.append(rec)
                datasets.append(dep)
                ds_policies.append(pcopy)
                if store is not None:
                    _save_episode(store, key, rec, dep)
                    store.computed.append(name)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(metric=f"{rec.metric:.4g}")
            if stop_converged and k >= 1 and stop_rel is not None \
                    and _converged(rec, stop_rel):
                break
    finally:
        if bar is not None:
            bar.close()

    stable_recs = [r for r in records if r.stable and math.isfinite(r.metric)]
    best = min(stable_recs, key=lambda r: (r.metric, r.index)) if stable_recs else None
    policy.load_state_dict(best.policy_state if best is not None else theta0)
    return AdaptiveResult(episodes=records, datasets=datasets, best=best, model=model,
                          policy=policy, ensemble=members[1:])


def _proximal_term(policy: torch.nn.Module, members: list[ResidualStateSpace],
                   groups: _RolloutGroups, fb: np.ndarray, rom_cost: Callable[..., Any],
                   weight: float, spread_scale: float, last: Trajectory, w: float
                   ) -> tuple[Callable[[], torch.Tensor], float]:
    """The trust region of ``proximal_weight`` around the policy as it is now."""
    dtype = module_dtype(policy)
    X = torch.as_tensor(np.asarray(last.q, float) @ fb.T, dtype=dtype)
    with torch.no_grad():
        out0 = policy(X)
        j0 = float(groups.cost(members, policy, fb, rom_cost, weight, spread_scale))
    size = float(torch.mean(out0 ** 2))
    if not (size > 0 and math.isfinite(j0)):
        return (lambda: torch.zeros((), dtype=dtype)), 0.0
    scale = w * abs(j0) / size

    def term() -> torch.Tensor:
        return scale * torch.mean((policy(X) - out0) ** 2)

    return term, scale


def _relative_drop(history: Sequence[float]) -> float:
    vals = [v for v in history if math.isfinite(v)]
    if not vals:
        # a failed update (diverged, nothing finite) is not evidence of convergence
        return math.inf
    if vals[0] == 0:
        return 0.0
    return (vals[0] - min(vals)) / abs(vals[0])


def _converged(rec: EpisodeRecord, stop_rel: float) -> bool:
    return (_relative_drop(rec.rom_loss) < stop_rel
            and _relative_drop(rec.policy_loss) < stop_rel)


def _episode(k: int, *, deploy: DeployFn, members: list[ResidualStateSpace],
             policy: torch.nn.Module,
             rom_cost: Callable[..., torch.Tensor], datasets: list[Deployment],
             ds_policies: list[Any], records: list[EpisodeRecord], n_init: int,
             fb: np.ndarray, n_fb: int, mode: str, open_loop_episodes: int,
             rom_epochs: tuple[int, int], policy_steps: tuple[int, int], rom_lr: float,
             policy_lr: float, stop_rel: float | None, rom_window: int | None,
             policy_window: int | None, max_datasets: int, groups: _RolloutGroups,
             stabilized: StabilizedTraining | None, metric_ref: float,
             theta0: dict[str, torch.Tensor], seed: int, fit_kwargs: dict[str, Any],
             optimize_kwargs: dict[str, Any], rom_validation: float | None,
             rom_patience: int | None, weight: float, spread_scale: float,
             proximal_weight: float = 0.0
             ) -> tuple[EpisodeRecord, Deployment, torch.nn.Module]:
    """One episode: ROM update, policy update, deployment (see :func:`adaptive_loop`)."""
    t_start = time.perf_counter()
    model = members[0]
    info: dict[str, Any] = {}
    mode_k = mode if mode != "mixed" else ("open_loop" if k < open_loop_episodes
                                           else "closed_loop")
    dangerous = [False] * n_init + [r.dangerous for r in records]
    stable = [d.stable and d.trajectory is not None for d in datasets]
    sel = select_datasets([d.metric for d in datasets], stable=stable,
                          dangerous=dangerous if stabilized is not None else None,
                          max_datasets=max_datasets)

    # policy start: warm start from the previous episode, or (stabilized) from the most
    # recent episode whose deployment was neither unstable nor dangerous, else theta_0
    init_from: int | None = records[-1].index if records else None
    init_state = records[-1].policy_state if records else theta0
    if stabilized is not None and records:
        # "the most recent historical version that produced stable results" (seed
        # appendix): a dangerous policy is stable in the solver's sense, but restarting
        # from it would also freeze the repulsion, whose gradient is exactly zero at d = 0
        good = [r for r in records if not r.dangerous]
        init_from = good[-1].index if good else None
        init_state = good[-1].policy_state if good else theta0
    policy.load_state_dict(init_state)
    info["policy_init"] = init_from

    # (c) ROM update on the selected datasets
    trajs = [_training_trajectory(datasets[i], ds_policies[i], model.m, n_fb, mode_k)
             for i in sel]
    epochs = rom_epochs[0] if k == 0 else rom_epochs[1]
    t_rom, c_rom = time.perf_counter(), time.process_time()
    rom_loss, rom_info = update_members(
        members, trajs, episode=k, mode=mode_k, epochs=epochs, lr=rom_lr, feedback=fb,
        stop_rel=stop_rel, window=rom_window, validation=rom_validation,
        patience=rom_patience, seed=seed, fit_kwargs=fit_kwargs)
    info.update(rom_info)
    info["rom_wall_time"] = time.perf_counter() - t_rom
    info["rom_cpu_time"] = time.process_time() - c_rom
    model_state = _state_copy(model)

    # (d) policy update on the ROM (+ repulsion from dangerous policies)
    penalty: Callable[[], torch.Tensor] | None = None
    if stabilized is not None and stabilized.lambda_rep > 0:
        bad_states = [r.policy_state for r in records if r.dangerous]
        # the paper spans X over "all stable datasets"; the dangerous ones are left out
        # here so that the grid covers the region the safe policies actually visit, and
        # a dangerous policy's large excursions do not dilute it
        good_trajs = [datasets[i].trajectory for i in range(len(datasets))
                      if stable[i] and not dangerous[i]]
        info["n_repelled"] = len(bad_states)
        if bad_states and good_trajs:
            X = torch.as_tensor(sampling_grid(good_trajs, fb, stabilized.grid),
                                dtype=module_dtype(policy))
            with torch.no_grad():
                bad_out = torch.stack([_frozen_copy(policy, s)(X) for s in bad_states])

            def penalty() -> torch.Tensor:
                return repulsive_penalty(policy, bad_out, X, lambda_rep=stabilized.lambda_rep,
                                         tau=stabilized.tau)

    prox = None
    if proximal_weight > 0 and records and datasets[-1].trajectory is not None:
        prox = _proximal_term(policy, members, groups, fb, rom_cost, weight, spread_scale,
                              datasets[-1].trajectory, proximal_weight)
        info["proximal_scale"] = prox[1]

    def loss_fn() -> torch.Tensor:
        j = groups.cost(members, policy, fb, rom_cost, weight, spread_scale)
        if prox is not None:
            j = j + prox[0]()
        return j if penalty is None else j + penalty()

    steps = policy_steps[0] if k == 0 else policy_steps[1]
    policy_loss: list[float] = []
    model_grads = [p for mem in members for p in mem.parameters() if p.requires_grad]
    for p in model_grads:  # the ROM is fixed here: no weight gradients for it
        p.requires_grad_(False)
    t_pol, c_pol = time.perf_counter(), time.process_time()
    try:
        res = optimize(policy, loss_fn, lr=policy_lr, max_steps=steps,
                       early_stop=None if stop_rel is None else
                       ("rel_decrease", stop_rel, policy_window or max(1, steps // 5)),
                       seed=seed + k, **optimize_kwargs)
        policy_loss = list(res.history)
        info["policy_stopped_reason"] = res.stopped_reason
        info["policy_n_diverged"] = res.n_diverged
    except SimulationDiverged as exc:
        policy.load_state_dict(init_state)
        policy_loss = [math.nan]
        info["policy_update_error"] = str(exc)
    finally:
        for p in model_grads:
            p.requires_grad_(True)
    info["policy_wall_time"] = time.perf_counter() - t_pol
    info["policy_cpu_time"] = time.process_time() - c_pol

    # (e) deployment in the environment
    policy_state = _state_copy(policy)
    pcopy = _frozen_copy(policy)
    try:
        dep = deploy(copy.deepcopy(pcopy), k)
        if not isinstance(dep, Deployment):
            raise TypeError(f"deploy must return a Deployment, got {type(dep).__name__}")
    except SimulationDiverged as exc:
        dep = Deployment(None, math.inf, False, {"error": str(exc)})
    if not dep.stable or not math.isfinite(dep.metric) or dep.trajectory is None:
        dep = Deployment(dep.trajectory, math.inf, False, dep.info)
    if dep.stable:
        # the ROM's closed-loop training needs the deployed policy, not the caller's record
        dep = dataclasses.replace(dep, trajectory=dataclasses.replace(dep.trajectory,
                                                                      policy=None))
    is_dangerous = not dep.stable
    if stabilized is not None:
        is_dangerous = stabilized.is_dangerous(dep.metric, metric_ref, dep.stable)
    info["deploy"] = dep.info
    rec = EpisodeRecord(index=k, mode=mode_k, metric=dep.metric, stable=dep.stable,
                        dangerous=is_dangerous, rom_loss=rom_loss, policy_loss=policy_loss,
                        policy_state=policy_state, datasets=sel, info=info,
                        wall_time=time.perf_counter() - t_start, model_state=model_state,
                        ensemble_states=[_state_copy(mem) for mem in members[1:]])
    return rec, dep, pcopy
