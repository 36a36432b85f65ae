"""A route as a drivable polyline: lanes joined end to start, lane changes blended sideways.

A route is a list of lane ids where each next lane is a successor or a same-direction neighbour
(a lane change). :class:`RoutePath` turns it into one polyline with arc length, finds the ego's
progress along it, and derives both navigation commands:

* CARLA road option (``tensordict_specs.keys.CARLA_COMMANDS``): ``left`` / ``right`` /
  ``straight`` within 25 m of (or inside) a junction connector of that turn, ``change_lane_left``
  / ``change_lane_right`` within 20 m of (or during) a lane change, else ``lane_follow``.
* NAVSIM driving command (``pdms.md`` 4.1): the route point 20 m ahead in the ego frame; lateral
  >= 2 m is left, <= -2 m right, else straight; ``unknown`` when there is no route.

Examples:
    >>> from bevad.world.maps import make_map
    >>> m = make_map("town02")
    >>> lane = next(ln for ln in m.lanes.values() if ln.kind == "driving" and not ln.is_connector)
    >>> path = RoutePath(m, [lane.id, lane.successors[0]])
    >>> path.length > lane.length
    True
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from bevad.world.lane_graph import MapError, RoadMap

__all__ = ["CHANGE_LENGTH", "RoutePath", "navsim_command_from_route"]

CHANGE_LENGTH = 22.0  # m over which a lane change blends from one lane to the next


@dataclass
class _Segment:
    lane_id: int
    s0: float  # route arc length where the segment starts
    s1: float
    lane_s0: float  # lane arc length at s0
    change: int = 0  # +1 change to the left neighbour, -1 to the right, 0 none


class RoutePath:
    """A route polyline over the lane graph.

    Args:
        road_map: the map.
        lane_ids: route lanes; consecutive ids are successors or same-direction neighbours.
        start_s: arc length on the first lane where the route starts.
        end_s: arc length on the last lane where it ends (default: the lane's end).
        change_at: ``{index: s}``: the lane change into ``lane_ids[index + 1]`` starts at lane
            arc length ``s`` on ``lane_ids[index]`` (default: as early as possible).

    Raises:
        MapError: if two consecutive lanes are neither successors nor neighbours.
    """

    def __init__(
        self,
        road_map: RoadMap,
        lane_ids: list[int],
        start_s: float = 0.0,
        end_s: float | None = None,
        change_at: dict[int, float] | None = None,
    ):
        self.map, self.lane_ids = road_map, list(lane_ids)
        self.start_s, self.change_at = float(start_s), dict(change_at or {})
        lanes = road_map.lanes
        pts: list[np.ndarray] = []
        self.segments: list[_Segment] = []
        cursor = self.start_s
        total = 0.0
        for k, lid in enumerate(self.lane_ids):
            lane = lanes[lid]
            nxt = self.lane_ids[k + 1] if k + 1 < len(self.lane_ids) else None
            last = nxt is None
            stop = min(end_s, lane.length) if last and end_s is not None else lane.length
            if stop < cursor - 1e-6:
                # a lane change that lands past the route's end would make the last segment run
                # backwards (and projections onto the path jump past its end)
                raise MapError(
                    f"route {self.lane_ids}: the lane change into lane {lid} ends at s={cursor:.1f}"
                    f" on that lane, past the route's end there (s={stop:.1f})"
                )
            change = 0
            if nxt is not None and nxt not in lane.successors:
                if nxt == lane.left_id:
                    change = 1
                elif nxt == lane.right_id:
                    change = -1
                else:
                    raise MapError(
                        f"route lanes {lid} -> {nxt} are neither successors nor neighbours"
                    )
                want = self.change_at.get(k, cursor + 3.0)
                stop = float(np.clip(want, cursor, max(cursor, lane.length - CHANGE_LENGTH - 1.0)))
            q = np.arange(cursor, stop, 1.0)
            if len(q) == 0 or stop - q[-1] > 1e-6:
                q = np.append(q, stop)
            piece = lane.interpolate(q)[:, :2]
            seg_len = (
                float(np.linalg.norm(np.diff(piece, axis=0), axis=1).sum())
                if len(piece) > 1
                else 0.0
            )
            self.segments.append(_Segment(lid, total, total + seg_len, cursor, change))
            if pts:
                piece = piece[1:] if np.linalg.norm(piece[0] - pts[-1][-1]) < 1e-6 else piece
            pts.append(piece)
            total += seg_len
            if change and nxt is not None:
                target = lanes[nxt]
                u = np.linspace(0.0, 1.0, int(CHANGE_LENGTH) + 1)[1:]
                a = lane.interpolate(stop + u * CHANGE_LENGTH)[:, :2]
                t_s0, _ = target.project(lane.interpolate(stop)[:2])
                b = target.interpolate(t_s0 + u * CHANGE_LENGTH)[:, :2]
                w = (3 * u**2 - 2 * u**3)[:, None]
                blend = (1 - w) * a + w * b
                blend_len = float(
                    np.linalg.norm(np.diff(np.vstack([pts[-1][-1:], blend]), axis=0), axis=1).sum()
                )
                pts.append(blend)
                total += blend_len
                cursor = min(t_s0 + CHANGE_LENGTH, target.length)
            else:
                cursor = 0.0
        self.points = np.vstack(pts)
        if len(self.points) < 2:
            raise MapError(f"route {self.lane_ids} is shorter than 1 m")
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        d = np.gradient(self.points, axis=0)
        self.headings = np.arctan2(d[:, 1], d[:, 0])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def sample(self, s: float | np.ndarray) -> np.ndarray:
        """Poses ``[..., 3]`` at route arc length(s) ``s``.

        Beyond either end the route continues straight along its end heading, so look-ahead
        and projections near the ends stay meaningful.
        """
        s = np.asarray(s, dtype=np.float64)
        i = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 2)
        a = self.points[i]
        d = self.points[i + 1] - a
        u = (s - self.s[i]) / np.maximum(self.s[i + 1] - self.s[i], 1e-12)
        xy = a + u[..., None] * d
        return np.concatenate([xy, np.arctan2(d[..., 1], d[..., 0])[..., None]], -1)

    def project(
        self, xy: np.ndarray, hint: float | None = None, window: tuple[float, float] = (-15.0, 40.0)
    ) -> tuple[float, float]:
        """Route arc length and signed lateral offset (left positive) of ``xy``.

        With ``hint`` only the stretch ``[hint + window[0], hint + window[1]]`` is searched, so a
        route that passes the same place twice does not jump.
        """
        lo, hi = 0, len(self.points) - 1
        if hint is not None:
            lo, hi = _window(self.s, hint + window[0], hint + window[1])
        a, b = self.points[lo:hi], self.points[lo + 1 : hi + 1]
        ab = b - a
        denom = np.maximum((ab**2).sum(1), 1e-12)
        t = np.clip(((xy - a) * ab).sum(1) / denom, 0.0, 1.0)
        t = self._extend_ends(t, ((xy - a) * ab).sum(1) / denom, lo, hi)
        proj = a + t[:, None] * ab
        dist = np.hypot(*(xy - proj).T)
        k = int(np.argmin(dist))
        s = float(self.s[lo + k] + t[k] * math.sqrt(denom[k]))
        cross = ab[k, 0] * (xy[1] - a[k, 1]) - ab[k, 1] * (xy[0] - a[k, 0])
        return s, float(math.copysign(dist[k], cross))

    def project_many(
        self, xy: np.ndarray, s_lo: float, s_hi: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised :meth:`project` of ``[P, 2]`` points onto the stretch ``[s_lo, s_hi]``.

        Returns:
            ``(s [P], lateral [P], inside [P])``; points beyond the route's ends are projected
            onto its straight continuation (``s < 0`` or ``s > length``, ``inside`` False).
        """
        # every other vertex (2 m apart) is plenty for obstacles and halves the work
        pts, cum = self._coarse
        lo, hi = _window(cum, s_lo, s_hi)
        a, b = pts[lo:hi], pts[lo + 1 : hi + 1]
        ab = b - a
        denom = np.maximum((ab**2).sum(1), 1e-12)
        rel = xy[:, None, :] - a[None]
        raw = (rel * ab[None]).sum(-1) / denom[None]
        t = self._extend_ends(np.clip(raw, 0.0, 1.0), raw, lo, hi, len(pts))
        proj = a[None] + t[..., None] * ab[None]
        d2 = ((xy[:, None, :] - proj) ** 2).sum(-1)
        k = np.argmin(d2, axis=1)
        rows = np.arange(len(xy))
        dist = np.sqrt(d2[rows, k])
        s = cum[lo + k] + t[rows, k] * np.sqrt(denom[k])
        cross = ab[k, 0] * rel[rows, k, 1] - ab[k, 1] * rel[rows, k, 0]
        return s, np.copysign(dist, cross), (s >= 0.0) & (s <= self.length)

    @functools.cached_property
    def _coarse(self) -> tuple[np.ndarray, np.ndarray]:
        n = len(self.points)
        keep = np.unique(np.r_[np.arange(0, n, 2), n - 1])
        return self.points[keep], self.s[keep]

    def _extend_ends(
        self, t: np.ndarray, raw: np.ndarray, lo: int, hi: int, n: int | None = None
    ) -> np.ndarray:
        """Let the first and last route segments continue past their ends (``t`` < 0 or > 1)."""
        t = np.array(t, copy=True)
        if lo == 0:
            t[..., 0] = np.minimum(raw[..., 0], 1.0)
        if hi == (n or len(self.points)) - 1:
            t[..., -1] = np.maximum(raw[..., -1], 0.0)
        return t

    def segment_at(self, s: float) -> _Segment:
        for seg in self.segments:
            if s < seg.s1 + (CHANGE_LENGTH if seg.change else 0.0):
                return seg
        return self.segments[-1]

    def lane_at(self, s: float) -> int:
        """The route lane at arc length ``s``."""
        return self.segment_at(s).lane_id

    def carla_command(self, s: float) -> int:
        """Index into ``CARLA_COMMANDS`` at route arc length ``s``."""
        for seg in self.segments:
            if seg.s1 + (CHANGE_LENGTH if seg.change else 0.0) < s:
                continue
            if seg.s0 > s + 25.0:
                break
            lane = self.map.lanes[seg.lane_id]
            if lane.is_connector:
                return {"left": 0, "right": 1, "straight": 2}[lane.turn]
            if seg.change and seg.s1 - 20.0 <= s:
                return 4 if seg.change > 0 else 5
        return 3

    def navsim_command(self, pose: np.ndarray, s: float) -> int:
        """Index into ``NAVSIM_COMMANDS`` (``pdms.md`` 4.1) for the ego at ``pose`` and progress ``s``."""
        return navsim_command_from_route(self.sample(s + 20.0)[None, :2], pose)


def _window(cum: np.ndarray, s_lo: float, s_hi: float) -> tuple[int, int]:
    """Vertex range ``[lo, hi]`` covering the arc-length stretch ``[s_lo, s_hi]`` of a polyline
    with cumulative lengths ``cum``; at least one segment, also for a stretch beyond either end
    (the end segment then stands for the path's straight continuation).
    """
    n = len(cum)
    lo = min(max(0, int(np.searchsorted(cum, s_lo)) - 1), n - 2)
    hi = max(min(n - 1, int(np.searchsorted(cum, s_hi)) + 1), lo + 1)
    return lo, hi


def navsim_command_from_route(route_xy: np.ndarray | None, pose: np.ndarray) -> int:
    """NAVSIM command from the route point 20 m ahead (``route_xy`` ``[1, 2]``; ``None`` = unknown).

    Examples:
        >>> navsim_command_from_route(np.array([[20.0, 3.0]]), np.zeros(3))  # 3 m to the left
        0
        >>> navsim_command_from_route(np.array([[20.0, -1.0]]), np.zeros(3)), navsim_command_from_route(None, np.zeros(3))
        (1, 3)
    """
    if route_xy is None or len(route_xy) == 0:
        return 3
    dx, dy = route_xy[0, 0] - pose[0], route_xy[0, 1] - pose[1]
    lateral = -math.sin(pose[2]) * dx + math.cos(pose[2]) * dy
    return 0 if lateral >= 2.0 else (2 if lateral <= -2.0 else 1)
