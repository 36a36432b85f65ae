"""The privileged expert completes its routes without collision or red-light infraction.

Three success rates, each a different path: the world stepped alone on one instance per
scenario (seed 123) and on six per scenario (seed 2026), and the closed-loop stack (TorchRL env,
driver, Leaderboard metrics) on the held-out routes.
"""

from collections import defaultdict

import pytest

from bevad.world.routes import sample_instances
from bevad.world.scenarios import ScenarioInstance, scenario_names
from bevad.world.sim import World


def _batch(per_scenario: int, seed: int) -> dict[str, list[dict]]:
    table = defaultdict(list)
    for inst in sample_instances(per_scenario * len(scenario_names()), seed=seed):
        world = World(inst)
        world.reset()
        while not world.done:
            world.step()
        table[inst.scenario].append(world.info.outcome)
    return table


def _report(table) -> float:
    print(f"\n{'scenario':30s} {'n':>3s} {'success':>8s} {'collision':>9s} {'red':>4s} {'RC':>6s}")
    total = ok = 0
    for name in sorted(table):
        rows = table[name]
        n_ok = sum(r["success"] for r in rows)
        col = sum(bool(r["collisions"]) for r in rows)
        red = sum(r["red_light_infractions"] > 0 for r in rows)
        rc = sum(r["route_completion"] for r in rows) / len(rows)
        print(f"{name:30s} {len(rows):3d} {n_ok / len(rows):8.0%} {col:9d} {red:4d} {rc:6.2f}")
        total += len(rows)
        ok += n_ok
    print(f"{'all':30s} {total:3d} {ok / total:8.0%}")
    return ok / total


@pytest.mark.slow
def test_expert_succeeds_on_one_instance_per_scenario():
    table = _batch(1, seed=123)
    assert _report(table) >= 0.95
    for rows in table.values():
        assert not any(r["red_light_infractions"] for r in rows)


@pytest.mark.slow
def test_expert_succeeds_on_95_percent_of_a_bigger_batch():
    assert _report(_batch(6, seed=2026)) >= 0.95


@pytest.mark.slow
def test_parking_exit_waits_for_a_gap_instead_of_postponing_past_the_parked_car():
    # regression (issue 12): episode 17 of `bevad collect --episodes 18 --seed 0`. Traffic in the
    # target lane made the expert postpone its change out of the parking lane again and again,
    # until the change landed past the route's end (IndexError in RoutePath.project_many) or
    # its blend ran into the parked car ahead. Now it waits at the change start for a gap.
    inst = ScenarioInstance(
        "ParkingExit",
        "town06",
        [11, 10],
        32.0,
        69.0,
        11,
        32.0,
        {"front_gap": 19.05, "rear_gap": 1.13, "flow": 1, "flow_gap": 21.45},
        739400049,
        {0: 34.0},
    )
    world = World(inst)
    world.reset()
    held = False
    while not world.done:
        world.step()
        held |= world.expert.change_hold is not None and world.ego.speed < 0.1
        assert world.expert.s <= world.expert.path.length + 1.0
    outcome = world.info.outcome
    assert held, "the expert should have stopped to wait for the gap"
    assert outcome["success"], outcome


@pytest.mark.slow
def test_expert_success_rate_on_heldout_routes():
    from bevad.closed_loop.driver import ExpertAgent, drive
    from bevad.closed_loop.env import EnvConfig
    from bevad.closed_loop.metrics import summarize
    from bevad.world.routes import heldout_split

    routes = heldout_split(16, seed=10_000)  # one route of each scenario type
    # Leaderboard rules, wrong-lane included: passing a blocked lane through the oncoming lane
    # (ConstructionObstacle) is an outside-lanes infraction, as in CARLA. VehicleOpensDoor
    # (the door opens 10 m ahead of the bumper at 12 m/s while the left lane is busy) failed
    # from the plain bends (23c7126) until the expert nudged within its lane when the next lane
    # is busy (docs/world.md, "Known expert limits"). Any other failure is a regression.
    known = {"ConstructionObstacle"}
    cfg = EnvConfig(render=False)
    records = drive(routes, ExpertAgent(), cfg, num_envs=8, progress=False)
    summary = summarize(records)
    print("\nexpert on heldout_split(16, seed=10000):")
    print(summary.table())
    for r in records:
        if not r.success:
            print(
                "  failed:",
                r.route_id,
                r.scenario_name,
                r.status,
                {k: v for k, v in r.infractions.items() if v},
            )
    assert summary.num_records == 16
    failed = {r.scenario_name for r in records if not r.success}
    assert failed <= known, f"new expert failures: {sorted(failed - known)}"
    assert summary.success_rate >= 15 / 16


@pytest.mark.slow
def test_door_opening_inside_the_stopping_distance_is_passed_within_the_lane():
    # heldout_split(16, seed=10000)'s VehicleOpensDoor in the closed-loop stack: the door opens
    # ~10 m ahead at 12 m/s while the left lane is busy. The expert only considered a full
    # change into the driving left lane, refused it, braked and hit the door at 1.8 m/s; a door
    # needs less than 0.8 m, so it now nudges within its lane when the next lane is busy.
    from bevad.closed_loop.driver import ExpertAgent, drive
    from bevad.closed_loop.env import EnvConfig
    from bevad.world.routes import heldout_split

    (inst,) = [i for i in heldout_split(16, seed=10_000) if i.scenario == "VehicleOpensDoor"]
    (record,) = drive([inst], ExpertAgent(), EnvConfig(render=False), num_envs=1, progress=False)
    assert record.success, (record.status, {k: v for k, v in record.infractions.items() if v})
