import math

import numpy as np
import pytest

from bevad.control import (
    LateralController,
    LongitudinalController,
    distance_to_speed,
    path_speed_to_trajectory,
    speed_to_distance,
    trajectory_to_path,
    trajectory_to_speed,
)

DT = 0.2
T = DT * np.arange(1, 16)


def _arc_trajectory(radius, speed, accel=0.0):
    s = speed * T + 0.5 * accel * T**2
    ang = s / radius
    return np.stack([radius * np.sin(ang), radius * (1 - np.cos(ang)), ang], axis=1), s


def _arc_path(radius, n=30):
    ang = np.arange(1, n + 1) / radius
    return np.stack([radius * np.sin(ang), radius * (1 - np.cos(ang))], axis=1)


def test_trajectory_to_speed_second_order_is_exact_for_constant_acceleration():
    traj, _ = _arc_trajectory(1e6, speed=4.0, accel=1.5)  # essentially straight
    np.testing.assert_allclose(trajectory_to_speed(traj, DT), 4.0 + 1.5 * T, atol=1e-6)


def test_trajectory_to_path_on_arc_is_spaced_by_arc_length():
    traj, _ = _arc_trajectory(25.0, speed=8.0)  # 24 m long
    path, valid = trajectory_to_path(traj, num_points=30, spacing=1.0)
    np.testing.assert_allclose(path[:20], _arc_path(25.0, 20), atol=0.02)
    # the chord length of the waypoints is a hair under the 24 m of arc: the 24th point may drop
    assert valid[:23].all() and not valid[24:].any()
    # past the end: straight along the final tangent, still 1 m apart
    np.testing.assert_allclose(np.linalg.norm(np.diff(path[24:], axis=0), axis=1), 1.0, atol=1e-6)


def test_stopped_trajectory_gives_straight_invalid_path_and_zero_speed():
    traj = np.zeros((15, 3))
    path, valid = trajectory_to_path(traj, num_points=5)
    assert path[:, 1].tolist() == [0.0] * 5 and not valid.any()
    assert trajectory_to_speed(traj).tolist() == [0.0] * 15


def test_path_speed_trajectory_round_trip():
    traj, _ = _arc_trajectory(30.0, speed=6.0, accel=0.5)
    speed = trajectory_to_speed(traj, DT)
    path, _ = trajectory_to_path(traj)
    back = path_speed_to_trajectory(path, speed, DT, current_speed=6.0)
    np.testing.assert_allclose(back[:, :2], traj[:, :2], atol=0.05)
    np.testing.assert_allclose(back[:, 2], traj[:, 2], atol=0.01)


def test_distance_speed_round_trip():
    speed = 3.0 + 0.4 * T
    dist = speed_to_distance(speed, DT, current_speed=3.0)
    np.testing.assert_allclose(dist, 3.0 * T + 0.2 * T**2, atol=1e-9)  # trapezoid is exact here
    np.testing.assert_allclose(distance_to_speed(dist, DT), speed, atol=1e-9)


@pytest.mark.parametrize(("radius", "speed"), [(15.0, 3.0), (30.0, 6.0), (-40.0, 9.0), (1e5, 5.0)])
def test_trajectory_and_path_speed_give_same_controls(radius, speed):
    """Same geometry, two representations -> the same steer (and the same pedals)."""
    traj, _ = _arc_trajectory(radius, speed)
    path = _arc_path(radius)
    lat_p, lat_t = LateralController(), LateralController()
    lon_p, lon_t = LongitudinalController(), LongitudinalController()
    for ego_speed in (speed * 0.8, speed, speed * 1.05):
        s_path = lat_p.step(path, ego_speed)
        s_traj = lat_t.step(trajectory_to_path(traj)[0], ego_speed)
        assert s_path == pytest.approx(s_traj, abs=2e-3)
        # chord vs arc length: relative speed error theta^2 / 24, under 1e-4 here
        assert lon_p.step(np.full(15, speed), ego_speed) == pytest.approx(
            lon_t.step(trajectory_to_speed(traj, DT), ego_speed), abs=1e-3
        )
    assert math.copysign(1.0, s_path) == math.copysign(1.0, radius) or abs(radius) > 1e4


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match=r"trajectory must be \[N, >= 2\]"):
        trajectory_to_path(np.zeros(5))
    with pytest.raises(ValueError, match="path holds NaN"):
        path_speed_to_trajectory(np.full((3, 2), np.inf), np.ones(3))
    with pytest.raises(ValueError, match="dt must be > 0"):
        trajectory_to_speed(np.zeros((3, 2)), dt=0.0)


def test_distance_to_speed_central_differences_by_hand():
    # the jagged prediction: backward differences give 1.1 m/s at 0.4 s, central 3.625
    dist = np.array([2.15, 2.37, 3.6, 5.0])
    # v1 = (2.37 - 0) / 0.4, v2 = (3.6 - 2.15) / 0.4, v3 = (5.0 - 2.37) / 0.4,
    # v4 = (3 * 5.0 - 4 * 3.6 + 2.37) / 0.4 (second-order one-sided at the end)
    expected = [5.925, 3.625, 6.575, 7.425]
    np.testing.assert_allclose(distance_to_speed(dist, DT), expected, atol=1e-12)
    # one step: forward difference from the origin; negative speeds clip to 0
    assert distance_to_speed(np.array([1.0]), 0.5).tolist() == [2.0]
    assert distance_to_speed(np.array([1.0, 0.0, 0.0]), 1.0).tolist() == [0.0, 0.0, 0.5]


def test_distance_to_speed_torch_batched_matches_numpy():
    import torch

    rng = np.random.default_rng(0)
    dist = np.cumsum(rng.uniform(0.0, 2.0, (3, 4, 15)), -1)
    got = distance_to_speed(torch.tensor(dist, dtype=torch.float32), DT)
    assert got.dtype == torch.float32 and got.shape == (3, 4, 15)
    for idx in np.ndindex(3, 4):
        np.testing.assert_allclose(got[idx].numpy(), distance_to_speed(dist[idx], DT), atol=1e-5)


def test_distance_to_speed_rejects_bad_input():
    with pytest.raises(ValueError, match="dt must be > 0"):
        distance_to_speed(np.ones(3), 0.0)
    with pytest.raises(ValueError, match=r"N_t >= 1"):
        distance_to_speed(np.ones(0), 0.2)
