"""A map's road and lane centrelines as rasters in a BEV frame.

:class:`MapRaster` rasterises one :class:`~bevad.world.lane_graph.RoadMap` once in the world
frame (drivable area filled, every driving lane's centreline as a 1 m wide band, at
:data:`WORLD_RES` metres a pixel) and cuts the view of any pose out of it with one affine warp,
laid out as the BEV grid lays out its cells (rows along ego x, front first; columns along ego y,
left first; :class:`bevad.modules.bev_encoder.BEVGrid`). ``benchmarks/probe_bev_lanes.py`` reads
it to ask whether learned BEV features carry lane geometry.

Examples:
    >>> from bevad.modules.bev_encoder import BEVGrid
    >>> from bevad.world.maps import make_map
    >>> road = make_map("town01")
    >>> lane = next(l for l in road.lanes.values() if l.kind == "driving" and not l.is_connector)
    >>> pose = pose_on_lane(lane, 0.5)
    >>> view = MapRaster(road).view(pose, BEVGrid(32, 32, (-32.0, 32.0), (-32.0, 32.0)), scale=2)
    >>> view.shape, bool(view[0, 31:33, 31:33].all())  # the ego stands on the road
    ((2, 64, 64), True)
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["LAYERS", "WORLD_RES", "MapRaster", "pose_on_lane"]

#: the raster channels, in order
LAYERS = ("drivable", "centerline")
#: metres per pixel of the world rasters views are cut from
WORLD_RES = 0.25
#: width of the centreline band, metres
CENTERLINE_WIDTH = 1.0


def pose_on_lane(lane, fraction: float) -> np.ndarray:
    """``[4, 4]`` ego-to-world pose on ``lane``'s centreline at ``fraction`` of its length,
    heading along the lane."""
    s = fraction * lane.s[-1]
    k = int(np.clip(np.searchsorted(lane.s, s), 1, len(lane.s) - 1))
    a, b = lane.centerline[k - 1], lane.centerline[k]
    t = (s - lane.s[k - 1]) / max(lane.s[k] - lane.s[k - 1], 1e-9)
    yaw = np.arctan2(*(b - a)[::-1])
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    pose[:2, 3] = a + t * (b - a)
    return pose


class MapRaster:
    """One map rasterised in the world frame; :meth:`view` cuts out a BEV frame's grid.

    Args:
        road_map: the map (:func:`bevad.world.maps.make_map`, or a log's map).
        pad: metres of empty margin around the map's drivable bounds.
    """

    def __init__(self, road_map, pad: float = 50.0):
        x0, y0, x1, y1 = road_map.bounds
        self.origin = np.array([x0 - pad, y0 - pad])
        size = np.ceil((np.array([x1 + pad, y1 + pad]) - self.origin) / WORLD_RES).astype(int)
        drivable = np.zeros((size[1], size[0]), np.uint8)  # rows: world y, columns: world x
        area = road_map.drivable_area
        for poly in getattr(area, "geoms", [area]):
            cv2.fillPoly(drivable, [self._pixels(np.asarray(poly.exterior.coords))], 255)
            for hole in poly.interiors:
                cv2.fillPoly(drivable, [self._pixels(np.asarray(hole.coords))], 0)
        centre = np.zeros_like(drivable)
        band = round(CENTERLINE_WIDTH / WORLD_RES)
        for lane in road_map.lanes.values():
            if lane.kind == "driving":
                cv2.polylines(centre, [self._pixels(lane.centerline)], False, 255, thickness=band)
        self.image = np.stack([drivable, centre], -1)

    def _pixels(self, xy: np.ndarray) -> np.ndarray:
        return np.round((xy[:, :2] - self.origin) / WORLD_RES).astype(np.int32)

    def view(self, frame2world: np.ndarray, grid, scale: int = 1) -> np.ndarray:
        """``[2, H*scale, W*scale]`` bool rasters (:data:`LAYERS`) at the cell centres of ``grid``
        placed at ``frame2world`` (a ``[4, 4]`` pose: the ego's, or an augmented BEV frame's).

        Raises:
            ValueError: for a pose that is not ``[4, 4]`` or a ``scale`` below 1.
        """
        pose = np.asarray(frame2world, np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise ValueError(f"frame2world must be a finite [4, 4] pose, got shape {pose.shape}")
        if int(scale) != scale or scale < 1:
            raise ValueError(f"scale must be an int >= 1 (pixels per cell side), got {scale!r}")
        h, w = grid.height * scale, grid.width * scale
        dx, dy = grid.cell_size[0] / scale, grid.cell_size[1] / scale
        r, t = pose[:2, :2], pose[:2, 3]
        # pixel (col, row) -> frame (x_max - (row + 0.5) dx, y_max - (col + 0.5) dy) -> world
        first = r @ np.array([grid.x_range[1] - 0.5 * dx, grid.y_range[1] - 0.5 * dy]) + t
        m = np.array([
            [-r[0, 1] * dy, -r[0, 0] * dx, first[0] - self.origin[0]],
            [-r[1, 1] * dy, -r[1, 0] * dx, first[1] - self.origin[1]],
        ]) / WORLD_RES  # fmt: skip
        view = cv2.warpAffine(self.image, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        return (view > 127).transpose(2, 0, 1)
