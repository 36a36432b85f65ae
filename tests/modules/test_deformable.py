import pytest
import torch

from bevad.modules.deformable import DeformableAttention, add_offsets, deformable_sample


def _bilinear(img, u, v):
    """Independent bilinear read of img [H, W] at normalised (u, v), zeros outside."""
    h, w = img.shape
    x, y = u * w - 0.5, v * h - 0.5
    x0, y0 = int(torch.floor(torch.tensor(x))), int(torch.floor(torch.tensor(y)))
    out = 0.0
    for dx in (0, 1):
        for dy in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            wt = (1 - abs(x - xi)) * (1 - abs(y - yi))
            if 0 <= xi < w and 0 <= yi < h:
                out += wt * float(img[yi, xi])
    return out


def test_sample_hand_computed():
    img = torch.tensor([[0.0, 1.0], [2.0, 3.0]])
    value = [img.view(1, 1, 1, 2, 2)]
    locs = torch.tensor([[0.25, 0.25], [0.75, 0.25], [0.5, 0.5], [0.25, 0.75], [1.5, 0.5]])
    out = deformable_sample(value, locs.view(1, 5, 1, 1, 1, 2), torch.ones(1, 5, 1, 1, 1))
    # pixel centres, the map centre (mean of four) and a point off the map (zero)
    torch.testing.assert_close(out[0, :, 0], torch.tensor([0.0, 1.0, 1.5, 2.0, 0.0]))


def test_sample_matches_independent_bilinear_and_weights():
    g = torch.Generator().manual_seed(0)
    img = torch.randn(2, 5, 7, generator=g)  # M=2 heads, D_h=1
    value = [img.view(1, 2, 1, 5, 7)]
    locs = torch.rand(1, 3, 2, 1, 4, 2, generator=g) * 1.2 - 0.1
    weights = torch.rand(1, 3, 2, 1, 4, generator=g)
    out = deformable_sample(value, locs, weights)
    assert out.shape == (1, 3, 2)
    for q in range(3):
        for m in range(2):
            want = sum(
                float(weights[0, q, m, 0, p]) * _bilinear(img[m], *locs[0, q, m, 0, p].tolist())
                for p in range(4)
            )
            assert float(out[0, q, m]) == pytest.approx(want, abs=1e-5)


def test_level_count_mismatch():
    with pytest.raises(ValueError, match="2 value levels"):
        deformable_sample(
            [torch.zeros(1, 1, 1, 2, 2)] * 2,
            torch.zeros(1, 1, 1, 1, 1, 2),
            torch.ones(1, 1, 1, 1, 1),
        )


def test_add_offsets_groups_points_per_reference():
    ref = torch.tensor([[0.1, 0.1], [0.9, 0.9]]).view(1, 1, 1, 2, 2)
    offsets = torch.zeros(1, 1, 1, 1, 4, 2)
    loc = add_offsets(ref, offsets)[0, 0, 0, 0]
    # point p belongs to reference p % R
    torch.testing.assert_close(loc, torch.tensor([[0.1, 0.1], [0.9, 0.9], [0.1, 0.1], [0.9, 0.9]]))
    with pytest.raises(ValueError, match="must divide"):
        add_offsets(torch.zeros(1, 1, 1, 3, 2), torch.zeros(1, 1, 1, 1, 4, 2))


def test_module_shapes_masks_and_gradients():
    torch.manual_seed(0)
    attn = DeformableAttention(16, num_heads=4, num_levels=2, num_points=4)
    q = torch.randn(2, 7, 16)
    ref = torch.rand(2, 7, 2, 2)
    value = [torch.randn(2, 16, 6, 8, requires_grad=True), torch.randn(2, 16, 3, 4)]
    out = attn(q, ref, value)
    assert out.shape == (2, 7, 16)
    # the weights are a softmax over all L * P points of a head
    _, w = attn.offsets_and_weights(q, [(6, 8), (3, 4)])
    torch.testing.assert_close(w.sum((-1, -2)), torch.ones(2, 7, 4))
    out.square().sum().backward()
    for name, p in attn.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    # masking every reference point leaves only the output bias
    masked = attn(q, ref, value, point_mask=torch.zeros(2, 7, 2, dtype=torch.bool))
    torch.testing.assert_close(masked, attn.output_proj.bias.expand(2, 7, 16))


def test_per_level_softmax_averages_levels():
    attn = DeformableAttention(8, num_heads=2, num_levels=2, num_points=3, softmax="per_level")
    _, w = attn.offsets_and_weights(torch.randn(1, 4, 8), [(4, 4), (4, 4)])
    torch.testing.assert_close(w.sum(-1), torch.full((1, 4, 2, 2), 0.5))
    with pytest.raises(ValueError, match="softmax must be"):
        DeformableAttention(8, num_heads=2, softmax="bogus")
    with pytest.raises(ValueError, match="divisible by num_heads"):
        DeformableAttention(10, num_heads=4)
