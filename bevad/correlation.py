"""How well open-loop scores predict closed-loop driving: correlations over planners.

One row per planner holds its open-loop metrics (PDMS, EPDMS, L2, ...) and its closed-loop ones
(DS, SR, RC); :func:`correlation_table` gives, for each open-loop metric against each
closed-loop one, Pearson's r and Spearman's rho over the planners with percentile-bootstrap
confidence intervals (planners resampled with replacement). ``benchmarks/correlation_study.py``
fills the rows (``docs/correlation.md``).

Examples:
    >>> r = pearson([1.0, 2.0, 3.0, 4.0], [1.0, 3.0, 2.0, 4.0])
    >>> round(r, 4)  # cov 1.3333 / (var 1.6667): hand computation in tests/test_correlation.py
    0.8
    >>> spearman([1.0, 2.0, 3.0], [10.0, 30.0, 20.0])
    0.5
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np

__all__ = ["CorrelationError", "bootstrap_ci", "correlation_table", "pearson", "ranks", "spearman"]

#: fewest planners a correlation is computed over
MIN_PLANNERS = 3


class CorrelationError(ValueError):
    """Too few planners, scores that are not finite, or a constant column."""


def _pair(x: Sequence[float], y: Sequence[float], what: str = "") -> tuple[np.ndarray, np.ndarray]:
    xa, ya = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    name = f" ({what})" if what else ""
    if xa.ndim != 1 or xa.shape != ya.shape:
        raise CorrelationError(
            f"correlation{name}: x and y must be 1-D of one length, got {xa.shape} and {ya.shape}"
        )
    if len(xa) < MIN_PLANNERS:
        raise CorrelationError(
            f"correlation{name}: needs at least {MIN_PLANNERS} planners, got {len(xa)}"
        )
    bad = [i for i in range(len(xa)) if not (math.isfinite(xa[i]) and math.isfinite(ya[i]))]
    if bad:
        raise CorrelationError(
            f"correlation{name}: scores at positions {bad} are not finite (NaN or inf); drop "
            "those planners or fix their runs"
        )
    return xa, ya


def _r(xa: np.ndarray, ya: np.ndarray) -> float:
    dx, dy = xa - xa.mean(), ya - ya.mean()
    den = math.sqrt(float(dx @ dx) * float(dy @ dy))
    if den == 0.0:
        return math.nan
    return float(np.clip((dx @ dy) / den, -1.0, 1.0))


def pearson(x: Sequence[float], y: Sequence[float]) -> float:
    """Pearson's r of ``x`` and ``y`` (one value per planner).

    Raises:
        CorrelationError: fewer than 3 values, a NaN/inf, or a constant ``x`` or ``y``.
    """
    xa, ya = _pair(x, y)
    r = _r(xa, ya)
    if math.isnan(r):
        raise CorrelationError("correlation: x or y is constant over the planners")
    return r


def ranks(x: Sequence[float]) -> np.ndarray:
    """Ranks 1..n of ``x``, ties given their average rank (as ``scipy.stats.rankdata``)."""
    xa = np.asarray(x, dtype=np.float64)
    order = np.argsort(xa, kind="mergesort")
    out = np.empty(len(xa))
    sorted_x = xa[order]
    i = 0
    while i < len(xa):
        j = i
        while j + 1 < len(xa) and sorted_x[j + 1] == sorted_x[i]:
            j += 1
        out[order[i : j + 1]] = (i + j) / 2.0 + 1.0
        i = j + 1
    return out


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rho: Pearson's r of the ranks (average ranks for ties).

    Raises:
        CorrelationError: as :func:`pearson`.
    """
    xa, ya = _pair(x, y)
    return pearson(ranks(xa), ranks(ya))


def bootstrap_ci(
    x: Sequence[float],
    y: Sequence[float],
    stat: Callable[[np.ndarray, np.ndarray], float],
    *,
    samples: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap interval of ``stat(x, y)``, planners resampled with replacement.

    A resample whose ``x`` or ``y`` is constant (the statistic undefined) is drawn again, so
    every one of the ``samples`` values is defined.

    Args:
        x: one value per planner.
        y: one value per planner.
        stat: ``stat(x, y) -> float`` on a resample.

    Keyword Args:
        samples: resamples.
        level: confidence level.
        seed: seed of the resampling.

    Returns:
        ``(low, high)``: the ``(1 - level) / 2`` and ``(1 + level) / 2`` quantiles.

    Raises:
        CorrelationError: as :func:`pearson`, or ``level`` outside (0, 1), ``samples`` < 1.
    """
    xa, ya = _pair(x, y)
    if not 0.0 < level < 1.0:
        raise CorrelationError(f"bootstrap_ci: level must be in (0, 1), got {level}")
    if samples < 1:
        raise CorrelationError(f"bootstrap_ci: samples must be >= 1, got {samples}")
    if math.isnan(_r(xa, ya)):
        raise CorrelationError("bootstrap_ci: x or y is constant over the planners")
    rng = np.random.default_rng(seed)
    n, values, draws = len(xa), [], 0
    while len(values) < samples:
        draws += 1
        if draws > 100 * samples:
            raise CorrelationError("bootstrap_ci: almost every resample is constant")
        idx = rng.integers(0, n, n)
        xs, ys = xa[idx], ya[idx]
        if np.all(xs == xs[0]) or np.all(ys == ys[0]):
            continue
        values.append(stat(xs, ys))
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(np.asarray(values), [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def correlation_table(
    rows: Sequence[Mapping[str, float]],
    open_loop: Sequence[str],
    closed_loop: Sequence[str],
    *,
    samples: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> list[dict]:
    """Pearson and Spearman (with bootstrap intervals) of every open- against closed-loop key.

    Args:
        rows: one mapping per planner holding every key of ``open_loop`` and ``closed_loop``.
        open_loop: open-loop metric keys (e.g. ``PDMS``, ``L2_3s``).
        closed_loop: closed-loop metric keys (e.g. ``DS``, ``SR``).

    Keyword Args:
        samples: bootstrap resamples (:func:`bootstrap_ci`).
        level: confidence level of the intervals.
        seed: seed of the resampling.

    Returns:
        One dict per (open, closed) pair: ``open``, ``closed``, ``n``, ``pearson``,
        ``pearson_lo``, ``pearson_hi``, ``spearman``, ``spearman_lo``, ``spearman_hi``.

    Raises:
        CorrelationError: a row without a key, fewer than 3 rows, a NaN score, a constant column.
    """
    for i, row in enumerate(rows):
        missing = [k for k in (*open_loop, *closed_loop) if k not in row]
        if missing:
            raise CorrelationError(f"correlation_table: row {i} has no {missing}")

    def sp(a: np.ndarray, b: np.ndarray) -> float:
        return _r(ranks(a), ranks(b))

    out = []
    for o in open_loop:
        for c in closed_loop:
            x, y = [float(r[o]) for r in rows], [float(r[c]) for r in rows]
            _pair(x, y, f"{o} vs {c}")
            kw = {"samples": samples, "level": level, "seed": seed}
            p_lo, p_hi = bootstrap_ci(x, y, _r, **kw)
            s_lo, s_hi = bootstrap_ci(x, y, sp, **kw)
            out.append(
                {
                    "open": o,
                    "closed": c,
                    "n": len(x),
                    "pearson": pearson(x, y),
                    "pearson_lo": p_lo,
                    "pearson_hi": p_hi,
                    "spearman": spearman(x, y),
                    "spearman_lo": s_lo,
                    "spearman_hi": s_hi,
                }
            )
    return out
