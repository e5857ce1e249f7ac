"""The behaviour-cloned PEBL SAC against the expert-data goal, task by task (``criteria.md``).

What the locomotion issue's item 5 asks of the variant (``pebl_sac_bc``), per task, mean over
seeds:

* **expert**: normalised score >= ``EXPERT_GOAL`` (95);
* **medium**: no drop against PEBL SAC on the same data and seed: the variant's score >= PEBL
  SAC's minus ``TOLERANCE`` (5 %) of PEBL SAC's size (the MinAtar test's margin).

The thesis's PEBL SAC collapses on expert data (Table 7.2: 3.6 / 2.5 / 3.9 on halfcheetah /
hopper / walker2d), so each expert row also gives PEBL SAC's own score: whether pebl reproduces
the collapse.

The variant's clone weight w is chosen on development cells (``DEV_CELLS``: hopper medium and
expert at seed 0) by a rule fixed before any variant run finished (:func:`select_weight`):
w = 0.4 (TD3+BC's published value, ``pebl_sac_bc``'s default) if it meets both targets there;
otherwise w = 0.1 and w = 1.0 run on the same two cells (tagged runs, ``pebl_sac_bc-w0.1`` /
``pebl_sac_bc-w1.0``) and the w with the highest min(expert score / 95, medium score / PEBL
SAC's medium score) is chosen, ties to the smaller w. Every other (task, seed) is a cell the
chosen w was not chosen on. The chosen run label's table is written three times: development
cells, the cells it was not chosen on, and all seeds. Intervals are ``stats.bootstrap_ci`` over
seeds (two seeds: their two values); the medium test uses the paired (same data set and seed)
difference. A verdict is *unsettled* when one seed ran, its interval reaches the line, or a
score is missing (a run whose return was not finite has no normalised score: NaN here). PEBL
SAC's expert score is over the variant's seeds it has, named where fewer. Medium cells where the
variant ran but PEBL SAC has none of its seeds yet are listed as not judged.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from pebl.experiments.grid import run_label
from pebl.experiments.stats import bootstrap_ci, format_interval, steps_text

VARIANT = "pebl_sac_bc"
BASE = "pebl_sac"
DEV_CELLS = frozenset({("hopper", 0)})  # (task, seed): both of its kinds
EXPERT_GOAL = 95.0
TOLERANCE = 0.05  # of PEBL SAC's |medium score|
#: the selection rule's weights (fixed 2026-12-17, results/locomotion/README.md): the default
#: first, the alternatives only where it misses a target on the development cells
DEFAULT_WEIGHT = 0.4
ALTERNATIVE_WEIGHTS = (0.1, 1.0)


def task_and_kind(r: dict) -> tuple[str, str]:
    """(task, data kind) of a locomotion result file: ``("hopper", "medium")``."""
    return r["env"].partition(":")[2], r.get("kind") or r["dataset"].get("kind")


def _scores(rows: Iterable[dict]) -> dict[tuple[str, str, str], dict[int, float]]:
    """(task, kind, run label) -> seed -> final normalised score."""
    out: dict[tuple[str, str, str], dict[int, float]] = {}
    for r in rows:
        task, kind = task_and_kind(r)
        score = r.get("normalized_score")  # None where the return was not finite
        out.setdefault((task, kind, run_label(r)), {})[int(r["seed"])] = (
            float("nan") if score is None else float(score)
        )
    return out


def _weights(rows: Iterable[dict]) -> dict[float, str]:
    """The variant's clone weight -> its run label, for the weights the rule knows: an
    untagged ``pebl_sac_bc`` run (the default weight), or a tagged one whose only ``--set``
    is ``bc_weight`` (an ablation that changes anything else is another learner). Where two
    labels share a weight, the untagged one (then the first by name) stands for it."""
    found: dict[float, set[str]] = {}
    for r in rows:
        if r["algo"] != VARIANT or (
            r.get("tag") and set(r.get("overrides") or {}) != {"bc_weight"}
        ):
            continue
        weight = float(r.get("identity", {}).get("config", {}).get("bc_weight", DEFAULT_WEIGHT))
        found.setdefault(weight, set()).add(run_label(r))
    known = (DEFAULT_WEIGHT, *ALTERNATIVE_WEIGHTS)
    return {
        w: min(labels, key=lambda x: (x != VARIANT, x)) for w, labels in found.items() if w in known
    }


def _known(scores: dict, label: str | None) -> dict[str, float | None]:
    """A candidate's development-cell scores as far as they have run (None: not yet)."""
    ((task, seed),) = DEV_CELLS
    return {
        "expert": scores.get((task, "expert", label), {}).get(seed) if label else None,
        "medium": scores.get((task, "medium", label), {}).get(seed) if label else None,
        "base_medium": scores.get((task, "medium", BASE), {}).get(seed),
    }


