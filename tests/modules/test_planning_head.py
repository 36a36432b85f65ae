"""DiT-style planning head: identity at init, masking, conditioning, BEV attention, gradients."""

import pytest
import torch
import torch.nn.functional as F

from bevad.modules.planning_head import (
    ConditionEmbedder,
    PlanningBlock,
    PlanningHead,
    ego_to_bev_reference,
    modulate,
    sinusoidal_embedding,
)


def _inputs(b=2, nq=6, ntok=10, d=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(b, nq, d, generator=g),
        torch.randn(b, d, generator=g),
        torch.randn(b, ntok, d, generator=g),
        torch.rand(b, ntok, generator=g) < 0.3,
        torch.randn(b, ntok, d, generator=g),
    )


def test_modulate_by_hand():
    x = torch.ones(1, 2, 3)
    out = modulate(x, torch.full((1, 3), 0.5), torch.full((1, 3), 1.0))
    assert torch.allclose(out, torch.full((1, 2, 3), 2.5))


def test_fresh_blocks_are_identity():
    head = PlanningHead(
        num_layers=3, d_model=32, num_heads=4, ffn_dim=64, bev_channels=16, bev_attention=True,
        bev_heads=4, bev_points=4,
    ).eval()  # fmt: skip
    x, c, tok, mask, pos = _inputs()
    bev = torch.randn(2, 16, 8, 8)
    for block in head.blocks:
        out, _ = block(x, c, tok, pos, mask, bev, num_path=4)
        assert torch.equal(out, x)
    # the final layer is an unmodulated LayerNorm at init
    out, aux = head(x, c, tok, mask, pos, bev, num_path=4)
    assert torch.allclose(out, F.layer_norm(x, (32,), eps=1e-6), atol=1e-5)
    assert aux.shape == (2, 4, 2)


def test_reference_init_conditions_from_the_first_step():
    """zero_init=False (the reference): fresh blocks already depend on c and on the scene."""
    kw = dict(num_layers=2, d_model=32, num_heads=4, ffn_dim=64)
    torch.manual_seed(0)
    head = PlanningHead(**kw, zero_init=False).eval()
    x, c, tok, mask, pos = _inputs()
    out, _ = head(x, c, tok, mask, pos)
    assert not torch.allclose(out, F.layer_norm(x, (32,), eps=1e-6), atol=1e-3)
    assert not torch.allclose(head(x, c + 1.0, tok, mask, pos)[0], out, atol=1e-3)
    assert not torch.allclose(head(x, c, tok + 1.0, mask, pos)[0], out, atol=1e-3)
    for block in head.blocks:
        assert block.adaLN_modulation[-1].weight.abs().sum() > 0
    # the paper's adaLN-Zero ignores c at init
    zero = PlanningHead(**kw).eval()
    assert torch.equal(zero(x, c, tok, mask, pos)[0], zero(x, c + 1.0, tok, mask, pos)[0])


def test_nonzero_modulation_changes_output_and_mask_is_respected():
    torch.manual_seed(0)
    block = PlanningBlock(32, 4, 64, dropout=0.0).eval()
    torch.nn.init.normal_(block.adaLN_modulation[-1].weight, std=0.1)
    x, c, tok, _, pos = _inputs()
    mask = torch.zeros(2, 10, dtype=torch.bool)
    mask[:, 5:] = True
    out1, _ = block(x, c, tok, pos, mask)
    assert not torch.allclose(out1, x)
    # changing masked tokens must not change the output
    tok2 = tok.clone()
    tok2[:, 5:] = 100.0
    out2, _ = block(x, c, tok2, pos, mask)
    assert torch.allclose(out1, out2, atol=1e-5)


def test_all_masked_sample_gives_finite_output():
    head = PlanningHead(num_layers=1, d_model=32, num_heads=4, ffn_dim=64).eval()
    torch.nn.init.normal_(head.blocks[0].adaLN_modulation[-1].weight, std=0.1)
    x, c, tok, _, pos = _inputs()
    mask = torch.ones(2, 10, dtype=torch.bool)
    out, _ = head(x, c, tok, mask, pos)
    assert torch.isfinite(out).all()


