"""The improved PEBL's acceptance test on a MinAtar grid, cell by cell (``criteria.md``).

What must hold, per game and epsilon, mean over seeds (the MinAtar issue's item 3):

* over-estimation of the ensemble mean at s0 <= 0;
* return >= best of the baselines (BC, BCQ, DDQN, discrete CQL) - 5 % of that best's size.

Every comparison uses the seeds that every compared learner has at that cell (``judge_cell``
says which), so no two means of a verdict are over different seeds. Intervals are the
percentile bootstrap over seeds of ``stats.bootstrap_ci`` (with two seeds: the two seeds'
values). A verdict is *unsettled* when one seed ran, or when the interval of the paired
difference to the best baseline (the learners of a cell and seed share a data set) reaches
across the -5 % line, or the over-estimation's interval across 0; such cells are listed, and
where two or more seeds ran, one more seed of their learners is named as due
(:func:`further_seeds`).

The variant was chosen on development cells (``DEV_EPSILONS`` at ``DEV_SEEDS``); the table is
written three times: development cells only, the cells it was not chosen on (every other
epsilon at every seed, and the development epsilons at the other seeds), and all seeds at
every epsilon (the test as stated). Seeds of the improved learner a verdict leaves out (a
baseline lacks them) are named with it; cells where it ran but no baseline has yet are listed
as not judged; a baseline whose return is not finite is left out and named.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from pebl.experiments.grid import run_label
from pebl.experiments.stats import bootstrap_ci, format_interval, steps_text

IMPROVED = "pebl_ddqn_support"
THESIS_PEBL = "pebl_ddqn"
BASELINES = ("bc", "bcq", "ddqn", "cql_discrete")
DEV_EPSILONS = (0.2, 0.8)
DEV_SEEDS = (0,)
TOLERANCE = 0.05  # of the best baseline's |return|


def _by_label(rows: Iterable[dict]) -> dict[tuple[str, float, str], dict[int, dict]]:
    out: dict[tuple[str, float, str], dict[int, dict]] = {}
    for r in rows:
        key = (r["env"].partition(":")[2], float(r["dataset"]["epsilon"]), run_label(r))
        out.setdefault(key, {})[int(r["seed"])] = r
    return out


def overestimation(result: dict) -> float:
    """A result's over-estimation of the ensemble mean at s0 (NaN where none is recorded)."""
    over = result.get("overestimation") or {}
    value = over.get("mean")
    return float("nan") if value is None else float(value)


