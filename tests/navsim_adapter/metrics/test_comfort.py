"""Comfort: each of the six strict bounds failing alone, HC history, EC (``pdms.md`` 1.9, 2.2)."""

import numpy as np
import pytest

from navsim_adapter.metrics.comfort import (
    COMFORT_CHECKS,
    V2_WINDOWS,
    comfort_checks,
    extended_comfort,
    extended_comfort_signals,
    history_states,
    history_times_us,
    shift_acceleration_to_center,
    signals,
)
from navsim_adapter.simulation import PACIFICA, StateIndex

T = np.arange(41) * 0.1


def states(ax=0.0, ay=0.0, heading=0.0):
    s = np.zeros((1, 41, StateIndex.SIZE))
    s[0, :, StateIndex.ACCELERATION_X] = ax
    s[0, :, StateIndex.ACCELERATION_Y] = ay
    s[0, :, StateIndex.HEADING] = heading
    return s


CASES = {
    # constant 2.40 is not < 2.40 (strict); everything else is constant -> zero derivatives
    "lon_accel": states(ax=2.40),
    "lat_accel": states(ay=4.89),
    # |a_y| ramps at 9 m/s^3 while a_y alternates in sign: the 41-window quadratic fit of a_y
    # stays near 0 (|lat| 3.8 < 4.89) but the jerk of the magnitude is 9.46 > 8.37
    "jerk": states(ay=(-1.0) ** np.arange(41) * 9.0 * T),
    # a_x = 1.5 (t - 2)^2 - 3.7 lies in (-3.7, 2.3), inside the bounds, but its derivative at
    # the ends is +-6 > 4.13; |a_x| has a W shape whose fitted slope stays < 8.37
    "lon_jerk": states(ax=1.5 * (T - 2) ** 2 - 3.7),
    # 0.2 sin(4t): rate <= 0.8 < 0.95, acceleration up to 3.2 > 1.93
    "yaw_accel": states(heading=0.2 * np.sin(4 * T)),
    # 0.96 rad/s >= 0.95
    "yaw_rate": states(heading=0.96 * T),
}


@pytest.mark.parametrize("name", COMFORT_CHECKS)
def test_each_bound_fails_alone(name):
    result = comfort_checks(CASES[name])[0]
    expected = [check != name for check in COMFORT_CHECKS]
    assert result.tolist() == expected


def test_just_inside_bounds_pass():
    assert comfort_checks(states(ax=2.39, ay=4.88, heading=0.94 * T)).all()
    assert comfort_checks(states(ax=-4.04)).all()
    assert not comfort_checks(states(ax=-4.05)).all()


def test_heading_wrap_does_not_break_yaw_rate():
    h = 0.5 * T + 3.0
    wrapped = (h + np.pi) % (2 * np.pi) - np.pi
    assert comfort_checks(states(heading=wrapped)).all()


def test_history_has_fourteen_states_from_minus_1_5_to_minus_0_2():
    poses = np.array([[[-15.0, 0, 0], [-10.0, 0, 0], [-5.0, 0, 0], [0.0, 0, 0]]])
    dyn = np.tile([10.0, 0.0, 0.0, 0.0], (1, 4, 1))
    past = history_states(poses, dyn)
    assert past.shape == (1, 14, StateIndex.SIZE)
    np.testing.assert_allclose(past[0, :, 0], np.arange(-15.0, -1.9, 1.0))
    np.testing.assert_allclose(past[0, :, StateIndex.VELOCITY_X], 10.0)


def test_acceleration_shift_to_centre():
    s = states(ax=1.0)
    s[..., StateIndex.ANGULAR_VELOCITY] = 0.5
    s[..., StateIndex.ANGULAR_ACCELERATION] = 0.25
    out = shift_acceleration_to_center(s, offset=2.0)
    np.testing.assert_allclose(out[..., StateIndex.ACCELERATION_X], 1.0 + 2.0 * (0.25 + 0.25))


def test_v2_windows_pass_a_smooth_history():
    assert comfort_checks(np.concatenate([states()[:, :14], states()], 1), V2_WINDOWS).all()


def test_extended_comfort_compares_the_overlap():
    cur = states(ax=1.0)
    assert extended_comfort(cur, cur).tolist() == [1.0]
    prev = states(ax=1.0)
    prev[0, 5:, StateIndex.ACCELERATION_X] = 1.6  # overlap differs by 0.6 <= 0.7
    assert extended_comfort(cur, prev).tolist() == [1.0]
    prev[0, 5:, StateIndex.ACCELERATION_X] = 1.8  # 0.8 > 0.7
    assert extended_comfort(cur, prev).tolist() == [0.0]


