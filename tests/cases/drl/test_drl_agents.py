"""Chunked training of both implementations equals uninterrupted training, and ours resumes a
chunk killed midway from its per-episode checkpoint."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "design"))
from test_drl_linear import N, UnstableScalar  # noqa: E402

from flowctl.cases.drl.agents import train_chunk  # noqa: E402
from flowctl.design.drl import TD3  # noqa: E402

HP = {"td3": {"lr": 1e-3, "gamma": 0.99, "buffer_size": 1000, "hidden": [8, 8],
              "batch_size": 8, "tau": 0.005, "policy_delay": 2, "target_noise": 0.2,
              "noise_clip": 0.5, "exploration_noise": 0.1, "noise_decay": 0.9,
              "learning_starts": 10},
      "sac": {"lr": 1e-3, "gamma": 0.99, "buffer_size": 1000, "hidden": [8, 8],
              "batch_size": 8, "tau": 0.005, "target_entropy": -1.0, "init_alpha": 0.1,
              "learning_starts": 10}}


def _chunk(impl, algo, start, stop, root, ckpt_in=""):
    res = train_chunk(UnstableScalar(), implementation=impl, algo=algo, hp=HP[algo], seed=3,
                      start=start, stop=stop, ckpt_in=ckpt_in,
                      ckpt_out=root / f"ep{stop:04d}.pt", time_per_step=1.0,
                      steps_per_episode=N)
    return res


@pytest.mark.parametrize("impl", ["flowctl", "sb3"])
@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_chunks_equal_one_uninterrupted_run(impl, algo, tmp_path):
    if impl == "sb3":
        pytest.importorskip("stable_baselines3")
    whole = _chunk(impl, algo, 0, 4, tmp_path / "whole")
    a = _chunk(impl, algo, 0, 2, tmp_path / "parts")
    b = _chunk(impl, algo, 2, 4, tmp_path / "parts", ckpt_in=tmp_path / "parts" / "ep0002.pt")
    assert a.rows["returns"] + b.rows["returns"] == whole.rows["returns"]
    assert b.rows["updates"] == whole.rows["updates"] > 0
    assert a.clock["cfd_units"] + b.clock["cfd_units"] == whole.clock["cfd_units"] == 4 * N


def test_ours_resumes_a_chunk_killed_midway(tmp_path):
    whole = _chunk("flowctl", "td3", 0, 3, tmp_path / "whole")
    # a chunk 0 -> 3 killed after its first episode leaves its per-episode checkpoint
    root = tmp_path / "killed"
    root.mkdir()
    from flowctl.cases.drl.agents import ours_kwargs

    agent = TD3(UnstableScalar(), seed=3, **ours_kwargs("td3", HP["td3"]))
    agent.learn(1, store=root, store_name="ep0003_work")
    res = _chunk("flowctl", "td3", 0, 3, root)
    assert res.rows["returns"] == whole.rows["returns"]
    assert res.clock["cfd_units"] == 2 * N          # only the two missing episodes ran
    assert not (root / "ep0003_work.pt").exists()


def test_sb3_chunk_leaves_no_log_directory(tmp_path, monkeypatch):
    # stable-baselines3 makes an SB3-<date> folder in the temporary directory on every
    # learn() unless it is given a logger; 2400 chunks of the drl preset would leave as many
    pytest.importorskip("stable_baselines3")
    import tempfile

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    _chunk("sb3", "td3", 0, 1, tmp_path / "run")
    assert list(tmp.iterdir()) == []
