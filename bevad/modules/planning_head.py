"""DiT-style planning head: adaLN-Zero decoder blocks over planning queries (paper fig. 3-4).

Each :class:`PlanningBlock` runs three sub-blocks on the planning queries, each wrapped by an
adaLN-Zero modulation of the conditioning vector ``c``:

1. self-attention among the queries,
2. cross-attention to the scene tokens (``key_padding_mask`` = the tokenizer's mask),
3. (last block only, optional) deformable attention into the high-resolution BEV for the path
   queries, via an intermediate path decoder whose output is also supervised,
4. a ReLU FFN.

``c = emb(command) + emb(v_0) [+ emb(tau)]`` comes from :class:`ConditionEmbedder`.

Deviation from the reference: the reference never zero-initialises its modulation layers (adaLN
with gates). We follow the paper (adaLN-Zero): :meth:`PlanningHead.initialize_weights` zeroes every
``adaLN_modulation`` output and the deformable layer's output projection, so a fresh block is the
identity (``tests/modules/test_planning_head.py`` checks it). ``zero_init=False``
(``PlanningHeadConfig.zero_init``) initialises them like every other linear, as the reference
does: then command and ego speed condition the plan from the first step; on the planner alone
the paper's init learned as fast and fitted better (``docs/study.md``).

Notation: B batch, N_q planning queries, N_tok scene tokens, D model width, C BEV channels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from bevad.modules.deformable import DeformableAttention, deformable_sample

__all__ = [
    "PATH_DECODER_POINTS",
    "BEVPathAttention",
    "SceneCache",
    "ConditionEmbedder",
    "PlanningBlock",
    "PlanningHead",
    "WaypointDecoder",
    "ego_to_bev_reference",
    "modulate",
    "sinusoidal_embedding",
]

PATH_DECODER_POINTS = "path"


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN: ``x * (1 + scale) + shift`` with per-sample ``shift, scale [B, D]`` on ``x [B, N, D]``."""
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


def sinusoidal_embedding(
    values: torch.Tensor, dim: int, max_period: float = 10000.0
) -> torch.Tensor:
    """DiT/transformer sinusoidal features of scalars.

    Args:
        values: ``[B]`` scalars (timesteps, speeds).
        dim: output width (even).
        max_period: the slowest wavelength.

    Returns:
        ``[B, dim]``: ``cos`` half then ``sin`` half.
    """
    half = dim // 2
    freqs = torch.exp(
        -math.log(max_period) * torch.arange(half, dtype=torch.float32, device=values.device) / half
    )
    args = values.float().unsqueeze(-1) * freqs
    return torch.cat([torch.cos(args), torch.sin(args)], -1)


def ego_to_bev_reference(xy: torch.Tensor, bev_range: float) -> torch.Tensor:
    """Ego-frame metres -> normalised BEV map coordinates for :mod:`bevad.modules.deformable`.

    The BEV map ``[C, H, W]`` is laid out as a top-down image: row 0 is the front edge
    (``x = +bev_range``), column 0 the left edge (``y = +bev_range``), so ``x`` grows up and ``y``
    grows to the left.

    Args:
        xy: ``[..., 2]`` ego-frame (x forward, y left) in metres.
        bev_range: half the side of the square BEV area (paper: 40 m).

    Returns:
        ``[..., 2]`` ``(column, row)`` in ``[0, 1]`` (outside = off the map).

    Examples:
        >>> ego_to_bev_reference(torch.tensor([[40.0, 40.0], [0.0, 0.0]]), 40.0).tolist()
        [[0.0, 0.0], [0.5, 0.5]]
    """
    col = (bev_range - xy[..., 1]) / (2 * bev_range)
    row = (bev_range - xy[..., 0]) / (2 * bev_range)
    return torch.stack([col, row], -1)


