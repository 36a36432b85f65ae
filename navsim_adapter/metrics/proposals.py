"""Per-proposal PDMS / EPDMS sub-metrics of simulated states, and their aggregation.

The layer between the single metrics (:mod:`.areas`, :mod:`.collisions`, ...) and the batch
scorer (:mod:`navsim_adapter.pdms`): PDM-Closed ranks its proposals with these functions and the
scorer scores plans with them, so both import this module and neither imports the other's
internals.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import shapely

from navsim_adapter.map_api import DrivableMap
from navsim_adapter.metrics.areas import dac, ddc, ego_areas
from navsim_adapter.metrics.boxes import ego_corners
from navsim_adapter.metrics.collisions import TrackBatch, no_at_fault_collision, time_to_collision
from navsim_adapter.metrics.comfort import comfort_checks
from navsim_adapter.metrics.progress import raw_progress
from navsim_adapter.metrics.traffic import (
    centerline_deviation,
    lane_keeping,
    red_light_polygons,
    traffic_light_compliance,
)
from navsim_adapter.scene import Observation, Scene

__all__ = [
    "V1_COLUMNS",
    "V2_COLUMNS",
    "aggregate_v1",
    "aggregate_v2",
    "batch_metrics",
    "proposal_metrics",
]

#: NAVSIM v1.1 CSV columns (after ``token``, ``valid``), ``pdms.md`` 1.2.
V1_COLUMNS = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "comfort",
    "driving_direction_compliance",
    "score",
)
#: EPDMS columns, enum order of ``MultiMetricIndex`` then ``WeightedMetricIndex``.
V2_COLUMNS = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "traffic_light_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "lane_keeping",
    "history_comfort",
    "extended_comfort",
    "score",
)
_V1_KEYS = ("nc", "dac", "ep", "ttc", "comfort", "ddc", "score")
_V2_KEYS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec", "score")


# -- per-proposal metrics ------------------------------------------------------------------------
def batch_metrics(
    scenes: Sequence[Scene],
    states: np.ndarray,
    scene_of: np.ndarray,
    observations: Sequence[Observation],
    *,
    version: str = "v1.1",
    map_radius: float = 100.0,
) -> dict[str, np.ndarray]:
    """Un-normalised metrics of ``[B, T, 11]`` simulated proposals of several scenes at once.

    Args:
        scenes: the scenes (map, route, centerline, traffic lights).
        states: ``[B, T, 11]`` simulated proposals; row ``b`` belongs to ``scenes[scene_of[b]]``.
        scene_of: ``[B]`` scene index of each row.
        observations: per scene, the other agents to test against (GT, or a forecast).
        version: ``"v1.1"`` or ``"v2"``.
        map_radius: window of each scene's drivable map, around its first ego centre.

    Returns:
        ``{"nc", "dac", "ddc", "ttc", "raw_progress"}`` each ``[B]``; v2 adds ``"tlc"``, ``"lk"``.
    """
    scene_of = np.asarray(scene_of, dtype=np.int64)
    corners = ego_corners(states[..., :3])
    first_row = np.zeros(len(scenes), dtype=np.int64)
    first_row[scene_of[::-1]] = np.arange(len(scene_of))[::-1]  # each scene's first row
    drivables = [
        DrivableMap(s.map_api, *map(float, corners[first_row[i], 0, 4]), map_radius)
        for i, s in enumerate(scenes)
    ]
    areas = ego_areas(
        corners, states[..., :2], drivables, [s.route_lane_ids for s in scenes], scene_of
    )
    tracks = TrackBatch.stack(observations)
    lines = shapely.linestrings(
        np.concatenate([s.centerline[:, :2] for s in scenes]),
        indices=np.repeat(np.arange(len(scenes)), [len(s.centerline) for s in scenes]),
    )[scene_of]
    v2 = version == "v2"
    out = {
        "nc": no_at_fault_collision(states, corners, areas, tracks, scene_of=scene_of),
        "dac": dac(areas),
        "ddc": ddc(corners, areas, v2=v2),
        "ttc": time_to_collision(
            states, corners, areas, tracks, num_states=32 if v2 else None, scene_of=scene_of
        ),
        "raw_progress": raw_progress(corners, lines),
    }
    if v2:
        tlc = np.ones(len(states))
        for i, scene in enumerate(scenes):
            rows = np.flatnonzero(scene_of == i)
            reds = red_light_polygons(
                scene.map_api,
                scene.traffic_light_ids,
                scene.traffic_light_red,
                scene.route_lane_ids,
                states.shape[1],
            )
            tlc[rows] = traffic_light_compliance(corners[rows], reds)
        out["tlc"] = tlc
        dev = centerline_deviation(corners, lines)
        out["lk"] = lane_keeping(dev, areas.center_in_intersection)
    return out


def proposal_metrics(
    scene: Scene,
    states: np.ndarray,
    observation: Observation,
    *,
    version: str = "v1.1",
    map_radius: float = 100.0,
    with_comfort: bool = True,
) -> dict[str, np.ndarray]:
    """Un-normalised metrics of ``[P, T, 11]`` simulated proposals of one scene.

    Args:
        scene: the scene (map, route, centerline, traffic lights).
        states: ``[P, T, 11]`` simulated proposals.
        observation: the other agents to test against (GT, or PDM-Closed's forecast).
        version: ``"v1.1"`` or ``"v2"``.
        map_radius: window of the drivable map, built around the first ego centre.
        with_comfort: compute v1 comfort.

    Returns:
        ``{"nc", "dac", "ddc", "ttc", "comfort", "raw_progress"}`` each ``[P]``; v2 adds
        ``"tlc"`` and ``"lk"`` and has no ``"comfort"``.
    """
    out = batch_metrics(
        [scene],
        states,
        np.zeros(len(states), dtype=np.int64),
        [observation],
        version=version,
        map_radius=map_radius,
    )
    if version != "v2" and with_comfort:
        out["comfort"] = comfort_checks(states).all(-1).astype(np.float64)
    return out


def aggregate_v1(m: Mapping[str, np.ndarray], weights=(5.0, 5.0, 2.0, 0.0)) -> np.ndarray:
    """``NC * DAC * (5 TTC + 5 EP + 2 C + 0 DDC) / 12`` per proposal (``pdms.md`` 1.2)."""
    w_ttc, w_ep, w_c, w_ddc = weights
    weighted = w_ttc * m["ttc"] + w_ep * m["ep"] + w_c * m["comfort"] + w_ddc * m["ddc"]
    return m["nc"] * m["dac"] * weighted / sum(weights)


def aggregate_v2(
    m: Mapping[str, np.ndarray], weights=(5.0, 5.0, 2.0, 2.0, 2.0), with_ec: bool = True
) -> np.ndarray:
    """``NC DAC DDC TLC (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16``; EC dropped -> ``/ 14``."""
    w_ep, w_ttc, w_lk, w_hc, w_ec = weights
    weighted = w_ep * m["ep"] + w_ttc * m["ttc"] + w_lk * m["lk"] + w_hc * m["hc"]
    total = w_ep + w_ttc + w_lk + w_hc
    if with_ec:
        weighted = weighted + w_ec * m["ec"]
        total += w_ec
    return m["nc"] * m["dac"] * m["ddc"] * m["tlc"] * weighted / total
