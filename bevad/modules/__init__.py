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
from bevad.modules.deformable import DeformableAttention, deformable_sample
from bevad.modules.lora import apply_lora, lora_parameters, merge_lora, unmerge_lora
from bevad.modules.memory import BEVMemory, MemoryConfig, PerceptionConfig, StreamingBEV
from bevad.modules.tokenizer import SceneTokenizer, SceneTokenizerConfig, SceneTokenizerModule

__all__ = [
    "BEVEncoder",
    "BEVEncoderConfig",
    "BEVEncoderModule",
    "BEVGrid",
    "BEVMemory",
    "BackboneConfig",
    "DeformableAttention",
    "ImageEncoder",
    "ImageEncoderModule",
    "LoRAConfig",
    "MemoryConfig",
    "PerceptionConfig",
    "SceneTokenizer",
    "SceneTokenizerConfig",
    "SceneTokenizerModule",
    "StreamingBEV",
    "apply_lora",
    "build_backbone",
    "deformable_sample",
    "lora_parameters",
    "merge_lora",
    "register_backbone",
    "unmerge_lora",
]
