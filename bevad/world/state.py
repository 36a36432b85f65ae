"""What the expert and the scenarios see of a running world: a structural type (Protocol).

:class:`bevad.world.sim.World` builds the expert and the scenario and steps them, so they cannot
import it back without an import circle. They are typed against :class:`WorldState` instead,
which lists the attributes they read and change; ``World`` has all of them.
"""

from __future__ import annotations

from typing import Any, Protocol

from bevad.logs.records import ObjectState
from bevad.world.actors import Traffic
from bevad.world.dynamics import KinematicBicycle, VehicleParams
from bevad.world.lane_graph import RoadMap
from bevad.world.path import RoutePath
from bevad.world.rules import RightOfWay

__all__ = ["WorldState"]


class WorldState(Protocol):
    """The state of one episode as the expert and the scenarios use it (world frame, SI units)."""

    t: float  # seconds since the episode start
    map: RoadMap
    rules: RightOfWay
    traffic: Traffic
    params: VehicleParams  # the ego vehicle
    ego: KinematicBicycle
    objects: list[ObjectState]  # every actor and static object of the current step
    route: RoutePath
    route_lanes: list[int]
    route_start_s: float
    route_end_s: float
    progress: float  # metres along the route
    trigger_route_s: float
    scenario_state: dict[str, Any]  # the scenario's own bookkeeping
    infractions: list[str]
    instance: Any  # the episode's bevad.world.scenarios.ScenarioInstance

    @property
    def dt(self) -> float:
        """The simulation step, s."""
        ...
