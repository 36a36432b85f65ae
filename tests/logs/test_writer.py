import json

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from bevad.logs.reader import LogReader
from bevad.logs.testing import synthetic_episode
from bevad.logs.writer import LogWriteError, LogWriter, write_episode

MAP = {"lanes": [{"id": 11, "centerline": [[0.0, 0.0], [10.0, 0.0]]}], "name": "synthetic"}


@pytest.fixture(scope="module")
def episode():
    return synthetic_episode(num_frames=12, width=64, height=32)


@pytest.fixture(scope="module")
def log_path(episode, tmp_path_factory):
    info, frames = episode
    return write_episode(tmp_path_factory.mktemp("logs") / "ep.mcap", info, frames, MAP)


def _same_record(a, b):
    """Dataclass records equal field by field (numpy arrays exactly)."""
    for name, va in vars(a).items():
        vb = getattr(b, name)
        if isinstance(va, np.ndarray) or isinstance(vb, np.ndarray):
            np.testing.assert_array_equal(np.asarray(va), np.asarray(vb), err_msg=name)
        else:
            assert va == vb, name


def test_round_trip_every_value(episode, log_path):
    info, frames = episode
    reader = LogReader(log_path)
    assert reader.complete and reader.num_frames == len(frames)
    got = reader.info
    for name in (
        "scenario",
        "abilities",
        "parameters",
        "map_id",
        "seed",
        "route_lane_ids",
        "software_version",
        "outcome",
    ):
        assert getattr(got, name) == getattr(info, name), name
    np.testing.assert_array_equal(got.route, info.route)
    for a, b in zip(got.cameras, info.cameras, strict=False):
        _same_record(a, b)
    assert reader.map_dict == MAP and reader.map_schema_version == 1
    read = list(reader.frames())
    assert len(read) == len(frames)
    for a, b in zip(read, frames, strict=False):
        assert (a.timestamp_ns, a.index, a.command, a.navsim_command) == (
            b.timestamp_ns,
            b.index,
            b.command,
            b.navsim_command,
        )
        _same_record(a.ego, b.ego)
        assert len(a.objects) == len(b.objects)
        for oa, ob in zip(a.objects, b.objects, strict=False):
            _same_record(oa, ob)
        for la, lb in zip(a.traffic_lights, b.traffic_lights, strict=False):
            _same_record(la, lb)
        assert a.control == b.control
        # plan headings go through a quaternion (foxglove.PosesInFrame)
        np.testing.assert_allclose(a.expert_plan, b.expert_plan, rtol=0, atol=1e-12)
        assert a.images.shape == b.images.shape and a.images.dtype == np.uint8
        assert np.abs(a.images.astype(int) - b.images).mean() < 3.0  # JPEG q90


