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
    # Off-road counts as "outside lanes"; wrong-way lane use does not: the world's expert passes
    # blocked lanes through the oncoming lane, which LB's wrong-lane rule would penalise.
    cfg = EnvConfig(render=False, wrong_lane_angle=None)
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
