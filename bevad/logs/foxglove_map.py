"""The map as one Foxglove ``SceneUpdate`` (``/map/marker``), so the 3D panel shows the roads.

Areas (road, junction, crosswalk, parking, sidewalk, shoulder) come from the renderer's
:class:`~bevad.logs.records.StaticScene` as filled triangles (shapely's constrained Delaunay
triangulation, so concave outlines stay exact), painted markings (lane boundaries, stop lines,
kerbs) as lines, and the lane centre lines and stop-line segments from the map dict
(``RoadMap.to_dict``) as thin lines. Everything sits a few centimetres above z = 0, areas below
markings, and lives forever (one message per log). To keep it small (it is written into every
log) outlines are simplified to 5 cm (invisible at Foxglove's zoom), points carry x and y only
(a primitive's pose carries its height, and protobuf does not store zeros), and every centre
line goes into one line list.

Examples:
    >>> import numpy as np
    >>> from bevad.logs.records import StaticScene
    >>> square = np.array([[0, 0], [4, 0], [4, 4], [0, 4]], float)
    >>> scene = StaticScene([(square, "road")], [(np.array([[0, 2], [4, 2]], float), "white_dashed")])
    >>> ent = map_scene_update(scene, {"lanes": [{"centerline": [[0, 1], [4, 1]]}]}, 0).entities[0]
    >>> len(ent.triangles[0].points) // 3, [len(line.points) for line in ent.lines]
    (2, [2, 2])
"""

from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive

from bevad.logs import schema as S
from bevad.logs.records import StaticScene

__all__ = ["map_scene_update"]

#: surface -> (r, g, b, a, z); off-road is the background grid and is not drawn
_AREAS = {
    "sidewalk": (0.55, 0.55, 0.5, 0.6, 0.01),
    "shoulder": (0.35, 0.35, 0.35, 0.6, 0.015),
    "parking": (0.3, 0.3, 0.4, 0.6, 0.015),
    "road": (0.22, 0.22, 0.25, 0.8, 0.02),
    "intersection": (0.28, 0.25, 0.22, 0.8, 0.025),
    "crosswalk": (0.9, 0.9, 0.9, 0.7, 0.03),
}
#: marking style -> (r, g, b, thickness m)
_MARKINGS = {
    "white_solid": (1.0, 1.0, 1.0, 0.15),
    "white_dashed": (0.85, 0.85, 0.85, 0.12),
    "yellow_solid": (1.0, 0.8, 0.1, 0.15),
    "yellow_dashed": (1.0, 0.8, 0.1, 0.12),
    "stop_line": (1.0, 0.15, 0.15, 0.4),
    "kerb": (0.7, 0.7, 0.65, 0.2),
}
_CENTRE = (0.3, 0.6, 1.0, 0.06)
_TOLERANCE = 0.05  # m: outline simplification


def _triangles(poly: np.ndarray) -> np.ndarray:
    """``[T, 3, 2]`` triangles covering a simple polygon ``[K, 2]`` (empty if degenerate)."""
    import shapely

    shape = shapely.make_valid(shapely.Polygon(poly)).simplify(_TOLERANCE)
    tris = shapely.get_parts(shapely.constrained_delaunay_triangles(shape))
    out = [np.asarray(t.exterior.coords)[:3] for t in tris if t.area > 1e-9]
    return np.asarray(out, float).reshape(-1, 3, 2)


def _colour(r, g, b, a=1.0) -> Color:
    return Color(r=float(r), g=float(g), b=float(b), a=float(a))


def _simplified(xy) -> np.ndarray:
    import shapely

    xy = np.asarray(xy, float).reshape(-1, 2)
    if len(xy) < 3:
        return xy
    return np.asarray(shapely.LineString(xy).simplify(_TOLERANCE).coords)


def _line(ent, points: np.ndarray, rgb, thickness: float, z: float, kind) -> None:
    line = ent.lines.add()
    line.type = kind
    line.thickness, line.scale_invariant = float(thickness), False
    line.pose.orientation.w = 1.0
    line.pose.position.z = z
    line.color.CopyFrom(_colour(*rgb))
    for x, y in np.asarray(points, float).reshape(-1, 2):
        p = line.points.add()
        p.x, p.y = float(x), float(y)


def map_scene_update(scene: StaticScene | None, map_dict: dict | None, ns: int) -> SceneUpdate:
    """One ``SceneUpdate`` entity (frame ``map``, id ``map``) with the map's areas and lines.

    Args:
        scene: the renderer's scene (areas and markings); None leaves them out.
        map_dict: ``RoadMap.to_dict()`` (``lanes[].centerline``, ``stop_lines[].segment``);
            None or other keys leave the centre lines out.
        ns: the entity's timestamp (log time).
    """
    update = SceneUpdate()
    ent = update.entities.add()
    ent.timestamp.FromNanoseconds(int(ns))
    ent.frame_id, ent.id = S.FRAME_MAP, "map"
    if scene is not None:
        by_surface: dict[str, list[np.ndarray]] = {}
        for poly, surface in scene.polygons:
            if surface in _AREAS and len(poly) >= 3:
                by_surface.setdefault(surface, []).append(_triangles(np.asarray(poly, float)))
        for surface, parts in by_surface.items():  # one primitive per surface, in draw order
            r, g, b, a, z = _AREAS[surface]
            tri = TriangleListPrimitive(color=_colour(r, g, b, a))
            tri.pose.orientation.w = 1.0
            tri.pose.position.z = z
            for x, y in np.concatenate(parts).reshape(-1, 2):
                p = tri.points.add()
                p.x, p.y = float(x), float(y)
            ent.triangles.append(tri)
        for xy, style in scene.lines:
            if style in _MARKINGS:
                r, g, b, width = _MARKINGS[style]
                _line(ent, _simplified(xy), (r, g, b), width, 0.04, LinePrimitive.LINE_STRIP)
    lanes = (map_dict or {}).get("lanes", [])
    centres = [_simplified(ln["centerline"]) for ln in lanes if "centerline" in ln]
    if centres:  # one line list (segment pairs) for every centre line: compact
        pairs = np.concatenate([np.stack([c[:-1], c[1:]], 1).reshape(-1, 2) for c in centres])
        _line(ent, pairs, _CENTRE[:3], _CENTRE[3], 0.05, LinePrimitive.LINE_LIST)
    stops = [s["segment"] for s in (map_dict or {}).get("stop_lines", []) if "segment" in s]
    if stops:
        _line(ent, np.asarray(stops, float), (1.0, 0.15, 0.15), 0.4, 0.05, LinePrimitive.LINE_LIST)
    return update
