import json

import numpy as np
import pytest
import zstandard
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from bevad.logs.reader import LogReader
from bevad.logs.schema import LOG_EPOCH_NS, log_time_offset_ns
from bevad.logs.writer import JPEG_SAMPLING, LogWriteError, LogWriter, write_episode
from bevad.world.testing import synthetic_episode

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
    assert reader.map_dict == MAP and reader.map_schema_version == 2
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
        # MCAP times are real dates: the episode's offset plus the frame time
        offset = log_time_offset_ns(info.seed)
        assert first["/tf"][0].log_time == offset + frames[0].timestamp_ns
        # JSON channels are plain JSON
        ego = next(m for _, c, m in reader.iter_messages(topics=["/ego/state"]))
        assert json.loads(ego.data)["speed"] == frames[0].ego.speed
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["episode"]["scenario"] == info.scenario
        assert json.loads(meta["episode"]["abilities"]) == info.abilities
        assert meta["episode"]["seed"] == str(info.seed)
        assert json.loads(meta["outcome"]["outcome"]) == info.outcome
        assert meta["episode"]["jpeg_sampling"] == "444" and meta["episode"]["jpeg_quality"] == "90"
        attachments = list(reader.iter_attachments())
        assert [(a.name, a.media_type) for a in attachments] == [
            ("map.json.zst", "application/zstd")
        ]
        blob = json.loads(zstandard.ZstdDecompressor().decompress(attachments[0].data))
        assert blob["schema_version"] == 2 and blob["map"] == MAP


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


def _jpeg_sampling(jpeg: bytes) -> list[int]:
    """The per-component sampling bytes of a baseline JPEG's SOF0 segment (0x11 = 1x1)."""
    at = jpeg.find(b"\xff\xc0")
    n = jpeg[at + 9]
    return [jpeg[at + 10 + 3 * i + 1] for i in range(n)]


def test_chunks_crc_and_444_colour(episode, tmp_path):
    """One chunk per frames_per_chunk frames, a data CRC, and 4:4:4 JPEGs (4:2:0 on request)."""
    info, frames = episode
    path = write_episode(tmp_path / "c.mcap", info, frames, MAP, frames_per_chunk=3)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert len(summary.chunk_indexes) == 1 + len(frames) // 3  # + the static scene's
        jpeg = next(
            m for _, _, m in reader.iter_messages(topics=["/camera/CAM_FRONT/image_compressed"])
        )
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap.records import DataEnd
    from mcap.stream_reader import StreamReader

    assert _jpeg_sampling(CompressedImage.FromString(jpeg.data).data) == [0x11, 0x11, 0x11]
    with open(path, "rb") as f:  # the library checks the data CRC while streaming
        records = list(StreamReader(f, validate_crcs=True).records)
    data_end = [r for r in records if isinstance(r, DataEnd)]
    assert data_end[0].data_section_crc != 0
    sub = write_episode(tmp_path / "s.mcap", info, frames[:1], MAP, jpeg_sampling="420")
    with open(sub, "rb") as f:
        m = next(
            m
            for _, _, m in make_reader(f).iter_messages(
                topics=["/camera/CAM_FRONT/image_compressed"]
            )
        )
    assert _jpeg_sampling(CompressedImage.FromString(m.data).data) == [0x22, 0x11, 0x11]
    assert LogReader(sub).jpeg_sampling == "420"
    with pytest.raises(LogWriteError, match="jpeg_sampling '411'"):
        LogWriter(tmp_path / "x.mcap", info, jpeg_sampling="411")


def test_red_lamp_stays_red_with_444():
    """A 2 x 2 px red lamp across chroma blocks: 4:2:0 greys it out, 4:4:4 keeps it red."""
    import cv2

    img = np.full((16, 16, 3), 40, np.uint8)
    img[7:9, 7:9] = (255, 40, 30)  # RGB, straddling the 2 x 2 chroma blocks of 4:2:0
    out = {}
    for name in ("420", "444"):
        flag = JPEG_SAMPLING[name]
        params = [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, flag]
        ok, buf = cv2.imencode(".jpg", img[..., ::-1], params)
        out[name] = cv2.imdecode(buf, cv2.IMREAD_COLOR)[7:9, 7:9, ::-1].astype(int)
    red = lambda px: (px[..., 0] > 200) & (px[..., 1] < 90) & (px[..., 2] < 90)  # noqa: E731
    assert red(out["444"]).all() and not red(out["420"]).any()


def test_log_times_are_real_dates_per_episode(tmp_path):
    a = log_time_offset_ns(1)
    assert a != log_time_offset_ns(2) and a >= LOG_EPOCH_NS
    info, frames = synthetic_episode(num_frames=2, width=32, height=16, seed=1)
    path = write_episode(tmp_path / "t.mcap", info, frames, None)
    with open(path, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert stats.message_start_time == a + frames[0].timestamp_ns
    reader = LogReader(path)  # the reader gives the frame times back
    assert [f.timestamp_ns for f in reader.frames()] == [f.timestamp_ns for f in frames]


def test_foxglove_scene_map_ego_and_lights(episode, tmp_path):
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    from bevad.world.testing import synthetic_scene

    info, frames = episode
    path = write_episode(tmp_path / "f.mcap", info, frames[:2], MAP, scene=synthetic_scene())
    got = {}
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(
            topics=["/map/marker", "/ego/box", "/traffic_lights/marker", "/objects/state"]
        ):
            got.setdefault(ch.topic, m.data)
    ent = SceneUpdate.FromString(got["/map/marker"]).entities[0]
    assert ent.frame_id == "map" and len(ent.triangles) >= 4  # road, junction, crosswalk, ...
    assert all(len(t.points) % 3 == 0 and t.points for t in ent.triangles)
    centre = [ln for ln in ent.lines if abs(ln.color.b - 1.0) < 1e-6 and len(ln.points) == 2]
    assert [(p.x, p.y) for p in centre[0].points] == [(0.0, 0.0), (10.0, 0.0)]
    ego = SceneUpdate.FromString(got["/ego/box"]).entities[0]
    assert ego.frame_id == "base_link" and ego.frame_locked
    lights = SceneUpdate.FromString(got["/traffic_lights/marker"]).entities
    states = {e.id: e.metadata[0].value for e in lights}
    assert states == {f"light_{t.light_id}": t.state for t in frames[0].traffic_lights}
    red = next(e for e in lights if e.metadata[0].value == "red").spheres[0].color
    assert red.r > 0.9 and red.g < 0.2
    # the boxes are logged once: the JSON states keep only what the cubes lack
    obj = json.loads(got["/objects/state"])["objects"][0]
    assert sorted(obj) == ["is_static", "track_id", "velocity", "yaw"]
