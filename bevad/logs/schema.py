"""The episode log schema: topics, frame ids, message types and the JSON schemas of our messages.

One MCAP file per episode. Foxglove protobuf schemas (``foxglove.*``) carry what Foxglove can show;
JSON-schema channels carry the exact values the reader rebuilds a
:class:`~bevad.logs.records.Frame` from. Every message of a frame has ``log_time = publish_time =``
the frame's ``timestamp_ns``; static messages are written at the first frame's time.

=============================  ============================  ====================================
topic                          schema                        content
=============================  ============================  ====================================
/camera/<CAM>/image_compressed foxglove.CompressedImage      JPEG (4:4:4), frame_id <CAM>, every frame
/camera/<CAM>/camera_info      foxglove.CameraCalibration    K, P, size; first frame, then 1 Hz
/tf_static                     foxglove.FrameTransforms      base_link -> <CAM> mounts; with camera_info
/tf                            foxglove.FrameTransforms      map -> base_link ego pose (rear axle)
/objects/boxes                 foxglove.SceneUpdate          one cube per object (id=track, class, kind)
/objects/state                 bevad.ObjectStates (JSON)     track id, yaw, velocity, static flag
/ego/state                     bevad.EgoState (JSON)         pose, speed, velocity, accel, yaw rate
/ego/box                       foxglove.SceneUpdate          the ego's box in base_link, once
/ego/command                   bevad.Command (JSON)          CARLA and NAVSIM commands
/traffic_lights                bevad.TrafficLights (JSON)    state, head, connectors, stop line
/traffic_lights/marker         foxglove.SceneUpdate          a sphere per head in its state's colour
/map/marker                    foxglove.SceneUpdate          map areas, markings, lane centres; once
/route                         bevad.Route (JSON)            route polyline and lane ids, once
/route/marker                  foxglove.SceneUpdate          the route as a line, once
/expert/plan                   foxglove.PosesInFrame         expert poses in base_link, 0.2 s apart
/expert/control                bevad.Control (JSON)          steer, throttle, brake[, steer_noise]
=============================  ============================  ====================================

Metadata records: ``episode`` (scenario, abilities, parameters, map id, seed, software version,
cameras, schema version, JPEG quality and chroma sampling, the log-time offset; written first so a
truncated log keeps it) and ``outcome`` (written last). Attachment ``map.json.zst``: zstd-compressed
``{"schema_version", "map_id", "map"}`` (version 1: uncompressed ``map.json``).

Times: ``log_time = log_time_offset_ns + Frame.timestamp_ns``; the offset (episode metadata) puts
the log at a real, per-episode date (:func:`log_time_offset_ns`) and the reader subtracts it.
Chunks: one per :data:`FRAMES_PER_CHUNK` frames, so damage costs about a second of frames.
Calibration: the reader takes it from the CRC-covered ``camera_info`` and ``/tf_static``
messages and refuses a log whose (unchecked) ``episode`` metadata disagrees.

Version history: 1 (first logs); 2 (4:4:4 JPEG, 1 s chunks, data CRC, boxes only in
``/objects/boxes``, compressed map, epoch times, OpenCV pixel-centre intrinsics ``cx = W/2 - 0.5``;
the reader shifts version-1 intrinsics by -0.5 px).
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

__all__ = [
    "ATTACHMENT_MAP",
    "ATTACHMENT_MAP_V1",
    "FRAMES_PER_CHUNK",
    "LOG_EPOCH_NS",
    "CAMERA_IMAGE",
    "CAMERA_INFO",
    "FRAME_BASE",
    "FRAME_MAP",
    "JSON_SCHEMAS",
    "METADATA_EPISODE",
    "METADATA_OUTCOME",
    "SCHEMA_VERSION",
    "TOPIC_COMMAND",
    "TOPIC_CONTROL",
    "TOPIC_EGO",
    "TOPIC_EGO_BOX",
    "TOPIC_MAP_MARKER",
    "TOPIC_OBJECTS",
    "TOPIC_OBJECT_BOXES",
    "TOPIC_PLAN",
    "TOPIC_ROUTE",
    "TOPIC_ROUTE_MARKER",
    "TOPIC_TF",
    "TOPIC_TF_STATIC",
    "TOPIC_TRAFFIC_LIGHTS",
    "TOPIC_TRAFFIC_LIGHT_MARKERS",
    "camera_image_topic",
    "camera_info_topic",
    "channel_topics",
    "dumps",
    "log_time_offset_ns",
    "quat_from_yaw",
    "yaw_from_quat",
]

#: bump when a topic, field or meaning changes; the reader refuses newer major versions.
SCHEMA_VERSION = 2

#: frames per MCAP chunk (1 s at 10 Hz): a damaged chunk loses about a second of frames
FRAMES_PER_CHUNK = 10

#: 2026-01-01T00:00:00Z, the first log date; episodes are spread over minutes after it by seed
LOG_EPOCH_NS = 1_767_225_600 * 1_000_000_000
_EPOCH_SLOTS = 1_000_000  # one minute apart: about 1.9 years of distinct start minutes

FRAME_MAP = "map"
FRAME_BASE = "base_link"

CAMERA_IMAGE = "/camera/{name}/image_compressed"
CAMERA_INFO = "/camera/{name}/camera_info"
TOPIC_TF_STATIC = "/tf_static"
TOPIC_TF = "/tf"
TOPIC_OBJECT_BOXES = "/objects/boxes"
TOPIC_EGO_BOX = "/ego/box"
TOPIC_TRAFFIC_LIGHT_MARKERS = "/traffic_lights/marker"
TOPIC_MAP_MARKER = "/map/marker"
TOPIC_OBJECTS = "/objects/state"
TOPIC_EGO = "/ego/state"
TOPIC_COMMAND = "/ego/command"
TOPIC_TRAFFIC_LIGHTS = "/traffic_lights"
TOPIC_ROUTE = "/route"
TOPIC_ROUTE_MARKER = "/route/marker"
TOPIC_PLAN = "/expert/plan"
TOPIC_CONTROL = "/expert/control"

METADATA_EPISODE = "episode"
METADATA_OUTCOME = "outcome"
ATTACHMENT_MAP = "map.json.zst"
ATTACHMENT_MAP_V1 = "map.json"

#: the per-frame JSON topics the reader needs to rebuild a Frame
FRAME_JSON_TOPICS = (TOPIC_EGO, TOPIC_COMMAND, TOPIC_OBJECTS, TOPIC_TRAFFIC_LIGHTS, TOPIC_CONTROL)


def channel_topics(camera_names: list[str]) -> list[str]:
    """Every topic in the writer's registration order: channel ``i + 1`` carries topic ``i``.

    The order is part of the schema (version 2), so a reader can map channel ids to topics
    even when the chunk that held the channel records is lost and the summary is cut off.
    """
    cams = [t for name in camera_names for t in (camera_image_topic(name), camera_info_topic(name))]
    scene = [TOPIC_OBJECT_BOXES, TOPIC_EGO_BOX, TOPIC_TRAFFIC_LIGHT_MARKERS, TOPIC_MAP_MARKER]
    return [*cams, TOPIC_TF_STATIC, TOPIC_TF, *scene, TOPIC_ROUTE_MARKER, TOPIC_PLAN, *JSON_TOPICS]


def log_time_offset_ns(seed: int) -> int:
    """The log-time offset of an episode: :data:`LOG_EPOCH_NS` plus a minute slot per seed.

    Deterministic (the same episode gives the same bytes) and distinct for seeds that differ
    modulo 10**6.

    Examples:
        >>> log_time_offset_ns(0) == LOG_EPOCH_NS, log_time_offset_ns(3) - log_time_offset_ns(2)
        (True, 60000000000)
    """
    return LOG_EPOCH_NS + (int(seed) % _EPOCH_SLOTS) * 60 * 1_000_000_000


def camera_image_topic(name: str) -> str:
    """``/camera/<name>/image_compressed``."""
    return CAMERA_IMAGE.format(name=name)


def camera_info_topic(name: str) -> str:
    """``/camera/<name>/camera_info``."""
    return CAMERA_INFO.format(name=name)


def _vec(n: int | None = None) -> dict:
    out: dict[str, Any] = {"type": "array", "items": {"type": "number"}}
    if n is not None:
        out["minItems"] = out["maxItems"] = n
    return out


#: version 2: the box (centre, size) and class live in ``/objects/boxes``; this keeps the rest
_OBJECT = {
    "type": "object",
    "properties": {
        "track_id": {"type": "integer"},
        "yaw": {"type": "number"},
        "velocity": _vec(2),
        "is_static": {"type": "boolean"},
    },
    "required": ["track_id", "yaw", "velocity"],
}

#: schema name -> JSON schema (draft 2020-12) of each custom message
JSON_SCHEMAS: dict[str, dict] = {
    "bevad.EgoState": {
        "type": "object",
        "properties": {
            "frame_index": {"type": "integer"},
            "pose": _vec(3),
            "speed": {"type": "number"},
            "velocity": _vec(2),
            "acceleration": _vec(2),
            "yaw_rate": {"type": "number"},
            "steer_angle": {"type": "number"},
        },
        "required": ["frame_index", "pose", "speed", "velocity", "acceleration", "yaw_rate"],
    },
    "bevad.Command": {
        "type": "object",
        "properties": {
            "command": {"type": "integer"},
            "command_name": {"type": "string"},
            "navsim_command": {"type": "integer"},
            "navsim_command_name": {"type": "string"},
        },
        "required": ["command", "navsim_command"],
    },
    "bevad.ObjectStates": {
        "type": "object",
        "properties": {"objects": {"type": "array", "items": _OBJECT}},
        "required": ["objects"],
    },
    "bevad.TrafficLights": {
        "type": "object",
        "properties": {
            "lights": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "light_id": {"type": "integer"},
                        "state": {"enum": ["red", "yellow", "green"]},
                        "position": _vec(3),
                        "lane_connector_ids": {"type": "array", "items": {"type": "integer"}},
                        "stop_line": {"type": ["array", "null"]},
                    },
                    "required": ["light_id", "state", "position"],
                },
            }
        },
        "required": ["lights"],
    },
    "bevad.Route": {
        "type": "object",
        "properties": {
            "points": {"type": "array", "items": _vec(2)},
            "lane_ids": {"type": "array", "items": {"type": "integer"}},
        },
        "required": ["points", "lane_ids"],
    },
    "bevad.Control": {
        "type": "object",
        "properties": {
            "steer": {"type": "number"},
            "throttle": {"type": "number"},
            "brake": {"type": "number"},
        },
        "required": ["steer", "throttle", "brake"],
    },
}

#: JSON topic -> schema name
JSON_TOPICS = {
    TOPIC_EGO: "bevad.EgoState",
    TOPIC_COMMAND: "bevad.Command",
    TOPIC_OBJECTS: "bevad.ObjectStates",
    TOPIC_TRAFFIC_LIGHTS: "bevad.TrafficLights",
    TOPIC_ROUTE: "bevad.Route",
    TOPIC_CONTROL: "bevad.Control",
}


def _plain(value: Any) -> Any:
    """numpy scalars/arrays -> JSON-able Python values (floats keep every bit via repr)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def dumps(value: Any) -> bytes:
    """Deterministic compact JSON (sorted keys) of ``value``; numpy values are converted.

    Examples:
        >>> dumps({"b": np.float64(0.1), "a": np.arange(2)})
        b'{"a":[0,1],"b":0.1}'
    """
    return json.dumps(
        _plain(value), sort_keys=True, separators=(",", ":"), allow_nan=False
    ).encode()


