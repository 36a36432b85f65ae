"""The BevAD policy config: grouped dataclasses, presets, and checks that quote the bad field.

It sits beside the modeling code (LeRobot's ``configuration_*.py`` habit) and holds every part of
the policy's config; only the reusable network configs (``BackboneConfig``, ``LoRAConfig``,
``BEVEncoderConfig``) live with their modules. ``PolicyConfig`` groups:

* ``perception``: backbone, BEV encoder and memory (:class:`PerceptionConfig`,
  :class:`MemoryConfig`); ``None`` builds a planner-only policy that reads the BEV and scene tokens
  from the tensordict;
* ``tokenizer``: the scene tokenizer (:class:`SceneTokenizerConfig`) or ``None``;
* ``scene``: what the planning half reads (BEV size and range, token width); checked against
  ``perception`` and ``tokenizer`` when they are set;
* ``head``: the DiT-style planning head;
* ``planner``: point estimator or diffusion, representation, DDIM settings;
* ``detection``: the auxiliary DETR-style head;
* ``loss``: task weights.

Presets (``PRESETS``): ``paper`` (the reference's BevAD-M sizes, bevad-reference.md sec. 2) and
``tiny`` (trains on a laptop CPU). ``policy_config("tiny", ["head.num_layers=3"])`` applies dotted
overrides through :func:`bevad.config.load_config`.

Examples:
    >>> cfg = policy_config("tiny", ["planner.kind=point"])
    >>> cfg.planner.kind, cfg.head.d_model
    ('point', 128)
    >>> PlanningHeadConfig(d_model=64, num_heads=5)
    Traceback (most recent call last):
    ...
    bevad.modules.configuration_bevad.PolicyConfigError: PlanningHeadConfig.num_heads = 5 must divide d_model = 64
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from bevad.config import config_to_dict, load_config
from bevad.modules.backbone import BackboneConfig
from bevad.modules.bev_encoder import BEVEncoderConfig
from bevad.modules.representations import REPRESENTATIONS
from tensordict_specs.keys import ROUTE_SPACING
from tensordict_specs.specs import NUM_CAMERAS, Horizons

__all__ = [
    "PLANNERS",
    "PRESETS",
    "DetectionConfig",
    "LossConfig",
    "MapConfig",
    "PlannerConfig",
    "PlanningHeadConfig",
    "PolicyConfig",
    "PolicyConfigError",
    "SceneConfig",
    "policy_config",
    "register_planner",
    "register_preset",
]

#: planner kind -> its ``nn.Module`` class, filled by :func:`register_planner` (the module
#: ``bevad.modules.planners`` registers ``diffusion`` and ``point``); ``PlannerConfig.kind`` and
#: ``make_planner`` read it.
PLANNERS: dict[str, type] = {}
SOLVERS = ("ddim", "dpm2m")


class PolicyConfigError(ValueError):
    """A policy config field holds a bad value; the message quotes the field and the value."""


def _positive(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not isinstance(value, (int, float)) or isinstance(value, bool) or value <= 0:
            raise PolicyConfigError(
                f"{type(obj).__name__}.{name} = {value!r} must be a positive number"
            )


def _unit_interval(obj: Any, name: str, *, closed: bool = True) -> None:
    value = getattr(obj, name)
    ok = 0.0 <= value <= 1.0 if closed else 0.0 <= value < 1.0
    if not ok:
        bound = "[0, 1]" if closed else "[0, 1)"
        raise PolicyConfigError(f"{type(obj).__name__}.{name} = {value!r} must lie in {bound}")


def _heads_divide_width(obj: Any) -> None:
    if obj.d_model % obj.num_heads:
        raise PolicyConfigError(
            f"{type(obj).__name__}.num_heads = {obj.num_heads} must divide d_model = {obj.d_model}"
        )


def _choice(obj: Any, name: str, choices: Iterable[str]) -> None:
    value = getattr(obj, name)
    if value not in choices:
        raise PolicyConfigError(
            f"{type(obj).__name__}.{name} = {value!r} is not one of {', '.join(sorted(choices))}"
        )


def register_planner(kind: str) -> Callable[[type], type]:
    """Class decorator: make ``kind`` a valid ``planner.kind``, built by ``make_planner``.

    The class is called as ``cls(head, planner, scene)`` with the three configs.
    """

    def wrap(cls: type) -> type:
        PLANNERS[kind] = cls
        return cls

    return wrap


_MODES = ("streaming", "recurrent")
_EGO_MOTION = ("pose", "dynamics")


@dataclass
class MemoryConfig:
    """How the previous BEV reaches the current step.

    Args:
        mode: ``"streaming"`` (cached, the paper) or ``"recurrent"`` (recompute ``history``
            past BEVs without gradient, UniAD).
        history: past frames recomputed in recurrent mode (UniAD: 4).
        ego_motion: ``"pose"`` (from ``obs.ego2world``) or ``"dynamics"`` (speed / yaw rate).
        dt: seconds between model steps, for ``"dynamics"`` (paper: 5 Hz, 0.2 s).
    """

    mode: str = "streaming"
    history: int = 4
    ego_motion: str = "pose"
    dt: float = 0.2

    def __post_init__(self) -> None:
        if self.mode not in _MODES:
            raise ValueError(f"MemoryConfig.mode must be one of {_MODES}, got {self.mode!r}")
        if self.ego_motion not in _EGO_MOTION:
            raise ValueError(
                f"MemoryConfig.ego_motion must be one of {_EGO_MOTION}, got {self.ego_motion!r}"
            )
        if self.history < 1:
            raise ValueError(f"MemoryConfig.history must be >= 1, got {self.history!r}")
        if self.dt <= 0:
            raise ValueError(f"MemoryConfig.dt must be > 0, got {self.dt!r}")

    @classmethod
    def paper(cls) -> MemoryConfig:
        """Streaming, previous BEV one 5 Hz step back (the reference pairs frames 0.2 s apart)."""
        return cls()

    @classmethod
    def tiny(cls) -> MemoryConfig:
        """Same as :meth:`paper`: the memory has no size of its own."""
        return cls()

    @classmethod
    def uniad(cls, history: int = 4) -> MemoryConfig:
        """The recurrent baseline: ``history`` past BEVs recomputed without gradient."""
        return cls(mode="recurrent", history=history)


@dataclass
class PerceptionConfig:
    """Camera rig size plus backbone, BEV encoder and memory settings.

    Args:
        num_cameras: N_cam the modules expect (contract check).
        image_height: H of ``obs.images``.
        image_width: W of ``obs.images``.
        backbone: image backbone.
        bev: BEV encoder.
        memory: temporal memory.
        keep_image_features: also write ``image.features`` (off saves memory in training).
        validate_inputs: check the input keys against the contract on every call.
    """

    num_cameras: int = NUM_CAMERAS
    image_height: int = 448
    image_width: int = 800
    backbone: BackboneConfig = field(default_factory=BackboneConfig.paper)
    bev: BEVEncoderConfig = field(default_factory=BEVEncoderConfig.paper)
    memory: MemoryConfig = field(default_factory=MemoryConfig.paper)
    keep_image_features: bool = True
    validate_inputs: bool = True

    def __post_init__(self) -> None:
        for name in ("num_cameras", "image_height", "image_width"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"PerceptionConfig.{name} must be a positive int, got {value!r}")

    @classmethod
    def tiny(
        cls, image_height: int = 128, image_width: int = 256, num_cameras: int = NUM_CAMERAS
    ) -> PerceptionConfig:
        """Small enough to train on a CPU: tiny ResNet, 64-wide 32 x 32 BEV over +-32 m."""
        return cls(
            num_cameras=num_cameras,
            image_height=image_height,
            image_width=image_width,
            backbone=BackboneConfig.tiny(),
            bev=BEVEncoderConfig.tiny(),
        )

    @classmethod
    def paper(cls) -> PerceptionConfig:
        """Paper sizes: 6 cameras at 448 x 800, 256-wide 100 x 100 BEV over +-40 m, 3 layers."""
        return cls()

    @classmethod
    def low_res(cls) -> PerceptionConfig:
        """The paper's "low-res BEV" ablation: ``paper`` with a native 25 x 25 BEV.

        Pair it with :meth:`bevad.modules.tokenizer.SceneTokenizerConfig.low_res`.
        """
        return cls(bev=BEVEncoderConfig.low_res())


PATCH_PRESETS = {1: (1, 1), 2: (1, 2), 4: (2, 2), 5: (1, 5)}
_MASK_MODES = ("none", "sides", "crop")
_MASKING = ("always", "test_only", "never")


@dataclass
class SceneTokenizerConfig:
    """Mask, patchify and project the BEV.

    Args:
        in_dim: C of the BEV.
        d_model: D of the scene tokens (planner width).
        bev_height: rows H of the BEV.
        bev_width: columns W of the BEV.
        x_range: metres covered along ego x (for ``unit="m"``).
        y_range: metres covered along ego y.
        pool: average-pooling kernel before unshuffling.
        unshuffle: pixel-unshuffle factor.
        mask_mode: ``"none"``, ``"sides"`` or ``"crop"``.
        side_fraction: fraction of columns dropped on each side (``"sides"``).
        ahead: kept extent ahead of the ego (``"crop"``).
        behind: kept extent behind the ego.
        side: kept extent to each side.
        unit: ``"cells"`` or ``"m"`` for ``ahead`` / ``behind`` / ``side``.
        mask_threshold: a token is masked when more than this fraction of its cells is.
        masking: ``"always"``, ``"test_only"`` or ``"never"``.
        add_positions: add the sinusoidal positions to the tokens.
    """

    in_dim: int = 256
    d_model: int = 512
    bev_height: int = 100
    bev_width: int = 100
    x_range: tuple[float, float] = (-40.0, 40.0)
    y_range: tuple[float, float] = (-40.0, 40.0)
    pool: int = 2
    unshuffle: int = 2
    mask_mode: str = "crop"
    side_fraction: float = 0.2
    ahead: float = 50.0
    behind: float = 40.0
    side: float = 30.0
    unit: str = "cells"
    mask_threshold: float = 0.5
    masking: str = "always"
    add_positions: bool = True

    def __post_init__(self) -> None:
        if self.mask_mode not in _MASK_MODES:
            raise ValueError(
                f"SceneTokenizerConfig.mask_mode must be one of {_MASK_MODES}, got {self.mask_mode!r}"
            )
        if self.masking not in _MASKING:
            raise ValueError(
                f"SceneTokenizerConfig.masking must be one of {_MASKING}, got {self.masking!r}"
            )
        if self.unit not in ("cells", "m"):
            raise ValueError(f"SceneTokenizerConfig.unit must be 'cells' or 'm', got {self.unit!r}")
        p = self.patch
        if self.pool < 1 or self.unshuffle < 1 or self.bev_height % p or self.bev_width % p:
            raise ValueError(
                f"SceneTokenizerConfig: pool ({self.pool}) x unshuffle ({self.unshuffle}) = {p} must be >= 1 "
                f"and divide the BEV size {self.bev_height} x {self.bev_width}"
            )
        if not 0.0 <= self.side_fraction < 0.5:
            raise ValueError(
                f"SceneTokenizerConfig.side_fraction must be in [0, 0.5), got {self.side_fraction!r}"
            )

    @property
    def patch(self) -> int:
        """p = pool * unshuffle, BEV cells per token side."""
        return self.pool * self.unshuffle

    @property
    def token_grid(self) -> tuple[int, int]:
        """``(H / p, W / p)``."""
        return self.bev_height // self.patch, self.bev_width // self.patch

    @property
    def num_tokens(self) -> int:
        """N_tok."""
        h, w = self.token_grid
        return h * w

    @classmethod
    def with_patch(cls, patch_size: int, **kwargs) -> SceneTokenizerConfig:
        """A config for the paper's p in {1, 2, 4, 5} (see :data:`PATCH_PRESETS`)."""
        if patch_size not in PATCH_PRESETS:
            raise ValueError(
                f"patch_size must be one of {sorted(PATCH_PRESETS)}, got {patch_size!r}"
            )
        pool, unshuffle = PATCH_PRESETS[patch_size]
        return cls(pool=pool, unshuffle=unshuffle, **kwargs)

    @classmethod
    def paper(cls, **overrides) -> SceneTokenizerConfig:
        """BevAD-M: 100 x 100 x 256 BEV, pool 2 x unshuffle 2 -> 25 x 25 tokens of 512, crop 50/40/30."""
        return cls(**overrides)

    @classmethod
    def tiny(cls, **overrides) -> SceneTokenizerConfig:
        """For the tiny 32 x 32 x 64 BEV over +-32 m: p = 4 -> 8 x 8 tokens of 128, crop 16/12/8 cells.

        The crop keeps 32 m ahead, 24 m behind and +-16 m: 7 x 4 = 28 of 64 tokens.
        """
        base = dict(
            in_dim=64, d_model=128, bev_height=32, bev_width=32, x_range=(-32.0, 32.0), y_range=(-32.0, 32.0),
            ahead=16.0, behind=12.0, side=8.0,
        )  # fmt: skip
        return cls(**{**base, **overrides})

    @classmethod
    def low_res(cls, **overrides) -> SceneTokenizerConfig:
        """The "low-res BEV" ablation: native 25 x 25 BEV, no patchify, crop 12 / 12 / 8 cells."""
        base = dict(
            bev_height=25, bev_width=25, pool=1, unshuffle=1, ahead=12.0, behind=12.0, side=8.0
        )
        return cls(**{**base, **overrides})


