"""The online SAC collector of the locomotion data sets: exact resume, the buffer's recipe."""

import json

import numpy as np
import pytest
import torch

from pebl.collect import sac_online
from pebl.collect.sac_online import (
    OnlineSACConfig,
    ReplayBuffer,
    replay_trajectory,
    train_online_sac,
)
from pebl.errors import PeblError
from pebl.io import load_torch

TINY = OnlineSACConfig(task="hopper", total_steps=900, random_steps=200, hidden=(16, 16),
                       batch_size=32, eval_every=300, eval_episodes=1, checkpoint_every=300,
                       log_every=100)


def test_killed_run_resumes_bit_for_bit(tmp_path, monkeypatch):
    straight = train_online_sac(TINY, tmp_path / "a", progress=False)

    real_save = sac_online.save_torch
    calls = {"n": 0}

    def save_then_die(path, obj):
        real_save(path, obj)
        if "algo" in obj:  # a checkpoint: die right after the first one, as a SIGKILL would
            calls["n"] += 1
            raise KeyboardInterrupt

    monkeypatch.setattr(sac_online, "save_torch", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        train_online_sac(TINY, tmp_path / "b", progress=False)
    monkeypatch.setattr(sac_online, "save_torch", real_save)
    partial = load_torch(tmp_path / "b" / "state.pt")
    assert 300 <= int(partial["step"]) < TINY.total_steps
    resumed = train_online_sac(TINY, tmp_path / "b", progress=False)

    a, b = load_torch(straight), load_torch(resumed)
    for key in a["actor"]:
        assert torch.equal(a["actor"][key], b["actor"][key]), key
    la, lb = np.load(tmp_path / "a" / "trajectory.npz"), np.load(tmp_path / "b" /
                                                                 "trajectory.npz")
    for key in ("actions", "seeds", "reward_sum"):
        assert np.array_equal(la[key], lb[key]), key
    strip = [{k: v for k, v in h.items() if k != "elapsed_s"} for h in
             json.loads((tmp_path / "a" / "history.json").read_text())]
    assert strip == [{k: v for k, v in h.items() if k != "elapsed_s"} for h in
                     json.loads((tmp_path / "b" / "history.json").read_text())]


def test_buffer_separates_timeouts_from_terminals(tmp_path):
    cfg = OnlineSACConfig(task="halfcheetah", total_steps=1200, random_steps=1200,
                          hidden=(8,), eval_every=1200, eval_episodes=1,
                          checkpoint_every=1000, log_every=100)
    train_online_sac(cfg, tmp_path, progress=False)
    log = np.load(tmp_path / "trajectory.npz")
    assert log["actions"].shape == (1200, 6) and len(log["seeds"]) == 2
    buffer = ReplayBuffer(1200, 17, 6)
    rewards, returns = replay_trajectory("halfcheetah", log["actions"], log["seeds"], buffer)
    assert float(np.cumsum(rewards)[-1]) == float(log["reward_sum"])  # the replay is exact
    # HalfCheetah never falls: its only episode end is the 1000-step limit, a timeout
    assert buffer.terminals.sum() == 0
    assert buffer.timeouts.nonzero().flatten().tolist() == [999]
    assert len(returns) == 1  # one complete episode; the second is still running
    # actions are the collector's own draws, inside the action box
    assert buffer.actions.abs().max() <= 1.0


def test_bad_settings_are_refused_before_any_work(tmp_path):
    with pytest.raises(PeblError, match="task"):
        train_online_sac(OnlineSACConfig(task="ant"), tmp_path / "x", progress=False)
    with pytest.raises(PeblError, match="total_steps"):
        train_online_sac(OnlineSACConfig(total_steps=0), tmp_path / "y", progress=False)
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_changed_configuration_is_refused_on_resume(tmp_path):
    train_online_sac(TINY, tmp_path, progress=False)
    other = OnlineSACConfig(**{**TINY.__dict__, "learning_rate": 1e-3})
    with pytest.raises(PeblError, match="another configuration"):
        train_online_sac(other, tmp_path, progress=False)
