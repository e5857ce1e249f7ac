"""The training loop: kill-and-resume exactness, the NaN guard, the result file."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import TINY_PEBL

# The result file's required top-level keys (docs/results-layout.md).
RESULT_KEYS = {
    "algo",
    "env",
    "dataset",
    "seed",
    "gradient_steps",
    "episodes",
    "return_mean",
    "return_std",
    "normalized_score",
    "overestimation",
    "command",
    "config",
    "versions",
    "machine",
    "wall_time_s",
}


def train_cmd(dataset, run_dir, steps=600, extra=()):
    return [
        sys.executable,
        "-m",
        "pebl.cli",
        "train",
        "--algo",
        "pebl_ddqn",
        "--dataset",
        str(dataset),
        "--run-dir",
        str(run_dir),
        "--steps",
        str(steps),
        "--eval-episodes",
        "3",
        "--checkpoint-every",
        "100",
        "--log-every",
        "50",
        "--eval-every",
        "200",
        "--no-progress",
        "--seed",
        "7",
        *TINY_PEBL,
        *extra,
    ]


ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@pytest.mark.slow
def test_sigkill_then_rerun_resumes_to_identical_result(tiny_dataset_file, tmp_path):
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    subprocess.run(train_cmd(tiny_dataset_file, straight), check=True, env=ENV, capture_output=True)

    proc = subprocess.Popen(
        train_cmd(tiny_dataset_file, killed),
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    ckpt = killed / "checkpoint.pt"
    deadline = time.time() + 120
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert ckpt.exists(), "the run should have checkpointed before it was killed"
    assert not (killed / "result.json").exists(), "killed too late to test resuming"
    step_at_kill = torch.load(ckpt, weights_only=True)["step"]
    assert 0 < step_at_kill < 600

    subprocess.run(train_cmd(tiny_dataset_file, killed), check=True, env=ENV, capture_output=True)
    a = json.loads((straight / "result.json").read_text())
    b = json.loads((killed / "result.json").read_text())
    for key in ("return_mean", "return_std", "overestimation", "learning_curve", "gradient_steps"):
        assert a[key] == b[key], key
    pa = torch.load(straight / "policy.pt", weights_only=True)["algorithm"]["q"]
    pb = torch.load(killed / "policy.pt", weights_only=True)["algorithm"]["q"]
    for name in pa:
        assert torch.equal(pa[name], pb[name]), name
    assert (straight / "metrics.csv").read_text() == (killed / "metrics.csv").read_text()
    assert set(a) >= RESULT_KEYS
    assert a["dataset"]["epsilon"] == 0.5 and a["dataset"]["size"] == 1000
    assert a["overestimation"]["lower_bound"] <= a["overestimation"]["mean"]
    assert list((straight / "tb").glob("events.out.tfevents.*"))
    assert not (straight / "checkpoint.pt").exists()


def test_nan_guard_stops_and_keeps_last_good_checkpoint(tiny_dataset_file, tmp_path, monkeypatch):
    from pebl.algos.pebl_ddqn import PeblDDQN, PeblDDQNConfig
    from pebl.config import with_overrides
    from pebl.data import load_hdf5
    from pebl.errors import PeblError
    from pebl.train import TrainConfig, train

    real_update = PeblDDQN.update
    calls = {"n": 0}

    def poisoned(self, batch):
        metrics = real_update(self, batch)
        calls["n"] += 1
        if calls["n"] > 130:
            metrics["loss"] = torch.tensor(float("nan"))
        return metrics

    monkeypatch.setattr(PeblDDQN, "update", poisoned)
    cfg = with_overrides(PeblDDQNConfig(), {"heads": "2", "hidden": "8", "batch_size": "16"})
    data = load_hdf5(tiny_dataset_file)
    tc = TrainConfig(
        steps=300,
        log_every=50,
        checkpoint_every=100,
        eval_episodes=2,
        tensorboard=False,
        progress=False,
    )
    with pytest.raises(PeblError, match=r"loss is nan at step 150.*last good checkpoint"):
        train("pebl_ddqn", cfg, data, "minatar:breakout", tmp_path / "run", tc)
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert ck["step"] == 100
    assert not (tmp_path / "run" / "result.json").exists()


def test_finished_run_is_not_redone_and_other_settings_are_refused(tiny_dataset_file, tmp_path):
    from pebl.cli import main

    args = [
        "train",
        "--algo",
        "bc",
        "--dataset",
        str(tiny_dataset_file),
        "--run-dir",
        str(tmp_path / "r"),
        "--steps",
        "20",
        "--eval-episodes",
        "2",
        "--log-every",
        "10",
        "--checkpoint-every",
        "10",
        "--no-progress",
        "--set",
        "hidden=8",
    ]
    assert main(args) == 0
    before = (tmp_path / "r" / "result.json").stat().st_mtime_ns
    assert main(args) == 0
    assert (tmp_path / "r" / "result.json").stat().st_mtime_ns == before
    assert main([*args, "--seed", "1"]) == 2


def test_more_final_episodes_reevaluate_the_saved_policy_without_training(
    tiny_dataset_file, tmp_path
):
    from pebl.cli import main

    def args(run_dir, episodes):
        return [
            "train",
            "--algo",
            "bc",
            "--dataset",
            str(tiny_dataset_file),
            "--run-dir",
            str(tmp_path / run_dir),
            "--steps",
            "20",
            "--eval-episodes",
            str(episodes),
            "--log-every",
            "10",
            "--checkpoint-every",
            "10",
            "--no-progress",
            "--set",
            "hidden=8",
        ]

    assert main(args("r", 2)) == 0
    metrics = (tmp_path / "r" / "metrics.csv").read_text()
    first = json.loads((tmp_path / "r" / "result.json").read_text())
    assert main(args("r", 5)) == 0
    again = json.loads((tmp_path / "r" / "result.json").read_text())
    assert (tmp_path / "r" / "metrics.csv").read_text() == metrics  # no training step redone
    assert again["episodes"] == 5 and again["wall_time_s"] == first["wall_time_s"]
    assert again["final_evaluation"]["replaces_episodes"] == 2
    assert [c for c in again["learning_curve"] if c.get("final")][0]["episodes"] == 5
    # the same numbers as a run that asked for 5 episodes from the start
    assert main(args("fresh", 5)) == 0
    fresh = json.loads((tmp_path / "fresh" / "result.json").read_text())
    assert (again["return_mean"], again["overestimation"]) == (
        fresh["return_mean"],
        fresh["overestimation"],
    )
    # a checkpoint whose identity still names eval_episodes (written before it left the
    # identity) resumes
    from pebl.train import same_identity

    current = fresh["identity"]
    old = {**current, "train_config": {**current["train_config"], "eval_episodes": 50}}
    assert same_identity(old, current)
    assert not same_identity({**old, "algo": "ddqn"}, current)
    # a run stored before an algorithm config field existed matches that field's default only
    cfg = current["config"]
    key = next(iter(cfg))
    older = {**current, "config": {k: v for k, v in cfg.items() if k != key}}
    assert not same_identity(older, current)
    assert same_identity(older, current, {key: cfg[key]})
    assert not same_identity(older, {**current, "config": {**cfg, key: "other"}}, {key: cfg[key]})


def test_same_seed_same_numbers(tiny_dataset_file, tmp_path):
    from pebl.cli import main

    results = []
    for name in ("a", "b"):
        args = [
            "train",
            "--algo",
            "ddqn",
            "--dataset",
            str(tiny_dataset_file),
            "--run-dir",
            str(tmp_path / name),
            "--steps",
            "40",
            "--eval-episodes",
            "2",
            "--log-every",
            "10",
            "--checkpoint-every",
            "20",
            "--no-progress",
            "--set",
            "hidden=8",
            "--set",
            "batch_size=16",
        ]
        assert main(args) == 0
        results.append(json.loads(Path(tmp_path / name / "result.json").read_text()))
    assert results[0]["overestimation"] == results[1]["overestimation"]
    csv_a, csv_b = (tmp_path / name / "metrics.csv" for name in ("a", "b"))
    assert csv_a.read_text() == csv_b.read_text()


def test_continuous_crash_then_rerun_resumes_to_identical_result(tmp_path, monkeypatch):
    """PEBL SAC on maze2d: its own random stream is checkpointed, so resuming is exact, also
    under another checkpoint schedule (not part of a run's identity)."""
    from dataclasses import replace

    from pebl.algos.pebl_sac import PeblSAC, PeblSACConfig
    from pebl.collect.maze2d import generate_maze2d
    from pebl.train import TrainConfig, train

    data = generate_maze2d("umaze", steps=1_500, seed=1)
    cfg = PeblSACConfig(heads=3, hidden=(16, 16), actor_hidden=(16, 16), batch_size=32)
    tc = TrainConfig(
        steps=60,
        log_every=10,
        checkpoint_every=20,
        eval_every=20,
        eval_episodes_during=1,
        eval_episodes=2,
        tensorboard=False,
        progress=False,
        seed=3,
    )
    straight = train("pebl_sac", cfg, data, "maze2d:umaze", tmp_path / "a", tc)

    real_update = PeblSAC.update
    calls = {"n": 0}

    def crash_at_45(self, batch):
        calls["n"] += 1
        if calls["n"] == 45:
            raise KeyboardInterrupt  # stands in for a kill between checkpoints
        return real_update(self, batch)

    monkeypatch.setattr(PeblSAC, "update", crash_at_45)
    with pytest.raises(KeyboardInterrupt):
        train("pebl_sac", cfg, data, "maze2d:umaze", tmp_path / "b", tc)
    monkeypatch.setattr(PeblSAC, "update", real_update)
    assert torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)["step"] == 40
    resumed = train(
        "pebl_sac", cfg, data, "maze2d:umaze", tmp_path / "b", replace(tc, checkpoint_every=10)
    )
    for key in ("return_mean", "overestimation", "learning_curve", "normalized_score"):
        assert straight[key] == resumed[key], key
    assert "checkpoint_every" not in resumed["identity"]["train_config"]
    csv_a, csv_b = (tmp_path / name / "metrics.csv" for name in ("a", "b"))
    assert csv_a.read_text() == csv_b.read_text()


