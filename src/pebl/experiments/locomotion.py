"""Thesis Table 7.2 on MuJoCo locomotion: PEBL SAC, SAC, BC, BCQ and CQL on pebl's own
D4RL-style data sets (halfcheetah / hopper / walker2d x medium / expert, and random /
medium-replay with ``--kinds``).

Each (task, kind) has one data set, regenerated with D4RL's recipe from the SAC run committed
under ``results/locomotion/experts/<task>/`` (data seed 0, ``pebl.collect.locomotion``); each
(task, kind, algorithm, seed) run trains on it and writes one result JSON
(docs/results-layout.md) with the final-step normalised score and the over-estimation at s0
to ``results/locomotion/<profile>/runs/``. Rerunning skips finished runs and resumes killed
ones; every backend of ``pebl.experiments.backends`` runs it. ``pebl plot locomotion``
aggregates them into a table beside the thesis's Table 7.2 and the public anchors, and a
learning-curve figure (one line per algorithm, the band spanning its seeds).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

from pebl.errors import PeblError
from pebl.experiments.grid import TAG_PATTERN, Grid, name_list, run_label, speed_label
from pebl.experiments.locomotion_criteria import task_and_kind, write_criteria
from pebl.experiments.locomotion_experts import write_expert_curves
from pebl.experiments.stats import bootstrap_ci, figure_legend, seed_band, steps_axis

TASKS = ("halfcheetah", "hopper", "walker2d")
KINDS = ("random", "medium", "medium-replay", "expert")
ALGOS = ("pebl_sac", "sac", "bc_gaussian", "bcq_vae", "cql")
# Named variants a grid may add with --algos (tabled and plotted when their results exist).
VARIANTS = ("pebl_sac_bc",)
NAMES = {
    "pebl_sac": "PEBL SAC",
    "sac": "SAC",
    "bc_gaussian": "BC",
    "bcq_vae": "BCQ",
    "cql": "CQL",
    "pebl_sac_bc": "PEBL SAC+BC",
}

# Thesis Table 7.2 (normalised, D4RL -v0/-v2 files; SAC / BC / BCQ from the D4RL paper, CQL
# from its paper, PEBL SAC the thesis's own), per kind: (halfcheetah, hopper, walker2d).
THESIS: dict[str, dict[str, tuple[float | None, ...]]] = {
    "sac": {
        "random": (30.5, 11.3, 4.1),
        "medium": (-4.3, 0.8, 0.9),
        "medium-replay": (1.9, 3.5, 1.9),
        "expert": (-1.9, 0.7, -0.3),
    },
    "bc_gaussian": {
        "random": (2.1, 1.6, 9.8),
        "medium": (36.1, 29.0, 6.6),
        "medium-replay": (38.4, 11.8, 11.3),
        "expert": (107.0, 109.0, 125.7),
    },
    "bcq_vae": {
        "random": (2.2, 10.6, 4.9),
        "medium": (40.7, 54.5, 53.1),
        "medium-replay": (38.2, 33.1, 15.0),
        "expert": (None, None, None),
    },
    "cql": {
        "random": (35.4, 10.8, 7.0),
        "medium": (44.4, 86.6, 74.5),
        "medium-replay": (46.2, 48.6, 32.6),
        "expert": (104.0, 109.9, 121.6),
    },
    "pebl_sac": {
        "random": (35.7, 9.5, 3.6),
        "medium": (61.5, 53.2, 55.9),
        "medium-replay": (57.5, 37.8, 26.3),
        "expert": (3.6, 2.5, 3.9),
    },
}
# Public anchors on D4RL -v2 (normalised): EDAC (An et al. 2021, its paper) and PBRL (Bai et
# al. 2022, its Table 1); docs/data.md.
ANCHORS: dict[str, dict[str, tuple[float, ...]]] = {
    "EDAC": {
        "random": (28.4, 25.3, 16.6),
        "medium": (65.9, 101.6, 92.5),
        "medium-replay": (61.3, 101.0, 87.1),
        "expert": (106.8, 110.1, 115.1),
    },
    "PBRL": {"medium": (57.9, 75.3, 89.6), "expert": (92.4, 110.5, 108.3)},
}


@dataclass(frozen=True)
class Profile:
    steps: int
    seeds: tuple[int, ...]
    episodes: int
    eval_every: int
    eval_episodes_during: int
    kinds: tuple[str, ...] = ("medium", "expert")
    dataset_size: int = 1_000_000
    overrides: tuple[tuple[str, str], ...] = ()  # applied to every algorithm with the field
    checkpoint_every: int = 1_000  # a killed run loses at most this many steps


PROFILES = {
    # The thesis protocol: D4RL's four kinds, 1M gradient steps, 100 final episodes.
    "thesis": Profile(1_000_000, (0, 1, 2), 100, 50_000, 10, KINDS),
    # What this 2-core machine runs: see results/locomotion/README.md. PEBL SAC gathers its
    # critics' priors at the data's (s, a) from a table built once (the same function, ~10 %
    # fewer FLOP an update: it pays for its build within a 50k-step run; benchmarks/README.md).
    "small": Profile(50_000, (0, 1), 10, 10_000, 5, overrides=(("cache_data_priors", "true"),)),
    # For tests and smoke runs only.
    "tiny": Profile(
        40,
        (0,),
        1,
        20,
        1,
        ("expert",),
        2_000,
        (("heads", "3"), ("hidden", "16,16"), ("actor_hidden", "16,16")),
        checkpoint_every=20,
    ),
}


def run_name(task: str, kind: str, label: str, seed: int) -> str:
    return f"{task}-{kind}_{label}_seed{seed}"


def display_name(label: str) -> str:
    """A run label for tables and legends: ``PEBL SAC+BC`` or ``PEBL SAC+BC [w0.1]``."""
    algo, _, tag = label.partition("-")
    return NAMES.get(algo, algo) + (f" [{tag}]" if tag else "")


def _label_order(label: str) -> tuple[int, str]:
    """Table 7.2's algorithms first, then the variants, each before its tagged ablations."""
    algo, _, tag = label.partition("-")
    known = ALGOS + VARIANTS
    return (known.index(algo) if algo in known else len(known), tag)