@dataclass
class SceneConfig:
    """What the planner and the detection head read from perception.

    Args:
        bev_channels: C of ``bev.features``.
        bev_height: BEV rows.
        bev_width: BEV columns.
        bev_range: half the side of the square BEV area, metres (paper: 40).
        token_dim: D of ``scene.tokens`` (must equal ``head.d_model``).
    """

    bev_channels: int = 256
    bev_height: int = 100
    bev_width: int = 100
    bev_range: float = 40.0
    token_dim: int = 512

    def __post_init__(self) -> None:
        _positive(self, "bev_channels", "bev_height", "bev_width", "bev_range", "token_dim")


@dataclass
class PlanningHeadConfig:
    """DiT-style decoder (paper: 8 layers, width 512, 8 heads, FFN 2048, dropout 0.1).

    Args:
        num_layers: decoder blocks.
        d_model: width D.
        num_heads: attention heads.
        ffn_dim: FFN hidden width.
        dropout: dropout rate.
        bev_attention: last-layer deformable attention into the BEV for the path queries.
        bev_heads: its heads.
        bev_points: its sampling points per head (reference: 16).
        ego_dropout: probability of zeroing the ego-speed embedding per training sample
            (reference ``cfg_p_uncond = 0.5``).
        ego_status_at_inference: add the ego-speed embedding at inference. ``None`` follows the
            reference: off for diffusion planners, on for the point estimator.
        zero_init: adaLN-Zero (the paper): modulation layers start at zero, so every block starts
            as the identity and the plan ignores command and speed until the gates open (a few
            steps). False: the reference's init (adaLN with gates, Xavier like every linear).
    """

    num_layers: int = 8
    d_model: int = 512
    num_heads: int = 8
    ffn_dim: int = 2048
    dropout: float = 0.1
    bev_attention: bool = True
    bev_heads: int = 8
    bev_points: int = 16
    ego_dropout: float = 0.5
    ego_status_at_inference: bool | None = None
    zero_init: bool = True

    def __post_init__(self) -> None:
        _positive(self, "num_layers", "d_model", "num_heads", "ffn_dim", "bev_heads", "bev_points")
        _heads_divide_width(self)
        _unit_interval(self, "dropout", closed=False)
        _unit_interval(self, "ego_dropout")


