"""bevad.correlation: Pearson, Spearman and the bootstrap on cases worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bevad.correlation import (
    CorrelationError,
    bootstrap_ci,
    correlation_table,
    pearson,
    ranks,
    spearman,
)


def test_pearson_matches_the_hand_computation():
    # dx = dy (permuted) = [-1.5, -0.5, 0.5, 1.5]; sum dx dy = 2.25 - 0.25 - 0.25 + 2.25 = 4;
    # sum dx^2 = sum dy^2 = 5 -> r = 4 / 5
    assert pearson([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(0.8)
    assert pearson([1, 2, 3], [6, 4, 2]) == pytest.approx(-1.0)


def test_spearman_uses_average_ranks_for_ties():
    assert ranks([10.0, 20.0, 20.0, 5.0]).tolist() == [2.0, 3.5, 3.5, 1.0]
    # ranks [1, 2.5, 2.5, 4] vs [1, 2, 3, 4]: dx = [-1.5, 0, 0, 1.5], dy = [-1.5, -.5, .5, 1.5]
    # sum dx dy = 4.5, sum dx^2 = 4.5, sum dy^2 = 5 -> 4.5 / sqrt(22.5)
    assert spearman([1, 2, 2, 3], [1, 2, 3, 4]) == pytest.approx(4.5 / math.sqrt(22.5))
    # monotone but not linear: Spearman 1, Pearson below 1
    x, y = [1, 2, 3, 4, 5], [1, 2, 4, 8, 100]
    assert spearman(x, y) == pytest.approx(1.0)
    assert pearson(x, y) < 0.9


def test_bootstrap_interval_of_a_line_is_a_point():
    lo, hi = bootstrap_ci(
        [1, 2, 3, 4, 5], [3, 5, 7, 9, 11], lambda a, b: pearson(a, b), samples=200
    )
    assert (lo, hi) == (pytest.approx(1.0), pytest.approx(1.0))


def test_bootstrap_interval_of_three_points_by_enumeration():
    # x = [0, 1, 2], y = [0, 2, 1]. Of the 27 ordered resamples 3 are constant (redrawn); the 6
    # permutations give r = 0.5; the 18 with two distinct points give r = +1 for the pairs
    # {0, 1} and {0, 2} (12) and -1 for {1, 2} (6): P(-1) = 0.25 > 0.025, P(+1) = 0.5 > 0.025
    x, y = [0.0, 1.0, 2.0], [0.0, 2.0, 1.0]
    assert pearson(x, y) == pytest.approx(0.5)
    lo, hi = bootstrap_ci(x, y, lambda a, b: pearson(a, b), samples=4000, seed=1)
    assert (lo, hi) == (pytest.approx(-1.0), pytest.approx(1.0))
    _, hi20 = bootstrap_ci(x, y, lambda a, b: pearson(a, b), samples=4000, seed=1, level=0.2)
    assert hi20 == pytest.approx(1.0)  # the 60th percentile: P(r < 1) = 0.5


def test_bootstrap_is_reproducible_for_a_seed():
    rng = np.random.default_rng(3)
    x, y = rng.normal(size=8), rng.normal(size=8)
    a = bootstrap_ci(x, y, lambda a, b: pearson(a, b), samples=300, seed=7)
    b = bootstrap_ci(x, y, lambda a, b: pearson(a, b), samples=300, seed=7)
    assert a == b
    assert a[0] <= pearson(x, y) <= a[1]


def test_correlation_table_rows():
    rows = [
        {"PDMS": 0.9, "L2": 0.5, "DS": 95.0},
        {"PDMS": 0.7, "L2": 1.0, "DS": 80.0},
        {"PDMS": 0.4, "L2": 2.0, "DS": 30.0},
        {"PDMS": 0.6, "L2": 3.0, "DS": 60.0},
    ]
    table = correlation_table(rows, ["PDMS", "L2"], ["DS"], samples=100)
    assert [(t["open"], t["closed"], t["n"]) for t in table] == [("PDMS", "DS", 4), ("L2", "DS", 4)]
    assert table[0]["spearman"] == pytest.approx(1.0)
    assert table[1]["spearman"] == pytest.approx(-0.8)  # ranks [1,2,3,4] vs [4,3,1,2]
    for t in table:
        assert t["pearson_lo"] <= t["pearson"] <= t["pearson_hi"]
        assert t["spearman_lo"] <= t["spearman"] <= t["spearman_hi"]


def test_fewer_than_three_planners_is_an_error():
    with pytest.raises(CorrelationError, match="at least 3 planners, got 2"):
        pearson([1, 2], [3, 4])
    with pytest.raises(CorrelationError, match="PDMS vs DS.*at least 3 planners, got 2"):
        correlation_table([{"PDMS": 1, "DS": 2}, {"PDMS": 2, "DS": 3}], ["PDMS"], ["DS"])


def test_nan_scores_are_an_error_naming_them():
    with pytest.raises(CorrelationError, match=r"positions \[1\] are not finite"):
        spearman([1.0, math.nan, 3.0], [1.0, 2.0, 3.0])
    with pytest.raises(CorrelationError, match=r"positions \[2\] are not finite"):
        bootstrap_ci([1, 2, 3], [1, 2, math.inf], lambda a, b: pearson(a, b))


def test_constant_scores_and_missing_keys_are_errors():
    with pytest.raises(CorrelationError, match="constant"):
        pearson([1, 1, 1], [1, 2, 3])
    with pytest.raises(CorrelationError, match=r"row 1 has no \['DS'\]"):
        correlation_table(
            [{"PDMS": 1, "DS": 1}, {"PDMS": 2}, {"PDMS": 3, "DS": 3}], ["PDMS"], ["DS"]
        )
    with pytest.raises(CorrelationError, match="level must be in"):
        bootstrap_ci([1, 2, 3], [1, 3, 2], lambda a, b: pearson(a, b), level=1.5)
