"""The privileged expert on a seeded held-out set: the closed-loop stack end to end."""

import pytest

pytest.importorskip("bevad.world.sim")


@pytest.mark.slow
def test_expert_success_rate_on_heldout_routes():
    from bevad.closed_loop.driver import ExpertAgent, drive
    from bevad.closed_loop.env import EnvConfig
    from bevad.closed_loop.metrics import summarize
    from bevad.world.routes import heldout_split

    routes = heldout_split(16, seed=10_000)  # one route of each scenario type
    # Leaderboard rules, wrong-lane included: passing a blocked lane through the oncoming lane
    # (ConstructionObstacle) is an outside-lanes infraction, as in CARLA. Since the plain bends
    # changed town07 (commit 23c7126) one more route fails: in VehicleOpensDoor the door opens
    # 10 m ahead of the bumper at 12 m/s (more than the expert's stopping distance) while the
    # left lane is busy, and the expert brakes instead of nudging within its lane (measured:
    # 14 / 16; docs/world.md, "Known expert limits"). Any other failure is a regression.
    known = {"ConstructionObstacle", "VehicleOpensDoor"}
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
    assert summary.success_rate >= 14 / 16
