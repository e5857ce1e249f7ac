"""A candidate's selection rule on the development cells (experiments/minatar_selection.py)."""

import json

import pytest

from pebl.cli import main
from pebl.errors import PeblError
from pebl.experiments.minatar_selection import select, selection_markdown

GAMES = ("breakout", "space_invaders")
CELLS = [(g, e) for g in GAMES for e in (0.2, 0.8)]


def result(algo, game, eps, ret, over=-1.0, tag=None, seed=0, steps=75_000):
    row = {
        "algo": algo,
        "env": f"minatar:{game}",
        "dataset": {"epsilon": eps},
        "seed": seed,
        "gradient_steps": steps,
        "episodes": 250,
        "identity": {"config": {}},
        "return_mean": ret,
        "overestimation": {"mean": over},
    }
    if tag:
        row["tag"] = tag
    return row


def grid(improved=9.0, skip=()):
    """Every development cell: baselines bc 10, bcq 8, ddqn 2, cql 5; the improved PEBL."""
    rows = []
    for game, eps in CELLS:
        for algo, ret in (("bc", 10.0), ("bcq", 8.0), ("ddqn", 2.0), ("cql_discrete", 5.0)):
            if (algo, game, eps) not in skip:
                rows.append(result(algo, game, eps, ret))
        rows.append(result("pebl_ddqn_support", game, eps, improved))
        rows.append(result("bc", game, eps, 50.0, steps=15_000))  # another step count: ignored
    return rows


def candidates(returns, over=-0.5):
    return [
        result("pebl_ddqn_support", g, e, r, over, tag="cy0.01")
        for (g, e), r in zip(CELLS, returns, strict=True)
    ]


def test_a_candidate_above_the_improved_pebl_everywhere_below_zero_is_accepted():
    # ratios to the best baseline (bc, 10): 1.0, 0.8, 0.9, 1.1 -> mean 0.95 > 0.9
    out = select(candidates([10.0, 8.0, 9.0, 11.0]), grid(), GAMES)
    verdict = out["candidates"]["pebl_ddqn_support-cy0.01"]
    assert verdict["verdict"] == "accepted"
    assert verdict["mean_ratio"] == pytest.approx(0.95)
    assert verdict["improved_mean_ratio"] == pytest.approx(0.9)
    assert out["steps"] == 75_000 and len(out["cells"]) == 4
    assert all(c["best_baseline"] == "bc" and c["best_return"] == 10.0 for c in out["cells"])


def test_equal_mean_ratio_or_one_positive_over_estimation_is_rejected():
    same = select(candidates([9.0] * 4), grid(), GAMES)["candidates"]["pebl_ddqn_support-cy0.01"]
    assert same["verdict"] == "rejected" and "not above" in same["reasons"][0]
    rows = candidates([12.0] * 4)
    rows[2]["overestimation"]["mean"] = 0.1  # space_invaders eps 0.2
    over = select(rows, grid(), GAMES)["candidates"]["pebl_ddqn_support-cy0.01"]
    assert over["verdict"] == "rejected"
    assert over["reasons"] == ["over-estimation +0.10 > 0 at space_invaders ε = 0.2"]
    rows[2]["overestimation"] = None  # no estimate: not shown to be <= 0
    assert select(rows, grid(), GAMES)["candidates"]["pebl_ddqn_support-cy0.01"]["reasons"] == [
        "no over-estimation at space_invaders ε = 0.2"
    ]


def test_one_over_estimating_run_rejects_a_candidate_before_its_other_cells_run():
    """Criterion 2 needs every cell <= 0: once one run over-estimates it cannot hold, so the
    verdict is final without the missing runs, which are named as not needed (no baseline
    is needed for it either); a candidate without such a run stays pending."""
    rows = candidates([3.0, 12.0, 12.0, 12.0])[1:2]  # breakout eps 0.8 only
    rows[0]["overestimation"]["mean"] = 3.41
    out = select(rows, grid(skip={("bc", "breakout", 0.8)}), GAMES)
    verdict = out["candidates"]["pebl_ddqn_support-cy0.01"]
    assert verdict["verdict"] == "rejected" and out["chosen"] is None
    assert verdict["reasons"] == ["over-estimation +3.41 > 0 at breakout ε = 0.8"]
    assert "pebl_ddqn_support-cy0.01 at space_invaders ε = 0.8 seed 0" in verdict["not_needed"]
    text = selection_markdown(out, "results/grid")
    assert "**rejected** before its other cells ran" in text and "None chosen**" in text
    rows[0]["overestimation"]["mean"] = -0.2
    again = select(rows, grid(), GAMES)["candidates"]["pebl_ddqn_support-cy0.01"]
    assert again["verdict"] == "pending"


def test_a_missing_baseline_or_candidate_cell_leaves_it_pending_and_named():
    rows = candidates([12.0] * 4)[:3]  # no space_invaders eps 0.8
    out = select(rows, grid(skip={("bcq", "breakout", 0.8)}), GAMES)
    verdict = out["candidates"]["pebl_ddqn_support-cy0.01"]
    assert verdict["verdict"] == "pending"
    assert verdict["missing"] == [
        "bcq at breakout ε = 0.8 seed 0",
        "pebl_ddqn_support-cy0.01 at space_invaders ε = 0.8 seed 0",
    ]
    text = selection_markdown(out, "results/minatar/thesis-steps")
    assert "(no bcq)" in text and "**pending**" in text


def test_candidates_at_several_step_counts_or_untagged_are_refused():
    rows = candidates([12.0] * 4)
    rows[0]["gradient_steps"] = 15_000
    with pytest.raises(PeblError, match="one step count"):
        select(rows, grid(), GAMES)
    with pytest.raises(PeblError, match="no tagged candidate"):
        select([result("bc", "breakout", 0.2, 1.0)], grid(), GAMES)