@dataclass
class PlannerConfig(Horizons):
    """Planner kind, plan representation and the DDIM settings.

    The horizon fields (``num_trajectory_steps``, ``trajectory_dt``, ``num_path_points``,
    ``path_spacing``, ``num_navsim_poses``, ``navsim_dt``) are inherited from
    :class:`tensordict_specs.specs.Horizons`.

    Args:
        kind: ``diffusion`` or ``point`` (point estimator); any kind of :data:`PLANNERS`.
        representation: ``disentangled`` (path + speed), ``entangled`` or ``navsim``; any name
            of ``bevad.modules.representations.REPRESENTATIONS``.
        num_commands: size of the one-hot command (CARLA: 6).
        num_train_timesteps: T.
        beta_start: first beta of the scaled-linear schedule.
        beta_end: last beta.
        rescale_zero_terminal_snr: zero-terminal-SNR rescale.
        clip_sample: x0 clipping bound (0 = off).
        num_inference_steps: S at inference (BevAD-M: 2); change at run time with
            ``planner.num_inference_steps = S``.
        timestep_resolution: the step is embedded as ``tau // resolution``.
        solver: ``ddim`` (paper) or ``dpm2m``.
        deterministic_seed: seed of the initial noise under ``DETERMINISTIC`` interaction type.
        target_point: condition the plan on the route point this many metres ahead, read from
            ``obs.route`` (the route ahead, 2 m apart) and embedded into ``c`` like the command;
            0 = off (the paper: command and ego speed only). A documented deviation
            (``docs/model.md``); must be a multiple of 2 m.
        target_count: how many route points to embed, evenly spaced up to ``target_point``
            (``target_point * k / target_count``, k = 1..count; 1: the single point). More points
            hand the planner the route's shape, e.g. 8 points up to 32 m, 4 m apart; their
            spacing must be a multiple of 2 m.
        speed_anchor: seconds ``T0`` of constant velocity the distance profile is predicted
            as an offset from: the planner adds ``v0 * min(t, T0)`` (``v0`` the current ego
            speed) to its distance output, so the plan's start follows the speed the car has
            and the network predicts the change; the loss is unchanged. 0: off (the paper's
            absolute distances); ``T0`` >= the horizon (3 s): offsets from constant velocity
            throughout. Disentangled representation only. A documented deviation
            (``docs/model.md``, docs/study.md 17).
    """

    kind: str = "diffusion"
    representation: str = "disentangled"
    num_commands: int = 6
    num_train_timesteps: int = 1000
    beta_start: float = 1e-4
    beta_end: float = 0.02
    rescale_zero_terminal_snr: bool = True
    clip_sample: float = 1.0
    num_inference_steps: int = 2
    timestep_resolution: int = 10
    solver: str = "ddim"
    deterministic_seed: int = 0
    target_point: float = 0.0
    target_count: int = 1
    speed_anchor: float = 0.0

    def __post_init__(self) -> None:
        _choice(self, "kind", PLANNERS)
        _choice(self, "representation", REPRESENTATIONS)
        _choice(self, "solver", SOLVERS)
        _positive(
            self,
            "num_path_points",
            "path_spacing",
            "num_trajectory_steps",
            "trajectory_dt",
            "num_navsim_poses",
            "navsim_dt",
            "num_commands",
            "num_train_timesteps",
            "beta_start",
            "beta_end",
            "timestep_resolution",
        )
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise PolicyConfigError(
                f"PlannerConfig.num_inference_steps = {self.num_inference_steps!r} must lie in "
                f"[1, num_train_timesteps = {self.num_train_timesteps}]"
            )
        if not self.beta_start < self.beta_end < 1.0:
            raise PolicyConfigError(
                f"PlannerConfig.beta_end = {self.beta_end!r} must lie in (beta_start = "
                f"{self.beta_start!r}, 1)"
            )
        tp = self.target_point
        if tp < 0 or tp % ROUTE_SPACING:
            raise PolicyConfigError(
                f"PlannerConfig.target_point = {tp!r} must be 0 (off) or a positive multiple of "
                f"the route's {ROUTE_SPACING:g} m point spacing"
            )
        n = self.target_count
        if not (isinstance(n, int) and n >= 1) or (tp / n) % ROUTE_SPACING:
            raise PolicyConfigError(
                f"PlannerConfig.target_count = {n!r} must be an integer >= 1 that splits "
                f"target_point = {tp:g} m into steps of a multiple of {ROUTE_SPACING:g} m"
            )
        if self.speed_anchor < 0:
            raise PolicyConfigError(
                f"PlannerConfig.speed_anchor = {self.speed_anchor!r} must be >= 0 seconds (0: off)"
            )
        if self.speed_anchor and self.representation != "disentangled":
            raise PolicyConfigError(
                f"PlannerConfig.speed_anchor offsets the distance profile of the disentangled "
                f"representation; representation = {self.representation!r} has none"
            )


