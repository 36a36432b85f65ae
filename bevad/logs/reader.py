"""Read episode logs back: info, map, cameras and frames, and frames as contract TensorDicts.

:class:`LogReader` reads the whole file once when opened (:func:`bevad.logs.scan.walk_records`):
it checks the magic bytes, the footer, the summary CRC, every chunk CRC, the attachment CRC and
the data-section CRC, and raises a :class:`LogError` naming the file and what is wrong.
``LogReader(path, recover=True)`` reads past the damage instead: a damaged chunk costs only its
frames (about a second), a cut file keeps every frame before the cut, and
:attr:`LogReader.lost_frames` lists the frames that were written but are gone;
:attr:`LogReader.complete` is True only for an undamaged log with every frame.

Calibration comes from the CRC-covered ``camera_info`` and ``/tf_static`` messages; the copy in
the (CRC-less) ``episode`` metadata must agree, else the log is refused (strict) or the message
values are used (recovering).

Examples:
    >>> import tempfile, pathlib
    >>> from bevad.world.testing import synthetic_episode
    >>> from bevad.logs.writer import write_episode
    >>> info, frames = synthetic_episode(num_frames=2, width=32, height=16)
    >>> path = write_episode(pathlib.Path(tempfile.mkdtemp()) / "ep.mcap", info, frames, {})
    >>> reader = LogReader(path)
    >>> reader.info.scenario, reader.num_frames, reader.complete, reader.lost_frames
    ('SyntheticStraight', 2, True, [])
    >>> td = frame_to_tensordict(next(reader.frames()), reader.cameras)
    >>> tuple(td["obs", "images"].shape)
    (6, 3, 16, 32)
"""

from __future__ import annotations

import io
import json
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata

from bevad.geometry import se2_to_se3, se3_matrix
from bevad.logs import schema as S
from bevad.logs.records import (
    CameraSpec,
    EgoState,
    EpisodeInfo,
    Frame,
    ObjectState,
    TrafficLightState,
)
from bevad.logs.scan import MAGIC, Damage, attachment_crc_ok, summary_crc_ok, walk_records
from tensordict_specs import keys as K

if TYPE_CHECKING:
    from tensordict import TensorDict

__all__ = [
    "LogCorruptError",
    "LogError",
    "LogReader",
    "LogTruncatedError",
    "frame_to_tensordict",
    "skip_message",
]

log = logging.getLogger(__name__)


class LogError(ValueError):
    """A log cannot be read as asked (names the file and what is wrong)."""


class LogTruncatedError(LogError):
    """The log ends early (no footer/summary, or a record cut short)."""


class LogCorruptError(LogError):
    """The file is not an MCAP episode log, or a record is damaged."""


_RECOVER_HINT = "LogReader(path, recover=True) or `bevad convert --recover` reads the intact frames"


def skip_message(path: str | Path, err: BaseException) -> str:
    """The one-line reason every bulk reader (``convert``, ``score --scenes``) gives for a skipped log."""
    return f"skipping {path}: {type(err).__name__}: {err}"


def _quat_to_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


