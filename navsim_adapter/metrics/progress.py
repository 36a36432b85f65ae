"""EP: ego progress along the centerline and its normalisation (``pdms.md`` 1.7, 2.2).

Examples:
    >>> import numpy as np
    >>> normalize_progress_v1(np.array([10.0, 5.0]), np.array([1.0, 1.0])).tolist()
    [1.0, 0.5]
    >>> normalize_progress_v1(np.array([4.0, 3.0]), np.array([1.0, 0.0])).tolist()
    [1.0, 0.0]
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString

from navsim_adapter.metrics.boxes import BBox

__all__ = ["normalize_progress_v1", "normalize_progress_v2", "raw_progress"]


def raw_progress(corners: np.ndarray, centerline: LineString | np.ndarray) -> np.ndarray:
    """``[P]`` arc length gained by the ego centre from the first to the last state, >= 0.

    ``centerline``: one line, or ``[P]`` lines (each row's scene's).
    """
    start = shapely.points(corners[:, 0, BBox.CENTER])
    end = shapely.points(corners[:, -1, BBox.CENTER])
    progress = shapely.line_locate_point(centerline, end) - shapely.line_locate_point(
        centerline, start
    )
    return np.clip(progress, 0.0, None)


def normalize_progress_v1(
    raw: np.ndarray, multiplier: np.ndarray, threshold: float = 5.0
) -> np.ndarray:
    """v1.1: masked = raw * (NC * DAC); masked / max if max > threshold, else 1 (0 where masked out).

    The maximum is taken over the last axis (the proposals of one scene); leading axes are scenes.
    """
    masked = raw * multiplier
    best = masked.max(-1, keepdims=True)
    fallback = np.where(multiplier == 0.0, 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(best > threshold, masked / best, fallback)


def normalize_progress_v2(
    raw: np.ndarray, multiplier: np.ndarray, threshold: float = 5.0
) -> np.ndarray:
    """v2: clip(raw / max(raw * multiplier), 0, 1) if that max > threshold, else 1 (last axis)."""
    best = (raw * multiplier).max(-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(best > threshold, np.clip(raw / best, 0.0, 1.0), 1.0)
