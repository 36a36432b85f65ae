import math

import numpy as np
import pytest

from bevad.config import ConfigError, load_config
from bevad.control import (
    ControllerConfig,
    LateralController,
    LongitudinalController,
    StreamController,
    WindowPID,
    look_ahead_index,
    resample_path,
)
from tests.control.bicycle import DT, Bicycle, circle_route, plan_from_route, straight_route


def test_window_pid_matches_hand_computed_steps():
    pid = WindowPID(kp=2.0, ki=1.0, kd=0.5, window=2)
    assert pid.step(1.0) == 2.0  # no integral / derivative with one error
    assert pid.step(3.0) == pytest.approx(6.0 + 2.0 + 1.0)
    assert pid.step(0.0) == pytest.approx(0.0 + 1.5 - 1.5)  # window keeps [3, 0]
    pid.reset()
    assert pid.step(1.0) == 2.0


@pytest.mark.parametrize(("speed", "index"), [(0.0, 24), (5.0, 24), (10.0, 37), (30.0, 105)])
def test_look_ahead_index_is_clipped_reference_formula(speed, index):
    # 0.9755 * 36 + 1.915 = 37.03 at 10 m/s; 24 (2.4 m) and 105 (10.5 m) are the clip bounds.
    assert look_ahead_index(speed, ControllerConfig()) == index


def test_resample_path_spacing_and_origin():
    path = np.stack([np.arange(1.0, 11.0), np.zeros(10)], axis=1)
    out = resample_path(path, 0.1)
    assert out[0].tolist() == [0.0, 0.0]
    np.testing.assert_allclose(np.diff(out[:, 0]), 0.1, atol=1e-9)
    assert len(out) == 100
    # a repeated point (stopped plan) must not break PCHIP
    assert resample_path(np.zeros((30, 2))).shape == (1, 2)
    with pytest.raises(ValueError, match=r"path must be \[N, 2\]"):
        resample_path(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="NaN"):
        resample_path(np.full((3, 2), np.nan))


def test_steer_sign_and_reference_gain():
    lat = LateralController()
    # aim point at 45 deg left: e = 0.5; the first tick is pure P: 1.8 * 0.5.
    path = np.stack([np.linspace(0.1, 10, 100), np.linspace(0.1, 10, 100)], axis=1)
    assert lat.step(path, speed=0.0) == pytest.approx(0.9, abs=1e-6)
    lat.reset()
    assert lat.step(path * [1, -1], speed=0.0) == pytest.approx(-0.9, abs=1e-6)
    # second tick, same error: P + I (mean 0.5) + D (0): 0.9 + 0.3205 clipped to 1
    assert lat.step(path * [1, -1], speed=0.0) == -1.0


def test_longitudinal_brake_rule_and_throttle():
    lon = LongitudinalController()
    profile = np.full(15, 6.0)
    assert lon.desired_speed(np.arange(15.0)) == pytest.approx(2.5)  # mean of indices 1 and 4
    assert lon.step(np.full(15, 0.3), speed=0.0) == (0.0, 1.0)  # desired < 0.4
    assert lon.step(profile, speed=6.7) == (0.0, 1.0)  # 6.7 / 6 > 1.1
    throttle, brake = lon.step(profile, speed=5.0)
    assert brake == 0.0 and throttle == pytest.approx(1.0)  # 1.75 * clip(1, 0, 1)
    lon.reset()
    throttle, _ = lon.step(profile, speed=5.8)
    assert throttle == pytest.approx(1.75 * 0.2)
    with pytest.raises(ValueError, match="speed profile is empty"):
        lon.desired_speed(np.zeros(0))


class _WorldCar:
    """bevad.world.dynamics' bicycle (40 deg max steer, actuator lags, no drag) behind Bicycle's API."""

    def __init__(self):
        from bevad.world.dynamics import KinematicBicycle

        self.car = KinematicBicycle(np.zeros(3), 0.0)

    @property
    def state(self):
        return np.array([*self.car.pose, self.car.speed])

    def step(self, steer, throttle, brake):
        self.car.step({"steer": steer, "throttle": throttle, "brake": brake}, DT)


def _drive(route, target_speed, seconds=25.0, car=None):
    ctrl = StreamController()
    car = car or Bicycle()
    errors, speeds = [], []
    for _ in range(int(seconds / DT)):
        path, err = plan_from_route(route, car.state[:3])
        steer, throttle, brake = ctrl.step(
            car.state[3], path=path, speed_profile=np.full(15, target_speed)
        )
        car.step(steer, throttle, brake)
        errors.append(err)
        speeds.append(car.state[3])
    return np.array(errors), np.array(speeds), car


