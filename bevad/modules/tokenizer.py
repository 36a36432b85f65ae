"""Scene tokenizer: mask and patchify the BEV into the planner's scene tokens (paper 3.1).

Reads ``bev.features`` ``[..., C, H, W]``; writes ``scene.tokens`` ``[..., N_tok, D]``,
``scene.mask`` ``[..., N_tok]`` (True = padded / dropped key of the planner's cross-attention)
and ``scene.positions`` ``[..., N_tok, D]``.

1. **Mask** (a key-padding mask on the BEV grid, True = drop), in the grid convention of
   :mod:`bevad.modules.bev_encoder` (row 0 = front, column 0 = left):

   * ``"none"``: keep everything;
   * ``"sides"``: drop the ``side_fraction`` (paper: 20 %) left-most and right-most columns;
   * ``"crop"``: keep ``ahead`` / ``behind`` / ``side`` cells (or metres with ``unit="m"``)
     around the ego cell, as the reference's ``BevCrop`` (BevAD-M: 50 ahead, 40 behind,
     30 per side of a 100 x 100 grid, i.e. 40 m / 32 m / +-24 m).

2. **Patchify**: optional average pooling (kernel ``pool``) then pixel-unshuffle (``unshuffle``),
   so ``p = pool * unshuffle`` cells per side go into one token of ``C * unshuffle**2`` channels,
   then a ``Linear`` to ``d_model`` (the bottleneck). ``patch_size`` presets: 1 -> (1, 1),
   2 -> (1, 2), 4 -> (2, 2) as in BevAD-M (avg-pool 2, then unshuffle 2), 5 -> (1, 5). Pure
   unshuffle 4 is ``pool=1, unshuffle=4``.
3. The mask is average-pooled with the combined kernel ``p``; a token is masked when **more than
   half** of its cells are.
4. A fixed 2-D sinusoidal position (half the channels encode the row, half the column) is added
   to the tokens (``add_positions``) and also written to ``scene.positions`` for planners that
   use it in their attention.

``masking="test_only"`` applies the mask in eval mode only (the paper's test-time masking);
``"never"`` turns it off. The paper's "low-res BEV" alternative is a native 25 x 25 BEV
(:meth:`bevad.modules.bev_encoder.BEVEncoderConfig.low_res`) with :meth:`SceneTokenizerConfig.low_res`:
no patchify (``p = 1``), a Linear projection and the reference's 12 / 12 / 8 cell crop.

Examples:
    >>> m = SceneTokenizerModule(SceneTokenizer(SceneTokenizerConfig.paper()))
    >>> from tensordict import TensorDict
    >>> td = TensorDict({("bev", "features"): torch.randn(1, 256, 100, 100)}, [1])
    >>> out = m(td)
    >>> out["scene", "tokens"].shape, int((~out["scene", "mask"]).sum())
    (torch.Size([1, 625, 512]), 345)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from bevad.modules.configuration_bevad import PATCH_PRESETS, SceneTokenizerConfig
from tensordict_specs import ContractError
from tensordict_specs import keys as K
from tensordict_specs.accepted_keys import AcceptedKeysMixin

__all__ = [
    "PATCH_PRESETS",
    "SceneTokenizer",
    "SceneTokenizerConfig",
    "SceneTokenizerModule",
    "bev_mask",
    "patchify_mask",
    "sinusoidal_positions_2d",
]

#: patch size p -> (pool, unshuffle), the paper's p in {1, 2, 4, 5}.


def bev_mask(cfg: SceneTokenizerConfig) -> torch.Tensor:
    """``[H, W]`` bool cell mask, True = drop (grid convention: row 0 front, column 0 left).

    Examples:
        >>> cfg = SceneTokenizerConfig(bev_height=4, bev_width=4, pool=1, unshuffle=1, mask_mode="crop",
        ...                            ahead=1, behind=2, side=1)
        >>> bev_mask(cfg).int().tolist()  # ego between rows 1 and 2, columns 1 and 2
        [[1, 1, 1, 1], [1, 0, 0, 1], [1, 0, 0, 1], [1, 0, 0, 1]]
    """
    h, w = cfg.bev_height, cfg.bev_width
    mask = torch.zeros(h, w, dtype=torch.bool)
    if cfg.mask_mode == "none":
        return mask
    if cfg.mask_mode == "sides":
        n = int(round(cfg.side_fraction * w))
        if n:
            mask[:, :n] = True
            mask[:, w - n :] = True
        return mask
    dx = (cfg.x_range[1] - cfg.x_range[0]) / h
    dy = (cfg.y_range[1] - cfg.y_range[0]) / w
    to_rows = (lambda v: v / dx) if cfg.unit == "m" else (lambda v: v)
    to_cols = (lambda v: v / dy) if cfg.unit == "m" else (lambda v: v)
    # the ego (x = 0, y = 0) sits at these fractional row / column indices
    ego_row, ego_col = cfg.x_range[1] / dx, cfg.y_range[1] / dy
    # extents are rounded to the nearest cell boundary (half up)
    top = max(0, math.floor(ego_row - to_rows(cfg.ahead) + 0.5))
    bottom = min(h, math.floor(ego_row + to_rows(cfg.behind) + 0.5))
    left = max(0, math.floor(ego_col - to_cols(cfg.side) + 0.5))
    right = min(w, math.floor(ego_col + to_cols(cfg.side) + 0.5))
    mask[:] = True
    mask[top:bottom, left:right] = False
    return mask


def patchify_mask(mask: torch.Tensor, patch: int, threshold: float = 0.5) -> torch.Tensor:
    """``[..., H, W]`` cell mask -> ``[..., H / p, W / p]`` token mask (masked if > threshold).

    Examples:
        >>> m = torch.tensor([[1, 1, 0, 0], [1, 0, 0, 0]], dtype=torch.bool)
        >>> patchify_mask(m, 2).tolist()  # 3 of 4 masked -> masked; 0 of 4 -> kept
        [[True, False]]
    """
    lead = mask.shape[:-2]
    frac = F.avg_pool2d(mask.reshape(-1, 1, *mask.shape[-2:]).float(), patch)
    return (frac > threshold).view(*lead, *frac.shape[-2:])


def sinusoidal_positions_2d(
    height: int, width: int, dim: int, temperature: float = 10000.0
) -> torch.Tensor:
    """``[height * width, dim]`` fixed 2-D sinusoidal positions (row-major).

    The first ``dim / 2`` channels encode the row, the rest the column; each half is
    ``[sin(pos * f_k), cos(pos * f_k)]`` with ``f_k = temperature ** (-k / (dim / 4))``.

    Examples:
        >>> pe = sinusoidal_positions_2d(2, 3, 8)
        >>> pe.shape, pe[0].tolist()[:2]  # row 0: sin(0) then ...
        (torch.Size([6, 8]), [0.0, 0.0])
    """
    if dim % 4:
        raise ValueError(f"sinusoidal_positions_2d: dim must be a multiple of 4, got {dim}")
    quarter = dim // 4
    freqs = temperature ** (-torch.arange(quarter, dtype=torch.float32) / quarter)

    def encode(n: int) -> torch.Tensor:
        angles = torch.arange(n, dtype=torch.float32)[:, None] * freqs[None]
        return torch.cat([angles.sin(), angles.cos()], -1)  # [n, dim / 2]

    rows = encode(height)[:, None].expand(height, width, -1)
    cols = encode(width)[None].expand(height, width, -1)
    return torch.cat([rows, cols], -1).reshape(height * width, dim)


class SceneTokenizer(nn.Module):
    """BEV ``[B, C, H, W]`` -> tokens ``[B, N_tok, D]``, mask ``[B, N_tok]``, positions.

    Args:
        cfg: the tokenizer settings.
    """

    def __init__(self, cfg: SceneTokenizerConfig):
        super().__init__()
        self.cfg = cfg
        self.proj = nn.Linear(cfg.in_dim * cfg.unshuffle**2, cfg.d_model)
        th, tw = cfg.token_grid
        self.register_buffer("cell_mask", bev_mask(cfg), persistent=False)
        self.register_buffer(
            "token_mask",
            patchify_mask(self.cell_mask, cfg.patch, cfg.mask_threshold).flatten(),
            persistent=False,
        )
        self.register_buffer(
            "positions", sinusoidal_positions_2d(th, tw, cfg.d_model), persistent=False
        )

    def patchify(self, bev: torch.Tensor) -> torch.Tensor:
        """``[B, C, H, W]`` -> ``[B, N_tok, C * unshuffle**2]`` (row-major tokens)."""
        if self.cfg.pool > 1:
            bev = F.avg_pool2d(bev, self.cfg.pool)
        if self.cfg.unshuffle > 1:
            bev = F.pixel_unshuffle(bev, self.cfg.unshuffle)
        return bev.flatten(2).transpose(1, 2)

    def mask_active(self) -> bool:
        """Whether the mask applies now (``masking`` and train/eval mode)."""
        return self.cfg.masking == "always" or (
            self.cfg.masking == "test_only" and not self.training
        )

    def forward(self, bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Tokenize.

        Args:
            bev: ``[B, C, H, W]``.

        Returns:
            ``(tokens [B, N_tok, D], mask [B, N_tok] bool, positions [B, N_tok, D])``.
        """
        b = bev.shape[0]
        tokens = self.proj(self.patchify(bev))
        pos = self.positions.to(tokens.dtype).unsqueeze(0).expand(b, -1, -1)
        if self.cfg.add_positions:
            tokens = tokens + pos
        mask = self.token_mask if self.mask_active() else torch.zeros_like(self.token_mask)
        return tokens, mask.unsqueeze(0).expand(b, -1), pos


