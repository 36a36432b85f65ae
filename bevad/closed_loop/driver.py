"""Agents and the driver loop: a policy at its model rate, the PID controller at the control rate.

An *agent* maps the env's observation tensordict to actions, one call per control tick:

* :class:`PlanningAgent` wraps a planner (any TensorDict module writing ``plan.*``, e.g. the
  BevAD policy) and :class:`~bevad.control.PIDControl`. The planner runs every
  ``model_interval`` ticks (paper: 5 Hz plan with 20 Hz control, interval 4) on the whole batch,
  so its streaming BEV memory sees one frame per model step; in between, the cached plan is
  re-read as of now (the speed profile and trajectory advanced in time by the ticks since the
  plan was made, the path and trajectory moved into the current ego frame by the ego motion) and
  the controller runs every tick. A slot that
  started since the last model call is passed to the planner with ``is_init`` True, and brakes
  until its first plan.
* :class:`ExpertAgent`: the world's privileged expert (the env runs in autopilot).
* :class:`LaneFollowerAgent`: follows ``obs.route`` at a cruise speed slowed for curvature,
  blind to other actors and signals (a lower bound that exercises the controller).
* ``expert-plan`` (:func:`expert_plan_agent`): the closed-loop sanity path. The expert plans as
  usual but does not drive; its plan, in the shape a learned planner outputs (a path and a
  distance profile), goes through the disentangled representation's ``decode``, the same
  :class:`PlanningAgent` (5 Hz re-planning, plan re-read between calls) and PID controller as a
  learned policy. Its driving score should match the privileged expert's; where it does not, the
  controller or the driver loses what the planner got right.

:func:`drive` runs agents over a list of routes with a batched :class:`ClosedLoopEnv` and returns
one record per route; :func:`drive_parallel` splits the routes over worker processes.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from bevad.closed_loop.env import (
    EXPERT_ACTION,
    EXPERT_DISTANCE,
    EXPERT_PATH,
    INFO_ACTIVE,
    ClosedLoopEnv,
    EnvConfig,
)
from bevad.closed_loop.metrics import RouteRecord
from bevad.control import ControllerConfig, PIDControl, trajectory_to_path
from bevad.geometry import invert_se3, transform_points
from tensordict_specs import keys as K

__all__ = [
    "AGENTS",
    "AgentSpec",
    "ExpertAgent",
    "LaneFollowerAgent",
    "PlanningAgent",
    "drive",
    "drive_parallel",
    "expert_plan_agent",
    "load_policy_agent",
    "make_agent",
]

log = logging.getLogger(__name__)


def _set_actions(td: TensorDictBase, actions: torch.Tensor) -> TensorDictBase:
    td.set(K.ACTION_STEER, actions[..., 0:1].clone())
    td.set(K.ACTION_THROTTLE, actions[..., 1:2].clone())
    td.set(K.ACTION_BRAKE, actions[..., 2:3].clone())
    return td


class ExpertAgent:
    """The world's privileged expert; use with ``EnvConfig(autopilot=True)``."""

    autopilot = True
    model_interval = 1
    needs_images = False

    def reset(self) -> None:
        pass

    def __call__(self, td: TensorDictBase, tick: int) -> TensorDictBase:
        return _set_actions(td, td.get(EXPERT_ACTION))