# Tolerances stated in docs/closed_loop.md. After a 10 s settling time, with the test bicycle
# (70 deg max steer, rolling drag) the rear axle stays within 0.05 m of a straight path and 0.25 m
# of a 30 m-radius circle, mean speed within 5 % of the plan. With the world's bicycle (40 deg max
# steer, lags, no drag) within 0.05 m / 0.25 m (30 m radius) / 0.4 m (15 m radius); it coasts up to
# 10 % above the planned speed, where the brake rule (ratio 1.1) takes over.
@pytest.mark.parametrize("target_speed", [3.0, 6.0, 10.0])
def test_follows_straight_path(target_speed):
    errors, speeds, _ = _drive(straight_route(), target_speed)
    settled = slice(int(10 / DT), None)
    assert errors[settled].max() < 0.05
    assert abs(speeds[settled].mean() - target_speed) < 0.05 * target_speed


@pytest.mark.parametrize("target_speed", [3.0, 6.0, 10.0])
def test_follows_curved_path(target_speed):
    errors, speeds, _ = _drive(circle_route(30.0, turns=2.0), target_speed)
    settled = slice(int(10 / DT), None)
    assert errors[settled].max() < 0.25
    assert abs(speeds[settled].mean() - target_speed) < 0.05 * target_speed


@pytest.mark.parametrize(("radius", "tolerance"), [(1e6, 0.05), (30.0, 0.25), (15.0, 0.4)])
@pytest.mark.parametrize("target_speed", [3.0, 6.0, 10.0])
def test_follows_paths_with_world_dynamics(radius, tolerance, target_speed):
    route = straight_route() if radius > 1e5 else circle_route(radius, turns=2.0)
    errors, speeds, _ = _drive(route, target_speed, seconds=20.0, car=_WorldCar())
    settled = slice(int(10 / DT), None)
    assert errors[settled].max() < tolerance
    assert target_speed * 0.95 < speeds[settled].mean() < target_speed * 1.1


def test_recovers_from_lateral_offset():
    ctrl = StreamController()
    car = Bicycle(y=1.5, speed=6.0)
    route = straight_route()
    for _ in range(int(15 / DT)):
        path, err = plan_from_route(route, car.state[:3])
        car.step(*ctrl.step(car.state[3], path=path, speed_profile=np.full(15, 6.0)))
    assert err < 0.05


def test_stops_for_zero_speed_plan():
    ctrl = StreamController()
    car = Bicycle(speed=8.0)
    route = straight_route()
    for _ in range(int(5 / DT)):
        path, _ = plan_from_route(route, car.state[:3])
        steer, throttle, brake = ctrl.step(car.state[3], path=path, speed_profile=np.zeros(15))
        assert throttle == 0.0 and brake == 1.0
        car.step(steer, throttle, brake)
    assert car.state[3] == 0.0
    assert car.state[0] < 8.0**2 / (2 * 8.0) + 1.0  # braking distance at 8 m/s^2 plus slack


def test_left_curve_steers_left():
    route = circle_route(20.0)
    path, _ = plan_from_route(route, np.array([0.0, 0.0, 0.0]))
    assert LateralController().step(path, speed=5.0) > 0
    assert math.isclose(
        LateralController().step(path * [1, -1], 5.0), -LateralController().step(path, 5.0)
    )


def test_controller_overrides_set_fields_and_name_bad_settings():
    # bevad drive --controller KEY=VALUE goes through the project's config loader
    cfg = load_config(
        ControllerConfig, overrides=["brake_speed=0.2", "desired_speed_indices=[2,4]"]
    )
    assert cfg.brake_speed == 0.2 and cfg.desired_speed_indices == (2, 4)
    assert cfg.steer_kp == ControllerConfig().steer_kp  # the rest stays BevAD's
    assert load_config(ControllerConfig, overrides=[]) == ControllerConfig()
    with pytest.raises(ConfigError, match=r"unknown config key 'brake'.*brake_speed"):
        load_config(ControllerConfig, overrides=["brake=0.2"])
    with pytest.raises(ConfigError, match="must look like key.sub=value"):
        load_config(ControllerConfig, overrides=["brake_speed"])
    with pytest.raises(
        ConfigError, match=r"'brake_speed'.*'slow'.*could not be converted to Float"
    ):
        load_config(ControllerConfig, overrides=["brake_speed=slow"])
    with pytest.raises(ConfigError, match=r"'steer_window'.*'1.5'.*could not be converted to Int"):
        load_config(ControllerConfig, overrides=["steer_window=1.5"])


def test_a_lower_brake_speed_lets_a_creeping_plan_start_the_car():
    creep = np.full(15, 0.3)  # what a planner averaging stay and go plans at standstill
    assert LongitudinalController().step(creep, speed=0.0) == (0.0, 1.0)  # BevAD's rule holds it
    lower = LongitudinalController(ControllerConfig(brake_speed=0.2))
    throttle, brake = lower.step(creep, speed=0.0)
    assert brake == 0.0 and throttle > 0.0