def judge_cell(
    runs: dict[str, dict[int, dict]],
    seeds: Iterable[int],
    improved: str = IMPROVED,
    baselines: Sequence[str] = BASELINES,
    tolerance: float = TOLERANCE,
) -> dict[str, Any] | None:
    """One cell's verdict, or None when no seed of ``seeds`` has the improved learner and a
    baseline. ``runs``: label -> seed -> result dict. Every mean is over the same seeds: the
    baselines compared are those of the seed (among ``seeds`` the improved learner ran) with
    the most baselines, lowest seed first; the seeds used are those where all of them ran."""
    candidates = sorted(set(seeds) & set(runs.get(improved, {})))

    def finite(label: str, seed: int) -> bool:
        return math.isfinite(float(runs[label][seed]["return_mean"]))

    coverage = {
        s: {b for b in baselines if s in runs.get(b, {}) and finite(b, s)} for s in candidates
    }
    if not coverage or not max(map(len, coverage.values())):
        return None
    widest = max(candidates, key=lambda s: (len(coverage[s]), -s))
    present = [b for b in baselines if b in coverage[widest]]
    seeds_used = [s for s in candidates if coverage[s] >= coverage[widest]]

    def returns(label: str) -> list[float]:
        return [float(runs[label][s]["return_mean"]) for s in seeds_used]

    base = {b: bootstrap_ci(returns(b)) for b in present}
    best = max(present, key=lambda b: base[b][0])
    best_mean, best_low, best_high = base[best]
    ret, low, high = bootstrap_ci(returns(improved))
    over = bootstrap_ci([overestimation(runs[improved][s]) for s in seeds_used])
    not_finite = sorted(
        {b for b in baselines for s in seeds_used if s in runs.get(b, {}) and not finite(b, s)}
    )
    margin = tolerance * abs(best_mean)
    # paired over seeds (every learner of a cell and seed trains on the same data set)
    diff = bootstrap_ci([a - b for a, b in zip(returns(improved), returns(best), strict=True)])
    one_seed = len(seeds_used) == 1
    entry: dict[str, Any] = {
        "seeds": seeds_used,
        # seeds the improved learner ran among those asked for, left out: a baseline lacks them
        "seeds_left_out": [s for s in candidates if s not in seeds_used],
        "baselines": sorted(present),
        "missing_baselines": sorted(set(baselines) - set(present)),
        "not_finite_baselines": not_finite,
        "return": [ret, low, high],
        "best_baseline": best,
        "best_return": [best_mean, best_low, best_high],
        "threshold": best_mean - margin,
        "gap": ret - best_mean,
        "gap_ci95": [diff[1], diff[2]],
        "relative_gap": (ret - best_mean) / abs(best_mean) if best_mean else None,
        "return_holds": ret >= best_mean - margin,  # False for a NaN return
        "overestimation": list(over),
        "overestimation_holds": over[0] <= 0.0,  # False for a missing (NaN) estimate
        # not settled by the seeds run: one seed, or an interval across the criterion's line
        "return_unsettled": one_seed or not math.isfinite(diff[0]) or diff[1] <= -margin <= diff[2],
        "overestimation_unsettled": one_seed or not over[1] > 0.0 and not over[2] < 0.0,
        "baseline_returns": {b: base[b][0] for b in present},
    }
    thesis = runs.get(THESIS_PEBL, {})
    if all(s in thesis for s in seeds_used):
        entry["thesis_pebl_return"] = sum(
            float(thesis[s]["return_mean"]) for s in seeds_used
        ) / len(seeds_used)
        entry["thesis_pebl_overestimation"] = sum(
            overestimation(thesis[s]) for s in seeds_used
        ) / len(seeds_used)
    return entry


def role_of(seeds: Iterable[int], dev_epsilon: bool) -> str:
    """``development`` (a development epsilon at development seeds only), ``held out`` (no
    development seed of a development epsilon) or ``mixed``."""
    used, dev = set(seeds), set(DEV_SEEDS)
    if not dev_epsilon or not used & dev:
        return "held out"
    return "development" if used <= dev else "mixed"


def criteria(rows: Sequence[dict]) -> dict[str, list[dict]]:
    """The three tables: ``development``, ``held_out``, ``all_seeds``; each a list of cells
    ``{game, epsilon, role, ...judge_cell}``, sorted by game and epsilon; ``not_judged``
    (the improved learner ran, no baseline on its seeds) and ``further_seeds``
    (:func:`further_seeds`)."""
    by = _by_label(rows)
    cells = sorted({(g, e) for g, e, _ in by})
    out: dict[str, list[dict]] = {
        "development": [],
        "held_out": [],
        "all_seeds": [],
        "not_judged": [],  # the improved learner ran, no baseline has those seeds yet
    }
    for game, eps in cells:
        runs = {label: seeds for (g, e, label), seeds in by.items() if (g, e) == (game, eps)}
        all_seeds = set().union(*runs.values())
        dev = eps in DEV_EPSILONS
        splits = {
            "development": set(DEV_SEEDS) if dev else set(),
            "held_out": all_seeds - set(DEV_SEEDS) if dev else all_seeds,
            "all_seeds": all_seeds,
        }
        verdicts = {
            table: judge_cell(runs, seeds) if seeds else None for table, seeds in splits.items()
        }
        for table, verdict in verdicts.items():
            if verdict is not None:
                role = role_of(verdict["seeds"], dev)
                out[table].append({"game": game, "epsilon": eps, "role": role, **verdict})
        if IMPROVED in runs and verdicts["all_seeds"] is None:
            out["not_judged"].append(
                {"game": game, "epsilon": eps, "seeds": sorted(runs[IMPROVED])}
            )
    out["further_seeds"] = further_seeds(out["all_seeds"], by)
    return out


