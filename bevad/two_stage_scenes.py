"""EPDMS two-stage groups from world logs: synthetic starts rendered from the world itself.

NAVSIM v2 makes its stage-2 scenes with neural rendering from perturbed ego states about 4 s
after each original scene (``shared/specs/pdms.md`` 2.3). The built-in world renders them
exactly. This is the bevad side of :mod:`navsim_adapter.two_stage` (which never imports the
world), reached through the ``bevad.two_stage_readers`` entry point as world logs reach
``bevad score`` through ``bevad.scene_readers``.

**The world state.** A log is the world's own deterministic run of the episode (the world is
deterministic per seed), every frame a snapshot of it: objects, signal states, ego. Stage 2 of
the scene at frame ``i`` starts at frame ``j = i + 40`` (4 s later, where the stage-1 plan ends);
its scene is cut from the same log (read once per episode, not per scene): the objects of frames
``j ... j + 40`` (the 41-step v2 observation, replayed; the vehicles among them become reactive
IDM traffic when scored, :mod:`navsim_adapter.traffic`), the signal states, the route. Near the
end of a log fewer than 41 frames may follow ``j``; the observation is then extended by
constant-velocity extrapolation of the last logged boxes (lights held), and counted
(:data:`STATS`).

**Synthetic starts** (:class:`SyntheticStart`, :data:`DEFAULT_STARTS`), in NAVSIM v2's spirit
(lateral offsets and speed variants of the logged state; NAVSIM has about 12 per group, five here
to fit the time budget):

- ``c``: the logged ego at ``j`` itself;
- ``l`` / ``r``: 1 m to the left / right of it (perpendicular to the logged path);
- ``slow``: 2 m behind it along the logged path, at 0.8 x the logged speed;
- ``fast``: 2 m ahead of it, at 1.2 x the logged speed.

A start of offset ``(lat, lon)`` and speed factor ``f`` anchored at frame ``j`` is a whole
perturbed ego trajectory: at frame ``t`` the ego is at arclength ``s(j) + lon + f (s(t) - s(j))``
of the logged rear-axle path, shifted ``lat`` to its left, with velocity and acceleration ``f``
times the logged ones (exact for a path traversed ``f`` times as fast over the same times). Its
history (frames ``t - 15, -10, -5``: agent input and EPDMS HC), its "human" future (what the
``human`` planner replays) and the ``prev`` scene 0.5 s before ``now`` all come from that one
trajectory. A start is dropped when its ego box at ``now`` or ``prev`` overlaps an object or
leaves the drivable area (roadblocks, connectors, intersections, car parks); ``c`` never is.

**Cameras** are rendered from the perturbed ego with the log's own rig and the map's static
scene (the renderer of ``bevad collect``, default lighting), then JPEG-coded at the log's
quality like the logged images, so the planner sees the same kind of image in both stages.

Examples:
    >>> start = SyntheticStart("l", lateral=1.0)
    >>> start.name, start.speed
    ('l', 1.0)
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from shapely.prepared import prep

from bevad.geometry import world_to_local_poses
from bevad.logs.reader import LogError, LogReader, skip_message
from bevad.navsim_scenes import (
    FUTURE,
    HISTORY,
    _builtin_map_api,
    _lights,
    _observation,
    _one_hot,
    _route_lanes,
    map_api_from_roadmap,
    nuplan_type,
    scenes_from_frames,
)
from bevad.world.lane_graph import RoadMap
from bevad.world.maps import make_map
from navsim_adapter.map_api import MapAPI
from navsim_adapter.metrics.boxes import boxes_intersect, ego_corners
from navsim_adapter.scene import AgentInput, EgoInit, Observation, Scene
from navsim_adapter.simulation import PACIFICA
from navsim_adapter.two_stage import TwoStageGroup

__all__ = [
    "DEFAULT_STARTS",
    "STAGE_TWO_DELAY",
    "STATS",
    "SyntheticStart",
    "groups_from_frames",
    "groups_from_log",
]

log = logging.getLogger(__name__)

#: frames from a stage-1 scene to its stage-2 starts (4 s at 10 Hz: where its plan ends).
STAGE_TWO_DELAY = 40
#: frames between a scene and its ``prev`` (0.5 s).
PREV = 5
#: v2's observation length (41 steps at 0.1 s).
OBS_STEPS = 41
#: counters of the last calls in this process (starts dropped, observations extrapolated).
STATS: dict[str, int] = {}


@dataclass(frozen=True)
class SyntheticStart:
    """A perturbation of the logged ego (module docstring).

    Attributes:
        name: suffix of the synthetic tokens.
        lateral: offset to the left of the logged path, m.
        longitudinal: offset along the logged path (+ ahead), m.
        speed: factor on the logged speed (and acceleration) along the path.
    """

    name: str
    lateral: float = 0.0
    longitudinal: float = 0.0
    speed: float = 1.0


DEFAULT_STARTS: tuple[SyntheticStart, ...] = (
    SyntheticStart("c"),
    SyntheticStart("l", lateral=1.0),
    SyntheticStart("r", lateral=-1.0),
    SyntheticStart("slow", longitudinal=-2.0, speed=0.8),
    SyntheticStart("fast", longitudinal=2.0, speed=1.2),
)


class _Path:
    """The logged rear-axle path of an episode: arclength per frame, pose at any arclength."""

    def __init__(self, poses: np.ndarray):
        self.poses = poses
        step = np.hypot(*np.diff(poses[:, :2], axis=0).T)
        self.s = np.r_[0.0, np.cumsum(step)]
        keep = np.r_[True, step > 1e-6]  # standing frames add no path
        self.ks, self.kxy = self.s[keep], poses[keep, :2]
        self.kh = np.unwrap(poses[keep, 2])

    def pose(self, q: np.ndarray) -> np.ndarray:
        """``[N, 3]`` poses at arclengths ``q``, extrapolated straight beyond both ends."""
        q = np.atleast_1d(np.asarray(q, dtype=np.float64))
        ks = self.ks
        if len(ks) == 1:  # never moved: straight along the only heading
            h = np.full(len(q), self.poses[0, 2])
            xy = self.kxy[0] + (q - ks[0])[:, None] * np.stack([np.cos(h), np.sin(h)], -1)
            return np.column_stack([xy, h])
        x = np.interp(q, ks, self.kxy[:, 0])
        y = np.interp(q, ks, self.kxy[:, 1])
        h = np.interp(q, ks, self.kh)
        for end, mask in ((0, q < ks[0]), (-1, q > ks[-1])):
            if mask.any():
                dq = q[mask] - ks[end]
                x[mask] = self.kxy[end, 0] + dq * np.cos(self.kh[end])
                y[mask] = self.kxy[end, 1] + dq * np.sin(self.kh[end])
                h[mask] = self.kh[end]
        return np.column_stack([x, y, h])

    def perturbed(self, frames: Sequence[int], start: SyntheticStart, anchor: int) -> np.ndarray:
        """``[N, 3]`` poses of ``start``'s trajectory (anchored at ``anchor``) at ``frames``."""
        idx = np.clip(np.asarray(frames), 0, len(self.s) - 1)
        q = self.s[anchor] + start.longitudinal + start.speed * (self.s[idx] - self.s[anchor])
        out = self.pose(q)
        if start.lateral:
            h = out[:, 2]
            out[:, 0] -= start.lateral * np.sin(h)
            out[:, 1] += start.lateral * np.cos(h)
        return out


