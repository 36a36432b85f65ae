import numpy as np
import pytest

from bevad.world.lane_graph import MapError
from bevad.world.maps import make_map
from bevad.world.path import CHANGE_LENGTH, RoutePath, navsim_command_from_route
from tensordict_specs.keys import CARLA_COMMANDS, NAVSIM_COMMANDS


@pytest.fixture(scope="module")
def m():
    return make_map("town01")


def _turn_route(m, turn):
    c = next(
        ln
        for ln in m.lanes.values()
        if ln.is_connector and ln.turn == turn and m.intersections[ln.intersection_id].n_arms >= 3
    )
    return [c.predecessors[0], c.id, c.successors[0]], c


def test_route_joins_lanes_and_projects(m):
    lanes, c = _turn_route(m, "straight")
    path = RoutePath(m, lanes, start_s=5.0, end_s=10.0)
    expect = m.lanes[lanes[0]].length - 5.0 + c.length + 10.0
    assert abs(path.length - expect) < 0.5
    mid = path.sample(path.length / 2)
    s, d = path.project(mid[:2] + 1.0 * np.array([-np.sin(mid[2]), np.cos(mid[2])]))
    assert abs(s - path.length / 2) < 0.3 and abs(d - 1.0) < 0.05
    h0 = path.headings[0]
    before = path.points[0] - 30.0 * np.array([np.cos(h0), np.sin(h0)])
    s2, d2, inside = path.project_many(np.array([mid[:2], before]), 0.0, path.length)
    assert abs(s2[0] - path.length / 2) < 0.3 and inside.tolist() == [True, False]
    assert path.lane_at(path.length - 1.0) == lanes[-1]


@pytest.mark.parametrize("turn", ["left", "right", "straight"])
def test_carla_command_names_the_turn_before_and_inside_the_junction(m, turn):
    lanes, c = _turn_route(m, turn)
    path = RoutePath(m, lanes)
    s_conn = path.segments[1].s0
    assert CARLA_COMMANDS[path.carla_command(s_conn + 1.0)] == turn
    assert CARLA_COMMANDS[path.carla_command(max(0.0, s_conn - 20.0))] == turn
    if s_conn > 30.0:
        assert CARLA_COMMANDS[path.carla_command(s_conn - 30.0)] == "lane_follow"


def test_lane_change_blends_and_commands(m):
    lane = next(
        ln
        for ln in m.lanes.values()
        if ln.left_id is not None
        and ln.kind == "driving"
        and not ln.is_connector
        and ln.length > 70
    )
    path = RoutePath(m, [lane.id, lane.left_id], start_s=0.0, change_at={0: 20.0})
    assert CARLA_COMMANDS[path.carla_command(10.0)] == "change_lane_left"
    assert CARLA_COMMANDS[path.carla_command(25.0)] == "change_lane_left"
    assert CARLA_COMMANDS[path.carla_command(20.0 + CHANGE_LENGTH + 5.0)] == "lane_follow"
    # before the change on the first lane, after it on its left neighbour
    _, d0 = lane.project(path.sample(10.0)[:2])
    _, d1 = lane.project(path.sample(20.0 + CHANGE_LENGTH + 2.0)[:2])
    assert abs(d0) < 0.05 and abs(d1 - 3.5) < 0.1
    with pytest.raises(MapError, match="neither successors nor neighbours"):
        RoutePath(
            m, [lane.id, lane.id + 1000 if lane.id + 1000 in m.lanes else lane.opposite_id or 0]
        )


def test_navsim_command_thresholds_by_hand():
    pose = np.array([10.0, 0.0, np.pi / 2])  # facing north: local left is world -x
    assert NAVSIM_COMMANDS[navsim_command_from_route(np.array([[7.9, 20.0]]), pose)] == "left"
    assert NAVSIM_COMMANDS[navsim_command_from_route(np.array([[12.5, 20.0]]), pose)] == "right"
    assert NAVSIM_COMMANDS[navsim_command_from_route(np.array([[11.9, 20.0]]), pose)] == "straight"
    assert NAVSIM_COMMANDS[navsim_command_from_route(None, pose)] == "unknown"


def test_navsim_command_follows_a_left_turn(m):
    lanes, c = _turn_route(m, "left")
    path = RoutePath(m, lanes)
    s = max(0.0, path.segments[1].s0 - 5.0)
    assert NAVSIM_COMMANDS[path.navsim_command(path.sample(s), s)] == "left"


def _lane_with_left_neighbour(m, min_length=70.0):
    return next(
        ln
        for ln in m.lanes.values()
        if ln.left_id is not None
        and ln.kind == "driving"
        and not ln.is_connector
        and ln.length > min_length
    )


def test_lane_change_that_lands_past_the_route_end_is_refused(m):
    # regression (issue 12): a change starting at 20 m lands at ~42 m on the next lane; a route
    # ending at 30 m there used to come back 12 m in its last segment, so progress projected
    # onto that segment's continuation jumped past the route's end
    lane = _lane_with_left_neighbour(m)
    with pytest.raises(MapError, match=rf"lane change into lane {lane.left_id} ends at s=4\d\.\d"):
        RoutePath(m, [lane.id, lane.left_id], end_s=30.0, change_at={0: 20.0})
    ok = RoutePath(m, [lane.id, lane.left_id], end_s=50.0, change_at={0: 20.0})
    assert np.all(np.diff(ok.s) > 0) and abs(ok.length - (20.0 + CHANGE_LENGTH + 8.0)) < 1.0


def test_projection_onto_a_stretch_beyond_the_route_end_uses_its_continuation(m):
    lanes, _ = _turn_route(m, "straight")
    path = RoutePath(m, lanes)
    end = path.sample(path.length)
    ahead = end[:2] + 50.0 * np.array([np.cos(end[2]), np.sin(end[2])])
    left = 2.0 * np.array([-np.sin(end[2]), np.cos(end[2])])
    # the stretch lies wholly past the end (it used to index an empty segment list)
    s, d, inside = path.project_many(
        np.array([ahead + left]), path.length + 20.0, path.length + 120.0
    )
    assert abs(s[0] - (path.length + 50.0)) < 0.5 and abs(d[0] - 2.0) < 0.1 and not inside[0]
    s1, d1 = path.project(ahead + left, hint=path.length + 40.0)
    assert abs(s1 - (path.length + 50.0)) < 0.5 and abs(d1 - 2.0) < 0.1
    # and wholly before the start
    start = path.sample(0.0)
    behind = start[:2] - 30.0 * np.array([np.cos(start[2]), np.sin(start[2])])
    s2, _, inside2 = path.project_many(np.array([behind]), -80.0, -20.0)
    assert abs(s2[0] + 30.0) < 0.5 and not inside2[0]
