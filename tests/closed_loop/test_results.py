import json

import pytest

from bevad.closed_loop.metrics import RouteRecord
from bevad.closed_loop.results import (
    LABELS,
    ResultsFileError,
    load_records,
    read_routes_xml,
    results_json,
    score_results,
    write_results_json,
)
from tests.closed_loop import b2d_cases

OFF_LANE = "Agent went outside its route lanes for about 20.0 meters (8.0% of the completed route)"


def _recs():
    return [
        RouteRecord(
            "RouteScenario_10_rep0", 100.0, index=0, route_length=400.0, scenario_name="Accident"
        ),
        RouteRecord(
            "RouteScenario_11_rep0",
            60.0,
            index=1,
            route_length=600.0,
            failure="Agent deviated from the route",
            infractions={
                "collisions_vehicle": ["c"],
                "outside_route_lanes": [OFF_LANE],
                "route_dev": ["d"],
            },
        ),
    ]


def test_results_json_has_leaderboard_layout_and_numbers():
    doc = results_json(_recs(), num_routes=3)
    assert set(doc) == {"_checkpoint", "entry_status", "eligible", "sensors", "values", "labels"}
    cp = doc["_checkpoint"]
    assert cp["progress"] == [2, 3]
    assert doc["labels"] == list(LABELS) and len(doc["values"]) == 15
    g = cp["global_record"]
    assert g["index"] == -1 and g["route_id"] == -1 and g["status"] == "Failed"  # 1 route missing
    ds2 = 60.0 * 0.6 * 0.92
    assert g["scores_mean"]["score_composed"] == pytest.approx((100 + ds2) / 3, abs=1e-6)
    assert float(doc["values"][0]) == pytest.approx((100 + ds2) / 3, abs=1e-3)
    # per km over driven km = 0.4 + 0.6 * 0.6
    assert g["infractions"]["collisions_vehicle"] == pytest.approx(1 / 0.76, abs=1e-3)
    assert g["infractions"]["outside_route_lanes"] == pytest.approx(0.02)
    assert g["meta"]["exceptions"] == [
        ["RouteScenario_11_rep0", 1, "Failed - Agent deviated from the route"]
    ]
    rec = cp["records"][1]
    assert rec["status"] == "Failed - Agent deviated from the route"
    assert rec["num_infractions"] == 3 and len(rec["infractions"]) == 12
    assert rec["scores"]["score_composed"] == pytest.approx(ds2, abs=1e-6)
    assert cp["records"][0]["scenario_name"] == "Accident"


def test_round_trip_through_file(tmp_path):
    path = write_results_json(tmp_path / "out" / "results.json", _recs(), num_routes=2)
    records, planned = load_records(path)
    assert planned == 2
    assert [r.to_json() for r in records] == [r.to_json() for r in _recs()]


def _bench2drive_record(route_id, status, score_route, infractions, scenario):
    full = {
        k: []
        for k in (
            "collisions_layout",
            "collisions_pedestrian",
            "collisions_vehicle",
            "red_light",
            "stop_infraction",
            "outside_route_lanes",
            "min_speed_infractions",
            "yield_emergency_vehicle_infractions",
            "scenario_timeouts",
            "route_dev",
            "vehicle_blocked",
            "route_timeout",
        )
    }
    full.update(infractions)
    return {
        "index": 0,
        "route_id": route_id,
        "status": status,
        "num_infractions": sum(map(len, full.values())),
        "infractions": full,
        "scenario_name": scenario,
        "weather_id": 3,
        "save_name": f"{scenario}_x",
        "town_name": "Town12",
        # no stored penalty / DS: recomputed from the messages
        "scores": {"score_route": score_route},
        "meta": {"route_length": 300.0, "duration_game": 40.0, "duration_system": 80.0},
    }


