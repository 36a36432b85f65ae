"""A TorchRL environment over the built-in world: many routes in one batched env.

:class:`ClosedLoopEnv` runs ``B`` episodes side by side (``batch_size=[B]``), one
:class:`bevad.world.sim.World` per slot, at the control rate (20 Hz: one 0.05 s simulation step
per :meth:`step`). Observations follow the data contract (``tensordict_specs``): the rendered
cameras, calibration, ego state, both navigation commands, ``obs.ego2world`` and ``is_init``, plus
``obs.route`` (the route ahead in the ego frame, for route-following baselines and target-point
policies). Actions are ``action.steer`` / ``action.throttle`` / ``action.brake``.

Each slot has a :class:`~bevad.closed_loop.criteria.RouteMonitor` that applies the leaderboard's
criteria; when a route ends (finished, deviated, blocked, timed out, tick cap, or the simulator
raised) its :class:`~bevad.closed_loop.metrics.RouteRecord` goes to :attr:`ClosedLoopEnv.records`,
keyed by the route's index, and the slot reports ``done``. A reset (all slots, or the slots in the
``"_reset"`` mask) starts each slot on the next route of the queue. When the queue is exhausted
(``cycle=False``) a slot becomes inactive: it is frozen, not done, and ``("info", "active")`` is
False, so batched drivers can finish the last routes without re-running any.

Rendering is the expensive part (six cameras); ``render_interval=k`` renders every k-th control
tick and repeats the last images in between, which costs nothing when the policy runs every k
ticks (paper: 5 Hz plan, 20 Hz control, k = 4).

Deviations from CARLA: collisions come from the world's footprint overlap (one per actor and
episode) and red lights from the world's junction-entry check; layout collisions with kerbs or
walls do not exist (there are none in the world); "outside lanes" is the ego centre outside every
driving lane, or in a lane heading more than 120 degrees against the ego outside junctions (LB's
``OutsideRouteLanesTest`` rules), so passing a blocked lane through the oncoming lane is counted as
in CARLA.
"""

from __future__ import annotations

import logging
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from bevad.closed_loop.criteria import CriteriaConfig, RouteMonitor
from bevad.closed_loop.metrics import RouteRecord
from bevad.closed_loop.world_events import (
    EventCursor,
    StopSignCheck,
    outside_route_lanes,
    world_events,
)
from bevad.geometry import se2_to_se3, world_to_local_poses
from tensordict_specs import ContractConfig, action_spec, observation_spec
from tensordict_specs import keys as K

__all__ = ["ClosedLoopEnv", "EnvConfig", "route_id_for"]

log = logging.getLogger(__name__)

INFO_ACTIVE = ("info", "active")
INFO_ROUTE = ("info", "route_index")
INFO_COMPLETION = ("info", "route_completion")
EXPERT_ACTION = ("expert", "action")  # [3] steer, throttle, brake the expert would apply
# With EnvConfig.expert_plan: the expert's plan in the shape a path + speed planner outputs.
EXPERT_PATH = ("expert", "path")  # [30, 2] its reference path 1 m apart from the ego, ego frame
EXPERT_DISTANCE = ("expert", "distance")  # [15] distance it plans to travel by t = 0.2 k s, m
EXPERT_PATH_POINTS, EXPERT_PLAN_STEPS = 30, 15


def route_id_for(index: int, repetition: int = 0) -> str:
    """Leaderboard route id ``RouteScenario_<index>_rep<k>``."""
    return f"RouteScenario_{index}_rep{repetition}"


