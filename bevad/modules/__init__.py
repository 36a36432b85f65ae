"""TensorDict modules of the BevAD policy: perception (backbone, BEV encoder, memory, tokenizer)
and planning (planning head, planners, representations, detection).

Each component keeps its math in a plain ``nn.Module`` with documented shapes and a thin
TensorDict module that reads and writes contract keys (:mod:`tensordict_specs.keys`).
"""

from bevad.modules.backbone import (
    BackboneConfig,
    ImageEncoder,
    ImageEncoderModule,
    LoRAConfig,
    build_backbone,
    register_backbone,
)
from bevad.modules.bev_encoder import BEVEncoder, BEVEncoderConfig, BEVEncoderModule, BEVGrid
from bevad.modules.configuration_bevad import (
    PRESETS,
    DetectionConfig,
    LossConfig,
    PlannerConfig,
    PlanningHeadConfig,
    PolicyConfig,
    PolicyConfigError,
    SceneConfig,
    policy_config,
)
from bevad.modules.ddim import DDIMScheduler
from bevad.modules.deformable import DeformableAttention, deformable_sample
from bevad.modules.detection import (
    DetectionHead,
    DetectionModule,
    detection_losses,
    hungarian_match,
)
from bevad.modules.lora import apply_lora, lora_parameters, merge_lora, unmerge_lora
from bevad.modules.losses import BevADLoss
from bevad.modules.memory import BEVMemory, MemoryConfig, PerceptionConfig, StreamingBEV
from bevad.modules.planners import (
    DiffusionPlanner,
    PlannerModule,
    PointPlanner,
    SceneContext,
    make_planner,
)
from bevad.modules.planning_head import ConditionEmbedder, PlanningBlock, PlanningHead
from bevad.modules.representations import (
    DisentangledRepresentation,
    EntangledRepresentation,
    NavsimRepresentation,
    make_representation,
)
from bevad.modules.tokenizer import SceneTokenizer, SceneTokenizerConfig, SceneTokenizerModule

__all__ = [
    "BEVEncoder",
    "BEVEncoderConfig",
    "BEVEncoderModule",
    "BEVGrid",
    "BEVMemory",
    "BackboneConfig",
    "BevADLoss",
    "ConditionEmbedder",
    "DDIMScheduler",
    "DeformableAttention",
    "DetectionConfig",
    "DetectionHead",
    "DetectionModule",
    "DiffusionPlanner",
    "DisentangledRepresentation",
    "EntangledRepresentation",
    "ImageEncoder",
    "ImageEncoderModule",
    "LoRAConfig",
    "LossConfig",
    "MemoryConfig",
    "NavsimRepresentation",
    "PRESETS",
    "PerceptionConfig",
    "PlannerConfig",
    "PlannerModule",
    "PlanningBlock",
    "PlanningHead",
    "PlanningHeadConfig",
    "PointPlanner",
    "PolicyConfig",
    "PolicyConfigError",
    "SceneConfig",
    "SceneContext",
    "SceneTokenizer",
    "SceneTokenizerConfig",
    "SceneTokenizerModule",
    "StreamingBEV",
    "apply_lora",
    "build_backbone",
    "deformable_sample",
    "detection_losses",
    "hungarian_match",
    "lora_parameters",
    "make_planner",
    "make_representation",
    "merge_lora",
    "policy_config",
    "register_backbone",
    "unmerge_lora",
]
