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
import shapely

from navsim_adapter.map_api import DRIVABLE_BIT, INTERSECTION_BIT, LANE_BIT, DrivableMap
from navsim_adapter.metrics.boxes import BBox

_ROUTE_BIT = 8  # beside map_api's row bits: the row is an on-route lane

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
    corners: np.ndarray,
    rear_axle: np.ndarray,
    drivable: DrivableMap | Sequence[DrivableMap],
    route_lane_ids: Sequence[str] | Sequence[Sequence[str]],
    scene_of: np.ndarray | None = None,
) -> EgoAreas:
    """Map flags of ego boxes.

    Args:
        corners: ``[P, T, 5, 2]`` ego corners + centre (:func:`~.boxes.ego_corners`).
        rear_axle: ``[P, T, 2]`` rear-axle positions.
        drivable: the scene's :class:`~navsim_adapter.map_api.DrivableMap`; with ``scene_of``
            one per scene.
        route_lane_ids: on-route lane / lane-connector ids; with ``scene_of`` one list per scene.
        scene_of: ``[P]`` scene of each row (several scenes in one call); None: one scene.

    Returns:
        :class:`EgoAreas`.
    """
    if scene_of is None:
        drivable, route_lane_ids = [drivable], [route_lane_ids]  # type: ignore[list-item]
        scene_of = np.zeros(len(corners), dtype=np.int64)
    p, t = corners.shape[:2]
    pts = np.concatenate([corners, rear_axle[:, :, None]], axis=2).reshape(p, t * 6, 2)
    pt, row, code = _inside_pairs(pts, drivable, route_lane_ids, scene_of)
    corner, state = pt % 6, pt // 6  # state: proposal * T + step

    def any_inside(bit: int, which: int) -> np.ndarray:
        """[P, T]: point ``which`` lies in a row with ``bit``."""
        out = np.zeros(p * t, dtype=bool)
        out[state[((code & bit) != 0) & (corner == which)]] = True
        return out.reshape(p, t)

    # Off-road: fewer than 4 corners inside some drivable row.
    on_road = np.zeros(p * t * 6, dtype=bool)
    on_road[pt[((code & DRIVABLE_BIT) != 0) & (corner < 4)]] = True
    non_drivable = on_road.reshape(p, t, 6)[..., :4].sum(-1) < 4
    # Multiple lanes: corners inside more than one lane, and no lane holds all four.
    lane = ((code & LANE_BIT) != 0) & (corner < 4)
    touched = np.zeros(p * t, dtype=np.int64)
    full = np.zeros(p * t, dtype=bool)
    if lane.any():
        key = state[lane] * (int(row.max()) + 1) + row[lane]  # one key per (state, lane row)
        keys, counts = np.unique(key, return_counts=True)
        key_state = keys // (int(row.max()) + 1)
        np.add.at(touched, key_state, 1)
        full[key_state[counts == 4]] = True
    multiple = ((touched > 1) & ~full).reshape(p, t)
    return EgoAreas(
        multiple_lanes=multiple,
        non_drivable=non_drivable,
        oncoming=~any_inside(_ROUTE_BIT, BBox.CENTER),
        rear_axle_in_intersection=any_inside(INTERSECTION_BIT, 5),
        center_in_intersection=any_inside(INTERSECTION_BIT, BBox.CENTER),
    )


def _inside_pairs(
    pts: np.ndarray,
    drivable: Sequence[DrivableMap],
    route_lane_ids: Sequence[Sequence[str]],
    scene_of: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (point, map row) with the point strictly inside the row, for all scenes at once.

    ``pts`` is ``[P, K, 2]``; returns the flat point index (``proposal * K + k``), the map-wide
    row and the row's bits (:class:`~navsim_adapter.map_api.RowFlags` + on-route). Candidates
    are the points inside a window row's bounding box (a broadcast comparison), then one
    elementwise exact test on the prepared polygons of all scenes (``contains_xy`` is strict,
    like NAVSIM's ``shapely.vectorized.contains``; a point strictly inside a polygon is inside
    its bounding box, so no pair is lost).
    """
    k = pts.shape[1]
    flat = pts.reshape(-1, 2)
    found_pt, found_row, found_code, found_geom = [], [], [], []
    for s, (dm, route) in enumerate(zip(drivable, route_lane_ids, strict=True)):
        if len(dm) == 0:
            continue
        index = dm.index
        rows = np.flatnonzero(scene_of == s)
        pt_ids = (rows[:, None] * k + np.arange(k)).reshape(-1)
        xy = flat[pt_ids]
        box = index.bounds[dm.rows]  # [R, 4]
        # Only rows whose box meets the box around all of this scene's points can hold one.
        lo, hi = xy.min(0), xy.max(0)
        near = (
            (box[:, 0] <= hi[0])
            & (box[:, 2] >= lo[0])
            & (box[:, 1] <= hi[1])
            & (box[:, 3] >= lo[1])
        )
        window_rows, box = dm.rows[near], box[near]
        cand = (
            (xy[:, None, 0] >= box[:, 0])
            & (xy[:, None, 0] <= box[:, 2])
            & (xy[:, None, 1] >= box[:, 1])
            & (xy[:, None, 1] <= box[:, 3])
        )
        pt, local = np.nonzero(cand)
        row = window_rows[local]
        code = index.code[row]
        route_rows = [r for lid in route for r in index.lane_rows.get(lid, ())]
        if route_rows:
            code = code | (np.isin(row, route_rows) * _ROUTE_BIT).astype(np.int8)
        found_pt.append(pt_ids[pt])
        found_row.append(row)
        found_code.append(code)
        found_geom.append(index.geoms[row])
    if not found_pt:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, np.zeros(0, dtype=np.int8)
    pt, row = np.concatenate(found_pt), np.concatenate(found_row)
    inside = shapely.contains_xy(np.concatenate(found_geom), flat[pt, 0], flat[pt, 1])
    return pt[inside], row[inside], np.concatenate(found_code)[inside]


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