_DRIVABLE: dict[int, object] = {}


def _drivable(map_api: MapAPI):
    """The prepared union of the drivable layers (cached per map object)."""
    if id(map_api) in _DRIVABLE:
        return _DRIVABLE[id(map_api)][1]
    polys = [
        p
        for layer in ("ROADBLOCK", "ROADBLOCK_CONNECTOR", "INTERSECTION", "CARPARK_AREA")
        for p in map_api.polygons(layer)
    ]
    area = prep(shapely.unary_union(polys).buffer(1e-6))
    _DRIVABLE[id(map_api)] = (map_api, area)  # the map is kept, so its id stays its own
    return area


_RENDERERS: dict[tuple, object] = {}


def _renderer(road_map: RoadMap, cameras):
    """One renderer per map and rig per process (preparing the static scene is the costly part)."""
    from bevad.world.render import RenderConfig, Renderer

    key = (road_map.map_id, len(cameras), cameras[0].width, cameras[0].height)
    if key not in _RENDERERS:
        renderer = Renderer(cameras, road_map.static_scene(), RenderConfig())
        renderer.reset_lighting()
        _RENDERERS[key] = renderer
    return _RENDERERS[key]


def _extend(obs: Observation, red: np.ndarray, n: int) -> tuple[Observation, np.ndarray]:
    """Observation and light states extended to ``n`` steps (constant velocity, lights held)."""
    have = obs.num_steps
    if have >= n:
        return obs, red
    k = np.arange(1, n - have + 1)[:, None, None] * 0.1
    xy = np.concatenate([obs.xy, obs.xy[-1] + k * obs.velocity[-1]], 0)
    rep = (n - have, 1)
    heading = np.concatenate([obs.heading, np.tile(obs.heading[-1], rep)], 0)
    vel = np.concatenate([obs.velocity, np.tile(obs.velocity[-1], (n - have, 1, 1))], 0)
    present = np.concatenate([obs.present, np.tile(obs.present[-1], rep)], 0)
    red = np.concatenate([red, np.tile(red[-1:], (max(n - len(red), 0), 1))], 0)
    return Observation(obs.tokens, obs.types, obs.size, xy, heading, vel, present), red


