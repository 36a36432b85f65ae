import math

import numpy as np
import pytest

from bevad.data.targets import (
    TargetConfig,
    box_targets,
    densify_track,
    driven_path,
    episode_targets,
    future_poses,
)
from bevad.geometry import world_to_local_poses
from tensordict_specs import keys as K
from tests.data import factory


def _targets(poses, speeds, objects=None, cfg=None):
    n = len(poses)
    times = np.arange(n) * 0.1
    return episode_targets(times, poses, speeds, objects or [[]] * n, cfg or TargetConfig())


def test_straight_drive_gives_exact_trajectory_path_speed_distance():
    v, heading = 5.0, 0.3
    poses = factory.straight(80, v, heading)
    out = _targets(poses, np.full(80, v))
    steps = 0.2 * np.arange(1, 16)
    traj = out[K.TARGET_TRAJECTORY][0]
    np.testing.assert_allclose(traj[:, 0], v * steps, atol=1e-5)
    np.testing.assert_allclose(traj[:, 1:], 0.0, atol=1e-5)
    np.testing.assert_allclose(out[K.TARGET_SPEED][0], v, atol=1e-6)
    np.testing.assert_allclose(out[K.TARGET_DISTANCE][0], v * steps, atol=1e-5)
    path = out[K.TARGET_PATH][0]
    np.testing.assert_allclose(path[:, 0], np.arange(1, 31), atol=1e-5)
    np.testing.assert_allclose(path[:, 1], 0.0, atol=1e-5)
    assert out[K.TARGET_PATH_VALID][0].all() and out[K.TARGET_TRAJECTORY_VALID][0].all()
    nav = out[K.TARGET_NAVSIM_TRAJECTORY][0]
    np.testing.assert_allclose(nav[:, 0], v * 0.5 * np.arange(1, 9), atol=1e-5)
    assert out[K.TARGET_NAVSIM_TRAJECTORY_VALID][0].all()


def test_trajectory_poses_are_every_second_logged_frame():
    # Irregular motion: the 0.2 s targets must hit logged frames i+2, i+4, ... exactly.
    rng = np.random.default_rng(0)
    poses = np.cumsum(rng.normal(0, 0.3, (50, 3)), 0)
    out = _targets(poses, rng.normal(3, 1, 50))
    i = 7
    expected = world_to_local_poses(poses[i + 2 : i + 31 : 2], poses[i])
    np.testing.assert_allclose(out[K.TARGET_TRAJECTORY][i], expected, atol=1e-5)


def test_turn_headings_match_the_log():
    poses = factory.circle(80, speed=5.0, radius=20.0)
    out = _targets(poses, np.full(80, 5.0))
    i = 10
    heading = out[K.TARGET_TRAJECTORY][i][:, 2]
    logged = poses[i + 2 : i + 31 : 2, 2] - poses[i, 2]
    np.testing.assert_allclose(heading, logged, atol=1e-6)
    # Path points lie on the circle of radius 20 around (0, 20) in the world and 1 m apart.
    path = out[K.TARGET_PATH][i]
    c, s = math.cos(poses[i, 2]), math.sin(poses[i, 2])
    world = np.stack(
        [
            poses[i, 0] + c * path[:, 0] - s * path[:, 1],
            poses[i, 1] + s * path[:, 0] + c * path[:, 1],
        ],
        -1,
    )
    np.testing.assert_allclose(np.hypot(world[:, 0], world[:, 1] - 20.0), 20.0, atol=2e-3)
    # arc length 1 m per step (chord of 1 m arc on r=20 is 0.99979 m)
    chords = np.linalg.norm(np.diff(np.concatenate([[[0, 0]], path]), axis=0), axis=-1)
    np.testing.assert_allclose(chords, 2 * 20 * math.sin(1 / 40), atol=2e-3)
    assert path[:, 1].min() > 0  # a left turn bends to +y


