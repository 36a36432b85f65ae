"""The privileged rule-based expert, in the spirit of PDM-Lite.

It sees the whole world (every actor, signal state and the route) and drives the ego:

* **lateral**: pure pursuit on the route centerline plus a lateral offset profile it adds to
  bypass blocked lanes (same-direction neighbour, or the oncoming lane when oncoming traffic
  leaves a gap), to nudge past cyclists or an opening door, and to make room for an emergency
  vehicle coming from behind;
* **longitudinal**: IDM towards the nearest obstacle in a corridor of ego width along that path
  (vehicles, pedestrians and their 1-2 s predictions, static objects), towards stop lines it may
  not cross (red light, stop sign, right of way from :mod:`bevad.world.rules`, merges), with a
  target speed from the speed limit and the path curvature;
* **route lane changes** only start when the target lane has a gap; otherwise they are postponed.

It returns the controls, its plan (ego-frame poses 0.2 s apart) and the navigation commands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from bevad.geometry import world_to_local_poses
from bevad.world.actors import MERGE_SETBACK, idm
from bevad.world.dynamics import controls_from_targets
from bevad.world.lane_graph import MapError
from bevad.world.path import CHANGE_LENGTH, RoutePath
from bevad.world.state import WorldState

__all__ = ["Expert", "ExpertConfig"]


@dataclass
class ExpertConfig:
    """Expert tuning (SI units)."""

    a_max: float = 2.0
    b_comf: float = 3.0
    headway: float = 1.0
    #: standstill gap to a vehicle ahead. The PDMS scorer re-simulates a logged stop with
    #: NAVSIM's tracker, whose 0.2 s acceleration lag carries the ego about 0.21 s x the speed
    #: it braked from beyond the logged stop (2.9 m from 13.7 m/s): at 3 m the expert's log of
    #: a hard stop behind a braking lead collided in the scorer (docs/world.md).
    min_gap: float = 4.0
    static_gap: float = 9.0  # stop further back from a blocker, to leave room to swerve round it
    #: pass a small blocker (<= 0.8 m into the lane, an opened door) with an in-lane nudge when
    #: the next lane is busy, instead of stopping behind it
    busy_lane_nudge: bool = True
    lat_accel: float = 2.2  # curve speed: v = sqrt(lat_accel / curvature)
    corridor_margin: float = 0.35
    plan_steps: int = 20
    plan_dt: float = 0.2
    speed_factor: float = 1.0


@dataclass
class _Offset:
    a: float  # ramp-in start (route s)
    b: float  # fully shifted
    c: float  # hold until
    e: float  # back to zero
    d: float  # metres, left positive
    tag: str = ""

    def at(self, s: np.ndarray) -> np.ndarray:
        def smooth(u):
            u = np.clip(u, 0.0, 1.0)
            return 3 * u**2 - 2 * u**3

        up = smooth((s - self.a) / max(self.b - self.a, 1e-3))
        down = 1.0 - smooth((s - self.c) / max(self.e - self.c, 1e-3))
        return self.d * np.minimum(up, down)


@dataclass
class Expert:
    """Drives the ego of a :class:`~bevad.world.state.WorldState` with privileged information."""

    world: WorldState
    config: ExpertConfig = field(default_factory=ExpertConfig)

    def __post_init__(self):
        w = self.world
        self.path = RoutePath(w.map, w.route_lanes, w.route_start_s, w.route_end_s)
        self.s = 0.0
        self.offsets: list[_Offset] = []
        self.stop_timer = 0.0
        self.yielding: _Offset | None = None
        self.wait_since: float | None = None
        self._last_t = self._last_t_prev = 0.0
        self.merging = False
        self.change_hold: float | None = None  # route s where a route lane change waits for a gap

    # --- helpers -------------------------------------------------------------------------------
    def offset(self, s: np.ndarray | float) -> np.ndarray:
        s = np.asarray(s, float)
        out = np.zeros_like(s)
        for o in self.offsets:
            out = out + o.at(s)
        return out

    def ref_pose(self, s: np.ndarray | float) -> np.ndarray:
        p = self.path.sample(s)
        d = self.offset(s)
        p = np.array(p, copy=True)
        p[..., 0] -= np.sin(p[..., 2]) * d
        p[..., 1] += np.cos(p[..., 2]) * d
        return p

    def _objects(self, s: float):
        """Objects near the ego projected onto the path: dicts with s range and lateral range.

        Walkers and cyclists also occupy where they will be over the next 2 s.
        """
        w = self.world
        ego_xy = w.ego.pose[:2]
        objs = [
            o
            for o in w.objects
            if abs(o.center[0] - ego_xy[0]) < 80.0 and abs(o.center[1] - ego_xy[1]) < 80.0
        ]
        if not objs:
            return []
        # cheap pre-filter on the centres: only objects near the path ahead get the full treatment
        cs, cd, _ = self.path.project_many(
            np.array([o.center[:2] for o in objs]), s - 20.0, s + 80.0
        )
        objs = [
            o
            for o, a, d in zip(objs, cs, cd, strict=True)
            if abs(d) < 14.0 and s - 70.0 < a < s + 85.0
        ]
        if not objs:
            return []
        ctr = np.array([o.center[:2] for o in objs])
        yaw = np.array([o.yaw for o in objs])
        half = np.array([o.size[:2] for o in objs]) / 2
        vel = np.array([o.velocity for o in objs])
        moving = np.array([not o.is_static and o.category in ("person", "bike") for o in objs])
        local = (
            np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], float)[None] * half[:, None]
        )  # [N,4,2]
        c, si = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        corners = ctr[:, None] + np.stack(
            [c * local[..., 0] - si * local[..., 1], si * local[..., 0] + c * local[..., 1]], -1
        )
        n = len(objs)
        # walkers and cyclists also occupy where they will be over the next 2 s
        mov = np.flatnonzero(moving)
        future = (
            corners[mov][:, None]
            + vel[mov][:, None, None, :] * np.array([0.5, 1.0, 1.5, 2.0])[None, :, None, None]
        )
        pts = np.concatenate([corners.reshape(-1, 2), future.reshape(-1, 2)])
        ps, pd, _ = self.path.project_many(pts, s - 20.0, s + 80.0)
        pd = pd - self.offset(ps)
        cps, cpd = ps[: 4 * n].reshape(n, 4), pd[: 4 * n].reshape(n, 4)
        s0, s1, d0, d1, dc = cps.min(1), cps.max(1), cpd.min(1), cpd.max(1), cpd.mean(1)
        if len(mov):
            fps, fpd = ps[4 * n :].reshape(len(mov), 16), pd[4 * n :].reshape(len(mov), 16)
            s0[mov] = np.minimum(s0[mov], fps.min(1))
            s1[mov] = np.maximum(s1[mov], fps.max(1))
            d0[mov] = np.minimum(d0[mov], fpd.min(1))
            d1[mov] = np.maximum(d1[mov], fpd.max(1))
        ok = np.ones(n, bool)
        return [
            {
                "obj": o,
                "s0": float(s0[k]),
                "s1": float(s1[k]),
                "d0": float(d0[k]),
                "d1": float(d1[k]),
                "dc": float(dc[k]),
            }
            for k, o in enumerate(objs)
            if ok[k]
        ]

    def _blocking(self, rows, s: float, half: float):
        ego = self.world.params
        lo, hi = s - ego.rear_overhang, s + ego.front_overhang
        hits = []
        for r in rows:
            if r["s1"] < lo or r["s0"] > s + 80.0:
                continue
            if r["d1"] < -half or r["d0"] > half:
                continue
            if r["s0"] < hi and r["s1"] > lo:
                # beside or overlapping us: only a blocker if it is ahead of our centre
                if r["s0"] < s:
                    continue
            hits.append(r)
        return hits

    def _lane_clear(
        self, rows, s_lo: float, s_hi: float, d_lo: float, d_hi: float, oncoming_time: float = 0.0
    ) -> bool:
        """Whether no moving vehicle is in the strip ``[s_lo, s_hi] x [d_lo, d_hi]`` (path frame).

        Oncoming vehicles count if they are ahead and would reach ``s_hi`` within
        ``oncoming_time``; vehicles going our way count if they are alongside or would close up
        from behind within 3 s.
        """
        v_ego = self.world.ego.speed
        for r in rows:
            o = r["obj"]
            if o.is_static or o.category == "person":
                continue
            if r["d1"] < d_lo or r["d0"] > d_hi:
                continue
            h = self.path.sample(r["s0"])[2]
            along = float(o.velocity[0] * math.cos(h) + o.velocity[1] * math.sin(h))
            if along < -0.5:
                if r["s1"] > s_lo and r["s0"] < s_hi - along * oncoming_time:
                    return False
            elif along <= 0.5:  # standing: only if beside or ahead of us
                if r["s1"] > self.s - self.world.params.rear_overhang - 1.0 and r["s0"] < s_hi:
                    return False
            elif r["s1"] > s_lo - max(0.0, along - v_ego) * 3.0 and r["s0"] < s_hi:
                return False
        return True

    # --- decisions -----------------------------------------------------------------------------
    def _maybe_bypass(self, rows, hits, s: float, v: float) -> None:
        w = self.world
        static = [
            h
            for h in hits
            if h["obj"].is_static
            or (
                h["obj"].category == "bike"
                and float(np.hypot(*h["obj"].velocity)) < 0.6 * max(v, 3.0)
            )
        ]
        if not static or any(o.tag == "bypass" and o.e > s for o in self.offsets):
            return
        first = min(static, key=lambda h: h["s0"])
        if first["s0"] - (s + w.params.front_overhang) > 40.0:
            return
        cluster = [
            h
            for h in rows
            if h["obj"].is_static
            and first["s0"] - 1.0 <= h["s0"] <= first["s0"] + 40.0
            and h["d1"] > -w.params.width
            and h["d0"] < w.params.width / 2 + 0.6  # in our lane, not parked beyond the next one
        ]
        s_end = max(h["s1"] for h in cluster + [first])
        need = max(h["d1"] for h in cluster + [first]) + w.params.width / 2 + 0.6
        lane = w.map.lanes[self.path.lane_at(first["s0"])]
        side = w.map.lanes.get(lane.left_id) if lane.left_id is not None else None
        if side is not None and side.kind == "driving":
            shift, onc = max(need, lane.width), 0.0
        elif lane.opposite_id is not None:
            shift, onc = need, (s_end - s + 30.0) / max(v, 5.0)
        else:
            shift, onc = need, 0.0
        if shift > lane.width * 1.25:
            return
        if shift > 0.8:
            clear = self._lane_clear(
                rows,
                s - 25.0,
                s_end + 25.0,
                w.params.width / 2 + 0.2,
                shift + lane.width / 2 + 0.5,
                onc,
            ) and (not onc or self._oncoming_lane_clear(lane, s, s_end + 25.0, onc))
            if not clear and (need > 0.8 or not self.config.busy_lane_nudge):
                return
            if not clear:  # the next lane is busy, but an in-lane nudge passes (an open door)
                shift = need
        ramp = float(np.clip(v * 2.0, 8.0, 16.0))
        b = first["s0"] - w.params.front_overhang - 1.0
        a = min(b - 4.0, max(s, b - ramp))
        c = s_end + w.params.rear_overhang + 2.0
        self.offsets.append(_Offset(a, b, c, c + ramp, shift, "bypass"))

    def _oncoming_lane_clear(self, lane, s_lo: float, s_hi: float, horizon: float) -> bool:
        """Lane-graph check of the oncoming lane and the lanes feeding it (round the corner).

        A vehicle there blocks if it is inside the stretch we pass through or would reach it
        within ``horizon`` seconds.
        """
        w = self.world
        occ = w.traffic.last_occ or {}
        opp = w.map.lanes[lane.opposite_id]
        lane_lo = lane.project(self.path.sample(s_lo)[:2])[0]
        lane_hi = lane.project(self.path.sample(s_hi)[:2])[0] + max(0.0, s_hi - self.path.length)
        start, stop = opp.length - lane_hi, opp.length - lane_lo  # the stretch, in opposite-lane s
        frontier = [(opp.id, 0.0)]  # (lane, distance from its end to the start of opp)
        for depth in range(3):
            nxt = []
            for lid, extra in frontier:
                ln = w.map.lanes[lid]
                for rear, front, speed, key in occ.get(lid, ()):
                    if key == "ego" or isinstance(key, int) and key in w.traffic.statics:
                        continue
                    if lid == opp.id:
                        if rear < stop and front > start:
                            return False
                        dist = start - front
                    else:
                        dist = ln.length - front + extra + start
                    if 0.0 <= dist < max(speed, 1.0) * horizon + 10.0:
                        return False
                if depth < 2:
                    # lanes between a predecessor's end and the start of opp add their length
                    step = 0.0 if lid == opp.id else extra + ln.length
                    nxt += [(p, step) for p in ln.predecessors]
            frontier = nxt
        return True

    def _maybe_nudge(self, rows, s: float, v: float, half: float) -> None:
        """Keep right of an oncoming vehicle that cuts into our lane (InvadingTurn)."""
        if any(o.e > s for o in self.offsets):  # not on top of a bypass, a yield or a nudge
            return
        w = self.world
        for r in rows:
            o = r["obj"]
            if o.is_static or o.category != "vehicle" or not (0.0 < r["d0"] < half):
                continue
            h = self.path.sample(r["s0"])[2]
            along = float(o.velocity[0] * math.cos(h) + o.velocity[1] * math.sin(h))
            ahead = r["s0"] - (s + w.params.front_overhang)
            if along > -0.5 or not 0.0 < ahead < 45.0:
                continue
            shift = -min(half - r["d0"] + 0.25, 1.0)
            meet = s + ahead * v / max(v - along, 0.1)  # where we pass each other
            self.offsets.append(_Offset(s, s + 6.0, meet + 8.0, meet + 16.0, shift, "nudge"))
            return

    def _maybe_yield(self, rows, s: float) -> None:
        w = self.world
        behind = [
            r
            for r in rows
            if r["obj"].kind == "emergency" and s - 60.0 < r["s1"] < s and abs(r["dc"]) < 2.0
        ]
        if self.yielding is not None:
            em = [r for r in rows if r["obj"].kind == "emergency"]
            passed = not em or all(r["s0"] > s + w.params.front_overhang + 8.0 for r in em)
            if passed and self.yielding.c > s + 15.0:
                self.yielding.c, self.yielding.e = s + 2.0, s + 16.0
            return
        if not behind:
            return
        lane = w.map.lanes[self.path.lane_at(s)]
        for nid, sign in ((lane.right_id, -1.0), (lane.left_id, 1.0)):
            side = w.map.lanes.get(nid) if nid is not None else None
            if side is None or side.kind != "driving":
                continue
            lo, hi = sorted((sign * 0.5 * lane.width, sign * 1.5 * lane.width))
            if self._lane_clear(
                [r for r in rows if r["obj"].kind != "emergency"], s - 15.0, s + 25.0, lo, hi
            ):
                self.yielding = _Offset(
                    s + 1.0, s + 16.0, s + 400.0, s + 415.0, sign * lane.width, "yield"
                )
                self.offsets.append(self.yielding)
                return

    def _route_change_gap(self, rows, s: float, v: float) -> None:
        """Postpone a route lane change whose target lane is occupied; where it cannot be
        postponed (its lane or the route ends too soon), wait before its start
        (``change_hold``)."""
        self.change_hold = None
        for k, seg in enumerate(self.path.segments):
            if not seg.change or not (0.0 <= seg.s1 - s <= 6.0):
                continue
            lane = self.world.map.lanes[seg.lane_id]
            lo, hi = sorted((seg.change * 0.5 * lane.width, seg.change * 1.8 * lane.width))
            if self._lane_clear(rows, s - 18.0 - 1.5 * v, s + 20.0, lo, hi):
                return
            lane_s = seg.lane_s0 + (s - seg.s0)
            w = self.world
            later = None
            # a later change must still leave the lane before a parked car or obstacle in it
            clear_until = lane_s + 8.0 + CHANGE_LENGTH + w.params.front_overhang + 2.0
            if lane_s + 8.0 < lane.length - CHANGE_LENGTH - 1.0 and not self._static_in_lane(
                rows, lane, lane_s, clear_until
            ):
                change_at = dict(self.path.change_at)
                change_at[k] = lane_s + 8.0
                try:
                    later = RoutePath(
                        w.map, self.path.lane_ids, self.path.start_s, w.route_end_s, change_at
                    )
                except MapError:  # the change would land past the route's end
                    later = None
            if later is None:
                self.change_hold = seg.s1
                return
            self.path = later
            self.s, _ = self.path.project(w.ego.pose[:2], self.s)
            return

    @staticmethod
    def _static_in_lane(rows, lane, lane_s0: float, lane_s1: float) -> bool:
        """Whether a static object overlaps ``lane`` between its arc lengths ``lane_s0..lane_s1``."""
        for r in rows:
            o = r["obj"]
            if not o.is_static:
                continue
            ls, d = lane.project(o.center[:2])
            half_l, half_w = 0.5 * float(o.size[0]), 0.5 * float(o.size[1])
            if lane_s0 - half_l < ls < lane_s1 + half_l and abs(d) < lane.width / 2 + half_w:
                return True
        return False

    def _stop_constraints(self, s: float, v: float) -> float:
        """Distance from the front bumper to the nearest line the ego may not cross."""
        w = self.world
        front = s + w.params.front_overhang
        best = math.inf
        for seg in self.path.segments:
            if seg.s1 < front - 0.5:
                continue
            if seg.s0 > front + 70.0:
                break
            lane = w.map.lanes[seg.lane_id]
            if lane.is_connector:
                to_line = seg.s0 - front
                if to_line < -0.5:
                    break
                rules = w.rules
                commit = v * v / (2 * 2.5) + v * 0.6 + 4.0
                if to_line < commit:
                    stopped = False
                    if rules.control(lane.id) == "stop":
                        if v < 0.3 and to_line < 5.0:
                            self.stop_timer += w.t - self._last_t_prev
                            if self.stop_timer > 0.5:
                                rules.note_waiting("ego", lane.id, w.t)
                        else:
                            self.stop_timer = 0.0
                        stopped = self.stop_timer > 1.0
                    if not rules.request("ego", lane.id, w.t, to_line, v, stopped):
                        best = min(best, max(to_line - 0.5, 0.05))
                elif (
                    rules.must_stop_for_light(lane.id, w.t, to_line, v)
                    or rules.control(lane.id) == "stop"
                ):
                    best = min(best, max(to_line - 0.5, 0.05))
                break
            if lane.yield_to and not self.merging:
                to_merge = seg.s1 - front - MERGE_SETBACK
                if -0.5 < to_merge < 40.0 and w.traffic.last_occ is not None:
                    if w.traffic.merge_blocked(lane, w.traffic.last_occ, to_merge, v, "ego"):
                        best = min(best, max(to_merge - 0.5, 0.05))
                    elif to_merge < 3.0:
                        self.merging = True
        return best

    def _target_speed(self, s: float) -> float:
        w = self.world
        ahead = np.arange(0.0, 45.0, 3.0)
        poses = self.ref_pose(s + ahead)
        dh = np.abs(np.diff(np.unwrap(poses[:, 2]))) / 3.0
        v_curve = np.sqrt(self.config.lat_accel / np.maximum(dh, 1e-4))
        v_lim = np.array([w.map.lanes[self.path.lane_at(x)].speed_limit for x in s + ahead[:-1]])
        allowed = np.sqrt(np.minimum(v_curve, v_lim) ** 2 + 2 * 2.0 * ahead[:-1])
        return float(allowed.min()) * self.config.speed_factor

    # --- act -----------------------------------------------------------------------------------
    def act(self) -> tuple[dict[str, float], np.ndarray]:
        """One decision: ``(control, plan [plan_steps, 3] ego-frame poses)``."""
        w, cfg = self.world, self.config
        ego = w.ego
        v = ego.speed
        self.s, _ = self.path.project(ego.pose[:2], self.s)
        s = self.s
        self.offsets = [o for o in self.offsets if o.e > s - 5.0]
        if self.yielding is not None and self.yielding not in self.offsets:
            self.yielding = None
        rows = self._objects(s)
        self._last_t_prev, self._last_t = self._last_t, w.t
        half = w.params.width / 2 + cfg.corridor_margin
        self._route_change_gap(rows, s, v)
        self._maybe_yield(rows, s)
        self._maybe_nudge(rows, s, v, half)
        hits = self._blocking(rows, s, half)
        self._maybe_bypass(rows, hits, s, v)
        hits = self._blocking(self._objects(s), s, half) if self.offsets else hits
        front = s + w.params.front_overhang
        gap, lead_v, min_gap = math.inf, 0.0, cfg.min_gap
        for h in hits:
            d = h["s0"] - front
            if d < gap:
                o = h["obj"]
                heading = self.path.sample(h["s0"])[2]
                gap = max(d, 0.05)
                lead_v = max(
                    0.0, float(o.velocity @ np.array([math.cos(heading), math.sin(heading)]))
                )
                min_gap = cfg.static_gap if o.is_static else cfg.min_gap
        line = self._stop_constraints(s, v)
        if self.change_hold is not None:  # rear axle stops where the postponed change starts
            line = min(line, max(self.change_hold - s, 0.05))
        if line < gap:
            gap, lead_v, min_gap = line, 0.0, 0.5
        v_des = self._target_speed(s)
        accel = idm(v, v_des, gap, lead_v, cfg.a_max, cfg.b_comf, cfg.headway, min_gap)
        if v < 0.5 and gap < min_gap + 0.5:
            accel = min(accel, -1.0)  # hold the brake while waiting
        accel = max(accel, -w.params.max_decel)
        # pure pursuit on the (offset) reference, from the rear axle
        look = float(np.clip(3.0 + 0.7 * v, 5.0, 18.0))
        target = self.ref_pose(s + look)
        dx, dy = target[0] - ego.pose[0], target[1] - ego.pose[1]
        c, si = math.cos(ego.pose[2]), math.sin(ego.pose[2])
        lx, ly = c * dx + si * dy, -si * dx + c * dy
        alpha = math.atan2(ly, max(lx, 0.1))
        dist = max(math.hypot(lx, ly), 1.0)
        steer = math.atan2(2.0 * w.params.wheelbase * math.sin(alpha), dist)
        control = controls_from_targets(accel, steer, w.params)
        return control, self._plan(s, v, accel, gap, lead_v, min_gap, v_des)

    def _plan(self, s, v, accel, gap, lead_v, min_gap, v_des) -> np.ndarray:
        cfg = self.config
        out = np.zeros(cfg.plan_steps)
        travelled, t = 0.0, 0.0
        sub = 4
        h = cfg.plan_dt / sub
        for k in range(cfg.plan_steps):
            for _ in range(sub):
                g = gap - travelled + lead_v * t if math.isfinite(gap) else math.inf
                a = idm(v, v_des, max(g, 0.05), lead_v, cfg.a_max, cfg.b_comf, cfg.headway, min_gap)
                v = max(0.0, v + a * h)
                travelled += v * h
                t += h
            out[k] = travelled
        poses = self.ref_pose(s + out)
        return world_to_local_poses(poses, self.world.ego.pose).astype(np.float32)
