"""The lane graph of a world map and its nuPlan-style layers.

A :class:`RoadMap` holds lanes (centerline polylines with derived boundaries and polygons),
roadblocks grouping parallel lanes, lane connectors inside intersections, intersection, car-park
and crosswalk polygons, traffic lights bound to lane connectors and stop lines. The PDMS scorer
queries it through :meth:`RoadMap.layer` / :meth:`RoadMap.query` with exactly the nuPlan layer
names of ``pdms.md`` 3.7 (``ROADBLOCK``, ``LANE``, ``LANE_CONNECTOR``, ``ROADBLOCK_CONNECTOR``,
``INTERSECTION``, ``CARPARK_AREA``, ``CROSSWALK``); each layer is ids plus shapely polygons with a
shapely 2 ``STRtree``. Maps round-trip through a JSON-able dict with a schema version, which is
what a log stores. Maps are built by :mod:`bevad.world.maps`.

World frame: x east, y north, metres; headings counter-clockwise from +x; right-hand traffic.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union

from bevad.logs.records import StaticScene

__all__ = [
    "MAP_LAYERS",
    "MAP_SCHEMA_VERSION",
    "Crosswalk",
    "Intersection",
    "Lane",
    "MapError",
    "RoadMap",
    "Roadblock",
    "SignalHead",
    "offset_polyline",
    "polyline_headings",
]

MAP_SCHEMA_VERSION = 1
#: The nuPlan map layers the PDMS scorer queries (``pdms.md`` 3.7).
MAP_LAYERS = (
    "ROADBLOCK",
    "ROADBLOCK_CONNECTOR",
    "LANE",
    "LANE_CONNECTOR",
    "INTERSECTION",
    "CARPARK_AREA",
    "CROSSWALK",
)


class MapError(ValueError):
    """A map dict, layer name or id that does not exist or does not fit the schema."""


def polyline_headings(pts: np.ndarray) -> np.ndarray:
    """Heading ``[K]`` at each vertex of a ``[K, 2]`` polyline (central differences)."""
    d = np.gradient(pts, axis=0) if len(pts) > 2 else np.repeat(pts[1:] - pts[:1], len(pts), 0)
    return np.arctan2(d[:, 1], d[:, 0])


def offset_polyline(pts: np.ndarray, offset: float) -> np.ndarray:
    """Shift a ``[K, 2]`` polyline sideways by ``offset`` metres (positive = left).

    Examples:
        >>> offset_polyline(np.array([[0.0, 0.0], [10.0, 0.0]]), 2.0).tolist()
        [[0.0, 2.0], [10.0, 2.0]]
    """
    h = polyline_headings(pts)
    return pts + offset * np.stack([-np.sin(h), np.cos(h)], -1)


@dataclass
class Lane:
    """A lane or lane connector.

    ``left_id`` / ``right_id`` are same-direction neighbours, ``opposite_id`` the adjacent
    oncoming lane across the centre line (used to pass a blocked lane). ``turn`` is ``left``,
    ``right`` or ``straight`` for connectors and ``none`` for lanes. ``kind`` is ``driving``,
    ``parking`` or ``shoulder``; ``ramp`` is ``on``, ``off`` or empty.
    """

    id: int
    roadblock_id: int
    centerline: np.ndarray  # [K, 2]
    width: float
    speed_limit: float
    kind: str = "driving"
    is_connector: bool = False
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    left_id: int | None = None
    right_id: int | None = None
    opposite_id: int | None = None
    turn: str = "none"
    intersection_id: int | None = None
    ramp: str = ""
    road_id: int = -1
    yield_to: list[int] = field(default_factory=list)  # connectors/lanes with priority over this

    @cached_property
    def s(self) -> np.ndarray:
        """Arc length ``[K]`` at each centerline vertex."""
        seg = np.linalg.norm(np.diff(self.centerline, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @cached_property
    def headings(self) -> np.ndarray:
        return polyline_headings(self.centerline)

    @cached_property
    def left_boundary(self) -> np.ndarray:
        return offset_polyline(self.centerline, self.width / 2)

    @cached_property
    def right_boundary(self) -> np.ndarray:
        return offset_polyline(self.centerline, -self.width / 2)

    @cached_property
    def polygon(self) -> Polygon:
        poly = Polygon(np.concatenate([self.left_boundary, self.right_boundary[::-1]]))
        if not poly.is_valid:  # a tight turn folds the inner boundary: buffer the centerline
            poly = self.line.buffer(self.width / 2, cap_style="flat", quad_segs=2)
        return poly

    @cached_property
    def line(self) -> LineString:
        return LineString(self.centerline)

    @cached_property
    def _fast(self) -> tuple[list[float], list[tuple[float, float, float, float, float]]]:
        seg = [
            (
                float(a[0]),
                float(a[1]),
                float(b[0] - a[0]),
                float(b[1] - a[1]),
                math.atan2(b[1] - a[1], b[0] - a[0]),
            )
            for a, b in zip(self.centerline[:-1], self.centerline[1:], strict=True)
        ]
        return self.s.tolist(), seg

    def interpolate(self, s: float | np.ndarray) -> np.ndarray:
        """Poses ``[..., 3]`` (x, y, heading) at arc length(s) ``s`` (clamped to the lane)."""
        if np.ndim(s) == 0:  # the hot path of the traffic update: plain floats
            cum, seg = self._fast
            q = min(max(float(s), 0.0), cum[-1])
            i = min(max(bisect.bisect_right(cum, q) - 1, 0), len(seg) - 1)
            x, y, dx, dy, h = seg[i]
            u = (q - cum[i]) / max(cum[i + 1] - cum[i], 1e-12)
            return np.array([x + u * dx, y + u * dy, h])
        s = np.clip(s, 0.0, self.length)
        x = np.interp(s, self.s, self.centerline[:, 0])
        y = np.interp(s, self.s, self.centerline[:, 1])
        i = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 2)
        d = self.centerline[i + 1] - self.centerline[i]
        return np.stack([x, y, np.arctan2(d[..., 1], d[..., 0])], -1)

    def project(self, xy: np.ndarray) -> tuple[float, float]:
        """Arc length and signed lateral offset (left positive) of point ``xy`` ``[2]``."""
        s = float(self.line.project(Point(xy[0], xy[1])))
        p = self.interpolate(s)
        d = (xy[1] - p[1]) * np.cos(p[2]) - (xy[0] - p[0]) * np.sin(p[2])
        return s, float(d)


@dataclass
class Roadblock:
    """Parallel same-direction lanes (or the connectors between two roadblocks)."""

    id: int
    lane_ids: list[int]
    is_connector: bool = False
    intersection_id: int | None = None
    polygon: Polygon | None = None


@dataclass
class Intersection:
    """A junction: ``control`` is ``signal``, ``stop`` or ``none`` (a bend)."""

    id: int
    center: np.ndarray  # [2]
    control: str
    connector_ids: list[int]
    polygon: Polygon
    n_arms: int = 0


@dataclass
class SignalHead:
    """A traffic light: the connectors it controls, its stop line and its phase in the cycle."""

    id: int
    intersection_id: int
    connector_ids: list[int]
    position: np.ndarray  # [3]
    stop_line: np.ndarray  # [2, 2]
    phase: int
    n_phases: int
    green: float = 10.0
    yellow: float = 3.0
    all_red: float = 1.5
    offset: float = 0.0

    def state(self, t: float) -> str:
        """``red`` / ``yellow`` / ``green`` at simulation time ``t`` seconds.

        Examples:
            >>> head = SignalHead(0, 0, [], np.zeros(3), np.zeros((2, 2)), phase=1, n_phases=2)
            >>> [head.state(t) for t in (0.0, 15.0, 25.5, 28.0)]
            ['red', 'green', 'yellow', 'red']
        """
        slot = self.green + self.yellow + self.all_red
        local = (t + self.offset) % (slot * self.n_phases) - self.phase * slot
        if 0.0 <= local < self.green:
            return "green"
        if self.green <= local < self.green + self.yellow:
            return "yellow"
        return "red"


@dataclass
class Crosswalk:
    id: int
    polygon: Polygon
    intersection_id: int | None = None


def _poly_to_list(poly: Polygon) -> list[list[float]]:
    return np.asarray(poly.exterior.coords)[:-1].round(4).tolist()


class RoadMap:
    """A world map: the lane graph, its layers, signals and stop signs.

    Args:
        map_id: name of the map (``town01`` ...).
        lanes: every lane and connector by id.
        roadblocks: roadblocks and roadblock connectors by id.
        intersections: junctions by id.
        signals: traffic lights by id.
        crosswalks: crosswalks by id.
        carparks: car-park (parking strip) polygons by id.
        stop_lines: ``lane_id -> [2, 2]`` stop line at the end of a lane entering a controlled
            junction.
        stop_signs: ``[S, 3]`` (x, y, facing heading) of stop-sign posts.
        meta: free generator facts (seed, config).
    """

    def __init__(
        self,
        map_id: str,
        lanes: dict[int, Lane],
        roadblocks: dict[int, Roadblock],
        intersections: dict[int, Intersection],
        signals: dict[int, SignalHead],
        crosswalks: dict[int, Crosswalk],
        carparks: dict[int, Polygon],
        stop_lines: dict[int, np.ndarray],
        stop_signs: np.ndarray,
        meta: dict[str, Any] | None = None,
    ):
        self.map_id = map_id
        self.lanes = lanes
        self.roadblocks = roadblocks
        self.intersections = intersections
        self.signals = signals
        self.crosswalks = crosswalks
        self.carparks = carparks
        self.stop_lines = stop_lines
        self.stop_signs = np.asarray(stop_signs, dtype=np.float64).reshape(-1, 3)
        self.meta = dict(meta or {})
        for rb in self.roadblocks.values():
            if rb.polygon is None:
                rb.polygon = self._roadblock_polygon(rb)
        self.signal_of_connector = {c: h.id for h in signals.values() for c in h.connector_ids}
        self._layers: dict[str, tuple[list[int], list[Any], shapely.STRtree]] = {}
        self._all_lanes: tuple[list[int], shapely.STRtree] | None = None

    # --- layers --------------------------------------------------------------------------------
    def _roadblock_polygon(self, rb: Roadblock) -> Polygon:
        parts = [self.lanes[i].polygon.buffer(0.05) for i in rb.lane_ids]
        edge = float(self.meta.get("road_edge", 0.0))
        if edge > 0.0 and not rb.is_connector:
            parts += [
                strip.buffer(0.05) for i in rb.lane_ids for strip in self._edge_strips(i, edge)
            ]
        poly = unary_union(parts)
        return poly if isinstance(poly, Polygon) else poly.convex_hull

    def _edge_strips(self, lane_id: int, edge: float) -> list[Polygon]:
        """Paved strips ``edge`` wide beyond a driving lane's outer edges (the road's edge).

        A driving lane is outermost on its right when no lane (driving, parking or shoulder) is
        to its right, and on its left when it has neither a left neighbour nor an oncoming lane
        (one-way roads, the ramps). Parking and shoulder strips are margin enough themselves.
        """
        ln = self.lanes[lane_id]
        if ln.kind != "driving":
            return []
        out = []
        for side, outer in (
            (-1.0, ln.right_id is None),
            (1.0, ln.left_id is None and ln.opposite_id is None),
        ):
            if not outer:
                continue
            inner = offset_polyline(ln.centerline, side * ln.width / 2)
            far = offset_polyline(ln.centerline, side * (ln.width / 2 + edge))
            strip = Polygon(np.concatenate([inner, far[::-1]]))
            if not strip.is_valid:  # a tight bend folds the offset line
                strip = strip.buffer(0)
            out.append(strip)
        return out

    def _layer_items(self, layer: str) -> tuple[list[int], list[Any]]:
        if layer == "LANE":
            items = [(i, ln.polygon) for i, ln in self.lanes.items() if not ln.is_connector]
        elif layer == "LANE_CONNECTOR":
            items = [(i, ln.polygon) for i, ln in self.lanes.items() if ln.is_connector]
        elif layer == "ROADBLOCK":
            items = [(i, r.polygon) for i, r in self.roadblocks.items() if not r.is_connector]
        elif layer == "ROADBLOCK_CONNECTOR":
            items = [(i, r.polygon) for i, r in self.roadblocks.items() if r.is_connector]
        elif layer == "INTERSECTION":
            items = [(i, x.polygon) for i, x in self.intersections.items()]
        elif layer == "CARPARK_AREA":
            items = list(self.carparks.items())
        elif layer == "CROSSWALK":
            items = [(i, c.polygon) for i, c in self.crosswalks.items()]
        else:
            raise MapError(f"unknown map layer {layer!r}; expected one of {list(MAP_LAYERS)}")
        return [i for i, _ in items], [p for _, p in items]

    def layer(self, layer: str) -> tuple[list[int], list[Polygon], shapely.STRtree]:
        """``(ids, polygons, STRtree)`` of one of :data:`MAP_LAYERS` (built once, cached)."""
        if layer not in self._layers:
            ids, polys = self._layer_items(layer)
            self._layers[layer] = (ids, polys, shapely.STRtree(polys))
        return self._layers[layer]

    def lanes_touching(self, geometry: Any) -> list[int]:
        """Lanes and lane connectors whose polygon intersects ``geometry`` (one STRtree query)."""
        if self._all_lanes is None:
            ids = list(self.lanes)
            self._all_lanes = (ids, shapely.STRtree([self.lanes[i].polygon for i in ids]))
        ids, tree = self._all_lanes
        return [ids[k] for k in tree.query(geometry, predicate="intersects")]

    def query(self, layer: str, geometry: Any, predicate: str | None = "intersects") -> list[int]:
        """Ids of ``layer`` objects whose polygon meets ``geometry`` (STRtree query)."""
        ids, _, tree = self.layer(layer)
        return [ids[k] for k in tree.query(geometry, predicate=predicate)]

    def proximal(self, xy: np.ndarray, radius: float, layers: tuple[str, ...] = MAP_LAYERS):
        """nuPlan ``get_proximal_map_objects``: ``{layer: ids}`` within ``radius`` of ``xy``."""
        disc = Point(float(xy[0]), float(xy[1])).buffer(radius, quad_segs=4)
        return {name: self.query(name, disc) for name in layers}

    def is_in_layer(self, xy: np.ndarray, layer: str) -> bool:
        """Whether point ``xy`` lies within a polygon of ``layer``."""
        return bool(self.query(layer, Point(float(xy[0]), float(xy[1])), "within"))

    def polygon(self, layer: str, object_id: int) -> Polygon:
        """The polygon of one object of ``layer``."""
        ids, polys, _ = self.layer(layer)
        try:
            return polys[ids.index(object_id)]
        except ValueError:
            raise MapError(f"{layer} has no object with id {object_id}") from None

    def baseline_path(self, lane_id: int) -> np.ndarray:
        """Centerline ``[K, 2]`` of a lane or connector (nuPlan ``baseline_path``)."""
        if lane_id not in self.lanes:
            raise MapError(f"map {self.map_id} has no lane {lane_id}")
        return self.lanes[lane_id].centerline

    @cached_property
    def drivable_area(self):
        """Union of ROADBLOCK, ROADBLOCK_CONNECTOR, INTERSECTION and CARPARK_AREA polygons."""
        polys = [r.polygon for r in self.roadblocks.values()]
        polys += [x.polygon for x in self.intersections.values()] + list(self.carparks.values())
        return unary_union(polys)

    @cached_property
    def bounds(self) -> tuple[float, float, float, float]:
        return tuple(float(v) for v in self.drivable_area.bounds)

    def lanes_at(self, xy: np.ndarray, driving_only: bool = True) -> list[int]:
        """Lanes and connectors whose polygon contains ``xy``."""
        pt = Point(float(xy[0]), float(xy[1]))
        out = self.query("LANE", pt) + self.query("LANE_CONNECTOR", pt)
        return [i for i in out if not driving_only or self.lanes[i].kind == "driving"]

    def closest_lane(self, pose: np.ndarray, driving_only: bool = True) -> int:
        """The lane under (or nearest to) ``pose`` ``[3]`` with the smallest heading error."""
        cands = self.lanes_at(pose[:2], driving_only)
        if not cands:
            ids, _, tree = self.layer("LANE")
            cands = [ids[int(tree.nearest(Point(float(pose[0]), float(pose[1]))))]]

        def err(i: int) -> float:
            s, _ = self.lanes[i].project(pose[:2])
            h = self.lanes[i].interpolate(s)[2]
            return abs((pose[2] - h + np.pi) % (2 * np.pi) - np.pi)

        return min(cands, key=err)

    # --- serialisation -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict (``schema_version`` :data:`MAP_SCHEMA_VERSION`) that :meth:`from_dict` reads."""
        lanes = []
        for ln in self.lanes.values():
            lanes.append(
                {
                    "id": ln.id,
                    "roadblock_id": ln.roadblock_id,
                    "centerline": ln.centerline.round(4).tolist(),
                    "width": ln.width,
                    "speed_limit": ln.speed_limit,
                    "kind": ln.kind,
                    "is_connector": ln.is_connector,
                    "successors": ln.successors,
                    "predecessors": ln.predecessors,
                    "left_id": ln.left_id,
                    "right_id": ln.right_id,
                    "opposite_id": ln.opposite_id,
                    "turn": ln.turn,
                    "intersection_id": ln.intersection_id,
                    "ramp": ln.ramp,
                    "road_id": ln.road_id,
                    "yield_to": ln.yield_to,
                }
            )
        return {
            "schema_version": MAP_SCHEMA_VERSION,
            "map_id": self.map_id,
            "meta": self.meta,
            "lanes": lanes,
            "roadblocks": [
                {
                    "id": r.id,
                    "lane_ids": r.lane_ids,
                    "is_connector": r.is_connector,
                    "intersection_id": r.intersection_id,
                }
                for r in self.roadblocks.values()
            ],
            "intersections": [
                {
                    "id": x.id,
                    "center": x.center.tolist(),
                    "control": x.control,
                    "connector_ids": x.connector_ids,
                    "polygon": _poly_to_list(x.polygon),
                    "n_arms": x.n_arms,
                }
                for x in self.intersections.values()
            ],
            "signals": [
                {
                    "id": h.id,
                    "intersection_id": h.intersection_id,
                    "connector_ids": h.connector_ids,
                    "position": h.position.tolist(),
                    "stop_line": h.stop_line.tolist(),
                    "phase": h.phase,
                    "n_phases": h.n_phases,
                    "green": h.green,
                    "yellow": h.yellow,
                    "all_red": h.all_red,
                    "offset": h.offset,
                }
                for h in self.signals.values()
            ],
            "crosswalks": [
                {
                    "id": c.id,
                    "polygon": _poly_to_list(c.polygon),
                    "intersection_id": c.intersection_id,
                }
                for c in self.crosswalks.values()
            ],
            "carparks": [{"id": i, "polygon": _poly_to_list(p)} for i, p in self.carparks.items()],
            "stop_lines": [
                {"lane_id": i, "segment": s.tolist()} for i, s in self.stop_lines.items()
            ],
            "stop_signs": self.stop_signs.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RoadMap:
        """Rebuild a map from :meth:`to_dict` output.

        Raises:
            MapError: if the schema version is not :data:`MAP_SCHEMA_VERSION` or a field is missing.
        """
        version = data.get("schema_version") if isinstance(data, dict) else None
        if version != MAP_SCHEMA_VERSION:
            raise MapError(
                f"map dict has schema_version {version!r}; this bevad reads version "
                f"{MAP_SCHEMA_VERSION} (re-collect the log or upgrade bevad)"
            )
        try:
            lanes = {}
            for d in data["lanes"]:
                d = dict(d)
                d["centerline"] = np.asarray(d["centerline"], dtype=np.float64)
                lanes[d["id"]] = Lane(**d)
            roadblocks = {d["id"]: Roadblock(**d) for d in data["roadblocks"]}
            inters = {}
            for d in data["intersections"]:
                d = dict(d)
                d["center"] = np.asarray(d["center"])
                d["polygon"] = Polygon(d["polygon"])
                inters[d["id"]] = Intersection(**d)
            signals = {}
            for d in data["signals"]:
                d = dict(d)
                d["position"] = np.asarray(d["position"])
                d["stop_line"] = np.asarray(d["stop_line"])
                signals[d["id"]] = SignalHead(**d)
            crosswalks = {
                d["id"]: Crosswalk(d["id"], Polygon(d["polygon"]), d["intersection_id"])
                for d in data["crosswalks"]
            }
            carparks = {d["id"]: Polygon(d["polygon"]) for d in data["carparks"]}
            stop_lines = {d["lane_id"]: np.asarray(d["segment"]) for d in data["stop_lines"]}
            return cls(
                data["map_id"],
                lanes,
                roadblocks,
                inters,
                signals,
                crosswalks,
                carparks,
                stop_lines,
                np.asarray(data["stop_signs"]),
                data.get("meta"),
            )
        except (KeyError, TypeError) as err:
            raise MapError(f"map dict is missing or has a bad field: {err}") from err

    # --- rendering -----------------------------------------------------------------------------
    def static_scene(self) -> StaticScene:
        """Ground polygons and painted markings for the renderer (see :class:`StaticScene`)."""
        scene = StaticScene()
        x0, y0, x1, y1 = self.bounds
        pad = 200.0
        ground = np.array(
            [[x0 - pad, y0 - pad], [x1 + pad, y0 - pad], [x1 + pad, y1 + pad], [x0 - pad, y1 + pad]]
        )
        scene.polygons.append((ground, "offroad"))
        urban = [r.polygon for r in self.roadblocks.values() if not self._is_highway(r)]
        urban += [x.polygon for x in self.intersections.values()]
        for poly in _polygons(unary_union(urban).buffer(3.0)):
            scene.polygons.append((np.asarray(poly.exterior.coords), "sidewalk"))
        for poly in _polygons(self.drivable_area):
            scene.polygons.append((np.asarray(poly.exterior.coords), "road"))
        # the blocks enclosed by a ring of roads are holes of the drivable area: paint them back
        # as a 3 m sidewalk rim around off-road ground (the renderer fills exteriors only)
        for poly in _polygons(self.drivable_area):
            for ring in poly.interiors:
                block = Polygon(ring)
                scene.polygons.append((np.asarray(block.exterior.coords), "sidewalk"))
                for inner in _polygons(block.buffer(-3.0)):
                    scene.polygons.append((np.asarray(inner.exterior.coords), "offroad"))
        for ln in self.lanes.values():
            if ln.kind in ("parking", "shoulder"):
                scene.polygons.append((np.asarray(ln.polygon.exterior.coords), ln.kind))
        for x in self.intersections.values():
            scene.polygons.append((np.asarray(x.polygon.exterior.coords), "intersection"))
        for c in self.crosswalks.values():
            scene.polygons.append((np.asarray(c.polygon.exterior.coords), "crosswalk"))
        for ln in self.lanes.values():
            if ln.is_connector:
                continue
            if ln.kind == "driving" and ln.left_id is not None:
                scene.lines.append((ln.left_boundary, "white_dashed"))
            elif ln.kind == "driving" and ln.opposite_id is not None:
                scene.lines.append((ln.left_boundary, "yellow_solid"))
            elif ln.kind == "driving":
                scene.lines.append((ln.left_boundary, "white_solid"))
            if ln.right_id is None or ln.kind != "driving":
                scene.lines.append((ln.right_boundary, "white_solid"))
        for seg in self.stop_lines.values():
            scene.lines.append((np.asarray(seg), "stop_line"))
        for poly in _polygons(self.drivable_area):
            scene.lines.append((np.asarray(poly.exterior.coords), "kerb"))
        return scene

    def _is_highway(self, rb: Roadblock) -> bool:
        return any(self.lanes[i].speed_limit > 20.0 for i in rb.lane_ids)


def _polygons(geom) -> list[Polygon]:
    if isinstance(geom, Polygon):
        return [geom]
    return [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon)]
