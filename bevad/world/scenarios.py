"""Scenarios: what happens at a route's trigger point, tagged with Bench2Drive abilities.

A :class:`Scenario` says where it can take place (a coarse location class refined by its own
criteria, :meth:`Scenario.triggers`), how far before and after the trigger its routes start and
end, which parameters it samples, and how it sets up and scripts its actors. A
:class:`ScenarioInstance` is one concrete route-scenario combination (what
:mod:`bevad.world.routes` generates and a log records). ``scenario_names()`` lists the registry.

Abilities follow Bench2Drive's grouping: ``Merging``, ``Overtaking``, ``Emergency_Brake``,
``Give_Way``, ``Traffic_Signs``.

Examples:
    >>> "Accident" in scenario_names() and get_scenario("Accident").abilities
    ('Overtaking',)
"""

from __future__ import annotations

import abc
import math
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

import numpy as np
import shapely

from bevad.world.lane_graph import RoadMap
from bevad.world.state import WorldState

__all__ = [
    "ABILITIES",
    "Scenario",
    "ScenarioError",
    "ScenarioInstance",
    "get_scenario",
    "scenario_names",
]

ABILITIES = ("Merging", "Overtaking", "Emergency_Brake", "Give_Way", "Traffic_Signs")
_REGISTRY: dict[str, Scenario] = {}


class ScenarioError(ValueError):
    """An unknown scenario name or a scenario instance that does not fit its map."""