@dataclass
class DetectionConfig:
    """The auxiliary DETR-style detection head (reference ``BevDetectionHead``).

    Args:
        enabled: build the head and its loss.
        num_queries: Q (reference: 900).
        num_layers: decoder layers with iterative box refinement (reference: 3).
        d_model: query width (reference: 256 = the BEV width).
        num_heads: self-attention and deformable heads.
        ffn_dim: FFN width (reference: 512).
        num_points: deformable sampling points per head (reference: 4).
        dropout: dropout rate.
        cls_cost: focal cost weight of the Hungarian matcher.
        box_cost: L1 cost weight of the matcher.
        cls_weight: sigmoid focal loss weight.
        box_weight: L1 box loss weight.
        focal_alpha: focal alpha.
        focal_gamma: focal gamma.
    """

    enabled: bool = True
    num_queries: int = 900
    num_layers: int = 3
    d_model: int = 256
    num_heads: int = 8
    ffn_dim: int = 512
    num_points: int = 4
    dropout: float = 0.1
    cls_cost: float = 2.0
    box_cost: float = 0.25
    cls_weight: float = 2.0
    box_weight: float = 0.25
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0

    def __post_init__(self) -> None:
        _positive(
            self, "num_queries", "num_layers", "d_model", "num_heads", "ffn_dim", "num_points"
        )
        _heads_divide_width(self)
        _unit_interval(self, "dropout", closed=False)
        _unit_interval(self, "focal_alpha")


