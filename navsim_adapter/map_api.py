"""A small nuPlan-style map interface: layers of polygons with string ids, STRtree queries.

The scorer needs only what NAVSIM's ``PDMDrivableMap`` stores (``pdms.md`` 3.7): roadblock,
intersection and carpark polygons, the lane polygons inside the roadblocks and the lane-connector
polygons inside the roadblock connectors, plus lane centerlines (baselines), speed limits and
successor links for PDM-Closed. Both the built-in world's maps and real nuPlan maps are turned
into one :class:`MapAPI`.

Examples:
    >>> from shapely.geometry import box
    >>> m = MapAPI("toy", {MapLayer.ROADBLOCK: {"100": box(0, -4, 50, 4)}})
    >>> m.ids_at(10.0, 0.0, MapLayer.ROADBLOCK)
    ['100']
    >>> m.ids_at(10.0, 9.0, MapLayer.ROADBLOCK)
    []
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon
from shapely.strtree import STRtree

__all__ = ["DrivableMap", "MapAPI", "MapError", "MapLayer", "RowFlags"]


class MapError(ValueError):
    """A map that cannot be used for scoring (unknown layer, bad geometry, missing id)."""


class MapLayer(str, Enum):
    """nuPlan ``SemanticMapLayer`` names used here."""

    LANE = "LANE"
    LANE_CONNECTOR = "LANE_CONNECTOR"
    ROADBLOCK = "ROADBLOCK"
    ROADBLOCK_CONNECTOR = "ROADBLOCK_CONNECTOR"
    INTERSECTION = "INTERSECTION"
    CARPARK_AREA = "CARPARK_AREA"
    CROSSWALK = "CROSSWALK"
    STOP_LINE = "STOP_LINE"
    WALKWAYS = "WALKWAYS"

    @classmethod
    def parse(cls, name: str | MapLayer) -> MapLayer:
        if isinstance(name, MapLayer):
            return name
        try:
            return cls(str(name).upper())
        except ValueError:
            valid = ", ".join(m.value for m in cls)
            raise MapError(f"unknown map layer {name!r}; valid layers: {valid}") from None


@dataclass
class _Layer:
    ids: list[str]
    geoms: np.ndarray  # object array of shapely polygons
    tree: STRtree | None = None
    index: dict[str, int] = field(default_factory=dict)

    def strtree(self) -> STRtree:
        if self.tree is None:
            self.tree = STRtree(self.geoms)
        return self.tree


class MapAPI:
    """Polygons by layer with string ids, lane graph and centerlines.

    Args:
        name: map id (``us-nv-las-vegas-strip``, a world map id, ...).
        layers: ``{layer: {id: Polygon}}``.
        baselines: ``{lane_or_connector_id: LineString}`` centerlines in the driving direction.
        parents: ``{lane_id: roadblock_id, lane_connector_id: roadblock_connector_id}``.
        successors: ``{lane_or_connector_id: [next ids]}``.
        speed_limits: ``{lane_or_connector_id: m/s}``; missing means unknown.
    """

    def __init__(
        self,
        name: str,
        layers: Mapping[MapLayer | str, Mapping[str, Polygon]],
        *,
        baselines: Mapping[str, LineString] | None = None,
        parents: Mapping[str, str] | None = None,
        successors: Mapping[str, Iterable[str]] | None = None,
        speed_limits: Mapping[str, float] | None = None,
    ) -> None:
        self.name = name
        self._layers: dict[MapLayer, _Layer] = {}
        for layer_name, objects in layers.items():
            layer = MapLayer.parse(layer_name)
            ids = [str(i) for i in objects]
            geoms = np.array(list(objects.values()), dtype=object)
            bad = [i for i, g in zip(ids, geoms, strict=True) if not isinstance(g, Polygon)]
            if bad:
                raise MapError(f"map {name!r} layer {layer.value}: ids {bad[:5]} are not Polygons")
            shapely.prepare(geoms)  # point-in-polygon tests reuse the prepared form
            self._layers[layer] = _Layer(ids, geoms, index={i: k for k, i in enumerate(ids)})
        self.baselines = {str(k): v for k, v in (baselines or {}).items()}
        self.parents = {str(k): str(v) for k, v in (parents or {}).items()}
        self.successors = {str(k): [str(s) for s in v] for k, v in (successors or {}).items()}
        self.speed_limits = {str(k): float(v) for k, v in (speed_limits or {}).items()}
        self._drivable: _DrivableIndex | None = None
        self._children: dict[str, list[str]] = {}
        for child, parent in self.parents.items():
            self._children.setdefault(parent, []).append(child)

    def _drivable_index(self) -> _DrivableIndex:
        if getattr(self, "_drivable", None) is None:
            self._drivable = _DrivableIndex(self)
        return self._drivable

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_drivable"] = None  # trees are rebuilt on demand in the receiving process
        state["_layers"] = {
            k: _Layer(v.ids, v.geoms, None, v.index) for k, v in self._layers.items()
        }
        return state

    def __repr__(self) -> str:
        counts = ", ".join(f"{k.value}={len(v.ids)}" for k, v in self._layers.items())
        return f"MapAPI({self.name!r}, {counts})"

    @property
    def layers(self) -> list[MapLayer]:
        return list(self._layers)

    def _layer(self, layer: MapLayer | str) -> _Layer | None:
        return self._layers.get(MapLayer.parse(layer))

    def ids(self, layer: MapLayer | str) -> list[str]:
        """All ids of ``layer`` (empty when the map has no such layer)."""
        data = self._layer(layer)
        return [] if data is None else list(data.ids)

    def polygons(self, layer: MapLayer | str) -> np.ndarray:
        """Object array of the layer's polygons, in the order of :meth:`ids`."""
        data = self._layer(layer)
        return np.empty(0, dtype=object) if data is None else data.geoms

    def get_polygon(self, object_id: str, layer: MapLayer | str) -> Polygon | None:
        """The polygon of ``object_id`` in ``layer``, or None (like nuPlan's ``get_map_object``)."""
        data = self._layer(layer)
        if data is None or str(object_id) not in data.index:
            return None
        return data.geoms[data.index[str(object_id)]]

    def children(self, parent_id: str) -> list[str]:
        """Lanes of a roadblock / lane connectors of a roadblock connector."""
        return list(self._children.get(str(parent_id), []))

    def proximal_ids(self, x: float, y: float, radius: float, layer: MapLayer | str) -> list[str]:
        """Ids whose geometry intersects the square ``x +- radius, y +- radius`` (nuPlan's rule)."""
        data = self._layer(layer)
        if data is None or not data.ids:
            return []
        window = shapely.box(x - radius, y - radius, x + radius, y + radius)
        hits = np.sort(data.strtree().query(window, predicate="intersects"))
        return [data.ids[i] for i in hits]

    def ids_at(self, x: float, y: float, layer: MapLayer | str) -> list[str]:
        """Ids of ``layer`` polygons that contain the point strictly (nuPlan ``is_in_layer``)."""
        data = self._layer(layer)
        if data is None or not data.ids:
            return []
        hits = np.sort(data.strtree().query(shapely.points(x, y), predicate="within"))
        return [data.ids[i] for i in hits]

    # -- serialisation: plain types + WKB, loadable by the restricted unpickler ------------------
    def to_dict(self) -> dict:
        """Plain-type form (WKB bytes for geometry) of the map; inverse of :meth:`from_dict`."""
        return {
            "name": self.name,
            "layers": {
                k.value: {i: shapely.to_wkb(g) for i, g in zip(v.ids, v.geoms, strict=True)}
                for k, v in self._layers.items()
            },
            "baselines": {k: shapely.to_wkb(v) for k, v in self.baselines.items()},
            "parents": dict(self.parents),
            "successors": {k: list(v) for k, v in self.successors.items()},
            "speed_limits": dict(self.speed_limits),
        }

    @classmethod
    def from_dict(cls, data: Mapping) -> MapAPI:
        try:
            layers = {
                k: {i: shapely.from_wkb(g) for i, g in v.items()} for k, v in data["layers"].items()
            }
            return cls(
                data["name"],
                layers,
                baselines={k: shapely.from_wkb(v) for k, v in data.get("baselines", {}).items()},
                parents=data.get("parents"),
                successors=data.get("successors"),
                speed_limits=data.get("speed_limits"),
            )
        except (KeyError, shapely.errors.GEOSException) as err:
            raise MapError(
                f"map dict is malformed ({err!r}); expected MapAPI.to_dict() output"
            ) from err


