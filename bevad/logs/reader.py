"""Read episode logs back: info, map, cameras and frames, and frames as contract TensorDicts.

:class:`LogReader` checks the file first (magic bytes, footer, summary) and raises a
:class:`LogError` naming the file and what is wrong. Frames are read in one streaming pass, chunk
by chunk, so ``LogReader(path, recover=True)`` can still yield every intact frame of a truncated
or partly corrupt log (it stops at the first damaged record; the frame it was in is dropped).

Examples:
    >>> import tempfile, pathlib
    >>> from bevad.logs.testing import synthetic_episode
    >>> from bevad.logs.writer import write_episode
    >>> info, frames = synthetic_episode(num_frames=2, width=32, height=16)
    >>> path = write_episode(pathlib.Path(tempfile.mkdtemp()) / "ep.mcap", info, frames, {})
    >>> reader = LogReader(path)
    >>> reader.info.scenario, reader.num_frames
    ('SyntheticStraight', 2)
    >>> td = frame_to_tensordict(next(reader.frames()), reader.cameras)
    >>> tuple(td["obs", "images"].shape)
    (6, 3, 16, 32)
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from tensordict import TensorDict

from bevad.geometry import se2_to_se3
from bevad.logs import schema as S
from bevad.world.types import (
    CameraSpec,
    EgoState,
    EpisodeInfo,
    Frame,
    ObjectState,
    TrafficLightState,
)
from tensordict_specs import keys as K

__all__ = ["LogCorruptError", "LogError", "LogReader", "LogTruncatedError", "frame_to_tensordict"]

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"


class LogError(ValueError):
    """A log cannot be read as asked (names the file and what is wrong)."""


class LogTruncatedError(LogError):
    """The log ends early (no footer/summary, or a record cut short)."""


class LogCorruptError(LogError):
    """The file is not an MCAP episode log, or a record is damaged."""


_RECOVER_HINT = "LogReader(path, recover=True) yields the intact frames"


class LogReader:
    """One episode log.

    Args:
        path: the ``.mcap`` file.
        recover: accept a truncated or damaged file and read what is intact (``info.outcome``
            is empty when the end of the file is lost).
        decode_images: decode the JPEG images into ``Frame.images``; off, ``Frame.images`` is None.

    Raises:
        LogError: the file is missing; :class:`LogCorruptError` when it is not an MCAP episode
            log; :class:`LogTruncatedError` when it has no footer and ``recover`` is off.
    """

    def __init__(
        self, path: str | Path, *, recover: bool = False, decode_images: bool = True
    ) -> None:
        self.path = Path(path)
        self.recover = recover
        self.decode_images = decode_images
        if not self.path.is_file():
            raise LogError(f"log file not found: {self.path}")
        size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            head = f.read(len(MAGIC))
            f.seek(max(size - len(MAGIC), 0))
            tail = f.read(len(MAGIC))
        if head != MAGIC:
            raise LogCorruptError(
                f"{self.path} is not an MCAP file: it starts with {head[:8]!r}, not the MCAP magic "
                f"bytes (a corrupt or foreign file; re-collect the episode)"
            )
        self.complete = False
        self._outcome: dict[str, Any] | None = None
        self._num_frames: int | None = None
        if tail == MAGIC and size > 2 * len(MAGIC):
            self._read_summary()
        if not self.complete and not recover:
            raise LogTruncatedError(
                f"{self.path} is truncated: it has no valid footer/summary ({size} bytes; an "
                f"interrupted write?). {_RECOVER_HINT}"
            )
        self._read_header()

    # --- file-level facts ----------------------------------------------------------------------
    def _read_summary(self) -> None:
        try:
            with open(self.path, "rb") as f:
                reader = make_reader(f)
                summary = reader.get_summary()
                if summary is None or summary.statistics is None:
                    return
                for m in reader.iter_metadata():
                    if m.name == S.METADATA_OUTCOME:
                        self._outcome = json.loads(m.metadata["outcome"])
                        self._num_frames = int(m.metadata["num_frames"])
        except (McapError, ValueError, KeyError, OSError, EOFError) as err:
            if not self.recover:
                raise LogCorruptError(
                    f"{self.path}: damaged summary section: {err}. {_RECOVER_HINT}"
                ) from err
            return
        self.complete = self._outcome is not None

    def _records(self) -> Iterator[Any]:
        """Stream every record in file order; damage raises :class:`LogError` (or stops, recovering)."""
        with open(self.path, "rb") as f:
            stream = StreamReader(f, validate_crcs=True)
            it = stream.records
            while True:
                try:
                    record = next(it)
                except StopIteration:
                    return
                except Exception as err:  # the mcap library raises many types on damage
                    where = f"{self.path} at byte {f.tell()}"
                    if self.recover:
                        log.warning("%s: stopped reading, %s: %s", where, type(err).__name__, err)
                        return
                    raise LogTruncatedError(
                        f"{where}: damaged or cut record ({type(err).__name__}: {err}). {_RECOVER_HINT}"
                    ) from err
                yield record

    def _read_header(self) -> None:
        meta, map_blob = None, None
        for record in self._records():
            if isinstance(record, Metadata) and record.name == S.METADATA_EPISODE:
                meta = record.metadata
            elif isinstance(record, Attachment) and record.name == S.ATTACHMENT_MAP:
                map_blob = record.data
            elif isinstance(record, Message):
                break  # the writer puts metadata and the map before any message
        if meta is None:
            raise LogCorruptError(
                f"{self.path} has no '{S.METADATA_EPISODE}' metadata: not a bevad episode log"
            )
        version = int(meta.get("schema_version", "0"))
        if version > S.SCHEMA_VERSION:
            raise LogError(
                f"{self.path} uses log schema version {version}, newer than this reader's "
                f"{S.SCHEMA_VERSION}: upgrade bevad"
            )
        self.schema_version = version
        try:
            cams = json.loads(meta["cameras"])
            self.cameras = [
                CameraSpec(
                    c["name"],
                    int(c["width"]),
                    int(c["height"]),
                    np.asarray(c["intrinsics"], float),
                    np.asarray(c["cam2ego"], float),
                )
                for c in cams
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
        self.map_dict: dict | None = None
        self.map_schema_version: int | None = None
        if map_blob is not None:
            blob = json.loads(map_blob)
            self.map_dict = blob.get("map")
            self.map_schema_version = int(blob.get("schema_version", 0))

    @property
    def num_frames(self) -> int | None:
        """Frames in the log (from its outcome record; None for an incomplete log)."""
        return self._num_frames

    # --- frames --------------------------------------------------------------------------------
    def frames(self) -> Iterator[Frame]:
        """Yield the log's frames in time order (images RGB uint8 ``[N_cam, H, W, 3]``)."""
        image_topics = {S.camera_image_topic(c.name): i for i, c in enumerate(self.cameras)}
        needed = set(image_topics) | set(S.FRAME_JSON_TOPICS) | {S.TOPIC_PLAN}
        channels: dict[int, str] = {}
        current: dict[str, bytes] = {}
        current_ts: int | None = None
        count = 0
        for record in self._records():
            if isinstance(record, Channel):
                channels[record.id] = record.topic
                continue
            if not isinstance(record, Message):
                continue
            topic = channels.get(record.channel_id)
            if topic not in needed:
                continue
            if current_ts is not None and record.log_time != current_ts:
                frame = self._assemble(current, current_ts, image_topics, needed)
                if frame is not None:
                    count += 1
                    yield frame
                current = {}
            current_ts = record.log_time
            current[topic] = record.data
        if current_ts is not None:
            frame = self._assemble(current, current_ts, image_topics, needed)
            if frame is not None:
                count += 1
                yield frame
        if self.complete and self._num_frames is not None and count != self._num_frames:
            msg = f"{self.path}: read {count} complete frames but the log says {self._num_frames}"
            if not self.recover:
                raise LogCorruptError(msg)
            log.warning("%s (recovered the intact ones)", msg)

    def _assemble(self, parts, ts, image_topics, needed) -> Frame | None:
        missing = needed - set(parts)
        if missing:
            msg = f"{self.path}: frame at {ts} ns lacks {sorted(missing)}"
            if self.recover:
                log.warning("%s; dropped", msg)
                return None
            raise LogCorruptError(msg)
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
            for topic, i in image_topics.items():
                data = CompressedImage.FromString(parts[topic]).data
                bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                if bgr is None or bgr.shape != images.shape[1:]:
                    raise LogCorruptError(
                        f"{self.path}: {topic} at {ts} ns is not a decodable JPEG"
                    )
                images[i] = bgr[..., ::-1]
        return Frame(
            timestamp_ns=int(ts),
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
            objects=[
                ObjectState(
                    track_id=int(o["track_id"]),
                    category=o["category"],
                    kind=o["kind"],
                    center=np.asarray(o["center"], float),
                    size=np.asarray(o["size"], float),
                    yaw=float(o["yaw"]),
                    velocity=np.asarray(o["velocity"], float),
                    is_static=bool(o.get("is_static", False)),
                )
                for o in json.loads(parts[S.TOPIC_OBJECTS])["objects"]
            ],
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
