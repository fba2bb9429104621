"""The two implementations of TD3 and SAC behind one interface, trained chunk by chunk.

:func:`train_chunk` continues one training run (algorithm, implementation, reward, seed)
from the checkpoint of its previous chunk to a given episode count and writes the checkpoint
of this chunk. Both implementations see the same environment, wrapped the same way:

* :class:`CFDClock` counts the CFD time units each episode consumes (the uncontrolled
  lead-in of a reset plus one control period per step) and the wall seconds spent in the
  flow solver, so that the gradient-update time is the rest;
* every episode ``k`` of a run seeded ``seed`` starts from
  ``env.reset(seed=episode_seed(seed, k))`` (ours does this itself; for stable-baselines3,
  whose vectorised env seeds only its first reset, :class:`EpisodeSeeds` does it).

Resume. Ours checkpoints after every episode (networks, optimisers, buffer, every RNG
state: :mod:`flowctl.design.drl.common`), so a chunk killed midway continues from its last
episode and gives the numbers of an uninterrupted run. stable-baselines3 resumes at chunk
boundaries: its model file (networks, optimisers, counters, action noise), the filled part
of its replay buffer and the global RNG states it draws from (``random``, ``numpy``,
``torch``, the action space's generator) are saved at the end of each chunk and restored at
the start of the next (stable-baselines3's own ``save`` keeps neither the buffer nor the
RNG states), and a chunk ends by its step count after its last transition is stored and
trained on, so a run trained in chunks -- resumed or not -- equals one uninterrupted
``learn`` call. A stable-baselines3 chunk killed midway restarts from its first episode.
"""

from __future__ import annotations

import copy
import hashlib
import math
import os
import random
import shutil
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from flowctl._validation import check_choice, in_range, nonneg_int, positive
from flowctl.design.drl import SAC, TD3
from flowctl.design.drl.common import episode_seed
from flowctl.runstore import atomic_write_bytes

__all__ = ["ChunkResult", "CFDClock", "EpisodeSeeds", "DecayingNormalNoise", "train_chunk",
           "sb3_kwargs",
           "ours_kwargs", "policy_hash", "train_linear"]


class ChunkResult(NamedTuple):
    """What :func:`train_chunk` returns (see there)."""

    rows: dict[str, Any]
    best_policy: nn.Module
    final_policy: nn.Module
    clock: dict[str, float]


class CFDClock(gym.Wrapper):
    """Counts the CFD time units and the solver wall time an environment consumes.

    Parameters
    ----------
    env : gymnasium.Env
        An environment whose ``reset`` info may hold ``lead_in`` (D/U of uncontrolled
        lead-in) and each of whose steps advances the flow by ``time_per_step``.
    time_per_step : float
        CFD time units of one step (the control period, D/U).
    """

    def __init__(self, env: gym.Env, time_per_step: float) -> None:
        super().__init__(env)
        self.time_per_step = positive(time_per_step, "time_per_step")
        self.units = 0.0
        self.lead_in = 0.0
        self.solver_s = 0.0
        self.steps = 0

    def reset(self, **kwargs: Any) -> Any:
        """Reset the wrapped env; its lead-in counts as CFD time.

        Parameters
        ----------
        **kwargs
            ``seed``, ``options``.

        Returns
        -------
        tuple
            ``(observation, info)`` of the wrapped env.
        """
        t0 = time.perf_counter()
        obs, info = self.env.reset(**kwargs)
        self.solver_s += time.perf_counter() - t0
        self.units += float(info.get("lead_in", 0.0))
        self.lead_in += float(info.get("lead_in", 0.0))
        return obs, info

    def step(self, action: Any) -> Any:
        """Step the wrapped env; one step is ``time_per_step`` CFD time units.

        Parameters
        ----------
        action : array_like

        Returns
        -------
        tuple
            ``(observation, reward, terminated, truncated, info)``.
        """
        t0 = time.perf_counter()
        out = self.env.step(action)
        self.solver_s += time.perf_counter() - t0
        self.units += self.time_per_step
        self.steps += 1
        return out


class EpisodeSeeds(gym.Wrapper):
    """Resets episode ``k`` with ``seed = episode_seed(seed, k)``, whatever seed is passed.

    Parameters
    ----------
    env : gymnasium.Env
    seed : int
        The run's seed.
    first_episode : int
        Index of the episode the next reset starts.
    """

    def __init__(self, env: gym.Env, seed: int, first_episode: int = 0) -> None:
        super().__init__(env)
        self.base_seed = int(seed)
        self.episode = int(first_episode)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Any:
        """Reset with this episode's seed (the ``seed`` argument is ignored).

        Parameters
        ----------
        seed : int or None
            Ignored: the episode index fixes the seed.
        options : dict or None

        Returns
        -------
        tuple
            ``(observation, info)``.
        """
        out = self.env.reset(seed=episode_seed(self.base_seed, self.episode), options=options)
        self.episode += 1
        return out


