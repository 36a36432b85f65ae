import pytest

from bevad.closed_loop.metrics import (
    ABILITIES,
    INFRACTION_KEYS,
    RouteRecord,
    abilities_for_scenario,
    ability_scores,
    infraction_penalty,
    route_key,
    scenario_type,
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
    with pytest.raises(ValueError, match="smaller than the 4 distinct routes"):
        summarize(_records(), num_routes=3)
    # a re-run of a route is a second record, not a second route: N = 4 still fits
    assert summarize([*_records(), _records()[0]], num_routes=4).num_records == 5
    with pytest.raises(ValueError, match="num_routes must be > 0"):
        summarize([], num_routes=0)


def test_bench2drive_scenario_names_map_to_their_type():
    # Bench2Drive's records carry the XML scenario *name* (<Type>_1); ability_benchmark.py looks up
    # the XML *type*, which is the name without the instance suffix
    assert scenario_type("Accident_1") == "Accident"
    assert scenario_type("T_Junction_1") == "T_Junction"  # a type with an underscore of its own
    assert scenario_type("MergerIntoSlowTrafficV2_3") == "MergerIntoSlowTrafficV2"
    assert scenario_type("Accident") == "Accident"
    assert scenario_type("NotAType_1") == "NotAType_1"  # unknown: returned as is
    assert abilities_for_scenario("PedestrianCrossing_1") == ["Emergency_Brake", "Traffic_Signs"]
    assert abilities_for_scenario("NotAType_1") == []
    assert RouteRecord("RouteScenario_7_rep0", 100.0, scenario_name="Accident_1").abilities == [
        "Overtaking"
    ]
    assert route_key("RouteScenario_1711_rep0") == "1711"


def test_ability_counts_each_route_once_with_its_first_record():
    # ability_benchmark.get_route_result returns the first record whose id matches the XML route
    first = RouteRecord("RouteScenario_5_rep0", 100.0, scenario_name="Accident_1")
    rerun = RouteRecord("RouteScenario_5_rep0", 30.0, scenario_name="Accident_1", failure="x")
    other = RouteRecord("RouteScenario_6_rep0", 30.0, scenario_name="Accident_1", failure="x")
    assert ability_scores([first, rerun, other])["Overtaking"] == pytest.approx(50.0)  # 1 / 2
    assert ability_scores([rerun, first, other])["Overtaking"] == 0.0  # 0 / 2
    s = summarize([first, rerun, other], num_routes=2)
    # merge_route_json sums every record: (100 + 30 + 30) / 2, one success of 2
    assert s.driving_score == pytest.approx(80.0) and s.success_rate == pytest.approx(0.5)
    assert s.duplicates == ["RouteScenario_5_rep0"]


def test_started_record_keeps_penalty_zero_and_is_not_an_exception():
    # statistics_manager.RouteRecord.__init__: status 'Started', every score 0; the global record's
    # exceptions (compute_global_statistics) take only statuses containing 'Failed'
    started = RouteRecord("RouteScenario_1_rep0", 0.0, status="Started")
    assert started.penalty == 0.0 and started.driving_score == 0.0 and not started.success
    failed = RouteRecord("RouteScenario_2_rep0", 20.0, failure="Agent crashed")
    s = summarize([started, failed, RouteRecord("RouteScenario_3_rep0", 100.0)], num_routes=3)
    assert s.penalty == pytest.approx(2 / 3)  # (0 + 1 + 1) / 3
    assert s.failed == [("RouteScenario_2_rep0", 0, "Failed - Agent crashed")]
    assert s.started == ["RouteScenario_1_rep0"]
    assert "started but never scored" in s.table()


def test_stored_scores_win_and_disagreements_are_reported():
    off = OFF_LANE.format(m=0.02, p=0.0)  # the message rounds 0.002 % to 0.0
    rec = RouteRecord(
        "RouteScenario_1_rep0",
        100.0,
        infractions={"outside_route_lanes": [off]},
        stored_penalty=0.99998,
        stored_driving_score=99.998,
    )
    assert rec.penalty == 0.99998 and rec.driving_score == 99.998
    assert rec.recomputed_penalty == 1.0
    assert rec.score_disagreement() is None  # 0.002 is the message's rounding
    edited = RouteRecord(
        "RouteScenario_2_rep0", 100.0, stored_penalty=0.5, stored_driving_score=50.0
    )
    assert edited.score_disagreement() == (50.0, 100.0)
    # only the penalty stored: DS = RC x stored penalty
    assert RouteRecord("r_3", 80.0, stored_penalty=0.5).driving_score == 40.0
    assert RouteRecord("r_4", 80.0).score_disagreement() is None  # nothing stored


def test_unknown_infraction_keys_block_success_but_cannot_be_recomputed():
    # merge_route_json / ability_benchmark.get_infraction_status: any non-empty list other than
    # min_speed_infractions makes the route unsuccessful, whatever its key
    rec = RouteRecord(
        "RouteScenario_1_rep0",
        100.0,
        status="Completed",
        other_infractions={"collisions_bicycle": ["hit"]},
        stored_penalty=1.0,
        stored_driving_score=100.0,
    )
    assert not rec.success and rec.num_infractions == 1 and rec.driving_score == 100.0
    assert rec.to_json()["infractions"]["collisions_bicycle"] == ["hit"]
    rec.stored_penalty = rec.stored_driving_score = None
    with pytest.raises(ValueError, match=r"cannot recompute the penalty.*'collisions_bicycle'"):
        _ = rec.penalty
