"""Low-rank adapters (LoRA, Hu et al. 2022) for ``nn.Linear`` and ``nn.Conv2d`` layers.

A wrapped layer computes ``base(x) + (alpha / r) * B(A(dropout(x)))`` with the base weights
frozen. ``B`` starts at zero, so a fresh adapter leaves the model unchanged. The paper fine-tunes
RADIO with LoRA r=32, alpha=64, dropout 0.1 on all linear layers, and gives the adapter weights
0.1 x the learning rate of the rest (``bevad-reference.md`` section 2): pass
:func:`lora_parameters` to their own optimizer group.

We write the adapter ourselves instead of using ``peft``: ``peft`` targets transformers-style
models by module name, has no conv support for arbitrary models in the version the reference
pins, and would be a heavy dependency for about 100 lines.

Examples:
    >>> import torch
    >>> from torch import nn
    >>> net = nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 2))
    >>> x = torch.randn(3, 4)
    >>> before = net(x)
    >>> _ = apply_lora(net, r=2, alpha=4)
    >>> torch.equal(net(x), before)  # B is zero-initialised: identity at start
    True
    >>> sorted(n for n, p in net.named_parameters() if p.requires_grad)
    ['0.lora_A.weight', '0.lora_B.weight', '2.lora_A.weight', '2.lora_B.weight']
"""

from __future__ import annotations

import abc
import math
from collections.abc import Iterator, Sequence

import torch
from torch import nn

__all__ = [
    "LoRAConv2d",
    "LoRALinear",
    "apply_lora",
    "lora_parameters",
    "merge_lora",
    "unmerge_lora",
]


