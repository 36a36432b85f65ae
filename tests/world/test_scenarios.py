import json

import numpy as np
import pytest

from bevad.world.maps import make_map
from bevad.world.routes import sample_instances
from bevad.world.scenarios import (
    ABILITIES,
    ScenarioError,
    ScenarioInstance,
    get_scenario,
    scenario_names,
)
from bevad.world.sim import World

REQUIRED = {
    "ParkingExit",
    "HighwayMerge",
    "HighwayExit",
    "Accident",
    "ConstructionObstacle",
    "HazardAtSideLane",
    "PedestrianCrossing",
    "LeadVehicleHardBrake",
    "VehicleOpensDoor",
    "YieldToEmergencyVehicle",
    "InvadingTurn",
    "SignalizedJunctionLeftTurn",
    "SignalizedJunctionRightTurn",
    "RedLight",
    "StopSign",
    "RouteFollowing",
}


def test_registry_lists_every_required_scenario_with_abilities():
    assert REQUIRED <= set(scenario_names())
    for name in scenario_names():
        sc = get_scenario(name)
        assert set(sc.abilities) <= set(ABILITIES)
        assert sc.location in ("intersection", "no_intersection", "ramp")
    assert get_scenario("YieldToEmergencyVehicle").abilities == ("Give_Way",)
    with pytest.raises(ScenarioError, match="unknown scenario 'Nope'; known scenarios"):
        get_scenario("Nope")


def test_trigger_criteria_refine_the_location_class():
    m = make_map("town01")
    for lane_id, _ in get_scenario("SignalizedJunctionLeftTurn").triggers(m):
        assert m.lanes[lane_id].turn == "left" and lane_id in m.signal_of_connector
    for lane_id, _ in get_scenario("VehicleOpensDoor").triggers(m):
        ln = m.lanes[lane_id]
        assert m.lanes[ln.right_id].kind == "parking"
    for lane_id, _ in get_scenario("Accident").triggers(m):
        assert m.lanes[m.lanes[lane_id].left_id].kind == "driving"
    assert all(m.lanes[i].ramp == "on" for i, _ in get_scenario("HighwayMerge").triggers(m))


def test_instance_round_trips_through_json():
    inst = sample_instances(1, seed=1, scenarios=["HighwayExit"])[0]
    back = ScenarioInstance.from_dict(json.loads(json.dumps(inst.to_dict())))
    assert back == inst and back.change_at  # the lane change into the exit lane is kept


@pytest.mark.parametrize("name", sorted(REQUIRED))
def test_every_scenario_builds_and_runs(name):
    inst = sample_instances(1, seed=11, scenarios=[name])[0]
    world = World(inst)
    frame = world.reset()
    kinds = {o.kind for o in frame.objects}
    for _ in range(30):
        if world.done:
            break
        frame = world.step()
    assert frame.index >= 1 and np.isfinite(frame.ego.pose).all()
    expect = {
        "Accident": "car",
        "ConstructionObstacle": "cone",
        "HazardAtSideLane": "cyclist",
        "YieldToEmergencyVehicle": "emergency",
        "ParkingExit": "parked_car",
        "VehicleOpensDoor": "parked_car",
    }
    if name in expect:
        assert expect[name] in kinds | {o.kind for o in frame.objects}
