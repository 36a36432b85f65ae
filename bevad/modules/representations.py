"""Plan representations: what the planner regresses or denoises, and how it becomes plan keys.

Three variants (paper sec. 3.4, reference "Representations"):

============  ==========================================  ============================
name          groups (normalised, per frame)              targets read
============  ==========================================  ============================
disentangled  ``path [N_p, 2]`` + ``distance [N_t, 1]``   target.path, target.distance
entangled     ``trajectory [N_t, 4]`` (x, y, sin, cos)    target.trajectory
navsim        ``navsim_trajectory [8, 4]`` (x, y, sin, cos) target.navsim_trajectory
============  ==========================================  ============================

Normalisation as the reference: ``x -> x / 25 - 1``, ``y -> y / 25`` (so x in [0, 50] m and
\\|y\\| <= 25 m map to [-1, 1]), distance ``d -> d / 20 - 1`` (d in [0, 40] m), sin/cos raw.

Every variant decodes to the same plan keys, so the controller and the scorer need not know which
one was used: ``plan.path [N_p, 2]``, ``plan.distance [N_t]``, ``plan.speed [N_t]``,
``plan.trajectory [N_t, 3]`` and ``plan.trajectory_valid [N_t]``.

Deviation from the reference: the disentangled trajectory rollout interpolates along the path
polyline (origin prepended) at the planned distances, instead of fitting a degree-6 Bezier to it.
The polyline passes through every planned point, needs no least-squares fit, and marks a step
invalid exactly when its distance runs past the path's end (the reference: Bezier t > 1).
"""

from __future__ import annotations

import abc
import math

import torch

from bevad.control.conversions import distance_to_speed
from tensordict_specs import keys as K

__all__ = [
    "REPRESENTATIONS",
    "DisentangledRepresentation",
    "EntangledRepresentation",
    "NavsimRepresentation",
    "PlanRepresentation",
    "RepresentationError",
    "denormalize_distance",
    "denormalize_xy",
    "make_representation",
    "normalize_distance",
    "normalize_xy",
    "resample_polyline",
]

X_SCALE = 25.0
D_SCALE = 20.0


class RepresentationError(ValueError):
    """A representation was asked for with a bad name or a target of the wrong shape."""


def normalize_xy(xy: torch.Tensor) -> torch.Tensor:
    """Metric ego-frame ``[..., 2]`` -> normalised ``(x / 25 - 1, y / 25)``."""
    return torch.stack([xy[..., 0] / X_SCALE - 1.0, xy[..., 1] / X_SCALE], -1)


