"""Planners on contract fixtures: keys and shapes for [B] and [B, T], sampling, errors, overfit."""

import pytest
import torch
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.envs.utils import ExplorationType, set_exploration_type

from bevad.config import ConfigError
from bevad.modules.configuration_bevad import policy_config
from bevad.modules.planners import DiffusionPlanner, PlannerModule, PointPlanner, make_planner
from tensordict_specs import ContractConfig, ContractError, plan_spec, validate
from tensordict_specs import keys as K
from tests.modules._planner_fixtures import planner_batch


def _wake(module):
    """Fresh output and modulation layers are zero; give them weights so inputs matter."""
    for name, p in module.planner.named_parameters():
        if name.startswith("decoders") or "adaLN_modulation" in name:
            torch.nn.init.normal_(p, std=0.1)
    return module


def _module(*overrides):
    cfg = policy_config("tiny", list(overrides))
    torch.manual_seed(0)
    return cfg, PlannerModule(make_planner(cfg.head, cfg.planner, cfg.scene))


@pytest.mark.parametrize("kind", ["diffusion", "point"])
@pytest.mark.parametrize("batch", [(3,), (2, 3)])
@pytest.mark.parametrize("training", [True, False])
def test_plan_keys_and_shapes(kind, batch, training):
    cfg, module = _module(f"planner.kind={kind}")
    module.train(training)
    td = module(planner_batch(cfg, batch))
    validate(td, plan_spec(ContractConfig()), where="test")
    assert td[K.PLAN_DISTANCE].shape == (*batch, 15)
    assert td[K.PLAN_TRAJECTORY_VALID].shape == (*batch, 15)
    assert td[K.PLAN_NORMALIZED + ("path",)].shape == (*batch, 30, 2)
    assert td[K.PLAN_AUX_PATH].shape == (*batch, 30, 2)
    assert set(module.out_keys) <= set(td.keys(True))


@pytest.mark.parametrize("rep", ["entangled", "navsim"])
def test_other_representations_write_the_same_plan_keys(rep):
    cfg, module = _module(f"planner.representation={rep}")
    td = module.eval()(planner_batch(cfg, (2,)))
    validate(td, plan_spec(ContractConfig()), where="test")
    if rep == "navsim":
        assert td[K.PLAN_NAVSIM_TRAJECTORY].shape == (2, 8, 3)


def test_diffusion_sampling_calls_head_s_times_and_deterministic_mode_repeats():
    cfg, module = _module()
    _wake(module).eval()
    td = planner_batch(cfg, (2,))
    calls = []
    handle = module.planner.head.register_forward_hook(lambda *a: calls.append(1))
    for steps in (2, 5):
        calls.clear()
        module.num_inference_steps = steps
        module(td.clone())
        assert len(calls) == steps
    handle.remove()
    with set_interaction_type(InteractionType.DETERMINISTIC):
        a = module(td.clone())[K.PLAN_PATH]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        b = module(td.clone())[K.PLAN_PATH]
    assert torch.equal(a, b)
    c = module(td.clone())[K.PLAN_PATH]  # random mode: fresh noise
    d = module(td.clone())[K.PLAN_PATH]
    assert not torch.equal(c, d)
    with pytest.raises(ValueError, match="num_steps must be an int"):
        module.num_inference_steps = 0


def test_ego_status_flags_follow_the_reference():
    cfg, diff = _module()
    _, point = _module("planner.kind=point")
    assert diff.planner.ego_status_at_inference is False
    assert point.planner.ego_status_at_inference is True
    _, forced = _module("head.ego_status_at_inference=true")
    assert forced.planner.ego_status_at_inference is True
    # at inference the diffusion planner ignores the ego speed, the point estimator does not
    td = planner_batch(cfg, (2,))
    td2 = td.clone()
    td2[K.OBS_EGO_SPEED] = td2[K.OBS_EGO_SPEED] + 5
    for module, ignores in ((diff, True), (point, False)):
        _wake(module).eval()
        with set_interaction_type(InteractionType.DETERMINISTIC):
            a, b = module(td.clone())[K.PLAN_PATH], module(td2.clone())[K.PLAN_PATH]
        assert torch.equal(a, b) is ignores


def test_bad_inputs_give_contract_errors():
    cfg, module = _module()
    td = planner_batch(cfg, (2,))
    del td[K.SCENE_TOKENS]
    with pytest.raises(ContractError, match=r"(?s)DiffusionPlanner: .*scene.tokens: missing"):
        module(td)
    td = planner_batch(cfg, (2,))
    td[K.SCENE_TOKENS] = torch.zeros(2, 12, 7)
    td[K.OBS_COMMAND] = torch.zeros(2, 4, dtype=torch.bool)
    with pytest.raises(ContractError, match=r"(?s)scene.tokens: shape \[2, 12, 7\].*obs.command"):
        module(td)
    td = planner_batch(cfg, (2,))
    td[K.BEV_FEATURES] = torch.zeros(2, 5, 32, 32)
    with pytest.raises(
        ContractError, match=r"bev.features: shape \[2, 5, 32, 32\], expected \[..., 64, H, W\]"
    ):
        module(td)


