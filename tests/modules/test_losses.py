"""BevADLoss: named terms, weights, masking, errors, and the hand-computed smooth-L1."""

import pytest
import torch
from tensordict import TensorDict

from bevad.modules.configuration_bevad import DetectionConfig, LossConfig
from bevad.modules.losses import BevADLoss, masked_smooth_l1
from bevad.modules.representations import DisentangledRepresentation, EntangledRepresentation
from tensordict_specs import ContractError
from tensordict_specs import keys as K


def test_masked_smooth_l1_by_hand():
    pred = torch.tensor([[[0.5, 0.0], [3.0, 0.0], [9.0, 9.0]]])
    valid = torch.tensor([[True, True, False]])
    # 0.5 * 0.5^2 = 0.125 and 3 - 0.5 = 2.5; mean over 2 valid points
    assert masked_smooth_l1(pred, torch.zeros_like(pred), valid).item() == pytest.approx(1.3125)
    assert masked_smooth_l1(pred, pred, torch.zeros(1, 3, dtype=torch.bool)).item() == 0.0


def _plan_td(batch=(2, 3)):
    rep = DisentangledRepresentation()
    path = torch.stack([torch.arange(1.0, 31.0), torch.zeros(30)], -1).expand(*batch, 30, 2)
    dist = torch.linspace(1, 15, 15).expand(*batch, 15)
    td = TensorDict({K.TARGET_PATH: path, K.TARGET_DISTANCE: dist}, list(batch))
    x0 = rep.encode({K.TARGET_PATH: path, K.TARGET_DISTANCE: dist})
    td[K.PLAN_NORMALIZED + ("path",)] = x0["path"].clone()
    td[K.PLAN_NORMALIZED + ("distance",)] = x0["distance"] + 0.5
    return rep, td


def test_weights_names_and_validity_masks():
    rep, td = _plan_td()
    out = BevADLoss(rep, LossConfig(plan_weight=100.0))(td)
    assert out["loss_path"].item() == pytest.approx(0.0, abs=1e-6)
    assert out["loss_speed"].item() == pytest.approx(100 * 0.5 * 0.25, rel=1e-5)
    # an invalid step does not count
    td[K.PLAN_NORMALIZED + ("path",)][..., -1, :] += 10.0
    td[K.TARGET_PATH_VALID] = torch.ones(2, 3, 30, dtype=torch.bool)
    td[K.TARGET_PATH_VALID][..., -1] = False
    assert BevADLoss(rep)(td)["loss_path"].item() == pytest.approx(0.0, abs=1e-6)
    # the aux path term is metric and weighted by aux_path_weight
    td[K.PLAN_AUX_PATH] = td[K.TARGET_PATH] + 0.5
    out = BevADLoss(rep, LossConfig(aux_path_weight=2.0))(td)
    assert out["loss_path_aux"].item() == pytest.approx(2.0 * 2 * 0.125, rel=1e-5)
    assert BevADLoss.total(out).item() == pytest.approx(sum(v.item() for v in out.values()))


def test_entangled_uses_loss_traj():
    rep = EntangledRepresentation()
    traj = torch.zeros(2, 15, 3)
    td = TensorDict(
        {K.TARGET_TRAJECTORY: traj, K.PLAN_NORMALIZED + ("trajectory",): torch.zeros(2, 15, 4)}, [2]
    )
    out = BevADLoss(rep)(td)
    assert list(out.keys()) == ["loss_traj"]
    # target (x/25 - 1, 0, sin 0, cos 0) = (-1, 0, 0, 1): two unit errors of 0.5 each
    assert out["loss_traj"].item() == pytest.approx(100.0)


def test_entangled_aux_path_is_supervised_by_the_trajectory_positions():
    # The deformable layer decodes the trajectory queries' points: their target is the GT
    # trajectory's (x, y), not the 30-point 1 m path (which a disentangled batch also carries).
    rep = EntangledRepresentation()
    traj = torch.zeros(2, 15, 3)
    traj[..., 0] = torch.arange(1.0, 16.0)
    td = TensorDict(
        {K.TARGET_TRAJECTORY: traj, K.TARGET_PATH: torch.zeros(2, 30, 2),
         K.PLAN_NORMALIZED + ("trajectory",): torch.zeros(2, 15, 4),
         K.PLAN_AUX_PATH: traj[..., :2] + torch.tensor([0.5, 2.0])}, [2],
    )  # fmt: skip
    valid = torch.ones(2, 15, dtype=torch.bool)
    valid[:, 10:] = False
    td[K.TARGET_TRAJECTORY_VALID] = valid
    out = BevADLoss(rep, LossConfig(aux_path_weight=1.0))(td)
    # per point 0.5 * 0.5^2 + (2 - 0.5) = 1.625; the masked steps do not count
    assert out["loss_path_aux"].item() == pytest.approx(1.625)
    td[K.PLAN_AUX_PATH] = torch.zeros(2, 30, 2)
    with pytest.raises(ContractError, match=r"plan.aux_path: \(2, 30, 2\) against its target"):
        BevADLoss(rep)(td)


def test_detection_terms_and_missing_keys():
    rep, td = _plan_td((2,))
    with pytest.raises(
        ContractError, match=r"(?s)BevADLoss.*det.layer_logits: missing.*target.boxes: missing"
    ):
        BevADLoss(rep, detection=DetectionConfig())(td)
    td[K.DET_LAYER_LOGITS] = torch.zeros(2, 2, 4, 7)
    td[K.DET_LAYER_CODES] = torch.zeros(2, 2, 4, 10)
    td[K.TARGET_BOXES] = torch.ones(2, 3, 7)
    td[K.TARGET_LABELS] = torch.zeros(2, 3, dtype=torch.long)
    td[K.TARGET_BOX_MASK] = torch.tensor([[True, False, False], [True, True, False]])
    out = BevADLoss(rep, LossConfig(det_weight=0.5), DetectionConfig())(td)
    for name in ("loss_det_cls", "loss_det_box", "loss_det_cls_aux", "loss_det_box_aux"):
        assert out[name].item() > 0
    full = BevADLoss(rep, LossConfig(det_weight=1.0), DetectionConfig())(td)
    assert out["loss_det_cls"].item() == pytest.approx(0.5 * full["loss_det_cls"].item())
