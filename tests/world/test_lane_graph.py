import json

import numpy as np
import pytest
import shapely
from shapely.geometry import Point

from bevad.world.lane_graph import MAP_LAYERS, MapError, RoadMap, offset_polyline
from bevad.world.maps import BUILTIN_MAPS, make_map


@pytest.fixture(scope="module", params=sorted(BUILTIN_MAPS))
def road_map(request):
    return make_map(request.param)


def _driving(m):
    return [ln for ln in m.lanes.values() if ln.kind == "driving"]


def test_every_driving_lane_has_successor_and_predecessor(road_map):
    for ln in _driving(road_map):
        assert ln.successors, f"lane {ln.id} is a dead end"
        assert ln.predecessors, f"lane {ln.id} cannot be entered"
        for s in ln.successors:
            assert ln.id in road_map.lanes[s].predecessors
            # successors start where the lane ends
            assert np.linalg.norm(road_map.lanes[s].centerline[0] - ln.centerline[-1]) < 0.05


def test_driving_lane_graph_is_strongly_connected(road_map):
    drv = {ln.id for ln in _driving(road_map)}
    for edges in ("successors", "predecessors"):
        start = next(iter(drv))
        seen, todo = {start}, [start]
        while todo:
            for n in getattr(road_map.lanes[todo.pop()], edges):
                if n not in seen:
                    seen.add(n)
                    todo.append(n)
        assert seen == drv


def test_polygons_are_valid_and_nonempty(road_map):
    for layer in MAP_LAYERS:
        ids, polys, _ = road_map.layer(layer)
        assert len(ids) == len(polys)
        for i, p in zip(ids, polys, strict=True):
            assert p.is_valid and p.area > 0.5, f"{layer} {i}"


def test_connectors_lie_inside_their_intersection(road_map):
    for x in road_map.intersections.values():
        area = x.polygon.buffer(0.01)
        for c in x.connector_ids:
            ln = road_map.lanes[c]
            assert ln.is_connector and ln.intersection_id == x.id
            assert area.contains(shapely.LineString(ln.centerline))


