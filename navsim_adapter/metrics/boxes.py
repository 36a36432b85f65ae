"""Oriented boxes as arrays: ego corners and exact rectangle overlap tests (separating axes).

Every scoring polygon of NAVSIM's v1 observation is an oriented box, and so is the ego, so the
shapely ``STRtree.query(..., predicate="intersects")`` calls of the official scorer become one
broadcast numpy test: two convex shapes intersect (touching included, as in shapely) iff no
separating axis exists among their edge normals.

Examples:
    >>> import numpy as np
    >>> c = ego_corners(np.array([[0.0, 0.0, 0.0]]))  # rear axle at the origin
    >>> np.round(c[0, :, 0], 3).tolist()  # FL, RL, RR, FR, centre x
    [4.049, -1.127, -1.127, 4.049, 1.461]
    >>> bool(boxes_intersect(np.zeros(2), 0.0, 2.0, 1.0, np.array([3.9, 0.0]), 0.0, 2.0, 1.0))
    True
"""

from __future__ import annotations

import numpy as np

from navsim_adapter.simulation import PACIFICA, VehicleParameters

__all__ = ["BBox", "boxes_intersect", "ego_corners"]


class BBox:
    """Corner order of NAVSIM's ``BBCoordsIndex``."""

    FRONT_LEFT, REAR_LEFT, REAR_RIGHT, FRONT_RIGHT, CENTER = range(5)


def ego_corners(poses: np.ndarray, vehicle: VehicleParameters = PACIFICA) -> np.ndarray:
    """``[..., 3]`` rear-axle poses -> ``[..., 5, 2]`` corners FL, RL, RR, FR and the centre."""
    h = poses[..., 2]
    fwd = np.stack([np.cos(h), np.sin(h)], -1)
    left = np.stack([-np.sin(h), np.cos(h)], -1)
    center = poses[..., :2] + vehicle.rear_axle_to_center * fwd
    hl, hw = vehicle.length / 2.0, vehicle.width / 2.0
    return np.stack(
        [
            center + hl * fwd + hw * left,
            center - hl * fwd + hw * left,
            center - hl * fwd - hw * left,
            center + hl * fwd - hw * left,
            center,
        ],
        axis=-2,
    )


def boxes_intersect(c1, h1, hl1, hw1, c2, h2, hl2, hw2) -> np.ndarray:
    """Whether oriented boxes overlap or touch; all arguments broadcast.

    Args:
        c1: ``[..., 2]`` centres of the first boxes.
        h1: headings of the first boxes, or their ``(cos, sin)``.
        hl1: half lengths of the first boxes (0 makes a segment across the width).
        hw1: half widths of the first boxes.
        c2: ``[..., 2]`` centres of the second boxes.
        h2: headings of the second boxes, or their ``(cos, sin)`` (computed once per track
            and step by the caller, rather than once per broadcast pair).
        hl2: half lengths of the second boxes.
        hw2: half widths of the second boxes.

    Returns:
        bool array of the broadcast shape.
    """
    d = np.asarray(c2) - np.asarray(c1)
    dx, dy = d[..., 0], d[..., 1]
    cos1, sin1 = h1 if isinstance(h1, tuple) else (np.cos(h1), np.sin(h1))
    cos2, sin2 = h2 if isinstance(h2, tuple) else (np.cos(h2), np.sin(h2))
    # |cos| of the angles between the four axes.
    cc = np.abs(cos1 * cos2 + sin1 * sin2)  # u1.u2 = v1.v2
    cs = np.abs(cos1 * sin2 - sin1 * cos2)  # |u1.v2| = |v1.u2|
    eps = 1e-9  # shapely's touching counts as intersecting; absorb round-off in the sums
    sep = np.abs(dx * cos1 + dy * sin1) > hl1 + hl2 * cc + hw2 * cs + eps
    sep |= np.abs(-dx * sin1 + dy * cos1) > hw1 + hl2 * cs + hw2 * cc + eps
    sep |= np.abs(dx * cos2 + dy * sin2) > hl2 + hl1 * cc + hw1 * cs + eps
    sep |= np.abs(-dx * sin2 + dy * cos2) > hw2 + hl1 * cs + hw1 * cc + eps
    return ~sep
