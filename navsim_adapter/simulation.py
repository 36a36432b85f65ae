"""41 states at 10 Hz from 8 poses: interpolation, batch LQR tracker, kinematic bicycle.

This is NAVSIM's ``PDMSimulator`` (``pdms.md`` 1.1, 3.1-3.3) vectorised over a batch ``B`` of
proposals from any number of scenes: the only Python loop is the 40 sequential time steps.

``navsim_exact`` (default True) reproduces the quirk of the official batched code that changes
numbers: the jerk-penalty difference matrix in which -I overwrites +I (issues #52, #136); off,
the correct banded matrix of nuPlan's scalar tracker is used. ``solver`` picks
``np.linalg.pinv`` (what NAVSIM calls, default) or ``np.linalg.solve``: the normal matrices are
well conditioned, so both agree to round-off (checked in the tests), and ``solve`` is ~50x
faster. NAVSIM's reported pinv failures (#28, #140) were BLAS bugs of old numpy builds, which
cannot (and should not) be reproduced.

Examples:
    >>> import numpy as np
    >>> poses = np.stack([np.arange(1, 9) * 2.5, np.zeros(8), np.zeros(8)], -1)[None]
    >>> init = initial_state_array(np.zeros((1, 3)), np.array([[5.0, 0.0]]), np.zeros((1, 2)))
    >>> states = simulate(interpolate_poses(poses, init[:, :3]), init)
    >>> states.shape, round(float(states[0, -1, StateIndex.X]), 1)
    ((1, 41, 11), 20.0)
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from bevad import geometry as G
from bevad.geometry import local_to_world_poses, wrap_angle

__all__ = [
    "PACIFICA",
    "LQRConfig",
    "StateIndex",
    "initial_state_array",
    "interpolate_poses",
    "simulate",
]


class StateIndex:
    """Columns of NAVSIM's ego state array (``pdm_enums.StateIndex``)."""

    X, Y, HEADING = 0, 1, 2
    VELOCITY_X, VELOCITY_Y = 3, 4
    ACCELERATION_X, ACCELERATION_Y = 5, 6
    STEERING_ANGLE, STEERING_RATE = 7, 8
    ANGULAR_VELOCITY, ANGULAR_ACCELERATION = 9, 10
    SIZE = 11


@dataclass(frozen=True)
class VehicleParameters:
    """nuPlan ``get_pacifica_parameters()`` (``pdms.md`` 3.1)."""

    width: float = G.PACIFICA_WIDTH
    front_length: float = G.PACIFICA_FRONT_LENGTH
    rear_length: float = G.PACIFICA_REAR_LENGTH
    wheel_base: float = G.PACIFICA_WHEEL_BASE
    cog_position_from_rear_axle: float = G.PACIFICA_COG_FROM_REAR_AXLE
    height: float = G.PACIFICA_HEIGHT

    @property
    def length(self) -> float:
        return self.front_length + self.rear_length

    @property
    def rear_axle_to_center(self) -> float:
        return self.length / 2.0 - self.rear_length


PACIFICA = VehicleParameters()


@dataclass(frozen=True)
class LQRConfig:
    """``BatchLQRTracker`` and ``BatchKinematicBicycleModel`` parameters (``pdms.md`` 3.2-3.3)."""

    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)
    r_lateral: float = 1.0
    dt: float = 0.1
    tracking_horizon: int = 10
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    stopping_gain: float = 0.5
    stopping_velocity: float = 0.2
    max_steering_angle: float = np.pi / 3
    accel_time_constant: float = 0.2
    steering_time_constant: float = 0.05
    navsim_exact: bool = True
    solver: str = "pinv"

    def __post_init__(self) -> None:
        if self.solver not in ("pinv", "solve"):
            raise ValueError(f"LQRConfig.solver={self.solver!r}; use 'pinv' or 'solve'")


def initial_state_array(pose, velocity, acceleration) -> np.ndarray:
    """``[B, 11]`` state rows from ``[B, 3]`` poses and ``[B, 2]`` ego-frame velocity/acceleration.

    Tire steering angle, rates and angular velocity start at 0, as in the cached ``EgoState``.
    """
    pose = np.asarray(pose, dtype=np.float64)
    out = np.zeros((len(pose), StateIndex.SIZE))
    out[:, :3] = pose
    out[:, 3:5] = velocity
    out[:, 5:7] = acceleration
    return out