#: Layer codes of :class:`DrivableMap` rows.
DRIVABLE_TYPES = (MapLayer.ROADBLOCK, MapLayer.INTERSECTION, MapLayer.CARPARK_AREA)
LANE_TYPES = (MapLayer.LANE, MapLayer.LANE_CONNECTOR)
#: Bits of :attr:`RowFlags.code`: what a drivable-map row is.
LANE_BIT, DRIVABLE_BIT, INTERSECTION_BIT = 1, 2, 4


class RowFlags:
    """Per-row type bits and lane rows by id of a drivable index (``ids``, ``types``).

    Computed once per map so that scoring a scene needs no string comparisons: ``code[r]``
    holds :data:`LANE_BIT`, :data:`DRIVABLE_BIT` and :data:`INTERSECTION_BIT`; ``lane_rows``
    maps a lane / lane-connector id to its rows (ids of other layers may repeat it).
    """

    ids: np.ndarray
    types: np.ndarray

    def _set_flags(self) -> None:
        bits = {t.value: LANE_BIT for t in LANE_TYPES}
        for t in DRIVABLE_TYPES:
            bits[t.value] = DRIVABLE_BIT | (INTERSECTION_BIT if t == MapLayer.INTERSECTION else 0)
        code = np.array([bits.get(str(t), 0) for t in self.types], dtype=np.int8)
        self.code = code
        self.bounds = shapely.bounds(self.geoms).reshape(-1, 4)  # [R, 4] xmin, ymin, xmax, ymax
        self.lane_rows: dict[str, list[int]] = {}
        for r in np.nonzero(code & LANE_BIT)[0]:
            self.lane_rows.setdefault(str(self.ids[r]), []).append(int(r))