class LogReader:
    """One episode log.

    Args:
        path: the ``.mcap`` file.
        recover: accept a truncated or damaged file and read what is intact (``info.outcome``
            is empty when the end of the file is lost).
        decode_images: decode the JPEG images into ``Frame.images``; off, ``Frame.images`` is None.

    Attributes:
        complete: the log has its summary and outcome, no damage and every frame it says it has.
        damage: the :class:`~bevad.logs.scan.Damage` found (empty for an intact log).
        lost_frames: indices of frames written but not readable (known up to the last intact
            frame when the file is cut; the tail after a cut is unknown, see ``complete``).
        num_frames: frames the log says it has (its outcome record); None when that is lost.

    Raises:
        LogError: the file is missing; :class:`LogCorruptError` when it is not an MCAP episode
            log or (without ``recover``) is damaged; :class:`LogTruncatedError` when it has no
            footer and ``recover`` is off.
    """

    def __init__(
        self, path: str | Path, *, recover: bool = False, decode_images: bool = True
    ) -> None:
        self.path = Path(path)
        self.recover = recover
        self.decode_images = decode_images
        if not self.path.is_file():
            raise LogError(f"log file not found: {self.path}")
        data = self.path.read_bytes()
        if data[: len(MAGIC)] != MAGIC:
            raise LogCorruptError(
                f"{self.path} is not an MCAP file: it starts with {data[:8]!r}, not the MCAP magic "
                f"bytes (a corrupt or foreign file; re-collect the episode)"
            )
        self.damage: list[Damage] = []
        self._outcome: dict[str, Any] | None = None
        self._num_frames: int | None = None
        channels, chunk_offsets = self._read_summary(data)
        if channels is None and self.damage and not recover:
            raise LogCorruptError(f"{self.path}: {self.damage[0].what}. {_RECOVER_HINT}")
        if channels is None and not recover:
            raise LogTruncatedError(
                f"{self.path} is truncated: it has no valid footer/summary ({len(data)} bytes; an "
                f"interrupted write?). {_RECOVER_HINT}"
            )
        self._scan(data, channels or {}, chunk_offsets)
        if self.damage and not recover:
            raise LogCorruptError(
                f"{self.path}: damaged at {self.damage[0]}"
                + (f" (and {len(self.damage) - 1} more)" if len(self.damage) > 1 else "")
                + f"; frames lost: {self.describe_lost()}. {_RECOVER_HINT}"
            )
        self.complete = self._outcome is not None and not self.damage and not self.lost_frames
        if self.damage:
            log.warning(
                "%s: recovered %d frame(s); lost %s; damage: %s",
                self.path,
                len(self._frames),
                self.describe_lost(),
                "; ".join(map(str, self.damage)),
            )

    # --- file-level facts ----------------------------------------------------------------------
    def _read_summary(self, data: bytes) -> tuple[dict[int, str] | None, list[int]]:
        """Channels and chunk offsets from the summary, and the outcome; ``(None, [])`` if lost."""
        if len(data) < 2 * len(MAGIC) or data[-len(MAGIC) :] != MAGIC:
            return None, []
        if not summary_crc_ok(data):
            self.damage.append(Damage(len(data), "the summary section fails its CRC"))
            return None, []
        try:
            reader = make_reader(io.BytesIO(data))
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                return None, []
            for m in reader.iter_metadata():
                if m.name == S.METADATA_OUTCOME:
                    self._outcome = json.loads(m.metadata["outcome"])
                    self._num_frames = int(m.metadata["num_frames"])
        except Exception as err:
            self.damage.append(Damage(len(data), f"damaged summary ({type(err).__name__}: {err})"))
            self._outcome = self._num_frames = None
            return None, []
        channels = {cid: ch.topic for cid, ch in summary.channels.items()}
        return channels, sorted(c.chunk_start_offset for c in summary.chunk_indexes)

    def _scan(self, data: bytes, channels: dict[int, str], chunk_offsets: list[int]) -> None:
        """Walk every record once: header, calibration and each frame's messages."""
        meta: dict[str, str] | None = None
        map_record: tuple[Attachment, bytes] | None = None
        calib: dict[str, CameraCalibration] = {}
        mounts: dict[str, np.ndarray] = {}
        groups: dict[int, dict[str, bytes]] = {}
        images = self.decode_images
        for start, end, record in walk_records(data, self.damage, chunk_offsets):
            if isinstance(record, Message):
                topic = channels.get(record.channel_id)
                if topic is None:
                    continue
                if topic.endswith("/camera_info"):
                    msg = CameraCalibration.FromString(record.data)
                    calib.setdefault(msg.frame_id, msg)
                elif topic == S.TOPIC_TF_STATIC:
                    for tf in FrameTransforms.FromString(record.data).transforms:
                        if tf.child_frame_id not in mounts:
                            r, t = tf.rotation, tf.translation
                            R = _quat_to_matrix(r.x, r.y, r.z, r.w)
                            mounts[tf.child_frame_id] = se3_matrix(np.array([t.x, t.y, t.z]), R)
                else:
                    parts = groups.setdefault(record.log_time, {})
                    # images are only noted when not decoded: a frame needs them all the same
                    keep = images or not topic.endswith("/image_compressed")
                    parts[topic] = record.data if keep else b""
            elif isinstance(record, Channel):
                channels[record.id] = record.topic
            elif isinstance(record, Metadata) and record.name == S.METADATA_EPISODE:
                meta = meta or record.metadata
                if int(meta.get("schema_version", "0")) >= 2:  # ids follow the schema's order
                    names = [c["name"] for c in json.loads(meta.get("cameras", "[]"))]
                    for cid, topic in enumerate(S.channel_topics(names), 1):
                        channels.setdefault(cid, topic)
            elif isinstance(record, Metadata) and record.name == S.METADATA_OUTCOME:
                if self._outcome is None:
                    self._outcome = json.loads(record.metadata["outcome"])
                    self._num_frames = int(record.metadata["num_frames"])
            elif isinstance(record, Attachment) and record.name in (
                S.ATTACHMENT_MAP,
                S.ATTACHMENT_MAP_V1,
            ):
                map_record = (record, data[start:end])
        if meta is None:
            raise LogCorruptError(
                f"{self.path} has no '{S.METADATA_EPISODE}' metadata: not a bevad episode log"
            )
        self._read_episode(meta)
        self._check_calibration(calib, mounts)
        self._read_map(map_record)
        self._collect_frames(groups)

    def _read_episode(self, meta: dict[str, str]) -> None:
        version = int(meta.get("schema_version", "0"))
        if version > S.SCHEMA_VERSION:
            raise LogError(
                f"{self.path} uses log schema version {version}, newer than this reader's "
                f"{S.SCHEMA_VERSION}: upgrade bevad"
            )
        self.schema_version = version
        try:
            self.log_time_offset_ns = int(meta.get("log_time_offset_ns", "0"))
            self.jpeg_quality = int(meta["jpeg_quality"]) if "jpeg_quality" in meta else None
            self.jpeg_sampling = meta.get("jpeg_sampling", "420" if version < 2 else None)
            self.cameras = [
                CameraSpec(
                    c["name"],
                    int(c["width"]),
                    int(c["height"]),
                    np.asarray(c["intrinsics"], float),
                    np.asarray(c["cam2ego"], float),
                )
                for c in json.loads(meta["cameras"])
            ]
            self.info = EpisodeInfo(
                scenario=meta["scenario"],
                abilities=list(json.loads(meta["abilities"])),
                parameters=json.loads(meta["parameters"]),
                map_id=meta["map_id"],
                seed=int(meta["seed"]),
                route=np.asarray(json.loads(meta["route"]), float).reshape(-1, 2),
                route_lane_ids=[int(i) for i in json.loads(meta["route_lane_ids"])],
                cameras=self.cameras,
                software_version=meta["software_version"],
                outcome=dict(self._outcome or {}),
            )
        except (KeyError, ValueError, TypeError) as err:
            raise LogCorruptError(
                f"{self.path}: bad '{S.METADATA_EPISODE}' metadata: {err!r}"
            ) from err

    def _check_calibration(
        self, calib: dict[str, CameraCalibration], mounts: dict[str, np.ndarray]
    ) -> None:
        """Use the CRC-covered calibration; refuse (strict) metadata that disagrees with it."""
        for i, cam in enumerate(self.cameras):
            msg, mount = calib.get(cam.name), mounts.get(cam.name)
            problems = []
            K, size, T = cam.intrinsics, (cam.width, cam.height), cam.cam2ego
            if msg is not None:
                K_msg = np.asarray(msg.K, float).reshape(3, 3)
                if not np.array_equal(K_msg, cam.intrinsics):
                    problems.append(f"intrinsics {cam.intrinsics.tolist()} vs {K_msg.tolist()}")
                if (msg.width, msg.height) != size:
                    problems.append(f"size {size} vs {(msg.width, msg.height)}")
                K, size = K_msg, (int(msg.width), int(msg.height))
            if mount is not None:
                if not np.allclose(mount, cam.cam2ego, atol=1e-9):
                    problems.append(f"cam2ego {cam.cam2ego.tolist()} vs {mount.tolist()}")
                    T = mount  # the metadata's exact matrix when it agrees, else the checked one
            if msg is None or mount is None:
                what = " and ".join(
                    n for n, v in (("camera_info", msg), ("/tf_static", mount)) if v is None
                )
                if not self.recover:
                    raise LogCorruptError(
                        f"{self.path}: camera {cam.name} has no {what} message to check its "
                        f"calibration against"
                    )
                log.warning(
                    "%s: camera %s: no %s; unchecked metadata used", self.path, cam.name, what
                )
            if problems:
                msg_text = (
                    f"{self.path}: camera {cam.name}: the episode metadata disagrees with the "
                    f"CRC-checked calibration messages (metadata vs messages: "
                    f"{'; '.join(problems)})"
                )
                if not self.recover:
                    raise LogCorruptError(f"{msg_text}. {_RECOVER_HINT} (it uses the messages)")
                log.warning("%s; using the messages", msg_text)
            K = np.array(K, float)
            if self.schema_version < 2:  # v1: pixel corners at integers -> OpenCV pixel centres
                K[0, 2] -= 0.5
                K[1, 2] -= 0.5
            self.cameras[i] = CameraSpec(cam.name, size[0], size[1], K, np.asarray(T, float))
        self.info.cameras = self.cameras

    def _read_map(self, found: tuple[Attachment, bytes] | None) -> None:
        self.map_dict: dict | None = None
        self.map_schema_version: int | None = None
        if found is None:
            return
        record, raw = found
        try:
            if not attachment_crc_ok(raw):
                raise LogCorruptError(f"the '{record.name}' attachment fails its CRC check")
            blob = record.data
            if record.name == S.ATTACHMENT_MAP:
                import zstandard

                blob = zstandard.ZstdDecompressor().decompress(blob)
            parsed = json.loads(blob)
            self.map_dict = parsed.get("map")
            self.map_schema_version = int(parsed.get("schema_version", 0))
        except Exception as err:
            what = (
                f"{self.path}: damaged map attachment '{record.name}' ({type(err).__name__}: {err})"
            )
            if not self.recover:
                raise LogCorruptError(f"{what}. {_RECOVER_HINT} (without the map)") from err
            self.damage.append(Damage(0, f"map attachment '{record.name}' unreadable"))
            log.warning("%s; reading on without the map", what)
            self.map_dict = None

    def _collect_frames(self, groups: dict[int, dict[str, bytes]]) -> None:
        """Keep the frames with every message; the others (and the gaps) are lost."""
        image_topics = [S.camera_image_topic(c.name) for c in self.cameras]
        needed = set(image_topics) | set(S.FRAME_JSON_TOPICS) | {S.TOPIC_PLAN}
        if self.schema_version >= 2:
            needed.add(S.TOPIC_OBJECT_BOXES)
        self._needed = needed
        self._frames: list[tuple[int, dict[str, bytes]]] = []
        partial: list[int] = []
        seen: set[int] = set()
        for ts in sorted(groups):
            parts = groups[ts]
            if not parts.keys() & needed:
                continue  # static messages only
            index = None
            if S.TOPIC_EGO in parts:
                index = int(json.loads(parts[S.TOPIC_EGO])["frame_index"])
            if needed <= parts.keys():
                self._frames.append((ts, parts))
                seen.add(index)
            elif index is not None:
                partial.append(index)
        last = max([*seen, *partial], default=-1)
        total = self._num_frames if self._num_frames is not None else last + 1
        self.lost_frames = sorted(set(range(total)) - seen)
        if self._num_frames is not None and len(self._frames) != self._num_frames:
            if not self.damage:
                self.damage.append(
                    Damage(
                        0,
                        f"read {len(self._frames)} complete frames but the log says "
                        f"{self._num_frames}",
                    )
                )

    def describe_lost(self) -> str:
        """The lost frames in words: a count and index ranges, and whether the end is lost."""
        lost = self.lost_frames
        text = "none known" if not lost else f"{len(lost)} ({_ranges(lost)})"
        if self._outcome is None:
            text += "; the end of the file is lost (frames after the cut are unknown)"
        return text

    @property
    def num_frames(self) -> int | None:
        """Frames in the log (from its outcome record; None when that record is lost)."""
        return self._num_frames

    @property
    def num_recovered(self) -> int:
        """Frames that can be read (all of them for a complete log)."""
        return len(self._frames)

    # --- frames --------------------------------------------------------------------------------
    def frames(self) -> Iterator[Frame]:
        """Yield the readable frames in time order (images RGB uint8 ``[N_cam, H, W, 3]``)."""
        for ts, parts in self._frames:
            yield self._assemble(parts, ts)

    def _objects(self, parts: dict[str, bytes]) -> list[ObjectState]:
        states = json.loads(parts[S.TOPIC_OBJECTS])["objects"]
        if self.schema_version < 2:
            boxes = [
                (o["category"], o["kind"], o["center"], o["size"]) for o in states
            ]  # v1 kept the box in the JSON too
        else:
            boxes = []
            for ent in SceneUpdate.FromString(parts[S.TOPIC_OBJECT_BOXES]).entities:
                meta = {kv.key: kv.value for kv in ent.metadata}
                cube = ent.cubes[0]
                p, s = cube.pose.position, cube.size
                boxes.append((meta["class"], meta["kind"], [p.x, p.y, p.z], [s.x, s.y, s.z]))
            if len(boxes) != len(states):
                raise LogCorruptError(
                    f"{self.path}: {len(boxes)} boxes but {len(states)} object states in a frame"
                )
        return [
            ObjectState(
                track_id=int(o["track_id"]),
                category=cat,
                kind=kind,
                center=np.asarray(center, float),
                size=np.asarray(size, float),
                yaw=float(o["yaw"]),
                velocity=np.asarray(o["velocity"], float),
                is_static=bool(o.get("is_static", False)),
            )
            for o, (cat, kind, center, size) in zip(states, boxes, strict=True)
        ]

    def _assemble(self, parts: dict[str, bytes], ts: int) -> Frame:
        ego = json.loads(parts[S.TOPIC_EGO])
        cmd = json.loads(parts[S.TOPIC_COMMAND])
        plan = PosesInFrame.FromString(parts[S.TOPIC_PLAN])
        poses = [
            (
                p.position.x,
                p.position.y,
                S.yaw_from_quat(p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w),
            )
            for p in plan.poses
        ]
        images = None
        if self.decode_images:
            c0 = self.cameras[0]
            images = np.empty((len(self.cameras), c0.height, c0.width, 3), np.uint8)
            for i, cam in enumerate(self.cameras):
                topic = S.camera_image_topic(cam.name)
                data = CompressedImage.FromString(parts[topic]).data
                bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                if bgr is None or bgr.shape != images.shape[1:]:
                    raise LogCorruptError(
                        f"{self.path}: {topic} at {ts} ns is not a decodable JPEG"
                    )
                images[i] = bgr[..., ::-1]
        return Frame(
            timestamp_ns=int(ts) - self.log_time_offset_ns,
            index=int(ego["frame_index"]),
            ego=EgoState(
                pose=np.asarray(ego["pose"], float),
                speed=float(ego["speed"]),
                velocity=np.asarray(ego["velocity"], float),
                acceleration=np.asarray(ego["acceleration"], float),
                yaw_rate=float(ego["yaw_rate"]),
                steer_angle=float(ego.get("steer_angle", 0.0)),
            ),
            command=int(cmd["command"]),
            navsim_command=int(cmd["navsim_command"]),
            objects=self._objects(parts),
            traffic_lights=[
                TrafficLightState(
                    light_id=int(t["light_id"]),
                    state=t["state"],
                    position=np.asarray(t["position"], float),
                    lane_connector_ids=[int(i) for i in t.get("lane_connector_ids", [])],
                    stop_line=None
                    if t.get("stop_line") is None
                    else np.asarray(t["stop_line"], float),
                )
                for t in json.loads(parts[S.TOPIC_TRAFFIC_LIGHTS])["lights"]
            ],
            expert_plan=np.asarray(poses, float).reshape(-1, 3),
            control=json.loads(parts[S.TOPIC_CONTROL]),
            images=images,
        )


