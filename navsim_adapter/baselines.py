"""Planners: the NAVSIM baselines and the registry that ``bevad score --planner`` resolves.

A planner maps scenes to 8 ego-frame poses ``(x, y, heading)`` at 0.5 s. Non-privileged
planners read only ``scene.agent_input`` (what NAVSIM's ``AgentInput`` holds); privileged ones
(``requires_scene = True``: the human log, PDM-Closed) may read the whole scene.

A policy checkpoint is also a planner: training code registers a loader with
:func:`register_checkpoint_loader` (or the ``bevad.planner_loaders`` entry-point group), and
:func:`load_planner` tries the loaders on a path. This module never imports training code.

Examples:
    >>> from navsim_adapter.testing import straight_scene
    >>> planner = load_planner("constant_velocity")
    >>> planner.plan_batch([straight_scene(speed=4.0)])[0][:2].tolist()
    [[2.0, 0.0, 0.0], [4.0, 0.0, 0.0]]
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from navsim_adapter.plugins import PLANNER_LOADERS, load_entry_points
from navsim_adapter.scene import AgentInput, Scene

__all__ = [
    "ConstantVelocityPlanner",
    "EgoStatusMLP",
    "EgoStatusMLPPlanner",
    "HumanPlanner",
    "PDMClosedPlanner",
    "Planner",
    "PlannerError",
    "ego_status_features",
    "load_planner",
    "planner_names",
    "register_checkpoint_loader",
]

log = logging.getLogger(__name__)


class PlannerError(ValueError):
    """A planner name or checkpoint that cannot be resolved."""


class Planner:
    """Base class: override :meth:`plan` (one scene) or :meth:`plan_batch` (many at once)."""

    name = "planner"
    requires_scene = False

    def plan(self, scene: Scene) -> np.ndarray:
        """``[8, 3]`` poses for one scene."""
        return self.plan_batch([scene])[0]

    def plan_batch(self, scenes: Sequence[Scene]) -> list[np.ndarray]:
        return [self.plan(s) for s in scenes]


class ConstantVelocityPlanner(Planner):
    """NAVSIM ``ConstantVelocityAgent``: poses ``(k * 0.5 * |v|, 0, 0)``, k = 1 ... 8."""

    name = "constant_velocity"

    def plan(self, scene: Scene) -> np.ndarray:
        speed = float(np.linalg.norm(scene.get_agent_input().current_velocity))
        t = np.arange(1, 9) * 0.5
        return np.stack([speed * t, np.zeros(8), np.zeros(8)], -1)


class HumanPlanner(Planner):
    """NAVSIM ``HumanAgent``: the logged future (privileged)."""

    name = "human"
    requires_scene = True

    def plan(self, scene: Scene) -> np.ndarray:
        return scene.get_future_trajectory()


class PDMClosedPlanner(Planner):
    """PDM-Closed (privileged): its 0.1 s plan sampled at 0.5 s."""

    name = "pdm_closed"
    requires_scene = True

    def plan_batch(self, scenes: Sequence[Scene]) -> list[np.ndarray]:
        from navsim_adapter.pdm_closed import plan_pdm_closed_batch

        return [p[4::5] for p in plan_pdm_closed_batch(list(scenes))]


# -- ego-status MLP --------------------------------------------------------------------------------
def ego_status_features(agent_input: AgentInput) -> np.ndarray:
    """``[8]``: current velocity (2), acceleration (2), one-hot command (4)."""
    return np.concatenate(
        [
            agent_input.current_velocity,
            agent_input.current_acceleration,
            agent_input.current_command,
        ]
    ).astype(np.float32)


class EgoStatusMLP(nn.Module):
    """NAVSIM ``EgoStatusMLPAgent``: 8 inputs -> 3 hidden layers of 512 -> 8 x 3 poses.

    Examples:
        >>> model = EgoStatusMLP()
        >>> tuple(model(torch.zeros(2, 8)).shape)
        (2, 8, 3)
    """

    def __init__(self, hidden: int = 512, num_poses: int = 8) -> None:
        super().__init__()
        self.num_poses = num_poses
        self.net = nn.Sequential(
            nn.Linear(8, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, num_poses * 3),
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``[B, 8]`` -> ``[B, num_poses, 3]``."""
        return self.net(features).view(-1, self.num_poses, 3)

    def fit(
        self,
        features: np.ndarray,
        targets: np.ndarray,
        *,
        epochs: int = 10,
        batch_size: int = 64,
        lr: float = 1e-4,
        seed: int = 0,
    ) -> list[float]:
        """Train with L1 loss and Adam (NAVSIM's recipe) on arrays.

        Args:
            features: ``[N, 8]`` from :func:`ego_status_features`.
            targets: ``[N, 8, 3]`` logged future poses.
            epochs: passes over the data.
            batch_size: minibatch size.
            lr: Adam learning rate (NAVSIM: 1e-4).
            seed: shuffling seed.

        Returns:
            Mean loss per epoch.
        """
        x = torch.as_tensor(np.asarray(features), dtype=torch.float32)
        y = torch.as_tensor(np.asarray(targets), dtype=torch.float32)
        if x.ndim != 2 or x.shape[1] != 8 or y.shape[1:] != (self.num_poses, 3) or len(x) != len(y):
            raise ValueError(
                f"EgoStatusMLP.fit: features {tuple(x.shape)} / targets {tuple(y.shape)}; expected "
                f"[N, 8] and [N, {self.num_poses}, 3]"
            )
        opt = torch.optim.Adam(self.parameters(), lr=lr)
        gen = torch.Generator().manual_seed(seed)
        losses = []
        self.train()
        for _ in range(epochs):
            perm = torch.randperm(len(x), generator=gen)
            total = 0.0
            for i in range(0, len(x), batch_size):
                idx = perm[i : i + batch_size]
                loss = torch.nn.functional.l1_loss(self(x[idx]), y[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(idx)
            losses.append(total / len(x))
        self.eval()
        return losses

    def save(self, path: str | Path) -> Path:
        from safetensors.torch import save_file

        path = Path(path)
        save_file(self.state_dict(), str(path))
        return path

    @classmethod
    def load(cls, path: str | Path) -> EgoStatusMLP:
        from safetensors.torch import load_file

        model = cls()
        model.load_state_dict(load_file(str(path)))
        return model.eval()


class EgoStatusMLPPlanner(Planner):
    """Runs an :class:`EgoStatusMLP` on the scenes' agent inputs."""

    name = "ego_mlp"

    def __init__(self, model: EgoStatusMLP | str | Path | None = None) -> None:
        if model is None:
            raise PlannerError(
                "planner 'ego_mlp' needs weights: --planner ego_mlp:PATH.safetensors"
            )
        self.model = model if isinstance(model, EgoStatusMLP) else EgoStatusMLP.load(model)

    def plan_batch(self, scenes: Sequence[Scene]) -> list[np.ndarray]:
        feats = np.stack([ego_status_features(s.get_agent_input()) for s in scenes])
        with torch.no_grad():
            out = self.model(torch.as_tensor(feats)).double().numpy()
        return list(out)


# -- registry ----------------------------------------------------------------------------------
_BUILTIN: dict[str, Callable[..., Planner]] = {
    "constant_velocity": ConstantVelocityPlanner,
    "human": HumanPlanner,
    "pdm_closed": PDMClosedPlanner,
    "ego_mlp": EgoStatusMLPPlanner,
}
_CHECKPOINT_LOADERS: list[Callable[[Path], Planner | None]] = []


def register_checkpoint_loader(loader: Callable[[Path], Planner | None]) -> Callable:
    """Register ``loader(path) -> Planner | None`` (None: not my checkpoint). Returns the loader."""
    if loader not in _CHECKPOINT_LOADERS:
        _CHECKPOINT_LOADERS.append(loader)
    return loader


def planner_names() -> list[str]:
    return sorted(_BUILTIN)


def load_planner(spec: str) -> Planner:
    """``name``, ``name:argument`` (e.g. ``ego_mlp:weights.safetensors``) or a checkpoint path."""
    name, _, arg = spec.partition(":")
    if name in _BUILTIN:
        return _BUILTIN[name](arg) if arg else _BUILTIN[name]()
    path = Path(spec)
    if path.exists():
        for loader in [*_CHECKPOINT_LOADERS, *load_entry_points(PLANNER_LOADERS).values()]:
            planner = loader(path)
            if planner is not None:
                return planner
        raise PlannerError(
            f"no registered checkpoint loader accepts {path}; the training code registers one with "
            "navsim_adapter.baselines.register_checkpoint_loader (or the 'bevad.planner_loaders' "
            f"entry point). Built-in planners: {', '.join(planner_names())}"
        )
    raise PlannerError(
        f"unknown planner {spec!r}: not a built-in ({', '.join(planner_names())}) and not an "
        "existing checkpoint path"
    )
