"""Poses, frames and camera projection: the one implementation every stage uses.

The world's renderer, the BEV encoder, the camera augmentation and the PDMS scorer all call these
functions, so a frame convention can only be wrong in one place. Each function accepts numpy arrays
or torch tensors (and returns the same kind), with any leading batch dims.

Conventions:
    * Ego frame: origin at the rear axle, x forward, y left, z up (nuPlan / NAVSIM).
    * Camera frame: OpenCV, x right, y down, z forward (optical axis).
    * Pixels: OpenCV, the centre of pixel ``(row i, col j)`` is ``(u, v) = (j, i)``; an image of
      width W spans ``u in [-0.5, W - 0.5]`` (:func:`pixels_to_unit` maps it to ``[0, 1]``).
    * A pose ``(x, y, heading)`` is an SE(2) element; ``T_a2b`` maps points in frame a to frame b.
    * Angles in radians, counter-clockwise positive; lengths in metres.

Examples:
    >>> import numpy as np
    >>> pose = np.array([10.0, 5.0, np.pi / 2])
    >>> local = world_to_local_poses(np.array([[10.0, 6.0, np.pi / 2]]), pose)
    >>> np.round(local, 6).tolist()
    [[1.0, 0.0, 0.0]]
"""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np

__all__ = [
    "PACIFICA_COG_FROM_REAR_AXLE",
    "PACIFICA_FRONT_LENGTH",
    "PACIFICA_HEIGHT",
    "PACIFICA_LENGTH",
    "PACIFICA_REAR_AXLE_TO_CENTER",
    "PACIFICA_REAR_LENGTH",
    "PACIFICA_WHEEL_BASE",
    "PACIFICA_WIDTH",
    "backproject_pixels",
    "camera_to_ego",
    "center_to_rear_axle",
    "invert_se3",
    "pixels_to_unit",
    "local_to_world_poses",
    "project_points",
    "rear_axle_to_center",
    "rotation_from_euler",
    "route_ahead",
    "se2_matrix",
    "se2_to_se3",
    "se3_matrix",
    "transform_points",
    "world_to_local_poses",
    "wrap_angle",
]

# The ego vehicle: nuPlan's Pacifica (``get_pacifica_parameters()``, ``pdms.md`` 3.1), metres.
# The one source of the ego geometry: the world's dynamics, the log writer and the scorer use it.
PACIFICA_FRONT_LENGTH = 4.049  # rear axle -> front bumper
PACIFICA_REAR_LENGTH = 1.127  # rear axle -> rear bumper
PACIFICA_WIDTH = 1.1485 * 2.0  # 2.297
PACIFICA_HEIGHT = 1.777
PACIFICA_WHEEL_BASE = 3.089
PACIFICA_COG_FROM_REAR_AXLE = 1.67
PACIFICA_LENGTH = PACIFICA_FRONT_LENGTH + PACIFICA_REAR_LENGTH  # 5.176
#: length / 2 - rear length = 5.176 / 2 - 1.127 = 1.461
PACIFICA_REAR_AXLE_TO_CENTER = PACIFICA_LENGTH / 2.0 - PACIFICA_REAR_LENGTH

# Columns are the OpenCV camera axes (x right, y down, z forward) written in a forward-looking
# ego-aligned frame (x forward, y left, z up).
_OPENCV_TO_EGO_AXES = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _torch(x: Any):
    """The torch module if ``x`` is a tensor, else None.

    torch is not imported here: a tensor can only exist once something else imported it, and
    the collection workers (simulate, render, log) use these functions on numpy arrays only.
    """
    torch = sys.modules.get("torch")
    return torch if torch is not None and isinstance(x, torch.Tensor) else None


def _xp(x: Any):
    return _torch(x) or np


def _stack(xp, items, axis):
    return xp.stack(items, axis)


