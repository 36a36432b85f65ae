"""Composite specs of the data contract, built from a small config.

One :class:`ContractConfig` (camera count, image size, horizons, boxes, vocabularies) gives every
stage its spec, per frame and unbatched. Batched data (``[B]`` or ``[B, T]``) validates against
the same specs: :func:`tensordict_specs.validate` checks trailing shapes.

Examples:
    >>> from tensordict_specs import ContractConfig, observation_spec
    >>> spec = observation_spec(ContractConfig(num_cameras=6, image_height=64, image_width=128))
    >>> tuple(spec["obs", "images"].shape)
    (6, 3, 64, 128)
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import torch
from torchrl.data import Binary, Bounded, Categorical, Composite, OneHot, Unbounded

from tensordict_specs import keys as K

__all__ = [
    "HORIZONS",
    "NUM_CAMERAS",
    "ContractConfig",
    "Horizons",
    "action_spec",
    "frame_spec",
    "model_output_spec",
    "observation_spec",
    "plan_spec",
    "target_spec",
]


@dataclass
class Horizons:
    """The plan horizons, declared once.

    The contract (:class:`ContractConfig`), the targets (``bevad.data.targets.TargetConfig``)
    and the planner (``bevad.modules.configuration_bevad.PlannerConfig``) inherit these six
    fields, so each carries them flat (configs and overrides name them directly, e.g.
    ``policy.planner.num_path_points``) with the defaults and meaning given here;
    :meth:`of` reads them back from any of the three and :meth:`mismatches` compares two.

    Args:
        num_trajectory_steps: N_t, poses of the entangled trajectory and the speed profile.
        trajectory_dt: seconds between trajectory poses (paper: 0.2 s, 5 Hz).
        num_path_points: N_p, points of the disentangled path.
        path_spacing: metres between path points; the first point is ``path_spacing`` ahead
            (paper: 1 m).
        num_navsim_poses: poses of the NAVSIM trajectory (NAVSIM: 8 at 0.5 s).
        navsim_dt: seconds between NAVSIM poses.

    Examples:
        >>> Horizons.of(ContractConfig()) == HORIZONS
        True
        >>> HORIZONS.mismatches(Horizons(num_path_points=20))
        ['num_path_points: 30 vs 20']
    """

    num_trajectory_steps: int = 15
    trajectory_dt: float = 0.2
    num_path_points: int = 30
    path_spacing: float = 1.0
    num_navsim_poses: int = 8
    navsim_dt: float = 0.5

    @classmethod
    def of(cls, config: Any) -> Horizons:
        """The horizon fields of ``config`` (any object with the six attributes)."""
        return cls(**{f.name: getattr(config, f.name) for f in fields(cls)})

    def mismatches(self, other: Horizons) -> list[str]:
        """``"name: mine vs theirs"`` for every horizon field that differs."""
        return [
            f"{f.name}: {getattr(self, f.name)} vs {getattr(other, f.name)}"
            for f in fields(Horizons)
            if getattr(self, f.name) != getattr(other, f.name)
        ]


#: the default horizons (paper / NAVSIM), equal to ``Horizons()``
HORIZONS = Horizons()
#: cameras of the default rig (``bevad.world.rig.default_mounts``, nuScenes layout); the default of
#: the contract and of the perception config (a test checks the rig has this many)
NUM_CAMERAS = 6


@dataclass
class ContractConfig(Horizons):
    """The few numbers that fix every shape of the contract.

    The horizon fields (``num_trajectory_steps``, ``trajectory_dt``, ``num_path_points``,
    ``path_spacing``, ``num_navsim_poses``, ``navsim_dt``) are inherited from :class:`Horizons`.

    Args:
        num_cameras: cameras in the rig (N_cam).
        image_height: image height H in pixels after conversion.
        image_width: image width W in pixels after conversion.
        max_boxes: M, detection targets per frame (padded with a mask).
        bev_channels: C of the BEV features.
        bev_height: BEV grid rows.
        bev_width: BEV grid columns.
        token_dim: D of the scene tokens.
        num_tokens: N_tok, scene tokens per frame.
        num_queries: Q, detection queries.
    """

    num_cameras: int = NUM_CAMERAS
    image_height: int = 128
    image_width: int = 256
    max_boxes: int = 64
    bev_channels: int = 256
    bev_height: int = 100
    bev_width: int = 100
    token_dim: int = 512
    num_tokens: int = 625
    num_queries: int = 900
    commands: tuple[str, ...] = field(default=K.CARLA_COMMANDS)
    navsim_commands: tuple[str, ...] = field(default=K.NAVSIM_COMMANDS)
    detection_classes: tuple[str, ...] = field(default=K.DETECTION_CLASSES)

    def __post_init__(self) -> None:
        for name in (
            "num_cameras",
            "image_height",
            "image_width",
            "num_trajectory_steps",
            "num_path_points",
            "num_navsim_poses",
            "max_boxes",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"ContractConfig.{name} must be a positive int, got {value!r}")
        for name in ("trajectory_dt", "path_spacing", "navsim_dt"):
            if getattr(self, name) <= 0:
                raise ValueError(f"ContractConfig.{name} must be > 0, got {getattr(self, name)!r}")


def _f32(*shape: int) -> Unbounded:
    return Unbounded(shape=shape, dtype=torch.float32)


def _mask(*shape: int) -> Binary:
    return Binary(n=shape[-1], shape=shape, dtype=torch.bool)


def _nest(entries: dict) -> Composite:
    """Build a nested Composite from ``{key_tuple: spec}``."""
    root = Composite()
    for key, spec in entries.items():
        root[key] = spec
    return root


def observation_spec(cfg: ContractConfig) -> Composite:
    """What a camera rig and the ego state give the policy, per frame."""
    n = cfg.num_cameras
    return _nest(
        {
            K.OBS_IMAGES: Bounded(
                0, 255, shape=(n, 3, cfg.image_height, cfg.image_width), dtype=torch.uint8
            ),
            K.OBS_INTRINSICS: _f32(n, 3, 3),
            K.OBS_CAM2EGO: _f32(n, 4, 4),
            K.OBS_EGO_SPEED: _f32(1),
            K.OBS_EGO_VELOCITY: _f32(2),
            K.OBS_EGO_ACCELERATION: _f32(2),
            K.OBS_EGO_YAW_RATE: _f32(1),
            K.OBS_COMMAND: OneHot(len(cfg.commands), dtype=torch.bool),
            K.OBS_NAVSIM_COMMAND: OneHot(len(cfg.navsim_commands), dtype=torch.bool),
            K.OBS_EGO2WORLD: _f32(4, 4),
            K.IS_INIT: _mask(1),
        }
    )


def target_spec(cfg: ContractConfig) -> Composite:
    """Training targets computed from the logged future, per frame."""
    nt, npth, nn, m = (
        cfg.num_trajectory_steps,
        cfg.num_path_points,
        cfg.num_navsim_poses,
        cfg.max_boxes,
    )
    return _nest(
        {
            K.TARGET_TRAJECTORY: _f32(nt, 3),
            K.TARGET_TRAJECTORY_VALID: _mask(nt),
            K.TARGET_PATH: _f32(npth, 2),
            K.TARGET_PATH_VALID: _mask(npth),
            K.TARGET_SPEED: _f32(nt),
            K.TARGET_DISTANCE: _f32(nt),
            K.TARGET_NAVSIM_TRAJECTORY: _f32(nn, 3),
            K.TARGET_NAVSIM_TRAJECTORY_VALID: _mask(nn),
            K.TARGET_BOXES: _f32(m, 7),
            K.TARGET_BOX_VELOCITY: _f32(m, 2),
            K.TARGET_LABELS: Bounded(
                0, len(cfg.detection_classes) - 1, shape=(m,), dtype=torch.int64
            ),
            K.TARGET_BOX_MASK: _mask(m),
        }
    )


def plan_spec(cfg: ContractConfig) -> Composite:
    """The plan keys every planner writes, whatever its representation."""
    nt = cfg.num_trajectory_steps
    return _nest(
        {
            K.PLAN_PATH: _f32(cfg.num_path_points, 2),
            K.PLAN_SPEED: _f32(nt),
            K.PLAN_TRAJECTORY: _f32(nt, 3),
        }
    )


def model_output_spec(cfg: ContractConfig) -> Composite:
    """Intermediate outputs of the perception stack and the detection head."""
    return _nest(
        {
            K.BEV_FEATURES: _f32(cfg.bev_channels, cfg.bev_height, cfg.bev_width),
            K.SCENE_TOKENS: _f32(cfg.num_tokens, cfg.token_dim),
            K.SCENE_MASK: _mask(cfg.num_tokens),
            K.DET_LOGITS: _f32(cfg.num_queries, len(cfg.detection_classes)),
            K.DET_BOXES: _f32(cfg.num_queries, 7),
        }
    )


def action_spec(cfg: ContractConfig | None = None) -> Composite:
    """Vehicle controls: steer in [-1, 1] (positive = left), throttle and brake in [0, 1]."""
    return _nest(
        {
            K.ACTION_STEER: Bounded(-1.0, 1.0, shape=(1,), dtype=torch.float32),
            K.ACTION_THROTTLE: Bounded(0.0, 1.0, shape=(1,), dtype=torch.float32),
            K.ACTION_BRAKE: Bounded(0.0, 1.0, shape=(1,), dtype=torch.float32),
        }
    )


def frame_spec(cfg: ContractConfig, *, with_targets: bool = True) -> Composite:
    """A dataset frame: observation, bookkeeping and (optionally) targets."""
    spec = observation_spec(cfg)
    spec[K.EPISODE] = Unbounded(shape=(), dtype=torch.int64)
    spec[K.FRAME] = Unbounded(shape=(), dtype=torch.int64)
    if with_targets:
        spec.update(target_spec(cfg))
    return spec


def merge(*specs: Composite) -> Composite:
    """Union of several Composite specs (later ones win on a shared key)."""
    out = Composite()
    for spec in specs:
        out.update(spec)
    return out


# ``Categorical`` stays importable for users who extend the contract with index-coded commands.
_ = Categorical
