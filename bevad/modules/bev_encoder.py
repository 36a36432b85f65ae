"""BEV encoder after BEVFormer: learned BEV queries lifted from the cameras, fused over time.

Reads ``image.features`` ``[..., N_cam, C, h, w]``, ``obs.intrinsics``, ``obs.cam2ego``,
``obs.images`` (for its size only), ``obs.ego.*``, ``obs.command`` and, when present,
``bev.prev_features`` + ``bev.prev_valid`` (the aligned previous BEV from
:mod:`bevad.modules.memory`); writes ``bev.features`` ``[..., C, H_bev, W_bev]`` and
``bev.visible`` ``[..., H_bev, W_bev]``.

Each of ``num_layers`` layers runs temporal self-attention -> norm -> spatial cross-attention ->
norm -> FFN -> norm (post-norm, as BEVFormer and the reference):

* **temporal self-attention**: deformable attention from every BEV query into two maps, the
  previous BEV (already warped into the current ego frame) and the current queries; offsets and
  weights come from ``[query + pos, prev]``; the two are averaged. Without history (stream start)
  the current queries stand in for the previous BEV, as in BEVFormer.
* **spatial cross-attention**: each BEV cell is a pillar of ``num_pillar_points`` points between
  ``z_range``; they are projected into every camera with :func:`bevad.geometry.project_points`
  (intrinsics given for the ``obs.images`` resolution; normalised image coordinates then hold
  for any feature stride). Each query samples ``num_points`` points per head around its projected
  anchors in every camera that sees it; samples of anchors behind a camera or outside its image
  get zero weight; the result is averaged over the cameras that see the cell.
* an ego-dynamics MLP (speed, velocity, acceleration, yaw rate, one-hot command; 12 -> 128 -> C)
  is added to the queries (BEVFormer's "CAN bus"); cells that no camera sees are zeroed.

BEV grid convention (used by the tokenizer's masks and every deformable attention into the BEV):
the map is a top-down image with the car pointing up. Row ``r`` runs from the front edge
(``r = 0`` at ``x = x_max``) backwards; column ``c`` runs from the left edge (``c = 0`` at
``y = y_max``) to the right. Cell ``(r, c)`` has its centre at
``x = x_max - (r + 0.5) * dx`` and ``y = y_max - (c + 0.5) * dy`` in the ego frame (x forward,
y left, rear axle origin). Normalised map coordinates (for ``grid_sample``) are
``u = (y_max - y) / (y_max - y_min)`` along the columns and ``v = (x_max - x) / (x_max - x_min)``
along the rows; see :class:`BEVGrid`. Query ``q = r * W + c``.

Examples:
    >>> enc = BEVEncoder(BEVEncoderConfig.tiny(bev_height=8, bev_width=8))
    >>> feats = torch.randn(1, 6, 64, 4, 8)
    >>> K = torch.tensor([[64.0, 0, 64], [0, 64.0, 32], [0, 0, 1]]).expand(1, 6, 3, 3)
    >>> from tensordict_specs.fixtures import _camera_rig
    >>> dyn = torch.zeros(1, 12)
    >>> bev, visible = enc(feats, K, _camera_rig(6)[None], image_size=(64, 128), dynamics=dyn)
    >>> bev.shape, visible.shape
    (torch.Size([1, 64, 8, 8]), torch.Size([1, 8, 8]))
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from bevad.geometry import pixels_to_unit, project_points
from bevad.modules._checks import check_observation
from bevad.modules.deformable import DeformableAttention, add_offsets, deformable_sample
from tensordict_specs import ContractError
from tensordict_specs import keys as K
from tensordict_specs.accepted_keys import AcceptedKeysMixin

__all__ = [
    "BEVEncoder",
    "BEVEncoderConfig",
    "BEVEncoderModule",
    "BEVGrid",
    "ego_dynamics",
]

#: Width of :func:`ego_dynamics`: speed, velocity (2), acceleration (2), yaw rate, command (6).
DYNAMICS_DIM = 12


@dataclass(frozen=True)
class BEVGrid:
    """Geometry of the BEV grid (see the module docstring for the row/column convention).

    Args:
        height: rows H (along ego x, front first).
        width: columns W (along ego y, left first).
        x_range: ``(x_min, x_max)`` metres covered along x.
        y_range: ``(y_min, y_max)`` metres covered along y.

    Examples:
        >>> g = BEVGrid(4, 2, (-2.0, 2.0), (-1.0, 1.0))
        >>> g.cell_centres()[0, 0].tolist()  # front-left cell
        [1.5, 0.5]
        >>> g.ego_to_normalized(torch.tensor([[1.5, 0.5]])).tolist()
        [[0.25, 0.125]]
    """

    height: int
    width: int
    x_range: tuple[float, float]
    y_range: tuple[float, float]

    @property
    def cell_size(self) -> tuple[float, float]:
        """``(dx, dy)`` metres per row and per column."""
        return (
            (self.x_range[1] - self.x_range[0]) / self.height,
            (self.y_range[1] - self.y_range[0]) / self.width,
        )

    def cell_centres(self, device: torch.device | None = None) -> torch.Tensor:
        """``[H, W, 2]`` ego-frame ``(x, y)`` of every cell centre."""
        dx, dy = self.cell_size
        rows = torch.arange(self.height, dtype=torch.float32, device=device)
        cols = torch.arange(self.width, dtype=torch.float32, device=device)
        x = self.x_range[1] - (rows + 0.5) * dx
        y = self.y_range[1] - (cols + 0.5) * dy
        return torch.stack(torch.meshgrid(x, y, indexing="ij"), -1)

    def ego_to_normalized(self, xy: torch.Tensor) -> torch.Tensor:
        """Ego ``(x, y)`` ``[..., 2]`` -> normalised map ``(u, v)`` in ``[0, 1]`` (column, row)."""
        u = (self.y_range[1] - xy[..., 1]) / (self.y_range[1] - self.y_range[0])
        v = (self.x_range[1] - xy[..., 0]) / (self.x_range[1] - self.x_range[0])
        return torch.stack([u, v], -1)

    def normalized_to_ego(self, uv: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`ego_to_normalized`."""
        x = self.x_range[1] - uv[..., 1] * (self.x_range[1] - self.x_range[0])
        y = self.y_range[1] - uv[..., 0] * (self.y_range[1] - self.y_range[0])
        return torch.stack([x, y], -1)


