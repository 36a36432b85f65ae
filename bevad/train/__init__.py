"""Training-loop pieces the recipes wire together: optimizer, checkpoints, metrics, distributed."""

from bevad.train.checkpoint import (
    CheckpointError,
    find_last_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from bevad.train.distributed import DistributedContext, init_distributed
from bevad.train.metrics import MetricLogger
from bevad.train.optim import build_optimizer, optimizer_mode

__all__ = [
    "CheckpointError",
    "DistributedContext",
    "MetricLogger",
    "build_optimizer",
    "find_last_checkpoint",
    "init_distributed",
    "load_checkpoint",
    "optimizer_mode",
    "save_checkpoint",
]