def test_plot_against_writes_the_selection_and_refuses_other_grids(tmp_path, capsys):
    ours, theirs = tmp_path / "ours", tmp_path / "grid"
    for folder, rows in ((ours, candidates([10.0, 8.0, 9.0, 11.0])), (theirs, grid())):
        (folder / "runs").mkdir(parents=True)
        for i, row in enumerate(rows):
            (folder / "runs" / f"{i}.json").write_text(json.dumps(row))
    assert main(["plot", "minatar", "--results", str(ours), "--against", str(theirs)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["selection"] == {"pebl_ddqn_support-cy0.01": "accepted"}
    assert "**accepted**" in (ours / "selection.md").read_text()
    assert main(["plot", "maze2d", "--results", str(ours), "--against", str(theirs)]) == 2
    err = capsys.readouterr().err
    assert "no selection rule" in err and len(err.strip().splitlines()) == 1
    nothing = str(tmp_path / "nothing")
    assert main(["plot", "minatar", "--results", str(ours), "--against", nothing]) == 2
    assert "no result files" in capsys.readouterr().err


def test_untagged_runs_beside_the_candidates_are_not_candidates_and_block_nothing():
    rows = [*candidates([10.0, 8.0, 9.0, 11.0]), result("pebl_ddqn", "breakout", 0.2, 1.0)]
    rows.append(result("bc", "breakout", 0.2, 1.0, steps=15_000))
    out = select(rows, grid(), GAMES)
    assert list(out["candidates"]) == ["pebl_ddqn_support-cy0.01"]
    assert out["candidates"]["pebl_ddqn_support-cy0.01"]["verdict"] == "accepted"


@pytest.mark.parametrize("baseline", ["bc", "cql_discrete"])
def test_a_baseline_whose_return_is_not_finite_is_left_out_and_named(baseline):
    rows = grid()
    for r in rows:
        if r["algo"] == baseline and r["gradient_steps"] == 75_000:
            r["return_mean"] = float("nan")
    out = select(candidates([10.0] * 4), rows, GAMES)
    best = "bcq" if baseline == "bc" else "bc"  # bc 10 > bcq 8 > cql 5 > ddqn 2
    assert all(c["best_baseline"] == best and c["not_finite"] == [baseline] for c in out["cells"])
    assert out["candidates"]["pebl_ddqn_support-cy0.01"]["verdict"] == "accepted"


def test_a_best_return_of_zero_leaves_the_verdict_undecided():
    rows = grid()
    for r in rows:
        if r["env"] == "minatar:breakout" and r["dataset"]["epsilon"] == 0.8:
            r["return_mean"] = 0.0 if r["algo"] != "pebl_ddqn_support" else 1.0
    verdict = select(candidates([10.0] * 4), rows, GAMES)["candidates"]["pebl_ddqn_support-cy0.01"]
    assert verdict["verdict"] == "undecided" and "breakout ε = 0.8" in verdict["reasons"][0]


def test_a_grid_run_on_another_data_set_counts_as_missing():
    rows = grid()
    ours = candidates([10.0] * 4)
    for r in [*rows, *ours]:
        r["dataset"]["name"] = f"{r['env']}_{r['dataset']['epsilon']}"
    next(r for r in rows if r["algo"] == "bcq")["dataset"]["name"] = "elsewhere"
    verdict = select(ours, rows, GAMES)["candidates"]["pebl_ddqn_support-cy0.01"]
    assert verdict["verdict"] == "pending"
    assert verdict["missing"] == ["bcq at breakout ε = 0.2 seed 0"]


def test_a_result_without_the_fields_the_rule_reads_is_one_clear_error():
    rows = candidates([10.0] * 4)
    rows[1]["return_mean"] = None
    with pytest.raises(PeblError, match="lacks a field the rule reads"):
        select(rows, grid(), GAMES)


def test_a_refused_selection_rewrites_no_table(tmp_path, capsys):
    ours, theirs = tmp_path / "ours", tmp_path / "grid"
    rows = candidates([10.0] * 4)
    rows[0]["gradient_steps"] = 15_000  # two step counts: refused
    for folder, group in ((ours, rows), (theirs, grid())):
        (folder / "runs").mkdir(parents=True)
        for i, row in enumerate(group):
            (folder / "runs" / f"{i}.json").write_text(json.dumps(row))
    assert main(["plot", "minatar", "--results", str(ours), "--against", str(theirs)]) == 2
    assert "one step count" in capsys.readouterr().err
    assert sorted(p.name for p in ours.iterdir()) == ["runs"]


def test_of_two_accepted_candidates_the_higher_mean_ratio_is_chosen_once_none_is_pending():
    rows = candidates([10.0, 8.0, 9.0, 11.0])  # mean ratio 0.95
    better = [dict(r, tag="cql1") for r in candidates([11.0, 9.0, 10.0, 12.0])]  # 1.05
    out = select(rows + better, grid(), GAMES)
    assert out["candidates"]["pebl_ddqn_support-cql1"]["verdict"] == "accepted"
    assert out["chosen"] == "pebl_ddqn_support-cql1"
    assert "**Chosen: `pebl_ddqn_support-cql1`**" in selection_markdown(out, "grid")
    pending = select(rows + better[:3], grid(), GAMES)  # cql1 lacks a cell
    assert pending["chosen"] is None
    assert "None chosen yet" in selection_markdown(pending, "grid")
    rejected = select(candidates([9.0] * 4), grid(), GAMES)
    assert rejected["chosen"] is None
    assert "no candidate is accepted; `pebl_ddqn_support` stays" in selection_markdown(
        rejected, "grid"
    )
