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