def test_neighbours_are_symmetric_and_parallel(road_map):
    for ln in road_map.lanes.values():
        if ln.left_id is not None:
            left = road_map.lanes[ln.left_id]
            assert left.right_id == ln.id and left.roadblock_id == ln.roadblock_id
            assert abs(ln.project(left.centerline[len(left.centerline) // 2])[1]) > 2.5
        if ln.opposite_id is not None:
            opp = road_map.lanes[ln.opposite_id]
            assert opp.opposite_id == ln.id
            # opposite lanes run the other way
            assert (
                np.dot(ln.centerline[-1] - ln.centerline[0], opp.centerline[-1] - opp.centerline[0])
                < 0
            )


def test_roadblocks_group_their_lanes(road_map):
    for rb in road_map.roadblocks.values():
        assert rb.lane_ids
        for i in rb.lane_ids:
            assert road_map.lanes[i].roadblock_id == rb.id
            assert road_map.lanes[i].is_connector == rb.is_connector


def test_signals_bind_connectors_and_stop_lines(road_map):
    for head in road_map.signals.values():
        assert head.connector_ids
        for c in head.connector_ids:
            assert road_map.lanes[c].is_connector
            assert road_map.lanes[c].intersection_id == head.intersection_id
        assert head.stop_line.shape == (2, 2)
    for lane_id, seg in road_map.stop_lines.items():
        # a stop line sits across the end of its lane
        assert np.linalg.norm(seg.mean(0) - road_map.lanes[lane_id].centerline[-1]) < 0.1


def test_layer_queries_use_strtree():
    m = make_map("town01")
    lane = next(ln for ln in _driving(m) if not ln.is_connector)
    mid = lane.centerline[len(lane.centerline) // 2]
    assert lane.id in m.query("LANE", Point(*mid))
    assert m.is_in_layer(mid, "ROADBLOCK")
    assert not m.is_in_layer(np.array([1e5, 1e5]), "ROADBLOCK")
    near = m.proximal(mid, 50.0)
    assert set(near) == set(MAP_LAYERS) and lane.id in near["LANE"]
    # a junction's centre is on its road (a plain bend's corner point is not: the bend rounds it)
    x = next(x for x in m.intersections.values() if x.n_arms >= 3)
    assert m.is_in_layer(x.center, "INTERSECTION")
    assert m.polygon("INTERSECTION", x.id).equals(x.polygon)
    with pytest.raises(MapError, match="unknown map layer 'DRIVABLE'"):
        m.layer("DRIVABLE")
    with pytest.raises(MapError, match="has no object with id"):
        m.polygon("LANE", -5)
    with pytest.raises(MapError, match="has no lane"):
        m.baseline_path(-5)


def test_closest_lane_prefers_matching_heading():
    m = make_map("town02")
    lane = next(ln for ln in _driving(m) if not ln.is_connector and ln.opposite_id is not None)
    pose = lane.interpolate(lane.length / 2)
    assert m.closest_lane(pose) == lane.id
    # on the centre line both lanes contain the point: the heading decides
    edge = lane.left_boundary[len(lane.left_boundary) // 2]
    assert m.closest_lane(np.array([*edge, pose[2]])) == lane.id
    assert m.closest_lane(np.array([*edge, pose[2] + np.pi])) == lane.opposite_id


def test_map_dict_round_trip_is_json_and_equal():
    m = make_map("town01")
    d = json.loads(json.dumps(m.to_dict()))
    m2 = RoadMap.from_dict(d)
    assert m2.to_dict() == m.to_dict()
    assert set(m2.lanes) == set(m.lanes)
    for layer in MAP_LAYERS:
        a, b = m.layer(layer), m2.layer(layer)
        assert a[0] == b[0]
        assert all(
            p.equals_exact(q, 1e-3) or p.symmetric_difference(q).area < 0.5
            for p, q in zip(a[1], b[1], strict=True)
        )


def test_map_dict_errors_name_the_problem():
    d = make_map("town02").to_dict()
    with pytest.raises(MapError, match="schema_version 99"):
        RoadMap.from_dict({**d, "schema_version": 99})
    broken = dict(d)
    del broken["lanes"]
    with pytest.raises(MapError, match="missing or has a bad field"):
        RoadMap.from_dict(broken)


def test_static_scene_surfaces_and_markings():
    scene = make_map("town01").static_scene()
    surfaces = {s for _, s in scene.polygons}
    styles = {s for _, s in scene.lines}
    assert {
        "offroad",
        "sidewalk",
        "road",
        "intersection",
        "crosswalk",
        "parking",
        "shoulder",
    } <= surfaces
    assert {"white_dashed", "white_solid", "yellow_solid", "stop_line", "kerb"} <= styles
    assert scene.polygons[0][1] == "offroad"
    for xy, _ in scene.polygons + scene.lines:
        assert xy.ndim == 2 and xy.shape[1] == 2


def test_offset_polyline_keeps_distance():
    pts = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 10.0]])
    off = offset_polyline(pts, -1.5)
    assert np.allclose(off[0], [0.0, -1.5])


def _straight_road_map(road_edge: float | None) -> RoadMap:
    """Along +x: a two-way road (lane 0 east, y = -1.75, with a parking strip 1 on its right;
    lane 2 west, y = +1.75) and a one-way lane 3 (east, y = 30)."""
    from bevad.world.lane_graph import Lane, Roadblock

    x = np.linspace(0.0, 100.0, 51)

    def line(y):
        return np.stack([x, np.full_like(x, y)], -1)

    lanes = {
        0: Lane(0, 0, line(-1.75), 3.5, 10.0, right_id=1, opposite_id=2),
        1: Lane(1, 0, line(-4.8), 2.6, 4.0, kind="parking", left_id=0),
        2: Lane(2, 1, line(1.75)[::-1].copy(), 3.5, 10.0, opposite_id=0),
        3: Lane(3, 2, line(30.0), 3.5, 10.0),
    }
    roadblocks = {0: Roadblock(0, [0, 1]), 1: Roadblock(1, [2]), 2: Roadblock(2, [3])}
    meta = {} if road_edge is None else {"road_edge": road_edge}
    return RoadMap("toy", lanes, roadblocks, {}, {}, {}, {}, {}, np.zeros((0, 3)), meta)


def test_road_edge_paves_only_the_outer_edges_of_driving_lanes():
    m = _straight_road_map(1.0)

    def inside(rb, y):
        return m.polygon("ROADBLOCK", rb).contains(Point(50.0, y))

    # westbound lane 2 (y 0 .. 3.5): paved 1 m beyond its right edge (north), none at the centre
    assert inside(1, 3.5 + 0.9) and not inside(1, 3.5 + 1.2)
    assert not inside(1, -0.2)
    # eastbound: its right neighbour is a parking strip, so nothing beyond the strip (y -6.1)
    assert inside(0, -6.0) and not inside(0, -6.3)
    # the one-way lane (y 28.25 .. 31.75) is paved on both sides
    assert inside(2, 31.75 + 0.9) and inside(2, 28.25 - 0.9)
    assert not inside(2, 31.75 + 1.2) and not inside(2, 28.25 - 1.2)
    # the lane polygons themselves (DDC, multiple lanes) are unchanged
    assert m.polygon("LANE", 3).bounds == pytest.approx((0.0, 28.25, 100.0, 31.75))


def test_map_without_road_edge_keeps_the_edge_line_as_road_edge():
    # dicts of logs written before the road edge existed carry no ``road_edge`` in their meta:
    # they rebuild exactly the roads those logs were recorded (and rendered) on
    m = _straight_road_map(None)
    poly = m.polygon("ROADBLOCK", 2)
    assert poly.bounds == pytest.approx((-0.05, 28.2, 100.05, 31.8))


def test_builtin_maps_pave_every_outer_driving_edge(road_map):
    from bevad.world.maps import ROAD_EDGE

    assert road_map.meta["road_edge"] == ROAD_EDGE
    drivable = road_map.drivable_area
    for ln in _driving(road_map):
        if ln.is_connector:
            continue
        mid = len(ln.centerline) // 2
        sides = [(-1.0, ln.right_id is None)]
        sides.append((1.0, ln.left_id is None and ln.opposite_id is None))
        for side, outer in sides:
            if outer:
                edge = offset_polyline(ln.centerline, side * (ln.width / 2 + ROAD_EDGE - 0.1))
                assert drivable.contains(Point(*edge[mid])), f"lane {ln.id} side {side}"


def test_intersections_pave_round_their_connectors(road_map):
    from bevad.world.maps import ROAD_EDGE

    for x in road_map.intersections.values():
        for c in x.connector_ids:
            ring = road_map.lanes[c].polygon.buffer(ROAD_EDGE - 0.1, quad_segs=4)
            assert x.polygon.contains(ring), f"intersection {x.id} connector {c}"


def _min_radius(centerline: np.ndarray) -> float:
    d = np.diff(centerline, axis=0)
    h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    length = np.linalg.norm(d, axis=1)
    kappa = np.abs(np.diff(h)) / ((length[1:] + length[:-1]) / 2)
    return float(1.0 / max(kappa.max(initial=0.0), 1e-9))


def test_plain_bends_are_not_hairpins(road_map):
    from bevad.world.maps import BEND_EDGE_RADIUS

    # the inner road edge of a bend is an arc of >= BEND_EDGE_RADIUS, so no lane through it
    # turns tighter than that less a lane (fanned-out connectors change lanes inside the bend)
    for x in road_map.intersections.values():
        if x.n_arms != 2:
            continue
        for c in x.connector_ids:
            r = _min_radius(road_map.lanes[c].centerline)
            assert r > BEND_EDGE_RADIUS - 1.75, f"bend {x.id} connector {c}: radius {r:.1f} m"
