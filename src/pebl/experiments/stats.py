"""Aggregation over seeds: mean and a percentile-bootstrap confidence interval, and how the
result pages write them."""

from __future__ import annotations

from collections.abc import Sequence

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


def format_interval(v: Sequence[float] | None, digits: int = 2) -> str:
    """``mean [low, high]`` of a ``bootstrap_ci`` triple; the mean alone where the interval is
    one point (one seed); a dash for ``None``."""
    if v is None:
        return "—"
    mean, low, high = v
    if low == high:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def steps_text(steps: Sequence[int]) -> str:
    """Gradient-step counts as a heading writes them: ``75 000`` or ``15 000/75 000``."""
    return "/".join(f"{s:,}".replace(",", " ") for s in steps) or "?"
