"""Real NAVSIM data: OpenScene per-log pickles (``pdms.md`` 4.2, ``navsim-data-schema.md``) -> scenes.

Each ``navsim_logs/<split>/<log>.pkl`` is a list of 2 Hz frame dicts. Scenes follow NAVSIM's
``SceneFilter`` defaults: windows of 4 history + 10 future frames, ``frame_interval`` 1 (navtest),
dropped when frame 3 has no route; the token is frame 3's. Boxes are moved from the ego to the
map frame and interpolated per track to the 51-step 10 Hz v1 observation (linear in x, y,
unwrapped heading, vx, vy; tracks exist between their first and last frame; a track seen once is
kept at every step). Traffic-light states are repeated 5x to 10 Hz. The pickle is read with the
restricted unpickler.

Maps come from a ``map_provider(location) -> MapAPI``; :func:`nuplan_map_provider` reads the
nuPlan GPKG maps (optional extra ``bevad[nuplan]``: pyogrio + shapely).

Examples:
    >>> import numpy as np
    >>> round(float(quaternion_yaw(np.array([np.cos(0.3), 0.0, 0.0, np.sin(0.3)]))), 6)
    0.6
"""

from __future__ import annotations

import functools
import json
import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from shapely.geometry import LineString

from bevad.geometry import wrap_angle
from navsim_adapter import safe_pickle
from navsim_adapter.map_api import MapAPI, MapLayer
from navsim_adapter.scene import AgentInput, EgoInit, Observation, Scene, SceneError

__all__ = [
    "OpenSceneError",
    "nuplan_map_provider",
    "quaternion_yaw",
    "read_openscene_log",
    "route_centerline",
    "scenes_from_openscene_log",
]

log = logging.getLogger(__name__)

NUM_HISTORY = 4
NUM_FUTURE = 10
_REQUIRED = (
    "token",
    "timestamp",
    "log_name",
    "map_location",
    "roadblock_ids",
    "ego2global_translation",
    "ego2global_rotation",
    "ego_dynamic_state",
    "driving_command",
    "traffic_lights",
)


class OpenSceneError(SceneError):
    """An OpenScene log that does not follow the schema (names file, frame and key)."""


def quaternion_yaw(q: np.ndarray) -> float:
    """Yaw of a ``[w, x, y, z]`` quaternion (pyquaternion's ``yaw_pitch_roll[0]``)."""
    w, x, y, z = (float(v) for v in q)
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def read_openscene_log(path: str | Path) -> list[dict]:
    """The frame dicts of one log pickle (restricted unpickler), checked for NAVSIM's keys."""
    path = Path(path)
    frames = safe_pickle.load(path)
    if not isinstance(frames, list) or not all(isinstance(f, dict) for f in frames):
        raise OpenSceneError(
            f"{path}: expected a list of frame dicts (an OpenScene navsim_logs pickle)"
        )
    for i, f in enumerate(frames):
        missing = [k for k in _REQUIRED if k not in f]
        if missing:
            raise OpenSceneError(f"{path}: frame {i} ({f.get('token', '?')}) lacks keys {missing}")
    return frames


def _pose(frame: dict) -> np.ndarray:
    t = np.asarray(frame["ego2global_translation"], dtype=np.float64)
    return np.array([t[0], t[1], quaternion_yaw(np.asarray(frame["ego2global_rotation"]))])


def _global_boxes(frame: dict, pose: np.ndarray):
    anns = frame.get("anns")
    if anns is None:
        raise OpenSceneError(
            f"frame {frame['token']} has no 'anns' (private test data?); scoring needs annotations"
        )
    boxes = np.asarray(anns["gt_boxes"], dtype=np.float64).reshape(-1, 7)
    vel = np.asarray(anns["gt_velocity_3d"], dtype=np.float64).reshape(-1, 3)[:, :2]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    rot = np.array([[c, -s], [s, c]])
    xy = boxes[:, :2] @ rot.T + pose[:2]
    return (
        [str(t) for t in anns["track_tokens"]],
        [str(n) for n in anns["gt_names"]],
        xy,
        boxes[:, 6] + pose[2],
        vel @ rot.T,
        boxes[:, 3:5],
    )