def test_validity_at_the_log_end():
    poses = factory.straight(20, 5.0, 0.0)  # 1.9 s, 9.5 m of driving
    out = _targets(poses, np.full(20, 5.0))
    # Frame 0: trajectory reaches 1.8 s (9 steps of 0.2 s), NAVSIM 3 of 8 (0.5, 1.0, 1.5 s).
    assert out[K.TARGET_TRAJECTORY_VALID][0].tolist() == [True] * 9 + [False] * 6
    assert out[K.TARGET_NAVSIM_TRAJECTORY_VALID][0].tolist() == [True] * 3 + [False] * 5
    assert out[K.TARGET_PATH_VALID][0].tolist() == [True] * 9 + [False] * 21
    # Invalid entries stay finite: trajectory holds the last pose, path goes straight on.
    np.testing.assert_allclose(out[K.TARGET_TRAJECTORY][0][9:, 0], 9.5, atol=1e-5)
    np.testing.assert_allclose(out[K.TARGET_DISTANCE][0][9:], 9.5, atol=1e-5)
    np.testing.assert_allclose(out[K.TARGET_PATH][0][:, 0], np.arange(1, 31), atol=1e-5)
    # The last frame has no future at all.
    assert not out[K.TARGET_TRAJECTORY_VALID][-1].any() and not out[K.TARGET_PATH_VALID][-1].any()
    for key, value in out.items():
        assert np.isfinite(value.astype(float)).all(), key


def test_stopped_ego_has_no_valid_path_but_valid_trajectory():
    poses = np.tile([[3.0, 4.0, 1.0]], (40, 1))
    out = _targets(poses, np.zeros(40))
    assert out[K.TARGET_TRAJECTORY_VALID][0].all()
    np.testing.assert_allclose(out[K.TARGET_TRAJECTORY][0], 0.0, atol=1e-6)
    assert not out[K.TARGET_PATH_VALID][0].any()


def test_densify_straight_is_exact_and_reversing_follows_motion():
    poses = factory.straight(5, 10.0, 0.5)
    track = densify_track(poses, 4)
    np.testing.assert_allclose(track.arc_at_frames(), np.arange(5) * 1.0, atol=1e-9)
    reverse = poses[::-1].copy()  # same positions, heading still 0.5 -> driving backwards
    rtrack = densify_track(reverse, 4)
    np.testing.assert_allclose(rtrack.arc[-1], 4.0, atol=1e-9)
    path, valid = driven_path(rtrack, reverse[0], 0, 3, 1.0)
    np.testing.assert_allclose(path, [[-1, 0], [-2, 0], [-3, 0]], atol=1e-9)
    assert valid.all()


def test_future_poses_rejects_unsorted_times():
    with pytest.raises(ValueError, match="strictly increasing"):
        future_poses(np.array([0.0, 0.2, 0.1]), np.zeros((3, 3)), 0, [0.1])


