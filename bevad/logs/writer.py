"""Write one episode as one MCAP file that Foxglove opens as-is (schema: :mod:`bevad.logs.schema`).

The file is written under ``<name>.partial`` and renamed when :meth:`LogWriter.close` finishes it,
so a complete ``.mcap`` is never half-written; an exception inside ``with LogWriter(...)`` removes
the partial file. The content is deterministic: timestamps come from the frames, JSON is written
with sorted keys and no wall-clock time enters the file, so the same episode gives the same bytes.

Chunks: the writer closes a chunk every ``frames_per_chunk`` frames (1 s; the mcap writer's
``flush``), so a damaged chunk costs about a second of frames and the chunks align with frames;
the static messages (map scene, route, ego box) get a chunk of their own before the first frame. The
mcap data-section CRC is on, next to the per-chunk, attachment and summary CRCs.

Images: JPEG with 4:4:4 chroma (default): 4:2:0 subsampling halves the colour resolution and
washes a 4-px red lamp out to grey-violet; 4:4:4 keeps it red for about a fifth more bytes
(``docs/benchmarks.md``). Quality and sampling are recorded in the episode metadata.

Compression: one file per episode with zstd chunks (default). At the rig's small images the
measured write cost of zstd equals LZ4's and of no compression (the JPEG encode dominates), and it
gives the smallest files (telemetry JSON and the flat-shaded images' JPEG streams compress); see
``docs/benchmarks.md``. One file keeps the episode atomic (one rename) and opens in Foxglove as-is.
``compression="lz4"`` or ``"none"`` follow the MCAP notes' advice for large camera images.

Examples:
    >>> import numpy as np, tempfile, pathlib
    >>> from bevad.world.testing import synthetic_episode
    >>> info, frames = synthetic_episode(num_frames=2, width=32, height=16)
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "ep.mcap"
    >>> with LogWriter(path, info, {"lanes": []}) as w:
    ...     for f in frames:
    ...         w.write_frame(f)
    >>> path.exists(), path.with_name("ep.mcap.partial").exists()
    (True, False)
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

import bevad
from bevad.geometry import (
    PACIFICA_HEIGHT,
    PACIFICA_LENGTH,
    PACIFICA_REAR_AXLE_TO_CENTER,
    PACIFICA_WIDTH,
)
from bevad.logs import foxglove_map
from bevad.logs import schema as S
from bevad.logs.records import CameraSpec, EpisodeInfo, Frame, StaticScene
from tensordict_specs.keys import CARLA_COMMANDS, NAVSIM_COMMANDS

__all__ = ["JPEG_SAMPLING", "LogWriteError", "LogWriter", "encode_jpeg", "write_episode"]

log = logging.getLogger(__name__)

_COMPRESSION = {
    "none": CompressionType.NONE,
    "lz4": CompressionType.LZ4,
    "zstd": CompressionType.ZSTD,
}
_CLASS_COLOURS = {
    "vehicle": (0.2, 0.5, 1.0),
    "bike": (1.0, 0.6, 0.1),
    "person": (1.0, 0.2, 0.2),
    "static_object": (0.8, 0.8, 0.2),
    "traffic_light.red": (1.0, 0.0, 0.0),
    "traffic_light.green": (0.0, 1.0, 0.0),
    "traffic_sign.stop": (0.9, 0.1, 0.4),
}
_CALIBRATION_EVERY = 10  # frames between camera_info repeats (1 Hz at 10 Hz logging)
_BOX_LIFETIME_NS = 200_000_000  # a box outlives one 10 Hz update, then Foxglove drops it
#: OpenCV's JPEG chroma sampling flags by name (4:4:4 keeps full colour resolution)
JPEG_SAMPLING = {
    "444": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444,
    "422": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422,
    "420": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420,
}
#: the ego box drawn in Foxglove: nuPlan's Pacifica (length, width, height), centre ahead of the axle
_EGO_SIZE = (PACIFICA_LENGTH, PACIFICA_WIDTH, PACIFICA_HEIGHT)
_LIGHT_COLOURS = {"red": (1.0, 0.1, 0.1), "yellow": (1.0, 0.85, 0.1), "green": (0.1, 1.0, 0.2)}


class LogWriteError(ValueError):
    """A frame or episode cannot be logged (names the field, what was expected, what arrived)."""


def _proto_type(topic: str):
    """The Foxglove message class of a protobuf topic."""
    if topic.endswith("/image_compressed"):
        return CompressedImage
    if topic.endswith("/camera_info"):
        return CameraCalibration
    if topic in (S.TOPIC_TF, S.TOPIC_TF_STATIC):
        return FrameTransforms
    if topic == S.TOPIC_PLAN:
        return PosesInFrame
    return SceneUpdate


def _stamp(msg_ts, ns: int) -> None:
    msg_ts.FromNanoseconds(int(ns))


def _pose(xyz, quat) -> Pose:
    p = Pose()
    p.position.x, p.position.y, p.position.z = (float(v) for v in xyz)
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = quat
    return p


def cameras_to_dict(cameras: list[CameraSpec]) -> list[dict[str, Any]]:
    """Exact calibration as JSON-able dicts (also written into the ``episode`` metadata)."""
    return [
        {
            "name": c.name,
            "width": int(c.width),
            "height": int(c.height),
            "intrinsics": np.asarray(c.intrinsics, float).tolist(),
            "cam2ego": np.asarray(c.cam2ego, float).tolist(),
        }
        for c in cameras
    ]


class LogWriter:
    """Write an episode's frames into ``path`` (atomically, via ``path.partial``).

    Args:
        path: the final ``.mcap`` path; it must not exist (logs are never overwritten).
        info: the episode's facts (scenario, seed, cameras, route, ...).
        map_dict: the map as a JSON-able dict, stored once as the ``map.json.zst`` attachment
            (its lane centre lines also go into the ``/map/marker`` scene).

    Keyword Args:
        scene: the map as the renderer draws it (areas and markings), for the ``/map/marker``
            scene in Foxglove; optional.
        jpeg_quality: JPEG quality of the camera images (1-100).
        jpeg_sampling: JPEG chroma sampling, ``444`` (default), ``422`` or ``420``.
        compression: chunk compression, ``zstd`` (default), ``lz4`` or ``none``.
        frames_per_chunk: frames per MCAP chunk (default 10 = 1 s).
        chunk_size: upper bound of a chunk in bytes (a chunk closes early when it grows past it).
        log_time_offset_ns: added to every frame timestamp for the MCAP times (default: a real
            date per episode, :func:`bevad.logs.schema.log_time_offset_ns` of ``info.seed``).
    """

    def __init__(
        self,
        path: str | Path,
        info: EpisodeInfo,
        map_dict: dict | None = None,
        *,
        scene: StaticScene | None = None,
        jpeg_quality: int = 90,
        jpeg_sampling: str = "444",
        compression: str = "zstd",
        frames_per_chunk: int = S.FRAMES_PER_CHUNK,
        chunk_size: int = 8 << 20,
        log_time_offset_ns: int | None = None,
    ) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"log {self.path} exists; logs are never overwritten (remove it)")
        if compression not in _COMPRESSION:
            raise LogWriteError(f"compression {compression!r}: use one of {sorted(_COMPRESSION)}")
        if not 1 <= int(jpeg_quality) <= 100:
            raise LogWriteError(f"jpeg_quality must be in [1, 100], got {jpeg_quality}")
        if jpeg_sampling not in JPEG_SAMPLING:
            raise LogWriteError(
                f"jpeg_sampling {jpeg_sampling!r}: use one of {sorted(JPEG_SAMPLING)}"
            )
        if int(frames_per_chunk) < 1:
            raise LogWriteError(f"frames_per_chunk must be >= 1, got {frames_per_chunk}")
        if not info.cameras:
            raise LogWriteError("EpisodeInfo.cameras is empty: a log needs the camera rig")
        self.info = info
        self.jpeg_quality = int(jpeg_quality)
        self.jpeg_sampling = jpeg_sampling
        self.frames_per_chunk = int(frames_per_chunk)
        self.log_time_offset_ns = (
            S.log_time_offset_ns(info.seed)
            if log_time_offset_ns is None
            else int(log_time_offset_ns)
        )
        self._scene = scene
        self.temp_path = self.path.with_name(self.path.name + ".partial")
        self.temp_path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.temp_path, "wb")
        self._w = Writer(
            self._file,
            chunk_size=chunk_size,
            compression=_COMPRESSION[compression],
            enable_data_crcs=True,
        )
        self._w.start(profile="", library=f"bevad {bevad.__version__}")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._frames = 0
        self._last_ts: int | None = None
        self._closed = False
        self._w.add_metadata(S.METADATA_EPISODE, self._episode_metadata(info))
        self._map_dict = map_dict
        self._register_all()

    # --- set-up --------------------------------------------------------------------------------
    def _episode_metadata(self, info: EpisodeInfo) -> dict[str, str]:
        return {
            "schema_version": str(S.SCHEMA_VERSION),
            "scenario": str(info.scenario),
            "abilities": S.dumps(list(info.abilities)).decode(),
            "parameters": S.dumps(info.parameters).decode(),
            "map_id": str(info.map_id),
            "seed": str(int(info.seed)),
            "software_version": str(info.software_version),
            "cameras": S.dumps(cameras_to_dict(info.cameras)).decode(),
            "route": S.dumps(np.asarray(info.route, float).reshape(-1, 2)).decode(),
            "route_lane_ids": S.dumps([int(i) for i in info.route_lane_ids]).decode(),
            "jpeg_quality": str(self.jpeg_quality),
            "jpeg_sampling": self.jpeg_sampling,
            "log_time_offset_ns": str(self.log_time_offset_ns),
        }

    def _proto_channel(self, topic: str, cls) -> None:
        name = cls.DESCRIPTOR.full_name
        if name not in self._schemas:
            self._schemas[name] = register_schema(self._w, cls)
        self._channels[topic] = self._w.register_channel(topic, "protobuf", self._schemas[name])

    def _json_channel(self, topic: str) -> None:
        name = S.JSON_TOPICS[topic]
        if name not in self._schemas:
            self._schemas[name] = self._w.register_schema(
                name, "jsonschema", S.dumps(S.JSON_SCHEMAS[name])
            )
        self._channels[topic] = self._w.register_channel(topic, "json", self._schemas[name])

    def _register_all(self) -> None:
        topics = S.channel_topics([c.name for c in self.info.cameras])
        for i, topic in enumerate(topics, 1):
            if topic in S.JSON_TOPICS:
                self._json_channel(topic)
            else:
                self._proto_channel(topic, _proto_type(topic))
            if self._channels[topic] != i:  # pragma: no cover - the mcap writer numbers 1, 2, ...
                raise LogWriteError(f"channel {topic} got id {self._channels[topic]}, not {i}")

    def _put(self, topic: str, ns: int, data: bytes, seq: int) -> None:
        self._w.add_message(
            self._channels[topic], log_time=ns, data=data, publish_time=ns, sequence=seq
        )

    # --- static, once --------------------------------------------------------------------------
    def _write_static(self, ns: int) -> None:
        """Once, at the first frame's time ``ns`` (log time): map, route, ego box."""
        if self._map_dict is not None:
            blob = S.dumps(
                {
                    "schema_version": S.SCHEMA_VERSION,
                    "map_id": self.info.map_id,
                    "map": self._map_dict,
                }
            )
            packed = zstd_compress(blob)
            self._w.add_attachment(ns, ns, S.ATTACHMENT_MAP, "application/zstd", packed)
        update = foxglove_map.map_scene_update(self._scene, self._map_dict, ns)
        self._put(S.TOPIC_MAP_MARKER, ns, update.SerializeToString(), 0)
        self._put(S.TOPIC_EGO_BOX, ns, _ego_box(ns).SerializeToString(), 0)
        route = np.asarray(self.info.route, float).reshape(-1, 2)
        self._put(
            S.TOPIC_ROUTE,
            ns,
            S.dumps({"points": route, "lane_ids": [int(i) for i in self.info.route_lane_ids]}),
            0,
        )
        update = SceneUpdate()
        ent = update.entities.add()
        _stamp(ent.timestamp, ns)
        ent.frame_id, ent.id = S.FRAME_MAP, "route"
        line = ent.lines.add()
        line.type = LinePrimitive.LINE_STRIP
        line.thickness, line.scale_invariant = 0.4, False
        line.pose.orientation.w = 1.0
        for x, y in route:
            p = line.points.add()
            p.x, p.y, p.z = float(x), float(y), 0.05
        line.color.r, line.color.g, line.color.b, line.color.a = 0.1, 0.9, 0.3, 0.8
        self._put(S.TOPIC_ROUTE_MARKER, ns, update.SerializeToString(), 0)

    def _write_mounts(self, ns: int, seq: int) -> None:
        """The camera mounts; repeated with the calibration so a lost chunk does not lose them."""
        tfs = FrameTransforms()
        for cam in self.info.cameras:
            T = np.asarray(cam.cam2ego, float)
            tf = tfs.transforms.add()
            _stamp(tf.timestamp, ns)
            tf.parent_frame_id, tf.child_frame_id = S.FRAME_BASE, cam.name
            tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in T[:3, 3])
            q = S.quat_from_matrix(T[:3, :3])
            tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = q
        self._put(S.TOPIC_TF_STATIC, ns, tfs.SerializeToString(), seq)

    def _write_calibration(self, ns: int, seq: int) -> None:
        for cam in self.info.cameras:
            K = np.asarray(cam.intrinsics, float)
            msg = CameraCalibration(
                frame_id=cam.name,
                width=int(cam.width),
                height=int(cam.height),
                distortion_model="plumb_bob",
                D=[0.0] * 5,
                K=K.reshape(-1).tolist(),
                R=np.eye(3).reshape(-1).tolist(),
                P=np.concatenate([K, np.zeros((3, 1))], axis=1).reshape(-1).tolist(),
            )
            _stamp(msg.timestamp, ns)
            self._put(S.camera_info_topic(cam.name), ns, msg.SerializeToString(), seq)

    # --- per frame -----------------------------------------------------------------------------
    def write_frame(self, frame: Frame) -> None:
        """Log one frame: images (``[N_cam, H, W, 3]`` RGB uint8, required) and telemetry."""
        if self._closed:
            raise LogWriteError(f"{self.path}: write_frame after close")
        ns = int(frame.timestamp_ns)
        if self._last_ts is not None and ns <= self._last_ts:
            raise LogWriteError(
                f"{self.path}: frame {frame.index} timestamp {ns} ns is not after the previous "
                f"{self._last_ts} ns; timestamps must increase"
            )
        self._check_images(frame)
        seq = self._frames
        frame_ns = ns
        ns = self.log_time_offset_ns + frame_ns  # the MCAP time: a real date
        if self._frames == 0:
            self._write_static(ns)
            self._w.flush()  # the static scene in its own chunk: damage there costs no frame
        if self._frames % _CALIBRATION_EVERY == 0:
            self._write_calibration(ns, seq // _CALIBRATION_EVERY)
            self._write_mounts(ns, seq // _CALIBRATION_EVERY)
        for cam, rgb in zip(self.info.cameras, frame.images, strict=False):
            data = encode_jpeg(rgb, self.jpeg_quality, self.jpeg_sampling)
            msg = CompressedImage(frame_id=cam.name, data=data, format="jpeg")
            _stamp(msg.timestamp, ns)
            self._put(S.camera_image_topic(cam.name), ns, msg.SerializeToString(), seq)
        self._write_telemetry(frame, ns, seq)
        self._frames += 1
        self._last_ts = frame_ns
        if self._frames % self.frames_per_chunk == 0:
            self._w.flush()  # close the chunk: chunks hold whole frames

    def _check_images(self, frame: Frame) -> None:
        n = len(self.info.cameras)
        h, w = self.info.cameras[0].height, self.info.cameras[0].width
        img = frame.images
        if img is None:
            raise LogWriteError(f"{self.path}: frame {frame.index} has no images (render it first)")
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.shape != (n, h, w, 3):
            got = (getattr(img, "shape", None), getattr(img, "dtype", type(img).__name__))
            raise LogWriteError(
                f"{self.path}: frame {frame.index} images must be uint8 [{n}, {h}, {w}, 3] RGB, got {got}"
            )

    def _write_telemetry(self, frame: Frame, ns: int, seq: int) -> None:
        ego = frame.ego
        pose = np.asarray(ego.pose, float)
        tfs = FrameTransforms()
        tf = tfs.transforms.add()
        _stamp(tf.timestamp, ns)
        tf.parent_frame_id, tf.child_frame_id = S.FRAME_MAP, S.FRAME_BASE
        tf.translation.x, tf.translation.y = float(pose[0]), float(pose[1])
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = S.quat_from_yaw(float(pose[2]))
        self._put(S.TOPIC_TF, ns, tfs.SerializeToString(), seq)
        self._put(
            S.TOPIC_EGO,
            ns,
            S.dumps(
                {
                    "frame_index": int(frame.index),
                    "pose": pose,
                    "speed": float(ego.speed),
                    "velocity": np.asarray(ego.velocity, float),
                    "acceleration": np.asarray(ego.acceleration, float),
                    "yaw_rate": float(ego.yaw_rate),
                    "steer_angle": float(ego.steer_angle),
                }
            ),
            seq,
        )
        cmd, nav = int(frame.command), int(frame.navsim_command)
        if not 0 <= cmd < len(CARLA_COMMANDS) or not 0 <= nav < len(NAVSIM_COMMANDS):
            raise LogWriteError(
                f"{self.path}: frame {frame.index} command {cmd} / navsim_command {nav} out of range "
                f"(CARLA_COMMANDS has {len(CARLA_COMMANDS)}, NAVSIM_COMMANDS {len(NAVSIM_COMMANDS)})"
            )
        self._put(
            S.TOPIC_COMMAND,
            ns,
            S.dumps(
                {
                    "command": cmd,
                    "command_name": CARLA_COMMANDS[cmd],
                    "navsim_command": nav,
                    "navsim_command_name": NAVSIM_COMMANDS[nav],
                }
            ),
            seq,
        )
        objects, update = [], SceneUpdate()
        for o in frame.objects:
            center, size = np.asarray(o.center, float), np.asarray(o.size, float)
            objects.append(  # the box and class are in the SceneUpdate only (schema 2)
                {
                    "track_id": int(o.track_id),
                    "yaw": float(o.yaw),
                    "velocity": np.asarray(o.velocity, float),
                    "is_static": bool(o.is_static),
                }
            )
            ent = update.entities.add()
            _stamp(ent.timestamp, ns)
            ent.frame_id, ent.id = S.FRAME_MAP, str(int(o.track_id))
            ent.lifetime.FromNanoseconds(_BOX_LIFETIME_NS)
            ent.metadata.extend(
                [
                    KeyValuePair(key="class", value=o.category),
                    KeyValuePair(key="kind", value=o.kind),
                ]
            )
            r, g, b = _CLASS_COLOURS.get(o.category, (0.7, 0.7, 0.7))
            ent.cubes.append(
                CubePrimitive(
                    pose=_pose(center, S.quat_from_yaw(float(o.yaw))),
                    color=Color(r=r, g=g, b=b, a=0.6),
                )
            )
            c = ent.cubes[-1]
            c.size.x, c.size.y, c.size.z = (float(v) for v in size)
        self._put(S.TOPIC_OBJECT_BOXES, ns, update.SerializeToString(), seq)
        self._put(S.TOPIC_OBJECTS, ns, S.dumps({"objects": objects}), seq)
        lights = [
            {
                "light_id": int(t.light_id),
                "state": t.state,
                "position": np.asarray(t.position, float),
                "lane_connector_ids": [int(i) for i in t.lane_connector_ids],
                "stop_line": None if t.stop_line is None else np.asarray(t.stop_line, float),
            }
            for t in frame.traffic_lights
        ]
        self._put(S.TOPIC_TRAFFIC_LIGHTS, ns, S.dumps({"lights": lights}), seq)
        self._put(
            S.TOPIC_TRAFFIC_LIGHT_MARKERS,
            ns,
            _light_markers(frame.traffic_lights, ns).SerializeToString(),
            seq,
        )
        plan = PosesInFrame(frame_id=S.FRAME_BASE)
        _stamp(plan.timestamp, ns)
        for x, y, h in np.asarray(frame.expert_plan, float).reshape(-1, 3):
            plan.poses.append(_pose((x, y, 0.0), S.quat_from_yaw(float(h))))
        self._put(S.TOPIC_PLAN, ns, plan.SerializeToString(), seq)
        control = {k: float(frame.control.get(k, 0.0)) for k in ("steer", "throttle", "brake")}
        if "steer_noise" in frame.control:  # a perturbed collection (bevad.world.perturbation)
            control["steer_noise"] = float(frame.control["steer_noise"])
        self._put(S.TOPIC_CONTROL, ns, S.dumps(control), seq)

    # --- finish --------------------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        """Frames written so far."""
        return self._frames

    def close(self, outcome: dict | None = None) -> Path:
        """Write the outcome metadata and the summary, then rename to the final path.

        Args:
            outcome: success, infractions, route completion; defaults to ``info.outcome``.

        Returns:
            The final log path.
        """
        if self._closed:
            return self.path
        if self._frames == 0:
            self.abort()
            raise LogWriteError(f"{self.path}: no frames were written; an empty log is not kept")
        outcome = self.info.outcome if outcome is None else outcome
        self._w.add_metadata(
            S.METADATA_OUTCOME,
            {"outcome": S.dumps(outcome).decode(), "num_frames": str(self._frames)},
        )
        self._w.finish()
        self._file.close()
        if self.path.exists():
            self.abort()
            raise FileExistsError(f"log {self.path} appeared while writing; not overwritten")
        os.replace(self.temp_path, self.path)
        self._closed = True
        log.debug("wrote %s (%d frames)", self.path, self._frames)
        return self.path

    def abort(self) -> None:
        """Drop the partial file."""
        self._closed = True
        try:
            self._file.close()
        finally:
            self.temp_path.unlink(missing_ok=True)

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def encode_jpeg(rgb: np.ndarray, quality: int = 90, sampling: str = "444") -> bytes:
    """One RGB ``uint8 [H, W, 3]`` image as the log stores it (OpenCV JPEG, chroma ``sampling``)."""
    params = [
        cv2.IMWRITE_JPEG_QUALITY,
        int(quality),
        cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
        JPEG_SAMPLING[sampling],
    ]
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), params)
    if not ok:  # pragma: no cover - cv2 only fails on invalid arrays, checked by the writer
        raise LogWriteError("JPEG encoding failed")
    return buf.tobytes()