def denormalize_xy(xy: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`normalize_xy`."""
    return torch.stack([(xy[..., 0] + 1.0) * X_SCALE, xy[..., 1] * X_SCALE], -1)


def normalize_distance(d: torch.Tensor) -> torch.Tensor:
    """Travelled distance in metres -> ``d / 20 - 1``."""
    return d / D_SCALE - 1.0


def denormalize_distance(d: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`normalize_distance`."""
    return (d + 1.0) * D_SCALE


def _with_origin(points: torch.Tensor) -> torch.Tensor:
    return torch.cat([torch.zeros_like(points[..., :1, :]), points], -2)


def _arc_length(points: torch.Tensor) -> torch.Tensor:
    """Cumulative arc length ``[..., N + 1]`` of a polyline ``[..., N, 2]`` that starts at 0."""
    seg = (_with_origin(points).diff(dim=-2)).norm(dim=-1)
    return torch.cat([torch.zeros_like(seg[..., :1]), seg.cumsum(-1)], -1)


def resample_polyline(
    points: torch.Tensor, s: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Points at arc lengths ``s`` along the polyline origin -> ``points``.

    Beyond the end the last point is held (and flagged invalid); a zero-length polyline stays at
    the origin with heading 0.

    Args:
        points: ``[..., N, 2]`` polyline (the origin is prepended).
        s: ``[..., K]`` query arc lengths in metres (negative values clamp to 0).

    Returns:
        ``(xy [..., K, 2], heading [..., K], valid [..., K])``; the heading is that of the segment
        the query falls on.

    Examples:
        >>> pts = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
        >>> xy, yaw, ok = resample_polyline(pts, torch.tensor([0.5, 1.5, 3.0]))
        >>> xy.tolist(), [round(v, 4) for v in yaw.tolist()], ok.tolist()
        ([[0.5, 0.0], [1.0, 0.5], [1.0, 1.0]], [0.0, 1.5708, 1.5708], [True, True, False])
    """
    poly = _with_origin(points)  # [..., N+1, 2]
    cum = _arc_length(points)  # [..., N+1]
    total = cum[..., -1:]
    valid = s <= total + 1e-4
    s = torch.minimum(s.clamp(min=0.0), total)
    n_seg = poly.shape[-2] - 1
    # index of the segment each query falls on: the last i with cum[i] <= s (ties -> later one).
    idx = (torch.searchsorted(cum.contiguous(), s.contiguous(), right=True) - 1).clamp(0, n_seg - 1)
    start = torch.gather(poly, -2, idx.unsqueeze(-1).expand(*idx.shape, 2))
    end = torch.gather(poly, -2, (idx + 1).unsqueeze(-1).expand(*idx.shape, 2))
    c0 = torch.gather(cum, -1, idx)
    c1 = torch.gather(cum, -1, idx + 1)
    frac = ((s - c0) / (c1 - c0).clamp(min=1e-9)).clamp(0.0, 1.0).unsqueeze(-1)
    xy = start + frac * (end - start)
    seg = poly.diff(dim=-2)
    seg_len = seg.norm(dim=-1)
    # heading per segment; zero-length segments inherit the last non-degenerate heading.
    yaw_seg = torch.atan2(seg[..., 1], seg[..., 0])
    good = seg_len > 1e-6
    pos = torch.arange(n_seg, device=points.device).expand_as(yaw_seg)
    last_good = torch.where(good, pos, torch.full_like(pos, -1)).cummax(-1).values
    yaw_fill = torch.where(
        last_good >= 0, torch.gather(yaw_seg, -1, last_good.clamp(min=0)), torch.zeros_like(yaw_seg)
    )
    heading = torch.gather(yaw_fill, -1, idx)
    return xy, heading, valid


def _check_trailing(name: str, value: torch.Tensor, trailing: tuple[int, ...]) -> None:
    if tuple(value.shape[-len(trailing) :]) != trailing:
        raise RepresentationError(
            f"{name}: shape {list(value.shape)}, expected [..., {', '.join(map(str, trailing))}]"
        )


class PlanRepresentation(abc.ABC):
    """Base: the groups a planner predicts (normalised) and how they become plan keys.

    Subclasses set ``groups`` (name -> ``(num_points, num_channels)``) and implement
    :meth:`encode` (targets -> normalised groups) and :meth:`decode` (normalised groups -> plan).

    Args:
        num_path_points: N_p.
        path_spacing: metres between path points.
        num_trajectory_steps: N_t.
        trajectory_dt: seconds between trajectory steps.
    """

    name = "base"

    def __init__(
        self,
        num_path_points: int = 30,
        path_spacing: float = 1.0,
        num_trajectory_steps: int = 15,
        trajectory_dt: float = 0.2,
        num_navsim_poses: int = 8,
        navsim_dt: float = 0.5,
    ):
        self.num_path_points = num_path_points
        self.path_spacing = path_spacing
        self.num_trajectory_steps = num_trajectory_steps
        self.trajectory_dt = trajectory_dt
        self.num_navsim_poses = num_navsim_poses
        self.navsim_dt = navsim_dt
        self.groups: dict[str, tuple[int, int]] = {}

    #: target keys this representation reads (value, validity mask or ``None``)
    target_keys: dict[str, tuple[tuple[str, ...], tuple[str, ...] | None]] = {}

    @property
    def num_queries(self) -> int:
        """Total planning queries (the sum of the group lengths)."""
        return sum(n for n, _ in self.groups.values())

    @property
    def path_group(self) -> str:
        """The group whose queries the deformable BEV attention decodes to a path."""
        return next(iter(self.groups))

    @abc.abstractmethod
    def encode(self, targets: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Metric targets (by contract key) -> normalised groups ``{name: [..., N, c]}``."""
        ...

    def valid(self, targets: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Per-point validity ``{name: bool [..., N]}`` (all True where a target has no mask)."""
        out = {}
        for group, (key, mask_key) in self.target_keys.items():
            n = self.groups[group][0]
            value = targets[key]
            if mask_key is not None and mask_key in targets:
                out[group] = targets[mask_key].bool()
            else:
                trailing = 1 if key == K.TARGET_DISTANCE else 2
                lead = value.shape[: value.dim() - trailing]
                out[group] = torch.ones(*lead, n, dtype=torch.bool, device=value.device)
        return out

    @abc.abstractmethod
    def decode(self, groups: dict[str, torch.Tensor]) -> dict[tuple[str, ...], torch.Tensor]:
        """Normalised groups -> plan keys (metric)."""
        ...

    def _speed_from_distance(self, distance: torch.Tensor) -> torch.Tensor:
        # central differences, the reference's and the controller's (one implementation)
        return distance_to_speed(distance, self.trajectory_dt)

    def _path_from_points(self, points: torch.Tensor) -> torch.Tensor:
        s = self.path_spacing * torch.arange(
            1, self.num_path_points + 1, dtype=points.dtype, device=points.device
        )
        xy, _, _ = resample_polyline(points, s.expand(*points.shape[:-2], -1))
        return xy


class DisentangledRepresentation(PlanRepresentation):
    """Path (N_p points, 1 m apart) + distance profile (cumulative travelled distance, N_t steps).

    Examples:
        >>> rep = DisentangledRepresentation()
        >>> path = torch.stack([torch.arange(1.0, 31.0), torch.zeros(30)], -1)
        >>> dist = torch.arange(1, 16) * 0.2 * 5.0  # 5 m/s
        >>> plan = rep.decode(rep.encode({K.TARGET_PATH: path, K.TARGET_DISTANCE: dist}))
        >>> plan[K.PLAN_TRAJECTORY][2].round(decimals=4).tolist(), round(plan[K.PLAN_SPEED][0].item(), 4)
        ([3.0, 0.0, 0.0], 5.0)
    """

    name = "disentangled"
    target_keys = {
        "path": (K.TARGET_PATH, K.TARGET_PATH_VALID),
        "distance": (K.TARGET_DISTANCE, K.TARGET_TRAJECTORY_VALID),
    }

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.groups = {
            "path": (self.num_path_points, 2),
            "distance": (self.num_trajectory_steps, 1),
        }

    def encode(self, targets):
        path, dist = targets[K.TARGET_PATH], targets[K.TARGET_DISTANCE]
        _check_trailing(K.key_name(K.TARGET_PATH), path, (self.num_path_points, 2))
        _check_trailing(K.key_name(K.TARGET_DISTANCE), dist, (self.num_trajectory_steps,))
        return {"path": normalize_xy(path), "distance": normalize_distance(dist).unsqueeze(-1)}

    def decode(self, groups):
        path = denormalize_xy(groups["path"])
        distance = denormalize_distance(groups["distance"][..., 0])
        xy, heading, valid = resample_polyline(path, distance)
        return {
            K.PLAN_PATH: path,
            K.PLAN_DISTANCE: distance,
            K.PLAN_SPEED: self._speed_from_distance(distance),
            K.PLAN_TRAJECTORY: torch.cat([xy, heading.unsqueeze(-1)], -1),
            K.PLAN_TRAJECTORY_VALID: valid,
        }


def _pose_to_channels(poses: torch.Tensor) -> torch.Tensor:
    return torch.cat(
        [normalize_xy(poses[..., :2]), poses[..., 2:3].sin(), poses[..., 2:3].cos()], -1
    )


def _channels_to_pose(x: torch.Tensor) -> torch.Tensor:
    xy = denormalize_xy(x[..., :2])
    return torch.cat([xy, torch.atan2(x[..., 2], x[..., 3]).unsqueeze(-1)], -1)


class EntangledRepresentation(PlanRepresentation):
    """N_t poses at 0.2 s as (x, y, sin yaw, cos yaw).

    The path is the trajectory polyline resampled every ``path_spacing`` metres (held at its end,
    so a stopped plan has a path that stays at the last pose); distance and speed come from the
    polyline arc length.

    Examples:
        >>> rep = EntangledRepresentation()
        >>> traj = torch.zeros(15, 3); traj[:, 0] = torch.arange(1, 16) * 2.0
        >>> plan = rep.decode(rep.encode({K.TARGET_TRAJECTORY: traj}))
        >>> round(plan[K.PLAN_SPEED][0].item(), 4), plan[K.PLAN_PATH][4].round(decimals=4).tolist()
        (10.0, [5.0, 0.0])
    """

    name = "entangled"
    target_keys = {"trajectory": (K.TARGET_TRAJECTORY, K.TARGET_TRAJECTORY_VALID)}

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.groups = {"trajectory": (self.num_trajectory_steps, 4)}

    def encode(self, targets):
        traj = targets[K.TARGET_TRAJECTORY]
        _check_trailing(K.key_name(K.TARGET_TRAJECTORY), traj, (self.num_trajectory_steps, 3))
        return {"trajectory": _pose_to_channels(traj)}

    def decode(self, groups):
        traj = _channels_to_pose(groups["trajectory"])
        distance = _arc_length(traj[..., :2])[..., 1:]
        return {
            K.PLAN_PATH: self._path_from_points(traj[..., :2]),
            K.PLAN_DISTANCE: distance,
            K.PLAN_SPEED: self._speed_from_distance(distance),
            K.PLAN_TRAJECTORY: traj,
            K.PLAN_TRAJECTORY_VALID: torch.ones(traj.shape[:-1], dtype=torch.bool),
        }


class NavsimRepresentation(PlanRepresentation):
    """NAVSIM's 8 poses at 0.5 s (x, y, sin, cos); the 0.2 s trajectory is interpolated in time.

    Examples:
        >>> rep = NavsimRepresentation()
        >>> nav = torch.zeros(8, 3); nav[:, 0] = torch.arange(1, 9) * 0.5 * 4.0  # 4 m/s
        >>> plan = rep.decode(rep.encode({K.TARGET_NAVSIM_TRAJECTORY: nav}))
        >>> round(plan[K.PLAN_TRAJECTORY][4, 0].item(), 4), plan[K.PLAN_NAVSIM_TRAJECTORY].shape
        (4.0, torch.Size([8, 3]))
    """

    name = "navsim"
    target_keys = {
        "navsim_trajectory": (K.TARGET_NAVSIM_TRAJECTORY, K.TARGET_NAVSIM_TRAJECTORY_VALID)
    }

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.groups = {"navsim_trajectory": (self.num_navsim_poses, 4)}

    def encode(self, targets):
        nav = targets[K.TARGET_NAVSIM_TRAJECTORY]
        _check_trailing(K.key_name(K.TARGET_NAVSIM_TRAJECTORY), nav, (self.num_navsim_poses, 3))
        return {"navsim_trajectory": _pose_to_channels(nav)}

    def decode(self, groups):
        nav = _channels_to_pose(groups["navsim_trajectory"])
        poses = _with_origin(nav)  # [..., 9, 3], t = 0, 0.5, ..., 4.0
        times = (
            torch.arange(1, self.num_trajectory_steps + 1, device=nav.device) * self.trajectory_dt
        )
        pos = (times / self.navsim_dt).clamp(max=self.num_navsim_poses)
        lo = pos.floor().long().clamp(max=self.num_navsim_poses - 1)
        frac = (pos - lo).to(nav.dtype)
        p0, p1 = poses[..., lo, :], poses[..., lo + 1, :]
        xy = p0[..., :2] + frac.unsqueeze(-1) * (p1[..., :2] - p0[..., :2])
        dyaw = torch.remainder(p1[..., 2] - p0[..., 2] + math.pi, 2 * math.pi) - math.pi
        yaw = p0[..., 2] + frac * dyaw
        traj = torch.cat([xy, yaw.unsqueeze(-1)], -1)
        distance = _arc_length(xy)[..., 1:]
        return {
            K.PLAN_PATH: self._path_from_points(nav[..., :2]),
            K.PLAN_DISTANCE: distance,
            K.PLAN_SPEED: self._speed_from_distance(distance),
            K.PLAN_TRAJECTORY: traj,
            K.PLAN_TRAJECTORY_VALID: (
                times <= self.num_navsim_poses * self.navsim_dt + 1e-6
            ).expand(traj.shape[:-1]),
            K.PLAN_NAVSIM_TRAJECTORY: nav,
        }


REPRESENTATIONS: dict[str, type[PlanRepresentation]] = {
    cls.name: cls
    for cls in (DisentangledRepresentation, EntangledRepresentation, NavsimRepresentation)
}


def make_representation(name: str, **kwargs) -> PlanRepresentation:
    """Build a representation by name (``disentangled``, ``entangled`` or ``navsim``).

    Raises:
        RepresentationError: on an unknown name, listing the accepted ones.
    """
    if name not in REPRESENTATIONS:
        raise RepresentationError(
            f"unknown plan representation {name!r}; choose one of {sorted(REPRESENTATIONS)}"
        )
    return REPRESENTATIONS[name](**kwargs)