@dataclass
class BEVEncoderConfig:
    """BEV encoder sizes (``paper`` = ``bevad-reference.md`` section 2).

    Args:
        embed_dim: C, BEV width (also the image neck's output).
        ffn_dim: hidden width of the FFN.
        num_layers: encoder layers.
        num_heads: heads of both attentions.
        num_points: sampling points per head in the spatial cross-attention (split over the
            pillar anchors).
        tsa_points: sampling points per head and map in the temporal self-attention.
        num_pillar_points: anchors per pillar, evenly spaced in ``z_range``.
        bev_height: grid rows H.
        bev_width: grid columns W.
        x_range: metres covered along ego x.
        y_range: metres covered along ego y.
        z_range: pillar heights (ego z).
        dropout: dropout after the attentions.
        ffn_dropout: dropout inside the FFN.
        use_dynamics: add the ego-dynamics MLP to the queries.
        mask_unseen: zero the cells no camera sees.
    """

    embed_dim: int = 256
    ffn_dim: int = 512
    num_layers: int = 3
    num_heads: int = 8
    num_points: int = 8
    tsa_points: int = 8
    num_pillar_points: int = 4
    bev_height: int = 100
    bev_width: int = 100
    x_range: tuple[float, float] = (-40.0, 40.0)
    y_range: tuple[float, float] = (-40.0, 40.0)
    z_range: tuple[float, float] = (-2.0, 6.0)
    dropout: float = 0.1
    ffn_dropout: float = 0.2
    use_dynamics: bool = True
    mask_unseen: bool = True

    def __post_init__(self) -> None:
        if self.embed_dim % self.num_heads:
            raise ValueError(
                f"BEVEncoderConfig.embed_dim ({self.embed_dim}) must be divisible by num_heads ({self.num_heads})"
            )
        if self.num_points % self.num_pillar_points:
            raise ValueError(
                f"BEVEncoderConfig.num_points ({self.num_points}) must be a multiple of "
                f"num_pillar_points ({self.num_pillar_points})"
            )
        for name in ("x_range", "y_range", "z_range"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(
                    f"BEVEncoderConfig.{name} must be (low, high) with low < high, got {(lo, hi)}"
                )

    @property
    def grid(self) -> BEVGrid:
        """The :class:`BEVGrid` of this config."""
        return BEVGrid(self.bev_height, self.bev_width, tuple(self.x_range), tuple(self.y_range))

    @classmethod
    def tiny(cls, **overrides) -> BEVEncoderConfig:
        """64 wide, 2 layers, 4 heads, 4 points, 32 x 32 cells over +-32 m (2 m cells)."""
        base = dict(
            embed_dim=64,
            ffn_dim=128,
            num_layers=2,
            num_heads=4,
            num_points=4,
            tsa_points=4,
            bev_height=32,
            bev_width=32,
            x_range=(-32.0, 32.0),
            y_range=(-32.0, 32.0),
            dropout=0.0,
            ffn_dropout=0.0,
        )
        return cls(**{**base, **overrides})

    @classmethod
    def paper(cls, **overrides) -> BEVEncoderConfig:
        """BevAD-M: 256 wide, FFN 512, 3 layers, 8 heads, 8 points, 100 x 100 over +-40 m."""
        return cls(**overrides)

    @classmethod
    def low_res(cls, **overrides) -> BEVEncoderConfig:
        """The paper's "low-res BEV" ablation: a native 25 x 25 grid over +-40 m (3.2 m cells)."""
        return cls(**{"bev_height": 25, "bev_width": 25, **overrides})


def ego_dynamics(td: TensorDictBase, keys: Any = None) -> torch.Tensor:
    """``[..., 12]`` ego-dynamics vector: speed, velocity, acceleration, yaw rate, command.

    ``keys``: an object with ``ego_speed``, ``ego_velocity``, ``ego_acceleration``,
    ``ego_yaw_rate`` and ``command`` key attributes (a module's ``tensor_keys``; None: the
    contract's keys).
    """
    k = keys or BEVEncoderModule._AcceptedKeys()
    parts = [
        td.get(k.ego_speed),
        td.get(k.ego_velocity),
        td.get(k.ego_acceleration),
        td.get(k.ego_yaw_rate),
        td.get(k.command).float(),
    ]
    return torch.cat([p.float() for p in parts], -1)


class TemporalSelfAttention(nn.Module):
    """Deformable attention from BEV queries into ``[previous BEV, current queries]``."""

    def __init__(self, cfg: BEVEncoderConfig):
        super().__init__()
        c = cfg.embed_dim
        self.attn = DeformableAttention(
            c,
            cfg.num_heads,
            num_levels=2,
            num_points=cfg.tsa_points,
            query_dim=2 * c,
            softmax="per_level",
        )
        self.dropout = nn.Dropout(cfg.dropout)
        self.shape = (cfg.bev_height, cfg.bev_width)

    def forward(
        self, query: torch.Tensor, pos: torch.Tensor, prev: torch.Tensor, ref: torch.Tensor
    ) -> torch.Tensor:
        """``query``/``prev`` ``[B, Q, C]``, ``pos`` ``[Q, C]``, ``ref`` ``[Q, 2]`` -> ``[B, Q, C]``."""
        b, q, c = query.shape
        h, w = self.shape
        maps = [t.transpose(1, 2).reshape(b, c, h, w) for t in (prev, query)]
        refs = ref.view(1, q, 1, 1, 2).expand(b, q, 2, 1, 2)
        out = self.attn(torch.cat([query + pos, prev], -1), refs, maps)
        return query + self.dropout(out)


class SpatialCrossAttention(nn.Module):
    """BEVFormer's spatial cross-attention: pillar anchors projected into every camera."""

    def __init__(self, cfg: BEVEncoderConfig):
        super().__init__()
        self.attn = DeformableAttention(
            cfg.embed_dim, cfg.num_heads, num_levels=1, num_points=cfg.num_points
        )
        self.dropout = nn.Dropout(cfg.dropout)
        self.rebatch = True  # False: every camera processes every query (same result, slower)

    def forward(
        self,
        query: torch.Tensor,
        pos: torch.Tensor,
        features: torch.Tensor,
        anchors: torch.Tensor,
        anchor_valid: torch.Tensor,
    ) -> torch.Tensor:
        """Sample image features for every query.

        Args:
            query: ``[B, Q, C]``.
            pos: ``[Q, C]`` positional embedding.
            features: ``[B, N, C, h, w]`` image features.
            anchors: ``[B, N, Q, D, 2]`` normalised image ``(u, v)`` of the pillar anchors.
            anchor_valid: ``[B, N, Q, D]`` anchor in front of camera n and inside its image.

        Returns:
            ``[B, Q, C]`` (residual added).
        """
        b, n, c, h, w = features.shape
        q, d = anchors.shape[2], anchors.shape[3]
        offsets, weights = self.attn.offsets_and_weights(query + pos, [(h, w)])
        m, p = offsets.shape[2], offsets.shape[4]
        hit = anchor_valid.any(-1)  # [B, N, Q]
        if self.rebatch:
            # BEVFormer's rebatching: each camera only processes the queries it sees (about a
            # quarter of the grid for a 6-camera rig), padded to the largest count.
            length = max(int(hit.sum(-1).max()), 1)
            order = torch.argsort((~hit).to(torch.uint8), dim=-1, stable=True)[..., :length]
            taken = torch.gather(hit, 2, order)  # [B, N, L]; False = padding
        else:
            length = q
            order = torch.arange(q, device=query.device).expand(b, n, q)
            taken = hit

        def pick(t: torch.Tensor, shared: bool = False) -> torch.Tensor:
            """``[B, N, Q, ...]`` (or ``[B, Q, ...]`` if shared by the cameras) -> ``[B, N, L, ...]``."""
            if shared:
                t = t.unsqueeze(1).expand(b, n, *t.shape[1:])
            idx = order.view(b, n, length, *([1] * (t.dim() - 3))).expand(
                b, n, length, *t.shape[3:]
            )
            return torch.gather(t, 2, idx)

        sel_offsets = pick(offsets, shared=True).reshape(b * n, length, m, 1, p, 2)
        locations = add_offsets(pick(anchors).reshape(b * n, length, 1, d, 2), sel_offsets)
        keep = pick(anchor_valid) & taken.unsqueeze(-1)  # [B, N, L, D]
        keep = keep.view(b, n, length, 1, 1, 1, d).expand(b, n, length, 1, 1, p // d, d)
        sel_weights = pick(weights, shared=True) * keep.reshape(b, n, length, 1, 1, p).to(
            weights.dtype
        )
        value = self.attn.split_heads(features.reshape(b * n, c, h, w))
        sampled = deformable_sample([value], locations, sel_weights.reshape(b * n, length, m, 1, p))
        sampled = sampled.view(b, n, length, c) * taken.unsqueeze(-1).to(sampled.dtype)
        index = order.reshape(b, n * length, 1).expand(b, n * length, c)
        summed = torch.zeros_like(query).scatter_add(1, index, sampled.reshape(b, n * length, c))
        count = hit.sum(1).clamp(min=1).unsqueeze(-1).to(summed.dtype)
        return query + self.dropout(self.attn.output_proj(summed / count))


class BEVEncoderLayer(nn.Module):
    """Temporal self-attn -> norm -> spatial cross-attn -> norm -> FFN -> norm."""

    def __init__(self, cfg: BEVEncoderConfig):
        super().__init__()
        c = cfg.embed_dim
        self.temporal = TemporalSelfAttention(cfg)
        self.spatial = SpatialCrossAttention(cfg)
        self.ffn = nn.Sequential(
            nn.Linear(c, cfg.ffn_dim),
            nn.ReLU(inplace=True),
            nn.Dropout(cfg.ffn_dropout),
            nn.Linear(cfg.ffn_dim, c),
            nn.Dropout(cfg.ffn_dropout),
        )
        self.norms = nn.ModuleList(nn.LayerNorm(c) for _ in range(3))

    def forward(self, x, pos, prev, ref, features, anchors, anchor_valid):
        x = self.norms[0](self.temporal(x, pos, prev, ref))
        x = self.norms[1](self.spatial(x, pos, features, anchors, anchor_valid))
        return self.norms[2](x + self.ffn(x))


class BEVEncoder(nn.Module):
    """Lift multi-camera features into a BEV grid, fused with the previous BEV.

    Args:
        cfg: sizes and ranges.
    """

    def __init__(self, cfg: BEVEncoderConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.grid
        h, w, c = cfg.bev_height, cfg.bev_width, cfg.embed_dim
        self.queries = nn.Embedding(h * w, c)
        self.row_embed = nn.Embedding(h, c // 2)
        self.col_embed = nn.Embedding(w, c - c // 2)
        self.dynamics_mlp = (
            nn.Sequential(
                nn.Linear(DYNAMICS_DIM, 128),
                nn.ReLU(inplace=True),
                nn.Linear(128, c),
                nn.ReLU(inplace=True),
                nn.LayerNorm(c),
            )
            if cfg.use_dynamics
            else None
        )
        self.layers = nn.ModuleList(BEVEncoderLayer(cfg) for _ in range(cfg.num_layers))
        centres = self.grid.cell_centres().view(h * w, 1, 2)
        z0, z1 = cfg.z_range
        d = cfg.num_pillar_points
        z = z0 + (torch.arange(d, dtype=torch.float32) + 0.5) * (z1 - z0) / d
        pillars = torch.cat([centres.expand(-1, d, -1), z.view(1, d, 1).expand(h * w, -1, -1)], -1)
        self.register_buffer("pillars", pillars, persistent=False)  # [Q, D, 3] ego frame
        self.register_buffer("ref_2d", self.grid.ego_to_normalized(centres[:, 0]), persistent=False)

    def positions(self) -> torch.Tensor:
        """``[Q, C]`` learned positional embedding (row half, column half)."""
        h, w = self.cfg.bev_height, self.cfg.bev_width
        rows = self.row_embed.weight.unsqueeze(1).expand(h, w, -1)
        cols = self.col_embed.weight.unsqueeze(0).expand(h, w, -1)
        return torch.cat([rows, cols], -1).reshape(h * w, -1)

    def project_pillars(
        self, intrinsics: torch.Tensor, cam2ego: torch.Tensor, image_size: tuple[int, int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Pillar anchors in every camera.

        Args:
            intrinsics: ``[B, N, 3, 3]`` for images of ``image_size``.
            cam2ego: ``[B, N, 4, 4]``.
            image_size: ``(H, W)`` of the images the intrinsics belong to.

        Returns:
            ``(uv [B, N, Q, D, 2] normalised to [0, 1], valid [B, N, Q, D])``.
        """
        q, d, _ = self.pillars.shape
        b, n = intrinsics.shape[:2]
        pts = self.pillars.reshape(1, 1, q * d, 3)
        uv, _, in_front = project_points(pts, intrinsics.float(), cam2ego.float())
        uv = pixels_to_unit(uv, image_size[1], image_size[0])  # OpenCV pixel centres -> [0, 1]
        inside = (uv >= 0).all(-1) & (uv <= 1).all(-1)
        valid = in_front & inside
        uv = torch.where(valid.unsqueeze(-1), uv, torch.full_like(uv, -2.0))  # far outside: reads 0
        return uv.view(b, n, q, d, 2), valid.view(b, n, q, d)

    def forward(
        self,
        features: torch.Tensor,
        intrinsics: torch.Tensor,
        cam2ego: torch.Tensor,
        *,
        image_size: tuple[int, int],
        dynamics: torch.Tensor | None = None,
        prev_bev: torch.Tensor | None = None,
        prev_valid: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Build the BEV of one frame.

        Args:
            features: ``[B, N, C, h, w]`` image features.
            intrinsics: ``[B, N, 3, 3]``.
            cam2ego: ``[B, N, 4, 4]``.

        Keyword Args:
            image_size: ``(H, W)`` of the images ``intrinsics`` refer to.
            dynamics: ``[B, 12]`` from :func:`ego_dynamics` (required when ``use_dynamics``).
            prev_bev: ``[B, C, H_bev, W_bev]`` previous BEV aligned to the current frame.
            prev_valid: ``[B]`` bool, False where ``prev_bev`` holds no history.

        Returns:
            ``(bev [B, C, H_bev, W_bev], visible [B, H_bev, W_bev])``.
        """
        b = features.shape[0]
        h, w, c = self.cfg.bev_height, self.cfg.bev_width, self.cfg.embed_dim
        x = self.queries.weight.unsqueeze(0).expand(b, -1, -1)
        if self.dynamics_mlp is not None:
            if dynamics is None:
                raise ValueError("BEVEncoder: use_dynamics is on but no dynamics were given")
            x = x + self.dynamics_mlp(dynamics.to(x.dtype)).unsqueeze(1)
        pos = self.positions()
        anchors, anchor_valid = self.project_pillars(intrinsics, cam2ego, image_size)
        prev = None
        if prev_bev is not None:
            prev = prev_bev.flatten(2).transpose(1, 2).to(x.dtype)
            if prev_valid is not None:
                keep = prev_valid.view(b, 1, 1)
        for layer in self.layers:
            if prev is None:
                layer_prev = x
            elif prev_valid is None:
                layer_prev = prev
            else:
                layer_prev = torch.where(keep, prev, x)  # no history: the queries stand in
            x = layer(x, pos, layer_prev, self.ref_2d, features, anchors, anchor_valid)
        visible = anchor_valid.any(-1).any(1)  # [B, Q]
        if self.cfg.mask_unseen:
            x = x * visible.unsqueeze(-1).to(x.dtype)
        return x.transpose(1, 2).reshape(b, c, h, w), visible.view(b, h, w)


class BEVEncoderModule(AcceptedKeysMixin, TensorDictModuleBase):
    """Reads image features, calibration, ego state (and the aligned previous BEV); writes the BEV.

    Any leading batch dims are flattened: frames are independent here, the temporal link comes
    from ``bev.prev_features`` (written by :class:`bevad.modules.memory.BEVMemory`).

    Args:
        encoder: the :class:`BEVEncoder`.

    Keyword Args:
        num_cameras: expected N_cam (contract check; None = take it from the data).
        image_size: ``(H, W)`` used when ``obs.images`` is absent; otherwise its shape is used.
        validate_inputs: check the keys read against the contract on every call.

    Keys are renamed with ``set_keys`` (names: the fields of ``_AcceptedKeys``); a renamed
    observation key is still checked against the contract's spec of the key it replaces.
    """

    def __init__(
        self,
        encoder: BEVEncoder,
        *,
        num_cameras: int | None = None,
        image_size: tuple[int, int] | None = None,
        validate_inputs: bool = True,
    ):
        super().__init__()
        self.encoder = encoder
        self.num_cameras, self.image_size, self.validate_inputs = (
            num_cameras,
            image_size,
            validate_inputs,
        )
        self._init_keys()

    @dataclass
    class _AcceptedKeys:
        image_features: str | tuple = K.IMAGE_FEATURES
        intrinsics: str | tuple = K.OBS_INTRINSICS
        cam2ego: str | tuple = K.OBS_CAM2EGO
        ego_speed: str | tuple = K.OBS_EGO_SPEED
        ego_velocity: str | tuple = K.OBS_EGO_VELOCITY
        ego_acceleration: str | tuple = K.OBS_EGO_ACCELERATION
        ego_yaw_rate: str | tuple = K.OBS_EGO_YAW_RATE
        command: str | tuple = K.OBS_COMMAND
        images: str | tuple = K.OBS_IMAGES  # read for its size only, when present
        prev_features: str | tuple = K.BEV_PREV_FEATURES
        prev_valid: str | tuple = K.BEV_PREV_VALID
        bev: str | tuple = K.BEV_FEATURES
        visible: str | tuple = K.BEV_VISIBLE

    #: the accepted names read as inputs (``in_keys``), in order
    _INPUTS = (
        "image_features", "intrinsics", "cam2ego", "ego_speed", "ego_velocity",
        "ego_acceleration", "ego_yaw_rate", "command",
    )  # fmt: skip

    def _refresh_keys(self) -> None:
        k = self.tensor_keys
        self.in_keys = [getattr(k, name) for name in self._INPUTS]
        self.out_keys = [k.bev, k.visible]
        defaults = self._AcceptedKeys()
        # contract key -> the key read instead (the contract check validates renamed keys)
        self._renamed = {
            getattr(defaults, f.name): getattr(k, f.name) for f in dataclasses.fields(defaults)
        }

    def _image_size(self, td: TensorDictBase) -> tuple[int, int]:
        images = td.get(self.tensor_keys.images, None)
        if images is not None:
            return int(images.shape[-2]), int(images.shape[-1])
        if self.image_size is None:
            raise ContractError(
                [f"{K.key_name(self.tensor_keys.images)}: missing (needed for the image size)"],
                type(self).__name__,
            )
        return tuple(self.image_size)

    def check_inputs(
        self, td: TensorDictBase, image_size: tuple[int, int], *, features: bool = True
    ) -> None:
        """Raise one contract error naming every bad key this module reads.

        Args:
            td: the input.
            image_size: ``(H, W)`` the intrinsics refer to.

        Keyword Args:
            features: also check ``image.features`` (off when checking a snippet before the
                image encoder ran).
        """
        k = self.tensor_keys
        feats = td.get(k.image_features, None) if features else None
        n = self.num_cameras or (feats.shape[-4] if feats is not None and feats.dim() >= 4 else 1)
        if not features and self.num_cameras is None:
            n = int(td.get(k.cam2ego).shape[-3]) if k.cam2ego in td.keys(True) else 1
        # contract keys of the observation inputs (the check reads their renamed keys)
        defaults = self._AcceptedKeys()
        keys = [getattr(defaults, name) for name in self._INPUTS if name != "image_features"]
        if self.num_cameras is not None and k.images in td.keys(True):
            keys.append(K.OBS_IMAGES)
        problems = []
        c = self.encoder.cfg.embed_dim
        name = K.key_name(k.image_features)
        if not features:
            pass
        elif feats is None:
            problems.append(f"{name}: missing (run the image encoder first)")
        elif feats.dim() < 4 or feats.shape[-4] != n or feats.shape[-3] != c:
            problems.append(f"{name}: shape {list(feats.shape)}, expected [..., {n}, {c}, h, w]")
        check_observation(
            td,
            keys,
            num_cameras=n,
            image_size=image_size,
            where=type(self).__name__,
            extra_problems=problems,
            names=self._renamed,
        )

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """Write ``bev.features`` and ``bev.visible`` into ``td``."""
        image_size = self._image_size(td)
        if self.validate_inputs:
            self.check_inputs(td, image_size)
        lead, k = td.batch_size, self.tensor_keys
        feats = td.get(k.image_features)
        flat = lambda t: t.reshape(-1, *t.shape[len(lead) :])  # noqa: E731
        prev, prev_valid = td.get(k.prev_features, None), td.get(k.prev_valid, None)
        bev, visible = self.encoder(
            flat(feats),
            flat(td.get(k.intrinsics)),
            flat(td.get(k.cam2ego)),
            image_size=image_size,
            dynamics=flat(ego_dynamics(td, k)) if self.encoder.cfg.use_dynamics else None,
            prev_bev=None if prev is None else flat(prev),
            prev_valid=None if prev_valid is None else flat(prev_valid).reshape(-1),
        )
        td.set(k.bev, bev.view(*lead, *bev.shape[1:]))
        td.set(k.visible, visible.view(*lead, *visible.shape[1:]))
        return td
