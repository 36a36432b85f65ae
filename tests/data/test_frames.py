import numpy as np
import pytest

from bevad.data.frames import (
    ConversionError,
    ConvertConfig,
    episode_to_tensordict,
    resize_images,
    scale_intrinsics,
)
from bevad.geometry import project_points
from tensordict_specs import frame_spec, validate
from tensordict_specs import keys as K
from tests.data import factory


def test_rows_validate_and_carry_bookkeeping():
    cfg = ConvertConfig(image_height=8, image_width=16)
    info, frames = factory.episode(25)
    td = episode_to_tensordict(info, frames, cfg, episode=3)
    validate(td, frame_spec(cfg.contract(2)))
    assert td.batch_size == (25,)
    assert td[K.IS_INIT][:, 0].tolist() == [True] + [False] * 24
    assert td[K.EPISODE].unique().tolist() == [3]
    assert td[K.FRAME].tolist() == list(range(25))
    assert td[K.OBS_IMAGES].shape == (25, 2, 3, 8, 16)
    # ego2world is the logged pose
    pose = frames[5].ego.pose
    np.testing.assert_allclose(td[K.OBS_EGO2WORLD][5, :2, 3].numpy(), pose[:2], atol=1e-5)
    m = td[K.OBS_EGO2WORLD][5].numpy()
    np.testing.assert_allclose(np.arctan2(m[1, 0], m[0, 0]), pose[2], atol=1e-6)
    assert td[K.OBS_COMMAND][0].nonzero().item() == 3


def test_resized_intrinsics_project_to_the_same_relative_pixel():
    cams = factory.cameras(1, height=40, width=80)
    info, frames = factory.episode(3, cams=cams)
    cfg = ConvertConfig(image_height=10, image_width=20)
    td = episode_to_tensordict(info, frames, cfg)
    point = np.array([[12.0, 1.0, 0.5]])
    uv_src, _, _ = project_points(point, cams[0].intrinsics, cams[0].cam2ego)
    uv_dst, _, _ = project_points(
        point, td[K.OBS_INTRINSICS][0, 0].double().numpy(), cams[0].cam2ego
    )
    # OpenCV pixel centres: the image edges (u = -0.5, W - 0.5) scale, so u + 0.5 scales
    np.testing.assert_allclose(uv_dst + 0.5, (uv_src + 0.5) * 0.25, atol=1e-4)


def test_scale_intrinsics_is_exact_opencv_convention():
    K_ = np.array([[100.0, 0.0, 64.0], [0.0, 90.0, 32.0], [0.0, 0.0, 1.0]])
    # cx' = (64 + 0.5) * 0.5 - 0.5, cy' = (32 + 0.5) * 2 - 0.5
    np.testing.assert_allclose(
        scale_intrinsics(K_, 0.5, 2.0), [[50, 0, 31.75], [0, 180, 64.5], [0, 0, 1]]
    )


def test_scale_intrinsics_matches_cv2_resize():
    """A one-pixel dot at (u, v) = (9, 5) of a 20 x 12 image lands at the scaled centre."""
    import cv2

    img = np.zeros((12, 20), np.float32)
    img[5, 9] = 1.0
    K_ = np.array([[10.0, 0.0, 9.0], [0.0, 10.0, 5.0], [0.0, 0.0, 1.0]])  # principal point on it
    big = cv2.resize(img, (80, 48), interpolation=cv2.INTER_LINEAR)
    rows, cols = np.mgrid[0:48, 0:80]
    centre = ((cols * big).sum() / big.sum(), (rows * big).sum() / big.sum())
    K4 = scale_intrinsics(K_, 4.0, 4.0)
    np.testing.assert_allclose(centre, (K4[0, 2], K4[1, 2]), atol=1e-6)


def test_resize_area_averages_blocks():
    img = np.zeros((1, 4, 4, 3), np.uint8)
    img[0, :2, :2] = 200
    out = resize_images(img, 2, 2)
    assert out.shape == (1, 3, 2, 2)
    assert out[0, :, 0, 0].tolist() == [200, 200, 200] and out[0, :, 1, 1].tolist() == [0, 0, 0]


def test_bad_inputs_name_the_problem():
    info, frames = factory.episode(3)
    frames[1].images = None
    with pytest.raises(ConversionError, match="frame 1 has no images"):
        episode_to_tensordict(info, frames)
    info, frames = factory.episode(3)
    frames[2].command = 9
    with pytest.raises(ConversionError, match="frame 2: command index 9"):
        episode_to_tensordict(info, frames)
    with pytest.raises(ConversionError, match="no frames"):
        episode_to_tensordict(info, [])
    with pytest.raises(ValueError, match="image_height"):
        ConvertConfig(image_height=0)
    with pytest.raises(ValueError, match=r"ConvertConfig.images \(--images\) must be one of"):
        ConvertConfig(images="jpeg")


def test_mcap_image_mode_rows_have_no_images_but_scaled_intrinsics():
    cams = factory.cameras(2, height=40, width=80)
    info, frames = factory.episode(4, cams=cams)
    for fr in frames:
        fr.images = None  # read without decoding
    td = episode_to_tensordict(
        info, frames, ConvertConfig(image_height=10, image_width=20, images="mcap")
    )
    assert td.get(K.OBS_IMAGES, None) is None
    np.testing.assert_allclose(
        td[K.OBS_INTRINSICS][0, 0].numpy(), scale_intrinsics(cams[0].intrinsics, 0.25, 0.25)
    )
