"""Scoring scenes from the built-in world: its maps (``RoadMap``) and its MCAP episode logs.

This is the bevad side of the bridge to :mod:`navsim_adapter` (which never imports the world):
``navsim_adapter.scene_io.load_scenes`` reaches :func:`scenes_from_log` for ``.mcap`` files
through the ``bevad.scene_readers`` entry point, as it reaches BevAD checkpoints through
``bevad.planner_loaders`` (:mod:`bevad.navsim_planner`).

A world log has 10 Hz frames. The scene at frame ``i`` uses frames ``i-15, i-10, i-5, i`` as the
2 Hz history (agent input, EPDMS HC), ``i+5 ... i+40`` as the logged 8-pose future, and
``i ... i+50`` directly as the 51-step 10 Hz observation (NAVSIM interpolates 2 Hz annotations to
10 Hz; the world already has 10 Hz boxes, so no interpolation is needed). Traffic-light states
are taken at 10 Hz too. Scenes start every ``stride`` frames (5 = NAVSIM's 0.5 s ``navtest``).

Examples:
    >>> from shapely.geometry import box
    >>> nuplan_type("static_object", "cone"), nuplan_type("bike", "cyclist")
    ('traffic_cone', 'bicycle')
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bevad.geometry import route_ahead, world_to_local_poses
from bevad.logs.reader import LogError, LogReader, skip_message
from bevad.world.lane_graph import MAP_LAYERS, RoadMap
from bevad.world.maps import make_map
from navsim_adapter.map_api import MapAPI
from navsim_adapter.scene import AgentInput, EgoInit, Observation, Scene
from tensordict_specs import keys as K

__all__ = ["map_api_from_roadmap", "nuplan_type", "scenes_from_frames", "scenes_from_log"]

log = logging.getLogger(__name__)

HISTORY = (-15, -10, -5, 0)
FUTURE = tuple(range(5, 41, 5))
OBS_STEPS = 51

_STATIC_KIND = {"cone": "traffic_cone", "barrier": "barrier", "construction": "czone_sign"}


def nuplan_type(category: str, kind: str) -> str | None:
    """World category/kind -> nuPlan tracked-object type; None for signs and lights."""
    if category == "vehicle":
        return "vehicle"
    if category == "bike":
        return "bicycle"
    if category == "person":
        return "pedestrian"
    if category == "static_object":
        return _STATIC_KIND.get(kind, "generic_object")
    return None


def map_api_from_roadmap(road_map) -> MapAPI:
    """A :class:`MapAPI` over a world ``bevad.world.lane_graph.RoadMap``."""
    layers = {}
    for layer in MAP_LAYERS:
        ids, polys, _ = road_map.layer(layer)
        layers[layer] = {str(i): p for i, p in zip(ids, polys, strict=True)}
    lanes = road_map.lanes
    return MapAPI(
        road_map.map_id,
        layers,
        baselines={str(i): ln.line for i, ln in lanes.items()},
        parents={str(i): str(ln.roadblock_id) for i, ln in lanes.items()},
        successors={str(i): [str(s) for s in ln.successors] for i, ln in lanes.items()},
        speed_limits={str(i): ln.speed_limit for i, ln in lanes.items()},
    )


@functools.lru_cache(maxsize=8)
def _builtin_map_api(map_id: str) -> MapAPI:
    return map_api_from_roadmap(make_map(map_id))


def _one_hot(index: int, n: int = 4) -> np.ndarray:
    out = np.zeros(n, dtype=np.int64)
    out[int(index) if 0 <= int(index) < n else n - 1] = 1
    return out


def _observation(frames: Sequence) -> Observation:
    """Boxes of every non-sign object over ``frames`` (10 Hz)."""
    order: dict[int, int] = {}
    meta: list[tuple[str, np.ndarray]] = []
    for f in frames:
        for o in f.objects:
            typ = nuplan_type(o.category, o.kind)
            if typ is not None and o.track_id not in order:
                order[o.track_id] = len(order)
                meta.append((typ, np.asarray(o.size[:2], dtype=np.float64)))  # first-seen size
    n, t = len(order), len(frames)
    xy = np.zeros((t, n, 2))
    heading = np.zeros((t, n))
    vel = np.zeros((t, n, 2))
    present = np.zeros((t, n), dtype=bool)
    for k, f in enumerate(frames):
        for o in f.objects:
            j = order.get(o.track_id)
            if j is None:
                continue
            xy[k, j] = o.center[:2]
            heading[k, j] = o.yaw
            vel[k, j] = o.velocity[:2]
            present[k, j] = True
    return Observation(
        tokens=[str(tid) for tid in order],
        types=[m[0] for m in meta],
        size=np.stack([m[1] for m in meta]) if meta else np.zeros((0, 2)),
        xy=xy,
        heading=heading,
        velocity=vel,
        present=present,
    )


def _lights(frames: Sequence) -> tuple[list[str], np.ndarray]:
    ids: dict[int, int] = {}
    for f in frames:
        for tl in f.traffic_lights:
            for c in tl.lane_connector_ids:
                ids.setdefault(int(c), len(ids))
    red = np.zeros((len(frames), len(ids)), dtype=bool)
    for k, f in enumerate(frames):
        for tl in f.traffic_lights:
            for c in tl.lane_connector_ids:
                red[k, ids[int(c)]] |= tl.state == "red"
    return [str(i) for i in ids], red


def scenes_from_frames(
    frames: Sequence,
    info,
    map_api: MapAPI,
    log_name: str,
    *,
    stride: int = 5,
    cameras: Sequence | None = None,
    pulse_free: bool = False,
) -> list[Scene]:
    """Scenes of one episode's 10 Hz ``bevad.logs.records.Frame`` list.

    Args:
        frames: the episode's frames in time order.
        info: its ``EpisodeInfo`` (route, route lane ids).
        map_api: the episode's map.
        log_name: prefix of the scene tokens (``<log_name>_<frame index>``).
        stride: frames between scene starts.
        cameras: the rig (``CameraSpec`` list); with images, the agent input's sensor payload
            then carries the calibration and the CARLA command too, as a camera planner needs.
        pulse_free: keep only scenes whose current frame and 4 s logged future are free of the
            steering pulses of a perturbed collection (``control["steer_noise"]``), as the
            training targets are (``bevad.data.targets``): a planner fitted on scenes, such as
            the ego-status MLP, then learns the expert's driving and not the pulses.

    Returns:
        Scenes for every frame with 1.5 s of history and 5 s of future.
    """
    scenes: list[Scene] = []
    centerline = np.asarray(info.route, dtype=np.float64).reshape(-1, 2)
    route = _route_lanes(map_api, info.route_lane_ids)
    tokens: dict[int, str] = {}
    pulsed = np.array([f.control.get("steer_noise", 0.0) != 0.0 for f in frames], dtype=bool)
    for i in range(-HISTORY[0], len(frames) - (OBS_STEPS - 1), stride):
        if pulse_free and pulsed[i : i + FUTURE[-1] + 1].any():
            continue
        cur = frames[i]
        pose = np.asarray(cur.ego.pose, dtype=np.float64)
        hist = [frames[i + d] for d in HISTORY]
        hist_poses = np.stack([np.asarray(f.ego.pose, float) for f in hist])
        future = np.stack([np.asarray(frames[i + d].ego.pose, float) for d in FUTURE])
        dyn = np.stack([np.r_[f.ego.velocity[:2], f.ego.acceleration[:2]] for f in hist])
        window = frames[i : i + OBS_STEPS]
        light_ids, red = _lights(window[:41])
        token = f"{log_name}_{cur.index:05d}"
        tokens[i] = token
        agent_input = AgentInput(
            ego_poses=world_to_local_poses(hist_poses, pose),
            velocities=dyn[:, :2].copy(),
            accelerations=dyn[:, 2:].copy(),
            commands=np.stack([_one_hot(f.navsim_command) for f in hist]),
            cameras=_sensors(cur, cameras, centerline),
        )
        scenes.append(
            Scene(
                token=token,
                log_name=log_name,
                map_api=map_api,
                ego=EgoInit(
                    pose, np.asarray(cur.ego.velocity[:2]), np.asarray(cur.ego.acceleration[:2])
                ),
                human_future=world_to_local_poses(future, pose),
                observation=_observation(window),
                route_lane_ids=route,
                centerline=centerline,
                command=_one_hot(cur.navsim_command),
                traffic_light_ids=light_ids,
                traffic_light_red=red,
                human_past=hist_poses,
                human_past_dynamics=dyn,
                agent_input=agent_input,
                timestamp_us=int(cur.timestamp_ns // 1000),
                previous_token=tokens.get(i - 5),
            )
        )
    return scenes


def _route_lanes(map_api: MapAPI, lane_ids: Sequence[int]) -> list[str]:
    """NAVSIM's on-route lanes: every lane and connector of the route's roadblocks.

    NAVSIM's ``route_lane_ids`` are the interior edges of the route's roadblocks and roadblock
    connectors (as :func:`navsim_adapter.openscene.route_lane_ids` builds them for OpenScene),
    not just the lanes the ego follows: passing in a same-direction lane is not "oncoming".
    """
    blocks = list(dict.fromkeys(map_api.parents.get(str(i), "") for i in lane_ids))
    if "" in blocks:
        missing = [i for i in lane_ids if str(i) not in map_api.parents]
        raise ValueError(f"route lanes {missing[:5]} are not in map {map_api.name!r}")
    return [lane for rb in blocks for lane in map_api.children(rb)]


def _sensors(frame, cameras: Sequence | None, route: np.ndarray) -> dict | None:
    """The agent input's sensor payload: images, and calibration when the rig is known (with
    the CARLA command, speed, yaw rate and the route ahead as the closed-loop env gives them)."""
    if frame.images is None:
        return None
    out = {"images": frame.images}
    if cameras is not None:
        if len(route) >= 2:
            pose = np.asarray(frame.ego.pose, np.float64)
            out["route"] = route_ahead(route, pose, K.ROUTE_POINTS, K.ROUTE_SPACING)
        out["intrinsics"] = np.stack([c.intrinsics for c in cameras]).astype(np.float32)
        out["cam2ego"] = np.stack([c.cam2ego for c in cameras]).astype(np.float32)
        out["carla_command"] = int(frame.command)
        out["speed"] = float(frame.ego.speed)
        out["yaw_rate"] = float(frame.ego.yaw_rate)
    return out


def scenes_from_log(
    path: str | Path, *, stride: int = 5, cameras: bool = False, pulse_free: bool = False
) -> list[Scene]:
    """Scenes of one world MCAP log (``bevad.logs.reader.LogReader``).

    The map comes from the log's map attachment, else from the built-in map named by
    ``info.map_id``. ``cameras=True`` keeps the decoded images in the agent input;
    ``pulse_free`` is :func:`scenes_from_frames`'s. A log that
    cannot be read (damaged, cut, not a log) gives no scenes and the warning ``bevad convert``
    gives for it, so one bad log does not stop scoring the others.
    """
    try:
        reader = LogReader(path, decode_images=cameras)
    except LogError as err:
        log.warning(skip_message(path, err))
        return []
    if reader.map_dict is not None:
        map_api = map_api_from_roadmap(RoadMap.from_dict(reader.map_dict))
    else:
        map_api = _builtin_map_api(reader.info.map_id)
    frames = list(reader.frames())
    scenes = scenes_from_frames(
        frames,
        reader.info,
        map_api,
        Path(path).stem,
        stride=stride,
        cameras=reader.cameras,
        pulse_free=pulse_free,
    )
    log.info("%s: %d frames -> %d scenes", path, len(frames), len(scenes))
    return scenes
