"""Results JSON in the CARLA Leaderboard 2.0 format, and scoring of real leaderboard results.

:func:`results_json` writes what ``leaderboard/utils/statistics_manager.py`` writes (``_checkpoint``
with ``global_record``, ``progress`` and ``records``; ``entry_status``, ``eligible``, ``sensors``,
``values`` and ``labels``), so our closed-loop runs and CARLA runs are read by the same tools.
:func:`score_results` reads one or more such files (CARLA Leaderboard 2.0 or Bench2Drive), merges
their records like Bench2Drive's ``merge_route_json.py`` (no de-duplication) and scores them with
:func:`bevad.closed_loop.metrics.summarize`.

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
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bevad.closed_loop.metrics import (
    INFRACTION_KEYS,
    ClosedLoopSummary,
    RouteRecord,
    abilities_for_scenario,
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
    ``merged.json`` (top-level ``_checkpoint.records`` too, or a bare ``records`` list).

    Raises:
        ResultsFileError: on a missing file, bad JSON or a document without records.
    """
    path = Path(path)
    doc = _read_json(path)
    checkpoint = doc.get("_checkpoint", doc) if isinstance(doc, dict) else None
    if not isinstance(checkpoint, dict) or not isinstance(checkpoint.get("records"), list):
        raise ResultsFileError(
            f"{path}: not a leaderboard results file (expected '_checkpoint.records', a list of route "
            "records, as written by CARLA Leaderboard 2.0 / Bench2Drive)"
        )
    records = [
        RouteRecord.from_json(r, source=f"{path} record {i}")
        for i, r in enumerate(checkpoint["records"])
    ]
    progress = checkpoint.get("progress")
    planned = (
        int(progress[1]) if isinstance(progress, list | tuple) and len(progress) == 2 else None
    )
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


def _xml_id(route_id: str) -> str:
    """Bench2Drive's match: the second ``_`` token of ``RouteScenario_<id>_rep<k>``."""
    parts = str(route_id).split("_")
    return parts[1] if len(parts) > 1 else str(route_id)


def score_results(
    files: Sequence[str | Path],
    *,
    num_routes: int | None = None,
    routes_xml: str | Path | None = None,
    junction_thresholds: dict[str, float] | None = None,
    ability_version: str = "0.0.3",
) -> ClosedLoopSummary:
    """Score real CARLA Leaderboard / Bench2Drive results, merged across ``files``.

    N (the planned routes) is, in order: ``num_routes``; the routes in ``routes_xml``; the
    largest ``progress[1]`` of the files; the number of records. Routes without a record count 0
    in DS and SR (Bench2Drive divides by 220), and are left out of the ability denominators.

    Args:
        files: results JSON files (records are concatenated without de-duplication, as in
            Bench2Drive's ``merge_route_json.py``; duplicates are logged).
        num_routes: planned routes (Bench2Drive: 220).
        routes_xml: the routes XML; gives N, and the scenario type of records without
            ``scenario_name``.
        junction_thresholds: XML route id -> (c + 8) / #waypoints for the Traffic_Signs
            junction check (precomputed once with CARLA); without it the check counts as not passed.
        ability_version: ``"0.0.3"`` or ``"0.0.4"``.

    Returns:
        A :class:`ClosedLoopSummary`.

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
    routes = read_routes_xml(routes_xml) if routes_xml is not None else None
    dupes = [rid for rid, c in Counter(r.route_id for r in records).items() if c > 1]
    if dupes:
        log.warning("route ids recorded more than once (kept, as Bench2Drive does): %s", dupes[:10])
    for rec in records:
        xml_id = _xml_id(rec.route_id)
        if routes is not None and not rec.scenario_name and routes.get(xml_id):
            rec.scenario_name = routes[xml_id]
            rec.abilities = abilities_for_scenario(rec.scenario_name)
        if junction_thresholds is not None and xml_id in junction_thresholds:
            rec.junction_threshold = float(junction_thresholds[xml_id])
    if num_routes is None:
        num_routes = len(routes) if routes is not None else max([len(records), *planned])
    if routes is not None:
        seen = {_xml_id(r.route_id) for r in records}
        missing = [rid for rid in routes if rid not in seen]
    else:
        missing = []
    summary = summarize(records, num_routes, ability_version=ability_version)
    summary.missing = missing
    if missing:
        log.info("%d planned routes have no record and count 0: %s", len(missing), missing[:10])
    return summary
