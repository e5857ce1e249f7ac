"""Aggregation over seeds: mean and a percentile-bootstrap confidence interval, and how the
result pages and figures write them."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt


def bootstrap_ci(
    values: npt.ArrayLike, confidence: float = 0.95, resamples: int = 10_000, seed: int = 0
) -> tuple[float, float, float]:
    """(mean, low, high) of the mean of ``values``; a single value gives (v, v, v)."""
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        return float("nan"), float("nan"), float("nan")
    if x.size == 1:
        return float(x[0]), float(x[0]), float(x[0])
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(resamples, x.size))].mean(1)
    alpha = (1 - confidence) / 2
    return float(x.mean()), float(np.quantile(means, alpha)), float(np.quantile(means, 1 - alpha))


def format_interval(v: Sequence[float] | None, digits: int = 2, signed: bool = False) -> str:
    """``mean [low, high]`` of a ``bootstrap_ci`` triple; the mean alone where the interval is
    one point (one seed); a dash for ``None``. ``signed``: every number with its sign (a
    difference such as an over-estimation)."""
    if v is None:
        return "—"
    mean, low, high = v
    form = f"{'+' if signed else ''}.{digits}f"
    if low == high:
        return f"{mean:{form}}"
    return f"{mean:{form}} [{low:{form}}, {high:{form}}]"


def steps_text(steps: Sequence[int]) -> str:
    """Gradient-step counts as a heading writes them: ``75 000`` or ``15 000/75 000``."""
    return "/".join(f"{s:,}".replace(",", " ") for s in steps) or "?"


def steps_axis(ax: Any) -> None:
    """Label a matplotlib axis's x ticks of steps (gradient or environment) in thousands
    (``10k``, ``1.5k``): five-digit numbers run into each other on a panel a few inches wide."""
    from matplotlib.ticker import FuncFormatter

    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}k" if x else "0"))


def figure_legend(fig: Any, axes: Any, inches: float) -> None:
    """One legend for a figure's panels, in the rightmost ``inches`` of the figure (each
    label once, in order of first appearance), so it covers no panel's data; the panels
    take the rest of the width."""
    handles: dict[str, Any] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(label, handle)
    if handles:
        fig.legend(handles.values(), handles.keys(), loc="center right", fontsize=8)
    fig.tight_layout(rect=(0, 0, 1 - inches / fig.get_figwidth() if handles else 1, 1))


def seed_band(
    ax: Any,
    curves: Sequence[Mapping[int, float | None]],
    color: str,
    label: str,
    linestyle: str = "-",
    count_in_label: bool = True,
) -> int:
    """One algorithm's curves over seeds (step -> value each) as one line, their mean at the
    steps every seed has, in a band from the lowest to the highest seed (several seeds);
    ``label`` gets the seed count unless ``count_in_label`` is off (a legend shared by panels
    whose counts differ); a missing value (None) is a gap. Returns the number of seeds."""
    if not curves:
        return 0
    steps = sorted(set.intersection(*(set(c) for c in curves)))
    values = np.array([[c[s] for s in steps] for c in curves], dtype=float)
    n = len(curves)
    ax.plot(
        steps,
        values.mean(0),
        color=color,
        linestyle=linestyle,
        label=f"{label} ({n} seed{'s' if n > 1 else ''})" if count_in_label else label,
    )
    if n > 1:
        ax.fill_between(steps, values.min(0), values.max(0), color=color, alpha=0.2, lw=0)
    return n