def interpolate_poses(
    local_poses: np.ndarray,
    origin: np.ndarray,
    interval: float = 0.5,
    num_states: int = 41,
    first_pose: np.ndarray | None = None,
) -> np.ndarray:
    """Ego-frame poses -> ``[B, num_states, 3]`` map-frame poses at 0.1 s (``pdms.md`` 1.1).

    The initial pose is put in front; x, y are interpolated linearly and the heading on its
    unwrapped sequence; requested times past the end hold the last pose.

    Args:
        local_poses: ``[B, M, 3]`` poses at ``interval``, 2 * interval, ... in the ego frame.
        origin: ``[B, 3]`` map-frame initial rear-axle poses (the ego frame's origin).
        interval: spacing of ``local_poses`` in seconds.
        num_states: number of 0.1 s samples starting at t = 0.
        first_pose: ``[B, 3]`` map-frame poses at t = 0 where they are not ``origin`` (a cached
            reference trajectory's own first state); default ``origin``.

    Returns:
        ``[B, num_states, 3]`` map-frame poses.
    """
    local_poses = np.asarray(local_poses, dtype=np.float64)
    world = local_to_world_poses(local_poses, origin)
    start = origin if first_pose is None else np.asarray(first_pose, dtype=np.float64)
    poses = np.concatenate([start[:, None], world], axis=1)  # [B, M+1, 3]
    poses[..., 2] = np.unwrap(poses[..., 2], axis=-1)
    t_src = np.arange(poses.shape[1]) * interval
    t_dst = np.clip(np.arange(num_states) * 0.1, 0.0, t_src[-1])
    # Linear interpolation as one gather: index of the left knot and the fraction.
    idx = np.clip(np.searchsorted(t_src, t_dst, side="right") - 1, 0, len(t_src) - 2)
    frac = ((t_dst - t_src[idx]) / interval)[None, :, None]
    out = poses[:, idx] + frac * (poses[:, idx + 1] - poses[:, idx])
    return out


# -- reference profiles (batch_lqr_utils) ----------------------------------------------------------
def _banded_difference(n_rows: int, navsim_exact: bool) -> np.ndarray:
    """``[n_rows, n_rows + 1]`` first-difference matrix (``a_{i+1} - a_i``)."""
    out = np.zeros((n_rows, n_rows + 1))
    eye = np.eye(n_rows)
    if navsim_exact:
        # The batched NAVSIM helper writes +I on the superdiagonal block and then -I over the
        # diagonal block, which overwrites all but the last +1 (issues #52, #136).
        out[:, 1:] = eye
        out[:, :-1] = -eye
    else:
        out[:, :-1] = -eye
        out[:, 1:] += eye
    return out


def _solve(lhs: np.ndarray, rhs: np.ndarray, use_pinv: bool) -> np.ndarray:
    # These normal matrices are far from singular (pinv's 1e-15 cutoff never bites), so pinv and
    # solve agree to round-off; pinv is what NAVSIM calls, solve is ~50x faster. They are
    # symmetric by construction (A^T A + Q), so pinv takes its Hermitian path (eigh instead of
    # an SVD: the same pseudo-inverse, about 1.5x faster; rows equal to ~1e-13).
    if use_pinv:
        return (np.linalg.pinv(lhs, hermitian=True) @ rhs[..., None])[..., 0]
    return np.linalg.solve(lhs, rhs[..., None])[..., 0]


@functools.lru_cache(maxsize=16)
def _velocity_fit_inverse(
    m: int, dt: float, jerk_penalty: float, navsim_exact: bool, use_pinv: bool
):
    """Inverse of the velocity fit's normal matrix, which does not depend on the poses.

    Row k of the design matrix is ``(cos h_k, sin h_k) * u_k`` with ``u_k = [dt, dt^2 (i < k)]``,
    so ``A^T A = sum_k (cos^2 + sin^2) u_k u_k^T = U^T U`` for every trajectory: one inverse
    (pinv, as NAVSIM, or a plain inverse for ``solve``) serves all of them. NAVSIM forms and
    inverts it per trajectory; the two differ only by the round-off of ``cos^2 + sin^2``.
    """
    u = np.zeros((m, m))
    u[:, 0] = dt
    u[:, 1:] = dt**2 * np.tril(np.ones((m, m - 1)), -1)  # row k has ones in columns < k
    r_mat = np.concatenate([np.zeros((m - 2, 1)), _banded_difference(m - 2, navsim_exact)], axis=1)
    lhs = u.T @ u + jerk_penalty * (r_mat.T @ r_mat)
    inverse = np.linalg.pinv(lhs) if use_pinv else np.linalg.inv(lhs)
    return u, inverse


