"""Thesis Table 7.1 on maze2d: PEBL SAC, SAC, BC, BCQ and CQL on umaze / medium / large.

Each maze has one data set regenerated with the D4RL recipe (data seed 0, 1M / 2M / 4M steps,
as D4RL ships one file per maze); each (maze, algorithm, seed) run trains on it and writes one
result JSON (docs/results-layout.md) with the final-step normalised score over the profile's
episodes to ``results/maze2d/<profile>/runs/``. Rerunning skips finished runs and resumes
killed ones. ``pebl plot maze2d`` aggregates them into a table beside the thesis's and CORL's
numbers, and learning curves (return and Q statistics against steps, thesis Figure 7.7
style).
"""

from __future__ import annotations

import argparse
import csv
import json
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

from pebl.errors import PeblError
from pebl.experiments.grid import Grid, name_list, speed_label
from pebl.experiments.stats import bootstrap_ci, seed_band, steps_axis

MAZES = ("umaze", "medium", "large")
ALGOS = ("pebl_sac", "sac", "bc_gaussian", "bcq_vae", "cql")

# Normalised final scores: the thesis (PEBL SAC, SAC, BC, BCQ; seed 0, 500k steps) and the
# strongest public final scores (CORL, 4 seeds); docs/data.md.
THESIS = {
    "pebl_sac": (151.1, 146.6, 129.5),
    "sac": (88.2, 26.1, -1.9),
    "bc_gaussian": (3.8, 30.3, 5.0),
    "bcq_vae": (12.8, 8.3, 6.2),
}
NAMES = {"pebl_sac": "PEBL SAC", "sac": "SAC", "bc_gaussian": "BC", "bcq_vae": "BCQ", "cql": "CQL"}
CORL = {"SAC-N": (130.6, 88.6, 204.8), "EDAC": (95.3, 57.0, 95.6), "CQL": (-8.9, 86.1, 23.8)}


def thesis_score(algo: str, maze: str) -> float | None:
    return THESIS.get(algo, (None,) * len(MAZES))[MAZES.index(maze)] if maze in MAZES else None


@dataclass(frozen=True)
class Profile:
    steps: int
    seeds: tuple[int, ...]
    episodes: int
    eval_every: int
    eval_episodes_during: int
    overrides: tuple[tuple[str, str], ...] = ()  # applied to every algorithm with the field
    dataset_steps: dict[str, int] | None = None  # None: D4RL's sizes
    checkpoint_every: int = 1_000  # a killed run loses at most this many steps


PROFILES = {
    # The thesis protocol: 500k gradient steps, H = 15, 256x256 networks, 100 final episodes.
    "thesis": Profile(500_000, (0, 1), 100, 25_000, 10),
    # What this 2-core machine can run: see results/maze2d/README.md.
    "small": Profile(30_000, (0, 1), 100, 5_000, 10),
    # For tests and smoke runs only.
    "tiny": Profile(
        40,
        (0,),
        2,
        20,
        1,
        (("heads", "3"), ("hidden", "16,16")),
        {"umaze": 3_000, "medium": 3_000, "large": 3_000},
        checkpoint_every=20,
    ),
}


def run_name(maze: str, algo: str, seed: int) -> str:
    return f"{maze}_{algo}_seed{seed}"


class Maze2dGrid(Grid[str, Profile]):
    """Cells: the mazes; one data set per maze (data seed 0), every seed trains on it."""

    name = "maze2d"
    algo_kind = "continuous"
    algos = ALGOS
    profiles = PROFILES

    def add_axes(self, p: argparse.ArgumentParser) -> None:
        p.add_argument("--mazes", type=name_list, default=MAZES, help="comma-separated")

    def cells(self, args: argparse.Namespace, profile: Profile) -> list[str]:
        for maze in args.mazes:
            if maze not in MAZES:
                raise PeblError(f"unknown maze {maze!r}; choose from {', '.join(MAZES)}")
        return list(args.mazes)

    def dataset(
        self, args: argparse.Namespace, profile: Profile, cell: str, seed: int
    ) -> tuple[Path, Callable[[], object]]:
        from pebl.collect.maze2d import DEFAULT_STEPS, make_maze2d_dataset

        size = (profile.dataset_steps or DEFAULT_STEPS)[cell]
        path = Path(args.data_dir) / f"maze2d-{cell}-v1_seed0_n{size}.hdf5"
        build = partial(
            make_maze2d_dataset, cell, size, 0, path, "sparse", progress=not args.no_progress
        )
        return path, build

    def run_name(self, cell: str, label: str, seed: int) -> str:
        return run_name(cell, label, seed)

    def run_dirs(self, cell: str) -> tuple[str, ...]:
        return (cell,)

    def env(self, cell: str) -> str | None:
        return f"maze2d:{cell}"

    def extra(self, cell: str, run_dir: Path) -> dict[str, Any]:
        return {"metrics_csv": str(run_dir / "metrics.csv")}

    def aggregate(self, results: Path) -> dict[str, Any]:
        return aggregate(results)


