"""Leaderboard 2.0 route criteria over per-tick world facts -> one :class:`RouteRecord` per route.

:class:`RouteMonitor` is the closed-loop referee: each control tick it receives the ego pose and
speed plus what the world detected (contacts with actors, the traffic lights, off-lane driving,
scenario events) and applies the leaderboard's rules (``closed-loop-metrics.md`` section 1):

* route completion: the route interpolated at 1 m; a waypoint is passed when
  ``(ego - waypoint) . forward > 0``, checking the current waypoint and the next two; RC is the
  arc-length percentage of the furthest passed waypoint (2 dp), 100 once RC > 99 within 10 m of
  the end (the route then ends);
* collisions: one per contact, ignored when the same actor was hit within 5 s, when the ego is
  within 5 m of the previous collision, or when the ego is slower than 0.1 m/s;
* red lights: the ego's front crossing a red light's stop line;
* outside lanes: one entry at the end, with the metres driven off-lane and their percentage of the
  route distance traversed;
* route deviation (> 30 m from the route, or more than 30 % of the route length driven more than
  15 m off it), agent blocked (< 0.1 m/s for 60 s in Bench2Drive, 180 s in LB), route timeout
  (300 s + 1 / (0.1 speed limit) per metre of route) and Bench2Drive's 4000-tick cap end the route.

Examples:
    >>> import numpy as np
    >>> route = np.stack([np.arange(0.0, 101.0), np.zeros(101)], axis=1)
    >>> mon = RouteMonitor(route, "RouteScenario_0_rep0")
    >>> for k in range(200):
    ...     _ = mon.update(np.array([0.6 * k, 0.0, 0.0]), speed=12.0)
    >>> rec = mon.finish()
    >>> rec.route_completion, rec.status, mon.done
    (100.0, 'Perfect', True)
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from bevad.closed_loop.metrics import INFRACTION_KEYS, RouteRecord

__all__ = ["Contact", "CriteriaConfig", "RouteMonitor", "crossed_segment"]

COLLISION_KEYS = {
    "pedestrian": "collisions_pedestrian",
    "vehicle": "collisions_vehicle",
    "layout": "collisions_layout",
}


@dataclass
class CriteriaConfig:
    """Thresholds of the route criteria (defaults: Bench2Drive's fork of Leaderboard 2.0).

    Args:
        dt: seconds per control tick (CARLA: 0.05 s, 20 Hz).
        waypoint_spacing: route interpolation, m.
        waypoint_window: waypoints after the current one checked each tick.
        finish_radius: the route ends at RC > 99 within this distance of the last waypoint, m.
        collision_repeat_time: same actor again within this many seconds is one collision.
        collision_min_distance: a collision this close to the previous one is ignored, m.
        min_speed: below this the ego is "stopped" (collisions ignored, blocked clock runs), m/s.
        blocked_time: seconds stopped that end the route (LB 180, Bench2Drive 60).
        deviation_distance: farther than this from the route ends it at once, m.
        off_route_distance: driving farther than this from the route counts as off route, m.
        off_route_fraction: off-route driving above this fraction of the route length ends it.
        timeout_base: route time budget before the per-metre term, s.
        max_ticks: Bench2Drive's cap on the episode length (None: no cap).
        ego_front: rear axle to front bumper, m (for the stop-line crossing).
    """

    dt: float = 0.05
    waypoint_spacing: float = 1.0
    waypoint_window: int = 2
    finish_radius: float = 10.0
    collision_repeat_time: float = 5.0
    collision_min_distance: float = 5.0
    min_speed: float = 0.1
    blocked_time: float = 60.0
    deviation_distance: float = 30.0
    off_route_distance: float = 15.0
    off_route_fraction: float = 0.3
    timeout_base: float = 300.0
    max_ticks: int | None = 4000
    ego_front: float = 3.9

    @classmethod
    def leaderboard(cls, **kwargs) -> CriteriaConfig:
        """CARLA Leaderboard 2.0's own thresholds (blocked after 180 s, no tick cap)."""
        return cls(**{"blocked_time": 180.0, "max_ticks": None, **kwargs})


@dataclass
class Contact:
    """One contact the world detected this tick.

    Args:
        actor_id: the other actor's id.
        actor_class: ``"vehicle"``, ``"pedestrian"`` or ``"layout"`` (static objects, walls,
            kerbs); anything else is ignored, like CARLA's unclassified actors.
        position: ``[2]`` or ``[3]`` world position of the contact.
    """

    actor_id: int
    actor_class: str
    position: Sequence[float] = field(default_factory=lambda: (0.0, 0.0))


def crossed_segment(p0: np.ndarray, p1: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether the motion p0 -> p1 crosses the segment a-b (2-D, proper or touching).

    Examples:
        >>> import numpy as np
        >>> crossed_segment(np.array([0.0, 0.0]), np.array([2.0, 0.0]), np.array([1.0, -1.0]), np.array([1.0, 1.0]))
        True
    """

    def orient(p, q, r):
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    d1, d2 = orient(a, b, p0), orient(a, b, p1)
    d3, d4 = orient(p0, p1, a), orient(p0, p1, b)
    return (d1 * d2 <= 0) and (d3 * d4 <= 0) and not (d1 == 0 and d2 == 0)


def _fmt(p: Sequence[float]) -> str:
    x, y = float(p[0]), float(p[1])
    z = float(p[2]) if len(p) > 2 else 0.0
    return f"(x={x:.3f}, y={y:.3f}, z={z:.3f})"


class RouteMonitor:
    """The leaderboard's criteria for one route, tick by tick.

    Args:
        route: ``[R, 2]`` world polyline of the route, in driving order.
        route_id: ``RouteScenario_<id>_rep<k>``.
        speed_limit: m/s, for the route time budget.
        cfg: thresholds.
        scenario_name: the route's scenario type (for the ability scores).
        abilities: the abilities the route tests (from ``scenario_name`` when None).
        junction_index: index into the 1 m route of the first junction waypoint (0-based), for
            Bench2Drive's Traffic_Signs check; None when the route has no junction.
        index: the route's position in the route list.
        town_name: map name.
    """

    def __init__(
        self,
        route: np.ndarray,
        route_id: str,
        *,
        speed_limit: float = 13.9,
        cfg: CriteriaConfig | None = None,
        scenario_name: str | None = None,
        abilities: list[str] | None = None,
        junction_index: int | None = None,
        index: int = 0,
        town_name: str | None = None,
    ):
        self.cfg = cfg or CriteriaConfig()
        route = np.asarray(route, dtype=np.float64)
        if route.ndim != 2 or route.shape[1] < 2 or len(route) < 2:
            raise ValueError(f"route must be a [R >= 2, 2] polyline, got shape {list(route.shape)}")
        self.waypoints = self._interpolate(route[:, :2], self.cfg.waypoint_spacing)
        seg = np.linalg.norm(np.diff(self.waypoints, axis=0), axis=1)
        self.accum = np.concatenate([[0.0], np.cumsum(seg)])
        self.route_length = float(self.accum[-1])
        forward = np.diff(self.waypoints, axis=0)
        self.forward = np.concatenate([forward, forward[-1:]], axis=0)
        self.route_id, self.index = route_id, index
        self.scenario_name, self.abilities, self.town_name = scenario_name, abilities, town_name
        self.junction_threshold = (
            None if junction_index is None else (junction_index + 1 + 8) / len(self.waypoints)
        )
        self.time_budget = self.cfg.timeout_base + self.route_length / (
            0.1 * max(speed_limit, 1e-3)
        )
        self.infractions: dict[str, list[str]] = {k: [] for k in INFRACTION_KEYS}
        self.current = 0
        self.route_completion = 0.0
        self.ticks = 0
        self.done = False
        self.failure: str | None = None
        self._last_position: np.ndarray | None = None
        self._last_front: np.ndarray | None = None
        self._stopped_ticks = 0
        self._off_route_m = 0.0
        self._outside_lanes_m = 0.0
        self._collision_actor: dict[int, float] = {}
        self._collision_position: np.ndarray | None = None
        self._lights_run: set[int] = set()
        self.duration_system = 0.0

    @staticmethod
    def _interpolate(route: np.ndarray, spacing: float) -> np.ndarray:
        seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-9])
        route = route[keep]
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))])
        s = np.append(np.arange(0.0, arc[-1], spacing), arc[-1])
        return np.stack([np.interp(s, arc, route[:, 0]), np.interp(s, arc, route[:, 1])], axis=1)

    @property
    def time(self) -> float:
        return self.ticks * self.cfg.dt

    def _add(self, key: str, message: str) -> None:
        self.infractions[key].append(message)

    def _end(self, key: str | None, message: str, failure: str) -> None:
        if key is not None:
            self._add(key, message)
        self.failure = failure
        self.done = True

    def update(
        self,
        pose: np.ndarray,
        speed: float,
        *,
        contacts: Iterable[Contact] = (),
        traffic_lights: Iterable = (),
        outside_lanes: bool = False,
        events: Iterable[tuple[str, str]] = (),
    ) -> bool:
        """Advance one tick; returns ``done`` (the route ended: finished, deviated, blocked, ...).

        Args:
            pose: ``[3]`` ego (x, y, heading) in the world, rear axle.
            speed: ego speed, m/s.
            contacts: contacts the world detected this tick.
            traffic_lights: objects with ``light_id``, ``state`` and ``stop_line`` ``[2, 2]``
                (:class:`bevad.logs.records.TrafficLightState`).
            outside_lanes: the ego is off-road or outside its route lanes this tick.
            events: world-detected ``(record key, message)`` pairs, e.g.
                ``("stop_infraction", ...)``, ``("yield_emergency_vehicle_infractions", ...)``,
                ``("scenario_timeouts", ...)``.
        """
        if self.done:
            return True
        cfg = self.cfg
        pose = np.asarray(pose, dtype=np.float64)
        position = pose[:2]
        front = position + cfg.ego_front * np.array([math.cos(pose[2]), math.sin(pose[2])])
        self.ticks += 1
        moved = (
            0.0
            if self._last_position is None
            else float(np.linalg.norm(position - self._last_position))
        )
        self._update_completion(position)
        self._update_collisions(contacts, position, speed)
        if self._last_front is not None:
            for light in traffic_lights:
                line = getattr(light, "stop_line", None)
                if (
                    getattr(light, "state", "") != "red"
                    or line is None
                    or light.light_id in self._lights_run
                ):
                    continue
                line = np.asarray(line, dtype=np.float64)
                if crossed_segment(self._last_front, front, line[0, :2], line[1, :2]):
                    self._lights_run.add(light.light_id)
                    self._add(
                        "red_light", f"Agent ran a red light {light.light_id} at {_fmt(front)}"
                    )
        for key, message in events:
            if key not in INFRACTION_KEYS:
                raise ValueError(
                    f"RouteMonitor.update: unknown event key {key!r}; accepted: {list(INFRACTION_KEYS)}"
                )
            self._add(key, message)
        if outside_lanes:
            self._outside_lanes_m += moved
        self._last_position, self._last_front = position.copy(), front
        # --- route-ending criteria, in the leaderboard's order of checks ---
        dist = float(np.min(np.linalg.norm(self.waypoints - position, axis=1)))
        if dist > cfg.off_route_distance:
            self._off_route_m += moved
        if self.route_completion >= 100.0:
            self.done = True
        elif (
            dist > cfg.deviation_distance
            or self._off_route_m > cfg.off_route_fraction * self.route_length
        ):
            self._end(
                "route_dev",
                f"Agent deviated from the route at {_fmt(position)}",
                "Agent deviated from the route",
            )
        else:
            # count ticks, not summed seconds, so 60 s is exactly 1200 ticks at 20 Hz
            self._stopped_ticks = self._stopped_ticks + 1 if speed < cfg.min_speed else 0
            if self._stopped_ticks > round(cfg.blocked_time / cfg.dt):
                self._end(
                    "vehicle_blocked", f"Agent got blocked at {_fmt(position)}", "Agent got blocked"
                )
            elif self.time > self.time_budget:
                self._end("route_timeout", "Route timeout.", "Agent timed out")
            elif cfg.max_ticks is not None and self.ticks >= cfg.max_ticks:
                self._end(None, "", "TickRuntime")
        return self.done

    def _update_completion(self, position: np.ndarray) -> None:
        last = len(self.waypoints) - 1
        for i in range(self.current, min(self.current + self.cfg.waypoint_window + 1, last + 1)):
            if float(np.dot(position - self.waypoints[i], self.forward[i])) > 0:
                self.current = i
        self.route_completion = round(
            100.0 * self.accum[self.current] / max(self.route_length, 1e-9), 2
        )
        near_end = float(np.linalg.norm(position - self.waypoints[-1])) < self.cfg.finish_radius
        if self.route_completion > 99.0 and near_end:
            self.route_completion = 100.0

    def _update_collisions(
        self, contacts: Iterable[Contact], position: np.ndarray, speed: float
    ) -> None:
        cfg = self.cfg
        for contact in contacts:
            key = COLLISION_KEYS.get(contact.actor_class)
            if key is None or speed < cfg.min_speed:
                continue
            last = self._collision_actor.get(contact.actor_id)
            if last is not None and self.time - last < cfg.collision_repeat_time:
                continue
            if (
                self._collision_position is not None
                and np.linalg.norm(position - self._collision_position)
                <= cfg.collision_min_distance
            ):
                continue
            self._collision_actor[contact.actor_id] = self.time
            self._collision_position = position.copy()
            pos = list(contact.position) if len(contact.position) else list(position)
            self._add(
                key,
                f"Agent collided against object with type={contact.actor_class} and id={contact.actor_id} at {_fmt(pos)}",
            )

    def crash(self, message: str = "Simulation crashed") -> None:
        """End the route because the simulator or the agent failed; it is recorded as failed."""
        self.failure = message
        self.done = True

    def finish(self) -> RouteRecord:
        """The leaderboard record of the route as driven so far."""
        infractions = {k: list(v) for k, v in self.infractions.items()}
        if self._outside_lanes_m > 0:
            traversed = max(self.accum[self.current], self.cfg.waypoint_spacing)
            pct = min(100.0 * self._outside_lanes_m / traversed, 100.0)
            infractions["outside_route_lanes"] = [
                f"Agent went outside its route lanes for about {self._outside_lanes_m:.3f} meters "
                f"({pct:.2f}% of the completed route)"
            ]
        failure = None if self.route_completion >= 100.0 else self.failure
        return RouteRecord(
            route_id=self.route_id,
            route_completion=self.route_completion,
            infractions=infractions,
            failure=failure,
            index=self.index,
            scenario_name=self.scenario_name,
            abilities=self.abilities,
            junction_threshold=self.junction_threshold,
            route_length=self.route_length,
            duration_game=self.time,
            duration_system=self.duration_system,
            town_name=self.town_name,
        )
