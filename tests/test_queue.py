"""pebl queue: jobs run in order until done, held jobs are left to their worker, --status."""

from pathlib import Path

import pytest

from pebl.cli import main
from pebl.experiments.queue import parse_queue, queue_status, run_queue, try_lock


def write_queue(tmp_path: Path) -> Path:
    q = tmp_path / "q.txt"
    q.write_text(
        "# a comment\n"
        f"{tmp_path}/a.txt :: echo a >> {tmp_path}/order && touch {tmp_path}/a.txt\n"
        f"{tmp_path}/b.txt :: echo b >> {tmp_path}/order && touch {tmp_path}/b.txt\n"
        f"{tmp_path}/c.txt :: echo c >> {tmp_path}/order\n"  # never makes its result
    )
    return q


def test_jobs_run_in_order_and_a_job_without_its_result_fails(tmp_path):
    q = write_queue(tmp_path)
    assert run_queue(q, tmp_path / "state", do_commit=False) == 1  # c ran, made nothing
    assert (tmp_path / "order").read_text().split() == ["a", "b", "c"]
    assert run_queue(q, tmp_path / "state", do_commit=False) == 1  # a, b done: only c again
    assert (tmp_path / "order").read_text().split() == ["a", "b", "c", "c"]


def test_a_job_held_by_another_worker_is_left_to_it_and_shown_running(tmp_path):
    q = write_queue(tmp_path)
    state = tmp_path / "state"
    jobs = parse_queue(q)
    with try_lock(state / f"{jobs[0].key}.lock") as held:
        assert held
        status = queue_status(q, state)
        assert status.splitlines()[0].endswith("0 done, 1 running, 2 waiting")
        assert f"running  line 2: {tmp_path}/a.txt" in status
        run_queue(q, state, do_commit=False, once=True)  # takes b, not the held a
    assert (tmp_path / "order").read_text().split() == ["b"]
    assert queue_status(q, state).splitlines()[0].endswith("1 done, 0 running, 2 waiting")


def test_status_runs_nothing(tmp_path, capsys):
    q = write_queue(tmp_path)
    assert main(["queue", str(q), "--state", str(tmp_path / "state"), "--status"]) == 0
    assert "0 done, 0 running, 3 waiting" in capsys.readouterr().out
    assert not (tmp_path / "order").exists() and not (tmp_path / "state").exists()


