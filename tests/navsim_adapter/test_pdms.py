"""The PDMS v1.1 / EPDMS pipeline: aggregation, batch independence, bad input."""

import numpy as np
import pytest

from navsim_adapter.pdms import (
    PlanError,
    ScorerConfig,
    aggregate_v1,
    aggregate_v2,
    average_row,
    batch_metrics,
    check_plan,
    proposal_metrics,
    score_batch,
)
from navsim_adapter.testing import (
    agent,
    kinematic_states,
    observation_from_tracks,
    straight_map,
    straight_scene,
)


def cv_plan(speed):
    return np.stack([np.arange(1, 9) * 0.5 * speed, np.zeros(8), np.zeros(8)], -1)


def test_weighted_formula_crafted_case():
    # NC 0.5, DAC 1, TTC 1, EP 0.6, C 0 -> 0.5 * (5 + 3 + 0) / 12 = 1/3; DDC has weight 0
    m = {
        k: np.array([v])
        for k, v in dict(nc=0.5, dac=1.0, ttc=1.0, ep=0.6, comfort=0.0, ddc=0.0).items()
    }
    np.testing.assert_allclose(aggregate_v1(m), [1.0 / 3.0])
    m["dac"] = np.array([0.0])
    np.testing.assert_allclose(aggregate_v1(m), [0.0])


def test_epdms_formula_and_dropped_ec():
    m = {
        k: np.array([v])
        for k, v in dict(nc=1, dac=1, ddc=0.5, tlc=1, ep=0.5, ttc=1, lk=0, hc=1, ec=1).items()
    }
    # 0.5 * (2.5 + 5 + 0 + 2 + 2) / 16
    np.testing.assert_allclose(aggregate_v2(m), [0.5 * 11.5 / 16])
    np.testing.assert_allclose(aggregate_v2(m, with_ec=False), [0.5 * 9.5 / 14])


def test_reference_poses_normalise_ep():
    ref = cv_plan(10.0)  # explicit EP reference, 8 poses at 0.5 s
    scene = straight_scene(10.0, reference_poses=ref, reference_interval=0.5)
    rows = score_batch([scene], [cv_plan(5.0)])
    r = rows[0]
    assert r["valid"] and r["nc"] == 1.0 and r["dac"] == 1.0 and r["ttc"] == 1.0
    # the simulated ego (starting at 10 m/s) makes about half the reference's progress
    assert 0.4 < r["ep"] < 0.75
    assert r["score"] == pytest.approx((5 + 5 * r["ep"] + 2 * r["comfort"]) / 12)


def test_human_scores_high_and_crash_scores_zero():
    scene = straight_scene(
        10.0, [agent("car", x=30.0)], reference_poses=cv_plan(0.0), reference_interval=0.5
    )
    crash = score_batch([scene], [cv_plan(10.0)])[0]
    assert crash["nc"] == 0.0 and crash["score"] == 0.0 and crash["ep"] == 0.0
    free = straight_scene(10.0, reference_poses=cv_plan(10.0), reference_interval=0.5)
    human = score_batch([free], [free.human_future])[0]
    assert human["score"] > 0.95


def test_scene_score_is_independent_of_the_batch():
    a = straight_scene(10.0, [agent("car", x=30.0)], token="a")
    b = straight_scene(8.0, [agent("car", x=60.0, vx=8.0)], token="b")
    c = straight_scene(3.0, token="c")
    plans = {"a": cv_plan(10.0), "b": cv_plan(8.0), "c": cv_plan(3.0)}
    together = {r["token"]: r for r in score_batch([a, b, c], plans)}
    for scene in (a, b, c):
        alone = score_batch([scene], plans)[0]
        assert alone == together[scene.token]


