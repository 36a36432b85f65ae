"""The closed-loop PID controllers of BevAD: lateral (path -> steer) and longitudinal (speed -> pedals).

BevAD keeps SimLingo's / PDM-Lite's disentangled PID controllers with every parameter except the
steering proportional gain, lowered to ``P_steer = 1.8`` (paper, supplementary "Controller";
``bevad-reference.md`` section 4):

* **Lateral.** The planned path, with the ego origin prepended, is resampled every 0.1 m of arc
  length with a piecewise-cubic Hermite interpolant (scipy's :class:`PchipInterpolator`). The
  look-ahead index ``n = clip(0.9755 * v[km/h] + 1.915, 24, 105)`` (capped at the number of
  resampled points) picks a point 2.4-10.5 m ahead; the heading error is ``atan2(y, x)`` of that
  point in degrees divided by 90, and ``steer = 1.8 e + 1.378 de + 0.641 mean(e over 6 ticks)``,
  clipped to [-1, 1].
* **Longitudinal.** The desired speed is the mean of the planned speed at 0.4 s and 1.0 s
  (profile indices 1 and 4). The controller brakes fully when the desired speed is below 0.4 m/s
  or the ego is more than 10 % faster than desired; otherwise ``throttle = PID(kp 1.75, ki 0.5,
  kd 3.0, window 20)`` of ``clip(desired - speed, 0, 1)``, clipped to [0, 1].

Deviation from the reference: the reference flips y to CARLA's left-handed frame before taking
the heading error and flips the steer back; our ego frame is y-left and ``action.steer`` is
positive to the left, so no flip is needed and the numbers are identical.

Examples:
    >>> import numpy as np
    >>> lat = LateralController()
    >>> path = np.stack([np.arange(1.0, 31.0), np.zeros(30)], axis=1)  # straight ahead
    >>> float(lat.step(path, speed=5.0))
    0.0
    >>> lon = LongitudinalController()
    >>> throttle, brake = lon.step(np.zeros(15), speed=3.0)  # zero-speed plan -> stop
    >>> (throttle, brake)
    (0.0, 1.0)
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator

__all__ = [
    "ControllerConfig",
    "LateralController",
    "LongitudinalController",
    "WindowPID",
    "look_ahead_index",
    "resample_path",
]


@dataclass
class ControllerConfig:
    """Gains and rules of both controllers (defaults: BevAD, ``bevad-reference.md`` section 4).

    Args:
        steer_kp: lateral proportional gain (BevAD lowers SimLingo's 3.118 to 1.8).
        steer_kd: lateral derivative gain, per control tick.
        steer_ki: lateral integral gain, on the mean error over the window.
        steer_window: lateral integral window, in control ticks.
        resample_spacing: metres between resampled path points.
        look_ahead_slope: look-ahead index per km/h of ego speed.
        look_ahead_offset: look-ahead index at standstill (before clipping).
        look_ahead_min: smallest look-ahead index (x spacing = 2.4 m).
        look_ahead_max: largest look-ahead index (x spacing = 10.5 m).
        speed_kp: longitudinal proportional gain.
        speed_ki: longitudinal integral gain.
        speed_kd: longitudinal derivative gain.
        speed_window: longitudinal integral window, in control ticks.
        desired_speed_indices: speed-profile indices averaged into the desired speed (0.4 s, 1.0 s
            at 5 Hz with index 0 at 0.2 s).
        brake_speed: brake when the desired speed is below this, m/s.
        brake_ratio: brake when ego speed / desired speed exceeds this.
        max_speed_error: the speed error fed to the PID is clipped to ``[0, max_speed_error]`` m/s.
        max_throttle: throttle is clipped to ``[0, max_throttle]``.
    """

    steer_kp: float = 1.8
    steer_kd: float = 1.378
    steer_ki: float = 0.641
    steer_window: int = 6
    resample_spacing: float = 0.1
    look_ahead_slope: float = 0.9755
    look_ahead_offset: float = 1.915
    look_ahead_min: int = 24
    look_ahead_max: int = 105
    speed_kp: float = 1.75
    speed_ki: float = 0.5
    speed_kd: float = 3.0
    speed_window: int = 20
    desired_speed_indices: tuple[int, ...] = (1, 4)
    brake_speed: float = 0.4
    brake_ratio: float = 1.1
    max_speed_error: float = 1.0
    max_throttle: float = 1.0

    def __post_init__(self) -> None:
        for name in ("steer_window", "speed_window", "look_ahead_min", "look_ahead_max"):
            if int(getattr(self, name)) < 1:
                raise ValueError(
                    f"ControllerConfig.{name} must be >= 1, got {getattr(self, name)!r}"
                )
        if self.look_ahead_min > self.look_ahead_max:
            raise ValueError(
                f"ControllerConfig.look_ahead_min ({self.look_ahead_min}) must be <= "
                f"look_ahead_max ({self.look_ahead_max})"
            )
        if self.resample_spacing <= 0:
            raise ValueError(
                f"ControllerConfig.resample_spacing must be > 0, got {self.resample_spacing!r}"
            )
        if not self.desired_speed_indices:
            raise ValueError("ControllerConfig.desired_speed_indices must name at least one index")
        self.desired_speed_indices = tuple(int(i) for i in self.desired_speed_indices)


class WindowPID:
    """PID whose integral is the mean error over a sliding window (the TF++/PDM-Lite form).

    ``u = kp e + ki mean(window) + kd (e - e_prev)``; the integral and derivative are 0 until the
    window holds two errors. The window is the controller's whole state: :meth:`reset` clears it.

    Args:
        kp: proportional gain.
        ki: integral gain (on the window mean).
        kd: derivative gain (per tick).
        window: number of past errors kept.

    Examples:
        >>> pid = WindowPID(kp=1.0, ki=0.5, kd=2.0, window=3)
        >>> pid.step(1.0), pid.step(2.0)
        (1.0, 4.75)
    """

    def __init__(self, kp: float, ki: float, kd: float, window: int):
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self.errors: deque[float] = deque(maxlen=int(window))

    def reset(self) -> None:
        self.errors.clear()

    def step(self, error: float) -> float:
        """Add ``error`` to the window and return the control output."""
        self.errors.append(float(error))
        if len(self.errors) >= 2:
            integral = float(np.mean(self.errors))
            derivative = self.errors[-1] - self.errors[-2]
        else:
            integral = derivative = 0.0
        return self.kp * error + self.ki * integral + self.kd * derivative


def resample_path(path: np.ndarray, spacing: float = 0.1) -> np.ndarray:
    """Resample a polyline by arc length with a PCHIP fit, the ego origin prepended.

    Args:
        path: ``[N, 2]`` ego-frame points (x forward, y left), in driving order.
        spacing: metres between output points.

    Returns:
        ``[M, 2]`` points ``spacing`` apart along the curve, starting at the origin; ``[1, 2]``
        (just the origin) for a degenerate path of zero length.

    Raises:
        ValueError: if ``path`` is not ``[N, 2]`` or holds NaN/inf.

    Examples:
        >>> import numpy as np
        >>> out = resample_path(np.array([[1.0, 0.0], [2.0, 0.0]]), spacing=0.5)
        >>> out[:, 0].tolist()
        [0.0, 0.5, 1.0, 1.5]
    """
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[-1] != 2:
        raise ValueError(f"path must be [N, 2] (x, y) points, got shape {list(path.shape)}")
    if not np.isfinite(path).all():
        raise ValueError("path holds NaN or inf; the planner output is invalid")
    points = np.concatenate([np.zeros((1, 2)), path], axis=0)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    # Repeated points (e.g. a stopped plan) would give equal arc lengths, which PCHIP rejects;
    # a tiny increment keeps the knots strictly increasing without moving the curve.
    arc = np.concatenate([[0.0], np.cumsum(np.maximum(seg, 1e-6))])
    total = float(np.sum(seg))
    if total < spacing:
        return points[:1]
    samples = np.arange(0.0, total, spacing)
    # Map true arc length to the (slightly padded) knot parameter.
    true_arc = np.concatenate([[0.0], np.cumsum(seg)])
    knots = np.interp(samples, true_arc, arc)
    return PchipInterpolator(arc, points, axis=0)(knots)


def look_ahead_index(speed: float, cfg: ControllerConfig) -> int:
    """Index into the resampled path of the steering aim point (speed in m/s)."""
    raw = cfg.look_ahead_slope * speed * 3.6 + cfg.look_ahead_offset
    return int(np.clip(raw, cfg.look_ahead_min, cfg.look_ahead_max))


class LateralController:
    """Steering from a planned path: PCHIP resampling, speed-dependent aim point, window PID.

    Args:
        cfg: gains and look-ahead (defaults: BevAD).
    """

    def __init__(self, cfg: ControllerConfig | None = None):
        self.cfg = cfg or ControllerConfig()
        self.pid = WindowPID(
            self.cfg.steer_kp, self.cfg.steer_ki, self.cfg.steer_kd, self.cfg.steer_window
        )

    def reset(self) -> None:
        self.pid.reset()

    def heading_error(self, path: np.ndarray, speed: float) -> float:
        """Heading error of the aim point: degrees / 90, positive when the path bends left."""
        points = resample_path(path, self.cfg.resample_spacing)
        n = min(look_ahead_index(speed, self.cfg), len(points) - 1)
        x, y = points[n]
        if n == 0:  # degenerate path: nothing to aim at, keep straight
            return 0.0
        angle = math.atan2(y, x)
        angle = (angle + math.pi) % (2 * math.pi) - math.pi
        return math.degrees(angle) / 90.0

    def step(self, path: np.ndarray, speed: float) -> float:
        """One control tick.

        Args:
            path: ``[N_p, 2]`` planned path in the ego frame (rear axle, x forward, y left).
            speed: ego speed, m/s.

        Returns:
            steer in [-1, 1], positive = left.
        """
        error = self.heading_error(path, speed)
        return float(np.clip(self.pid.step(error), -1.0, 1.0))


class LongitudinalController:
    """Throttle and brake from a planned speed profile.

    Args:
        cfg: gains and brake rule (defaults: BevAD).
    """

    def __init__(self, cfg: ControllerConfig | None = None):
        self.cfg = cfg or ControllerConfig()
        self.pid = WindowPID(
            self.cfg.speed_kp, self.cfg.speed_ki, self.cfg.speed_kd, self.cfg.speed_window
        )

    def reset(self) -> None:
        self.pid.reset()

    def desired_speed(self, speed_profile: np.ndarray) -> float:
        """Mean of the profile at ``cfg.desired_speed_indices`` (indices past the end are clamped)."""
        profile = np.asarray(speed_profile, dtype=np.float64).reshape(-1)
        if profile.size == 0:
            raise ValueError("speed profile is empty; expected plan.speed of shape [N_t]")
        if not np.isfinite(profile).all():
            raise ValueError("speed profile holds NaN or inf; the planner output is invalid")
        idx = np.minimum(np.asarray(self.cfg.desired_speed_indices), profile.size - 1)
        return float(np.mean(profile[idx]))

    def step(self, speed_profile: np.ndarray, speed: float) -> tuple[float, float]:
        """One control tick.

        Args:
            speed_profile: ``[N_t]`` planned speed (m/s) at 0.2 s, 0.4 s, ... ahead.
            speed: ego speed, m/s.

        Returns:
            ``(throttle, brake)``, throttle in [0, 1], brake 0 or 1.
        """
        cfg = self.cfg
        desired = self.desired_speed(speed_profile)
        brake = desired < cfg.brake_speed or (speed / max(desired, 1e-6)) > cfg.brake_ratio
        if brake:
            # The reference leaves the PID untouched while braking.
            return 0.0, 1.0
        delta = float(np.clip(desired - speed, 0.0, cfg.max_speed_error))
        throttle = float(np.clip(self.pid.step(delta), 0.0, cfg.max_throttle))
        return throttle, 0.0
