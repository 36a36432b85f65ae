"""Entry-point groups through which other packages extend navsim_adapter without being imported.

navsim_adapter is a leaf: it imports neither the world nor the model. What only those can do
reaches it through entry points that the other package declares in its ``pyproject.toml``:

- ``bevad.planner_loaders``: ``loader(path) -> Planner | None`` for checkpoints
  (:func:`navsim_adapter.baselines.load_planner`);
- ``bevad.scene_readers``: name = a file suffix without the dot (``mcap``), value =
  ``reader(path, *, stride, cameras) -> list[Scene]`` (:func:`navsim_adapter.scene_io.load_scenes`);
- ``bevad.scene_splits``: ``resolve(split, sources, *, stride, metric_cache)`` -> None (not this
  plugin's split) or ``(sources, select)`` with ``select(scenes) -> scenes``
  (``bevad score --split``);
- ``bevad.two_stage_readers``: name = a file suffix (``mcap``), value =
  ``reader(path, *, stride, cameras, tokens) -> list[TwoStageGroup]`` (``bevad score --two-stage``,
  :mod:`navsim_adapter.two_stage`).

Examples:
    >>> sorted(load_entry_points("bevad.no_such_group"))
    []
"""

from __future__ import annotations

import importlib.metadata
import logging

__all__ = [
    "PLANNER_LOADERS",
    "SCENE_READERS",
    "SCENE_SPLITS",
    "TWO_STAGE_READERS",
    "load_entry_points",
]

log = logging.getLogger(__name__)

PLANNER_LOADERS = "bevad.planner_loaders"
SCENE_READERS = "bevad.scene_readers"
SCENE_SPLITS = "bevad.scene_splits"
TWO_STAGE_READERS = "bevad.two_stage_readers"


def load_entry_points(group: str) -> dict[str, object]:
    """``name -> object`` of every entry point of ``group``; one that fails to load is skipped.

    A broken plugin is logged, not raised, so scoring with what does load still works.
    """
    out: dict[str, object] = {}
    for ep in importlib.metadata.entry_points(group=group):
        try:
            out[ep.name] = ep.load()
        except Exception as err:
            log.warning("%s entry point %s failed to load: %s", group, ep.name, err)
    return out