GRID = Maze2dGrid()


# --------------------------------------------------------------------------- aggregation
def aggregate(results: Path) -> dict:
    """``summary.json``, ``summary.md`` (beside the thesis and CORL) and ``curves.png``."""
    from pebl.io import atomic_path, write_json, write_lines

    rows = [json.loads(p.read_text()) for p in sorted((results / "runs").glob("*.json"))]
    if not rows:
        raise PeblError(f"no result files under {results / 'runs'}")
    cells: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        cells.setdefault((r["env"].partition(":")[2], r["algo"]), []).append(r)
    summary = []
    for (maze, algo), runs in sorted(cells.items()):
        score = bootstrap_ci([r["normalized_score"] for r in runs])
        summary.append(
            {
                "maze": maze,
                "algo": algo,
                "seeds": sorted(r["seed"] for r in runs),
                "gradient_steps": sorted({r["gradient_steps"] for r in runs}),
                "episodes": sorted({r["episodes"] for r in runs}),
                "normalized_score_mean": score[0],
                "normalized_score_ci95": [score[1], score[2]],
                "return_mean": sum(r["return_mean"] for r in runs) / len(runs),
                "speed_options": sorted({speed_label(r) for r in runs}),
                "thesis": thesis_score(algo, maze),
            }
        )
    write_json(results / "summary.json", summary)
    lines = [
        "| maze | algo | seeds | steps | update | normalised score (95% CI) | thesis |",
        "|---|---|---|---|---|---|---|",
    ]
    for e in summary:
        thesis = "—" if e["thesis"] is None else f"{e['thesis']:.1f}"
        lines.append(
            f"| {e['maze']} | {e['algo']} | {len(e['seeds'])} | "
            f"{'/'.join(map(str, e['gradient_steps']))} | "
            f"{', '.join(e['speed_options'])} | "
            f"{e['normalized_score_mean']:.1f} [{e['normalized_score_ci95'][0]:.1f}, "
            f"{e['normalized_score_ci95'][1]:.1f}] | {thesis} |"
        )
    # The same cells laid out as thesis Table 7.1: one row per algorithm, one column per maze.
    by_cell = {(e["maze"], e["algo"]): e for e in summary}
    lines += ["", "| algorithm | " + " | ".join(MAZES) + " |", "|---|" + "---:|" * len(MAZES)]
    for algo in (a for a in ALGOS if any(k[1] == a for k in by_cell)):
        row = []
        for m in MAZES:
            cell = by_cell.get((m, algo))
            reference = thesis_score(algo, m)
            if cell is None:
                row.append("—")
                continue
            low, high = cell["normalized_score_ci95"]
            row.append(
                f"{cell['normalized_score_mean']:.1f} ± {(high - low) / 2:.1f} "
                f"(n = {len(cell['seeds'])}"
                + ("" if reference is None else f"; thesis {reference:.1f}")
                + ")"
            )
        lines.append(f"| {NAMES.get(algo, algo)} | " + " | ".join(row) + " |")
    lines += [
        "",
        "Mean over seeds ± half the 95 % bootstrap interval of the mean (over seeds; "
        "with 2 seeds it spans their two values).",
    ]
    lines += [
        "",
        "CORL final normalised scores (4 seeds): "
        + "; ".join(f"{k} {' / '.join(map(str, v))}" for k, v in CORL.items())
        + " (umaze / medium / large)",
    ]
    write_lines(results / "summary.md", lines)
    with atomic_path(results / "runs.md") as tmp:
        tmp.write_text(run_table(rows))
    _curves(rows, results)
    return {"cells": len(summary), "runs": len(rows)}


