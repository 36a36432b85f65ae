"""Comfort (``pdms.md`` 1.9), history comfort HC and extended comfort EC (2.2).

Everything works on batches ``[B, T, 11]`` of state arrays at once (``scipy.signal.savgol_filter``
along the time axis), so the comfort of all scenes of a batch costs a few filter calls.

Examples:
    >>> import numpy as np
    >>> from navsim_adapter.simulation import StateIndex
    >>> states = np.zeros((1, 41, 11)); states[0, :, StateIndex.ACCELERATION_X] = 2.5
    >>> comfort_checks(states).tolist()  # lon. acceleration 2.5 >= 2.40 fails, the rest pass
    [[False, True, True, True, True, True]]
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from navsim_adapter.simulation import PACIFICA, StateIndex

__all__ = [
    "COMFORT_CHECKS",
    "ComfortWindows",
    "V1_WINDOWS",
    "V2_WINDOWS",
    "comfort_checks",
    "extended_comfort",
    "extended_comfort_signals",
    "history_states",
    "history_times_us",
    "shift_acceleration_to_center",
]

#: Order of the columns returned by :func:`comfort_checks`.
COMFORT_CHECKS = ("lon_accel", "lat_accel", "jerk", "lon_jerk", "yaw_accel", "yaw_rate")

BOUNDS = {
    "lon_accel": (-4.05, 2.40),
    "lat_accel": (-4.89, 4.89),
    "jerk": (-8.37, 8.37),
    "lon_jerk": (-4.13, 4.13),
    "yaw_accel": (-1.93, 1.93),
    "yaw_rate": (-0.95, 0.95),
}


@dataclass(frozen=True)
class ComfortWindows:
    """Savitzky-Golay window lengths; ``None`` means the whole sequence (``n_time``)."""

    accel: int | None  # lon/lat acceleration check
    jerk_accel: int  # acceleration smoothing before the jerk derivative
    jerk_deriv: int | None  # derivative window of the jerk
    yaw: int = 5  # the helper's default: window_length is never passed on


V1_WINDOWS = ComfortWindows(accel=None, jerk_accel=8, jerk_deriv=None)
V2_WINDOWS = ComfortWindows(accel=8, jerk_accel=8, jerk_deriv=15)


@functools.lru_cache(maxsize=64)
def _savgol_matrix(n: int, window: int, poly: int, deriv: int, delta: float) -> np.ndarray:
    """``[n, n]`` matrix M with ``savgol_filter(y) == y @ M.T`` (mode ``interp`` is linear in y).

    Filtering the identity once per configuration turns every later call into one matmul;
    the result equals scipy's up to float round-off, far below the 8-decimal rounding.
    """
    eye = np.eye(n)
    return savgol_filter(eye, window, poly, deriv=deriv, delta=delta, axis=0).T.copy()


def _savgol(
    y: np.ndarray, window: int, poly: int, deriv: int = 0, delta: float = 1.0
) -> np.ndarray:
    window = min(window, y.shape[-1])
    return y @ _savgol_matrix(y.shape[-1], window, poly, deriv, float(delta))


def _accel(states: np.ndarray, coord: str, window: int) -> np.ndarray:
    n = states.shape[1]
    if coord == "x":
        a = states[..., StateIndex.ACCELERATION_X]
    elif coord == "y":
        a = states[..., StateIndex.ACCELERATION_Y]
    else:
        a = np.hypot(states[..., StateIndex.ACCELERATION_X], states[..., StateIndex.ACCELERATION_Y])
    return np.round(_savgol(a, min(window, n), 2), 8)


def _derivative(y: np.ndarray, dt: float, window: int, poly: int, deriv: int) -> np.ndarray:
    return _savgol(y, window, poly, deriv, dt)


def _unwrap(headings: np.ndarray) -> np.ndarray:
    """nuPlan ``_phase_unwrap``: remove 2 pi jumps using rounded differences."""
    adjust = np.zeros_like(headings)
    adjust[..., 1:] = np.cumsum(np.round(np.diff(headings, axis=-1) / (2 * np.pi)), axis=-1)
    return headings - 2 * np.pi * adjust


def signals(
    states: np.ndarray, windows: ComfortWindows, dt: float = 0.1, *, at_center: bool = False
) -> dict[str, np.ndarray]:
    """The six smoothed comfort signals, each ``[B, T]``.

    With ``at_center`` (EPDMS HC) the x / y accelerations, and the longitudinal jerk derived
    from them, are moved to the vehicle centre first; the jerk magnitude keeps the rear-axle
    ``hypot(a_x, a_y)``, as in NAVSIM v2's ``_extract_ego_acceleration``.
    """
    n = states.shape[1]
    acc_w = n if windows.accel is None else windows.accel
    jerk_w = n if windows.jerk_deriv is None else windows.jerk_deriv
    heading = _unwrap(states[..., StateIndex.HEADING])
    xy_states = shift_acceleration_to_center(states) if at_center else states
    mag = _accel(states, "magnitude", windows.jerk_accel)
    lon = _accel(xy_states, "x", windows.jerk_accel)
    return {
        "lon_accel": _accel(xy_states, "x", acc_w),
        "lat_accel": _accel(xy_states, "y", acc_w),
        "jerk": np.round(_derivative(mag, dt, jerk_w, 2, 1), 8),
        "lon_jerk": np.round(_derivative(lon, dt, jerk_w, 2, 1), 8),
        "yaw_accel": np.round(_derivative(heading, dt, windows.yaw, 3, 2), 8),
        "yaw_rate": np.round(_derivative(heading, dt, windows.yaw, 2, 1), 8),
    }


def comfort_checks(
    states: np.ndarray,
    windows: ComfortWindows = V1_WINDOWS,
    dt: float = 0.1,
    *,
    at_center: bool = False,
) -> np.ndarray:
    """Bool ``[B, 6]``: each bound of :data:`COMFORT_CHECKS` holds strictly on every sample.

    ``at_center``: EPDMS HC's centre-shifted x / y accelerations (see :func:`signals`).
    """
    sig = signals(states, windows, dt, at_center=at_center)
    out = [
        np.all((sig[k] > BOUNDS[k][0]) & (sig[k] < BOUNDS[k][1]), axis=-1) for k in COMFORT_CHECKS
    ]
    return np.stack(out, axis=-1)


def shift_acceleration_to_center(states: np.ndarray, offset: float | None = None) -> np.ndarray:
    """Rear-axle -> vehicle-centre accelerations: a_x + d (w^2 + dw), a_y unchanged (nuPlan)."""
    d = PACIFICA.rear_axle_to_center if offset is None else offset
    out = states.copy()
    w = states[..., StateIndex.ANGULAR_VELOCITY]
    dw = states[..., StateIndex.ANGULAR_ACCELERATION]
    out[..., StateIndex.ACCELERATION_X] += d * (w**2 + dw)
    return out


def history_times_us(past_times_us: np.ndarray | None = None) -> np.ndarray:
    """The past sample times HC prepends, in microseconds (NAVSIM ``_calculate_history_comfort``).

    Every 0.1 s from the first logged past frame up to (excluding) the last, then the last
    sample dropped: 14 samples (-1.5 ... -0.2 s) for frames exactly 0.5 s apart, one more
    when the real frames span a little over 1.5 s.

    Args:
        past_times_us: ``[4]`` real timestamps of the logged frames; None: -1.5, -1.0, -0.5, 0 s.
    """
    t = np.array([-1_500_000, -1_000_000, -500_000, 0]) if past_times_us is None else past_times_us
    t = np.asarray(t, dtype=np.int64)
    return np.arange(t[0], t[-1], 100_000, dtype=np.int64)[:-1]


def history_states(
    past_poses: np.ndarray, past_dynamics: np.ndarray, past_times_us: np.ndarray | None = None
) -> np.ndarray:
    """The logged states HC prepends, ``[B, S, 11]`` (S = 14 for frames exactly 0.5 s apart).

    Poses, velocities and accelerations are interpolated linearly in time (heading on its
    unwrapped sequence), as nuPlan's ``InterpolatedTrajectory`` does; the rest stays 0 as in
    the logged ``EgoState``s (tire steering angle 0, no angular rates).

    Args:
        past_poses: ``[B, 4, 3]`` map-frame poses of the logged past frames.
        past_dynamics: ``[B, 4, 4]`` (vx, vy, ax, ay) at those frames.
        past_times_us: ``[4]`` their timestamps, shared by the batch (see
            :func:`history_times_us`); None: exactly -1.5, -1.0, -0.5, 0 s.
    """
    t_src = np.array([-1_500_000, -1_000_000, -500_000, 0]) if past_times_us is None else None
    t_src = np.asarray(past_times_us if t_src is None else t_src, dtype=np.int64)
    t_dst = history_times_us(t_src)
    poses = past_poses.copy()
    poses[..., 2] = np.unwrap(poses[..., 2], axis=-1)
    idx = np.clip(np.searchsorted(t_src, t_dst, side="right") - 1, 0, len(t_src) - 2)
    frac = ((t_dst - t_src[idx]) / (t_src[idx + 1] - t_src[idx]))[None, :, None]
    src = np.concatenate([poses, past_dynamics], axis=-1)  # [B, 4, 7]
    vals = src[:, idx] + frac * (src[:, idx + 1] - src[:, idx])
    out = np.zeros((len(past_poses), len(t_dst), StateIndex.SIZE))
    out[..., :7] = vals
    return out


def extended_comfort(
    current: np.ndarray, previous: np.ndarray, dt: float = 0.1, overlap: int = 5
) -> np.ndarray:
    """``[B]`` EC in {0, 1}: RMS differences over the overlap of consecutive plans.

    ``overlap`` is the frame gap in steps (``round(gap / 0.1)``, 5 for 0.5 s): the current
    plan's states without its last ``overlap`` against the previous one's without its first.

    Signals as NAVSIM's ``extract_features``, each rounded to 8 decimals: acceleration
    magnitude (window 8), its jerk (window 15), yaw rate and yaw acceleration (window 5,
    polyorder 2).
    """
    cur, prev = current[:, :-overlap], previous[:, overlap:]
    thresholds = {"accel": 0.7, "jerk": 0.5, "yaw_rate": 0.1, "yaw_accel": 0.1}
    a, b = extended_comfort_signals(cur, dt), extended_comfort_signals(prev, dt)
    ok = np.ones(len(cur), dtype=bool)
    for key, thr in thresholds.items():
        rms = np.sqrt(np.mean((a[key] - b[key]) ** 2, axis=-1))
        ok &= rms <= thr
    return ok.astype(np.float64)


def extended_comfort_signals(states: np.ndarray, dt: float = 0.1) -> dict[str, np.ndarray]:
    """EC's four signals of ``[B, T, 11]`` states, each ``[B, T]`` rounded to 8 decimals."""
    heading = _unwrap(states[..., StateIndex.HEADING])
    mag = _accel(states, "magnitude", 8)
    return {
        "accel": mag,
        "jerk": np.round(_derivative(mag, dt, 15, 2, 1), 8),
        "yaw_rate": np.round(_derivative(heading, dt, 5, 2, 1), 8),
        "yaw_accel": np.round(_derivative(heading, dt, 5, 2, 2), 8),
    }