def _like(value, ref):
    """A constant array of ``ref``'s kind, dtype and device."""
    if (torch := _torch(ref)) is not None:
        return torch.as_tensor(value, dtype=ref.dtype, device=ref.device)
    return np.asarray(value, dtype=np.result_type(ref, np.float32))


def wrap_angle(angle):
    """Wrap angles to ``[-pi, pi)``."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def se2_matrix(pose):
    """``[..., 3]`` poses ``(x, y, heading)`` -> ``[..., 3, 3]`` homogeneous matrices."""
    xp = _xp(pose)
    x, y, h = pose[..., 0], pose[..., 1], pose[..., 2]
    c, s = xp.cos(h), xp.sin(h)
    zero, one = xp.zeros_like(x), xp.ones_like(x)
    rows = [
        _stack(xp, [c, -s, x], -1),
        _stack(xp, [s, c, y], -1),
        _stack(xp, [zero, zero, one], -1),
    ]
    return _stack(xp, rows, -2)


def se2_to_se3(pose, z=0.0):
    """``[..., 3]`` SE(2) poses -> ``[..., 4, 4]`` SE(3) matrices at height ``z``."""
    xp = _xp(pose)
    x, y, h = pose[..., 0], pose[..., 1], pose[..., 2]
    zero = xp.zeros_like(x)
    return se3_matrix(_stack(xp, [x, y, zero + z], -1), rotation_from_euler(zero, zero, h))


def rotation_from_euler(roll, pitch, yaw):
    """Z-Y-X (yaw, then pitch, then roll) rotation ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.

    Args:
        roll: rotation about x, ``[...]``.
        pitch: rotation about y, ``[...]``; with y left, a positive pitch tilts x down.
        yaw: rotation about z, ``[...]``; positive turns x towards y (left).

    Returns:
        ``[..., 3, 3]`` rotation matrices.
    """
    xp = _xp(yaw)
    roll, pitch, yaw = (xp.asarray(a) if xp is np else a for a in (roll, pitch, yaw))
    cr, sr = xp.cos(roll), xp.sin(roll)
    cp, sp = xp.cos(pitch), xp.sin(pitch)
    cy, sy = xp.cos(yaw), xp.sin(yaw)
    rows = [
        _stack(xp, [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        _stack(xp, [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        _stack(xp, [-sp, cp * sr, cp * cr], -1),
    ]
    return _stack(xp, rows, -2)


def se3_matrix(translation, rotation):
    """``[..., 3]`` translation and ``[..., 3, 3]`` rotation -> ``[..., 4, 4]`` matrix."""
    xp = _xp(rotation)
    batch = rotation.shape[:-2]
    out = xp.zeros((*batch, 4, 4), dtype=rotation.dtype)
    if xp is not np:
        out = out.to(rotation.device)
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def invert_se3(matrix):
    """Inverse of rigid ``[..., 4, 4]`` transforms (no general matrix inverse)."""
    xp = _xp(matrix)
    rot = matrix[..., :3, :3]
    rot_t = rot.swapaxes(-1, -2) if xp is np else rot.transpose(-1, -2)
    trans = -(rot_t @ matrix[..., :3, 3:4])[..., 0]
    return se3_matrix(trans, rot_t)


def transform_points(matrix, points):
    """Apply ``[..., 4, 4]`` (or ``[..., 3, 3]`` SE(2)) transforms to ``[..., N, D]`` points.

    ``D`` is 3 for SE(3) and 2 for SE(2). The matrix batch dims broadcast against the points'.
    """
    d = matrix.shape[-1] - 1
    rot = matrix[..., :d, :d]
    trans = matrix[..., :d, d]
    xp = _xp(matrix)
    rot_t = rot.swapaxes(-1, -2) if xp is np else rot.transpose(-1, -2)
    return points @ rot_t + trans[..., None, :]


def world_to_local_poses(poses, origin):
    """Express ``[..., N, 3]`` world poses in the frame of ``[..., 3]`` origin poses.

    This is how targets are built from a logged future: ``origin`` is the current ego pose.
    """
    xp = _xp(poses)
    dx = poses[..., 0] - origin[..., None, 0]
    dy = poses[..., 1] - origin[..., None, 1]
    c, s = xp.cos(origin[..., None, 2]), xp.sin(origin[..., None, 2])
    return _stack(
        xp,
        [c * dx + s * dy, -s * dx + c * dy, wrap_angle(poses[..., 2] - origin[..., None, 2])],
        -1,
    )


def local_to_world_poses(poses, origin):
    """Inverse of :func:`world_to_local_poses`."""
    xp = _xp(poses)
    c, s = xp.cos(origin[..., None, 2]), xp.sin(origin[..., None, 2])
    x, y = poses[..., 0], poses[..., 1]
    return _stack(
        xp,
        [
            origin[..., None, 0] + c * x - s * y,
            origin[..., None, 1] + s * x + c * y,
            wrap_angle(poses[..., 2] + origin[..., None, 2]),
        ],
        -1,
    )


def rear_axle_to_center(pose, offset: float = PACIFICA_REAR_AXLE_TO_CENTER):
    """Rear-axle poses ``[..., 3]`` -> geometric-centre poses (``offset`` metres ahead)."""
    xp = _xp(pose)
    h = pose[..., 2]
    return _stack(xp, [pose[..., 0] + offset * xp.cos(h), pose[..., 1] + offset * xp.sin(h), h], -1)


def center_to_rear_axle(pose, offset: float = PACIFICA_REAR_AXLE_TO_CENTER):
    """Geometric-centre poses ``[..., 3]`` -> rear-axle poses."""
    return rear_axle_to_center(pose, -offset)


def camera_to_ego(
    x: float, y: float, z: float, yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0
):
    """``cam2ego`` ``[4, 4]`` of a camera mounted at ``(x, y, z)`` in the ego frame.

    With all angles zero the camera looks along ego +x. ``yaw`` turns it left, a positive
    ``pitch`` tilts it down, ``roll`` spins it about its optical axis (all in the ego frame).

    Examples:
        >>> T = camera_to_ego(1.5, 0.0, 1.6)
        >>> T[:3, 2].tolist()  # the optical axis points forward
        [1.0, 0.0, 0.0]
    """
    mount = rotation_from_euler(np.float64(roll), np.float64(pitch), np.float64(yaw))
    return se3_matrix(np.array([x, y, z], dtype=np.float64), mount @ _OPENCV_TO_EGO_AXES)


def project_points(points_ego, intrinsics, cam2ego, eps: float = 1e-5):
    """Project ego-frame points into cameras.

    Args:
        points_ego: ``[..., N, 3]`` points in the ego frame.
        intrinsics: ``[..., 3, 3]`` pinhole matrices.
        cam2ego: ``[..., 4, 4]`` camera-to-ego transforms (OpenCV camera frame).
        eps: depths below this are treated as behind the camera.

    Returns:
        ``(uv, depth, in_front)``: pixel coordinates ``[..., N, 2]`` (u right, v down), depth along
        the optical axis ``[..., N]``, and ``[..., N]`` booleans for points in front of the camera.
        Points behind the camera get finite but meaningless ``uv``; use ``in_front`` to mask them.

    Examples:
        >>> import numpy as np
        >>> K = np.array([[100.0, 0, 64], [0, 100.0, 32], [0, 0, 1]])
        >>> uv, depth, ok = project_points(np.array([[10.0, 0, 1.6]]), K, camera_to_ego(0, 0, 1.6))
        >>> uv.round(6).tolist(), depth.tolist(), ok.tolist()
        ([[64.0, 32.0]], [10.0], [True])
    """
    xp = _xp(points_ego)
    cam = transform_points(invert_se3(_like(cam2ego, points_ego)), points_ego)
    depth = cam[..., 2]
    in_front = depth > eps
    safe = xp.where(in_front, depth, _like(eps, depth))
    pix = cam @ (
        _like(intrinsics, points_ego).swapaxes(-1, -2)
        if xp is np
        else _like(intrinsics, points_ego).transpose(-1, -2)
    )
    uv = pix[..., :2] / safe[..., None]
    return uv, depth, in_front


def pixels_to_unit(uv, width: int, height: int):
    """OpenCV pixel coordinates ``[..., 2]`` -> unit image coordinates (``[0, 1]`` edge to edge).

    The unit convention is ``grid_sample``'s with ``align_corners=False`` (pixel ``j``'s centre
    at ``(j + 0.5) / W``), so features of any stride are sampled where the pixel was.

    Examples:
        >>> import numpy as np
        >>> pixels_to_unit(np.array([[0.0, 0.0], [-0.5, 3.5]]), 4, 4).tolist()
        [[0.125, 0.125], [0.0, 1.0]]
    """
    return (uv + 0.5) / _like([float(width), float(height)], uv)


def backproject_pixels(uv, depth, intrinsics, cam2ego):
    """Inverse of :func:`project_points`: pixels ``[..., N, 2]`` at ``depth`` ``[..., N]`` -> ego points."""
    xp = _xp(uv)
    K = _like(intrinsics, uv)
    fx, fy, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]
    x = (uv[..., 0] - cx[..., None]) / fx[..., None] * depth
    y = (uv[..., 1] - cy[..., None]) / fy[..., None] * depth
    cam = _stack(xp, [x, y, depth], -1)
    return transform_points(_like(cam2ego, uv), cam)


def route_ahead(route_xy: np.ndarray, pose: np.ndarray, num_points: int = 30, spacing: float = 2.0):
    """The route ahead of an ego as the closed-loop env's ``obs.route`` gives it (numpy only).

    The ego's ``xy`` is projected onto the polyline ``route_xy`` ``[R, 2]`` (world frame; the
    nearest point of any segment), and the route is sampled ``spacing, 2 spacing, ...`` metres
    of arc length beyond it, continuing straight along the end segment past the route's end
    (as :meth:`bevad.world.path.RoutePath.sample` does). A route that passes the same place twice
    projects onto its nearest pass.

    Args:
        route_xy: ``[R, 2]`` world polyline, ``R >= 2``.
        pose: ``(x, y, heading)`` of the ego in the world.
        num_points: N_r.
        spacing: metres between points.

    Returns:
        ``[N_r, 2]`` float64 in the ego frame.

    Examples:
        >>> route = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
        >>> np.round(route_ahead(route, np.array([6.0, 1.0, 0.0]), 3, 2.0), 6).tolist()
        [[2.0, -1.0], [4.0, -1.0], [4.0, 1.0]]
    """
    pts = np.asarray(route_xy, dtype=np.float64).reshape(-1, 2)
    if len(pts) < 2:
        raise ValueError(f"route_ahead needs a route of at least 2 points, got {len(pts)}")
    seg = np.diff(pts, axis=0)
    length = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(length)])
    xy = np.asarray(pose[:2], dtype=np.float64)
    u = np.clip(((xy - pts[:-1]) * seg).sum(1) / np.maximum(length**2, 1e-12), 0.0, 1.0)
    nearest = pts[:-1] + u[:, None] * seg
    i = int(np.argmin(((nearest - xy) ** 2).sum(1)))
    s0 = cum[i] + u[i] * length[i]
    s = s0 + spacing * np.arange(1, num_points + 1)
    j = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(pts) - 2)
    w = (s - cum[j]) / np.maximum(cum[j + 1] - cum[j], 1e-12)
    world = pts[j] + w[:, None] * seg[j]
    heading = np.zeros((num_points, 1))
    return world_to_local_poses(np.concatenate([world, heading], 1), np.asarray(pose, float))[:, :2]
