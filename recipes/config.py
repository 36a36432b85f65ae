"""The schema of a training config and how a YAML file + overrides become one.

A recipe config is a :class:`TrainConfig`. Its ``policy`` block starts from the preset named by
``policy_preset`` (``tiny`` or ``paper``), so a YAML file only lists what an experiment changes::

    # bevad train recipes/configs/bevad_m.yaml steps=1000
    description: BevAD-M, diffusion planner with path + speed
    policy_preset: paper
    policy:
      planner: {kind: diffusion, num_inference_steps: 2}

``tiny=true`` swaps in the ``tiny`` preset while keeping the experiment's changes, so every paper
config has a CPU variant without a second file. It also shrinks the batch to CPU size
(:data:`TINY_DEFAULTS`: ``data.batch_size=2``, ``data.snippet_length=4``, whatever the file
says), and a config's own ``tiny_overrides`` and then the command line apply after that.

Every value is checked once, when the config is built (``__post_init__``: ranges, choices, cross-
field rules), so ``bevad validate``, ``bevad train --dry-run`` and ``bevad train`` accept and
refuse the same configs before anything heavy is built. ``output_dir`` left empty becomes
``runs/<config>`` (``runs/tiny/<config>`` with ``tiny=true``; ``runs/train`` without a file).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import OmegaConf

from bevad.config import ConfigError, config_to_dict, load_config, load_yaml
from bevad.data.augmentation import AugmentationConfig
from bevad.modules.configuration_bevad import PRESETS, PolicyConfig, policy_config

__all__ = [
    "DataConfig",
    "OptimConfig",
    "TrainConfig",
    "config_warnings",
    "default_output_dir",
    "list_configs",
    "load_train_config",
    "resolve_config_path",
    "to_yaml",
]

STAGES = ("perception", "planning", "joint")
#: what ``tiny=true`` changes besides the policy preset (before the config's ``tiny_overrides``).
TINY_DEFAULTS = ("data.batch_size=2", "data.snippet_length=4", "num_threads=1")
PRECISIONS = ("auto", "fp32", "bf16")
DEVICES = ("auto", "cpu", "cuda")
LOGGERS = ("csv", "tensorboard", "wandb", "mlflow", "none")
#: top-level parts of a policy's weights that ``init_parts`` can name
POLICY_PARTS = ("perception", "detection", "map", "tokenizer", "planner")


def _require(where: str, value, ok: bool, rule: str) -> None:
    """Raise ``ConfigError('where = value must be rule')`` unless ``ok``."""
    if not ok:
        raise ConfigError(f"{where} = {value!r} must be {rule}")


def _choice(where: str, value, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"{where} = {value!r} is not one of {', '.join(choices)}")


@dataclass
class DataConfig:
    """Where the snippets come from.

    Args:
        dataset: directory made by ``bevad convert``.
        batch_size: B, snippets per optimizer step (per rank).
        snippet_length: n, consecutive frames per snippet (paper: about 20).
        split: ``train``, ``all``, or a data-scaling split ``scaling_k``.
        val_split: split used for validation (``val``; empty string disables validation).
        val_fraction: fraction of episodes held out as ``val``.
        augment: BEV camera augmentation on the training samples (paper: on).
        augmentation: its ranges.
        prefetch: batches prepared ahead in background threads (0 keeps resume exact).
        bev_cache: train from a frozen-BEV feature cache (``bevad cache-bev``; a name under
            ``DATASET/bev_cache/`` or a path) instead of images: the perception and detection
            stages do not run. Needs ``freeze_bev=true`` and the cache's perception weights
            (``init_from`` the checkpoint it was built from); empty: no cache.
        shards: disjoint episode streams the global batch is drawn from (0: one per rank). Set
            it (a multiple of the rank count) to make the data, and so the losses of
            deterministic configs, the same on any number of processes or nodes.
        drive_off_weight: training snippets that start where the expert drives off from
            standstill are drawn this many times as often (1: uniform, the paper's). Not in the
            paper: a remedy for the planner that never restarts (docs/study.md, section 11).
    """

    dataset: str = "runs/demo/data"
    batch_size: int = 2
    snippet_length: int = 4
    split: str = "train"
    val_split: str = "val"
    val_fraction: float = 0.1
    augment: bool = True
    augmentation: AugmentationConfig = field(default_factory=AugmentationConfig)
    prefetch: int = 0
    bev_cache: str = ""
    shards: int = 0
    drive_off_weight: float = 1.0

    def __post_init__(self) -> None:
        for name in ("batch_size", "snippet_length"):
            _require(f"data.{name}", getattr(self, name), getattr(self, name) > 0, "> 0")
        _require("data.prefetch", self.prefetch, self.prefetch >= 0, ">= 0 (0: no prefetching)")
        _require("data.val_fraction", self.val_fraction, 0 <= self.val_fraction < 1, "in [0, 1)")
        _require("data.dataset", self.dataset, bool(self.dataset.strip()), "a directory")
        _require("data.shards", self.shards, self.shards >= 0, ">= 0 (0: one per rank)")
        _require("data.drive_off_weight", self.drive_off_weight, self.drive_off_weight > 0, "> 0")


@dataclass
class OptimConfig:
    """Schedule-free AdamW (paper: lr 2e-4, weight decay 0.01, backbone LoRA x0.1, clip 35).

    Args:
        lr: base learning rate.
        weight_decay: AdamW weight decay.
        lora_lr_scale: multiplier for LoRA adapter parameters.
        grad_clip: max gradient norm (0 disables).
        warmup_steps: schedule-free warm-up steps.
    """

    lr: float = 2e-4
    weight_decay: float = 0.01
    lora_lr_scale: float = 0.1
    grad_clip: float = 35.0
    warmup_steps: int = 0

    def __post_init__(self) -> None:
        _require("optim.lr", self.lr, self.lr > 0 and math.isfinite(self.lr), "> 0")
        for name in ("weight_decay", "lora_lr_scale"):
            value = getattr(self, name)
            _require(f"optim.{name}", value, value >= 0 and math.isfinite(value), ">= 0")
        _require("optim.grad_clip", self.grad_clip, self.grad_clip >= 0, ">= 0 (0 disables)")
        _require("optim.warmup_steps", self.warmup_steps, self.warmup_steps >= 0, ">= 0")


@dataclass
class TrainConfig:
    """One training run.

    Args:
        description: one line shown by ``bevad train --list``.
        policy_preset: ``tiny`` or ``paper``; the ``policy`` block overrides it.
        tiny: use the ``tiny`` preset whatever ``policy_preset`` says (CPU variant).
        tiny_overrides: dotted overrides applied only when ``tiny`` is true, for experiments whose
            CPU variant needs other sizes (e.g. p=5 patches need a BEV side divisible by 5).
        policy: the policy (see :class:`bevad.modules.configuration_bevad.PolicyConfig`).
        data: snippets.
        optim: optimizer.
        stage: ``perception`` (detection warm-up), ``planning`` or ``joint`` (paper stage 2 with
            detection kept as an auxiliary task).
        freeze_bev: freeze the perception stack (image backbone + BEV encoder), detection and
            the map head.
        init_from: a checkpoint whose weights start this run (stage 2 after stage 1).
        init_parts: which parts of ``init_from`` to load (``perception``, ``detection``, ``map``,
            ``tokenizer``, ``planner``); empty: every tensor whose name and shape fit. A stage-2
            ablation that must start its tokenizer and planner fresh from an end-to-end run loads
            ``[perception, detection]``.
        steps: optimizer steps.
        log_every: steps between logged scalars.
        val_every: steps between validations (0 disables).
        val_batches: batches per validation.
        val_pdms_scenes: held-out scenes scored with PDMS at each validation (0 disables; needs
            the validation episodes' world logs, which the dataset manifest names).
        save_every: steps between checkpoints (the last step is always saved).
        seed: seeds model init, sampler, augmentation and noise.
        device: ``auto``, ``cpu`` or ``cuda``.
        precision: ``auto`` (bf16 autocast on CUDA with bf16 support, else fp32), ``fp32``, ``bf16``.
        output_dir: run directory (config, checkpoints, logs); empty: ``runs/<config>``
            (``runs/tiny/<config>`` with ``tiny=true``).
        logger: ``csv``, ``tensorboard``, ``wandb``, ``mlflow`` or ``none``.
        progress: show a progress bar.
        num_threads: torch CPU threads (0: torch's default, one per core). On a small, busy CPU
            machine 1 is often fastest for the tiny model (docs/benchmarks.md).
        log_samples: each rank appends ``step episode frame`` of every snippet it trains on to
            ``logs/samples_rank<r>.txt`` (to check what the sampler feeds each rank).
    """

    description: str = ""
    policy_preset: str = "tiny"
    tiny: bool = False
    tiny_overrides: list[str] = field(default_factory=list)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    stage: str = "joint"
    freeze_bev: bool = False
    init_from: str = ""
    init_parts: list[str] = field(default_factory=list)
    steps: int = 100
    log_every: int = 10
    val_every: int = 50
    val_batches: int = 2
    val_pdms_scenes: int = 16
    save_every: int = 100
    seed: int = 0
    device: str = "auto"
    precision: str = "auto"
    output_dir: str = ""
    logger: str = "csv"
    progress: bool = True
    num_threads: int = 0
    log_samples: bool = False

    def __post_init__(self) -> None:
        _choice("stage", self.stage, STAGES)
        _choice("precision", self.precision, PRECISIONS)
        _choice("device", self.device, DEVICES)
        _choice("logger", self.logger, LOGGERS)
        for part in self.init_parts:
            _choice("init_parts", part, POLICY_PARTS)
        if self.init_parts and not self.init_from:
            raise ConfigError(f"init_parts = {list(self.init_parts)} needs init_from")
        for name in ("steps", "log_every", "save_every", "val_batches"):
            _require(name, getattr(self, name), getattr(self, name) > 0, "> 0")
        _require("val_every", self.val_every, self.val_every >= 0, ">= 0 (0 disables)")
        _require(
            "val_pdms_scenes", self.val_pdms_scenes, self.val_pdms_scenes >= 0, ">= 0 (0 disables)"
        )
        _require(
            "num_threads", self.num_threads, self.num_threads >= 0, ">= 0 (0: torch's default)"
        )
        _require("seed", self.seed, self.seed >= 0, ">= 0")
        if (
            self.stage == "perception"
            and not self.policy.detection.enabled
            and not self.policy.map.enabled
        ):
            raise ConfigError(
                "stage=perception trains the BEV with detection (or map) supervision, but "
                "policy.detection.enabled and policy.map.enabled are false"
            )
        if self.stage == "perception" and self.freeze_bev:
            raise ConfigError("stage=perception with freeze_bev=true would train nothing")
        if self.freeze_bev and self.policy.perception is None:
            raise ConfigError("freeze_bev=true needs a perception stack (policy.perception)")
        if self.data.bev_cache and not self.freeze_bev:
            raise ConfigError(
                f"data.bev_cache={self.data.bev_cache!r} holds the features of a frozen "
                "perception; set freeze_bev=true (or data.bev_cache='' to train the BEV)"
            )
        if self.data.bev_cache and self.stage == "perception":
            raise ConfigError(
                "data.bev_cache skips perception; stage=perception would train nothing"
            )


def configs_dir() -> Path:
    """The shipped configs (installed as package data)."""
    return Path(__file__).resolve().parent / "configs"


def resolve_config_path(name: str | Path) -> Path:
    """A path as given, or the name of a shipped config (``bevad_m`` or ``bevad_m.yaml``)."""
    path = Path(name)
    if path.is_file():
        return path
    shipped = configs_dir() / (path.name if path.suffix else f"{path.name}.yaml")
    if shipped.is_file():
        return shipped
    raise ConfigError(
        f"config not found: {name} (neither a file nor a shipped config; see bevad train --list)"
    )


def list_configs() -> list[tuple[str, str]]:
    """``(name, description)`` of every shipped config, sorted by name."""
    out = []
    for path in sorted(configs_dir().glob("*.yaml")):
        node = OmegaConf.load(path)
        out.append((path.stem, str(node.get("description", ""))))
    return out


def _peek(path: Path | None, overrides: list[str]) -> tuple[str, list[str]]:
    """The preset name and the tiny-only overrides, read before the full typed merge."""
    node = load_yaml(path) if path is not None else OmegaConf.create({})
    for item in overrides:
        if "=" in item:
            node = OmegaConf.merge(node, OmegaConf.from_dotlist([item]))
    if bool(node.get("tiny", False)):
        return "tiny", [*TINY_DEFAULTS, *(str(o) for o in node.get("tiny_overrides", []))]
    preset = str(node.get("policy_preset", "tiny"))
    if preset not in PRESETS:
        raise ConfigError(f"policy_preset = {preset!r} is not one of {', '.join(sorted(PRESETS))}")
    return preset, []


def load_train_config(
    path: str | Path | None = None, overrides: list[str] | None = None
) -> TrainConfig:
    """YAML file (or shipped config name) + ``key=value`` overrides -> a checked :class:`TrainConfig`.

    Raises:
        ConfigError: naming the bad key or value (unknown keys list the valid ones).
    """
    overrides = list(overrides or [])
    resolved = resolve_config_path(path) if path is not None else None
    preset, tiny_overrides = _peek(resolved, overrides)
    base = {"policy": policy_config(preset).to_dict()}
    # Order: preset < file < tiny-only overrides < command line.
    cfg = load_config(TrainConfig, resolved, [*tiny_overrides, *overrides], base=base)
    if not cfg.output_dir:
        cfg.output_dir = default_output_dir(resolved, tiny=cfg.tiny)
    return cfg


def default_output_dir(path: Path | None, *, tiny: bool = False) -> str:
    """``runs/<config>`` (``runs/tiny/<config>`` for the CPU variant; ``runs/train`` with no file),
    so two configs never share a run directory by default."""
    name = path.stem if path is not None else "train"
    return str(Path("runs", "tiny", name) if tiny else Path("runs", name))


def config_warnings(cfg: TrainConfig) -> list[str]:
    """Settings that are valid but probably not meant (shown by validate, dry-run and train)."""
    out = []
    if cfg.freeze_bev and not cfg.init_from:
        out.append(
            "freeze_bev=true without init_from: the frozen BEV keeps its random init, so the "
            "planner learns from untrained features (set init_from=RUN_DIR of a perception run)"
        )
    return out


def to_yaml(cfg: TrainConfig) -> str:
    """The resolved config as YAML (what ``bevad train --print-config`` shows)."""
    return OmegaConf.to_yaml(OmegaConf.create(config_to_dict(cfg)))
