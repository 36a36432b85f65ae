"""Every TensorDict module and the loss name their keys one way (``tensordict_specs.accepted_keys``)."""

import dataclasses

import pytest
import torch
from tensordict import TensorDict

from bevad.control import PIDControl
from bevad.modules.configuration_bevad import DetectionConfig, LossConfig, policy_config
from bevad.modules.detection import DetectionHead, DetectionModule
from bevad.modules.losses import BevADLoss
from bevad.modules.planners import PlannerModule, make_planner
from bevad.modules.representations import DisentangledRepresentation
from bevad.modules.tokenizer import SceneTokenizerConfig, SceneTokenizerModule
from tensordict_specs import keys as K


def _modules():
    cfg = policy_config("tiny", ["planner.kind=point"])
    det = DetectionConfig(num_queries=4, num_layers=1, d_model=16, num_heads=2, ffn_dim=16)
    return {
        "planner": PlannerModule(make_planner(cfg.head, cfg.planner, cfg.scene)),
        "control": PIDControl(),
        "tokenizer": SceneTokenizerModule.from_config(
            SceneTokenizerConfig(in_dim=8, bev_height=4, bev_width=4, pool=1, unshuffle=1)
        ),
        "detection": DetectionModule(DetectionHead(det, bev_range=40.0), bev_channels=16),
        "loss": BevADLoss(DisentangledRepresentation(), LossConfig(), det),
    }


@pytest.mark.parametrize("name", ["planner", "control", "tokenizer", "detection", "loss"])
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
