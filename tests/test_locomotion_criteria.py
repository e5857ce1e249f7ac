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
