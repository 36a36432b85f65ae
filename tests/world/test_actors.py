import math

import numpy as np
import pytest

from bevad.world.actors import Traffic, idm
from bevad.world.maps import make_map
from bevad.world.rules import RightOfWay


def test_idm_by_hand():
    # free road below target speed: a_max * (1 - (v/v0)^4)
    assert math.isclose(idm(5.0, 10.0, math.inf, 0.0, 2.0, 3.0, 1.0, 2.0), 2.0 * (1 - 0.5**4))
    # standing at the jam distance s* = s0: a = a_max * (1 - 0 - 1) = 0; at half of it: -3 a_max
    assert idm(0.0, 10.0, 2.0, 0.0, 2.0, 3.0, 1.0, 2.0) == 0.0
    assert math.isclose(idm(0.0, 10.0, 1.0, 0.0, 2.0, 3.0, 1.0, 2.0), -6.0)
    assert idm(15.0, 15.0, 1.0, 0.0, 2.0, 3.0, 1.0, 2.0) == -9.0  # clipped


@pytest.fixture()
def world_bits():
    m = make_map("town02")
    rules = RightOfWay(m)
    return m, rules, Traffic(m, rules, np.random.default_rng(0))


def _long_lane(m):
    return max(
        (ln for ln in m.lanes.values() if ln.kind == "driving" and not ln.is_connector),
        key=lambda ln: ln.length,
    )


def _run(traffic, seconds, t0=0.0):
    t = t0
    for _ in range(int(seconds / 0.05)):
        t += 0.05
        traffic.step(t, 0.05, None)
    return t


def test_vehicle_stops_behind_a_static_obstacle(world_bits):
    m, _, traffic = world_bits
    lane = _long_lane(m)
    traffic.add_static("cone", lane.interpolate(lane.length - 5.0))
    v = traffic.add_vehicle("car", [lane.id], 5.0, 8.0, extend=False, background=False)
    _run(traffic, 40.0)
    front = v.s + v.size[0] / 2
    assert v.speed < 0.05
    assert 0.5 < (lane.length - 5.0 - 0.225) - front < 4.0  # about the IDM jam gap


def test_follower_keeps_distance_and_never_overlaps(world_bits):
    m, _, traffic = world_bits
    lane = _long_lane(m)
    route = traffic.random_route(lane.id, 400.0)
    lead = traffic.add_vehicle("car", route, 30.0, 6.0, desired_speed=6.0, background=False)
    follow = traffic.add_vehicle("car", route, 5.0, 10.0, background=False)
    for _ in range(300):
        _run(traffic, 0.05)
        if lead.idx == follow.idx:
            assert lead.s - follow.s > follow.size[0]


def test_vehicle_waits_at_red_light():
    m = make_map("town06")
    rules = RightOfWay(m)
    traffic = Traffic(m, rules, np.random.default_rng(0))
    c = next(c for c in sorted(m.signal_of_connector) if m.lanes[c].turn == "straight")
    head = m.signals[m.signal_of_connector[c]]
    slot = head.green + head.yellow + head.all_red
    t0 = (head.phase * slot + head.green + head.yellow + 0.2 - head.offset) % (slot * head.n_phases)
    lane = m.lanes[m.lanes[c].predecessors[0]]
    v = traffic.add_vehicle(
        "car",
        [lane.id, c, *m.lanes[c].successors],
        max(lane.length - 40.0, 1.0),
        6.0,
        background=False,
        extend=False,
    )
    t = _run(traffic, 12.0, t0)
    assert rules.light(c, t) == "red" and v.idx == 0
    assert 0.3 < lane.length - (v.s + v.size[0] / 2) < 2.0 and v.speed < 0.1
    while rules.light(c, t) != "green":
        t = _run(traffic, 0.5, t)
    _run(traffic, 8.0, t)
    assert v.idx >= 1  # it went on green


def test_objects_carry_contract_categories(world_bits):
    m, _, traffic = world_bits
    lane = _long_lane(m)
    traffic.add_vehicle("emergency", [lane.id], 5.0, 5.0)
    traffic.add_walker(np.array([[0.0, 0.0], [10.0, 0.0]]), 1.2)
    traffic.add_static("barrier", np.array([1.0, 1.0, 0.0]))
    objs = traffic.objects()
    assert [o.category for o in objs] == ["vehicle", "person", "static_object"]
    assert objs[0].kind == "emergency" and objs[2].is_static
    assert all(o.size.shape == (3,) and o.center.shape == (3,) for o in objs)