class ConditionEmbedder(nn.Module):
    """``c = emb(command) + keep * emb(v_0) [+ emb(target point)] [+ emb(tau // resolution)]``.

    Args:
        d_model: D.
        num_commands: size of the one-hot command.
        with_time: add the diffusion-step embedding.
        timestep_resolution: the step is embedded as ``tau // resolution`` (reference: 10).
        target_scale: > 0 adds an MLP embedding of route target points ``(x, y)`` in metres,
            divided by this scale (the farthest point's distance ahead) first; 0: no target
            point (the paper).
        target_count: route points in that embedding (their ``(x, y)`` concatenated).

    Examples:
        >>> emb = ConditionEmbedder(16, 6, with_time=True)
        >>> cmd = torch.nn.functional.one_hot(torch.tensor([0, 3]), 6).bool()
        >>> emb(cmd, torch.ones(2, 1), torch.tensor([999, 0]), keep_ego=torch.ones(2)).shape
        torch.Size([2, 16])
    """

    def __init__(
        self,
        d_model: int,
        num_commands: int,
        with_time: bool = False,
        timestep_resolution: int = 10,
        target_scale: float = 0.0,
        target_count: int = 1,
    ):
        super().__init__()
        self.d_model = d_model
        self.target_scale = float(target_scale)
        self.target = (
            nn.Sequential(
                nn.Linear(2 * target_count, d_model), nn.SiLU(), nn.Linear(d_model, d_model)
            )
            if target_scale > 0
            else None
        )
        self.timestep_resolution = timestep_resolution
        self.command = nn.Embedding(num_commands, d_model)
        self.speed_dim = max(2, (d_model // 4) // 2 * 2)
        self.speed = nn.Sequential(nn.Linear(self.speed_dim, d_model), nn.LayerNorm(d_model))
        self.time = (
            nn.Sequential(
                nn.Linear(d_model, d_model),
                nn.Mish(),
                nn.Linear(d_model, d_model),
                nn.LayerNorm(d_model),
            )
            if with_time
            else None
        )

    def forward(
        self,
        command: torch.Tensor,
        speed: torch.Tensor,
        timestep: torch.Tensor | None = None,
        *,
        keep_ego: torch.Tensor,
        target: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Conditioning vector.

        Args:
            command: one-hot ``[B, N_cmd]``.
            speed: ``[B, 1]`` ego speed in m/s.
            timestep: int64 ``[B]`` diffusion step (required iff built ``with_time``).

        Keyword Args:
            keep_ego: ``[B]`` 0/1 multiplier of the speed embedding (ego-status dropout).
            target: ``[B, target_count, 2]`` (or ``[B, 2]`` for one) route target points in
                the ego frame (required iff built with a ``target_scale``).

        Returns:
            ``[B, D]``.
        """
        c = self.command(command.float().argmax(-1))
        c = c + keep_ego.to(c.dtype).unsqueeze(-1) * self.speed(
            sinusoidal_embedding(speed[..., 0], self.speed_dim)
        )
        if self.target is not None:
            if target is None:
                raise ValueError("ConditionEmbedder built with a target_scale needs a target")
            c = c + self.target(target.to(c.dtype).flatten(1) / self.target_scale)
        if self.time is not None:
            if timestep is None:
                raise ValueError("ConditionEmbedder built with_time needs a timestep")
            step = torch.div(timestep, self.timestep_resolution, rounding_mode="floor")
            c = c + self.time(sinusoidal_embedding(step, self.d_model))
        return c


class WaypointDecoder(nn.Module):
    """MLP that decodes per-query deltas and cumulative-sums them into a path ``[B, N, 2]``."""

    def __init__(self, d_in: int, d_hidden: int, bias: bool = True):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(d_in, d_hidden, bias=bias), nn.SiLU(), nn.Linear(d_hidden, 2, bias=bias)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, N, d_in]`` -> cumulative ``[B, N, 2]``."""
        return self.mlp(x).cumsum(-2)


class BEVPathAttention(nn.Module):
    """Deformable attention from path queries into the BEV around their own decoded waypoints.

    Args:
        d_model: query width D.
        bev_channels: C (also the attention width, as in the reference: 512 -> 256 -> 512).
        num_heads: attention heads.
        num_points: sampling points per head (reference: 16).
        bev_range: half-side of the BEV area in metres.
    """

    def __init__(
        self, d_model: int, bev_channels: int, num_heads: int, num_points: int, bev_range: float
    ):
        super().__init__()
        self.bev_range = bev_range
        self.in_proj = nn.Linear(d_model, bev_channels)
        self.path_decoder = WaypointDecoder(bev_channels, max(bev_channels // 2, 2))
        self.attn = DeformableAttention(bev_channels, num_heads, 1, num_points)
        self.out_proj = nn.Linear(bev_channels, d_model)

    def project_bev(self, bev: torch.Tensor) -> torch.Tensor:
        """``[B, C, H, W]`` -> projected, head-split values ``[B, M, C / M, H, W]`` (cacheable)."""
        return self.attn.split_heads(bev)

    def forward(
        self, queries: torch.Tensor, bev_values: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Residual update and the intermediate metric path.

        Args:
            queries: path queries ``[B, N_p, D]``.
            bev_values: :meth:`project_bev` of the BEV.

        Returns:
            ``(update [B, N_p, D], path [B, N_p, 2] metres, ego frame)``.
        """
        q = self.in_proj(queries)
        path = self.path_decoder(q.detach())  # metric deltas -> path (reference: detached query)
        ref = ego_to_bev_reference(path.detach(), self.bev_range).unsqueeze(2)  # [B, N_p, 1, 2]
        loc, weights = self.attn.sampling(q, ref, [tuple(bev_values.shape[-2:])])
        out = self.attn.output_proj(deformable_sample([bev_values], loc, weights))
        return self.out_proj(out), path


@dataclass
class SceneCache:
    """What the head derives from the scene once per sample call (reused over S denoising steps).

    Args:
        keys: per block, cross-attention keys ``[B, M, N_tok, D / M]``.
        values: per block, cross-attention values, same shape.
        attn_mask: ``[B, 1, 1, N_tok]`` bool, True = attend.
        bev_values: projected BEV values of the last block's deformable attention, or None.
    """

    keys: list[torch.Tensor]
    values: list[torch.Tensor]
    attn_mask: torch.Tensor
    bev_values: torch.Tensor | None = None


class PlanningBlock(nn.Module):
    """One adaLN-Zero decoder block (self-attn, cross-attn, [BEV deformable], FFN).

    Args:
        d_model: D.
        num_heads: attention heads.
        ffn_dim: FFN hidden width.
        dropout: dropout in attention and FFN.
        bev_attention: the optional last-layer :class:`BEVPathAttention`.
    """

    def __init__(
        self,
        d_model: int,
        num_heads: int,
        ffn_dim: int,
        dropout: float = 0.1,
        bev_attention: BEVPathAttention | None = None,
    ):
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.self_attn = nn.MultiheadAttention(
            d_model, num_heads, dropout=dropout, batch_first=True
        )
        self.norm2 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.cross_attn = nn.MultiheadAttention(
            d_model, num_heads, dropout=dropout, batch_first=True
        )
        self.norm3 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(
            nn.Linear(d_model, ffn_dim), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ffn_dim, d_model)
        )
        self.dropout = nn.Dropout(dropout)
        self.num_heads = num_heads
        self.bev_attention = bev_attention
        # shift/scale/gate for each of the three modulated sub-blocks (DiT has six for two).
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 9 * d_model))

    def _split(self, t: torch.Tensor) -> torch.Tensor:
        b, n, d = t.shape
        return t.view(b, n, self.num_heads, d // self.num_heads).transpose(1, 2)

    def cross_kv(
        self, memory: torch.Tensor, memory_pos: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Cross-attention keys (tokens + positions) and values (tokens), head-split.

        The projections use ``cross_attn``'s own weights, so the attention equals
        ``nn.MultiheadAttention`` and the keys and values can be computed once per scene and reused
        over all denoising steps.

        Args:
            memory: scene tokens ``[B, N_tok, D]``.
            memory_pos: their positions ``[B, N_tok, D]``.

        Returns:
            ``(keys, values)``, each ``[B, M, N_tok, D / M]``.
        """
        d = memory.shape[-1]
        w, bias = self.cross_attn.in_proj_weight, self.cross_attn.in_proj_bias
        k = F.linear(memory + memory_pos, w[d : 2 * d], bias[d : 2 * d])
        v = F.linear(memory, w[2 * d :], bias[2 * d :])
        return self._split(k), self._split(v)

    def _cross_attend(self, h, keys, values, attend):
        d = h.shape[-1]
        w, bias = self.cross_attn.in_proj_weight, self.cross_attn.in_proj_bias
        q = self._split(F.linear(h, w[:d], bias[:d]))  # [B, M, N_q, D/M]
        drop = self.cross_attn.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(q, keys, values, attn_mask=attend, dropout_p=drop)
        return self.cross_attn.out_proj(out.transpose(1, 2).reshape(h.shape))

    def forward(
        self,
        x: torch.Tensor,
        c: torch.Tensor,
        memory: torch.Tensor | None,
        memory_pos: torch.Tensor | None,
        memory_mask: torch.Tensor,
        bev: torch.Tensor | None = None,
        num_path: int = 0,
        *,
        kv: tuple[torch.Tensor, torch.Tensor] | None = None,
        bev_values: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Update the planning queries.

        Args:
            x: queries ``[B, N_q, D]``.
            c: conditioning ``[B, D]``.
            memory: scene tokens ``[B, N_tok, D]`` (unused when ``kv`` is given).
            memory_pos: their position embedding ``[B, N_tok, D]`` (added to the keys).
            memory_mask: ``[B, N_tok]``, True = padded.
            bev: ``[B, C, H, W]`` for the deformable sub-block (ignored without one).
            num_path: the first ``num_path`` queries are path queries.

        Keyword Args:
            kv: precomputed :meth:`cross_kv` of the scene.
            bev_values: precomputed ``bev_attention.project_bev(bev)``.

        Returns:
            ``(x [B, N_q, D], intermediate path [B, num_path, 2] or None)``.
        """
        (
            shift_sa,
            scale_sa,
            gate_sa,
            shift_ca,
            scale_ca,
            gate_ca,
            shift_mlp,
            scale_mlp,
            gate_mlp,
        ) = self.adaLN_modulation(c).chunk(9, dim=1)
        h = modulate(self.norm1(x), shift_sa, scale_sa)
        h = self.self_attn(h, h, h, need_weights=False)[0]
        x = x + gate_sa.unsqueeze(1) * self.dropout(h)  # [B, N_q, D]
        h = modulate(self.norm2(x), shift_ca, scale_ca)
        if kv is None:
            kv = self.cross_kv(memory, memory_pos)
        attend = ~memory_mask.view(memory_mask.shape[0], 1, 1, -1)  # [B, 1, 1, N_tok]
        x = x + gate_ca.unsqueeze(1) * self.dropout(self._cross_attend(h, *kv, attend))
        path = None
        has_bev = bev is not None or bev_values is not None
        if self.bev_attention is not None and num_path > 0 and has_bev:
            if bev_values is None:
                bev_values = self.bev_attention.project_bev(bev)
            update, path = self.bev_attention(x[:, :num_path], bev_values)
            x = torch.cat([x[:, :num_path] + self.dropout(update), x[:, num_path:]], 1)
        h = modulate(self.norm3(x), shift_mlp, scale_mlp)
        x = x + gate_mlp.unsqueeze(1) * self.dropout(self.mlp(h))
        return x, path


class PlanningHead(nn.Module):
    """A stack of :class:`PlanningBlock` plus a final adaLN LayerNorm (DiT's final layer).

    Args:
        num_layers: blocks (paper: 8).
        d_model: D (paper: 512).
        num_heads: attention heads (paper: 8).
        ffn_dim: FFN width (paper: 2048).
        dropout: dropout (paper: 0.1).
        bev_channels: C of the BEV; with ``bev_attention`` the last block attends into it.
        bev_attention: build the last-layer deformable BEV attention.
        bev_heads: heads of that attention.
        bev_points: sampling points per head (reference: 16).
        bev_range: half-side of the BEV area in metres.

    Examples:
        >>> head = PlanningHead(num_layers=2, d_model=16, num_heads=2, ffn_dim=32)
        >>> x, c = torch.randn(3, 5, 16), torch.randn(3, 16)
        >>> tok, mask = torch.randn(3, 7, 16), torch.zeros(3, 7, dtype=torch.bool)
        >>> out, _ = head(x, c, tok, mask)
        >>> torch.allclose(out, torch.nn.functional.layer_norm(x, (16,), eps=1e-6), atol=1e-5)
        True
    """

    def __init__(
        self,
        num_layers: int = 8,
        d_model: int = 512,
        num_heads: int = 8,
        ffn_dim: int = 2048,
        dropout: float = 0.1,
        bev_channels: int = 256,
        bev_attention: bool = False,
        bev_heads: int = 8,
        bev_points: int = 16,
        bev_range: float = 40.0,
        zero_init: bool = True,
    ):
        super().__init__()
        self.d_model = d_model
        self.zero_init = bool(zero_init)
        self.blocks = nn.ModuleList(
            PlanningBlock(
                d_model,
                num_heads,
                ffn_dim,
                dropout,
                BEVPathAttention(d_model, bev_channels, bev_heads, bev_points, bev_range)
                if bev_attention and i == num_layers - 1
                else None,
            )
            for i in range(num_layers)
        )
        self.final_norm = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.final_adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(d_model, 2 * d_model))
        self.initialize_weights()

    @property
    def has_bev_attention(self) -> bool:
        """Whether the last block attends into the BEV."""
        return self.blocks[-1].bev_attention is not None

    def initialize_weights(self) -> None:
        """Xavier linears, then (``zero_init``, the paper's adaLN-Zero) zero every modulation and
        the BEV output, so blocks start as the identity."""

        def _basic_init(module: nn.Module) -> None:
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

        self.apply(_basic_init)
        if not self.zero_init:  # the reference: adaLN with gates, Xavier like every linear
            return
        for block in self.blocks:
            nn.init.zeros_(block.adaLN_modulation[-1].weight)
            nn.init.zeros_(block.adaLN_modulation[-1].bias)
            if block.bev_attention is not None:
                block.bev_attention.attn.reset_parameters()
                nn.init.zeros_(block.bev_attention.out_proj.weight)
                nn.init.zeros_(block.bev_attention.out_proj.bias)
        nn.init.zeros_(self.final_adaLN_modulation[-1].weight)
        nn.init.zeros_(self.final_adaLN_modulation[-1].bias)

    def encode_scene(
        self,
        tokens: torch.Tensor,
        mask: torch.Tensor,
        positions: torch.Tensor | None = None,
        bev: torch.Tensor | None = None,
    ) -> SceneCache:
        """Everything the blocks derive from the scene alone (cross-attention K/V, BEV values).

        A diffusion sampler computes this once and reuses it for all S denoiser calls.

        Args:
            tokens: ``[B, N_tok, D]``.
            mask: ``[B, N_tok]``, True = padded.
            positions: ``[B, N_tok, D]`` or None.
            bev: ``[B, C, H, W]`` or None.

        Returns:
            A :class:`SceneCache`.
        """
        if positions is None:
            positions = torch.zeros_like(tokens)
        # a sample whose tokens are all masked would give NaN attention: let it see them all.
        mask = mask & ~mask.all(-1, keepdim=True)
        kvs = [block.cross_kv(tokens, positions) for block in self.blocks]
        last = self.blocks[-1].bev_attention
        bev_values = last.project_bev(bev) if last is not None and bev is not None else None
        return SceneCache(
            keys=[k for k, _ in kvs],
            values=[v for _, v in kvs],
            attn_mask=~mask.view(mask.shape[0], 1, 1, -1),
            bev_values=bev_values,
        )

    def forward(
        self,
        x: torch.Tensor,
        c: torch.Tensor,
        tokens: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
        positions: torch.Tensor | None = None,
        bev: torch.Tensor | None = None,
        num_path: int = 0,
        *,
        cache: SceneCache | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Decode the planning queries.

        Args:
            x: queries ``[B, N_q, D]``.
            c: conditioning ``[B, D]``.
            tokens: ``[B, N_tok, D]`` (unused when ``cache`` is given).
            mask: ``[B, N_tok]``, True = padded.
            positions: ``[B, N_tok, D]`` or None (zeros).
            bev: ``[B, C, H, W]`` for the last block's deformable attention.
            num_path: path queries at the front of ``x``.

        Keyword Args:
            cache: :meth:`encode_scene` output, to skip recomputing it.

        Returns:
            ``(hidden [B, N_q, D], intermediate path [B, num_path, 2] or None)``.
        """
        if cache is None:
            cache = self.encode_scene(tokens, mask, positions, bev)
        padded = ~cache.attn_mask.view(cache.attn_mask.shape[0], -1)
        aux_path = None
        for block, k, v in zip(self.blocks, cache.keys, cache.values, strict=True):
            x, path = block(
                x, c, None, None, padded, None, num_path, kv=(k, v), bev_values=cache.bev_values
            )  # [B, N_q, D]
            aux_path = path if path is not None else aux_path
        shift, scale = self.final_adaLN_modulation(c).chunk(2, dim=1)
        return modulate(self.final_norm(x), shift, scale), aux_path