def test_mismatched_algorithm_data_and_env_give_one_line_errors(tiny_dataset_file, tmp_path):
    from pebl.cli import main

    base = ["train", "--dataset", str(tiny_dataset_file), "--steps", "5", "--no-progress"]
    assert main([*base, "--algo", "sac", "--run-dir", str(tmp_path / "a")]) == 2
    assert (
        main([*base, "--algo", "ddqn", "--env", "maze2d:umaze", "--run-dir", str(tmp_path / "b")])
        == 2
    )
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_grid_refuses_to_mix_scales(tmp_path):
    from pebl.errors import PeblError
    from pebl.experiments.grid import reuse_result, schedule

    path = tmp_path / "r.json"
    path.write_text(json.dumps({"gradient_steps": 200, "episodes": 3, "profile": "tiny"}))
    assert reuse_result(path, 200, 3)
    assert not reuse_result(path, 200, 5)  # trained again, training re-evaluates it
    assert reuse_result(path, 200, 2)  # more episodes than asked: kept, never lowered
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    assert reuse_result(path, 200, 5, run_dir)  # no policy to re-evaluate: kept as it is
    (run_dir / "policy.pt").write_bytes(b"")
    assert not reuse_result(path, 200, 5, run_dir)  # its policy is here: re-evaluated
    with pytest.raises(PeblError, match="another scale"):
        reuse_result(path, 15_000, 100)
    assert not reuse_result(tmp_path / "missing.json", 1, 1)
    (tmp_path / "bad.json").write_text("[1, 2")
    with pytest.raises(PeblError, match="not readable JSON"):
        reuse_result(tmp_path / "bad.json", 1, 1)
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(PeblError, match="not a pebl result"):
        reuse_result(tmp_path / "list.json", 1, 1)
    assert schedule(2_500, 500, 1_200) == 1_000 and schedule(5_000, 500, 60_000) == 5_000