def test_set_keys_renames_inputs():
    cfg, module = _module("planner.kind=point")
    td = planner_batch(cfg, (2,))
    td["my_tokens"] = td.pop(K.SCENE_TOKENS)
    module.set_keys(tokens="my_tokens")
    assert "my_tokens" in module.in_keys
    assert module(td)[K.PLAN_PATH].shape == (2, 30, 2)
    with pytest.raises(ValueError, match="unknown key .tokenz.; accepted"):
        module.set_keys(tokenz="x")


def _overfit(kind, steps, lr=3e-3):
    from bevad.modules.losses import BevADLoss

    cfg, module = _module(
        f"planner.kind={kind}", "head.dropout=0.0", "perception=null", "tokenizer=null",
        "scene.token_dim=64", "head.d_model=64", "head.ffn_dim=128",
    )  # fmt: skip
    loss_fn = BevADLoss(module.planner.representation, cfg.loss)
    td = planner_batch(cfg, (4,))
    opt = torch.optim.AdamW(module.parameters(), lr=lr)
    gen_state = torch.random.get_rng_state()
    torch.manual_seed(0)
    history = []
    module.train()
    for _ in range(steps):
        losses = loss_fn(module(td.clone()))
        total = losses["loss_path"] + losses["loss_speed"]
        opt.zero_grad()
        total.backward()
        opt.step()
        history.append(total.item())
    torch.random.set_rng_state(gen_state)
    return history


def test_tiny_point_planner_overfits_a_fixed_batch():
    history = _overfit("point", 60)  # falls ~30x by step 50, ~1000x by 100 (about 5 s idle)
    first, last = sum(history[:5]) / 5, sum(history[-10:]) / 10
    assert last < first / 10, (first, last)


@pytest.mark.slow
def test_tiny_diffusion_planner_overfits_a_fixed_batch():
    history = _overfit("diffusion", 150)  # random t per step: noisier, ~300x by step 100
    first, last = sum(history[:5]) / 5, sum(history[-20:]) / 20
    assert last < first / 10, (first, last)


def test_point_and_diffusion_classes():
    cfg = policy_config("tiny")
    assert isinstance(make_planner(cfg.head, cfg.planner, cfg.scene), DiffusionPlanner)
    cfg = policy_config("tiny", ["planner.kind=point"])
    assert isinstance(make_planner(cfg.head, cfg.planner, cfg.scene), PointPlanner)


def test_a_registered_planner_kind_is_a_valid_config_and_is_built(monkeypatch):
    from bevad.modules import configuration_bevad as C

    class TinyPoint(PointPlanner):
        pass

    monkeypatch.setitem(C.PLANNERS, "tiny_point", None)  # removed again after the test
    assert C.register_planner("tiny_point")(TinyPoint) is TinyPoint
    cfg = policy_config("tiny", ["planner.kind=tiny_point"])
    assert type(make_planner(cfg.head, cfg.planner, cfg.scene)) is TinyPoint


def test_scene_cache_gives_the_same_samples():
    cfg, module = _module()
    _wake(module).eval()
    td = planner_batch(cfg, (2,))
    module.num_inference_steps = 3
    with set_interaction_type(InteractionType.DETERMINISTIC):
        cached = module(td.clone())[K.PLAN_TRAJECTORY]
        module.planner.cache_scene = False
        fresh = module(td.clone())[K.PLAN_TRAJECTORY]
    assert torch.allclose(cached, fresh, atol=1e-5)


@pytest.mark.parametrize("kind", ["diffusion", "point"])
def test_target_point_conditions_the_plan_on_the_route_point_ahead(kind):
    """planner.target_point=D reads obs.route[D / 2 m - 1] into c; other route points are unused."""
    cfg, module = _module(f"planner.kind={kind}", "planner.target_point=20")
    module = _wake(module).eval()
    assert K.OBS_ROUTE in module.in_keys
    td = planner_batch(cfg, (2,))
    route = torch.stack([2.0 * torch.arange(1, 31), torch.zeros(30)], -1).expand(2, 30, 2).clone()
    td[K.OBS_ROUTE] = route
    with set_interaction_type(InteractionType.DETERMINISTIC):
        straight = module(td.clone())[K.PLAN_PATH]
        far = td.clone()
        far[K.OBS_ROUTE][:, 20:] += 5.0  # beyond the 20 m point: no effect
        torch.testing.assert_close(module(far)[K.PLAN_PATH], straight)
        left = td.clone()
        left[K.OBS_ROUTE][:, 9, 1] = 6.0  # the point 20 m ahead turns left
        assert not torch.allclose(module(left)[K.PLAN_PATH], straight, atol=1e-4)
    # off (the paper): obs.route is not an input
    _, plain = _module(f"planner.kind={kind}")
    assert K.OBS_ROUTE not in plain.in_keys