class _DrivableIndex(RowFlags):
    """Per-map arrays and trees behind :class:`DrivableMap` (built once per map, then cached).

    Every candidate row (roadblock, lane, lane connector, intersection, carpark) has a
    *selector*: the polygon whose proximity decides whether the row is in a scene's map (the
    parent roadblock / roadblock connector for lanes and connectors, itself otherwise).
    """

    def __init__(self, map_api: MapAPI) -> None:
        ids: list[str] = []
        types: list[str] = []
        geoms: list[Polygon] = []
        selector: list[int] = []
        sel_geoms: list[Polygon] = []
        sel_index: dict[tuple[str, str], int] = {}

        def sel(object_id: str, layer: MapLayer) -> int | None:
            key = (layer.value, object_id)
            if key not in sel_index:
                poly = map_api.get_polygon(object_id, layer)
                if poly is None:
                    return None
                sel_index[key] = len(sel_geoms)
                sel_geoms.append(poly)
            return sel_index[key]

        def add(object_id: str, layer: MapLayer, selector_idx: int | None) -> None:
            poly = map_api.get_polygon(object_id, layer)
            if poly is not None and selector_idx is not None:
                ids.append(object_id)
                types.append(layer.value)
                geoms.append(poly)
                selector.append(selector_idx)

        for rb in map_api.ids(MapLayer.ROADBLOCK):
            k = sel(rb, MapLayer.ROADBLOCK)
            add(rb, MapLayer.ROADBLOCK, k)
            for lane in map_api.children(rb):
                add(lane, MapLayer.LANE, k)
        for rbc in map_api.ids(MapLayer.ROADBLOCK_CONNECTOR):
            k = sel(rbc, MapLayer.ROADBLOCK_CONNECTOR)
            for lc in map_api.children(rbc):
                add(lc, MapLayer.LANE_CONNECTOR, k)
        for layer in (MapLayer.INTERSECTION, MapLayer.CARPARK_AREA):
            for obj in map_api.ids(layer):
                add(obj, layer, sel(obj, layer))
        self.ids = np.array(ids, dtype=object)
        self.types = np.array(types, dtype=object)
        self.geoms = np.array(geoms, dtype=object)
        self.selector = np.array(selector, dtype=np.int64)
        self.sel_tree = STRtree(np.array(sel_geoms, dtype=object)) if sel_geoms else None
        self._set_flags()


class DrivableMap:
    """NAVSIM's ``PDMDrivableMap`` around one ego position (``pdms.md`` 3.7).

    Rows are: roadblocks, the lanes of those roadblocks, the lane connectors of the proximal
    roadblock connectors (the connector polygons themselves are not stored), intersections and
    carparks, all within the square window ``radius`` around ``(x, y)``. The map's index (its
    selector tree, row bits and bounding boxes) is built once per map; a scene only selects rows.

    Attributes:
        rows: ``[R]`` rows of the map-wide :attr:`index`. ids: ``[R]`` str ids.
        types: ``[R]`` MapLayer values. geoms: ``[R]`` polygons.
    """

    def __init__(self, map_api: MapAPI, x: float, y: float, radius: float = 100.0) -> None:
        index = map_api._drivable_index()
        self._index = index
        if index.sel_tree is None:
            rows = np.zeros(0, dtype=np.int64)
        else:
            window = shapely.box(x - radius, y - radius, x + radius, y + radius)
            hits = np.zeros(len(index.sel_tree), dtype=bool)
            hits[index.sel_tree.query(window, predicate="intersects")] = True
            rows = np.nonzero(hits[index.selector])[0]
        self.rows = rows
        self.ids = index.ids[rows]
        self.types = index.types[rows]
        self.geoms = index.geoms[rows]

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def index(self):
        """The map-wide row index (:class:`RowFlags`, ``geoms``) behind the rows."""
        return self._index
