"""Thesis Figures 7.2 (over-estimation vs epsilon) and 7.3 (return vs epsilon) on MinAtar.

Grid: games x epsilons x seeds x algorithms. Each (game, epsilon, seed) has its own data set
(50 000 epsilon-greedy steps of the committed expert, data seed 10000 + 1000*seed + round(100*eps)),
shared by all algorithms. Each run writes one result JSON (docs/results-layout.md) to
``results/minatar/<profile>/runs/`` and keeps its training metrics in ``metrics/`` beside it;
rerunning the command skips finished runs and resumes a killed one. ``pebl plot minatar
--profile P`` (also run at the end of the grid) aggregates them into a table and figures
beside them (return and over-estimation vs epsilon, Q on data actions vs steps) and, where the
improved PEBL shares cells with the baselines, its acceptance test (``minatar_criteria``).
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
from pebl.experiments.grid import Grid, float_list, name_list, run_label, speed_label
from pebl.experiments.minatar_criteria import write_criteria
from pebl.experiments.stats import bootstrap_ci, figure_legend, steps_axis

ALGOS = ("bc", "ddqn", "bcq", "cql_discrete", "pebl_ddqn")
# Named variants a grid may add with --algos (plotted when their results exist).
VARIANTS = ("pebl_ddqn_frozen", "pebl_ddqn_support")
COLOURS = {
    "bc": "tab:green",
    "ddqn": "tab:red",
    "bcq": "tab:orange",
    "cql_discrete": "tab:brown",
    "pebl_ddqn": "tab:blue",
    "pebl_ddqn_frozen": "tab:purple",
    "pebl_ddqn_support": "tab:olive",
}
# legend names of the figures
NAMES = {
    "bc": "BC",
    "ddqn": "DDQN",
    "bcq": "BCQ",
    "cql_discrete": "discrete CQL",
    "pebl_ddqn": "PEBL DDQN (thesis)",
    "pebl_ddqn_frozen": "PEBL DDQN, frozen prior torso",
    "pebl_ddqn_support": "improved PEBL (pebl_ddqn_support)",
}
GAMES = ("breakout", "space_invaders")
THESIS_EPSILONS = (0.0, 0.05, 0.1, 0.2, 0.33, 0.5, 0.66, 0.8, 1.0)


@dataclass(frozen=True)
class Profile:
    steps: int
    seeds: tuple[int, ...]
    epsilons: tuple[float, ...]
    episodes: int
    dataset_steps: int = 50_000
    checkpoint_every: int = 1_000  # a killed run loses at most this many steps
    eval_every: int = 0  # final evaluation only
    eval_episodes_during: int = 10
    overrides: tuple[tuple[str, str], ...] = ()


CACHE_TARGET = (("cache_target", "true"),)
PROFILES = {
    # The thesis protocol (its §7.1): 75k steps, 3 seeds, 9 epsilons, 250 episodes. On 50 000
    # transitions PEBL DDQN reads its target network's values at s' from a table rebuilt at
    # each target update (``cache_target``: the same function, 1.12x compiled, 1.27x eager here).
    "thesis": Profile(75_000, (0, 1, 2), THESIS_EPSILONS, 250, overrides=CACHE_TARGET),
    # The thesis's 75k gradient steps and 250 episodes on 5 epsilons and 2 seeds: days of this
    # 2-core machine, see results/minatar/README.md. (Runs finished before 2026-12-18 had 100
    # episodes; the grid re-evaluates one over 250 where its policy.pt is at hand.) 250
    # episodes of a trained policy take ~1 minute of one core here, against hours of training.
    "thesis-steps": Profile(75_000, (0, 1), (0.0, 0.2, 0.5, 0.8, 1.0), 250, overrides=CACHE_TARGET),
    # A reduced grid a 2-core machine runs in about a day: see results/minatar/README.md.
    "small": Profile(15_000, (0, 1), (0.0, 0.2, 0.5, 0.8, 1.0), 100),
    # For tests and smoke runs only.
    "tiny": Profile(200, (0,), (0.5,), 3, dataset_steps=2_000, checkpoint_every=100),
}


def data_seed(seed: int, epsilon: float) -> int:
    """Each (seed, epsilon) data set its own stream (epsilon has two decimals at most)."""
    return 10_000 + 1_000 * seed + round(100 * epsilon)


def run_name(game: str, algo: str, epsilon: float, seed: int) -> str:
    """``algo`` is the run's label: the algorithm, or ``<algo>-<tag>`` for an ablation."""
    return f"{game}_{algo}_eps{epsilon:g}_seed{seed}"