@dataclass
class MapConfig:
    """The auxiliary BEV map head: drivable area and lane centrelines per BEV pixel.

    Not in the paper, whose BEV is supervised by detection (and planning) alone; the reference
    code has a semantic map head that its paper configs leave off. Off by default. Issue 13's
    probe found the world's box-supervised BEV places lane centres no better than "straight
    ahead" (``docs/study.md``); this head is the remedy measured there.

    Args:
        enabled: build the head and its loss (``loss_map``); training then needs the map targets
            (:class:`bevad.data.map_targets.MapTargets`, which the recipe adds).
        hidden: channels of the head's two 3x3 convolutions.
        scale: target pixels per BEV cell side (2: a 32 x 32 BEV over +-32 m predicts 1 m pixels).
        weight: multiplies ``loss_map``.
        pos_weight: BCE weight of the positive pixels per layer (drivable, centreline): the
            centreline band covers a few per cent of the pixels.
    """

    enabled: bool = False
    hidden: int = 64
    scale: int = 2
    weight: float = 1.0
    pos_weight: tuple[float, float] = (1.0, 4.0)

    def __post_init__(self) -> None:
        _positive(self, "hidden", "scale")
        if not isinstance(self.scale, int):
            raise PolicyConfigError(f"MapConfig.scale = {self.scale!r} must be an int")
        if self.weight < 0 or len(self.pos_weight) != 2 or min(self.pos_weight) <= 0:
            raise PolicyConfigError(
                f"MapConfig: weight must be >= 0 and pos_weight two positive numbers "
                f"(drivable, centreline), got weight={self.weight!r}, pos_weight={self.pos_weight!r}"
            )


