"""Interpolation, the LQR reference fit (with NAVSIM's quirks) and the bicycle model."""

import numpy as np
import pytest

from navsim_adapter.simulation import (
    LQRConfig,
    StateIndex,
    _banded_difference,
    initial_state_array,
    interpolate_poses,
    reference_profiles,
    simulate,
)


def test_interpolation_gives_41_states_and_holds_the_last_pose():
    poses = np.stack([np.arange(1, 5) * 1.0, np.zeros(4), np.zeros(4)], -1)[None]  # 2 s only
    out = interpolate_poses(poses, np.zeros((1, 3)))
    assert out.shape == (1, 41, 3)
    np.testing.assert_allclose(out[0, :21, 0], np.arange(21) * 0.2)
    np.testing.assert_allclose(out[0, 20:, 0], 4.0)


def test_interpolation_is_relative_to_the_initial_pose_and_unwraps_heading():
    origin = np.array([[10.0, 5.0, np.pi / 2]])
    local = np.array([[[1.0, 0.0, 0.2]] * 8])
    out = interpolate_poses(local, origin)
    np.testing.assert_allclose(out[0, 5, :2], [10.0, 6.0], atol=1e-12)
    origin = np.array([[0.0, 0.0, np.pi - 0.05]])
    local = np.stack([np.arange(1, 9) * 1.0, np.zeros(8), np.full(8, 0.1)], -1)[None]
    h = interpolate_poses(local, origin)[0, :, 2]
    assert np.all(np.diff(h) >= -1e-12)  # no jump through +-pi


def test_banded_matrix_quirk():
    exact = _banded_difference(3, navsim_exact=True)
    correct = _banded_difference(3, navsim_exact=False)
    np.testing.assert_array_equal(correct, [[-1, 1, 0, 0], [0, -1, 1, 0], [0, 0, -1, 1]])
    # -I written over +I: only the last row keeps its +1
    np.testing.assert_array_equal(exact, [[-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1]])


def test_reference_profile_of_constant_speed():
    poses = np.stack([np.arange(41) * 0.8, np.zeros(41), np.zeros(41)], -1)[None]
    v, k = reference_profiles(poses, LQRConfig())
    np.testing.assert_allclose(v, 8.0, atol=1e-6)
    np.testing.assert_allclose(k, 0.0, atol=1e-9)


@pytest.mark.parametrize("exact", [True, False])
def test_constant_speed_straight_line_is_tracked_exactly(exact):
    poses = np.stack([np.arange(41) * 0.8, np.zeros(41), np.zeros(41)], -1)[None]
    init = initial_state_array(np.zeros((1, 3)), [[8.0, 0.0]], [[0.0, 0.0]])
    s = simulate(poses, init, LQRConfig(navsim_exact=exact))
    np.testing.assert_allclose(s[0, :, StateIndex.X], np.arange(41) * 0.8, atol=1e-6)
    np.testing.assert_allclose(s[0, :, StateIndex.VELOCITY_Y], 0.0)
    np.testing.assert_allclose(s[0, 1:, StateIndex.ACCELERATION_Y], 0.0)


def test_circle_is_followed_closely_and_quirk_changes_little():
    t = np.arange(41) * 0.1
    r, v = 30.0, 8.0
    th = v * t / r
    poses = np.stack([r * np.sin(th), r * (1 - np.cos(th)), th], -1)[None]
    init = initial_state_array(np.zeros((1, 3)), [[v, 0.0]], [[0.0, 0.0]])
    init[0, StateIndex.STEERING_ANGLE] = np.arctan(3.089 / r)
    exact = simulate(poses, init, LQRConfig(navsim_exact=True))
    fixed = simulate(poses, init, LQRConfig(navsim_exact=False))
    assert (
        np.hypot(*(exact[0, :, :2] - poses[0, :, :2]).T).max() < 0.25
    )  # LQR without integral action cuts the corner a little
    assert np.abs(exact[0, :, :2] - fixed[0, :, :2]).max() < 0.05


def test_stopping_controller_brakes_to_standstill():
    poses = np.zeros((1, 41, 3))
    init = initial_state_array(np.zeros((1, 3)), [[0.15, 0.0]], [[0.0, 0.0]])
    s = simulate(poses, init)
    assert s[0, -1, StateIndex.VELOCITY_X] < 0.15 * 0.5
    np.testing.assert_allclose(s[0, :, StateIndex.STEERING_ANGLE], 0.0)


def test_batch_rows_are_independent():
    a = np.stack([np.arange(41) * 0.8, np.zeros(41), np.zeros(41)], -1)
    b = np.stack([np.arange(41) * 0.3, np.arange(41) * 0.02, np.zeros(41)], -1)
    init = initial_state_array(np.zeros((2, 3)), [[8.0, 0.0], [3.0, 0.0]], np.zeros((2, 2)))
    both = simulate(np.stack([a, b]), init)
    alone = simulate(b[None], init[1:])
    np.testing.assert_allclose(both[1], alone[0], atol=1e-12)
