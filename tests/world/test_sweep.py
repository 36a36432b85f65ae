import pytest

from bevad.world.sweep import SweepEpisode, SweepResult, run_sweep, sweep_episode, sweep_plan


def _ep(i, scenario, *, success=True, cut=False, error=None, **outcome):
    base = {"success": success, "collisions": [], "red_light_infractions": 0, "infractions": []}
    return SweepEpisode(
        i, scenario, "town01", i, 10, cut, {**base, **outcome} if error is None else {}, error
    )


def test_table_counts_success_only_on_complete_episodes():
    result = SweepResult(
        [
            _ep(0, "A"),
            _ep(1, "A", success=False, collisions=[{"track_id": 3}]),
            _ep(2, "A", cut=True, success=False),  # cut: neither a success nor a failure
            _ep(3, "B", error="IndexError: boom"),
            _ep(4, "B", success=False, reason="timeout", infractions=["wrong_way", "wrong_way"]),
        ]
    )
    a, b, total = result.table()
    assert (a["episodes"], a["crashes"], a["cut"], a["complete"], a["success"]) == (3, 0, 1, 2, 1)
    assert a["success_rate"] == 0.5 and a["collisions"] == 1
    assert (b["crashes"], b["complete"], b["timeouts"], b["success_rate"]) == (1, 1, 1, 0.0)
    assert b["other_infractions"] == {"wrong_way": 2}
    assert (total["episodes"], total["crashes"], total["complete"], total["success"]) == (
        5,
        1,
        3,
        1,
    )
    assert [e.index for e in result.crashes] == [3]
    text = result.format()
    assert "| A | 3 | 0 | 1 | 1/2 (50.0 %) | 1 |" in text and "| **total** | 5 | 1 |" in text


def test_an_episode_that_raises_is_reported_not_raised(monkeypatch):
    from bevad.world.sim import World

    def broken(self, control=None):
        raise ZeroDivisionError("deliberate")

    monkeypatch.setattr(World, "step", broken)
    [inst] = sweep_plan(1, seed=91_000, maps=["town01"])
    ep = sweep_episode(7, inst)
    assert ep.crashed and ep.error == "ZeroDivisionError: deliberate" and "broken" in ep.traceback
    assert (ep.index, ep.scenario, ep.seed) == (7, inst.scenario, int(inst.seed))


@pytest.mark.slow
def test_a_slice_of_the_sweep_runs_without_crashes():
    # the first 50 episodes of benchmarks/sweep_world.py (seed 91000), cut at 2 s so the test
    # stays short: cut episodes count as neither success nor failure
    plan = sweep_plan(50, seed=91_000)
    assert len(plan) == 50 and len({i.scenario for i in plan}) == 16
    result = run_sweep(plan, max_frames=20)
    assert [e.index for e in result.episodes] == list(range(50))
    assert not result.crashes, [(e.scenario, e.map_id, e.seed, e.error) for e in result.crashes]
    total = result.table()[-1]
    assert total["cut"] + total["complete"] == 50 and total["frames"] <= 50 * 20
    assert all(e.frames == 20 for e in result.episodes if e.cut)
