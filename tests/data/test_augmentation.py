import math

import numpy as np
import pytest
import torch

from bevad.data.augmentation import (
    AugmentationConfig,
    BEVAugmentation,
    add_speed_noise,
    apply_bev_transform,
    bev_from_ego,
)
from bevad.data.frames import ConvertConfig, episode_to_tensordict
from bevad.geometry import invert_se3, project_points
from tensordict_specs import frame_spec, validate
from tensordict_specs import keys as K
from tests.data import factory

GEOMETRY_KEYS = (
    K.OBS_CAM2EGO,
    K.OBS_EGO2WORLD,
    K.TARGET_TRAJECTORY,
    K.TARGET_NAVSIM_TRAJECTORY,
    K.TARGET_PATH,
    K.TARGET_BOXES,
    K.TARGET_BOX_VELOCITY,
)


def _rows(n=20):
    cams = factory.cameras(3, 16, 32)
    poses = factory.circle(n + 40, radius=25.0)
    objects = [
        [factory.car(1, 15.0 + 0.3 * i, 4.0, yaw=0.4, vx=2.0, vy=1.0), factory.car(2, -8.0, -3.0)]
        for i in range(n + 40)
    ]
    info = factory.info(cams)
    frames = factory.frames_from_poses(poses, np.full(n + 40, 5.0), cams, objects=objects)
    cfg = ConvertConfig(image_height=16, image_width=32)
    return episode_to_tensordict(info, frames, cfg)[:n].reshape(2, n // 2), cfg


def _corners(box):
    """8 corners [8, 3] of one (x, y, z, l, w, h, yaw) box."""
    x, y, z, length, w, h, yaw = box.tolist()
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for dx in (-length / 2, length / 2):
        for dy in (-w / 2, w / 2):
            for dz in (-h / 2, h / 2):
                out.append([x + c * dx - s * dy, y + s * dx + c * dy, z + dz])
    return np.array(out)


def test_apply_then_invert_is_identity():
    td, _ = _rows()
    T = bev_from_ego(
        torch.tensor([0.3, -0.35], dtype=torch.float64),
        torch.tensor([0.7, -0.2], dtype=torch.float64),
    )
    T = T[:, None].expand(2, 10, 4, 4)
    aug = apply_bev_transform(td, T)
    back = apply_bev_transform(aug, invert_se3(T))
    for key in GEOMETRY_KEYS:
        assert not torch.allclose(aug[key], td[key], atol=1e-3), key
        torch.testing.assert_close(back[key], td[key], atol=1e-4, rtol=0)
    torch.testing.assert_close(
        back[K.AUG_BEV_FROM_EGO], torch.eye(4).expand(2, 10, 4, 4), atol=1e-6, rtol=0
    )
    assert torch.equal(back[K.OBS_IMAGES], td[K.OBS_IMAGES])  # images untouched


def test_box_corner_lands_on_the_same_pixel():
    td, _ = _rows()
    aug = BEVAugmentation(seed=0)(td)
    seen = 0
    for b, t in ((0, 0), (1, 4)):
        box = td[K.TARGET_BOXES][b, t, 0]
        box_aug = aug[K.TARGET_BOXES][b, t, 0]
        for cam in range(3):
            K_ = td[K.OBS_INTRINSICS][b, t, cam].double().numpy()
            uv, _, ok = project_points(
                _corners(box), K_, td[K.OBS_CAM2EGO][b, t, cam].double().numpy()
            )
            uv2, _, ok2 = project_points(
                _corners(box_aug), K_, aug[K.OBS_CAM2EGO][b, t, cam].double().numpy()
            )
            assert (ok == ok2).all()
            np.testing.assert_allclose(uv2[ok], uv[ok], atol=2e-3)  # float32 storage
            seen += int(ok.sum())
    assert seen >= 8  # corners really were in front of some camera


def test_world_alignment_and_targets_in_augmented_frame():
    td, _ = _rows()
    aug = BEVAugmentation(seed=5)(td)
    # A box centre maps to the same world point through ego2world and the augmented bev2world.
    p = torch.cat([td[K.TARGET_BOXES][0, 3, 0, :3].double(), torch.ones(1, dtype=torch.float64)])
    q = torch.cat([aug[K.TARGET_BOXES][0, 3, 0, :3].double(), torch.ones(1, dtype=torch.float64)])
    torch.testing.assert_close(
        aug[K.OBS_EGO2WORLD][0, 3].double() @ q,
        td[K.OBS_EGO2WORLD][0, 3].double() @ p,
        atol=1e-3,
        rtol=0,
    )
    # Headings shift by the augmentation yaw; path distances from the origin shift consistently.
    T = aug[K.AUG_BEV_FROM_EGO][0, 3].double()
    yaw = math.atan2(T[1, 0], T[0, 0])
    dh = (aug[K.TARGET_TRAJECTORY][0, 3, :, 2] - td[K.TARGET_TRAJECTORY][0, 3, :, 2]).double()
    torch.testing.assert_close(
        torch.remainder(dh - yaw + math.pi, 2 * math.pi) - math.pi,
        torch.zeros(15, dtype=torch.float64),
        atol=1e-5,
        rtol=0,
    )
    steps = aug[K.TARGET_PATH][0, 3].diff(dim=0).norm(dim=-1)
    torch.testing.assert_close(
        steps, td[K.TARGET_PATH][0, 3].diff(dim=0).norm(dim=-1), atol=1e-4, rtol=0
    )


def test_constant_within_snippet_within_range_and_valid():
    td, cfg = _rows()
    aug = BEVAugmentation(AugmentationConfig(max_yaw_deg=10.0, max_lateral_m=0.5), seed=1)
    out = aug(td)
    validate(out, frame_spec(cfg.contract(3)))
    T = out[K.AUG_BEV_FROM_EGO]
    assert torch.equal(T, T[:, :1].expand_as(T))
    assert not torch.allclose(T[0, 0], T[1, 0])
    yaws, lats = [], []
    for _ in range(200):
        T0 = aug.sample_transform(torch.Size([1, 1]))[0, 0]
        inv = invert_se3(T0)
        yaws.append(math.atan2(inv[1, 0], inv[0, 0]))
        lats.append(float(inv[1, 3]))
        assert abs(float(inv[0, 3])) < 1e-9
    assert max(map(abs, yaws)) <= math.radians(10.0) and max(yaws) > math.radians(8.0)
    assert max(map(abs, lats)) <= 0.5 and min(lats) < -0.4


def test_speed_noise_bounded_and_clipped_and_off_in_eval():
    td, _ = _rows()
    aug = BEVAugmentation(seed=2)
    out = aug(td)
    d = out[K.OBS_EGO_SPEED] - td[K.OBS_EGO_SPEED]
    assert d.abs().max() <= 0.2 + 1e-6 and d.abs().max() > 0.05
    torch.testing.assert_close(out[K.OBS_EGO_VELOCITY][..., 0:1], out[K.OBS_EGO_SPEED])
    torch.testing.assert_close(out[K.TARGET_SPEED], td[K.TARGET_SPEED])  # targets noise-free
    slow = td.clone()
    slow[K.OBS_EGO_SPEED] = torch.full_like(slow[K.OBS_EGO_SPEED], 0.05)
    clipped = add_speed_noise(slow, torch.full_like(slow[K.OBS_EGO_SPEED], -0.2))
    assert (clipped[K.OBS_EGO_SPEED] == 0).all()
    aug.set_enabled(False)
    assert aug(td) is td


def test_generator_state_round_trip_and_bad_config():
    td, _ = _rows()
    a = BEVAugmentation(seed=3)
    state = a.state_dict()
    first = a(td)[K.AUG_BEV_FROM_EGO]
    b = BEVAugmentation(seed=0)
    b.load_state_dict(state)
    assert torch.equal(b(td)[K.AUG_BEV_FROM_EGO], first)
    with pytest.raises(ValueError, match="AugmentationConfig.max_yaw_deg"):
        AugmentationConfig(max_yaw_deg=-1.0)