def _interpolated_observation(
    frames: Sequence[dict], poses: np.ndarray, num_steps: int = 51
) -> Observation:
    """2 Hz annotations of frames (t = 0, 0.5, ...) -> 10 Hz observation (``pdms.md`` 3.5)."""
    tracks: dict[str, dict] = {}
    for k, (f, pose) in enumerate(zip(frames, poses, strict=True)):
        for tok, name, xy, h, v, size in zip(*_global_boxes(f, pose), strict=True):
            tr = tracks.setdefault(tok, {"type": name, "size": size, "k": [], "vals": []})
            tr["k"].append(k)
            tr["vals"].append([xy[0], xy[1], h, v[0], v[1]])
    n = len(tracks)
    t_dst = np.arange(num_steps) * 0.1
    xy = np.zeros((num_steps, n, 2))
    heading = np.zeros((num_steps, n))
    vel = np.zeros((num_steps, n, 2))
    present = np.zeros((num_steps, n), dtype=bool)
    for j, tr in enumerate(tracks.values()):
        t_src = np.asarray(tr["k"], dtype=np.float64) * 0.5
        vals = np.asarray(tr["vals"])
        if len(t_src) == 1:  # seen once: inserted unchanged at every step
            out = np.repeat(vals, num_steps, 0)
            mask = np.ones(num_steps, dtype=bool)
        else:
            vals[:, 2] = np.unwrap(vals[:, 2])
            mask = (t_dst >= t_src[0] - 1e-9) & (t_dst <= t_src[-1] + 1e-9)
            out = np.stack([np.interp(t_dst, t_src, vals[:, d]) for d in range(5)], -1)
        xy[:, j] = out[:, :2]
        heading[:, j] = out[:, 2]
        vel[:, j] = out[:, 3:]
        present[:, j] = mask
    return Observation(
        tokens=list(tracks),
        types=[tr["type"] for tr in tracks.values()],
        size=np.array([tr["size"] for tr in tracks.values()]).reshape(n, 2),
        xy=xy,
        heading=heading,
        velocity=vel,
        present=present,
    )


def route_lane_ids(map_api: MapAPI, roadblock_ids: Sequence[str]) -> list[str]:
    """Lanes / lane connectors of the route's roadblocks and roadblock connectors."""
    out: list[str] = []
    for rb in roadblock_ids:
        out.extend(map_api.children(str(rb)))
    return out


def route_centerline(
    map_api: MapAPI, lane_ids: Sequence[str], pose: np.ndarray, max_lanes: int = 60
) -> np.ndarray:
    """``[K, 2]`` centerline: from the on-route lane under the ego, follow on-route successors.

    The starting lane is the on-route lane containing the rear axle with the smallest heading
    error, else the one with the closest baseline (PDM-Closed's rule, ``pdms.md`` 3.4).
    """
    route = [lid for lid in lane_ids if lid in map_api.baselines]
    if not route:
        return np.zeros((0, 2))
    on_route = set(route)
    here = [
        lid
        for layer in (MapLayer.LANE, MapLayer.LANE_CONNECTOR)
        for lid in map_api.ids_at(float(pose[0]), float(pose[1]), layer)
        if lid in on_route
    ]

    def heading_error(lid: str) -> float:
        line = map_api.baselines[lid]
        s = line.project(_point(pose))
        a = np.asarray(line.interpolate(max(s - 0.5, 0.0)).coords[0])
        b = np.asarray(line.interpolate(min(s + 0.5, line.length)).coords[0])
        return abs(float(wrap_angle(np.arctan2(b[1] - a[1], b[0] - a[0]) - pose[2])))

    if here:
        start = min(here, key=heading_error)
    else:
        start = min(route, key=lambda lid: map_api.baselines[lid].distance(_point(pose)))
    chain, seen = [start], {start}
    while len(chain) < max_lanes:
        nxt = [s for s in map_api.successors.get(chain[-1], []) if s in on_route and s not in seen]
        if not nxt:
            break
        chain.append(nxt[0])
        seen.add(nxt[0])
    pts = [np.asarray(map_api.baselines[lid].coords)[:, :2] for lid in chain]
    return np.concatenate(
        [pts[0]]
        + [p[1:] if np.allclose(p[0], q[-1]) else p for q, p in zip(pts[:-1], pts[1:], strict=True)]
    )


def _point(pose):
    from shapely.geometry import Point

    return Point(float(pose[0]), float(pose[1]))


