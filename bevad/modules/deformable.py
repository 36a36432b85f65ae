"""Deformable attention (Deformable DETR) in pure PyTorch, with ``grid_sample``.

The CUDA kernel of Deformable DETR (``ms_deform_attn``) is replaced by bilinear
``torch.nn.functional.grid_sample`` over each level's value map. It runs on any device, needs no
compilation and is differentiable in the values, the sampling locations and the weights.

Notation: B batch, Q queries, M heads, D_h channels per head, L levels, P points per level and
head, ``(H_l, W_l)`` the size of level l.

Coordinates: ``sampling_locations`` are normalised to ``[0, 1]`` with ``x`` along the width
(columns) and ``y`` along the height (rows) of the value map, ``(0, 0)`` the top-left corner and
``(1, 1)`` the bottom-right corner of the map (pixel centres sit at ``(i + 0.5) / size``, i.e.
``align_corners=False``). Locations outside ``[0, 1]`` read zeros.

Two entry points:

* :func:`deformable_sample` is the kernel: value maps, locations and weights in, weighted sums
  out. The BEV encoder (spatial cross-attention into cameras, temporal self-attention into the
  previous BEV) and the detection / planning heads (deformable attention into the BEV) share it.
* :class:`DeformableAttention` is the usual module: queries predict offsets around reference
  points and softmax weights, values are projected, sampled and projected back.

Examples:
    >>> import torch
    >>> value = [torch.arange(4.0).view(1, 1, 1, 2, 2)]  # B=1, M=1, D_h=1, 2 x 2 map
    >>> loc = torch.tensor([0.25, 0.25]).view(1, 1, 1, 1, 1, 2)  # centre of the top-left pixel
    >>> w = torch.ones(1, 1, 1, 1, 1)
    >>> deformable_sample(value, loc, w).tolist()
    [[[0.0]]]
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["DeformableAttention", "add_offsets", "deformable_sample"]


def deformable_sample(
    value: Sequence[torch.Tensor],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """Bilinearly sample value maps at given locations and sum them with given weights.

    Args:
        value: one tensor per level, ``[B, M, D_h, H_l, W_l]`` (heads split from channels).
        sampling_locations: ``[B, Q, M, L, P, 2]`` normalised ``(x, y)`` in ``[0, 1]`` (see the
            module docstring); outside the map reads zero.
        attention_weights: ``[B, Q, M, L, P]``, usually a softmax over ``L * P``; set a weight to
            zero to mask a point (e.g. a point behind a camera).

    Returns:
        ``[B, Q, M * D_h]``: for each query and head, ``sum_{l,p} w * value_l(loc)``, heads
        concatenated along the channels.
    """
    batch, num_queries, num_heads, num_levels, num_points, _ = sampling_locations.shape
    if len(value) != num_levels:
        raise ValueError(
            f"deformable_sample: {len(value)} value levels but sampling_locations has "
            f"{num_levels} levels (dim 3)"
        )
    # grid_sample wants [-1, 1]; align_corners=False keeps pixel centres at (i + 0.5) / size.
    grids = 2.0 * sampling_locations - 1.0
    # [B*M, 1, Q, L, P]
    weights = attention_weights.permute(0, 2, 1, 3, 4).reshape(
        batch * num_heads, 1, num_queries, num_levels, num_points
    )
    out = None
    for level, level_value in enumerate(value):
        b, m, d_h, h, w = level_value.shape
        # [B*M, D_h, H, W] sampled at [B*M, Q, P, 2] -> [B*M, D_h, Q, P]
        grid = (
            grids[:, :, :, level].permute(0, 2, 1, 3, 4).reshape(b * m, num_queries, num_points, 2)
        )
        sampled = F.grid_sample(
            level_value.reshape(b * m, d_h, h, w),
            grid,
            mode="bilinear",
            padding_mode="zeros",
            align_corners=False,
        )
        # accumulate per level: no [.., L, P] stack (the biggest tensor here)
        term = (sampled * weights[..., level, :]).sum(-1)  # [B*M, D_h, Q]
        out = term if out is None else out + term
    d_h = out.shape[1]
    return out.view(batch, num_heads * d_h, num_queries).transpose(1, 2).contiguous()


def add_offsets(reference_points: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Sampling locations from reference points and normalised offsets.

    Args:
        reference_points: ``[B, Q, L, R, 2]``; the ``P`` points are split evenly among the ``R``
            reference points (point ``p`` belongs to reference ``p % R``), as BEVFormer's pillar
            anchors.
        offsets: ``[B, Q, M, L, P, 2]`` in normalised units.

    Returns:
        ``[B, Q, M, L, P, 2]`` locations.
    """
    b, q, m, lv, p, _ = offsets.shape
    r = reference_points.shape[-2]
    if p % r:
        raise ValueError(f"deformable attention: {r} reference points must divide num_points {p}")
    ref = reference_points.reshape(b, q, 1, lv, 1, r, 2)
    return (ref + offsets.view(b, q, m, lv, p // r, r, 2)).view(b, q, m, lv, p, 2)


class DeformableAttention(nn.Module):
    """Multi-scale deformable attention of Deformable DETR (offsets and weights from the query).

    Each query looks at ``P`` points per head and level around its reference point(s). With
    ``R`` reference points per query (e.g. the height anchors of a BEV pillar), the ``P`` points
    are split evenly among them (``P / R`` each), as in BEVFormer's 3-D deformable attention.

    Args:
        embed_dim: channels C of queries and values.
        num_heads: M; ``embed_dim`` must be divisible by it.
        num_levels: L value maps.
        num_points: P sampling points per head and level.
        query_dim: channels of the tensor the offsets and weights are computed from (defaults
            to ``embed_dim``; the temporal self-attention feeds ``[query, prev_bev]``, 2C).
        value_proj: project the values before sampling (off when the caller projects once for
            several queries, e.g. per camera).
        output_proj: project the sampled sum back to C.
        softmax: ``"joint"`` normalises the weights over all ``L * P`` points of a head
            (Deformable DETR); ``"per_level"`` normalises over the ``P`` points of each level and
            averages the levels (BEVFormer's temporal self-attention, whose two "levels" are the
            previous and the current BEV).

    Examples:
        >>> attn = DeformableAttention(embed_dim=8, num_heads=2, num_levels=1, num_points=4)
        >>> q = torch.randn(2, 5, 8)
        >>> ref = torch.rand(2, 5, 1, 2)
        >>> attn(q, ref, [torch.randn(2, 8, 6, 7)]).shape
        torch.Size([2, 5, 8])
    """

    def __init__(
        self,
        embed_dim: int,
        num_heads: int = 8,
        num_levels: int = 1,
        num_points: int = 4,
        *,
        query_dim: int | None = None,
        value_proj: bool = True,
        output_proj: bool = True,
        softmax: str = "joint",
    ):
        super().__init__()
        if softmax not in ("joint", "per_level"):
            raise ValueError(
                f"DeformableAttention: softmax must be 'joint' or 'per_level', got {softmax!r}"
            )
        self.softmax = softmax
        if embed_dim % num_heads:
            raise ValueError(
                f"DeformableAttention: embed_dim {embed_dim} must be divisible by num_heads {num_heads}"
            )
        self.embed_dim, self.num_heads = embed_dim, num_heads
        self.num_levels, self.num_points = num_levels, num_points
        query_dim = query_dim or embed_dim
        self.sampling_offsets = nn.Linear(query_dim, num_heads * num_levels * num_points * 2)
        self.attention_weights = nn.Linear(query_dim, num_heads * num_levels * num_points)
        self.value_proj = nn.Linear(embed_dim, embed_dim) if value_proj else nn.Identity()
        self.output_proj = nn.Linear(embed_dim, embed_dim) if output_proj else nn.Identity()
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """Deformable DETR init: zero offset weights, biases spread the points on rings."""
        nn.init.zeros_(self.sampling_offsets.weight)
        angles = torch.arange(self.num_heads, dtype=torch.float32) * (
            2.0 * torch.pi / self.num_heads
        )
        ring = torch.stack([angles.cos(), angles.sin()], -1)
        ring = ring / ring.abs().max(-1, keepdim=True).values
        ring = ring.view(self.num_heads, 1, 1, 2).repeat(1, self.num_levels, self.num_points, 1)
        ring *= torch.arange(1, self.num_points + 1, dtype=torch.float32).view(1, 1, -1, 1)
        self.sampling_offsets.bias.copy_(ring.flatten())
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        for proj in (self.value_proj, self.output_proj):
            if isinstance(proj, nn.Linear):
                nn.init.xavier_uniform_(proj.weight)
                nn.init.zeros_(proj.bias)

    def offsets_and_weights(
        self, query: torch.Tensor, level_shapes: Sequence[tuple[int, int]]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Offsets in normalised units ``[B, Q, M, L, P, 2]`` and weights ``[B, Q, M, L, P]``.

        Args:
            query: ``[B, Q, query_dim]``.
            level_shapes: ``(H_l, W_l)`` per level; raw offsets are in pixels of each level.

        Returns:
            ``(offsets, weights)``; add the offsets to reference points to get locations.
        """
        b, q, _ = query.shape
        m, lv, p = self.num_heads, self.num_levels, self.num_points
        offsets = self.sampling_offsets(query).view(b, q, m, lv, p, 2)
        sizes = torch.tensor(
            [[w, h] for h, w in level_shapes], dtype=query.dtype, device=query.device
        )
        offsets = offsets / sizes.view(1, 1, 1, lv, 1, 2)
        logits = self.attention_weights(query)
        if self.softmax == "joint":
            weights = logits.view(b, q, m, lv * p).softmax(-1).view(b, q, m, lv, p)
        else:
            weights = logits.view(b, q, m, lv, p).softmax(-1) / lv
        return offsets, weights

    def sampling(
        self,
        query: torch.Tensor,
        reference_points: torch.Tensor,
        level_shapes: Sequence[tuple[int, int]],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Sampling locations and softmax weights predicted from the queries.

        Args:
            query: ``[B, Q, query_dim]``.
            reference_points: ``[B, Q, R, 2]`` normalised ``(x, y)``, shared by all levels, or
                ``[B, Q, L, R, 2]`` per level; ``R`` must divide ``num_points``.
            level_shapes: ``(H_l, W_l)`` per level; offsets are in pixels of each level.

        Returns:
            ``(locations [B, Q, M, L, P, 2], weights [B, Q, M, L, P])``.
        """
        lv = self.num_levels
        if reference_points.dim() == 4:
            reference_points = reference_points.unsqueeze(2).expand(-1, -1, lv, -1, -1)
        offsets, weights = self.offsets_and_weights(query, level_shapes)
        return add_offsets(reference_points, offsets), weights

    def split_heads(self, value: torch.Tensor) -> torch.Tensor:
        """``[B, C, H, W]`` value map -> projected ``[B, M, D_h, H, W]``."""
        b, c, h, w = value.shape
        projected = self.value_proj(value.flatten(2).transpose(1, 2))  # [B, HW, C]
        return projected.transpose(1, 2).reshape(b, self.num_heads, c // self.num_heads, h, w)

    def forward(
        self,
        query: torch.Tensor,
        reference_points: torch.Tensor,
        value: Sequence[torch.Tensor],
        *,
        point_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Attend from queries to value maps.

        Args:
            query: ``[B, Q, query_dim]``.
            reference_points: ``[B, Q, R, 2]`` or ``[B, Q, L, R, 2]``, normalised ``(x, y)``.
            value: one ``[B, C, H_l, W_l]`` map per level.

        Keyword Args:
            point_mask: optional ``[B, Q, R]`` booleans; False zeroes the weights of that
                reference point's samples (e.g. a pillar point behind the camera).

        Returns:
            ``[B, Q, C]`` (no residual added).
        """
        shapes = [tuple(v.shape[-2:]) for v in value]
        locations, weights = self.sampling(query, reference_points, shapes)
        if point_mask is not None:
            b, q, m, lv, p = weights.shape
            r = point_mask.shape[-1]
            keep = (
                point_mask.view(b, q, 1, 1, 1, r)
                .expand(b, q, 1, 1, p // r, r)
                .reshape(b, q, 1, 1, p)
            )
            weights = weights * keep.to(weights.dtype)
        out = deformable_sample([self.split_heads(v) for v in value], locations, weights)
        return self.output_proj(out)
