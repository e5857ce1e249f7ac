"""A candidate variant's selection on the development cells, against a grid's runs
(``selection.md``; results/minatar/ablation-75k/README.md states the rule).

Candidates are the tagged runs of one folder (``<algo>-<tag>`` labels), judged against the
improved PEBL (``pebl_ddqn_support``) and the baselines of another folder (the grid) on the
development cells: every game at ``DEV_EPSILONS``, seeds ``DEV_SEEDS``, at the candidates'
step count. A candidate is *accepted* when, over all those cells,

1. its mean of return / best baseline return (best of BC, BCQ, DDQN, discrete CQL in the
   cell, same data set, seed and steps) is higher than the improved PEBL's, and
2. its over-estimation of the ensemble mean at s0 is <= 0 in every cell;

*rejected* when every cell has run and either fails, or as soon as one of its runs
over-estimates (criterion 2 can then no longer hold, whatever the other cells give: the
runs still missing are named as not needed); *pending* while a cell lacks the candidate, the
improved PEBL or a baseline (each missing run is named; a grid run on another data set than
the candidates' counts as missing). With several candidates, the *chosen* one
is the accepted candidate of the highest mean ratio, named once no candidate is pending (a
pending one might still rank above it); none is chosen while one is pending or where none is
accepted, and then the improved PEBL stays as it is. A baseline whose return is not finite is
left out of the best and named; where the best return is <= 0 no ratio exists and the
verdict is *undecided*.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pebl.errors import PeblError
from pebl.experiments.grid import run_label
from pebl.experiments.minatar_criteria import (
    BASELINES,
    DEV_EPSILONS,
    DEV_SEEDS,
    IMPROVED,
    overestimation,
)
from pebl.experiments.stats import steps_text

Key = tuple[str, float, str, int]  # game, epsilon, label, seed


def _checked(rows: Sequence[dict], where: str) -> list[dict]:
    """``rows`` as they are, once each has the fields the rule reads; else a one-line
    :class:`PeblError` naming the folder."""
    for r in rows:
        try:
            str(r["env"]), float(r["dataset"]["epsilon"]), int(r["seed"]), run_label(r)
            int(r["gradient_steps"]), float(r["return_mean"])
        except (KeyError, TypeError, ValueError, AttributeError):
            raise PeblError(
                f"selection: a result file under {where} lacks a field the rule reads (env, "
                "dataset.epsilon, seed, gradient_steps, return_mean) or has one of the wrong type"
            ) from None
    return list(rows)


def _index(rows: Sequence[dict], steps: int | None = None) -> dict[Key, dict]:
    out = {}
    for r in rows:
        if steps is not None and int(r["gradient_steps"]) != steps:
            continue
        game = str(r["env"]).partition(":")[2]
        out[(game, float(r["dataset"]["epsilon"]), run_label(r), int(r["seed"]))] = r
    return out


def _data(result: dict) -> tuple[Any, Any, Any]:
    """The data set a run trained on: its file name, size and data seed."""
    d = result["dataset"]
    return d.get("name"), d.get("size"), d.get("seed")


def _score(result: dict, best: float, over: float) -> dict[str, float]:
    ret = float(result["return_mean"])
    ratio = ret / best if best > 0 else float("nan")
    return {"return": ret, "ratio": ratio, "overestimation": over}


def select(
    candidates: Sequence[dict],
    grid: Sequence[dict],
    games: Sequence[str],
    sources: tuple[str, str] = ("the candidates' folder", "the grid's folder"),
) -> dict:
    """The rule's verdict for each candidate label: ``{"steps", "cells", "candidates"}``;
    ``cells``: one entry per development cell and seed with the best baseline and each
    learner's return, ratio and over-estimation; ``candidates``: label -> verdict.

    Only tagged runs of ``candidates`` are candidates. A grid run counts where it trained on
    the candidates' data set (file name, size, data seed) at their step count; a baseline
    whose return is not finite is left out and named. Where the best baseline's return is
    <= 0 the ratio is undefined and the verdict *undecided* (MinAtar's returns are >= 0, so
    only where every baseline scored 0)."""
    candidates = [r for r in _checked(candidates, sources[0]) if r.get("tag")]
    grid = _checked(grid, sources[1])
    if not candidates:
        raise PeblError(
            f"selection: no tagged candidate runs (labels <algo>-<tag>) under {sources[0]}"
        )
    steps_seen = {int(r["gradient_steps"]) for r in candidates}
    if len(steps_seen) != 1:
        raise PeblError(
            "selection: the candidates must share one step count, got "
            + ", ".join(map(str, sorted(steps_seen)))
        )
    steps = steps_seen.pop()
    ours, theirs = _index(candidates), _index(grid, steps)
    labels = sorted({label for _, _, label, _ in ours})
    cells: list[dict[str, Any]] = []
    missing: dict[str, list[str]] = {label: [] for label in labels}
    for game in games:
        for eps in DEV_EPSILONS:
            for seed in DEV_SEEDS:
                cells.append(_cell(game, eps, seed, labels, ours, theirs, missing))
    verdicts = {label: _verdict(label, cells, missing[label]) for label in labels}
    return {"steps": steps, "cells": cells, "candidates": verdicts, "chosen": chosen(verdicts)}


def chosen(verdicts: dict[str, dict]) -> str | None:
    """The accepted candidate of the highest mean ratio (the first label on a tie), once no
    candidate is pending; else None."""
    if any(v["verdict"] == "pending" for v in verdicts.values()):
        return None
    accepted = [label for label, v in verdicts.items() if v["verdict"] == "accepted"]
    return max(accepted, key=lambda label: verdicts[label]["mean_ratio"], default=None)


def _cell(
    game: str,
    eps: float,
    seed: int,
    labels: list[str],
    ours: dict[Key, dict],
    theirs: dict[Key, dict],
    missing: dict[str, list[str]],
) -> dict[str, Any]:
    """One development cell's entry; appends what it lacks to each label's ``missing``."""
    where = f"{game} ε = {eps:g} seed {seed}"
    data = {_data(r) for label in labels if (r := ours.get((game, eps, label, seed)))}
    lacking, not_finite = [], []

    def usable(label: str) -> dict | None:
        run = theirs.get((game, eps, label, seed))
        if run is None or (data and _data(run) not in data):
            lacking.append(label)  # not run, or on another data set than the candidates'
            return None
        if label in BASELINES and not math.isfinite(float(run["return_mean"])):
            not_finite.append(label)  # left out of the best, named
            return None
        return run

    present = {b: run for b in BASELINES if (run := usable(b)) is not None}
    improved = usable(IMPROVED)
    entry: dict[str, Any] = {"game": game, "epsilon": eps, "seed": seed}
    if present:
        best = max(present, key=lambda b: float(present[b]["return_mean"]))
        entry["best_baseline"] = best
        entry["best_return"] = float(present[best]["return_mean"])
    entry["lacking"], entry["not_finite"] = lacking, not_finite
    entry["scores"], entry["overestimation"] = {}, {}
    for label in [IMPROVED, *labels]:
        run = improved if label == IMPROVED else ours.get((game, eps, label, seed))
        if run is None:
            if label != IMPROVED:
                missing[label].append(f"{label} at {where}")
            continue
        over = entry["overestimation"][label] = overestimation(run)  # needs no baseline
        if "best_return" in entry:
            entry["scores"][label] = _score(run, entry["best_return"], over)
    for label in labels:
        missing[label] += [f"{b} at {where}" for b in entry["lacking"]]
    return entry


def _over_estimates(label: str, cells: list[dict]) -> list[str]:
    """Criterion 2's failures among the cells where ``label`` has run."""
    failed = []
    for c in cells:
        over = c.get("overestimation", {}).get(label)
        if over is not None and not over <= 0.0:  # NaN: no estimate, which fails too
            where = f"{c['game']} ε = {c['epsilon']:g}"
            failed.append(
                f"over-estimation {over:+.2f} > 0 at {where}"
                if math.isfinite(over)
                else f"no over-estimation at {where}"
            )
    return failed


