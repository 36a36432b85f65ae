"""Closed-loop metrics as CARLA Leaderboard 2.0 and Bench2Drive compute them, plus BevAD's IR_s / IR_d.

A route is scored from its :class:`RouteRecord` (the leaderboard's per-route record: status,
infraction messages, route completion). Everything else derives from records:

* **Per route** (``score_penalty``, ``score_composed``): the penalty starts at 1 and is
  multiplied by one factor per infraction entry (pedestrian 0.50, vehicle 0.60, layout 0.65, red
  light 0.70, stop sign 0.80, scenario timeout 0.70, failure to yield 0.70, outside lanes
  ``1 - p/100`` with p parsed from the message; min speed ``1 - 0.3 (1 - p/100)`` only with
  ``min_speed_penalty=True``, off in Bench2Drive and BevAD). DS = max(RC x penalty, 0).
* **Global**: DS = sum of ``score_composed`` / N and SR = #successful / N, with N the number of
  *planned* routes, so a route without a record counts 0 (Bench2Drive's ``merge_route_json``).
  Success: status ``Completed`` or ``Perfect`` and every infraction list empty except min speed.
* **IR_s** = (#layout collisions + #routes with off-lane driving) / N and **IR_d** = (#vehicle +
  #pedestrian collisions + #red lights + #stop signs) / N (paper supplementary, "Metrics").
* **Multi-ability** (Bench2Drive ``ability_benchmark.py``): each route's scenario type adds to
  every ability that lists it; Traffic_Signs also checks the junction was passed (v0.0.3 by
  default, as in the published tables and BevAD's code). Each route counts once (its first
  record), and routes without a record are left out of the ability denominators, as Bench2Drive
  does. Bench2Drive records name the scenario instance (``Accident_1``); its type is the name
  without the ``_<n>`` suffix (:func:`scenario_type`).
* **Stored scores**: a record read from a results file keeps its stored ``score_penalty`` and
  ``score_composed`` (what the official tools sum); they are recomputed from the messages only
  when absent, and :meth:`RouteRecord.score_disagreement` compares the two.

Numbers and rules: ``shared/specs/closed-loop-metrics.md`` (from the leaderboard-2.0 and
Bench2Drive code).

Examples:
    >>> rec = RouteRecord("RouteScenario_1_rep0", route_completion=100.0,
    ...                   infractions={"collisions_vehicle": ["hit a car"], "red_light": ["ran it"]})
    >>> rec.penalty, rec.driving_score, rec.status, rec.success
    (0.42, 42.0, 'Completed', False)
    >>> summary = summarize([rec], num_routes=2)
    >>> summary.driving_score, summary.success_rate, summary.ir_d
    (21.0, 0.0, 1.0)
"""

from __future__ import annotations

import logging
import math
import re
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from bevad.closed_loop.abilities import (
    ABILITIES,
    abilities_for_scenario,
    ability_scores,
    route_key,
    scenario_type,
)

__all__ = [
    "ABILITIES",
    "BENCH2DRIVE_NUM_ROUTES",
    "INFRACTION_KEYS",
    "PENALTY_FACTORS",
    "ClosedLoopSummary",
    "RouteRecord",
    "abilities_for_scenario",
    "ability_scores",
    "infraction_penalty",
    "parse_outside_lanes",
    "route_key",
    "scenario_type",
    "summarize",
]

log = logging.getLogger(__name__)

