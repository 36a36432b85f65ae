"""NC (``pdms.md`` 1.4) and TTC (1.8), vectorised over proposals, steps and tracks.

NAVSIM walks time steps in order and keeps an ignore list of tokens. Since an ignored token only
affects later contacts with the same token, both metrics reduce to: judge each (proposal, track)
pair at its *first* relevant contact. That is computed here with array ops instead of loops.

Examples:
    >>> import numpy as np
    >>> first_true(np.array([[False, True, True], [False, False, False]]))
    (array([1, 0]), array([ True, False]))
"""

from __future__ import annotations

import numpy as np

from navsim_adapter.metrics.areas import EgoAreas
from navsim_adapter.metrics.boxes import boxes_intersect
from navsim_adapter.scene import AGENT_TYPES, Observation
from navsim_adapter.simulation import PACIFICA, StateIndex, VehicleParameters

__all__ = ["CollisionConfig", "first_true", "no_at_fault_collision", "time_to_collision"]


class CollisionConfig:
    """Thresholds of the collision checks (nuPlan / NAVSIM defaults)."""

    stopped_ego_speed = 5e-2  # get_collision_type's ego test (nuPlan default 5e-02)
    stopped_track_speed = 5e-2  # nuPlan is_track_stopped default stopped_speed_threshhold
    stopped_speed_threshold = 5e-3  # TTC skips slower ego states (the scorer config's value)
    behind_deg = 150.0  # nuPlan is_agent_behind default angle_tolerance
    ahead_deg = 30.0  # nuPlan is_agent_ahead default angle_tolerance
    ttc_offsets = (0, 3, 6, 9)  # np.arange(0, 10, 3) steps of 0.1 s


