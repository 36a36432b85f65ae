import numpy as np
import pytest
import torch
from mcap.reader import make_reader

from bevad.geometry import se2_to_se3
from bevad.logs.reader import (
    LogCorruptError,
    LogError,
    LogReader,
    LogTruncatedError,
    frame_to_tensordict,
)
from bevad.logs.writer import write_episode
from bevad.world.testing import synthetic_episode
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
    # two frames per chunk: six frame chunks after the static one, so damage costs two frames
    return write_episode(
        tmp_path_factory.mktemp("logs") / "ep.mcap", info, frames, {}, frames_per_chunk=2
    )


def _chunks(path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary().chunk_indexes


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
    assert 0 < len(got) < N and reader.lost_frames == []  # a cut loses the tail: unknown count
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


def _flip(path, out, offset):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x5A
    out.write_bytes(bytes(data))
    return out


def test_damaged_chunk_costs_only_its_frames(log_path, tmp_path):
    """A flipped byte inside frame chunk 2 of 6: strict refuses, recovery reads the others."""
    c = _chunks(log_path)[2]
    bad = _flip(log_path, tmp_path / "bad.mcap", c.chunk_start_offset + c.chunk_length // 2)
    with pytest.raises(
        LogCorruptError, match=r"bad\.mcap: damaged at byte .*frames lost: 2 \(2-3\)"
    ):
        LogReader(bad)
    reader = LogReader(bad, recover=True)
    assert [f.index for f in reader.frames()] == [0, 1, *range(4, N)]
    assert reader.lost_frames == [2, 3] and not reader.complete and reader.num_frames == N


def test_damaged_first_chunks_keep_the_rest_through_the_summary(log_path, tmp_path):
    """Chunk 1 holds the channels and the static scene, chunk 2 frames 0-1."""
    c = _chunks(log_path)[1]
    bad = _flip(log_path, tmp_path / "first.mcap", c.chunk_start_offset + c.chunk_length - 20)
    reader = LogReader(bad, recover=True)
    assert [f.index for f in reader.frames()] == list(range(2, N))
    assert reader.lost_frames == [0, 1] and not reader.complete
    c = _chunks(log_path)[0]
    bad = _flip(log_path, tmp_path / "static.mcap", c.chunk_start_offset + c.chunk_length // 2)
    reader = LogReader(bad, recover=True)  # the channels come from the summary
    assert [f.index for f in reader.frames()] == list(range(N))
    assert reader.lost_frames == [] and not reader.complete and reader.damage


def test_scan_finds_the_chunks_after_damage_without_a_summary(log_path, tmp_path):
    """Damaged chunk length (framing broken) and no summary: resume at the next valid chunk."""
    chunks = _chunks(log_path)
    data = bytearray(log_path.read_bytes())
    at = chunks[2].chunk_start_offset  # frames 2-3
    data[at + 1 : at + 9] = (10**9).to_bytes(8, "little")  # the record length: nonsense
    cut = bytes(data[: chunks[5].chunk_start_offset + 10])  # cut inside frames 8-9: no summary
    path = tmp_path / "scan.mcap"
    path.write_bytes(cut)
    reader = LogReader(path, recover=True)
    assert [f.index for f in reader.frames()] == [0, 1, 4, 5, 6, 7]
    assert reader.lost_frames == [2, 3] and reader.num_frames is None


def test_flipped_calibration_metadata_is_refused_or_overridden(log_path, episode, tmp_path):
    """The episode metadata has no CRC of its own: its calibration must match the messages'."""
    info, _ = episode
    fx = repr(float(info.cameras[0].intrinsics[0, 0])).encode()
    data = bytearray(log_path.read_bytes())
    at = data.find(fx)  # the first copy is the metadata's JSON text (camera_info is binary)
    assert at > 0
    data[at] = ord("9") if data[at] != ord("9") else ord("8")
    bad = tmp_path / "fx.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(
        LogCorruptError, match=r"fx\.mcap: camera CAM_FRONT: the episode metadata disagrees"
    ):
        LogReader(bad)
    reader = LogReader(bad, recover=True)
    assert reader.cameras[0].intrinsics[0, 0] == info.cameras[0].intrinsics[0, 0]
    assert not reader.complete  # the data-section CRC caught the flip too


def test_damaged_map_attachment_names_the_file(episode, tmp_path):
    info, frames = episode
    path = write_episode(tmp_path / "m.mcap", info, frames[:3], {"lanes": [], "pad": "x" * 500})
    with open(path, "rb") as f:
        index = make_reader(f).get_summary().attachment_indexes[0]
    bad = _flip(path, tmp_path / "map.mcap", index.offset + index.length - 40)
    with pytest.raises(
        LogCorruptError, match=r"map\.mcap: damaged map attachment 'map\.json\.zst'.*CRC"
    ):
        LogReader(bad)
    reader = LogReader(bad, recover=True)
    assert reader.map_dict is None and len(list(reader.frames())) == 3 and not reader.complete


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
    u, v = (round(x) for x in uv[0])  # OpenCV pixels: the nearest pixel centre
    assert ok[0] and 0 <= u < 64 and 0 <= v < 32
    drawn = frame.images[0, v, u].astype(int)
    # without the car the same pixel shows the road: the car is drawn where the calibration says
    from bevad.world.render import Renderer
    from bevad.world.testing import synthetic_scene

    road = Renderer(reader.cameras, synthetic_scene()).render(
        frame.ego.pose, [], no_objects.traffic_lights
    )
    assert np.abs(drawn - road[0, v, u]).sum() > 30
