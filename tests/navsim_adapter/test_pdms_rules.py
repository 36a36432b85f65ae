"""The five rules where the official code differs from a first reading (issue #14), each on a
hand-built scene whose expected value is worked out here, plus the reference's own first pose.

Ego: Pacifica, rear axle at the origin heading +x: box x in [-1.127, 4.049], y in +-1.1485.
Tracks are 4.5 x 2.0 m boxes (half 2.25 x 1.0) unless stated.
"""

import numpy as np
import pytest

from navsim_adapter.pdms import ScorerConfig, proposal_metrics, score_batch
from navsim_adapter.scene import Observation
from navsim_adapter.simulation import interpolate_poses
from navsim_adapter.testing import agent, kinematic_states, observation_from_tracks, straight_scene


def cv_plan(speed):
    return np.stack([np.arange(1, 9) * 0.5 * speed, np.zeros(8), np.zeros(8)], -1)


def metrics(states, tracks, **scene_kwargs):
    scene = straight_scene(agents=tracks, **scene_kwargs)
    return proposal_metrics(scene, states, observation_from_tracks(tracks))


# -- rule 1: TTC "ahead" is nuPlan's 30 degrees ---------------------------------------------------
@pytest.mark.parametrize("x0", [3.6, 3.0, 1.5])
def test_ttc_ahead_tolerance_is_30_degrees(x0):
    # Ego and car at 1 m/s along +x, the car also drifting in at -1 m/s in y from y = 4.5.
    # Relative to the ego rear axle at state t, the car's centre at step t + k is
    # (x0 + 0.1 k, 4.5 - t - 0.1 k): the y gap closes once 4.5 - t - 0.1 k - 1 <= 1.1485, first
    # at state 15 with k = 9 (state 14 + 0.9 s reaches 2.3 < 2.3515). There the car's centre is
    # (x0 + 0.9, 2.1) from the rear axle: 25.0 deg for x0 = 3.6, 28.3 deg for 3.0 (both ahead
    # under nuPlan's 30, neither under the 20 the project used), 41.2 deg for 1.5 (not ahead).
    # One lane, on-road, no intersection: only "ahead" makes the hit count.
    angle = np.degrees(np.arctan2(2.1, x0 + 0.9))
    m = metrics(kinematic_states(1.0), [agent("car", x=x0, y=4.5, vx=1.0, vy=-1.0)])
    assert m["ttc"].tolist() == [0.0 if angle < 30.0 else 1.0]


def test_ttc_lateral_hit_outside_30_degrees_counts_only_when_straddling():
    # The 41.2 deg case above: ignored in one lane, counted when the ego straddles two lanes.
    assert metrics(kinematic_states(1.0), [agent("car", x=1.5, y=4.5, vx=1.0, vy=-1.0)])[
        "ttc"
    ].tolist() == [1.0]
    m = metrics(kinematic_states(1.0, y=1.75), [agent("car", x=1.5, y=6.25, vx=1.0, vy=-1.0)])
    assert m["ttc"].tolist() == [0.0]


# -- rule 2: nuPlan's is_track_stopped threshold is 0.05 m/s --------------------------------------
@pytest.mark.parametrize(("speed", "nc"), [(0.02, 0.0), (0.06, 1.0)])
def test_slow_agent_in_side_contact_is_a_stopped_track(speed, nc):
    # A car beside the ego at t = 0: centre (1.5, 2.1), y in [1.1, 3.1] overlaps the ego's left
    # side (up to 1.1485) by 4.85 cm; x in [-0.75, 3.75] stays behind the front bumper (4.049),
    # and its centre is 54 deg off the heading (not behind). Ego at 10 m/s, not stopped.
    # At 0.02 m/s (<= 0.05) the car is a stopped track: at fault, an agent -> NC 0. At 0.06 m/s
    # it is an active lateral contact, not at fault in a single lane -> NC 1.
    m = metrics(kinematic_states(10.0), [agent("car", x=1.5, y=2.1, vx=speed)])
    assert m["nc"].tolist() == [nc]


