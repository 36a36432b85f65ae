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
from typing import TYPE_CHECKING

import numpy as np

from navsim_adapter.plugins import PLANNER_LOADERS, load_entry_points
from navsim_adapter.scene import AgentInput, Scene

if TYPE_CHECKING:
    from navsim_adapter.ego_mlp import EgoStatusMLP

__all__ = [
    "ConstantVelocityPlanner",
    "EgoStatusMLPPlanner",
    "HumanPlanner",
    "PDMClosedPlanner",
    "Planner",
    "PlannerError",
    "ego_status_features",
    "MLP_REFERENCE_SEEDS",
    "fit_ego_mlp",
    "fit_ego_mlps",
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


def fit_ego_mlp(model: EgoStatusMLP, scenes: Sequence[Scene], **fit_kwargs) -> list[float]:
    """``model.fit`` on scenes: their ego status as features, their logged futures as targets.

    Raises:
        ValueError: if ``scenes`` is empty.
    """
    if not scenes:
        raise ValueError("fit_ego_mlp: no scenes to fit on")
    features = np.stack([ego_status_features(s.get_agent_input()) for s in scenes])
    return model.fit(features, np.stack([s.human_future for s in scenes]), **fit_kwargs)


#: The seeds an ego-status MLP reference is averaged over: one fit's PDMS moves by ~0.02 with its
#: initial weights (0.610-0.633 over five draws on the same logs, docs/study.md section 16), more
#: than many of the differences it is held against.
MLP_REFERENCE_SEEDS = (0, 1, 2)


def fit_ego_mlps(
    scenes: Sequence[Scene], seeds: Sequence[int] = MLP_REFERENCE_SEEDS, **fit_kwargs
) -> list[EgoStatusMLP]:
    """One :class:`EgoStatusMLP` per seed (its initial weights and shuffling), each fit on ``scenes``.

    Raises:
        ValueError: if ``scenes`` or ``seeds`` is empty.
    """
    from navsim_adapter.ego_mlp import EgoStatusMLP

    if not seeds:
        raise ValueError("fit_ego_mlps: no seeds")
    models = []
    for seed in seeds:
        model = EgoStatusMLP(seed=seed)
        fit_ego_mlp(model, scenes, seed=seed, **fit_kwargs)
        models.append(model)
    return models


class EgoStatusMLPPlanner(Planner):
    """Runs an :class:`EgoStatusMLP` on the scenes' agent inputs."""

    name = "ego_mlp"

    def __init__(self, model: EgoStatusMLP | str | Path | None = None) -> None:
        from navsim_adapter.ego_mlp import EgoStatusMLP  # torch, only for this planner

        if model is None:
            raise PlannerError(
                "planner 'ego_mlp' needs weights: --planner ego_mlp:PATH.safetensors"
            )
        self.model = model if isinstance(model, EgoStatusMLP) else EgoStatusMLP.load(model)

    def plan_batch(self, scenes: Sequence[Scene]) -> list[np.ndarray]:
        import torch

        feats = np.stack([ego_status_features(s.get_agent_input()) for s in scenes])
        with torch.no_grad():
            out = self.model(torch.as_tensor(feats)).double().numpy()
        return list(out)


def __getattr__(name: str):
    # The ego-status MLP's network needs torch: it lives in navsim_adapter.ego_mlp, imported on
    # first use, so that scoring the other planners (and their forked workers) never imports it.
    if name == "EgoStatusMLP":
        from navsim_adapter.ego_mlp import EgoStatusMLP

        return EgoStatusMLP
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
