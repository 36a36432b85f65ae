"""PDM-Closed: proposals, IDM behind leaders, forecast, selection."""

import numpy as np

from navsim_adapter.pdm_closed import (
    PDMClosedConfig,
    _proposals,
    forecast_observation,
    plan_pdm_closed,
)
from navsim_adapter.pdms import ScorerConfig, score_batch
from navsim_adapter.simulation import LQRConfig
from navsim_adapter.testing import agent, straight_scene


def test_fifteen_proposals_on_three_paths():
    scene = straight_scene(10.0)
    props = _proposals(scene, forecast_observation(scene), PDMClosedConfig())
    assert props.shape == (15, 41, 3)
    np.testing.assert_allclose(props[:5, 1:, 1], 0.0, atol=1e-9)  # centerline first
    np.testing.assert_allclose(props[5:10, 1:, 1], -1.0, atol=1e-9)
    np.testing.assert_allclose(props[10:, 1:, 1], 1.0, atol=1e-9)
    # the slowest IDM target (0.2 * 15 m/s) makes the least progress
    assert props[0, -1, 0] < props[4, -1, 0]


def test_free_road_drives_at_the_speed_limit():
    plan = plan_pdm_closed(straight_scene(10.0))
    assert plan.shape == (40, 3)
    # accelerates at <= 1.5 m/s^2 from 10 m/s: 4 s cover between 40 m and 52 m
    assert 40.0 < plan[-1, 0] <= 52.0


def test_stops_behind_a_parked_car_without_collision():
    scene = straight_scene(10.0, [agent("car", x=30.0)])
    plan = plan_pdm_closed(scene)
    assert plan[-1, 0] + 4.049 < 30.0 - 2.25  # front bumper short of the car's rear
    row = score_batch([scene], [plan[4::5]], references={scene.token: plan})[0]
    assert row["nc"] == 1.0


def test_forecast_is_constant_velocity_and_flips_reversing_heading():
    scene = straight_scene(5.0, [agent("car", x=20.0, vx=-3.0), agent("car", x=300.0)])
    f = forecast_observation(scene)
    assert len(f) == 1  # the car 300 m away is outside the 100 m radius
    np.testing.assert_allclose(f.xy[10, 0], [17.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(f.heading[0, 0], np.pi)


def test_pinv_and_solve_agree():
    scene = straight_scene(8.0, [agent("car", x=40.0, vx=5.0)])
    plan = np.stack([np.arange(1, 9) * 4.0, np.linspace(0, 1, 8), np.zeros(8)], -1)
    a = score_batch([scene], [plan], ScorerConfig(lqr=LQRConfig(solver="pinv")))[0]
    b = score_batch([scene], [plan], ScorerConfig(lqr=LQRConfig(solver="solve")))[0]
    assert abs(a["score"] - b["score"]) < 1e-9
