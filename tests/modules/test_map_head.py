"""bevad/modules/map_head.py: the auxiliary BEV map head, its loss and its config."""

import math

import pytest
import torch
from tensordict import TensorDict

from bevad.config import ConfigError
from bevad.modules.configuration_bevad import MapConfig, PolicyConfigError
from bevad.modules.losses import BevADLoss
from bevad.modules.map_head import MapHead, MapModule, map_loss
from bevad.modules.representations import DisentangledRepresentation
from bevad.policy import BevADPolicy, make_policy
from tensordict_specs import keys as K
from tensordict_specs.validate import ContractError

ON = MapConfig(enabled=True)


def test_head_upsamples_the_grid_by_scale_for_any_leading_dims():
    module = MapModule(MapHead(MapConfig(enabled=True, scale=4), bev_channels=8))
    td = TensorDict({K.BEV_FEATURES: torch.randn(2, 3, 8, 5, 6)}, [2, 3])
    assert module(td)[K.MAP_LOGITS].shape == (2, 3, 2, 20, 24)
    one = TensorDict({K.BEV_FEATURES: td[K.BEV_FEATURES][1, 2]}, [])
    torch.testing.assert_close(module(one)[K.MAP_LOGITS], td[K.MAP_LOGITS][1, 2])


def test_head_names_a_missing_or_misshapen_bev():
    module = MapModule(MapHead(ON, bev_channels=8))
    with pytest.raises(ContractError, match=r"bev.features: missing"):
        module(TensorDict({}, [2]))
    with pytest.raises(ContractError, match=r"bev.features: shape \[2, 4, 5, 5\].*8, H, W"):
        module(TensorDict({K.BEV_FEATURES: torch.randn(2, 4, 5, 5)}, [2]))


def test_loss_is_the_weighted_bce_by_hand():
    logits = torch.zeros(3, 2, 4, 4)
    target = torch.zeros(3, 2, 4, 4, dtype=torch.bool)
    target[:, 1, 0, :2] = True  # 2 of 16 centreline pixels positive
    cfg = MapConfig(enabled=True, weight=2.0, pos_weight=(1.0, 4.0))
    # zero logits: BCE log 2 per negative pixel, pos_weight * log 2 per positive one
    drivable = math.log(2)
    centre = (14 * math.log(2) + 2 * 4 * math.log(2)) / 16
    assert map_loss(logits, target, cfg).item() == pytest.approx(2.0 * (drivable + centre))
    # confident and right costs ~nothing
    sure = torch.where(target, 20.0, -20.0)
    assert map_loss(sure, target, cfg).item() < 1e-6


def test_loss_refuses_targets_of_another_scale():
    with pytest.raises(ContractError, match=r"map.logits: \[1, 2, 8, 8\] against target.map"):
        map_loss(torch.zeros(1, 2, 8, 8), torch.zeros(1, 2, 16, 16, dtype=torch.bool), ON)


def test_bevad_loss_adds_loss_map_and_says_how_to_get_its_targets():
    rep = DisentangledRepresentation()
    td = TensorDict(
        {
            K.TARGET_PATH: torch.zeros(2, 30, 2), K.TARGET_DISTANCE: torch.zeros(2, 15),
            K.PLAN_NORMALIZED_PATH: torch.zeros(2, 30, 2),
            K.PLAN_NORMALIZED_DISTANCE: torch.zeros(2, 15, 1),
            K.MAP_LOGITS: torch.zeros(2, 2, 4, 4),
        },
        [2],
    )  # fmt: skip
    loss = BevADLoss(rep, map=ON)
    with pytest.raises(ContractError, match=r"target.map: missing \(.*MapTargets"):
        loss(td)
    td[K.TARGET_MAP] = torch.ones(2, 2, 4, 4, dtype=torch.bool)
    out = loss(td)
    assert out["loss_map"].item() == pytest.approx(math.log(2) * (1.0 + 4.0))
    assert "loss_map" not in BevADLoss(rep)(td).keys()


def test_policy_builds_the_map_stage_only_when_enabled_and_checkpoints_it(tmp_path):
    assert "map" not in make_policy("tiny").module.keys()
    policy = make_policy("tiny", ["map.enabled=true"])
    assert list(policy.module.keys()) == ["perception", "detection", "map", "tokenizer", "planner"]
    assert "loss_map" in policy.loss_module().out_keys
    restored = BevADPolicy.from_pretrained(policy.save_pretrained(tmp_path))
    assert restored.config.map == policy.config.map
    for name, value in policy.module["map"].state_dict().items():
        torch.testing.assert_close(restored.module["map"].state_dict()[name], value)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("map.scale=0", r"MapConfig.scale = 0 must be a positive number"),
        ("map.pos_weight=[1.0,0.0]", r"pos_weight two positive numbers"),
        ("map.weight=-1", r"weight must be >= 0"),
    ],
)
def test_bad_map_settings_are_clear_errors(override, message):
    with pytest.raises((PolicyConfigError, ConfigError), match=message):
        make_policy("tiny", [override])


def test_unknown_map_key_names_the_valid_ones():
    with pytest.raises(ConfigError, match=r"pos_weight"):
        make_policy("tiny", ["map.pos_weights=[1,2]"])
