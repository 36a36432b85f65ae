import dataclasses

import numpy as np
import pytest

from bevad.navsim_planner import BevADPlanner, load_checkpoint_planner, plan_to_navsim_poses
from bevad.policy import make_policy
from bevad.world.rig import RigConfig, build_rig
from navsim_adapter import score_batch
from navsim_adapter.scene import AgentInput
from navsim_adapter.testing import straight_scene

MICRO = [
    "perception.image_height=32", "perception.image_width=64",
    "perception.bev.bev_height=16", "perception.bev.bev_width=16", "perception.bev.num_layers=1",
    "scene.bev_height=16", "scene.bev_width=16", "tokenizer.bev_height=16",
    "tokenizer.bev_width=16", "tokenizer.ahead=8", "tokenizer.behind=6", "tokenizer.side=6",
    "head.num_layers=1", "detection.enabled=false",
]  # fmt: skip


def _camera_scene(token="cam_0", height=64, width=128):
    scene = straight_scene(speed=5.0, token=token)
    cameras = build_rig(RigConfig(width=width, height=height))
    sensors = {
        "images": np.zeros((6, height, width, 3), np.uint8),
        "intrinsics": np.stack([c.intrinsics for c in cameras]),
        "cam2ego": np.stack([c.cam2ego for c in cameras]),
        "carla_command": 3,
    }
    agent = AgentInput(
        ego_poses=np.zeros((4, 3)),
        velocities=np.tile([5.0, 0.0], (4, 1)),
        accelerations=np.zeros((4, 2)),
        commands=np.tile([0.0, 1.0, 0.0, 0.0], (4, 1)),
        cameras=sensors,
    )
    return dataclasses.replace(scene, agent_input=agent)


def test_plan_to_navsim_poses_holds_the_last_speed_and_follows_the_path():
    # a quarter circle of radius 10 m as the path, 2 m/s for the 3 s profile
    theta = np.arange(1, 31) / 10.0
    path = np.stack([10 * np.sin(theta), 10 * (1 - np.cos(theta))], -1)
    distance = 2.0 * 0.2 * np.arange(1, 16)
    poses = plan_to_navsim_poses(path, distance)
    assert poses.shape == (8, 3)
    travelled = np.concatenate(
        [[0.0], np.cumsum(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1))]
    )
    # 1 m per 0.5 s along a circle: the chords are slightly shorter than the arcs
    np.testing.assert_allclose(np.diff(travelled), 1.0, atol=0.01)
    np.testing.assert_allclose(np.hypot(poses[:, 0], poses[:, 1] - 10.0), 10.0, atol=0.05)
    assert np.all(np.diff(poses[:, 2]) > 0)  # turning left


def test_plan_to_navsim_poses_continues_straight_past_the_path():
    path = np.stack([np.arange(1.0, 4.0), np.zeros(3)], -1)  # only 3 m of path
    distance = 5.0 * 0.2 * np.arange(1, 16)  # 5 m/s
    poses = plan_to_navsim_poses(path, distance)
    np.testing.assert_allclose(poses[:, 0], 2.5 * np.arange(1, 9))
    np.testing.assert_allclose(poses[:, 1:], 0.0)


def test_bevad_planner_plans_and_scores_resized_camera_scenes(tmp_path):
    policy = make_policy("tiny", MICRO)
    policy.save_pretrained(tmp_path)
    planner = load_checkpoint_planner(tmp_path)
    assert isinstance(planner, BevADPlanner) and planner.image_size == (32, 64)
    scenes = [_camera_scene("a"), _camera_scene("b")]
    plans = planner.plan_batch(scenes)
    assert len(plans) == 2 and all(p.shape == (8, 3) and np.isfinite(p).all() for p in plans)
    np.testing.assert_allclose(plans[0], plans[1], atol=1e-5)  # same input, deterministic
    rows = score_batch(scenes, plans)
    assert all(0.0 <= r["score"] <= 1.0 for r in rows)


def test_bevad_planner_needs_cameras(tmp_path):
    planner = BevADPlanner(make_policy("tiny", MICRO))
    with pytest.raises(ValueError, match="scene scene_0: the agent input has no images"):
        planner.plan_batch([straight_scene()])


def test_loader_declines_what_is_not_a_bevad_checkpoint(tmp_path):
    assert load_checkpoint_planner(tmp_path / "missing") is None
    assert load_checkpoint_planner(tmp_path) is None


def test_a_target_point_planner_reads_the_route_ahead_from_the_payload():
    from tensordict_specs import ContractError
    from tensordict_specs import keys as K

    planner = BevADPlanner(make_policy("tiny", [*MICRO, "planner.target_point=20"]))
    scene = _camera_scene("r")
    route = np.stack([2.0 * np.arange(1, 31), np.zeros(30)], -1)
    scene.agent_input.cameras["route"] = route
    obs = planner.observation(scene)
    np.testing.assert_allclose(obs[K.OBS_ROUTE].numpy(), route)
    (plan,) = planner.plan_batch([scene])
    assert plan.shape == (8, 3) and np.isfinite(plan).all()
    with pytest.raises(ContractError, match=r"obs.route: missing \(planner.target_point"):
        planner.plan_batch([_camera_scene("no_route")])
