import numpy as np
import pytest
import torch
from tensordict import TensorDict

from bevad.closed_loop.driver import AgentSpec, LaneFollowerAgent, PlanningAgent, make_agent
from bevad.geometry import se2_to_se3
from tensordict_specs import keys as K


class CountingPlanner:
    """Plans 30 m straight ahead at 5 m/s and remembers what it was called with."""

    def __init__(self):
        self.calls = []

    def __call__(self, td):
        self.calls.append(td[K.IS_INIT].reshape(-1).tolist())
        b = td.batch_size[0]
        path = torch.stack([torch.arange(1.0, 31.0), torch.zeros(30)], -1).expand(b, 30, 2)
        td.set(K.PLAN_PATH, path.clone())
        td.set(K.PLAN_SPEED, torch.full((b, 15), 5.0))
        traj = torch.stack([torch.arange(1.0, 16.0), torch.zeros(15), torch.zeros(15)], -1).expand(
            b, 15, 3
        )
        td.set(K.PLAN_TRAJECTORY, traj.clone())
        return td


def _obs(x, is_init, speed=4.0):
    b = len(x)
    poses = np.stack([np.asarray(x, float), np.zeros(b), np.zeros(b)], 1)
    return TensorDict(
        {
            K.OBS_EGO2WORLD: torch.as_tensor(se2_to_se3(poses), dtype=torch.float32),
            K.OBS_EGO_SPEED: torch.full((b, 1), speed),
            K.IS_INIT: torch.as_tensor(is_init).reshape(b, 1),
        },
        batch_size=[b],
    )


def test_planner_runs_at_model_rate_and_latches_is_init():
    planner = CountingPlanner()
    agent = PlanningAgent(planner, model_interval=4)
    for tick in range(9):
        init = [tick == 0, tick in (0, 2)]
        out = agent(_obs([0.5 * tick, 0.5 * tick], init), tick)
        if tick in (2, 3):  # slot 1 restarted at tick 2: it holds still until its first plan
            assert out[K.ACTION_BRAKE][1, 0] == 1.0 and out[K.ACTION_THROTTLE][1, 0] == 0.0
            assert out[K.ACTION_BRAKE][0, 0] == 0.0
    assert planner.calls == [[True, True], [False, True], [False, False]]  # ticks 0, 4, 8


def test_cached_plan_moves_with_the_ego():
    planner = CountingPlanner()
    agent = PlanningAgent(planner, model_interval=4)
    agent(_obs([0.0], [True]), 0)
    td = _obs([1.0], [False])
    plan = agent._current_plan(td)
    np.testing.assert_allclose(plan[K.PLAN_PATH][0, :3, 0].numpy(), [0.0, 1.0, 2.0], atol=1e-5)
    np.testing.assert_allclose(plan[K.PLAN_TRAJECTORY][0, 0].numpy(), [0.0, 0.0, 0.0], atol=1e-5)
    torch.testing.assert_close(plan[K.PLAN_SPEED], torch.full((1, 15), 5.0))


def test_cached_plan_is_advanced_in_time():
    agent = PlanningAgent(CountingPlanner(), model_interval=4)
    agent(_obs([0.0], [True]), 0)
    agent._plan[K.PLAN_SPEED] = torch.arange(1.0, 16.0)[None]  # 1 m/s at 0.2 s ... 15 m/s at 3 s
    td = _obs([0.0], [False])
    speed = agent._current_plan(td, tick=2)[K.PLAN_SPEED][0]  # 0.1 s later: half a step on
    np.testing.assert_allclose(speed[:3].numpy(), [1.5, 2.5, 3.5], atol=1e-6)
    assert speed[-1] == 15.0  # the end is held
    traj = agent._current_plan(td, tick=4)[K.PLAN_TRAJECTORY][0]  # one step on: 2 m, 3 m, ...
    np.testing.assert_allclose(traj[:2, 0].numpy(), [2.0, 3.0], atol=1e-5)


def test_trajectory_representation_agent():
    agent = PlanningAgent(CountingPlanner(), representation="trajectory", model_interval=2)
    out = agent(_obs([0.0], [True], speed=2.0), 0)
    assert out[K.ACTION_THROTTLE][0, 0] > 0 and out[K.ACTION_STEER][0, 0] == pytest.approx(
        0.0, abs=1e-6
    )


def test_lane_follower_slows_for_curves():
    agent = LaneFollowerAgent(cruise_speed=10.0, lat_accel=2.0)
    straight = np.stack([np.arange(2.0, 62.0, 2.0), np.zeros(30)], 1)
    ang = np.arange(1, 31) * 2.0 / 15.0  # 15 m radius
    curve = np.stack([15 * np.sin(ang), 15 * (1 - np.cos(ang))], 1)
    assert agent.plan(straight)[1][0] == 10.0
    assert agent.plan(curve)[1][0] == pytest.approx(np.sqrt(2.0 * 15.0), rel=0.05)


def test_make_agent_errors():
    with pytest.raises(ValueError, match="unknown agent kind 'pilot'"):
        make_agent(AgentSpec(kind="pilot"))
    with pytest.raises(ValueError, match="needs a checkpoint directory"):
        make_agent(AgentSpec(kind="policy"))
    with pytest.raises(ValueError, match="model_interval must be >= 1"):
        PlanningAgent(CountingPlanner(), model_interval=0)


