import math

import pytest
import torch

from bevad.geometry import se2_matrix, se2_to_se3
from bevad.modules.bev_encoder import BEVGrid
from bevad.modules.memory import (
    BEVMemory,
    MemoryConfig,
    PerceptionConfig,
    StreamingBEV,
    relative_motion,
    warp_bev,
)
from tensordict_specs import ContractConfig, ContractError, observation_spec, random_tensordict
from tensordict_specs import keys as K

SPEC = observation_spec(ContractConfig(num_cameras=6, image_height=32, image_width=64))


def _model(keep_image_features=True, **memory):
    torch.manual_seed(0)
    cfg = PerceptionConfig.tiny(image_height=32, image_width=64)
    cfg.keep_image_features = keep_image_features
    cfg.bev.bev_height = cfg.bev.bev_width = 8
    cfg.bev.embed_dim, cfg.bev.ffn_dim = 32, 32
    cfg.memory = MemoryConfig(**memory)
    return StreamingBEV.from_config(cfg).eval()


def _stream(batch, seed=0):
    td = random_tensordict(SPEC, batch, seed=seed)
    # drive forward 2 m per step so the alignment is not the identity
    if len(batch) == 2:
        t = torch.arange(batch[1], dtype=torch.float32)
        pose = torch.stack([2.0 * t, 0.1 * t, 0.05 * t], -1)
        td[K.OBS_EGO2WORLD] = se2_to_se3(pose).expand(batch[0], -1, -1, -1).clone()
    return td


def test_warp_rotation_hand_computed():
    g = BEVGrid(4, 4, (-4.0, 4.0), (-4.0, 4.0))
    bev = torch.zeros(1, 1, 4, 4)
    bev[0, 0, 0, 1] = 1.0  # centre (3, 1): ahead, slightly left
    # the car turned 90 deg left: what was ahead is now on the right
    turned = se2_matrix(torch.tensor([[0.0, 0.0, math.pi / 2]]))
    out = warp_bev(bev, turned, g)[0, 0]
    # previous (3, 1) -> current (1, -3): row 1, column 3
    assert out.nonzero().tolist() == [[1, 3]]
    torch.testing.assert_close(out.sum(), torch.tensor(1.0))


def test_relative_motion_pose_and_dynamics_agree_on_a_straight_drive():
    e0 = se2_to_se3(torch.tensor([[5.0, 3.0, 0.3]]))
    e1 = se2_to_se3(torch.tensor([[5.0 + 2 * math.cos(0.3), 3.0 + 2 * math.sin(0.3), 0.3]]))
    pose = relative_motion("pose", prev_ego2world=e0, ego2world=e1)
    dyn = relative_motion(
        "dynamics",
        prev_speed_yaw=torch.tensor([[10.0, 0.0]]),
        speed_yaw=torch.tensor([[10.0, 0.0]]),
        dt=0.2,
    )
    torch.testing.assert_close(pose, dyn, atol=1e-5, rtol=0)
    turn = relative_motion(
        "dynamics",
        prev_speed_yaw=torch.tensor([[5.0, 1.0]]),
        speed_yaw=torch.tensor([[5.0, 1.0]]),
        dt=0.2,
    )
    # 1 m at mid-angle 0.1 rad, heading change 0.2 rad
    torch.testing.assert_close(turn[0, :2, 2], torch.tensor([math.cos(0.1), math.sin(0.1)]))
    torch.testing.assert_close(torch.atan2(turn[0, 1, 0], turn[0, 0, 0]), torch.tensor(0.2))


def test_memory_resets_exactly_where_is_init():
    model = _model()
    td = _stream((3, 4))
    is_init = torch.tensor(
        [[True, False, False, False], [True, False, True, False], [True, True, False, True]]
    )
    td[K.IS_INIT] = is_init.unsqueeze(-1)
    out = model(td)
    prev_valid = out[K.BEV_PREV_VALID][..., 0]
    assert torch.equal(prev_valid, ~is_init)
    prev = out[K.BEV_PREV_FEATURES]
    assert (prev[~prev_valid] == 0).all()
    assert (prev[prev_valid].flatten(1).abs().sum(-1) > 0).all()
    assert out[K.BEV_FEATURES].shape == (3, 4, 32, 8, 8)
    assert out[K.IMAGE_FEATURES].shape == (3, 4, 6, 32, 2, 4)


def test_snippet_equals_step_by_step_and_continues_across_calls():
    td = _stream((2, 4))
    whole = _model()(td.clone())[K.BEV_FEATURES]
    stepper = _model()
    steps = torch.stack([stepper(td[:, t].clone())[K.BEV_FEATURES] for t in range(4)], 1)
    torch.testing.assert_close(steps, whole, rtol=1e-5, atol=1e-5)
    halves = _model()
    first = halves(td[:, :2].clone())[K.BEV_FEATURES]
    second = halves(td[:, 2:].clone())[K.BEV_FEATURES]  # is_init False: continues the streams
    torch.testing.assert_close(torch.cat([first, second], 1), whole, rtol=1e-5, atol=1e-5)
    # the previous BEV is aligned, so history matters and the step differs from a fresh start
    fresh = _model()(td[:, 2:].clone())[K.BEV_FEATURES]
    assert not torch.allclose(fresh, second)


