"""The improved PEBL's acceptance test (experiments/minatar_criteria.py) on hand-made results."""

from pebl.experiments.minatar_criteria import criteria, criteria_markdown, write_criteria


def result(algo, game, eps, seed, ret, over=0.0, steps=75_000):
    return {
        "algo": algo,
        "env": f"minatar:{game}",
        "dataset": {"epsilon": eps},
        "seed": seed,
        "gradient_steps": steps,
        "return_mean": ret,
        "overestimation": {"mean": over},
    }


def grid(improved_returns, over=-1.0):
    """Two games' epsilon 0 and 0.2, seeds 0 and 1; baselines bc 10, bcq 8, ddqn 2, cql 9."""
    rows = []
    for game in ("breakout", "space_invaders"):
        for eps in (0.0, 0.2):
            for seed in (0, 1):
                for algo, ret in (("bc", 10.0), ("bcq", 8.0), ("ddqn", 2.0), ("cql_discrete", 9.0)):
                    rows.append(result(algo, game, eps, seed, ret + seed))
                rows.append(
                    result("pebl_ddqn_support", game, eps, seed, improved_returns[seed], over)
                )
    return rows


def test_return_within_five_percent_of_the_best_baseline_holds_and_below_does_not():
    # best baseline: bc, 10 and 11 over the seeds: mean 10.5, threshold 10.5 - 0.525 = 9.975
    tables = criteria(grid({0: 9.5, 1: 10.5}))  # mean 10.0
    cell = tables["all_seeds"][0]
    assert cell["best_baseline"] == "bc" and cell["threshold"] == 10.5 - 0.05 * 10.5
    assert cell["return_holds"] and cell["overestimation_holds"]
    # paired differences -0.5 and -0.5: their interval stays above the line at -0.525
    assert not cell["return_unsettled"] and not cell["overestimation_unsettled"]
    failing = criteria(grid({0: 9.0, 1: 10.9}))["all_seeds"][0]  # mean 9.95 < 9.975
    assert not failing["return_holds"]
    assert abs(failing["gap"] - (9.95 - 10.5)) < 1e-12
    assert failing["return_unsettled"]  # differences -1.0 and -0.1 straddle -0.525


def test_over_estimation_above_zero_fails():
    cell = criteria(grid({0: 20.0, 1: 20.0}, over=0.3))["all_seeds"][0]
    assert cell["return_holds"] and not cell["overestimation_holds"]
    assert not cell["return_unsettled"] and not cell["overestimation_unsettled"]


def test_development_cells_are_kept_apart_from_held_out_ones():
    tables = criteria(grid({0: 10.0, 1: 10.0}))
    dev = [(c["game"], c["epsilon"], c["seeds"]) for c in tables["development"]]
    assert dev == [("breakout", 0.2, [0]), ("space_invaders", 0.2, [0])]
    held = {(c["game"], c["epsilon"]): c["seeds"] for c in tables["held_out"]}
    assert held[("breakout", 0.0)] == [0, 1] and held[("breakout", 0.2)] == [1]
    roles = {(c["game"], c["epsilon"]): c["role"] for c in tables["all_seeds"]}
    assert roles[("breakout", 0.2)] == "mixed" and roles[("breakout", 0.0)] == "held out"


def test_a_seed_missing_for_one_baseline_is_left_out_of_that_cell():
    rows = [r for r in grid({0: 10.0, 1: 10.0}) if not (r["algo"] == "bc" and r["seed"] == 1)]
    cell = criteria(rows)["all_seeds"][0]
    assert cell["seeds"] == [0]
    assert cell["best_return"][0] == 10.0  # bc on seed 0 only


def test_one_seed_is_unsettled_and_baselines_without_the_seeds_do_not_drop_the_cell():
    rows = [r for r in grid({0: 10.0, 1: 10.0}) if r["seed"] == 0 or r["algo"] == "bcq"]
    rows = [r for r in rows if not (r["algo"] == "bcq" and r["seed"] == 0)]  # bcq: seed 1 only
    tables = criteria(rows)
    cell = tables["all_seeds"][0]
    assert cell["seeds"] == [0] and cell["baselines"] == ["bc", "cql_discrete", "ddqn"]
    assert cell["return_unsettled"] and cell["overestimation_unsettled"]
    assert "one seed" in criteria_markdown(tables, [75_000])


def test_roles_follow_the_seeds_judged():
    rows = [dict(r, seed=r["seed"] + 1) for r in grid({0: 10.0, 1: 10.0})]  # seeds 1 and 2
    roles = {(c["game"], c["epsilon"]): c["role"] for c in criteria(rows)["all_seeds"]}
    assert roles[("breakout", 0.2)] == "held out"  # a development epsilon, no development seed
    assert not criteria(rows)["development"]


def test_a_missing_over_estimation_fails_its_criterion_without_an_error():
    rows = grid({0: 10.0, 1: 10.0})
    for r in rows:
        if r["algo"] == "pebl_ddqn_support":
            r["overestimation"] = None
    cell = criteria(rows)["all_seeds"][0]
    assert not cell["overestimation_holds"] and cell["overestimation_unsettled"]


def test_markdown_and_files(tmp_path):
    rows = grid({0: 9.0, 1: 10.9})
    text = criteria_markdown(criteria(rows), [75_000])
    assert "75 000 gradient steps" in text and "**no**" in text
    assert "do not settle" in text
    assert write_criteria(rows, tmp_path)
    assert (tmp_path / "criteria.md").read_text() == text
    assert not write_criteria([r for r in rows if r["algo"] != "pebl_ddqn_support"], tmp_path)
    assert not (tmp_path / "criteria.md").exists()  # a stale verdict is removed


