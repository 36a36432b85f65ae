"""Trajectory <-> path + speed, so one controller serves both planning representations.

BevAD's paper (section "Controller"): for the trajectory representation, "we fit a piecewise cubic
Hermite polynomial to the temporal waypoints and interpolate at fixed distances, while speed is
derived using a second-order difference quotient". The inverse (path + speed -> trajectory) places
poses along the path at the travelled distances of the speed profile.

Conventions: ego frame (rear axle, x forward, y left); a trajectory ``[N_t, 2 or 3]`` holds poses
at ``dt, 2 dt, ..., N_t dt`` (the current pose, the origin at t = 0, is implicit); a speed profile
``[N_t]`` holds m/s at the same instants; a path ``[N_p, 2]`` holds points ``spacing, 2 spacing, ...``
metres along the route.

Examples:
    >>> import numpy as np
    >>> t = np.arange(1, 16) * 0.2
    >>> traj = np.stack([5.0 * t, np.zeros(15)], axis=1)  # 5 m/s straight
    >>> np.round(trajectory_to_speed(traj, dt=0.2), 6)[:3].tolist()
    [5.0, 5.0, 5.0]
    >>> trajectory_to_path(traj, num_points=3)[0].tolist()
    [[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.interpolate import PchipInterpolator

__all__ = [
    "distance_to_speed",
    "path_speed_to_trajectory",
    "speed_to_distance",
    "trajectory_to_path",
    "trajectory_to_speed",
]


def _check_points(name: str, value: np.ndarray, min_cols: int = 2) -> np.ndarray:
    value = np.asarray(value, dtype=np.float64)
    if value.ndim != 2 or value.shape[-1] < min_cols:
        raise ValueError(f"{name} must be [N, >= {min_cols}] points, got shape {list(value.shape)}")
    if not np.isfinite(value).all():
        raise ValueError(f"{name} holds NaN or inf")
    return value


def _arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length of ``[N, 2]`` points, starting at 0."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def _fit_by_arc_length(points: np.ndarray) -> tuple[PchipInterpolator | None, np.ndarray, float]:
    """PCHIP fit of xy over arc length. Returns (interpolant or None if degenerate, knots, length)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])  # drop repeated points: knots must increase
    pts = points[keep]
    arc = _arc_length(pts)
    if len(pts) < 2:
        return None, arc, 0.0
    return PchipInterpolator(arc, pts, axis=0), arc, float(arc[-1])


