"""The locomotion grid (thesis Table 7.2) end to end at the 'tiny' profile."""

import json
import re

import torch

from pebl.cli import main


def _policy_root(tmp_path):
    """results/locomotion/experts/<task>/expert.pt as the collector writes it (random actor)."""
    from pebl.collect.sac_online import OnlineSACConfig, save_policy
    from pebl.nets.policies import SquashedGaussianActor

    root = tmp_path / "experts"
    torch.manual_seed(0)
    actor = SquashedGaussianActor(11, 3, (16, 16), "relu")
    save_policy(
        root / "hopper" / "expert.pt",
        actor.state_dict(),
        OnlineSACConfig(task="hopper", hidden=(16, 16)),
        {"step": 1000},
    )
    return root


def test_tiny_locomotion_grid_runs_resumes_and_aggregates(tmp_path):
    args = [
        "experiment",
        "locomotion",
        "--profile",
        "tiny",
        "--tasks",
        "hopper",
        "--algos",
        "sac,bc_gaussian,pebl_sac",
        "--policy-root",
        str(_policy_root(tmp_path)),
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
        "hopper-expert_bc_gaussian_seed0",
        "hopper-expert_pebl_sac_seed0",
        "hopper-expert_sac_seed0",
    ]
    sac = json.loads(runs[2].read_text())
    assert sac["env"] == "mujoco:hopper" and sac["kind"] == "expert"
    assert sac["normalized_score"] is not None and sac["gradient_steps"] == 40
    assert sac["overestimation"]["mean"] is not None  # the start-value check
    summary = (tmp_path / "results" / "summary.md").read_text()
    row = next(line for line in summary.splitlines() if line.startswith("| hopper-expert |"))
    assert "(0.7)" in row and "(109.0)" in row  # thesis Table 7.2's SAC and BC beside pebl's
    header = next(line for line in summary.splitlines() if line.startswith("| data set |"))
    assert "BCQ" not in header and "EDAC" in header  # only the algorithms that ran
    assert (tmp_path / "results" / "curves.png").stat().st_size > 1000
    assert (tmp_path / "results" / "pessimism.png").stat().st_size > 1000  # PEBL SAC's metrics
    table = (tmp_path / "results" / "pessimism.md").read_text()
    assert "| hopper-expert PEBL SAC | 1 | 40 |" in table
    before = {p: p.stat().st_mtime_ns for p in runs}
    assert main(args) == 0  # finished runs are skipped
    assert all(p.stat().st_mtime_ns == t for p, t in before.items())
    assert main(["plot", "locomotion", "--results", str(tmp_path / "results")]) == 0
    # an ablation (the clone weight's alternatives): its own label in files, tables, figures
    tagged = [*args, "--algos", "pebl_sac_bc", "--set", "bc_weight=0.1", "--tag", "w0.1"]
    assert main(tagged) == 0
    run = json.loads(
        (tmp_path / "results/runs/hopper-expert_pebl_sac_bc-w0.1_seed0.json").read_text()
    )
    assert run["tag"] == "w0.1" and run["identity"]["config"]["bc_weight"] == 0.1
    summary = (tmp_path / "results" / "summary.md").read_text()
    assert "| PEBL SAC+BC [w0.1] |" in summary.splitlines()[2]  # after PEBL SAC, SAC, BC
    assert (
        "| hopper-expert PEBL SAC+BC [w0.1] | 1 | 40 |"
        in (tmp_path / "results" / "pessimism.md").read_text()
    )
    criteria_text = (tmp_path / "results" / "criteria.md").read_text()
    # its expert cell has run, its medium cell (and PEBL SAC's) not: shown, not yet ranked
    assert re.search(
        r"\| 0\.1 \| `pebl_sac_bc-w0\.1` \| -?[\d.]+ \| — \| — \| partly run \|", criteria_text
    )
    assert main([*args, "--tag", "w0.1", "--set", "bc_weight=-1"]) == 2  # refused before work


def test_unknown_kind_or_task_is_one_line_before_any_work(tmp_path, capsys):
    base = [
        "experiment",
        "locomotion",
        "--profile",
        "tiny",
        "--data-dir",
        str(tmp_path / "data"),
        "--results",
        str(tmp_path / "r"),
    ]
    assert main([*base, "--kinds", "medium-expert"]) == 2
    assert "unknown data-set kind" in capsys.readouterr().err
    assert main([*base, "--tasks", "ant"]) == 2
    assert "unknown task" in capsys.readouterr().err
    assert not (tmp_path / "data").exists()


def test_pessimism_panels_keep_pebl_sac_and_its_variant_apart(tmp_path):
    from pebl.experiments.locomotion import _pessimism

    results = tmp_path / "small"  # results/locomotion/<profile>, the records in ../datasets
    metrics = results / "metrics"
    metrics.mkdir(parents=True)
    (tmp_path / "datasets").mkdir()
    record = {
        "return_to_go_mean": 7.25,
        "return_to_go_gamma": 0.99,
        "file": "data/locomotion/hopper-expert_seed0_n9.hdf5",
    }
    (tmp_path / "datasets" / "hopper-expert.json").write_text(json.dumps(record))
    (tmp_path / "datasets" / "hopper-medium.json").write_text(json.dumps(record))
    header = "step,c_pi,sigma_data,sigma_policy,q_data_mean,q_policy_mean,lower_policy_mean\n"
    for name, c_pi in (("pebl_sac", 2.0), ("pebl_sac_bc", 0.5), ("sac", 9.0)):
        rows = "".join(f"{s},{c_pi},1.0,1.5,10.0,12.0,11.0\n" for s in range(0, 100, 10))
        (metrics / f"hopper-expert_{name}_seed0.csv").write_text(header + rows)
    # a newer run also logs the actor's squared distance to the data's action
    rows = "".join(f"{s},0.5,1.0,1.5,10.0,12.0,11.0,0.02\n" for s in range(0, 100, 10))
    (metrics / "hopper-medium_pebl_sac_bc_seed0.csv").write_text(
        header.replace("\n", ",action_gap\n") + rows
    )
    used = {
        ("hopper", "expert"): ("hopper-expert_seed0_n9", 0.99),
        ("hopper", "medium"): ("hopper-expert_seed0_n9", 0.995),  # another discount
    }
    _pessimism(results, used)
    table = (results / "pessimism.md").read_text()
    assert "| hopper-expert PEBL SAC | 1 | 90 | 2 | 1 | 1.5 | +2 | +1 | — | 10 | 7.25 |" in table
    assert "| hopper-expert PEBL SAC+BC | 1 | 90 | 0.5 |" in table
    # hopper-medium's runs used another discount than the record's: not comparable
    assert (
        "| hopper-medium PEBL SAC+BC | 1 | 90 | 0.5 | 1 | 1.5 | +2 | +1 | 0.02 | 10 | — |" in table
    )
    assert "| hopper-expert SAC " not in table  # SAC has no ensemble