def test_the_line_is_five_percent_of_the_best_baselines_size_below_it_when_negative():
    rows = [dict(r, return_mean=r["return_mean"] - 20.0) for r in grid({0: 9.5, 1: 10.5})]
    cell = criteria(rows)["all_seeds"][0]  # bc best: -10 and -9, mean -9.5
    assert cell["best_baseline"] == "bc"
    assert abs(cell["threshold"] - (-9.5 - 0.05 * 9.5)) < 1e-12  # -9.975, below the best
    assert not cell["return_holds"]  # improved -10.0 < -9.975


def test_the_best_baseline_is_the_best_on_the_mean_not_seed_by_seed():
    rows = grid({0: 10.0, 1: 10.0})
    for r in rows:  # bc 10 / 11 (mean 10.5), cql 12 / 8 (mean 10): bc best on the mean
        if r["algo"] == "cql_discrete":
            r["return_mean"] = 12.0 if r["seed"] == 0 else 8.0
    cell = criteria(rows)["all_seeds"][0]
    assert cell["best_baseline"] == "bc" and cell["best_return"][0] == 10.5
    assert cell["gap_ci95"] == [-1.0, 0.0]  # paired against bc: 10 - 10 and 10 - 11


def test_markdown_gives_the_intervals_the_left_out_seeds_and_the_cells_not_judged():
    rows = grid({0: 9.0, 1: 10.9}, over=-1.0)
    rows = [
        r
        for r in rows
        if not (r["algo"] == "ddqn" and r["seed"] == 1 and r["dataset"]["epsilon"] == 0.2)
    ]
    rows.append(result("pebl_ddqn_support", "breakout", 0.5, 0, 3.0))  # no baseline there yet
    tables = criteria(rows)
    text = criteria_markdown(tables, [75_000])
    assert "-0.55 [-1.00, -0.10] (-5 %)" in text  # the gap with its paired interval
    assert "0 (not 1)" in text  # breakout ε 0.2: ddqn lacks seed 1
    assert tables["not_judged"] == [{"game": "breakout", "epsilon": 0.5, "seeds": [0]}]
    assert "breakout ε = 0.5 (seeds 0)" in text


def test_a_baseline_with_a_non_finite_return_is_left_out_and_named():
    rows = grid({0: 10.0, 1: 10.0})
    for r in rows:
        if r["algo"] == "bc":
            r["return_mean"] = float("nan")
    cell = criteria(rows)["all_seeds"][0]
    assert cell["best_baseline"] == "cql_discrete" and cell["not_finite_baselines"] == ["bc"]
    nan_improved = [
        dict(r, return_mean=float("nan")) if r["algo"] == "pebl_ddqn_support" else r
        for r in grid({0: 10.0, 1: 10.0})
    ]
    cell = criteria(nan_improved)["all_seeds"][0]
    assert not cell["return_holds"] and cell["return_unsettled"]


def test_a_third_seed_is_due_where_two_leave_a_verdict_unsettled():
    settled = criteria(grid({0: 9.5, 1: 10.5}))
    assert settled["further_seeds"] == []
    unsettled = criteria(grid({0: 9.0, 1: 10.9}))  # paired differences straddle the line
    due = unsettled["further_seeds"]
    assert [(d["game"], d["epsilon"], d["seed"]) for d in due] == [
        ("breakout", 0.0, 2),
        ("breakout", 0.2, 2),
        ("space_invaders", 0.0, 2),
        ("space_invaders", 0.2, 2),
    ]
    assert due[0]["learners"] == ["pebl_ddqn_support", "bc", "bcq", "cql_discrete", "ddqn"]
    text = criteria_markdown(unsettled, [75_000])
    assert "## Further seeds due" in text
    assert "- breakout ε = 0: seed 2 of pebl_ddqn_support, bc, bcq, cql_discrete, ddqn" in text
    one_seed = criteria([r for r in grid({0: 9.0, 1: 10.9}) if r["seed"] == 0])
    assert one_seed["further_seeds"] == []  # the protocol's second seed is due anyway


def test_the_seed_due_is_asked_only_of_the_learners_that_lack_it():
    rows = grid({0: 9.0, 1: 10.9})
    # seed 2 of the improved learner and bc on one cell: the others are due there, not them
    rows += [result("pebl_ddqn_support", "breakout", 0.0, 2, 10.0, -1.0)]
    rows += [result("bc", "breakout", 0.0, 2, 12.0)]
    # the thesis's PEBL DDQN on both seeds of another cell: it is due there too
    rows += [result("pebl_ddqn", "breakout", 0.2, s, 3.0, 1.0) for s in (0, 1)]
    due = {(d["game"], d["epsilon"]): d for d in criteria(rows)["further_seeds"]}
    assert due[("breakout", 0.0)]["seed"] == 2
    assert due[("breakout", 0.0)]["learners"] == ["bcq", "cql_discrete", "ddqn"]
    assert due[("breakout", 0.2)]["learners"][-1] == "pebl_ddqn"
    # a missing over-estimation never settles with more seeds: no seed asked for
    missing = [
        dict(r, overestimation=None) if r["algo"] == "pebl_ddqn_support" else r
        for r in grid({0: 9.0, 1: 10.9})
    ]
    assert criteria(missing)["further_seeds"] == []