def test_a_closed_stdout_ends_quietly(tmp_path):
    """``pebl ... | head``: the reader leaves; no traceback, exit 141 (128 + SIGPIPE)."""
    import subprocess
    import sys

    q = write_queue(tmp_path)
    cmd = [sys.executable, "-m", "pebl.cli", "queue", str(q), "--state", str(tmp_path / "s")]
    proc = subprocess.Popen(
        [*cmd, "--status"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait() == 141 and "Traceback" not in err


def test_a_job_killed_by_a_signal_is_logged_with_the_signal():
    from pebl.experiments.queue import exit_text

    assert exit_text(1) == "exit 1"
    assert "killed by SIGKILL" in exit_text(-9) and "out-of-memory" in exit_text(137)
    assert exit_text(-15) == "exit -15, killed by SIGTERM"  # bash -c execs a lone command
    assert exit_text(200) == "exit 200"  # no signal 72


def test_a_running_training_job_shows_its_checkpoints_step(tmp_path, monkeypatch):
    import torch

    from pebl.experiments import runner
    from pebl.experiments.runner import command_progress

    run = tmp_path / "run"
    run.mkdir()
    torch.save({"step": 40}, run / "checkpoint.pt")
    command = f"pebl train --algo bc --dataset d.hdf5 --run-dir {run} --steps 100 --seed 0"
    assert command_progress(command) == (40, 100, None)
    assert command_progress(command.replace(str(run), str(tmp_path / "new"))) == (0, 100, None)
    monkeypatch.chdir(tmp_path)  # a grid: the steps of its unfinished runs, none started
    grid = "pebl experiment minatar --profile tiny --games breakout --algos bc,ddqn"
    hours = 400 * runner.FALLBACK_SECONDS_PER_STEP / 3600  # no runs measured here
    assert command_progress(grid) == (0, 400, pytest.approx(hours))
    torch.save({"step": 3000}, run / "state.pt")  # the SAC collector's checkpoint
    expert = f"pebl train-expert --env mujoco:hopper --steps 10000 --run-dir {run}"
    assert command_progress(expert) == (3000, 10000, None)
    dqn = f"pebl train-expert --game breakout --steps 10000 --run-dir {run}"
    assert command_progress(dqn) == (40, 10000, None)  # the DQN expert's checkpoint.pt
    assert command_progress("echo hello") is None
    assert command_progress("pebl train --no-such-option") is None  # does not parse
    q = tmp_path / "q.txt"
    q.write_text(f"{tmp_path}/r.json :: {command}\n")
    state = tmp_path / "state"
    with try_lock(state / f"{parse_queue(q)[0].key}.lock"):
        assert f"running  line 1: {tmp_path}/r.json (step 40 of 100)" in queue_status(q, state)
    q.write_text(f"{tmp_path}/g.json :: {grid}\n")
    with try_lock(state / f"{parse_queue(q)[0].key}.lock"):
        assert "(step 0 of 400, ~0.0 h left one run after another)" in queue_status(q, state)


def test_hours_left_sums_the_grid_jobs_and_counts_the_rest(tmp_path, monkeypatch, capsys):
    from pebl.experiments import runner
    from pebl.experiments.queue import hours_left

    monkeypatch.chdir(tmp_path)  # no measured runs: the fallback rate
    grid = "pebl experiment minatar --profile tiny --games breakout --algos bc,ddqn"
    q = tmp_path / "q.txt"
    q.write_text(
        f"{tmp_path}/g.json :: {grid}\n"
        f"{tmp_path}/d.json :: pebl make-data --env minatar:breakout --out d.hdf5\n"
        f"{tmp_path}/e.json :: echo hi\n"
    )
    hours = 400 * runner.FALLBACK_SECONDS_PER_STEP / 3600
    assert hours_left(q) == (
        f"  left: ~{hours:.1f} job-hours in 1 jobs by their estimates; "
        "not estimated: 1 make-data, 1 other"
    )
    (tmp_path / "g.json").touch()  # done: counts no more
    assert "~0.0 job-hours in 0 jobs" in hours_left(q)
    state = str(tmp_path / "state")
    assert main(["queue", str(q), "--state", state, "--status", "--hours"]) == 0
    assert "not estimated: 1 make-data, 1 other" in capsys.readouterr().out
    assert main(["queue", str(q), "--state", state, "--hours"]) == 2
    assert "--hours goes with --status" in capsys.readouterr().err


def test_a_collector_run_is_estimated_from_its_own_or_its_siblings_wall_times(tmp_path):
    import json

    from pebl.experiments.runner import command_progress

    ours, other = tmp_path / "experts" / "walker2d", tmp_path / "experts" / "hopper"
    other.mkdir(parents=True)
    # 2 s per step within one process; the resume at step 30 restarts the clock (not a rate)
    history = [(10, 0.0), (20, 20.0), (30, 40.0), (40, 5.0), (50, 25.0)]
    (other / "history.json").write_text(
        json.dumps([{"step": s, "elapsed_s": e, "eval_return_mean": 0.0} for s, e in history])
    )
    expert = f"pebl train-expert --env mujoco:walker2d --steps 1000 --run-dir {ours}"
    assert command_progress(expert) == (0, 1000, pytest.approx(1000 * 2.0 / 3600))  # a sibling's
    ours.mkdir()
    (ours / "history.json").write_text(
        json.dumps([{"step": 10, "elapsed_s": 0.0}, {"step": 20, "elapsed_s": 10.0}])
    )
    assert command_progress(expert)[2] == pytest.approx(1000 * 1.0 / 3600)  # its own
    (ours / "history.json").write_text('{"not": "a list"}')
    assert command_progress(expert)[2] == pytest.approx(1000 * 2.0 / 3600)


def test_commit_leaves_out_what_git_ignores(tmp_path, monkeypatch):
    """A finished job's listed results are committed, except those git ignores (a data set
    under data/ is regenerated, never committed); a job whose only result is ignored commits
    nothing and is not a failure."""
    import subprocess

    from pebl.experiments.queue import commit

    def git(*args):
        return subprocess.run(["git", *args], cwd=tmp_path, capture_output=True, text=True)

    git("init", "-q")
    git("config", "user.email", "t@example.com")
    git("config", "user.name", "t")
    (tmp_path / ".gitignore").write_text("/data\n")
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "d.hdf5").write_bytes(b"x" * 10)
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "r.json").write_text("{}")
    monkeypatch.chdir(tmp_path)
    assert commit((Path("results/r.json"), Path("data/d.hdf5")), "result: r")
    assert git("ls-files").stdout.split() == ["results/r.json"]
    assert commit((Path("data/d.hdf5"),), "result: d")
    assert git("ls-files").stdout.split() == ["results/r.json"]
    assert git("rev-list", "--count", "HEAD").stdout.strip() == "1"
    # data/ as a symbolic link out of the work tree: git sees no path past it
    (tmp_path / "data").rename(tmp_path / "elsewhere")
    (tmp_path / "data").symlink_to(tmp_path / "elsewhere")
    (tmp_path / "results" / "s.json").write_text("{}")
    assert commit((Path("results/s.json"), Path("data/d.hdf5")), "result: s")
    assert git("ls-files").stdout.split() == ["results/r.json", "results/s.json"]
