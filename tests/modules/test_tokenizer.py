import math

import pytest
import torch
from tensordict import TensorDict

from bevad.modules.tokenizer import (
    PATCH_PRESETS,
    SceneTokenizer,
    SceneTokenizerConfig,
    SceneTokenizerModule,
    bev_mask,
    patchify_mask,
    sinusoidal_positions_2d,
)
from tensordict_specs import ContractError
from tensordict_specs import keys as K


def test_sides_mask_drops_twenty_percent_each_side():
    cfg = SceneTokenizerConfig(bev_height=10, bev_width=10, pool=1, unshuffle=1, mask_mode="sides")
    mask = bev_mask(cfg)
    assert mask[:, [0, 1, 8, 9]].all() and not mask[:, 2:8].any()
    paper = SceneTokenizerConfig.with_patch(1, mask_mode="sides")
    assert int((~bev_mask(paper)).sum()) == 100 * 60  # the paper's 100 x 60 tokens


def test_reference_crop_in_cells_and_metres():
    cells = bev_mask(SceneTokenizerConfig.paper())
    kept = (~cells).nonzero()
    # 50 cells ahead (rows 0..49), 40 behind (50..89), 30 per side (cols 20..79)
    assert kept[:, 0].min() == 0 and kept[:, 0].max() == 89
    assert kept[:, 1].min() == 20 and kept[:, 1].max() == 79
    assert int((~cells).sum()) == 90 * 60
    metres = bev_mask(SceneTokenizerConfig.paper(unit="m", ahead=40.0, behind=32.0, side=24.0))
    assert torch.equal(cells, metres)
    assert not bev_mask(SceneTokenizerConfig(mask_mode="none")).any()


def test_token_mask_more_than_half_rule():
    m = torch.zeros(4, 4, dtype=torch.bool)
    m[0, :2] = True
    m[1, 0] = True  # top-left patch: 3 of 4 masked
    m[2, 2:] = True  # bottom-right patch: exactly half masked
    assert patchify_mask(m, 2).tolist() == [[True, False], [False, False]]
    # the paper's BevAD-M: 25 x 25 tokens of which 23 x 15 are kept
    cfg = SceneTokenizerConfig.paper()
    tok = SceneTokenizer(cfg).token_mask.view(25, 25)
    assert int((~tok).sum()) == 345
    assert (~tok).nonzero()[:, 0].max() == 22 and (~tok).nonzero()[:, 1].tolist().count(5) == 23


def test_patchify_hand_made_grid():
    bev = torch.arange(16.0).view(1, 1, 4, 4)
    unshuffle = SceneTokenizer(
        SceneTokenizerConfig(in_dim=1, d_model=4, bev_height=4, bev_width=4, pool=1, unshuffle=2)
    )
    # token 0 holds the top-left 2 x 2 patch, channels in row-major order
    assert unshuffle.patchify(bev)[0].tolist() == [
        [0.0, 1.0, 4.0, 5.0],
        [2.0, 3.0, 6.0, 7.0],
        [8.0, 9.0, 12.0, 13.0],
        [10.0, 11.0, 14.0, 15.0],
    ]
    bev8 = torch.arange(64.0).view(1, 1, 8, 8)
    pooled = SceneTokenizer(
        SceneTokenizerConfig(in_dim=1, d_model=4, bev_height=8, bev_width=8, pool=2, unshuffle=2)
    )
    # avg-pool 2 first: cell (0, 0) of the pooled map = mean(0, 1, 8, 9) = 4.5
    assert pooled.patchify(bev8)[0, 0].tolist() == [4.5, 6.5, 20.5, 22.5]


@pytest.mark.parametrize("patch,tokens", [(1, 10000), (2, 2500), (4, 625), (5, 400)])
def test_patch_presets(patch, tokens):
    cfg = SceneTokenizerConfig.with_patch(patch, in_dim=4, d_model=8)
    assert cfg.pool * cfg.unshuffle == patch and cfg.num_tokens == tokens
    tok, mask, pos = SceneTokenizer(cfg)(torch.randn(1, 4, 100, 100))
    assert tok.shape == (1, tokens, 8) and mask.shape == (1, tokens) and pos.shape == (1, tokens, 8)
    assert sorted(PATCH_PRESETS) == [1, 2, 4, 5]


