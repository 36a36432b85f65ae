import math

import numpy as np
import pytest

from bevad.geometry import project_points
from bevad.world.rig import CameraMount, RigConfig, RigError, build_rig, pinhole


def test_default_rig_is_six_nuscenes_cameras():
    rig = build_rig()
    assert [c.name for c in rig] == [
        "CAM_FRONT",
        "CAM_FRONT_LEFT",
        "CAM_FRONT_RIGHT",
        "CAM_BACK",
        "CAM_BACK_LEFT",
        "CAM_BACK_RIGHT",
    ]
    assert all((c.height, c.width) == (128, 256) for c in rig)
    # the contract's and the perception config's default camera count is the rig's
    from tensordict_specs.specs import NUM_CAMERAS

    assert len(rig) == NUM_CAMERAS
    # optical axes (third column of cam2ego) point along each camera's yaw in the ego frame
    for cam, yaw in zip(rig, (0, 55, -55, 180, 110, -110), strict=False):
        axis = cam.cam2ego[:3, 2]
        np.testing.assert_allclose(
            axis, [math.cos(math.radians(yaw)), math.sin(math.radians(yaw)), 0], atol=1e-12
        )
        np.testing.assert_allclose(
            cam.cam2ego[:3, :3] @ cam.cam2ego[:3, :3].T, np.eye(3), atol=1e-12
        )


def test_intrinsics_from_fov_hand_computed():
    K = pinhole(200, 100, 90.0)
    # OpenCV pixel centres: the principal point of a 200 x 100 image is (99.5, 49.5)
    np.testing.assert_allclose(K, [[100.0, 0, 99.5], [0, 100.0, 49.5], [0, 0, 1]], atol=1e-12)
    rig = build_rig(RigConfig(width=640, height=360))
    assert rig[3].intrinsics[0, 0] == pytest.approx(320 / math.tan(math.radians(55)))


def test_a_point_on_the_image_edge_is_at_half_fov():
    cam = build_rig()[0]
    p = np.array([[1.7 + 10.0, -10.0 * math.tan(math.radians(35)), 1.51]])  # 35 deg right
    uv, _, ok = project_points(p, cam.intrinsics, cam.cam2ego)
    # the image's right edge is u = W - 0.5 (pixel centres at integers); the horizon v = H/2 - 0.5
    assert ok[0] and uv[0, 0] == pytest.approx(255.5) and uv[0, 1] == pytest.approx(63.5)


def test_bad_rig_settings_are_named():
    with pytest.raises(RigError, match="width"):
        RigConfig(width=0)
    with pytest.raises(RigError, match="duplicate"):
        RigConfig(mounts=(CameraMount("A", 0, 0, 1, 0), CameraMount("A", 0, 0, 1, 90)))
    with pytest.raises(RigError, match="hfov_deg"):
        RigConfig(mounts=(CameraMount("A", 0, 0, 1, 0, hfov_deg=200),))
    with pytest.raises(RigError, match="height z"):
        RigConfig(mounts=(CameraMount("A", 0, 0, 0, 0),))