def scenes_from_openscene_log(
    path: str | Path,
    *,
    map_provider: Callable[[str], MapAPI] | None = None,
    frame_interval: int = 1,
    has_route: bool = True,
) -> list[Scene]:
    """Scenes of one OpenScene log pickle (NAVSIM ``SceneFilter`` defaults).

    Args:
        path: ``<log_name>.pkl``.
        map_provider: ``map_location -> MapAPI`` (required: scoring needs the map).
        frame_interval: stride between windows (1 = navtest/navtrain, None in NAVSIM = 14).
        has_route: drop windows whose current frame has no route.
    """
    path = Path(path)
    if map_provider is None:
        raise OpenSceneError(
            f"{path}: OpenScene logs need the nuPlan maps: pass --maps-root $NUPLAN_MAPS_ROOT "
            "(map_provider=nuplan_map_provider(root))"
        )
    frames = read_openscene_log(path)
    n_win = NUM_HISTORY + NUM_FUTURE
    scenes: list[Scene] = []
    kept: set[str] = set()
    for i in range(0, len(frames), frame_interval):
        window = frames[i : i + n_win]
        if len(window) < n_win:
            continue
        cur = window[NUM_HISTORY - 1]
        if has_route and not cur["roadblock_ids"]:
            continue
        map_api = map_provider(str(cur["map_location"]))
        poses = np.stack([_pose(f) for f in window])
        origin = poses[NUM_HISTORY - 1]
        dyn = np.array([np.asarray(f["ego_dynamic_state"], dtype=np.float64)[:4] for f in window])
        rel = _relative(poses, origin)
        lanes = route_lane_ids(map_api, [str(r) for r in cur["roadblock_ids"]])
        cur_obs = window[NUM_HISTORY - 1 :]
        light_rows = []
        for f in cur_obs[:9]:
            state = {str(lc): bool(red) for lc, red in f["traffic_lights"]}
            light_rows.append(state)
        light_ids = sorted({k for row in light_rows for k in row})
        red = np.array([[row.get(k, False) for k in light_ids] for row in light_rows], dtype=bool)
        red = np.repeat(red, 5, axis=0)[:41].reshape(-1, len(light_ids))
        commands = np.stack(
            [np.asarray(f["driving_command"], dtype=np.int64) for f in window[:NUM_HISTORY]]
        )
        token = str(cur["token"])
        prev = str(window[NUM_HISTORY - 2]["token"])
        scene = Scene(
            token=token,
            log_name=str(cur["log_name"]),
            map_api=map_api,
            ego=EgoInit(origin, dyn[NUM_HISTORY - 1, :2], dyn[NUM_HISTORY - 1, 2:]),
            human_future=rel[NUM_HISTORY : NUM_HISTORY + 8],
            observation=_interpolated_observation(cur_obs, poses[NUM_HISTORY - 1 :]),
            route_lane_ids=lanes,
            centerline=route_centerline(map_api, lanes, origin),
            command=commands[-1],
            traffic_light_ids=light_ids,
            traffic_light_red=red,
            human_past=poses[:NUM_HISTORY],
            human_past_dynamics=dyn[:NUM_HISTORY],
            human_past_times_us=_past_times(window[:NUM_HISTORY]),
            agent_input=AgentInput(
                rel[:NUM_HISTORY], dyn[:NUM_HISTORY, :2], dyn[:NUM_HISTORY, 2:], commands
            ),
            timestamp_us=int(cur["timestamp"]),
            previous_token=prev if prev in kept else None,
        )
        scenes.append(scene)
        kept.add(token)
    log.info("%s: %d frames -> %d scenes", path.name, len(frames), len(scenes))
    return scenes


def _past_times(frames) -> np.ndarray | None:
    """The history frames' timestamps (EPDMS HC samples between them), if they increase."""
    t = np.array([int(f.get("timestamp", 0)) for f in frames], dtype=np.int64)
    return t if np.all(np.diff(t) > 0) else None


