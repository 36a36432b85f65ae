"""The auxiliary BEV map head: per-pixel drivable area and lane centrelines from ``bev.features``.

A small convolutional decoder (two 3x3 convolutions, a 1x1 to the two layers of
:data:`bevad.world.bev_raster.LAYERS`, bilinear upsampling by ``scale``) trained with a
per-pixel BCE (``loss_map`` in :class:`bevad.modules.losses.BevADLoss`) against ``target.map``
(:class:`bevad.data.map_targets.MapTargets`). Its job is the gradient it sends into the BEV
encoder: a BEV supervised by boxes alone does not place the lanes (issue 13's probe), and the
planner reads its lanes from the BEV. Off in the paper configs (``MapConfig.enabled``).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from bevad.modules.configuration_bevad import MapConfig
    >>> module = MapModule(MapHead(MapConfig(enabled=True), bev_channels=16))
    >>> td = TensorDict({K.BEV_FEATURES: torch.randn(2, 3, 16, 8, 8)}, [2, 3])
    >>> module(td)[K.MAP_LOGITS].shape
    torch.Size([2, 3, 2, 16, 16])
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torch.nn import functional as F

from bevad.modules._checks import check_bev_features
from bevad.modules.configuration_bevad import MapConfig
from tensordict_specs import keys as K
from tensordict_specs.accepted_keys import AcceptedKeysMixin
from tensordict_specs.validate import ContractError

__all__ = ["MAP_LAYERS", "MapHead", "MapModule", "map_loss"]

#: output layers, in order (as :data:`bevad.world.bev_raster.LAYERS`)
MAP_LAYERS = ("drivable", "centerline")


class MapHead(nn.Module):
    """``[N, C, H, W]`` BEV features -> ``[N, 2, H*scale, W*scale]`` logits."""

    def __init__(self, cfg: MapConfig, bev_channels: int):
        super().__init__()
        self.cfg = cfg
        self.body = nn.Sequential(
            nn.Conv2d(bev_channels, cfg.hidden, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(cfg.hidden, cfg.hidden, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(cfg.hidden, len(MAP_LAYERS), 1),
        )  # fmt: skip

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        x = self.body(bev)
        if self.cfg.scale > 1:
            x = F.interpolate(x, scale_factor=self.cfg.scale, mode="bilinear", align_corners=False)
        return x


class MapModule(AcceptedKeysMixin, TensorDictModuleBase):
    """TensorDict wrapper of :class:`MapHead`: ``bev.features`` -> ``map.logits`` (any leading
    batch dims). Keys are renamed with ``set_keys``."""

    @dataclass
    class _AcceptedKeys:
        bev: str | tuple = K.BEV_FEATURES
        logits: str | tuple = K.MAP_LOGITS

    def __init__(self, head: MapHead):
        super().__init__()
        self.head = head
        self._init_keys()

    def _refresh_keys(self) -> None:
        self.in_keys = [self.tensor_keys.bev]
        self.out_keys = [self.tensor_keys.logits]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        k, lead = self.tensor_keys, td.batch_size
        bev = check_bev_features(td, k.bev, self.head.body[0].in_channels, "MapModule")
        logits = self.head(bev.reshape(-1, *bev.shape[-3:]))
        td.set(k.logits, logits.reshape(*lead, *logits.shape[-3:]))
        return td


def map_loss(logits: torch.Tensor, target: torch.Tensor, cfg: MapConfig) -> torch.Tensor:
    """Per-pixel BCE of ``[..., 2, h, w]`` logits against the bool target, averaged over pixels,
    summed over the two layers, positives weighted by ``cfg.pos_weight``, times ``cfg.weight``.

    Raises:
        ContractError: when the shapes differ (e.g. the targets' ``scale`` is not the head's).

    Examples:
        >>> cfg = MapConfig(enabled=True, pos_weight=(1.0, 1.0))
        >>> round(map_loss(torch.zeros(1, 2, 4, 4), torch.ones(1, 2, 4, 4, dtype=torch.bool), cfg).item(), 4)
        1.3863
    """
    if logits.shape != target.shape:
        raise ContractError(
            [f"{K.key_name(K.MAP_LOGITS)}: {list(logits.shape)} against {K.key_name(K.TARGET_MAP)} "
             f"{list(target.shape)} (MapConfig.scale must match the targets' scale)"], "map_loss",
        )  # fmt: skip
    pos = torch.tensor(cfg.pos_weight, dtype=logits.dtype, device=logits.device)[:, None, None]
    per_pixel = F.binary_cross_entropy_with_logits(
        logits, target.to(logits.dtype), pos_weight=pos, reduction="none"
    )
    return cfg.weight * per_pixel.mean(dim=(-1, -2)).sum(-1).mean()