def further_seeds(
    cells: Iterable[dict], by: dict[tuple[str, float, str], dict[int, dict]]
) -> list[dict]:
    """The runs the seed rule asks for next: where two or more seeds leave a verdict
    unsettled (an interval across its line), the next seed of the cell, for each learner the
    verdict compares (the improved learner, its baselines, and the thesis's PEBL DDQN where it
    ran on all of them) that lacks it. The next seed is the lowest the improved learner ran
    that a compared baseline lacks (so the cell's means can use it), else the one after the
    highest used. ``by``: (game, epsilon, label) -> seed -> result. A verdict on a value that
    is not finite (a missing estimate) is not made settled by more seeds and asks for none;
    one seed only is not listed either: the protocol's second seed is due anyway."""
    due = []
    for c in cells:
        unsettled = c["return_unsettled"] or c["overestimation_unsettled"]
        values = [*c["return"], *c["best_return"], *c["overestimation"], *c["gap_ci95"]]
        if len(c["seeds"]) < 2 or not unsettled or not all(map(math.isfinite, values)):
            continue
        learners = [IMPROVED, *c["baselines"]]
        if "thesis_pebl_return" in c:
            learners.append(THESIS_PEBL)
        seed = min(c["seeds_left_out"], default=max(c["seeds"]) + 1)
        lacking = [
            label for label in learners if seed not in by.get((c["game"], c["epsilon"], label), {})
        ]
        if lacking:
            due.append(
                {"game": c["game"], "epsilon": c["epsilon"], "seed": seed, "learners": lacking}
            )
    return due


def _table(cells: list[dict]) -> list[str]:
    lines = [
        "| game | ε | seeds | role | improved PEBL | best baseline | gap | return ≥ best − 5 % | "
        "over-est. | over-est. ≤ 0 | thesis PEBL (over-est.) |",
        "|---|---:|---|---|---:|---|---:|:---:|---:|:---:|---:|",
    ]
    for c in cells:
        rel = c["relative_gap"]
        rel_text = "" if rel is None or not math.isfinite(rel) else f" ({100 * rel:+.0f} %)"
        thesis = "—"
        if "thesis_pebl_return" in c:
            thesis = f"{c['thesis_pebl_return']:.2f}"
            if math.isfinite(c["thesis_pebl_overestimation"]):
                thesis += f" ({c['thesis_pebl_overestimation']:+.2f})"
        absent = c["missing_baselines"] + c.get("not_finite_baselines", [])
        missing = f"; no {', '.join(sorted(set(absent)))}" if absent else ""
        seeds = ",".join(map(str, c["seeds"]))
        if c.get("seeds_left_out"):
            seeds += f" (not {','.join(map(str, c['seeds_left_out']))})"
        gap = format_interval([c["gap"], *c["gap_ci95"]], signed=True)  # the paired difference
        lines.append(
            f"| {c['game']} | {c['epsilon']:g} | {seeds} | {c['role']} | "
            f"{format_interval(c['return'])} | {c['best_baseline']} "
            f"{format_interval(c['best_return'])}"
            f"{missing} | {gap}{rel_text} | {'yes' if c['return_holds'] else '**no**'}"
            f"{' (unsettled)' if c['return_unsettled'] else ''} | "
            f"{format_interval(c['overestimation'], signed=True)} | "
            f"{'yes' if c['overestimation_holds'] else '**no**'}"
            f"{' (unsettled)' if c['overestimation_unsettled'] else ''} "
            f"| {thesis} |"
        )
    return lines


def _tally(cells: list[dict]) -> str:
    n = len(cells)
    ret = sum(c["return_holds"] for c in cells)
    over = sum(c["overestimation_holds"] for c in cells)
    return f"{n} cells: return holds on {ret}, over-estimation ≤ 0 on {over}."