@dataclass
class EnvConfig:
    """Closed-loop environment settings.

    Args:
        image_height: camera image height (the rig is built at this size).
        image_width: camera image width.
        render: render the cameras (False: zero images, for controller-only runs).
        render_interval: render every k-th control tick, repeat the images in between.
        route_points: points of ``obs.route`` (the route ahead, ego frame).
        route_spacing: metres between ``obs.route`` points.
        autopilot: the world's privileged expert drives and the env ignores the action (the
            expert baseline); ``("expert", "action")`` always holds the control applied.
        criteria: leaderboard thresholds (Bench2Drive defaults).
        wrong_lane_angle: degrees of heading error against a lane that count as wrong-way
            driving (an "outside route lanes" infraction, as in LB); None: only off-road counts.
        background_vehicles: override the scenarios' traffic density (None: scenario default).
        stop_speed: the ego has stopped at a stop sign below this speed, m/s (LB: 0.1).
        stop_distance: ... within this distance of the stop line, m (LB: 4).
        record_dir: write one MCAP log per route here (``route_<index>.mcap``; None: no logs).
        record_interval: control ticks between logged frames (2: 10 Hz, as ``bevad collect``).
        expert_plan: the expert plans every tick while another agent drives, and its plan is
            observed as ``("expert", "path")`` / ``("expert", "distance")`` (the closed-loop
            sanity agent ``expert-plan`` drives it through the PID controller).
    """

    image_height: int = 128
    image_width: int = 256
    render: bool = True
    render_interval: int = 1
    route_points: int = K.ROUTE_POINTS
    route_spacing: float = K.ROUTE_SPACING
    autopilot: bool = False
    criteria: CriteriaConfig = field(default_factory=CriteriaConfig)
    wrong_lane_angle: float | None = 120.0
    background_vehicles: int | None = None
    stop_speed: float = 0.1
    stop_distance: float = 4.0
    record_dir: str | None = None
    record_interval: int = 2
    expert_plan: bool = False

    def __post_init__(self) -> None:
        if self.render_interval < 1:
            raise ValueError(f"EnvConfig.render_interval must be >= 1, got {self.render_interval}")
        if self.route_points < 2:
            raise ValueError(f"EnvConfig.route_points must be >= 2, got {self.route_points}")


class _Slot:
    """One running episode: world, referee, renderer and bookkeeping."""

    def __init__(self) -> None:
        self.world = None
        self.monitor: RouteMonitor | None = None
        self.route_index = -1
        self.active = False
        self.done = False
        self.images: np.ndarray | None = None
        self.ticks = 0
        self.last_completion = 0.0
        self.frame = None
        self.writer = None
        self.route_lane_set: set[int] = set()
        self.seen = EventCursor()
        self.stop_check = StopSignCheck()
        self.expert_action = np.zeros(3, np.float32)
        self.started = 0.0


