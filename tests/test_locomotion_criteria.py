"""The behaviour-cloned PEBL SAC's expert-data test (experiments/locomotion_criteria.py) on
hand-made results."""

import json

from pebl.experiments.locomotion_criteria import EXPERT_GOAL, criteria, write_criteria


def result(algo, task, kind, seed, score, steps=50_000):
    return {
        "algo": algo,
        "env": f"mujoco:{task}",
        "kind": kind,
        "dataset": {"kind": kind},
        "seed": seed,
        "gradient_steps": steps,
        "normalized_score": score,
    }


def rows(task="hopper", expert=(96.0, 97.0), medium=(50.0, 52.0), base_medium=(51.0, 52.0)):
    out = []
    for seed in (0, 1):
        out.append(result("pebl_sac_bc", task, "expert", seed, expert[seed]))
        out.append(result("pebl_sac", task, "expert", seed, 3.0))
        out.append(result("pebl_sac_bc", task, "medium", seed, medium[seed]))
        out.append(result("pebl_sac", task, "medium", seed, base_medium[seed]))
    return out


def cell(tables, table, task, kind):
    (found,) = [c for c in tables[table] if (c["task"], c["kind"]) == (task, kind)]
    return found


def test_expert_goal_holds_at_95_and_fails_below():
    tables = criteria(rows(expert=(95.5, 96.5)))
    expert = cell(tables, "all_seeds", "hopper", "expert")
    assert expert["holds"] and expert["score"][0] == 96.0 and not expert["unsettled"]
    touching = cell(criteria(rows(expert=(95.0, 96.0))), "all_seeds", "hopper", "expert")
    assert touching["holds"] and touching["unsettled"]  # a seed on the line: as MinAtar's test
    assert expert["base_score"][0] == 3.0  # PEBL SAC's own expert score beside it
    failing = cell(criteria(rows(expert=(80.0, 99.0))), "all_seeds", "hopper", "expert")
    assert failing["score"][0] == 89.5 < EXPERT_GOAL and not failing["holds"]
    assert failing["unsettled"]  # 80 and 99: the interval reaches across 95


def test_medium_may_not_drop_more_than_five_percent_of_pebl_sac_paired_by_seed():
    # PEBL SAC 51 and 52 (mean 51.5, line 51.5 - 2.575); differences -1 and 0: holds
    medium = cell(criteria(rows()), "all_seeds", "hopper", "medium")
    assert medium["holds"] and abs(medium["threshold"] - (51.5 - 0.05 * 51.5)) < 1e-12
    assert medium["difference"][0] == -0.5 and not medium["unsettled"]
    dropped = cell(criteria(rows(medium=(40.0, 45.0))), "all_seeds", "hopper", "medium")
    assert not dropped["holds"] and not dropped["unsettled"]  # -11 and -7: both below the line


def test_development_cells_are_hopper_seed_0_and_the_rest_is_held_out():
    tables = criteria(rows() + rows(task="walker2d"))
    dev = sorted((c["task"], c["kind"], tuple(c["seeds"])) for c in tables["development"])
    assert dev == [("hopper", "expert", (0,)), ("hopper", "medium", (0,))]
    held = {(c["task"], c["kind"]): c["seeds"] for c in tables["held_out"]}
    assert held[("hopper", "expert")] == [1] and held[("walker2d", "expert")] == [0, 1]
    roles = {(c["task"], c["kind"]): c["role"] for c in tables["all_seeds"]}
    assert roles[("hopper", "medium")] == "mixed" and roles[("walker2d", "medium")] == "held out"
    assert all(c["unsettled"] for c in tables["development"])  # one seed each


def test_a_medium_seed_without_pebl_sac_is_left_out():
    data = [
        r
        for r in rows()
        if not (r["algo"] == "pebl_sac" and r["kind"] == "medium" and r["seed"] == 1)
    ]
    medium = cell(criteria(data), "all_seeds", "hopper", "medium")
    assert medium["seeds"] == [0] and medium["score"][0] == 50.0


