"""worldbench: full-length routes on the held-out maps, >= 3 per scenario, never cut."""

from __future__ import annotations

import argparse
from collections import Counter

import pytest

from bevad.suites import load_suite
from bevad.suites.worldbench import worldbench_criteria, worldbench_routes
from bevad.world.maps import EVAL_MAPS, make_map
from bevad.world.path import RoutePath
from bevad.world.routes import route_options
from bevad.world.scenarios import get_scenario, scenario_names


def test_routes_per_scenario_and_maps():
    routes = worldbench_routes()
    assert len(routes) >= 48
    per = Counter(r.scenario for r in routes)
    assert set(per) == set(scenario_names())
    assert min(per.values()) >= 3
    assert {r.map_id for r in routes} <= set(EVAL_MAPS)
    assert len({r.key() for r in routes}) == len(routes)  # no route twice


def test_routes_are_full_length():
    """Each route is one of the generator's own start/end options for its trigger, i.e. the
    whole route the scenario asks for, and its recorded length is that route's length."""
    suite = load_suite("worldbench")
    for entry, inst in zip(suite.entries, suite.instances, strict=True):
        m = make_map(inst.map_id)
        starts, ends = route_options(inst.scenario, m, (inst.trigger_lane, inst.trigger_s))
        assert any(round(s, 2) == inst.start_s for _, s in starts), inst.scenario
        assert any(round(e, 2) == inst.end_s for _, e in ends), inst.scenario
        length = RoutePath(m, inst.route_lanes, inst.start_s, inst.end_s, inst.change_at).length
        assert length == pytest.approx(entry["length_m"], abs=0.1)
        before = get_scenario(inst.scenario).before
        assert length >= before[0]


def test_criteria_never_cut():
    crit = worldbench_criteria()
    assert crit.max_ticks is None
    assert crit.blocked_time == 60.0  # Bench2Drive's, kept


def _args(**kw):
    base = dict(routes="worldbench", max_ticks=None)
    return argparse.Namespace(**{**base, **kw})


def test_drive_cli_routes_argument():
    from bevad.closed_loop.cli import _routes_suite

    assert _routes_suite(_args()).full_name.startswith("worldbench-v")
    assert _routes_suite(_args(routes="12")) is None
    with pytest.raises(ValueError, match="never cut"):
        _routes_suite(_args(max_ticks=4000))
    with pytest.raises(ValueError, match="bevad score --split worldtest"):
        _routes_suite(_args(routes="worldtest"))
    with pytest.raises(ValueError, match="number of held-out routes or worldbench"):
        _routes_suite(_args(routes="many"))
    with pytest.raises(ValueError, match=">= 1"):
        _routes_suite(_args(routes="0"))


def test_drive_worldbench_drives_every_route_uncapped(monkeypatch, tmp_path, capsys):
    """``bevad drive --routes worldbench`` hands every route and max_ticks=None to the driver."""
    from bevad.cli import main
    from bevad.closed_loop import driver
    from bevad.closed_loop.metrics import RouteRecord

    seen = {}

    def fake(instances, spec, config, **kw):
        seen.setdefault("routes", []).extend(instances)
        seen["max_ticks"] = config.criteria.max_ticks
        seen["kind"] = spec.kind
        off = kw.get("index_offset", 0)
        return [
            RouteRecord(index=off + i, route_id=f"RouteScenario_{off + i}_rep0",
                        scenario_name=r.scenario, route_completion=100.0)
            for i, r in enumerate(instances)
        ]  # fmt: skip

    monkeypatch.setattr(driver, "drive_parallel", fake)
    rc = main(["drive", "--agent", "expert-plan", "--routes", "worldbench", "--out", str(tmp_path)])
    assert rc == 0
    assert seen["max_ticks"] is None and seen["kind"] == "expert-plan"
    assert [r.key() for r in seen["routes"]] == [r.key() for r in worldbench_routes()]
