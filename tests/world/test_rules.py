import math

import pytest

from bevad.world.maps import make_map
from bevad.world.rules import RightOfWay


@pytest.fixture(scope="module")
def m():
    return make_map("town06")


def _signal_connector(m, turn="straight"):
    return next(c for c in sorted(m.signal_of_connector) if m.lanes[c].turn == turn)


def test_red_denies_green_grants_and_commits(m):
    rules = RightOfWay(m)
    c = _signal_connector(m)
    head = m.signals[m.signal_of_connector[c]]
    slot = head.green + head.yellow + head.all_red
    t_green = (head.phase * slot + 1.0 - head.offset) % (slot * head.n_phases)
    t_red = (head.phase * slot + head.green + head.yellow + 0.5 - head.offset) % (
        slot * head.n_phases
    )
    assert rules.light(c, t_green) == "green" and rules.light(c, t_red) == "red"
    assert not rules.request("a", c, t_red, 5.0, 5.0, False)
    assert rules.request("a", c, t_green, 5.0, 5.0, False)
    assert rules.commit_of["a"] == c and "a" in rules.occupants[c]
    rules.release("a")
    assert "a" not in rules.commit_of


def test_yellow_only_stops_who_can_stop(m):
    rules = RightOfWay(m)
    c = _signal_connector(m)
    head = m.signals[m.signal_of_connector[c]]
    slot = head.green + head.yellow + head.all_red
    t_yellow = (head.phase * slot + head.green + 1.0 - head.offset) % (slot * head.n_phases)
    assert rules.light(c, t_yellow) == "yellow"
    assert rules.must_stop_for_light(c, t_yellow, 30.0, 10.0)  # 30 m > 10^2 / 7 + 1
    assert not rules.must_stop_for_light(c, t_yellow, 5.0, 10.0)


def test_occupied_conflict_blocks_and_left_yields_to_straight(m):
    rules = RightOfWay(m)
    left = next(
        c
        for c in sorted(rules.yields_to)
        if m.lanes[c].turn == "left" and rules.yields_to[c] and c in m.signal_of_connector
    )
    rival = sorted(rules.yields_to[left])[0]
    assert left in rules.conflicts[rival]
    head = m.signals[m.signal_of_connector[left]]
    slot = head.green + head.yellow + head.all_red
    t = (head.phase * slot + 1.0 - head.offset) % (slot * head.n_phases)
    rules.note_approach("b", rival, 2.0)  # the straight car is 2 s out: the left turner waits
    assert not rules.request("a", left, t, 3.0, 3.0, False)
    rules.begin_step()
    rules.occupy("b", rival)  # now it is inside the junction: still blocked
    assert not rules.request("a", left, t, 3.0, 3.0, False)
    rules.release("b")
    assert rules.request("a", left, t, 3.0, 3.0, False)


def test_all_way_stop_is_first_come_first_served():
    m = make_map("town03")
    rules = RightOfWay(m)
    x = next(x for x in m.intersections.values() if x.control == "stop")
    a = x.connector_ids[0]
    b = sorted(rules.conflicts[a])[0]
    assert not rules.request("a", a, 0.0, 1.0, 0.0, stopped=False)  # must stop first
    rules.note_waiting("b", b, 1.0)
    rules.note_waiting("a", a, 2.0)
    assert not rules.request("a", a, 3.0, 1.0, 0.0, stopped=True)  # b was there first
    assert rules.request("b", b, 3.0, 1.0, 0.0, stopped=True)
    assert not rules.request("a", a, 3.5, 1.0, 0.0, stopped=True)  # b is inside
    rules.release("b")
    assert rules.request("a", a, 4.0, 1.0, 0.0, stopped=True)
    assert math.isinf(float("inf"))