def test_pure_unshuffle_four_and_bad_patch():
    cfg = SceneTokenizerConfig(in_dim=2, d_model=8, pool=1, unshuffle=4)
    assert SceneTokenizer(cfg).proj.in_features == 2 * 16 and cfg.num_tokens == 625
    with pytest.raises(ValueError, match="patch_size must be one of"):
        SceneTokenizerConfig.with_patch(3)
    with pytest.raises(ValueError, match="must be >= 1 and divide the BEV size 100 x 100"):
        SceneTokenizerConfig(pool=3, unshuffle=1)
    with pytest.raises(ValueError, match="mask_mode must be one of"):
        SceneTokenizerConfig(mask_mode="map")


def test_sinusoidal_positions():
    pe = sinusoidal_positions_2d(3, 5, 8)
    # token (r=1, c=2): row half = [sin(1), sin(0.01), cos(1), cos(0.01)], column half with 2
    want = [math.sin(1), math.sin(0.01), math.cos(1), math.cos(0.01)]
    want += [math.sin(2), math.sin(0.02), math.cos(2), math.cos(0.02)]
    torch.testing.assert_close(pe[1 * 5 + 2], torch.tensor(want))
    assert len({tuple(r) for r in pe.tolist()}) == 15  # all distinct
    with pytest.raises(ValueError, match="multiple of 4"):
        sinusoidal_positions_2d(2, 2, 6)


def test_test_time_only_masking():
    tok = SceneTokenizer(SceneTokenizerConfig.tiny(masking="test_only"))
    bev = torch.randn(2, 64, 32, 32)
    tok.train()
    assert not tok(bev)[1].any()
    tok.eval()
    mask = tok(bev)[1]
    assert int((~mask[0]).sum()) == 28 and torch.equal(mask[0], mask[1])
    never = SceneTokenizer(SceneTokenizerConfig.tiny(masking="never")).eval()
    assert not never(bev)[1].any()


def test_low_res_bev_end_to_end_shapes():
    from bevad.modules.memory import PerceptionConfig

    bev = PerceptionConfig.low_res().bev
    assert (bev.bev_height, bev.bev_width, bev.embed_dim) == (25, 25, 256)
    m = SceneTokenizerModule.from_config(SceneTokenizerConfig.low_res())
    out = m(TensorDict({K.BEV_FEATURES: torch.randn(1, 256, 25, 25)}, [1]))
    assert out[K.SCENE_TOKENS].shape == (1, 625, 512) and int((~out[K.SCENE_MASK]).sum()) == 384


def test_low_res_pass_through():
    cfg = SceneTokenizerConfig.low_res(in_dim=8, d_model=16)
    tok = SceneTokenizer(cfg)
    bev = torch.randn(1, 8, 25, 25)
    tokens, mask, pos = tok(bev)
    assert tokens.shape == (1, 625, 16)
    want = tok.proj(bev.flatten(2).transpose(1, 2)) + pos
    torch.testing.assert_close(tokens, want)
    kept = (~mask[0]).view(25, 25).nonzero()
    # 12 cells ahead / 12 behind / 8 per side of the ego at the grid centre (12.5, 12.5)
    assert (kept[:, 0].min(), kept[:, 0].max(), kept[:, 1].min(), kept[:, 1].max()) == (
        1,
        24,
        5,
        20,
    )


@pytest.mark.parametrize("batch", [(2,), (2, 3)])
def test_module_keys_and_shapes(batch):
    m = SceneTokenizerModule(SceneTokenizer(SceneTokenizerConfig.tiny()))
    td = TensorDict({K.BEV_FEATURES: torch.randn(*batch, 64, 32, 32)}, batch)
    out = m(td)
    assert out[K.SCENE_TOKENS].shape == (*batch, 64, 128)
    assert out[K.SCENE_MASK].shape == (*batch, 64) and out[K.SCENE_MASK].dtype == torch.bool
    assert out[K.SCENE_POSITIONS].shape == (*batch, 64, 128)


def test_module_errors_and_gradients():
    m = SceneTokenizerModule(SceneTokenizer(SceneTokenizerConfig.tiny()))
    with pytest.raises(ContractError, match=r"bev\.features: missing"):
        m(TensorDict({}, [2]))
    with pytest.raises(
        ContractError, match=r"bev\.features: shape \[2, 64, 16, 16\], expected \[2, 64, 32, 32\]"
    ):
        m(TensorDict({K.BEV_FEATURES: torch.randn(2, 64, 16, 16)}, [2]))
    bev = torch.randn(2, 64, 32, 32, requires_grad=True)
    out = m(TensorDict({K.BEV_FEATURES: bev}, [2]))
    out[K.SCENE_TOKENS].square().mean().backward()
    assert bev.grad is not None and all(p.grad is not None for p in m.parameters())