# -- rule 4: v2 drops tracks touching the ego at t = 0 --------------------------------------------
def test_without_initial_overlap_drops_touching_tracks_from_every_step():
    tracks = [
        agent("car", x=6.0, token="front"),  # x in [3.75, 8.25] overlaps the front (4.049)
        agent("car", x=6.299 + 1e-12, y=0.0, token="touch"),  # rear edge at 4.049: touching
        agent("car", x=7.0, token="clear", y=5.0),
        agent("car", x=6.0, token="later", first_step=1),  # not there at step 0: kept
    ]
    obs = observation_from_tracks(tracks)
    kept = obs.without_initial_overlap(np.zeros(3))
    assert kept.tokens == ["clear", "later"]
    assert kept.xy.shape == (51, 2, 2) and kept.present[:, 1].sum() == 50
    empty = Observation.empty(41)
    assert empty.without_initial_overlap(np.zeros(3)) is empty


def _overlap_scene(with_far_car: bool):
    # X: a parked car overlapping the ego's front at t = 0 (x in [3.75, 8.25]). Y: a parked car
    # at x = 20 (rear 17.75) that only the agent reaches (5 m/s for 4 s: front 4.049 + 20).
    # The human stands: it brakes from 5 m/s and stops within a few metres.
    tracks = [agent("car", x=6.0, token="X")]
    if with_far_car:
        tracks.append(agent("car", x=20.0, token="Y"))
    scene = straight_scene(5.0, tracks, reference_poses=cv_plan(5.0), reference_interval=0.5)
    scene.human_future = np.zeros((8, 3))
    return scene


def test_v2_removes_initial_overlap_for_the_agent():
    # v1.1 keeps X: the agent hits it at step 0 (ego 5 m/s, X stopped -> at fault) -> NC 0.
    # v2 removes X from every frame: nothing left to hit -> NC 1, TTC 1 (filter off, so only
    # the agent's own rows count).
    scene = _overlap_scene(with_far_car=False)
    plan = cv_plan(5.0)
    v1 = score_batch([scene], [plan], ScorerConfig(version="v1.1"))[0]
    v2 = score_batch([scene], [plan], ScorerConfig(version="v2", human_penalty_filter=False))[0]
    assert v1["nc"] == 0.0 and v1["score"] == 0.0
    assert v2["nc"] == 1.0 and v2["ttc"] == 1.0


def test_v2_removes_initial_overlap_for_the_human_filter_too():
    # The agent hits Y (stopped, at fault) -> its NC is 0. Were X kept for the human, the
    # standing human would hit X at step 0 (ego 5 m/s) -> human NC 0 -> the filter would set
    # the agent's NC to 1. With X removed for the human as well, the human is clean and the
    # agent keeps NC 0, score 0.
    scene = _overlap_scene(with_far_car=True)
    row = score_batch([scene], [cv_plan(5.0)], ScorerConfig(version="v2"))[0]
    assert row["nc"] == 0.0 and row["score"] == 0.0


# -- rule 5: the human filter scores the human alone ----------------------------------------------
def test_standing_human_keeps_the_agents_progress():
    # Free road; reference at 10 m/s, agent at 5 m/s, human standing. Scored against the
    # reference the human's progress (about 0) would give EP 0 and set the agent's EP to 1.
    # Scored alone, its EP is 1 (its own progress, and below 5 m every EP is 1), so nothing
    # of the agent's row changes: it equals the row with the filter off, EP well below 1.
    scene = straight_scene(10.0, reference_poses=cv_plan(10.0), reference_interval=0.5)
    scene.human_future = np.zeros((8, 3))
    plan = cv_plan(5.0)
    on = score_batch([scene], [plan], ScorerConfig(version="v2"))[0]
    off = score_batch([scene], [plan], ScorerConfig(version="v2", human_penalty_filter=False))[0]
    assert on.keys() == off.keys() and np.isnan(on["ec"]) and np.isnan(off["ec"])
    assert {k: v for k, v in on.items() if k != "ec"} == {k: v for k, v in off.items() if k != "ec"}
    assert 0.3 < on["ep"] < 0.9