def _ranges(indices: list[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``"0-2, 5"``."""
    out, start = [], None
    for i, v in enumerate(indices):
        if start is None:
            start = v
        if i + 1 == len(indices) or indices[i + 1] != v + 1:
            out.append(str(start) if start == v else f"{start}-{v}")
            start = None
    return ", ".join(out)


def frame_to_tensordict(frame: Frame, cameras: list[CameraSpec]) -> TensorDict:
    """A frame as the contract's observation keys (unbatched) plus bookkeeping.

    Args:
        frame: a frame with images ``[N_cam, H, W, 3]`` RGB uint8.
        cameras: the rig the images come from (intrinsics, ``cam2ego``), in image order.

    Returns:
        TensorDict with ``obs.images`` uint8 ``[N_cam, 3, H, W]``, ``obs.intrinsics``
        ``[N_cam, 3, 3]``, ``obs.cam2ego`` ``[N_cam, 4, 4]``, ``obs.ego.{speed, velocity,
        acceleration, yaw_rate}``, one-hot ``obs.command`` ``[6]`` and ``obs.navsim_command``
        ``[4]``, ``obs.ego2world`` ``[4, 4]``, ``is_init`` ``[1]``, ``frame`` and ``timestamp``.
    """
    if frame.images is None:
        raise LogError(f"frame {frame.index} has no images (read the log with decode_images=True)")
    if len(cameras) != len(frame.images):
        raise LogError(
            f"frame {frame.index}: {len(frame.images)} images but {len(cameras)} cameras"
        )
    import torch  # here, not at module level: collection workers read logs without torch
    from tensordict import TensorDict

    ego = frame.ego
    command = torch.zeros(len(K.CARLA_COMMANDS), dtype=torch.bool)
    command[int(frame.command)] = True
    navsim = torch.zeros(len(K.NAVSIM_COMMANDS), dtype=torch.bool)
    navsim[int(frame.navsim_command)] = True
    f32 = lambda a: torch.as_tensor(np.asarray(a, np.float32))  # noqa: E731
    td = TensorDict(batch_size=[])
    td[K.OBS_IMAGES] = torch.from_numpy(np.ascontiguousarray(frame.images.transpose(0, 3, 1, 2)))
    td[K.OBS_INTRINSICS] = f32(np.stack([c.intrinsics for c in cameras]))
    td[K.OBS_CAM2EGO] = f32(np.stack([c.cam2ego for c in cameras]))
    td[K.OBS_EGO_SPEED] = f32([ego.speed])
    td[K.OBS_EGO_VELOCITY] = f32(ego.velocity)
    td[K.OBS_EGO_ACCELERATION] = f32(ego.acceleration)
    td[K.OBS_EGO_YAW_RATE] = f32([ego.yaw_rate])
    td[K.OBS_COMMAND] = command
    td[K.OBS_NAVSIM_COMMAND] = navsim
    td[K.OBS_EGO2WORLD] = f32(se2_to_se3(np.asarray(ego.pose, np.float64)))
    td[K.IS_INIT] = torch.tensor([frame.index == 0])
    td[K.FRAME] = torch.tensor(int(frame.index), dtype=torch.int64)
    td[K.TIMESTAMP] = torch.tensor(int(frame.timestamp_ns), dtype=torch.int64)
    return td