def test_score_real_results_merged_missing_count_zero(tmp_path):
    a = {
        "_checkpoint": {
            "progress": [1, 2],
            "records": [
                _bench2drive_record(
                    "RouteScenario_2080_rep0",
                    "Completed",
                    100.0,
                    {
                        "min_speed_infractions": [
                            "Average speed is 95.0% of the surrounding traffic's one"
                        ]
                    },
                    "YieldToEmergencyVehicle",
                ),
            ],
        },
        "entry_status": "Started",
    }
    b = {
        "_checkpoint": {
            "progress": [1, 2],
            "records": [
                _bench2drive_record(
                    "RouteScenario_1711_rep0",
                    "Failed - Simulation crashed",
                    40.0,
                    {"red_light": ["Agent ran a red light 4"]},
                    "SignalizedJunctionLeftTurn",
                ),
            ],
        }
    }
    fa, fb = tmp_path / "a.json", tmp_path / "b.json"
    fa.write_text(json.dumps(a))
    fb.write_text(json.dumps(b))
    s = score_results([fa, fb], num_routes=220)
    assert s.num_records == 2 and s.num_routes == 220
    assert s.driving_score == pytest.approx((100.0 + 40.0 * 0.7) / 220, abs=1e-6)
    assert s.success_rate == pytest.approx(1 / 220)  # min speed does not block success
    assert s.ir_d == pytest.approx(1 / 220)
    assert s.abilities["Give_Way"] == 100.0 and s.abilities["Merging"] == 0.0
    assert s.efficiency == pytest.approx(95.0)
    # without num_routes: Bench2Drive records (save_name) are out of 220, as merge_route_json
    # divides; other records by the files' progress (2 planned routes)
    assert score_results([fa, fb]).num_routes == 220
    for doc in (a, b):
        for rec in doc["_checkpoint"]["records"]:
            del rec["save_name"]
    fa.write_text(json.dumps(a))
    fb.write_text(json.dumps(b))
    assert score_results([fa, fb]).num_routes == 2

    xml = tmp_path / "routes.xml"
    xml.write_text(
        '<routes><route id="2080" town="Town12"><scenarios><scenario name="Y_1" type="YieldToEmergencyVehicle"/>'
        '</scenarios></route><route id="1711" town="Town12"><scenarios><scenario name="S_1" '
        'type="SignalizedJunctionLeftTurn"/></scenarios></route><route id="99" town="Town12"><scenarios>'
        '<scenario name="A_1" type="Accident"/></scenarios></route></routes>'
    )
    assert read_routes_xml(xml) == {
        "2080": "YieldToEmergencyVehicle",
        "1711": "SignalizedJunctionLeftTurn",
        "99": "Accident",
    }
    s = score_results([fa, fb], routes_xml=xml, junction_thresholds={"1711": 0.2})
    assert s.num_routes == 3 and s.missing == ["99"]
    assert "Overtaking" not in s.abilities  # the missing route is left out of the abilities
    assert s.abilities["Traffic_Signs"] == 0.0  # ran the red light: the junction check fails


def test_score_results_errors_name_the_file(tmp_path):
    with pytest.raises(ResultsFileError, match="needs at least one"):
        score_results([])
    with pytest.raises(ResultsFileError, match="does not exist"):
        score_results([tmp_path / "nope.json"])
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ResultsFileError, match="is not valid JSON"):
        score_results([bad])
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"foo": 1}))
    with pytest.raises(ResultsFileError, match=r"expected '_checkpoint.records'"):
        score_results([other])
    broken = tmp_path / "broken.json"
    broken.write_text(
        json.dumps(
            {
                "_checkpoint": {
                    "records": [{"route_id": "x", "status": "Perfect", "infractions": {}}]
                }
            }
        )
    )
    with pytest.raises(
        ResultsFileError, match="broken.json record 0: route record lacks field 'scores'"
    ):
        score_results([broken])


# --- real Bench2Drive / LB 2.0 files against the official tools -----------------------------------
# Files: tests/closed_loop/b2d_cases.py. Every expected value below is derived by hand from the
# official rule named next to it (Bench2Drive @ 7ec25d1, the 0.0.3 ability rule @ c644989), and
# equals what those tools print when run on the same files (docs/closed_loop.md, "Side by side").

B2D_DS_SUM = 33 * 318.348 + 9 * 358.348 + 2 * 358.35  # per type: standard, Overtaking, Give_Way


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    return b2d_cases.write_cases(tmp_path_factory.mktemp("b2d"))


def _xml(cases):
    return cases["routes"] / "routes.xml", b2d_cases.junction_thresholds()