class DecayingNormalNoise:
    """Gaussian exploration noise whose standard deviation decays per episode (TD3).

    stable-baselines3 calls ``reset()`` at the end of every episode; each call multiplies the
    standard deviation by ``decay`` -- the paper's "decay rate 0.998" read per episode, as
    :class:`flowctl.design.drl.TD3` reads it. Draws come from ``numpy.random`` (global), as
    stable-baselines3's own ``NormalActionNoise``.

    Parameters
    ----------
    sigma : float
        Initial standard deviation (normalised action units).
    decay : float
        Factor per episode, in ``(0, 1]``.
    dim : int
        Action dimension.
    """

    def __init__(self, sigma: float, decay: float, dim: int) -> None:
        self.sigma = positive(sigma, "sigma", strict=False)
        self.decay = in_range(decay, "decay", 0.0, 1.0, low_open=True)
        self.dim = nonneg_int(dim, "dim", minimum=1)
        #: stable-baselines3's learn() also resets the noise when it starts; a resumed run
        #: sets this so that its start does not decay the noise a second time
        self.skip_next_reset = False

    def __call__(self) -> np.ndarray:
        """Draw one noise vector.

        Returns
        -------
        numpy.ndarray, shape (dim,)
        """
        return np.random.normal(0.0, self.sigma, self.dim)  # noqa: NPY002 (as SB3)

    def reset(self) -> None:
        """End of an episode: decay the standard deviation."""
        if self.skip_next_reset:
            self.skip_next_reset = False
            return
        self.sigma *= self.decay


# ----------------------------------------------------------------------------- hyperparameters
def ours_kwargs(algo: str, hp: Mapping[str, Any]) -> dict[str, Any]:
    """Constructor arguments of :class:`flowctl.design.drl.TD3` / ``SAC`` from a config table.

    Parameters
    ----------
    algo : {'td3', 'sac'}
    hp : mapping
        The study's ``[td3]`` or ``[sac]`` table.

    Returns
    -------
    dict
    """
    check_choice(algo, "algo", ("td3", "sac"))
    kw = {k: hp[k] for k in ("lr", "gamma", "buffer_size", "batch_size", "tau",
                             "learning_starts")}
    kw["hidden"] = tuple(int(h) for h in hp["hidden"])
    if algo == "td3":
        kw.update({k: hp[k] for k in ("policy_delay", "target_noise", "noise_clip",
                                      "exploration_noise", "noise_decay")})
    else:
        kw.update(target_entropy=hp["target_entropy"], init_alpha=hp["init_alpha"])
    return kw


def sb3_kwargs(algo: str, hp: Mapping[str, Any]) -> dict[str, Any]:
    """Constructor arguments of stable-baselines3's ``TD3`` / ``SAC`` from a config table.

    The same values as :func:`ours_kwargs`: ReLU MLPs of the given widths for actor and
    critics, Adam in torch's fused form (as ours), one environment step and one gradient
    update per training iteration, TD3's
    exploration by :class:`DecayingNormalNoise`, SAC's temperature learned from
    ``init_alpha`` (``ent_coef='auto_<init_alpha>'``) towards ``target_entropy``.

    Parameters
    ----------
    algo : {'td3', 'sac'}
    hp : mapping
        The study's ``[td3]`` or ``[sac]`` table.

    Returns
    -------
    dict
    """
    check_choice(algo, "algo", ("td3", "sac"))
    kw: dict[str, Any] = {
        "learning_rate": hp["lr"], "gamma": hp["gamma"], "buffer_size": int(hp["buffer_size"]),
        "batch_size": int(hp["batch_size"]), "tau": hp["tau"],
        "learning_starts": int(hp["learning_starts"]), "train_freq": (1, "step"),
        "gradient_steps": 1,
        "policy_kwargs": {"net_arch": [int(h) for h in hp["hidden"]],
                          "activation_fn": nn.ReLU,
                          # torch's fused Adam, as ours uses (flowctl.design.drl.common.adam):
                          # the same algorithm and defaults in one kernel, 10-15 % fewer CPU
                          # seconds per update than the per-tensor loop on this machine
                          "optimizer_kwargs": {"fused": True}}}
    if algo == "td3":
        kw.update(policy_delay=int(hp["policy_delay"]),
                  target_policy_noise=hp["target_noise"], target_noise_clip=hp["noise_clip"],
                  action_noise=DecayingNormalNoise(hp["exploration_noise"], hp["noise_decay"],
                                                   1))
    else:
        kw.update(ent_coef=f"auto_{float(hp['init_alpha'])}",
                  target_entropy=float(hp["target_entropy"]), target_update_interval=1)
    return kw