def thesis_score(label: str, task: str, kind: str) -> float | None:
    """Thesis Table 7.2's score of a run label; None where it has none (an ablation's
    ``<algo>-<tag>`` label, a variant, a missing cell)."""
    scores = THESIS.get(label, {}).get(kind)
    return None if scores is None else scores[TASKS.index(task)]


class LocomotionGrid(Grid[tuple[str, str], Profile]):
    """Cells (task, kind), task-major; one data set per cell (data seed 0), every seed trains
    on it."""

    name = "locomotion"
    algo_kind = "continuous"
    algos = ALGOS
    known_algos = ALGOS + VARIANTS
    # --set / --tag: the clone weight's alternatives of the selection rule (locomotion_criteria)
    ablations = True
    profiles = PROFILES

    def add_axes(self, p: argparse.ArgumentParser) -> None:
        p.add_argument("--tasks", type=name_list, default=TASKS, help="comma-separated")
        p.add_argument(
            "--kinds",
            type=name_list,
            default=None,
            help="comma-separated data-set kinds (default: the profile's)",
        )
        p.add_argument(
            "--policy-root",
            default="results/locomotion/experts",
            help="the SAC runs the data sets come from: <root>/<task>/",
        )

    def cells(self, args: argparse.Namespace, profile: Profile) -> list[tuple[str, str]]:
        kinds = args.kinds or profile.kinds
        for task in args.tasks:
            if task not in TASKS:
                raise PeblError(f"unknown task {task!r}; choose from {', '.join(TASKS)}")
        for kind in kinds:
            if kind not in KINDS:
                raise PeblError(f"unknown data-set kind {kind!r}; choose from {', '.join(KINDS)}")
        return [(task, kind) for task in args.tasks for kind in kinds]

    def dataset(
        self, args: argparse.Namespace, profile: Profile, cell: tuple[str, str], seed: int
    ) -> tuple[Path, Callable[[], object]]:
        from pebl.collect.datasets import make_locomotion_dataset

        task, kind = cell
        path = Path(args.data_dir) / f"{task}-{kind}_seed0_n{profile.dataset_size}.hdf5"
        build = partial(
            make_locomotion_dataset,
            f"{task}-{kind}",
            profile.dataset_size,
            0,
            Path(args.policy_root) / task,
            path,
            progress=not args.no_progress,
        )
        return path, build

    def run_name(self, cell: tuple[str, str], label: str, seed: int) -> str:
        return run_name(cell[0], cell[1], label, seed)

    def run_dirs(self, cell: tuple[str, str]) -> tuple[str, ...]:
        return (f"{cell[0]}-{cell[1]}",)

    def env(self, cell: tuple[str, str]) -> str | None:
        return f"mujoco:{cell[0]}"

    def extra(self, cell: tuple[str, str], run_dir: Path) -> dict[str, Any]:
        return {"kind": cell[1]}

    def aggregate(self, results: Path) -> dict[str, Any]:
        return aggregate(results)


