"""Per-proposal PDMS / EPDMS sub-metrics of simulated states, and their aggregation.

The layer between the single metrics (:mod:`.areas`, :mod:`.collisions`, ...) and the batch
scorer (:mod:`navsim_adapter.pdms`): PDM-Closed ranks its proposals with these functions and the
scorer scores plans with them, so both import this module and neither imports the other's
internals.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import shapely

from navsim_adapter.map_api import DrivableMap
from navsim_adapter.metrics.areas import EgoAreas, dac, ddc, ego_areas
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
    "V1_METRICS",
    "V2_COLUMNS",
    "V2_METRICS",
    "ProposalContext",
    "SubMetric",
    "aggregate",
    "aggregate_v1",
    "aggregate_v2",
    "batch_metrics",
    "metrics_of",
    "multiplier",
    "proposal_metrics",
]


@dataclass(frozen=True)
class ProposalContext:
    """What the per-proposal functions share: ``B`` simulated proposals of several scenes."""

    scenes: Sequence[Scene]
    states: np.ndarray  # [B, T, 11]
    scene_of: np.ndarray  # [B] scene index of each row
    corners: np.ndarray  # [B, T, 5, 2] ego box corners + centre
    areas: EgoAreas
    tracks: TrackBatch
    lines: np.ndarray  # [B] shapely centerline of each row's scene
    v2: bool


def _nc(c: ProposalContext) -> np.ndarray:
    return no_at_fault_collision(c.states, c.corners, c.areas, c.tracks, scene_of=c.scene_of)


def _ttc(c: ProposalContext) -> np.ndarray:
    num_states = 32 if c.v2 else None
    return time_to_collision(
        c.states, c.corners, c.areas, c.tracks, num_states=num_states, scene_of=c.scene_of
    )


def _tlc(c: ProposalContext) -> np.ndarray:
    tlc = np.ones(len(c.states))
    for i, scene in enumerate(c.scenes):
        rows = np.flatnonzero(c.scene_of == i)
        reds = red_light_polygons(
            scene.map_api,
            scene.traffic_light_ids,
            scene.traffic_light_red,
            scene.route_lane_ids,
            c.states.shape[1],
        )
        tlc[rows] = traffic_light_compliance(c.corners[rows], reds)
    return tlc


def _lk(c: ProposalContext) -> np.ndarray:
    return lane_keeping(centerline_deviation(c.corners, c.lines), c.areas.center_in_intersection)


@dataclass(frozen=True)
class SubMetric:
    """One PDMS / EPDMS sub-metric: one row of :data:`V1_METRICS` / :data:`V2_METRICS`.

    Attributes:
        key: its key in score rows and metric dicts (``"nc"``).
        column: its NAVSIM CSV column (``"no_at_fault_collisions"``).
        short: the leaderboard's short name (``"NC"``); ``title`` the long one.
        weight: its default weight in the weighted mean; None: a multiplier (the score is the
            product of the multipliers times the weighted mean).
        compute: ``compute(ctx) -> [B]`` from the simulated proposals (:func:`batch_metrics`);
            None where the scorer derives it: EP (progress normalised against the reference)
            and the comfort terms (over the agent's states and its past).
    """

    key: str
    column: str
    short: str
    title: str
    weight: float | None = None
    compute: Callable[[ProposalContext], np.ndarray] | None = None


_NC = SubMetric("nc", "no_at_fault_collisions", "NC", "no at-fault collisions", None, _nc)
_DAC = SubMetric(
    "dac", "drivable_area_compliance", "DAC", "drivable area compliance", None,
    lambda c: dac(c.areas),
)  # fmt: skip
_DDC_TITLE = "driving direction compliance"
_EP = SubMetric("ep", "ego_progress", "EP", "ego progress", 5.0)
_TTC = SubMetric(
    "ttc", "time_to_collision_within_bound", "TTC", "time to collision within bound", 5.0, _ttc
)

#: PDMS v1.1 (``pdms.md`` 1.2), in NAVSIM's CSV column order:
#: ``NC * DAC * (5 EP + 5 TTC + 2 C + 0 DDC) / 12``.
V1_METRICS: tuple[SubMetric, ...] = (
    _NC,
    _DAC,
    _EP,
    _TTC,
    SubMetric("comfort", "comfort", "C", "comfort", 2.0),
    SubMetric(
        "ddc",
        "driving_direction_compliance",
        "DDC",
        _DDC_TITLE,
        0.0,
        lambda c: ddc(c.corners, c.areas, v2=False),
    ),  # fmt: skip
)
#: EPDMS v2 (``pdms.md`` 2), enum order of ``MultiMetricIndex`` then ``WeightedMetricIndex``:
#: ``NC DAC DDC TLC (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16`` (EC dropped -> ``/ 14``).
V2_METRICS: tuple[SubMetric, ...] = (
    _NC,
    _DAC,
    SubMetric(
        "ddc",
        "driving_direction_compliance",
        "DDC",
        _DDC_TITLE,
        None,
        lambda c: ddc(c.corners, c.areas, v2=True),
    ),  # fmt: skip
    SubMetric("tlc", "traffic_light_compliance", "TLC", "traffic light compliance", None, _tlc),
    _EP,
    _TTC,
    SubMetric("lk", "lane_keeping", "LK", "lane keeping", 2.0, _lk),
    SubMetric("hc", "history_comfort", "HC", "history comfort", 2.0),
    SubMetric("ec", "extended_comfort", "EC", "extended comfort", 2.0),
)


def metrics_of(version: str) -> tuple[SubMetric, ...]:
    """The sub-metric table of ``"v1.1"`` or ``"v2"``."""
    return V2_METRICS if version == "v2" else V1_METRICS


#: NAVSIM v1.1 CSV columns (after ``token``, ``valid``), ``pdms.md`` 1.2.
V1_COLUMNS = (*(m.column for m in V1_METRICS), "score")
#: EPDMS columns, enum order of ``MultiMetricIndex`` then ``WeightedMetricIndex``.
V2_COLUMNS = (*(m.column for m in V2_METRICS), "score")
_V1_KEYS = (*(m.key for m in V1_METRICS), "score")
_V2_KEYS = (*(m.key for m in V2_METRICS), "score")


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
        ``"raw_progress"`` and every sub-metric of the version's table that has a ``compute``
        (v1.1: ``nc, dac, ttc, ddc``; v2 adds ``tlc, lk``), each ``[B]``.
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
    lines = shapely.linestrings(
        np.concatenate([s.centerline[:, :2] for s in scenes]),
        indices=np.repeat(np.arange(len(scenes)), [len(s.centerline) for s in scenes]),
    )[scene_of]
    ctx = ProposalContext(
        scenes, states, scene_of, corners, areas, TrackBatch.stack(observations), lines,
        version == "v2",
    )  # fmt: skip
    out = {m.key: m.compute(ctx) for m in metrics_of(version) if m.compute is not None}
    out["raw_progress"] = raw_progress(corners, lines)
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


def aggregate(
    m: Mapping[str, np.ndarray],
    metrics: Sequence[SubMetric],
    weights: Sequence[float] | None = None,
    drop: Sequence[str] = (),
) -> np.ndarray:
    """Product of the multipliers times the weighted mean of the weighted sub-metrics.

    Args:
        m: sub-metric key -> values (broadcastable).
        metrics: the table (:data:`V1_METRICS` or :data:`V2_METRICS`).
        weights: the weighted sub-metrics' weights in table order (None: the table's).
        drop: weighted keys left out of the mean, with their weight (EC without a previous frame).
    """
    weighted_metrics = [x for x in metrics if x.weight is not None]
    weights = [x.weight for x in weighted_metrics] if weights is None else list(weights)
    if len(weights) != len(weighted_metrics):
        raise ValueError(
            f"{len(weights)} weights for the {len(weighted_metrics)} weighted sub-metrics "
            f"{[x.key for x in weighted_metrics]}"
        )
    weighted, total = None, 0
    for x, w in zip(weighted_metrics, weights, strict=True):
        if x.key in drop:
            continue
        term = w * m[x.key]
        weighted = term if weighted is None else weighted + term
        total += w
    return multiplier(m, metrics) * weighted / total


def multiplier(m: Mapping[str, np.ndarray], metrics: Sequence[SubMetric]) -> np.ndarray:
    """The product of the multiplier sub-metrics (v1.1: NC DAC; v2: NC DAC DDC TLC)."""
    out = None
    for x in metrics:
        if x.weight is None:
            out = m[x.key] if out is None else out * m[x.key]
    return out


def aggregate_v1(m: Mapping[str, np.ndarray], weights=None) -> np.ndarray:
    """``NC * DAC * (5 EP + 5 TTC + 2 C + 0 DDC) / 12`` per proposal (``pdms.md`` 1.2).

    ``weights``: (EP, TTC, C, DDC), the weighted sub-metrics in :data:`V1_METRICS` order.
    """
    return aggregate(m, V1_METRICS, weights)


def aggregate_v2(m: Mapping[str, np.ndarray], weights=None, with_ec: bool = True) -> np.ndarray:
    """``NC DAC DDC TLC (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16``; EC dropped -> ``/ 14``.

    ``weights``: (EP, TTC, LK, HC, EC), the weighted sub-metrics in :data:`V2_METRICS` order.
    """
    return aggregate(m, V2_METRICS, weights, drop=() if with_ec else ("ec",))
