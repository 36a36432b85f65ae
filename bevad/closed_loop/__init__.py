"""Closed-loop driving: leaderboard metrics, route criteria, and (with the world) the TorchRL env.

``metrics`` scores per-route records (DS, SR, IR_s, IR_d; ``abilities``: Bench2Drive's
multi-ability scores); ``results``
reads and writes the CARLA Leaderboard 2.0 results JSON; ``criteria`` turns per-tick world facts
into a leaderboard record.
"""

from bevad.closed_loop.metrics import (
    ABILITIES,
    INFRACTION_KEYS,
    PENALTY_FACTORS,
    ClosedLoopSummary,
    RouteRecord,
    ability_scores,
    infraction_penalty,
    summarize,
)
from bevad.closed_loop.results import (
    ResultsFileError,
    load_records,
    results_json,
    score_results,
    write_results_json,
)

__all__ = [
    "ABILITIES",
    "INFRACTION_KEYS",
    "PENALTY_FACTORS",
    "ClosedLoopSummary",
    "ResultsFileError",
    "RouteRecord",
    "ability_scores",
    "infraction_penalty",
    "load_records",
    "results_json",
    "score_results",
    "summarize",
    "write_results_json",
]
