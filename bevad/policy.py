"""``make_policy(config) -> BevADPolicy``: the whole BevAD policy as one ``TensorDictSequential``.

The chain (each stage named, so ``policy.module["planner"]`` works)::

    perception   StreamingBEV       obs.* , is_init        -> bev.features (+ memory keys)
    detection    DetectionModule    bev.features           -> det.*
    map          MapModule          bev.features           -> map.logits  (``map.enabled`` only)
    tokenizer    SceneTokenizerModule bev.features         -> scene.tokens / mask / positions
    planner      PlannerModule      scene.*, obs.command, obs.ego.speed (, bev.features) -> plan.*

``perception`` / ``tokenizer`` / ``detection`` are left out when their config is ``None`` (or
``detection.enabled`` is false), giving a planner-only policy that reads those keys from the data.
``policy.planner_only()`` takes the planner alone; ``policy.select_subsequence(in_keys=...,
out_keys=...)`` takes any sub-chain (e.g. ``out_keys=[K.BEV_FEATURES]`` for perception only). ``policy.loss_module()`` builds the matching :class:`~bevad.modules.losses.BevADLoss`.

Checkpoints (LeRobot-style): ``policy.save_pretrained(dir)`` writes ``config.yaml`` (the resolved
config) and ``model.safetensors``; ``BevADPolicy.from_pretrained(dir)`` rebuilds from them and
returns eval mode.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict_specs import keys as K
    >>> policy = make_policy("tiny", ["perception=null", "tokenizer=null", "detection.enabled=false",
    ...                               "planner.kind=point"])
    >>> list(policy.module.keys())
    ['planner']
    >>> td = TensorDict({K.SCENE_TOKENS: torch.randn(2, 9, 128),
    ...                  K.SCENE_MASK: torch.zeros(2, 9, dtype=torch.bool),
    ...                  K.SCENE_POSITIONS: torch.zeros(2, 9, 128),
    ...                  K.BEV_FEATURES: torch.randn(2, 64, 32, 32),
    ...                  K.OBS_COMMAND: torch.eye(6)[:2].bool(), K.OBS_EGO_SPEED: torch.ones(2, 1)}, [2])
    >>> policy.eval()(td)[K.PLAN_TRAJECTORY].shape
    torch.Size([2, 15, 3])
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

from safetensors.torch import load_file, save_file
from tensordict.nn import TensorDictSequential

from bevad.config import ConfigError, load_config, save_config
from bevad.modules.configuration_bevad import PolicyConfig, policy_config
from bevad.modules.detection import DetectionHead, DetectionModule
from bevad.modules.losses import BevADLoss
from bevad.modules.planners import PlannerModule, make_planner

__all__ = ["BevADPolicy", "make_policy"]

log = logging.getLogger(__name__)

CONFIG_FILE = "config.yaml"
WEIGHTS_FILE = "model.safetensors"


class BevADPolicy(TensorDictSequential):
    """A ``TensorDictSequential`` of named BevAD stages that remembers its config.

    Args:
        modules: an ordered mapping ``name -> TensorDict module`` (or modules, positionally).

    Keyword Args:
        config: the resolved :class:`PolicyConfig` (kept for checkpoints and losses).
    """

    def __init__(self, *modules, config: PolicyConfig | None = None, **kwargs):
        super().__init__(*modules, **kwargs)
        self.config = config

    @property
    def planner(self) -> PlannerModule:
        """The planner stage."""
        return self.module["planner"]

    def select_subsequence(self, in_keys=None, out_keys=None) -> BevADPolicy:
        """As ``TensorDictSequential.select_subsequence``, keeping the config."""
        sub = super().select_subsequence(in_keys=in_keys, out_keys=out_keys)
        sub.config = self.config
        return sub

    def planner_only(self) -> BevADPolicy:
        """The planner stage alone (same module, shared weights), as a one-stage policy.

        ``select_subsequence(in_keys=policy.planner.in_keys)`` would also keep the tokenizer when
        the planner reads ``bev.features`` (its last-layer BEV attention), since the tokens can be
        recomputed from it; this takes exactly the planner.
        """
        return BevADPolicy(OrderedDict(planner=self.planner), config=self.config)

    def loss_module(self) -> BevADLoss:
        """The :class:`BevADLoss` matching this policy's planner and detection head."""
        cfg = self.config
        det = cfg.detection if (cfg.detection.enabled and "detection" in self.module) else None
        map_cfg = cfg.map if "map" in self.module else None
        return BevADLoss(self.planner.planner.representation, cfg.loss, det, map_cfg)

    def save_pretrained(self, directory: str | Path) -> Path:
        """Write ``config.yaml`` and ``model.safetensors`` into ``directory``.

        Returns:
            The directory.
        """
        directory = Path(directory)
        save_config(self.config, directory, CONFIG_FILE)
        state = {k: v.detach().contiguous() for k, v in self.state_dict().items()}
        save_file(state, str(directory / WEIGHTS_FILE))
        log.info("saved policy (%s) to %s", self.config.name, directory)
        return directory

    @classmethod
    def from_pretrained(cls, directory: str | Path) -> BevADPolicy:
        """Rebuild a policy from :meth:`save_pretrained` output, in eval mode.

        ``directory`` may also be a training run directory or one of its checkpoints (the latest
        is taken: ``<run>/checkpoints/last``), whose ``pretrained_model`` holds the weights the
        schedule-free optimizer evaluates with.

        Raises:
            ConfigError: if the directory lacks ``config.yaml`` or ``model.safetensors``.
        """
        directory = _pretrained_dir(Path(directory))
        for name in (CONFIG_FILE, WEIGHTS_FILE):
            if not (directory / name).is_file():
                raise ConfigError(f"{directory} is not a saved BevAD policy: {name} is missing")
        cfg = load_config(PolicyConfig, directory / CONFIG_FILE)
        policy = make_policy(cfg)
        policy.load_state_dict(load_file(str(directory / WEIGHTS_FILE)))
        return policy.eval()


