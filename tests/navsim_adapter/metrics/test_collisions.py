"""NC and TTC on hand-built states and tracks, answers worked out by hand (``pdms.md`` 1.4, 1.8).

Ego: Pacifica, rear axle at the origin heading +x, so its front bumper is at x = 4.049 and its
rear at x = -1.127, half width 1.1485. Tracks are 4.5 x 2.0 m boxes unless stated.
"""

import numpy as np
import pytest

from navsim_adapter.pdms import proposal_metrics
from navsim_adapter.testing import agent, kinematic_states, observation_from_tracks, straight_scene


def metrics(states, tracks, scene_kwargs=None):
    scene = straight_scene(agents=tracks, **(scene_kwargs or {}))
    return proposal_metrics(scene, states, observation_from_tracks(tracks))


def test_no_contact_scores_one():
    m = metrics(kinematic_states(10.0), [agent("car", x=80.0, vx=10.0)])
    assert m["nc"].tolist() == [1.0]


def test_at_fault_front_collision_with_moving_vehicle_is_zero():
    # Car ahead at 2 m/s (rear at 12 - 2.25 = 9.75 m); ego at 10 m/s closes 8 m/s and hits it
    # with its front bumper at t ~ 0.7 s -> ACTIVE_FRONT, at fault, an agent -> 0.
    m = metrics(kinematic_states(10.0), [agent("car", x=12.0, vx=2.0)])
    assert m["nc"].tolist() == [0.0]


def test_static_object_collision_scores_half():
    # A traffic cone is not an nuPlan Agent: STOPPED_TRACK, at fault, not in AGENT_TYPES -> 0.5.
    m = metrics(kinematic_states(10.0), [agent("traffic_cone", x=15.0, length=0.5, width=0.5)])
    assert m["nc"].tolist() == [0.5]


def test_stopped_vehicle_collision_is_zero_not_half():
    m = metrics(kinematic_states(10.0), [agent("car", x=15.0)])
    assert m["nc"].tolist() == [0.0]


def test_rear_collision_is_not_at_fault():
    # A car from behind at 20 m/s hits the ego (5 m/s); its centre is behind (180 deg > 150).
    m = metrics(kinematic_states(5.0), [agent("car", x=-8.0, vx=20.0)])
    assert m["nc"].tolist() == [1.0]


def test_stopped_ego_is_not_at_fault_and_later_contacts_are_ignored():
    # Ego stands still; an oncoming car drives into its front. First contact with speed 0
    # -> STOPPED_EGO; the token is then ignored for the rest of the horizon.
    m = metrics(kinematic_states(0.0), [agent("car", x=20.0, heading=np.pi, vx=-10.0)])
    assert m["nc"].tolist() == [1.0]


def test_lateral_collision_depends_on_multiple_lanes():
    # A car overtakes from the left and cuts in, touching the ego's side, not its bumper.
    car = agent("car", x=1.5, y=2.2, vx=10.0, vy=-0.5)
    single = metrics(kinematic_states(10.0), [car])
    assert single["nc"].tolist() == [1.0]  # ACTIVE_LATERAL in one lane: not at fault
    straddle = kinematic_states(10.0, y=1.75)  # ego straddles lane_0 / lane_1 -> multiple lanes
    m = metrics(straddle, [agent("car", x=1.5, y=4.0, vx=10.0, vy=-0.5)])
    assert m["nc"].tolist() == [0.0]


def test_first_seen_velocity_decides_stopped_track():
    # A car that is parked at its first appearance counts as stopped even if it moves later.
    obs = observation_from_tracks([agent("car", x=12.0, vx=2.0)])
    obs.velocity[0, 0] = 0.0
    scene = straight_scene()
    m = proposal_metrics(scene, kinematic_states(10.0), obs)
    assert m["nc"].tolist() == [0.0]


def test_ttc_hit_only_through_the_projection():
    # Ego brakes from 10 m/s at 4 m/s^2 and stops at x = 12.5 (front at 16.549); a parked car's
    # rear is at 17.55, so there is no contact (NC 1). At t = 1.2 s the ego is at 9.12 m with
    # 5.2 m/s: projected 0.9 s ahead its front reaches 13.169 + 4.68 = 17.85 > 17.55 -> TTC 0.
    m = metrics(kinematic_states(10.0, accel=-4.0), [agent("car", x=19.8)])
    assert m["nc"].tolist() == [1.0]
    assert m["ttc"].tolist() == [0.0]


def test_ttc_ignores_tracks_behind_and_stopped_ego():
    # The car rams the ego from behind and leaves the log at step 4. Its first projected hit is
    # state 1 + 0.3 s, centroid at x = 0 behind the rear axle (x = 0.5): ignored from then on.
    # (Replayed further it would drive through the ego and count as "ahead".)
    m = metrics(kinematic_states(5.0), [agent("car", x=-8.0, vx=20.0, last_step=4)])
    assert m["ttc"].tolist() == [1.0]
    m = metrics(kinematic_states(0.0), [agent("car", x=20.0, heading=np.pi, vx=-10.0)])
    assert m["ttc"].tolist() == [1.0]


@pytest.mark.parametrize(("num_states", "expected"), [(32, 1.0), (41, 0.0)])
def test_ttc_respects_the_evaluated_state_count(num_states, expected):
    from navsim_adapter.map_api import DrivableMap
    from navsim_adapter.metrics.areas import ego_areas
    from navsim_adapter.metrics.boxes import ego_corners
    from navsim_adapter.metrics.collisions import time_to_collision

    # Ego at 2 m/s: front 4.049 + 2 t, projected 0.9 s -> + 1.8. A parked car's rear at 12.65 m
    # is reached by the projection iff t >= 3.4005 s (state 35) and never for real (t >= 4.3 s).
    # v2 evaluates states 0..31 only, so it misses the hit; v1 (41 states) sees it.
    states = kinematic_states(2.0)
    obs = observation_from_tracks([agent("car", x=12.65 + 2.25)])
    corners = ego_corners(states[..., :3])
    drivable = DrivableMap(straight_scene().map_api, 0.0, 0.0)
    areas = ego_areas(corners, states[..., :2], drivable, ["lane_0"])
    ttc = time_to_collision(states, corners, areas, obs, num_states=num_states)
    assert ttc.tolist() == [expected]


def test_track_prefilter_changes_nothing(monkeypatch):
    import navsim_adapter.metrics.collisions as C

    rng = np.random.default_rng(0)
    tracks = [
        agent("car", x=float(x), y=float(y), heading=float(h), vx=float(vx), vy=float(vy))
        for x, y, h, vx, vy in zip(
            rng.uniform(-20, 80, 40),
            rng.uniform(-8, 8, 40),
            rng.uniform(-3, 3, 40),
            rng.uniform(-8, 8, 40),
            rng.uniform(-2, 2, 40),
            strict=True,
        )
    ]
    states = np.concatenate(
        [kinematic_states(10.0), kinematic_states(6.0, y=1.0), kinematic_states(3.0, accel=-1.0)]
    )
    fast = metrics(states, tracks)

    def keep_all(corners, tracks, scene_of, steps, margin):
        return np.ones(tracks.present.shape[::2], dtype=bool)  # [S, N]

    monkeypatch.setattr(C, "_near_tracks", keep_all)
    slow = metrics(states, tracks)
    assert fast["nc"].tolist() == slow["nc"].tolist()
    assert fast["ttc"].tolist() == slow["ttc"].tolist()
    assert (slow["nc"] < 1).any() or (slow["ttc"] < 1).any()  # the case has contacts to judge