def test_gradients_reach_every_parameter_after_one_step():
    torch.manual_seed(0)
    head = PlanningHead(
        num_layers=2, d_model=32, num_heads=4, ffn_dim=64, dropout=0.0, bev_channels=16,
        bev_attention=True, bev_heads=4, bev_points=4,
    )  # fmt: skip
    opt = torch.optim.SGD(head.parameters(), lr=0.1)
    x, c, tok, mask, pos = _inputs()
    bev = torch.randn(2, 16, 8, 8)
    target = torch.randn(2, 6, 32)
    for _ in range(3):  # zero-init layers pass gradient upstream only after they moved
        opt.zero_grad()
        out, aux = head(x, c, tok, mask, pos, bev, num_path=4)
        loss = (out - target).pow(2).mean() + aux.pow(2).mean()
        loss.backward()
        opt.step()
    no_grad = [n for n, p in head.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert no_grad == []


def test_condition_embedder_ego_dropout_and_time():
    emb = ConditionEmbedder(16, 6, with_time=True)
    cmd = F.one_hot(torch.tensor([1, 1]), 6).bool()
    speed = torch.tensor([[3.0], [8.0]])
    t = torch.tensor([500, 500])
    off = emb(cmd, speed, t, keep_ego=torch.zeros(2))
    assert torch.allclose(off[0], off[1])  # speed dropped: identical conditioning
    on = emb(cmd, speed, t, keep_ego=torch.ones(2))
    assert not torch.allclose(on[0], on[1])
    # timestep resolution 10: 500 and 509 embed the same
    assert torch.allclose(emb(cmd, speed, torch.tensor([509, 509]), keep_ego=torch.zeros(2)), off)
    with pytest.raises(ValueError, match="needs a timestep"):
        emb(cmd, speed, None, keep_ego=torch.ones(2))


def test_sinusoidal_embedding_by_hand():
    e = sinusoidal_embedding(torch.tensor([0.0, 1.0]), 4)
    assert e[0].tolist() == [1.0, 1.0, 0.0, 0.0]
    assert e[1].tolist() == pytest.approx(
        [torch.cos(torch.tensor(1.0)).item(), 0.99995, 0.84147, 0.01], abs=1e-4
    )


def test_ego_to_bev_reference_matches_bev_grid():
    bev_encoder = pytest.importorskip("bevad.modules.bev_encoder")
    grid = bev_encoder.BEVGrid(100, 100, (-40.0, 40.0), (-40.0, 40.0))
    xy = torch.tensor([[12.0, -3.0], [-30.0, 25.0]])
    assert torch.allclose(ego_to_bev_reference(xy, 40.0), grid.ego_to_normalized(xy))


def test_cross_attention_equals_multihead_attention_and_cache_equals_recompute():
    torch.manual_seed(0)
    block = PlanningBlock(32, 4, 64, dropout=0.0).eval()
    x, _, tok, mask, pos = _inputs()
    h = torch.randn(2, 6, 32)
    ours = block._cross_attend(h, *block.cross_kv(tok, pos), ~mask.view(2, 1, 1, -1))
    ref = block.cross_attn(h, tok + pos, tok, key_padding_mask=mask, need_weights=False)[0]
    assert torch.allclose(ours, ref, atol=1e-5)
    head = PlanningHead(
        num_layers=2, d_model=32, num_heads=4, ffn_dim=64, bev_channels=16, bev_attention=True,
        bev_heads=4, bev_points=4,
    ).eval()  # fmt: skip
    for p in head.parameters():
        torch.nn.init.normal_(p, std=0.05)
    c, bev = torch.randn(2, 32), torch.randn(2, 16, 8, 8)
    cache = head.encode_scene(tok, mask, pos, bev)
    a, pa = head(x, c, tok, mask, pos, bev, num_path=4)
    b, pb = head(x, c, cache=cache, num_path=4)
    assert torch.allclose(a, b) and torch.allclose(pa, pb)
