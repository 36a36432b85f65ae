"""``worldbench``: the closed-loop benchmark of the built-in world (like Bench2Drive's 220 routes).

Full-length routes on the held-out map, at least three per scenario, each driven to its end: no
tick cap (Bench2Drive cuts at 4000 ticks, 200 s; worldbench never does). A route ends when it is
completed, the agent deviates from it, stands blocked for 60 s (Bench2Drive's threshold) or
runs out of its time budget, which grows with the route: ``300 s + length / (0.1 * speed
limit)`` (Leaderboard 2.0's ``RouteTimeoutTest`` formula), i.e. ten times the time the route
takes at the speed limit, plus five minutes. ``bevad drive --routes worldbench``.

Examples:
    >>> from collections import Counter
    >>> routes = worldbench_routes()
    >>> min(Counter(r.scenario for r in routes).values()) >= 3
    True
    >>> worldbench_criteria().max_ticks is None
    True
"""

from __future__ import annotations

from bevad.closed_loop.criteria import CriteriaConfig
from bevad.suites.files import Suite, load_suite
from bevad.world.scenarios import ScenarioInstance

__all__ = ["worldbench_criteria", "worldbench_routes"]


def worldbench_routes(suite: Suite | str = "worldbench") -> list[ScenarioInstance]:
    """The routes of a worldbench version, in order."""
    suite = load_suite(suite) if isinstance(suite, str) else suite
    return list(suite.instances)


def worldbench_criteria(**overrides) -> CriteriaConfig:
    """Bench2Drive's route criteria without the 4000-tick cap (routes are never cut)."""
    return CriteriaConfig(**{"max_ticks": None, **overrides})
