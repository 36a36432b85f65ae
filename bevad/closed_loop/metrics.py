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
  default, as in the published tables and BevAD's code). Routes without a record are left out of
  the ability denominators, as Bench2Drive does.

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
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "ABILITIES",
    "INFRACTION_KEYS",
    "PENALTY_FACTORS",
    "ClosedLoopSummary",
    "RouteRecord",
    "abilities_for_scenario",
    "ability_scores",
    "infraction_penalty",
    "parse_outside_lanes",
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

#: Bench2Drive abilities -> scenario types (``ability_benchmark.py``).
ABILITIES: dict[str, tuple[str, ...]] = {
    "Overtaking": (
        "Accident", "AccidentTwoWays", "ConstructionObstacle", "ConstructionObstacleTwoWays",
        "HazardAtSideLane", "HazardAtSideLaneTwoWays", "ParkedObstacle", "ParkedObstacleTwoWays",
        "VehicleOpensDoorTwoWays",
    ),
    "Merging": (
        "CrossingBicycleFlow", "EnterActorFlow", "HighwayExit", "HighwayCutIn",
        "InterurbanActorFlow", "InterurbanAdvancedActorFlow", "MergerIntoSlowTraffic",
        "MergerIntoSlowTrafficV2", "NonSignalizedJunctionLeftTurn",
        "NonSignalizedJunctionRightTurn", "NonSignalizedJunctionLeftTurnEnterFlow", "ParkingExit",
        "SequentialLaneChange", "SignalizedJunctionLeftTurn", "SignalizedJunctionRightTurn",
        "SignalizedJunctionLeftTurnEnterFlow",
    ),
    "Emergency_Brake": (
        "BlockedIntersection", "DynamicObjectCrossing", "HardBreakRoute",
        "OppositeVehicleTakingPriority", "OppositeVehicleRunningRedLight", "ParkingCutIn",
        "PedestrianCrossing", "ParkingCrossingPedestrian", "StaticCutIn", "VehicleTurningRoute",
        "VehicleTurningRoutePedestrian", "ControlLoss",
    ),
    "Give_Way": ("InvadingTurn", "YieldToEmergencyVehicle"),
    "Traffic_Signs": (
        "BlockedIntersection", "OppositeVehicleTakingPriority", "OppositeVehicleRunningRedLight",
        "PedestrianCrossing", "VehicleTurningRoute", "VehicleTurningRoutePedestrian",
        "EnterActorFlow", "CrossingBicycleFlow", "NonSignalizedJunctionLeftTurn",
        "NonSignalizedJunctionRightTurn", "NonSignalizedJunctionLeftTurnEnterFlow",
        "SignalizedJunctionLeftTurn", "SignalizedJunctionRightTurn",
        "SignalizedJunctionLeftTurnEnterFlow", "T_Junction", "VanillaNonSignalizedTurn",
        "VanillaSignalizedTurnEncounterGreenLight", "VanillaSignalizedTurnEncounterRedLight",
        "VanillaNonSignalizedTurnEncounterStopsign",
    ),
}  # fmt: skip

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


def abilities_for_scenario(scenario_type: str) -> list[str]:
    """Bench2Drive abilities that list ``scenario_type`` (possibly none)."""
    return [name for name, types in ABILITIES.items() if scenario_type in types]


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
        scenario_name: the route's scenario type (Bench2Drive adds it to records).
        abilities: abilities the route tests; from ``scenario_name`` when None.
        junction_threshold: Bench2Drive's (c + 8) / #waypoints for the Traffic_Signs junction
            check (None: unknown; the check then counts as not passed).
        route_length: metres.
        duration_game: simulated seconds.
        duration_system: wall-clock seconds.
        town_name: map name.
        weather_id: weather index (Bench2Drive).
        save_name: per-route log folder (Bench2Drive).
        min_speed_penalty: score with LB 2.0's min-speed factor (off: Bench2Drive / BevAD).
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
        return sum(len(v) for v in self.infractions.values())

    @property
    def penalty(self) -> float:
        return infraction_penalty(self.infractions, min_speed_penalty=self.min_speed_penalty)

    @property
    def driving_score(self) -> float:
        """``score_composed`` = max(RC x penalty, 0), rounded to 6 dp."""
        return round(max(self.route_completion * self.penalty, 0.0), 6)

    @property
    def success(self) -> bool:
        """Bench2Drive's rule: finished, and no infraction other than min speed."""
        clean = all(not v for k, v in self.infractions.items() if k != "min_speed_infractions")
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
            "infractions": {k: list(v) for k, v in self.infractions.items()},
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
    def from_json(cls, record: Mapping[str, Any], *, source: str = "record") -> RouteRecord:
        """Read a leaderboard / Bench2Drive record dict; the stored scores are cross-checked."""
        try:
            scores = record["scores"]
            infractions = {
                k: list(v) for k, v in record.get("infractions", {}).items() if k in INFRACTION_KEYS
            }
            unknown = sorted(set(record.get("infractions", {})) - set(INFRACTION_KEYS))
            if unknown:
                log.warning("%s: ignoring unknown infraction keys %s", source, unknown)
            meta = record.get("meta", {})
            return cls(
                route_id=str(record["route_id"]),
                route_completion=float(scores["score_route"]),
                infractions=infractions,
                status=str(record["status"]),
                index=int(record.get("index", 0)),
                scenario_name=record.get("scenario_name"),
                abilities=record.get("abilities"),
                junction_threshold=record.get("junction_threshold"),
                route_length=float(meta.get("route_length", 0.0)),
                duration_game=float(meta.get("duration_game", 0.0)),
                duration_system=float(meta.get("duration_system", 0.0)),
                town_name=record.get("town_name"),
                weather_id=record.get("weather_id"),
                save_name=record.get("save_name"),
            )
        except KeyError as err:
            raise ValueError(
                f"{source}: route record lacks field {err.args[0]!r} (need route_id, status, scores.score_route)"
            ) from err


