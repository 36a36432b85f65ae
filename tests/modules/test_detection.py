"""Detection head: shapes on fixtures, box codes, Hungarian matching, focal / L1 losses by hand."""

import math

import pytest
import torch

from bevad.modules.configuration_bevad import DetectionConfig
from bevad.modules.detection import (
    DetectionHead,
    DetectionModule,
    boxes_to_codes,
    codes_to_boxes,
    detection_losses,
    focal_cost,
    hungarian_match,
    sigmoid_focal_loss,
)
from tensordict_specs import ContractConfig, ContractError, model_output_spec, random_tensordict
from tensordict_specs import keys as K

CFG = DetectionConfig(num_queries=10, num_layers=2, d_model=16, num_heads=2, ffn_dim=32)


def _module():
    torch.manual_seed(0)
    return DetectionModule(DetectionHead(CFG, bev_range=40.0), bev_channels=16)


@pytest.mark.parametrize("batch", [(2,), (2, 3)])
def test_output_keys_and_shapes(batch):
    spec = model_output_spec(ContractConfig(bev_channels=16, bev_height=8, bev_width=8))
    td = random_tensordict(spec, batch)
    out = _module()(td)
    assert out[K.DET_LOGITS].shape == (*batch, 10, 7)
    assert out[K.DET_BOXES].shape == (*batch, 10, 7)
    assert out[K.DET_BOX_VELOCITY].shape == (*batch, 10, 2)
    assert out[K.DET_LAYER_LOGITS].shape == (*batch, 2, 10, 7)
    assert out[K.DET_LAYER_CODES].shape == (*batch, 2, 10, 10)
    # focal prior: every class starts near p = 0.01
    assert out[K.DET_LOGITS].sigmoid().mean().item() == pytest.approx(0.01, abs=0.01)
    # boxes decode to the BEV area
    assert out[K.DET_BOXES][..., :2].abs().max().item() <= 40.0


def test_missing_or_bad_bev_is_a_contract_error():
    module = _module()
    with pytest.raises(ContractError, match="DetectionModule: .*\n  - bev.features: missing"):
        module(random_tensordict(model_output_spec(ContractConfig()), (1,)).exclude(K.BEV_FEATURES))
    from tensordict import TensorDict

    td = TensorDict({K.BEV_FEATURES: torch.zeros(1, 8, 4, 4)}, [1])
    with pytest.raises(
        ContractError, match=r"bev.features: shape \[1, 8, 4, 4\], expected \[..., 16, H, W\]"
    ):
        module(td)


def test_box_code_round_trip_and_layout():
    boxes = torch.tensor(
        [[10.0, -2.0, 0.5, 4.5, 1.9, 1.6, 0.3], [-5.0, 7.0, 1.0, 0.6, 0.6, 1.8, -2.9]]
    )
    vel = torch.tensor([[3.0, 0.0], [0.0, 0.0]])
    codes = boxes_to_codes(boxes, vel)
    # reference 10-d code: cx, cy, log w, log l, cz, log h, sin, cos, vx, vy
    assert codes[0].tolist() == pytest.approx(
        [
            10.0,
            -2.0,
            math.log(1.9),
            math.log(4.5),
            0.5,
            math.log(1.6),
            math.sin(0.3),
            math.cos(0.3),
            3.0,
            0.0,
        ],
        abs=1e-6,
    )
    assert torch.allclose(codes_to_boxes(codes), boxes, atol=1e-5)


def test_hungarian_on_a_hand_made_cost_matrix():
    cost = torch.tensor([[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0]])
    rows, cols = hungarian_match(cost)
    assert rows.tolist() == [0, 1, 2] and cols.tolist() == [1, 0, 2]  # total 5; greedy gives 6
    assert cost[rows, cols].sum().item() == 5.0
    # more queries than targets: each target gets the query of least cost
    rows, cols = hungarian_match(torch.tensor([[5.0, 9.0], [1.0, 8.0], [7.0, 0.5]]))
    assert sorted(zip(rows.tolist(), cols.tolist(), strict=True)) == [(1, 0), (2, 1)]


def test_focal_cost_and_loss_by_hand():
    logits = torch.tensor([[0.0, 2.0]])
    p0, p1 = 0.5, 1 / (1 + math.exp(-2.0))
    cost = focal_cost(logits, torch.tensor([1]), alpha=0.25, gamma=2.0)
    pos = 0.25 * (1 - p1) ** 2 * -math.log(p1)
    neg = 0.75 * p1**2 * -math.log(1 - p1)
    assert cost.item() == pytest.approx(pos - neg, rel=1e-5)
    loss = sigmoid_focal_loss(logits, torch.tensor([[1.0, 0.0]]), 0.25, 2.0)
    expected = 0.25 * (1 - p0) ** 2 * -math.log(p0) + 0.75 * p1**2 * -math.log(1 - p1)
    assert loss.item() == pytest.approx(expected, rel=1e-5)


def test_losses_match_the_right_query_and_are_zero_box_for_a_perfect_prediction():
    boxes = torch.tensor([[[10.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.2], [0, 0, 0, 1, 1, 1, 0]]])
    labels = torch.tensor([[2, 0]])
    mask = torch.tensor([[True, False]])
    codes = torch.randn(1, 1, 4, 10)
    codes[0, 0, 3] = boxes_to_codes(boxes[0, :1])[0]  # query 3 is exact
    logits = torch.full((1, 1, 4, 7), -5.0)
    logits[0, 0, 3, 2] = 5.0
    out = detection_losses(logits, codes, boxes, labels, mask, DetectionConfig())
    assert out["loss_det_box"].item() == pytest.approx(0.0, abs=1e-6)
    assert out["loss_det_cls"].item() < 0.01
    assert out["loss_det_cls_aux"].item() == 0.0  # one layer: no aux terms
    # a wrong class for the matched query costs more
    logits[0, 0, 3] = -5.0
    logits[0, 0, 3, 1] = 5.0
    assert (
        detection_losses(logits, codes, boxes, labels, mask, DetectionConfig())["loss_det_cls"]
        > 1.0
    )


def test_detection_losses_backprop_and_empty_targets():
    head = DetectionHead(CFG, bev_range=40.0)
    logits, codes = head(torch.randn(2, 16, 8, 8))
    boxes = torch.zeros(2, 3, 7)
    boxes[..., 3:6] = 1.0
    mask = torch.tensor([[True, True, False], [False, False, False]])
    out = detection_losses(logits, codes, boxes, torch.zeros(2, 3).long(), mask, CFG)
    total = sum(out.values())
    total.backward()
    assert head.query_embed.weight.grad.abs().sum() > 0
    assert out["loss_det_box_aux"].item() > 0
