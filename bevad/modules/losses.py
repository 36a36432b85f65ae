"""The BevAD training loss: named planning and detection terms in one tensordict.

Planning (reference "Losses"): smooth-L1 (beta = 1) on the *normalised* plan groups, summed over
coordinates and averaged over valid points, times ``plan_weight`` (paper lambda_plan = 100):
``loss_path`` and ``loss_speed`` (disentangled; ``loss_speed`` is the distance profile, the
reference's "traj" term) or ``loss_traj`` (entangled / NAVSIM). For a diffusion planner the
prediction is the x0 estimate from a noised target, so this is the paper's eq. (diffusion-loss).
The deformable layer's intermediate metric path adds ``loss_path_aux`` (weight 1, unnormalised).
Detection: ``loss_det_cls``, ``loss_det_box`` and their ``_aux`` terms for earlier layers, times
``det_weight`` (lambda_det = 1). With the (non-paper) map head, ``loss_map``
(:func:`bevad.modules.map_head.map_loss`).

Every term is already weighted; :meth:`BevADLoss.total` sums the ``loss_*`` entries.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from bevad.modules.configuration_bevad import DetectionConfig, LossConfig, MapConfig
from bevad.modules.detection import detection_losses
from bevad.modules.loss_reduction import mean_denominator
from bevad.modules.map_head import map_loss
from bevad.modules.representations import PlanRepresentation
from tensordict_specs import keys as K
from tensordict_specs.accepted_keys import AcceptedKeysMixin
from tensordict_specs.validate import ContractError

__all__ = ["GROUP_LOSS_NAMES", "BevADLoss", "LossKeys", "masked_smooth_l1"]

#: loss name of each plan group
GROUP_LOSS_NAMES = {
    "path": "loss_path",
    "distance": "loss_speed",
    "trajectory": "loss_traj",
    "navsim_trajectory": "loss_traj",
}


def masked_smooth_l1(
    pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None
) -> torch.Tensor:
    """Smooth-L1 (beta 1) summed over the last dim and averaged over valid points.

    Args:
        pred: ``[B, N, c]``.
        target: ``[B, N, c]``.
        valid: bool ``[B, N]`` or None (all valid).

    Returns:
        A scalar (0 when no point is valid).

    Examples:
        >>> masked_smooth_l1(torch.tensor([[[0.5], [3.0]]]), torch.zeros(1, 2, 1)).item()
        1.3125
    """
    per_point = F.smooth_l1_loss(pred, target, reduction="none", beta=1.0).sum(-1)
    if valid is None:
        return per_point.mean()
    valid = valid.to(per_point.dtype)
    return (per_point * valid).sum() / mean_denominator(valid.sum()).to(per_point)


@dataclass
class LossKeys:
    """Keys :class:`BevADLoss` reads (rename with ``set_keys``).

    The plan groups (``path`` ... ``navsim_trajectory``, under ``plan.normalized``) are read for
    the representation's groups only; its targets are the representation's ``target_keys``.
    """

    path: str | tuple = K.PLAN_NORMALIZED_PATH
    distance: str | tuple = K.PLAN_NORMALIZED_DISTANCE
    trajectory: str | tuple = K.PLAN_NORMALIZED_TRAJECTORY
    navsim_trajectory: str | tuple = K.PLAN_NORMALIZED_NAVSIM_TRAJECTORY
    aux_path: str | tuple = K.PLAN_AUX_PATH
    det_layer_logits: str | tuple = K.DET_LAYER_LOGITS
    det_layer_codes: str | tuple = K.DET_LAYER_CODES
    boxes: str | tuple = K.TARGET_BOXES
    labels: str | tuple = K.TARGET_LABELS
    box_mask: str | tuple = K.TARGET_BOX_MASK
    box_velocity: str | tuple = K.TARGET_BOX_VELOCITY
    map_logits: str | tuple = K.MAP_LOGITS
    map_target: str | tuple = K.TARGET_MAP


class BevADLoss(AcceptedKeysMixin, TensorDictModuleBase):
    """Reads the planner's ``plan.normalized`` groups (and ``det.*``) plus targets; returns terms.

    Keys: :class:`LossKeys`, renamed with ``set_keys`` (:mod:`tensordict_specs.accepted_keys`).

    Args:
        representation: the planner's representation (group names and target encoding).
        loss: task weights.
        detection: the detection config, or None when the policy has no detection head.
        map: the map head's config, or None when the policy has none.

    Examples:
        >>> from bevad.modules.representations import DisentangledRepresentation
        >>> rep = DisentangledRepresentation()
        >>> td = TensorDict({K.TARGET_PATH: torch.zeros(2, 30, 2), K.TARGET_DISTANCE: torch.zeros(2, 15),
        ...                  ("plan", "normalized", "path"): torch.zeros(2, 30, 2),
        ...                  ("plan", "normalized", "distance"): torch.zeros(2, 15, 1)}, [2])
        >>> out = BevADLoss(rep, LossConfig())(td)
        >>> sorted(out.keys()), round(out["loss_path"].item(), 1)
        (['loss_path', 'loss_speed'], 50.0)
    """

    _AcceptedKeys = LossKeys

    def __init__(
        self,
        representation: PlanRepresentation,
        loss: LossConfig | None = None,
        detection: DetectionConfig | None = None,
        map: MapConfig | None = None,
    ):
        super().__init__()
        self.representation = representation
        self.loss_config = loss or LossConfig()
        self.detection_config = detection
        self.map_config = map
        self._init_keys()

    def _refresh_keys(self) -> None:
        rep, k = self.representation, self.tensor_keys
        self.in_keys = [getattr(k, g) for g in rep.groups] + [
            key for pair in rep.target_keys.values() for key in pair if key is not None
        ]
        self.out_keys = sorted({GROUP_LOSS_NAMES[g] for g in rep.groups})
        if self.detection_config is not None:
            self.in_keys += [k.det_layer_logits, k.det_layer_codes, k.boxes, k.labels, k.box_mask]
            self.out_keys += [
                "loss_det_cls",
                "loss_det_box",
                "loss_det_cls_aux",
                "loss_det_box_aux",
            ]
        if self.map_config is not None:
            self.in_keys += [k.map_logits, k.map_target]
            self.out_keys += ["loss_map"]

    @staticmethod
    def total(losses: TensorDictBase) -> torch.Tensor:
        """Sum of every ``loss_*`` entry (the terms are already weighted)."""
        return sum(v for k, v in losses.items() if str(k).startswith("loss_"))

    def forward(self, td: TensorDictBase) -> TensorDict:
        """Loss terms for ``td`` (any leading batch dims).

        Raises:
            ContractError: naming every missing prediction or target key.
        """
        rep, w, k = self.representation, self.loss_config, self.tensor_keys
        required = list(self.in_keys)
        missing = [
            f"{K.key_name(key)}: missing" + _HINTS.get(key, "")
            for key in required
            if td.get(key, None) is None and key not in _OPTIONAL
        ]
        if missing:
            raise ContractError(missing, "BevADLoss")
        flat = td.reshape(-1) if td.batch_dims else td.unsqueeze(0)
        targets = {
            key: flat.get(key)
            for pair in rep.target_keys.values()
            for key in pair
            if key in flat.keys(True)
        }
        x0 = rep.encode(targets)
        valid = rep.valid(targets)
        out = {}
        for g in rep.groups:
            term = w.plan_weight * masked_smooth_l1(flat.get(getattr(k, g)), x0[g], valid[g])
            name = GROUP_LOSS_NAMES[g]
            out[name] = out.get(name, 0.0) + term
        # The deformable layer's intermediate metric path decodes the first group's queries, so
        # it is supervised by that group's target positions: the 1 m path for path + speed, the
        # trajectory's (x, y) for a trajectory representation.
        aux = flat.get(k.aux_path, None)
        key, mask = rep.target_keys[rep.path_group]
        if aux is not None and key in targets:
            target = targets[key][..., :2]
            if aux.shape != target.shape:
                raise ContractError(
                    [f"{K.key_name(k.aux_path)}: {tuple(aux.shape)} against its target "
                     f"{tuple(target.shape)}"], "BevADLoss",
                )  # fmt: skip
            out["loss_path_aux"] = w.aux_path_weight * masked_smooth_l1(
                aux, target, targets.get(mask)
            )
        if self.detection_config is not None:
            det = detection_losses(
                flat.get(k.det_layer_logits),
                flat.get(k.det_layer_codes),
                flat.get(k.boxes),
                flat.get(k.labels),
                flat.get(k.box_mask),
                self.detection_config,
                flat.get(k.box_velocity, None),
            )
            out.update({name: w.det_weight * v for name, v in det.items()})
        if self.map_config is not None:
            out["loss_map"] = map_loss(
                flat.get(k.map_logits), flat.get(k.map_target), self.map_config
            )
        return TensorDict(out, batch_size=[])


_HINTS = {
    K.TARGET_MAP: " (the map head's targets: add bevad.data.map_targets.MapTargets to the sample "
    "path, as the training recipe does when policy.map.enabled)"
}
_OPTIONAL = {K.TARGET_PATH_VALID, K.TARGET_TRAJECTORY_VALID, K.TARGET_NAVSIM_TRAJECTORY_VALID}
