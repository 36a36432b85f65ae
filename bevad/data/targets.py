"""Training targets computed from the logged future of one episode, in the current ego frame.

Each frame of a log gets the targets the planners and the detection head learn from. They are
computed once at conversion time (cheap, and exact at episode ends, where a validity mask says how
far the log reaches):

* the entangled trajectory: ``N_t`` poses ``(x, y, heading)`` every ``trajectory_dt`` seconds;
* the disentangled representation: a path of ``N_p`` points ``path_spacing`` metres apart along the
  driven path, plus the speed and the cumulative travelled distance at each trajectory step;
* the NAVSIM trajectory: ``num_navsim_poses`` poses every ``navsim_dt`` seconds;
* detection boxes ``(x, y, z, length, width, height, yaw)`` with velocity and class, padded.

Everything is expressed in the ego frame of the current frame (rear axle, x forward, y left) with
:func:`bevad.geometry.world_to_local_poses`. Future poses are found by linear interpolation in
time (headings unwrapped first), so a 10 Hz log sampled at 0.2 s hits logged poses exactly. The
driven path is densified with cubic Hermite segments whose tangents follow the logged headings
(the reference implementation interpolates each pose pair 16x) and resampled by arc length.

Where the log ends early, entries are flagged invalid and filled so that they stay finite and
plausible: trajectory poses and speeds hold the last logged state, the distance holds the total,
and path points continue straight along the last driving direction.

Examples:
    >>> import numpy as np
    >>> times = np.arange(5) * 0.1
    >>> poses = np.stack([np.arange(5) * 1.0, np.zeros(5), np.zeros(5)], -1)  # 10 m/s along x
    >>> local, valid = future_poses(times, poses, 0, [0.2, 0.4, 0.6])
    >>> local[:, 0].round(6).tolist(), valid.tolist()
    ([2.0, 4.0, 4.0], [True, True, False])
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from bevad.geometry import world_to_local_poses, wrap_angle
from tensordict_specs import keys as K
from tensordict_specs.specs import Horizons

__all__ = [
    "DenseTrack",
    "TargetConfig",
    "box_targets",
    "densify_track",
    "driven_path",
    "episode_targets",
    "future_poses",
    "future_values",
    "traffic_light_category",
]

# A target time within this many seconds past the last logged frame still counts as logged
# (timestamps are integer nanoseconds; float rounding must not drop the last pose).
_TIME_EPS = 1e-6


@dataclass
class TargetConfig(Horizons):
    """Horizons and box settings of the targets (the contract fixes the shapes).

    The horizon fields (``num_trajectory_steps``, ``trajectory_dt``, ``num_path_points``,
    ``path_spacing``, ``num_navsim_poses``, ``navsim_dt``) are inherited from
    :class:`tensordict_specs.specs.Horizons`.

    Args:
        max_boxes: M, detection targets per frame (the nearest M in range are kept).
        bev_range: half size of the square BEV range in metres; boxes whose centre lies outside
            ``|x| <= bev_range and |y| <= bev_range`` are dropped (reference: 40 m).
        path_subdivisions: Hermite sub-segments per logged pose pair when densifying the path.
        traffic_light_size: ``(length, width, height)`` of a traffic-light head box (the log
            gives only the head's position; this is the size the renderer draws).
    """

    max_boxes: int = 64
    bev_range: float = 40.0
    path_subdivisions: int = 16
    traffic_light_size: tuple[float, float, float] = (0.35, 0.35, 1.0)

    def __post_init__(self) -> None:
        for name in ("num_trajectory_steps", "num_path_points", "num_navsim_poses", "max_boxes"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"TargetConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("trajectory_dt", "path_spacing", "navsim_dt", "bev_range"):
            if float(getattr(self, name)) <= 0:
                raise ValueError(f"TargetConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if int(self.path_subdivisions) < 1:
            raise ValueError(
                f"TargetConfig.path_subdivisions must be >= 1, got {self.path_subdivisions!r}"
            )


def _check_track(times: np.ndarray, poses: np.ndarray) -> None:
    if times.ndim != 1 or poses.shape != (times.shape[0], 3):
        raise ValueError(
            f"expected times [T] and poses [T, 3], got {list(times.shape)} and {list(poses.shape)}"
        )
    if times.shape[0] and not np.all(np.diff(times) > 0):
        raise ValueError("frame timestamps must be strictly increasing within an episode")


def future_values(
    times: np.ndarray, values: np.ndarray, index: int, offsets: Sequence[float]
) -> tuple[np.ndarray, np.ndarray]:
    """Values ``[T, ...]`` interpolated at ``times[index] + offsets``, held after the log end.

    Args:
        times: ``[T]`` seconds, strictly increasing.
        values: ``[T]`` or ``[T, D]`` per-frame values.
        index: the current frame.
        offsets: ``[K]`` seconds into the future (positive).

    Returns:
        ``(future [K] or [K, D], valid [K])``.
    """
    target = times[index] + np.asarray(offsets, dtype=np.float64)
    valid = target <= times[-1] + _TIME_EPS
    clipped = np.minimum(target, times[-1])
    vals = np.asarray(values, dtype=np.float64)
    if vals.ndim == 1:
        return np.interp(clipped, times, vals), valid
    out = np.stack([np.interp(clipped, times, vals[:, d]) for d in range(vals.shape[1])], -1)
    return out, valid


def future_poses(
    times: np.ndarray, poses: np.ndarray, index: int, offsets: Sequence[float]
) -> tuple[np.ndarray, np.ndarray]:
    """Future world poses at ``times[index] + offsets`` in the ego frame of frame ``index``.

    Args:
        times: ``[T]`` seconds, strictly increasing.
        poses: ``[T, 3]`` world poses ``(x, y, heading)`` at the rear axle.
        index: the current frame.
        offsets: ``[K]`` seconds into the future.

    Returns:
        ``(local [K, 3], valid [K])``; poses past the log end hold the last logged pose.
    """
    times = np.asarray(times, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    _check_track(times, poses)
    unwrapped = np.stack([poses[:, 0], poses[:, 1], np.unwrap(poses[:, 2])], -1)
    world, valid = future_values(times, unwrapped, index, offsets)
    local = world_to_local_poses(world, poses[index])
    return local, valid


@dataclass
class DenseTrack:
    """The driven path of an episode, densified.

    Attributes:
        points: ``[(T - 1) * S + 1, 2]`` world positions; frame ``i`` is at ``points[i * S]``.
        arc: ``[(T - 1) * S + 1]`` cumulative arc length from the first frame, metres.
        direction: ``[T, 2]`` unit driving direction at each frame (heading, flipped when
            reversing), used to continue the path past the log end.
        subdivisions: S.
    """

    points: np.ndarray
    arc: np.ndarray
    direction: np.ndarray
    subdivisions: int

    def arc_at_frames(self) -> np.ndarray:
        """``[T]`` cumulative arc length at each logged frame."""
        return self.arc[:: self.subdivisions]


def densify_track(poses: np.ndarray, subdivisions: int = 16) -> DenseTrack:
    """Cubic Hermite densification of logged poses ``[T, 3]``.

    Each pose pair is joined by a Hermite segment whose end tangents follow the logged headings,
    scaled to the chord length (sign flipped where the ego reverses), so a straight drive stays
    exactly straight and a constant-curvature turn is followed to within millimetres.

    Args:
        poses: ``[T, 3]`` world poses.
        subdivisions: sub-segments per pose pair.

    Returns:
        The :class:`DenseTrack`.
    """
    poses = np.asarray(poses, dtype=np.float64)
    xy, heading = poses[:, :2], poses[:, 2]
    s = int(subdivisions)
    direction = np.stack([np.cos(heading), np.sin(heading)], -1)
    if len(poses) < 2:
        return DenseTrack(xy.copy(), np.zeros(len(xy)), direction, s)
    chord = xy[1:] - xy[:-1]  # [T-1, 2]
    length = np.linalg.norm(chord, axis=-1)
    # A reversing ego moves against its heading: point the tangents along the motion.
    forward = np.sign(np.einsum("ij,ij->i", chord, direction[:-1]))
    forward[forward == 0] = 1.0
    m0 = direction[:-1] * (length * forward)[:, None]
    m1 = direction[1:] * (length * forward)[:, None]
    u = np.arange(s) / s  # [S], the segment end comes from the next segment's start
    h00 = 2 * u**3 - 3 * u**2 + 1
    h10 = u**3 - 2 * u**2 + u
    h01 = -2 * u**3 + 3 * u**2
    h11 = u**3 - u**2
    seg = (
        h00[None, :, None] * xy[:-1, None]
        + h10[None, :, None] * m0[:, None]
        + h01[None, :, None] * xy[1:, None]
        + h11[None, :, None] * m1[:, None]
    )  # [T-1, S, 2]
    points = np.concatenate([seg.reshape(-1, 2), xy[-1:]], 0)
    steps = np.linalg.norm(np.diff(points, axis=0), axis=-1)
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    # Direction of travel per frame: heading, flipped while reversing.
    sign = np.concatenate([forward, forward[-1:]])
    return DenseTrack(points, arc, direction * sign[:, None], s)


def driven_path(
    track: DenseTrack,
    pose: np.ndarray,
    index: int,
    num_points: int,
    spacing: float,
    end: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Points ``spacing, 2 * spacing, ...`` metres along the path driven after frame ``index``.

    Args:
        track: the episode's :class:`DenseTrack`.
        pose: ``[3]`` world pose of frame ``index`` (the ego frame of the output).
        index: the current frame.
        num_points: N_p.
        spacing: metres between points.
        end: treat the log as ending at this frame (``>= index``; None: its last frame).

    Returns:
        ``(path [N_p, 2], valid [N_p])`` in the ego frame; points past the end of the driven path
        continue straight along the last driving direction and are invalid.
    """
    last = len(track.direction) - 1 if end is None else int(end)
    if not index <= last < len(track.direction):
        raise ValueError(f"driven_path: end={end} must be in [{index}, {len(track.direction) - 1}]")
    start, stop = index * track.subdivisions, last * track.subdivisions + 1
    pts, arc = track.points[start:stop], track.arc[start:stop] - track.arc[start]
    wanted = spacing * np.arange(1, num_points + 1, dtype=np.float64)
    total = arc[-1]
    valid = wanted <= total + _TIME_EPS
    x = np.interp(np.minimum(wanted, total), arc, pts[:, 0])
    y = np.interp(np.minimum(wanted, total), arc, pts[:, 1])
    extra = np.maximum(wanted - total, 0.0)
    end_dir = track.direction[last]
    world = np.stack([x + extra * end_dir[0], y + extra * end_dir[1], np.zeros_like(x)], -1)
    local = world_to_local_poses(world, np.asarray(pose, dtype=np.float64))
    return local[:, :2], valid


def traffic_light_category(state: str) -> str:
    """Detection class of a signal head: yellow counts as red, anything but red/yellow as green.

    This is the reference's class mapping (off/unknown heads count as green).
    """
    return "traffic_light.red" if state in ("red", "yellow") else "traffic_light.green"


def box_targets(
    objects: Sequence,
    ego_pose: np.ndarray,
    *,
    max_boxes: int,
    bev_range: float,
    classes: Sequence[str] = K.DETECTION_CLASSES,
    traffic_lights: Sequence = (),
    traffic_light_size: Sequence[float] = (0.35, 0.35, 1.0),
) -> dict[str, np.ndarray]:
    """Detection targets of one frame in the ego frame, nearest first, padded to ``max_boxes``.

    Args:
        objects: :class:`bevad.logs.records.ObjectState` records of the frame (world frame).
        ego_pose: ``[3]`` world pose of the ego (rear axle).

    Keyword Args:
        max_boxes: M.
        bev_range: boxes with ``|x| > bev_range`` or ``|y| > bev_range`` are dropped.
        classes: the label vocabulary; objects of another category are dropped.
        traffic_lights: :class:`bevad.logs.records.TrafficLightState` heads, added as static
            boxes of class ``traffic_light.red``/``green`` (the reference includes
            traffic-control elements in the detection targets).
        traffic_light_size: box size of a head.

    Returns:
        ``boxes [M, 7]`` (x, y, z, length, width, height, yaw), ``velocity [M, 2]`` (the object's
        world velocity rotated into the ego frame), ``labels [M]`` int64, ``mask [M]`` bool.
    """
    ego_pose = np.asarray(ego_pose, dtype=np.float64)
    rows, vels, labels = [], [], []
    heads = [
        SimpleNamespace(
            category=traffic_light_category(tl.state),
            center=np.asarray(tl.position, dtype=np.float64),
            size=np.asarray(traffic_light_size, dtype=np.float64),
            yaw=0.0,
            velocity=np.zeros(2),
        )
        for tl in traffic_lights
    ]
    for obj in [*objects, *heads]:
        if obj.category not in classes:
            continue
        center = np.asarray(obj.center, dtype=np.float64)
        local = world_to_local_poses(np.array([[center[0], center[1], obj.yaw]]), ego_pose)[0]
        if abs(local[0]) > bev_range or abs(local[1]) > bev_range:
            continue
        size = np.asarray(obj.size, dtype=np.float64)
        rows.append([local[0], local[1], center[2], size[0], size[1], size[2], local[2]])
        c, s = np.cos(ego_pose[2]), np.sin(ego_pose[2])
        vx, vy = np.asarray(obj.velocity, dtype=np.float64)[:2]
        vels.append([c * vx + s * vy, -s * vx + c * vy])
        labels.append(classes.index(obj.category))
    boxes = np.zeros((max_boxes, 7), np.float32)
    velocity = np.zeros((max_boxes, 2), np.float32)
    label_arr = np.zeros(max_boxes, np.int64)
    mask = np.zeros(max_boxes, bool)
    if rows:
        rows_a = np.asarray(rows)
        order = np.argsort(np.hypot(rows_a[:, 0], rows_a[:, 1]), kind="stable")[:max_boxes]
        n = len(order)
        boxes[:n] = rows_a[order]
        velocity[:n] = np.asarray(vels)[order]
        label_arr[:n] = np.asarray(labels)[order]
        mask[:n] = True
    return {"boxes": boxes, "velocity": velocity, "labels": label_arr, "mask": mask}


def _clean_ends(perturbed: Sequence[bool] | np.ndarray | None, n: int) -> np.ndarray:
    """``[T]`` per frame, the last frame of its noise-free future (see :func:`episode_targets`).

    Examples:
        >>> _clean_ends([False, False, True, False, True, False], 6).tolist()
        [2, 2, 2, 4, 4, 5]
    """
    if perturbed is None:
        return np.full(n, n - 1)
    flags = np.asarray(perturbed, dtype=bool)
    if flags.shape != (n,):
        raise ValueError(f"perturbed must be [T] = [{n}] booleans, got shape {flags.shape}")
    ends = np.full(n, n - 1)
    nxt = n - 1
    for i in range(n - 1, -1, -1):  # the next flagged frame at or after i
        if flags[i]:
            nxt = i
        ends[i] = nxt
    return ends


def episode_targets(
    times: np.ndarray,
    poses: np.ndarray,
    speeds: np.ndarray,
    objects: Sequence[Sequence],
    cfg: TargetConfig,
    traffic_lights: Sequence[Sequence] | None = None,
    perturbed: Sequence[bool] | np.ndarray | None = None,
) -> dict[tuple[str, str], np.ndarray]:
    """All targets of every frame of one episode.

    A perturbed collection (:mod:`bevad.world.perturbation`) flags the frames whose control
    carries a steering pulse. Their futures contain the noise, so for every frame the log counts
    as ending at the next flagged frame (the frame itself when it is flagged): what lies beyond
    is marked invalid exactly like the end of a log. Detection targets are not affected.

    Args:
        times: ``[T]`` seconds, strictly increasing.
        poses: ``[T, 3]`` world ego poses (rear axle).
        speeds: ``[T]`` signed ego speeds, m/s.
        objects: per frame, the list of :class:`~bevad.logs.records.ObjectState`.
        cfg: horizons and box settings.
        traffic_lights: per frame, the :class:`~bevad.logs.records.TrafficLightState` heads.
        perturbed: ``[T]`` bool, frames whose control carries a steering pulse (None: none).

    Returns:
        ``{target key: array [T, ...]}`` for every ``target.*`` key of the contract.

    Examples:
        >>> import numpy as np
        >>> t = np.arange(40) * 0.1
        >>> poses = np.stack([5.0 * t, np.zeros(40), np.zeros(40)], -1)
        >>> out = episode_targets(t, poses, np.full(40, 5.0), [[]] * 40, TargetConfig())
        >>> out[("target", "distance")][0, :3].round(6).tolist()
        [1.0, 2.0, 3.0]
    """
    times = np.asarray(times, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    speeds = np.asarray(speeds, dtype=np.float64)
    _check_track(times, poses)
    n = len(times)
    if len(objects) != n or speeds.shape != (n,):
        raise ValueError(
            f"expected {n} speeds and {n} object lists, got {speeds.shape} / {len(objects)}"
        )
    ends = _clean_ends(perturbed, n)
    track = densify_track(poses, cfg.path_subdivisions)
    arc_frames = track.arc_at_frames()
    traj_off = cfg.trajectory_dt * np.arange(1, cfg.num_trajectory_steps + 1)
    nav_off = cfg.navsim_dt * np.arange(1, cfg.num_navsim_poses + 1)
    nt, nn, npth, m = (
        cfg.num_trajectory_steps,
        cfg.num_navsim_poses,
        cfg.num_path_points,
        cfg.max_boxes,
    )
    out = {
        K.TARGET_TRAJECTORY: np.zeros((n, nt, 3), np.float32),
        K.TARGET_TRAJECTORY_VALID: np.zeros((n, nt), bool),
        K.TARGET_SPEED: np.zeros((n, nt), np.float32),
        K.TARGET_DISTANCE: np.zeros((n, nt), np.float32),
        K.TARGET_PATH: np.zeros((n, npth, 2), np.float32),
        K.TARGET_PATH_VALID: np.zeros((n, npth), bool),
        K.TARGET_NAVSIM_TRAJECTORY: np.zeros((n, nn, 3), np.float32),
        K.TARGET_NAVSIM_TRAJECTORY_VALID: np.zeros((n, nn), bool),
        K.TARGET_BOXES: np.zeros((n, m, 7), np.float32),
        K.TARGET_BOX_VELOCITY: np.zeros((n, m, 2), np.float32),
        K.TARGET_LABELS: np.zeros((n, m), np.int64),
        K.TARGET_BOX_MASK: np.zeros((n, m), bool),
    }
    for i in range(n):
        e = ends[i] + 1  # the log as this frame may learn from it
        tm, ps = times[:e], poses[:e]
        traj, valid = future_poses(tm, ps, i, traj_off)
        out[K.TARGET_TRAJECTORY][i], out[K.TARGET_TRAJECTORY_VALID][i] = traj, valid
        out[K.TARGET_SPEED][i] = future_values(tm, speeds[:e], i, traj_off)[0]
        out[K.TARGET_DISTANCE][i] = (
            future_values(tm, arc_frames[:e], i, traj_off)[0] - arc_frames[i]
        )
        nav, nav_valid = future_poses(tm, ps, i, nav_off)
        out[K.TARGET_NAVSIM_TRAJECTORY][i], out[K.TARGET_NAVSIM_TRAJECTORY_VALID][i] = (
            nav,
            nav_valid,
        )
        path, path_valid = driven_path(track, poses[i], i, npth, cfg.path_spacing, end=ends[i])
        out[K.TARGET_PATH][i], out[K.TARGET_PATH_VALID][i] = path, path_valid
        boxes = box_targets(
            objects[i],
            poses[i],
            max_boxes=m,
            bev_range=cfg.bev_range,
            traffic_lights=traffic_lights[i] if traffic_lights is not None else (),
            traffic_light_size=cfg.traffic_light_size,
        )
        out[K.TARGET_BOXES][i] = boxes["boxes"]
        out[K.TARGET_BOX_VELOCITY][i] = boxes["velocity"]
        out[K.TARGET_LABELS][i] = boxes["labels"]
        out[K.TARGET_BOX_MASK][i] = boxes["mask"]
    # Headings are relative angles; keep them in [-pi, pi) after float32 rounding.
    for key in (K.TARGET_TRAJECTORY, K.TARGET_NAVSIM_TRAJECTORY):
        out[key][..., 2] = wrap_angle(out[key][..., 2])
    return out
