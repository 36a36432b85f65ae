"""make_policy: presets, the full chain on contract fixtures, sub-sequences, losses, checkpoints."""

import pytest
import torch
from tensordict.nn import InteractionType, set_interaction_type

from bevad.config import ConfigError
from bevad.modules.configuration_bevad import PolicyConfigError, policy_config
from bevad.policy import BevADPolicy, make_policy
from tensordict_specs import (
    ContractConfig,
    ContractError,
    merge,
    observation_spec,
    plan_spec,
    random_tensordict,
    target_spec,
    validate,
)
from tensordict_specs import keys as K
from tests.modules._planner_fixtures import planner_batch

SMALL = ["perception.num_cameras=2", "perception.image_height=32", "perception.image_width=64"]


def _frames(batch, cams=2, h=32, w=64, seed=0):
    contract = ContractConfig(num_cameras=cams, image_height=h, image_width=w, max_boxes=5)
    td = random_tensordict(
        merge(observation_spec(contract), target_spec(contract)), batch, seed=seed
    )
    td[K.TARGET_BOXES][..., 3:6] = td[K.TARGET_BOXES][..., 3:6].abs() + 0.5
    td[K.OBS_EGO_SPEED] = td[K.OBS_EGO_SPEED].abs()
    return td


@pytest.fixture(scope="module")
def tiny_policy():
    torch.manual_seed(0)
    return make_policy("tiny", SMALL)


def test_stage_names_and_presets(tiny_policy):
    assert list(tiny_policy.module.keys()) == ["perception", "detection", "tokenizer", "planner"]
    assert isinstance(tiny_policy, BevADPolicy)
    assert tiny_policy.config.name == "tiny"
    with pytest.raises(
        PolicyConfigError, match="unknown policy preset 'huge'; choose one of paper, tiny"
    ):
        make_policy("huge")


@pytest.mark.parametrize("batch", [(2,), (2, 2)])
def test_full_chain_keys_and_shapes(tiny_policy, batch):
    tiny_policy.eval()
    out = tiny_policy(_frames(batch))
    validate(out, plan_spec(ContractConfig()), where="test")
    assert out[K.BEV_FEATURES].shape == (*batch, 64, 32, 32)
    assert out[K.SCENE_TOKENS].shape == (*batch, 64, 128)
    assert out[K.DET_LOGITS].shape == (*batch, 32, 7)
    assert out[K.DET_BOXES].shape == (*batch, 32, 7)
    tiny_policy.train()


def test_training_losses_are_named_and_backprop_to_every_stage(tiny_policy):
    tiny_policy.train()
    loss_fn = tiny_policy.loss_module()
    losses = loss_fn(tiny_policy(_frames((2, 2))))
    assert set(losses.keys()) == {
        "loss_path", "loss_speed", "loss_path_aux", "loss_det_cls", "loss_det_box",
        "loss_det_cls_aux", "loss_det_box_aux",
    }  # fmt: skip
    total = loss_fn.total(losses)
    tiny_policy.zero_grad()
    total.backward()
    for stage in ("perception", "detection", "planner"):
        grads = [p.grad for p in tiny_policy.module[stage].parameters() if p.grad is not None]
        assert grads and any(g.abs().sum() > 0 for g in grads), stage


def test_planner_only_subsequence(tiny_policy):
    sub = tiny_policy.planner_only()
    assert list(sub.module.keys()) == ["planner"]
    assert sub.config is tiny_policy.config
    td = planner_batch(tiny_policy.config, (3,), num_tokens=64)
    assert sub.eval()(td)[K.PLAN_PATH].shape == (3, 30, 2)
    # select_subsequence by keys: from the BEV on, the tokenizer and the planner remain
    chain = tiny_policy.select_subsequence(
        in_keys=tiny_policy.planner.in_keys, out_keys=[K.PLAN_TRAJECTORY]
    )
    assert list(chain.module.keys()) == ["tokenizer", "planner"]
    assert isinstance(chain, BevADPolicy) and chain.config is tiny_policy.config
    # perception only
    perception = tiny_policy.select_subsequence(out_keys=[K.BEV_FEATURES])
    assert list(perception.module.keys()) == ["perception"]
    tiny_policy.train()


def test_missing_camera_input_is_a_contract_error(tiny_policy):
    td = _frames((1,)).exclude(K.OBS_IMAGES)
    with pytest.raises(ContractError, match="obs.images"):
        tiny_policy.eval()(td)
    td = _frames((1,), cams=3)
    with pytest.raises(ContractError):
        tiny_policy(td)
    tiny_policy.train()


def test_config_cross_checks_quote_fields():
    with pytest.raises(
        ConfigError, match=r"scene.bev_channels = 32 must equal perception.bev.embed_dim = 64"
    ):
        policy_config("tiny", ["scene.bev_channels=32"])
    with pytest.raises(
        ConfigError, match=r"PlannerConfig.kind = 'gan' is not one of diffusion, point"
    ):
        policy_config("tiny", ["planner.kind=gan"])
    with pytest.raises(ConfigError, match="unknown config key 'head.width'"):
        policy_config("tiny", ["head.width=3"])


def test_save_and_from_pretrained_round_trip(tmp_path, tiny_policy):
    torch.manual_seed(0)
    policy = make_policy("tiny", SMALL + ["perception=null", "tokenizer=null"])
    for p in policy.planner.parameters():  # leave the zero init so outputs depend on weights
        p.data.add_(torch.randn_like(p) * 0.01)
    policy.save_pretrained(tmp_path / "ckpt")
    assert (tmp_path / "ckpt" / "config.yaml").is_file()
    loaded = BevADPolicy.from_pretrained(tmp_path / "ckpt")
    assert not loaded.training
    assert loaded.config == policy.config
    td = planner_batch(policy.config, (2,), num_tokens=16)
    policy.eval()
    with set_interaction_type(InteractionType.DETERMINISTIC):
        a, b = policy(td.clone()), loaded(td.clone())
    assert torch.equal(a[K.PLAN_TRAJECTORY], b[K.PLAN_TRAJECTORY])
    assert torch.equal(a[K.DET_BOXES], b[K.DET_BOXES])
    with pytest.raises(ConfigError, match="model.safetensors is missing"):
        (tmp_path / "ckpt" / "model.safetensors").unlink()
        BevADPolicy.from_pretrained(tmp_path / "ckpt")


@pytest.mark.slow
def test_paper_preset_builds_and_runs_one_forward_at_batch_1():
    torch.manual_seed(0)
    policy = make_policy("paper").eval()
    n_params = sum(p.numel() for p in policy.parameters())
    planner_params = sum(p.numel() for p in policy.planner.parameters())
    # planning head: 8 x (self + cross attention + FFN + 9-way adaLN) at width 512 is ~51 M
    assert 45e6 < planner_params < 70e6, planner_params
    contract = ContractConfig(num_cameras=6, image_height=448, image_width=800)
    td = random_tensordict(observation_spec(contract), (1,))
    with torch.no_grad():
        out = policy(td)
    validate(out, plan_spec(ContractConfig()), where="paper preset")
    assert out[K.SCENE_TOKENS].shape == (1, 625, 512)
    assert n_params > planner_params