class LaneFollowerAgent:
    """Drive along ``obs.route`` at ``cruise_speed``, slowing to keep ``lat_accel`` in curves.

    Args:
        cruise_speed: m/s on straight road.
        lat_accel: m/s^2 of lateral acceleration allowed in curves.
        controller: controller gains.
    """

    autopilot = False
    model_interval = 1
    needs_images = False

    def __init__(
        self,
        cruise_speed: float = 8.0,
        lat_accel: float = 2.0,
        controller: ControllerConfig | None = None,
    ):
        self.cruise_speed, self.lat_accel = float(cruise_speed), float(lat_accel)
        self.control = PIDControl(controller, representation="path")

    def reset(self) -> None:
        self.control.reset()

    def plan(self, route: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Path ``[30, 2]`` at 1 m and a constant speed profile ``[15]`` from a route ``[N, 2]``."""
        path, _ = trajectory_to_path(route, num_points=30, spacing=1.0)
        heading = np.unwrap(np.arctan2(np.diff(path[:, 1]), np.diff(path[:, 0])))
        # curvature (1/m) over 5 m windows: smooth enough to ignore the interpolant's ripple
        w = min(5, len(heading) - 1)
        curvature = float(np.max(np.abs(heading[w:] - heading[:-w])) / w) if w > 0 else 0.0
        speed = min(self.cruise_speed, math.sqrt(self.lat_accel / max(curvature, 1e-6)))
        return path, np.full(15, speed)

    def __call__(self, td: TensorDictBase, tick: int) -> TensorDictBase:
        routes = td.get(K.OBS_ROUTE).detach().cpu().double().numpy()
        plans = [self.plan(r) for r in routes]
        td.set(K.PLAN_PATH, torch.as_tensor(np.stack([p for p, _ in plans]), dtype=torch.float32))
        td.set(K.PLAN_SPEED, torch.as_tensor(np.stack([s for _, s in plans]), dtype=torch.float32))
        return self.control(td)


class PlanningAgent:
    """A planner at its model rate with the PID controller at the control rate.

    Args:
        planner: a TensorDict module reading observation keys and writing ``plan.path`` /
            ``plan.speed`` / ``plan.trajectory`` (the BevAD policy), batched over ``[B]``.
        representation: ``"path"`` (path + speed) or ``"trajectory"`` for the controller.
        model_interval: control ticks per planner call (paper: 4, i.e. 5 Hz at 20 Hz control).
        controller: controller gains.
        control_dt: seconds per control tick.
        needs_images: whether the planner reads the cameras (False: the env need not render).
    """

    autopilot = False

    def __init__(
        self,
        planner: Callable[[TensorDictBase], TensorDictBase],
        representation: str = "path",
        model_interval: int = 4,
        controller: ControllerConfig | None = None,
        control_dt: float = 0.05,
        needs_images: bool = True,
    ):
        if model_interval < 1:
            raise ValueError(f"model_interval must be >= 1, got {model_interval}")
        self.needs_images = bool(needs_images)
        self.planner = planner
        self.model_interval = int(model_interval)
        self.control_dt = float(control_dt)
        self._plan_tick = 0
        self.control = PIDControl(controller, representation=representation)
        self.reset()

    def reset(self) -> None:
        self.control.reset()
        self._plan: dict[Any, torch.Tensor] | None = None
        self._plan_pose: torch.Tensor | None = None
        self._has_plan: torch.Tensor | None = None
        self._pending_init: torch.Tensor | None = None

    @torch.no_grad()
    def _replan(self, td: TensorDictBase, tick: int = 0) -> None:
        obs = td.clone(False)
        obs.set(K.IS_INIT, self._pending_init.clone().reshape(-1, 1))
        out = self.planner(obs)
        self._plan = {
            k: out.get(k).detach().float()
            for k in (K.PLAN_PATH, K.PLAN_SPEED, K.PLAN_TRAJECTORY)
            if k in out.keys(True)
        }
        self._plan_pose = td.get(K.OBS_EGO2WORLD).detach().double().clone()
        self._plan_tick = tick
        self._has_plan = torch.ones(td.batch_size[0], dtype=torch.bool)
        self._pending_init.zero_()

    @staticmethod
    def _advance(values: torch.Tensor, elapsed: float, dt: float) -> torch.Tensor:
        """Samples at ``dt, 2 dt, ...`` re-read ``elapsed`` s later (linear, the last one held)."""
        n = values.shape[1]
        pos = torch.clamp(torch.arange(n, dtype=torch.float64) + elapsed / dt, max=n - 1)
        lo = pos.floor().long()
        hi = torch.clamp(lo + 1, max=n - 1)
        w = (pos - lo).to(values.dtype).reshape(1, n, *([1] * (values.dim() - 2)))
        return values[:, lo] * (1 - w) + values[:, hi] * w

    def _current_plan(self, td: TensorDictBase, tick: int | None = None) -> dict[Any, torch.Tensor]:
        """The cached plan as seen now: the speed profile and trajectory advanced by the time
        since the plan was made, the path and trajectory moved into the current ego frame."""
        now = td.get(K.OBS_EGO2WORLD).detach().double()
        rel = invert_se3(now) @ self._plan_pose  # plan-time ego frame -> current ego frame
        elapsed = 0.0 if tick is None else (tick - self._plan_tick) * self.control_dt
        dt = self.control.trajectory_dt
        out = {}
        for key, value in self._plan.items():
            if key == K.PLAN_SPEED:
                out[key] = self._advance(value, elapsed, dt) if elapsed else value
                continue
            if key == K.PLAN_TRAJECTORY and elapsed:
                value = self._advance(value, elapsed, dt)
            xy = value[..., :2].double()
            pts = torch.cat([xy, torch.zeros_like(xy[..., :1])], -1)
            moved = transform_points(rel, pts)[..., :2]  # rel [B, 4, 4], pts [B, N, 3]
            if key == K.PLAN_TRAJECTORY:
                dyaw = torch.atan2(rel[:, 1, 0], rel[:, 0, 0])[:, None, None]
                moved = torch.cat([moved, value[..., 2:3].double() + dyaw], -1)
            out[key] = moved.float()
        return out

    def __call__(self, td: TensorDictBase, tick: int) -> TensorDictBase:
        b = td.batch_size[0]
        is_init = td.get(K.IS_INIT).reshape(b).bool()
        if self._pending_init is None or self._pending_init.numel() != b:
            self._pending_init = torch.ones(b, dtype=torch.bool)
            self._has_plan = torch.zeros(b, dtype=torch.bool)
        self._pending_init |= is_init
        self._has_plan &= ~is_init
        if tick % self.model_interval == 0 or self._plan is None:
            self._replan(td, tick)
        plan = self._current_plan(td, tick)
        ctrl_in = td.clone(False)
        for key, value in plan.items():
            ctrl_in.set(key, value)
        ctrl_in.set(K.IS_INIT, is_init.reshape(b, 1))
        actions = self.control(ctrl_in)
        steer, throttle, brake = (
            actions.get(k) for k in (K.ACTION_STEER, K.ACTION_THROTTLE, K.ACTION_BRAKE)
        )
        waiting = ~self._has_plan.reshape(b, 1)  # no plan yet for this route: hold still
        throttle = torch.where(waiting, torch.zeros_like(throttle), throttle)
        brake = torch.where(waiting, torch.ones_like(brake), brake)
        steer = torch.where(waiting, torch.zeros_like(steer), steer)
        return _set_actions(td, torch.cat([steer, throttle, brake], -1))


@dataclass
class AgentSpec:
    """A picklable description of an agent, so worker processes can build their own.

    Args:
        kind: ``"expert"``, ``"expert-plan"``, ``"lane_follower"`` or ``"policy"``.
        checkpoint: directory of a saved policy (``BevADPolicy.save_pretrained``) for ``policy``.
        model_interval: control ticks per planner call.
        cruise_speed: lane follower cruise speed, m/s.
        device: torch device of the policy.
        controller: the PID controller's gains and rules for ``policy`` and ``expert-plan``
            (None: BevAD's, :class:`~bevad.control.ControllerConfig`).
    """

    kind: str = "expert"
    checkpoint: str | None = None
    model_interval: int = 4
    cruise_speed: float = 8.0
    device: str = "cpu"
    controller: ControllerConfig | None = None


AGENTS = ("expert", "expert-plan", "lane_follower", "policy")


class ExpertPlanPlanner:
    """A planner that outputs the expert's plan (``("expert", "path")`` / ``"distance"``) as a
    learned path + speed planner would: encoded to the disentangled representation's normalised
    groups and decoded by its :meth:`~bevad.modules.representations.PlanRepresentation.decode`,
    so ``plan.speed`` comes from the same distance-to-speed step as a policy's."""

    def __init__(self) -> None:
        from bevad.modules.representations import DisentangledRepresentation

        self.representation = DisentangledRepresentation()

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        missing = [k for k in (EXPERT_PATH, EXPERT_DISTANCE) if k not in td.keys(True)]
        if missing:
            raise KeyError(
                f"expert-plan planner: missing {missing}; drive it with EnvConfig(expert_plan=True)"
            )
        groups = self.representation.encode(
            {K.TARGET_PATH: td.get(EXPERT_PATH), K.TARGET_DISTANCE: td.get(EXPERT_DISTANCE)}
        )
        for key, value in self.representation.decode(groups).items():
            td.set(key, value)
        return td


def expert_plan_agent(
    model_interval: int = 4, controller: ControllerConfig | None = None
) -> PlanningAgent:
    """The closed-loop sanity agent: the expert's plan through decode, the driver and the PID."""
    return PlanningAgent(
        ExpertPlanPlanner(),
        representation="path",
        model_interval=model_interval,
        controller=controller,
        needs_images=False,
    )


def load_policy_agent(
    checkpoint: str,
    model_interval: int = 4,
    device: str = "cpu",
    controller: ControllerConfig | None = None,
) -> tuple[PlanningAgent, dict[str, int]]:
    """Load a saved BevAD policy as a :class:`PlanningAgent`; also returns the image size it wants.

    Raises:
        bevad.config.ConfigError: if ``checkpoint`` is not a saved policy directory.
    """
    from bevad.policy import BevADPolicy  # heavy: imported only when a policy is driven

    policy = BevADPolicy.from_pretrained(checkpoint).to(device)
    cfg = policy.config
    representation = "path" if cfg.planner.representation == "disentangled" else "trajectory"
    size = {}
    if cfg.perception is not None:
        size = {
            "image_height": cfg.perception.image_height,
            "image_width": cfg.perception.image_width,
        }

    def planner(td: TensorDictBase) -> TensorDictBase:
        return policy(td.to(device)).to("cpu")

    return PlanningAgent(
        planner, representation=representation, model_interval=model_interval,
        controller=controller,
    ), size  # fmt: skip


def make_agent(spec: AgentSpec) -> tuple[Any, dict[str, Any]]:
    """Build the agent of ``spec``; returns it and the env settings it needs."""
    if spec.kind == "expert":
        return ExpertAgent(), {"autopilot": True}
    if spec.kind == "expert-plan":
        agent = expert_plan_agent(spec.model_interval, spec.controller)
        return agent, {"autopilot": False, "expert_plan": True}
    if spec.kind == "lane_follower":
        return LaneFollowerAgent(cruise_speed=spec.cruise_speed), {"autopilot": False}
    if spec.kind == "policy":
        if not spec.checkpoint:
            raise ValueError("agent kind 'policy' needs a checkpoint directory (--policy DIR)")
        agent, size = load_policy_agent(
            spec.checkpoint, spec.model_interval, spec.device, controller=spec.controller
        )
        return agent, {"autopilot": False, **size}
    raise ValueError(f"unknown agent kind {spec.kind!r}; choose one of {list(AGENTS)}")


def drive(
    instances: Sequence[Any],
    agent: Any,
    config: EnvConfig | None = None,
    *,
    num_envs: int = 4,
    seed: int = 0,
    index_offset: int = 0,
    progress: bool = True,
    failures: list[dict[str, Any]] | None = None,
) -> list[RouteRecord]:
    """Drive every route once with ``agent``; returns the records in route order.

    A route whose simulation or agent raises ends as ``Simulation crashed`` / ``Agent crashed``
    (scored 0, the other routes drive on); given a list ``failures``, each such route's scenario,
    map, seed, error and traceback are appended to it.

    Args:
        instances: the routes.
        agent: an agent (``agent(td, tick) -> td`` with actions; ``model_interval``, ``autopilot``).
        config: env settings (``autopilot`` is taken from the agent; ``render_interval`` from
            its model interval).
        num_envs: routes run side by side in one batched env.
        seed: world seed offset.
        index_offset: added to route indices in the records (for workers of a larger run).
        progress: show a tqdm bar over routes.
        failures: if given, routes that raised are appended to it (dicts: index, route_id,
            scenario, map_id, seed, tick, error, traceback).
    """
    cfg = replace(config or EnvConfig(), autopilot=bool(getattr(agent, "autopilot", False)))
    if not getattr(agent, "needs_images", True):  # privileged agents: render only for logs
        cfg = replace(cfg, render=cfg.render and cfg.record_dir is not None)
    else:
        cfg = replace(cfg, render_interval=getattr(agent, "model_interval", 1))
    env = ClosedLoopEnv(
        instances,
        num_envs=min(num_envs, len(instances)),
        config=cfg,
        cycle=False,
        seed=seed,
        index_offset=index_offset,
    )
    agent.reset()
    bar = tqdm(total=len(instances), desc="routes", unit="route", disable=not progress)
    td = env.reset()
    tick, finished = 0, 0
    while True:
        try:
            td = agent(td, tick)
        except Exception as err:  # an agent that fails ends its routes as "Agent crashed"
            log.exception("agent failed at tick %d", tick)
            env.crash_active(f"Agent crashed ({type(err).__name__}: {err})", err)
            td = td.clone()
            _set_actions(td, torch.zeros(env.batch_size[0], 3))
        td = env.step(td)
        tick += 1
        nxt = td.get("next")
        done = nxt.get("done").reshape(-1)
        if len(env.records) != finished:
            bar.update(len(env.records) - finished)
            finished = len(env.records)
        if env.exhausted:
            break
        if done.any():
            td = env.reset(nxt.clone(False).set("_reset", done.reshape(-1, 1)))
        else:
            td = nxt.clone(False)
        if not td.get(INFO_ACTIVE).any() and env.exhausted:
            break
    bar.close()
    if failures is not None:
        failures.extend(env.failures[i] for i in sorted(env.failures))
    return [env.records[i] for i in sorted(env.records)]


def _worker(args: tuple) -> tuple[list[RouteRecord], list[dict[str, Any]]]:
    instances, spec, config, num_envs, seed, offset = args
    torch.set_num_threads(1)
    agent, env_kwargs = make_agent(spec)
    cfg = replace(config, **{k: v for k, v in env_kwargs.items() if k != "autopilot"})
    failures: list[dict[str, Any]] = []
    records = drive(
        instances,
        agent,
        cfg,
        num_envs=num_envs,
        seed=seed,
        index_offset=offset,
        progress=False,
        failures=failures,
    )
    return records, failures


def drive_parallel(
    instances: Sequence[Any],
    spec: AgentSpec,
    config: EnvConfig | None = None,
    *,
    workers: int = 1,
    num_envs: int = 4,
    seed: int = 0,
    progress: bool = True,
    index_offset: int = 0,
    failures: list[dict[str, Any]] | None = None,
) -> list[RouteRecord]:
    """:func:`drive` over ``workers`` processes (routes split in contiguous chunks).

    Args:
        instances: the routes.
        spec: the agent (each worker builds its own).
        config: env settings.
        workers: processes (1: in this process).
        num_envs: routes run side by side in one batched env per worker.
        seed: world seed offset.
        progress: show a tqdm bar over routes.
        index_offset: added to route indices (``instances`` is a stretch of a larger route list).
        failures: if given, routes that raised are appended to it (see :func:`drive`).

    Returns:
        One record per route, in route order (indices: positions in ``instances`` plus
        ``index_offset``).
    """
    config = config or EnvConfig()
    instances = list(instances)
    if workers <= 1 or len(instances) <= 1:
        agent, env_kwargs = make_agent(spec)
        cfg = replace(config, **{k: v for k, v in env_kwargs.items() if k != "autopilot"})
        return drive(
            instances,
            agent,
            cfg,
            num_envs=num_envs,
            seed=seed,
            index_offset=index_offset,
            progress=progress,
            failures=failures,
        )
    chunks = np.array_split(np.arange(len(instances)), min(workers, len(instances)))
    jobs = [
        ([instances[i] for i in c], spec, config, num_envs, seed, index_offset + int(c[0]))
        for c in chunks
        if len(c)
    ]
    records: list[RouteRecord] = []
    import multiprocessing as mp

    with ProcessPoolExecutor(max_workers=len(jobs), mp_context=mp.get_context("spawn")) as pool:
        bar = tqdm(total=len(instances), desc="routes", unit="route", disable=not progress)
        for recs, fails in pool.map(_worker, jobs):
            records += recs
            if failures is not None:
                failures.extend(fails)
            bar.update(len(recs))
        bar.close()
    return sorted(records, key=lambda r: r.index)
