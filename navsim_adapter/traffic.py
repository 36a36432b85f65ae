"""Reactive background traffic for EPDMS two-stage scoring (NAVSIM v2's IDM traffic policy).

NAVSIM v2 scores both stages of its two-stage pseudo-simulation with
``traffic_agents_policy.reactive``: vehicles are driven by IDM so that they react to the
simulated ego; every other class is log-replayed (``pdms.md`` 2.3). :func:`reactive_observation`
does this for one scene and one simulated ego trajectory, with NAVSIM's IDM parameters
(:class:`IDMConfig`: target velocity 10 m/s, minimum gap 1 m, headway 1.5 s, a_max 1.0, b 2.0,
radius 100 m, parked vehicles kept open loop).

Where it differs from NAVSIM: NAVSIM's IDM agents (nuPlan's ``IDMAgentManager``) follow map lanes
from their snapped starting lane; here each vehicle follows **its own logged path** (the polyline
of its logged centres over the horizon), so without an ego in its way it reproduces the log
exactly (a vehicle never gets ahead of its logged position: ``s(t) <= s_log(t)``). Its speed is
the IDM speed against its leader: the ego, when the ego's box is in the vehicle's corridor ahead
(lateral distance of the ego centre to the path below half the two widths), and any other vehicle
that has fallen behind its own log (a delayed car makes its followers wait too). The free-road
target is ``max(10 m/s, logged speed)``, so a delayed vehicle catches up with its log again.

Examples:
    >>> import numpy as np
    >>> from navsim_adapter.scene import Observation
    >>> t = np.arange(41) * 0.1
    >>> xy = np.stack([20.0 + 8.0 * t, np.zeros(41)], -1)[:, None]  # a car ahead at 8 m/s
    >>> obs = Observation(["car"], ["vehicle"], np.array([[4.0, 2.0]]), xy,
    ...                   np.zeros((41, 1)), np.tile([[8.0, 0.0]], (41, 1, 1)), np.ones((41, 1), bool))
    >>> ego = np.zeros((41, 11)); ego[:, 0] = 0.0  # the ego stands far behind: pure log replay
    >>> bool(np.allclose(reactive_observation(obs, ego).xy, obs.xy))
    True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from navsim_adapter.scene import Observation
from navsim_adapter.simulation import PACIFICA, StateIndex

__all__ = ["IDMConfig", "reactive_observation"]


@dataclass(frozen=True)
class IDMConfig:
    """NAVSIM v2's ``navsim_IDM_traffic_agents.yaml`` values (``pdms.md`` 2.3).

    Attributes:
        target_velocity: free-road speed, m/s (a vehicle's logged speed if that is higher).
        min_gap: IDM's jam distance s0, m.
        headway: IDM's time headway T, s.
        accel_max: IDM's a_max, m/s^2.
        decel_max: IDM's comfortable deceleration b, m/s^2.
        delta: IDM's exponent.
        radius: vehicles farther than this from the ego at t = 0 are replayed, m.
        parked_distance: a vehicle whose logged centre moves less than this over the horizon is
            parked and replayed open loop, m.
        dt: step, s (the observation's 0.1 s).
    """

    target_velocity: float = 10.0
    min_gap: float = 1.0
    headway: float = 1.5
    accel_max: float = 1.0
    decel_max: float = 2.0
    delta: float = 4.0
    radius: float = 100.0
    parked_distance: float = 0.5
    dt: float = 0.1


def _path_arclength(xy: np.ndarray) -> np.ndarray:
    """``[T, 2]`` -> ``[T]`` cumulative distance."""
    return np.r_[0.0, np.cumsum(np.hypot(*np.diff(xy, axis=0).T))]


def _project_many(points: np.ndarray, paths: np.ndarray, arcs: np.ndarray):
    """Arclength and distance of ``points`` ``[T, P, 2]`` on each of ``paths`` ``[N, K, 2]``.

    Returns ``(s, d)``, each ``[T, P, N]``: the nearest point of each polyline (arclengths
    ``arcs`` ``[N, K]``).
    """
    a, b = paths[:, :-1], paths[:, 1:]  # [N, K-1, 2]
    ab = b - a
    den = np.maximum((ab**2).sum(-1), 1e-12)  # [N, K-1]
    rel = points[:, :, None, None, :] - a[None, None]  # [T, P, N, K-1, 2]
    u = np.clip((rel * ab).sum(-1) / den, 0.0, 1.0)
    foot = rel - u[..., None] * ab
    dist = np.hypot(foot[..., 0], foot[..., 1])
    k = np.argmin(dist, axis=-1)  # [T, P, N]
    d = np.take_along_axis(dist, k[..., None], -1)[..., 0]
    uk = np.take_along_axis(u, k[..., None], -1)[..., 0]
    n_idx = np.arange(paths.shape[0])
    s = arcs[n_idx, k] + uk * np.sqrt(den[n_idx, k])
    return s, d


def _at(xy: np.ndarray, s: np.ndarray, q: float) -> np.ndarray:
    return np.array([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])])


def reactive_observation(
    obs: Observation, ego_states: np.ndarray, cfg: IDMConfig | None = None
) -> Observation:
    """The observation with its moving vehicles driven by IDM around ``ego_states``.

    Args:
        obs: the log-replay observation (tracks touching the initial ego box already removed).
        ego_states: ``[T, 11]`` simulated ego states at 0.1 s from t = 0 (rear axle).
        cfg: IDM parameters.

    Returns:
        A new observation over ``min(T, obs.num_steps)`` steps; non-vehicles, parked and far
        vehicles and vehicles never in an ego conflict are exactly the logged ones.
    """
    cfg = cfg or IDMConfig()
    steps = min(len(ego_states), obs.num_steps)
    obs = obs.truncated(steps) if obs.num_steps != steps else obs
    if len(obs) == 0:
        return obs
    ego = np.asarray(ego_states[:steps], dtype=np.float64)
    fwd = np.stack([np.cos(ego[:, StateIndex.HEADING]), np.sin(ego[:, StateIndex.HEADING])], -1)
    ego_c = ego[:, :2] + PACIFICA.rear_axle_to_center * fwd
    ego_half_l, ego_half_w = PACIFICA.length / 2.0, PACIFICA.width / 2.0
    ego_pts = np.stack([ego_c + ego_half_l * fwd, ego_c, ego_c - ego_half_l * fwd], 1)  # [T, 3, 2]
    ego_speed = np.hypot(ego[:, StateIndex.VELOCITY_X], ego[:, StateIndex.VELOCITY_Y])

    # Vehicles present over the whole horizon, moving, near the ego: IDM; the rest replay.
    cand = []
    for j, typ in enumerate(obs.types):
        if typ != "vehicle" or not obs.present[:, j].all():
            continue
        path = obs.xy[:, j]
        if np.hypot(*(path[0] - ego_c[0])) > cfg.radius:
            continue
        if np.hypot(*(path[-1] - path[0])) < cfg.parked_distance:
            continue
        cand.append(j)
    if not cand:
        return obs
    cand_idx = np.asarray(cand)
    paths = np.transpose(obs.xy[:, cand_idx], (1, 0, 2))  # [N, T, 2]
    arcs = np.stack([_path_arclength(p) for p in paths])  # [N, T]
    half_l, half_w = obs.size[cand_idx, 0] / 2.0, obs.size[cand_idx, 1] / 2.0
    # Where the ego's front, centre and rear are on every path, at every step: [T, 3, N].
    s_e, d_e = _project_many(ego_pts, paths, arcs)
    in_corridor = d_e < (half_w + ego_half_w)[None, None]
    if not in_corridor.any():
        return obs  # the ego is never in any vehicle's way: log replay
    n = len(cand)
    s = np.zeros(n)
    v = np.hypot(*obs.velocity[0, cand_idx].T)
    xy = obs.xy.copy()
    heading = obs.heading.copy()
    vel = obs.velocity.copy()
    delayed = np.zeros(n, dtype=bool)
    root_ab = 2.0 * np.sqrt(cfg.accel_max * cfg.decel_max)
    for k in range(1, steps):
        ahead = in_corridor[k - 1] & (s_e[k - 1] > s[None])  # [3, N]
        gaps = np.where(ahead, s_e[k - 1] - s[None] - half_l[None], np.inf).min(0)  # [N]
        lead_v = np.full(n, ego_speed[k - 1])
        for i in np.nonzero(delayed)[0]:  # a delayed vehicle is a leader of those behind it
            p = _at(paths[i], arcs[i], s[i])
            s_o, d_o = _project_many(p[None, None], paths, arcs)
            hit = (d_o[0, 0] < half_w + half_w[i]) & (s_o[0, 0] > s)
            hit[i] = False
            g = np.where(hit, s_o[0, 0] - s - half_l - half_l[i], np.inf)
            closer = g < gaps
            gaps[closer], lead_v[closer] = g[closer], v[i]
        s_log_next = arcs[:, k]
        new_s = s_log_next.copy()  # nothing of ours ahead: the log (catching up if delayed)
        lead = np.isfinite(gaps)
        if lead.any():
            vl, gl = v[lead], np.maximum(gaps[lead], 0.01)
            v_log = np.hypot(*obs.velocity[k - 1, cand_idx[lead]].T)
            v0 = np.maximum(cfg.target_velocity, v_log)
            s_star = cfg.min_gap + np.maximum(
                0.0, vl * cfg.headway + vl * (vl - lead_v[lead]) / root_ab
            )
            acc = cfg.accel_max * (1.0 - (vl / v0) ** cfg.delta - (s_star / gl) ** 2)
            v_next = np.maximum(0.0, vl + acc * cfg.dt)
            new_s[lead] = np.minimum(s_log_next[lead], s[lead] + 0.5 * (vl + v_next) * cfg.dt)
        v = (new_s - s) / cfg.dt
        s = new_s
        delayed = s < s_log_next - 1e-6
        for i in np.nonzero(delayed)[0]:
            j = cand_idx[i]
            p = _at(paths[i], arcs[i], s[i])
            d = _at(paths[i], arcs[i], min(s[i] + 0.5, arcs[i, -1])) - p
            xy[k, j] = p
            heading[k, j] = np.arctan2(d[1], d[0]) if np.hypot(*d) > 1e-3 else heading[k - 1, j]
            vel[k, j] = v[i] * np.array([np.cos(heading[k, j]), np.sin(heading[k, j])])
    return Observation(
        list(obs.tokens), list(obs.types), obs.size, xy, heading, vel, obs.present.copy()
    )
