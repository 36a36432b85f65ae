"""A kinematic bicycle and reference-path helpers for closed-loop controller tests."""

from __future__ import annotations

import math

import numpy as np

WHEELBASE = 2.9  # m, a mid-size car
MAX_STEER = math.radians(70.0)  # front-wheel angle at steer = 1 (CARLA's Lincoln MKZ range)
MAX_ACCEL = 4.0  # m/s^2 at full throttle
MAX_DECEL = 8.0  # m/s^2 at full brake
DT = 0.05  # 20 Hz control


class Bicycle:
    """Rear-axle kinematic bicycle with first-order pedal response."""

    def __init__(self, x=0.0, y=0.0, heading=0.0, speed=0.0):
        self.state = np.array([x, y, heading, speed], dtype=np.float64)

    def step(self, steer: float, throttle: float, brake: float, dt: float = DT) -> None:
        x, y, h, v = self.state
        accel = throttle * MAX_ACCEL - brake * MAX_DECEL - 0.05 * v  # rolling drag
        delta = steer * MAX_STEER
        x += v * math.cos(h) * dt
        y += v * math.sin(h) * dt
        h += v / WHEELBASE * math.tan(delta) * dt
        v = max(v + accel * dt, 0.0)
        self.state[:] = (x, y, h, v)


def straight_route(length: float = 400.0) -> np.ndarray:
    s = np.arange(0.0, length, 0.25)
    return np.stack([s, np.zeros_like(s)], axis=1)


def circle_route(radius: float = 30.0, turns: float = 1.5) -> np.ndarray:
    """Counter-clockwise (left-turning) circle starting at the origin heading +x."""
    ang = np.arange(0.0, 2 * math.pi * turns, 0.25 / radius)
    return np.stack([radius * np.sin(ang), radius * (1 - np.cos(ang))], axis=1)


def plan_from_route(
    route: np.ndarray, pose: np.ndarray, num_points: int = 30, spacing: float = 1.0
):
    """The route ahead of the ego as an ego-frame path ``[num_points, 2]``, and the lateral error."""
    d = np.linalg.norm(route - pose[:2], axis=1)
    i = int(np.argmin(d))
    lateral = _distance_to_polyline(route[max(i - 1, 0) : i + 2], pose[:2])
    seg = np.linalg.norm(np.diff(route[i:], axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = spacing * np.arange(1, num_points + 1)
    xy = np.stack([np.interp(s, arc, route[i:, 0]), np.interp(s, arc, route[i:, 1])], axis=1)
    c, sn = math.cos(pose[2]), math.sin(pose[2])
    rel = xy - pose[:2]
    local = np.stack([c * rel[:, 0] + sn * rel[:, 1], -sn * rel[:, 0] + c * rel[:, 1]], axis=1)
    return local, lateral


def _distance_to_polyline(points: np.ndarray, p: np.ndarray) -> float:
    a, b = points[:-1], points[1:]
    ab = b - a
    t = np.clip(
        np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1
    )
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))