#: Leaderboard 2.0 record keys, in the order of its ``RouteRecord.infractions``.
INFRACTION_KEYS = (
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

#: Fixed multiplicative factor per infraction entry (closed-loop-metrics.md section 1).
PENALTY_FACTORS = {
    "collisions_pedestrian": 0.50,
    "collisions_vehicle": 0.60,
    "collisions_layout": 0.65,
    "red_light": 0.70,
    "stop_infraction": 0.80,
    "scenario_timeouts": 0.70,
    "yield_emergency_vehicle_infractions": 0.70,
}
#: ``min_speed_infractions`` factor base: 1 - (1 - 0.7) (1 - p/100).
MIN_SPEED_FACTOR = 0.7
#: Events that end a route without a penalty.
ROUTE_ENDING = ("route_dev", "vehicle_blocked", "route_timeout")

#: Bench2Drive's planned routes: ``merge_route_json.py`` always divides DS and SR by 220.
BENCH2DRIVE_NUM_ROUTES = 220
#: Stored vs recomputed scores differing by less than this are rounding, not a disagreement: the
#: off-lane percentage in the message has 2 decimals, so the factor is off by <= 5e-5 and the DS
#: (RC <= 100) by <= 0.005.
PENALTY_TOLERANCE = 1e-4
DS_TOLERANCE = 0.01

_OUTSIDE_RE = re.compile(
    r"for about ([-+0-9.eE]+) meters \(([-+0-9.eE]+)% of the completed route\)"
)
_MIN_SPEED_RE = re.compile(r"Average speed is ([-+0-9.eE]+)% of the surrounding traffic's one")
_SUCCESS_STATUSES = ("Completed", "Perfect")


def parse_outside_lanes(message: str) -> tuple[float, float]:
    """``(metres, percent)`` from a leaderboard outside-lanes message.

    Raises:
        ValueError: if the message does not have the leaderboard's wording.

    Examples:
        >>> parse_outside_lanes("Agent went outside its route lanes for about 12.5 meters "
        ...                     "(4.2% of the completed route)")
        (12.5, 4.2)
    """
    match = _OUTSIDE_RE.search(message)
    if match is None:
        raise ValueError(
            f"outside_route_lanes message {message!r} lacks 'for about <m> meters (<p>% of the "
            "completed route)'"
        )
    return float(match.group(1)), float(match.group(2))


def parse_min_speed(message: str) -> float:
    """Percent of the surrounding traffic's speed from a min-speed message."""
    match = _MIN_SPEED_RE.search(message)
    if match is None:
        raise ValueError(
            f"min_speed_infractions message {message!r} lacks 'Average speed is <p>% of the "
            "surrounding traffic's one'"
        )
    return float(match.group(1))


def infraction_penalty(
    infractions: Mapping[str, Sequence[str]], *, min_speed_penalty: bool = False
) -> float:
    """Leaderboard penalty: the product of one factor per infraction entry, rounded to 6 dp.

    Args:
        infractions: record key -> list of messages (unknown keys raise).
        min_speed_penalty: apply LB 2.0's min-speed factor (Bench2Drive and BevAD do not).

    Returns:
        The penalty in [0, 1].

    Examples:
        >>> infraction_penalty({"collisions_vehicle": ["a", "b"]})
        0.36
    """
    penalty = 1.0
    for key, messages in infractions.items():
        if key not in INFRACTION_KEYS:
            raise ValueError(
                f"unknown infraction key {key!r}; the leaderboard's keys are {list(INFRACTION_KEYS)}"
            )
        if key in PENALTY_FACTORS:
            penalty *= PENALTY_FACTORS[key] ** len(messages)
        elif key == "outside_route_lanes":
            for message in messages:
                penalty *= 1.0 - parse_outside_lanes(message)[1] / 100.0
        elif key == "min_speed_infractions" and min_speed_penalty:
            for message in messages:
                p = parse_min_speed(message)
                penalty *= 1.0 - (1.0 - MIN_SPEED_FACTOR) * (1.0 - p / 100.0)
    return round(max(penalty, 0.0), 6)


@dataclass
class RouteRecord:
    """One route's result, as a leaderboard record plus what the ability scores need.

    Args:
        route_id: ``RouteScenario_<id>_rep<k>``.
        route_completion: RC in percent (0-100).
        infractions: record key -> list of messages; missing keys are empty.
        status: leaderboard status; derived from RC and infractions when None.
        failure: reason when the route failed early (``Agent deviated from the route``, ``Agent
            got blocked``, ``Agent timed out``, ``Simulation crashed``, ``Agent crashed``, ...);
            only used when ``status`` is None.
        index: position in the route list.
        scenario_name: the route's scenario type, or a Bench2Drive scenario name ``<Type>_<n>``.
        abilities: abilities the route tests; from ``scenario_name`` when None.
        junction_threshold: Bench2Drive's (c + 8) / #waypoints for the Traffic_Signs junction
            check (None: unknown; the check then counts as not passed).
        route_length: metres.
        duration_game: simulated seconds.
        duration_system: wall-clock seconds.
        town_name: map name.
        weather_id: weather index (Bench2Drive).
        save_name: per-route log folder (Bench2Drive).
        min_speed_penalty: recompute with LB 2.0's min-speed factor (off: Bench2Drive / BevAD).
        other_infractions: keys outside the leaderboard's 12, kept from a results file as the
            official tools keep them: an entry blocks success, but has no known penalty factor.
        stored_penalty: ``score_penalty`` as stored in a results file (None: recompute).
        stored_driving_score: ``score_composed`` as stored in a results file (None: recompute).
    """

    route_id: str
    route_completion: float
    infractions: dict[str, list[str]] = field(default_factory=dict)
    status: str | None = None
    failure: str | None = None
    index: int = 0
    scenario_name: str | None = None
    abilities: list[str] | None = None
    junction_threshold: float | None = None
    route_length: float = 0.0
    duration_game: float = 0.0
    duration_system: float = 0.0
    town_name: str | None = None
    weather_id: int | None = None
    save_name: str | None = None
    min_speed_penalty: bool = False
    other_infractions: dict[str, list[str]] = field(default_factory=dict)
    stored_penalty: float | None = None
    stored_driving_score: float | None = None

    def __post_init__(self) -> None:
        if not (
            isinstance(self.route_completion, int | float) and math.isfinite(self.route_completion)
        ):
            raise ValueError(
                f"RouteRecord {self.route_id}: route_completion must be a finite number, got {self.route_completion!r}"
            )
        if not 0.0 <= self.route_completion <= 100.0:
            raise ValueError(
                f"RouteRecord {self.route_id}: route_completion must be in [0, 100], got {self.route_completion}"
            )
        full = {key: [] for key in INFRACTION_KEYS}
        for key, messages in self.infractions.items():
            if key not in full:
                raise ValueError(
                    f"RouteRecord {self.route_id}: unknown infraction key {key!r}; accepted: {list(INFRACTION_KEYS)}"
                )
            full[key] = [str(m) for m in messages]
        self.infractions = full
        self.route_completion = round(float(self.route_completion), 2)
        if self.abilities is None:
            self.abilities = (
                abilities_for_scenario(self.scenario_name) if self.scenario_name else []
            )
        if self.status is None:
            self.status = self._derive_status()

    def _derive_status(self) -> str:
        if self.route_completion >= 100.0:
            return "Perfect" if self.num_infractions == 0 else "Completed"
        return f"Failed - {self.failure}" if self.failure else "Failed"

    @property
    def num_infractions(self) -> int:
        every = (*self.infractions.values(), *self.other_infractions.values())
        return sum(len(v) for v in every)

    @property
    def penalty(self) -> float:
        """``score_penalty``: the stored one when read from a file, else recomputed."""
        return self.stored_penalty if self.stored_penalty is not None else self.recomputed_penalty

    @property
    def recomputed_penalty(self) -> float:
        """The penalty recomputed from the infraction messages.

        A ``Started`` record (the route began but was never scored) keeps the leaderboard's
        initial ``score_penalty`` of 0 (``statistics_manager.RouteRecord.__init__``).
        """
        if self.status == "Started":
            return 0.0
        unknown = sorted(k for k, v in self.other_infractions.items() if v)
        if unknown:
            raise ValueError(
                f"route {self.route_id}: cannot recompute the penalty, infraction keys {unknown} "
                f"have no leaderboard factor (known: {list(INFRACTION_KEYS)})"
            )
        return infraction_penalty(self.infractions, min_speed_penalty=self.min_speed_penalty)

    @property
    def driving_score(self) -> float:
        """``score_composed``: the stored one when read from a file, else max(RC x penalty, 0)."""
        if self.stored_driving_score is not None:
            return self.stored_driving_score
        return round(max(self.route_completion * self.penalty, 0.0), 6)

    def score_disagreement(self) -> tuple[float, float] | None:
        """``(stored DS, recomputed DS)`` when the stored scores differ from the recomputed ones
        by more than rounding (``PENALTY_TOLERANCE``, ``DS_TOLERANCE``); None otherwise or when
        nothing is stored."""
        if self.stored_penalty is None and self.stored_driving_score is None:
            return None
        penalty = self.recomputed_penalty
        ds = round(max(self.route_completion * penalty, 0.0), 6)
        off_penalty = abs(self.penalty - penalty) > PENALTY_TOLERANCE
        if off_penalty or abs(self.driving_score - ds) > DS_TOLERANCE:
            return self.driving_score, ds
        return None

    @property
    def success(self) -> bool:
        """Bench2Drive's rule: finished, and no infraction other than min speed."""
        every = {**self.other_infractions, **self.infractions}
        clean = all(not v for k, v in every.items() if k != "min_speed_infractions")
        return self.status in _SUCCESS_STATUSES and clean

    @property
    def outside_lanes_m(self) -> float:
        return sum(parse_outside_lanes(m)[0] for m in self.infractions["outside_route_lanes"])

    def junction_passed(self) -> bool:
        """Bench2Drive's Traffic_Signs check: past the first junction, no light/stop infraction."""
        if self.junction_threshold is None:
            return False
        no_signs = not self.infractions["red_light"] and not self.infractions["stop_infraction"]
        return self.route_completion / 100.0 > self.junction_threshold and no_signs

    def to_json(self) -> dict[str, Any]:
        """The leaderboard's record dict (with Bench2Drive's extra fields when known)."""
        out: dict[str, Any] = {
            "index": self.index,
            "route_id": self.route_id,
            "status": self.status,
            "num_infractions": self.num_infractions,
            "infractions": {
                k: list(v) for k, v in {**self.infractions, **self.other_infractions}.items()
            },
            "scores": {
                "score_route": self.route_completion,
                "score_penalty": self.penalty,
                "score_composed": self.driving_score,
            },
            "meta": {
                "route_length": round(self.route_length, 3),
                "duration_game": round(self.duration_game, 3),
                "duration_system": round(self.duration_system, 3),
            },
        }
        for name in ("scenario_name", "weather_id", "save_name", "town_name"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        if self.abilities and self.abilities != abilities_for_scenario(self.scenario_name or ""):
            out["abilities"] = list(self.abilities)
        if self.junction_threshold is not None:
            out["junction_threshold"] = self.junction_threshold
        return out

    @classmethod
    def from_json(cls, record: Any, *, source: str = "record") -> RouteRecord:
        """Read a leaderboard / Bench2Drive record dict, keeping its stored scores.

        The min-speed rule for recomputing is Bench2Drive's (none) for a record with
        ``save_name`` (the fork's per-route log folder), LB 2.0's otherwise.

        Raises:
            ValueError: naming ``source`` and the field, for a record that is not an object, lacks
                ``route_id`` / ``status`` / ``infractions`` / ``scores.score_route``, or has a
                value of the wrong type (an infraction that is not a list of messages, a null
                number, ...).
        """
        if not isinstance(record, Mapping):
            raise ValueError(f"{source} is a {type(record).__name__}, not a route record object")
        for name in ("route_id", "status", "infractions", "scores"):
            if name not in record:
                raise ValueError(
                    f"{source}: route record lacks field {name!r} (need route_id, status, "
                    "infractions, scores.score_route)"
                )
        route_id = str(record["route_id"])
        where = f"{source} ({route_id})"
        if not isinstance(record["status"], str):
            raise ValueError(f"{where}: status must be a string, got {record['status']!r}")
        scores = _object(record["scores"], f"{where}: scores")
        meta = _object(record.get("meta", {}), f"{where}: meta")
        infractions = _object(record["infractions"], f"{where}: infractions")
        known, other = {}, {}
        for key, messages in infractions.items():
            if not isinstance(messages, list):
                raise ValueError(
                    f"{where}: infractions[{key!r}] is a {type(messages).__name__}, expected a "
                    "list of message strings"
                )
            (known if key in INFRACTION_KEYS else other)[key] = [str(m) for m in messages]
        if other:
            log.warning(
                "%s: infraction keys %s are not the leaderboard's; their entries block success "
                "(as in Bench2Drive's tools) and the stored scores are used",
                where,
                sorted(other),
            )
        if "score_route" not in scores:
            raise ValueError(f"{where}: route record lacks field 'scores.score_route'")
        scenario_name = record.get("scenario_name")
        if scenario_name is not None and not isinstance(scenario_name, str):
            raise ValueError(f"{where}: scenario_name must be a string, got {scenario_name!r}")
        index = record.get("index")
        fields = dict(
            route_id=route_id,
            route_completion=_number(scores["score_route"], f"{where}: scores.score_route"),
            infractions=known,
            status=record["status"],
            index=index if isinstance(index, int) and not isinstance(index, bool) else 0,
            scenario_name=scenario_name,
            abilities=record.get("abilities"),
            junction_threshold=record.get("junction_threshold"),
            town_name=record.get("town_name"),
            weather_id=record.get("weather_id"),
            save_name=record.get("save_name"),
            min_speed_penalty=record.get("save_name") is None,
            other_infractions=other,
            stored_penalty=_number_or_none(
                scores.get("score_penalty"), f"{where}: scores.score_penalty"
            ),
            stored_driving_score=_number_or_none(
                scores.get("score_composed"), f"{where}: scores.score_composed"
            ),
        )
        for name in ("route_length", "duration_game", "duration_system"):
            fields[name] = _number(meta.get(name, 0.0), f"{where}: meta.{name}")
        try:
            return cls(**fields)
        except ValueError as err:
            raise ValueError(f"{source}: {err}") from err


def _object(value: Any, what: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ValueError(f"{what} is a {type(value).__name__}, expected an object")
    return value


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{what} must be a finite number, got {value!r}")
    return float(value)


def _number_or_none(value: Any, what: str) -> float | None:
    """A stored score, or None when it is absent or null (then it is recomputed)."""
    return None if value is None else _number(value, what)


@dataclass
class ClosedLoopSummary:
    """Aggregate closed-loop results over N planned routes.

    ``driving_score``, ``route_completion``, ``abilities`` are in percent; ``success_rate`` is a
    fraction; ``ir_s`` / ``ir_d`` are expected infractions per route; ``infractions_per_km`` follows
    the leaderboard's global record (``outside_route_lanes``: total km off-lane). ``failed`` are the
    leaderboard's ``exceptions`` (status containing ``Failed``), ``started`` the records that were
    begun but never scored, ``duplicates`` the route ids with more than one record (all count in DS
    and SR, the first in the abilities), ``score_disagreements`` ``(route id, stored DS,
    recomputed DS)`` beyond rounding, and ``denominator`` says where N came from.
    """

    num_routes: int
    num_records: int
    driving_score: float
    driving_score_std: float
    route_completion: float
    penalty: float
    success_rate: float
    ir_s: float
    ir_d: float
    abilities: dict[str, float]
    infractions_per_km: dict[str, float]
    efficiency: float | None
    missing: list[str] = field(default_factory=list)
    failed: list[tuple[str, int, str]] = field(default_factory=list)
    started: list[str] = field(default_factory=list)
    duplicates: list[str] = field(default_factory=list)
    score_disagreements: list[tuple[str, float, float]] = field(default_factory=list)
    denominator: str = ""

    def table(self) -> str:
        """A small text table of the headline numbers, then notes on the input."""
        rows = [
            ("routes (records / planned)", f"{self.num_records} / {self.num_routes}"),
            ("Driving Score (DS)", f"{self.driving_score:.2f}"),
            ("Success Rate (SR)", f"{100 * self.success_rate:.2f} %"),
            ("Route Completion (RC)", f"{self.route_completion:.2f}"),
            ("Infraction penalty", f"{self.penalty:.3f}"),
            ("IR_s (static / route)", f"{self.ir_s:.3f}"),
            ("IR_d (dynamic / route)", f"{self.ir_d:.3f}"),
        ]
        # Bench2Drive's mean is over all five abilities; one without routes counts 0 in it
        rows += [
            (f"  {'mean of the 5' if name == 'mean' else name}", f"{value:.2f} %")
            for name, value in self.abilities.items()
        ]
        if self.efficiency is not None:
            rows.append(("Efficiency", f"{self.efficiency:.2f}"))
        width = max(len(r[0]) for r in rows)
        lines = [f"{name.ljust(width)}  {value}" for name, value in rows]
        if self.denominator:
            lines.append(f"N = {self.num_routes}: {self.denominator}")
        lines += self.notes()
        return "\n".join(lines)

    def notes(self) -> list[str]:
        """One line per oddity of the input (missing, unscored, duplicated, disagreeing records)."""
        out = []
        if self.missing:
            out.append(
                f"{len(self.missing)} planned routes have no record (count 0): {_few(self.missing)}"
            )
        if self.started:
            out.append(
                f"{len(self.started)} records were started but never scored (status Started, penalty 0): {_few(self.started)}"
            )
        if self.duplicates:
            out.append(
                f"{len(self.duplicates)} routes have several records (all count in DS and SR, as "
                f"merge_route_json.py; the first in the abilities, as ability_benchmark.py): {_few(self.duplicates)}"
            )
        if self.score_disagreements:
            shown = ", ".join(
                f"{rid} {a:.3f} vs {b:.3f}" for rid, a, b in self.score_disagreements[:5]
            )
            out.append(
                f"{len(self.score_disagreements)} records' stored score_composed differs from the "
                f"recomputed one (stored vs recomputed): {shown}{' ...' if len(self.score_disagreements) > 5 else ''}"
            )
        return out


def _few(items: Sequence[str], n: int = 5) -> str:
    return ", ".join(items[:n]) + (" ..." if len(items) > n else "")


def summarize(
    records: Sequence[RouteRecord],
    num_routes: int | None = None,
    *,
    planned_route_ids: Sequence[str] | None = None,
    ability_version: str = "0.0.3",
) -> ClosedLoopSummary:
    """DS, SR, IR_s, IR_d, abilities and per-km infractions over the planned routes.

    Args:
        records: the records, duplicates included: every record counts in DS and SR (Bench2Drive's
            ``merge_route_json`` sums them all), the first of each route in the abilities.
        num_routes: N, the planned routes; defaults to ``len(planned_route_ids)`` or to the
            number of distinct route ids. Routes without a record count 0 in DS and SR.
        planned_route_ids: the planned route ids, to list the missing ones.
        ability_version: Bench2Drive ability rule, ``"0.0.3"`` or ``"0.0.4"``.

    Returns:
        A :class:`ClosedLoopSummary`.

    Raises:
        ValueError: if N is smaller than the number of distinct routes or not positive.
    """
    records = list(records)
    counts = Counter(r.route_id for r in records)
    if num_routes is None:
        num_routes = len(planned_route_ids) if planned_route_ids is not None else len(counts)
    if num_routes <= 0:
        raise ValueError(
            f"num_routes must be > 0, got {num_routes} (no routes were planned or scored)"
        )
    if num_routes < len(counts):
        raise ValueError(
            f"num_routes={num_routes} is smaller than the {len(counts)} distinct routes recorded; "
            "pass the number of planned routes (e.g. 220 for Bench2Drive)"
        )
    n = float(num_routes)
    total = lambda key: sum(len(r.infractions[key]) for r in records)  # noqa: E731
    ds_values = [r.driving_score for r in records]
    ds_mean = sum(ds_values) / n
    # LB: squared deviations of the existing records, divided by N - 1.
    std = math.sqrt(sum((v - ds_mean) ** 2 for v in ds_values) / (n - 1)) if num_routes > 1 else 0.0
    driven_km = max(
        sum(r.route_length / 1000.0 * r.route_completion / 100.0 for r in records), 0.001
    )
    per_km = {
        k: round(total(k) / driven_km, 3) for k in INFRACTION_KEYS if k != "outside_route_lanes"
    }
    per_km["outside_route_lanes"] = round(sum(r.outside_lanes_m for r in records) / 1000.0, 3)
    efficiency_values = []
    for r in records:
        ps = [
            p for p in map(parse_min_speed, r.infractions["min_speed_infractions"]) if p <= 1000.0
        ]
        if ps:
            efficiency_values.append(sum(ps) / len(ps))
    missing = [rid for rid in planned_route_ids or [] if rid not in counts]
    return ClosedLoopSummary(
        num_routes=num_routes,
        num_records=len(records),
        driving_score=round(ds_mean, 6),
        driving_score_std=round(std, 3),
        route_completion=round(sum(r.route_completion for r in records) / n, 6),
        penalty=round(sum(r.penalty for r in records) / n, 6),
        success_rate=sum(r.success for r in records) / n,
        ir_s=(total("collisions_layout") + total("outside_route_lanes")) / n,
        ir_d=(
            total("collisions_vehicle")
            + total("collisions_pedestrian")
            + total("red_light")
            + total("stop_infraction")
        )
        / n,
        abilities=ability_scores(records, version=ability_version),
        infractions_per_km=per_km,
        efficiency=sum(efficiency_values) / len(efficiency_values) if efficiency_values else None,
        missing=missing,
        # the leaderboard's global exceptions: 'Failed' in the status (a Started record is not one)
        failed=[(r.route_id, r.index, r.status) for r in records if "Failed" in r.status],
        started=[r.route_id for r in records if r.status == "Started"],
        duplicates=[rid for rid, c in counts.items() if c > 1],
    )