def quat_from_yaw(yaw: float) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` quaternion of a rotation by ``yaw`` about z."""
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


def yaw_from_quat(x: float, y: float, z: float, w: float) -> float:
    """Yaw of a quaternion (z-axis part), in ``[-pi, pi]``.

    Examples:
        >>> round(yaw_from_quat(*quat_from_yaw(1.25)), 12)
        1.25
    """
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` unit quaternion of a ``[3, 3]`` rotation (Shepperd's method)."""
    R = np.asarray(R, float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = (
            0.25 * s,
            (R[2, 1] - R[1, 2]) / s,
            (R[0, 2] - R[2, 0]) / s,
            (R[1, 0] - R[0, 1]) / s,
        )
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        w, x, y, z = (
            (R[2, 1] - R[1, 2]) / s,
            0.25 * s,
            (R[0, 1] + R[1, 0]) / s,
            (R[0, 2] + R[2, 0]) / s,
        )
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        w, x, y, z = (
            (R[0, 2] - R[2, 0]) / s,
            (R[0, 1] + R[1, 0]) / s,
            0.25 * s,
            (R[1, 2] + R[2, 1]) / s,
        )
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        w, x, y, z = (
            (R[1, 0] - R[0, 1]) / s,
            (R[0, 2] + R[2, 0]) / s,
            (R[1, 2] + R[2, 1]) / s,
            0.25 * s,
        )
    return (float(x), float(y), float(z), float(w))
