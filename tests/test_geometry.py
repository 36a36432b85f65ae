import math

import numpy as np
import pytest
import torch

from bevad import geometry as G


def test_forward_camera_principal_point():
    K = np.array([[200.0, 0.0, 128.0], [0.0, 200.0, 64.0], [0.0, 0.0, 1.0]])
    cam2ego = G.camera_to_ego(1.5, 0.0, 1.6)
    uv, depth, ok = G.project_points(np.array([[11.5, 0.0, 1.6]]), K, cam2ego)
    np.testing.assert_allclose(uv, [[128.0, 64.0]], atol=1e-9)
    np.testing.assert_allclose(depth, [10.0])
    assert ok.all()


def test_hand_computed_offsets_left_and_up():
    K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])
    cam2ego = G.camera_to_ego(0.0, 0.0, 0.0)
    # 10 m ahead, 1 m left, 2 m up: u = 50 - 100 * 1/10, v = 40 - 100 * 2/10
    uv, _, _ = G.project_points(np.array([[10.0, 1.0, 2.0]]), K, cam2ego)
    np.testing.assert_allclose(uv, [[40.0, 20.0]])


def test_point_behind_camera_flagged():
    K = np.eye(3)
    _, depth, ok = G.project_points(np.array([[-5.0, 0.0, 0.0]]), K, G.camera_to_ego(0, 0, 0))
    assert depth[0] == pytest.approx(-5.0) and not ok[0]


def test_rear_camera_sees_behind():
    K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])
    back = G.camera_to_ego(-1.0, 0.0, 1.6, yaw=math.pi)
    uv, depth, ok = G.project_points(np.array([[-11.0, 0.0, 1.6]]), K, back)
    np.testing.assert_allclose(uv, [[50.0, 40.0]], atol=1e-9)
    assert depth[0] == pytest.approx(10.0) and ok[0]


def test_positive_pitch_looks_down():
    K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])
    cam = G.camera_to_ego(0.0, 0.0, 1.0, pitch=math.atan2(1.0, 10.0))
    uv, _, _ = G.project_points(np.array([[10.0, 0.0, 0.0]]), K, cam)
    np.testing.assert_allclose(uv, [[50.0, 40.0]], atol=1e-9)


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_backprojection_inverts_projection(kind):
    rng = np.random.default_rng(0)
    pts = np.stack([rng.uniform(5, 30, 20), rng.uniform(-5, 5, 20), rng.uniform(0, 3, 20)], -1)
    K = np.array([[150.0, 0.0, 100.0], [0.0, 150.0, 50.0], [0.0, 0.0, 1.0]])
    cam = G.camera_to_ego(1.2, 0.3, 1.6, yaw=0.2, pitch=0.05, roll=0.01)
    if kind == "torch":
        pts, K, cam = (torch.as_tensor(a, dtype=torch.float64) for a in (pts, K, cam))
    uv, depth, _ = G.project_points(pts, K, cam)
    back = G.backproject_pixels(uv, depth, K, cam)
    np.testing.assert_allclose(np.asarray(back), np.asarray(pts), atol=1e-9)


def test_ego_world_ego_is_identity():
    rng = np.random.default_rng(1)
    origin = np.array([12.0, -4.0, 2.5])
    poses = np.stack(
        [rng.uniform(-50, 50, 10), rng.uniform(-50, 50, 10), rng.uniform(-3, 3, 10)], -1
    )
    local = G.world_to_local_poses(poses, origin)
    world = G.local_to_world_poses(local, origin)
    np.testing.assert_allclose(world[:, :2], poses[:, :2], atol=1e-9)
    np.testing.assert_allclose(G.wrap_angle(world[:, 2] - poses[:, 2]), 0.0, atol=1e-9)


def test_se3_inverse_and_points():
    T = G.se2_to_se3(np.array([3.0, 4.0, math.pi / 2]), z=1.0)
    pts = np.array([[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(G.transform_points(T, pts), [[3.0, 5.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(T @ G.invert_se3(T), np.eye(4), atol=1e-12)
    T2 = G.se2_matrix(np.array([3.0, 4.0, math.pi / 2]))
    np.testing.assert_allclose(G.transform_points(T2, pts[:, :2]), [[3.0, 5.0]], atol=1e-12)


def test_rear_axle_center_offset():
    pose = np.array([0.0, 0.0, math.pi / 2])
    center = G.rear_axle_to_center(pose)
    np.testing.assert_allclose(center, [0.0, 1.461, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(G.center_to_rear_axle(center), pose, atol=1e-12)


def test_wrap_angle_range():
    angles = np.array([-4 * math.pi, -math.pi, 0.0, math.pi, 3.5 * math.pi])
    wrapped = G.wrap_angle(angles)
    assert ((wrapped >= -math.pi) & (wrapped < math.pi)).all()
    np.testing.assert_allclose(np.cos(wrapped), np.cos(angles), atol=1e-12)
    t = G.wrap_angle(torch.tensor([3 * math.pi]))
    assert t.item() == pytest.approx(-math.pi)


def test_torch_batched_projection():
    K = torch.tensor([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]]).expand(2, 3, 3, 3)
    cams = torch.as_tensor(G.camera_to_ego(0, 0, 0), dtype=torch.float32).expand(2, 3, 4, 4)
    pts = torch.tensor([[10.0, 0.0, 0.0]]).expand(2, 3, 1, 3)
    uv, depth, ok = G.project_points(pts, K, cams)
    assert uv.shape == (2, 3, 1, 2) and depth.shape == (2, 3, 1) and ok.all()
    torch.testing.assert_close(uv[..., 0], torch.full((2, 3, 1), 50.0))
