"""Image backbone: a built-in ResNet-style CNN, a registry for others, a 1x1 neck, LoRA.

Reads ``("obs", "images")`` uint8 ``[..., N_cam, 3, H, W]``, writes ``("image", "features")``
float ``[..., N_cam, C, h, w]`` with ``C`` the BEV width and ``h, w = H / stride, W / stride``.

The paper uses RADIO (c-radio_v3-b, loaded through ``torch.hub`` with weights from the network)
plus LoRA. We cannot download, so the default backbone is a small ResNet that needs no weights
(``"resnet"``); a user with weights on disk can pick ``"timm"`` (any ``timm`` model, lazy import,
weights from a local file) or ``"torch_hub"`` (a hub repository already on disk, e.g. a RADIO
checkout) and turn LoRA on. Register more with :func:`register_backbone`.

Examples:
    >>> import torch
    >>> enc = ImageEncoder(BackboneConfig.tiny(), out_dim=32)
    >>> images = torch.randint(0, 256, (2, 6, 3, 64, 128), dtype=torch.uint8)
    >>> enc(images).shape  # [B, N_cam, C, H/16, W/16]
    torch.Size([2, 6, 32, 4, 8])
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from bevad.modules._checks import check_observation
from bevad.modules.lora import apply_lora, lora_parameters
from tensordict_specs import keys as K
from tensordict_specs.accepted_keys import AcceptedKeysMixin

__all__ = [
    "BackboneConfig",
    "BackboneError",
    "ImageEncoder",
    "ImageEncoderModule",
    "LoRAConfig",
    "ResNetBackbone",
    "available_backbones",
    "build_backbone",
    "register_backbone",
]

log = logging.getLogger(__name__)


class BackboneError(ValueError):
    """A backbone cannot be built: unknown name, missing optional package or weights file."""


# --- registry ----------------------------------------------------------------------------------
_REGISTRY: dict[str, Callable[..., nn.Module]] = {}


def register_backbone(name: str) -> Callable[[Callable[..., nn.Module]], Callable[..., nn.Module]]:
    """Decorator: register a factory ``f(**kwargs) -> nn.Module`` under ``name``.

    The module maps ``[B, 3, H, W]`` float images (already normalised) to ``[B, C, h, w]`` and
    has integer attributes ``out_channels`` (C) and ``stride`` (H / h).
    """

    def deco(factory: Callable[..., nn.Module]) -> Callable[..., nn.Module]:
        if name in _REGISTRY:
            raise BackboneError(f"backbone '{name}' is already registered")
        _REGISTRY[name] = factory
        return factory

    return deco


def available_backbones() -> list[str]:
    """Names accepted by :func:`build_backbone`."""
    return sorted(_REGISTRY)


def build_backbone(name: str, **kwargs: Any) -> nn.Module:
    """Build the backbone registered under ``name`` with ``kwargs``.

    Raises:
        BackboneError: for an unknown name (the message lists the registered ones).
    """
    if name not in _REGISTRY:
        raise BackboneError(
            f"unknown backbone '{name}'; registered: {', '.join(available_backbones())}"
        )
    model = _REGISTRY[name](**kwargs)
    for attr in ("out_channels", "stride"):
        if not isinstance(getattr(model, attr, None), int):
            raise BackboneError(f"backbone '{name}' must set an int attribute '{attr}'")
    return model


# --- built-in ResNet ---------------------------------------------------------------------------
def _norm(kind: str, channels: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "group":
        return nn.GroupNorm(min(8, channels), channels)
    raise BackboneError(f"ResNetBackbone: norm must be 'group' or 'batch', got {kind!r}")


class _BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, norm: str):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.norm1 = _norm(norm, cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = _norm(norm, cout)
        self.relu = nn.ReLU(inplace=True)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), _norm(norm, cout)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.down is None else self.down(x)
        out = self.relu(self.norm1(self.conv1(x)))
        return self.relu(self.norm2(self.conv2(out)) + identity)


class ResNetBackbone(nn.Module):
    """A ResNet (basic blocks) cut after the stride-16 stage; random init, no download.

    Stem: 7x7 conv stride 2 + 3x3 max-pool stride 2 (stride 4), then three stages of widths
    ``width * (1, 2, 4)`` at strides 1, 2, 2. GroupNorm by default: BEV training runs at small
    per-step batches (one frame of each stream), where BatchNorm statistics are poor.

    Args:
        width: channels of the first stage (ResNet-18/34 use 64).
        blocks: basic blocks per stage (ResNet-18: 2, 2, 2 for these three stages).
        norm: ``"group"`` or ``"batch"``.

    Examples:
        >>> net = ResNetBackbone(width=8, blocks=(1, 1, 1))
        >>> net(torch.zeros(1, 3, 64, 96)).shape, net.out_channels, net.stride
        (torch.Size([1, 32, 4, 6]), 32, 16)
    """

    def __init__(
        self, width: int = 64, blocks: tuple[int, ...] | list[int] = (2, 2, 2), norm: str = "group"
    ):
        super().__init__()
        if len(blocks) != 3 or min(blocks) < 1:
            raise BackboneError(
                f"ResNetBackbone: blocks must be 3 positive ints, got {list(blocks)}"
            )
        self.stem = nn.Sequential(
            nn.Conv2d(3, width, 7, 2, 3, bias=False),
            _norm(norm, width),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        stages, cin = [], width
        for i, (n, stride) in enumerate(zip(blocks, (1, 2, 2), strict=True)):
            cout = width * 2**i
            layers = [_BasicBlock(cin, cout, stride, norm)]
            layers += [_BasicBlock(cout, cout, 1, norm) for _ in range(n - 1)]
            stages.append(nn.Sequential(*layers))
            cin = cout
        self.stages = nn.Sequential(*stages)
        self.out_channels, self.stride = cin, 16
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, 3, H, W]`` -> ``[B, 4 * width, H / 16, W / 16]``."""
        return self.stages(self.stem(x))


