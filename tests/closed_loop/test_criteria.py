import numpy as np
import pytest

from bevad.closed_loop.criteria import Contact, CriteriaConfig, RouteMonitor, crossed_segment
from bevad.closed_loop.metrics import summarize
from bevad.logs.records import TrafficLightState

ROUTE = np.stack([np.arange(0.0, 201.0, 5.0), np.zeros(41)], axis=1)  # 200 m straight east


def _drive(mon, xs, speed=10.0, **per_tick):
    for k, x in enumerate(xs):
        kwargs = {name: fn(k, x) for name, fn in per_tick.items()}
        if mon.update(np.array([x, 0.0, 0.0]), speed, **kwargs):
            break
    return mon.finish()


def test_route_completion_passes_waypoints_and_finishes():
    mon = RouteMonitor(ROUTE, "RouteScenario_0_rep0")
    assert mon.route_length == pytest.approx(200.0) and len(mon.waypoints) == 201
    rec = _drive(mon, np.arange(0.0, 50.75, 0.5))
    assert rec.route_completion == 25.0 and not mon.done  # waypoint 50 is passed once x > 50
    rec = _drive(mon, np.arange(50.0, 205.0, 0.5))
    assert rec.route_completion == 100.0 and rec.status == "Perfect" and rec.success


@pytest.mark.parametrize(
    ("actor_class", "key", "factor"),
    [
        ("vehicle", "collisions_vehicle", 0.6),
        ("pedestrian", "collisions_pedestrian", 0.5),
        ("layout", "collisions_layout", 0.65),
    ],
)
def test_collisions_are_classified_and_deduplicated(actor_class, key, factor):
    mon = RouteMonitor(ROUTE, "r_1")

    # contact with actor 7 for 10 ticks (one collision), then actor 7 again 8 m later and 3 s
    # later (ignored: same actor within 5 s), then actor 8 at 20 m (a second collision)
    def contacts(k, x):
        if k < 10 or k == 60:
            return [Contact(7, actor_class, (x, 0.0))]
        if k == 80:
            return [Contact(8, actor_class, (x, 0.0))]
        return []

    rec = _drive(mon, np.arange(0.0, 60.0, 0.25)[:100], contacts=contacts)
    assert len(rec.infractions[key]) == 2
    assert rec.penalty == pytest.approx(factor**2)


def test_collision_ignored_when_stopped_or_unclassified():
    mon = RouteMonitor(ROUTE, "r_2")
    mon.update(np.array([1.0, 0.0, 0.0]), 0.05, contacts=[Contact(1, "vehicle")])
    mon.update(np.array([1.0, 0.0, 0.0]), 2.0, contacts=[Contact(2, "traffic_sign_pole?")])
    assert mon.finish().num_infractions == 0


def test_red_light_run_once_and_green_ignored():
    red = TrafficLightState(3, "red", np.zeros(3), stop_line=np.array([[50.0, -2.0], [50.0, 2.0]]))
    green = TrafficLightState(
        4, "green", np.zeros(3), stop_line=np.array([[80.0, -2.0], [80.0, 2.0]])
    )
    mon = RouteMonitor(ROUTE, "r_3", cfg=CriteriaConfig(ego_front=3.0))
    rec = _drive(mon, np.arange(0.0, 120.0, 0.5), traffic_lights=lambda k, x: [red, green])
    assert len(rec.infractions["red_light"]) == 1 and rec.penalty == pytest.approx(0.7)
    assert "ran a red light 3" in rec.infractions["red_light"][0]


def test_world_events_stop_yield_scenario_timeout():
    mon = RouteMonitor(ROUTE, "r_4")
    mon.update(
        np.array([1.0, 0.0, 0.0]),
        5.0,
        events=[("stop_infraction", "ran stop 2"), ("scenario_timeouts", "t")],
    )
    mon.update(
        np.array([2.0, 0.0, 0.0]),
        5.0,
        events=[("yield_emergency_vehicle_infractions", "did not yield")],
    )
    assert mon.finish().penalty == pytest.approx(0.8 * 0.7 * 0.7)
    with pytest.raises(ValueError, match="unknown event key 'stop'"):
        mon.update(np.array([3.0, 0.0, 0.0]), 5.0, events=[("stop", "x")])


