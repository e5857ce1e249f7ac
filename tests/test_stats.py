"""Aggregation helpers of the result pages and figures (experiments/stats.py)."""

import numpy as np
import pytest

from pebl.experiments.stats import (
    bootstrap_ci,
    figure_legend,
    format_interval,
    seed_band,
    steps_axis,
    steps_text,
)


def test_bootstrap_of_one_value_is_that_point_and_of_several_brackets_the_mean():
    assert bootstrap_ci([3.0]) == (3.0, 3.0, 3.0)
    mean, low, high = bootstrap_ci([1.0, 2.0, 6.0])
    assert mean == 3.0 and 1.0 <= low < mean < high <= 6.0
    assert format_interval((3.0, 3.0, 3.0)) == "3.00"
    assert format_interval((0.31, 0.31, 0.31), signed=True) == "+0.31"
    assert format_interval((-0.5, -1.0, 0.25), signed=True) == "-0.50 [-1.00, +0.25]"
    assert steps_text([15_000, 75_000]) == "15 000/75 000"


def test_seed_band_draws_the_mean_at_shared_steps_inside_the_seeds_range():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    seeds = [{0: 1.0, 10: 3.0, 20: 5.0}, {0: 3.0, 10: 5.0}]  # the second lacks step 20
    seed_band(ax, seeds, "C0", "pebl_sac")
    (line,) = ax.get_lines()
    assert list(line.get_xdata()) == [0, 10] and list(line.get_ydata()) == [2.0, 4.0]
    assert line.get_label() == "pebl_sac (2 seeds)"
    band = ax.collections[0].get_paths()[0].vertices
    assert band[:, 1].min() == pytest.approx(1.0) and band[:, 1].max() == pytest.approx(5.0)
    seed_band(ax, [{0: None, 10: 2.0}], "C1", "bc")  # one seed: a line, no band; None a gap
    assert ax.get_lines()[1].get_label() == "bc (1 seed)" and len(ax.collections) == 1
    assert np.isnan(ax.get_lines()[1].get_ydata()[0])
    steps_axis(ax)
    assert ax.xaxis.get_major_formatter()(15_000, 0) == "15k"
    plt.close(fig)


def test_figure_legend_names_each_label_once_right_of_the_panels():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8, 3))
    axes[0].plot([0, 1], [0, 1], label="BC")
    axes[0].plot([0, 1], [1, 0], label="DDQN")
    axes[1].plot([0, 1], [0, 2], label="DDQN")
    axes[1].plot([0, 1], [2, 0], label="BCQ")
    figure_legend(fig, axes, inches=2.0)  # a quarter of the 8-inch figure
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["BC", "DDQN", "BCQ"]
    assert not any(ax.get_legend() for ax in axes)  # no legend inside a panel
    assert max(ax.get_position().x1 for ax in axes) <= 0.75 + 1e-6
    plt.close(fig)