class MinAtarGrid(Grid[tuple[str, float], Profile]):
    """Cells (game, epsilon), epsilon-major; one data set per cell and seed."""

    name = "minatar"
    algo_kind = "discrete"
    algos = ALGOS
    known_algos = ALGOS + VARIANTS
    ablations = True
    profiles = PROFILES

    def add_axes(self, p: argparse.ArgumentParser) -> None:
        p.add_argument("--games", type=name_list, default=GAMES, help="comma-separated")
        p.add_argument(
            "--epsilons",
            type=float_list,
            default=None,
            help="comma-separated epsilons of the data sets' epsilon-greedy play "
            "(default: the profile's)",
        )
        p.add_argument(
            "--expert-dir",
            default=None,
            help="directory of <game>.pt expert files (default: the committed experts)",
        )

    def cells(self, args: argparse.Namespace, profile: Profile) -> list[tuple[str, float]]:
        from pebl.envs.minatar import GAMES as ALL_GAMES

        for game in args.games:
            if game not in ALL_GAMES:
                raise PeblError(f"unknown game {game!r}; choose from {', '.join(ALL_GAMES)}")
        return [(game, eps) for eps in args.epsilons or profile.epsilons for game in args.games]

    def dataset(
        self, args: argparse.Namespace, profile: Profile, cell: tuple[str, float], seed: int
    ) -> tuple[Path, Callable[[], object]]:
        from pebl.collect.datasets import BUILTIN, make_minatar_dataset

        game, eps = cell
        path = Path(args.data_dir) / f"{game}_eps{eps:g}_seed{seed}_n{profile.dataset_steps}.hdf5"
        expert = str(Path(args.expert_dir) / f"{game}.pt") if args.expert_dir else BUILTIN
        build = partial(
            make_minatar_dataset,
            game,
            eps,
            profile.dataset_steps,
            data_seed(seed, eps),
            path,
            expert,
            progress=not args.no_progress,
        )
        return path, build

    def run_name(self, cell: tuple[str, float], label: str, seed: int) -> str:
        return run_name(cell[0], label, cell[1], seed)

    def run_dirs(self, cell: tuple[str, float]) -> tuple[str, ...]:
        return (cell[0], f"eps{cell[1]:g}")

    def aggregate(self, results: Path) -> dict[str, Any]:
        return aggregate(results)

    def select(self, results: Path, against: Path) -> dict[str, str] | None:
        from pebl.experiments.minatar_selection import write_selection

        return write_selection(
            load_results(results), load_results(against), GAMES, results, against
        )


GRID = MinAtarGrid()


# --------------------------------------------------------------------------- aggregation
def load_results(results: Path) -> list[dict]:
    rows = []
    for path in sorted((results / "runs").glob("*.json")):
        try:
            rows.append(json.loads(path.read_text()))
        except json.JSONDecodeError:
            raise PeblError(f"{path}: not valid JSON") from None
    return rows