class ClosedLoopEnv(EnvBase):
    """Batched closed-loop driving in the built-in world.

    Args:
        instances: the routes (``bevad.world.scenarios.ScenarioInstance``), run in order.
        num_envs: B, slots run side by side (default: all routes at once, at most 8).
        config: environment settings.
        cycle: start again from the first route when the queue is exhausted (TorchRL-style
            endless env); False freezes exhausted slots as inactive (evaluation).
        seed: world seed offset (route ``i`` runs with seed ``seed + instance.seed``).
        index_offset: added to route indices in records and log names (workers of a larger run).
        device: torch device of the outputs.
    """

    def __init__(
        self,
        instances: Sequence[Any],
        num_envs: int | None = None,
        config: EnvConfig | None = None,
        *,
        cycle: bool = True,
        seed: int = 0,
        index_offset: int = 0,
        device: str | torch.device = "cpu",
    ):
        if not instances:
            raise ValueError("ClosedLoopEnv needs at least one route instance")
        num_envs = min(len(instances), 8) if num_envs is None else int(num_envs)
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        from bevad.world.rig import RigConfig, build_rig  # the world is optional at import time

        self.instances = list(instances)
        self.cfg = config or EnvConfig()
        self.cycle = cycle
        self.world_seed = int(seed)
        self.index_offset = int(index_offset)
        self.rig = build_rig(RigConfig(width=self.cfg.image_width, height=self.cfg.image_height))
        self.contract = ContractConfig(
            num_cameras=len(self.rig),
            image_height=self.cfg.image_height,
            image_width=self.cfg.image_width,
        )
        self._intrinsics = torch.as_tensor(
            np.stack([c.intrinsics for c in self.rig]), dtype=torch.float32
        )
        self._cam2ego = torch.as_tensor(
            np.stack([c.cam2ego for c in self.rig]), dtype=torch.float32
        )
        self._renderers: dict[str, Any] = {}
        self._cursor = 0
        self.step_count = 0  # env steps since construction: renders are aligned to it
        self._map_dicts: dict[str, dict] = {}
        self.slots = [_Slot() for _ in range(num_envs)]
        self.records: dict[int, RouteRecord] = {}
        # routes that raised (simulator or agent): scenario, map, seed, error and traceback
        self.failures: dict[int, dict[str, Any]] = {}
        self._make_specs()

    # --- specs ---------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        b = self.batch_size
        obs = observation_spec(self.contract)
        obs[K.OBS_ROUTE] = Unbounded(shape=(self.cfg.route_points, 2), dtype=torch.float32)
        obs[INFO_ACTIVE] = Binary(n=1, shape=(1,), dtype=torch.bool)
        obs[INFO_ROUTE] = Unbounded(shape=(1,), dtype=torch.int64)
        obs[INFO_COMPLETION] = Bounded(0.0, 100.0, shape=(1,), dtype=torch.float32)
        obs[EXPERT_ACTION] = Bounded(
            torch.tensor([-1.0, 0.0, 0.0]),
            torch.tensor([1.0, 1.0, 1.0]),
            shape=(3,),
            dtype=torch.float32,
        )
        if self.cfg.expert_plan:
            obs[EXPERT_PATH] = Unbounded(shape=(EXPERT_PATH_POINTS, 2), dtype=torch.float32)
            obs[EXPERT_DISTANCE] = Unbounded(shape=(EXPERT_PLAN_STEPS,), dtype=torch.float32)
        self.observation_spec = obs.expand(*b, *obs.shape).to(self.device)
        self.action_spec = action_spec().expand(*b).to(self.device)
        self.reward_spec = Unbounded(shape=(*b, 1), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Binary(n=1, shape=(*b, 1), dtype=torch.bool),
            terminated=Binary(n=1, shape=(*b, 1), dtype=torch.bool),
            truncated=Binary(n=1, shape=(*b, 1), dtype=torch.bool),
            shape=b,
        ).to(self.device)

    def _set_seed(self, seed: int | None) -> None:
        self.world_seed = 0 if seed is None else int(seed)

    # --- slots ---------------------------------------------------------------------------------
    def _renderer(self, world):
        from bevad.world.render import Renderer

        key = world.map.map_id
        if key not in self._renderers:
            self._renderers[key] = Renderer(self.rig, world.static_scene)
        return self._renderers[key]

    def _next_route(self) -> int | None:
        if self._cursor >= len(self.instances):
            if not self.cycle:
                return None
            self._cursor = 0
        index = self._cursor
        self._cursor += 1
        return index

    def _start(self, slot: _Slot) -> None:
        """Put the next route of the queue in ``slot`` (routes that crash at reset are recorded)."""
        while True:
            index = self._next_route()
            if index is None:
                slot.active, slot.done = False, False
                return
            if self._start_route(slot, index):
                return

    def _start_route(self, slot: _Slot, index: int) -> bool:
        from bevad.world.sim import World, WorldConfig

        inst = self.instances[index]
        crit = self.cfg.criteria
        world_cfg = WorldConfig(
            sim_dt=crit.dt,
            frame_dt=crit.dt,
            stop_on_collision=False,
            timeout=1e9,  # the route criteria end the episode
            background_vehicles=self.cfg.background_vehicles,
            expert_when_external=self.cfg.expert_plan,
        )
        slot.route_index, slot.active, slot.done = index, True, False
        slot.ticks = 0
        slot.last_completion = 0.0
        slot.started = time.perf_counter()
        slot.monitor = None
        try:
            slot.world = World(inst, seed=self.world_seed + int(inst.seed), config=world_cfg)
            route = slot.world.route
            slot.route_lane_set = set(slot.world.route_lanes)
            slot.seen, slot.stop_check = EventCursor(), StopSignCheck()
            limit = max(slot.world.map.lanes[lid].speed_limit for lid in slot.world.route_lanes)
            junction = next(
                (
                    int(seg.s0 // crit.waypoint_spacing)
                    for seg in route.segments
                    if slot.world.map.lanes[seg.lane_id].is_connector
                ),
                None,
            )
            # The world ends a finished route 2 m before its end: the referee's route ends there.
            keep = route.s <= route.length - 2.0
            points = np.vstack([route.points[keep], route.sample(route.length - 2.0)[None, :2]])
            slot.monitor = RouteMonitor(
                points,
                route_id_for(index + self.index_offset),
                speed_limit=limit,
                cfg=crit,
                scenario_name=inst.scenario,
                abilities=list(slot.world.scenario.abilities),
                junction_index=junction,
                index=index + self.index_offset,
                town_name=inst.map_id,
            )
            slot.frame = slot.world.reset()
            slot.expert_action = self._expert_action(slot)
            slot.images = self._render(slot) if self.cfg.render else None
            self._open_log(slot)
            return True
        except Exception as err:  # a route that cannot start is a crashed route, not a lost one
            log.exception("route %d (%s) crashed at reset", index, inst.scenario)
            if slot.monitor is None:
                gid = index + self.index_offset
                slot.monitor = RouteMonitor(
                    np.array([[0.0, 0.0], [1.0, 0.0]]),
                    route_id_for(gid),
                    cfg=crit,
                    scenario_name=inst.scenario,
                    index=gid,
                    town_name=inst.map_id,
                )
            self._crash(slot, f"Simulation crashed ({type(err).__name__}: {err})", err)
            slot.frame = None
            return False

    def _expert_action(self, slot: _Slot) -> np.ndarray:
        c = slot.frame.control
        return np.array([c["steer"], c["throttle"], c["brake"]], np.float32)

    def _render(self, slot: _Slot) -> np.ndarray:
        return self._renderer(slot.world).render_frame(slot.frame)

    def _crash(self, slot: _Slot, message: str, err: BaseException | None = None) -> None:
        slot.monitor.crash(message)
        if err is not None:  # called from an except block: keep the traceback
            inst = self.instances[slot.route_index]
            self.failures[slot.route_index] = {
                "index": slot.route_index + self.index_offset,
                "route_id": route_id_for(slot.route_index + self.index_offset),
                "scenario": inst.scenario,
                "map_id": inst.map_id,
                "seed": self.world_seed + int(inst.seed),
                "tick": slot.ticks,
                "error": f"{type(err).__name__}: {err}",
                "traceback": traceback.format_exc(),
            }
            if slot.writer is not None:  # no partial log of a crashed route
                slot.writer.abort()
                slot.writer = None
        self._finish(slot)

    def crash_active(
        self, message: str = "Agent crashed", err: BaseException | None = None
    ) -> None:
        """End every running route as crashed (e.g. the agent raised); they are recorded as failed
        (and, given the exception ``err``, as failures with its traceback)."""
        for slot in self.slots:
            if slot.active and not slot.done:
                self._crash(slot, message, err)

    def _finish(self, slot: _Slot) -> None:
        slot.done = True
        slot.monitor.duration_system = time.perf_counter() - slot.started
        record = slot.monitor.finish()
        self.records[slot.route_index] = record
        if slot.writer is not None:
            try:
                slot.writer.close(outcome=record.to_json())
            except Exception:  # a log that cannot be finished must not lose the route's record
                log.exception("route %d: could not finish its MCAP log", slot.route_index)
                slot.writer.abort()
            slot.writer = None

    # --- MCAP recording ------------------------------------------------------------------------
    def _open_log(self, slot: _Slot) -> None:
        if self.cfg.record_dir is None or not self.cfg.render:
            return
        from pathlib import Path

        from bevad.logs.writer import LogWriter

        world = slot.world
        info = world.info
        info.cameras = list(self.rig)
        key = world.map.map_id
        if key not in self._map_dicts:
            self._map_dicts[key] = world.map.to_dict()
        path = Path(self.cfg.record_dir) / f"route_{slot.route_index + self.index_offset:05d}.mcap"
        path.unlink(missing_ok=True)  # a rerun replaces its own log of the same route
        slot.writer = LogWriter(path, info, self._map_dicts[key])
        self._record(slot)

    def _record(self, slot: _Slot) -> None:
        frame = slot.frame
        world_index = frame.index
        frame.images = slot.images
        # The log counts its own 10 Hz frames, as ``bevad collect`` does: the world counts 20 Hz
        # ticks, and training snippets need consecutive frame indices (the stream sampler).
        frame.index = slot.ticks // self.cfg.record_interval
        try:
            slot.writer.write_frame(frame)
        finally:
            frame.images = None
            frame.index = world_index

    def _outside_lanes(self, world, route_lanes: set[int]) -> bool:
        return outside_route_lanes(world, route_lanes, self.cfg.wrong_lane_angle)

    def _tick(self, slot: _Slot, control: np.ndarray | None) -> None:
        world, mon = slot.world, slot.monitor
        try:
            if control is None:
                slot.frame = world.step(None)
            else:
                steer, throttle, brake = (float(v) for v in control)
                slot.frame = world.step(
                    {
                        "steer": float(np.clip(steer, -1, 1)),
                        "throttle": float(np.clip(throttle, 0, 1)),
                        "brake": float(np.clip(brake, 0, 1)),
                    }
                )
            slot.ticks += 1
            contacts, events = world_events(world, slot.seen, slot.route_index)
            events += slot.stop_check(world, self.cfg.stop_speed, self.cfg.stop_distance)
            ego = slot.frame.ego
            mon.update(
                ego.pose,
                ego.speed,
                contacts=contacts,
                outside_lanes=self._outside_lanes(world, slot.route_lane_set),
                events=events,
            )
            if world.done and world.outcome_reason == "route_completed" and not mon.done:
                # the world's finish line and the referee's last waypoint agree to within a tick
                mon.update(ego.pose, ego.speed)
            slot.expert_action = self._expert_action(slot)
            recording = slot.writer is not None and slot.ticks % self.cfg.record_interval == 0
            due = self.step_count % self.cfg.render_interval == 0 and not mon.done
            if self.cfg.render and (due or recording):  # the last logged frame is rendered too
                slot.images = self._render(slot)
            if recording and slot.images is not None:
                self._record(slot)
        except Exception as err:
            log.exception(
                "route %d (%s) crashed at tick %d",
                slot.route_index,
                self.instances[slot.route_index].scenario,
                slot.ticks,
            )
            self._crash(slot, f"Simulation crashed ({type(err).__name__}: {err})", err)
            return
        if mon.done or world.done:
            if world.done and not mon.done:
                mon.crash(f"World ended the episode ({world.outcome_reason})")
            self._finish(slot)

    # --- observations --------------------------------------------------------------------------
    def _route_ahead(self, slot: _Slot) -> np.ndarray:
        world = slot.world
        s0 = world.progress
        s = s0 + self.cfg.route_spacing * np.arange(1, self.cfg.route_points + 1)
        poses = world.route.sample(s)
        return world_to_local_poses(poses, world.ego.pose)[:, :2]

    def _expert_plan(self, slot: _Slot) -> tuple[np.ndarray, np.ndarray]:
        """The expert's current plan as path ``[30, 2]`` + distance profile ``[15]`` (ego frame).

        The path is its (offset) reference 1 ... 30 m ahead of its projection of the ego; the
        distances are its planned poses (0.2 s apart) measured along themselves, starting from the
        first pose's forward offset (the ego is not exactly on the reference).
        """
        expert, ego = slot.world.expert, slot.world.ego
        ahead = expert.ref_pose(expert.s + np.arange(1.0, EXPERT_PATH_POINTS + 1.0))
        path = world_to_local_poses(ahead, ego.pose)[:, :2]
        plan = np.asarray(slot.frame.expert_plan, np.float64)[:EXPERT_PLAN_STEPS, :2]
        if len(plan) < EXPERT_PLAN_STEPS:  # no plan (the world ended): stand still
            return path, np.zeros(EXPERT_PLAN_STEPS)
        steps = np.linalg.norm(np.diff(plan, axis=0), axis=1)
        distance = max(float(plan[0, 0]), 0.0) + np.concatenate([[0.0], np.cumsum(steps)])
        return path, distance

    def _observe(self, is_init: torch.Tensor) -> TensorDict:
        cfg, b = self.cfg, self.batch_size[0]
        n_cam, h, w = len(self.rig), cfg.image_height, cfg.image_width
        images = np.zeros((b, n_cam, 3, h, w), np.uint8)
        speed = np.zeros((b, 1), np.float32)
        vel = np.zeros((b, 2), np.float32)
        acc = np.zeros((b, 2), np.float32)
        yaw_rate = np.zeros((b, 1), np.float32)
        command = np.zeros((b, len(K.CARLA_COMMANDS)), bool)
        navsim = np.zeros((b, len(K.NAVSIM_COMMANDS)), bool)
        ego2world = np.tile(np.eye(4, dtype=np.float32), (b, 1, 1))
        route = np.zeros((b, cfg.route_points, 2), np.float32)
        active = np.zeros((b, 1), bool)
        index = np.full((b, 1), -1, np.int64)
        completion = np.zeros((b, 1), np.float32)
        expert = np.zeros((b, 3), np.float32)
        expert_path = np.zeros((b, EXPERT_PATH_POINTS, 2), np.float32)
        expert_distance = np.zeros((b, EXPERT_PLAN_STEPS), np.float32)
        command[:, K.CARLA_COMMANDS.index("lane_follow")] = True
        navsim[:, K.NAVSIM_COMMANDS.index("unknown")] = True
        for i, slot in enumerate(self.slots):
            if slot.frame is None:
                continue
            f = slot.frame
            if slot.images is not None:
                images[i] = slot.images.transpose(0, 3, 1, 2)
            speed[i, 0] = f.ego.speed
            vel[i], acc[i], yaw_rate[i, 0] = f.ego.velocity, f.ego.acceleration, f.ego.yaw_rate
            command[i] = False
            command[i, int(f.command)] = True
            navsim[i] = False
            navsim[i, int(f.navsim_command)] = True
            ego2world[i] = se2_to_se3(np.asarray(f.ego.pose, np.float64))
            route[i] = self._route_ahead(slot)
            active[i, 0] = slot.active
            index[i, 0] = slot.route_index
            completion[i, 0] = slot.monitor.route_completion if slot.monitor else 0.0
            expert[i] = slot.expert_action
            if cfg.expert_plan and slot.world is not None and slot.active:
                expert_path[i], expert_distance[i] = self._expert_plan(slot)
        t = torch.as_tensor
        extra = {EXPERT_PATH: t(expert_path), EXPERT_DISTANCE: t(expert_distance)}
        return TensorDict(
            {
                K.OBS_IMAGES: t(images),
                K.OBS_INTRINSICS: self._intrinsics.expand(b, -1, -1, -1).clone(),
                K.OBS_CAM2EGO: self._cam2ego.expand(b, -1, -1, -1).clone(),
                K.OBS_EGO_SPEED: t(speed),
                K.OBS_EGO_VELOCITY: t(vel),
                K.OBS_EGO_ACCELERATION: t(acc),
                K.OBS_EGO_YAW_RATE: t(yaw_rate),
                K.OBS_COMMAND: t(command),
                K.OBS_NAVSIM_COMMAND: t(navsim),
                K.OBS_EGO2WORLD: t(ego2world),
                K.OBS_ROUTE: t(route),
                K.IS_INIT: is_init,
                INFO_ACTIVE: t(active),
                INFO_ROUTE: t(index),
                INFO_COMPLETION: t(completion),
                EXPERT_ACTION: t(expert),
                **(extra if cfg.expert_plan else {}),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    # --- EnvBase -------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        b = self.batch_size[0]
        mask = torch.ones(b, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(b).cpu()
        for i in np.flatnonzero(mask.numpy()):
            self._start(self.slots[i])
        out = self._observe(mask.reshape(b, 1).clone())
        done = torch.tensor([[s.done] for s in self.slots], dtype=torch.bool)
        out.set("done", done.clone())
        out.set("terminated", done.clone())
        out.set("truncated", torch.zeros(b, 1, dtype=torch.bool))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        b = self.batch_size[0]
        steer = tensordict.get(K.ACTION_STEER).reshape(b).detach().cpu().numpy()
        throttle = tensordict.get(K.ACTION_THROTTLE).reshape(b).detach().cpu().numpy()
        brake = tensordict.get(K.ACTION_BRAKE).reshape(b).detach().cpu().numpy()
        reward = np.zeros((b, 1), np.float32)
        truncated = np.zeros((b, 1), bool)
        self.step_count += 1
        for i, slot in enumerate(self.slots):
            if not slot.active or slot.done:
                continue
            control = None if self.cfg.autopilot else np.array([steer[i], throttle[i], brake[i]])
            self._tick(slot, control)
            rc = slot.monitor.route_completion
            reward[i, 0] = (rc - slot.last_completion) / 100.0
            slot.last_completion = rc
            if slot.done and slot.monitor.failure in ("Agent timed out", "TickRuntime"):
                truncated[i, 0] = True
        out = self._observe(torch.zeros(b, 1, dtype=torch.bool))
        done = torch.tensor([[s.done] for s in self.slots], dtype=torch.bool)
        out.set("reward", torch.as_tensor(reward))
        out.set("done", done)
        out.set("terminated", done & ~torch.as_tensor(truncated))
        out.set("truncated", torch.as_tensor(truncated))
        return out

    # --- helpers -------------------------------------------------------------------------------
    @property
    def exhausted(self) -> bool:
        """True once every route has been started and no slot is still running."""
        return (
            not self.cycle
            and self._cursor >= len(self.instances)
            and all(not s.active or s.done for s in self.slots)
        )