def test_files_are_written_and_removed_when_no_variant_ran(tmp_path):
    assert write_criteria(rows(), tmp_path) == 2  # hopper's expert and medium
    text = (tmp_path / "criteria.md").read_text()
    assert "50 000 gradient steps" in text and "| hopper | expert | 0 | development |" in text
    assert json.loads((tmp_path / "criteria.json").read_text())["gradient_steps"] == [50_000]
    only_base = [r for r in rows() if r["algo"] == "pebl_sac"]
    assert write_criteria(only_base, tmp_path) == 0
    assert not (tmp_path / "criteria.md").exists() and not (tmp_path / "criteria.json").exists()


def test_a_run_without_a_normalised_score_fails_unsettled_and_pebl_sacs_seeds_are_named():
    expert_seed_1 = {"kind": "expert", "seed": 1}
    data = [r for r in rows() if {**r, "algo": "pebl_sac", **expert_seed_1} != r]
    for r in data:
        if r["algo"] == "pebl_sac_bc" and r.items() >= expert_seed_1.items():
            r["normalized_score"] = None  # its return was not finite
    expert = cell(criteria(data), "all_seeds", "hopper", "expert")
    assert not expert["holds"] and expert["unsettled"]
    assert expert["seeds"] == [0, 1] and expert["base_seeds"] == [0]
    from pebl.experiments.locomotion_criteria import criteria_markdown

    assert "| 3.0 (seeds 0) |" in criteria_markdown(criteria(data), [50_000])


def test_medium_cells_without_pebl_sac_are_listed_not_dropped(tmp_path):
    data = [r for r in rows() if not (r["algo"] == "pebl_sac" and r["kind"] == "medium")]
    data += [r for r in rows(task="walker2d") if r["algo"] == "pebl_sac_bc"]
    data.append(result("pebl_sac", "hopper", "medium", 0, 51.0))
    tables = criteria(data)
    assert tables["not_judged"] == [{"task": "walker2d", "kind": "medium", "seeds": [0, 1]}]
    assert cell(tables, "all_seeds", "hopper", "medium")["seeds"] == [0]
    write_criteria(data, tmp_path)
    assert "walker2d-medium (seeds 0,1)" in (tmp_path / "criteria.md").read_text()
    # only cells that cannot be judged yet: the file still says so
    lone = [r for r in data if r["env"] == "mujoco:walker2d" and r["kind"] == "medium"]
    (tmp_path / "lone").mkdir()
    assert write_criteria(lone, tmp_path / "lone") == 0
    assert "Not judged yet" in (tmp_path / "lone" / "criteria.md").read_text()


def weighted(weight, tag, task, kind, seed, score):
    """A tagged ``pebl_sac_bc`` run at clone weight ``weight`` (``--set bc_weight=W --tag T``)."""
    r = result("pebl_sac_bc", task, kind, seed, score)
    overrides = {"bc_weight": str(weight)}
    return {**r, "tag": tag, "overrides": overrides, "identity": {"config": {"bc_weight": weight}}}


def dev_rows(expert, medium, base_medium=50.0):
    """w = 0.4 (untagged) and PEBL SAC on the development cells, hopper seed 0."""
    return [
        result("pebl_sac_bc", "hopper", "expert", 0, expert),
        result("pebl_sac_bc", "hopper", "medium", 0, medium),
        result("pebl_sac", "hopper", "expert", 0, 3.0),
        result("pebl_sac", "hopper", "medium", 0, base_medium),
    ]


