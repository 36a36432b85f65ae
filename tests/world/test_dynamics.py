import math

import numpy as np
import pytest

from bevad.geometry import PACIFICA_REAR_AXLE_TO_CENTER
from bevad.world.dynamics import PACIFICA, ControlError, KinematicBicycle, controls_from_targets

ZERO = {"steer": 0.0, "throttle": 0.0, "brake": 0.0}


def test_pacifica_dimensions_match_nuplan():
    assert (PACIFICA.length, PACIFICA.width, PACIFICA.wheelbase) == (5.176, 2.297, 3.089)
    assert PACIFICA.rear_axle_to_center == PACIFICA_REAR_AXLE_TO_CENTER
    assert math.isclose(PACIFICA.front_overhang, 1.461 + 2.588)
    assert math.isclose(PACIFICA.rear_overhang, 1.127)


def test_constant_steer_drives_the_bicycle_circle():
    car = KinematicBicycle(np.zeros(3), speed=5.0)
    steer = 0.3
    car.steer = steer * PACIFICA.max_steer  # start settled, so the lag does not shift the circle
    for _ in range(2000):
        car.step({"steer": steer, "throttle": 0.0, "brake": 0.0}, 0.01)
    delta = steer * PACIFICA.max_steer
    assert math.isclose(car.yaw_rate, 5.0 * math.tan(delta) / PACIFICA.wheelbase, rel_tol=1e-6)
    # the rear axle stays on a circle of radius L / tan(delta) around (0, R)
    radius = PACIFICA.wheelbase / math.tan(delta)
    assert abs(np.hypot(car.pose[0], car.pose[1] - radius) - radius) < 0.1


def test_brake_stops_without_reversing_and_lag_filters_accel():
    car = KinematicBicycle(np.zeros(3), speed=10.0)
    car.step({"steer": 0.0, "throttle": 0.0, "brake": 1.0}, 0.05)
    # first-order lag: 0.05 / 0.2 of the commanded -8 m/s^2
    assert math.isclose(car.accel, -8.0 * 0.25)
    for _ in range(200):
        car.step({"steer": 0.0, "throttle": 0.0, "brake": 1.0}, 0.05)
    assert car.speed == 0.0
    x = car.pose[0]
    car.step(ZERO, 0.05)
    assert car.pose[0] == x


def test_state_reports_ego_frame_velocity_and_acceleration():
    car = KinematicBicycle(np.array([1.0, 2.0, 0.5]), speed=3.0)
    st = car.state()
    assert st.velocity.tolist() == [3.0, 0.0]
    assert st.pose.tolist() == [1.0, 2.0, 0.5]
    assert car.footprint().shape == (4, 2)


def test_bad_controls_name_the_field():
    car = KinematicBicycle(np.zeros(3))
    with pytest.raises(ControlError, match="missing 'brake'"):
        car.step({"steer": 0.0, "throttle": 0.0}, 0.05)
    with pytest.raises(ControlError, match=r"throttle=1.5 is outside \[0.0, 1\]"):
        car.step({"steer": 0.0, "throttle": 1.5, "brake": 0.0}, 0.05)


def test_controls_from_targets_inverts_the_mapping():
    c = controls_from_targets(2.0, -0.35)
    assert c == {"steer": -0.5, "throttle": 0.5, "brake": 0.0}
    assert controls_from_targets(-100.0, 5.0) == {"steer": 1.0, "throttle": 0.0, "brake": 1.0}
