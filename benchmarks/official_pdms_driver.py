"""Runs NAVSIM v1.1's own scoring step on exported scenes (for ``compare_official_pdms.py``).

This script runs in a *separate* virtualenv that has the official sources importable (navsim
@ v1.1 and nuplan-devkit on ``PYTHONPATH``, numpy 1.26); it imports nothing of this project.
It rebuilds each scene as the objects a v1.1 metric cache holds (``EgoState``, the PDM-Closed
``InterpolatedTrajectory``, ``PDMObservation`` of 51 steps, ``PDMPath``, ``PDMDrivableMap``) and
times ``navsim.evaluate.pdm_score.pdm_score`` alone, one call per scoring, as
``run_pdm_score.py`` does per token.

    python official_pdms_driver.py scenes.json results.json
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import shapely
from navsim.common.dataclasses import Trajectory
from navsim.evaluate.pdm_score import pdm_score
from navsim.planning.metric_caching.metric_cache import MetricCache
from navsim.planning.simulation.planner.pdm_planner.observation.pdm_observation import (
    PDMObservation,
)
from navsim.planning.simulation.planner.pdm_planner.observation.pdm_occupancy_map import (
    PDMDrivableMap,
)
from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import (
    PDMScorer,
    PDMScorerConfig,
)
from navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator import PDMSimulator
from navsim.planning.simulation.planner.pdm_planner.utils.pdm_path import PDMPath
from nuplan.common.actor_state.agent import Agent
from nuplan.common.actor_state.ego_state import EgoState
from nuplan.common.actor_state.oriented_box import OrientedBox
from nuplan.common.actor_state.scene_object import SceneObjectMetadata
from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint
from nuplan.common.actor_state.static_object import StaticObject
from nuplan.common.actor_state.tracked_objects import TrackedObjects
from nuplan.common.actor_state.tracked_objects_types import TrackedObjectType
from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters
from nuplan.common.maps.maps_datatypes import SemanticMapLayer
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks
from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory
from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

AGENT_KINDS = {"vehicle", "pedestrian", "bicycle"}
PARAMS = get_pacifica_parameters()


def ego_state(pose, velocity, acceleration, time_us) -> EgoState:
    return EgoState.build_from_rear_axle(
        StateSE2(*map(float, pose)),
        rear_axle_velocity_2d=StateVector2D(*map(float, velocity)),
        rear_axle_acceleration_2d=StateVector2D(*map(float, acceleration)),
        tire_steering_angle=0.0,
        time_point=TimePoint(int(time_us)),
        vehicle_parameters=PARAMS,
    )


def build_cache(s: dict) -> MetricCache:
    t0 = int(s["t0"])
    ego = ego_state(s["ego_pose"], s["ego_velocity"], s["ego_acceleration"], t0)
    ref = [ego_state(p, (0, 0), (0, 0), t0 + 100_000 * k) for k, p in enumerate(s["ref_world"])]
    tracks = s["tracks"]
    frames = []
    for step in range(51):
        objs = []
        for k, tr in enumerate(tracks):
            if not tr["present"][step]:
                continue
            x, y = tr["xy"][step]
            box = OrientedBox(StateSE2(x, y, tr["heading"][step]), tr["length"], tr["width"], 1.5)
            meta = SceneObjectMetadata(t0 + step * 100_000, tr["token"], k, tr["token"])
            kind = TrackedObjectType[tr["type"].upper()]
            if tr["type"] in AGENT_KINDS:
                objs.append(Agent(kind, box, StateVector2D(*tr["velocity"][step]), meta))
            else:
                objs.append(StaticObject(kind, box, meta))
        frames.append(DetectionsTracks(TrackedObjects(objs)))
    obs = PDMObservation(
        TrajectorySampling(num_poses=50, interval_length=0.1),
        TrajectorySampling(num_poses=40, interval_length=0.1),
        100.0,
        observation_sample_res=1,
    )
    obs.update_detections_tracks(frames)
    line = np.asarray(s["centerline"])
    d = np.diff(line, axis=0)
    heads = np.r_[np.arctan2(d[:, 1], d[:, 0]), np.arctan2(d[-1, 1], d[-1, 0])]
    path = PDMPath([StateSE2(x, y, h) for (x, y), h in zip(line, heads, strict=True)])
    geoms = shapely.from_wkb([bytes.fromhex(g) for g in s["map_wkb"]])
    drivable = PDMDrivableMap(
        list(s["map_ids"]), [SemanticMapLayer[t] for t in s["map_types"]], geoms
    )
    return MetricCache(
        file_path=None,
        trajectory=InterpolatedTrajectory(ref),
        ego_state=ego,
        observation=obs,
        centerline=path,
        route_lane_ids=list(s["route"]),
        drivable_area_map=drivable,
    )


def main(scenes_path: str, out_path: str) -> None:
    with open(scenes_path) as f:
        scenes = json.load(f)
    sampling = TrajectorySampling(num_poses=40, interval_length=0.1)
    simulator = PDMSimulator(sampling)
    scorer = PDMScorer(sampling, PDMScorerConfig())
    caches = [build_cache(s) for s in scenes]
    rows, seconds = [], 0.0
    for s, cache in zip(scenes, caches, strict=True):
        for plan in s["plans"]:
            traj = Trajectory(np.asarray(plan, dtype=np.float32))
            start = time.perf_counter()
            res = pdm_score(cache, traj, sampling, simulator, scorer)
            seconds += time.perf_counter() - start
            rows.append({k: float(getattr(res, k)) for k in res.__dataclass_fields__})
    with open(out_path, "w") as f:
        json.dump({"rows": rows, "seconds": seconds, "numpy": np.__version__}, f)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
