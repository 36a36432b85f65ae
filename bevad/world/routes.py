"""Route generation as in the paper's supplement: trigger point, bidirectional search, parameters.

1. **Trigger point selection** (coarse to fine): each scenario names a coarse location class
   (``intersection``, ``no_intersection``, ``ramp``); candidates of that class are collected
   exhaustively from every map (connectors, points every 10 m along lanes, ramp lanes) and then
   refined by the scenario's own criteria (:meth:`Scenario.triggers`; e.g. a signalised junction
   with a left turn, a lane with a parking lane on the right and an oncoming lane on the left).
2. **Route planning**: a bidirectional search over the lane graph walks backward from the trigger
   to a start and forward to an end, at distances on a 5 m grid inside the scenario's intervals.
   Walks never enter another junction (bends at map corners, which have no conflicts, are
   allowed).
3. **Scenario parameters** are sampled from the scenario's intervals.

:func:`count_combinations` counts the unique route-scenario combinations (trigger x start x end);
:func:`sample_instances` samples them with a uniform scenario distribution;
:func:`data_scaling_splits` builds nested splits that double in size with the same distribution
(the paper's data-scaling protocol); :func:`heldout_split` draws from maps held out for
closed-loop evaluation.

Examples:
    >>> insts = sample_instances(4, seed=0, maps=["town02"], scenarios=["RedLight", "StopSign"])
    >>> sorted({i.scenario for i in insts})
    ['RedLight', 'StopSign']
"""

from __future__ import annotations

import functools
import logging

import numpy as np

from bevad.world.lane_graph import RoadMap
from bevad.world.maps import EVAL_MAPS, TRAIN_MAPS, make_map
from bevad.world.path import CHANGE_LENGTH
from bevad.world.scenarios import ScenarioError, ScenarioInstance, get_scenario, scenario_names

__all__ = [
    "RouteError",
    "count_combinations",
    "data_scaling_splits",
    "heldout_split",
    "route_options",
    "sample_instances",
]

log = logging.getLogger(__name__)
GRID = 5.0  # m between distinct start / end points (2 m on ramps)


class RouteError(ValueError):
    """Bad arguments to the route generator (sizes, maps, scenarios)."""


def _passable(m: RoadMap, lane_id: int, bends: bool = True) -> bool:
    ln = m.lanes[lane_id]
    if ln.kind != "driving":
        return False
    return not ln.is_connector or (bends and m.intersections[ln.intersection_id].control == "none")


def _walk(
    m: RoadMap,
    lane_id: int,
    s: float,
    lo: float,
    hi: float,
    forward: bool,
    grid_step: float = GRID,
    bends: bool = True,
) -> list[tuple[list[int], float]]:
    """Every point ``lo..hi`` metres from ``(lane_id, s)`` on a grid, without junctions.

    Returns:
        ``[(lanes, s_end)]``: lanes from the trigger lane outward (reversed for backward walks,
        so the list always runs in driving order) and the arc length of the point on its last
        (first) lane.
    """
    out = []
    grid = np.arange(lo, hi + 1e-6, grid_step)
    stack = [([lane_id], s, 0.0)]
    while stack:
        lanes, pos, done = stack.pop()
        lane = m.lanes[lanes[-1] if forward else lanes[0]]
        room = lane.length - pos if forward else pos
        for d in grid[(grid > done) & (grid <= done + room)]:
            end = pos + (d - done) if forward else pos - (d - done)
            out.append((list(lanes), float(end)))
        if done + room >= hi:
            continue
        nxt = lane.successors if forward else lane.predecessors
        for n in nxt:
            if _passable(m, n, bends) and n not in lanes:
                chain = lanes + [n] if forward else [n] + lanes
                stack.append((chain, 0.0 if forward else m.lanes[n].length, done + room))
    return out


def route_options(name: str, m: RoadMap, trigger: tuple[int, float]) -> tuple[list, list]:
    """Start and end options of scenario ``name`` at ``trigger``: ``(starts, ends)``.

    Each start is ``(lanes up to the trigger lane, s_start)``, each end ``(lanes from the trigger
    lane, s_end)``.
    """
    sc = get_scenario(name)
    lane_id, s = trigger
    if name == "ParkingExit":
        park = m.lanes[lane_id]
        drive = m.lanes[park.left_id]
        ds, _ = drive.project(park.interpolate(s)[:2])
        ends = _walk(m, drive.id, ds, max(sc.after[0], CHANGE_LENGTH + 15.0), sc.after[1], True)
        return [([lane_id], s)], [([lane_id] + lanes, e) for lanes, e in ends]
    if m.lanes[lane_id].is_connector:
        pred, succ = m.lanes[lane_id].predecessors[0], m.lanes[lane_id].successors[0]
        length = m.lanes[lane_id].length
        starts = [
            (lanes + [lane_id], st)
            for lanes, st in _walk(m, pred, m.lanes[pred].length, *sc.before, False)
        ]
        ends = [
            ([lane_id] + lanes, e)
            for lanes, e in _walk(
                m, succ, 0.0, max(0.0, sc.after[0] - length), sc.after[1] - length, True
            )
        ]
        return starts, ends
    # the few ramps get a finer grid so ramp scenarios have enough distinct routes
    step = GRID / 2.5 if sc.location == "ramp" else GRID
    starts = _walk(m, lane_id, s, *sc.before, False, step, sc.cross_bends)
    ends = _walk(m, lane_id, s, *sc.after, True, step, sc.cross_bends)
    if name == "HighwayExit":
        # start one lane further left, so the route includes the lane change to the exit lane
        starts = [
            ([m.lanes[lanes[0]].left_id] + lanes, st)
            for lanes, st in starts
            if m.lanes[lanes[0]].left_id is not None
            and m.lanes[lanes[0]].length - st > CHANGE_LENGTH + 25.0
        ]
    return starts, ends


