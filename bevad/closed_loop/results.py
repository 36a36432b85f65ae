"""Results JSON in the CARLA Leaderboard 2.0 format, and scoring of real leaderboard results.

:func:`results_json` writes what ``leaderboard/utils/statistics_manager.py`` writes (``_checkpoint``
with ``global_record``, ``progress`` and ``records``; ``entry_status``, ``eligible``, ``sensors``,
``values`` and ``labels``), so our closed-loop runs and CARLA runs are read by the same tools.
:func:`score_results` reads one or more such files (CARLA Leaderboard 2.0 or Bench2Drive), merges
their records like Bench2Drive's ``merge_route_json.py`` (no de-duplication), keeps their stored
scores as the official tools do, and scores them with :func:`bevad.closed_loop.metrics.summarize`.

Examples:
    >>> from bevad.closed_loop.metrics import RouteRecord
    >>> doc = results_json([RouteRecord("RouteScenario_0_rep0", 100.0, route_length=250.0)])
    >>> doc["values"][:3], doc["_checkpoint"]["progress"]
    (['100.0', '100.0', '1.0'], [1, 1])
"""

from __future__ import annotations

import json
import logging
import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bevad.closed_loop.metrics import (
    BENCH2DRIVE_NUM_ROUTES,
    INFRACTION_KEYS,
    ClosedLoopSummary,
    RouteRecord,
    abilities_for_scenario,
    route_key,
    scenario_type,
    summarize,
)

__all__ = [
    "LABELS",
    "ResultsFileError",
    "load_records",
    "read_routes_xml",
    "results_json",
    "score_results",
    "write_results_json",
]

log = logging.getLogger(__name__)

#: The leaderboard's 15 ``labels``, in the order of ``values``.
LABELS = (
    "Avg. driving score",
    "Avg. route completion",
    "Avg. infraction penalty",
    "Collisions with pedestrians",
    "Collisions with vehicles",
    "Collisions with layout",
    "Red lights infractions",
    "Stop sign infractions",
    "Off-road infractions",
    "Route deviations",
    "Route timeouts",
    "Agent blocked",
    "Yield emergency vehicles infractions",
    "Scenario timeouts",
    "Min speed infractions",
)
_VALUE_KEYS = (
    "collisions_pedestrian",
    "collisions_vehicle",
    "collisions_layout",
    "red_light",
    "stop_infraction",
    "outside_route_lanes",
    "route_dev",
    "route_timeout",
    "vehicle_blocked",
    "yield_emergency_vehicle_infractions",
    "scenario_timeouts",
    "min_speed_infractions",
)


class ResultsFileError(ValueError):
    """A results file is missing, not JSON, or not in the leaderboard's format."""


def results_json(
    records: Sequence[RouteRecord],
    num_routes: int | None = None,
    *,
    entry_status: str = "Finished",
    sensors: Sequence[str] = (),
) -> dict[str, Any]:
    """The leaderboard's results document for ``records`` out of ``num_routes`` planned routes.

    Args:
        records: per-route records, in route order.
        num_routes: planned routes (``progress[1]``); defaults to ``len(records)``.
        entry_status: ``Started``, ``Finished``, ``Rejected``, ``Crashed`` or ``Invalid``.
        sensors: sensor ids of the agent.

    Returns:
        A JSON-serialisable dict.
    """
    records = list(records)
    total = num_routes if num_routes is not None else max(len(records), 1)
    summary = summarize(records, total)
    mean = lambda attr: round(sum(getattr(r, attr) for r in records) / total, 6)  # noqa: E731
    scores_mean = {
        "score_composed": mean("driving_score"),
        "score_route": mean("route_completion"),
        "score_penalty": mean("penalty"),
    }
    values_by_key = summary.infractions_per_km
    std = {}
    for name, attr in (
        ("score_composed", "driving_score"),
        ("score_route", "route_completion"),
        ("score_penalty", "penalty"),
    ):
        vals = [getattr(r, attr) for r in records]
        m = scores_mean[name]
        std[name] = (
            round(math.sqrt(sum((v - m) ** 2 for v in vals) / (total - 1)), 3) if total > 1 else 0.0
        )
    status = "Completed" if len(records) == total and entry_status == "Finished" else "Failed"
    global_record = {
        "index": -1,
        "route_id": -1,
        "status": status,
        "infractions": {k: values_by_key[k] for k in INFRACTION_KEYS},
        "scores_mean": scores_mean,
        "scores_std_dev": std,
        "meta": {
            "total_length": round(sum(r.route_length for r in records), 3),
            "duration_game": round(sum(r.duration_game for r in records), 3),
            "duration_system": round(sum(r.duration_system for r in records), 3),
            "exceptions": [list(f) for f in summary.failed],
        },
    }
    values = [
        scores_mean["score_composed"],
        scores_mean["score_route"],
        scores_mean["score_penalty"],
    ]
    values += [values_by_key[k] for k in _VALUE_KEYS]
    return {
        "_checkpoint": {
            "global_record": global_record,
            "progress": [len(records), total],
            "records": [r.to_json() for r in records],
        },
        "entry_status": entry_status,
        "eligible": entry_status == "Finished",
        "sensors": list(sensors),
        "values": [str(round(v, 3)) for v in values],
        "labels": list(LABELS),
    }


