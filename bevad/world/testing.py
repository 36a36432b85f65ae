"""Hand-made scenes and episodes for tests, doctests and benchmarks (no world simulation needed).

They use the world's renderer and rig and the collector's source interface, so this module sits
in the collection layer (above :mod:`bevad.world` and :mod:`bevad.logs`).

A straight two-way road with a junction ahead, a crosswalk, a stop line and a signal; the ego
drives along it at constant speed among a car, a truck, a pedestrian, a cyclist, cones and a stop
sign. Everything is a plain :mod:`bevad.logs.records` record, rendered by the real renderer.
:func:`world_episode` is a world-style episode on a built-in map (a route through a turn, no
simulation) for the scorer's tests, benchmarks and notebooks.

Examples:
    >>> info, frames = synthetic_episode(num_frames=3, width=32, height=16)
    >>> len(frames), frames[0].images.shape
    (3, (6, 16, 32, 3))
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString

import bevad
from bevad.logs.records import (
    EgoState,
    EpisodeInfo,
    Frame,
    ObjectState,
    StaticScene,
    TrafficLightState,
)
from bevad.world.collect import CollectError, Episode, EpisodeTask, episode_seed
from bevad.world.maps import make_map
from bevad.world.render import Renderer
from bevad.world.rig import RigConfig, build_rig

__all__ = [
    "SyntheticSource",
    "synthetic_episode",
    "synthetic_objects",
    "synthetic_scene",
    "world_episode",
]

FRAME_DT_NS = 100_000_000  # 10 Hz logging


def synthetic_scene() -> StaticScene:
    """A road along x (|y| < 7 m) crossing a road along y at x in [30, 44] m."""
    rect = lambda x0, y0, x1, y1: np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)  # noqa: E731
    polygons = [
        (rect(-200, -40, 200, 40), "offroad"),
        (rect(-200, -9.5, 200, 9.5), "sidewalk"),
        (rect(27.5, -80, 46.5, 80), "sidewalk"),
        (rect(-200, -7, 200, 7), "road"),
        (rect(30, -80, 44, 80), "road"),
        (rect(30, -7, 44, 7), "intersection"),
        (rect(25, -7, 29, 7), "crosswalk"),
        (rect(-60, 7, -30, 12), "parking"),
    ]
    lines = [
        (np.array([[-200, 0.0], [24, 0]]), "yellow_solid"),
        (np.array([[44, 0.0], [200, 0]]), "yellow_solid"),
        (np.array([[-200, -3.5], [24, -3.5]]), "white_dashed"),
        (np.array([[-200, 3.5], [24, 3.5]]), "white_dashed"),
        (np.array([[24, -7.0], [24, 0]]), "stop_line"),
        (np.array([[-200, -7.0], [30, -7]]), "kerb"),
        (np.array([[-200, 7.0], [30, 7]]), "kerb"),
    ]
    return StaticScene(polygons, lines)


def _obj(tid, category, kind, x, y, size, yaw=0.0, v=(0.0, 0.0), static=False) -> ObjectState:
    size = np.asarray(size, float)
    return ObjectState(
        tid,
        category,
        kind,
        np.array([x, y, size[2] / 2]),
        size,
        float(yaw),
        np.asarray(v, float),
        static,
    )


def synthetic_objects(t: float = 0.0) -> list[ObjectState]:
    """Actors of every class at time ``t`` s (the car and cyclist move)."""
    return [
        _obj(1, "vehicle", "car", 18 + 4 * t, -1.75, (4.6, 1.9, 1.6), v=(4.0, 0)),
        _obj(2, "vehicle", "truck", 60 - 6 * t, 1.75, (9.0, 2.5, 3.4), np.pi, v=(-6.0, 0)),
        _obj(3, "vehicle", "emergency", -20, -5.25, (5.0, 2.0, 2.0)),
        _obj(
            4, "person", "pedestrian", 27, -4.0 + 1.2 * t, (0.5, 0.6, 1.75), np.pi / 2, v=(0, 1.2)
        ),
        _obj(5, "bike", "cyclist", 10 + 5 * t, -6.0, (1.8, 0.6, 1.7), v=(5.0, 0)),
        _obj(6, "static_object", "cone", 12, 3.0, (0.4, 0.4, 0.7), static=True),
        _obj(7, "static_object", "barrier", 14, 5.0, (2.0, 0.4, 1.0), static=True),
        _obj(8, "traffic_sign.stop", "stop_sign", 23.5, -8.0, (0.1, 0.8, 2.3), np.pi, static=True),
        _obj(9, "vehicle", "parked_car", -45, 9.5, (4.5, 1.9, 1.5), np.pi / 2, static=True),
        _obj(10, "static_object", "construction", 21, 5.25, (2.0, 1.0, 1.2), static=True),
    ]


def synthetic_lights(t: float = 0.0) -> list[TrafficLightState]:
    """One signal that turns from red to green at 1 s, and one green head across the junction."""
    return [
        TrafficLightState(
            1,
            "red" if t < 1.0 else "green",
            np.array([29.0, -8.5, 4.2]),
            [101],
            np.array([[24.0, -7.0], [24.0, 0.0]]),
        ),
        TrafficLightState(2, "green", np.array([45.0, 8.5, 4.2]), [102, 103]),
    ]


def synthetic_episode(
    num_frames: int = 5, width: int = 256, height: int = 128, seed: int = 0, render: bool = True
) -> tuple[EpisodeInfo, list[Frame]]:
    """An episode of ``num_frames`` 10 Hz frames, rendered with the six-camera rig.

    Args:
        num_frames: frames to make.
        width: image width.
        height: image height.
        seed: stored in the info and used to start the timestamps.
        render: draw the images (otherwise ``Frame.images`` stays None).

    Returns:
        ``(info, frames)``.
    """
    cameras = build_rig(RigConfig(width=width, height=height))
    route = np.stack([np.linspace(-10, 80, 10), np.full(10, -1.75)], axis=1)
    info = EpisodeInfo(
        scenario="SyntheticStraight",
        abilities=["Traffic Sign"],
        parameters={"ego_speed": 5.0, "gap": 18.0},
        map_id="synthetic-0",
        seed=seed,
        route=route,
        route_lane_ids=[11, 12],
        cameras=cameras,
        software_version=bevad.__version__,
        outcome={"success": True, "route_completion": 1.0},
    )
    renderer = Renderer(cameras, synthetic_scene()) if render else None
    frames = []
    t0 = 1_000_000_000 * (1 + seed)
    rng = np.random.default_rng(seed)
    start, speed = -5.0 - rng.uniform(0, 10) * (seed > 0), 5.0 + rng.uniform(0, 3) * (seed > 0)
    for i in range(num_frames):
        t = i * 0.1
        pose = np.array([start + speed * t, -1.75, 0.0])
        plan = np.stack([np.arange(1, 16) * 0.2 * speed, np.zeros(15), np.zeros(15)], axis=1)
        frame = Frame(
            timestamp_ns=t0 + i * FRAME_DT_NS,
            index=i,
            ego=EgoState(pose, speed, np.array([speed, 0.0]), np.array([0.1, 0.0]), 0.01 * i, 0.0),
            command=3,
            navsim_command=1,
            objects=synthetic_objects(t),
            traffic_lights=synthetic_lights(t),
            expert_plan=plan,
            control={"steer": 0.0, "throttle": 0.3, "brake": 0.0},
        )
        if renderer is not None:
            frame.images = renderer.render_frame(frame)
        frames.append(frame)
    return info, frames


class SyntheticSource:
    """An :class:`bevad.world.collect.EpisodeSource` of synthetic episodes (no world needed).

    Episodes alternate between two scenario names; the expert "fails" every fifth episode, so the
    summary table has something to count.

    Args:
        num_frames: frames per episode.
        raise_in: indices of episodes whose simulation raises ``RuntimeError`` after two frames
            were written (a crashing scenario, for the collector's failure isolation).
        die_once: ``(index, marker)``: the first worker to run episode ``index`` writes ``marker``
            and kills its own process mid-episode (``os._exit``), as a crashed or preempted
            machine would; a rerun finds the marker and runs normally (tests of retries).
    """

    scenarios = ("SyntheticStraight", "SyntheticJunction")

    def __init__(
        self,
        num_frames: int = 5,
        raise_in: tuple[int, ...] = (),
        die_once: tuple[int, str] | None = None,
    ) -> None:
        self.num_frames = num_frames
        self.raise_in = tuple(raise_in)
        self.die_once = die_once

    def plan(self, episodes, split, seed, scenarios):
        if split is not None:
            sizes = {"tiny": 2, "small": 4}
            if split not in sizes:
                raise CollectError(f"unknown split {split!r}; synthetic splits: {sorted(sizes)}")
            episodes = sizes[split]
        names = [self.scenarios[i % 2] for i in range(episodes)]
        tasks = [EpisodeTask(i, episode_seed(seed, i), n) for i, n in enumerate(names)]
        return [t for t in tasks if scenarios is None or t.scenario in scenarios]

    def run(self, task, cameras):
        h, w = cameras[0].height, cameras[0].width
        info, frames = synthetic_episode(self.num_frames, w, h, seed=task.seed, render=False)
        info.scenario = task.scenario
        info.outcome = {"success": task.index % 5 != 4, "route_completion": 1.0}
        if task.index in self.raise_in:
            frames = _crash_after(frames, 2, f"synthetic crash in episode {task.index}")
        if self.die_once is not None and task.index == self.die_once[0]:
            frames = _die_midway(frames, Path(self.die_once[1]))
        return Episode(info, {"synthetic": True}, synthetic_scene(), frames)


def _crash_after(frames, n: int, message: str):
    yield from frames[:n]
    raise RuntimeError(message)


def _die_midway(frames, marker: Path):
    for i, frame in enumerate(frames):
        if i == len(frames) // 2 and not marker.exists():
            marker.write_text(str(os.getpid()))
            os._exit(13)  # no cleanup, no exception: the process is simply gone
        yield frame


def world_episode(
    map_id: str = "town01",
    speed: float = 6.0,
    num_frames: int = 140,
    lead_gap: float = 25.0,
    image_size: tuple[int, int] = (32, 16),
):
    """A world-style 10 Hz episode on a built-in map: the ego follows a route through a turn.

    The route is a lane, a turning connector and the lane after it; a lead vehicle drives
    ``lead_gap`` metres ahead at the same speed. Frames carry blank images of ``image_size``
    (width, height) for the six-camera rig. Returns ``(info, frames, road_map)`` in the types of
    ``bevad.logs.records`` so it can be written with ``bevad.logs.writer`` and scored through
    :mod:`bevad.navsim_scenes`.
    """
    cameras = build_rig(RigConfig(width=image_size[0], height=image_size[1]))
    blank = np.zeros((len(cameras), image_size[1], image_size[0], 3), dtype=np.uint8)

    road_map = make_map(map_id)
    lanes = road_map.lanes
    chain = None
    for lane in sorted(lanes.values(), key=lambda ln: ln.id):
        if lane.is_connector or lane.kind != "driving" or lane.length < 60:
            continue
        for c in lane.successors:
            conn = lanes[c]
            if conn.turn in ("left", "right") and conn.successors:
                nxt = lanes[conn.successors[0]]
                if nxt.length > 60:
                    chain = [lane, conn, nxt]
                    break
        if chain:
            break
    if chain is None:  # pragma: no cover - every built-in map has turns
        raise ValueError(f"map {map_id!r} has no lane -> turn -> lane chain")
    raw = LineString(
        np.concatenate([chain[0].centerline, chain[1].centerline[1:], chain[2].centerline[1:]])
    )
    # Drivers do not follow the kinks where lane and connector centerlines meet: resample at
    # 0.5 m and smooth with a 12 m moving average (ends kept) for a continuous curvature.
    dense = shapely.get_coordinates(
        shapely.line_interpolate_point(raw, np.arange(0.0, raw.length, 0.5))
    )
    k = 24
    padded = np.concatenate([np.repeat(dense[:1], k, 0), dense, np.repeat(dense[-1:], k, 0)])
    kernel = np.ones(2 * k + 1) / (2 * k + 1)
    smooth = np.stack([np.convolve(padded[:, d], kernel, mode="valid") for d in range(2)], -1)
    pts = smooth[::4]
    line = LineString(pts)
    s_start = max(chain[0].length - speed * 4.0, 0.0)

    def pose_at(s: float) -> np.ndarray:
        p = np.array(line.interpolate(s).coords[0])
        q = np.array(line.interpolate(s + 0.5).coords[0])
        return np.array([p[0], p[1], np.arctan2(q[1] - p[1], q[0] - p[0])])

    frames = []
    dt = 0.1
    for i in range(num_frames):
        s = s_start + speed * i * dt
        pose = pose_at(s)
        h_prev, h_next = pose_at(s - speed * dt)[2], pose_at(s + speed * dt)[2]
        yaw_rate = float(np.angle(np.exp(1j * (h_next - h_prev)))) / (2 * dt)
        lead = pose_at(s + lead_gap)
        lead_c = lead[:2] + 1.3 * np.array([np.cos(lead[2]), np.sin(lead[2])])
        obj = ObjectState(
            1,
            "vehicle",
            "car",
            np.r_[lead_c, 0.8],
            np.array([4.6, 1.9, 1.6]),
            float(lead[2]),
            speed * np.array([np.cos(lead[2]), np.sin(lead[2])]),
        )
        frames.append(
            Frame(
                timestamp_ns=i * 100_000_000,
                index=i,
                ego=EgoState(
                    pose, speed, np.array([speed, 0.0]), np.array([0.0, speed * yaw_rate]), yaw_rate
                ),
                command=3,
                navsim_command=1,
                objects=[obj],
                traffic_lights=[],
                expert_plan=np.zeros((0, 3)),
                control={"steer": 0.0, "throttle": 0.0, "brake": 0.0},
                images=blank,
            )
        )
    info = EpisodeInfo(
        scenario="TestTurn",
        abilities=[],
        parameters={"speed": speed},
        map_id=map_id,
        seed=0,
        route=pts,
        route_lane_ids=[ln.id for ln in chain],
        cameras=cameras,
        software_version=bevad.__version__,
    )
    return info, frames, road_map
