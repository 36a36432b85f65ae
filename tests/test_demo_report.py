"""The demo reports routes and episodes it cut as cut, with their route completion (issue 12.6)."""

from __future__ import annotations

import pytest

from bevad.closed_loop.metrics import RouteRecord
from bevad.demo_report import _collection_rows, cut_routes


def _rec(i, rc, failure=None, infractions=None):
    return RouteRecord(
        route_id=f"RouteScenario_{i}_rep0",
        route_completion=rc,
        failure=failure,
        index=i,
        infractions=infractions or {},
    )


def test_cut_routes_are_not_failures():
    records = [
        _rec(0, 100.0),  # finished clean
        _rec(1, 40.0, failure="TickRuntime"),  # cut at the tick cap
        _rec(2, 60.0, failure="TickRuntime"),
    ]
    assert records[0].success and not records[1].success
    out = cut_routes(records)
    assert out == {"SR": 100.0, "ended": 1, "cut": 2, "cut_RC": pytest.approx(50.0)}
    # a real failure (deviation) still counts against SR
    out = cut_routes([*records, _rec(3, 30.0, failure="Agent deviated from the route")])
    assert out["SR"] == 50.0 and out["ended"] == 2 and out["cut"] == 2
    # every route cut: no SR at all rather than 0 %
    assert cut_routes(records[1:])["SR"] is None


def test_collection_rows_show_cut_episodes_apart():
    table = [
        {"scenario": "RedLight", "episodes": 3, "frames": 450, "finished": 1, "success": 1,
         "success_rate": 1.0, "cut": 2, "cut_rc": 0.55},
        {"scenario": "total", "episodes": 3, "frames": 450, "finished": 0, "success": 0,
         "success_rate": None, "cut": 3, "cut_rc": 0.5},
    ]  # fmt: skip
    rows = _collection_rows(table)
    assert rows[0] == "| RedLight | 3 | 450 | 1/1 (100%) | 2 (RC 55%) |"
    assert rows[1] == "| total | 3 | 450 | 0/0 (-) | 3 (RC 50%) |"