def zstd_compress(data: bytes) -> bytes:
    """zstd level 9 of ``data``: on a built-in map's 412 kB JSON 109 kB in 0.03 s CPU (level 19:
    89 kB in 0.45 s, a tenth of a 200-frame episode's logging time)."""
    import zstandard

    return zstandard.ZstdCompressor(level=9).compress(data)


def _ego_box(ns: int) -> SceneUpdate:
    """The ego's box in ``base_link`` (frame-locked, so it follows ``/tf``)."""
    update = SceneUpdate()
    ent = update.entities.add()
    _stamp(ent.timestamp, ns)
    ent.frame_id, ent.id, ent.frame_locked = S.FRAME_BASE, "ego", True
    length, width, height = _EGO_SIZE
    cube = CubePrimitive(
        pose=_pose((PACIFICA_REAR_AXLE_TO_CENTER, 0.0, height / 2), (0.0, 0.0, 0.0, 1.0)),
        color=Color(r=0.95, g=0.95, b=0.95, a=0.5),
    )
    cube.size.x, cube.size.y, cube.size.z = length, width, height
    ent.cubes.append(cube)
    return update


def _light_markers(lights, ns: int) -> SceneUpdate:
    """A sphere per signal head, coloured by its state."""
    update = SceneUpdate()
    for t in lights:
        ent = update.entities.add()
        _stamp(ent.timestamp, ns)
        ent.frame_id, ent.id = S.FRAME_MAP, f"light_{int(t.light_id)}"
        ent.lifetime.FromNanoseconds(_BOX_LIFETIME_NS)
        ent.metadata.append(KeyValuePair(key="state", value=t.state))
        r, g, b = _LIGHT_COLOURS.get(t.state, (0.5, 0.5, 0.5))
        sphere = SpherePrimitive(
            pose=_pose(np.asarray(t.position, float), (0.0, 0.0, 0.0, 1.0)),
            color=Color(r=r, g=g, b=b, a=1.0),
        )
        sphere.size.x = sphere.size.y = sphere.size.z = 0.8
        ent.spheres.append(sphere)
    return update


def write_episode(
    path: str | Path, info: EpisodeInfo, frames, map_dict: dict | None = None, **kwargs
) -> Path:
    """Write ``frames`` (an iterable of rendered :class:`Frame`) as one log; returns the path."""
    with LogWriter(path, info, map_dict, **kwargs) as w:
        for frame in frames:
            w.write_frame(frame)
    return w.path