GRID = LocomotionGrid()


# --------------------------------------------------------------------------- aggregation
def aggregate(results: Path) -> dict:
    """``summary.json``, ``summary.md`` (beside Table 7.2 and the anchors), ``curves.png``;
    where PEBL SAC or ``pebl_sac_bc`` ran, ``pessimism.png`` and ``pessimism.md``; where
    ``pebl_sac_bc`` ran, its expert-data test ``criteria.md`` / ``criteria.json``
    (``locomotion_criteria``); and the learning curves of the SAC experts in
    ``<results>/../experts/`` as ``experts/curves.png`` (``locomotion_experts``)."""
    from pebl.io import atomic_path, write_json

    rows = [json.loads(p.read_text()) for p in sorted((results / "runs").glob("*.json"))]
    if not rows:
        raise PeblError(f"no result files under {results / 'runs'}")
    cells: dict[tuple[str, str, str], list[dict]] = {}
    for r in rows:
        task, kind = task_and_kind(r)
        cells.setdefault((task, kind, run_label(r)), []).append(r)
    summary = []
    for (task, kind, label), runs in sorted(cells.items()):
        score = bootstrap_ci([r["normalized_score"] for r in runs])
        over = [r["overestimation"]["mean"] for r in runs if r.get("overestimation")]
        summary.append(
            {
                "task": task,
                "kind": kind,
                "algo": label,  # the run label: the algorithm, or <algo>-<tag>
                "seeds": sorted(r["seed"] for r in runs),
                "gradient_steps": sorted({r["gradient_steps"] for r in runs}),
                "episodes": sorted({r["episodes"] for r in runs}),
                "normalized_score_mean": score[0],
                "normalized_score_ci95": [score[1], score[2]],
                "overestimation_mean": sum(over) / len(over) if over else None,
                "speed_options": sorted({speed_label(r) for r in runs}),
                "thesis": thesis_score(label, task, kind),
            }
        )
    write_json(results / "summary.json", summary)
    with atomic_path(results / "summary.md") as tmp:
        tmp.write_text(summary_table(summary))
    _curves(rows, results)
    _pessimism(
        results,
        {task_and_kind(r): (r["dataset"].get("name"), r["config"].get("gamma")) for r in rows},
    )
    judged = write_criteria(rows, results)
    # the experts behind the data sets, beside them (``results/locomotion/experts/``)
    drawn = write_expert_curves(results.parent / "experts")
    return {"cells": len(summary), "runs": len(rows), "criteria": judged, "experts": bool(drawn)}


