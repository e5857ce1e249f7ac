"""The behaviour-cloned PEBL SAC against the expert-data goal, task by task (``criteria.md``).

What the locomotion issue's item 5 asks of the variant (``pebl_sac_bc``), per task, mean over
seeds:

* **expert**: normalised score >= ``EXPERT_GOAL`` (95);
* **medium**: no drop against PEBL SAC on the same data and seed: the variant's score >= PEBL
  SAC's minus ``TOLERANCE`` (5 %) of PEBL SAC's size (the MinAtar test's margin).

The thesis's PEBL SAC collapses on expert data (Table 7.2: 3.6 / 2.5 / 3.9 on halfcheetah /
hopper / walker2d), so each expert row also gives PEBL SAC's own score: whether pebl reproduces
the collapse.

The variant was chosen on development cells (``DEV_CELLS``: hopper medium and expert at seed
0, where its weight, fixed beforehand at TD3+BC's published value, was first run); every other
(task, seed) is a cell it was not chosen on. The table is written three times: development
cells, the cells it was not chosen on, and all seeds. Intervals are ``stats.bootstrap_ci`` over
seeds (two seeds: their two values); the medium test uses the paired (same data set and seed)
difference. A verdict is *unsettled* when one seed ran, its interval reaches the line, or a
score is missing (a run whose return was not finite has no normalised score: NaN here). PEBL
SAC's expert score is over the variant's seeds it has, named where fewer. Medium cells where the
variant ran but PEBL SAC has none of its seeds yet are listed as not judged.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

from pebl.experiments.stats import bootstrap_ci, format_interval, steps_text

VARIANT = "pebl_sac_bc"
BASE = "pebl_sac"
DEV_CELLS = frozenset({("hopper", 0)})  # (task, seed): both of its kinds
EXPERT_GOAL = 95.0
TOLERANCE = 0.05  # of PEBL SAC's |medium score|


def task_and_kind(r: dict) -> tuple[str, str]:
    """(task, data kind) of a locomotion result file: ``("hopper", "medium")``."""
    return r["env"].partition(":")[2], r.get("kind") or r["dataset"].get("kind")


def _scores(rows: Iterable[dict]) -> dict[tuple[str, str, str], dict[int, float]]:
    """(task, kind, algo) -> seed -> final normalised score."""
    out: dict[tuple[str, str, str], dict[int, float]] = {}
    for r in rows:
        task, kind = task_and_kind(r)
        score = r.get("normalized_score")  # None where the return was not finite
        out.setdefault((task, kind, r["algo"]), {})[int(r["seed"])] = (
            float("nan") if score is None else float(score)
        )
    return out


def _unsettled(interval: Sequence[float], line: float, seeds: int) -> bool:
    """One seed, an interval reaching to or across ``line``, or a missing (NaN) score."""
    _, low, high = interval
    return seeds == 1 or not (low > line or high < line)


def _role(task: str, seeds: Iterable[int]) -> str:
    dev = {(task, s) in DEV_CELLS for s in seeds}
    return "mixed" if len(dev) > 1 else ("development" if dev == {True} else "held out")


def judge_expert(variant: dict[int, float], base: dict[int, float], seeds: set[int]) -> dict | None:
    """The expert verdict over the variant's seeds among ``seeds``; None when it has none."""
    used = sorted(seeds & set(variant))
    if not used:
        return None
    score = bootstrap_ci([variant[s] for s in used])
    base_seeds = [s for s in used if s in base]
    return {
        "seeds": used,
        "score": list(score),
        "holds": score[0] >= EXPERT_GOAL,  # False for a NaN score
        "unsettled": _unsettled(score, EXPERT_GOAL, len(used)),
        "base_seeds": base_seeds,
        "base_score": list(bootstrap_ci([base[s] for s in base_seeds])) if base_seeds else None,
    }


def judge_medium(variant: dict[int, float], base: dict[int, float], seeds: set[int]) -> dict | None:
    """The medium verdict over the seeds among ``seeds`` both learners have; None when none."""
    used = sorted(seeds & set(variant) & set(base))
    if not used:
        return None
    score = bootstrap_ci([variant[s] for s in used])
    base_score = bootstrap_ci([base[s] for s in used])
    diff = bootstrap_ci([variant[s] - base[s] for s in used])
    margin = TOLERANCE * abs(base_score[0])
    return {
        "seeds": used,
        "score": list(score),
        "base_score": list(base_score),
        "difference": list(diff),
        "threshold": base_score[0] - margin,
        "holds": diff[0] >= -margin,  # False for a NaN score
        "unsettled": _unsettled(diff, -margin, len(used)),
    }


