"""The log schema's records: what crosses simulator -> renderer -> log -> dataset.

These are the only types the world, the MCAP logs and the converter share, so each side can be
built and tested alone. They belong to the logs (this module imports nothing of bevad); the world
builds them, the writer and reader store them. World frame: x east, y north, z up, metres; headings counter-clockwise from
+x. Ego poses are at the rear axle. Images are RGB ``uint8 [N_cam, H, W, 3]`` (OpenCV draws BGR;
the renderer converts).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "CameraSpec",
    "EgoState",
    "EpisodeInfo",
    "Frame",
    "ObjectState",
    "StaticScene",
    "TrafficLightState",
]


@dataclass
class CameraSpec:
    """One camera of the rig. ``cam2ego`` maps the OpenCV camera frame to the ego frame."""

    name: str
    width: int
    height: int
    intrinsics: np.ndarray  # [3, 3]
    cam2ego: np.ndarray  # [4, 4]


@dataclass
class EgoState:
    """The ego vehicle at one instant."""

    pose: np.ndarray  # [3] world (x, y, heading), rear axle
    speed: float  # m/s, signed along the heading
    velocity: np.ndarray  # [2] ego frame, m/s
    acceleration: np.ndarray  # [2] ego frame, m/s^2
    yaw_rate: float  # rad/s
    steer_angle: float = 0.0  # front-wheel angle, rad, positive = left


@dataclass
class ObjectState:
    """An actor or static object at one instant.

    ``category`` is one of ``tensordict_specs.keys.DETECTION_CLASSES``; ``kind`` is the finer
    world type (``car``, ``truck``, ``emergency``, ``pedestrian``, ``cyclist``, ``cone``,
    ``barrier``, ``parked_car``, ``construction``, ``traffic_light``, ``stop_sign``, ...).
    """

    track_id: int
    category: str
    kind: str
    center: np.ndarray  # [3] world, box centre
    size: np.ndarray  # [3] (length, width, height)
    yaw: float
    velocity: np.ndarray  # [2] world, m/s
    is_static: bool = False


@dataclass
class TrafficLightState:
    """A signal head and the lane connectors it controls."""

    light_id: int
    state: str  # "red" | "yellow" | "green"
    position: np.ndarray  # [3] world, the head
    lane_connector_ids: list[int] = field(default_factory=list)
    stop_line: np.ndarray | None = None  # [2, 2] world segment


@dataclass
class Frame:
    """What one 10 Hz log step records."""

    timestamp_ns: int
    index: int
    ego: EgoState
    command: int  # index into tensordict_specs.keys.CARLA_COMMANDS
    navsim_command: int  # index into tensordict_specs.keys.NAVSIM_COMMANDS
    objects: list[ObjectState]
    traffic_lights: list[TrafficLightState]
    expert_plan: (
        np.ndarray
    )  # [N, 3] ego-frame poses (x, y, heading) the expert intends, 0.2 s apart
    control: dict[str, float]  # steer [-1, 1], throttle [0, 1], brake [0, 1]
    images: np.ndarray | None = None  # [N_cam, H, W, 3] uint8 RGB


@dataclass
class EpisodeInfo:
    """Log-level facts, written once per episode."""

    scenario: str
    abilities: list[str]
    parameters: dict[str, Any]
    map_id: str
    seed: int
    route: np.ndarray  # [R, 2] world polyline of the route centerline
    route_lane_ids: list[int]
    cameras: list[CameraSpec]
    software_version: str
    outcome: dict[str, Any] = field(default_factory=dict)  # success, infractions, route completion


@dataclass
class StaticScene:
    """The map as the renderer draws it, in world coordinates (built once per map).

    ``polygons`` are ground surfaces drawn in list order (later on top), each ``(xy [K, 2],
    surface)`` with surface one of ``offroad``, ``sidewalk``, ``road``, ``intersection``,
    ``parking``, ``shoulder``, ``crosswalk``. ``lines`` are painted markings ``(xy [K, 2], style)``
    with style one of ``white_solid``, ``white_dashed``, ``yellow_solid``, ``yellow_dashed``,
    ``stop_line``, ``kerb``. Traffic lights and stop signs come per frame as objects/lights.
    """

    polygons: list[tuple[np.ndarray, str]] = field(default_factory=list)
    lines: list[tuple[np.ndarray, str]] = field(default_factory=list)