def reference_profiles(poses: np.ndarray, cfg: LQRConfig) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and curvature profiles fitted to ``[B, N, 3]`` poses; each ``[B, N - 1]``."""
    dt = cfg.dt
    xy_disp = np.diff(poses[..., :2], axis=1)  # [B, M, 2]
    heading_disp = wrap_angle(np.diff(poses[..., 2], axis=1))  # [B, M]
    heading = poses[:, :-1, 2]
    b, m = heading.shape
    # Displacement k = (v0 + dt * sum_{i<k} a_i) * dt * (cos h_k, sin h_k); x = [v0, a_0..a_{M-2}].
    # A^T y = U^T (cos h * dx + sin h * dy); the normal matrix is the same for every row.
    u, inverse = _velocity_fit_inverse(
        m, dt, cfg.jerk_penalty, cfg.navsim_exact, cfg.solver == "pinv"
    )
    along = np.cos(heading) * xy_disp[..., 0] + np.sin(heading) * xy_disp[..., 1]  # [B, M]
    # Row-wise products ([B, 1, M] stacks), so a row's result does not depend on the batch.
    sol = ((along[:, None, :] @ u) @ inverse.T)[:, 0]
    velocity = np.cumsum(np.concatenate([sol[:, :1], sol[:, 1:] * dt], axis=1), axis=1)  # [B, M]

    # Heading displacement k = (kappa0 + dt * sum_{i<k} kr_i) * v_k * dt; x = [kappa0, kr_0..].
    c_mat = np.tril(np.ones((m, m)))[None].repeat(b, 0)
    c_mat[:, :, 0] = velocity * dt
    c_mat[:, 1:, 1:] *= (velocity[:, 1:] * dt**2)[..., None]
    q = cfg.curvature_rate_penalty * np.eye(m)
    q[0, 0] = 1e-8  # a small epsilon on the initial curvature, as in nuPlan
    ct = c_mat.transpose(0, 2, 1)
    sol = _solve(ct @ c_mat + q, (ct @ heading_disp[..., None])[..., 0], cfg.solver == "pinv")
    curvature = np.cumsum(np.concatenate([sol[:, :1], sol[:, 1:] * dt], axis=1), axis=1)
    return velocity, curvature


# -- tracker ---------------------------------------------------------------------------------------
def _lateral_lqr(lat_state, velocity, curvature, cfg: LQRConfig, wheel_base: float) -> np.ndarray:
    """One-step LQR on (lateral error, heading error, steering) composed over the horizon.

    The per-step transition is unit upper triangular, so the composed ``A``, ``B`` and affine
    ``g`` are kept as their few nonzero entries (same arithmetic as the 3x3 products).
    """
    dt = cfg.dt
    lat, head, steer = lat_state[:, 0], lat_state[:, 1], lat_state[:, 2]
    # The horizon's recursions (x_k = x_{k-1} + increment_k) as running sums along the
    # horizon: np.cumsum adds in the same order as the loop did, so the values are the same.
    s01 = velocity * dt  # [B, H]
    s12 = s01 / wheel_base

    def running(increment: np.ndarray) -> np.ndarray:
        return np.cumsum(increment, axis=1)

    def before(values: np.ndarray) -> np.ndarray:  # the value entering step k
        return np.concatenate([np.zeros_like(values[:, :1]), values[:, :-1]], axis=1)

    a12_all = running(s12)
    a02 = running(s01 * before(a12_all))[:, -1]  # A <- S A
    a01, a12 = running(s01)[:, -1], a12_all[:, -1]
    b2_all = running(np.full_like(s01, dt))  # B <- S B + [0, 0, dt]
    b1_all = running(s12 * before(b2_all))
    b0 = running(s01 * before(b1_all))[:, -1]
    b1, b2 = b1_all[:, -1], b2_all[:, -1]
    g1_all = running(-(s01 * curvature))  # g <- S g + [0, -v kappa dt, 0]
    g0 = running(s01 * before(g1_all))[:, -1]
    g1 = g1_all[:, -1]
    e0 = lat + a01 * head + a02 * steer + g0
    e1 = wrap_angle(head + a12 * steer + g1)  # heading and steering errors are angles
    e2 = wrap_angle(steer)
    q0, q1, q2 = cfg.q_lateral
    # u = -(B^T Q B + R)^-1 B^T Q e, scalar per batch row.
    denom = q0 * b0 * b0 + q1 * b1 * b1 + q2 * b2 * b2 + cfg.r_lateral
    return -(q0 * b0 * e0 + q1 * b1 * e1 + q2 * b2 * e2) / denom


def _track(state, k, ref_poses, v_prof, c_prof, cfg: LQRConfig, wheel_base: float):
    """Acceleration and steering-rate commands at step ``k`` for ``[B, 11]`` states."""
    h = cfg.tracking_horizon
    m = v_prof.shape[1]
    ref = ref_poses[:, k]
    dx, dy = state[:, 0] - ref[:, 0], state[:, 1] - ref[:, 1]
    lat_err = -dx * np.sin(ref[:, 2]) + dy * np.cos(ref[:, 2])
    head_err = wrap_angle(state[:, 2] - ref[:, 2])
    v0 = state[:, StateIndex.VELOCITY_X]
    ref_idx = min(k + h, m - 1)
    v_ref = v_prof[:, ref_idx]
    curv = np.empty((len(state), h))
    n = max(0, min(h, ref_idx - k))
    curv[:, :n] = c_prof[:, k : k + n]
    curv[:, n:] = c_prof[:, ref_idx, None]

    # Longitudinal one-step LQR: A = 1, B = horizon * dt.
    b_lon = h * cfg.dt
    accel = -(b_lon * cfg.q_longitudinal * (v0 - v_ref)) / (
        b_lon * cfg.q_longitudinal * b_lon + cfg.r_longitudinal
    )
    stop = (v_ref <= cfg.stopping_velocity) & (v0 <= cfg.stopping_velocity)
    accel = np.where(stop, -cfg.stopping_gain * (v0 - v_ref), accel)
    v_plan = v0[:, None] + accel[:, None] * cfg.dt * np.arange(h)[None]
    lat_state = np.stack([lat_err, head_err, state[:, StateIndex.STEERING_ANGLE]], -1)
    steer_rate = _lateral_lqr(lat_state, v_plan, curv, cfg, wheel_base)
    steer_rate = np.where(stop, 0.0, steer_rate)
    return accel, steer_rate


def _propagate(state, accel_cmd, steer_rate_cmd, cfg: LQRConfig, wheel_base: float):
    """Kinematic bicycle step with first-order actuator lags (nuPlan ``KinematicBicycleModel``)."""
    dt = cfg.dt
    out = np.empty_like(state)
    accel = state[:, StateIndex.ACCELERATION_X]
    steer = state[:, StateIndex.STEERING_ANGLE]
    ideal_steer = steer + dt * steer_rate_cmd
    new_accel = dt / (dt + cfg.accel_time_constant) * (accel_cmd - accel) + accel
    new_steer = dt / (dt + cfg.steering_time_constant) * (ideal_steer - steer) + steer
    new_rate = (new_steer - steer) / dt
    v = state[:, StateIndex.VELOCITY_X]
    heading = state[:, StateIndex.HEADING]
    out[:, 0] = state[:, 0] + dt * v * np.cos(heading)
    out[:, 1] = state[:, 1] + dt * v * np.sin(heading)
    out[:, 2] = wrap_angle(heading + dt * v * np.tan(steer) / wheel_base)
    out[:, StateIndex.VELOCITY_X] = v + dt * new_accel
    out[:, StateIndex.VELOCITY_Y] = 0.0
    out[:, StateIndex.ACCELERATION_X] = new_accel
    out[:, StateIndex.ACCELERATION_Y] = 0.0
    out[:, StateIndex.STEERING_ANGLE] = np.clip(
        steer + dt * new_rate, -cfg.max_steering_angle, cfg.max_steering_angle
    )
    out[:, StateIndex.STEERING_RATE] = new_rate
    ang = out[:, StateIndex.VELOCITY_X] * np.tan(out[:, StateIndex.STEERING_ANGLE]) / wheel_base
    out[:, StateIndex.ANGULAR_ACCELERATION] = (ang - state[:, StateIndex.ANGULAR_VELOCITY]) / dt
    out[:, StateIndex.ANGULAR_VELOCITY] = ang
    return out


def simulate(
    ref_poses: np.ndarray,
    initial_states: np.ndarray,
    cfg: LQRConfig | None = None,
    vehicle: VehicleParameters = PACIFICA,
) -> np.ndarray:
    """Track ``[B, N, 3]`` reference poses from ``[B, 11]`` initial states.

    Args:
        ref_poses: map-frame poses at ``cfg.dt`` (usually N = 41), ``ref_poses[:, 0]`` at t = 0.
        initial_states: ``[B, 11]`` rows (see :class:`StateIndex`).
        cfg: tracker/bicycle parameters.
        vehicle: wheel base source.

    Returns:
        ``[B, N, 11]`` simulated states; state 0 is the initial state.
    """
    cfg = cfg or LQRConfig()
    ref_poses = np.asarray(ref_poses, dtype=np.float64)
    b, n, _ = ref_poses.shape
    v_prof, c_prof = reference_profiles(ref_poses, cfg)
    states = np.zeros((b, n, StateIndex.SIZE))
    states[:, 0] = initial_states
    for k in range(1, n):
        accel, rate = _track(
            states[:, k - 1], k - 1, ref_poses, v_prof, c_prof, cfg, vehicle.wheel_base
        )
        states[:, k] = _propagate(states[:, k - 1], accel, rate, cfg, vehicle.wheel_base)
    return states