def test_boxes_in_ego_frame_nearest_first_and_filtered():
    ego = np.array([10.0, 5.0, math.pi / 2])  # facing +y (north)
    objs = [
        factory.car(1, 10.0, 25.0, yaw=math.pi / 2, vx=0.0, vy=3.0),  # 20 m ahead, same heading
        factory.car(2, 8.0, 5.0, yaw=0.0),  # 2 m to the right... world -x is ego +y (left)
        factory.car(3, 10.0, 100.0),  # out of the 40 m range
        factory.car(4, 10.0, 6.0, category="unicorn"),  # not a detection class
        factory.car(5, 11.0, 5.0, category="person"),
    ]
    out = box_targets(objs, ego, max_boxes=3, bev_range=40.0)
    assert out["mask"].tolist() == [True, True, True]
    # nearest first: car 5 (1 m right), car 2 (2 m left), car 1 (20 m ahead)
    np.testing.assert_allclose(out["boxes"][0, :2], [0.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(out["boxes"][1, :2], [0.0, 2.0], atol=1e-6)
    np.testing.assert_allclose(out["boxes"][1, 6], -math.pi / 2, atol=1e-6)
    np.testing.assert_allclose(out["boxes"][2], [20.0, 0.0, 0.8, 4.5, 1.9, 1.6, 0.0], atol=1e-5)
    np.testing.assert_allclose(out["velocity"][2], [3.0, 0.0], atol=1e-6)
    assert out["labels"].tolist() == [K.DETECTION_CLASSES.index("person"), 0, 0]


def test_boxes_padded_with_mask():
    out = box_targets([factory.car(1, 5.0, 0.0)], np.zeros(3), max_boxes=4, bev_range=40.0)
    assert out["mask"].tolist() == [True, False, False, False]
    assert out["boxes"].shape == (4, 7) and not out["boxes"][1:].any()


def test_target_config_rejects_bad_values():
    with pytest.raises(ValueError, match="TargetConfig.path_spacing"):
        TargetConfig(path_spacing=0.0)


def test_traffic_lights_become_red_or_green_boxes():
    from bevad.logs.records import TrafficLightState

    lights = [
        TrafficLightState(1, "yellow", np.array([20.0, 3.0, 4.5])),
        TrafficLightState(2, "green", np.array([10.0, -2.0, 4.5])),
        TrafficLightState(3, "red", np.array([90.0, 0.0, 4.5])),  # out of range
    ]
    out = box_targets([], np.zeros(3), max_boxes=4, bev_range=40.0, traffic_lights=lights)
    assert out["mask"].tolist() == [True, True, False, False]
    red, green = (
        K.DETECTION_CLASSES.index("traffic_light.red"),
        K.DETECTION_CLASSES.index("traffic_light.green"),
    )
    assert out["labels"][:2].tolist() == [green, red]  # nearest first
    np.testing.assert_allclose(out["boxes"][1], [20.0, 3.0, 4.5, 0.35, 0.35, 1.0, 0.0])


def test_perturbed_frames_end_the_log_for_the_frames_before_them():
    """A frame learns only the future before the next steering pulse (bevad.world.perturbation)."""
    v, n = 5.0, 60
    poses = factory.straight(n, v)
    times = np.arange(n) * 0.1
    flags = np.zeros(n, bool)
    flags[20:26] = True  # a pulse from frame 20 to 25
    cfg = TargetConfig()
    out = episode_targets(times, poses, np.full(n, v), [[]] * n, cfg, perturbed=flags)
    clean = episode_targets(times, poses, np.full(n, v), [[]] * n, cfg)
    traj_t = cfg.trajectory_dt * np.arange(1, cfg.num_trajectory_steps + 1)
    # frame 14: the log "ends" at frame 20, 0.6 s later: 3 trajectory poses, 3 m of path
    tv = out[K.TARGET_TRAJECTORY_VALID][14]
    np.testing.assert_array_equal(tv, traj_t <= 0.6 + 1e-9)
    np.testing.assert_array_equal(out[K.TARGET_PATH_VALID][14], np.arange(1, 31) <= 3)
    np.testing.assert_allclose(out[K.TARGET_TRAJECTORY][14][tv], clean[K.TARGET_TRAJECTORY][14][tv])
    # a frame inside the pulse has nothing valid; after it, the full horizon again
    for i in (20, 25):
        assert not out[K.TARGET_TRAJECTORY_VALID][i].any()
        assert (
            not out[K.TARGET_PATH_VALID][i].any()
            and not out[K.TARGET_NAVSIM_TRAJECTORY_VALID][i].any()
        )
    for key in clean:
        np.testing.assert_array_equal(out[key][26:], clean[key][26:])
    # detection targets never depend on the pulses
    np.testing.assert_array_equal(out[K.TARGET_BOX_MASK], clean[K.TARGET_BOX_MASK])
    with pytest.raises(ValueError, match="perturbed must be"):
        episode_targets(times, poses, np.full(n, v), [[]] * n, cfg, perturbed=flags[:-1])
