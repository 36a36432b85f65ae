"""Seeded procedural maps: a town grid of 3- and 4-way junctions and, optionally, a highway.

:func:`generate_map` lays out a jittered grid of junction nodes joined by two-way roads with 1-3
lanes per direction, optional right-hand parking or shoulder strips and per-road speed limits.
Some interior roads are dropped so 3-way junctions appear. Junctions are signalised (paired
opposite arms share a phase) or all-way stop controlled; the grid's corners are plain bends. A
highway with shoulders runs north of the town, joined to its north-west and north-east corners, with
an off-ramp and an on-ramp to two junctions of the top row. Junctions get stop lines, crosswalks
on each arm and lane connectors for every permitted turn (no U-turns).

:func:`make_map` builds the named built-in maps (:data:`BUILTIN_MAPS`) and caches them.

Examples:
    >>> m = make_map("town01")
    >>> sorted(m.intersections)[:2], m.map_id
    ([0, 1], 'town01')
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import MultiPoint, Polygon

from bevad.world.lane_graph import (
    Crosswalk,
    Intersection,
    Lane,
    MapError,
    Roadblock,
    RoadMap,
    SignalHead,
    offset_polyline,
)

__all__ = ["BUILTIN_MAPS", "EVAL_MAPS", "TRAIN_MAPS", "MapConfig", "generate_map", "make_map"]

LANE_WIDTH = 3.5
EXTRA_WIDTH = {"parking": 2.6, "shoulder": 2.8}
#: Paved road surface beyond the outer edge line of a driving lane (gutter, kerb offset; on the
#: ramps their shoulders), and round every junction's connectors (the kerb returns). The PDMS
#: scorer re-simulates a logged future with NAVSIM's LQR tracker, which runs 0.5-0.8 m wide of
#: the logged path in tight turns and on the ramps; with the road ending at the edge line the
#: expert's own log left the road there (docs/world.md, "The expert's own log scored open loop").
ROAD_EDGE = 1.0
#: Smallest radius of a plain bend's inner road edge. Right-angle bends used to be cut back by
#: the junction rule alone, which left inner lanes with 4-7 m radii: boxes of two cars passing
#: there swing 0.9 m into the next lane, and oncoming cars passed the expert at 0.7 m.
BEND_EDGE_RADIUS = 10.0


@dataclass
class MapConfig:
    """Knobs of the generator (all distances in metres, speeds in m/s)."""

    grid: tuple[int, int] = (4, 3)
    block_length: tuple[float, float] = (95.0, 140.0)
    jitter: float = 5.0
    lane_probs: tuple[float, float, float] = (0.45, 0.4, 0.15)  # 1, 2, 3 lanes per direction
    drop_edge_prob: float = 0.35
    signal_prob: float = 0.55
    parking_prob: float = 0.35
    shoulder_prob: float = 0.2
    urban_speeds: tuple[float, ...] = (8.33, 11.11, 13.89)
    highway: bool = True
    highway_lanes: tuple[int, ...] = (2, 3)
    highway_speed: tuple[float, ...] = (25.0, 27.78)
    extra: dict = field(default_factory=dict)


#: Built-in maps: id -> (seed, config). The last ones are held out for closed-loop evaluation.
BUILTIN_MAPS: dict[str, tuple[int, MapConfig]] = {
    "town01": (101, MapConfig(grid=(4, 3))),
    "town02": (202, MapConfig(grid=(3, 3), highway=False)),
    "town03": (303, MapConfig(grid=(5, 3))),
    "town04": (404, MapConfig(grid=(4, 4), lane_probs=(0.3, 0.45, 0.25))),
    "town05": (505, MapConfig(grid=(3, 4), highway=False, parking_prob=0.5)),
    "town06": (606, MapConfig(grid=(4, 3), signal_prob=0.8)),
    "town07": (707, MapConfig(grid=(4, 3))),
}
EVAL_MAPS = ("town07",)
TRAIN_MAPS = tuple(m for m in BUILTIN_MAPS if m not in EVAL_MAPS)


@dataclass
class _Road:
    id: int
    a: int
    b: int
    ref: np.ndarray  # [K, 2] polyline from node a to node b (road centre)
    n_fwd: int
    n_bwd: int
    extra_fwd: str | None
    extra_bwd: str | None
    speed: float
    ramp: str = ""
    fwd: list[int] = field(default_factory=list)  # lane ids, index 0 = leftmost
    bwd: list[int] = field(default_factory=list)

    @property
    def half_width(self) -> float:
        def side(n, extra):
            return n * LANE_WIDTH + (EXTRA_WIDTH[extra] if extra else 0.0)

        if self.n_bwd == 0:
            return self.n_fwd * LANE_WIDTH / 2 + 0.5
        return max(side(self.n_fwd, self.extra_fwd), side(self.n_bwd, self.extra_bwd))


def _resample(pts: np.ndarray, s0: float, s1: float, step: float = 2.0) -> np.ndarray:
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(math.ceil((s1 - s0) / step)) + 1)
    q = np.linspace(s0, s1, n)
    return np.stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])], -1)


def _bezier(p0, h0, p1, h1, n: int = 16, scale: float = 0.45) -> np.ndarray:
    d = float(np.linalg.norm(p1 - p0))
    c0 = p0 + scale * d * np.array([math.cos(h0), math.sin(h0)])
    c1 = p1 - scale * d * np.array([math.cos(h1), math.sin(h1)])
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t**2 * c1 + t**3 * p1


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class _Builder:
    def __init__(self, map_id: str, seed: int, cfg: MapConfig):
        self.map_id, self.seed, self.cfg = map_id, seed, cfg
        self.rng = np.random.default_rng(seed)
        self.nodes: dict[int, np.ndarray] = {}
        self.junction_nodes: set[int] = set()
        self.roads: list[_Road] = []
        self.lanes: dict[int, Lane] = {}
        self.roadblocks: dict[int, Roadblock] = {}
        self.intersections: dict[int, Intersection] = {}
        self.signals: dict[int, SignalHead] = {}
        self.crosswalks: dict[int, Crosswalk] = {}
        self.carparks: dict[int, Polygon] = {}
        self.stop_lines: dict[int, np.ndarray] = {}
        self.stop_signs: list[list[float]] = []

    # --- layout --------------------------------------------------------------------------------
    def layout(self) -> None:
        cfg, rng = self.cfg, self.rng
        nx, ny = cfg.grid
        xs = np.concatenate([[0.0], np.cumsum(rng.uniform(*cfg.block_length, nx - 1))])
        ys = np.concatenate([[0.0], np.cumsum(rng.uniform(*cfg.block_length, ny - 1))])
        grid = {}
        for i in range(nx):
            for j in range(ny):
                nid = len(self.nodes)
                jitter = rng.uniform(-cfg.jitter, cfg.jitter, 2)
                self.nodes[nid] = np.array([xs[i], ys[j]]) + jitter
                self.junction_nodes.add(nid)
                grid[i, j] = nid
        edges = [(grid[i, j], grid[i + 1, j]) for i in range(nx - 1) for j in range(ny)]
        edges += [(grid[i, j], grid[i, j + 1]) for i in range(nx) for j in range(ny - 1)]
        degree = {n: 0 for n in self.nodes}
        for a, b in edges:
            degree[a] += 1
            degree[b] += 1
        interior = [e for e in edges if degree[e[0]] == 4 or degree[e[1]] == 4]
        for e in [interior[k] for k in rng.permutation(len(interior))]:
            if rng.random() < cfg.drop_edge_prob and degree[e[0]] >= 4 and degree[e[1]] >= 4:
                edges.remove(e)
                degree[e[0]] -= 1
                degree[e[1]] -= 1
        for a, b in edges:
            n = int(rng.choice([1, 2, 3], p=cfg.lane_probs))
            extra_f, extra_b = (self._extra() for _ in range(2))
            speed = float(rng.choice(cfg.urban_speeds))
            self._add_road(
                a, b, np.stack([self.nodes[a], self.nodes[b]]), n, n, extra_f, extra_b, speed
            )
        if cfg.highway:
            self._highway(grid, xs, ys)

    def _extra(self) -> str | None:
        u = self.rng.random()
        if u < self.cfg.parking_prob:
            return "parking"
        if u < self.cfg.parking_prob + self.cfg.shoulder_prob:
            return "shoulder"
        return None

    def _add_road(self, a, b, ref, n_fwd, n_bwd, extra_f, extra_b, speed, ramp="") -> _Road:
        road = _Road(
            len(self.roads),
            a,
            b,
            np.asarray(ref, float),
            n_fwd,
            n_bwd,
            extra_f,
            extra_b,
            speed,
            ramp,
        )
        self.roads.append(road)
        return road

    def _highway(self, grid, xs, ys) -> None:
        nx, ny = self.cfg.grid
        if nx < 4:
            raise MapError(
                f"a highway needs a grid at least 4 nodes wide, got grid={self.cfg.grid}"
            )
        rng = self.rng
        top = max(self.nodes[grid[i, ny - 1]][1] for i in range(nx))
        y_h = top + 62.0
        t1, t2 = grid[1, ny - 1], grid[2, ny - 1]
        nw, ne = self.nodes[grid[0, ny - 1]], self.nodes[grid[nx - 1, ny - 1]]
        # the highway overhangs the town by 150 m each side, joined by two right-angle bends
        hw = self._node([nw[0] - 150.0, y_h], junction=True)
        he = self._node([ne[0] + 150.0, y_h], junction=True)
        w2 = self._node([nw[0] - 150.0, nw[1]], junction=True)
        e2 = self._node([ne[0] + 150.0, ne[1]], junction=True)
        s1 = self._node([self.nodes[t1][0] - 60.0, y_h], junction=False)
        s2 = self._node([self.nodes[t2][0] + 60.0, y_h], junction=False)
        n = int(rng.choice(self.cfg.highway_lanes))
        speed = float(rng.choice(self.cfg.highway_speed))
        segs = []
        for a, b in ((hw, s1), (s1, s2), (s2, he)):
            segs.append(
                self._add_road(
                    a,
                    b,
                    np.stack([self.nodes[a], self.nodes[b]]),
                    n,
                    n,
                    "shoulder",
                    "shoulder",
                    speed,
                )
            )
        for a, b in ((grid[0, ny - 1], w2), (w2, hw), (grid[nx - 1, ny - 1], e2), (e2, he)):
            self._add_road(a, b, np.stack([self.nodes[a], self.nodes[b]]), 2, 2, None, None, 16.67)
        # ramps: one lane, one way; their lane joins the rightmost eastbound lane at a split node
        y_lane = y_h - (n - 0.5) * LANE_WIDTH
        self._ramps = (segs, t1, t2, s1, s2, y_lane)

    def _node(self, xy, junction: bool) -> int:
        nid = len(self.nodes)
        self.nodes[nid] = np.asarray(xy, float)
        if junction:
            self.junction_nodes.add(nid)
        return nid

    def _add_ramp_roads(self) -> None:
        segs, t1, t2, s1, s2, y_lane = self._ramps
        r1, r2 = self.trim_at(t1), self.trim_at(t2)
        p_off = np.array([self.nodes[s1][0], y_lane])
        q_off = self.nodes[t1] + np.array([0.0, r1])
        # ramps leave and join the highway at an angle, so they overlap it only briefly
        off = _bezier(p_off, -0.22, q_off, -math.pi / 2, n=30, scale=0.45)
        q_on = np.array([self.nodes[s2][0], y_lane])
        p_on = self.nodes[t2] + np.array([0.0, r2])
        on = _bezier(p_on, math.pi / 2, q_on, 0.22, n=30, scale=0.45)
        # ramp refs run between split point and the junction's trimmed arm end
        self._add_road(s1, t1, off, 1, 0, None, None, 16.67, ramp="off")
        self._add_road(t2, s2, on, 1, 0, None, None, 16.67, ramp="on")

    def trim_at(self, node: int) -> float:
        if node not in self.junction_nodes:
            return 0.0
        arms = [r for r in self.roads if node in (r.a, r.b)]
        hw = max(r.half_width for r in arms)
        dirs = []
        for r in arms:
            far = r.ref[1] if r.a == node else r.ref[-2]
            d = far - self.nodes[node]
            dirs.append(math.atan2(d[1], d[0]))
        dirs.sort()
        gaps = np.diff(dirs + [dirs[0] + 2 * math.pi])
        sharp = float(gaps.min())
        # a sharp angle between arms needs the roads cut back further so turns stay drivable
        extra = hw / math.tan(sharp / 2) - hw if sharp < math.radians(80) else 0.0
        trim = hw + 1.0 + (5.0 if len(arms) >= 3 else 1.0) + extra
        if len(arms) == 2:
            # a plain bend: cut back far enough for its inner road edge to be an arc of at least
            # BEND_EDGE_RADIUS (tangent length (R + hw) tan(turn / 2) with turn = pi - angle)
            turn = math.pi - sharp
            trim = max(trim, (BEND_EDGE_RADIUS + hw) * math.tan(turn / 2))
        return trim

    # --- lanes ---------------------------------------------------------------------------------
    def build_lanes(self) -> None:
        for road in self.roads:
            seg = np.linalg.norm(np.diff(road.ref, axis=0), axis=1).sum()
            s0 = self.trim_at(road.a) if not road.ramp == "on" else 0.0
            s1 = seg - (self.trim_at(road.b) if road.ramp != "off" else 0.0)
            ref = _resample(road.ref, s0, s1)
            one_way = road.n_bwd == 0
            for direction, n, extra in (
                (1, road.n_fwd, road.extra_fwd),
                (-1, road.n_bwd, road.extra_bwd),
            ):
                if n == 0:
                    continue
                rb = Roadblock(len(self.roadblocks), [])
                self.roadblocks[rb.id] = rb
                ids = []
                for i in range(n):
                    off = ((n - 1) / 2 - i) * LANE_WIDTH if one_way else -(i + 0.5) * LANE_WIDTH
                    ids.append(
                        self._lane(
                            rb,
                            offset_polyline(ref, direction * off),
                            direction,
                            LANE_WIDTH,
                            road.speed,
                            "driving",
                            road,
                        )
                    )
                for k, lid in enumerate(ids):
                    self.lanes[lid].left_id = ids[k - 1] if k > 0 else None
                    self.lanes[lid].right_id = ids[k + 1] if k + 1 < n else None
                if extra:
                    w = EXTRA_WIDTH[extra]
                    off = -(n * LANE_WIDTH + w / 2)
                    eid = self._lane(
                        rb,
                        offset_polyline(ref, direction * off),
                        direction,
                        w,
                        4.0 if extra == "parking" else road.speed,
                        extra,
                        road,
                    )
                    self.lanes[eid].left_id, self.lanes[ids[-1]].right_id = ids[-1], eid
                    if extra == "parking":
                        self.carparks[len(self.carparks)] = self.lanes[eid].polygon
                if direction == 1:
                    road.fwd = ids
                else:
                    road.bwd = ids
            if road.fwd and road.bwd:
                self.lanes[road.fwd[0]].opposite_id = road.bwd[0]
                self.lanes[road.bwd[0]].opposite_id = road.fwd[0]

    def _lane(self, rb, centerline, direction, width, speed, kind, road) -> int:
        pts = centerline if direction == 1 else centerline[::-1].copy()
        lane = Lane(
            len(self.lanes), rb.id, pts, width, speed, kind, ramp=road.ramp, road_id=road.id
        )
        self.lanes[lane.id] = lane
        rb.lane_ids.append(lane.id)
        return lane.id

    def _link(self, a: int, b: int) -> None:
        if b not in self.lanes[a].successors:
            self.lanes[a].successors.append(b)
            self.lanes[b].predecessors.append(a)

    def split_links(self) -> None:
        """Lanes meet end to start at highway split nodes (no connector)."""
        segs, t1, t2, s1, s2, _ = self._ramps
        for r_in, r_out in ((segs[0], segs[1]), (segs[1], segs[2])):
            for a, b in zip(r_in.fwd, r_out.fwd, strict=True):
                self._link(a, b)
            for a, b in zip(r_out.bwd, r_in.bwd, strict=True):
                self._link(a, b)
        off = next(r for r in self.roads if r.ramp == "off")
        on = next(r for r in self.roads if r.ramp == "on")
        self._link(segs[0].fwd[-1], off.fwd[0])
        self._link(on.fwd[0], segs[2].fwd[-1])
        self.lanes[on.fwd[0]].yield_to = [segs[1].fwd[-1]]

    # --- junctions -----------------------------------------------------------------------------
    def junctions(self) -> None:
        rng = self.rng
        for node in sorted(self.junction_nodes):
            arms = [r for r in self.roads if node in (r.a, r.b)]
            if len(arms) < 2:
                continue
            center = self.nodes[node]
            info = []  # (angle, incoming lane ids, outgoing lane ids, road)
            for r in arms:
                inc = r.fwd if r.b == node else r.bwd
                out = r.bwd if r.b == node else r.fwd
                ends = [self.lanes[i].centerline[-1] for i in inc] + [
                    self.lanes[i].centerline[0] for i in out
                ]
                d = np.mean(ends, axis=0) - center
                info.append((math.atan2(d[1], d[0]), inc, out, r))
            info.sort(key=lambda t: t[0])
            n_arms = len(info)
            control = (
                "none"
                if n_arms < 3
                else ("signal" if rng.random() < self.cfg.signal_prob else "stop")
            )
            xid = len(self.intersections)
            conns: list[int] = []
            for ai, (_, inc, _, _) in enumerate(info):
                if not inc:
                    continue
                options = []
                for bi, (_, _, out, _) in enumerate(info):
                    if bi == ai or not out:
                        continue
                    h_in = self.lanes[inc[0]].headings[-1]
                    h_out = self.lanes[out[0]].headings[0]
                    delta = _wrap(h_out - h_in)
                    turn = (
                        "straight"
                        if abs(delta) < math.radians(35)
                        else ("left" if delta > 0 else "right")
                    )
                    options.append((turn, out))
                has_straight = any(t == "straight" for t, _ in options)
                for turn, out in options:
                    nin, nout = len(inc), len(out)
                    if n_arms < 3 or turn == "straight":
                        pairs = {(i, round(i * (nout - 1) / max(nin - 1, 1))) for i in range(nin)}
                        pairs |= {(round(j * (nin - 1) / max(nout - 1, 1)), j) for j in range(nout)}
                    elif turn == "left":
                        k = 1 if has_straight else max(1, nin - (1 if nin > 1 else 0))
                        pairs = {(i, min(i, nout - 1)) for i in range(k)}
                    else:
                        k = 1 if has_straight else max(1, nin // 2 if nin > 1 else 1)
                        pairs = {(nin - 1 - i, nout - 1 - min(i, nout - 1)) for i in range(k)}
                    rb_id = len(self.roadblocks)
                    rb = Roadblock(rb_id, [], is_connector=True, intersection_id=xid)
                    self.roadblocks[rb_id] = rb
                    for i, j in sorted(pairs):
                        conns.append(self._connector(inc[i], out[j], turn, xid, rb))
            self._repair(info, conns, xid)
            hull = [self.lanes[c].polygon for c in conns]
            pts = np.concatenate([shapely.get_coordinates(p) for p in hull])
            poly = MultiPoint(pts).convex_hull.buffer(ROAD_EDGE, quad_segs=4)
            mouths = self._strip_mouths(info)
            if len(mouths):
                poly = MultiPoint(
                    np.concatenate([shapely.get_coordinates(poly), mouths])
                ).convex_hull
            self.intersections[xid] = Intersection(xid, center, control, conns, poly, n_arms)
            if control != "none":
                self._controls(xid, info, control, center)

    def _strip_mouths(self, info: list) -> np.ndarray:
        """Corners of the parking and shoulder strips where the junction's arms meet it.

        The strips (2.6-2.8 m) have no connectors, so the hull of the connectors grown by the
        1.0 m paved edge stopped short of them: at the mouth of an arm with a strip, the road
        stepped in by 1.6-1.8 m into the junction, a notch whose corner NAVSIM's tracker cut in
        a bend (the expert's log left the road by 5 cm there). The kerb return now starts at
        the strip's outer corner, as on a real street.
        """
        out = []
        for _, inc, outg, _ in info:
            for ids, end in ((inc, -1), (outg, 0)):
                if not ids:
                    continue
                extra = self.lanes[ids[-1]].right_id
                if extra is None or self.lanes[extra].kind == "driving":
                    continue
                ln = self.lanes[extra]
                p, h = ln.centerline[end], ln.headings[end]
                n = np.array([-math.sin(h), math.cos(h)]) * ln.width / 2
                out += [p + n, p - n]
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def _connector(self, a: int, b: int, turn: str, xid: int, rb: Roadblock) -> int:
        la, lb = self.lanes[a], self.lanes[b]
        p0, p1 = la.centerline[-1], lb.centerline[0]
        n = max(8, int(np.linalg.norm(p1 - p0)))
        pts = _bezier(p0, la.headings[-1], p1, lb.headings[0], n=n, scale=0.4)
        speed = min(la.speed_limit, lb.speed_limit, 13.89 if turn == "straight" else 7.0)
        c = Lane(
            len(self.lanes),
            rb.id,
            pts,
            LANE_WIDTH,
            speed,
            "driving",
            True,
            turn=turn,
            intersection_id=xid,
            road_id=-1,
        )
        self.lanes[c.id] = c
        rb.lane_ids.append(c.id)
        self._link(a, c.id)
        self._link(c.id, b)
        return c.id

    def _repair(self, info, conns, xid) -> None:
        """Give every outgoing lane a predecessor by fanning out a neighbour's connector."""
        for _, _, out, _ in info:
            for j, lid in enumerate(out):
                if self.lanes[lid].predecessors:
                    continue
                for k in sorted(range(len(out)), key=lambda k: abs(k - j)):
                    preds = self.lanes[out[k]].predecessors
                    if preds:
                        src = self.lanes[preds[0]]
                        rb = self.roadblocks[src.roadblock_id]
                        conns.append(self._connector(src.predecessors[0], lid, src.turn, xid, rb))
                        break

    def _controls(self, xid: int, info, control: str, center: np.ndarray) -> None:
        angles = [a for a, inc, _, _ in info]
        phase_of, n_phases = {}, 0
        for ai in range(len(info)):
            if ai in phase_of or not info[ai][1]:
                continue
            phase_of[ai] = n_phases
            for bi in range(len(info)):
                if (
                    bi != ai
                    and bi not in phase_of
                    and info[bi][1]
                    and abs(_wrap(angles[ai] - angles[bi])) > math.radians(150)
                ):
                    phase_of[bi] = n_phases
                    break
            n_phases += 1
        green = float(self.rng.uniform(8.0, 12.0))
        offset = float(self.rng.uniform(0.0, 60.0))
        for ai, (_, inc, _, road) in enumerate(info):
            if not inc:
                continue
            left, right = self.lanes[inc[0]], self.lanes[inc[-1]]
            seg = np.stack([left.left_boundary[-1], right.right_boundary[-1]])
            for lid in inc:
                ln = self.lanes[lid]
                self.stop_lines[lid] = np.stack([ln.left_boundary[-1], ln.right_boundary[-1]])
            h = right.headings[-1]
            kerb = right.right_boundary[-1] + 0.8 * np.array([math.sin(h), -math.cos(h)])
            if control == "signal":
                hid = len(self.signals)
                conns = [c for lid in inc for c in self.lanes[lid].successors]
                self.signals[hid] = SignalHead(
                    hid,
                    xid,
                    conns,
                    np.array([kerb[0], kerb[1], 4.5]),
                    seg,
                    phase_of[ai],
                    n_phases,
                    green,
                    3.0,
                    1.5,
                    offset,
                )
            else:
                self.stop_signs.append([kerb[0], kerb[1], h + math.pi])
            # crosswalk across the whole arm, between the stop line and the junction core
            r_end = float(np.linalg.norm(np.mean(seg, 0) - center))
            d = (np.mean(seg, 0) - center) / max(r_end, 1e-6)
            nrm = np.array([-d[1], d[0]])
            hw = road.half_width + 0.3
            a0, a1 = r_end - 4.6, r_end - 0.6
            quad = [
                center + d * a0 + nrm * hw,
                center + d * a1 + nrm * hw,
                center + d * a1 - nrm * hw,
                center + d * a0 - nrm * hw,
            ]
            cid = len(self.crosswalks)
            self.crosswalks[cid] = Crosswalk(cid, Polygon(quad), xid)

    def build(self) -> RoadMap:
        self.layout()
        if self.cfg.highway:
            self._add_ramp_roads()
        self.build_lanes()
        if self.cfg.highway:
            self.split_links()
        self.junctions()
        meta = {
            "seed": self.seed,
            "grid": list(self.cfg.grid),
            "highway": self.cfg.highway,
            "road_edge": ROAD_EDGE,
        }
        return RoadMap(
            self.map_id,
            self.lanes,
            self.roadblocks,
            self.intersections,
            self.signals,
            self.crosswalks,
            self.carparks,
            self.stop_lines,
            np.array(self.stop_signs).reshape(-1, 3),
            meta,
        )


def generate_map(map_id: str, seed: int, config: MapConfig | None = None) -> RoadMap:
    """Generate a map from a seed (same seed and config -> identical map).

    Args:
        map_id: the name stored in the map.
        seed: generator seed.
        config: generator knobs; defaults to :class:`MapConfig`.

    Returns:
        The :class:`~bevad.world.lane_graph.RoadMap`.
    """
    return _Builder(map_id, seed, config or MapConfig()).build()


@functools.lru_cache(maxsize=16)
def make_map(map_id: str) -> RoadMap:
    """A built-in map by id (cached).

    Raises:
        MapError: for an unknown id (the message lists the known ones).
    """
    if map_id not in BUILTIN_MAPS:
        raise MapError(f"unknown map {map_id!r}; built-in maps are {sorted(BUILTIN_MAPS)}")
    seed, cfg = BUILTIN_MAPS[map_id]
    return generate_map(map_id, seed, cfg)
