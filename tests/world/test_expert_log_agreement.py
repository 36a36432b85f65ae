"""The world and the scorer agree: the expert's own log scores NC = DAC = 1 (issue 12, point 3).

Each case is a scene that failed before its cause was fixed, recorded as the episode of
``bevad collect --episodes 48 --seed 1`` it comes from (the plan fixes map, route, parameters and
seed, so the simulation reproduces it) and the frame it starts at. The full measurement over the
48 episodes is ``benchmarks/expert_log_scores.py`` (docs/world.md).
"""

import functools
import json

import numpy as np
import shapely
from shapely.geometry import MultiPoint

from bevad.navsim_scenes import map_api_from_roadmap, scenes_from_frames
from bevad.world.collect import WorldSource
from bevad.world.expert import ExpertConfig
from bevad.world.lane_graph import RoadMap
from bevad.world.sim import World
from navsim_adapter.baselines import load_planner
from navsim_adapter.runner import score_scenes

SEED = 1


@functools.lru_cache(maxsize=4)
def _episode(index: int, num_frames: int, seed: int = SEED, min_gap: float | None = None):
    task = next(t for t in WorldSource().plan(index + 1, None, seed, None) if t.index == index)
    expert = None if min_gap is None else ExpertConfig(min_gap=min_gap)
    world = World(task.spec, seed=task.seed, expert_config=expert)
    frames = [world.reset()]
    while not world.done and len(frames) < num_frames:
        frames.append(world.step())
    return task.scenario, frames, world.info, world.map.to_dict()


def _scenes(
    index: int,
    start: int,
    road_edge: float | None = None,
    *,
    seed: int = SEED,
    min_gap: float | None = None,
    notched: bool = False,
):
    """The scene of episode ``index`` starting at frame ``start`` (and only that one).

    ``road_edge`` scores it on roads with that paved edge, ``notched`` on junctions built as
    before the strip mouths (the connectors' hull grown by the edge), ``min_gap`` drives the
    episode with that expert standstill gap.
    """
    scenario, frames, info, d = _episode(index, start + 51, seed, min_gap)
    d = json.loads(json.dumps(d))  # a copy, as a log's map attachment
    if road_edge is not None:
        d["meta"]["road_edge"] = road_edge
    road_map = RoadMap.from_dict(d)
    if notched:
        for x in road_map.intersections.values():
            pts = [shapely.get_coordinates(road_map.lanes[c].polygon) for c in x.connector_ids]
            hull = MultiPoint(np.concatenate(pts)).convex_hull
            x.polygon = hull.buffer(road_map.meta["road_edge"], quad_segs=4)
    api = map_api_from_roadmap(road_map)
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


def test_expert_log_stays_in_a_junction_mouth_beside_a_parking_strip():
    # Seed 0, episode 10 (LeadVehicleHardBrake, town04): a left bend into a road with a parking
    # strip on its right. The tracker's front-right corner ran 0.05 m out of the bend where it
    # meets the strip: the junction polygon (connectors' hull + 1.0 m edge) stopped 1.6 m short
    # of the strip's outer edge, a notch in the road. Junctions now reach the strips' corners.
    for start in (30, 35, 40):
        scenario, scenes = _scenes(10, start, seed=0)
        assert scenario == "LeadVehicleHardBrake" and len(scenes) == 1
        (row,) = _score(scenes)
        assert row["dac"] == 1.0 and row["nc"] == 1.0, (start, row)
    # the cause: the same scene on the notched junction leaves the road
    _, scenes = _scenes(10, 35, seed=0, notched=True)
    (row,) = _score(scenes)
    assert row["dac"] == 0.0, row


def test_expert_log_stops_far_enough_behind_a_hard_braking_lead():
    # Seed 0, episode 42 (LeadVehicleHardBrake, town01): the lead brakes at 7 m/s^2 and the
    # expert stops from 13.7 m/s behind it. NAVSIM's tracker re-simulates the stop 2.9 m further
    # on (its 0.2 s acceleration lag); at the old 3 m standstill gap it hit the lead.
    scenario, scenes = _scenes(42, 40, seed=0)
    assert scenario == "LeadVehicleHardBrake" and len(scenes) == 1
    (row,) = _score(scenes)
    assert row["nc"] == 1.0 and row["dac"] == 1.0, row
    _, scenes = _scenes(42, 40, seed=0, min_gap=3.0)
    (row,) = _score(scenes)
    assert row["nc"] == 0.0, row