@pytest.mark.parametrize("version", ["v1.1", "v2"])
def test_metrics_of_scenes_batched_together_equal_each_scene_alone(version):
    # Different maps, routes, track counts (0, 1, 4) and observation lengths (51, 61) in one
    # call: the padding of tracks and steps and the per-scene map windows change nothing.
    a = straight_scene(10.0, [agent("car", x=25.0, vx=4.0)], token="a")
    b = straight_scene(8.0, token="b", map_api=straight_map(extra_lanes=2), y=3.5)
    b.route_lane_ids = ["lane_1"]
    cars = [agent("car", x=float(x), y=y, vx=v) for x, y, v in [(-12, 3.5, 14), (6, 0.0, 0.0),
            (30, 3.5, 2.0), (18, -3.0, 1.0)]]  # fmt: skip
    c = straight_scene(12.0, cars, token="c")
    c.observation = observation_from_tracks(cars, num_steps=61)
    scenes = [a, b, c]
    proposals = [
        np.concatenate([kinematic_states(10.0), kinematic_states(10.0, y=1.8)]),
        np.concatenate([kinematic_states(8.0, y=3.5), kinematic_states(4.0, y=5.0, heading=0.1)]),
        np.concatenate([kinematic_states(12.0), kinematic_states(3.0, accel=-1.0)]),
    ]
    together = batch_metrics(
        scenes,
        np.concatenate(proposals),
        np.repeat(np.arange(3), 2),
        [s.observation for s in scenes],
        version=version,
    )
    assert (together["nc"] < 1).any() and (together["ttc"] < 1).any()  # contacts were judged
    for i, (scene, states) in enumerate(zip(scenes, proposals, strict=True)):
        alone = proposal_metrics(scene, states, scene.observation, version=version)
        for key, value in together.items():
            np.testing.assert_array_equal(value[2 * i : 2 * i + 2], alone[key], err_msg=key)


def test_bad_inputs_give_errors_and_the_rest_is_scored():
    scenes = [straight_scene(5.0, token=t) for t in ("good", "short", "nan", "missing", "empty")]
    scenes[-1].centerline = np.zeros((0, 2))  # an empty / unresolved route
    plans = {
        "good": cv_plan(5.0),
        "short": cv_plan(5.0)[:6],
        "nan": np.full((8, 3), np.nan),
        "empty": cv_plan(5.0),
    }
    rows = {r["token"]: r for r in score_batch(scenes, plans)}
    assert rows["good"]["valid"] and np.isfinite(rows["good"]["score"])
    assert "shape (6, 3)" in rows["short"]["error"] and not rows["short"]["valid"]
    assert "NaN" in rows["nan"]["error"]
    assert "no plan for token 'missing'" in rows["missing"]["error"]
    assert "centerline" in rows["empty"]["error"]
    assert all(np.isnan(rows[t]["score"]) for t in ("short", "nan", "missing", "empty"))
    avg = average_row(list(rows.values()), ScorerConfig().keys)
    assert avg["score"] == pytest.approx(rows["good"]["score"]) and avg["valid"] is False


def test_check_plan_messages():
    with pytest.raises(PlanError, match=r"token 'x' has shape \(8, 2\); expected \(8, 3\)"):
        check_plan("x", np.zeros((8, 2)))
    with pytest.raises(PlanError, match="not numeric"):
        check_plan("x", [["a"] * 3] * 8)


def test_unknown_version_is_rejected():
    with pytest.raises(ValueError, match="use 'v1.1' or 'v2'"):
        ScorerConfig(version="v3")


def test_v2_human_filter_sets_columns_to_one_where_the_human_fails():
    # The logged human drives into a parked car: human NC = 0, so the agent's NC column is
    # forced to 1 (and, since devkit 359c7f7, the score is recomputed with it).
    scene = straight_scene(
        10.0, [agent("car", x=30.0)], reference_poses=cv_plan(0.0), reference_interval=0.5
    )
    plan = cv_plan(10.0)
    on = score_batch([scene], [plan], ScorerConfig(version="v2"))[0]
    off = score_batch([scene], [plan], ScorerConfig(version="v2", human_penalty_filter=False))[0]
    legacy = score_batch([scene], [plan], ScorerConfig(version="v2", human_filter_recompute=False))[
        0
    ]
    assert off["nc"] == 0.0 and off["score"] == 0.0
    assert on["nc"] == 1.0 and on["score"] > 0.0
    assert legacy["nc"] == 1.0 and legacy["score"] == 0.0


