"""Hand-built Bench2Drive / Leaderboard 2.0 results files for the results-scoring tests.

Records look the way the Bench2Drive leaderboard fork writes them (``statistics_manager.RouteRecord``
through ``vars()``: all 12 infraction keys, ``scores``, ``meta``, ``scenario_name`` = the routes
XML's scenario *name* ``<Type>_1``, ``weather_id``, ``save_name``, ``town_name``), with message
wording from its ``atomic_criteria.py``. The same files were scored by the official tools for the
side-by-side table in ``docs/closed_loop.md``; :func:`write_cases` writes them all.

The 220-route set (:func:`case_220`): 44 scenario types x 5 routes, route id ``3000 + 5 t + j``
(t: type index in :data:`TYPES`, j = 0..4). Outcome by j (the same for every type, except where
noted), min-speed entries as the fork writes them at every checkpoint reached:

==  ==================================  =====  ========  ==========  ============================
j   status, infractions                 RC     penalty   DS          min-speed % (route mean)
==  ==================================  =====  ========  ==========  ============================
0   Completed                           100    1         100         19 x 80, one 2000 (80)
1   Completed, 1 vehicle collision      100    0.6       60          20 x 60 (60)
2   Failed - blocked, 1 red light       40.5   0.7       28.35       8 x 50 (50)
3   Completed, off-lane "0.0%"          100    0.99998   99.998      20 x 90 (90)
4   Failed - deviated                   30     1         30          6 x 70 (70)
==  ==================================  =====  ========  ==========  ============================

Overtaking types: j = 1 has no collision (a success, DS 100). Give_Way types: j = 1 as Overtaking,
and j = 3 is clean (a success, DS 100). Junction thresholds (c + 8) / #waypoints: 0.25 for every
route.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

KEYS = (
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

# The 44 types of bench2drive220.xml, grouped by the first ability that lists them in
# ability_benchmark.py's ``Ability`` table (written out here, not taken from bevad's table).
OVERTAKING = (
    "Accident", "AccidentTwoWays", "ConstructionObstacle", "ConstructionObstacleTwoWays",
    "HazardAtSideLane", "HazardAtSideLaneTwoWays", "ParkedObstacle", "ParkedObstacleTwoWays",
    "VehicleOpensDoorTwoWays",
)  # fmt: skip
MERGING = (
    "CrossingBicycleFlow", "EnterActorFlow", "HighwayExit", "HighwayCutIn", "InterurbanActorFlow",
    "InterurbanAdvancedActorFlow", "MergerIntoSlowTraffic", "MergerIntoSlowTrafficV2",
    "NonSignalizedJunctionLeftTurn", "NonSignalizedJunctionRightTurn",
    "NonSignalizedJunctionLeftTurnEnterFlow", "ParkingExit", "SequentialLaneChange",
    "SignalizedJunctionLeftTurn", "SignalizedJunctionRightTurn",
    "SignalizedJunctionLeftTurnEnterFlow",
)  # fmt: skip
EMERGENCY_BRAKE = (
    "BlockedIntersection", "DynamicObjectCrossing", "HardBreakRoute",
    "OppositeVehicleTakingPriority", "OppositeVehicleRunningRedLight", "ParkingCutIn",
    "PedestrianCrossing", "ParkingCrossingPedestrian", "StaticCutIn", "VehicleTurningRoute",
    "VehicleTurningRoutePedestrian", "ControlLoss",
)  # fmt: skip
GIVE_WAY = ("InvadingTurn", "YieldToEmergencyVehicle")
TRAFFIC_SIGNS_ONLY = (
    "T_Junction", "VanillaNonSignalizedTurn", "VanillaSignalizedTurnEncounterGreenLight",
    "VanillaSignalizedTurnEncounterRedLight", "VanillaNonSignalizedTurnEncounterStopsign",
)  # fmt: skip
TYPES = OVERTAKING + MERGING + EMERGENCY_BRAKE + GIVE_WAY + TRAFFIC_SIGNS_ONLY
JUNCTION_THRESHOLD = 0.25


def min_speed(p: float) -> str:
    return f"Average speed is {p}% of the surrounding traffic's one"


def off_lane(metres: float, percent: float) -> str:
    return (
        f"Agent went outside its route lanes for about {metres} meters "
        f"({percent}% of the completed route)"
    )


def record(
    route: int,
    status: str,
    rc: float,
    penalty: float,
    infractions: dict[str, list[str]] | None = None,
    *,
    scenario: str = "Accident",
    index: int = 0,
    length: float = 1000.0,
) -> dict[str, Any]:
    """A Bench2Drive record; ``score_composed`` = round(RC x penalty, 6) as the leaderboard stores it."""
    full = {k: [] for k in KEYS}
    full.update(infractions or {})
    return {
        "index": index,
        "route_id": f"RouteScenario_{route}_rep0",
        "status": status,
        "num_infractions": sum(map(len, full.values())),
        "infractions": full,
        "scores": {
            "score_route": rc,
            "score_penalty": penalty,
            "score_composed": round(max(rc * penalty, 0.0), 6),
        },
        "meta": {"route_length": length, "duration_game": 60.0, "duration_system": 120.0},
        "scenario_name": f"{scenario}_1",
        "weather_id": 1,
        "save_name": f"{scenario}_{route}",
        "town_name": "Town12",
    }


def route_id(t: int, j: int) -> int:
    return 3000 + 5 * t + j


def outcome(t: int, j: int) -> dict[str, Any]:
    """The record of route (type t, j) of the 220 set (module docstring table)."""
    kind, rid = TYPES[t], route_id(t, j)
    args: dict[str, Any] = {"scenario": kind, "index": 5 * t + j}
    variant = kind in OVERTAKING or kind in GIVE_WAY
    if j == 0:
        ms = [min_speed(80.0)] * 19 + [min_speed(2000.0)]
        return record(rid, "Completed", 100.0, 1.0, {"min_speed_infractions": ms}, **args)
    if j == 1:
        inf = {"min_speed_infractions": [min_speed(60.0)] * 20}
        if variant:
            return record(rid, "Completed", 100.0, 1.0, inf, **args)
        hit = "Agent collided against object with type=vehicle.audi.a2 and id=52 at (x=1.0, y=2.0, z=0.0)"
        return record(rid, "Completed", 100.0, 0.6, {**inf, "collisions_vehicle": [hit]}, **args)
    if j == 2:
        inf = {
            "min_speed_infractions": [min_speed(50.0)] * 8,
            "red_light": ["Agent ran a red light 812 at (x=10.0, y=20.0, z=0.3)"],
            "vehicle_blocked": ["Agent got blocked at (x=11.0, y=21.0, z=0.3)"],
        }
        return record(rid, "Failed - Agent got blocked", 40.5, 0.7, inf, **args)
    if j == 3:
        inf = {"min_speed_infractions": [min_speed(90.0)] * 20}
        if kind in GIVE_WAY:
            return record(rid, "Completed", 100.0, 1.0, inf, **args)
        # 0.02 m of 1000 m: the message rounds 0.002 % to 0.0, the stored penalty keeps it
        inf["outside_route_lanes"] = [off_lane(0.02, 0.0)]
        return record(rid, "Completed", 100.0, 0.99998, inf, **args)
    inf = {
        "min_speed_infractions": [min_speed(70.0)] * 6,
        "route_dev": ["Agent deviated from the route at (x=5.0, y=6.0, z=0.3)"],
    }
    return record(rid, "Failed - Agent deviated from the route", 30.0, 1.0, inf, **args)


def case_220() -> list[dict[str, Any]]:
    return [outcome(t, j) for t in range(len(TYPES)) for j in range(5)]


def routes_xml(types: tuple[str, ...] = TYPES) -> str:
    """A routes XML in bench2drive220.xml's layout: one ``<Type>_1`` scenario per route."""
    routes = []
    for t, kind in enumerate(types):
        for j in range(5):
            rid = route_id(t, j)
            routes.append(
                f'<route id="{rid}" town="Town12"><waypoints>'
                f'<position x="{rid}.0" y="0.0" z="0.0" /><position x="{rid}.0" y="100.0" z="0.0" />'
                f'</waypoints><scenarios><scenario name="{kind}_1" type="{kind}">'
                f'<trigger_point x="{rid}.0" y="1.0" z="0.0" yaw="90" /></scenario></scenarios></route>'
            )
    return "<routes>" + "".join(routes) + "</routes>\n"


