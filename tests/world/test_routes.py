from collections import Counter

import pytest

from bevad.world.maps import EVAL_MAPS, TRAIN_MAPS, make_map
from bevad.world.path import RoutePath
from bevad.world.routes import (
    RouteError,
    count_combinations,
    data_scaling_splits,
    heldout_split,
    sample_instances,
)
from bevad.world.scenarios import scenario_names


def test_more_than_1e5_unique_route_scenario_combinations():
    counts = count_combinations()
    print({k: v for k, v in sorted(counts.items())})
    assert sum(counts.values()) > 100_000
    assert all(v > 0 for v in counts.values())


def test_sampling_is_uniform_over_scenarios_and_unique():
    names = scenario_names()
    insts = sample_instances(3 * len(names) + 5, seed=4)
    counts = Counter(i.scenario for i in insts)
    assert set(counts) == set(names)
    assert max(counts.values()) - min(counts.values()) <= 1
    assert len({i.key() for i in insts}) == len(insts)
    assert sample_instances(6, seed=4) == insts[:6]  # deterministic prefix


def test_routes_are_drivable_and_avoid_other_junctions():
    for inst in sample_instances(2 * len(scenario_names()), seed=9):
        m = make_map(inst.map_id)
        path = RoutePath(m, inst.route_lanes, inst.start_s, inst.end_s, inst.change_at)
        assert path.length > 20.0
        assert inst.trigger_lane in inst.route_lanes
        junctions = {
            m.lanes[i].intersection_id
            for i in inst.route_lanes
            if m.lanes[i].is_connector
            and m.intersections[m.lanes[i].intersection_id].control != "none"
        }
        assert len(junctions) <= 1, inst


def test_data_scaling_splits_double_and_nest():
    splits = data_scaling_splits(sizes=(32, 64, 128), seed=2)
    sizes = [len(v) for v in splits.values()]
    assert sizes == [32, 64, 128]
    small, mid, big = splits.values()
    assert mid[:32] == small and big[:64] == mid
    n = len(scenario_names())
    for split in splits.values():
        c = Counter(i.scenario for i in split)
        assert max(c.values()) - min(c.values()) <= 1 or len(split) < n
    with pytest.raises(RouteError, match="twice the previous"):
        data_scaling_splits(sizes=(10, 30))


def test_heldout_split_uses_only_eval_maps():
    insts = heldout_split(8)
    assert {i.map_id for i in insts} <= set(EVAL_MAPS)
    assert not set(EVAL_MAPS) & set(TRAIN_MAPS)
    with pytest.raises(RouteError, match="are training maps"):
        heldout_split(2, maps=TRAIN_MAPS[:1])


def test_bad_arguments_raise_clear_errors():
    with pytest.raises(RouteError, match="unknown maps"):
        sample_instances(1, maps=["nowhere"])
    with pytest.raises(RouteError, match="unknown scenario"):
        sample_instances(1, scenarios=["Nope"])
    with pytest.raises(RouteError, match="must be >= 0"):
        sample_instances(-1)
