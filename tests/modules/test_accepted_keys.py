"""Every TensorDict module and the loss name their keys one way (``tensordict_specs.accepted_keys``)."""

import dataclasses

import pytest
import torch
from tensordict import TensorDict

from bevad.control import PIDControl
from bevad.modules.backbone import BackboneConfig, ImageEncoder, ImageEncoderModule
from bevad.modules.bev_encoder import BEVEncoder, BEVEncoderConfig, BEVEncoderModule
from bevad.modules.configuration_bevad import DetectionConfig, LossConfig, policy_config
from bevad.modules.detection import DetectionHead, DetectionModule
from bevad.modules.losses import BevADLoss
from bevad.modules.memory import BEVMemory, MemoryConfig, PerceptionConfig, StreamingBEV
from bevad.modules.planners import PlannerModule, make_planner
from bevad.modules.representations import DisentangledRepresentation
from bevad.modules.tokenizer import SceneTokenizerConfig, SceneTokenizerModule
from tensordict_specs import ContractConfig, ContractError, observation_spec, random_tensordict
from tensordict_specs import keys as K

NAMES = [
    "perception",
    "memory",
    "image_encoder",
    "bev_encoder",
    "planner",
    "control",
    "tokenizer",
    "detection",
    "loss",
]


def _modules():
    cfg = policy_config("tiny", ["planner.kind=point"])
    det = DetectionConfig(num_queries=4, num_layers=1, d_model=16, num_heads=2, ffn_dim=16)
    bev = BEVEncoderConfig.tiny(bev_height=8, bev_width=8, embed_dim=32, ffn_dim=32)
    return {
        "perception": StreamingBEV.from_config(PerceptionConfig.tiny(32, 64)),
        "memory": BEVMemory(MemoryConfig(), bev.grid, 32),
        "image_encoder": ImageEncoderModule(ImageEncoder(BackboneConfig.tiny(), 32), num_cameras=6),
        "bev_encoder": BEVEncoderModule(BEVEncoder(bev), num_cameras=6),
        "planner": PlannerModule(make_planner(cfg.head, cfg.planner, cfg.scene)),
        "control": PIDControl(),
        "tokenizer": SceneTokenizerModule.from_config(
            SceneTokenizerConfig(in_dim=8, bev_height=4, bev_width=4, pool=1, unshuffle=1)
        ),
        "detection": DetectionModule(DetectionHead(det, bev_range=40.0), bev_channels=16),
        "loss": BevADLoss(DisentangledRepresentation(), LossConfig(), det),
    }


@pytest.mark.parametrize("name", NAMES)
def test_set_keys_renames_by_name_restores_defaults_and_refuses_unknown_names(name):
    module = _modules()[name]
    first = dataclasses.fields(module._AcceptedKeys)[0].name
    default = getattr(module.default_keys, first)
    assert getattr(module.tensor_keys, first) == default
    assert module.set_keys(**{first: "some.renamed"}) is module
    assert getattr(module.tensor_keys, first) == ("some", "renamed")
    assert ("some", "renamed") in [*module.in_keys, *module.out_keys]
    assert default not in [*module.in_keys, *module.out_keys]
    module.set_keys(**{first: None})
    assert getattr(module.tensor_keys, first) == default
    with pytest.raises(ValueError, match=rf"{type(module).__name__}\.set_keys: unknown key 'nope'"):
        module.set_keys(nope="x")


def test_renamed_tokenizer_keys_are_read_and_written():
    module = _modules()["tokenizer"].set_keys(bev="my.bev", tokens="my.tokens")
    td = TensorDict({("my", "bev"): torch.randn(2, 8, 4, 4)}, batch_size=[2])
    out = module(td)
    assert out["my", "tokens"].shape[0] == 2 and K.SCENE_TOKENS not in out.keys(True)


def test_renamed_perception_inputs_are_read_and_checked_against_the_contract():
    modules = _modules()
    image, bev = modules["image_encoder"], modules["bev_encoder"]
    image.set_keys(images="cam.rgb")
    bev.set_keys(intrinsics="cam.k", images="cam.rgb")
    spec = observation_spec(ContractConfig(num_cameras=6, image_height=32, image_width=64))
    td = random_tensordict(spec, (2,))
    td.rename_key_(K.OBS_IMAGES, ("cam", "rgb"))
    td.rename_key_(K.OBS_INTRINSICS, ("cam", "k"))
    out = bev(image(td))
    assert out[K.BEV_FEATURES].shape == (2, 32, 8, 8)
    td["cam", "k"] = td["cam", "k"][..., :2, :]  # a bad shape is named by its renamed key
    with pytest.raises(ContractError, match=r"cam\.k"):
        bev(td)


def test_a_perception_rename_reaches_every_part_that_uses_the_key():
    perception = _modules()["perception"].set_keys(images="cam.rgb", is_init="start")
    assert perception.image_encoder.tensor_keys.images == ("cam", "rgb")
    assert perception.bev_encoder.tensor_keys.images == ("cam", "rgb")
    assert perception.memory.tensor_keys.is_init == "start"
    assert ("cam", "rgb") in perception.in_keys and "start" in perception.in_keys
    spec = observation_spec(ContractConfig(num_cameras=6, image_height=32, image_width=64))
    td = random_tensordict(spec, (2,))
    td.rename_key_(K.OBS_IMAGES, ("cam", "rgb"))
    td.rename_key_(K.IS_INIT, "start")
    assert perception(td)[K.BEV_FEATURES].shape[0] == 2