def test_b2d220_with_scenario_names_fills_the_ability_table(cases):
    files = [cases["b2d220"] / "results.json"]
    for kwargs in ({}, {"routes_xml": _xml(cases)[0]}):  # the <Type>_1 names alone, or the XML
        s = score_results(files, junction_thresholds=_xml(cases)[1], **kwargs)
        # merge_route_json: sum(score_composed) / 220 and #(Completed/Perfect, no infraction but
        # min speed) / 220: one success per type (j = 0), two per Overtaking type, three per Give_Way
        assert s.num_routes == 220 and s.num_records == 220
        assert s.driving_score == pytest.approx(B2D_DS_SUM / 220, abs=1e-6)  # 65.669618
        assert s.success_rate == pytest.approx(57 / 220)
        # ability_benchmark (0.0.3): Overtaking 2/5, Merging and Emergency_Brake 1/5, Give_Way 3/5;
        # Traffic_Signs (19 successes + 4 junction passes per type: all but j = 2, which ran the
        # red light) / (2 x 95)
        assert s.abilities == pytest.approx(
            {
                "Overtaking": 40.0,
                "Merging": 20.0,
                "Emergency_Brake": 20.0,
                "Give_Way": 60.0,
                "Traffic_Signs": 50.0,
                "mean": 38.0,
            }
        )
        # efficiency_smoothness_benchmark.read_from_json: route means 80 (2000 % dropped), 60, 50,
        # 90, 70 -> 70
        assert s.efficiency == pytest.approx(70.0)
        assert s.missing == [] and s.duplicates == [] and s.score_disagreements == []
        assert "Bench2Drive default" in s.denominator or kwargs
    # 0.0.4: only the 76 failed Traffic_Signs routes are checked, a pass adds to the numerator:
    # (19 + 3 x 19) / 95
    v4 = score_results(files, routes_xml=_xml(cases)[0], junction_thresholds=_xml(cases)[1],
                       ability_version="0.0.4")  # fmt: skip
    assert v4.abilities["Traffic_Signs"] == pytest.approx(80.0)
    assert v4.abilities["mean"] == pytest.approx(44.0)
    # statistics_manager.compute_global_statistics over the same records: N - 1 std, per km over
    # 44 x 3.705 km driven, off-lane as total km (42 x 0.02 m), exceptions = the 88 'Failed' routes
    assert s.route_completion == pytest.approx(74.1) and s.penalty == pytest.approx(0.879996)
    assert s.driving_score_std == 32.757
    assert s.infractions_per_km["collisions_vehicle"] == 0.202
    assert s.infractions_per_km["red_light"] == 0.27
    assert s.infractions_per_km["min_speed_infractions"] == 19.973
    assert s.infractions_per_km["outside_route_lanes"] == 0.001
    assert len(s.failed) == 88


def test_b2d_reruns_are_merged_and_each_route_counts_once_in_the_abilities(cases):
    a, b = cases["duplicates"] / "a.json", cases["duplicates"] / "b.json"
    xml, thresholds = _xml(cases)
    s = score_results([a, b], routes_xml=xml, junction_thresholds=thresholds)
    # merge_route_json keeps all 223 records: the 3 failed routes now succeed (+3 x (100 - 28.35)),
    # the duplicates add 50 + 60 + 100; successes 57 + 3 + the HighwayExit re-run
    assert s.num_records == 223 and s.num_routes == 220
    assert s.driving_score == pytest.approx((B2D_DS_SUM + 3 * 71.65 + 210) / 220, abs=1e-6)
    assert s.success_rate == pytest.approx(61 / 220)
    assert sorted(s.duplicates) == [
        "RouteScenario_3000_rep0",
        "RouteScenario_3055_rep0",
        "RouteScenario_3186_rep0",
    ]
    # ability_benchmark.get_route_result: the first record of merged.json (sorted by route_id,
    # a.json's first): Overtaking 19/45, Give_Way 7/10, Emergency_Brake 13/60, Merging 16/80,
    # Traffic_Signs (20 + 77) / 190
    assert s.abilities == pytest.approx(
        {
            "Overtaking": 100 * 19 / 45,
            "Merging": 20.0,
            "Emergency_Brake": 100 * 13 / 60,
            "Give_Way": 70.0,
            "Traffic_Signs": 100 * 97 / 190,
            "mean": (100 * 19 / 45 + 20 + 100 * 13 / 60 + 70 + 100 * 97 / 190) / 5,
        }
    )
    # with b.json first, Accident's first record is the failed re-run
    swapped = score_results([b, a], routes_xml=xml, junction_thresholds=thresholds)
    assert swapped.abilities["Overtaking"] == pytest.approx(100 * 18 / 45)
    assert swapped.driving_score == s.driving_score


