"""NC (``pdms.md`` 1.4) and TTC (1.8), vectorised over proposals, steps, tracks and scenes.

NAVSIM walks time steps in order and keeps an ignore list of tokens. Since an ignored token only
affects later contacts with the same token, both metrics reduce to: judge each (proposal, track)
pair at its *first* relevant contact. That is computed here with array ops instead of loops.

The proposals of many scenes are judged in one call: ``scene_of[b]`` names the scene of
proposal row ``b`` and the scenes' tracks are padded into one :class:`TrackBatch` (padding is
never present, so it never hits).

Examples:
    >>> import numpy as np
    >>> first_true(np.array([[False, True, True], [False, False, False]]))
    (array([1, 0]), array([ True, False]))
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from navsim_adapter.metrics.areas import EgoAreas
from navsim_adapter.metrics.boxes import boxes_intersect
from navsim_adapter.scene import AGENT_TYPES, Observation
from navsim_adapter.simulation import PACIFICA, StateIndex, VehicleParameters

__all__ = [
    "CollisionConfig",
    "TrackBatch",
    "first_true",
    "no_at_fault_collision",
    "time_to_collision",
]

#: nuPlan's Agent classes (``is_track_stopped`` judges them by speed, everything else is stopped).
_AGENT_CLASSES = frozenset({"vehicle", "pedestrian", "bicycle"})


class CollisionConfig:
    """Thresholds of the collision checks (nuPlan / NAVSIM defaults)."""

    stopped_ego_speed = 5e-2  # get_collision_type's ego test (nuPlan default 5e-02)
    stopped_track_speed = 5e-2  # nuPlan is_track_stopped default stopped_speed_threshhold
    stopped_speed_threshold = 5e-3  # TTC skips slower ego states (the scorer config's value)
    behind_deg = 150.0  # nuPlan is_agent_behind default angle_tolerance
    ahead_deg = 30.0  # nuPlan is_agent_ahead default angle_tolerance
    ttc_offsets = (0, 3, 6, 9)  # np.arange(0, 10, 3) steps of 0.1 s


@dataclass
class TrackBatch:
    """The tracks of ``S`` scenes' observations, padded to ``N`` tracks and ``T`` steps.

    Attributes:
        xy: ``[S, T, N, 2]`` box centres. heading: ``[S, T, N]``; cos, sin: of the heading.
        present: ``[S, T, N]`` bool (False for padding and past a scene's last step).
        half_length, half_width: ``[S, N]`` first-seen half sizes.
        first_speed: ``[S, N]`` speed at first appearance (nuPlan ``is_track_stopped`` reads it).
        is_agent: ``[S, N]`` in nuPlan ``AGENT_TYPES`` (an at-fault hit gives 0, else 0.5).
        agent_class: ``[S, N]`` an nuPlan Agent (vehicle, pedestrian, bicycle).
        num_steps: ``[S]`` each scene's observation length.
    """

    xy: np.ndarray
    heading: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    present: np.ndarray
    half_length: np.ndarray
    half_width: np.ndarray
    first_speed: np.ndarray
    is_agent: np.ndarray
    agent_class: np.ndarray
    num_steps: np.ndarray

    @classmethod
    def stack(cls, observations: Sequence[Observation]) -> TrackBatch:
        s = len(observations)
        n = max((len(o) for o in observations), default=0)
        t = max((o.num_steps for o in observations), default=0)
        out = cls(
            xy=np.zeros((s, t, n, 2)),
            heading=np.zeros((s, t, n)),
            cos=np.ones((s, t, n)),
            sin=np.zeros((s, t, n)),
            present=np.zeros((s, t, n), dtype=bool),
            half_length=np.zeros((s, n)),
            half_width=np.zeros((s, n)),
            first_speed=np.zeros((s, n)),
            is_agent=np.zeros((s, n), dtype=bool),
            agent_class=np.zeros((s, n), dtype=bool),
            num_steps=np.array([o.num_steps for o in observations], dtype=np.int64),
        )
        for i, o in enumerate(observations):
            k, steps = len(o), o.num_steps
            if k == 0:
                continue
            out.xy[i, :steps, :k] = o.xy
            out.heading[i, :steps, :k] = o.heading
            out.cos[i, :steps, :k] = np.cos(o.heading)
            out.sin[i, :steps, :k] = np.sin(o.heading)
            out.present[i, :steps, :k] = o.present
            out.half_length[i, :k] = o.size[:, 0] / 2
            out.half_width[i, :k] = o.size[:, 1] / 2
            out.first_speed[i, :k] = o.first_speed()
            out.is_agent[i, :k] = [c in AGENT_TYPES for c in o.types]
            out.agent_class[i, :k] = [c in _AGENT_CLASSES for c in o.types]
        return out

    @property
    def num_tracks(self) -> int:
        return int(self.present.shape[2])

    def select(self, keep: np.ndarray) -> TrackBatch:
        """The tracks where ``keep`` (``[S, N]`` bool), packed to the front, padding the rest."""
        n = int(keep.sum(1).max()) if keep.size else 0
        order = np.argsort(~keep, axis=1, kind="stable")[:, :n]  # kept tracks first, in order
        valid = np.take_along_axis(keep, order, 1)

        def per_track(a: np.ndarray) -> np.ndarray:
            return np.take_along_axis(a, order, 1)

        def per_step(a: np.ndarray) -> np.ndarray:
            idx = order[:, None, :, None] if a.ndim == 4 else order[:, None, :]
            return np.take_along_axis(a, idx, 2)

        return TrackBatch(
            xy=per_step(self.xy),
            heading=per_step(self.heading),
            cos=per_step(self.cos),
            sin=per_step(self.sin),
            present=per_step(self.present) & valid[:, None, :],
            half_length=per_track(self.half_length),
            half_width=per_track(self.half_width),
            first_speed=per_track(self.first_speed),
            is_agent=per_track(self.is_agent),
            agent_class=per_track(self.agent_class),
            num_steps=self.num_steps,
        )


def first_true(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the first True along the last axis, and whether there is one."""
    any_true = mask.any(-1)
    return np.argmax(mask, axis=-1), any_true


def _angle_to(ego_pose: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
    """|angle| between ego heading and the rear-axle -> target vector; broadcasts."""
    vec = target_xy - ego_pose[..., :2]
    ang = np.arctan2(vec[..., 1], vec[..., 0]) - ego_pose[..., 2]
    return np.abs((ang + np.pi) % (2 * np.pi) - np.pi)


def _batch(obs: Observation | TrackBatch, scene_of: np.ndarray | None, rows: int):
    tracks = obs if isinstance(obs, TrackBatch) else TrackBatch.stack([obs])
    scene_of = np.zeros(rows, dtype=np.int64) if scene_of is None else np.asarray(scene_of)
    return tracks, scene_of


def _near_tracks(
    corners: np.ndarray,
    tracks: TrackBatch,
    scene_of: np.ndarray,
    steps: int,
    margin: np.ndarray | float,
) -> np.ndarray:
    """``[S, N]`` whether a track's box can reach its scene's swept ego bounding box (+ margin).

    A cheap conservative prefilter: a track whose every present position over ``steps`` lies
    outside the axis-aligned box around all ego corners of its scene, grown by the track's
    half diagonal and ``margin`` (``[S]`` or a number), cannot intersect any ego (or projected
    ego) box, so dropping it changes no result.
    """
    s = tracks.present.shape[0]
    pts = corners[..., :4, :].reshape(len(corners), -1, 2)
    lo = np.full((s, 2), np.inf)
    hi = np.full((s, 2), -np.inf)
    np.minimum.at(lo, scene_of, pts.min(1))
    np.maximum.at(hi, scene_of, pts.max(1))
    margin = np.broadcast_to(np.asarray(margin, dtype=np.float64), (s,))[:, None]
    lo, hi = lo - margin, hi + margin
    xy = tracks.xy[:, :steps]  # [S, steps, N, 2]
    r = np.hypot(tracks.half_length, tracks.half_width)[:, None, :, None]  # [S, 1, N, 1]
    inside = np.all((xy >= lo[:, None, None] - r) & (xy <= hi[:, None, None] + r), axis=-1)
    return (inside & tracks.present[:, :steps]).any(1)


def no_at_fault_collision(
    states: np.ndarray,
    corners: np.ndarray,
    areas: EgoAreas,
    obs: Observation | TrackBatch,
    *,
    scene_of: np.ndarray | None = None,
    vehicle: VehicleParameters = PACIFICA,
    cfg: type[CollisionConfig] = CollisionConfig,
) -> np.ndarray:
    """``[P]`` NC in {0, 0.5, 1}.

    Args:
        states: ``[P, T, 11]`` simulated states (T <= the observation's steps).
        corners: ``[P, T, 5, 2]`` ego corners and centre.
        areas: per-state map flags.
        obs: the scoring observation, or the padded tracks of several scenes.
        scene_of: ``[P]`` scene of each row in ``obs`` (a :class:`TrackBatch`); default all 0.
        vehicle: ego dimensions.
        cfg: thresholds.

    Returns:
        ``[P]`` float scores.
    """
    p, t = states.shape[:2]
    tracks, scene_of = _batch(obs, scene_of, p)
    if tracks.num_tracks:
        tracks = tracks.select(_near_tracks(corners, tracks, scene_of, t, 0.0))
    if tracks.num_tracks == 0:
        return np.ones(p)
    hl, hw = vehicle.length / 2, vehicle.width / 2
    center = corners[:, :, 4]  # [P, T, 2]
    heading = states[..., StateIndex.HEADING]
    oxy = tracks.xy[scene_of, :t]  # [P, T, N, 2]
    o_dir = (tracks.cos[scene_of, :t], tracks.sin[scene_of, :t])  # [P, T, N]
    ol, ow = tracks.half_length[scene_of, None], tracks.half_width[scene_of, None]  # [P, 1, N]
    hits = boxes_intersect(
        center[:, :, None], heading[:, :, None], hl, hw, oxy, o_dir, ol, ow
    )  # [P, T, N]
    hits &= tracks.present[scene_of, :t]
    first, any_hit = first_true(hits.transpose(0, 2, 1))  # [P, N]
    pi, ni = np.nonzero(any_hit)
    if len(pi) == 0:
        return np.ones(p)
    ti, si = first[pi, ni], scene_of[pi]
    state = states[pi, ti]
    ego_speed = np.hypot(state[:, StateIndex.VELOCITY_X], state[:, StateIndex.VELOCITY_Y])
    # nuPlan is_track_stopped: any non-Agent is stopped; Agents by their first-seen speed.
    track_stopped = ~tracks.agent_class[si, ni] | (
        tracks.first_speed[si, ni] <= cfg.stopped_track_speed
    )
    track_xy = tracks.xy[si, ti, ni]
    behind = _angle_to(state[:, :3], track_xy) > np.deg2rad(cfg.behind_deg)
    # Front bumper: the FL-FR segment, a zero-length box at the front-centre.
    front_center = center[pi, ti] + hl * np.stack(
        [np.cos(heading[pi, ti]), np.sin(heading[pi, ti])], -1
    )
    front = boxes_intersect(
        front_center,
        heading[pi, ti],
        0.0,
        hw,
        track_xy,
        tracks.heading[si, ti, ni],
        tracks.half_length[si, ni],
        tracks.half_width[si, ni],
    )
    lateral_fault = areas.multiple_lanes[pi, ti] | areas.non_drivable[pi, ti]
    stopped_ego = ego_speed <= cfg.stopped_ego_speed
    at_fault = ~stopped_ego & (track_stopped | (~behind & (front | lateral_fault)))
    score_if_fault = np.where(tracks.is_agent[si, ni], 0.0, 0.5)
    per_pair = np.where(at_fault, score_if_fault, 1.0)
    out = np.ones(p)
    np.minimum.at(out, pi, per_pair)
    return out


def time_to_collision(
    states: np.ndarray,
    corners: np.ndarray,
    areas: EgoAreas,
    obs: Observation | TrackBatch,
    *,
    num_states: int | None = None,
    scene_of: np.ndarray | None = None,
    vehicle: VehicleParameters = PACIFICA,
    cfg: type[CollisionConfig] = CollisionConfig,
) -> np.ndarray:
    """``[P]`` TTC in {0, 1}: projections of the ego box by 0, 0.3, 0.6, 0.9 s (constant heading).

    Args:
        states: ``[P, T, 11]`` simulated states.
        corners: ``[P, T, 5, 2]`` ego corners and centre.
        areas: per-state map flags.
        obs: the observation (or the padded tracks of several scenes); state t with offset k is
            tested against step t + k.
        num_states: states evaluated (default: all that fit, ``min(T, T_obs - 9)``; v2 gives 32).
        scene_of: ``[P]`` scene of each row in ``obs`` (a :class:`TrackBatch`); default all 0.
        vehicle: ego dimensions.
        cfg: thresholds.

    Returns:
        ``[P]`` float scores.
    """
    p, t_all = states.shape[:2]
    tracks, scene_of = _batch(obs, scene_of, p)
    offsets = np.asarray(cfg.ttc_offsets)
    reach_steps = int(offsets.max())
    if num_states is None:
        t_scene = np.minimum(t_all, tracks.num_steps - reach_steps)  # [S]
    else:
        t_scene = np.full(len(tracks.num_steps), num_states)
    t = int(t_scene.max(initial=0))
    if tracks.num_tracks == 0 or t <= 0:
        return np.ones(p)
    # Projected boxes reach at most speed * 0.9 s beyond the swept ego boxes.
    speed_all = np.hypot(states[:, :t, StateIndex.VELOCITY_X], states[:, :t, StateIndex.VELOCITY_Y])
    max_speed = np.zeros(len(t_scene))
    np.maximum.at(max_speed, scene_of, speed_all.max(1))
    reach = max_speed * float(offsets.max()) * 0.1
    tracks = tracks.select(_near_tracks(corners[:, :t], tracks, scene_of, t + reach_steps, reach))
    if tracks.num_tracks == 0:
        return np.ones(p)
    n = tracks.num_tracks
    hl, hw = vehicle.length / 2, vehicle.width / 2
    st = states[:, :t]
    heading = st[..., StateIndex.HEADING]
    speed = speed_all  # [P, t]
    cos_h, sin_h = np.cos(heading), np.sin(heading)
    dxy = np.stack([cos_h, sin_h], -1) * speed[..., None]  # per second
    dt = 0.1
    centers = corners[:, :t, None, 4] + dxy[:, :, None] * (offsets * dt)[None, None, :, None]
    steps = tracks.present.shape[1]
    obs_idx = np.minimum(np.arange(t)[:, None] + offsets[None], steps - 1)  # [t, K]
    at = (scene_of[:, None, None], obs_idx[None])
    oxy, present = tracks.xy[at], tracks.present[at]  # [P, t, K, N(, 2)]
    o_dir = (tracks.cos[at], tracks.sin[at])
    ol = tracks.half_length[scene_of, None, None]  # [P, 1, 1, N]
    ow = tracks.half_width[scene_of, None, None]
    ego_dir = (cos_h[:, :, None, None], sin_h[:, :, None, None])
    hits = boxes_intersect(
        centers[..., None, :], ego_dir, hl, hw, oxy, o_dir, ol, ow
    )  # [P, t, K, N]
    hits &= present
    hits &= (speed >= cfg.stopped_speed_threshold)[:, :, None, None]
    hits &= (np.arange(t)[None] < t_scene[scene_of, None])[:, :, None, None]
    # Each token is judged at its first hit in (t, k) order; a non-counting hit ignores it later.
    first, any_hit = first_true(hits.transpose(0, 3, 1, 2).reshape(p, n, -1))  # [P, N]
    pi, ni = np.nonzero(any_hit)
    if len(pi) == 0:
        return np.ones(p)
    ti, ki = np.divmod(first[pi, ni], len(offsets))
    # It counts if the track is ahead, or ego is in multiple lanes / off-road / its rear axle
    # in an intersection and the track is not behind. Only the centroid (at step t + k) enters
    # the angle test, from the rear axle of state t.
    ang = _angle_to(st[pi, ti, :3], oxy[pi, ti, ki, ni])
    flag = areas.multiple_lanes | areas.non_drivable | areas.rear_axle_in_intersection
    counts = (ang < np.deg2rad(cfg.ahead_deg)) | (
        flag[pi, ti] & (ang <= np.deg2rad(cfg.behind_deg))
    )
    out = np.ones(p)
    out[pi[counts]] = 0.0
    return out