def criteria_markdown(tables: dict[str, list[dict]], steps: Sequence[int]) -> str:
    lines = [
        f"# The improved PEBL ({IMPROVED}) against item 3's test, "
        f"{steps_text(steps)} gradient steps",
        "",
        "Written by `pebl plot minatar` (`src/pebl/experiments/minatar_criteria.py`). Per cell,",
        "mean over the seeds every compared learner has there: the improved PEBL's return",
        f"against the best of {', '.join(BASELINES)} minus {TOLERANCE:.0%} of its size, and the",
        "over-estimation of its ensemble mean at s₀ (estimate − discounted return) against 0.",
        "Intervals: bootstrap over seeds (two seeds: their two values). *(unsettled)*: one seed",
        "only, or the interval of the paired (same data set) difference to the best baseline",
        "reaches across the −5 % line, or the over-estimation's interval across 0: the seeds",
        "run do not settle the verdict (a further seed is due). The gap is the improved PEBL's",
        "return minus the best baseline's, with the interval of the paired difference. *(not",
        "N)*: seeds of the improved PEBL left out because a baseline has not run them yet.",
        "The thesis's PEBL DDQN is shown where it ran on all the seeds used.",
        "",
    ]
    headings = {
        "development": (
            "Development cells (the variant was chosen here)",
            f"ε ∈ {{{', '.join(f'{e:g}' for e in DEV_EPSILONS)}}}, seed "
            f"{', '.join(map(str, DEV_SEEDS))}.",
        ),
        "held_out": (
            "Cells the variant was not chosen on",
            "Every other ε at every seed, and the development ε at the other seeds.",
        ),
        "all_seeds": ("Every seed at every ε (the test as stated)", ""),
    }
    for key, (title, text) in headings.items():
        cells = tables[key]
        lines += [f"## {title}", ""]
        if text:
            lines += [text, ""]
        if not cells:
            lines += ["No cell has the improved PEBL and a baseline on these seeds yet.", ""]
            continue
        lines += _table(cells) + ["", _tally(cells), ""]
    unsettled = [
        f"{c['game']} ε = {c['epsilon']:g} ("
        + " and ".join(
            what
            for what, flag in (
                (f"return against {c['best_baseline']}", c["return_unsettled"]),
                ("over-estimation against 0", c["overestimation_unsettled"]),
            )
            if flag
        )
        + (", one seed)" if len(c["seeds"]) == 1 else ")")
        for c in tables["all_seeds"]
        if c["return_unsettled"] or c["overestimation_unsettled"]
    ]
    if unsettled:
        lines += ["## Comparisons the seeds run do not settle", "", "; ".join(unsettled) + ".", ""]
    if tables.get("further_seeds"):
        lines += [
            "## Further seeds due",
            "",
            "Where two or more seeds leave a verdict unsettled, one more seed of every learner "
            "the verdict compares (`pebl experiment minatar --profile ... --games G --epsilons E "
            "--seeds S --algos ...`):",
            "",
        ]
        lines += [
            f"- {d['game']} ε = {d['epsilon']:g}: seed {d['seed']} of {', '.join(d['learners'])}"
            for d in tables["further_seeds"]
        ]
        lines.append("")
    if tables.get("not_judged"):
        waiting = "; ".join(
            f"{c['game']} ε = {c['epsilon']:g} (seeds {','.join(map(str, c['seeds']))})"
            for c in tables["not_judged"]
        )
        lines += ["## Not judged yet (no baseline on these seeds)", "", waiting + ".", ""]
    return "\n".join(lines)


def write_criteria(rows: Sequence[dict], results: Path) -> bool:
    """``criteria.json`` and ``criteria.md`` beside the summary when the improved PEBL and a
    baseline share a cell and seed; False (nothing written) otherwise."""
    from pebl.io import atomic_path, write_json

    tables = criteria(rows)
    if not tables["all_seeds"]:
        for stale in ("criteria.json", "criteria.md"):  # from runs since removed
            (results / stale).unlink(missing_ok=True)
        return False
    steps = sorted({int(r["gradient_steps"]) for r in rows})
    write_json(results / "criteria.json", tables)
    with atomic_path(results / "criteria.md") as tmp:
        tmp.write_text(criteria_markdown(tables, steps))
    return True
