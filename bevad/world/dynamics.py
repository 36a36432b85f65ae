"""Ego dynamics: a kinematic bicycle about the rear axle with nuPlan Pacifica dimensions.

Controls are the contract's ``steer`` in [-1, 1] (positive = left), ``throttle`` and ``brake`` in
[0, 1]. They map linearly to a commanded front-wheel angle (``steer * max_steer``) and a commanded
acceleration (``throttle * max_accel - brake * max_decel``), which reach the vehicle through
first-order lags as in the NAVSIM bicycle (``pdms.md`` 3.3; we keep its 0.2 s acceleration and
0.05 s steering time constants). Speed never goes negative (no reverse gear).

Examples:
    >>> car = KinematicBicycle(np.array([0.0, 0.0, 0.0]), speed=10.0)
    >>> for _ in range(20):
    ...     car.step({"steer": 0.0, "throttle": 0.0, "brake": 0.0}, 0.05)
    >>> round(float(car.pose[0]), 3), round(car.speed, 3)
    (10.0, 10.0)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bevad import geometry as G
from bevad.logs.records import EgoState

__all__ = ["PACIFICA", "ControlError", "KinematicBicycle", "VehicleParams", "controls_from_targets"]


class ControlError(ValueError):
    """A control dict with a missing key or a value outside its range."""


@dataclass(frozen=True)
class VehicleParams:
    """Ego geometry and actuator limits (geometry: nuPlan Pacifica, ``pdms.md`` 3.1)."""

    length: float = G.PACIFICA_LENGTH
    width: float = G.PACIFICA_WIDTH
    height: float = G.PACIFICA_HEIGHT
    wheelbase: float = G.PACIFICA_WHEEL_BASE
    rear_axle_to_center: float = G.PACIFICA_REAR_AXLE_TO_CENTER
    max_steer: float = 0.7  # rad at steer = 1
    max_accel: float = 4.0  # m/s^2 at throttle = 1
    max_decel: float = 8.0  # m/s^2 at brake = 1
    accel_time_constant: float = 0.2
    steer_time_constant: float = 0.05

    @property
    def front_overhang(self) -> float:
        """Rear axle to front bumper."""
        return self.rear_axle_to_center + self.length / 2

    @property
    def rear_overhang(self) -> float:
        """Rear axle to rear bumper."""
        return self.length / 2 - self.rear_axle_to_center


PACIFICA = VehicleParams()


def _check_controls(control: dict[str, float]) -> tuple[float, float, float]:
    try:
        steer, throttle, brake = (float(control[k]) for k in ("steer", "throttle", "brake"))
    except KeyError as err:
        raise ControlError(
            f"control dict is missing {err.args[0]!r}; expected keys steer, throttle, brake"
        ) from None
    for name, v, lo in (("steer", steer, -1.0), ("throttle", throttle, 0.0), ("brake", brake, 0.0)):
        if not (lo - 1e-6 <= v <= 1.0 + 1e-6) or math.isnan(v):
            raise ControlError(f"control {name}={v} is outside [{lo}, 1]; clip it before stepping")
    return steer, throttle, brake


def controls_from_targets(
    accel: float, steer_angle: float, params: VehicleParams = PACIFICA
) -> dict[str, float]:
    """Inverse of the control mapping: a wanted acceleration and wheel angle -> controls.

    Examples:
        >>> controls_from_targets(-4.0, 0.35)
        {'steer': 0.5, 'throttle': 0.0, 'brake': 0.5}
    """
    return {
        "steer": float(np.clip(steer_angle / params.max_steer, -1.0, 1.0)),
        "throttle": float(np.clip(accel / params.max_accel, 0.0, 1.0)),
        "brake": float(np.clip(-accel / params.max_decel, 0.0, 1.0)),
    }


class KinematicBicycle:
    """The ego vehicle state and its integrator.

    Args:
        pose: ``[3]`` world (x, y, heading) of the rear axle.
        speed: initial speed, m/s.
        params: geometry and limits.
    """

    def __init__(self, pose: np.ndarray, speed: float = 0.0, params: VehicleParams = PACIFICA):
        self.params = params
        self.pose = np.asarray(pose, dtype=np.float64).copy()
        self.speed = float(speed)
        self.accel = 0.0
        self.steer = 0.0
        self.yaw_rate = 0.0

    def step(self, control: dict[str, float], dt: float) -> None:
        """Advance by ``dt`` seconds under ``control`` (steer, throttle, brake).

        Raises:
            ControlError: if a key is missing or a value is out of range.
        """
        steer, throttle, brake = _check_controls(control)
        p = self.params
        accel_cmd = throttle * p.max_accel - brake * p.max_decel
        steer_cmd = steer * p.max_steer
        self.accel += (accel_cmd - self.accel) * min(1.0, dt / p.accel_time_constant)
        self.steer += (steer_cmd - self.steer) * min(1.0, dt / p.steer_time_constant)
        x, y, h = self.pose
        self.pose = np.array(
            [x + self.speed * math.cos(h) * dt, y + self.speed * math.sin(h) * dt, h], np.float64
        )
        self.yaw_rate = self.speed * math.tan(self.steer) / p.wheelbase
        self.pose[2] = (h + self.yaw_rate * dt + math.pi) % (2 * math.pi) - math.pi
        new_speed = max(0.0, self.speed + self.accel * dt)
        if new_speed == 0.0 and self.accel < 0:
            self.accel = 0.0
        self.speed = new_speed

    @property
    def center(self) -> np.ndarray:
        """``[3]`` (x, y, heading) of the box centre."""
        x, y, h = self.pose
        o = self.params.rear_axle_to_center
        return np.array([x + o * math.cos(h), y + o * math.sin(h), h])

    def footprint(self, margin: float = 0.0) -> np.ndarray:
        """``[4, 2]`` box corners in the world (front-left, front-right, rear-right, rear-left)."""
        return box_corners(
            self.center, self.params.length + 2 * margin, self.params.width + 2 * margin
        )

    def state(self) -> EgoState:
        return EgoState(
            pose=self.pose.copy(),
            speed=self.speed,
            velocity=np.array([self.speed, 0.0]),
            acceleration=np.array([self.accel, self.speed * self.yaw_rate]),
            yaw_rate=self.yaw_rate,
            steer_angle=self.steer,
        )


def box_corners(center: np.ndarray, length: float, width: float) -> np.ndarray:
    """``[4, 2]`` corners of a box at ``center`` ``[3]`` (x, y, yaw)."""
    c, s = math.cos(center[2]), math.sin(center[2])
    hl, hw = length / 2, width / 2
    local = np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw]])
    return center[:2] + local @ np.array([[c, s], [-s, c]])