@register_backbone("resnet")
def _resnet(
    width: int = 64, blocks: tuple[int, ...] | list[int] = (2, 2, 2), norm: str = "group"
) -> nn.Module:
    return ResNetBackbone(width, tuple(blocks), norm)


def _local_weights(path: str | None, what: str) -> dict[str, torch.Tensor] | None:
    if path is None:
        return None
    file = Path(path).expanduser()
    if not file.is_file():
        raise BackboneError(
            f"{what}: weights file not found: {file} (weights load only from a local path)"
        )
    if file.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(file))
    state = torch.load(file, map_location="cpu", weights_only=True)
    return state.get("state_dict", state) if isinstance(state, dict) else state


def _lazy_import(name: str, extra: str) -> Any:
    try:
        return importlib.import_module(name)
    except ImportError as err:
        raise BackboneError(
            f"backbone needs the optional package '{name}': pip install {extra}"
        ) from err


class _TimmFeatures(nn.Module):
    def __init__(self, model: nn.Module, out_channels: int, stride: int):
        super().__init__()
        self.model, self.out_channels, self.stride = model, out_channels, stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x)[-1]


@register_backbone("timm")
def _timm(
    model_name: str, checkpoint_path: str | None = None, out_index: int = 3, **kwargs: Any
) -> nn.Module:
    """Any timm model as a feature extractor; ``out_index`` picks the stage (3 ~ stride 16)."""
    timm = _lazy_import("timm", "timm")
    model = timm.create_model(
        model_name, pretrained=False, features_only=True, out_indices=(out_index,), **kwargs
    )
    state = _local_weights(checkpoint_path, f"timm backbone '{model_name}'")
    if state is not None:
        missing, _ = model.load_state_dict(state, strict=False)
        if missing:
            log.warning(
                "timm backbone %s: %d weights missing from %s",
                model_name,
                len(missing),
                checkpoint_path,
            )
    info = model.feature_info
    return _TimmFeatures(model, int(info.channels()[-1]), int(info.reduction()[-1]))