def _start_ok(pose: np.ndarray, frame, drivable) -> bool:
    """The ego box at ``pose`` is on the drivable area and touches no object of ``frame``."""
    corners = ego_corners(pose)
    if not all(drivable.contains(shapely.Point(*c)) for c in corners[:4]):
        return False
    for o in frame.objects:
        if nuplan_type(o.category, o.kind) is None:  # signs and lights are not obstacles
            continue
        if abs(o.center[0] - pose[0]) > 12 or abs(o.center[1] - pose[1]) > 12:
            continue
        if boxes_intersect(
            corners[4],
            float(pose[2]),
            PACIFICA.length / 2,
            PACIFICA.width / 2,
            np.asarray(o.center[:2]),
            float(o.yaw),
            float(o.size[0]) / 2,
            float(o.size[1]) / 2,
        ):
            return False
    return True


class _Builder:
    """Synthetic scenes of one episode, each built (and rendered) once."""

    def __init__(self, frames, info, map_api, log_name, cameras, road_map, jpeg_quality):
        self.frames, self.map_api, self.log_name = frames, map_api, log_name
        self.cameras, self.road_map, self.jpeg_quality = cameras, road_map, jpeg_quality
        self.path = _Path(np.stack([np.asarray(f.ego.pose, np.float64) for f in frames]))
        self.centerline = np.asarray(info.route, dtype=np.float64).reshape(-1, 2)
        self.route = _route_lanes(map_api, info.route_lane_ids)
        self.drivable = _drivable(map_api)
        self.cache: dict[tuple, Scene | None] = {}

    def scene(self, t: int, start: SyntheticStart, anchor: int) -> Scene | None:
        """The synthetic scene at frame ``t`` of ``start`` anchored at ``anchor`` (None: invalid)."""
        key_anchor = None if start.speed == 1.0 else anchor  # f = 1: the same trajectory
        key = (t, start, key_anchor)
        if key not in self.cache:
            self.cache[key] = self._build(t, start, anchor, key_anchor)
        return self.cache[key]

    def _build(self, t, start, anchor, key_anchor) -> Scene | None:
        frames = self.frames
        cur = frames[t]
        hist_idx = [t + d for d in HISTORY]
        fut_idx = [t + d for d in FUTURE]
        traj = self.path.perturbed(hist_idx + fut_idx, start, anchor)
        hist, future = traj[: len(HISTORY)], traj[len(HISTORY) :]
        pose = hist[-1]
        if start.name != "c" and not _start_ok(pose, cur, self.drivable):
            STATS["starts_dropped"] = STATS.get("starts_dropped", 0) + 1
            return None
        f = float(start.speed)
        hframes = [frames[max(i, 0)] for i in hist_idx]
        dyn = np.stack([np.r_[fr.ego.velocity[:2], fr.ego.acceleration[:2]] for fr in hframes]) * f
        window = frames[t : t + OBS_STEPS]
        obs = _observation(window)
        light_ids, red = _lights(window)
        if len(window) < OBS_STEPS:
            STATS["observations_extended"] = STATS.get("observations_extended", 0) + 1
            obs, red = _extend(obs, red, OBS_STEPS)
        token = f"{self.log_name}_{cur.index:05d}_{start.name}"
        if key_anchor is not None and key_anchor - t != 0:
            token += f"_a{frames[key_anchor].index:05d}"
        cams = None
        if self.cameras is not None:
            cams = self._render(pose, cur, f)
        agent_input = AgentInput(
            ego_poses=world_to_local_poses(hist, pose),
            velocities=dyn[:, :2].copy(),
            accelerations=dyn[:, 2:].copy(),
            commands=np.stack([_one_hot(fr.navsim_command) for fr in hframes]),
            cameras=cams,
        )
        return Scene(
            token=token,
            log_name=self.log_name,
            map_api=self.map_api,
            ego=EgoInit(pose, dyn[-1, :2], dyn[-1, 2:]),
            human_future=world_to_local_poses(future, pose),
            observation=obs,
            route_lane_ids=self.route,
            centerline=self.centerline,
            command=_one_hot(cur.navsim_command),
            traffic_light_ids=light_ids,
            traffic_light_red=red,
            human_past=hist,
            human_past_dynamics=dyn,
            agent_input=agent_input,
            timestamp_us=int(cur.timestamp_ns // 1000),
        )

    def _render(self, pose: np.ndarray, frame, f: float) -> dict:
        renderer = _renderer(self.road_map, self.cameras)
        images = renderer.render(pose, frame.objects, frame.traffic_lights)
        if self.jpeg_quality:
            images = _jpeg_round_trip(images, self.jpeg_quality)
        return {
            "images": images,
            "intrinsics": np.stack([c.intrinsics for c in self.cameras]).astype(np.float32),
            "cam2ego": np.stack([c.cam2ego for c in self.cameras]).astype(np.float32),
            "carla_command": int(frame.command),
            "speed": float(frame.ego.speed) * f,
            "yaw_rate": float(frame.ego.yaw_rate) * f,
        }


def _jpeg_round_trip(images: np.ndarray, quality: int) -> np.ndarray:
    import cv2

    out = np.empty_like(images)
    for k, rgb in enumerate(images):
        ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        out[k] = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1] if ok else rgb
    return out