def test_hc_jerk_magnitude_uses_rear_axle_values():
    # Rear-axle a_x = a_y = 0 while the yaw rate ramps, w = c t (dw = c): the centre's a_x is
    # d (c^2 t^2 + c) with d = 1.461 m. NAVSIM v2 takes the lon. acceleration and lon. jerk at
    # the centre, but the jerk *magnitude* from the rear-axle hypot(a_x, a_y) = 0: that jerk
    # is 0 everywhere, while the lon. jerk is the centre's.
    c, d = 0.4, PACIFICA.rear_axle_to_center
    t = np.arange(55) * 0.1
    s = np.zeros((1, 55, StateIndex.SIZE))
    s[0, :, StateIndex.ANGULAR_VELOCITY] = c * t
    s[0, :, StateIndex.ANGULAR_ACCELERATION] = c
    centre = shift_acceleration_to_center(s)
    np.testing.assert_allclose(centre[0, :, StateIndex.ACCELERATION_X], d * (c**2 * t**2 + c))
    sig = signals(s, V2_WINDOWS, at_center=True)
    shifted = signals(centre, V2_WINDOWS)  # everything from centre values (the old formula)
    np.testing.assert_array_equal(sig["jerk"], 0.0)
    assert np.abs(shifted["jerk"]).max() > 0.1
    for key in ("lon_accel", "lat_accel", "lon_jerk", "yaw_rate", "yaw_accel"):
        np.testing.assert_array_equal(sig[key], shifted[key])


def test_extended_comfort_signals_are_rounded_to_8_decimals():
    # Heading c t^2 / 2 with c = 0.25: yaw rate c t = 0.025 k and yaw acceleration 0.25 exactly
    # (quadratics again); tiny noise of 1e-11 survives without rounding, not with it.
    t = np.arange(36) * 0.1
    s = np.zeros((1, 36, StateIndex.SIZE))
    noise = np.random.default_rng(0).uniform(-1e-11, 1e-11, 36)
    s[0, :, StateIndex.HEADING] = 0.125 * t**2 + noise
    s[0, :, StateIndex.ACCELERATION_X] = 1.0 + np.sin(t) + noise
    sig = extended_comfort_signals(s)
    np.testing.assert_array_equal(sig["yaw_rate"][0], np.round(0.25 * t, 8))
    np.testing.assert_array_equal(sig["yaw_accel"][0], np.round(np.full(36, 0.25), 8))
    for key in ("accel", "jerk"):  # no closed form (window 8 is even): rounded, i.e. idempotent
        assert np.any(sig[key] != 0.0)
        np.testing.assert_array_equal(sig[key], np.round(sig[key], 8))


def test_history_samples_follow_the_real_frame_times():
    # Frames 0.5 s apart: 0.1 s samples from -1.5 s up to (excluding) 0, last dropped -> 14.
    assert len(history_times_us()) == 14 and history_times_us()[-1] == -200_000
    # Real frames spanning 1.50005 s: samples at -1.50005, -1.40005, ..., -0.00005 s (16), the
    # last dropped -> 15, each interpolated between its two neighbouring frames.
    real = np.array([-1_500_050, -1_000_000, -500_020, 0])
    times = history_times_us(real)
    assert len(times) == 15 and times[0] == -1_500_050 and times[-1] == -100_050
    poses = np.stack([10.0 * real / 1e6, np.zeros(4), np.zeros(4)], -1)[None]  # x = 10 t
    dyn = np.tile([10.0, 0.0, 0.0, 0.0], (1, 4, 1))
    past = history_states(poses, dyn, real)
    assert past.shape == (1, 15, StateIndex.SIZE)
    np.testing.assert_allclose(past[0, :, StateIndex.X], 10.0 * times / 1e6, atol=1e-9)


def test_extended_comfort_overlap_follows_the_gap():
    # A 0.3 s gap compares current[:-3] with previous[3:]: a previous plan that differs only in
    # its first 3 states still passes, one that differs at state 3 already does not.
    cur = states(ax=1.0)
    prev = states(ax=1.0)
    prev[0, :3, StateIndex.ACCELERATION_X] = 3.0
    assert extended_comfort(cur, prev, overlap=3).tolist() == [1.0]
    prev[0, :4, StateIndex.ACCELERATION_X] = 3.0
    assert extended_comfort(cur, prev, overlap=3).tolist() == [0.0]
