"""PDMS of the policy on held-out scenes, at validation time (the open-loop track's number).

The scenes come from the world logs of the validation episodes (the dataset's manifest names
each episode's source log). PDM-Closed references are computed once, on the first call, so
later validations only plan and score.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["PDMSValidator"]


class PDMSValidator:
    """Score a policy on up to ``max_scenes`` held-out scenes.

    Args:
        logs: source logs of the validation episodes.
        max_scenes: scenes kept (evenly spaced over all of them).
    """

    def __init__(self, logs: list[Path], max_scenes: int = 16):
        from bevad.navsim_scenes import scenes_from_log
        from navsim_adapter.pdm_closed import plan_pdm_closed_batch

        scenes = []
        for path in logs:
            try:
                scenes.extend(scenes_from_log(path, cameras=True))
            except (OSError, ValueError, KeyError) as err:  # a missing log or one without a map
                log.warning("PDMS validation skips %s: %s", path, err)
        if len(scenes) > max_scenes:
            keep = np.linspace(0, len(scenes) - 1, max_scenes).round().astype(int)
            scenes = [scenes[i] for i in keep]
        self.scenes = scenes
        self.references = (
            dict(zip([s.token for s in scenes], plan_pdm_closed_batch(scenes), strict=True))
            if scenes
            else {}
        )

    def __len__(self) -> int:
        return len(self.scenes)

    def __call__(self, policy) -> dict[str, float]:
        """``{"pdms": mean score, "pdms_valid": fraction of valid rows}`` (empty without scenes)."""
        if not self.scenes:
            return {}
        from bevad.navsim_planner import BevADPlanner
        from navsim_adapter import score_batch

        was_training = policy.training
        planner = BevADPlanner(policy)
        plans = planner.plan_batch(self.scenes)
        rows = score_batch(self.scenes, plans, references=self.references)
        policy.train(was_training)
        valid = [r["score"] for r in rows if r["valid"]]
        return {
            "pdms": float(np.mean(valid)) if valid else 0.0,
            "pdms_valid": len(valid) / len(rows),
        }