def run_table(rows: list[dict]) -> str:
    """One line per run: final score, return, best mid-training evaluation, over-estimation of
    the start value, how the update ran and its wall time, the thesis's score."""
    from pebl.envs.scores import normalized_score

    def order(r: dict) -> tuple:
        maze = r["env"].partition(":")[2]
        return (
            MAZES.index(maze) if maze in MAZES else len(MAZES),
            maze,
            ALGOS.index(r["algo"]) if r["algo"] in ALGOS else len(ALGOS),
            r["seed"],
        )

    lines = [
        "| maze | algorithm | seed | normalised score, final (episodes) | return | "
        "best 10-episode evaluation (step) | over-estimation at s₀ | update, wall time | "
        "thesis (500k) |",
        "|---|---|---:|---:|---:|---:|---:|---|---:|",
    ]
    for r in sorted(rows, key=order):
        maze = r["env"].partition(":")[2]
        during = [c for c in r.get("learning_curve") or [] if not c.get("final")]
        best = max(during, key=lambda c: c["return_mean"], default=None)
        best_text = (
            "—"
            if best is None
            else (
                f"{normalized_score(r['env'], best['return_mean']):.1f} ({best['step'] // 1000}k)"
            )
        )
        over = (r.get("overestimation") or {}).get("mean")
        thesis = thesis_score(r["algo"], maze)
        lines.append(
            f"| {maze} | {NAMES.get(r['algo'], r['algo'])} | {r['seed']} | "
            f"**{r['normalized_score']:.1f}** ({r['episodes']}) | "
            f"{r['return_mean']:.2f} ± {r['return_std']:.2f} | {best_text} | "
            f"{'—' if over is None else f'{over:+.1f}'} | "
            f"{speed_label(r)}, {r['wall_time_s'] / 60:.0f} min | "
            f"{'—' if thesis is None else f'{thesis:.1f}'} |"
        )
    return "\n".join(lines) + "\n"


def _curves(rows: list[dict], results: Path) -> None:
    """``curves.png``: per maze, the return during training (top) and the mean Q on the
    data's actions (bottom; BC has none), one line per algorithm (mean over seeds) in a band
    from the lowest to the highest seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pebl.io import atomic_path

    mazes = [m for m in MAZES if any(r["env"].endswith(m) for r in rows)]
    algos = [*ALGOS, *sorted({r["algo"] for r in rows} - set(ALGOS))]
    fig, axes = plt.subplots(2, len(mazes), figsize=(4.5 * len(mazes), 6.5), squeeze=False)
    for col, maze in enumerate(mazes):
        for i, algo in enumerate(algos):
            runs = [r for r in rows if r["env"] == f"maze2d:{maze}" and r["algo"] == algo]
            returns = [
                {c["step"]: c["return_mean"] for c in r["learning_curve"]}
                for r in runs
                if r.get("learning_curve")
            ]
            values = [q for q in (_q_curve(r, maze, results) for r in runs) if q]
            seed_band(axes[0][col], returns, f"C{i}", algo)
            seed_band(axes[1][col], values, f"C{i}", algo)
        axes[0][col].set(title=f"maze2d-{maze}", xlabel="gradient steps", ylabel="return")
        axes[1][col].set(xlabel="gradient steps", ylabel="Q on data actions")
        steps_axis(axes[0][col])
        steps_axis(axes[1][col])
        axes[0][col].legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(results / "curves.png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def _q_curve(result: dict, maze: str, results: Path) -> dict[int, float]:
    """A run's logged mean Q on the data's actions, step -> value ({} where none): from the
    copy of its metrics kept beside the results (commit-sized), else its run directory's."""
    kept = results / "metrics" / f"{run_name(maze, result['algo'], result['seed'])}.csv"
    path = kept if kept.is_file() else Path(result.get("metrics_csv", ""))
    if not path.is_file():
        return {}
    with path.open() as f:
        data = list(csv.DictReader(f))
    key = next((k for k in ("q_data_mean", "q_mean") if data and k in data[0]), None)
    return {int(d["step"]): float(d[key]) for d in data} if key else {}