def _instance(name, m, trigger, start, end, params, seed) -> ScenarioInstance:
    (s_lanes, s0), (e_lanes, e1) = start, end
    lanes = s_lanes[:-1] + e_lanes
    change_at = (
        {0: s0 + 2.0} if len(lanes) > 1 and lanes[1] not in m.lanes[lanes[0]].successors else {}
    )
    return ScenarioInstance(
        name,
        m.map_id,
        [int(x) for x in lanes],
        round(float(s0), 2),
        round(float(e1), 2),
        int(trigger[0]),
        round(float(trigger[1]), 2),
        params,
        int(seed),
        change_at,
    )


@functools.lru_cache(maxsize=256)
def _triggers(name: str, map_id: str) -> tuple[tuple[int, float], ...]:
    return tuple(get_scenario(name).triggers(make_map(map_id)))


def count_combinations(
    maps: tuple[str, ...] = TRAIN_MAPS, scenarios: tuple[str, ...] | None = None
) -> dict[str, int]:
    """Unique route-scenario combinations (trigger x start x end) per scenario over ``maps``."""
    names = scenarios or tuple(scenario_names())
    counts = {}
    for name in names:
        total = 0
        for map_id in maps:
            m = make_map(map_id)
            for trig in _triggers(name, map_id):
                starts, ends = route_options(name, m, trig)
                total += len(starts) * len(ends)
        counts[name] = total
    return counts


def _check(maps, scenarios):
    from bevad.world.maps import BUILTIN_MAPS

    bad = [m for m in maps if m not in BUILTIN_MAPS]
    if bad:
        raise RouteError(f"unknown maps {bad}; built-in maps are {sorted(BUILTIN_MAPS)}")
    for name in scenarios:
        try:
            get_scenario(name)
        except ScenarioError as err:
            raise RouteError(str(err)) from None


def sample_instances(
    n: int,
    seed: int = 0,
    maps: tuple[str, ...] | list[str] = TRAIN_MAPS,
    scenarios: list[str] | None = None,
) -> list[ScenarioInstance]:
    """``n`` unique scenario instances with a uniform scenario distribution.

    Scenarios are dealt in shuffled rounds (each round has every scenario once), so every prefix
    of the list is balanced to within one instance per scenario. Within a scenario, the map, the
    trigger point, the start and the end are drawn uniformly.

    Raises:
        RouteError: for an unknown map or scenario, or if ``n`` is negative.
    """
    if n < 0:
        raise RouteError(f"n={n}: the number of instances must be >= 0")
    maps = tuple(maps)
    names = list(scenarios or scenario_names())
    _check(maps, names)
    rng = np.random.default_rng(seed)
    where = {name: [mid for mid in maps if _triggers(name, mid)] for name in names}
    names = [name for name in names if where[name]]
    if not names:
        raise RouteError(f"no scenario of {scenarios} has a trigger point on maps {list(maps)}")
    out: list[ScenarioInstance] = []
    seen: set = set()
    while len(out) < n:
        for name in rng.permutation(names):
            if len(out) >= n:
                break
            for tries in range(50):
                mid = where[name][int(rng.integers(len(where[name])))]
                m = make_map(mid)
                trigs = _triggers(name, mid)
                trig = trigs[int(rng.integers(len(trigs)))]
                starts, ends = route_options(name, m, trig)
                if not starts or not ends:
                    continue
                start = starts[int(rng.integers(len(starts)))]
                end = ends[int(rng.integers(len(ends)))]
                params = get_scenario(name).sample_parameters(rng)
                inst = _instance(str(name), m, trig, start, end, params, rng.integers(2**31))
                # a fresh route first; after many tries a known route with new parameters
                if inst.route_key() not in seen or (tries >= 40 and inst.key() not in seen):
                    seen.add(inst.route_key())
                    seen.add(inst.key())
                    out.append(inst)
                    break
            else:
                raise RouteError(
                    f"could not find a fresh route for scenario {name} on maps {where[name]}"
                )
    return out


def data_scaling_splits(
    sizes: tuple[int, ...] = (250, 500, 1000, 2000, 4000, 8000),
    seed: int = 0,
    maps: tuple[str, ...] = TRAIN_MAPS,
) -> dict[str, list[ScenarioInstance]]:
    """Nested training splits that double in size, each with the uniform scenario distribution.

    Returns:
        ``{"train_<n>": instances}``; each split is a prefix of the next.

    Raises:
        RouteError: if the sizes do not double.
    """
    sizes = tuple(int(x) for x in sizes)
    if (
        not sizes
        or any(b != 2 * a for a, b in zip(sizes, sizes[1:], strict=False))
        or sizes[0] <= 0
    ):
        raise RouteError(
            f"sizes={sizes}: each split must be twice the previous one, e.g. (250, 500, 1000)"
        )
    master = sample_instances(sizes[-1], seed=seed, maps=maps)
    return {f"train_{n}": master[:n] for n in sizes}


def heldout_split(
    n: int, seed: int = 10_000, maps: tuple[str, ...] = EVAL_MAPS
) -> list[ScenarioInstance]:
    """``n`` instances on the maps held out for closed-loop evaluation (disjoint from training)."""
    overlap = set(maps) & set(TRAIN_MAPS)
    if overlap:
        raise RouteError(
            f"held-out maps {sorted(overlap)} are training maps; use {list(EVAL_MAPS)}"
        )
    return sample_instances(n, seed=seed, maps=maps)