def summary_table(summary: list[dict]) -> str:
    """Table 7.2's layout: one row per (kind, task), one column per algorithm, each cell
    ``pebl's score ± half its seed interval (thesis)``, then the public anchors."""
    by = {(e["kind"], e["task"], e["algo"]): e for e in summary}
    algos = sorted({k[2] for k in by}, key=_label_order)
    steps = sorted({s for e in summary for s in e["gradient_steps"]})
    lines = [
        f"Normalised final score, mean over seeds ± half the 95 % bootstrap interval "
        f"(thesis Table 7.2 in brackets); {'/'.join(map(str, steps))} gradient steps.",
        "",
        "| data set | "
        + " | ".join(display_name(a) for a in algos)
        + " | "
        + " | ".join(ANCHORS)
        + " |",
        "|---|" + "---:|" * (len(algos) + len(ANCHORS)),
    ]
    for kind in KINDS:
        for task in TASKS:
            if not any((kind, task, a) in by for a in algos):
                continue
            row = []
            for algo in algos:
                e = by.get((kind, task, algo))
                thesis = thesis_score(algo, task, kind)
                tag = "" if thesis is None else f" ({thesis:.1f})"
                if e is None:
                    row.append("—" + tag)
                    continue
                low, high = e["normalized_score_ci95"]
                row.append(f"{e['normalized_score_mean']:.1f} ± {(high - low) / 2:.1f}{tag}")
            anchors = [ANCHORS[n].get(kind) for n in ANCHORS]
            row += ["—" if a is None else f"{a[TASKS.index(task)]:.1f}" for a in anchors]
            lines.append(f"| {task}-{kind} | " + " | ".join(row) + " |")
    lines += [
        "",
        "| data set | algorithm | seeds | episodes | over-estimation at s₀ | update |",
        "|---|---|---:|---|---:|---|",
    ]
    for e in summary:
        over = "—" if e["overestimation_mean"] is None else f"{e['overestimation_mean']:+.1f}"
        lines.append(
            f"| {e['task']}-{e['kind']} | {display_name(e['algo'])} | "
            f"{len(e['seeds'])} | {'/'.join(map(str, e['episodes']))} | {over} | "
            f"{', '.join(e['speed_options'])} |"
        )
    return "\n".join(lines) + "\n"