def policy_hash(module: nn.Module) -> str:
    """SHA-256 (16 hex digits) of a module's parameters and buffers.

    Parameters
    ----------
    module : torch.nn.Module

    Returns
    -------
    str
    """
    if not isinstance(module, nn.Module):
        raise TypeError(f"module must be a torch.nn.Module, got {type(module).__name__}")
    h = hashlib.sha256()
    for name, v in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(np.ascontiguousarray(v.detach().cpu().numpy()).tobytes())
    return h.hexdigest()[:16]


# ----------------------------------------------------------------------------- ours
def _ours_chunk(env: CFDClock, algo: str, hp: Mapping[str, Any], seed: int, start: int,
                stop: int, ckpt_in: str, ckpt_out: Path) -> tuple[dict, nn.Module]:
    cls = TD3 if algo == "td3" else SAC
    agent = cls(env, seed=seed, **ours_kwargs(algo, hp))
    work = ckpt_out.with_name(ckpt_out.stem + "_work.pt")
    # a killed run of this chunk left a per-episode checkpoint: continue from it
    if start > 0 and not work.exists():
        shutil.copyfile(ckpt_in, work)
    agent.learn(stop, store=work.parent, store_name=work.stem)
    os.replace(work, ckpt_out)
    log = agent.log
    if len(log.returns) != stop:
        raise RuntimeError(f"checkpoint holds {len(log.returns)} episodes, expected {stop}")
    rows = {"returns": [float(r) for r in log.returns[start:stop]],
            "lengths": [int(n) for n in log.lengths[start:stop]],
            "mean_cd": [float(i.get("cd", math.nan)) for i in log.infos[start:stop]]}
    best = int(np.argmax(log.returns))
    rows.update(best_episode=best, best_return=float(log.returns[best]),
                updates=int(agent.updates), env_steps=int(agent.total_steps))
    return rows, agent.best_policy_module(), agent.policy_module()


