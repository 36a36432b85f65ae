import pytest

from bevad.closed_loop.metrics import (
    ABILITIES,
    INFRACTION_KEYS,
    RouteRecord,
    ability_scores,
    infraction_penalty,
    summarize,
)

OFF_LANE = "Agent went outside its route lanes for about {m} meters ({p}% of the completed route)"
MIN_SPEED = "Average speed is {p}% of the surrounding traffic's one"


@pytest.mark.parametrize(
    ("key", "factor"),
    [
        ("collisions_pedestrian", 0.50),
        ("collisions_vehicle", 0.60),
        ("collisions_layout", 0.65),
        ("red_light", 0.70),
        ("stop_infraction", 0.80),
        ("scenario_timeouts", 0.70),
        ("yield_emergency_vehicle_infractions", 0.70),
        ("route_dev", 1.0),
        ("vehicle_blocked", 1.0),
        ("route_timeout", 1.0),
    ],
)
def test_each_infraction_has_its_leaderboard_factor(key, factor):
    rec = RouteRecord("RouteScenario_3_rep0", 80.0, infractions={key: ["x"]})
    assert rec.penalty == pytest.approx(factor)
    assert rec.driving_score == pytest.approx(80.0 * factor)
    assert not rec.success
    # repeats compound
    assert infraction_penalty({key: ["a", "b"]}) == pytest.approx(factor**2)


def test_outside_lanes_and_min_speed_factors():
    assert infraction_penalty(
        {"outside_route_lanes": [OFF_LANE.format(m=12.0, p=7.5)]}
    ) == pytest.approx(0.925)
    min_speed = {"min_speed_infractions": [MIN_SPEED.format(p=79.63)]}
    assert infraction_penalty(min_speed) == 1.0  # Bench2Drive / BevAD: no min-speed penalty
    assert infraction_penalty(min_speed, min_speed_penalty=True) == pytest.approx(0.93889)
    # the real LB output the spec checks: one yield event plus min speed at 79.63 %
    both = {**min_speed, "yield_emergency_vehicle_infractions": ["y"]}
    assert infraction_penalty(both, min_speed_penalty=True) == 0.657223
    with pytest.raises(ValueError, match="lacks 'for about <m> meters"):
        infraction_penalty({"outside_route_lanes": ["went off"]})
    with pytest.raises(ValueError, match="unknown infraction key 'collision'"):
        infraction_penalty({"collision": ["a"]})


def test_status_and_success_rules():
    assert RouteRecord("r_1", 100.0).status == "Perfect"
    only_min_speed = RouteRecord(
        "r_2", 100.0, infractions={"min_speed_infractions": [MIN_SPEED.format(p=90)]}
    )
    assert only_min_speed.status == "Completed" and only_min_speed.success
    assert (
        RouteRecord("r_3", 40.0, failure="Agent got blocked").status == "Failed - Agent got blocked"
    )
    assert not RouteRecord("r_4", 99.9).success
    with pytest.raises(ValueError, match=r"route_completion must be in \[0, 100\]"):
        RouteRecord("r_5", 120.0)
    with pytest.raises(ValueError, match="unknown infraction key 'crash'"):
        RouteRecord("r_6", 10.0, infractions={"crash": ["x"]})


def _records():
    return [
        RouteRecord("RouteScenario_1_rep0", 100.0, scenario_name="Accident", route_length=1000.0),
        RouteRecord(
            "RouteScenario_2_rep0",
            100.0,
            scenario_name="YieldToEmergencyVehicle",
            route_length=500.0,
            infractions={
                "min_speed_infractions": [MIN_SPEED.format(p=80.0), MIN_SPEED.format(p=100.0)]
            },
        ),
        RouteRecord(
            "RouteScenario_3_rep0",
            100.0,
            scenario_name="PedestrianCrossing",
            route_length=500.0,
            junction_threshold=0.5,
            infractions={
                "collisions_layout": ["wall"],
                "outside_route_lanes": [OFF_LANE.format(m=50.0, p=10.0)],
            },
        ),
        RouteRecord(
            "RouteScenario_4_rep0",
            50.0,
            scenario_name="SignalizedJunctionLeftTurn",
            route_length=2000.0,
            junction_threshold=0.4,
            failure="Agent got blocked",
            infractions={
                "collisions_vehicle": ["car"],
                "collisions_pedestrian": ["walker"],
                "red_light": ["red"],
                "stop_infraction": ["stop"],
                "vehicle_blocked": ["blocked"],
            },
        ),
    ]


def test_summary_against_hand_computed_records():
    recs = _records()
    assert [r.driving_score for r in recs] == [100.0, 100.0, 58.5, 8.4]
    s = summarize(
        recs, num_routes=5, planned_route_ids=[f"RouteScenario_{i}_rep0" for i in range(1, 6)]
    )
    assert s.driving_score == pytest.approx((100 + 100 + 58.5 + 8.4) / 5)
    assert s.success_rate == pytest.approx(2 / 5)
    assert s.ir_s == pytest.approx((1 + 1) / 5)  # layout collision + one off-lane route
    assert s.ir_d == pytest.approx(4 / 5)  # vehicle + pedestrian + red light + stop sign
    assert s.route_completion == pytest.approx(350 / 5)
    assert s.missing == ["RouteScenario_5_rep0"]
    # per km: driven 1.0 + 0.5 + 0.5 + 1.0 km; off-lane is total km, not normalised
    assert s.infractions_per_km["collisions_vehicle"] == pytest.approx(1 / 3.0, abs=1e-3)
    assert s.infractions_per_km["outside_route_lanes"] == pytest.approx(0.05)
    assert s.efficiency == pytest.approx(90.0)  # the one route with min-speed values
    assert s.failed == [("RouteScenario_4_rep0", 0, "Failed - Agent got blocked")]
    # LB std: squared deviations of the records over N - 1
    mean = s.driving_score
    expected_std = (sum((v - mean) ** 2 for v in (100, 100, 58.5, 8.4)) / 4) ** 0.5
    assert s.driving_score_std == pytest.approx(expected_std, abs=1e-3)
    assert "IR_s" in s.table() and "Traffic_Signs" in s.table()


def test_abilities_v003_and_v004():
    recs = _records()
    v3 = ability_scores(recs)
    # TS: route 3 (fails, junction passed) and route 4 (fails, ran the red) each count twice
    assert v3 == pytest.approx(
        {
            "Overtaking": 100.0,
            "Merging": 0.0,
            "Emergency_Brake": 0.0,
            "Give_Way": 100.0,
            "Traffic_Signs": 25.0,
            "mean": 45.0,
        }
    )
    v4 = ability_scores(recs, version="0.0.4")
    assert v4["Traffic_Signs"] == pytest.approx(50.0) and v4["mean"] == pytest.approx(50.0)
    with pytest.raises(ValueError, match="ability version must be"):
        ability_scores(recs, version="1")


def test_ability_table_matches_bench2drive_sizes():
    assert [len(ABILITIES[a]) for a in ABILITIES] == [9, 16, 12, 2, 19]
    assert len(INFRACTION_KEYS) == 12


def test_missing_routes_count_zero_and_bad_n():
    recs = _records()[:1]
    assert summarize(recs, num_routes=220).driving_score == pytest.approx(
        100 / 220, abs=1e-6
    )  # rounded to 6 dp like LB
    with pytest.raises(ValueError, match="smaller than the 4 records"):
        summarize(_records(), num_routes=3)
    with pytest.raises(ValueError, match="num_routes must be > 0"):
        summarize([], num_routes=0)