@dataclass
class ScenarioInstance:
    """One route-scenario combination: JSON-able, so logs and splits can store it."""

    scenario: str
    map_id: str
    route_lanes: list[int]
    start_s: float
    end_s: float
    trigger_lane: int
    trigger_s: float
    parameters: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    change_at: dict[int, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["change_at"] = {str(k): v for k, v in self.change_at.items()}
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ScenarioInstance:
        d = dict(d)
        d["change_at"] = {int(k): float(v) for k, v in d.get("change_at", {}).items()}
        return cls(**d)

    def route_key(self) -> tuple:
        """What makes a route-scenario combination unique (parameters aside)."""
        return (
            self.scenario,
            self.map_id,
            tuple(self.route_lanes),
            round(self.start_s),
            round(self.end_s),
            self.trigger_lane,
            round(self.trigger_s),
        )

    def key(self) -> tuple:
        """The route-scenario combination plus its parameters."""
        return (*self.route_key(), tuple(sorted(self.parameters.items())))


def register(cls: type[Scenario]) -> type[Scenario]:
    _REGISTRY[cls.name] = cls()
    return cls


def scenario_names() -> list[str]:
    """Every registered scenario, in registration order."""
    return list(_REGISTRY)


def get_scenario(name: str) -> Scenario:
    """The scenario called ``name``.

    Raises:
        ScenarioError: for an unknown name (the message lists the known ones).
    """
    if name not in _REGISTRY:
        raise ScenarioError(f"unknown scenario {name!r}; known scenarios: {scenario_names()}")
    return _REGISTRY[name]


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return round(float(rng.uniform(lo, hi)), 2)


class Scenario:
    """Base class. Subclasses set the class attributes and override what differs."""

    name: ClassVar[str] = ""
    abilities: ClassVar[tuple[str, ...]] = ()
    location: ClassVar[str] = "no_intersection"  # | "intersection" | "ramp"
    before: ClassVar[tuple[float, float]] = (25.0, 70.0)  # m from route start to trigger
    after: ClassVar[tuple[float, float]] = (25.0, 60.0)  # m from trigger to route end
    background: ClassVar[int] = 18
    ego_speed: ClassVar[float] = 0.6  # initial speed as a fraction of the speed limit
    cross_bends: ClassVar[bool] = True  # may routes run through the grid's corner bends

    # --- where ---------------------------------------------------------------------------------
    def lane_ok(self, m: RoadMap, lane_id: int) -> bool:
        """Scenario-specific criteria on a driving lane (no-intersection scenarios)."""
        return True

    def connector_ok(self, m: RoadMap, lane_id: int) -> bool:
        """Scenario-specific criteria on a lane connector (intersection scenarios)."""
        return True

    def triggers(self, m: RoadMap) -> list[tuple[int, float]]:
        """Trigger points ``(lane_id, s)``: coarse location class, then the scenario's criteria."""
        out = []
        for ln in m.lanes.values():
            if self.location == "intersection":
                if ln.is_connector and self.connector_ok(m, ln.id):
                    out.append((ln.id, 0.0))
            elif self.location == "no_intersection":
                if ln.is_connector or ln.kind != "driving" or ln.ramp or not self.lane_ok(m, ln.id):
                    continue
                out += [(ln.id, float(s)) for s in np.arange(10.0, ln.length - 10.0, 10.0)]
        return out

    # --- what ----------------------------------------------------------------------------------
    def sample_parameters(self, rng: np.random.Generator) -> dict[str, Any]:
        return {}

    def setup(self, world: WorldState) -> None:
        """Spawn the scenario's actors (called once by :meth:`bevad.world.sim.World.reset`)."""

    def update(self, world: WorldState) -> None:
        """Script the actors (called every simulation step)."""


# --- helpers -----------------------------------------------------------------------------------
def _signal_head(m: RoadMap, connector: int) -> int | None:
    return m.signal_of_connector.get(connector)


def _green_on_arrival(world: WorldState, connector: int, margin: float) -> None:
    """Retime the junction so the ego's light turns green ``margin`` s before it arrives."""
    head_id = _signal_head(world.map, connector)
    if head_id is None:
        return
    head = world.map.signals[head_id]
    eta = world.trigger_route_s / max(world.ego.speed, 0.5 * world.map.lanes[connector].speed_limit)
    slot = head.green + head.yellow + head.all_red
    world.rules.signal_shift[head.intersection_id] = head.phase * slot + margin - eta - head.offset


def _lane_behind(m: RoadMap, lane_id: int, s: float, dist: float) -> tuple[list[int], float] | None:
    """Walk ``dist`` back from ``(lane_id, s)`` along predecessors: ``(lanes, s_start)``."""
    lanes = [lane_id]
    while s < dist:
        preds = [p for p in m.lanes[lanes[0]].predecessors if m.lanes[p].kind == "driving"]
        if not preds:
            return None
        dist -= s
        lanes.insert(0, preds[0])
        s = m.lanes[preds[0]].length
    return lanes, s - dist


def _route_point(world: WorldState, route_s: float) -> tuple[list[int], float]:
    """Remaining route lanes and lane arc length at route arc length ``route_s``."""
    seg = world.route.segment_at(route_s)
    k = world.route_lanes.index(seg.lane_id)
    return world.route_lanes[k:], seg.lane_s0 + (route_s - seg.s0)


def _crosswalk_path(world: WorldState, lane_id: int) -> np.ndarray | None:
    """A walking line across the crosswalk at the start of ``lane_id``, kerb to kerb and beyond."""
    start = shapely.Point(*world.map.lanes[lane_id].centerline[0])
    best = min(
        world.map.crosswalks.values(), key=lambda cw: cw.polygon.distance(start), default=None
    )
    if best is None or best.polygon.distance(start) > 8.0:
        return None
    q = np.asarray(best.polygon.exterior.coords)[:4]
    a, b = (q[0] + q[1]) / 2, (q[2] + q[3]) / 2
    d = (b - a) / np.linalg.norm(b - a)
    return np.stack([a - 3.0 * d, b + 6.0 * d])


def _oncoming(world: WorldState, lane_id: int, s: float, ahead: float) -> tuple[int, float] | None:
    lane = world.map.lanes[lane_id]
    if lane.opposite_id is None:
        return None
    opp = world.map.lanes[lane.opposite_id]
    s_opp = opp.length - (s + ahead)
    return (opp.id, s_opp) if 3.0 < s_opp < opp.length - 3.0 else None


# --- scenarios ---------------------------------------------------------------------------------
@register
class RouteFollowing(Scenario):
    name = "RouteFollowing"
    abilities = ()
    location = "intersection"
    background = 24


@register
class SignalizedJunctionLeftTurn(Scenario):
    name = "SignalizedJunctionLeftTurn"
    abilities = ("Merging", "Traffic_Signs")
    location = "intersection"

    def connector_ok(self, m, lane_id):
        return m.lanes[lane_id].turn == "left" and lane_id in m.signal_of_connector

    def sample_parameters(self, rng):
        return {
            "flow_count": int(rng.integers(1, 4)),
            "flow_gap": _u(rng, 12.0, 28.0),
            "flow_speed": _u(rng, 6.0, 10.0),
            "green_margin": _u(rng, 0.0, 4.0),
        }

    def setup(self, world):
        p, c = world.instance.parameters, world.instance.trigger_lane
        _green_on_arrival(world, c, p["green_margin"])
        rivals = [
            r for r in world.rules.yields_to.get(c, ()) if world.map.lanes[r].turn == "straight"
        ]
        if not rivals:
            return
        rival = world.map.lanes[rivals[0]]
        src = world.map.lanes[rival.predecessors[0]]
        eta = world.trigger_route_s / max(world.ego.speed, 3.0)
        first = p["flow_speed"] * eta * 0.8
        for k in range(p["flow_count"]):
            d = first + k * p["flow_gap"]
            back = _lane_behind(world.map, src.id, src.length, d)
            if back is None:
                break
            lanes, s0 = back
            world.traffic.add_vehicle(
                "car",
                lanes + [rival.id, *rival.successors[:1]],
                s0,
                p["flow_speed"],
                desired_speed=p["flow_speed"],
                background=False,
            )


@register
class SignalizedJunctionRightTurn(Scenario):
    name = "SignalizedJunctionRightTurn"
    abilities = ("Merging", "Traffic_Signs")
    location = "intersection"

    def connector_ok(self, m, lane_id):
        return m.lanes[lane_id].turn == "right" and lane_id in m.signal_of_connector

    def sample_parameters(self, rng):
        return {
            "walkers": int(rng.integers(1, 3)),
            "walker_speed": _u(rng, 1.0, 1.6),
            "trigger_distance": _u(rng, 12.0, 25.0),
            "green_margin": _u(rng, 0.0, 4.0),
        }

    def setup(self, world):
        p = world.instance.parameters
        _green_on_arrival(world, world.instance.trigger_lane, p["green_margin"])
        exit_lane = world.map.lanes[world.instance.trigger_lane].successors[0]
        path = _crosswalk_path(world, exit_lane)
        world.scenario_state["walkers"] = []
        if path is None:
            return
        for k in range(p["walkers"]):
            shift = (path[1] - path[0]) / np.linalg.norm(path[1] - path[0]) * (-1.5 * k)
            w = world.traffic.add_walker(path + shift, p["walker_speed"], start_time=None)
            world.scenario_state["walkers"].append(w.id)

    def update(self, world):
        trig = world.trigger_route_s - world.instance.parameters["trigger_distance"]
        if world.progress >= trig:
            for wid in world.scenario_state.get("walkers", []):
                w = world.traffic.walkers[wid]
                if w.start_time is None:
                    w.start_time = world.t


@register
class PedestrianCrossing(SignalizedJunctionRightTurn):
    name = "PedestrianCrossing"
    abilities = ("Emergency_Brake", "Traffic_Signs")

    def connector_ok(self, m, lane_id):
        ln = m.lanes[lane_id]
        return ln.turn == "straight" and m.intersections[ln.intersection_id].control in (
            "signal",
            "stop",
        )

    def sample_parameters(self, rng):
        p = super().sample_parameters(rng)
        p["walkers"] = int(rng.integers(1, 4))
        return p


@register
class RedLight(Scenario):
    name = "RedLight"
    abilities = ("Traffic_Signs",)
    location = "intersection"

    def connector_ok(self, m, lane_id):
        return m.lanes[lane_id].turn == "straight" and lane_id in m.signal_of_connector

    def sample_parameters(self, rng):
        return {"red_before_arrival": _u(rng, 0.5, 5.0)}

    def setup(self, world):
        c = world.instance.trigger_lane
        head = world.map.signals[world.map.signal_of_connector[c]]
        eta = world.trigger_route_s / max(world.ego.speed, 0.5 * world.map.lanes[c].speed_limit)
        slot = head.green + head.yellow + head.all_red
        red_at = head.phase * slot + head.green + head.yellow
        shift = red_at - (eta - world.instance.parameters["red_before_arrival"]) - head.offset
        world.rules.signal_shift[head.intersection_id] = shift


@register
class StopSign(Scenario):
    name = "StopSign"
    abilities = ("Traffic_Signs",)
    location = "intersection"

    def connector_ok(self, m, lane_id):
        return m.intersections[m.lanes[lane_id].intersection_id].control == "stop"

    def sample_parameters(self, rng):
        return {"cross_vehicles": int(rng.integers(0, 3)), "cross_distance": _u(rng, 10.0, 35.0)}

    def setup(self, world):
        p, c = world.instance.parameters, world.instance.trigger_lane
        rivals = sorted(world.rules.conflicts.get(c, ()))
        for k, r in enumerate(rivals[: p["cross_vehicles"]]):
            src = world.map.lanes[world.map.lanes[r].predecessors[0]]
            back = _lane_behind(world.map, src.id, src.length, p["cross_distance"] + 12.0 * k)
            if back:
                world.traffic.add_vehicle(
                    "car",
                    back[0] + [r, *world.map.lanes[r].successors[:1]],
                    back[1],
                    6.0,
                    background=False,
                )


@register
class LeadVehicleHardBrake(Scenario):
    name = "LeadVehicleHardBrake"
    abilities = ("Emergency_Brake",)

    def sample_parameters(self, rng):
        return {
            "lead_gap": _u(rng, 12.0, 22.0),
            "decel": _u(rng, 4.5, 7.0),
            "hold": _u(rng, 1.5, 4.0),
        }

    def setup(self, world):
        p = world.instance.parameters
        lanes, s = _route_point(world, world.params.front_overhang + p["lead_gap"] + 2.3)
        lead = world.traffic.add_vehicle(
            "car", lanes, s, world.ego.speed, speed_factor=0.85, background=False
        )
        world.scenario_state.update(lead=lead.id, stopped_at=None)

    def update(self, world):
        st, p = world.scenario_state, world.instance.parameters
        lead = world.traffic.vehicles.get(st["lead"])
        if lead is None:
            return
        pos = world.route.project(world.traffic.vehicle_pose(lead)[:2], world.progress)[0]
        if st["stopped_at"] is None and lead.forced_decel is None and pos >= world.trigger_route_s:
            lead.forced_decel = p["decel"]
        if lead.forced_decel is not None and lead.speed <= 0.0:
            st["stopped_at"] = st["stopped_at"] or world.t
            if world.t - st["stopped_at"] > p["hold"]:
                lead.forced_decel = None


class _Blocked(Scenario, abc.ABC):
    """Static objects on the ego lane around the trigger point."""

    after = (45.0, 70.0)

    @abc.abstractmethod
    def layout(self, world, lane, s, p) -> None: ...

    def setup(self, world):
        lane = world.map.lanes[world.instance.trigger_lane]
        self.layout(world, lane, world.instance.trigger_s, world.instance.parameters)
        p = world.instance.parameters
        for k in range(p.get("oncoming", 0)):
            onc = _oncoming(
                world, lane.id, world.instance.trigger_s, p["oncoming_distance"] + 25.0 * k
            )
            if onc:
                world.traffic.add_vehicle(
                    "car", world.traffic.random_route(onc[0]), onc[1], 7.0, background=False
                )


def _place(world, kind, lane, s, lateral=0.0, yaw=0.0, size=None):
    pose = lane.interpolate(s)
    xy = pose[:2] + lateral * np.array([-math.sin(pose[2]), math.cos(pose[2])])
    return world.traffic.add_static(kind, np.array([xy[0], xy[1], pose[2] + yaw]), size)


@register
class Accident(_Blocked):
    name = "Accident"
    abilities = ("Overtaking",)

    def lane_ok(self, m, lane_id):
        left = m.lanes[lane_id].left_id
        return left is not None and m.lanes[left].kind == "driving"

    def sample_parameters(self, rng):
        return {
            "vehicles": int(rng.integers(2, 4)),
            "spacing": _u(rng, 5.5, 8.0),
            "warning_distance": _u(rng, 6.0, 12.0),
        }

    def layout(self, world, lane, s, p):
        _place(world, "cone", lane, s - p["warning_distance"], -0.6)
        for k in range(p["vehicles"]):
            _place(world, "car", lane, s + k * p["spacing"], -0.3 * (k % 2), yaw=0.25 * (-1) ** k)


@register
class ConstructionObstacle(_Blocked):
    name = "ConstructionObstacle"
    abilities = ("Overtaking",)

    def lane_ok(self, m, lane_id):
        ln = m.lanes[lane_id]
        return ln.opposite_id is not None and ln.left_id is None

    def sample_parameters(self, rng):
        return {
            "cones": int(rng.integers(3, 6)),
            "oncoming": int(rng.integers(0, 3)),
            "oncoming_distance": _u(rng, 30.0, 70.0),
        }

    def layout(self, world, lane, s, p):
        for k in range(p["cones"]):
            _place(
                world,
                "cone",
                lane,
                s - 2.5 * (p["cones"] - k),
                -1.4 + 2.8 * k / max(p["cones"] - 1, 1) * 0.5,
            )
        _place(world, "construction", lane, s + 1.5, 0.0)
        _place(world, "barrier", lane, s + 4.0, 0.0, yaw=math.pi / 2 - math.pi / 2)


@register
class HazardAtSideLane(Scenario):
    name = "HazardAtSideLane"
    abilities = ("Overtaking",)
    after = (45.0, 70.0)

    def lane_ok(self, m, lane_id):
        ln = m.lanes[lane_id]
        return ln.speed_limit < 20.0 and (ln.opposite_id is not None or ln.left_id is not None)

    def sample_parameters(self, rng):
        return {
            "cyclists": int(rng.integers(1, 3)),
            "cyclist_speed": _u(rng, 2.5, 4.5),
            "gap": _u(rng, 18.0, 35.0),
        }

    def setup(self, world):
        p = world.instance.parameters
        for k in range(p["cyclists"]):
            lanes, s = _route_point(world, world.params.front_overhang + p["gap"] + 4.0 * k)
            lane = world.map.lanes[lanes[0]]
            world.traffic.add_vehicle(
                "cyclist",
                lanes,
                s,
                p["cyclist_speed"],
                desired_speed=p["cyclist_speed"],
                lateral=-(lane.width / 2 - 0.55),
                background=False,
            )


@register
class VehicleOpensDoor(Scenario):
    name = "VehicleOpensDoor"
    abilities = ("Overtaking",)
    after = (35.0, 60.0)

    def lane_ok(self, m, lane_id):
        ln = m.lanes[lane_id]
        right = m.lanes[ln.right_id] if ln.right_id is not None else None
        return (
            right is not None
            and right.kind == "parking"
            and (ln.opposite_id is not None or ln.left_id is not None)
        )

    def sample_parameters(self, rng):
        return {
            "open_distance": _u(rng, 12.0, 28.0),
            "door_width": _u(rng, 0.8, 1.0),
            "other_parked": int(rng.integers(0, 3)),
        }

    def setup(self, world):
        p, s = world.instance.parameters, world.instance.trigger_s
        lane = world.map.lanes[world.instance.trigger_lane]
        park = world.map.lanes[lane.right_id]
        ps, _ = park.project(lane.interpolate(s)[:2])
        car = _place(world, "parked_car", park, ps, 0.0)
        for k in range(p["other_parked"]):
            if ps - 7.0 * (k + 1) > 3.0:
                _place(world, "parked_car", park, ps - 7.0 * (k + 1), 0.0)
        world.scenario_state.update(car=car.id, door=None, park=park.id, ps=ps)

    def update(self, world):
        st, p = world.scenario_state, world.instance.parameters
        if st["door"] is None and world.progress >= world.trigger_route_s - p["open_distance"]:
            park = world.map.lanes[st["park"]]
            lateral = 1.9 / 2 + p["door_width"] / 2
            st["door"] = _place(
                world, "car_door", park, st["ps"] + 0.6, lateral, size=(1.0, p["door_width"], 1.2)
            ).id


@register
class YieldToEmergencyVehicle(Scenario):
    name = "YieldToEmergencyVehicle"
    abilities = ("Give_Way",)
    before = (40.0, 90.0)
    after = (30.0, 60.0)

    def lane_ok(self, m, lane_id):
        ln = m.lanes[lane_id]
        return any(
            i is not None and m.lanes[i].kind == "driving" for i in (ln.left_id, ln.right_id)
        )

    def sample_parameters(self, rng):
        return {"distance_behind": _u(rng, 18.0, 35.0), "speed_boost": _u(rng, 1.25, 1.5)}

    def setup(self, world):
        p = world.instance.parameters
        back = _lane_behind(
            world.map, world.route_lanes[0], world.route_start_s, p["distance_behind"]
        )
        if back is None:
            return
        lanes, s = back
        limit = world.map.lanes[world.route_lanes[0]].speed_limit
        em = world.traffic.add_vehicle(
            "emergency",
            lanes + world.route_lanes[1:],
            s,
            limit,
            desired_speed=limit * p["speed_boost"],
            background=False,
            headway=0.8,
        )
        world.scenario_state.update(em=em.id, blocked=0.0)

    def update(self, world):
        st = world.scenario_state
        em = world.traffic.vehicles.get(st.get("em", -1))
        if em is None:
            return
        s_em, lat = world.route.project(world.traffic.vehicle_pose(em)[:2], world.progress)
        if (
            0.0 < world.progress - s_em < 14.0
            and abs(lat - world.route.project(world.ego.pose[:2], world.progress)[1]) < 2.0
        ):
            st["blocked"] += world.dt
            if st["blocked"] > 10.0 and "failed_to_yield" not in world.infractions:
                world.infractions.append("failed_to_yield")


@register
class InvadingTurn(Scenario):
    name = "InvadingTurn"
    abilities = ("Give_Way",)
    cross_bends = False  # an invading car cutting a tight corner bend is unavoidable

    def lane_ok(self, m, lane_id):
        ln = m.lanes[lane_id]
        return ln.opposite_id is not None and ln.left_id is None and ln.speed_limit < 20.0

    def sample_parameters(self, rng):
        return {
            "vehicles": int(rng.integers(1, 4)),
            "invasion": _u(rng, 0.5, 1.0),
            "distance": _u(rng, 35.0, 60.0),
            "spacing": _u(rng, 14.0, 25.0),
        }

    def setup(self, world):
        p, s = world.instance.parameters, world.instance.trigger_s
        for k in range(p["vehicles"]):
            onc = _oncoming(
                world, world.instance.trigger_lane, s, p["distance"] + k * p["spacing"] - 30.0
            )
            if onc:
                world.traffic.add_vehicle(
                    "car",
                    world.traffic.random_route(onc[0]),
                    onc[1],
                    6.0,
                    desired_speed=6.0,
                    lateral=p["invasion"],
                    background=False,
                )


@register
class ParkingExit(Scenario):
    name = "ParkingExit"
    abilities = ("Merging",)
    ego_speed = 0.0

    def triggers(self, m):
        out = []
        for ln in m.lanes.values():
            if ln.kind == "parking" and ln.left_id is not None:
                out += [(ln.id, float(s)) for s in np.arange(8.0, ln.length - 45.0, 8.0)]
        return out

    def sample_parameters(self, rng):
        return {
            "front_gap": _u(rng, 14.0, 20.0),
            "rear_gap": _u(rng, 1.0, 3.0),
            "flow": int(rng.integers(0, 3)),
            "flow_gap": _u(rng, 15.0, 30.0),
        }

    def setup(self, world):
        p = world.instance.parameters
        park = world.map.lanes[world.route_lanes[0]]
        s0 = world.route_start_s
        front = s0 + world.params.front_overhang + p["front_gap"] + 2.25
        back = s0 - world.params.rear_overhang - p["rear_gap"] - 2.25
        if front < park.length - 2.0:
            _place(world, "parked_car", park, front)
        if back > 2.0:
            _place(world, "parked_car", park, back)
        drive = world.map.lanes[park.left_id]
        ds, _ = drive.project(park.interpolate(s0)[:2])
        for k in range(p["flow"]):
            behind = _lane_behind(world.map, drive.id, ds, 25.0 + k * p["flow_gap"])
            if behind:
                world.traffic.add_vehicle(
                    "car", behind[0] + world.route_lanes[2:], behind[1], 7.0, background=False
                )


@register
class HighwayMerge(Scenario):
    name = "HighwayMerge"
    abilities = ("Merging",)
    location = "ramp"
    before = (50.0, 85.0)
    after = (40.0, 110.0)
    ego_speed = 0.8

    def triggers(self, m):
        return [(ln.id, ln.length) for ln in m.lanes.values() if ln.ramp == "on"]

    def sample_parameters(self, rng):
        return {
            "flow": int(rng.integers(2, 6)),
            "flow_gap": _u(rng, 16.0, 35.0),
            "flow_speed": _u(rng, 14.0, 20.0),
        }

    def setup(self, world):
        p = world.instance.parameters
        ramp = world.map.lanes[world.instance.trigger_lane]
        main = ramp.yield_to[0]
        eta = world.trigger_route_s / max(world.ego.speed, 5.0)
        lead = p["flow_speed"] * eta
        for k in range(p["flow"]):
            back = _lane_behind(
                world.map, main, world.map.lanes[main].length, lead - 20.0 + k * p["flow_gap"]
            )
            if back and back[0][0] != main or (back and back[1] > 0):
                world.traffic.add_vehicle(
                    "car",
                    back[0] + world.map.lanes[main].successors[:1],
                    back[1],
                    p["flow_speed"],
                    desired_speed=p["flow_speed"],
                    background=False,
                )


@register
class HighwayExit(Scenario):
    name = "HighwayExit"
    abilities = ("Merging",)
    location = "ramp"
    before = (90.0, 160.0)
    after = (30.0, 60.0)
    ego_speed = 0.7

    def triggers(self, m):
        return [(ln.id, 0.0) for ln in m.lanes.values() if ln.ramp == "off"]

    def sample_parameters(self, rng):
        return {
            "flow": int(rng.integers(0, 4)),
            "flow_gap": _u(rng, 25.0, 45.0),
            "flow_speed": _u(rng, 15.0, 22.0),
        }

    def setup(self, world):
        p = world.instance.parameters
        right = world.route_lanes[1]
        ego_s = world.route_start_s
        for k in range(p["flow"]):
            ahead = 10.0 + k * p["flow_gap"]
            if ego_s + ahead < world.map.lanes[right].length - 5.0:
                route = world.traffic.random_route(right)
                world.traffic.add_vehicle(
                    "car",
                    route,
                    ego_s + ahead,
                    p["flow_speed"],
                    desired_speed=p["flow_speed"],
                    background=False,
                )