class _HubFeatures(nn.Module):
    def __init__(self, model: nn.Module, out_channels: int, stride: int, output: str | None):
        super().__init__()
        self.model, self.out_channels, self.stride, self.output = (
            model,
            out_channels,
            stride,
            output,
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.model(x)
        if self.output is not None:  # e.g. RADIO returns (summary, spatial) or a dict
            out = out[int(self.output)] if self.output.isdigit() else out[self.output]
        return out


@register_backbone("torch_hub")
def _torch_hub(
    repo_dir: str,
    model: str,
    out_channels: int,
    stride: int,
    checkpoint_path: str | None = None,
    output: str | None = None,
    **kwargs: Any,
) -> nn.Module:
    """A ``torch.hub`` entry point from a repository already on disk (``source='local'``)."""
    if not Path(repo_dir).expanduser().is_dir():
        raise BackboneError(f"torch_hub backbone: repo_dir {repo_dir} is not a local directory")
    net = torch.hub.load(str(Path(repo_dir).expanduser()), model, source="local", **kwargs)
    state = _local_weights(checkpoint_path, f"torch_hub backbone '{model}'")
    if state is not None:
        net.load_state_dict(state, strict=False)
    return _HubFeatures(net, int(out_channels), int(stride), output)


# --- configs -----------------------------------------------------------------------------------
@dataclass
class LoRAConfig:
    """LoRA on the backbone (paper: r=32, alpha=64, dropout 0.1, lr x 0.1).

    Args:
        enabled: wrap the backbone's linear/conv layers and freeze their weights.
        r: rank.
        alpha: scaling numerator.
        dropout: adapter input dropout.
        lr_multiplier: the recipe multiplies the backbone learning rate by this.
    """

    enabled: bool = False
    r: int = 32
    alpha: float = 64.0
    dropout: float = 0.1
    lr_multiplier: float = 0.1


@dataclass
class BackboneConfig:
    """Image backbone, normalisation, and LoRA.

    Args:
        name: a registered backbone (``"resnet"``, ``"timm"``, ``"torch_hub"``, or your own).
        kwargs: arguments of that backbone's factory (e.g. ``width``, ``blocks`` for resnet;
            ``model_name``, ``checkpoint_path`` for timm).
        mean: per-channel mean of images in [0, 1] (ImageNet by default).
        std: per-channel std.
        lora: adapter settings.
    """

    name: str = "resnet"
    kwargs: dict[str, Any] = field(default_factory=lambda: {"width": 64, "blocks": [2, 2, 2]})
    mean: list[float] = field(default_factory=lambda: [0.485, 0.456, 0.406])
    std: list[float] = field(default_factory=lambda: [0.229, 0.224, 0.225])
    lora: LoRAConfig = field(default_factory=LoRAConfig)

    def __post_init__(self) -> None:
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            raise ValueError(
                f"BackboneConfig.mean/std must be 3 values (std > 0), got {self.mean}, {self.std}"
            )

    @classmethod
    def tiny(cls) -> BackboneConfig:
        """A 16-wide, one-block-per-stage ResNet (about 0.2 M parameters)."""
        return cls(kwargs={"width": 16, "blocks": [1, 1, 1]})

    @classmethod
    def paper(cls) -> BackboneConfig:
        """ResNet-18-like trunk to stride 16 (the paper's RADIO needs downloaded weights).

        LoRA stays off because the built-in CNN starts from random weights; with a pretrained
        ``timm``/``torch_hub`` backbone set ``lora.enabled=true`` (r=32, alpha=64 as the paper).
        """
        return cls(kwargs={"width": 64, "blocks": [2, 2, 2]})


# --- the module --------------------------------------------------------------------------------
class ImageEncoder(nn.Module):
    """Normalise uint8 images, run the backbone per camera, project to ``out_dim`` (1x1 neck).

    Args:
        cfg: backbone settings.
        out_dim: C of the output features (the BEV width).
    """

    def __init__(self, cfg: BackboneConfig, out_dim: int):
        super().__init__()
        self.cfg = cfg
        self.backbone = build_backbone(cfg.name, **cfg.kwargs)
        if cfg.lora.enabled:
            apply_lora(self.backbone, cfg.lora.r, cfg.lora.alpha, cfg.lora.dropout)
        self.neck = nn.Conv2d(self.backbone.out_channels, out_dim, 1)
        self.register_buffer(
            "mean", torch.tensor(cfg.mean).view(1, 3, 1, 1) * 255.0, persistent=False
        )
        self.register_buffer(
            "std", torch.tensor(cfg.std).view(1, 3, 1, 1) * 255.0, persistent=False
        )
        self.stride = self.backbone.stride

    def backbone_parameters(self) -> Iterator[nn.Parameter]:
        """Trainable backbone weights (the LoRA adapters when LoRA is on): lr x multiplier."""
        if self.cfg.lora.enabled:
            yield from lora_parameters(self.backbone)
        else:
            yield from (p for p in self.backbone.parameters() if p.requires_grad)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Encode every camera.

        Args:
            images: uint8 (or float in [0, 255]) ``[..., N_cam, 3, H, W]``.

        Returns:
            ``[..., N_cam, out_dim, H / stride, W / stride]``.
        """
        lead = images.shape[:-3]
        x = images.reshape(-1, *images.shape[-3:]).to(self.mean.dtype)
        x = (x - self.mean) / self.std
        feats = self.neck(self.backbone(x))
        return feats.view(*lead, *feats.shape[1:])


class ImageEncoderModule(AcceptedKeysMixin, TensorDictModuleBase):
    """Reads ``obs.images`` uint8 ``[..., N_cam, 3, H, W]``, writes ``image.features``.

    Keys are renamed with ``set_keys(images=..., image_features=...)``.

    Args:
        encoder: the :class:`ImageEncoder`.

    Keyword Args:
        num_cameras: expected N_cam (checked with the contract validator; None = any).
        image_size: expected ``(H, W)`` (None = any).
        validate_inputs: check the input key against the contract on every call.

    Examples:
        >>> from tensordict import TensorDict
        >>> m = ImageEncoderModule(ImageEncoder(BackboneConfig.tiny(), 32), num_cameras=6, image_size=(64, 128))
        >>> td = TensorDict({K.OBS_IMAGES: torch.zeros(2, 6, 3, 64, 128, dtype=torch.uint8)}, [2])
        >>> m(td)[K.IMAGE_FEATURES].shape
        torch.Size([2, 6, 32, 4, 8])
    """

    def __init__(
        self,
        encoder: ImageEncoder,
        *,
        num_cameras: int | None = None,
        image_size: tuple[int, int] | None = None,
        validate_inputs: bool = True,
    ):
        super().__init__()
        self.encoder = encoder
        self.num_cameras, self.image_size = num_cameras, image_size
        self.validate_inputs = validate_inputs
        self._init_keys()

    @dataclass
    class _AcceptedKeys:
        images: str | tuple = K.OBS_IMAGES
        image_features: str | tuple = K.IMAGE_FEATURES

    def _refresh_keys(self) -> None:
        self.in_keys = [self.tensor_keys.images]
        self.out_keys = [self.tensor_keys.image_features]

    def check_inputs(self, td: TensorDictBase) -> None:
        """Raise the contract error naming ``obs.images`` if it is missing or misshapen."""
        if not self.validate_inputs:
            return
        key = self.tensor_keys.images
        images = td.get(key, None)
        n = self.num_cameras or (
            images.shape[-4] if images is not None and images.dim() >= 4 else 1
        )
        h, w = self.image_size or (
            tuple(images.shape[-2:]) if images is not None and images.dim() >= 2 else (1, 1)
        )
        check_observation(
            td,
            [K.OBS_IMAGES],
            num_cameras=n,
            image_size=(h, w),
            where=type(self).__name__,
            names={K.OBS_IMAGES: key},
        )

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """Write ``image.features`` ``[..., N_cam, C, h, w]`` into ``td``."""
        self.check_inputs(td)
        k = self.tensor_keys
        td.set(k.image_features, self.encoder(td.get(k.images)))
        return td
