"""The SAC experts behind the locomotion data sets, as a figure (``experts/curves.png``).

One panel per task whose expert run directory (``pebl train-expert --env mujoco:<task>``)
holds a ``history.json``: the deterministic evaluation return during training (10 episodes
every 10 000 environment steps, ± their standard deviation), the expert-selection
evaluations (50 episodes each) with the chosen expert (the title says where a run ended
early: ``--end-at-checkpoint``), the medium snapshot, and the mean
episode return of D4RL's own -v2 expert and medium files for comparison (their data are
collected with the stochastic policy, the curve with the deterministic one).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pebl.envs.scores import D4RL_V2_DATASET_RETURNS
from pebl.experiments.stats import steps_axis

TASK_ORDER = ("hopper", "walker2d", "halfcheetah")


def _read(path: Path) -> dict | list | None:
    """A JSON record, or None where absent or unreadable (a run still writing it)."""
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def expert_runs(experts: Path) -> list[str]:
    """The tasks with an expert run's learning curve under ``experts``, in table order."""
    present = {p.parent.name for p in experts.glob("*/history.json")}
    return [t for t in TASK_ORDER if t in present] + sorted(present - set(TASK_ORDER))


def mark(
    ax: Any, step: float, value: float, marker: str, size: float, color: str, what: str
) -> None:
    """One chosen policy on the curve, labelled with its return."""
    ax.scatter(
        [step], [value], marker=marker, s=size, color=color, zorder=3, label=f"{what}: {value:.0f}"
    )


def panel_title(task: str, expert: object, last_step: float | None = None) -> str:
    """The task, and where its run ended if it ended before its planned steps
    (``expert.json``'s ``ended_at_step`` and ``planned_steps``), or, for a run without an
    expert yet, that it is running and its last evaluation's step."""
    if isinstance(expert, dict):
        ended, planned = expert.get("ended_at_step"), expert.get("planned_steps")
        if isinstance(ended, int) and isinstance(planned, int) and ended < planned:
            return f"{task} (ended at {ended // 1000}k of {planned // 1000}k steps)"
        return task
    if last_step is not None:
        return f"{task} (running: {int(last_step) // 1000}k steps)"
    return task


def write_expert_curves(experts: Path) -> Path | None:
    """Draw ``experts/curves.png``; None (nothing written) where no run has a curve yet."""
    tasks = expert_runs(experts)
    if not tasks:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from pebl.io import atomic_path

    fig, axes = plt.subplots(1, len(tasks), figsize=(4.8 * len(tasks), 4.6), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        history = _read(experts / task / "history.json")
        points = [h for h in history or [] if isinstance(h, dict) and "eval_return_mean" in h]
        steps = np.array([h["step"] for h in points], dtype=float)
        mean = np.array([h["eval_return_mean"] for h in points], dtype=float)
        std = np.array([h.get("eval_return_std", 0.0) for h in points], dtype=float)
        ax.plot(
            steps,
            mean,
            color="C0",
            lw=1.2,
            marker="o" if len(steps) < 20 else None,  # a young run's few points stay visible
            ms=3,
            label="deterministic evaluation (mean ± std)",
        )
        ax.fill_between(steps, mean - std, mean + std, color="C0", alpha=0.2, lw=0)
        expert = _read(experts / task / "expert.json")
        if isinstance(expert, dict):
            tried = expert.get("candidates") or []
            ax.scatter(
                [c["step"] for c in tried],
                [c["return_mean"] for c in tried],
                s=8,
                color="C1",
                label="expert candidates (50 episodes)",
            )
            chosen = expert.get("chosen") or {}
            if "step" in chosen:
                mark(ax, chosen["step"], chosen["return_mean"], "*", 140, "C3", "expert")
        medium = _read(experts / task / "medium.json")
        if isinstance(medium, dict) and "step" in medium:
            mark(ax, medium["step"], medium["eval_return_mean"], "D", 40, "C2", "medium snapshot")
        for kind, style in (("expert", "--"), ("medium", ":")):
            ref = D4RL_V2_DATASET_RETURNS.get(f"{task}-{kind}")
            if ref is not None:
                ax.axhline(
                    ref, color="grey", lw=0.9, ls=style, label=f"D4RL {kind} data: {ref:.0f}"
                )
        last = float(steps[-1]) if len(steps) else None
        ax.set(title=panel_title(task, expert, last), xlabel="environment steps")
        ax.set(ylabel="episode return")
        ax.set_xlim(left=0)
        steps_axis(ax)
        # below the panel: the hopper curve fills every corner of its own
        ax.legend(fontsize=6.5, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2)
    fig.tight_layout()
    out = experts / "curves.png"
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return out
