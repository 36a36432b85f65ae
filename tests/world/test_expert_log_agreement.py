"""The world and the scorer agree: the expert's own log scores NC = DAC = 1 (issue 12, point 3).

Each case is a scene that failed before its cause was fixed, recorded as the episode of
``bevad collect --episodes 48 --seed 1`` it comes from (the plan fixes map, route, parameters and
seed, so the simulation reproduces it) and the frame it starts at. The full measurement over the
48 episodes is ``benchmarks/expert_log_scores.py`` (docs/world.md).
"""

import functools
import json

from bevad.navsim_scenes import map_api_from_roadmap, scenes_from_frames
from bevad.world.collect import WorldSource
from bevad.world.lane_graph import RoadMap
from bevad.world.sim import World
from navsim_adapter.baselines import load_planner
from navsim_adapter.runner import score_scenes

SEED = 1


@functools.lru_cache(maxsize=4)
def _episode(index: int, num_frames: int):
    task = next(t for t in WorldSource().plan(index + 1, None, SEED, None) if t.index == index)
    world = World(task.spec, seed=task.seed)
    frames = [world.reset()]
    while not world.done and len(frames) < num_frames:
        frames.append(world.step())
    return task.scenario, frames, world.info, world.map.to_dict()


def _scenes(index: int, start: int, road_edge: float | None = None):
    """The scene of episode ``index`` starting at frame ``start`` (and only that one)."""
    scenario, frames, info, d = _episode(index, start + 51)
    d = json.loads(json.dumps(d))  # a copy, as a log's map attachment
    if road_edge is not None:
        d["meta"]["road_edge"] = road_edge
    api = map_api_from_roadmap(RoadMap.from_dict(d))
    token = f"episode_{index:06d}_{start:05d}"
    scenes = scenes_from_frames(frames, info, api, f"episode_{index:06d}")
    return scenario, [s for s in scenes if s.token == token]


def _score(scenes):
    return score_scenes(scenes, planner=load_planner("human"), workers=1, progress=False)


def test_expert_log_stays_on_the_paved_road_edge():
    # HighwayMerge: NAVSIM's tracker (from tire steering 0) re-simulates the logged ramp drive up
    # to 0.5 m left of the on-ramp's edge line before the merge
    scenario, scenes = _scenes(4, 15)
    assert scenario == "HighwayMerge" and len(scenes) == 1
    (row,) = _score(scenes)
    assert row["nc"] == 1.0 and row["dac"] == 1.0, row


def test_without_the_road_edge_the_same_scene_leaves_the_road():
    # the cause, not a coincidence: the same scene on roads that end at the edge line fails DAC
    _, scenes = _scenes(4, 15, road_edge=0.0)
    (row,) = _score(scenes)
    assert row["dac"] == 0.0
