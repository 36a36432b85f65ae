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
    # (ConstructionObstacle) is an outside-lanes infraction, as in CARLA (measured: 15 / 16).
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
    assert summary.success_rate >= 0.9
