import sys

import numpy as np
import pytest

from navsim_adapter.baselines import ConstantVelocityPlanner, Planner
from navsim_adapter.runner import format_summary, score_scenes
from navsim_adapter.testing import agent, straight_scene


def scenes():
    ref = np.stack([np.arange(1, 9) * 5.0, np.zeros(8), np.zeros(8)], -1)
    out = []
    for i in range(6):
        s = straight_scene(
            10.0,
            [agent("car", x=20.0 + 10 * i)],
            token=f"s{i}",
            reference_poses=ref,
            reference_interval=0.5,
        )
        s.log_name = f"log{i % 2}"
        out.append(s)
    return out


def test_pool_matches_in_process():
    a = score_scenes(
        scenes(), planner=ConstantVelocityPlanner(), workers=1, progress=False, chunk_size=2
    )
    b = score_scenes(
        scenes(), planner=ConstantVelocityPlanner(), workers=2, progress=False, chunk_size=2
    )
    assert [r["token"] for r in b] == [f"s{i}" for i in range(6)]
    assert a == b
    assert "PDMS v1.1: 6 valid" in format_summary(a)


class Flaky(Planner):
    def plan(self, scene):
        if scene.token == "s3":
            raise RuntimeError("boom")
        return ConstantVelocityPlanner().plan(scene)


def test_planner_exception_marks_only_that_scene_invalid():
    rows = score_scenes(scenes(), planner=Flaky(), workers=1, progress=False)
    bad = [r for r in rows if not r["valid"]]
    assert [r["token"] for r in bad] == ["s3"] and "RuntimeError: boom" in bad[0]["error"]


def test_argument_errors():
    with pytest.raises(ValueError, match="exactly one of planner= or plans="):
        score_scenes(scenes(), progress=False)
    with pytest.raises(ValueError, match="backend 'mpi'"):
        score_scenes(scenes(), plans={}, backend="mpi", progress=False)


def test_ray_backend_without_ray_is_a_clear_error(monkeypatch):
    # import ray -> ImportError, as when absent (the Ray path itself: tests/scaleout/test_ray.py)
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ValueError, match="needs ray"):
        score_scenes(scenes(), planner=ConstantVelocityPlanner(), backend="ray", progress=False)
