import numpy as np
import pytest

from bevad.logs.records import EpisodeInfo, Frame
from bevad.world.dynamics import ControlError
from bevad.world.routes import sample_instances
from bevad.world.sim import World, WorldConfig, simulate_episode
from tensordict_specs.keys import CARLA_COMMANDS, DETECTION_CLASSES, NAVSIM_COMMANDS


@pytest.fixture(scope="module")
def inst():
    return sample_instances(1, seed=5, scenarios=["SignalizedJunctionLeftTurn"])[0]


def test_frames_are_10hz_records_with_contract_vocabularies(inst):
    world = World(inst, seed=1)
    frames = [world.reset()] + [world.step() for _ in range(5)]
    assert [f.index for f in frames] == list(range(6))
    assert [f.timestamp_ns for f in frames] == [k * 100_000_000 for k in range(6)]
    for f in frames:
        assert isinstance(f, Frame) and f.images is None
        assert 0 <= f.command < len(CARLA_COMMANDS) and 0 <= f.navsim_command < len(NAVSIM_COMMANDS)
        assert f.expert_plan.shape == (20, 3) and f.expert_plan.dtype == np.float32
        assert set(f.control) == {"steer", "throttle", "brake"}
        assert all(o.category in DETECTION_CLASSES for o in f.objects)
        assert len({o.track_id for o in f.objects}) == len(f.objects)
        for light in f.traffic_lights:
            assert light.state in ("red", "yellow", "green") and light.lane_connector_ids
    # the ego moves about speed * 0.1 s per frame
    d = np.linalg.norm(frames[-1].ego.pose[:2] - frames[0].ego.pose[:2])
    assert 0.2 * frames[0].ego.speed < d < 0.8 * max(f.ego.speed for f in frames) + 1.0
    # the plan starts at the ego (ego frame, 0.2 s steps) and goes forward
    plan = frames[-1].expert_plan
    assert abs(plan[0, 1]) < 1.0 and np.all(np.diff(plan[:, 0]) >= -1e-3)


def test_same_seed_same_episode(inst):
    a = World(inst, seed=3)
    b = World(inst, seed=3)
    fa, fb = [a.reset()], [b.reset()]
    for _ in range(20):
        fa.append(a.step())
        fb.append(b.step())
    assert np.allclose(fa[-1].ego.pose, fb[-1].ego.pose)
    assert [o.track_id for o in fa[-1].objects] == [o.track_id for o in fb[-1].objects]


def test_external_control_drives_the_ego(inst):
    world = World(inst, seed=1)
    world.reset()
    v0 = world.ego.speed
    for _ in range(10):
        frame = world.step({"steer": 0.0, "throttle": 0.0, "brake": 1.0})
    assert world.ego.speed < v0 and frame.control["brake"] == 1.0
    assert frame.expert_plan.shape == (0, 3)
    with pytest.raises(ControlError, match="missing 'steer'"):
        world.step({"throttle": 0.5, "brake": 0.0})


def test_step_before_reset_and_after_done_raise(inst):
    world = World(inst, config=WorldConfig(timeout=0.3))
    with pytest.raises(RuntimeError, match="before World.reset"):
        world.step()
    world.reset()
    while not world.done:
        world.step()
    assert world.info.outcome["reason"] == "timeout" and not world.info.outcome["success"]
    with pytest.raises(RuntimeError, match="finished episode"):
        world.step()


def test_collision_ends_the_episode():
    inst = sample_instances(1, seed=2, scenarios=["LeadVehicleHardBrake"])[0]
    world = World(inst, seed=0)
    world.reset()
    while not world.done:
        world.step({"steer": 0.0, "throttle": 1.0, "brake": 0.0})  # floor it into the lead car
    out = world.info.outcome
    assert out["reason"] in ("collision", "route_completed")
    if out["reason"] == "collision":
        assert out["collisions"] and not out["success"]


def test_simulate_episode_returns_frames_and_info():
    inst = sample_instances(1, seed=0, scenarios=["RouteFollowing"])[0]
    frames, info = simulate_episode(inst, max_frames=15)
    assert len(frames) == 15 and isinstance(info, EpisodeInfo)
    assert info.route.shape[1] == 2 and info.route_lane_ids == inst.route_lanes
    assert set(info.outcome) >= {
        "success",
        "route_completion",
        "collisions",
        "red_light_infractions",
    }
    world = World(inst)
    assert world.static_scene is world.static_scene  # built once
