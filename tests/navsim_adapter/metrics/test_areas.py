"""Ego map flags, DAC and DDC on the straight two-lane road of ``navsim_adapter.testing``."""

import numpy as np
import pytest

from navsim_adapter.map_api import DrivableMap, MapAPI
from navsim_adapter.metrics.areas import dac, ddc, ddc_from_progress, ego_areas
from navsim_adapter.metrics.boxes import ego_corners
from navsim_adapter.testing import kinematic_states, straight_map


def areas_of(states, route=("lane_0",), map_api=None):
    corners = ego_corners(states[..., :3])
    drivable = DrivableMap(map_api or straight_map(), 0.0, 0.0)
    return corners, ego_areas(corners, states[..., :2], drivable, list(route))


@pytest.mark.parametrize(
    ("y", "expected"),
    [
        (-0.55, 1.0),  # right corners at y = -1.6985, inside the roadblock (y > -1.75)
        (-0.70, 0.0),  # right corners at y = -1.8485: a corner off the drivable area -> 0
    ],
)
def test_dac_corner_off_the_road(y, expected):
    _, areas = areas_of(kinematic_states(10.0, y=y))
    assert dac(areas).tolist() == [expected]


def test_dac_zero_if_off_road_at_a_single_step():
    states = kinematic_states(10.0)
    states[0, 20, 1] = -1.0  # one state shifted right
    _, areas = areas_of(states)
    assert areas.non_drivable[0].sum() == 1
    assert dac(areas).tolist() == [0.0]


def test_multiple_lanes_needs_two_lanes_and_no_lane_holding_all_corners():
    _, areas = areas_of(kinematic_states(10.0, y=1.75))
    assert areas.multiple_lanes.all()
    _, areas = areas_of(kinematic_states(10.0, y=0.0))
    assert not areas.multiple_lanes.any()


def test_oncoming_is_centre_outside_route_lanes():
    _, areas = areas_of(kinematic_states(10.0, y=3.5))  # in lane_1, off the route
    assert areas.oncoming.all()
    _, areas = areas_of(kinematic_states(10.0, y=3.5), route=("lane_0", "lane_1"))
    assert not areas.oncoming.any()


@pytest.mark.parametrize(
    ("speed", "expected"),
    [
        (1.5, 1.0),  # 11 steps x 0.15 m = 1.65 m < 2
        (5.0, 0.5),  # 11 x 0.5 = 5.5 m in [2, 6)
        (6.0, 0.0),  # 11 x 0.6 = 6.6 m >= 6
    ],
)
def test_ddc_windows_of_eleven_steps(speed, expected):
    corners, areas = areas_of(kinematic_states(speed, y=3.5))
    assert ddc(corners, areas).tolist() == [expected]


def test_ddc_only_counts_oncoming_steps():
    progress = np.full((1, 41), 1.0)
    progress[0, 0] = 0.0
    oncoming = np.zeros((1, 41), dtype=bool)
    oncoming[0, 5:6] = True  # 1 m in the wrong lane
    assert ddc_from_progress(progress, oncoming).tolist() == [1.0]
    oncoming[0, 5:8] = True  # 3 m
    assert ddc_from_progress(progress, oncoming).tolist() == [0.5]


def test_v2_ddc_ignores_progress_inside_intersections():
    from shapely.geometry import box

    base = straight_map()
    layers = {
        "ROADBLOCK": {"rb_0": base.get_polygon("rb_0", "ROADBLOCK")},
        "LANE": {k: base.get_polygon(k, "LANE") for k in base.ids("LANE")},
        "INTERSECTION": {"int_0": box(-60, -1.75, 400, 5.25)},
    }
    m = MapAPI("x", layers, parents=base.parents)
    corners, areas = areas_of(kinematic_states(6.0, y=3.5), map_api=m)
    assert ddc(corners, areas).tolist() == [0.0]
    assert ddc(corners, areas, v2=True).tolist() == [1.0]
