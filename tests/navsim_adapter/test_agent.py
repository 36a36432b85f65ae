from types import SimpleNamespace

import numpy as np
import pytest

from navsim_adapter.agent import BevadNavsimAgent, agent_input_from_navsim, navsim_available


def navsim_input(speed=5.0):
    statuses = [
        SimpleNamespace(
            ego_pose=np.array([-0.5 * k * speed, 0.0, 0.0]),
            ego_velocity=np.array([speed, 0.0]),
            ego_acceleration=np.zeros(2),
            driving_command=np.array([0, 1, 0, 0]),
        )
        for k in (3, 2, 1, 0)
    ]
    return SimpleNamespace(ego_statuses=statuses, cameras=[None] * 4)


def test_wrapper_runs_a_planner_on_navsim_inputs():
    agent = BevadNavsimAgent("constant_velocity")
    agent.initialize()
    traj = agent.compute_trajectory(navsim_input(5.0))
    assert traj.poses.shape == (8, 3) and traj.trajectory_sampling.num_poses == 8
    np.testing.assert_allclose(traj.poses[:, 0], np.arange(1, 9) * 2.5)
    assert agent.name() == "bevad_constant_velocity"
    assert not navsim_available() or agent.requires_scene is False


def test_conversion_and_privileged_planner_rejected():
    ours = agent_input_from_navsim(navsim_input())
    assert ours.ego_poses.shape == (4, 3) and ours.current_command.tolist() == [0, 1, 0, 0]
    with pytest.raises(ValueError, match="privileged"):
        BevadNavsimAgent("human").initialize()
    with pytest.raises(ValueError, match="no ego_statuses"):
        agent_input_from_navsim(SimpleNamespace(ego_statuses=[]))