def test_target_count_embeds_route_points_evenly_spaced_up_to_the_target_point():
    """target_point=16, target_count=4 reads the route points 4, 8, 12 and 16 m ahead
    (obs.route[1, 3, 5, 7]); the points between and beyond them are unused."""
    cfg, module = _module("planner.target_point=16", "planner.target_count=4")
    module = _wake(module).eval()
    assert module.planner.cond.target[0].in_features == 8
    td = planner_batch(cfg, (2,))
    td[K.OBS_ROUTE] = (
        torch.stack([2.0 * torch.arange(1, 31), torch.zeros(30)], -1).expand(2, 30, 2).clone()
    )
    with set_interaction_type(InteractionType.DETERMINISTIC):
        base = module(td.clone())[K.PLAN_PATH]
        for k, used in [
            (0, False),
            (1, True),
            (2, False),
            (3, True),
            (5, True),
            (7, True),
            (8, False),
        ]:
            moved = td.clone()
            moved[K.OBS_ROUTE][:, k, 1] = 3.0
            changed = not torch.allclose(module(moved)[K.PLAN_PATH], base, atol=1e-5)
            assert changed == used, f"route point {k}"
    td[K.OBS_ROUTE] = torch.zeros(2, 7, 2)  # reaches 14 m, the 4th point lies 16 m ahead
    with pytest.raises(
        ContractError, match="obs.route: 7 points reach 14 m, but planner.target_point = 16 m"
    ):
        module(td)


@pytest.mark.parametrize("kind", ["point", "diffusion"])
@pytest.mark.parametrize("anchor_s", [3.0, 1.0])
def test_speed_anchor_starts_a_fresh_planner_at_constant_velocity(kind, anchor_s):
    """planner.speed_anchor=T0: a freshly initialised (zero-output) planner plans
    v0 * min(t, T0) at each ego speed, and a trained point planner moves every speed's plan by
    the same offsets (ego speed off at inference: v0 enters through the anchor alone)."""
    cfg, module = _module(f"planner.kind={kind}", f"planner.speed_anchor={anchor_s}")
    module.eval()
    td = planner_batch(cfg, (3,))
    td[K.OBS_EGO_SPEED] = torch.tensor([[0.0], [4.0], [12.5]])
    anchor = td[K.OBS_EGO_SPEED] * (0.2 * torch.arange(1, 16)).clamp(max=anchor_s)
    with set_interaction_type(InteractionType.DETERMINISTIC):
        torch.testing.assert_close(module(td.clone())[K.PLAN_DISTANCE], anchor)
    # off (the paper): a fresh planner plans the same distances at every speed
    _, plain = _module(f"planner.kind={kind}")
    with set_interaction_type(InteractionType.DETERMINISTIC):
        d = plain.eval()(td.clone())[K.PLAN_DISTANCE]
    torch.testing.assert_close(d, d[:1].expand(3, -1))
    if kind == "diffusion":  # its denoiser's input moves with the sample, not only the offset
        return
    _wake(module)
    module.planner.ego_status_at_inference = False
    offset = module(td.clone())[K.PLAN_DISTANCE] - anchor
    standing = td.clone()
    standing[K.OBS_EGO_SPEED] = torch.zeros(3, 1)
    torch.testing.assert_close(offset, module(standing)[K.PLAN_DISTANCE], atol=1e-5, rtol=0)
    assert offset.abs().max() > 0.1


def test_speed_anchor_needs_a_distance_profile_and_a_duration():
    with pytest.raises(ConfigError, match="speed_anchor offsets the distance profile"):
        policy_config("tiny", ["planner.speed_anchor=1", "planner.representation=entangled"])
    with pytest.raises(ConfigError, match=r"speed_anchor = -1.0 must be >= 0 seconds"):
        policy_config("tiny", ["planner.speed_anchor=-1"])


def test_target_point_inputs_are_checked():
    cfg, module = _module("planner.target_point=20")
    td = planner_batch(cfg, (2,))
    with pytest.raises(ContractError, match=r"obs.route: missing \(planner.target_point reads"):
        module(td)
    td[K.OBS_ROUTE] = torch.zeros(2, 5, 2)
    with pytest.raises(
        ContractError, match=r"obs.route: 5 points reach 10 m, but planner.target_point = 20 m"
    ):
        module(td)
    td[K.OBS_ROUTE] = torch.zeros(2, 30, 3)
    with pytest.raises(
        ContractError, match=r"obs.route: shape \[2, 30, 3\], expected \[..., N_r, 2\]"
    ):
        module(td)
    td[K.OBS_ROUTE] = torch.full((2, 30, 2), float("nan"))
    with pytest.raises(ContractError, match="obs.route: NaN or inf at the target point"):
        module(td)
