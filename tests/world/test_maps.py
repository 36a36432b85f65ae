import numpy as np
import pytest
from shapely.geometry import Point

from bevad.world.lane_graph import MapError
from bevad.world.maps import BUILTIN_MAPS, EVAL_MAPS, TRAIN_MAPS, MapConfig, generate_map, make_map


def test_same_seed_same_map_other_seed_other_map():
    cfg = MapConfig(grid=(3, 3), highway=False)
    a, b, c = generate_map("x", 5, cfg), generate_map("x", 5, cfg), generate_map("x", 6, cfg)
    assert a.to_dict() == b.to_dict()
    assert a.to_dict() != c.to_dict()


def test_unknown_map_and_bad_config_raise():
    with pytest.raises(MapError, match="unknown map 'town99'; built-in maps are"):
        make_map("town99")
    with pytest.raises(MapError, match="highway needs a grid at least 4 nodes wide"):
        generate_map("x", 0, MapConfig(grid=(3, 3), highway=True))


def test_builtin_maps_cover_the_required_features():
    lanes_per_dir, arms, controls, ramps, kinds, speeds = set(), set(), set(), set(), set(), []
    for mid in BUILTIN_MAPS:
        m = make_map(mid)
        for rb in m.roadblocks.values():
            if not rb.is_connector:
                lanes_per_dir.add(sum(m.lanes[i].kind == "driving" for i in rb.lane_ids))
        for x in m.intersections.values():
            arms.add(x.n_arms)
            controls.add(x.control)
        ramps |= {ln.ramp for ln in m.lanes.values() if ln.ramp}
        kinds |= {ln.kind for ln in m.lanes.values()}
        speeds += [ln.speed_limit for ln in m.lanes.values() if not ln.is_connector]
        assert m.crosswalks and m.stop_lines
    assert {1, 2, 3} <= lanes_per_dir
    assert {3, 4} <= arms
    assert {"signal", "stop", "none"} == controls
    assert ramps == {"on", "off"}
    assert {"driving", "parking", "shoulder"} == kinds
    assert min(speeds) >= 4.0 and max(speeds) > 24.0  # parking crawl ... highway
    assert set(EVAL_MAPS).isdisjoint(TRAIN_MAPS)


def test_ramps_join_the_highway():
    m = make_map("town01")
    on = next(ln for ln in m.lanes.values() if ln.ramp == "on")
    off = next(ln for ln in m.lanes.values() if ln.ramp == "off")
    hw = m.lanes[on.successors[0]]
    assert hw.speed_limit > 20.0 and on.yield_to  # merging traffic yields to the highway lane
    assert m.lanes[off.predecessors[0]].speed_limit > 20.0
    assert m.lanes[on.predecessors[0]].is_connector and m.lanes[off.successors[0]].is_connector


def test_signal_phases_never_green_together_across_phases():
    m = make_map("town06")
    by_x = {}
    for h in m.signals.values():
        by_x.setdefault(h.intersection_id, []).append(h)
    for heads in by_x.values():
        for t in np.arange(0.0, 120.0, 0.5):
            green = {h.phase for h in heads if h.state(t) == "green"}
            assert len(green) <= 1


def test_junctions_reach_the_corners_of_parking_and_shoulder_strips():
    # A strip (2.6-2.8 m, no connectors) ends at the mouth of a junction arm; the junction
    # polygon must cover its end corners, or the road steps in there by 1.6 m (a notch the
    # scorer's tracker cut; tests/world/test_expert_log_agreement.py).
    checked = 0
    for mid in BUILTIN_MAPS:
        m = make_map(mid)
        inters = list(m.intersections.values())
        for ln in m.lanes.values():
            if ln.kind == "driving":
                continue
            for end in (0, -1):
                p, h = ln.centerline[end], ln.headings[end]
                if min(x.polygon.distance(Point(p)) for x in inters) > 0.5:
                    continue  # this end is not at a junction
                n = np.array([-np.sin(h), np.cos(h)]) * ln.width / 2
                for corner in (p + n, p - n):
                    near = min(inters, key=lambda x: x.polygon.distance(Point(p)))
                    assert near.polygon.buffer(1e-6).covers(Point(corner)), (mid, ln.id, end)
                    checked += 1
    assert checked > 50
