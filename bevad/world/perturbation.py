"""Steering perturbations of the expert, so that the logs show it recovering (noise injection).

A policy trained by imitation on clean expert logs only ever sees the ego on the expert's own
line; once it drives, its small errors take it to states no log contains, and nothing teaches it
to come back (compounding error). The classic remedy in driving simulators (Codevilla et al.,
"End-to-end Driving via Conditional Imitation Learning", 2018; Laskey et al., "DART", 2017) is to
perturb the expert's control during collection: short steering pulses push the ego off its line,
and the expert, which keeps replanning from the state it is in, steers back. The frames *after*
a pulse are exactly the off-line states with their corrective futures.

The frames *during* a pulse record the noise in their own future, so they must not teach it:
each frame's control carries its ``steer_noise`` (normalised steer units, 0 outside pulses), and
the target builder (:func:`bevad.data.targets.episode_targets`, argument ``perturbed``) treats
the log as ending where the next pulse starts. The BEV memory still sees those frames.

A pulse is a half sine of the front-wheel angle. Its size is set by the lateral acceleration it
would give at the current speed (``a = v^2 kappa``, ``kappa = tan(delta) / L``), so that a pulse
shifts the ego by a similar fraction of a lane at any speed, capped at ``max_wheel_angle``.
Pulses start at a constant rate (a Poisson process over the frames) once ``warmup`` seconds have
passed, at least ``min_gap`` seconds after the last pulse, and only while the ego moves faster
than ``min_speed``.

Examples:
    >>> noise = SteeringNoise(SteeringNoiseConfig(rate=10.0, warmup=0.0), seed=0)
    >>> offsets = [noise.step(t=0.1 * k, speed=10.0, wheelbase=3.0) for k in range(20)]
    >>> any(abs(x) > 0 for x in offsets), max(abs(x) for x in offsets) <= 0.25
    (True, True)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["SteeringNoise", "SteeringNoiseConfig"]


@dataclass(frozen=True)
class SteeringNoiseConfig:
    """Settings of the steering pulses (SI units).

    Args:
        rate: pulses started per second of driving (outside pulses).
        duration: ``(min, max)`` seconds a pulse lasts.
        lateral_accel: ``(min, max)`` peak lateral acceleration a pulse would give, m/s^2.
        max_wheel_angle: cap on the peak front-wheel angle, rad.
        warmup: seconds at the start of an episode without pulses.
        min_gap: seconds after a pulse before the next may start (the expert recovers).
        min_speed: no pulse starts below this speed, m/s.
        frame_dt: seconds between expert decisions (a pulse value holds for one decision).
    """

    rate: float = 0.2
    duration: tuple[float, float] = (0.6, 1.5)
    lateral_accel: tuple[float, float] = (1.0, 3.0)
    max_wheel_angle: float = 0.25
    warmup: float = 2.0
    min_gap: float = 1.0
    min_speed: float = 1.0
    frame_dt: float = 0.1

    def __post_init__(self) -> None:
        for name in ("duration", "lateral_accel"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"SteeringNoiseConfig.{name} must be 0 < min <= max, got {lo, hi}")
        if self.rate < 0 or self.max_wheel_angle <= 0 or self.frame_dt <= 0:
            raise ValueError(
                "SteeringNoiseConfig needs rate >= 0, max_wheel_angle > 0 and frame_dt > 0, got "
                f"rate={self.rate}, max_wheel_angle={self.max_wheel_angle}, "
                f"frame_dt={self.frame_dt}"
            )


class SteeringNoise:
    """The running pulse schedule of one episode: call :meth:`step` once per expert decision.

    Args:
        config: pulse settings.
        seed: the schedule's own random stream (e.g. derived from the episode seed and a draw
            number, so that one route can be logged under several independent perturbations).
    """

    def __init__(self, config: SteeringNoiseConfig, seed: int | list[int]):
        self.config = config
        self.rng = np.random.default_rng(seed)
        self._left = 0  # decisions left in the current pulse
        self._length = 0
        self._peak = 0.0  # signed peak lateral acceleration of the current pulse
        self._quiet_until = config.warmup  # no pulse starts before this time

    def step(self, t: float, speed: float, wheelbase: float) -> float:
        """The front-wheel angle offset (rad) for the decision at time ``t``."""
        cfg = self.config
        if self._left == 0:
            # Draw every decision, pulse or not, so the stream does not depend on the speed.
            start = self.rng.random() < 1.0 - math.exp(-cfg.rate * cfg.frame_dt)
            length = max(1, round(self.rng.uniform(*cfg.duration) / cfg.frame_dt))
            peak = self.rng.uniform(*cfg.lateral_accel) * self.rng.choice((-1.0, 1.0))
            if not (start and t >= self._quiet_until - 1e-9 and speed >= cfg.min_speed):
                return 0.0
            self._left, self._length, self._peak = length, length, peak
            self._quiet_until = t + (length - 1) * cfg.frame_dt + cfg.min_gap
        k = self._length - self._left  # 0 .. length - 1
        self._left -= 1
        shape = math.sin(math.pi * (k + 1) / (self._length + 1))
        kappa = self._peak * shape / max(speed, 3.0) ** 2
        angle = math.atan(kappa * wheelbase)
        return float(np.clip(angle, -cfg.max_wheel_angle, cfg.max_wheel_angle))
