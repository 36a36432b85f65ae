"""EPDMS-only map metrics: TLC (traffic-light compliance) and LK (lane keeping), ``pdms.md`` 2.2.

Examples:
    >>> import numpy as np
    >>> lane_keeping(np.array([[1.0] * 25]), np.zeros((1, 25), bool)).tolist()
    [0.0]
    >>> lane_keeping(np.array([[1.0] * 19 + [0.0] + [1.0] * 5]), np.zeros((1, 25), bool)).tolist()
    [1.0]
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import shapely
from shapely.geometry import LineString

from navsim_adapter.map_api import MapAPI, MapLayer
from navsim_adapter.metrics.boxes import BBox

__all__ = ["centerline_deviation", "lane_keeping", "red_light_polygons", "traffic_light_compliance"]


def red_light_polygons(
    map_api: MapAPI,
    light_ids: Sequence[str],
    red: np.ndarray,
    route_lane_ids: Sequence[str],
    num_steps: int = 41,
) -> list[list]:
    """Per step, the polygons of on-route lane connectors whose light is red.

    Args:
        map_api: the map.
        light_ids: ``[L]`` lane-connector ids with a signal.
        red: ``[T_tl, L]`` bool red status at 0.1 s (held at the last value past its end).
        route_lane_ids: on-route lane ids.
        num_steps: number of steps to return.
    """
    route = set(route_lane_ids)
    cols = [i for i, lid in enumerate(light_ids) if lid in route]
    polys = {i: map_api.get_polygon(light_ids[i], MapLayer.LANE_CONNECTOR) for i in cols}
    out: list[list] = []
    for t in range(num_steps):
        row = red[min(t, len(red) - 1)] if len(red) else np.zeros(len(light_ids), bool)
        out.append([polys[i] for i in cols if row[i] and polys[i] is not None])
    return out


def traffic_light_compliance(corners: np.ndarray, red_polys: list[list]) -> np.ndarray:
    """``[P]`` TLC: 0 if the ego box intersects a red-light polygon at any step."""
    p, t = corners.shape[:2]
    out = np.ones(p)
    for step in range(min(t, len(red_polys))):
        if not red_polys[step]:
            continue
        ego = shapely.polygons(corners[:, step, :4])
        hit = np.zeros(p, dtype=bool)
        for poly in red_polys[step]:
            hit |= shapely.intersects(ego, poly)
        out[hit] = 0.0
    return out


def centerline_deviation(corners: np.ndarray, centerline: LineString | np.ndarray) -> np.ndarray:
    """``[P, T]`` distance of the ego centre to the centerline (one line, or ``[P]`` lines)."""
    pts = shapely.points(corners[:, :, BBox.CENTER])
    if isinstance(centerline, np.ndarray):
        centerline = centerline[:, None]
    return shapely.distance(pts, centerline)


def lane_keeping(
    deviation: np.ndarray,
    in_intersection: np.ndarray,
    limit: float = 0.5,
    window_s: float = 2.0,
    dt: float = 0.1,
) -> np.ndarray:
    """``[P]`` LK: 0 once ``ceil(window / dt)`` consecutive steps deviate more than ``limit``.

    Intersection steps are skipped: they neither count nor reset the counter.
    """
    need = math.ceil(window_s / dt - 1e-9)
    out = np.ones(len(deviation))
    for p in range(len(deviation)):
        # Drop intersection steps, then look for a run of `need` exceedances.
        exceed = deviation[p][~in_intersection[p]] > limit
        if len(exceed) < need:
            continue
        run = np.convolve(exceed.astype(np.int64), np.ones(need, dtype=np.int64), mode="valid")
        if (run >= need).any():
            out[p] = 0.0
    return out
