"""The episode loop: one scenario instance, simulated at 20 Hz, recorded at 10 Hz.

:class:`World` is the API the collector, the renderer and the closed-loop environment call::

    world = World(instance, seed=0)
    frame = world.reset()                 # Frame at t = 0 (no images)
    while not world.done:
        frame = world.step()              # None: the privileged expert drives
        # or world.step({"steer": s, "throttle": t, "brake": b}) to drive the ego yourself
    world.info                            # EpisodeInfo with the outcome

Each :meth:`World.step` advances 0.1 s (two 0.05 s simulation steps; an external control is held
for both). ``Frame.control`` is the control applied from that frame on (the expert's decision
at that instant, or the last external control; with ``WorldConfig.steer_noise`` it includes the
steering pulse of :mod:`bevad.world.perturbation`, also given as ``control["steer_noise"]``);
``Frame.expert_plan`` is the expert's plan from
that frame (empty ``[0, 3]`` when an external controller drives and ``expert_when_external`` is
off). The episode ends on reaching the route end, on a collision (if ``stop_on_collision``), or
on timeout. :func:`simulate_episode` runs a whole episode with the expert.

Examples:
    >>> from bevad.world.routes import sample_instances
    >>> inst = sample_instances(1, seed=3, scenarios=["RouteFollowing"])[0]
    >>> world = World(inst, seed=0)
    >>> frame = world.reset()
    >>> frame.index, frame.expert_plan.shape
    (0, (20, 3))
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely

import bevad
from bevad.logs.records import EpisodeInfo, Frame, ObjectState, StaticScene, TrafficLightState
from bevad.world.actors import CATEGORY, SIZES, Traffic
from bevad.world.dynamics import PACIFICA, KinematicBicycle, VehicleParams, box_corners
from bevad.world.expert import Expert, ExpertConfig
from bevad.world.lane_graph import RoadMap, offset_polyline
from bevad.world.maps import make_map
from bevad.world.path import RoutePath
from bevad.world.perturbation import SteeringNoise, SteeringNoiseConfig
from bevad.world.rules import RightOfWay
from bevad.world.scenarios import ScenarioInstance, get_scenario

__all__ = ["World", "WorldConfig", "simulate_episode"]

log = logging.getLogger(__name__)


@dataclass
class WorldConfig:
    """Episode settings."""

    sim_dt: float = 0.05
    frame_dt: float = 0.1
    background_vehicles: int | None = None  # None: the scenario's default
    parked_cars: int = 6
    sidewalk_walkers: int = 4
    stop_on_collision: bool = True
    timeout: float | None = None  # s; None: 60 + route length / 4
    respawn_radius: float = 140.0
    visible_radius: float = 120.0  # objects, lights and signs farther away are left out of frames
    expert_when_external: bool = False
    # Steering pulses on the expert's control, so the log shows it recovering (None: clean).
    steer_noise: SteeringNoiseConfig | None = None
    noise_draw: int = 1  # independent pulse schedules of one episode: 1, 2, ...


class World:
    """A running episode.

    Args:
        instance: the route-scenario combination.
        seed: random seed of the episode (traffic, walkers); defaults to ``instance.seed``.
        config: episode settings.
        road_map: the map (default: the built-in map ``instance.map_id``).
        params: ego geometry and actuator limits.
        expert_config: expert tuning.
    """

    def __init__(
        self,
        instance: ScenarioInstance,
        seed: int | None = None,
        config: WorldConfig | None = None,
        road_map: RoadMap | None = None,
        params: VehicleParams = PACIFICA,
        expert_config: ExpertConfig | None = None,
    ):
        self.instance = instance
        self.seed = int(instance.seed if seed is None else seed)
        self.config = config or WorldConfig()
        self.map = road_map or make_map(instance.map_id)
        self.params = params
        self.expert_config = expert_config or ExpertConfig()
        self.scenario = get_scenario(instance.scenario)
        self.route_lanes = list(instance.route_lanes)
        self.route_start_s, self.route_end_s = instance.start_s, instance.end_s
        self.route = RoutePath(
            self.map, self.route_lanes, self.route_start_s, self.route_end_s, instance.change_at
        )
        self._static_scene: StaticScene | None = None
        self._frame_index = -1

    # --- public --------------------------------------------------------------------------------
    @property
    def static_scene(self) -> StaticScene:
        """The map as the renderer draws it (built once per world)."""
        if self._static_scene is None:
            self._static_scene = self.map.static_scene()
        return self._static_scene

    @property
    def dt(self) -> float:
        return self.config.sim_dt

    def reset(self) -> Frame:
        """Start the episode and return its first frame."""
        self.rng = np.random.default_rng(self.seed)
        self.t = 0.0
        self.rules = RightOfWay(self.map)
        self.traffic = Traffic(self.map, self.rules, self.rng)
        start = self.route.sample(0.0)
        limit = self.map.lanes[self.route_lanes[0]].speed_limit
        self.ego = KinematicBicycle(start, self.scenario.ego_speed * limit, self.params)
        self.progress = 0.0
        self.trigger_route_s = self._trigger_route_s()
        self.scenario_state: dict[str, Any] = {}
        self.infractions: list[str] = []
        self.collisions: list[dict[str, Any]] = []
        self.red_lights: list[int] = []
        self._last_lane = self.route_lanes[0]
        self.done = False
        self.outcome_reason = ""
        self.scenario.setup(self)
        self._populate()
        self.expert = Expert(self, self.expert_config)
        self.objects = self.traffic.objects()
        self.traffic.last_occ = self.traffic.occupancy(self._ego_box(self.ego.footprint()))
        self._frame_index = 0
        self._noise = None
        if self.config.steer_noise is not None:
            self._noise = SteeringNoise(
                self.config.steer_noise, [self.seed, 0x5EED, self.config.noise_draw]
            )
        self._control, self._plan = self._expert_act()
        self.external = False
        return self._frame()

    def step(self, control: dict[str, float] | None = None) -> Frame:
        """Advance 0.1 s. ``control=None`` lets the expert drive.

        Raises:
            RuntimeError: if called before :meth:`reset` or after the episode is done.
            bevad.world.dynamics.ControlError: for a malformed control dict.
        """
        if self._frame_index < 0:
            raise RuntimeError("World.step() called before World.reset()")
        if self.done:
            raise RuntimeError("World.step() called on a finished episode; call reset() first")
        self.external = control is not None
        n_sub = max(1, round(self.config.frame_dt / self.dt))
        for _ in range(n_sub):  # the expert decides at 10 Hz, the world moves at 20 Hz
            applied = control if control is not None else self._control
            self._sim_step(applied)
            if self.done:
                break
        self._frame_index += 1
        if control is None:
            self._control, self._plan = self._expert_act()
        else:
            self._control = dict(control)
            if self.config.expert_when_external:
                _, self._plan = self.expert.act()
            else:
                self._plan = np.zeros((0, 3), np.float32)
        return self._frame()

    @property
    def info(self) -> EpisodeInfo:
        """Log-level facts, with the outcome so far."""
        return EpisodeInfo(
            scenario=self.instance.scenario,
            abilities=list(self.scenario.abilities),
            parameters=dict(self.instance.parameters),
            map_id=self.map.map_id,
            seed=self.seed,
            route=self.route.points.copy(),
            route_lane_ids=list(self.route_lanes),
            cameras=[],
            software_version=bevad.__version__,
            outcome=self.outcome(),
        )

    def outcome(self) -> dict[str, Any]:
        completion = float(min(1.0, self.progress / max(self.route.length - 2.0, 1e-6)))
        success = (
            completion >= 0.99
            and not self.collisions
            and not self.red_lights
            and not self.infractions
        )
        return {
            "success": bool(success),
            "route_completion": round(completion, 4),
            "collisions": list(self.collisions),
            "red_light_infractions": len(self.red_lights),
            "infractions": list(self.infractions),
            "duration": round(self.t, 2),
            "reason": self.outcome_reason,
        }

    # --- internals -----------------------------------------------------------------------------
    def _expert_act(self) -> tuple[dict[str, float], np.ndarray]:
        """The expert's decision, with this episode's steering pulse added (``steer_noise``)."""
        control, plan = self.expert.act()
        if self._noise is None:
            return control, plan
        angle = self._noise.step(self.t, self.ego.speed, self.params.wheelbase)
        noise = angle / self.params.max_steer
        control = dict(control, steer=float(np.clip(control["steer"] + noise, -1.0, 1.0)))
        control["steer_noise"] = float(noise)
        return control, plan

    def _trigger_route_s(self) -> float:
        lane = self.map.lanes[self.instance.trigger_lane]
        xy = lane.interpolate(self.instance.trigger_s)[:2]
        if self.instance.trigger_lane in self.route_lanes:
            for seg in self.route.segments:
                if seg.lane_id == self.instance.trigger_lane:
                    return float(seg.s0 + max(0.0, self.instance.trigger_s - seg.lane_s0))
        return self.route.project(xy)[0]

    def _populate(self) -> None:
        cfg = self.config
        ego_xy = self.ego.pose[:2]
        n = self.scenario.background if cfg.background_vehicles is None else cfg.background_vehicles
        avoid = [self.route.sample(s) for s in np.arange(0.0, 30.0, 6.0)]
        self.traffic.spawn_background(n, ego_xy, avoid)
        parking = [ln for ln in self.map.lanes.values() if ln.kind == "parking"]
        near = [ln for ln in parking if ln.polygon.distance(shapely.Point(*ego_xy)) < 120.0]
        for _ in range(cfg.parked_cars if near else 0):
            ln = near[int(self.rng.integers(len(near)))]
            s = float(self.rng.uniform(3.0, ln.length - 3.0))
            p = ln.interpolate(s)
            if self.traffic._free(p[:2], [self.ego.pose] + avoid, 8.0) and self._clear_of_route(
                p[:2]
            ):
                self.traffic.add_static("parked_car", p)
        roads = [
            ln
            for ln in self.map.lanes.values()
            if not ln.is_connector and ln.right_id is None and ln.speed_limit < 20.0
        ]
        near = [ln for ln in roads if ln.polygon.distance(shapely.Point(*ego_xy)) < 100.0]
        for _ in range(cfg.sidewalk_walkers if near else 0):
            ln = near[int(self.rng.integers(len(near)))]
            side = offset_polyline(ln.centerline, -(ln.width / 2 + 1.6))
            path = np.vstack([side, side[::-1]])
            w = self.traffic.add_walker(
                path, float(self.rng.uniform(0.9, 1.5)), loop=True, on_sidewalk=True
            )
            w.s = float(self.rng.uniform(0.0, ln.length))

    def _clear_of_route(self, xy: np.ndarray) -> bool:
        lo = self.trigger_route_s - 40.0
        s, d = self.route.project(xy)
        return not (lo < s < self.trigger_route_s + 40.0 and abs(d) < 6.0)

    def _sim_step(self, control: dict[str, float]) -> None:
        self.ego.step(control, self.dt)
        self.t += self.dt
        self.progress = self.route.project(self.ego.pose[:2], self.progress)[0]
        front_s = self.progress + self.params.front_overhang
        lane_front = self.route.lane_at(front_s)
        if lane_front != self._last_lane:
            ln = self.map.lanes[lane_front]
            if ln.is_connector and self.rules.light(ln.id, self.t) == "red":
                self.red_lights.append(ln.id)
                log.debug("red light infraction at connector %d, t=%.1f", ln.id, self.t)
            self._last_lane = lane_front
        lane_rear = self.route.lane_at(self.progress)
        if self.map.lanes[lane_rear].is_connector:
            self.rules.occupy("ego", lane_rear)
        elif self.map.lanes[lane_front].is_connector and self.external:
            self.rules.occupy("ego", lane_front)
        elif self.rules.commit_of.get("ego") not in (
            None,
            lane_front,
            *self._upcoming_connectors(front_s),
        ):
            self.rules.release("ego")
        corners = self.ego.footprint()
        self.rules.begin_step()
        self._note_ego_approach(front_s)
        self.scenario.update(self)
        self.traffic.step(self.t, self.dt, self._ego_box(corners))
        self._respawn()
        self.objects = self.traffic.objects()
        self._check_collisions(corners)
        if self.progress >= self.route.length - 2.0:
            self._finish("route_completed")
        elif self.t >= (self.config.timeout or 60.0 + self.route.length / 4.0):
            self._finish("timeout")

    def _ego_box(self, corners: np.ndarray) -> dict[str, Any]:
        return {
            "corners": corners,
            "center": self.ego.center,
            "length": self.params.length,
            "speed": self.ego.speed,
        }

    def _note_ego_approach(self, front_s: float) -> None:
        """Tell the right-of-way book when the ego will reach its next connector."""
        for seg in self.route.segments:
            if seg.s0 < front_s - 0.5 or not self.map.lanes[seg.lane_id].is_connector:
                continue
            dist = seg.s0 - front_s
            if dist < 60.0 and not self.rules.must_stop_for_light(
                seg.lane_id, self.t, dist, self.ego.speed
            ):
                self.rules.note_approach(
                    "ego", seg.lane_id, max(dist, 0.0) / max(self.ego.speed, 1.0)
                )
            return

    def _upcoming_connectors(self, front_s: float) -> list[int]:
        return [
            seg.lane_id
            for seg in self.route.segments
            if seg.s0 >= front_s - 1.0 and self.map.lanes[seg.lane_id].is_connector
        ][:1]

    def _finish(self, reason: str) -> None:
        self.done, self.outcome_reason = True, reason

    def _respawn(self) -> None:
        ego_xy = self.ego.pose[:2]
        if round(self.t / self.dt) % 2:  # once per 10 Hz frame is plenty
            return
        far = [
            v
            for v in self.traffic.vehicles.values()
            if v.background
            and np.hypot(*(self.traffic.vehicle_pose(v)[:2] - ego_xy)) > self.config.respawn_radius
        ]
        for v in far:
            self.traffic.remove(v.id)
        if far:
            self.traffic.spawn_background(len(far), ego_xy, [self.ego.pose], radius=(60.0, 120.0))

    def _check_collisions(self, corners: np.ndarray) -> None:
        ego_xy = self.ego.center[:2]
        ego_poly = None
        for o in self.objects:
            if abs(o.center[0] - ego_xy[0]) > 9.0 or abs(o.center[1] - ego_xy[1]) > 9.0:
                continue
            ego_poly = ego_poly or shapely.Polygon(corners)
            box = shapely.Polygon(
                box_corners(np.array([o.center[0], o.center[1], o.yaw]), o.size[0], o.size[1])
            )
            if ego_poly.intersects(box):
                if any(c["track_id"] == o.track_id for c in self.collisions):
                    continue
                self.collisions.append(
                    {
                        "track_id": o.track_id,
                        "kind": o.kind,
                        "t": round(self.t, 2),
                        "ego_speed": round(self.ego.speed, 2),
                    }
                )
                log.debug("collision with %s %d at t=%.1f", o.kind, o.track_id, self.t)
                if self.config.stop_on_collision:
                    self._finish("collision")

    def _frame(self) -> Frame:
        ego_xy = self.ego.pose[:2]
        r = self.config.visible_radius
        objects = self.objects
        if objects:
            ctr = np.array([o.center[:2] for o in objects])
            near = ((ctr - ego_xy) ** 2).sum(1) < r * r
            objects = [o for o, keep in zip(objects, near, strict=True) if keep]
        size = SIZES.get("stop_sign", (0.1, 0.8, 2.2))
        for k, (x, y, h) in enumerate(self.map.stop_signs):
            if math.hypot(x - ego_xy[0], y - ego_xy[1]) < r:
                objects.append(
                    ObjectState(
                        -(k + 1),
                        CATEGORY["stop_sign"],
                        "stop_sign",
                        np.array([x, y, 1.1]),
                        np.array(size),
                        float(h),
                        np.zeros(2),
                        True,
                    )
                )
        lights = []
        for head in self.map.signals.values():
            if math.hypot(head.position[0] - ego_xy[0], head.position[1] - ego_xy[1]) < r:
                lights.append(
                    TrafficLightState(
                        head.id,
                        self.rules.head_state(head.id, self.t),
                        head.position.copy(),
                        list(head.connector_ids),
                        head.stop_line.copy(),
                    )
                )
        s = self.progress
        return Frame(
            timestamp_ns=int(round(self._frame_index * self.config.frame_dt * 1e9)),
            index=self._frame_index,
            ego=self.ego.state(),
            command=self.route.carla_command(s),
            navsim_command=self.route.navsim_command(self.ego.pose, s),
            objects=objects,
            traffic_lights=lights,
            expert_plan=np.asarray(self._plan, np.float32),
            control=dict(self._control),
        )


def simulate_episode(
    instance: ScenarioInstance,
    seed: int | None = None,
    config: WorldConfig | None = None,
    max_frames: int | None = None,
) -> tuple[list[Frame], EpisodeInfo]:
    """Run one episode with the expert; returns its 10 Hz frames (no images) and the info."""
    world = World(instance, seed=seed, config=config)
    frames = [world.reset()]
    while not world.done and (max_frames is None or len(frames) < max_frames):
        frames.append(world.step())
    return frames, world.info