def test_a_resume_within_the_same_second_keeps_the_earlier_events(tmp_path):
    from pebl.trainlog import TrainingLog

    first = TrainingLog(tmp_path, 0, tensorboard=True)
    first.train(10, {"loss": 1.0})
    first.close()
    second = TrainingLog(tmp_path, 10, tensorboard=True)
    second.train(20, {"loss": 0.5})
    second.close()
    events = sorted((tmp_path / "tb").glob("events.out.tfevents.*"))
    assert len(events) == 2 and all(e.stat().st_size > 0 for e in events)


def test_a_metrics_file_that_is_not_a_runs_is_one_line_error(tmp_path):
    from pebl.errors import PeblError
    from pebl.trainlog import CsvLog

    path = tmp_path / "metrics.csv"
    path.write_text("a,b\n1,2\n")
    with pytest.raises(PeblError, match="metrics.csv: not the run's metrics"):
        CsvLog(path, 10)
    for foreign in ("a,b\n", "a,b\n1\n", "step,loss\n5,1.0,7\n"):  # no step; a row too long
        path.write_text(foreign)
        with pytest.raises(PeblError, match="not the run's metrics"):
            CsvLog(path, 10)
    path.write_text("step,loss\nten,1.0\n")
    with pytest.raises(PeblError, match="not the run's metrics"):
        CsvLog(path, 10)
    assert path.read_text() == "step,loss\nten,1.0\n"  # refused, not rewritten
    path.write_text("step,loss\n5,1.0\n20,0.5\n8")  # a row after the resume step; one cut short
    CsvLog(path, 10)
    assert path.read_text().splitlines() == ["step,loss", "5,1.0"]
