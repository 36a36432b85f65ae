import numpy as np
import pytest
import torch

pytest.importorskip("bevad.world.sim")

from torchrl.envs.utils import check_env_specs

from bevad.closed_loop.env import INFO_ACTIVE, ClosedLoopEnv, EnvConfig
from bevad.closed_loop.metrics import infraction_penalty
from bevad.world.routes import heldout_split
from tensordict_specs import keys as K


@pytest.fixture(scope="module")
def routes():
    return heldout_split(3, seed=10_000)


def _env(routes, **kw):
    cfg = EnvConfig(image_height=16, image_width=32, **kw.pop("config", {}))
    return ClosedLoopEnv(routes, config=cfg, **kw)


def test_env_passes_check_env_specs_and_observes_the_contract(routes):
    env = _env(routes[:2], num_envs=2)
    check_env_specs(env)
    td = env.reset()
    assert td[K.OBS_IMAGES].shape == (2, 6, 3, 16, 32) and td[K.OBS_IMAGES].dtype == torch.uint8
    assert td[K.OBS_IMAGES].float().std() > 0  # the cameras were rendered
    assert td[K.IS_INIT].all() and td[INFO_ACTIVE].all()
    assert td[K.OBS_COMMAND].sum(-1).eq(1).all()
    # ego2world is the rear-axle pose; the route ahead starts just in front of the ego
    route = td[K.OBS_ROUTE]
    assert (
        route.shape == (2, 30, 2)
        and (route[:, 0, 0] > 0).all()
        and (route[:, 0, 1].abs() < 1.0).all()
    )
    td = env.rand_step(td)
    assert not td["next", K.IS_INIT].any()
    assert td["next", "reward"].shape == (2, 1)


def test_queue_exhaustion_freezes_slots_as_inactive(routes):
    env = _env(routes[:1], num_envs=1, cycle=False, config={"render": False})
    td = env.reset()
    slot = env.slots[0]
    slot.monitor.crash("Simulation crashed")  # end the route at once
    env._finish(slot)
    td = env.reset(td.clone().set("_reset", torch.ones(1, 1, dtype=torch.bool)))
    assert not td[INFO_ACTIVE].any() and not td["done"].any()
    assert env.exhausted and list(env.records) == [0]


def test_crashed_episode_is_recorded_as_failed_not_lost(routes, monkeypatch):
    env = _env(routes[:2], num_envs=2, cycle=False, config={"render": False, "autopilot": True})
    td = env.reset()
    world = env.slots[1].world

    def boom(control=None):
        raise RuntimeError("physics exploded")

    monkeypatch.setattr(world, "step", boom)
    td = env.step(env.action_spec.zero().update(td))
    assert td["next", "done"][:, 0].tolist() == [False, True]
    rec = env.records[1]
    assert rec.status.startswith("Failed - Simulation crashed (RuntimeError: physics exploded)")
    assert not rec.success and rec.route_id == "RouteScenario_1_rep0"


@pytest.mark.slow
def test_autopilot_expert_finishes_a_route(routes):
    from bevad.closed_loop.driver import ExpertAgent, drive

    recs = drive(routes[:1], ExpertAgent(), EnvConfig(render=False), num_envs=1, progress=False)
    (rec,) = recs
    assert rec.route_completion == 100.0, rec
    assert rec.duration_game > 0 and rec.route_length > 10


def test_record_mcap_logs(routes, tmp_path):
    from bevad.closed_loop.driver import ExpertAgent, drive
    from bevad.logs.reader import LogReader

    cfg = EnvConfig(image_height=16, image_width=32, record_dir=str(tmp_path))
    cfg.criteria.max_ticks = 20  # a short clip is enough to check the log
    recs = drive(routes[:1], ExpertAgent(), cfg, num_envs=1, progress=False)
    assert recs[0].status == "Failed - TickRuntime"
    (path,) = tmp_path.glob("route_*.mcap")
    reader = LogReader(path)
    # 20 ticks at 20 Hz, logged every 2nd tick (10 Hz), plus the first frame
    assert reader.num_frames == 11
    frames = list(reader.frames())
    assert frames[0].images.shape == (6, 16, 32, 3)
    assert np.isfinite(recs[0].route_completion)


def test_world_events_reach_the_record_with_their_class(routes):
    env = _env(routes[:1], num_envs=1, cycle=False, config={"render": False, "autopilot": True})
    td = env.reset()
    world = env.slots[0].world
    vehicle = next((o for o in world.objects if o.category == "vehicle"), None)
    # what the world reports when the ego hits something / enters a red connector / fails to yield
    world.collisions.append({"track_id": 10_001, "kind": "pedestrian", "t": 0.0, "ego_speed": 3.0})
    if vehicle is not None:
        world.collisions.append(
            {"track_id": vehicle.track_id, "kind": vehicle.kind, "t": 0.0, "ego_speed": 3.0}
        )
    world.red_lights.append(77)
    world.infractions.append("failed_to_yield")
    env.step(env.action_spec.zero().update(td))
    env.slots[0].monitor.crash("Simulation crashed")
    env._finish(env.slots[0])
    rec = env.records[0]
    assert len(rec.infractions["collisions_pedestrian"]) == 1
    assert (
        len(rec.infractions["red_light"]) == 1 and "red light 77" in rec.infractions["red_light"][0]
    )
    assert len(rec.infractions["yield_emergency_vehicle_infractions"]) == 1
    # the two contacts came in the same tick at the same place: LB counts the first only
    assert len(rec.infractions["collisions_vehicle"]) == 0
    assert rec.penalty == pytest.approx(0.5 * 0.7 * 0.7)


def test_outside_lanes_flag_on_the_map(routes):
    env = _env(routes[:1], num_envs=1, config={"render": False})
    env.reset()
    slot = env.slots[0]
    world = slot.world
    assert not env._outside_lanes(world, slot.route_lane_set)  # on its route at the start
    pose = world.ego.pose.copy()
    world.ego.pose = pose + np.array([0.0, 0.0, np.pi])  # turned round in its own lane
    assert env._outside_lanes(world, slot.route_lane_set)
    env.cfg.wrong_lane_angle = None
    assert not env._outside_lanes(world, slot.route_lane_set)
    x0, y0, x1, y1 = world.map.bounds
    world.ego.pose = np.array([x1 + 50.0, y1 + 50.0, 0.0])  # far off the road network
    assert env._outside_lanes(world, slot.route_lane_set)


def test_running_a_stop_sign_is_a_stop_infraction():
    from bevad.closed_loop.driver import LaneFollowerAgent, drive

    route = next(r for r in heldout_split(16, seed=10_000) if r.scenario == "StopSign")
    (rec,) = drive(
        [route], LaneFollowerAgent(), EnvConfig(render=False), num_envs=1, progress=False
    )
    # the lane follower is blind to signs: it rolls through the stop-controlled junction
    (msg,) = rec.infractions["stop_infraction"]
    assert msg.startswith("Agent ran a stop with id=")
    others = {k: v for k, v in rec.infractions.items() if k != "stop_infraction"}
    assert rec.penalty == pytest.approx(0.8 * infraction_penalty(others), abs=1e-6)