def _verdict(label: str, cells: list[dict], missing: list[str]) -> dict[str, Any]:
    if missing:
        failed = _over_estimates(label, cells)
        if failed:  # criterion 2 cannot hold any more: decided without the missing runs
            return {"verdict": "rejected", "reasons": failed, "not_needed": missing}
        return {"verdict": "pending", "missing": missing}
    undefined = [c for c in cells if not c["best_return"] > 0]
    if undefined:
        where = "; ".join(f"{c['game']} ε = {c['epsilon']:g}" for c in undefined)
        return {
            "verdict": "undecided",
            "reasons": [f"the best baseline's return is <= 0 at {where}: no ratio"],
        }
    ours = [c["scores"][label] for c in cells]
    base = [c["scores"][IMPROVED] for c in cells]
    ratio = sum(s["ratio"] for s in ours) / len(ours)
    improved_ratio = sum(s["ratio"] for s in base) / len(base)
    higher = ratio > improved_ratio  # False for a NaN (a return that is not finite)
    failed = _over_estimates(label, cells)
    reasons = []
    if not higher:
        reasons.append(f"mean ratio {ratio:.3f} is not above {IMPROVED}'s {improved_ratio:.3f}")
    reasons += failed
    return {
        "verdict": "accepted" if higher and not failed else "rejected",
        "mean_ratio": ratio,
        "improved_mean_ratio": improved_ratio,
        "reasons": reasons,
    }