def write_results_json(
    path: str | Path, records: Sequence[RouteRecord], num_routes: int | None = None, **kwargs: Any
) -> Path:
    """Write :func:`results_json` to ``path`` (parents created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results_json(records, num_routes, **kwargs), indent=2))
    return path


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise ResultsFileError(f"results file {str(path)!r} does not exist")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ResultsFileError(f"results file {str(path)!r} is not valid JSON: {err}") from err


def load_records(path: str | Path) -> tuple[list[RouteRecord], int | None]:
    """Records and planned route count (``progress[1]``) of one results file.

    Accepts the leaderboard's results JSON (``_checkpoint.records``) and Bench2Drive's
    ``merged.json`` (top-level ``_checkpoint.records`` too, or a bare ``records`` list). Records keep
    their stored scores (:meth:`RouteRecord.from_json`).

    Raises:
        ResultsFileError: on a missing file, bad JSON, a document without records, or a record
            that is not a leaderboard record (the message names the file, record and field).
    """
    path = Path(path)
    doc = _read_json(path)
    checkpoint = doc.get("_checkpoint", doc) if isinstance(doc, dict) else None
    if not isinstance(checkpoint, dict) or not isinstance(checkpoint.get("records"), list):
        raise ResultsFileError(
            f"{path}: not a leaderboard results file (expected '_checkpoint.records', a list of route "
            "records, as written by CARLA Leaderboard 2.0 / Bench2Drive)"
        )
    try:
        records = [
            RouteRecord.from_json(r, source=f"{path} record {i}")
            for i, r in enumerate(checkpoint["records"])
        ]
    except ValueError as err:
        raise ResultsFileError(str(err)) from err
    progress = checkpoint.get("progress")
    planned = None
    if isinstance(progress, list | tuple) and len(progress) == 2:
        if isinstance(progress[1], int) and not isinstance(progress[1], bool):
            planned = progress[1]
    return records, planned


def read_routes_xml(path: str | Path) -> dict[str, str | None]:
    """``{route id: scenario type}`` of a leaderboard routes XML (first scenario of each route)."""
    path = Path(path)
    if not path.is_file():
        raise ResultsFileError(f"routes file {str(path)!r} does not exist")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise ResultsFileError(f"routes file {str(path)!r} is not valid XML: {err}") from err
    routes = {}
    for route in root.iter("route"):
        scenario = route.find(".//scenario")
        routes[str(route.get("id"))] = scenario.get("type") if scenario is not None else None
    if not routes:
        raise ResultsFileError(f"routes file {str(path)!r} has no <route> elements")
    return routes


def score_results(
    files: Sequence[str | Path],
    *,
    num_routes: int | None = None,
    routes_xml: str | Path | None = None,
    junction_thresholds: dict[str, float] | None = None,
    ability_version: str = "0.0.3",
    min_speed_penalty: bool | None = None,
) -> ClosedLoopSummary:
    """Score real CARLA Leaderboard / Bench2Drive results, merged across ``files``.

    The records of all files are merged as Bench2Drive's ``merge_route_json.py`` merges them:
    concatenated in the order given, nothing dropped, sorted by ``route_id`` descending (stable).
    Every record counts in DS and SR; the abilities take each route's first record in that order,
    as ``ability_benchmark.py`` does on ``merged.json``.

    N (the planned routes) is, in order: ``num_routes``; the routes in ``routes_xml``; 220 for
    Bench2Drive records (those with ``save_name``), as ``merge_route_json.py`` always divides by
    220; the largest ``progress[1]`` of the files; the number of distinct routes.
    ``summary.denominator`` says which. Routes without a record count 0 in DS and SR, and are left
    out of the ability denominators.

    Args:
        files: results JSON files.
        num_routes: planned routes (Bench2Drive: 220).
        routes_xml: the routes XML: gives N and each route's scenario type (the XML's type is what
            the official ability tool uses; records of routes not in it test no ability).
        junction_thresholds: XML route id -> (c + 8) / #waypoints for the Traffic_Signs
            junction check (precomputed once with CARLA); without it the check counts as not passed.
        ability_version: ``"0.0.3"`` or ``"0.0.4"``.
        min_speed_penalty: None (default): the stored ``score_penalty`` / ``score_composed`` of
            each record, as the official tools sum them (Bench2Drive's fork leaves min speed out,
            LB 2.0 keeps it); a record without stored scores is recomputed with its file's rule.
            True / False: recompute every record's penalty and DS with / without LB 2.0's min-speed
            factor (False scores plain LB 2.0 runs by Bench2Drive's rule).

    Returns:
        A :class:`ClosedLoopSummary`; ``score_disagreements`` lists records whose stored DS differs
        from the recomputed one (with the file's own rule) by more than rounding.

    Raises:
        ResultsFileError: if no file is given, or a file is missing or malformed.
    """
    if not files:
        raise ResultsFileError("score_results needs at least one results JSON file")
    records: list[RouteRecord] = []
    planned = []
    for f in files:
        recs, total = load_records(f)
        records += recs
        if total is not None:
            planned.append(total)
    records.sort(key=lambda r: r.route_id, reverse=True)  # merge_route_json's order
    routes = read_routes_xml(routes_xml) if routes_xml is not None else None
    _apply_routes(records, routes, junction_thresholds)
    disagreements = []
    for rec in records:
        try:
            diff = rec.score_disagreement()
        except ValueError as err:  # unknown keys or malformed messages: no recomputation possible
            log.warning("%s: stored scores not checked (%s)", rec.route_id, err)
            continue
        if diff is not None:
            disagreements.append((rec.route_id, *diff))
    if min_speed_penalty is not None:
        for rec in records:
            rec.min_speed_penalty = min_speed_penalty
            rec.stored_penalty = rec.stored_driving_score = None
    num_routes, denominator = _denominator(num_routes, routes, records, planned)
    summary = summarize(records, num_routes, ability_version=ability_version)
    summary.denominator = denominator
    summary.score_disagreements = disagreements
    if routes is not None:
        seen = {route_key(r.route_id) for r in records}
        summary.missing = [rid for rid in routes if rid not in seen]
    return summary  # summary.notes() says what was odd about the input; table() prints them


def _apply_routes(
    records: list[RouteRecord],
    routes: dict[str, str | None] | None,
    junction_thresholds: dict[str, float] | None,
) -> None:
    """Scenario types from the routes XML and junction thresholds onto the records."""
    outside, mismatched = [], []
    for rec in records:
        key = route_key(rec.route_id)
        if routes is not None:
            if key not in routes:
                outside.append(rec.route_id)
                rec.abilities = []
            else:
                xml_type = routes[key]
                if rec.scenario_name and xml_type and scenario_type(rec.scenario_name) != xml_type:
                    mismatched.append(f"{rec.route_id} ({rec.scenario_name} vs {xml_type})")
                rec.abilities = abilities_for_scenario(xml_type) if xml_type else []
        if junction_thresholds is not None and key in junction_thresholds:
            rec.junction_threshold = float(junction_thresholds[key])
    if outside:
        log.warning("records of routes not in the routes XML test no ability: %s", outside[:10])
    if mismatched:
        log.warning(
            "scenario_name disagrees with the routes XML (the XML's type is used): %s",
            mismatched[:10],
        )


def _denominator(
    num_routes: int | None,
    routes: dict[str, str | None] | None,
    records: list[RouteRecord],
    planned: list[int],
) -> tuple[int, str]:
    """N and where it came from (see :func:`score_results`)."""
    if num_routes is not None:
        return num_routes, "num_routes given"
    if routes is not None:
        return len(routes), "the routes in the routes XML"
    if any(r.save_name is not None for r in records):
        return BENCH2DRIVE_NUM_ROUTES, (
            "Bench2Drive default (merge_route_json.py always divides by 220); "
            "set num_routes / --num-routes or pass the routes XML for another route set"
        )
    if planned:
        return max(planned), "the files' progress[1] (planned routes)"
    return len(
        {r.route_id for r in records}
    ), "the distinct routes recorded (no planned count known)"