@dataclass
class LossConfig:
    """Task weights (paper: lambda_det = 1, lambda_plan = 100; the BEV path loss: 1).

    Args:
        plan_weight: weight of each planning term (loss_path, loss_speed / loss_traj).
        det_weight: multiplies the detection terms.
        aux_path_weight: weight of the deformable layer's intermediate path loss.
    """

    plan_weight: float = 100.0
    det_weight: float = 1.0
    aux_path_weight: float = 1.0

    def __post_init__(self) -> None:
        for name in ("plan_weight", "det_weight", "aux_path_weight"):
            if getattr(self, name) < 0:
                raise PolicyConfigError(f"LossConfig.{name} = {getattr(self, name)!r} must be >= 0")


@dataclass
class PolicyConfig:
    """The whole BevAD policy.

    Args:
        perception: backbone + BEV encoder + memory, or None (planner-only policy).
        tokenizer: the scene tokenizer, or None (scene tokens come from the tensordict).
        scene: the planning half's view of the BEV and the tokens.
        head: the planning head.
        planner: the planner.
        detection: the detection head.
        map: the auxiliary map head (off in the paper and by default).
        loss: task weights.
        name: the preset this config came from (informational).
    """

    perception: PerceptionConfig | None = field(default_factory=PerceptionConfig.paper)
    tokenizer: SceneTokenizerConfig | None = field(default_factory=SceneTokenizerConfig.paper)
    scene: SceneConfig = field(default_factory=SceneConfig)
    head: PlanningHeadConfig = field(default_factory=PlanningHeadConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    map: MapConfig = field(default_factory=MapConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    name: str = "custom"

    def _agree(self, ours: str, theirs: str, a: Any, b: Any) -> None:
        if a != b:
            raise PolicyConfigError(
                f"PolicyConfig.{ours} = {a!r} must equal {theirs} = {b!r}; set both (e.g. "
                f"{ours}={b!r})"
            )

    def __post_init__(self) -> None:
        sc = self.scene
        r = sc.bev_range
        if self.perception is not None:
            bev = self.perception.bev
            self._agree(
                "scene.bev_channels", "perception.bev.embed_dim", sc.bev_channels, bev.embed_dim
            )
            self._agree(
                "scene.bev_height", "perception.bev.bev_height", sc.bev_height, bev.bev_height
            )
            self._agree("scene.bev_width", "perception.bev.bev_width", sc.bev_width, bev.bev_width)
            for axis in ("x_range", "y_range"):
                self._agree(
                    "scene.bev_range", f"perception.bev.{axis} half-width",
                    (-r, r), tuple(float(v) for v in getattr(bev, axis)),
                )  # fmt: skip
        if self.tokenizer is not None:
            tok = self.tokenizer
            self._agree("scene.bev_channels", "tokenizer.in_dim", sc.bev_channels, tok.in_dim)
            self._agree("scene.token_dim", "tokenizer.d_model", sc.token_dim, tok.d_model)
            self._agree("scene.bev_height", "tokenizer.bev_height", sc.bev_height, tok.bev_height)
            self._agree("scene.bev_width", "tokenizer.bev_width", sc.bev_width, tok.bev_width)
        if self.scene.token_dim != self.head.d_model:
            raise PolicyConfigError(
                f"PolicyConfig.scene.token_dim = {self.scene.token_dim} must equal "
                f"head.d_model = {self.head.d_model} (the tokenizer projects to the planner width)"
            )
        if self.head.bev_attention and self.scene.bev_channels % self.head.bev_heads:
            raise PolicyConfigError(
                f"PolicyConfig.head.bev_heads = {self.head.bev_heads} must divide "
                f"scene.bev_channels = {self.scene.bev_channels}"
            )
        if self.detection.enabled and self.detection.d_model != self.scene.bev_channels:
            raise PolicyConfigError(
                f"PolicyConfig.detection.d_model = {self.detection.d_model} must equal "
                f"scene.bev_channels = {self.scene.bev_channels} (queries attend into the BEV)"
            )

    def to_dict(self) -> dict:
        """Plain nested dicts (for YAML / checkpoints)."""
        return config_to_dict(self)


PRESETS: dict[str, Callable[[], PolicyConfig]] = {}


def register_preset(
    name: str,
) -> Callable[[Callable[[], PolicyConfig]], Callable[[], PolicyConfig]]:
    """Decorator: register a zero-argument function returning a :class:`PolicyConfig`."""

    def wrap(fn: Callable[[], PolicyConfig]) -> Callable[[], PolicyConfig]:
        PRESETS[name] = fn
        return fn

    return wrap


@register_preset("paper")
def _paper() -> PolicyConfig:
    """BevAD-M (reference ``scaling_diffusion.py``): 100 x 100 x 256 BEV, 8 x 512 DiT head, S = 2."""
    return PolicyConfig(name="paper")


@register_preset("tiny")
def _tiny() -> PolicyConfig:
    """A CPU-sized policy: tiny ResNet, 32 x 32 x 64 BEV over +-32 m, 8 x 8 tokens, 2 x 128 head."""
    return PolicyConfig(
        perception=PerceptionConfig.tiny(),
        tokenizer=SceneTokenizerConfig.tiny(),
        scene=SceneConfig(
            bev_channels=64, bev_height=32, bev_width=32, bev_range=32.0, token_dim=128
        ),
        head=PlanningHeadConfig(
            num_layers=2, d_model=128, num_heads=4, ffn_dim=256, bev_heads=4, bev_points=4
        ),
        planner=PlannerConfig(),
        detection=DetectionConfig(
            num_queries=32, num_layers=2, d_model=64, num_heads=4, ffn_dim=128, num_points=4
        ),
        name="tiny",
    )


def policy_config(
    preset: str | PolicyConfig = "tiny", overrides: Sequence[str] = ()
) -> PolicyConfig:
    """A preset with dotted overrides applied (``head.num_layers=4``).

    Args:
        preset: a name in :data:`PRESETS` or a config to start from.
        overrides: ``key.sub=value`` strings.

    Returns:
        A checked :class:`PolicyConfig`.

    Raises:
        PolicyConfigError: on an unknown preset name.
        bevad.config.ConfigError: on an unknown key or a bad value.
    """
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise PolicyConfigError(
                f"unknown policy preset {preset!r}; choose one of {', '.join(sorted(PRESETS))}"
            )
        preset = PRESETS[preset]()
    if not overrides:
        return preset
    return load_config(PolicyConfig, overrides=overrides, base=config_to_dict(preset))