def aggregate(results: Path) -> dict:
    """Write ``summary.json``, ``summary.md``, the figures and the tables beside them
    (``by_label.md``, ``criteria.md``, ``by_length.md``, ``values.md``) from
    ``results/runs/*.json`` and ``results/metrics/*.csv``."""
    from pebl.io import atomic_path, write_json, write_lines

    rows = load_results(results)
    if not rows:
        raise PeblError(f"no result files under {results / 'runs'}")
    cells: dict[tuple[str, str, float], list[dict]] = {}
    for r in rows:
        game = r["env"].partition(":")[2]
        cells.setdefault((game, run_label(r), float(r["dataset"]["epsilon"])), []).append(r)
    summary = []
    for (game, algo, eps), runs in sorted(cells.items()):
        ret = bootstrap_ci([r["return_mean"] for r in runs])
        entry: dict[str, Any] = {
            "game": game,
            "algo": algo,
            "epsilon": eps,
            "seeds": sorted(r["seed"] for r in runs),
            "gradient_steps": sorted({r["gradient_steps"] for r in runs}),
            "episodes": sorted({r["episodes"] for r in runs}),
            "return_mean": ret[0],
            "return_mean_ci95": [ret[1], ret[2]],
            "speed_options": sorted({speed_label(r) for r in runs}),
        }
        if runs[0].get("overestimation"):
            over = bootstrap_ci([r["overestimation"]["mean"] for r in runs])
            entry["overestimation_mean"] = over[0]
            entry["overestimation_mean_ci95"] = [over[1], over[2]]
            if runs[0]["overestimation"].get("lower_bound") is not None:
                low = bootstrap_ci([r["overestimation"]["lower_bound"] for r in runs])
                entry["overestimation_lower"] = low[0]
                entry["overestimation_lower_ci95"] = [low[1], low[2]]
        summary.append(entry)
    write_json(results / "summary.json", summary)

    lines = [
        "| game | algo | ε | seeds | steps | episodes | update | return (95% CI) | "
        "over-est. mean | over-est. lower bound |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def fmt(e: dict, key: str) -> str:
        return f"{e[key]:+.2f}" if key in e else "—"

    for e in summary:
        lines.append(
            f"| {e['game']} | {e['algo']} | {e['epsilon']:g} | {len(e['seeds'])} | "
            f"{'/'.join(map(str, e['gradient_steps']))} | {'/'.join(map(str, e['episodes']))} | "
            f"{', '.join(e['speed_options'])} | "
            f"{e['return_mean']:.2f} "
            f"[{e['return_mean_ci95'][0]:.2f}, {e['return_mean_ci95'][1]:.2f}] | "
            f"{fmt(e, 'overestimation_mean')} | {fmt(e, 'overestimation_lower')} |"
        )
    write_lines(results / "summary.md", lines)
    if len({e["algo"] for e in summary}) > 1:
        with atomic_path(results / "by_label.md") as tmp:
            tmp.write_text(label_table(summary))
    _figures(summary, results)
    logged = value_metrics(rows, results)  # each run's metrics, read once for both
    _value_curves(rows, results, logged)
    judged = write_criteria(rows, results)
    paired = write_length_table(rows, results)
    valued = write_value_table(rows, results, logged)
    return {
        "cells": len(summary),
        "runs": len(rows),
        "criteria": judged,
        "by_length": paired,
        "values": valued,
    }


#: settings that compute the same function another way (speed only): two runs that differ in
#: nothing else train the same learner
SAME_FUNCTION = ("cache_target", "cache_data_priors")


def _config_defaults(algo: str) -> dict[str, Any]:
    from pebl import algos
    from pebl.config import to_dict

    try:
        return to_dict(algos.lookup(algo)[1]())
    except PeblError:  # an algorithm this version no longer has
        return {}


def _learner(r: dict) -> tuple[str, str, str, int]:
    """What makes two runs the same learner on the same data, whatever their length:
    algorithm, its config (less :data:`SAME_FUNCTION`), data set (its name, size and data
    seed: the grid regenerates it from the committed expert; fingerprints of older results are
    of another kind) and seed."""
    config = {**_config_defaults(r["algo"]), **r["identity"]["config"]}  # fields added since
    config = {k: v for k, v in config.items() if k not in SAME_FUNCTION}
    d = r["dataset"]
    data = json.dumps([d.get("env"), d.get("name"), d.get("size"), d.get("seed")])
    return r["algo"], json.dumps(config, sort_keys=True), data, int(r["seed"])


def write_length_table(rows: list[dict], results: Path) -> int:
    """``by_length.md``: each run of ``results`` beside the runs of the same learner on the
    same data set at other step counts in the sibling result directories (``../small``,
    ``../ablation``, ...): the training-length question of the diagnosis, answered on the
    cells where both lengths ran. Returns the number of runs paired (0: no file written)."""
    from pebl.io import write_lines

    others: dict[tuple[str, str, str, int], list[tuple[dict, str]]] = {}
    for sibling in sorted(p for p in results.parent.iterdir() if p.is_dir() and p != results):
        if not (sibling / "runs").is_dir():
            continue
        for r in load_results(sibling):
            if "identity" in r:
                others.setdefault(_learner(r), []).append((r, sibling.name))
    paired = []
    for r in rows:
        shorter = [
            (o, where)
            for o, where in others.get(_learner(r), [])
            if o["gradient_steps"] != r["gradient_steps"]
        ]
        if shorter:
            paired.append((r, shorter))
    if not paired:
        return 0

    def cell(r: dict) -> str:
        over = (r.get("overestimation") or {}).get("mean")
        return f"{r['return_mean']:.2f}" + ("" if over is None else f" ({over:+.2f})")

    lines = [
        f"# {results.name}: the same learners at other training lengths",
        "",
        "Written by `pebl plot minatar`. Each run here beside the runs of the same algorithm",
        "and settings (speed-only settings aside: " + ", ".join(SAME_FUNCTION) + ") on the",
        "same data set and seed in the sibling result directories; return (over-estimation",
        "of the value estimate at s₀). The other runs may differ in machine and speed options",
        "(their result files say).",
        "",
        "| game | ε | seed | label | steps | here | other lengths: steps, return (over-est.) "
        "[where, label] |",
        "|---|---:|---:|---|---:|---:|---|",
    ]

    def order(pair: tuple[dict, list]) -> tuple:
        r = pair[0]
        return r["env"], float(r["dataset"]["epsilon"]), r["seed"], run_label(r)

    for r, shorter in sorted(paired, key=order):
        other = "; ".join(
            f"{o['gradient_steps']}: {cell(o)} [{where}, {run_label(o)}]"
            for o, where in sorted(shorter, key=lambda x: (x[0]["gradient_steps"], x[1]))
        )
        lines.append(
            f"| {r['env'].partition(':')[2]} | {float(r['dataset']['epsilon']):g} | {r['seed']} "
            f"| {run_label(r)} | {r['gradient_steps']} | {cell(r)} | {other} |"
        )
    write_lines(results / "by_length.md", lines)
    return len(paired)


#: points of a run's training at which ``values.md`` reads the value on the data's actions
VALUE_POINTS = 5

Logged = dict[int, dict[str, str]]  # a run's training metrics: step -> its CSV row


def value_metrics(rows: list[dict], results: Path) -> list[Logged]:
    """Each run's logged training metrics (``metrics/<run>.csv``) that carry the value on the
    data's actions (``q_data_mean``), step -> row; empty where the run kept none."""
    import csv

    out: list[Logged] = []
    for r in rows:
        game, eps = r["env"].partition(":")[2], float(r["dataset"]["epsilon"])
        path = results / "metrics" / f"{run_name(game, run_label(r), eps, r['seed'])}.csv"
        if not path.exists():
            out.append({})
            continue
        with path.open() as f:
            out.append({int(x["step"]): x for x in csv.DictReader(f) if x.get("q_data_mean")})
    return out


def write_value_table(rows: list[dict], results: Path, logged: list[Logged] | None = None) -> int:
    """``values.md``: each value-based run's value on the data's actions (``q_data_mean`` of
    its ``metrics/<run>.csv``) at each fifth of its gradient steps, its σ on them at the end,
    and beside them its return, its start-state estimate, the discounted return G0 and the
    over-estimation (the ensemble mean's, and the lower bound's where there is one). Runs
    without metrics or an over-estimation, or whose metrics lack one of those steps, are left
    out; returns the number of rows (with none, no file: an older one is removed).
    ``logged``: :func:`value_metrics` of ``rows``, when already read."""
    from pebl.io import write_lines

    order = {name: i for i, name in enumerate((*ALGOS, *VARIANTS))}
    entries = []
    for r, metrics in zip(rows, logged or value_metrics(rows, results), strict=True):
        over = r.get("overestimation")
        steps = int(r["gradient_steps"])
        points = [round(k * steps / VALUE_POINTS) for k in range(1, VALUE_POINTS + 1)]
        if not over or not metrics or any(p not in metrics for p in points):
            continue  # no metrics, or logged at other steps: no row rather than a wrong one
        game, eps = r["env"].partition(":")[2], float(r["dataset"]["epsilon"])
        values = [float(metrics[p]["q_data_mean"]) for p in points]
        sigma = metrics[points[-1]].get("sigma_data")
        key = (game, eps, r["seed"], order.get(r["algo"], len(order)), run_label(r))
        entries.append((key, r, values, sigma))
    if not entries:
        (results / "values.md").unlink(missing_ok=True)  # no stale table
        return 0

    def num(x: float | None, sign: bool = False) -> str:
        if x is None:
            return "—"
        return f"{x:+.2f}" if sign else f"{x:.2f}"

    lines = [
        f"# {results.name}: value estimates against returns",
        "",
        "Written by `pebl plot minatar` from `runs/*.json` and `metrics/*.csv`. Q on the data's",
        "actions is the training batches' ensemble (or network) mean at each fifth of the run's",
        "gradient steps; σ is the ensemble's spread there at the last step. The estimate is the",
        "value at the start states of the evaluation episodes, G₀ their discounted return, and",
        "the over-estimation the estimate minus G₀ (of the ensemble mean; of the lower bound",
        "μ − C_π σ in the last column).",
        "",
        "| game | ε | seed | label | steps | Q on the data's actions at 1/5 … 5/5 | σ at the end | "
        "return | estimate at s₀ | G₀ | over-estimation | lower bound |",
        "|---|---:|---:|---|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for (game, eps, seed, _, label), r, values, sigma in sorted(entries, key=lambda e: e[0]):
        over = r["overestimation"]
        lines.append(
            f"| {game} | {eps:g} | {seed} | {label} | {r['gradient_steps']} | "
            f"{' / '.join(f'{v:.2f}' for v in values)} | "
            f"{'—' if sigma in (None, '') else f'{float(sigma):.3f}'} | "
            f"{float(r['return_mean']):.2f} | {num(over.get('value_estimate_mean'))} | "
            f"{num(over.get('discounted_return_mean'))} | {num(over.get('mean'), True)} | "
            f"{num(over.get('lower_bound'), True)} |"
        )
    write_lines(results / "values.md", lines)
    return len(entries)


def label_table(summary: list[dict]) -> str:
    """One row per run label (algorithm, variant or ablation tag), one column per (game, ε):
    ``return (over-estimation of the ensemble mean)``, mean over the seeds present."""
    cells = sorted({(e["game"], e["epsilon"]) for e in summary})
    by = {(e["algo"], e["game"], e["epsilon"]): e for e in summary}
    lines = [
        "| label | " + " | ".join(f"{g} ε={eps:g}" for g, eps in cells) + " | seeds |",
        "|---|" + "---:|" * len(cells) + "---|",
    ]
    for label in sorted({e["algo"] for e in summary}):
        row, seeds = [], set()
        for game, eps in cells:
            e = by.get((label, game, eps))
            if e is None:
                row.append("—")
                continue
            seeds.update(e["seeds"])
            over = e.get("overestimation_mean")
            row.append(f"{e['return_mean']:.2f}" + ("" if over is None else f" ({over:+.2f})"))
        lines.append(f"| {label} | " + " | ".join(row) + f" | {sorted(seeds)} |")
    return "\n".join(lines) + "\n"


def _figures(summary: list[dict], results: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pebl.io import atomic_path

    games = sorted({e["game"] for e in summary})

    def series(game: str, algo: str, key: str) -> list[list[float]] | None:
        pts = sorted(
            (e["epsilon"], e[key], *e[f"{key}_ci95"])
            for e in summary
            if e["game"] == game and e["algo"] == algo and key in e
        )
        return [list(v) for v in zip(*pts, strict=True)] if pts else None

    # Figure 7.2: over-estimation vs epsilon (the legend takes 3 inches right of the panels)
    fig, axes = plt.subplots(1, len(games), figsize=(5 * len(games) + 3.0, 3.6), squeeze=False)
    for ax, game in zip(axes[0], games, strict=True):
        # (algo, statistic, what of the ensemble the line shows, style, marker, colour)
        for algo, key, which, style, marker, colour in [
            ("ddqn", "overestimation_mean", "", "-", "o", COLOURS["ddqn"]),
            ("pebl_ddqn", "overestimation_mean", ", ensemble mean", "-", "o", COLOURS["pebl_ddqn"]),
            ("pebl_ddqn", "overestimation_lower", ", lower bound", "--", "s", "tab:cyan"),
            (
                "pebl_ddqn_frozen",
                "overestimation_mean",
                ", mean",
                "-",
                "^",
                COLOURS["pebl_ddqn_frozen"],
            ),
            (
                "pebl_ddqn_support",
                "overestimation_mean",
                ", mean",
                "-",
                "D",
                COLOURS["pebl_ddqn_support"],
            ),
            ("bcq", "overestimation_mean", "", ":", "o", COLOURS["bcq"]),
            ("cql_discrete", "overestimation_mean", "", ":", "o", COLOURS["cql_discrete"]),
        ]:
            label = NAMES[algo] + which
            s = series(game, algo, key)
            if s:
                ax.plot(s[0], s[1], style, marker=marker, color=colour, label=label)
                ax.fill_between(s[0], s[2], s[3], color=colour, alpha=0.15)
        ax.axhline(0, color="k", lw=0.8)
        ax.set(title=game, xlabel="ε of the data-collection policy", ylabel="Q(s₀,a₀) − G₀")
    figure_legend(fig, axes[0], inches=3.0)
    with atomic_path(results / "overestimation.png") as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)

    # Figure 7.3: return vs epsilon (the legend: 2.6 inches)
    fig, axes = plt.subplots(1, len(games), figsize=(5 * len(games) + 2.6, 3.6), squeeze=False)
    for ax, game in zip(axes[0], games, strict=True):
        for algo in ALGOS + VARIANTS:
            s = series(game, algo, "return_mean")
            if s:
                ax.plot(s[0], s[1], marker="o", color=COLOURS[algo], label=NAMES[algo])
                ax.fill_between(s[0], s[2], s[3], color=COLOURS[algo], alpha=0.15)
        ax.set(title=game, xlabel="ε of the data-collection policy", ylabel="return")
    figure_legend(fig, axes[0], inches=2.6)
    with atomic_path(results / "returns.png") as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)


def _value_curves(rows: list[dict], results: Path, logged: list[Logged]) -> None:
    """``q_curves.png``: Q on the data's actions against gradient steps for the value-based
    runs whose metrics were kept (``logged``: :func:`value_metrics`): one panel per (game,
    epsilon)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pebl.io import atomic_path

    curves: dict[tuple[str, float], list[tuple[str, int, tuple[int, ...], tuple[float, ...]]]]
    curves = {}
    for r, metrics in zip(rows, logged, strict=True):
        if r["algo"] == "bc" or not metrics:
            continue
        game, eps = r["env"].partition(":")[2], float(r["dataset"]["epsilon"])
        steps = tuple(sorted(metrics))
        q = tuple(float(metrics[s]["q_data_mean"]) for s in steps)
        curves.setdefault((game, eps), []).append((run_label(r), r["seed"], steps, q))
    if not curves:
        return
    games = sorted({g for g, _ in curves})
    epsilons = sorted({e for _, e in curves})
    fig, axes = plt.subplots(
        len(games), len(epsilons), squeeze=False, figsize=(3.2 * len(epsilons), 2.8 * len(games))
    )
    for i, game in enumerate(games):
        for j, eps in enumerate(epsilons):
            ax = axes[i][j]
            labelled: set[str] = set()
            for algo, _seed, steps, q in sorted(curves.get((game, eps), [])):
                ax.plot(
                    steps,
                    q,
                    color=COLOURS.get(algo, "k"),
                    lw=1,
                    label=None if algo in labelled else algo,
                )  # one legend entry per algo
                labelled.add(algo)
            ax.set(title=f"{game}, ε = {eps:g}", xlabel="gradient step")
            steps_axis(ax)
            if j == 0:
                ax.set_ylabel("Q on data actions")
            if curves.get((game, eps)):
                ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(results / "q_curves.png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


__all__ = ["GRID", "PROFILES", "aggregate"]
