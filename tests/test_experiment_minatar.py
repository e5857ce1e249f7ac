"""The MinAtar grid end to end at the 'tiny' profile, and its aggregation."""

import json
import shutil

from pebl.cli import main


def test_tiny_grid_runs_resumes_and_aggregates(tmp_path, tiny_expert_file):
    experts = tmp_path / "experts"
    experts.mkdir()
    shutil.copy(tiny_expert_file, experts / "breakout.pt")
    args = ["experiment", "minatar", "--profile", "tiny", "--games", "breakout",
            "--algos", "ddqn,pebl_ddqn,bc", "--steps", "20", "--expert-dir", str(experts),
            "--data-dir", str(tmp_path / "data"), "--runs-dir", str(tmp_path / "runs"),
            "--results", str(tmp_path / "results"), "--no-progress"]
    assert main(args) == 0
    runs = sorted((tmp_path / "results" / "runs").glob("*.json"))
    assert [p.stem for p in runs] == ["breakout_bc_eps0.5_seed0", "breakout_ddqn_eps0.5_seed0",
                                     "breakout_pebl_ddqn_eps0.5_seed0"]
    summary = json.loads((tmp_path / "results" / "summary.json").read_text())
    pebl = next(e for e in summary if e["algo"] == "pebl_ddqn")
    assert {"overestimation_mean", "overestimation_lower", "return_mean_ci95"} <= set(pebl)
    bc = next(e for e in summary if e["algo"] == "bc")
    assert "overestimation_mean" not in bc
    assert (tmp_path / "results" / "returns.png").stat().st_size > 1000
    assert (tmp_path / "results" / "overestimation.png").stat().st_size > 1000
    # each run's training metrics are kept beside its result, and the value curves drawn
    kept = sorted(p.stem for p in (tmp_path / "results" / "metrics").glob("*.csv"))
    assert kept == [p.stem for p in runs]
    assert (tmp_path / "results" / "q_curves.png").stat().st_size > 1000
    # rerunning skips finished runs (result files untouched)
    before = {p: p.stat().st_mtime_ns for p in runs}
    assert main(args) == 0
    assert all(p.stat().st_mtime_ns == t for p, t in before.items())
    data = json.loads(runs[1].read_text())
    assert data["dataset"]["epsilon"] == 0.5 and data["dataset"]["size"] == 2000
    assert main(["plot", "minatar", "--results", str(tmp_path / "results")]) == 0


def test_results_live_in_one_directory_per_profile(capsys):
    from pathlib import Path

    from pebl.experiments.runner import results_dir

    assert results_dir("minatar", "small", None) == Path("results/minatar/small")
    assert results_dir("maze2d", "full", "elsewhere") == Path("elsewhere")
    assert main(["plot", "minatar", "--profile", "nope"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown profile 'nope'" in err and "medium" in err
