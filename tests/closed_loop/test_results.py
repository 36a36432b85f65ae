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
        "scores": {"score_route": score_route, "score_penalty": 0.0, "score_composed": 0.0},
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
    # without num_routes: the files' progress says 2 planned routes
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
        json.dumps({"_checkpoint": {"records": [{"route_id": "x", "status": "Perfect"}]}})
    )
    with pytest.raises(ValueError, match="lacks field 'scores'"):
        score_results([broken])
