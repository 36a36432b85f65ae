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
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString

from bevad.geometry import world_to_local_poses
from navsim_adapter.map_api import MapLayer
from navsim_adapter.metrics.progress import normalize_progress_v1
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
    lateral_offsets: tuple[float, ...] = (-1.0, 0.0, 1.0)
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


def _proposals(scene: Scene, forecast: Observation, cfg: PDMClosedConfig) -> np.ndarray:
    """``[15, num_poses + 1, 3]`` map-frame proposal poses at 0.1 s (index 0 at t = 0)."""
    center = scene.centerline[:, :2]
    limit = _speed_limit(scene, cfg)
    speed0 = float(np.hypot(*scene.ego.velocity))
    front = PACIFICA.front_length
    half_w = PACIFICA.width / 2
    reds = _red_obstacles(scene)
    out = []
    for offset in cfg.lateral_offsets:
        path_xy = _offset_path(center, offset)
        path = LineString(path_xy)
        s0 = float(path.project(shapely.Point(*scene.ego.pose[:2])))
        corridor_dist = half_w
        n_obj = len(forecast)
        for frac in cfg.speed_fractions:
            target = max(frac * limit, 0.1)
            s, v = s0, speed0
            traj_s = [s]
            lead_gap, lead_v = np.inf, 0.0
            for k in range(cfg.num_poses):
                if k % cfg.leader_every == 0:
                    lead_gap, lead_v = np.inf, 0.0
                    if n_obj:
                        boxes = _boxes_at(forecast, k)
                        near = shapely.distance(boxes, path) <= corridor_dist
                        if near.any():
                            cen = shapely.points(forecast.xy[k, near])
                            s_obj = shapely.line_locate_point(path, cen)
                            half_len = forecast.size[near, 0] / 2
                            gaps = s_obj - half_len - (s + front)
                            ahead = s_obj > s
                            if ahead.any():
                                j = np.argmin(np.where(ahead, gaps, np.inf))
                                lead_gap = gaps[j]
                                vel = forecast.velocity[k, near][j]
                                lead_v = float(np.linalg.norm(vel))
                    for poly in reds:
                        if shapely.intersects(poly, path):
                            s_red = float(path.project(poly.centroid)) - 0.0
                            gap = s_red - (s + front)
                            if s_red > s and gap < lead_gap:
                                lead_gap, lead_v = gap, 0.0
                accel = _idm(v, target, lead_gap, lead_v, cfg.idm)
                v = max(0.0, v + accel * cfg.dt)
                s = s + v * cfg.dt
                traj_s.append(s)
            pts = shapely.line_interpolate_point(path, np.asarray(traj_s))
            xy = shapely.get_coordinates(pts)
            ahead_pts = shapely.get_coordinates(
                shapely.line_interpolate_point(path, np.asarray(traj_s) + 0.5)
            )
            d = ahead_pts - xy
            heading = np.arctan2(d[:, 1], d[:, 0])
            poses = np.concatenate([xy, heading[:, None]], -1)
            poses[0] = scene.ego.pose
            out.append(poses)
    return np.stack(out)


def _boxes_at(obs: Observation, k: int) -> np.ndarray:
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
        1,
    )
    return shapely.polygons(corners)


def _idm(v: float, target: float, gap: float, lead_v: float, cfg: IDMConfig) -> float:
    free = 1.0 - (v / target) ** cfg.exponent
    if np.isfinite(gap):
        s_star = (
            cfg.min_gap
            + v * cfg.headway
            + v * (v - lead_v) / (2 * np.sqrt(cfg.accel_max * cfg.decel_max))
        )
        interaction = (max(s_star, 0.0) / max(gap, 1e-3)) ** 2
    else:
        interaction = 0.0
    return float(np.clip(cfg.accel_max * (free - interaction), -cfg.decel_max, cfg.accel_max))


def plan_pdm_closed_batch(
    scenes: Sequence[Scene], cfg: PDMClosedConfig | None = None, lqr: LQRConfig | None = None
) -> list[np.ndarray]:
    """PDM-Closed plans, ``[40, 3]`` ego-frame poses at 0.1 s per scene."""
    from navsim_adapter.pdms import aggregate_v1, proposal_metrics  # scorer imports us lazily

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
    states = simulate(ref, init, lqr).reshape(len(scenes), n_prop, -1, init.shape[-1])
    out = []
    for scene, forecast, prop, st in zip(scenes, forecasts, props, states, strict=True):
        m = proposal_metrics(scene, st, forecast, version="v1.1")
        m["ep"] = normalize_progress_v1(m["raw_progress"], m["nc"] * m["dac"])
        best = int(np.argmax(aggregate_v1(m)))
        out.append(world_to_local_poses(prop[best, 1:], scene.ego.pose))
    return out


def plan_pdm_closed(scene: Scene, cfg: PDMClosedConfig | None = None) -> np.ndarray:
    """One scene's PDM-Closed plan, ``[40, 3]`` ego-frame poses at 0.1 s."""
    return plan_pdm_closed_batch([scene], cfg)[0]
