"""A NAVSIM ``AbstractAgent``-compatible wrapper around any planner (``pdms.md`` 5.1).

With the NAVSIM devkit installed, :class:`BevadNavsimAgent` subclasses
``navsim.agents.abstract_agent.AbstractAgent`` and returns ``navsim.common.dataclasses.Trajectory``;
without it, it is a ``torch.nn.Module`` with the same methods returning the local stand-in
:class:`~navsim_adapter.safe_pickle.Trajectory`. Nothing of NAVSIM is imported otherwise.

Use in NAVSIM: point the agent config's ``_target_`` at ``navsim_adapter.agent.BevadNavsimAgent``
with ``planner: <name or checkpoint>``; ``run_pdm_score.py`` then calls ``initialize()`` once per
worker and ``compute_trajectory(agent_input)`` per token.

Examples:
    >>> from types import SimpleNamespace
    >>> import numpy as np
    >>> status = SimpleNamespace(ego_pose=np.zeros(3), ego_velocity=np.array([4.0, 0.0]),
    ...                          ego_acceleration=np.zeros(2), driving_command=np.array([0, 1, 0, 0]))
    >>> agent = BevadNavsimAgent("constant_velocity")
    >>> agent.initialize()
    >>> agent.compute_trajectory(SimpleNamespace(ego_statuses=[status], cameras=[None])).poses[-1].tolist()
    [16.0, 0.0, 0.0]
"""

from __future__ import annotations

import importlib.util
from typing import Any

import numpy as np
from torch import nn

from navsim_adapter.scene import AgentInput

__all__ = ["BevadNavsimAgent", "agent_input_from_navsim", "navsim_available"]


def navsim_available() -> bool:
    """Whether the NAVSIM devkit can be imported (checked without importing it)."""
    return importlib.util.find_spec("navsim") is not None


def _base() -> type:
    if navsim_available():
        try:
            from navsim.agents.abstract_agent import AbstractAgent

            return AbstractAgent
        except ImportError:  # a broken install: fall back to the plain module
            pass
    return nn.Module


def agent_input_from_navsim(agent_input: Any) -> AgentInput:
    """NAVSIM ``AgentInput`` (``ego_statuses`` relative to the current frame) -> ours."""
    statuses = list(agent_input.ego_statuses)
    if not statuses:
        raise ValueError("NAVSIM AgentInput has no ego_statuses")
    return AgentInput(
        ego_poses=np.stack([np.asarray(s.ego_pose, dtype=np.float64) for s in statuses]),
        velocities=np.stack([np.asarray(s.ego_velocity, dtype=np.float64) for s in statuses]),
        accelerations=np.stack(
            [np.asarray(s.ego_acceleration, dtype=np.float64) for s in statuses]
        ),
        commands=np.stack([np.asarray(s.driving_command, dtype=np.int64) for s in statuses]),
        cameras={"navsim_cameras": list(getattr(agent_input, "cameras", []) or [])},
    )


class _InputOnlyScene:
    """What a non-privileged planner may read: the agent input."""

    token = "navsim"

    def __init__(self, agent_input: AgentInput) -> None:
        self.agent_input = agent_input

    def get_agent_input(self) -> AgentInput:
        return self.agent_input


class BevadNavsimAgent(_base()):
    """Wrap a planner (a name or checkpoint for :func:`~navsim_adapter.baselines.load_planner`,
    or a :class:`~navsim_adapter.baselines.Planner`) as a NAVSIM agent.

    Args:
        planner: the planner or its spec; resolved in :meth:`initialize`.
        trajectory_sampling: NAVSIM v2 requires one in the constructor; 8 poses at 0.5 s.
    """

    def __init__(self, planner: Any = "constant_velocity", trajectory_sampling: Any = None) -> None:
        base = type(self).__mro__[1]
        if base is nn.Module:
            nn.Module.__init__(self)
        else:  # NAVSIM v1.1: (requires_scene); v2: (trajectory_sampling, requires_scene)
            try:
                base.__init__(self, requires_scene=False)
            except TypeError:
                base.__init__(self, trajectory_sampling=trajectory_sampling, requires_scene=False)
        self._planner_spec = planner
        self._planner = None if isinstance(planner, str) else planner
        self.requires_scene = False

    def name(self) -> str:
        return f"bevad_{getattr(self._planner, 'name', self._planner_spec)}"

    def get_sensor_config(self):
        if navsim_available():
            from navsim.common.dataclasses import SensorConfig

            return SensorConfig.build_no_sensors()
        return {"cameras": False, "lidar": False}

    def initialize(self) -> None:
        if self._planner is None:
            from navsim_adapter.baselines import load_planner

            self._planner = load_planner(self._planner_spec)
        if getattr(self._planner, "requires_scene", False):
            raise ValueError(
                f"planner {self.name()!r} is privileged (needs the scene); NAVSIM agents see only "
                "the AgentInput"
            )

    def compute_trajectory(self, agent_input: Any):
        if self._planner is None:
            self.initialize()
        ours = agent_input_from_navsim(agent_input)
        poses = np.asarray(self._planner.plan(_InputOnlyScene(ours)), dtype=np.float32)
        if navsim_available():
            from navsim.common.dataclasses import Trajectory

            return Trajectory(poses)
        from navsim_adapter.safe_pickle import Trajectory

        return Trajectory(poses)
