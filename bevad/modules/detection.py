"""Auxiliary 3-D detection head: DETR queries, deformable cross-attention into the BEV,
iterative box refinement, Hungarian matching and the focal + L1 losses (reference
``BevDetectionHead``; paper: "adopted from BEVFormer").

Reads ``bev.features [C, H, W]``; writes ``det.logits [Q, N_cls]``, ``det.boxes [Q, 7]``
(x, y, z, length, width, height, yaw; ego frame), ``det.box_velocity [Q, 2]`` and the per-layer
``det.layer_logits [L, Q, N_cls]`` / ``det.layer_codes [L, Q, 10]`` for the auxiliary losses.

Box code (the reference's 10-d code): ``(cx, cy, log w, log l, cz, log h, sin yaw, cos yaw, vx,
vy)`` with metric ``cx, cy``; the matcher's L1 cost uses the first 8 dims, the L1 loss weights them
1 and the velocity 0.2. ``cx, cy`` come from the refined reference point, a sigmoid-normalised BEV
map coordinate (see :func:`bevad.modules.planning_head.ego_to_bev_reference`).

Notation: B batch (leading dims flattened), Q queries, L decoder layers, M target boxes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from bevad.modules._checks import check_bev_features
from bevad.modules.configuration_bevad import DetectionConfig
from bevad.modules.deformable import DeformableAttention
from bevad.modules.loss_reduction import mean_denominator
from tensordict_specs import keys as K
from tensordict_specs.accepted_keys import AcceptedKeysMixin

__all__ = [
    "CODE_WEIGHTS",
    "DetectionHead",
    "DetectionModule",
    "codes_to_boxes",
    "boxes_to_codes",
    "detection_losses",
    "focal_cost",
    "hungarian_match",
    "sigmoid_focal_loss",
]

#: L1 weights of the 10 code dims (reference: 1 x 8, 0.2 x 2)
CODE_WEIGHTS = (1.0,) * 8 + (0.2, 0.2)
_MIN_SIZE = 1e-2  # metres; log of a degenerate (e.g. flat sign) box stays finite


def _inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    x = x.clamp(eps, 1 - eps)
    return torch.log(x / (1 - x))


def boxes_to_codes(boxes: torch.Tensor, velocity: torch.Tensor | None = None) -> torch.Tensor:
    """``[..., 7]`` (x, y, z, l, w, h, yaw) (+ ``[..., 2]`` velocity) -> ``[..., 10]`` codes.

    Examples:
        >>> box = torch.tensor([[10.0, -2.0, 0.5, 4.0, 2.0, 1.5, 0.0]])
        >>> codes_to_boxes(boxes_to_codes(box))[0].allclose(box)
        True
    """
    x, y, z, length, width, height, yaw = boxes.unbind(-1)
    if velocity is None:
        velocity = torch.zeros_like(boxes[..., :2])
    size = lambda v: v.clamp(min=_MIN_SIZE).log()  # noqa: E731
    return torch.stack(
        [
            x,
            y,
            size(width),
            size(length),
            z,
            size(height),
            yaw.sin(),
            yaw.cos(),
            *velocity.unbind(-1),
        ],
        -1,
    )


def codes_to_boxes(codes: torch.Tensor) -> torch.Tensor:
    """``[..., 10]`` codes -> ``[..., 7]`` (x, y, z, length, width, height, yaw)."""
    cx, cy, lw, ll, cz, lh, s, c = codes[..., :8].unbind(-1)
    return torch.stack([cx, cy, cz, ll.exp(), lw.exp(), lh.exp(), torch.atan2(s, c)], -1)


def _mlp(d: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d, d), nn.LayerNorm(d), nn.ReLU(), nn.Linear(d, out))


class _DecoderLayer(nn.Module):
    def __init__(self, cfg: DetectionConfig):
        super().__init__()
        d = cfg.d_model
        self.self_attn = nn.MultiheadAttention(
            d, cfg.num_heads, dropout=cfg.dropout, batch_first=True
        )
        self.cross_attn = DeformableAttention(d, cfg.num_heads, 1, cfg.num_points)
        self.ffn = nn.Sequential(
            nn.Linear(d, cfg.ffn_dim), nn.ReLU(), nn.Dropout(cfg.dropout), nn.Linear(cfg.ffn_dim, d)
        )
        self.norms = nn.ModuleList(nn.LayerNorm(d) for _ in range(3))
        self.dropout = nn.Dropout(cfg.dropout)

    def forward(self, q, pos, ref, bev):
        h = q + pos
        q = self.norms[0](q + self.dropout(self.self_attn(h, h, q, need_weights=False)[0]))
        q = self.norms[1](q + self.dropout(self.cross_attn(q + pos, ref.unsqueeze(2), [bev])))
        return self.norms[2](q + self.dropout(self.ffn(q)))


class DetectionHead(nn.Module):
    """DETR-style decoder with iterative refinement of BEV reference points.

    Args:
        cfg: sizes (Q, L, width, heads, points).
        bev_range: half-side of the BEV area in metres.
        num_classes: N_cls (reference: 7).

    Examples:
        >>> head = DetectionHead(DetectionConfig(num_queries=5, num_layers=2, d_model=16,
        ...                                      num_heads=2, ffn_dim=32), bev_range=40.0)
        >>> logits, codes = head(torch.randn(2, 16, 8, 8))
        >>> tuple(logits.shape), tuple(codes.shape)
        ((2, 2, 5, 7), (2, 2, 5, 10))
    """

    def __init__(
        self,
        cfg: DetectionConfig,
        bev_range: float = 40.0,
        num_classes: int = len(K.DETECTION_CLASSES),
    ):
        super().__init__()
        self.cfg, self.bev_range, self.num_classes = cfg, bev_range, num_classes
        d = cfg.d_model
        self.query_embed = nn.Embedding(cfg.num_queries, 2 * d)  # content | positional
        self.reference_points = nn.Linear(d, 2)
        self.layers = nn.ModuleList(_DecoderLayer(cfg) for _ in range(cfg.num_layers))
        self.cls_branches = nn.ModuleList(_mlp(d, num_classes) for _ in range(cfg.num_layers))
        self.reg_branches = nn.ModuleList(_mlp(d, 10) for _ in range(cfg.num_layers))
        prior = -float(np.log((1 - 0.01) / 0.01))  # focal-loss prior: p = 0.01 at init
        for branch in self.cls_branches:
            nn.init.constant_(branch[-1].bias, prior)
        for layer in self.layers:
            layer.cross_attn.reset_parameters()

    def _to_metric(self, ref: torch.Tensor) -> torch.Tensor:
        # inverse of ego_to_bev_reference: (col, row) in [0, 1] -> (x, y) in metres.
        col, row = ref.unbind(-1)
        return torch.stack([self.bev_range * (1 - 2 * row), self.bev_range * (1 - 2 * col)], -1)

    def forward(self, bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Decode boxes from the BEV.

        Args:
            bev: ``[B, C, H, W]``.

        Returns:
            ``(logits [B, L, Q, N_cls], codes [B, L, Q, 10])`` of every layer.
        """
        b = bev.shape[0]
        content, pos = self.query_embed.weight.expand(b, -1, -1).chunk(2, dim=-1)
        ref = self.reference_points(pos).sigmoid()  # [B, Q, 2]
        q = content
        all_logits, all_codes = [], []
        for layer, cls_branch, reg_branch in zip(
            self.layers, self.cls_branches, self.reg_branches, strict=True
        ):
            q = layer(q, pos, ref, bev)  # [B, Q, D]
            reg = reg_branch(q)
            new_ref = (_inverse_sigmoid(ref) + reg[..., :2]).sigmoid()
            all_logits.append(cls_branch(q))
            all_codes.append(torch.cat([self._to_metric(new_ref), reg[..., 2:]], -1))
            ref = new_ref.detach()  # iterative refinement, no gradient through the chain
        return torch.stack(all_logits, 1), torch.stack(all_codes, 1)