def groups_from_frames(
    frames: Sequence,
    info,
    map_api: MapAPI,
    log_name: str,
    *,
    stride: int = 5,
    tokens: Iterable[str] | None = None,
    starts: Sequence[SyntheticStart] = DEFAULT_STARTS,
    cameras: Sequence | None = None,
    road_map: RoadMap | None = None,
    jpeg_quality: int | None = None,
) -> list[TwoStageGroup]:
    """Two-stage groups of one episode's 10 Hz frames.

    Args:
        frames: the episode's frames in time order (with images if the stage-1 agent input
            should carry them).
        info: its ``EpisodeInfo``.
        map_api: the episode's map (scoring).
        log_name: the token prefix.
        stride: frames between stage-1 scenes.
        tokens: only these stage-1 scenes get a group (default: all).
        starts: the synthetic starts (module docstring); the first must be unperturbed-safe
            (it is never dropped when named ``c``).
        cameras: the rig: stage-2 images are rendered from the perturbed ego (None: no images).
        road_map: the world map the renderer draws (needed with ``cameras``).
        jpeg_quality: JPEG-code rendered images at this quality (the log's), None: raw.

    Returns:
        One group per selected stage-1 scene, in log order.

    Raises:
        ValueError: if ``starts`` is empty or has two starts of one name, or ``cameras``
            without ``road_map``.
    """
    if not starts:
        raise ValueError("two-stage groups need at least one synthetic start")
    names = [s.name for s in starts]
    if len(set(names)) != len(names):
        raise ValueError(f"synthetic start names must be unique, got {names}")
    if cameras is not None and road_map is None:
        raise ValueError("rendering stage-2 cameras needs the world map (road_map=)")
    scenes = scenes_from_frames(frames, info, map_api, log_name, stride=stride, cameras=cameras)
    by_frame = {int(s.token.rsplit("_", 1)[1]): s for s in scenes}
    index_of = {f.index: k for k, f in enumerate(frames)}
    wanted = None if tokens is None else set(tokens)
    builder = _Builder(frames, info, map_api, log_name, cameras, road_map, jpeg_quality)
    groups = []
    for frame_index, scene in by_frame.items():
        if wanted is not None and scene.token not in wanted:
            continue
        i = index_of[frame_index]
        previous = by_frame.get(frames[i - PREV].index) if i - PREV >= 0 else None
        j = i + STAGE_TWO_DELAY
        if j >= len(frames):  # the log ends before stage 2 would start: no group
            STATS["groups_without_stage_two"] = STATS.get("groups_without_stage_two", 0) + 1
            continue
        pairs = []
        for start in starts:
            now = builder.scene(j, start, j)
            prev = builder.scene(j - PREV, start, j) if now is not None else None
            if now is not None and prev is not None:
                pairs.append((now, prev))
        groups.append(TwoStageGroup(scene, previous, pairs))
    return groups


def groups_from_log(
    path: str | Path,
    *,
    stride: int = 5,
    cameras: bool = False,
    tokens: Iterable[str] | None = None,
    starts: Sequence[SyntheticStart] = DEFAULT_STARTS,
) -> list[TwoStageGroup]:
    """Two-stage groups of one world MCAP log (the ``bevad.two_stage_readers`` entry point).

    ``cameras=True`` keeps the logged images in stage 1 and renders stage 2's. A log that cannot
    be read gives no groups and the warning ``bevad convert`` gives for it.
    """
    try:
        reader = LogReader(path, decode_images=cameras)
    except LogError as err:
        log.warning(skip_message(path, err))
        return []
    if reader.map_dict is not None:
        road_map = RoadMap.from_dict(reader.map_dict)
        map_api = map_api_from_roadmap(road_map)
    else:
        road_map = make_map(reader.info.map_id) if cameras else None
        map_api = _builtin_map_api(reader.info.map_id)
    frames = list(reader.frames())
    groups = groups_from_frames(
        frames,
        reader.info,
        map_api,
        Path(path).stem,
        stride=stride,
        tokens=tokens,
        starts=starts,
        cameras=reader.cameras if cameras else None,
        road_map=road_map,
        jpeg_quality=getattr(reader, "jpeg_quality", None) if cameras else None,
    )
    log.info("%s: %d frames -> %d two-stage groups", path, len(frames), len(groups))
    return groups