def junction_thresholds() -> dict[str, float]:
    return {str(route_id(t, j)): JUNCTION_THRESHOLD for t in range(len(TYPES)) for j in range(5)}


def doc(records: list[dict[str, Any]], progress: list[int] | None = None) -> dict[str, Any]:
    """A results document around ``records`` (global record and values are not read by scorers)."""
    n = len(records)
    return {
        "_checkpoint": {"global_record": {}, "progress": progress or [n, n], "records": records},
        "entry_status": "Finished",
        "eligible": True,
        "sensors": [],
        "values": [],
        "labels": [],
    }


# Re-runs merged from two files: a.json lacks 3 failed routes (j = 2 of Accident,
# YieldToEmergencyVehicle, PedestrianCrossing); b.json has them re-run as successes plus three
# duplicates: Accident j = 0 failing (blocked at RC 50), InvadingTurn j = 1 with a collision,
# HighwayExit j = 0 succeeding again. 223 records, 220 distinct routes.
RERUN = (("Accident", 2), ("YieldToEmergencyVehicle", 2), ("PedestrianCrossing", 2))


def case_duplicates() -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    skip = {route_id(TYPES.index(k), j) for k, j in RERUN}
    a = [r for r in case_220() if int(r["route_id"].split("_")[1]) not in skip]
    ms = {"min_speed_infractions": [min_speed(100.0)] * 20}
    b = [
        record(route_id(TYPES.index(k), j), "Completed", 100.0, 1.0, ms, scenario=k)
        for k, j in RERUN
    ]
    acc = TYPES.index("Accident")
    blocked = {"vehicle_blocked": ["Agent got blocked at (x=1.0, y=1.0, z=0.0)"]}
    b.append(
        record(
            route_id(acc, 0), "Failed - Agent got blocked", 50.0, 1.0, blocked, scenario="Accident"
        )
    )
    hit = {"collisions_vehicle": ["Agent collided against object with type=vehicle.tesla and id=7"]}
    inv = TYPES.index("InvadingTurn")
    b.append(record(route_id(inv, 1), "Completed", 100.0, 0.6, hit, scenario="InvadingTurn"))
    hwy = TYPES.index("HighwayExit")
    b.append(record(route_id(hwy, 0), "Completed", 100.0, 1.0, ms, scenario="HighwayExit"))
    return a, b


