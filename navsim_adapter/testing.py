"""Hand-built maps and scenes for tests, doctests, benchmarks and notebooks.

The straight road runs along +x from x = -60 to 400 m: ``lane_0`` (the route, centre y = 0) and
``lane_1`` (centre y = 3.5, not on the route), both in roadblock ``rb_0`` (y in [-1.75, 5.25]).

Examples:
    >>> scene = straight_scene(speed=8.0, agents=[agent("car", x=30.0)])
    >>> len(scene.observation), scene.observation.num_steps
    (1, 51)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, box

from navsim_adapter.map_api import MapAPI
from navsim_adapter.scene import EgoInit, Observation, Scene

__all__ = [
    "TrackSpec",
    "agent",
    "kinematic_states",
    "observation_from_tracks",
    "straight_map",
    "straight_scene",
    "world_episode",
]

LANE_WIDTH = 3.5


def straight_map(x0: float = -60.0, x1: float = 400.0, extra_lanes: int = 1) -> MapAPI:
    """A straight roadblock with ``1 + extra_lanes`` lanes (lane i centred at y = 3.5 i)."""
    lanes = {
        f"lane_{i}": box(x0, (i - 0.5) * LANE_WIDTH, x1, (i + 0.5) * LANE_WIDTH)
        for i in range(1 + extra_lanes)
    }
    top = (extra_lanes + 0.5) * LANE_WIDTH
    return MapAPI(
        "straight",
        {"ROADBLOCK": {"rb_0": box(x0, -0.5 * LANE_WIDTH, x1, top)}, "LANE": lanes},
        baselines={
            k: LineString([(x0, i * LANE_WIDTH), (x1, i * LANE_WIDTH)]) for i, k in enumerate(lanes)
        },
        parents={k: "rb_0" for k in lanes},
        speed_limits={k: 15.0 for k in lanes},
    )


@dataclass
class TrackSpec:
    """A box moving at constant velocity: ``kind`` is a nuPlan type name."""

    kind: str
    x: float
    y: float = 0.0
    heading: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    length: float = 4.5
    width: float = 2.0
    token: str | None = None
    first_step: int = 0
    last_step: int | None = None


def agent(kind: str, **kwargs) -> TrackSpec:
    """Shorthand: ``agent("car", x=20)``; ``car`` means ``vehicle``."""
    return TrackSpec({"car": "vehicle"}.get(kind, kind), **kwargs)


def observation_from_tracks(tracks: Sequence[TrackSpec], num_steps: int = 51) -> Observation:
    """Constant-velocity tracks sampled at 0.1 s."""
    n = len(tracks)
    t = np.arange(num_steps) * 0.1
    xy = np.zeros((num_steps, n, 2))
    vel = np.zeros((num_steps, n, 2))
    heading = np.zeros((num_steps, n))
    present = np.zeros((num_steps, n), dtype=bool)
    for i, tr in enumerate(tracks):
        xy[:, i, 0] = tr.x + tr.vx * t
        xy[:, i, 1] = tr.y + tr.vy * t
        vel[:, i] = (tr.vx, tr.vy)
        heading[:, i] = tr.heading
        last = num_steps - 1 if tr.last_step is None else tr.last_step
        present[tr.first_step : last + 1, i] = True
    return Observation(
        tokens=[tr.token or f"track_{i}" for i, tr in enumerate(tracks)],
        types=[tr.kind for tr in tracks],
        size=np.array([[tr.length, tr.width] for tr in tracks]).reshape(n, 2),
        xy=xy,
        heading=heading,
        velocity=vel,
        present=present,
    )


def straight_scene(
    speed: float = 10.0,
    agents: Sequence[TrackSpec] = (),
    *,
    token: str = "scene_0",
    y: float = 0.0,
    heading: float = 0.0,
    accel: float = 0.0,
    map_api: MapAPI | None = None,
    **kwargs,
) -> Scene:
    """Ego at ``(0, y)`` driving along +x at ``speed``; the human future keeps the speed."""
    t = np.arange(1, 9) * 0.5
    future = np.stack([speed * t, np.zeros(8), np.zeros(8)], -1)
    past_t = np.array([-1.5, -1.0, -0.5, 0.0])
    past = np.stack([speed * past_t, np.full(4, y), np.full(4, heading)], -1)
    dyn = np.tile([speed, 0.0, accel, 0.0], (4, 1))
    return Scene(
        token=token,
        log_name="straight_log",
        map_api=map_api or straight_map(),
        ego=EgoInit(np.array([0.0, y, heading]), np.array([speed, 0.0]), np.array([accel, 0.0])),
        human_future=future,
        observation=observation_from_tracks(agents),
        route_lane_ids=["lane_0"],
        centerline=np.array([[-60.0, 0.0], [400.0, 0.0]]),
        command=np.array([0, 1, 0, 0]),
        human_past=past,
        human_past_dynamics=dyn,
        **kwargs,
    )


def kinematic_states(
    speed: float,
    *,
    accel: float = 0.0,
    x0: float = 0.0,
    y: float = 0.0,
    heading: float = 0.0,
    num_states: int = 41,
) -> np.ndarray:
    """``[1, T, 11]`` hand-made states: straight motion along ``heading``, braking to a stop.

    Position ``s(t) = v t + a t^2 / 2`` until the speed reaches 0 (when ``accel < 0``).
    """
    from navsim_adapter.simulation import StateIndex

    t = np.arange(num_states) * 0.1
    t_stop = -speed / accel if accel < 0 else np.inf
    tc = np.minimum(t, t_stop)
    s = speed * tc + 0.5 * accel * tc**2
    v = speed + accel * tc
    out = np.zeros((1, num_states, StateIndex.SIZE))
    out[0, :, StateIndex.X] = x0 + s * np.cos(heading)
    out[0, :, StateIndex.Y] = y + s * np.sin(heading)
    out[0, :, StateIndex.HEADING] = heading
    out[0, :, StateIndex.VELOCITY_X] = v
    out[0, :, StateIndex.ACCELERATION_X] = np.where(t < t_stop, accel, 0.0)
    return out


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
    ``bevad.logs.records`` so it can be written with ``bevad.logs.writer``.
    """
    import bevad
    from bevad.logs.records import EgoState, EpisodeInfo, Frame, ObjectState
    from bevad.world.maps import make_map
    from bevad.world.rig import RigConfig, build_rig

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