def test_previous_bev_is_detached_and_warped():
    model = _model().train()
    td = _stream((2, 2))
    out = model(td)
    assert not model.memory.bev.requires_grad
    assert not out[K.BEV_PREV_FEATURES].requires_grad
    # frame 1's prev is frame 0's BEV warped by the 2 m / 0.05 rad step
    motion = relative_motion(
        "pose", prev_ego2world=td[K.OBS_EGO2WORLD][:, 0], ego2world=td[K.OBS_EGO2WORLD][:, 1]
    )
    want = warp_bev(out[K.BEV_FEATURES][:, 0].detach(), motion, model.memory.grid)
    torch.testing.assert_close(out[K.BEV_PREV_FEATURES][:, 1], want)
    out[K.BEV_FEATURES][:, 1].square().mean().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name


def test_recurrent_mode_matches_streaming_within_history_and_truncates_beyond():
    td = _stream((2, 4))
    streaming = _model()(td.clone())[K.BEV_FEATURES]
    full = _model(mode="recurrent", history=4)(td.clone())[K.BEV_FEATURES]
    torch.testing.assert_close(full, streaming, rtol=1e-4, atol=1e-4)
    short = _model(mode="recurrent", history=1)(td.clone())[K.BEV_FEATURES]
    torch.testing.assert_close(short[:, :2], streaming[:, :2], rtol=1e-4, atol=1e-4)
    assert not torch.allclose(short[:, 3], streaming[:, 3], atol=1e-4)


def test_dynamics_ego_motion_mode():
    td = _stream((1, 2))
    td[K.OBS_EGO_SPEED] = torch.full((1, 2, 1), 10.0)
    td[K.OBS_EGO_YAW_RATE] = torch.zeros(1, 2, 1)
    model = _model(ego_motion="dynamics", dt=0.2)
    out = model(td.exclude(K.OBS_EGO2WORLD))
    want = warp_bev(
        out[K.BEV_FEATURES][:, 0], se2_matrix(torch.tensor([[2.0, 0.0, 0.0]])), model.memory.grid
    )
    torch.testing.assert_close(out[K.BEV_PREV_FEATURES][:, 1], want)


def test_closed_loop_unbatched_batch_change_and_train_switch():
    model = _model()
    frame = _stream((1,))
    frame[K.IS_INIT] = torch.zeros(1, 1, dtype=torch.bool)
    one = model(frame[0].clone())
    assert one.batch_size == () and one[K.BEV_FEATURES].shape == (32, 8, 8)
    assert not bool(one[K.BEV_PREV_VALID])  # empty memory = no history
    assert bool(model(frame[0].clone())[K.BEV_PREV_VALID])
    two = _stream((2,))
    two[K.IS_INIT] = torch.zeros(2, 1, dtype=torch.bool)
    assert not model(two)[K.BEV_PREV_VALID].any()  # batch size changed: cleared
    model.train()
    assert model.memory.bev is None


def test_errors():
    model = _model()
    td = _stream((2,))
    with pytest.raises(ContractError, match=r"is_init: missing"):
        model(td.exclude(K.IS_INIT))
    with pytest.raises(ContractError, match=r"obs\.images: missing"):
        model(td.exclude(K.OBS_IMAGES))
    snippet = _stream((2, 3))
    with pytest.raises(ContractError, match=r"obs\.images: shape \[2, 3, 6, 3, 16, 64\]"):
        model(snippet.set(K.OBS_IMAGES, snippet[K.OBS_IMAGES][..., :16, :]))
    with pytest.raises(ContractError, match=r"obs\.intrinsics: missing"):
        model(_stream((2, 3)).exclude(K.OBS_INTRINSICS))
    assert model.image_encoder.validate_inputs and model.bev_encoder.validate_inputs  # restored
    with pytest.raises(ValueError, match=r"batch_size must be \[\], \[B\] or \[B, T\]"):
        model(random_tensordict(SPEC, (1, 1, 1)))
    with pytest.raises(ValueError, match="MemoryConfig.mode must be one of"):
        MemoryConfig(mode="bptt")
    with pytest.raises(ValueError, match="ego_motion must be one of"):
        MemoryConfig(ego_motion="gps")
    mem = BEVMemory(MemoryConfig(), BEVGrid(2, 2, (-1.0, 1.0), (-1.0, 1.0)), 4)
    with pytest.raises(ContractError, match=r"obs\.ego2world: missing"):
        mem.read(td.exclude(K.OBS_EGO2WORLD))


def test_without_image_features():
    model = _model(keep_image_features=False)
    assert K.IMAGE_FEATURES not in model.out_keys
    out = model(_stream((1, 2)))
    assert K.IMAGE_FEATURES not in out.keys(True)
    assert out[K.BEV_FEATURES].shape == (1, 2, 32, 8, 8)