class DetectionModule(AcceptedKeysMixin, TensorDictModuleBase):
    """TensorDict wrapper of :class:`DetectionHead`: ``bev.features`` -> ``det.*``.

    Keys are renamed with ``set_keys`` (names: the fields of ``_AcceptedKeys``).

    Args:
        head: the detection head.
        bev_channels: C expected in ``bev.features``.
    """

    @dataclass
    class _AcceptedKeys:
        bev: str | tuple = K.BEV_FEATURES
        logits: str | tuple = K.DET_LOGITS
        boxes: str | tuple = K.DET_BOXES
        box_velocity: str | tuple = K.DET_BOX_VELOCITY
        layer_logits: str | tuple = K.DET_LAYER_LOGITS
        layer_codes: str | tuple = K.DET_LAYER_CODES

    def __init__(self, head: DetectionHead, bev_channels: int):
        super().__init__()
        self.head, self.bev_channels = head, bev_channels
        self._init_keys()

    def _refresh_keys(self) -> None:
        k = self.tensor_keys
        self.in_keys = [k.bev]
        self.out_keys = [k.logits, k.boxes, k.box_velocity, k.layer_logits, k.layer_codes]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """Write the detection keys into ``td``."""
        lead, k = td.batch_size, self.tensor_keys
        bev = check_bev_features(td, k.bev, self.bev_channels, "DetectionModule")
        logits, codes = self.head(bev.reshape(-1, *bev.shape[len(lead) :]))

        def put(key, value):
            td.set(key, value.reshape(*lead, *value.shape[1:]))

        put(k.layer_logits, logits)
        put(k.layer_codes, codes)
        put(k.logits, logits[:, -1])
        put(k.boxes, codes_to_boxes(codes[:, -1]))
        put(k.box_velocity, codes[:, -1, :, 8:10])
        return td