def _curves(rows: list[dict], results: Path) -> None:
    """``curves.png``: normalised score against steps, one panel per data set, one line per
    algorithm (mean over seeds) with a band from the lowest to the highest seed; Table 7.2's
    algorithms solid, the variants and their tagged ablations dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pebl.envs.scores import normalized_score
    from pebl.io import atomic_path

    panels = sorted(
        {task_and_kind(r) for r in rows},
        key=lambda c: (KINDS.index(c[1]) if c[1] in KINDS else 9, c[0]),
    )
    cols = min(3, len(panels))
    nrows = (len(panels) + cols - 1) // cols
    fig, axes = plt.subplots(nrows, cols, figsize=(4.6 * cols, 3.4 * nrows), squeeze=False)
    # each algorithm keeps its colour from figure to figure; ablations take the next ones
    tagged = sorted({run_label(r) for r in rows} - set(ALGOS + VARIANTS), key=_label_order)
    labels = [*ALGOS, *VARIANTS, *tagged]
    for ax, (task, kind) in zip(axes.flat, panels, strict=False):
        counts = []  # seeds of each line in this panel (its title says them)
        for i, label in enumerate(labels):
            curves = []
            for r in rows:
                if (
                    task_and_kind(r) == (task, kind)
                    and run_label(r) == label
                    and r.get("learning_curve")
                ):
                    curves.append(
                        {
                            c["step"]: normalized_score(r["env"], c["return_mean"])
                            for c in r["learning_curve"]
                        }
                    )
            style = "-" if label in ALGOS else "--"
            n = seed_band(
                ax, curves, f"C{i}", display_name(label), linestyle=style, count_in_label=False
            )
            counts += [n] if n else []
        low, high = min(counts, default=0), max(counts, default=0)
        seeds = f"{low}" if low == high else f"{low}-{high}"
        title = f"{task}-{kind} ({seeds} seed{'' if high == 1 else 's'} a line)"
        ax.set(title=title, xlabel="gradient steps", ylabel="normalised score")
        steps_axis(ax)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    # one legend beside the panels (the same colours and styles in every panel), so that it
    # covers no curve
    figure_legend(fig, list(axes.flat)[: len(panels)], 2.0)
    with atomic_path(results / "curves.png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


# logged by runs from 2026-12-17 on: mean (tanh(mean_pi(s)) - a_data)^2 on the batch
OPTIONAL_PESSIMISM = ("action_gap",)


def _pessimism(
    results: Path, datasets: dict[tuple[str, str], tuple[Any, Any]] | None = None
) -> None:
    """``pessimism.png`` (where PEBL SAC or its variant ran): its training metrics per data set
    and algorithm, mean over seeds. Top: C_pi and sigma at the actor's actions over sigma at
    the data's; middle: the ensemble mean at the actor's actions minus at the data's, and its
    lower bound minus the data's mean; bottom: the ensemble mean at the data's actions beside
    the data's own mean discounted return to go (where its record has it). What the
    expert-data failure is read from (thesis §7.3): a policy that leaves the data where the
    spread does not grow shows sigma ratio ~1 and a rising value gap. ``datasets``: (task,
    kind) -> (the name of the data set the runs used, their discount), whose record gives its
    return to go."""
    import csv
    import re

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from pebl.io import atomic_path

    panels: dict[str, list[dict[str, np.ndarray]]] = {}
    cell_of: dict[str, str] = {}
    # <task>-<kind>_<label>_seed<seed>.csv, label PEBL SAC or a variant, tagged or not
    stem = re.compile(
        rf"(?P<cell>.+)_(?P<label>(?:{'|'.join(('pebl_sac', *VARIANTS))})(?:-{TAG_PATTERN})?)"
        r"_seed\d+"
    )
    for path in sorted((results / "metrics").glob("*.csv")):
        match = stem.fullmatch(path.stem)
        if match is None:
            continue
        cell, label = match["cell"], match["label"]
        with path.open() as f:
            rows = list(csv.DictReader(f))
        needed = (
            "step",
            "c_pi",
            "sigma_data",
            "sigma_policy",
            "q_data_mean",
            "q_policy_mean",
            "lower_policy_mean",
        )
        if not rows or any(k not in rows[0] for k in needed):
            continue
        present = needed + tuple(k for k in OPTIONAL_PESSIMISM if k in rows[0])
        cols = {k: np.array([float(r[k] or "nan") for r in rows]) for k in present}
        panels.setdefault(f"{cell} {display_name(label)}", []).append(cols)
        cell_of[f"{cell} {display_name(label)}"] = cell
    if not panels:
        return
    names = sorted(panels)
    returns_to_go = data_returns_to_go(cell_of, results, datasets or {})
    fig, axes = plt.subplots(3, len(names), figsize=(4.6 * len(names), 9.2), squeeze=False)
    for j, name in enumerate(names):
        runs = panels[name]
        n = min(len(r["step"]) for r in runs)

        def mean(key: str) -> np.ndarray:
            return np.mean([r[key][:n] for r in runs], axis=0)  # noqa: B023

        steps = runs[0]["step"][:n]
        top, bottom = axes[0, j], axes[1, j]
        top.plot(steps, mean("c_pi"), color="C0", label="C_π")
        top.plot(
            steps, mean("sigma_policy") / mean("sigma_data"), color="C1", label="σ(π) / σ(data)"
        )
        top.axhline(1.0, color="grey", lw=0.6, ls=":")
        top.set(title=f"{name} ({len(runs)} seed{'s' if len(runs) > 1 else ''})")
        top.legend(fontsize=7)
        gap = mean("q_policy_mean") - mean("q_data_mean")
        bottom.plot(steps, gap, color="C2", label="μ(s, π) − μ(s, a_data)")
        bottom.plot(
            steps,
            mean("lower_policy_mean") - mean("q_data_mean"),
            color="C3",
            label="(μ − C_π σ)(s, π) − μ(s, a_data)",
        )
        bottom.axhline(0.0, color="grey", lw=0.6, ls=":")
        bottom.legend(fontsize=7)
        value = axes[2, j]
        value.plot(steps, mean("q_data_mean"), color="C4", label="μ(s, a_data)")
        if name in returns_to_go:
            value.axhline(
                returns_to_go[name],
                color="black",
                lw=0.8,
                ls="--",
                label="the data's mean discounted return to go",
            )
        value.set(xlabel="gradient steps")
        for ax in axes[:, j]:
            steps_axis(ax)
        value.legend(fontsize=7)
    write_pessimism_table(panels, results, returns_to_go)
    axes[0, 0].set_ylabel("pessimism")
    axes[1, 0].set_ylabel("value gap")
    axes[2, 0].set_ylabel("value at the data's actions")
    fig.suptitle("PEBL SAC during training: its pessimism at the actor's actions", fontsize=10)
    fig.tight_layout()
    with atomic_path(results / "pessimism.png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def data_returns_to_go(
    cell_of: dict[str, str], results: Path, datasets: dict[tuple[str, str], tuple[Any, Any]]
) -> dict[str, float]:
    """Panel name -> its data set's mean discounted return to go (``return_to_go_mean`` of
    the data-set record ``<results>/../datasets/<task>-<kind>.json``), where recorded for the
    file the runs trained on at the record's discount (``datasets``: (task, kind) -> that
    file's name and the runs' gamma): a record of another size (the ``tiny`` profile's 2 000
    rows) is not that data set's, and a return to go at another discount is not comparable."""
    out = {}
    for name, cell in cell_of.items():
        task, _, kind = cell.partition("-")
        record = results.parent / "datasets" / f"{cell}.json"
        try:
            r = json.loads(record.read_text())
            value, file = r.get("return_to_go_mean"), Path(str(r.get("file"))).stem
            gamma = r.get("return_to_go_gamma")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(value, int | float) and (file, gamma) == datasets.get((task, kind)):
            out[name] = float(value)
    return out