def first_true(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the first True along the last axis, and whether there is one."""
    any_true = mask.any(-1)
    return np.argmax(mask, axis=-1), any_true


def _angle_to(ego_pose: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
    """|angle| between ego heading and the rear-axle -> target vector; broadcasts."""
    vec = target_xy - ego_pose[..., :2]
    ang = np.arctan2(vec[..., 1], vec[..., 0]) - ego_pose[..., 2]
    return np.abs((ang + np.pi) % (2 * np.pi) - np.pi)


def _valid_tracks(obs: Observation, exclude_tokens: frozenset[str]) -> np.ndarray:
    keep = np.array([tok not in exclude_tokens for tok in obs.tokens], dtype=bool)
    return keep


def _near_tracks(corners: np.ndarray, obs: Observation, steps: int, margin: float) -> np.ndarray:
    """Indices of tracks whose boxes can reach the ego's swept bounding box (+ ``margin``).

    A cheap conservative prefilter: a track whose every present position over ``steps`` lies
    outside the axis-aligned box around all ego corners, grown by the track's half diagonal
    and ``margin``, cannot intersect any ego (or projected ego) box, so dropping it changes no
    result.
    """
    pts = corners[..., :4, :].reshape(-1, 2)
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    xy = obs.xy[:steps]
    r = 0.5 * np.hypot(obs.size[:, 0], obs.size[:, 1])  # [N]
    inside = np.all((xy >= lo - r[None, :, None]) & (xy <= hi + r[None, :, None]), axis=-1)
    return np.nonzero((inside & obs.present[:steps]).any(0))[0]


def no_at_fault_collision(
    states: np.ndarray,
    corners: np.ndarray,
    areas: EgoAreas,
    obs: Observation,
    *,
    ignore_tokens: frozenset[str] = frozenset(),
    vehicle: VehicleParameters = PACIFICA,
    cfg: type[CollisionConfig] = CollisionConfig,
) -> np.ndarray:
    """``[P]`` NC in {0, 0.5, 1}.

    Args:
        states: ``[P, T, 11]`` simulated states (T <= obs.num_steps).
        corners: ``[P, T, 5, 2]`` ego corners and centre.
        areas: per-state map flags.
        obs: the scoring observation.
        ignore_tokens: tokens skipped entirely (red-light tokens, pre-collided tracks).
        vehicle: ego dimensions.
        cfg: thresholds.

    Returns:
        ``[P]`` float scores.
    """
    p, t = states.shape[:2]
    if len(obs) == 0:
        return np.ones(p)
    # First-seen speed is a property of the whole track: take it before subsetting the tracks.
    first_speed_all = obs.first_speed()
    near = _near_tracks(corners, obs, t, 0.0)
    obs, first_speed_all = obs.select(near), first_speed_all[near]
    if len(obs) == 0:
        return np.ones(p)
    hl, hw = vehicle.length / 2, vehicle.width / 2
    center = corners[:, :, 4]  # [P, T, 2]
    heading = states[..., StateIndex.HEADING]
    oxy, oh = obs.xy[:t], obs.heading[:t]  # [T, N, 2], [T, N]
    ol, ow = obs.size[:, 0] / 2, obs.size[:, 1] / 2
    hits = boxes_intersect(
        center[:, :, None], heading[:, :, None], hl, hw, oxy[None], oh[None], ol, ow
    )  # [P, T, N]
    hits &= obs.present[None, :t]
    hits &= _valid_tracks(obs, ignore_tokens)[None, None]
    first, any_hit = first_true(hits.transpose(0, 2, 1))  # [P, N]
    pi, ni = np.nonzero(any_hit)
    if len(pi) == 0:
        return np.ones(p)
    ti = first[pi, ni]
    state = states[pi, ti]
    ego_speed = np.hypot(state[:, StateIndex.VELOCITY_X], state[:, StateIndex.VELOCITY_Y])
    is_agent = np.array([obs.types[i] in AGENT_TYPES for i in ni], dtype=bool)
    # nuPlan is_track_stopped: any non-Agent is stopped; Agents by their first-seen speed.
    agent_class = np.isin(
        np.asarray(obs.types, dtype=object)[ni], ["vehicle", "pedestrian", "bicycle"]
    )
    track_stopped = ~agent_class | (first_speed_all[ni] <= cfg.stopped_track_speed)
    track_xy = oxy[ti, ni]
    behind = _angle_to(state[:, :3], track_xy) > np.deg2rad(cfg.behind_deg)
    # Front bumper: the FL-FR segment, a zero-length box at the front-centre.
    front_center = center[pi, ti] + hl * np.stack(
        [np.cos(heading[pi, ti]), np.sin(heading[pi, ti])], -1
    )
    front = boxes_intersect(
        front_center, heading[pi, ti], 0.0, hw, track_xy, oh[ti, ni], ol[ni], ow[ni]
    )
    lateral_fault = areas.multiple_lanes[pi, ti] | areas.non_drivable[pi, ti]
    stopped_ego = ego_speed <= cfg.stopped_ego_speed
    at_fault = ~stopped_ego & (track_stopped | (~behind & (front | lateral_fault)))
    score_if_fault = np.where(is_agent, 0.0, 0.5)
    per_pair = np.where(at_fault, score_if_fault, 1.0)
    out = np.ones(p)
    np.minimum.at(out, pi, per_pair)
    return out


def time_to_collision(
    states: np.ndarray,
    corners: np.ndarray,
    areas: EgoAreas,
    obs: Observation,
    *,
    num_states: int | None = None,
    ignore_tokens: frozenset[str] = frozenset(),
    vehicle: VehicleParameters = PACIFICA,
    cfg: type[CollisionConfig] = CollisionConfig,
) -> np.ndarray:
    """``[P]`` TTC in {0, 1}: projections of the ego box by 0, 0.3, 0.6, 0.9 s (constant heading).

    Args:
        states: ``[P, T, 11]`` simulated states.
        corners: ``[P, T, 5, 2]`` ego corners and centre.
        areas: per-state map flags.
        obs: the observation; state t with offset k is tested against step t + k.
        num_states: states evaluated (default: all that fit, ``min(T, T_obs - 9)``; v2 gives 32).
        ignore_tokens: tokens never considered.
        vehicle: ego dimensions.
        cfg: thresholds.

    Returns:
        ``[P]`` float scores.
    """
    p, t_all = states.shape[:2]
    offsets = np.asarray(cfg.ttc_offsets)
    t = min(t_all, obs.num_steps - int(offsets.max())) if num_states is None else num_states
    if len(obs) == 0 or t <= 0:
        return np.ones(p)
    # Projected boxes reach at most speed * 0.9 s beyond the swept ego boxes.
    max_speed = float(
        np.hypot(states[:, :t, StateIndex.VELOCITY_X], states[:, :t, StateIndex.VELOCITY_Y]).max()
    )
    reach = max_speed * float(offsets.max()) * 0.1
    obs = obs.select(_near_tracks(corners[:, :t], obs, t + int(offsets.max()), reach))
    n = len(obs)
    if n == 0:
        return np.ones(p)
    hl, hw = vehicle.length / 2, vehicle.width / 2
    st = states[:, :t]
    heading = st[..., StateIndex.HEADING]
    speed = np.hypot(st[..., StateIndex.VELOCITY_X], st[..., StateIndex.VELOCITY_Y])  # [P, t]
    dxy = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[..., None]  # per second
    dt = 0.1
    centers = corners[:, :t, None, 4] + dxy[:, :, None] * (offsets * dt)[None, None, :, None]
    obs_idx = np.arange(t)[:, None] + offsets[None]  # [t, K]
    oxy, oh, present = obs.xy[obs_idx], obs.heading[obs_idx], obs.present[obs_idx]  # [t, K, N]
    ol, ow = obs.size[:, 0] / 2, obs.size[:, 1] / 2
    hits = boxes_intersect(
        centers[..., None, :], heading[:, :, None, None], hl, hw, oxy[None], oh[None], ol, ow
    )  # [P, t, K, N]
    hits &= present[None]
    hits &= _valid_tracks(obs, ignore_tokens)[None, None, None]
    hits &= (speed >= cfg.stopped_speed_threshold)[:, :, None, None]
    # A hit counts if the track is ahead, or ego is in multiple lanes / off-road / its rear axle in
    # an intersection and the track is not behind. The track heading is the first-seen one; only
    # the centroid (current step) enters the angle test.
    rear = st[..., :3][:, :, None, None]  # [P, t, 1, 1, 3]
    ang = _angle_to(rear, oxy[None])  # [P, t, K, N]
    ahead = ang < np.deg2rad(cfg.ahead_deg)
    not_behind = ang <= np.deg2rad(cfg.behind_deg)
    flag = (areas.multiple_lanes | areas.non_drivable | areas.rear_axle_in_intersection)[:, :t]
    counts = ahead | (flag[:, :, None, None] & not_behind)
    # Each token is judged at its first hit in (t, k) order; a non-counting hit ignores it later.
    flat_hits = hits.transpose(0, 3, 1, 2).reshape(p, n, -1)
    first, any_hit = first_true(flat_hits)
    flat_counts = counts.transpose(0, 3, 1, 2).reshape(p, n, -1)
    fatal = any_hit & np.take_along_axis(flat_counts, first[..., None], -1)[..., 0]
    return np.where(fatal.any(-1), 0.0, 1.0)
