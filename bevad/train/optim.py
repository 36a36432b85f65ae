"""Schedule-free AdamW with per-group learning rates (paper: lr 2e-4, wd 0.01, LoRA x0.1).

Schedule-free AdamW (the ``schedulefree`` package, as the paper and the reference use) keeps two
sets of weights and must be told whether the model is training or evaluating: use
:func:`optimizer_mode` around validation so evaluation sees the averaged weights.
"""

from __future__ import annotations

import contextlib
import fnmatch
import logging
from collections.abc import Iterator, Mapping

import schedulefree
import torch
from torch import nn

log = logging.getLogger(__name__)

__all__ = ["build_optimizer", "optimizer_mode", "param_groups"]


def param_groups(
    model: nn.Module, lr: float, lr_scales: Mapping[str, float] | None = None
) -> list[dict]:
    """Split trainable parameters into groups by name pattern.

    Args:
        model: the model whose ``requires_grad`` parameters are optimised.
        lr: the base learning rate.
        lr_scales: ``{glob pattern: multiplier}`` matched against parameter names in order; the
            first match wins (e.g. ``{"*lora_*": 0.1}``). Unmatched parameters get ``lr``.

    Returns:
        Optimizer parameter groups, each with a ``name`` (the pattern or ``"default"``).
    """
    lr_scales = dict(lr_scales or {})
    groups: dict[str, list[torch.nn.Parameter]] = {p: [] for p in lr_scales}
    groups["default"] = []
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        pattern = next((p for p in lr_scales if fnmatch.fnmatchcase(name, p)), "default")
        groups[pattern].append(param)
    out = []
    for pattern, params in groups.items():
        if params:
            scale = lr_scales.get(pattern, 1.0)
            out.append({"params": params, "lr": lr * scale, "name": pattern})
    if not out:
        raise ValueError("the model has no trainable parameters (is everything frozen?)")
    return out


def build_optimizer(
    model: nn.Module,
    lr: float = 2e-4,
    weight_decay: float = 0.01,
    lr_scales: Mapping[str, float] | None = None,
    warmup_steps: int = 0,
) -> torch.optim.Optimizer:
    """``AdamWScheduleFree`` over ``model``'s trainable parameters, grouped by ``lr_scales``.

    The optimizer starts in train mode.

    Examples:
        >>> opt = build_optimizer(nn.Linear(2, 2), lr=1e-3, lr_scales={"bias": 0.1})
        >>> [(g["name"], g["lr"]) for g in opt.param_groups]
        [('bias', 0.0001), ('default', 0.001)]
    """
    if lr <= 0:
        raise ValueError(f"optim.lr must be > 0, got {lr}")
    groups = param_groups(model, lr, lr_scales)
    opt = schedulefree.AdamWScheduleFree(
        groups, lr=lr, weight_decay=weight_decay, warmup_steps=warmup_steps
    )
    opt.train()
    for g in groups:
        log.debug("param group %s: %d tensors, lr %.2e", g["name"], len(g["params"]), g["lr"])
    return opt


@contextlib.contextmanager
def optimizer_mode(optimizer: torch.optim.Optimizer, mode: str) -> Iterator[None]:
    """Switch a schedule-free optimizer to ``"eval"`` (or ``"train"``) for a block."""
    if mode not in ("train", "eval"):
        raise ValueError(f"mode must be 'train' or 'eval', got {mode!r}")
    switch = getattr(optimizer, mode, None)
    other = getattr(optimizer, "train" if mode == "eval" else "eval", None)
    if switch is None:
        yield
        return
    # Schedule-free keeps y (train) in the parameters and swaps in x (eval) by a lerp with z;
    # the lerp back does not round-trip in floating point, so a run that validates or saves
    # would drift (~1e-7 per switch) from one resumed from its checkpoint. Restore y exactly.
    params = [p for g in optimizer.param_groups for p in g["params"]]
    saved = [p.detach().clone() for p in params] if mode == "eval" else None
    switch()
    try:
        yield
    finally:
        other()
        if saved is not None:
            with torch.no_grad():
                for p, y in zip(params, saved, strict=True):
                    p.copy_(y)