# ----------------------------------------------------------------------------- stable-baselines3
class _SB3Deterministic(nn.Module):
    """The deterministic action of an SB3 actor (TD3: ``mu(s)``; SAC: ``tanh(mean)``)."""

    def __init__(self, actor: nn.Module, sac: bool) -> None:
        super().__init__()
        self.actor = actor
        self.sac = sac

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Map observations to actions in ``[-1, 1]``.

        Parameters
        ----------
        obs : torch.Tensor, shape (..., obs_dim)

        Returns
        -------
        torch.Tensor, shape (..., act_dim)
        """
        obs = obs.to(torch.float32)
        flat = obs.reshape(-1, obs.shape[-1])
        a = self.actor(flat, deterministic=True) if self.sac else self.actor(flat)
        return a.reshape(*obs.shape[:-1], a.shape[-1])


def _sb3_buffer_state(buf: Any) -> dict[str, Any]:
    n = buf.buffer_size if buf.full else buf.pos
    out = {k: torch.from_numpy(np.ascontiguousarray(getattr(buf, k)[:n]))
           for k in ("observations", "next_observations", "actions", "rewards", "dones",
                     "timeouts")}
    out.update(pos=int(buf.pos), full=bool(buf.full))
    return out


def _sb3_buffer_load(buf: Any, state: Mapping[str, Any]) -> None:
    for k in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        v = state[k].numpy()
        getattr(buf, k)[: v.shape[0]] = v
    buf.pos, buf.full = int(state["pos"]), bool(state["full"])


class _EpisodeLog:
    """Per-episode returns, lengths, drag and the best actor of an SB3 run (a callback)."""

    def __init__(self, n_new: int, best_return: float, best_actor: dict | None,
                 best_episode: int, first: int) -> None:
        from stable_baselines3.common.callbacks import BaseCallback

        log = self

        class _CB(BaseCallback):
            def _on_step(self) -> bool:
                return log.on_step(self.model, self.locals)

        self.callback = _CB()
        self.n_new = n_new
        self.returns: list[float] = []
        self.lengths: list[int] = []
        self.mean_cd: list[float] = []
        self.best_return = best_return
        self.best_actor = best_actor
        self.best_episode = best_episode
        self.first = first
        self.target_steps = 0
        self._ret, self._n, self._cd = 0.0, 0, []

    def on_step(self, model: Any, loc: Mapping[str, Any]) -> bool:
        self._ret += float(loc["rewards"][0])
        self._n += 1
        info = loc["infos"][0]
        if "cd" in info:
            self._cd.append(float(info["cd"]))
        if not bool(loc["dones"][0]):
            return True
        self.returns.append(self._ret)
        self.lengths.append(self._n)
        self.mean_cd.append(float(np.mean(self._cd)) if self._cd else math.nan)
        if self._ret > self.best_return:
            self.best_return = self._ret
            self.best_episode = self.first + len(self.returns) - 1
            self.best_actor = {k: v.detach().clone() for k, v in model.actor.state_dict().items()}
        self._ret, self._n, self._cd = 0.0, 0, []
        # the chunk's last step ends learn() by its step count, after the transition is
        # stored and trained on, as in an uninterrupted run; only a diverged (shortened)
        # episode ends the chunk here, before its last transition is stored
        return len(self.returns) < self.n_new or model.num_timesteps >= self.target_steps


def _sb3_chunk(env: CFDClock, algo: str, hp: Mapping[str, Any], seed: int, start: int,
               stop: int, ckpt_in: str, ckpt_out: Path, steps_per_episode: int
               ) -> tuple[dict, nn.Module]:
    import stable_baselines3 as sb3

    cls = sb3.TD3 if algo == "td3" else sb3.SAC
    wrapped = EpisodeSeeds(env, seed, start)
    kw = sb3_kwargs(algo, hp)
    model = cls("MlpPolicy", wrapped, seed=seed, device="cpu", **kw)
    # a logger of our own: without one, every learn() makes a directory under the system's
    # temporary folder (SB3-<date>) that nothing removes; the study keeps its own records
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    side: dict[str, Any] = {"best_return": -math.inf, "best_actor": None, "best_episode": -1}
    if start > 0:
        p = torch.load(ckpt_in, map_location="cpu", weights_only=False)
        model.set_parameters(p["params"], exact_match=True, device="cpu")
        for k in ("num_timesteps", "_n_updates", "_episode_num"):
            setattr(model, k, p["counters"][k])
        if algo == "td3":
            model.action_noise.sigma = float(p["noise_sigma"])
            model.action_noise.skip_next_reset = True
        _sb3_buffer_load(model.replay_buffer, p["buffer"])
        if algo == "sac":
            # a tensor of the policy's optimiser, not in get_parameters(): restored in place
            with torch.no_grad():
                model.log_ent_coef.copy_(p["log_ent_coef"])
        random.setstate(p["rng"]["random"])
        np.random.set_state(p["rng"]["numpy"])  # noqa: NPY002 (SB3 draws from it)
        torch.set_rng_state(p["rng"]["torch"])
        model.action_space.np_random.bit_generator.state = p["rng"]["action_space"]
        side = p["side"]
    log = _EpisodeLog(stop - start, side["best_return"], side["best_actor"],
                      side["best_episode"], start)
    log.target_steps = model.num_timesteps + (stop - start) * steps_per_episode
    model.learn(total_timesteps=(stop - start) * steps_per_episode, callback=log.callback,
                reset_num_timesteps=False)
    if len(log.returns) != stop - start:
        raise RuntimeError(f"stable-baselines3 ran {len(log.returns)} episodes, expected "
                           f"{stop - start}")
    payload = {"params": model.get_parameters(),
               "counters": {k: int(getattr(model, k))
                            for k in ("num_timesteps", "_n_updates", "_episode_num")},
               "noise_sigma": model.action_noise.sigma if algo == "td3" else None,
               "buffer": _sb3_buffer_state(model.replay_buffer),
               "log_ent_coef": (model.log_ent_coef.detach().clone() if algo == "sac"
                                else None),
               "rng": {"random": random.getstate(),
                       "numpy": np.random.get_state(),  # noqa: NPY002 (SB3 draws from it)
                       "torch": torch.get_rng_state(),
                       "action_space": model.action_space.np_random.bit_generator.state},
               "side": {"best_return": log.best_return, "best_actor": log.best_actor,
                        "best_episode": log.best_episode}}
    import io

    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(ckpt_out, buf.getvalue())
    policies = []
    for state in (log.best_actor, model.actor.state_dict()):
        actor = copy.deepcopy(model.actor)
        actor.load_state_dict(state)
        policy = _SB3Deterministic(actor, algo == "sac").eval()
        for q in policy.parameters():
            q.requires_grad_(False)
        policies.append(policy)
    rows = {"returns": log.returns, "lengths": log.lengths, "mean_cd": log.mean_cd,
            "best_episode": int(log.best_episode), "best_return": float(log.best_return),
            "updates": int(model._n_updates),
            "env_steps": int(model.num_timesteps)}
    return rows, policies[0], policies[1]


def train_chunk(env: gym.Env, *, implementation: str, algo: str, hp: Mapping[str, Any],
                seed: int, start: int, stop: int, ckpt_in: str | os.PathLike,
                ckpt_out: str | os.PathLike, time_per_step: float, steps_per_episode: int
                ) -> ChunkResult:
    """Continue one training run from episode ``start`` to ``stop``.

    Parameters
    ----------
    env : gymnasium.Env
        The training environment (a fresh one; it is wrapped in :class:`CFDClock`).
    implementation : {'flowctl', 'sb3'}
    algo : {'td3', 'sac'}
    hp : mapping
        Hyperparameters (the study's ``[td3]`` / ``[sac]`` table).
    seed : int
        The run's seed.
    start, stop : int
        Episodes already trained (the checkpoint ``ckpt_in`` holds them) and the episode
        count to reach, ``0 <= start < stop``.
    ckpt_in : path-like
        Checkpoint of the previous chunk (ignored when ``start == 0``).
    ckpt_out : path-like
        Where this chunk's checkpoint goes (written atomically).
    time_per_step : float
        CFD time units of one env step (the control period, D/U).
    steps_per_episode : int
        Steps of a full-length episode.

    Returns
    -------
    ChunkResult
        ``rows``: ``returns``, ``lengths``, ``mean_cd`` (lists over this chunk's episodes),
        ``best_episode`` (0-based, over the whole run so far), ``best_return``, ``updates``
        and ``env_steps`` (totals of the run so far); ``best_policy``: the deterministic
        policy after the best training episode so far, ``obs (..., obs_dim) -> action
        (..., act_dim)`` in ``[-1, 1]``; ``final_policy``: the same after the last
        episode; ``clock``: ``cfd_units`` (CFD time units this call simulated),
        ``lead_in`` (those of its resets' uncontrolled lead-ins),
        ``solver_s`` (wall seconds in the flow solver), ``wall_s`` (wall seconds of the
        call), ``env_steps_run``.
    """
    if implementation not in ("flowctl", "sb3"):
        raise ValueError(f"implementation must be 'flowctl' or 'sb3', got {implementation!r}")
    if algo not in ("td3", "sac"):
        raise ValueError(f"algo must be 'td3' or 'sac', got {algo!r}")
    if not 0 <= int(start) < int(stop):
        raise ValueError(f"start and stop must satisfy 0 <= start < stop, got {start}, {stop}")
    ckpt_out = Path(ckpt_out)
    ckpt_out.parent.mkdir(parents=True, exist_ok=True)
    clock = CFDClock(env, time_per_step)
    t0 = time.perf_counter()
    if implementation == "flowctl":
        rows, best, final = _ours_chunk(clock, algo, hp, seed, start, stop, str(ckpt_in),
                                        ckpt_out)
    else:
        rows, best, final = _sb3_chunk(clock, algo, hp, seed, start, stop, str(ckpt_in),
                                       ckpt_out, steps_per_episode)
    wall = time.perf_counter() - t0
    return ChunkResult(rows, best, final, {"cfd_units": clock.units, "lead_in": clock.lead_in,
                                           "solver_s": clock.solver_s, "wall_s": wall,
                                           "env_steps_run": clock.steps})


def train_linear(env: gym.Env, *, implementation: str, algo: str, hp: Mapping[str, Any],
                 seed: int, episodes: int, steps_per_episode: int, store: str | os.PathLike
                 ) -> tuple[list[float], nn.Module, nn.Module]:
    """Train one agent for ``episodes`` episodes in one chunk (test environments).

    Parameters
    ----------
    env : gymnasium.Env
    implementation : {'flowctl', 'sb3'}
    algo : {'td3', 'sac'}
    hp : mapping
        Hyperparameters as the study's ``[td3]`` / ``[sac]`` table.
    seed : int
    episodes : int
    steps_per_episode : int
    store : path-like
        Directory for the checkpoint.

    Returns
    -------
    returns : list of float
        Per-episode training returns.
    best_policy, final_policy : torch.nn.Module
        The deterministic policy after the best training episode and after the last one.
    """
    episodes = nonneg_int(episodes, "episodes", minimum=1)
    res = train_chunk(env, implementation=implementation, algo=algo, hp=hp, seed=seed,
                      start=0, stop=int(episodes), ckpt_in="",
                      ckpt_out=Path(store) / f"{implementation}_{algo}.pt", time_per_step=1.0,
                      steps_per_episode=steps_per_episode)
    return res.rows["returns"], res.best_policy, res.final_policy

