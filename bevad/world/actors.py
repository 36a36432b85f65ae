"""Traffic and actors: IDM vehicles on lane-graph routes, pedestrians, static obstacles.

:class:`Traffic` owns every non-ego actor of an episode. Vehicles (cars, vans, trucks, emergency
vehicles, cyclists) follow a list of lane ids with the intelligent driver model (IDM) towards the
nearest obstacle on their route ahead: another vehicle, a pedestrian, a static object, the ego, a
stop line they may not cross (red light, stop sign, yield at a junction or merge, see
:mod:`bevad.world.rules`). Background vehicles extend their routes at random and respawn near the
ego when they wander off. Walkers follow a polyline at constant speed once triggered. Static
objects never move. Obstacles are put on lanes through the map's STRtree (the lanes their
footprint touches), so a lookup per vehicle is a scan over a few lanes.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np
import shapely

from bevad.logs.records import ObjectState
from bevad.world.dynamics import box_corners
from bevad.world.lane_graph import RoadMap
from bevad.world.rules import RightOfWay

__all__ = ["CATEGORY", "SIZES", "StaticObject", "Traffic", "Vehicle", "Walker"]

#: (length, width, height) per actor kind.
SIZES = {
    "car": (4.6, 1.9, 1.5),
    "van": (5.2, 2.0, 2.1),
    "truck": (7.8, 2.5, 3.2),
    "emergency": (5.8, 2.1, 2.3),
    "cyclist": (1.8, 0.7, 1.7),
    "pedestrian": (0.6, 0.6, 1.75),
    "parked_car": (4.5, 1.9, 1.5),
    "cone": (0.45, 0.45, 0.75),
    "barrier": (0.5, 2.4, 1.0),
    "construction": (1.2, 1.2, 1.8),
    "car_door": (1.0, 0.9, 1.2),
}
#: actor kind -> ``tensordict_specs.keys.DETECTION_CLASSES`` entry.
CATEGORY = {
    "car": "vehicle",
    "van": "vehicle",
    "truck": "vehicle",
    "emergency": "vehicle",
    "parked_car": "vehicle",
    "cyclist": "bike",
    "pedestrian": "person",
    "cone": "static_object",
    "barrier": "static_object",
    "construction": "static_object",
    "car_door": "static_object",
    "stop_sign": "traffic_sign.stop",
}
DT_DEFAULT = 0.05
#: m before a merging lane's end where it starts to overlap the main lane (its give-way line)
MERGE_SETBACK = 14.0


@dataclass
class Vehicle:
    """A lane-following vehicle. ``s`` is the arc length of its centre on ``route[idx]``."""

    id: int
    kind: str
    route: list[int]
    s: float
    speed: float
    desired_speed: float | None = None  # m/s; None = the lane's speed limit
    speed_factor: float = 1.0
    lateral: float = 0.0  # m, left positive
    background: bool = True  # respawned near the ego when it wanders off
    extend: bool = True  # extend the route at random when it runs out
    idx: int = 0
    a_max: float = 1.8
    b_comf: float = 3.0
    headway: float = 1.2
    min_gap: float = 2.5
    forced_decel: float | None = None  # set by a script: brake at this rate until stopped
    ignore_ego: bool = False
    frozen: bool = False
    stop_timer: float = 0.0
    accel: float = 0.0
    done: bool = False

    @property
    def size(self) -> tuple[float, float, float]:
        return SIZES[self.kind]


@dataclass
class Walker:
    """A pedestrian on a polyline; it starts walking at ``start_time`` or when triggered."""

    id: int
    path: np.ndarray  # [P, 2]
    speed: float
    s: float = 0.0
    start_time: float | None = 0.0
    kind: str = "pedestrian"
    loop: bool = False
    _cum: np.ndarray = field(default=None, repr=False)

    on_sidewalk: bool = False  # never enters a lane, so vehicles need not look at it
    blocked_for: float = 0.0
    _last: tuple | None = field(default=None, repr=False)

    def __post_init__(self):
        seg = np.linalg.norm(np.diff(self.path, axis=0), axis=1)
        self._cum = np.concatenate([[0.0], np.cumsum(seg)])
        self._cum_list = self._cum.tolist()

    @property
    def active(self) -> bool:
        return self.start_time is not None

    def pose(self) -> tuple[np.ndarray, float]:
        """``(xy [2], heading)`` now (cached until the walker moves)."""
        if self._last is not None and self._last[0] == self.s:
            return self._last[1], self._last[2]
        cum = self._cum
        s = self.s % cum[-1] if self.loop else min(self.s, cum[-1])
        i = min(max(bisect.bisect_right(self._cum_list, s) - 1, 0), len(self.path) - 2)
        d = self.path[i + 1] - self.path[i]
        u = (s - cum[i]) / max(cum[i + 1] - cum[i], 1e-12)
        xy, h = self.path[i] + u * d, math.atan2(d[1], d[0])
        self._last = (self.s, xy, h)
        return xy, h

    def velocity(self, t: float) -> np.ndarray:
        if not self.moving(t):
            return np.zeros(2)
        _, h = self.pose()
        return self.speed * np.array([math.cos(h), math.sin(h)])

    def heading_of_motion(self) -> float:
        _, h = self.pose()
        return h if self.speed >= 0 else h + math.pi

    def moving(self, t: float) -> bool:
        if not self.active or t < self.start_time:
            return False
        if self.speed < 0:  # walking back to where it came from
            return self.s > 0.0
        return self.loop or self.s < self._cum[-1]


@dataclass
class StaticObject:
    id: int
    kind: str
    pose: np.ndarray  # [3] centre x, y, yaw
    size: tuple[float, float, float] | None = None

    def dims(self) -> tuple[float, float, float]:
        return self.size or SIZES[self.kind]


class Traffic:
    """Every non-ego actor of one episode and their 20 Hz update.

    Args:
        road_map: the map.
        rules: the shared right-of-way bookkeeping.
        rng: the episode's random generator (routes, respawns).
    """

    def __init__(self, road_map: RoadMap, rules: RightOfWay, rng: np.random.Generator):
        self.map, self.rules, self.rng = road_map, rules, rng
        self.vehicles: dict[int, Vehicle] = {}
        self.walkers: dict[int, Walker] = {}
        self.statics: dict[int, StaticObject] = {}
        self._static_occ: dict[int, list[tuple[float, float, float, object]]] = {}
        self._next_id = 1
        self.t = 0.0
        self.last_occ: dict | None = None
        self._pose_cache: dict[int, tuple[tuple, np.ndarray]] = {}
        self.merging: set = set()  # agents that have started to merge

    # --- population ----------------------------------------------------------------------------
    def new_id(self) -> int:
        self._next_id += 1
        return self._next_id - 1

    def add_vehicle(self, kind: str, route: list[int], s: float, speed: float, **kw) -> Vehicle:
        v = Vehicle(self.new_id(), kind, list(route), s, speed, **kw)
        self.vehicles[v.id] = v
        return v

    def add_walker(
        self, path: np.ndarray, speed: float, start_time: float | None = 0.0, **kw
    ) -> Walker:
        w = Walker(self.new_id(), np.asarray(path, float), speed, start_time=start_time, **kw)
        self.walkers[w.id] = w
        return w

    def add_static(self, kind: str, pose: np.ndarray, size=None) -> StaticObject:
        o = StaticObject(self.new_id(), kind, np.asarray(pose, float), size)
        self.statics[o.id] = o
        length, width, _ = o.dims()
        for lane, entry in self._on_lanes(
            box_corners(o.pose, length, width), o.pose[:2], max(length, width) / 2, 0.0, o.id
        ):
            self._static_occ.setdefault(lane, []).append(entry)
        return o

    def random_route(self, lane_id: int, min_length: float = 250.0) -> list[int]:
        route, total = [lane_id], self.map.lanes[lane_id].length
        while total < min_length:
            succ = [
                s
                for s in self.map.lanes[route[-1]].successors
                if self.map.lanes[s].kind == "driving"
            ]
            if not succ:
                break
            route.append(succ[int(self.rng.integers(len(succ)))])
            total += self.map.lanes[route[-1]].length
        return route

    def spawn_background(
        self, n: int, center: np.ndarray, avoid: list[np.ndarray], radius=(15.0, 120.0)
    ) -> int:
        """Place up to ``n`` background vehicles on free driving lanes around ``center``."""
        lanes = [
            ln
            for ln in self.map.lanes.values()
            if ln.kind == "driving" and not ln.is_connector and ln.length > 12.0
        ]
        placed = 0
        for _ in range(n * 8):
            if placed >= n:
                break
            ln = lanes[int(self.rng.integers(len(lanes)))]
            s = float(self.rng.uniform(4.0, ln.length - 4.0))
            p = ln.interpolate(s)
            dist = float(np.hypot(*(p[:2] - center[:2])))
            if not radius[0] <= dist <= radius[1] or not self._free(p[:2], avoid, 14.0):
                continue
            kind = str(self.rng.choice(["car", "car", "car", "van", "truck"]))
            factor = float(self.rng.uniform(0.75, 1.0))
            self.add_vehicle(
                kind,
                self.random_route(ln.id),
                s,
                factor * ln.speed_limit * 0.8,
                speed_factor=factor,
            )
            placed += 1
        return placed

    def _free(self, xy: np.ndarray, avoid: list[np.ndarray], gap: float) -> bool:
        pts = [self.vehicle_pose(v)[:2] for v in self.vehicles.values()] + [a[:2] for a in avoid]
        pts += [o.pose[:2] for o in self.statics.values()]
        return all(np.hypot(*(xy - q)) > gap for q in pts)

    # --- geometry ------------------------------------------------------------------------------
    def vehicle_pose(self, v: Vehicle) -> np.ndarray:
        """``[3]`` centre pose of a vehicle (cached until it moves)."""
        key = (v.route[v.idx], v.s, v.lateral)
        hit = self._pose_cache.get(v.id)
        if hit is not None and hit[0] == key:
            return hit[1]
        p = self._pose(v)
        self._pose_cache[v.id] = (key, p)
        return p

    def _pose(self, v: Vehicle) -> np.ndarray:
        p = self.map.lanes[v.route[v.idx]].interpolate(v.s)
        if v.lateral:
            p = p + np.array([-math.sin(p[2]), math.cos(p[2]), 0.0]) * v.lateral
        return p

    def _on_lanes(self, corners, centre, half_extent, speed, key):
        # shrink the box by 15 cm a side, so merely touching a neighbour lane does not count
        c = np.asarray(centre[:2])
        inner = c + (corners - c) * np.clip(1.0 - 0.3 / np.maximum(2 * half_extent, 0.6), 0.5, 1.0)
        poly = shapely.Polygon(inner)
        out = []
        for lane in self.map.lanes_touching(poly):
            ln = self.map.lanes[lane]
            if ln.kind != "driving":
                continue
            s, _ = ln.project(centre)
            out.append((lane, (s - half_extent, s + half_extent, speed, key)))
        return out

    # --- the update ----------------------------------------------------------------------------
    def occupancy(self, ego: dict | None) -> dict[int, list[tuple[float, float, float, object]]]:
        """``lane -> [(s_rear, s_front, speed, key)]`` of everything a vehicle may run into."""
        occ: dict[int, list] = {k: list(v) for k, v in self._static_occ.items()}
        for v in self.vehicles.values():
            if v.done:
                continue
            half = v.size[0] / 2
            lane = self.map.lanes[v.route[v.idx]]
            occ.setdefault(lane.id, []).append((v.s - half, v.s + half, v.speed, v.id))
            if v.s - half < 0 and v.idx > 0:
                prev = self.map.lanes[v.route[v.idx - 1]].length
                occ.setdefault(v.route[v.idx - 1], []).append(
                    (prev + v.s - half, prev + v.s + half, v.speed, v.id)
                )
            if v.s + half > lane.length and v.idx + 1 < len(v.route):
                occ.setdefault(v.route[v.idx + 1], []).append(
                    (v.s - half - lane.length, v.s + half - lane.length, v.speed, v.id)
                )
        for w in self.walkers.values():
            if w.on_sidewalk:
                continue
            xy, h = w.pose()
            vel = w.velocity(self.t)
            ahead = xy + vel * 1.5  # where it will be: vehicles stop before a crossing walker
            lo, hi = np.minimum(xy, ahead) - 0.5, np.maximum(xy, ahead) + 0.5
            geom = shapely.box(lo[0], lo[1], hi[0], hi[1])
            for lane in self.map.lanes_touching(geom):
                s, _ = self.map.lanes[lane].project(xy)
                occ.setdefault(lane, []).append((s - 0.6, s + 0.6, 0.0, w.id))
        if ego is not None:
            for lane, entry in self._on_lanes(
                ego["corners"], ego["center"][:2], ego["length"] / 2, ego["speed"], "ego"
            ):
                occ.setdefault(lane, []).append(entry)
        return occ

    def step(self, t: float, dt: float, ego: dict | None) -> None:
        """Advance every actor by ``dt``. ``ego`` has corners, center, length, speed (or None)."""
        self.t = t
        occ = self.occupancy(ego)
        self.last_occ = occ
        blockers = self._walker_blockers(ego)
        for w in self.walkers.values():
            if not w.moving(t):
                continue
            if blockers and self._walker_blocked(w, blockers):
                w.blocked_for += dt
                if w.blocked_for > 3.0 and w.speed > 0:  # give up and step back to the kerb
                    w.speed, w.blocked_for = -w.speed, 0.0
                continue
            w.blocked_for = 0.0
            w.s = max(0.0, w.s + w.speed * dt)
        for v in sorted(self.vehicles.values(), key=lambda v: v.id):
            if v.done or v.frozen:
                continue
            v.accel = self._accel(v, occ, t, dt)
        for v in self.vehicles.values():
            if v.done or v.frozen:
                continue
            v.speed = max(0.0, v.speed + v.accel * dt)
            v.s += v.speed * dt
            self._advance(v)
        for vid in [vid for vid, v in self.vehicles.items() if v.done]:
            self.remove(vid)

    def remove(self, actor_id: int) -> None:
        """Take a vehicle out of the episode (it reached the end of its route or wandered off)."""
        self.rules.release(actor_id)
        self.vehicles.pop(actor_id, None)
        self._pose_cache.pop(actor_id, None)

    def _walker_blockers(self, ego: dict | None) -> list:
        """Boxes walkers must not walk into: the ego and vehicles standing on a lane."""
        crossing = [
            w.pose()[0] for w in self.walkers.values() if not w.on_sidewalk and w.moving(self.t)
        ]
        if not crossing:
            return []
        pts = np.array(crossing)

        def near(xy) -> bool:
            return bool((np.abs(pts - xy[:2]).max(1) < 10.0).any())

        boxes = []
        if ego is not None and near(ego["center"]):
            boxes.append(shapely.Polygon(ego["corners"]))
        for v in self.vehicles.values():
            if v.speed < 2.0:
                p = self.vehicle_pose(v)
                if near(p):
                    boxes.append(shapely.Polygon(box_corners(p, v.size[0], v.size[1])))
        return boxes

    def _walker_blocked(self, w: Walker, boxes: list) -> bool:
        """Pedestrians stop rather than walk into a car in front of them."""
        if w.on_sidewalk:
            return False
        xy, _ = w.pose()
        h = w.heading_of_motion()
        ahead = shapely.Point(xy[0] + 0.9 * math.cos(h), xy[1] + 0.9 * math.sin(h))
        return any(b.distance(ahead) < 0.35 for b in boxes)

    def _advance(self, v: Vehicle) -> None:
        lane = self.map.lanes[v.route[v.idx]]
        while v.s > lane.length:
            if v.idx + 1 >= len(v.route):
                if v.extend:
                    v.route += self.random_route(v.route[-1], 200.0)[1:]
                if v.idx + 1 >= len(v.route):
                    v.s, v.speed, v.done = lane.length, 0.0, True
                    return
            v.s -= lane.length
            if lane.is_connector:
                self.rules.release(v.id)
            v.idx += 1
            lane = self.map.lanes[v.route[v.idx]]
            if lane.is_connector:
                self.rules.occupy(v.id, lane.id)
        if v.idx > 8:  # keep routes short
            v.route, v.idx = v.route[v.idx - 2 :], 2

    def _accel(self, v: Vehicle, occ, t: float, dt: float) -> float:
        if v.forced_decel is not None:
            return -v.forced_decel if v.speed > 0 else 0.0
        lanes = self.map.lanes
        length = v.size[0]
        gap, lead_speed = math.inf, 0.0
        base = -v.s  # distance from my centre to the start of route[k]
        limit = v.desired_speed or lanes[v.route[v.idx]].speed_limit * v.speed_factor
        horizon = max(40.0, v.speed * 4.0 + 20.0)
        decided = False
        for k in range(v.idx, len(v.route)):
            lane = lanes[v.route[k]]
            for rear, _front, speed, key in occ.get(lane.id, ()):
                if key == v.id or (v.ignore_ego and key == "ego"):
                    continue
                d = base + rear - length / 2
                if base + rear > 0 and d < gap:
                    gap, lead_speed = max(d, 0.05), speed
            end = base + lane.length
            nxt = lanes[v.route[k + 1]] if k + 1 < len(v.route) else None
            to_line = end - length / 2
            if nxt is not None and nxt.is_connector and not decided and to_line > -0.5:
                decided = True
                commit_dist = v.speed * v.speed / (2 * 2.5) + v.speed * 0.6 + 4.0
                ok_light = not self.rules.must_stop_for_light(nxt.id, t, to_line, v.speed)
                if ok_light and to_line < 60.0:
                    self.rules.note_approach(v.id, nxt.id, max(to_line, 0.0) / max(v.speed, 1.0))
                if to_line < commit_dist:
                    stopped = self._stopped_at_line(v, nxt.id, to_line, dt, t)
                    if not self.rules.request(v.id, nxt.id, t, to_line, v.speed, stopped):
                        # a line is not a car: come to rest about 1 m before it, not s0 before
                        line_gap = to_line - 1.0 + v.min_gap
                        if line_gap < gap:
                            gap, lead_speed = max(line_gap, 0.05), 0.0
            to_merge = end - length / 2 - MERGE_SETBACK
            if lane.yield_to and -0.5 < to_merge < 40.0 and v.id not in self.merging:
                if self.merge_blocked(lane, occ, to_merge, v.speed, v.id):
                    if to_merge - 1.0 + v.min_gap < gap:
                        gap, lead_speed = max(to_merge - 1.0 + v.min_gap, 0.05), 0.0
                elif to_merge < 3.0:
                    self.merging.add(v.id)  # committed: do not stop inside the merge zone
            base = end
            if base > horizon:
                break
        return idm(v.speed, limit, gap, lead_speed, v.a_max, v.b_comf, v.headway, v.min_gap)

    def _stopped_at_line(
        self, v: Vehicle, connector: int, to_line: float, dt: float, t: float
    ) -> bool:
        if self.rules.control(connector) != "stop":
            return False
        if v.speed < 0.3 and to_line < 5.0:
            v.stop_timer += dt
            if v.stop_timer > 0.5:
                self.rules.note_waiting(v.id, connector, t)
        else:
            v.stop_timer = 0.0
        return v.stop_timer > 1.0

    def merge_blocked(self, lane, occ, dist: float, speed: float, me=None) -> bool:
        """Whether an agent ``dist`` m before the merge line of ``lane`` must wait.

        The line sits :data:`MERGE_SETBACK` m before the lane end, where the ramp starts to
        overlap the main lane. Wait while a main-lane vehicle is alongside, or would reach the
        merge before we are through it plus 3 s, or the merged lane just ahead is slow.
        """
        eta = (max(dist, 0.0) + MERGE_SETBACK) / max(speed, 2.0)
        for p in lane.yield_to:
            plen = self.map.lanes[p].length
            for rear, front, sp, key in occ.get(p, ()):
                if key == me:
                    continue
                alongside = plen - front < MERGE_SETBACK + 5.0 and plen - rear > -3.0
                other_eta = (plen - front) / max(sp, 0.5)
                if alongside or 0.0 <= other_eta < eta + 3.0:
                    return True
            for s_lane in self.map.lanes[p].successors:
                for rear, _, sp, key in occ.get(s_lane, ()):
                    if key != me and rear < 10.0 and sp < speed + 2.0:
                        return True
        return False

    # --- output --------------------------------------------------------------------------------
    def objects(self) -> list[ObjectState]:
        """Every actor as an :class:`ObjectState` (static objects last)."""
        out = []
        for v in self.vehicles.values():
            p = self.vehicle_pose(v)
            length, width, height = v.size
            vel = v.speed * np.array([math.cos(p[2]), math.sin(p[2])])
            out.append(
                ObjectState(
                    v.id,
                    CATEGORY[v.kind],
                    v.kind,
                    np.array([p[0], p[1], height / 2]),
                    np.array(v.size),
                    float(p[2]),
                    vel,
                )
            )
        for w in self.walkers.values():
            xy, h = w.pose()
            size = SIZES[w.kind]
            out.append(
                ObjectState(
                    w.id,
                    CATEGORY[w.kind],
                    w.kind,
                    np.array([xy[0], xy[1], size[2] / 2]),
                    np.array(size),
                    h,
                    w.velocity(self.t),
                )
            )
        for o in self.statics.values():
            size = o.dims()
            out.append(
                ObjectState(
                    o.id,
                    CATEGORY[o.kind],
                    o.kind,
                    np.array([o.pose[0], o.pose[1], size[2] / 2]),
                    np.array(size),
                    float(o.pose[2]),
                    np.zeros(2),
                    True,
                )
            )
        return out


def idm(
    v: float,
    v0: float,
    gap: float,
    v_lead: float,
    a_max: float,
    b: float,
    headway: float,
    s0: float,
) -> float:
    """Intelligent driver model acceleration, clipped to ``[-9, a_max]``.

    Examples:
        >>> round(idm(10.0, 10.0, math.inf, 0.0, 1.5, 3.0, 1.2, 2.0), 6)  # at target speed, free road
        0.0
    """
    free = 1.0 - (v / max(v0, 0.1)) ** 4
    if math.isinf(gap):
        return min(max(a_max * free, -9.0), a_max)
    s_star = s0 + max(0.0, v * headway + v * (v - v_lead) / (2 * math.sqrt(a_max * b)))
    return min(max(a_max * (free - (s_star / max(gap, 0.05)) ** 2), -9.0), a_max)
