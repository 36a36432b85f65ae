"""The closed-loop sanity agent: the expert's plan through decode, the driver and the PID."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from bevad.closed_loop.driver import (
    AgentSpec,
    ExpertPlanPlanner,
    PlanningAgent,
    drive,
    make_agent,
)
from bevad.closed_loop.env import EXPERT_DISTANCE, EXPERT_PATH, EnvConfig
from tensordict_specs import keys as K


def test_planner_decodes_the_expert_plan():
    path = torch.stack([torch.arange(1.0, 31.0), torch.zeros(30)], -1).expand(2, 30, 2)
    dist = (torch.arange(1, 16) * 0.2 * 5.0).expand(2, 15)  # 5 m/s
    td = TensorDict({EXPERT_PATH: path, EXPERT_DISTANCE: dist}, batch_size=[2])
    out = ExpertPlanPlanner()(td)
    torch.testing.assert_close(out[K.PLAN_PATH], path)
    torch.testing.assert_close(out[K.PLAN_DISTANCE], dist)
    torch.testing.assert_close(out[K.PLAN_SPEED], torch.full((2, 15), 5.0))
    torch.testing.assert_close(out[K.PLAN_TRAJECTORY][0, 2], torch.tensor([3.0, 0.0, 0.0]))


def test_planner_without_expert_keys_names_the_env_setting():
    with pytest.raises(KeyError, match=r"EnvConfig\(expert_plan=True\)"):
        ExpertPlanPlanner()(TensorDict({}, batch_size=[1]))


def test_make_agent_expert_plan():
    agent, env = make_agent(AgentSpec(kind="expert-plan", model_interval=4))
    assert isinstance(agent, PlanningAgent) and agent.model_interval == 4
    assert env == {"autopilot": False, "expert_plan": True}
    assert agent.needs_images is False


def test_an_agent_spec_carries_its_controller_settings_to_the_agent():
    from bevad.control import ControllerConfig

    controller = ControllerConfig(brake_speed=0.2)
    agent, _ = make_agent(AgentSpec(kind="expert-plan", controller=controller))
    assert agent.control.cfg.brake_speed == 0.2
    agent, _ = make_agent(AgentSpec(kind="expert-plan"))
    assert agent.control.cfg == ControllerConfig()


@pytest.mark.slow
def test_expert_plan_drives_a_short_worldbench_route_clean():
    from bevad.suites import load_suite

    suite = load_suite("worldbench")
    k = min(range(len(suite.entries)), key=lambda i: suite.entries[i]["length_m"])
    agent, env = make_agent(AgentSpec(kind="expert-plan"))
    cfg = EnvConfig(image_height=32, image_width=64, render=False, expert_plan=True)
    (rec,) = drive([suite.instances[k]], agent, cfg, num_envs=1, progress=False)
    assert rec.route_completion == pytest.approx(100.0)
    assert not any(rec.infractions.get(key) for key in ("collisions_vehicle", "collisions_layout"))