def _development(known: dict[str, float | None]) -> dict | None:
    """A candidate's development-cell numbers and targets from its scores so far
    (:func:`_known`); None until both of its cells and PEBL SAC's medium cell have run."""
    expert, medium, base = known["expert"], known["medium"], known["base_medium"]
    if expert is None or medium is None or base is None:
        return None
    if not all(math.isfinite(x) for x in (expert, medium, base)):
        # a run whose return was not finite: it meets nothing and is never ranked
        return {
            "expert": expert,
            "medium": medium,
            "base_medium": base,
            "meets": False,
            "term": math.nan,
        }
    # medium / PEBL SAC's medium reads as a ratio only for a positive PEBL SAC score; at or
    # below 0 the term is 1 where the variant scores at least as well, 0 where it does not
    ratio = medium / base if base > 0 else (1.0 if medium >= base else 0.0)
    return {
        "expert": expert,
        "medium": medium,
        "base_medium": base,
        "meets": expert >= EXPERT_GOAL and medium - base >= -TOLERANCE * abs(base),
        "term": min(expert / EXPERT_GOAL, ratio),
    }


def select_weight(rows: Sequence[dict]) -> dict:
    """The pre-registered choice of the variant's weight on the development cells.

    ``status`` is ``pending`` (w = 0.4 or PEBL SAC's medium has not run there),
    ``alternatives needed`` (w = 0.4 missed a target; w = 0.1 and 1.0 have not both run),
    ``unranked`` (every weight, or PEBL SAC's medium run, has a non-finite score there), or
    ``chosen``. ``label`` is the run label the tables judge: the chosen one, else the
    default's. ``candidates``: each known weight's development numbers (``dev``, None until
    both of its cells have run) and its scores so far (``known``)."""
    scores, weights = _scores(rows), _weights(rows)
    candidates: list[dict[str, Any]] = [
        {"weight": w, "label": weights.get(w), "dev": None}
        for w in (DEFAULT_WEIGHT, *ALTERNATIVE_WEIGHTS)
    ]
    for c in candidates:
        c["known"] = _known(scores, c["label"])
        c["dev"] = _development(c["known"])
    default = candidates[0]
    out: dict[str, Any] = {
        "label": default["label"] or VARIANT,
        "weight": DEFAULT_WEIGHT,
        "candidates": candidates,
    }
    if default["dev"] is None:
        return {"status": "pending", **out}
    if default["dev"]["meets"]:
        return {"status": "chosen", "meets": True, "ranked": False, **out}
    if any(c["dev"] is None for c in candidates):
        return {"status": "alternatives needed", **out}
    ranked = [c for c in candidates if math.isfinite(c["dev"]["term"])]
    if not ranked:  # every weight has a non-finite score there: the rule cannot rank them
        return {"status": "unranked", **out}
    best = max(ranked, key=lambda c: (c["dev"]["term"], -c["weight"]))  # ties: smaller w
    return {
        "status": "chosen",
        "meets": best["dev"]["meets"],
        "ranked": True,
        **out,
        "label": best["label"],
        "weight": best["weight"],
    }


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


def criteria(rows: Sequence[dict]) -> dict[str, Any]:
    """The weight's ``selection`` (:func:`select_weight`) and, for the run label it names, the
    three tables (``development``, ``held_out``, ``all_seeds``), each a list of
    ``{task, kind, role, ...verdict}`` sorted by task, expert before medium."""
    scores = _scores(rows)
    selection = select_weight(rows)
    variant_label = selection["label"]
    tasks = sorted({task for task, _, label in scores if label == variant_label})
    out: dict[str, Any] = {
        "selection": selection,
        "development": [],
        "held_out": [],
        "all_seeds": [],
        "not_judged": [],  # medium: the variant ran, PEBL SAC has none of its seeds yet
    }
    for task in tasks:
        for kind, judge in (("expert", judge_expert), ("medium", judge_medium)):
            variant = scores.get((task, kind, variant_label), {})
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
            difference = format_interval(c["difference"], 1, signed=True)
            test = f"≥ {c['threshold']:.1f} (paired difference {difference})"
        lines.append(
            f"| {c['task']} | {c['kind']} | {','.join(map(str, c['seeds']))} | {c['role']} | "
            f"{format_interval(c['score'], 1)} | {base} | {test} | {_verdict(c)} |"
        )
    return lines