class SceneTokenizerModule(AcceptedKeysMixin, TensorDictModuleBase):
    """Reads ``bev.features`` ``[..., C, H, W]``; writes ``scene.tokens``, ``scene.mask``, ``scene.positions``.

    Keys are renamed with ``set_keys(bev=..., tokens=..., mask=..., positions=...)``.

    Args:
        tokenizer: the :class:`SceneTokenizer`.
    """

    @dataclass
    class _AcceptedKeys:
        bev: str | tuple = K.BEV_FEATURES
        tokens: str | tuple = K.SCENE_TOKENS
        mask: str | tuple = K.SCENE_MASK
        positions: str | tuple = K.SCENE_POSITIONS

    def __init__(self, tokenizer: SceneTokenizer):
        super().__init__()
        self.tokenizer = tokenizer
        self._init_keys()

    def _refresh_keys(self) -> None:
        k = self.tensor_keys
        self.in_keys = [k.bev]
        self.out_keys = [k.tokens, k.mask, k.positions]

    @classmethod
    def from_config(cls, cfg: SceneTokenizerConfig) -> SceneTokenizerModule:
        """Build the tokenizer and its TensorDict wrapper from a config."""
        return cls(SceneTokenizer(cfg))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """Write the scene keys into ``td`` (any leading batch dims)."""
        cfg, k = self.tokenizer.cfg, self.tensor_keys
        bev = td.get(k.bev, None)
        want = (cfg.in_dim, cfg.bev_height, cfg.bev_width)
        name = K.key_name(k.bev)
        if bev is None:
            raise ContractError(
                [f"{name}: missing (run the BEV encoder first)"], type(self).__name__
            )
        if bev.dim() < 3 or tuple(bev.shape[-3:]) != want or bev.dim() != td.batch_dims + 3:
            raise ContractError(
                [
                    f"{name}: shape {list(bev.shape)}, expected [{', '.join(map(str, td.batch_size))}, {', '.join(map(str, want))}]"
                ],
                type(self).__name__,
            )
        lead = td.batch_size
        n = math.prod(lead) if lead else 1
        tokens, mask, pos = self.tokenizer(bev.reshape(n, *want))
        td.set(k.tokens, tokens.view(*lead, *tokens.shape[1:]))
        td.set(k.mask, mask.reshape(*lead, mask.shape[-1]))
        td.set(k.positions, pos.reshape(*lead, *pos.shape[1:]))
        return td
