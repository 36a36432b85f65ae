"""PDM-Closed (``pdms.md`` 3.4): the EP reference and a privileged baseline planner.

15 proposals = 3 lateral paths (the route centerline and +-1 m offsets) x 5 IDM target speeds
(0.2 ... 1.0 of the lane speed limit, 15 m/s when unknown). Each follows its path with IDM behind
the nearest object in a corridor of half the ego width (leaders refreshed every 2 steps, red
on-route connectors count as stopped leaders) against a constant-velocity forecast of the other
agents. The proposals are simulated with the same LQR + bicycle and scored with the v1.1 scorer
against that forecast; the best is returned. Proposals of many scenes are simulated in one call.

Differences to the official planner (documented in ``docs/scoring.md``): the forecast moves
objects every 0.1 s instead of re-forecasting every 0.2 s, the 50/25/10/50 per-class caps are
not applied (only the 100 m radius), and the path is the scene's route centerline rather than a
fresh Dijkstra search (the centerline is what EP uses anyway).

Examples:
    >>> from navsim_adapter.testing import straight_scene
    >>> poses = plan_pdm_closed(straight_scene(speed=10.0))
    >>> poses.shape
    (40, 3)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import shapely
from shapely.geometry import LineString
from shapely.ops import substring

from bevad.geometry import world_to_local_poses
from navsim_adapter.map_api import MapLayer
from navsim_adapter.metrics.progress import normalize_progress_v1
from navsim_adapter.metrics.proposals import V1_METRICS, aggregate_v1, multiplier, proposal_metrics
from navsim_adapter.scene import Observation, Scene
from navsim_adapter.simulation import (
    PACIFICA,
    LQRConfig,
    initial_state_array,
    simulate,
)

__all__ = [
    "IDMConfig",
    "PDMClosedConfig",
    "forecast_observation",
    "plan_pdm_closed",
    "plan_pdm_closed_batch",
]


@dataclass(frozen=True)
class IDMConfig:
    min_gap: float = 1.0
    headway: float = 1.5
    accel_max: float = 1.5
    decel_max: float = 3.0
    exponent: float = 10.0


@dataclass(frozen=True)
class PDMClosedConfig:
    lateral_offsets: tuple[float, ...] = (0.0, -1.0, 1.0)  # centerline first, as in PDM-Closed
    speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    fallback_speed_limit: float = 15.0
    num_poses: int = 40
    dt: float = 0.1
    leader_every: int = 2
    forecast_radius: float = 100.0
    idm: IDMConfig = IDMConfig()


def forecast_observation(scene: Scene, num_steps: int = 41, radius: float = 100.0) -> Observation:
    """Constant-velocity forecast of the objects present at t = 0 (heading flipped if reversing)."""
    obs = scene.observation
    keep = obs.present[0] & (np.linalg.norm(obs.xy[0] - scene.ego.pose[:2], axis=-1) <= radius)
    idx = np.nonzero(keep)[0]
    xy0, h0, v0 = obs.xy[0, idx], obs.heading[0, idx], obs.velocity[0, idx]
    t = np.arange(num_steps)[:, None, None] * 0.1
    heading_vec = np.stack([np.cos(h0), np.sin(h0)], -1)
    speed = np.linalg.norm(v0, axis=-1)
    backwards = (v0 * heading_vec).sum(-1) < 0
    h = np.where(backwards, h0 + np.pi, h0)
    vel = np.stack([np.cos(h), np.sin(h)], -1) * speed[:, None]
    return Observation(
        tokens=[obs.tokens[i] for i in idx],
        types=[obs.types[i] for i in idx],
        size=obs.size[idx],
        xy=xy0[None] + t * vel[None],
        heading=np.broadcast_to(h, (num_steps, len(idx))).copy(),
        velocity=np.broadcast_to(vel, (num_steps, len(idx), 2)).copy(),
        present=np.ones((num_steps, len(idx)), dtype=bool),
    )


def _offset_path(line: np.ndarray, offset: float) -> np.ndarray:
    """Polyline shifted ``offset`` metres to the left (per-vertex normals)."""
    if offset == 0.0:
        return line
    tangent = np.gradient(line, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=-1, keepdims=True), 1e-9)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], -1)
    return line + offset * normal


def _speed_limit(scene: Scene, cfg: PDMClosedConfig) -> float:
    x, y = scene.ego.pose[:2]
    for layer in (MapLayer.LANE, MapLayer.LANE_CONNECTOR):
        for lane in scene.map_api.ids_at(float(x), float(y), layer):
            if lane in scene.map_api.speed_limits:
                return scene.map_api.speed_limits[lane]
    return cfg.fallback_speed_limit


def _red_obstacles(scene: Scene) -> list:
    route = set(scene.route_lane_ids)
    if not len(scene.traffic_light_red):
        return []
    red0 = scene.traffic_light_red[0]
    out = []
    for lid, red in zip(scene.traffic_light_ids, red0, strict=True):
        if red and lid in route:
            poly = scene.map_api.get_polygon(lid, MapLayer.LANE_CONNECTOR)
            if poly is not None:
                out.append(poly)
    return out


def _red_arcs(scene: Scene, path: LineString) -> list[float]:
    """Arc lengths where ``path`` enters red on-route connectors at t = 0 (stopped leaders)."""
    out = []
    for poly in _red_obstacles(scene):
        inter = shapely.intersection(path, poly)
        if not inter.is_empty:
            coords = shapely.get_coordinates(inter)
            out.append(float(np.min(shapely.line_locate_point(path, shapely.points(coords)))))
    return out


def _proposals(scene: Scene, forecast: Observation, cfg: PDMClosedConfig) -> np.ndarray:
    """``[15, num_poses + 1, 3]`` map-frame proposal poses at 0.1 s (index 0 at t = 0).

    The IDM runs for all proposals at once; object arc positions and corridor membership are
    computed for every step in one shapely call per path.
    """
    # Only the stretch the proposals can reach matters (4 s at <= the speed limit + margin);
    # clipping a long route keeps the per-step shapely queries cheap.
    full = LineString(scene.centerline[:, :2])
    s_ego = float(full.project(shapely.Point(*scene.ego.pose[:2])))
    reach = (
        10.0
        + cfg.num_poses
        * cfg.dt
        * max(_speed_limit(scene, cfg), float(np.hypot(*scene.ego.velocity)))
        * 1.5
    )
    local = substring(full, max(0.0, s_ego - 10.0), min(full.length, s_ego + reach))
    center = (
        shapely.get_coordinates(local)
        if local.geom_type == "LineString" and local.length > 1.0
        else scene.centerline[:, :2]
    )
    limit = _speed_limit(scene, cfg)
    speed0 = float(np.hypot(*scene.ego.velocity))
    front = PACIFICA.front_length
    half_w = PACIFICA.width / 2
    n_steps = cfg.num_poses
    fracs = np.asarray(cfg.speed_fractions)
    # Objects that never come near the paths' bounding box (+ a margin larger than the corridor
    # and any box) cannot lead; dropping them first keeps the shapely work small.
    lo, hi = center.min(0) - 10.0, center.max(0) + 10.0
    xy = forecast.xy[:n_steps]
    near_box = np.all((xy >= lo) & (xy <= hi), axis=-1).any(0)
    forecast = forecast.select(np.nonzero(near_box)[0])
    n_obj = len(forecast)
    paths, s0s, obj_s, obj_near, red_s = [], [], [], [], []
    boxes = _boxes_at(forecast, slice(0, n_steps)) if n_obj else None  # [K, N]
    for offset in cfg.lateral_offsets:
        path = LineString(_offset_path(center, offset))
        paths.append(path)
        s0s.append(float(path.project(shapely.Point(*scene.ego.pose[:2]))))
        if n_obj:
            obj_s.append(shapely.line_locate_point(path, shapely.points(forecast.xy[:n_steps])))
            obj_near.append(shapely.distance(boxes, path) <= half_w)
        red_s.append(_red_arcs(scene, path))
    n_paths = len(paths)
    path_of = np.repeat(np.arange(n_paths), len(fracs))  # [P]
    target = np.maximum(np.tile(fracs, n_paths) * limit, 0.1)
    s = np.asarray(s0s)[path_of].astype(np.float64)
    v = np.full(len(s), speed0)
    traj = np.zeros((len(s), n_steps + 1))
    traj[:, 0] = s
    obj_speed = np.linalg.norm(forecast.velocity[:n_steps], axis=-1) if n_obj else None
    half_len = forecast.size[:, 0] / 2 if n_obj else None
    red = [np.asarray(r) for r in red_s]
    idm = cfg.idm
    gap = np.full(len(s), np.inf)
    lead_v = np.zeros(len(s))
    if n_obj:
        obj_s_all = np.stack(obj_s)[path_of]  # [P, K, N] arc positions along each proposal's path
        obj_near_all = np.stack(obj_near)[path_of]
    for k in range(n_steps):
        if k % cfg.leader_every == 0:
            gap = np.full(len(s), np.inf)
            lead_v = np.zeros(len(s))
            if n_obj:
                so = obj_s_all[:, k]  # [P, N]
                near = obj_near_all[:, k]
                gaps = np.where(
                    near & (so > s[:, None]), so - half_len - (s[:, None] + front), np.inf
                )
                j = np.argmin(gaps, axis=1)
                gap = gaps[np.arange(len(s)), j]
                lead_v = np.where(np.isfinite(gap), obj_speed[k, j], 0.0)
            for p_idx in range(n_paths):
                for sr in red[p_idx]:
                    rows = (path_of == p_idx) & (sr > s)
                    g = sr - (s + front)
                    better = rows & (g < gap)
                    gap = np.where(better, g, gap)
                    lead_v = np.where(better, 0.0, lead_v)
        free = 1.0 - (v / target) ** idm.exponent
        s_star = (
            idm.min_gap
            + v * idm.headway
            + v * (v - lead_v) / (2 * np.sqrt(idm.accel_max * idm.decel_max))
        )
        with np.errstate(divide="ignore", invalid="ignore"):
            inter = np.where(
                np.isfinite(gap), (np.maximum(s_star, 0.0) / np.maximum(gap, 1e-3)) ** 2, 0.0
            )
        accel = np.clip(idm.accel_max * (free - inter), -idm.decel_max, idm.accel_max)
        v = np.maximum(0.0, v + accel * cfg.dt)
        s = s + v * cfg.dt
        traj[:, k + 1] = s
    out = np.zeros((len(s), n_steps + 1, 3))
    for p_idx, path in enumerate(paths):
        rows = np.nonzero(path_of == p_idx)[0]
        xy = shapely.get_coordinates(shapely.line_interpolate_point(path, traj[rows].ravel()))
        ahead = shapely.get_coordinates(
            shapely.line_interpolate_point(path, traj[rows].ravel() + 0.5)
        )
        d = ahead - xy
        out[rows, :, :2] = xy.reshape(len(rows), -1, 2)
        out[rows, :, 2] = np.arctan2(d[:, 1], d[:, 0]).reshape(len(rows), -1)
    out[:, 0] = scene.ego.pose
    return out


def _boxes_at(obs: Observation, k) -> np.ndarray:
    """Shapely polygons of the boxes at step(s) ``k`` (an int or a slice)."""
    c, h = obs.xy[k], obs.heading[k]
    hl, hw = obs.size[:, 0] / 2, obs.size[:, 1] / 2
    fwd = np.stack([np.cos(h), np.sin(h)], -1)
    left = np.stack([-np.sin(h), np.cos(h)], -1)
    corners = np.stack(
        [
            c + hl[:, None] * fwd + hw[:, None] * left,
            c - hl[:, None] * fwd + hw[:, None] * left,
            c - hl[:, None] * fwd - hw[:, None] * left,
            c + hl[:, None] * fwd - hw[:, None] * left,
        ],
        -2,
    )
    return shapely.polygons(corners)


def plan_pdm_closed_batch(
    scenes: Sequence[Scene], cfg: PDMClosedConfig | None = None, lqr: LQRConfig | None = None
) -> list[np.ndarray]:
    """PDM-Closed plans, ``[40, 3]`` ego-frame poses at 0.1 s per scene."""
    cfg = cfg or PDMClosedConfig()
    if not scenes:
        return []
    forecasts = [forecast_observation(s, cfg.num_poses + 1, cfg.forecast_radius) for s in scenes]
    props = [_proposals(s, f, cfg) for s, f in zip(scenes, forecasts, strict=True)]
    n_prop = props[0].shape[0]
    ref = np.concatenate(props)
    init = initial_state_array(
        np.repeat(np.stack([s.ego.pose for s in scenes]), n_prop, 0),
        np.repeat(np.stack([s.ego.velocity for s in scenes]), n_prop, 0),
        np.repeat(np.stack([s.ego.acceleration for s in scenes]), n_prop, 0),
    )
    # The 15 proposals use np.linalg.solve: identical to pinv to ~1e-14 here (see simulation.py)
    # and ~50x cheaper per fit; NAVSIM runs this once per scene at metric-caching time.
    lqr = replace(lqr or LQRConfig(), solver="solve")
    states = simulate(ref, init, lqr).reshape(len(scenes), n_prop, -1, init.shape[-1])
    out = []
    for scene, forecast, prop, st in zip(scenes, forecasts, props, states, strict=True):
        m = proposal_metrics(scene, st, forecast, version="v1.1")
        m["ep"] = normalize_progress_v1(m["raw_progress"], multiplier(m, V1_METRICS))
        best = int(np.argmax(aggregate_v1(m)))
        out.append(world_to_local_poses(prop[best, 1:], scene.ego.pose))
    return out


def plan_pdm_closed(scene: Scene, cfg: PDMClosedConfig | None = None) -> np.ndarray:
    """One scene's PDM-Closed plan, ``[40, 3]`` ego-frame poses at 0.1 s."""
    return plan_pdm_closed_batch([scene], cfg)[0]