def criteria(rows: Sequence[dict]) -> dict[str, list[dict]]:
    """The three tables (``development``, ``held_out``, ``all_seeds``), each a list of
    ``{task, kind, role, ...verdict}`` sorted by task, expert before medium."""
    scores = _scores(rows)
    tasks = sorted({task for task, _, algo in scores if algo == VARIANT})
    out: dict[str, list[dict]] = {
        "development": [],
        "held_out": [],
        "all_seeds": [],
        "not_judged": [],  # medium: the variant ran, PEBL SAC has none of its seeds yet
    }
    for task in tasks:
        for kind, judge in (("expert", judge_expert), ("medium", judge_medium)):
            variant = scores.get((task, kind, VARIANT), {})
            base = scores.get((task, kind, BASE), {})
            seeds = set(variant) | set(base)
            dev = {s for s in seeds if (task, s) in DEV_CELLS}
            splits = {"development": dev, "held_out": seeds - dev, "all_seeds": seeds}
            verdicts = {t: judge(variant, base, s) if s else None for t, s in splits.items()}
            for table, verdict in verdicts.items():
                if verdict is not None:
                    role = _role(task, verdict["seeds"])
                    out[table].append({"task": task, "kind": kind, "role": role, **verdict})
            if variant and verdicts["all_seeds"] is None:
                out["not_judged"].append({"task": task, "kind": kind, "seeds": sorted(variant)})
    return out


def _verdict(c: dict) -> str:
    return ("yes" if c["holds"] else "**no**") + (" (unsettled)" if c["unsettled"] else "")


def _table(cells: list[dict]) -> list[str]:
    lines = [
        "| task | data | seeds | role | PEBL SAC+BC | PEBL SAC | test | holds |",
        "|---|---|---|---|---:|---:|---|:---:|",
    ]
    for c in cells:
        base = format_interval(c["base_score"], 1)
        if c["kind"] == "expert":
            test = f"≥ {EXPERT_GOAL:g}"
            if c["base_score"] is not None and c["base_seeds"] != c["seeds"]:
                base += f" (seeds {','.join(map(str, c['base_seeds']))})"
        else:
            test = (
                f"≥ {c['threshold']:.1f} (paired difference {format_interval(c['difference'], 1)})"
            )
        lines.append(
            f"| {c['task']} | {c['kind']} | {','.join(map(str, c['seeds']))} | {c['role']} | "
            f"{format_interval(c['score'], 1)} | {base} | {test} | {_verdict(c)} |"
        )
    return lines


def criteria_markdown(tables: dict[str, list[dict]], steps: Sequence[int]) -> str:
    lines = [
        f"# PEBL SAC+BC ({VARIANT}) against the expert-data goal, "
        f"{steps_text(steps)} gradient steps",
        "",
        "Written by `pebl plot locomotion` (`src/pebl/experiments/locomotion_criteria.py`).",
        "Per task, mean over seeds of the final normalised score: on expert data",
        f"≥ {EXPERT_GOAL:g}; on medium data no drop against PEBL SAC (the paired difference",
        f"≥ −{TOLERANCE:.0%} of PEBL SAC's score). PEBL SAC's own expert score shows whether",
        "the thesis's collapse (Table 7.2: 3.6 / 2.5 / 3.9) appears. Intervals: bootstrap over",
        "seeds (two seeds: their two values). *(unsettled)*: one seed, or the interval across",
        "the line.",
        "",
    ]
    sections = (
        ("development", "Development cells (hopper, seed 0: where the variant was chosen)"),
        ("held_out", "Cells the variant was not chosen on (every other task and seed)"),
        ("all_seeds", "All seeds"),
    )
    for key, title in sections:
        lines += [f"## {title}", ""]
        lines += _table(tables[key]) if tables[key] else ["No cell can be judged yet."]
        lines.append("")
    if tables.get("not_judged"):
        waiting = "; ".join(
            f"{c['task']}-{c['kind']} (seeds {','.join(map(str, c['seeds']))})"
            for c in tables["not_judged"]
        )
        lines += ["## Not judged yet (no PEBL SAC run on these seeds)", "", waiting + ".", ""]
    return "\n".join(lines)


def write_criteria(rows: Sequence[dict], results: Path) -> int:
    """``criteria.md`` / ``criteria.json`` under ``results``; returns the number of cells in
    the all-seeds table. Where no variant run exists, stale files are removed."""
    from pebl.io import atomic_path, write_json

    tables = criteria(rows)
    md, js = results / "criteria.md", results / "criteria.json"
    if not tables["all_seeds"] and not tables["not_judged"]:
        md.unlink(missing_ok=True)
        js.unlink(missing_ok=True)
        return 0
    steps = sorted({int(r["gradient_steps"]) for r in rows if r["algo"] in (VARIANT, BASE)})
    write_json(js, {"gradient_steps": steps, **tables})
    with atomic_path(md) as tmp:
        tmp.write_text(criteria_markdown(tables, steps))
    return len(tables["all_seeds"])


__all__ = ["criteria", "judge_expert", "judge_medium", "write_criteria"]