def case_started() -> list[dict[str, Any]]:
    """A Perfect route, a ``Started`` record (as ``create_route_data`` leaves it: all scores 0), an
    agent crash, and a record whose stored DS (50) disagrees with its messages (none: 100)."""
    started = record(11, "Started", 0, 0, scenario="Accident")
    started["scores"] = {"score_route": 0, "score_penalty": 0, "score_composed": 0}
    started["meta"] = {"route_length": 0, "duration_game": 0, "duration_system": 0}
    edited = record(13, "Completed", 100.0, 0.5, scenario="HighwayExit")
    return [
        record(10, "Perfect", 100.0, 1.0, scenario="Accident", length=500.0),
        started,
        record(12, "Failed - Agent crashed", 20.0, 1.0, scenario="ControlLoss", length=2000.0),
        edited,
    ]


def case_lb2() -> list[dict[str, Any]]:
    """Plain Leaderboard 2.0 records (no Bench2Drive fields): min speed is written only below 100 %
    and its factor 1 - 0.3 (1 - p/100) is in the stored penalty."""
    out = []
    for rid, status, pen, inf in (
        (
            0,
            "Completed",
            0.657223,  # 0.7 x 0.938889, the spec's real LB example
            {
                "yield_emergency_vehicle_infractions": [
                    "Agent failed to yield to an emergency vehicle"
                ],
                "min_speed_infractions": [min_speed(79.63)],
            },
        ),
        (1, "Perfect", 1.0, {}),
        (2, "Completed", 0.85, {"min_speed_infractions": [min_speed(50.0)]}),
    ):
        rec = record(rid, status, 100.0, pen, inf)
        for key in ("scenario_name", "weather_id", "save_name", "town_name"):
            del rec[key]
        out.append(rec)
    return out


