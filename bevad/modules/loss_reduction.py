"""Loss denominators that make data-parallel training average exactly like one process."""

from __future__ import annotations

import torch
import torch.distributed as dist

__all__ = ["mean_denominator"]


def mean_denominator(count: torch.Tensor | float) -> torch.Tensor:
    """The denominator of a loss averaged over ``count`` items, data-parallel safe.

    Under DDP each rank's loss is averaged over the ranks (as DDP averages their gradients), so
    dividing each rank's sum by its *own* count weights a rank with few valid points as much as
    one with many. Dividing by ``max(global count, 1) / world_size`` instead makes the ranks'
    average exactly the global batch's mean, whatever the topology (DETR normalises its box
    losses the same way). One process: ``max(count, 1)``.

    Examples:
        >>> mean_denominator(torch.tensor(0.0)).item(), mean_denominator(3).item()
        (1.0, 3.0)
    """
    count = torch.as_tensor(count, dtype=torch.float32).detach()
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        count = count.clone()
        dist.all_reduce(count)
        return count.clamp(min=1.0) / dist.get_world_size()
    return count.clamp(min=1.0)