def trajectory_to_path(
    trajectory: np.ndarray, num_points: int = 30, spacing: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Path at fixed distances from a temporal trajectory (PCHIP through the waypoints).

    The origin is prepended; beyond the trajectory's length the path continues straight along the
    final tangent so the controller's aim point stays defined, and those points are marked invalid.

    Args:
        trajectory: ``[N_t, 2 or 3]`` ego-frame poses (heading, if present, is ignored).
        num_points: N_p, points of the path.
        spacing: metres between path points.

    Returns:
        ``(path [N_p, 2], valid [N_p] bool)``. A trajectory that never moves gives points along +x
        (all invalid).

    Raises:
        ValueError: on a bad shape or NaN/inf.
    """
    traj = _check_points("trajectory", trajectory)
    points = np.concatenate([np.zeros((1, 2)), traj[:, :2]], axis=0)
    fit, _, length = _fit_by_arc_length(points)
    s = spacing * np.arange(1, num_points + 1)
    if fit is None:
        return np.stack([s, np.zeros_like(s)], axis=1), np.zeros(num_points, dtype=bool)
    inside = s <= length + 1e-6 * max(length, 1.0)  # float round-off at the very end
    path = np.empty((num_points, 2))
    path[inside] = fit(np.minimum(s[inside], length))
    if (~inside).any():
        end = fit(length)
        tangent = fit.derivative()(length)
        tangent = tangent / max(np.linalg.norm(tangent), 1e-9)
        path[~inside] = end + (s[~inside] - length)[:, None] * tangent
    return path, inside


def trajectory_to_speed(trajectory: np.ndarray, dt: float = 0.2) -> np.ndarray:
    """Speed at each trajectory step from a second-order difference quotient of arc length.

    Central differences ``(s[i+1] - s[i-1]) / (2 dt)`` inside, second-order one-sided at the end,
    with the origin (s = 0 at t = 0) prepended so the first step is central too.

    Args:
        trajectory: ``[N_t, 2 or 3]`` ego-frame poses at ``dt, 2 dt, ...``.
        dt: seconds between poses.

    Returns:
        ``[N_t]`` speeds, m/s, clipped at 0.
    """
    traj = _check_points("trajectory", trajectory)
    if dt <= 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    points = np.concatenate([np.zeros((1, 2)), traj[:, :2]], axis=0)
    return distance_to_speed(_arc_length(points)[1:], dt)


def speed_to_distance(
    speed: np.ndarray, dt: float = 0.2, current_speed: float | None = None
) -> np.ndarray:
    """Travelled distance at each step of a speed profile (trapezoid rule from t = 0).

    Args:
        speed: ``[N_t]`` m/s at ``dt, 2 dt, ...``.
        dt: seconds between steps.
        current_speed: speed at t = 0; defaults to ``speed[0]``.

    Returns:
        ``[N_t]`` cumulative distances, m.
    """
    v = np.maximum(np.asarray(speed, dtype=np.float64).reshape(-1), 0.0)
    v0 = v[0] if current_speed is None else max(float(current_speed), 0.0)
    full = np.concatenate([[v0], v])
    return np.cumsum(0.5 * (full[1:] + full[:-1]) * dt)


def distance_to_speed(distance, dt: float = 0.2):
    """Speed profile from cumulative distances (second-order difference quotient, s = 0 at t = 0).

    The one implementation of the planned speed: the controller's conversions and the plan
    representations' ``decode`` (``plan.speed``) both call it. With the origin ``d_0 = 0``
    prepended, step i gets the central difference ``(d_{i+1} - d_{i-1}) / (2 dt)`` and the last
    step the second-order one-sided ``(3 d_N - 4 d_{N-1} + d_{N-2}) / (2 dt)`` (NumPy's
    ``gradient(..., edge_order=2)``; a single step falls back to ``d_1 / dt``); speeds are clipped
    at 0. A backward difference ``(d_i - d_{i-1}) / dt`` is the mean speed over the step *ending*
    at t_i, half a step late, and follows every jag of a predicted profile.

    Args:
        distance: ``[..., N_t]`` travelled distances (m) at ``dt, 2 dt, ...``; a NumPy array or
            a torch tensor (batched over the leading dims; torch keeps dtype and device).
        dt: seconds between steps.

    Returns:
        ``[..., N_t]`` speeds (m/s), the same type as ``distance``.

    Examples:
        >>> distance_to_speed(np.array([1.0, 2.5, 3.0]), dt=0.5).tolist()
        [2.5, 2.0, 0.0]
    """
    if dt <= 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    if isinstance(distance, torch.Tensor):
        return _central_speed(distance, dt)
    d = torch.from_numpy(np.asarray(distance, dtype=np.float64))
    return _central_speed(d, dt).numpy()


def _central_speed(distance: torch.Tensor, dt: float) -> torch.Tensor:
    if distance.dim() == 0 or distance.shape[-1] == 0:
        raise ValueError(f"distance must be [..., N_t >= 1], got shape {list(distance.shape)}")
    d = torch.cat([torch.zeros_like(distance[..., :1]), distance], -1)  # [..., N_t + 1]
    if d.shape[-1] == 2:
        return ((d[..., 1:] - d[..., :1]) / dt).clamp(min=0.0)
    inner = (d[..., 2:] - d[..., :-2]) / (2 * dt)
    last = (3 * d[..., -1:] - 4 * d[..., -2:-1] + d[..., -3:-2]) / (2 * dt)
    return torch.cat([inner, last], -1).clamp(min=0.0)


def path_speed_to_trajectory(
    path: np.ndarray,
    speed: np.ndarray,
    dt: float = 0.2,
    current_speed: float | None = None,
) -> np.ndarray:
    """Trajectory from a path and a speed profile: poses at the profile's travelled distances.

    Args:
        path: ``[N_p, 2]`` ego-frame points along the route.
        speed: ``[N_t]`` m/s at ``dt, 2 dt, ...``.
        dt: seconds between steps.
        current_speed: ego speed at t = 0 (defaults to ``speed[0]``).

    Returns:
        ``[N_t, 3]`` poses (x, y, heading); past the end of the path they continue straight.
    """
    pts = _check_points("path", path)
    distance = speed_to_distance(speed, dt, current_speed)
    points = np.concatenate([np.zeros((1, 2)), pts[:, :2]], axis=0)
    fit, _, length = _fit_by_arc_length(points)
    out = np.zeros((len(distance), 3))
    if fit is None:
        out[:, 0] = distance
        return out
    deriv = fit.derivative()
    inside = distance <= length
    out[inside, :2] = fit(distance[inside])
    tangent = deriv(np.minimum(distance, length))
    out[:, 2] = np.arctan2(tangent[:, 1], tangent[:, 0])
    if (~inside).any():
        end = fit(length)
        direction = tangent[~inside] / np.maximum(
            np.linalg.norm(tangent[~inside], axis=1, keepdims=True), 1e-9
        )
        out[~inside, :2] = end + (distance[~inside] - length)[:, None] * direction
    return out