# --------------------------------------------------------------------------- uncertainty map
def uncertainty_map(
    policy_path: str | Path, dataset: str | Path, out: str | Path, resolution: int = 60
) -> dict:
    """Thesis Figure 7.5: penalty C_pi * sigma and penalised value mu - C_pi * sigma of the
    policy's action over a grid of positions at zero velocity, walls and data density shown."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    import torch

    from pebl.data import load_dataset
    from pebl.envs.maze2d import (
        maze_extent,
        maze_walls,
        parse_maze2d_name,
        wall_rectangles,
        xy_to_cell,
    )
    from pebl.io import atomic_path
    from pebl.train import load_policy

    algo, identity = load_policy(policy_path)
    family, _, name = identity["env"].partition(":")
    if family != "maze2d":
        raise PeblError(f"{policy_path}: trained on {identity['env']}, not a maze2d task")
    maze, _ = parse_maze2d_name(name)
    x0, x1, y0, y1 = maze_extent(maze)
    xs, ys = np.linspace(x0, x1, resolution), np.linspace(y0, y1, resolution)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    obs = torch.tensor(
        np.stack([gx.ravel(), gy.ravel(), 0 * gx.ravel(), 0 * gy.ravel()], 1), dtype=torch.float32
    )
    algo.train_mode(False)
    with torch.no_grad():
        est = algo.value(obs, algo.act(obs, deterministic=True))
    if est is None or est.std is None:
        raise PeblError(f"{identity['algo']} has no ensemble uncertainty to map")
    penalty = (est.mean - est.lower).reshape(resolution, resolution).numpy()  # C_pi * sigma
    c_pi = float(((est.mean - est.lower) / est.std.clamp_min(1e-12)).median())
    lower = est.lower.reshape(resolution, resolution).numpy()
    data = load_dataset(dataset)
    pos = data.observations[:, :2].numpy()
    density, _, _ = np.histogram2d(
        pos[:, 0], pos[:, 1], bins=[resolution, resolution], range=[[x0, x1], [y0, y1]]
    )
    walls = wall_rectangles(maze)
    # Each grid point's maze cell: wall (outer band or inner) or corridor.
    grid = maze_walls(maze)
    cells = xy_to_cell(np.stack([gx, gy], -1))
    ci = np.clip(cells[..., 0], 0, grid.shape[0] - 1)
    cj = np.clip(cells[..., 1], 0, grid.shape[1] - 1)
    wall = grid[ci, cj]
    outer = (ci == 0) | (cj == 0) | (ci == grid.shape[0] - 1) | (cj == grid.shape[1] - 1)
    seen = density > 0
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
    for ax, values, title in (
        (axes[0], penalty, "penalty C_π·σ(s, π(s))"),
        (axes[1], lower, "penalised value μ − C_π·σ"),
    ):
        # clipped to the 2nd-98th percentiles: the outer corners would otherwise set the scale
        lo, hi = np.percentile(values, [2, 98])
        im = ax.imshow(
            values.T,
            origin="lower",
            extent=(x0, x1, y0, y1),
            cmap="viridis",
            aspect="equal",
            vmin=lo,
            vmax=hi,
        )
        ax.contour(xs, ys, np.log1p(density.T), levels=4, colors="0.85", linewidths=0.6)
        for rect in walls:
            ax.add_patch(
                plt.Rectangle(
                    (rect[0], rect[1]),
                    rect[2] - rect[0],
                    rect[3] - rect[1],
                    fill=False,
                    edgecolor="red",
                    lw=0.8,
                )
            )
        ax.set(title=title, xlabel="x", ylabel="y")
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.suptitle(f"maze2d-{maze}: {identity['algo']} (grey contours: log data density; red: walls)")
    fig.tight_layout()
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)

    def mean(where: np.ndarray) -> float | None:
        return float(penalty[where].mean()) if where.any() else None

    return {
        "out": str(out),
        "c_pi": c_pi,
        "penalty_mean_on_data": mean(seen),
        "penalty_mean_off_data": mean(~seen),
        "penalty_mean_corridors": mean(~wall),
        "penalty_mean_inner_walls": mean(wall & ~outer),
        "penalty_mean_outer_walls": mean(wall & outer),
    }


def uncertainty_map_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("policy", help="policy.pt of a PEBL SAC run on maze2d")
    p.add_argument("--dataset", required=True, help="the data set it was trained on")
    p.add_argument("--out", default="results/maze2d/uncertainty_map.png", help="the PNG figure")
    p.add_argument(
        "--resolution", type=int, default=60, help="grid points along each axis of the maze"
    )


def uncertainty_map_main(args: argparse.Namespace) -> int:
    print(json.dumps(uncertainty_map(args.policy, args.dataset, args.out, args.resolution)))
    return 0