def write_pessimism_table(
    panels: dict[str, list[dict[str, Any]]],
    results: Path,
    returns_to_go: dict[str, float] | None = None,
) -> None:
    """``pessimism.md``: the quantities ``pessimism.png`` draws, averaged over the last tenth of
    the logged steps and over seeds (missing values skipped), one row per (data set,
    algorithm); the actor's squared distance to the data's action (``action_gap``) where
    every seed logged it; and the ensemble's mean value at the data's actions beside the
    data's own mean discounted return to go (``returns_to_go``, from the data set's record):
    a value far above every return the data reached is over-estimation on the data itself."""
    import numpy as np

    from pebl.io import write_lines

    lines = [
        "PEBL SAC's pessimism at the end of training: mean over the last tenth of the logged "
        "steps and over seeds (the curves: `pessimism.png`).",
        "",
        "| data set, algorithm | seeds | steps | C_π | σ(s, a_data) | σ(π) / σ(data) "
        "| μ(s, π) − μ(s, a_data) "
        "| (μ − C_π σ)(s, π) − μ(s, a_data) | (π(s) − a_data)² | μ(s, a_data) | the data's "
        "return to go |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name in sorted(panels):
        runs = panels[name]
        n = min(len(r["step"]) for r in runs)
        tail = slice(n - max(1, n // 10), n)

        def last(key: str, runs: list[dict[str, Any]] = runs, tail: slice = tail) -> float:
            return float(np.nanmean([r[key][tail] for r in runs]))

        ratio = last("sigma_policy") / last("sigma_data")
        gap = f"{last('action_gap'):.3g}" if all("action_gap" in r for r in runs) else "—"
        g = (returns_to_go or {}).get(name)
        lines.append(
            f"| {name} | {len(runs)} | {int(runs[0]['step'][n - 1])} | {last('c_pi'):.3g} | "
            f"{last('sigma_data'):.3g} | {ratio:.3g} | "
            f"{last('q_policy_mean') - last('q_data_mean'):+.3g} | "
            f"{last('lower_policy_mean') - last('q_data_mean'):+.3g} | {gap} | "
            f"{last('q_data_mean'):.4g} | {'—' if g is None else f'{g:.4g}'} |"
        )
    write_lines(results / "pessimism.md", lines)


__all__ = ["GRID", "PROFILES", "aggregate"]
