"""Closed-loop control: BevAD's PID controllers and trajectory <-> path + speed conversions.

``PIDControl`` is the TensorDict module (plan keys -> ``("action", ...)``); ``LateralController``
and ``LongitudinalController`` are the per-stream numpy controllers it runs; ``conversions`` turns
one planning representation into the other so the same gains serve both.
"""

from bevad.control.conversions import (
    distance_to_speed,
    path_speed_to_trajectory,
    speed_to_distance,
    trajectory_to_path,
    trajectory_to_speed,
)
from bevad.control.module import ControlKeys, PIDControl, StreamController
from bevad.control.pid import (
    ControllerConfig,
    LateralController,
    LongitudinalController,
    WindowPID,
    look_ahead_index,
    resample_path,
)

__all__ = [
    "ControlKeys",
    "ControllerConfig",
    "LateralController",
    "LongitudinalController",
    "PIDControl",
    "StreamController",
    "WindowPID",
    "distance_to_speed",
    "look_ahead_index",
    "path_speed_to_trajectory",
    "resample_path",
    "speed_to_distance",
    "trajectory_to_path",
    "trajectory_to_speed",
]
