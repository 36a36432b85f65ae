"""NAVSIM-style open-loop scoring: scenes, PDMS v1.1 / EPDMS v2, PDM-Closed, baselines, interop.

This package is a leaf: it never imports the world, the logs, the model or the recipes
(``bevad.world``, ``bevad.logs``, ``bevad.modules``, ``recipes``; ``tests/test_architecture.py``
checks it) and uses only ``bevad.geometry`` and ``bevad.ray_cluster`` from the rest of the
project. World logs, the worldtest split and BevAD checkpoints reach it through entry points
(:mod:`navsim_adapter.plugins`).

Examples:
    >>> from navsim_adapter import ScorerConfig, score_batch
    >>> from navsim_adapter.testing import straight_scene
    >>> scene = straight_scene(speed=10.0)
    >>> row = score_batch([scene], {scene.token: scene.human_future})[0]
    >>> row["valid"], row["nc"], row["dac"]
    (True, 1.0, 1.0)
"""

from navsim_adapter.map_api import DrivableMap, MapAPI, MapError, MapLayer
from navsim_adapter.pdms import (
    V1_COLUMNS,
    V2_COLUMNS,
    PlanError,
    ScorerConfig,
    aggregate_v1,
    aggregate_v2,
    average_row,
    score_batch,
)
from navsim_adapter.scene import AgentInput, EgoInit, Observation, Scene, SceneError

__all__ = [
    "V1_COLUMNS",
    "V2_COLUMNS",
    "AgentInput",
    "DrivableMap",
    "EgoInit",
    "MapAPI",
    "MapError",
    "MapLayer",
    "Observation",
    "PlanError",
    "Scene",
    "SceneError",
    "ScorerConfig",
    "aggregate_v1",
    "aggregate_v2",
    "average_row",
    "score_batch",
]
