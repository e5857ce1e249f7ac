"""Grid backends: local processes and Ray give the same result files; kill-and-resume."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from pebl.cli import main

# fields that name how and when a run was made, not what it computed
VOLATILE = {"command", "machine", "wall_time_s"}


def grid_args(tmp_path, name, *extra, algos="ddqn,bc", steps="50"):
    return [
        "experiment",
        "minatar",
        "--profile",
        "tiny",
        "--games",
        "breakout",
        "--algos",
        algos,
        "--steps",
        steps,
        "--data-dir",
        str(tmp_path / "data"),
        "--runs-dir",
        str(tmp_path / f"runs_{name}"),
        "--results",
        str(tmp_path / f"results_{name}"),
        "--no-progress",
        "--cpus-per-run",
        "1",
        *extra,
    ]


def results_of(tmp_path, name):
    out = {}
    for path in sorted((tmp_path / f"results_{name}" / "runs").glob("*.json")):
        data = json.loads(path.read_text())
        out[path.name] = {k: v for k, v in data.items() if k not in VOLATILE}
    return out


@pytest.mark.slow
def test_local_pool_gives_the_sequential_result_files(tmp_path):
    assert main(grid_args(tmp_path, "seq")) == 0
    assert main(grid_args(tmp_path, "pool", "--jobs", "2")) == 0
    seq, pool = results_of(tmp_path, "seq"), results_of(tmp_path, "pool")
    assert len(seq) == 2 and seq == pool


def test_bad_backend_settings_fail_before_any_run(tmp_path, capsys, monkeypatch):
    assert main(grid_args(tmp_path, "x", "--jobs", "0")) == 2
    assert "--jobs" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the extra were not installed
    assert main(grid_args(tmp_path, "x", "--backend", "ray")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'pebl[ray]'" in err
    assert not (tmp_path / "data").exists() and not (tmp_path / "runs_x").exists()


ray = pytest.importorskip("ray", reason="Ray is an optional extra: pip install 'pebl[ray]'")


def test_unreachable_ray_address_is_one_line_before_any_run(tmp_path, capsys):
    code = main(grid_args(tmp_path, "x", "--backend", "ray", "--address", "127.0.0.1:1"))
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot reach the Ray cluster" in err
    assert not (tmp_path / "runs_x").exists()


@pytest.mark.slow
def test_ray_backend_gives_local_files_and_resumes_a_killed_task(tmp_path):
    # the local reference: one DDQN run long enough to be killed in the middle
    steps = "1500"
    assert main(grid_args(tmp_path, "local", algos="ddqn", steps=steps)) == 0
    # the same grid on a local Ray cluster, in a child process; its task's worker is killed
    # once the run has checkpointed, and Ray's retry resumes it from the checkpoint
    cmd = [
        sys.executable,
        "-m",
        "pebl.cli",
        *grid_args(tmp_path, "ray", "--backend", "ray", algos="ddqn", steps=steps),
    ]
    # Ray runs its workers at niceness 15: beside busy jobs they starved past the timeouts
    env = {**os.environ, "RAY_ADDRESS": "", "RAY_worker_niceness": "0"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    checkpoint = (
        tmp_path / "runs_ray" / "tiny" / "breakout" / "eps0.5" / "seed0" / "ddqn" / "checkpoint.pt"
    )
    deadline = time.time() + 600  # generous: a busy machine
    while not checkpoint.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    if not checkpoint.exists():  # say why: the grid process's own last words, if it ended
        proc.kill()
        out = proc.communicate()[0].decode()[-2000:]
        raise AssertionError(f"the Ray task never checkpointed (exit {proc.returncode}): {out}")
    workers = subprocess.run(
        ["pgrep", "-f", "^ray::_run_in_worker"], capture_output=True, text=True
    ).stdout.split()
    assert workers, "no Ray worker running the task"
    for pid in workers:
        os.kill(int(pid), signal.SIGKILL)
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, out.decode()[-2000:]
    assert results_of(tmp_path, "ray") == results_of(tmp_path, "local")
    # rerunning skips the finished run (its file untouched)
    result = tmp_path / "results_ray" / "runs" / "breakout_ddqn_eps0.5_seed0.json"
    before = result.stat().st_mtime_ns
    assert main(grid_args(tmp_path, "ray", "--backend", "local", algos="ddqn", steps=steps)) == 0
    assert result.stat().st_mtime_ns == before
