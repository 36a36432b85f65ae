"""The six-camera surround rig (nuScenes / UniAD layout) as :class:`~bevad.logs.records.CameraSpec`.

Cameras, in rig order: front, front-left, front-right, back, back-left, back-right. Mount positions
and yaws follow the nuScenes rig (ego frame: origin at the rear axle, x forward, y left, z up);
the field of view is 70 degrees for every camera except the back one (110 degrees), as in
nuScenes. Pinhole intrinsics come from the horizontal field of view with square pixels and the
principal point at the image centre, in the OpenCV pixel convention (as ROS and Foxglove): the
centre of pixel ``(row i, col j)`` is ``(u, v) = (j, i)``, the image spans ``u in [-0.5, W - 0.5]``,
so ``cx = W / 2 - 0.5`` (log schema 1 used pixel corners, ``cx = W / 2``). The default 128 x 256 (H x W) matches the contract's default image size and
keeps CPU training cheap; any resolution works.

Examples:
    >>> rig = build_rig(RigConfig(width=256, height=128))
    >>> [c.name for c in rig]
    ['CAM_FRONT', 'CAM_FRONT_LEFT', 'CAM_FRONT_RIGHT', 'CAM_BACK', 'CAM_BACK_LEFT', 'CAM_BACK_RIGHT']
    >>> round(float(rig[0].intrinsics[0, 0]), 2), float(rig[0].intrinsics[0, 2])
    (182.8, 127.5)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from bevad.geometry import camera_to_ego
from bevad.logs.records import CameraSpec

__all__ = ["CameraMount", "RigConfig", "RigError", "build_rig", "default_mounts", "pinhole"]


class RigError(ValueError):
    """A camera rig setting is out of range (names the field and the bad value)."""


@dataclass(frozen=True)
class CameraMount:
    """Where one camera sits on the ego and how wide it sees.

    Args:
        name: channel/frame name, e.g. ``CAM_FRONT``.
        x: mount position ahead of the rear axle, m.
        y: mount position to the left, m.
        z: mount height above the ground, m.
        yaw_deg: heading of the optical axis, degrees, positive = left.
        pitch_deg: tilt, degrees, positive = down.
        roll_deg: spin about the optical axis, degrees.
        hfov_deg: horizontal field of view, degrees.
    """

    name: str
    x: float
    y: float
    z: float
    yaw_deg: float
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    hfov_deg: float = 70.0


def default_mounts() -> tuple[CameraMount, ...]:
    """The nuScenes-like six-camera layout (positions rounded from the nuScenes calibration)."""
    return (
        CameraMount("CAM_FRONT", 1.70, 0.00, 1.51, 0.0),
        CameraMount("CAM_FRONT_LEFT", 1.52, 0.49, 1.51, 55.0),
        CameraMount("CAM_FRONT_RIGHT", 1.52, -0.49, 1.51, -55.0),
        CameraMount("CAM_BACK", 0.03, 0.00, 1.55, 180.0, hfov_deg=110.0),
        CameraMount("CAM_BACK_LEFT", 1.04, 0.48, 1.49, 110.0),
        CameraMount("CAM_BACK_RIGHT", 1.04, -0.48, 1.49, -110.0),
    )


@dataclass
class RigConfig:
    """Image size and camera mounts of the rig.

    Args:
        width: image width W in pixels (every camera).
        height: image height H in pixels.
        mounts: the cameras, in rig order.
    """

    width: int = 256
    height: int = 128
    mounts: tuple[CameraMount, ...] = field(default_factory=default_mounts)

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 8:
                raise RigError(f"RigConfig.{name} must be an int >= 8 pixels, got {value!r}")
        if not self.mounts:
            raise RigError("RigConfig.mounts is empty: give at least one CameraMount")
        names = [m.name for m in self.mounts]
        if len(set(names)) != len(names):
            raise RigError(f"RigConfig.mounts has duplicate camera names: {names}")
        for m in self.mounts:
            if not 1.0 <= m.hfov_deg <= 170.0:
                raise RigError(
                    f"camera {m.name}: hfov_deg must be in [1, 170] for a pinhole, got {m.hfov_deg}"
                )
            if m.z <= 0:
                raise RigError(f"camera {m.name}: mount height z must be > 0 m, got {m.z}")


def pinhole(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """``[3, 3]`` intrinsics, square pixels, principal point at the image centre (OpenCV pixels)."""
    fx = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    cx, cy = width / 2.0 - 0.5, height / 2.0 - 0.5  # pixel centres at integers
    return np.array([[fx, 0.0, cx], [0.0, fx, cy], [0.0, 0.0, 1.0]])


def build_rig(config: RigConfig | None = None) -> list[CameraSpec]:
    """Camera specs (intrinsics ``[3, 3]``, ``cam2ego`` ``[4, 4]``) of the rig, in rig order."""
    config = config or RigConfig()
    specs = []
    for m in config.mounts:
        cam2ego = camera_to_ego(
            m.x,
            m.y,
            m.z,
            yaw=math.radians(m.yaw_deg),
            pitch=math.radians(m.pitch_deg),
            roll=math.radians(m.roll_deg),
        )
        specs.append(
            CameraSpec(
                name=m.name,
                width=int(config.width),
                height=int(config.height),
                intrinsics=pinhole(config.width, config.height, m.hfov_deg),
                cam2ego=np.asarray(cam2ego, dtype=np.float64),
            )
        )
    return specs
