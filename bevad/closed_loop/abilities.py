"""Bench2Drive's multi-ability scores (``tools/ability_benchmark.py``).

Each route tests the abilities that list its scenario type; an ability's score is the fraction of
its routes that succeeded. Traffic_Signs also counts a junction check (the ego passed the first
junction of the route without a red-light or stop infraction): in v0.0.3 (the published tables,
BevAD's ``multi_ability.py``) as a second sample of every Traffic_Signs route, in v0.0.4 as a
success of a failed route. Each route counts once, with its first record, and routes without a
record are left out, as the official tool does. Rules: ``shared/specs/closed-loop-metrics.md``
section 3.

Examples:
    >>> abilities_for_scenario("PedestrianCrossing_1")
    ['Emergency_Brake', 'Traffic_Signs']
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from typing import Protocol


class AbilityRecord(Protocol):
    """What :func:`ability_scores` reads of a route (:class:`bevad.closed_loop.metrics.RouteRecord`)."""

    route_id: str
    abilities: list[str] | None

    @property
    def success(self) -> bool: ...

    @property
    def junction_passed(self) -> bool: ...


__all__ = ["ABILITIES", "abilities_for_scenario", "ability_scores", "route_key", "scenario_type"]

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


_SCENARIO_TYPES = frozenset(t for types in ABILITIES.values() for t in types)
_INSTANCE_SUFFIX_RE = re.compile(r"^(.+)_\d+$")


def scenario_type(name: str) -> str:
    """The scenario type of a record's ``scenario_name``.

    Bench2Drive records carry the scenario's *name* from the routes XML (``Accident_1``; every
    route of ``bench2drive220.xml`` names its scenario ``<Type>_1``), our world's records the type.
    A name that is not a known type but is ``<known type>_<digits>`` gives that type; anything else
    is returned unchanged (and tests no ability).

    Examples:
        >>> scenario_type("Accident_1"), scenario_type("T_Junction_1"), scenario_type("Accident")
        ('Accident', 'T_Junction', 'Accident')
    """
    if name in _SCENARIO_TYPES:
        return name
    match = _INSTANCE_SUFFIX_RE.match(name)
    return match.group(1) if match and match.group(1) in _SCENARIO_TYPES else name


def abilities_for_scenario(scenario: str) -> list[str]:
    """Bench2Drive abilities that list the scenario type (or ``<Type>_<n>`` name); possibly none."""
    kind = scenario_type(scenario)
    return [name for name, types in ABILITIES.items() if kind in types]


def route_key(route_id: str) -> str:
    """The routes-XML id of a record: the second ``_`` token of ``RouteScenario_<id>_rep<k>``.

    Bench2Drive's ``ability_benchmark.get_route_result`` matches records to XML routes this way.
    """
    parts = str(route_id).split("_")
    return parts[1] if len(parts) > 1 else str(route_id)


def ability_scores(
    records: Iterable[AbilityRecord],
    *,
    version: str = "0.0.3",
) -> dict[str, float]:
    """Bench2Drive multi-ability success fractions and their mean (percent, 0-100).

    Args:
        records: the routes that ran (routes without a record are left out, as in Bench2Drive).
            A route recorded more than once (same :func:`route_key`) counts once, with its first
            record, as ``ability_benchmark.get_route_result`` takes the first match.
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
    seen: set[str] = set()
    for rec in records:
        if route_key(rec.route_id) in seen:
            continue
        seen.add(route_key(rec.route_id))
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