def _status(sel: dict) -> str:
    w = f"w = {sel['weight']:g} (`{sel['label']}`)"
    if sel["status"] == "pending":
        return (
            f"Not chosen yet: {w} or PEBL SAC's medium run has not finished on both "
            "development cells. The tables below judge w = 0.4 so far."
        )
    if sel["status"] == "alternatives needed":
        runs = " and ".join(f"w = {c['weight']:g}" for c in sel["candidates"] if c["dev"] is None)
        return (
            f"w = {DEFAULT_WEIGHT:g} missed a target on the development cells, so the rule runs "
            f"{runs} there next (`pebl experiment locomotion --profile small --tasks hopper "
            "--kinds medium,expert --algos pebl_sac_bc --seeds 0 --set bc_weight=W --tag wW`). "
            "The tables below judge w = 0.4 until then."
        )
    if sel["status"] == "unranked":
        return (
            "Not chosen: no weight has finite development scores (a run's return, or PEBL "
            "SAC's, was not finite), so the rule cannot rank them. The tables below judge "
            f"w = {DEFAULT_WEIGHT:g}."
        )
    how = (
        "the highest min(expert / 95, medium / PEBL SAC's medium) of the three"
        if sel["ranked"]
        else "it met both targets"
    )
    verdict = "" if sel["meets"] else " It does not meet both targets there either."
    return f"Chosen: {w}: {how}.{verdict} The tables below judge it."


def selection_markdown(sel: dict) -> list[str]:
    """The weight's selection on the development cells: each known weight's numbers."""
    lines = [
        "## The clone weight's selection (development cells)",
        "",
        "The rule, fixed on 2026-12-17 before any `pebl_sac_bc` run finished: w = 0.4 first;",
        "if it misses a target on the development cells, w = 0.1 and w = 1.0 run there and the",
        "w with the highest min(expert / 95, medium / PEBL SAC's medium) is chosen, ties to the",
        "smaller w. The chosen w then runs unchanged on every other cell.",
        "",
        "| w | run label | expert | medium | PEBL SAC medium | meets both | min(expert / 95, "
        "medium / PEBL SAC) |",
        "|---:|---|---:|---:|---:|:---:|---:|",
    ]
    for c in sel["candidates"]:
        d = c["dev"]
        label = f"`{c['label']}`" if c["label"] else "—"
        if d is None:
            known = c["known"]
            cells = [known["expert"], known["medium"]]
            if all(x is None for x in cells):  # also where no run has this weight's label
                lines.append(f"| {c['weight']:g} | {label} | — | — | — | not run | — |")
                continue
            shown = ["—" if x is None else f"{x:.1f}" for x in (*cells, known["base_medium"])]
            state = "partly run" if None in cells else "waits for PEBL SAC's medium run"
            lines.append(f"| {c['weight']:g} | {label} | {' | '.join(shown)} | {state} | — |")
            continue
        lines.append(
            f"| {c['weight']:g} | {label} | {d['expert']:.1f} | {d['medium']:.1f} | "
            f"{d['base_medium']:.1f} | {'yes' if d['meets'] else 'no'} | {d['term']:.3f} |"
        )
    return [*lines, "", _status(sel), ""]


def criteria_markdown(tables: dict[str, Any], steps: Sequence[int]) -> str:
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
    lines += selection_markdown(tables["selection"])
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
    the all-seeds table. Where no variant run (at any weight) exists, stale files are
    removed."""
    from pebl.io import atomic_path, write_json

    tables = criteria(rows)
    md, js = results / "criteria.md", results / "criteria.json"
    if not any(r["algo"] == VARIANT for r in rows):
        md.unlink(missing_ok=True)
        js.unlink(missing_ok=True)
        return 0
    steps = sorted({int(r["gradient_steps"]) for r in rows if r["algo"] in (VARIANT, BASE)})
    write_json(js, {"gradient_steps": steps, **tables})
    with atomic_path(md) as tmp:
        tmp.write_text(criteria_markdown(tables, steps))
    return len(tables["all_seeds"])


__all__ = ["criteria", "judge_expert", "judge_medium", "select_weight", "write_criteria"]