def test_agent_crash_is_recorded_as_failed():
    pytest.importorskip("bevad.world.sim")
    from bevad.closed_loop.driver import drive
    from bevad.closed_loop.env import EnvConfig
    from bevad.world.routes import heldout_split

    def broken(td):
        raise RuntimeError("CUDA out of memory")

    routes = heldout_split(2, seed=10_000)
    cfg = EnvConfig(image_height=16, image_width=32)
    recs = drive(routes, PlanningAgent(broken), cfg, num_envs=2, progress=False)
    assert [r.status for r in recs] == [
        "Failed - Agent crashed (RuntimeError: CUDA out of memory)"
    ] * 2
    assert [r.route_id for r in recs] == ["RouteScenario_0_rep0", "RouteScenario_1_rep0"]


@pytest.mark.slow
def test_saved_policy_drives_through_the_loader(tmp_path):
    pytest.importorskip("bevad.world.sim")
    from bevad.closed_loop.driver import drive, load_policy_agent
    from bevad.closed_loop.env import EnvConfig
    from bevad.policy import make_policy
    from bevad.world.routes import heldout_split

    overrides = ["perception.image_height=32", "perception.image_width=64"]
    make_policy("tiny", overrides).save_pretrained(tmp_path)
    agent, size = load_policy_agent(str(tmp_path), model_interval=4)
    assert size == {"image_height": 32, "image_width": 64}
    calls = []
    planner = agent.planner
    agent.planner = lambda td: calls.append(td.batch_size) or planner(td)
    cfg = EnvConfig(**size)
    cfg.criteria.max_ticks = 9
    recs = drive(heldout_split(2, seed=10_000), agent, cfg, num_envs=2, progress=False)
    assert [r.status for r in recs] == ["Failed - TickRuntime"] * 2
    assert len(calls) == 3  # ticks 0, 4, 8 at 20 Hz: the 5 Hz model rate


def _broken_routes(n=3, broken=1):
    """Held-out routes where route ``broken`` ends in a lane that does not follow (its world
    raises when it is built: a picklable crash for worker processes too)."""
    import dataclasses

    from bevad.world.routes import heldout_split

    routes = heldout_split(n, seed=10_000)
    bad = routes[broken]
    routes[broken] = dataclasses.replace(bad, route_lanes=[bad.route_lanes[0], 987_654])
    return routes


@pytest.mark.parametrize("workers", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_a_route_that_raises_is_a_failure_and_the_others_drive_on(workers):
    pytest.importorskip("bevad.world.sim")
    from bevad.closed_loop.criteria import CriteriaConfig
    from bevad.closed_loop.driver import drive_parallel
    from bevad.closed_loop.env import EnvConfig

    routes = _broken_routes()
    cfg = EnvConfig(render=False, criteria=CriteriaConfig(max_ticks=30))
    failures = []
    recs = drive_parallel(
        routes,
        AgentSpec("lane_follower"),
        cfg,
        workers=workers,
        num_envs=2,
        progress=False,
        index_offset=10,
        failures=failures,
    )
    assert [r.index for r in recs] == [10, 11, 12]
    assert recs[1].status.startswith("Failed - Simulation crashed (MapError: route lanes")
    assert recs[0].route_completion > 0 and recs[2].route_completion > 0  # they drove
    [f] = failures
    assert (f["index"], f["route_id"], f["scenario"], f["map_id"]) == (
        11,
        "RouteScenario_11_rep0",
        routes[1].scenario,
        routes[1].map_id,
    )
    assert f["seed"] == int(routes[1].seed) and "987654 are neither successors" in f["error"]
    assert "RoutePath" in f["traceback"]


def test_a_route_that_raises_mid_drive_leaves_no_log(tmp_path, monkeypatch):
    pytest.importorskip("bevad.world.sim")
    from bevad.closed_loop.criteria import CriteriaConfig
    from bevad.closed_loop.driver import ExpertAgent, drive
    from bevad.closed_loop.env import EnvConfig
    from bevad.world.routes import heldout_split
    from bevad.world.sim import World

    routes = heldout_split(2, seed=10_000)
    step = World.step

    def flaky(self, control=None):
        if self.instance.seed == routes[0].seed and self._frame_index >= 5:
            raise FloatingPointError("deliberate crash at frame 5")
        return step(self, control)

    monkeypatch.setattr(World, "step", flaky)
    cfg = EnvConfig(
        image_height=16,
        image_width=32,
        criteria=CriteriaConfig(max_ticks=12),
        record_dir=str(tmp_path),
    )
    failures = []
    recs = drive(routes, ExpertAgent(), cfg, num_envs=2, progress=False, failures=failures)
    assert [f["index"] for f in failures] == [0] and failures[0]["tick"] == 5
    assert "deliberate crash" in failures[0]["error"] and "flaky" in failures[0]["traceback"]
    assert recs[0].status.startswith("Failed - Simulation crashed") and recs[1].index == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["route_00001.mcap"]