def selection_markdown(result: dict, against: Path) -> str:
    labels = list(result["candidates"])
    lines = [
        f"# Candidates against {IMPROVED} on the development cells, "
        f"{steps_text([result['steps']])} gradient steps",
        "",
        "Written by `pebl plot minatar --against "
        f"{against}` (`src/pebl/experiments/minatar_selection.py`, which states the rule).",
        "Each learner's return, its ratio to the cell's best baseline (best of "
        f"{', '.join(BASELINES)}; same data set, seed and steps, from `{against}`) and its",
        "over-estimation of the ensemble mean at s₀.",
        "",
        "| game | ε | seed | best baseline | " + " | ".join([IMPROVED, *labels]) + " |",
        "|---|---:|---:|---|" + "---:|" * (1 + len(labels)),
    ]
    for c in result["cells"]:
        best = f"{c['best_baseline']} {c['best_return']:.2f}" if "best_baseline" in c else "—"
        if c["lacking"]:
            best += f" (no {', '.join(c['lacking'])})"
        if c["not_finite"]:
            best += f" (left out, return not finite: {', '.join(c['not_finite'])})"
        row = [c["game"], f"{c['epsilon']:g}", str(c["seed"]), best]
        for label in [IMPROVED, *labels]:
            s = c["scores"].get(label)
            row.append(
                "—"
                if s is None
                else f"{s['return']:.2f} (×{s['ratio']:.2f}, {s['overestimation']:+.2f})"
            )
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "## Verdicts", ""]
    for label, v in result["candidates"].items():
        if v["verdict"] == "pending":
            lines.append(f"- `{label}`: **pending**; not yet run: {'; '.join(v['missing'])}.")
            continue
        if v["verdict"] == "undecided":
            lines.append(f"- `{label}`: **undecided**: {'; '.join(v['reasons'])}.")
            continue
        if "not_needed" in v:
            lines.append(
                f"- `{label}`: **{v['verdict']}** before its other cells ran: "
                f"{'; '.join(v['reasons'])}, so criterion 2 cannot hold; not needed: "
                f"{'; '.join(v['not_needed'])}."
            )
            continue
        text = (
            f"- `{label}`: **{v['verdict']}**: mean ratio {v['mean_ratio']:.3f} against "
            f"{IMPROVED}'s {v['improved_mean_ratio']:.3f}"
        )
        lines.append(text + (f"; {'; '.join(v['reasons'])}." if v["reasons"] else "."))
    pending = any(v["verdict"] == "pending" for v in result["candidates"].values())
    lines.append("")
    if result.get("chosen"):
        lines.append(
            f"**Chosen: `{result['chosen']}`** (the accepted candidate of the highest mean ratio)."
        )
    elif pending:
        lines.append("**None chosen yet**: a candidate is pending.")
    else:
        lines.append(f"**None chosen**: no candidate is accepted; `{IMPROVED}` stays.")
    return "\n".join(lines) + "\n"


def write_selection(
    candidates: Sequence[dict],
    grid: Sequence[dict],
    games: Sequence[str],
    results: Path,
    against: Path,
) -> dict[str, str]:
    """``selection.json`` and ``selection.md`` in ``results``; returns label -> verdict."""
    from pebl.io import atomic_path, write_json

    result = select(candidates, grid, games, (str(results), str(against)))
    write_json(results / "selection.json", result)
    with atomic_path(results / "selection.md") as tmp:
        tmp.write_text(selection_markdown(result, against))
    return {label: v["verdict"] for label, v in result["candidates"].items()}