def test_chains_in_a_tensordict_sequential():
    from tensordict.nn import TensorDictSequential

    from bevad.modules.tokenizer import SceneTokenizer, SceneTokenizerConfig, SceneTokenizerModule

    tok = SceneTokenizerModule(
        SceneTokenizer(SceneTokenizerConfig.tiny(in_dim=32, bev_height=8, bev_width=8, d_model=16))
    )
    seq = TensorDictSequential(_model(), tok).eval()
    out = seq(_stream((2, 3)))
    assert out[K.SCENE_TOKENS].shape == (2, 3, 4, 16)
    assert seq(_stream((2,)))[K.SCENE_MASK].shape == (2, 4)
    assert K.BEV_FEATURES in seq.out_keys and K.OBS_IMAGES in seq.in_keys
    perception_only = seq.select_subsequence(out_keys=[K.BEV_FEATURES])
    assert len(perception_only.module) == 1


def test_configs_load_with_dotted_overrides_and_paper_builds():
    from bevad.config import ConfigError, load_config

    cfg = load_config(
        PerceptionConfig,
        base={"backbone": {"kwargs": {"width": 8, "blocks": [1, 1, 1]}}},
        overrides=["memory.mode=recurrent", "bev.x_range=[-20,20]", "backbone.lora.enabled=true"],
    )
    assert cfg.memory.mode == "recurrent" and tuple(cfg.bev.x_range) == (-20.0, 20.0)
    assert cfg.backbone.lora.enabled and cfg.backbone.kwargs["width"] == 8
    with pytest.raises(ConfigError, match="MemoryConfig.mode must be one of"):
        load_config(PerceptionConfig, overrides=["memory.mode=bptt"])
    assert MemoryConfig.uniad().mode == "recurrent" and MemoryConfig.uniad().history == 4
    assert MemoryConfig.paper() == MemoryConfig.tiny() == MemoryConfig()
    with pytest.raises(ValueError, match="PerceptionConfig.num_cameras must be a positive int"):
        PerceptionConfig(num_cameras=0)
    paper = StreamingBEV.from_config(PerceptionConfig.paper())
    n = sum(p.numel() for p in paper.parameters())
    assert 7_000_000 < n < 9_000_000  # 7.79 M: ResNet-18-like trunk + 100 x 100 x 256 encoder
    assert paper.bev_encoder.encoder.queries.weight.shape == (100 * 100, 256)


def test_forward_window_is_the_last_frame_of_a_recurrent_snippet():
    td = _stream((2, 5))
    snippet = _model(mode="recurrent", history=4)(td.clone())[K.BEV_FEATURES][:, -1]
    model = _model(mode="recurrent", history=4)
    last = model.forward_window(td.clone())
    assert last.batch_size == (2,)
    torch.testing.assert_close(last[K.BEV_FEATURES], snippet, rtol=1e-4, atol=1e-4)
    assert model.memory.bev is None  # the persistent memory is untouched
    with pytest.raises(ValueError, match="forward_window expects batch_size"):
        model.forward_window(td[:, 0])


@pytest.mark.parametrize("ego_motion", ["pose", "dynamics"])
def test_alignment_follows_the_augmented_bev_frame(ego_motion):
    from bevad.geometry import invert_se3

    td = _stream((1, 2))
    td[K.OBS_EGO_SPEED] = torch.full((1, 2, 1), 10.0)  # 2 m per 0.2 s step, as the poses
    td[K.OBS_EGO_YAW_RATE] = torch.full((1, 2, 1), 0.25)  # 0.05 rad per step, as the poses
    td[K.OBS_EGO2WORLD] = se2_to_se3(torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])).unsqueeze(0)
    aug = se2_to_se3(torch.tensor([[0.0, 0.5, 0.3], [0.0, -0.5, -0.2]])).unsqueeze(0)
    td[K.AUG_BEV_FROM_EGO] = aug
    model = _model(ego_motion=ego_motion)
    out = model(td)
    # expected: previous BEV frame <- current BEV frame = A0 @ inv(E0) @ E1 @ inv(A1)
    ego_rel = (
        invert_se3(td[K.OBS_EGO2WORLD][:, 0]) @ td[K.OBS_EGO2WORLD][:, 1]
        if ego_motion == "pose"
        else se2_to_se3(torch.tensor([[2.0 * math.cos(0.025), 2.0 * math.sin(0.025), 0.05]]))
    )
    rel = aug[:, 0] @ ego_rel @ invert_se3(aug[:, 1])
    yaw = torch.atan2(rel[:, 1, 0], rel[:, 0, 0])
    motion = se2_matrix(torch.stack([rel[:, 0, 3], rel[:, 1, 3], yaw], -1))
    want = warp_bev(out[K.BEV_FEATURES][:, 0], motion, model.memory.grid)
    torch.testing.assert_close(out[K.BEV_PREV_FEATURES][:, 1], want, rtol=1e-4, atol=1e-5)