def test_outside_lanes_percentage_of_completed_route():
    mon = RouteMonitor(ROUTE, "r_5")
    rec = _drive(mon, np.arange(0.0, 101.0, 0.5), outside_lanes=lambda k, x: 40.0 < x <= 50.0)
    (msg,) = rec.infractions["outside_route_lanes"]
    assert "for about 10.000 meters (10.00% of the completed route)" in msg
    assert rec.penalty == pytest.approx(0.9)


def test_route_deviation_ends_route():
    mon = RouteMonitor(ROUTE, "r_6")
    for k in range(100):
        if mon.update(np.array([0.5 * k, 0.4 * k, 0.0]), 5.0):
            break
    rec = mon.finish()
    assert rec.status == "Failed - Agent deviated from the route" and rec.infractions["route_dev"]
    assert rec.penalty == 1.0 and not rec.success


def test_blocked_timeout_and_tick_cap():
    mon = RouteMonitor(ROUTE, "r_7", cfg=CriteriaConfig(blocked_time=2.0))
    for _ in range(100):
        if mon.update(np.array([10.0, 0.0, 0.0]), 0.0):
            break
    assert mon.ticks == 41 and mon.finish().status == "Failed - Agent got blocked"

    mon = RouteMonitor(
        ROUTE, "r_8", speed_limit=10.0, cfg=CriteriaConfig(timeout_base=1.0, max_ticks=None)
    )
    # budget = 1 s + 200 m / (0.1 * 10 m/s) = 201 s
    assert mon.time_budget == pytest.approx(201.0)
    mon.cfg.timeout_base = -200.0
    mon.time_budget = 1.0
    for _ in range(100):
        if mon.update(np.array([10.0, 0.0, 0.0]), 1.0):
            break
    assert (
        mon.finish().status == "Failed - Agent timed out"
        and mon.finish().infractions["route_timeout"]
    )

    mon = RouteMonitor(ROUTE, "r_9", cfg=CriteriaConfig(max_ticks=5))
    rec = _drive(mon, np.arange(0.0, 10.0, 0.5))
    assert mon.ticks == 5 and rec.status == "Failed - TickRuntime"


def test_crashed_episode_is_recorded_as_failed_not_lost():
    mon = RouteMonitor(ROUTE, "RouteScenario_5_rep0")
    _drive(mon, np.arange(0.0, 30.0, 0.5))
    mon.crash("Simulation crashed")
    rec = mon.finish()
    assert rec.status == "Failed - Simulation crashed" and rec.route_completion == 14.5
    s = summarize([rec], num_routes=1)
    assert (
        s.num_records == 1
        and s.success_rate == 0.0
        and s.failed[0][2] == "Failed - Simulation crashed"
    )


def test_junction_threshold_and_bad_route():
    mon = RouteMonitor(ROUTE, "r_10", junction_index=99, scenario_name="SignalizedJunctionLeftTurn")
    assert mon.junction_threshold == pytest.approx((100 + 8) / 201)
    assert mon.finish().abilities == ["Merging", "Traffic_Signs"]
    with pytest.raises(ValueError, match=r"route must be a \[R >= 2, 2\] polyline"):
        RouteMonitor(np.zeros((1, 2)), "r")


def test_crossed_segment():
    a, b = np.array([0.0, -1.0]), np.array([0.0, 1.0])
    assert crossed_segment(np.array([-1.0, 0.0]), np.array([1.0, 0.0]), a, b)
    assert not crossed_segment(np.array([1.0, 0.0]), np.array([2.0, 0.0]), a, b)
    assert not crossed_segment(np.array([-1.0, 3.0]), np.array([1.0, 3.0]), a, b)