def test_the_default_weight_is_chosen_when_it_meets_both_targets_on_the_development_cells():
    from pebl.experiments.locomotion_criteria import select_weight

    sel = select_weight(dev_rows(expert=96.0, medium=48.0))  # 48 >= 50 - 2.5
    assert sel["status"] == "chosen" and sel["label"] == "pebl_sac_bc" and sel["weight"] == 0.4
    assert sel["meets"] and not sel["ranked"]
    # alternatives that ran anyway do not unseat a default that met both targets
    extra = [weighted(1.0, "w1.0", "hopper", k, 0, 120.0) for k in ("expert", "medium")]
    assert select_weight(dev_rows(96.0, 48.0) + extra)["label"] == "pebl_sac_bc"
    # one target missed (the medium drop is 2.6 > 2.5): the alternatives must run first
    missed = select_weight(dev_rows(expert=99.0, medium=47.4))
    assert missed["status"] == "alternatives needed" and missed["label"] == "pebl_sac_bc"
    assert [c["dev"] is None for c in missed["candidates"]] == [False, True, True]
    text = criteria_markdown_of(dev_rows(99.0, 47.4))
    assert "--set bc_weight=W --tag wW" in text and "w = 0.1 and w = 1" in text


def criteria_markdown_of(data):
    from pebl.experiments.locomotion_criteria import criteria_markdown

    return criteria_markdown(criteria(data), [50_000])


def test_a_missed_default_is_replaced_by_the_best_min_of_both_ratios_and_that_label_is_judged():
    from pebl.experiments.locomotion_criteria import select_weight

    data = dev_rows(expert=60.0, medium=50.0)  # w = 0.4: min(60/95, 1) = 0.632
    data += [weighted(0.1, "w0.1", "hopper", "expert", 0, 76.0)]  # min(0.8, 1.2) = 0.8
    data += [weighted(0.1, "w0.1", "hopper", "medium", 0, 60.0)]
    data += [weighted(1.0, "w1.0", "hopper", "expert", 0, 99.0)]  # min(1.04, 0.9) = 0.9
    data += [weighted(1.0, "w1.0", "hopper", "medium", 0, 45.0)]
    sel = select_weight(data)
    assert sel["status"] == "chosen" and sel["ranked"] and sel["label"] == "pebl_sac_bc-w1.0"
    assert not sel["meets"]  # 45 is a 10 % drop: chosen all the same, and said so
    # the chosen label's held-out runs are the ones judged; w = 0.4's are not
    data += [weighted(1.0, "w1.0", "walker2d", "expert", s, 97.0 + s) for s in (0, 1)]
    data += [result("pebl_sac_bc", "walker2d", "expert", s, 10.0) for s in (0, 1)]
    tables = criteria(data)
    assert cell(tables, "held_out", "walker2d", "expert")["score"][0] == 97.5
    assert cell(tables, "development", "hopper", "expert")["score"][0] == 99.0
    text = criteria_markdown_of(data)
    assert "Chosen: w = 1 (`pebl_sac_bc-w1.0`)" in text and "does not meet both" in text
    assert "| 0.1 | `pebl_sac_bc-w0.1` | 76.0 | 60.0 | 50.0 | no | 0.800 |" in text


def test_a_tie_goes_to_the_smaller_weight_and_a_non_positive_base_scores_by_comparison():
    from pebl.experiments.locomotion_criteria import select_weight

    data = dev_rows(expert=47.5, medium=50.0)  # min(0.5, 1.0) = 0.5
    for w, tag in ((0.1, "w0.1"), (1.0, "w1.0")):
        data += [weighted(w, tag, "hopper", "expert", 0, 47.5)]
        data += [weighted(w, tag, "hopper", "medium", 0, 50.0)]
    assert select_weight(data)["label"] == "pebl_sac_bc-w0.1"
    # PEBL SAC's medium at -2: a variant at -1 scores 1 on that term, one at -3 scores 0
    low = dev_rows(expert=95.0, medium=-3.0, base_medium=-2.0)
    (candidate,) = [c for c in select_weight(low)["candidates"] if c["dev"]]
    assert candidate["dev"]["term"] == 0.0 and not candidate["dev"]["meets"]
    high = dev_rows(expert=95.0, medium=-1.0, base_medium=-2.0)
    assert select_weight(high)["candidates"][0]["dev"]["term"] == 1.0


