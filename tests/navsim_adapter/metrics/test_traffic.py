"""EPDMS TLC and LK cases (``pdms.md`` 2.2)."""

import numpy as np
from shapely.geometry import LineString, box

from navsim_adapter.map_api import MapAPI
from navsim_adapter.metrics.boxes import ego_corners
from navsim_adapter.metrics.traffic import (
    centerline_deviation,
    lane_keeping,
    red_light_polygons,
    traffic_light_compliance,
)
from navsim_adapter.testing import kinematic_states


def light_map():
    return MapAPI(
        "tl",
        {"LANE_CONNECTOR": {"lc_on": box(30, -1.75, 40, 1.75), "lc_off": box(30, 1.75, 40, 5.25)}},
    )


def test_tlc_zero_when_entering_a_red_on_route_connector():
    m = light_map()
    corners = ego_corners(kinematic_states(10.0)[..., :3])  # front reaches x = 30 at t = 2.6 s
    red = np.ones((41, 2), dtype=bool)
    polys = red_light_polygons(m, ["lc_on", "lc_off"], red, ["lc_on"])
    assert traffic_light_compliance(corners, polys).tolist() == [0.0]


def test_tlc_one_when_red_light_is_off_route_or_green_in_time():
    m = light_map()
    corners = ego_corners(kinematic_states(10.0)[..., :3])
    red = np.ones((41, 2), dtype=bool)
    assert traffic_light_compliance(
        corners, red_light_polygons(m, ["lc_on", "lc_off"], red, ["lc_off"])
    ).tolist() == [1.0]
    red_until = np.zeros((41, 2), dtype=bool)
    red_until[:25] = True  # green from 2.5 s; the front enters at 2.6 s
    polys = red_light_polygons(m, ["lc_on", "lc_off"], red_until, ["lc_on"])
    assert traffic_light_compliance(corners, polys).tolist() == [1.0]
    # ego stopping before the connector: front at 4.049 + 12.5 = 16.5 < 30
    stop = ego_corners(kinematic_states(10.0, accel=-4.0)[..., :3])
    assert traffic_light_compliance(
        stop, red_light_polygons(m, ["lc_on", "lc_off"], red, ["lc_on"])
    ).tolist() == [1.0]


def test_lk_needs_twenty_consecutive_steps_over_half_a_metre():
    line = LineString([(-50, 0), (200, 0)])
    corners = ego_corners(kinematic_states(10.0, y=0.6)[..., :3])
    dev = centerline_deviation(corners, line)
    np.testing.assert_allclose(dev, 0.6)
    none = np.zeros((1, 41), dtype=bool)
    assert lane_keeping(dev, none).tolist() == [0.0]
    corners = ego_corners(kinematic_states(10.0, y=0.4)[..., :3])
    assert lane_keeping(centerline_deviation(corners, line), none).tolist() == [1.0]


def test_lk_intersection_steps_skip_without_resetting():
    dev = np.full((1, 41), 1.0)
    dev[0, ::10] = 0.0  # a compliant step every 10 steps resets the counter -> LK 1
    inter = np.zeros((1, 41), dtype=bool)
    assert lane_keeping(dev, inter).tolist() == [1.0]
    # the same compliant steps inside an intersection are skipped: the run continues -> LK 0
    inter[0, ::10] = True
    assert lane_keeping(dev, inter).tolist() == [0.0]
    # 19 exceedances then intersection steps only: not enough
    dev = np.zeros((1, 41))
    dev[0, :19] = 1.0
    inter = np.zeros((1, 41), dtype=bool)
    inter[0, 19:] = True
    assert lane_keeping(dev, inter).tolist() == [1.0]