@pytest.mark.parametrize(("gap_us", "paired"), [(500_000, True), (549_999, True), (600_000, False)])
def test_v2_extended_comfort_pairs_with_previous_frame_under_0_55_s(gap_us, paired):
    # NAVSIM pairs a frame with the previous one of its log only when 0 < gap < 0.55 s; else EC
    # and its weight are dropped (score / 14 instead of / 16; here every metric is 1 anyway).
    prev = straight_scene(10.0, token="p", reference_poses=cv_plan(10.0), reference_interval=0.5)
    cur = straight_scene(
        10.0,
        token="c",
        previous_token="p",
        timestamp_us=gap_us,
        reference_poses=cv_plan(10.0),
        reference_interval=0.5,
    )
    rows = {
        r["token"]: r
        for r in score_batch([prev, cur], [cv_plan(10.0)] * 2, ScorerConfig(version="v2"))
    }
    assert np.isnan(rows["p"]["ec"])
    assert rows["c"]["ec"] == 1.0 if paired else np.isnan(rows["c"]["ec"])
    assert rows["c"]["score"] == pytest.approx(1.0)


def test_v2_extended_comfort_failure_weighs_2_of_16():
    # The previous plan stood still, the current one drives: acceleration RMS over the
    # overlap is far above 0.7 -> EC 0, and with everything else 1 the score is 14 / 16.
    prev = straight_scene(0.0, token="p", reference_poses=cv_plan(0.0), reference_interval=0.5)
    cur = straight_scene(
        0.0,
        token="c",
        previous_token="p",
        timestamp_us=500_000,
        reference_poses=cv_plan(8.0),
        reference_interval=0.5,
    )
    rows = {
        r["token"]: r
        for r in score_batch([prev, cur], [cv_plan(0.0), cv_plan(8.0)], ScorerConfig(version="v2"))
    }
    c = rows["c"]
    assert c["ec"] == 0.0
    others = {k: c[k] for k in ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc")}
    expected = (5 * c["ep"] + 5 * c["ttc"] + 2 * c["lk"] + 2 * c["hc"]) / 16
    assert c["score"] == pytest.approx(others["nc"] * others["dac"] * others["ddc"] * expected)


def test_failing_reference_invalidates_only_that_scene(monkeypatch):
    import navsim_adapter.pdm_closed as P

    real = P.plan_pdm_closed_batch

    def flaky(scenes, cfg=None, lqr=None):
        if any(s.token == "bad" for s in scenes):
            raise RuntimeError("no lane")
        return real(scenes, cfg, lqr)

    monkeypatch.setattr(P, "plan_pdm_closed_batch", flaky)
    scenes = [straight_scene(5.0, token="ok"), straight_scene(5.0, token="bad")]
    rows = {r["token"]: r for r in score_batch(scenes, [cv_plan(5.0)] * 2)}
    assert rows["ok"]["valid"] and not rows["bad"]["valid"]
    assert "PDM-Closed reference failed" in rows["bad"]["error"]


def test_metric_chunks_bound_scenes_and_padded_tracks():
    from types import SimpleNamespace

    from navsim_adapter import pdms

    def scenes(*tracks):
        return [SimpleNamespace(observation=[None] * n) for n in tracks]

    # 64 scenes at most; scenes x widest track count <= 2048; order kept, every scene once.
    assert [len(c) for c in pdms._metric_chunks(scenes(*[5] * 150))] == [64, 64, 22]
    assert [len(c) for c in pdms._metric_chunks(scenes(*[100] * 50))] == [20, 20, 10]
    assert pdms._metric_chunks(scenes(3000, 1, 1)) == [[0], [1, 2]]  # a huge scene alone
    assert pdms._metric_chunks(scenes(10, 10, 1000, 1)) == [[0, 1], [2, 3]]