def test_the_choice_waits_for_pebl_sacs_medium_run():
    from pebl.experiments.locomotion_criteria import select_weight

    data = [
        r for r in dev_rows(96.0, 50.0) if not (r["algo"] == "pebl_sac" and r["kind"] == "medium")
    ]
    sel = select_weight(data)
    assert sel["status"] == "pending" and sel["label"] == "pebl_sac_bc"
    assert "Not chosen yet" in criteria_markdown_of(data)


def test_a_weight_with_a_non_finite_score_is_never_chosen_and_other_ablations_do_not_count():
    from pebl.experiments.locomotion_criteria import select_weight

    data = dev_rows(expert=50.0, medium=40.0)  # w = 0.4: min(0.53, 0.8)
    data += [weighted(0.1, "w0.1", "hopper", "expert", 0, 100.0)]
    data += [weighted(0.1, "w0.1", "hopper", "medium", 0, None)]  # its return was not finite
    data += [
        weighted(1.0, "w1.0", "hopper", k, 0, 60.0 if k == "expert" else 45.0)
        for k in ("expert", "medium")
    ]
    sel = select_weight(data)
    assert sel["label"] == "pebl_sac_bc-w1.0"  # min(0.63, 0.9), not the NaN run's 1.05
    (nan_run,) = [c for c in sel["candidates"] if c["weight"] == 0.1]
    assert not nan_run["dev"]["meets"]
    # an ablation that changes more than the weight is another learner: not w = 0.1's run
    other = [
        {
            **weighted(0.1, "lr1e-4", "hopper", k, 0, 200.0),
            "overrides": {"bc_weight": "0.1", "actor_learning_rate": "1e-4"},
        }
        for k in ("expert", "medium")
    ]
    assert select_weight(data + other)["label"] == "pebl_sac_bc-w1.0"
    # PEBL SAC's own medium score not finite: no weight can be ranked
    lost = [
        r if r["algo"] != "pebl_sac" or r["kind"] != "medium" else {**r, "normalized_score": None}
        for r in data
    ]
    lost = [r for r in lost if r.get("tag") != "w0.1" or r["kind"] == "expert"]
    lost += [weighted(0.1, "w0.1", "hopper", "medium", 0, 30.0)]
    unranked = select_weight(lost)
    assert unranked["status"] == "unranked" and unranked["label"] == "pebl_sac_bc"
    assert "cannot rank" in criteria_markdown_of(lost)


def test_a_weight_with_one_development_cell_run_shows_its_score_and_waits_for_the_other():
    from pebl.experiments.locomotion_criteria import select_weight

    data = dev_rows(expert=80.6, medium=21.1, base_medium=7.5)
    data.append(weighted(0.1, "w0.1", "hopper", "expert", 0, 30.6))
    sel = select_weight(data)
    assert sel["status"] == "alternatives needed"
    partial = sel["candidates"][1]
    assert partial["dev"] is None  # not judged until its medium cell runs too
    assert partial["known"] == {"expert": 30.6, "medium": None, "base_medium": 7.5}
    text = criteria_markdown_of(data)
    assert "| 0.1 | `pebl_sac_bc-w0.1` | 30.6 | — | 7.5 | partly run | — |" in text
    assert "| 1 | — | — | — | — | not run | — |" in text
    # both of a weight's cells run but PEBL SAC's medium cell not: shown, waiting for it
    no_base = [r for r in data if not (r["algo"] == "pebl_sac" and r["kind"] == "medium")]
    no_base.append(weighted(0.1, "w0.1", "hopper", "medium", 0, 9.6))
    waiting = criteria_markdown_of(no_base)
    row = "| 0.1 | `pebl_sac_bc-w0.1` | 30.6 | 9.6 | — | waits for PEBL SAC's medium run |"
    assert row in waiting
