"""What the built-in world reports, translated into the leaderboard's infraction events.

The world keeps running lists (``World.collisions``, ``World.red_lights``, ``World.infractions``);
:func:`world_events` turns the entries added since the last tick into
:class:`~bevad.closed_loop.criteria.Contact` s and ``(record key, message)`` events for a
:class:`~bevad.closed_loop.criteria.RouteMonitor`. Two leaderboard tests the world has no list for
are computed here from the map: :func:`outside_route_lanes` (LB's ``OutsideRouteLanesTest``) and
:class:`StopSignCheck` (LB's ``RunningStopTest``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

from bevad.closed_loop.criteria import Contact

__all__ = ["EventCursor", "StopSignCheck", "outside_route_lanes", "world_events"]

log = logging.getLogger(__name__)

#: world ``ObjectState.category`` -> leaderboard collision class (CARLA's type_id rule).
COLLISION_CLASS = {
    "vehicle": "vehicle",
    "bike": "vehicle",  # CARLA bicycles are vehicle.* actors
    "person": "pedestrian",
    "static_object": "layout",
    "traffic_light.red": "layout",
    "traffic_light.green": "layout",
    "traffic_sign.stop": "layout",
}
#: ``World.infractions`` strings -> leaderboard record keys.
WORLD_INFRACTIONS = {
    "failed_to_yield": "yield_emergency_vehicle_infractions",
    "ran_stop_sign": "stop_infraction",
    "stop_sign": "stop_infraction",
    "scenario_timeout": "scenario_timeouts",
}


@dataclass
class EventCursor:
    """How many entries of each world list have been turned into events already."""

    collisions: int = 0
    red_lights: int = 0
    infractions: int = 0


def _at(world) -> str:
    x, y = world.ego.pose[:2]
    return f"(x={x:.3f}, y={y:.3f}, z=0.000)"


def world_events(
    world, seen: EventCursor, route_index: int = -1
) -> tuple[list[Contact], list[tuple[str, str]]]:
    """New contacts and infraction events since ``seen`` (which is advanced).

    Args:
        world: a running :class:`bevad.world.sim.World`.
        seen: the cursor of this episode.
        route_index: for log messages.

    Returns:
        ``(contacts, events)``.
    """
    from bevad.world.actors import CATEGORY

    contacts = []
    for c in world.collisions[seen.collisions :]:
        category = next((o.category for o in world.objects if o.track_id == c["track_id"]), None)
        category = category or CATEGORY.get(c["kind"], "vehicle")
        contacts.append(
            Contact(
                int(c["track_id"]),
                COLLISION_CLASS.get(category, "vehicle"),
                tuple(world.ego.center[:2]),
            )
        )
    seen.collisions = len(world.collisions)
    events = [
        ("red_light", f"Agent ran a red light {lid} at {_at(world)}")
        for lid in world.red_lights[seen.red_lights :]
    ]
    seen.red_lights = len(world.red_lights)
    for name in world.infractions[seen.infractions :]:
        key = WORLD_INFRACTIONS.get(name)
        if key is None:
            log.warning(
                "route %d: world infraction %r has no leaderboard key; ignored", route_index, name
            )
            continue
        events.append((key, f"Agent infraction: {name}"))
    seen.infractions = len(world.infractions)
    return contacts, events


def outside_route_lanes(
    world, route_lanes: set[int], wrong_lane_angle: float | None = 120.0
) -> bool:
    """LB's ``OutsideRouteLanesTest`` on our map, for the ego centre this tick.

    Outside when on no driving lane (the route's own lanes, e.g. a parking lane it starts in,
    count as on-lane), or, outside junctions, only in lanes heading more than
    ``wrong_lane_angle`` degrees against the ego (wrong-way driving; ``None`` disables that part).
    """
    centre = world.ego.center
    lanes = world.map.lanes_at(centre[:2], driving_only=False)
    lanes = [lid for lid in lanes if lid in route_lanes or world.map.lanes[lid].kind == "driving"]
    if not lanes:
        return True
    if wrong_lane_angle is None:
        return False
    limit = math.radians(wrong_lane_angle)
    for lid in lanes:
        lane = world.map.lanes[lid]
        if lane.is_connector:
            return False
        s, _ = lane.project(centre[:2])
        err = abs((centre[2] - lane.interpolate(s)[2] + math.pi) % (2 * math.pi) - math.pi)
        if err <= limit:
            return False
    return True


@dataclass
class StopSignCheck:
    """LB's ``RunningStopTest``: entering a stop-controlled junction without having been slower
    than ``stop_speed`` within ``stop_distance`` of its line (the connector start) is a stop
    infraction. One instance per episode; call it every tick."""

    stopped: dict[int, bool] = field(default_factory=dict)
    last_front_s: float = -math.inf

    def __call__(
        self, world, stop_speed: float = 0.1, stop_distance: float = 4.0
    ) -> list[tuple[str, str]]:
        front = world.progress + world.params.front_overhang
        events = []
        for seg in world.route.segments:
            lane = world.map.lanes[seg.lane_id]
            if not lane.is_connector or world.rules.control(lane.id) != "stop":
                continue
            if seg.s0 < self.last_front_s - 1.0 or seg.s0 > front + stop_distance:
                continue
            stopped = self.stopped.setdefault(lane.id, False)
            if 0.0 <= seg.s0 - front <= stop_distance and world.ego.speed < stop_speed:
                self.stopped[lane.id] = True
            elif self.last_front_s < seg.s0 <= front and not stopped:
                events.append(
                    ("stop_infraction", f"Agent ran a stop with id={lane.id} at {_at(world)}")
                )
        self.last_front_s = front
        return events
