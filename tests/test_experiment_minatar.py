"""The MinAtar grid end to end at the 'tiny' profile, and its aggregation."""

import json
import shutil

import pytest
import torch

from pebl.cli import main
from pebl.experiments.grid import PlannedRun


def test_tiny_grid_runs_resumes_and_aggregates(tmp_path, tiny_expert_file):
    experts = tmp_path / "experts"
    experts.mkdir()
    shutil.copy(tiny_expert_file, experts / "breakout.pt")
    args = [
        "experiment",
        "minatar",
        "--profile",
        "tiny",
        "--games",
        "breakout",
        "--algos",
        "ddqn,pebl_ddqn,bc",
        "--steps",
        "20",
        "--expert-dir",
        str(experts),
        "--data-dir",
        str(tmp_path / "data"),
        "--runs-dir",
        str(tmp_path / "runs"),
        "--results",
        str(tmp_path / "results"),
        "--no-progress",
    ]
    assert main(args) == 0
    runs = sorted((tmp_path / "results" / "runs").glob("*.json"))
    assert [p.stem for p in runs] == [
        "breakout_bc_eps0.5_seed0",
        "breakout_ddqn_eps0.5_seed0",
        "breakout_pebl_ddqn_eps0.5_seed0",
    ]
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
    assert results_dir("maze2d", "thesis", "elsewhere") == Path("elsewhere")
    assert main(["plot", "minatar", "--profile", "nope"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown profile 'nope'" in err and "thesis-steps" in err


def test_no_profile_prints_the_thesis_plan_and_runs_nothing(tmp_path, capsys):
    args = [
        "experiment",
        "minatar",
        "--data-dir",
        str(tmp_path / "data"),
        "--runs-dir",
        str(tmp_path / "runs"),
        "--results",
        str(tmp_path / "results"),
    ]
    assert main(args) == 2
    out, err = capsys.readouterr()
    assert "270 runs, 0 done, 270 to run" in out and "hours" in out
    assert err.count("\n") == 1 and "--profile" in err
    assert not (tmp_path / "data").exists() and not (tmp_path / "runs").exists()


def test_ablation_tag_keeps_runs_apart_and_refuses_untagged_overrides(
    tmp_path, capsys, tiny_expert_file
):
    experts = tmp_path / "experts"
    experts.mkdir()
    shutil.copy(tiny_expert_file, experts / "breakout.pt")
    base = [
        "experiment",
        "minatar",
        "--profile",
        "tiny",
        "--games",
        "breakout",
        "--algos",
        "pebl_ddqn",
        "--steps",
        "10",
        "--expert-dir",
        str(experts),
        "--data-dir",
        str(tmp_path / "data"),
        "--runs-dir",
        str(tmp_path / "runs"),
        "--results",
        str(tmp_path / "results"),
        "--no-progress",
    ]
    assert main([*base, "--set", "prior_scale=0"]) == 2
    assert "--tag" in capsys.readouterr().err
    assert main([*base, "--set", "prior_scale=0", "--tag", "beta0"]) == 0
    result = json.loads(
        (tmp_path / "results" / "runs" / "breakout_pebl_ddqn-beta0_eps0.5_seed0.json").read_text()
    )
    assert result["tag"] == "beta0" and result["config"]["prior_scale"] == 0.0
    summary = json.loads((tmp_path / "results" / "summary.json").read_text())
    assert [e["algo"] for e in summary] == ["pebl_ddqn-beta0"]


def test_the_time_estimate_uses_this_cpus_runs_and_names_the_algorithms_never_run(
    tmp_path, monkeypatch
):
    from pebl.experiments import runner

    runs = tmp_path / "results" / "minatar" / "small" / "runs"
    runs.mkdir(parents=True)
    for i, (cpu, seconds) in enumerate((("fast cpu", 100.0), ("slow cpu", 400.0))):
        record = {
            "algo": "ddqn",
            "gradient_steps": 1000,
            "wall_time_s": seconds,
            "machine": {"cpu": cpu},
        }
        (runs / f"r{i}.json").write_text(json.dumps(record))
    (runs / "broken.json").write_text("{")  # skipped, not an error
    (runs / "no_algo.json").write_text(json.dumps({"gradient_steps": 1, "wall_time_s": 1.0}))
    monkeypatch.chdir(tmp_path)
    assert runner.seconds_per_step("minatar", "slow cpu") == {"ddqn": 0.4}
    assert runner.seconds_per_step("minatar", "another cpu") == {"ddqn": 0.25}  # every run's
    monkeypatch.setattr("pebl.provenance.cpu_model", lambda: "slow cpu")
    plan = [
        PlannedRun(tmp_path / "a.json", "ddqn", 9000),
        PlannedRun(tmp_path / "b.json", "bcq", 1000),
    ]
    line = runner.describe_plan("minatar", plan)
    hours = (0.4 * 9000 + runner.FALLBACK_SECONDS_PER_STEP * 1000) / 3600
    assert f"2 runs, 0 done, 2 to run: about {hours:.1f} hours" in line
    assert "bcq not run yet" in line and "ddqn not run" not in line
    # a started run counts the steps after its checkpoint's; an unreadable one counts none
    (tmp_path / "ra").mkdir()
    torch.save({"step": 6000}, tmp_path / "ra" / "checkpoint.pt")
    (tmp_path / "rb").mkdir()
    (tmp_path / "rb" / "checkpoint.pt").write_text("not a checkpoint")
    plan = [
        PlannedRun(tmp_path / "a.json", "ddqn", 9000, tmp_path / "ra"),
        PlannedRun(tmp_path / "b.json", "ddqn", 1000, tmp_path / "rb"),
    ]
    line = runner.describe_plan("minatar", plan)
    hours = 0.4 * (3000 + 1000) / 3600
    assert (
        f"2 runs, 0 done, 2 to run (1 started, 67% of its steps done): about {hours:.1f} hours"
        in line
    )
    # finished over fewer episodes: re-evaluated where its policy is here (no training time),
    # else kept as it is (done)
    done = {"gradient_steps": 1000, "episodes": 100}
    for stem in ("e", "f"):
        (tmp_path / f"{stem}.json").write_text(json.dumps(done))
    (tmp_path / "re").mkdir()
    (tmp_path / "re" / "policy.pt").write_bytes(b"")
    plan = [
        PlannedRun(tmp_path / "e.json", "ddqn", 1000, tmp_path / "re", 250),
        PlannedRun(tmp_path / "f.json", "ddqn", 1000, tmp_path / "nothing", 250),
        PlannedRun(tmp_path / "g.json", "ddqn", 1000, tmp_path / "nothing", 250),
    ]
    line = runner.describe_plan("minatar", plan)
    hours = 0.4 * 1000 / 3600
    expected = "3 runs, 1 done, 1 to re-evaluate over more episodes, 1 to run: about "
    assert f"{expected}{hours:.1f} hours" in line
    # a named variant of a measured algorithm (the same update class) takes its rate
    plan = [
        PlannedRun(tmp_path / "c.json", "pebl_ddqn_support", 1000),
        PlannedRun(tmp_path / "d.json", "cql_discrete", 1000),
    ]
    (runs / "p.json").write_text(
        json.dumps(
            {
                "algo": "pebl_ddqn",
                "gradient_steps": 100,
                "wall_time_s": 200.0,
                "machine": {"cpu": "slow cpu"},
            }
        )
    )
    line = runner.describe_plan("minatar", plan)
    hours = (2.0 * 1000 + runner.FALLBACK_SECONDS_PER_STEP * 1000) / 3600
    assert (
        f"about {hours:.1f} hours" in line
        and "pebl_ddqn_support not run yet: pebl_ddqn's rate" in line
    )
    assert (
        f"cql_discrete not run yet: {runner.FALLBACK_SECONDS_PER_STEP} s a step" in line
    )  # DDQN's subclass: not DDQN's rate
    # an algorithm this experiment never ran: its pebl runs in another experiment, this CPU's
    # first; another library's result file (no identity) is not one
    other = tmp_path / "results" / "maze2d" / "extra"
    other.mkdir(parents=True)
    for i, (cpu, seconds, identity) in enumerate(
        (("slow cpu", 3000.0, {}), ("fast cpu", 500.0, {}), ("slow cpu", 1.0, None))
    ):
        record = {"algo": "cql_discrete", "gradient_steps": 1000, "wall_time_s": seconds}
        record["machine"] = {"cpu": cpu}
        if identity is not None:
            record["identity"] = identity
        (other / f"c{i}.json").write_text(json.dumps(record))
    line = runner.describe_plan("minatar", plan)
    hours = (2.0 * 1000 + 3.0 * 1000) / 3600
    assert f"about {hours:.1f} hours" in line
    assert "cql_discrete not run here yet: the rate of its runs in results/maze2d/;" in line


def test_length_table_pairs_the_same_learner_on_the_same_data(tmp_path):
    """``by_length.md`` sets each run beside the same algorithm, settings (speed-only ones
    aside), data set and seed at another step count in a sibling result directory, and
    nothing else."""
    from pebl.experiments.minatar import write_length_table

    def result(steps, ret, **config):
        return {
            "algo": "pebl_ddqn",
            "env": "minatar:breakout",
            "seed": 0,
            "gradient_steps": steps,
            "return_mean": ret,
            "overestimation": {"mean": 0.5},
            "dataset": {
                "env": "minatar:breakout",
                "name": "b_eps0.2",
                "size": 50,
                "seed": 7,
                "epsilon": 0.2,
            },
            "identity": {"config": {"heads": 10, **config}},
        }

    here, short = tmp_path / "long", tmp_path / "short"
    (short / "runs").mkdir(parents=True)
    (here / "runs").mkdir(parents=True)
    rows = [result(75_000, 2.0, cache_target=True)]
    siblings = {
        "same": result(15_000, 1.0),  # cache_target is speed only: the same learner
        "other_config": result(15_000, 3.0, heads=5),
        "other_data": {**result(15_000, 4.0), "dataset": {**result(0, 0)["dataset"], "seed": 8}},
        "same_length": result(75_000, 5.0),
    }
    for name, r in siblings.items():
        (short / "runs" / f"{name}.json").write_text(json.dumps(r))
    assert write_length_table(rows, here) == 1
    table = (here / "by_length.md").read_text()
    assert "| breakout | 0.2 | 0 | pebl_ddqn | 75000 | 2.00 (+0.50) | 15000: 1.00 (+0.50)" in table
    assert "3.00" not in table and "4.00" not in table and "5.00" not in table
    # nothing to pair: no file
    assert write_length_table([result(75_000, 2.0, heads=3)], tmp_path / "alone") == 0
    assert not (tmp_path / "alone" / "by_length.md").exists()


def test_the_time_estimate_prefers_runs_of_the_planned_length(tmp_path, monkeypatch):
    """A run of the planned length carries its profile's per-step costs: it is used before the
    algorithm's runs of other lengths, and a same-class variant's at that length before those."""
    from pebl.experiments import runner

    runs = tmp_path / "results" / "minatar" / "some" / "runs"
    runs.mkdir(parents=True)
    for i, (algo, steps, seconds, *precision) in enumerate(
        (
            ("ddqn", 1000, 400.0),
            ("ddqn", 9000, 900.0),
            ("pebl_ddqn", 1000, 500.0),
            ("pebl_ddqn_support", 9000, 1800.0),
            ("pebl_ddqn_support", 9000, 720.0, "bf16"),
        )
    ):
        record = {"algo": algo, "gradient_steps": steps, "wall_time_s": seconds}
        if precision:
            record["train_config"] = {"precision": precision[0]}
        (runs / f"r{i}.json").write_text(json.dumps({**record, "machine": {"cpu": "c"}}))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("pebl.provenance.cpu_model", lambda: "c")
    for algo, steps, precision, per_step in (
        ("ddqn", 9000, None, 0.1),  # its own run of that length, not the median with 1000 steps
        ("ddqn", 5000, None, 0.25),  # no run of that length: every run of the algorithm
        ("pebl_ddqn", 9000, None, 0.2),  # the support variant's at that length (float32)
        ("pebl_ddqn", 9000, "bf16", 0.08),  # and in bf16, its bf16 run's
        ("pebl_ddqn", 1000, None, 0.5),
        ("pebl_ddqn", 1000, "bf16", 0.5),  # no bf16 run at that length: the float32 one's
    ):
        run = PlannedRun(tmp_path / "x.json", algo, steps, precision=precision)
        plan = runner.estimate("minatar", [run])
        assert plan.hours == pytest.approx(per_step * steps / 3600), (algo, steps)
        named = "pebl_ddqn not run at 9000 steps here: pebl_ddqn_support's rate assumed"
        assert (named in plan.assumed) == (algo == "pebl_ddqn" and steps == 9000)
        fallback = "pebl_ddqn not run in bf16 at 1000 steps here: its float32 rate"
        assert (fallback in plan.assumed) == (precision == "bf16" and steps == 1000)


def test_the_time_estimate_needs_no_results_folder(tmp_path, monkeypatch):
    from pebl.experiments import runner

    monkeypatch.chdir(tmp_path)  # a fresh directory: no results/ at all
    line = runner.describe_plan("minatar", [PlannedRun(tmp_path / "x.json", "ddqn", 3600)])
    hours = runner.FALLBACK_SECONDS_PER_STEP
    assert f"1 runs, 0 done, 1 to run: about {hours:.1f} hours" in line


def test_a_dry_run_prints_each_runs_state_and_writes_nothing(tmp_path, capsys):
    args = ["experiment", "minatar", "--profile", "tiny", "--games", "breakout"]
    args += ["--algos", "ddqn,bc", "--expert-dir", str(tmp_path / "experts")]
    for folder in ("data", "runs", "results"):
        args += [f"--{folder}-dir" if folder != "results" else "--results"]
        args += [str(tmp_path / folder)]
    assert main([*args, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "2 runs, 0 done, 2 to run" in out
    assert "breakout_ddqn_eps0.5_seed0  [ddqn, 200 steps]  to run" in out
    assert "breakout_bc_eps0.5_seed0  [bc, 200 steps]  to run" in out
    assert not any(tmp_path.iterdir())  # no data set built, no run directory, no result
    # without --profile: the thesis protocol's plan, its rows, exit 0 (without --dry-run: 2)
    no_profile = [a for a in args if a not in ("--profile", "tiny")]
    assert main([*no_profile, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "the thesis protocol:" in out and "[ddqn, 75000 steps]  to run" in out
    assert main(no_profile) == 2
    assert not any(tmp_path.iterdir())


def test_plan_rows_name_each_runs_state(tmp_path):
    from pebl.experiments.runner import plan_rows

    finished = {"gradient_steps": 1000, "episodes": 100}
    for stem in ("done", "again"):
        (tmp_path / f"{stem}.json").write_text(json.dumps(finished))
    for folder in ("with_policy", "started"):
        (tmp_path / folder).mkdir()
    (tmp_path / "with_policy" / "policy.pt").write_bytes(b"")
    torch.save({"step": 300}, tmp_path / "started" / "checkpoint.pt")
    rows = plan_rows(
        [
            PlannedRun(tmp_path / "done.json", "bc", 1000, tmp_path / "nothing", 100),
            PlannedRun(tmp_path / "again.json", "bc", 1000, tmp_path / "with_policy", 250),
            PlannedRun(tmp_path / "s.json", "bc", 1000, tmp_path / "started", 250),
            PlannedRun(tmp_path / "new.json", "bc", 1000, tmp_path / "nothing", 250),
        ]
    )
    assert [row.split("]  ")[1] for row in rows] == [
        "done",
        "to re-evaluate over more episodes",
        "started: step 300 of 1000",
        "to run",
    ]


def test_value_table_reads_each_fifth_of_a_runs_metrics(tmp_path):
    """``values.md`` sets a run's Q on the data's actions at each fifth of its steps beside its
    estimate, G0 and over-estimation; a run without metrics, or whose metrics miss one of
    those steps, gets no row, and with no row there is no file."""
    from pebl.experiments.minatar import write_value_table

    def result(algo, seed):
        return {
            "algo": algo,
            "env": "minatar:breakout",
            "seed": seed,
            "gradient_steps": 1000,
            "return_mean": 4.5,
            "overestimation": {
                "mean": -1.25,
                "lower_bound": -1.5,
                "value_estimate_mean": 2.0,
                "discounted_return_mean": 3.25,
            },
            "dataset": {"epsilon": 0.2},
            "identity": {"config": {}},
        }

    (tmp_path / "metrics").mkdir()
    lines = ["step,q_data_mean,sigma_data"] + [
        f"{s},{s / 100},{s / 10000}" for s in range(100, 1001, 100)
    ]
    (tmp_path / "metrics" / "breakout_pebl_ddqn_eps0.2_seed0.csv").write_text("\n".join(lines))
    gaps = ["step,q_data_mean"] + [f"{s},1.0" for s in (100, 300, 500)]
    (tmp_path / "metrics" / "breakout_ddqn_eps0.2_seed1.csv").write_text("\n".join(gaps))
    rows = [result("pebl_ddqn", 0), result("ddqn", 1), result("bcq", 0)]  # bcq: no metrics
    assert write_value_table(rows, tmp_path) == 1
    table = (tmp_path / "values.md").read_text()
    assert (
        "| breakout | 0.2 | 0 | pebl_ddqn | 1000 | 2.00 / 4.00 / 6.00 / 8.00 / 10.00 | 0.100 | "
        "4.50 | 2.00 | 3.25 | -1.25 | -1.50 |"
    ) in table
    assert "| ddqn |" not in table and "| bcq |" not in table
    assert write_value_table([result("bcq", 0)], tmp_path / "none") == 0
    assert not (tmp_path / "none" / "values.md").exists()
    assert write_value_table([result("bcq", 0)], tmp_path) == 0  # its runs gone: no stale table
    assert not (tmp_path / "values.md").exists()
