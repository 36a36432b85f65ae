"""world_events on a stand-in world: the translation rules without simulating anything."""

from types import SimpleNamespace

import numpy as np
import pytest

from bevad.closed_loop.world_events import EventCursor, StopSignCheck, world_events


def _world(**kw):
    ego = SimpleNamespace(
        pose=np.array([1.0, 2.0, 0.0]), center=np.array([2.5, 2.0, 0.0]), speed=5.0
    )
    base = dict(collisions=[], red_lights=[], infractions=[], objects=[], ego=ego)
    base.update(kw)
    return SimpleNamespace(**base)


def test_world_lists_become_events_once():
    pytest.importorskip("bevad.world.actors")
    objects = [
        SimpleNamespace(track_id=5, category="person"),
        SimpleNamespace(track_id=6, category="static_object"),
    ]
    w = _world(objects=objects)
    seen = EventCursor()
    w.collisions += [
        {"track_id": 5, "kind": "pedestrian"},
        {"track_id": 6, "kind": "cone"},
        {"track_id": 9, "kind": "cyclist"},
    ]
    w.red_lights.append(12)
    w.infractions += ["failed_to_yield", "something_new"]
    contacts, events = world_events(w, seen)
    assert [(c.actor_id, c.actor_class) for c in contacts] == [
        (5, "pedestrian"),
        (6, "layout"),
        (9, "vehicle"),
    ]
    assert [k for k, _ in events] == ["red_light", "yield_emergency_vehicle_infractions"]
    assert world_events(w, seen) == ([], [])  # nothing new


class _Lane(SimpleNamespace):
    pass


def test_stop_sign_check_needs_a_full_stop_near_the_line():
    lanes = {1: _Lane(id=1, is_connector=False), 2: _Lane(id=2, is_connector=True)}
    route = SimpleNamespace(
        segments=[SimpleNamespace(lane_id=1, s0=0.0), SimpleNamespace(lane_id=2, s0=50.0)]
    )
    rules = SimpleNamespace(control=lambda lid: "stop")
    w = _world(
        map=SimpleNamespace(lanes=lanes),
        route=route,
        rules=rules,
        params=SimpleNamespace(front_overhang=4.0),
    )

    def drive(check, profile):
        out = []
        for progress, speed in profile:
            w.progress, w.ego.speed = progress, speed
            out += check(w)
        return out

    rolled = drive(StopSignCheck(), [(40.0, 3.0), (44.0, 0.5), (45.0, 0.2), (47.0, 2.0)])
    assert len(rolled) == 1 and rolled[0][0] == "stop_infraction"
    stopped = drive(StopSignCheck(), [(40.0, 3.0), (44.5, 0.05), (47.0, 2.0), (60.0, 5.0)])
    assert stopped == []
    too_early = drive(StopSignCheck(), [(30.0, 0.0), (47.0, 2.0)])  # stopped 16 m before the line
    assert len(too_early) == 1