# -- the reference's own first pose ---------------------------------------------------------------
def test_interpolation_starts_from_the_given_first_pose():
    # Knots: the first pose (-1, 0.5, 0) at t = 0, then (5, 0, 0) at 0.5 s: at t = 0.1 s the
    # pose is first + 0.2 (p1 - first) = (0.2, 0.4, 0); from 0.5 s on it is the plan's.
    local = cv_plan(10.0)[None]
    out = interpolate_poses(local, np.zeros((1, 3)), first_pose=np.array([[-1.0, 0.5, 0.0]]))
    np.testing.assert_allclose(out[0, 0], [-1.0, 0.5, 0.0])
    np.testing.assert_allclose(out[0, 1], [0.2, 0.4, 0.0])
    default = interpolate_poses(local, np.zeros((1, 3)))
    np.testing.assert_allclose(out[0, 5:], default[0, 5:])
    np.testing.assert_allclose(default[0, 1], [1.0, 0.0, 0.0])


def test_reference_start_replaces_the_ego_pose_as_first_knot():
    # The agent plans exactly the reference's poses. With the ego pose first (no start, or a
    # start equal to it) both rows are the same proposal: EP 1. A reference whose own first
    # state lies 2 m behind is a different proposal: 7 m in the first 0.5 s fit a faster speed
    # profile, the simulated reference gets a little further than the agent, EP < 1.
    ref = cv_plan(10.0)

    def row(start):
        s = straight_scene(10.0, reference_poses=ref, reference_interval=0.5, reference_start=start)
        return score_batch([s], [ref])[0]

    plain, same, behind = row(None), row(np.zeros(3)), row(np.array([-2.0, 0.0, 0.0]))
    assert plain == same and plain["ep"] == 1.0
    assert 0.999 < behind["ep"] < 1.0 and behind["score"] < 1.0


def test_reference_start_is_checked():
    from navsim_adapter.scene import SceneError

    scene = straight_scene(10.0, reference_poses=cv_plan(10.0), reference_start=np.zeros(2))
    with pytest.raises(SceneError, match="reference_start"):
        scene.validate()


# -- the fast LQR solver changes no sub-score -----------------------------------------------------
@pytest.mark.parametrize("version", ["v1.1", "v2"])
def test_solve_and_pinv_give_the_same_rows_on_random_scenes(version):
    # The least-squares normal matrices are far from singular, so np.linalg.solve and pinv agree
    # to round-off: every discrete sub-score is identical and EP / score agree to 1e-9.
    from navsim_adapter.simulation import LQRConfig

    rng = np.random.default_rng(7)
    scenes, plans = [], {}
    for k in range(24):
        tracks = [
            agent(
                str(rng.choice(["car", "pedestrian", "traffic_cone"])),
                x=float(rng.uniform(-10, 40)),
                y=float(rng.uniform(-4, 7)),
                heading=float(rng.uniform(-np.pi, np.pi)),
                vx=float(rng.choice([0.0, 0.02, rng.uniform(0, 10)])),
            )
            for _ in range(int(rng.integers(0, 6)))
        ]
        s = straight_scene(float(rng.uniform(0, 14)), tracks, token=f"r{k}")
        s.reference_poses, s.reference_interval = cv_plan(float(rng.uniform(0, 14))), 0.5
        scenes.append(s)
        t = np.arange(1, 9) * 0.5
        y = rng.uniform(-5, 8) * np.clip(t / 3, 0, 1)
        plans[s.token] = np.stack([rng.uniform(0, 16) * t, y, np.zeros(8)], -1)
    rows = {
        solver: score_batch(
            scenes, plans, ScorerConfig(version=version, lqr=LQRConfig(solver=solver))
        )
        for solver in ("pinv", "solve")
    }
    for a, b in zip(rows["pinv"], rows["solve"], strict=True):
        for key, value in a.items():
            if key in ("ep", "score"):
                assert b[key] == pytest.approx(value, abs=1e-9, nan_ok=True)
            elif isinstance(value, float) and np.isnan(value):
                assert np.isnan(b[key])
            else:
                assert b[key] == value, key
    assert len({r["score"] for r in rows["pinv"]}) > 5  # the scenes are not all alike