def hungarian_match(cost: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Minimum-cost assignment (scipy ``linear_sum_assignment``).

    Args:
        cost: ``[Q, M]`` matching cost.

    Returns:
        int64 ``(query_index [min(Q, M)], target_index [min(Q, M)])``.

    Examples:
        >>> hungarian_match(torch.tensor([[1.0, 2.0], [0.0, 5.0]]))
        (tensor([0, 1]), tensor([1, 0]))
    """
    rows, cols = linear_sum_assignment(cost.detach().cpu().double().numpy())
    return torch.as_tensor(rows, dtype=torch.long), torch.as_tensor(cols, dtype=torch.long)


def focal_cost(
    logits: torch.Tensor, labels: torch.Tensor, alpha: float, gamma: float
) -> torch.Tensor:
    """Deformable-DETR focal classification cost ``[Q, M]`` for target ``labels [M]``."""
    p = logits.sigmoid()
    neg = (1 - alpha) * p.pow(gamma) * -(1 - p + 1e-8).log()
    pos = alpha * (1 - p).pow(gamma) * -(p + 1e-8).log()
    return pos[:, labels] - neg[:, labels]


def sigmoid_focal_loss(
    logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0
) -> torch.Tensor:
    """Summed sigmoid focal loss (RetinaNet) of ``logits`` against 0/1 ``targets`` (same shape)."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    weight = alpha * targets + (1 - alpha) * (1 - targets)
    return (weight * (1 - p_t).pow(gamma) * ce).sum()


def detection_losses(
    layer_logits: torch.Tensor,
    layer_codes: torch.Tensor,
    boxes: torch.Tensor,
    labels: torch.Tensor,
    box_mask: torch.Tensor,
    cfg: DetectionConfig,
    velocity: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Hungarian-matched focal + L1 losses of every decoder layer.

    Args:
        layer_logits: ``[B, L, Q, N_cls]``.
        layer_codes: ``[B, L, Q, 10]``.
        boxes: targets ``[B, M, 7]``.
        labels: int64 ``[B, M]``.
        box_mask: bool ``[B, M]`` (True = real box).
        cfg: cost and loss weights.
        velocity: optional target velocity ``[B, M, 2]`` (missing: the velocity dims weigh 0).

    Returns:
        ``loss_det_cls``, ``loss_det_box`` (last layer) and ``loss_det_cls_aux``,
        ``loss_det_box_aux`` (the other layers, summed), each weighted, scalars.
    """
    b, n_layers, q, n_cls = layer_logits.shape
    weights = layer_codes.new_tensor(CODE_WEIGHTS)
    if velocity is None:
        weights = weights * weights.new_tensor([1.0] * 8 + [0.0, 0.0])
    target_codes = boxes_to_codes(boxes, velocity)
    num_gt = mean_denominator(box_mask.sum()).to(layer_logits)  # boxes over all ranks
    cls_terms, box_terms = [], []
    for layer in range(n_layers):
        cls_loss = layer_logits.new_zeros(())
        box_loss = layer_logits.new_zeros(())
        for i in range(b):
            logits, codes = layer_logits[i, layer], layer_codes[i, layer]
            keep = box_mask[i].bool()
            tgt_codes, tgt_labels = target_codes[i][keep], labels[i][keep].long()
            onehot = torch.zeros_like(logits)
            if tgt_labels.numel():
                with torch.no_grad():
                    cost = cfg.cls_cost * focal_cost(
                        logits, tgt_labels, cfg.focal_alpha, cfg.focal_gamma
                    ) + cfg.box_cost * torch.cdist(codes[:, :8], tgt_codes[:, :8], p=1)
                rows, cols = hungarian_match(cost)
                onehot[rows, tgt_labels[cols]] = 1.0
                box_loss = box_loss + ((codes[rows] - tgt_codes[cols]).abs() * weights).sum()
            cls_loss = cls_loss + sigmoid_focal_loss(
                logits, onehot, cfg.focal_alpha, cfg.focal_gamma
            )
        cls_terms.append(cfg.cls_weight * cls_loss / num_gt)
        box_terms.append(cfg.box_weight * box_loss / num_gt)
    zero = layer_logits.new_zeros(())
    return {
        "loss_det_cls": cls_terms[-1],
        "loss_det_box": box_terms[-1],
        "loss_det_cls_aux": sum(cls_terms[:-1], zero),
        "loss_det_box_aux": sum(box_terms[:-1], zero),
    }