def _pretrained_dir(path: Path) -> Path:
    if (path / CONFIG_FILE).is_file() and (path / WEIGHTS_FILE).is_file():
        return path
    from bevad.train.checkpoint import CheckpointError, find_last_checkpoint

    try:
        return find_last_checkpoint(path) / "pretrained_model"
    except CheckpointError:
        return path  # from_pretrained names the missing file


def make_policy(config: PolicyConfig | str = "tiny", overrides: Sequence[str] = ()) -> BevADPolicy:
    """Build the policy from a config or a preset name (``paper``, ``tiny``).

    Args:
        config: a :class:`PolicyConfig` or a preset name.
        overrides: dotted ``key=value`` overrides (``planner.kind=point``).

    Returns:
        A :class:`BevADPolicy` in training mode.
    """
    cfg = policy_config(config, overrides)
    stages: OrderedDict = OrderedDict()
    if cfg.perception is not None:
        from bevad.modules.memory import StreamingBEV

        stages["perception"] = StreamingBEV.from_config(cfg.perception)
    if cfg.detection.enabled:
        head = DetectionHead(cfg.detection, bev_range=cfg.scene.bev_range)
        stages["detection"] = DetectionModule(head, cfg.scene.bev_channels)
    if cfg.map.enabled:
        from bevad.modules.map_head import MapHead, MapModule

        stages["map"] = MapModule(MapHead(cfg.map, cfg.scene.bev_channels))
    if cfg.tokenizer is not None:
        from bevad.modules.tokenizer import SceneTokenizer, SceneTokenizerModule

        stages["tokenizer"] = SceneTokenizerModule(SceneTokenizer(cfg.tokenizer))
    use_positions = cfg.tokenizer is None or not cfg.tokenizer.add_positions
    stages["planner"] = PlannerModule(
        make_planner(cfg.head, cfg.planner, cfg.scene), use_positions=use_positions
    )
    return BevADPolicy(stages, config=cfg)