def test_plain_mcap_reader_sees_foxglove_schemas(episode, log_path):
    """Read with the mcap library only (no bevad code): what Foxglove needs is there."""
    info, frames = episode
    with open(log_path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        for name in (
            "foxglove.CompressedImage",
            "foxglove.CameraCalibration",
            "foxglove.FrameTransforms",
            "foxglove.SceneUpdate",
            "foxglove.PosesInFrame",
        ):
            assert schemas[name] == "protobuf"
        assert schemas["bevad.EgoState"] == "jsonschema"
        topics = {c.topic: c for c in summary.channels.values()}
        counts = summary.statistics.channel_message_counts
        for cam in info.cameras:
            ch = topics[f"/camera/{cam.name}/image_compressed"]
            assert counts[ch.id] == len(frames)
        first = {}
        for _, channel, message, decoded in reader.iter_decoded_messages(
            topics=[
                "/camera/CAM_FRONT/image_compressed",
                "/camera/CAM_FRONT/camera_info",
                "/tf",
                "/tf_static",
                "/objects/boxes",
                "/expert/plan",
            ]
        ):
            first.setdefault(channel.topic, (message, decoded))
        img = first["/camera/CAM_FRONT/image_compressed"][1]
        assert img.format == "jpeg" and img.frame_id == "CAM_FRONT" and img.data[:2] == b"\xff\xd8"
        cal = first["/camera/CAM_FRONT/camera_info"][1]
        np.testing.assert_allclose(np.reshape(cal.K, (3, 3)), info.cameras[0].intrinsics)
        assert (cal.width, cal.height) == (64, 32)
        static = first["/tf_static"][1]
        assert [t.child_frame_id for t in static.transforms] == [c.name for c in info.cameras]
        np.testing.assert_allclose(
            [static.transforms[0].translation.x, static.transforms[0].translation.z],
            info.cameras[0].cam2ego[[0, 2], 3],
        )
        tf = first["/tf"][1].transforms[0]
        assert (tf.parent_frame_id, tf.child_frame_id) == ("map", "base_link")
        assert tf.translation.x == frames[0].ego.pose[0]
        boxes = first["/objects/boxes"][1]
        assert [e.id for e in boxes.entities] == [str(o.track_id) for o in frames[0].objects]
        cube = boxes.entities[0].cubes[0]
        assert (cube.size.x, cube.size.y, cube.size.z) == tuple(frames[0].objects[0].size)
        assert first["/expert/plan"][1].frame_id == "base_link"
        assert first["/tf"][0].log_time == frames[0].timestamp_ns
        # JSON channels are plain JSON
        ego = next(m for _, c, m in reader.iter_messages(topics=["/ego/state"]))
        assert json.loads(ego.data)["speed"] == frames[0].ego.speed
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["episode"]["scenario"] == info.scenario
        assert json.loads(meta["episode"]["abilities"]) == info.abilities
        assert meta["episode"]["seed"] == str(info.seed)
        assert json.loads(meta["outcome"]["outcome"]) == info.outcome
        attachments = list(reader.iter_attachments())
        assert [a.name for a in attachments] == ["map.json"]
        assert json.loads(attachments[0].data)["schema_version"] == 1


def test_same_episode_gives_same_bytes(episode, tmp_path):
    info, frames = episode
    a = write_episode(tmp_path / "a.mcap", info, frames, MAP)
    b = write_episode(tmp_path / "b.mcap", info, frames, MAP)
    assert a.read_bytes() == b.read_bytes()


def test_partial_file_removed_on_error_and_no_overwrite(episode, tmp_path):
    info, frames = episode
    path = tmp_path / "ep.mcap"
    with pytest.raises(RuntimeError, match="boom"):
        with LogWriter(path, info, MAP) as w:
            w.write_frame(frames[0])
            assert w.temp_path.exists() and not path.exists()
            raise RuntimeError("boom")
    assert not path.exists() and not (tmp_path / "ep.mcap.partial").exists()
    write_episode(path, info, frames[:2], MAP)
    with pytest.raises(FileExistsError, match="never overwritten"):
        LogWriter(path, info, MAP)


def test_bad_frames_are_rejected_with_the_field(episode, tmp_path):
    info, frames = episode
    w = LogWriter(tmp_path / "ep.mcap", info, MAP)
    bad = frames[0]
    images = bad.images
    try:
        bad.images = images[:, :, :, :1]
        with pytest.raises(LogWriteError, match=r"images must be uint8 \[6, 32, 64, 3\]"):
            w.write_frame(bad)
        bad.images = None
        with pytest.raises(LogWriteError, match="no images"):
            w.write_frame(bad)
    finally:
        bad.images = images
    w.write_frame(frames[1])
    with pytest.raises(LogWriteError, match="timestamps must increase"):
        w.write_frame(frames[0])
    w.abort()
    with pytest.raises(LogWriteError, match="compression"):
        LogWriter(tmp_path / "x.mcap", info, compression="brotli")
    with pytest.raises(LogWriteError, match="no frames"):
        LogWriter(tmp_path / "y.mcap", info).close()
    assert not (tmp_path / "y.mcap").exists()