def _relative(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """NAVSIM ``get_future_trajectory``: subtract, rotate by -heading, wrap heading."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    d = poses[:, :2] - origin[:2]
    return np.stack(
        [
            c * d[:, 0] + s * d[:, 1],
            -s * d[:, 0] + c * d[:, 1],
            wrap_angle(poses[:, 2] - origin[2]),
        ],
        -1,
    )


# -- nuPlan GPKG maps (optional extra) ------------------------------------------------------------
def nuplan_map_provider(
    maps_root: str | Path, map_version: str = "nuplan-maps-v1.0"
) -> Callable[[str], MapAPI]:
    """``location -> MapAPI`` reading ``<root>/<location>/<version>/map.gpkg`` (cached per location).

    Needs ``pyogrio`` (``pip install 'bevad[nuplan]'``). The version per location comes from
    ``<root>/<map_version>.json``; ``las_vegas`` is renamed as NAVSIM does.
    """
    root = Path(maps_root)
    index = root / f"{map_version}.json"
    if not index.is_file():
        raise FileNotFoundError(
            f"nuPlan map index not found: {index} (is --maps-root NUPLAN_MAPS_ROOT?)"
        )
    versions = {k: v["version"] for k, v in json.loads(index.read_text()).items()}

    @functools.lru_cache(maxsize=4)
    def provider(location: str) -> MapAPI:
        location = "us-nv-las-vegas-strip" if location == "las_vegas" else location
        if location not in versions:
            raise OpenSceneError(
                f"map location {location!r} not in {index} (has {sorted(versions)})"
            )
        return read_nuplan_gpkg(root / location / versions[location] / "map.gpkg", location)

    return provider


def read_nuplan_gpkg(path: str | Path, name: str) -> MapAPI:
    """The layers the scorer and PDM-Closed use from one nuPlan ``map.gpkg``."""
    try:
        import pyogrio
    except ImportError:
        raise OpenSceneError(
            "reading nuPlan maps needs pyogrio: pip install 'bevad[nuplan]'"
        ) from None
    import shapely

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"nuPlan map not found: {path}")

    def layer(name_: str, columns: Sequence[str] = ()):
        meta, fids, geoms, fields = pyogrio.raw.read(
            path, layer=name_, return_fids=True, columns=list(columns)
        )
        cols = dict(zip(meta["fields"], fields, strict=True))
        return (
            [str(f) for f in fids],
            shapely.from_wkb(geoms) if len(fids) else np.empty(0, object),
            cols,
        )

    def polys(name_: str) -> dict:
        ids, geoms, _ = layer(name_)
        return {
            i: g
            for i, g in zip(ids, geoms, strict=True)
            if g is not None and g.geom_type == "Polygon"
        }

    lane_ids, lane_geoms, lane_cols = layer("lanes_polygons", ["lane_group_fid", "speed_limit_mps"])
    lc_ids, _, lc_cols = layer(
        "lane_connectors",
        ["exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid", "speed_limit_mps"],
    )
    gen_ids, gen_geoms, gen_cols = layer(
        "gen_lane_connectors_scaled_width_polygons", ["lane_connector_fid"]
    )
    bl_ids, bl_geoms, bl_cols = layer("baseline_paths", ["lane_fid", "lane_connector_fid"])
    lc_polys = {
        str(int(c)): g for c, g in zip(gen_cols["lane_connector_fid"], gen_geoms, strict=True)
    }
    parents = {i: str(int(g)) for i, g in zip(lane_ids, lane_cols["lane_group_fid"], strict=True)}
    parents.update(
        {i: str(int(g)) for i, g in zip(lc_ids, lc_cols["lane_group_connector_fid"], strict=True)}
    )
    speed = {
        i: float(v)
        for i, v in zip(lane_ids, lane_cols["speed_limit_mps"], strict=True)
        if v == v and v is not None
    }
    speed.update(
        {
            i: float(v)
            for i, v in zip(lc_ids, lc_cols["speed_limit_mps"], strict=True)
            if v == v and v is not None
        }
    )
    successors: dict[str, list[str]] = {}
    for i, a, b in zip(lc_ids, lc_cols["exit_lane_fid"], lc_cols["entry_lane_fid"], strict=True):
        successors.setdefault(str(int(a)), []).append(i)
        successors[i] = [str(int(b))]
    baselines = {}
    for g, lane, conn in zip(
        bl_geoms, bl_cols["lane_fid"], bl_cols["lane_connector_fid"], strict=True
    ):
        key = lane if lane is not None and lane == lane else conn
        if key is not None and isinstance(g, LineString):
            baselines[str(int(key))] = g
    return MapAPI(
        name,
        {
            "LANE": {i: g for i, g in zip(lane_ids, lane_geoms, strict=True) if g is not None},
            "LANE_CONNECTOR": lc_polys,
            "ROADBLOCK": polys("lane_groups_polygons"),
            "ROADBLOCK_CONNECTOR": polys("lane_group_connectors"),
            "INTERSECTION": polys("intersections"),
            "CARPARK_AREA": polys("carpark_areas"),
            "CROSSWALK": polys("crosswalks"),
        },
        baselines=baselines,
        parents=parents,
        successors=successors,
        speed_limits=speed,
    )


def _reproject(geoms: np.ndarray, source: str, target: str, where: str) -> np.ndarray:
    try:
        from pyproj import Transformer
    except ImportError:
        raise OpenSceneError(
            f"{where} is stored in {source}, not the map's projectedCoordSystem {target}; "
            "reprojecting needs pyproj (pip install pyproj)"
        ) from None
    import shapely

    transformer = Transformer.from_crs(source, target, always_xy=True)
    return shapely.transform(
        geoms, lambda xy: np.stack(transformer.transform(xy[:, 0], xy[:, 1]), -1)
    )
