import numpy as np
import pytest
import torch

from bevad.geometry import se2_to_se3
from bevad.logs.reader import (
    LogCorruptError,
    LogError,
    LogReader,
    LogTruncatedError,
    frame_to_tensordict,
)
from bevad.logs.testing import synthetic_episode
from bevad.logs.writer import write_episode
from tensordict_specs import ContractConfig, observation_spec
from tensordict_specs import keys as K
from tensordict_specs.validate import check

N = 12


@pytest.fixture(scope="module")
def episode():
    return synthetic_episode(num_frames=N, width=64, height=32)


@pytest.fixture(scope="module")
def log_path(episode, tmp_path_factory):
    info, frames = episode
    # small chunks so a cut file still holds whole chunks to recover
    return write_episode(
        tmp_path_factory.mktemp("logs") / "ep.mcap", info, frames, {}, chunk_size=20_000
    )


def test_truncated_log_names_the_file_and_recovers(log_path, tmp_path, episode):
    _, frames = episode
    data = log_path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(LogTruncatedError, match=r"cut\.mcap is truncated.*recover=True"):
        LogReader(cut)
    reader = LogReader(cut, recover=True)
    assert not reader.complete and reader.info.outcome == {} and reader.num_frames is None
    got = list(reader.frames())
    assert 0 < len(got) < N
    for a, b in zip(got, frames, strict=False):
        assert a.timestamp_ns == b.timestamp_ns
        np.testing.assert_array_equal(a.ego.pose, b.ego.pose)


def test_garbage_file_is_named(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(LogCorruptError, match=r"junk\.mcap is not an MCAP file"):
        LogReader(junk)
    with pytest.raises(LogCorruptError, match="not an MCAP file"):
        LogReader(junk, recover=True)
    with pytest.raises(LogError, match="not found"):
        LogReader(tmp_path / "missing.mcap")


def test_corrupt_chunk_fails_strict_and_recovers_the_frames_before(log_path, tmp_path):
    data = bytearray(log_path.read_bytes())
    pos = int(len(data) * 0.5)
    data[pos : pos + 64] = bytes(64)  # zero a stretch inside a chunk: its CRC no longer matches
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(LogError, match=r"bad\.mcap"):
        list(LogReader(bad).frames())
    got = list(LogReader(bad, recover=True).frames())
    assert 0 < len(got) < N
    assert [f.index for f in got] == list(range(len(got)))


def test_frame_to_tensordict_matches_the_contract(log_path, episode):
    info, frames = episode
    reader = LogReader(log_path)
    frame = next(reader.frames())
    td = frame_to_tensordict(frame, reader.cameras)
    spec = observation_spec(ContractConfig(num_cameras=6, image_height=32, image_width=64))
    assert check(td, spec) == []
    assert td[K.OBS_IMAGES].dtype == torch.uint8
    np.testing.assert_array_equal(td[K.OBS_IMAGES].permute(0, 2, 3, 1).numpy(), frame.images)
    np.testing.assert_allclose(
        td[K.OBS_CAM2EGO].numpy(), np.stack([c.cam2ego for c in info.cameras]), atol=1e-6
    )
    np.testing.assert_allclose(
        td[K.OBS_EGO2WORLD].numpy(), se2_to_se3(frames[0].ego.pose), atol=1e-6
    )
    assert td[K.OBS_COMMAND].tolist() == [False, False, False, True, False, False]
    assert td[K.OBS_NAVSIM_COMMAND].tolist() == [False, True, False, False]
    assert td[K.OBS_EGO_SPEED].item() == pytest.approx(frames[0].ego.speed)
    assert bool(td[K.IS_INIT]) and int(td[K.TIMESTAMP]) == frames[0].timestamp_ns
    frame.images = None
    with pytest.raises(LogError, match="no images"):
        frame_to_tensordict(frame, reader.cameras)


def test_logged_calibration_projects_onto_the_logged_image(log_path, episode):
    """A box corner projected with the calibration read from the log lands on the drawn box."""
    from bevad.geometry import invert_se3, project_points, transform_points

    reader = LogReader(log_path)
    frame = next(reader.frames())
    no_objects = synthetic_episode(num_frames=1, width=64, height=32)[1][0]
    car = frame.objects[0]  # 23 m ahead of the ego, same lane: front camera
    world2ego = invert_se3(se2_to_se3(frame.ego.pose))
    centre = transform_points(world2ego, car.center[None])
    cam = reader.cameras[0]
    uv, _, ok = project_points(centre, cam.intrinsics, cam.cam2ego)
    u, v = (int(x) for x in uv[0])
    assert ok[0] and 0 <= u < 64 and 0 <= v < 32
    drawn = frame.images[0, v, u].astype(int)
    # without the car the same pixel shows the road: the car is drawn where the calibration says
    from bevad.logs.testing import synthetic_scene
    from bevad.world.render import Renderer

    road = Renderer(reader.cameras, synthetic_scene()).render(
        frame.ego.pose, [], no_objects.traffic_lights
    )
    assert np.abs(drawn - road[0, v, u]).sum() > 30
