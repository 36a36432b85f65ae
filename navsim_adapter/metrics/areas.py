"""Ego areas on the map (``pdms.md`` 1.3), DAC (1.5) and DDC (1.6, 2.2).

Examples:
    >>> import numpy as np
    >>> ddc_from_progress(np.array([[0.0] + [0.25] * 40]), np.ones((1, 41), bool)).tolist()
    [0.5]
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from navsim_adapter.map_api import DRIVABLE_TYPES, LANE_TYPES, DrivableMap, MapLayer
from navsim_adapter.metrics.boxes import BBox

__all__ = ["EgoAreas", "dac", "ddc", "ddc_from_progress", "ego_areas"]


@dataclass
class EgoAreas:
    """Per-state map flags, each bool ``[P, T]``."""

    multiple_lanes: np.ndarray
    non_drivable: np.ndarray
    oncoming: np.ndarray
    rear_axle_in_intersection: np.ndarray
    center_in_intersection: np.ndarray


def ego_areas(
    corners: np.ndarray, rear_axle: np.ndarray, drivable: DrivableMap, route_lane_ids: Sequence[str]
) -> EgoAreas:
    """Map flags of ego boxes.

    Args:
        corners: ``[P, T, 5, 2]`` ego corners + centre (:func:`~.boxes.ego_corners`).
        rear_axle: ``[P, T, 2]`` rear-axle positions.
        drivable: the scene's :class:`~navsim_adapter.map_api.DrivableMap`.
        route_lane_ids: on-route lane / lane-connector ids.

    Returns:
        :class:`EgoAreas`.
    """
    p, t = corners.shape[:2]
    pts = np.concatenate([corners, rear_axle[:, :, None]], axis=2)  # [P, T, 6, 2]
    inside = drivable.points_in_polygons(pts.reshape(-1, 2)).reshape(len(drivable), p, t, 6)
    inside = inside.transpose(1, 2, 0, 3)  # [P, T, R, 6]
    lanes = drivable.mask(LANE_TYPES)
    drivable_rows = drivable.mask(DRIVABLE_TYPES)
    on_route = lanes & np.isin(drivable.ids, list(route_lane_ids))
    inter = drivable.mask([MapLayer.INTERSECTION])

    lane_corners = inside[:, :, lanes, :4].sum(-1)  # [P, T, R_lane] corners inside each lane
    multiple = ((lane_corners > 0).sum(-1) > 1) & np.all(lane_corners != 4, axis=-1)
    non_drivable = (inside[:, :, drivable_rows, :4].sum(-2) > 0).sum(-1) < 4
    oncoming = inside[:, :, on_route, BBox.CENTER].sum(-1) == 0
    return EgoAreas(
        multiple_lanes=multiple,
        non_drivable=non_drivable,
        oncoming=oncoming,
        rear_axle_in_intersection=inside[:, :, inter, 5].any(-1),
        center_in_intersection=inside[:, :, inter, BBox.CENTER].any(-1),
    )


def dac(areas: EgoAreas) -> np.ndarray:
    """``[P]`` drivable-area compliance: 0 if any corner leaves the drivable area at any step."""
    return (~areas.non_drivable.any(-1)).astype(np.float64)


def ddc_from_progress(
    progress: np.ndarray,
    oncoming: np.ndarray,
    horizon_steps: int = 10,
    compliance_threshold: float = 2.0,
    violation_threshold: float = 6.0,
) -> np.ndarray:
    """``[P]`` DDC from per-step progress ``[P, T]`` and the oncoming flag ``[P, T]``.

    The progress in oncoming traffic is summed over windows ``t - horizon_steps ... t``
    (11 entries for 1 s at 0.1 s); the maximum gives 1 (< 2 m), 0.5 (< 6 m) or 0.
    """
    masked = np.where(oncoming, progress, 0.0)
    csum = np.concatenate([np.zeros((len(masked), 1)), np.cumsum(masked, axis=1)], axis=1)
    t = np.arange(masked.shape[1])
    start = np.maximum(t - horizon_steps, 0)
    window = csum[:, t + 1] - csum[:, start]
    worst = window.max(axis=1)
    return np.where(
        worst < compliance_threshold, 1.0, np.where(worst < violation_threshold, 0.5, 0.0)
    )


def ddc(corners: np.ndarray, areas: EgoAreas, *, v2: bool = False, **kwargs) -> np.ndarray:
    """``[P]`` driving-direction compliance of ``[P, T, 5, 2]`` ego boxes.

    In v2 (EPDMS) steps whose centre is inside an intersection contribute no progress.
    """
    center = corners[:, :, BBox.CENTER]
    progress = np.zeros(center.shape[:2])
    progress[:, 1:] = np.linalg.norm(np.diff(center, axis=1), axis=-1)
    if v2:
        progress[areas.center_in_intersection] = 0.0
    return ddc_from_progress(progress, areas.oncoming, **kwargs)