def ability_scores(
    records: Iterable[RouteRecord],
    *,
    version: str = "0.0.3",
) -> dict[str, float]:
    """Bench2Drive multi-ability success fractions and their mean (percent, 0-100).

    Args:
        records: the routes that ran (routes without a record are left out, as in Bench2Drive).
        version: ``"0.0.3"`` (published tables, BevAD): every Traffic_Signs route adds the
            junction check as a second sample; ``"0.0.4"``: only failed routes are checked and a
            pass adds to the numerator only.

    Returns:
        ``{ability: percent}`` for abilities with at least one route, plus ``"mean"`` over the five
        (an ability without routes counts 0 in the mean, as Bench2Drive's sum / 5 does).
    """
    if version not in ("0.0.3", "0.0.4"):
        raise ValueError(f"ability version must be '0.0.3' or '0.0.4', got {version!r}")
    num = dict.fromkeys(ABILITIES, 0.0)
    den = dict.fromkeys(ABILITIES, 0)
    for rec in records:
        for ability in rec.abilities or []:
            if ability not in ABILITIES:
                raise ValueError(
                    f"route {rec.route_id}: unknown ability {ability!r}; accepted: {list(ABILITIES)}"
                )
            den[ability] += 1
            num[ability] += float(rec.success)
            if ability == "Traffic_Signs":
                if version == "0.0.3":
                    den[ability] += 1
                    num[ability] += float(rec.junction_passed())
                elif not rec.success:
                    num[ability] += float(rec.junction_passed())
    scores = {a: 100.0 * num[a] / den[a] for a in ABILITIES if den[a]}
    scores["mean"] = sum(scores.get(a, 0.0) for a in ABILITIES) / len(ABILITIES)
    return scores


@dataclass
class ClosedLoopSummary:
    """Aggregate closed-loop results over N planned routes.

    ``driving_score``, ``route_completion``, ``abilities`` are in percent; ``success_rate`` is a
    fraction; ``ir_s`` / ``ir_d`` are expected infractions per route; ``infractions_per_km`` follows
    the leaderboard's global record (``outside_route_lanes``: total km off-lane).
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

    def table(self) -> str:
        """A small text table of the headline numbers."""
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
        return "\n".join(f"{name.ljust(width)}  {value}" for name, value in rows)


def summarize(
    records: Sequence[RouteRecord],
    num_routes: int | None = None,
    *,
    planned_route_ids: Sequence[str] | None = None,
    ability_version: str = "0.0.3",
) -> ClosedLoopSummary:
    """DS, SR, IR_s, IR_d, abilities and per-km infractions over the planned routes.

    Args:
        records: one record per route that ran (duplicates are kept, as Bench2Drive's merge does).
        num_routes: N, the planned routes; defaults to ``len(planned_route_ids)`` or to the
            number of records. Routes without a record count 0 in DS and SR.
        planned_route_ids: the planned route ids, to list the missing ones.
        ability_version: Bench2Drive ability rule, ``"0.0.3"`` or ``"0.0.4"``.

    Returns:
        A :class:`ClosedLoopSummary`.

    Raises:
        ValueError: if N is smaller than the number of records or not positive.
    """
    records = list(records)
    if num_routes is None:
        num_routes = len(planned_route_ids) if planned_route_ids is not None else len(records)
    if num_routes <= 0:
        raise ValueError(
            f"num_routes must be > 0, got {num_routes} (no routes were planned or scored)"
        )
    if num_routes < len(records):
        raise ValueError(
            f"num_routes={num_routes} is smaller than the {len(records)} records; pass the number "
            "of planned routes (e.g. 220 for Bench2Drive)"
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
    seen = {r.route_id for r in records}
    missing = [rid for rid in planned_route_ids or [] if rid not in seen]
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
        failed=[
            (r.route_id, r.index, r.status)
            for r in records
            if not r.status.startswith(("Completed", "Perfect"))
        ],
    )