def test_without_n_bench2drive_divides_by_220_and_says_so(cases):
    s = score_results([cases["partial"] / "a.json"])  # 217 records, progress [217, 217]
    # merge_route_json: sum / 220 whatever the records and progress say
    assert s.num_routes == 220
    assert s.driving_score == pytest.approx((B2D_DS_SUM - 3 * 28.35) / 220, abs=1e-6)
    assert "Bench2Drive default" in s.denominator and "N = 220" in s.table()
    # the XML's 3 routes without a record are ability_benchmark's 'crashed': out of the abilities
    s = score_results([cases["partial"] / "a.json"], routes_xml=_xml(cases)[0])
    assert len(s.missing) == 3 and s.abilities["Overtaking"] == pytest.approx(100 * 18 / 44)
    assert s.denominator == "the routes in the routes XML"
    assert score_results([cases["partial"] / "a.json"], num_routes=217).num_routes == 217


def test_started_records_and_stored_score_disagreements(cases):
    s = score_results([cases["started"] / "results.json"], num_routes=4)
    # compute_global_statistics: penalty mean (1 + 0 + 1 + 0.5) / 4; exceptions: 'Failed' statuses
    assert s.penalty == pytest.approx(0.625) and s.driving_score == pytest.approx(42.5)
    assert s.failed == [("RouteScenario_12_rep0", 0, "Failed - Agent crashed")]
    assert s.started == ["RouteScenario_11_rep0"]
    # merge_route_json's success: Perfect and the clean Completed record
    assert s.success_rate == pytest.approx(2 / 4)
    # the stored 50 is used (as merge_route_json sums it) and reported against the recomputed 100
    assert s.score_disagreements == [("RouteScenario_13_rep0", 50.0, 100.0)]
    assert "differs from the recomputed one" in s.table()
    assert score_results([cases["started"] / "results.json"]).driving_score == pytest.approx(
        170 / 220, abs=1e-6
    )  # merge_route_json: 0.772727


def test_plain_leaderboard_files_keep_min_speed_by_default(cases):
    f = cases["lb2"] / "results.json"
    s = score_results([f])
    # LB 2.0's global record: N = progress[1] = 3, stored scores with the min-speed factor
    assert s.num_routes == 3 and s.denominator.startswith("the files' progress")
    assert s.driving_score == pytest.approx(83.5741) and s.penalty == pytest.approx(0.835741)
    assert s.infractions_per_km["min_speed_infractions"] == 0.667
    assert s.success_rate == pytest.approx(2 / 3)  # Bench2Drive's rule: min speed does not count
    assert s.score_disagreements == []  # LB's min-speed factor recomputes the stored penalties
    # recomputed with Bench2Drive's rule (no min-speed factor): 70, 100, 100
    assert score_results([f], min_speed_penalty=False).driving_score == pytest.approx(90.0)
    assert score_results([f], min_speed_penalty=True).driving_score == pytest.approx(83.5741)
    # merge_route_json on the same file: sum / 220
    assert score_results([f], num_routes=220).driving_score == pytest.approx(250.7223 / 220)


def test_unknown_infraction_key_blocks_success_as_the_official_tools(cases, caplog):
    s = score_results([cases["unknown_key"] / "results.json"])
    # merge_route_json: the Completed record with a 'collisions_bicycle' entry is no success: 1/220
    assert s.success_rate == pytest.approx(1 / 220) and s.driving_score == pytest.approx(200 / 220)
    assert "'collisions_bicycle'" in caplog.text


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("string_value", r"record 0 \(RouteScenario_3000_rep0\): infractions\['red_light'\] is a str"),
        ("no_infractions", r"record 0: route record lacks field 'infractions'"),
        ("null_score_route", r"record 157 \(RouteScenario_3157_rep0\): scores.score_route must be a finite number, got None"),
        ("null_route_length", r"record 0 \(RouteScenario_3000_rep0\): meta.route_length must be a finite number, got None"),
        ("not_an_object", r"record 0 is a str, not a route record object"),
    ],
)  # fmt: skip
def test_malformed_records_are_clear_errors(cases, case, message):
    with pytest.raises(ResultsFileError, match=message):
        score_results([cases[f"bad_{case}"] / "results.json"])
