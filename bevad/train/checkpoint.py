"""Checkpoints that carry their resolved config and everything needed to resume exactly.

Layout (LeRobot-like)::

    <run>/checkpoints/000200/
        pretrained_model/config.yaml      the model's own config (what from_pretrained reads)
        pretrained_model/train_config.yaml  the resolved training config
        pretrained_model/model.safetensors
        training_state.pt                 optimizer, sampler, RNG states, step
    <run>/checkpoints/last                text file naming the latest step directory

``last`` is a small text file rather than a symlink so checkpoints survive copies to file systems
without links. Writes go to a temporary directory renamed into place, so a crash mid-save never
leaves a half checkpoint under a real name.
"""

from __future__ import annotations

import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf
from safetensors.torch import load_file, save_file
from torch import nn

__all__ = [
    "CheckpointError",
    "find_last_checkpoint",
    "load_checkpoint",
    "rng_state",
    "save_checkpoint",
    "set_rng_state",
]

MODEL_FILE = "model.safetensors"
CONFIG_FILE = "train_config.yaml"
MODEL_CONFIG_FILE = "config.yaml"
STATE_FILE = "training_state.pt"


class CheckpointError(ValueError):
    """A checkpoint is missing, incomplete, or was made with an incompatible config."""


def rng_state() -> dict[str, Any]:
    state = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _model_state(model: nn.Module) -> dict[str, torch.Tensor]:
    # Unwrap DDP only: other containers (TensorDictSequential) also have a ``.module``.
    inner = model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model
    # safetensors refuses shared storage; clone makes every tensor its own.
    return {k: v.detach().cpu().contiguous().clone() for k, v in inner.state_dict().items()}


def save_checkpoint(
    run_dir: str | Path,
    step: int,
    model: nn.Module,
    config: dict,
    *,
    optimizer: torch.optim.Optimizer | dict | None = None,
    extra_state: dict[str, Any] | None = None,
    model_config: dict | None = None,
) -> Path:
    """Write ``checkpoints/<step>`` under ``run_dir`` and point ``checkpoints/last`` at it.

    Args:
        run_dir: the run's output directory.
        step: the number of optimizer steps taken.
        model: the policy (a DDP wrapper is unwrapped).
        config: the resolved config as plain dicts (saved as YAML beside the weights).

    Keyword Args:
        optimizer: saved with its state when given (an optimizer, or a state dict taken earlier,
            e.g. in train mode before switching a schedule-free optimizer to eval).
        extra_state: anything else picklable by ``torch.save`` (sampler state, logger state).
        model_config: the model's own config, saved as ``pretrained_model/config.yaml`` so the
            directory is also a ``from_pretrained`` directory.

    Returns:
        The checkpoint directory.
    """
    root = Path(run_dir) / "checkpoints"
    final = root / f"{step:06d}"
    tmp = root / f".{step:06d}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "pretrained_model").mkdir(parents=True)
    model_file = tmp / "pretrained_model" / MODEL_FILE
    save_file(_model_state(model), str(model_file))
    # safetensors writes through a private temporary file (mode 0600); give the weights the
    # same mode as the rest of the checkpoint, so a shared run directory is readable by all.
    model_file.chmod(_file_mode())
    (tmp / "pretrained_model" / CONFIG_FILE).write_text(OmegaConf.to_yaml(OmegaConf.create(config)))
    if model_config is not None:
        (tmp / "pretrained_model" / MODEL_CONFIG_FILE).write_text(
            OmegaConf.to_yaml(OmegaConf.create(model_config))
        )
    state = {"step": step, "rng": rng_state(), "extra": extra_state or {}}
    if optimizer is not None:
        state["optimizer"] = optimizer if isinstance(optimizer, dict) else optimizer.state_dict()
    torch.save(state, tmp / STATE_FILE)
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    last_tmp = root / "last.tmp"
    last_tmp.write_text(final.name + "\n")
    last_tmp.replace(root / "last")
    return final


def _file_mode() -> int:
    """0666 less the process umask: the mode ``open()`` gives every other checkpoint file."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def find_last_checkpoint(path: str | Path) -> Path:
    """Resolve a run dir, a ``checkpoints`` dir, a ``last`` file or a step dir to a step dir."""
    path = Path(path)
    candidates = [path / "checkpoints" / "last", path / "last", path]
    for cand in candidates:
        if cand.is_file() and cand.name == "last":
            step_dir = cand.parent / cand.read_text().strip()
            if not step_dir.is_dir():
                raise CheckpointError(f"{cand} points at {step_dir}, which does not exist")
            return step_dir
    if (path / "pretrained_model" / MODEL_FILE).is_file():
        return path
    if (path / MODEL_FILE).is_file() and path.name == "pretrained_model":
        return path.parent
    raise CheckpointError(
        f"no checkpoint at {path}: expected a run dir with checkpoints/last, a checkpoint step "
        f"dir with pretrained_model/{MODEL_FILE}, or a pretrained_model dir"
    )


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint: ``{"dir", "config", "model_state", "step", "rng", "optimizer", "extra"}``.

    ``optimizer``, ``rng`` and ``extra`` are absent for weights-only directories.
    """
    step_dir = find_last_checkpoint(path)
    model_file = step_dir / "pretrained_model" / MODEL_FILE
    config_file = step_dir / "pretrained_model" / CONFIG_FILE
    for f in (model_file, config_file):
        if not f.is_file():
            raise CheckpointError(f"checkpoint {step_dir} is incomplete: {f.name} is missing")
    try:
        weights = load_file(str(model_file))
    except Exception as err:  # safetensors raises its own error types
        raise CheckpointError(f"cannot read {model_file}: {err}") from err
    out: dict[str, Any] = {
        "dir": step_dir,
        "config": OmegaConf.to_container(OmegaConf.load(config_file), resolve=True),
        "model_state": weights,
    }
    state_file = step_dir / STATE_FILE
    if state_file.is_file():
        # weights_only=False: the file holds RNG tuples and numpy arrays we wrote ourselves.
        state = torch.load(state_file, map_location="cpu", weights_only=False)
        out.update(state)
    return out


def _plain(value: Any) -> Any:
    # YAML reads tuples back as lists; they are the same config value.
    return [_plain(v) for v in value] if isinstance(value, (list, tuple)) else value


def config_differences(saved: dict, current: dict, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two nested config dicts."""
    diffs = []
    for key in sorted(set(saved) | set(current)):
        name = f"{prefix}{key}"
        a, b = saved.get(key, "<absent>"), current.get(key, "<absent>")
        if isinstance(a, dict) and isinstance(b, dict):
            diffs += config_differences(a, b, name + ".")
        elif _plain(a) != _plain(b):
            diffs.append(f"{name}: checkpoint has {a!r}, config has {b!r}")
    return diffs