def case_unknown_key() -> list[dict[str, Any]]:
    """A Completed record with an infraction key the leaderboard does not write, and a clean one."""
    odd = record(20, "Completed", 100.0, 1.0, scenario="Accident")
    odd["infractions"]["collisions_bicycle"] = ["Agent hit a bicycle"]
    return [odd, record(21, "Completed", 100.0, 1.0, scenario="Accident")]


def bad_cases() -> dict[str, list[Any]]:
    """The 220 set with one record broken in one way each (official behaviour: docs/closed_loop.md).

    The broken record is Accident j = 0 (a success), except for ``null_score_route``:
    PedestrianCrossing j = 2 (a failed Traffic_Signs route, whose RC the junction check reads).
    """
    out: dict[str, list[Any]] = {}
    acc = TYPES.index("Accident") * 5
    ped = TYPES.index("PedestrianCrossing") * 5 + 2

    def broken(i: int, edit) -> list[Any]:
        recs = case_220()
        recs[i] = edit(recs[i])
        return recs

    def string_value(r):
        r["infractions"]["red_light"] = "Agent ran a red light 5 at (x=1.0, y=2.0, z=0.0)"
        r["scores"].update(score_penalty=0.7, score_composed=70.0)
        return r

    def no_infractions(r):
        del r["infractions"]
        return r

    def null_score_route(r):
        r["scores"]["score_route"] = None
        return r

    def null_route_length(r):
        r["meta"]["route_length"] = None
        return r

    out["string_value"] = broken(acc, string_value)
    out["no_infractions"] = broken(acc, no_infractions)
    out["null_score_route"] = broken(ped, null_score_route)
    out["null_route_length"] = broken(acc, null_route_length)
    out["not_an_object"] = broken(acc, lambda r: r["route_id"])
    return out


def write_cases(root: str | Path) -> dict[str, Path]:
    """Write every case under ``root`` (one folder each, as ``merge_route_json.py -f`` takes)."""
    root = Path(root)
    out = {}

    def put(name: str, files: dict[str, Any]) -> None:
        folder = root / name
        folder.mkdir(parents=True, exist_ok=True)
        for fname, content in files.items():
            text = content if isinstance(content, str) else json.dumps(content, indent=1)
            (folder / fname).write_text(text)
        out[name] = folder

    put("b2d220", {"results.json": doc(case_220(), [220, 220])})
    a, b = case_duplicates()
    put("duplicates", {"a.json": doc(a, [217, 220]), "b.json": doc(b, [6, 6])})
    put("partial", {"a.json": doc(a, [217, 217])})
    put("started", {"results.json": doc(case_started())})
    put("lb2", {"results.json": doc(case_lb2())})
    put("unknown_key", {"results.json": doc(case_unknown_key())})
    for name, recs in bad_cases().items():
        put(f"bad_{name}", {"results.json": doc(recs, [220, 220])})
    put("routes", {"routes.xml": routes_xml(), "thresholds.json": junction_thresholds()})
    return out