class _LoRABase(nn.Module, abc.ABC):
    """Shared bookkeeping: frozen base, scaling, merged flag."""

    base: nn.Module
    lora_A: nn.Module
    lora_B: nn.Module

    def _setup(self, base: nn.Module, r: int, alpha: float, dropout: float) -> None:
        if r <= 0:
            raise ValueError(f"LoRA rank r must be a positive int, got {r!r}")
        self.base = base
        for p in self.base.parameters():
            p.requires_grad_(False)
        self.r, self.alpha = r, alpha
        self.scaling = alpha / r
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.merged = False

    def _reset_lora(self) -> None:
        # A like nn.Linear's default (Kaiming uniform), B zero: the update starts at zero.
        nn.init.kaiming_uniform_(self.lora_A.weight, a=math.sqrt(5))
        nn.init.zeros_(self.lora_B.weight)

    @abc.abstractmethod
    def delta_weight(self) -> torch.Tensor:
        """The low-rank update ``scaling * B @ A`` shaped like the base weight."""
        ...

    @torch.no_grad()
    def merge(self) -> None:
        """Fold the update into the base weight (faster inference); idempotent."""
        if not self.merged:
            self.base.weight += self.delta_weight().to(self.base.weight.dtype)
            self.merged = True

    @torch.no_grad()
    def unmerge(self) -> None:
        """Undo :meth:`merge`; idempotent."""
        if self.merged:
            self.base.weight -= self.delta_weight().to(self.base.weight.dtype)
            self.merged = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``base(x) + scaling * B(A(dropout(x)))`` (just ``base(x)`` when merged)."""
        out = self.base(x)
        if self.merged:
            return out
        return out + self.scaling * self.lora_B(self.lora_A(self.dropout(x)))


class LoRALinear(_LoRABase):
    """LoRA around an ``nn.Linear``: ``A`` is ``in -> r``, ``B`` is ``r -> out``.

    Args:
        base: the layer to adapt (its parameters are frozen).
        r: rank.
        alpha: the update is scaled by ``alpha / r``.
        dropout: dropout on the adapter's input.
    """

    def __init__(self, base: nn.Linear, r: int, alpha: float, dropout: float = 0.0):
        super().__init__()
        self._setup(base, r, alpha, dropout)
        device, dtype = base.weight.device, base.weight.dtype
        self.lora_A = nn.Linear(base.in_features, r, bias=False, device=device, dtype=dtype)
        self.lora_B = nn.Linear(r, base.out_features, bias=False, device=device, dtype=dtype)
        self._reset_lora()

    def delta_weight(self) -> torch.Tensor:
        """``[out, in]`` update."""
        return self.scaling * self.lora_B.weight @ self.lora_A.weight


class LoRAConv2d(_LoRABase):
    """LoRA around an ``nn.Conv2d``: ``A`` has the base kernel and ``r`` outputs, ``B`` is 1x1.

    Args:
        base: the conv to adapt (``groups`` must be 1; its parameters are frozen).
        r: rank.
        alpha: the update is scaled by ``alpha / r``.
        dropout: dropout on the adapter's input.
    """

    def __init__(self, base: nn.Conv2d, r: int, alpha: float, dropout: float = 0.0):
        super().__init__()
        if base.groups != 1:
            raise ValueError(f"LoRAConv2d supports groups=1 convs only, got groups={base.groups}")
        self._setup(base, r, alpha, dropout)
        device, dtype = base.weight.device, base.weight.dtype
        self.lora_A = nn.Conv2d(
            base.in_channels,
            r,
            base.kernel_size,
            stride=base.stride,
            padding=base.padding,
            dilation=base.dilation,
            padding_mode=base.padding_mode,
            bias=False,
            device=device,
            dtype=dtype,
        )
        self.lora_B = nn.Conv2d(r, base.out_channels, 1, bias=False, device=device, dtype=dtype)
        self._reset_lora()

    def delta_weight(self) -> torch.Tensor:
        """``[out, in, kh, kw]`` update: B (1x1) composed with A."""
        return self.scaling * torch.einsum(
            "or,rikl->oikl", self.lora_B.weight[:, :, 0, 0], self.lora_A.weight
        )


_WRAPPERS = {nn.Linear: LoRALinear, nn.Conv2d: LoRAConv2d}


def apply_lora(
    module: nn.Module,
    r: int,
    alpha: float,
    dropout: float = 0.0,
    target: Sequence[type[nn.Module]] = (nn.Linear, nn.Conv2d),
    *,
    exclude: Sequence[str] = (),
) -> nn.Module:
    """Freeze ``module`` and wrap its linear / conv layers with LoRA adapters, in place.

    Args:
        module: the model to adapt (e.g. an image backbone).
        r: rank of every adapter.
        alpha: scaling numerator (update scaled by ``alpha / r``).
        dropout: dropout on the adapters' inputs.
        target: layer types to wrap, a subset of ``(nn.Linear, nn.Conv2d)``.

    Keyword Args:
        exclude: qualified names of submodules to leave unwrapped (still frozen).

    Returns:
        ``module`` itself; only the adapter weights require grad afterwards.

    Raises:
        ValueError: on an unsupported target type or when nothing was wrapped.
    """
    target = tuple(target)
    for t in target:
        if t not in _WRAPPERS:
            raise ValueError(
                f"apply_lora: unsupported target {t.__name__}; use nn.Linear or nn.Conv2d"
            )
    for p in module.parameters():
        p.requires_grad_(False)
    replaced = 0
    for name, child in list(module.named_modules()):
        if name in exclude or isinstance(child, _LoRABase):
            continue
        for child_name, leaf in list(child.named_children()):
            full = f"{name}.{child_name}" if name else child_name
            if full in exclude or isinstance(child, _LoRABase):
                continue
            wrapper = _WRAPPERS.get(type(leaf))
            if wrapper is None or type(leaf) not in target:
                continue
            if isinstance(leaf, nn.Conv2d) and leaf.groups != 1:
                continue  # depthwise / grouped convs stay frozen
            setattr(child, child_name, wrapper(leaf, r, alpha, dropout))
            replaced += 1
    if replaced == 0:
        raise ValueError(
            f"apply_lora: no layer of type {[t.__name__ for t in target]} found in "
            f"{type(module).__name__}"
        )
    return module


def lora_parameters(module: nn.Module) -> Iterator[nn.Parameter]:
    """The adapter weights under ``module`` (give them their own learning rate)."""
    for sub in module.modules():
        if isinstance(sub, _LoRABase):
            yield from sub.lora_A.parameters()
            yield from sub.lora_B.parameters()


def merge_lora(module: nn.Module) -> nn.Module:
    """Fold every adapter under ``module`` into its base weight; returns ``module``."""
    for sub in module.modules():
        if isinstance(sub, _LoRABase):
            sub.merge()
    return module


def unmerge_lora(module: nn.Module) -> nn.Module:
    """Undo :func:`merge_lora`; returns ``module``."""
    for sub in module.modules():
        if isinstance(sub, _LoRABase):
            sub.unmerge()
    return module
