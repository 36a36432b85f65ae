"""Scoring scenes: everything PDMS/EPDMS needs for one token, and what a planner may see.

A :class:`Scene` is built from the built-in world's logs (:mod:`bevad.navsim_scenes`),
from OpenScene log pickles (:mod:`navsim_adapter.openscene`), or by hand in tests. All world
quantities are in the map frame; ego-frame quantities say so. Poses are at the rear axle.

Notation: ``T_obs`` observation steps at 0.1 s starting at t = 0 (51 for the v1 GT observation,
``pdms.md`` 3.5), ``N`` tracks, ``L`` lane connectors with a signal, ``H`` history frames.

Examples:
    >>> import numpy as np
    >>> from shapely.geometry import box
    >>> from navsim_adapter.map_api import MapAPI
    >>> scene = Scene(
    ...     token="t0", log_name="log", map_api=MapAPI("m", {"ROADBLOCK": {"1": box(-10, -5, 90, 5)}}),
    ...     ego=EgoInit(pose=np.zeros(3), velocity=np.array([5.0, 0.0]), acceleration=np.zeros(2)),
    ...     human_future=np.stack([np.arange(1, 9) * 2.5, np.zeros(8), np.zeros(8)], -1),
    ...     observation=Observation.empty(51), route_lane_ids=[],
    ...     centerline=np.array([[0.0, 0.0], [100.0, 0.0]]), command=np.array([0, 1, 0, 0]))
    >>> scene.validate().token
    't0'
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from navsim_adapter.map_api import MapAPI
from navsim_adapter.simulation import PACIFICA

__all__ = [
    "AGENT_TYPES",
    "OBJECT_TYPES",
    "AgentInput",
    "EgoInit",
    "Observation",
    "Scene",
    "SceneError",
]

#: nuPlan tracked-object type names used by NAVSIM annotations (``pdms.md`` 3.6).
OBJECT_TYPES = (
    "vehicle",
    "pedestrian",
    "bicycle",
    "traffic_cone",
    "barrier",
    "czone_sign",
    "generic_object",
    "ego",
)
#: nuPlan ``AGENT_TYPES``: an at-fault collision with one of these gives NC 0 (else 0.5).
AGENT_TYPES = frozenset({"vehicle", "pedestrian", "bicycle", "ego"})


class SceneError(ValueError):
    """A scene that cannot be scored; the message names the token and the field."""


def _arr(x, dtype=np.float64) -> np.ndarray:
    return np.asarray(x, dtype=dtype)


@dataclass
class EgoInit:
    """The initial ego state (NAVSIM's cached ``ego_state``).

    Attributes:
        pose: ``[3]`` map-frame rear-axle (x, y, heading).
        velocity: ``[2]`` ego-frame rear-axle velocity (vx, vy), m/s.
        acceleration: ``[2]`` ego-frame rear-axle acceleration, m/s^2.
    """

    pose: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray

    def __post_init__(self) -> None:
        self.pose, self.velocity, self.acceleration = (
            _arr(self.pose),
            _arr(self.velocity),
            _arr(self.acceleration),
        )


@dataclass
class Observation:
    """Other agents' boxes over the scoring horizon at 0.1 s (NAVSIM's ``PDMObservation``).

    Attributes:
        tokens: ``[N]`` track tokens (str).
        types: ``[N]`` nuPlan type names from :data:`OBJECT_TYPES`.
        size: ``[N, 2]`` (length, width), first-seen values.
        xy: ``[T_obs, N, 2]`` map-frame box centres.
        heading: ``[T_obs, N]`` box headings.
        velocity: ``[T_obs, N, 2]`` map-frame velocities.
        present: ``[T_obs, N]`` bool, the track exists at that step.
    """

    tokens: list[str]
    types: list[str]
    size: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray
    present: np.ndarray

    @classmethod
    def empty(cls, num_steps: int = 51) -> Observation:
        """No other agents over ``num_steps`` steps."""
        return cls(
            [],
            [],
            np.zeros((0, 2)),
            np.zeros((num_steps, 0, 2)),
            np.zeros((num_steps, 0)),
            np.zeros((num_steps, 0, 2)),
            np.zeros((num_steps, 0), dtype=bool),
        )

    @property
    def num_steps(self) -> int:
        return int(self.present.shape[0])

    def select(self, idx: np.ndarray) -> Observation:
        """The tracks at indices ``idx``, every step kept."""
        return Observation(
            [self.tokens[i] for i in idx],
            [self.types[i] for i in idx],
            self.size[idx],
            self.xy[:, idx],
            self.heading[:, idx],
            self.velocity[:, idx],
            self.present[:, idx],
        )

    def __len__(self) -> int:
        return len(self.tokens)

    def first_index(self) -> np.ndarray:
        """``[N]`` step of each track's first appearance (NAVSIM's ``unique_objects``)."""
        return np.argmax(self.present, axis=0)

    def first_heading(self) -> np.ndarray:
        """``[N]`` heading at first appearance."""
        idx = self.first_index()
        return self.heading[idx, np.arange(len(self))]

    def first_speed(self) -> np.ndarray:
        """``[N]`` speed at first appearance (nuPlan ``is_track_stopped`` reads this)."""
        idx = self.first_index()
        return np.hypot(*self.velocity[idx, np.arange(len(self))].T)

    def without_initial_overlap(self, ego_pose: np.ndarray) -> Observation:
        """The tracks whose box at step 0 does not touch the ego box at ``ego_pose`` (rear axle).

        NAVSIM v2's log-replay traffic policy removes such tracks from every frame, for the
        agent's score and for the human filter's (``pdms.md`` 2.3).
        """
        # Imported here: the metrics package imports this module.
        from navsim_adapter.metrics.boxes import boxes_intersect, ego_corners

        if len(self) == 0:
            return self
        center = ego_corners(np.asarray(ego_pose, dtype=np.float64))[4]
        touching = self.present[0] & boxes_intersect(
            center,
            float(ego_pose[2]),
            PACIFICA.length / 2,
            PACIFICA.width / 2,
            self.xy[0],
            self.heading[0],
            self.size[:, 0] / 2,
            self.size[:, 1] / 2,
        )
        if not touching.any():
            return self
        return self.select(np.nonzero(~touching)[0])

    def truncated(self, num_steps: int) -> Observation:
        """The first ``num_steps`` steps (v2 uses 41)."""
        return Observation(
            list(self.tokens),
            list(self.types),
            self.size,
            self.xy[:num_steps],
            self.heading[:num_steps],
            self.velocity[:num_steps],
            self.present[:num_steps],
        )


@dataclass
class AgentInput:
    """What a planner sees (NAVSIM ``AgentInput``): ego history relative to the current frame.

    Attributes:
        ego_poses: ``[H, 3]`` rear-axle poses relative to the last (current) frame, 0.5 s apart.
        velocities: ``[H, 2]`` ego-frame velocities. accelerations: ``[H, 2]``.
        commands: ``[H, 4]`` one-hot NAVSIM driving commands (left, straight, right, unknown).
        cameras: optional sensor payload (e.g. ``{"images": uint8 [N_cam, H, W, 3], ...}``).
    """

    ego_poses: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray
    commands: np.ndarray
    cameras: dict | None = None

    @property
    def current_velocity(self) -> np.ndarray:
        return self.velocities[-1]

    @property
    def current_acceleration(self) -> np.ndarray:
        return self.accelerations[-1]

    @property
    def current_command(self) -> np.ndarray:
        return self.commands[-1]


@dataclass
class Scene:
    """One scoring token.

    Attributes:
        token: the scene token (the current frame's token).
        log_name: the log it came from.
        map_api: the map (shared between scenes of one map).
        ego: initial ego state.
        human_future: ``[8, 3]`` logged poses at t = 0.5 ... 4.0 s in the current ego frame.
        observation: other agents over >= 41 steps (51 for the v1 observation).
        route_lane_ids: on-route lane and lane-connector ids.
        centerline: ``[K, 2]`` map-frame route centerline (EP and LK project on it).
        command: ``[4]`` one-hot NAVSIM driving command.
        traffic_light_ids: ``[L]`` lane-connector ids that carry a signal.
        traffic_light_red: ``[T_tl, L]`` bool red status at 0.1 s from t = 0.
        human_past: ``[4, 3]`` map-frame logged poses at -1.5, -1.0, -0.5, 0 s (EPDMS HC);
            also their ``[4, 2]`` velocities and accelerations in ``human_past_dynamics``.
        human_past_times_us: ``[4]`` the logged frames' real timestamps (HC samples the past
            at 0.1 s between the first and the last of them, as NAVSIM does); None assumes
            exactly -1.5, -1.0, -0.5, 0 s.
        agent_input: planner input; built from the ego state when missing.
        timestamp_us: time of the current frame.
        previous_token: the token 0.5 s earlier in the same log (EPDMS EC), if any.
        reference_poses: optional explicit EP reference, ``[M, 3]`` ego-frame poses at
            ``reference_interval`` s from t = interval (for a metric cache); PDM-Closed otherwise.
        reference_start: the reference's own ego-frame pose at t = 0 (a cached PDM-Closed
            trajectory's first state, which NAVSIM interpolates from); None puts the ego pose
            first, which is what a reference planned from the ego state starts at.
    """

    token: str
    log_name: str
    map_api: MapAPI
    ego: EgoInit
    human_future: np.ndarray
    observation: Observation
    route_lane_ids: Sequence[str]
    centerline: np.ndarray
    command: np.ndarray
    traffic_light_ids: list[str] = field(default_factory=list)
    traffic_light_red: np.ndarray = field(default_factory=lambda: np.zeros((41, 0), dtype=bool))
    human_past: np.ndarray | None = None
    human_past_dynamics: np.ndarray | None = None  # [4, 4] vx, vy, ax, ay
    human_past_times_us: np.ndarray | None = None
    agent_input: AgentInput | None = None
    timestamp_us: int = 0
    previous_token: str | None = None
    reference_poses: np.ndarray | None = None
    reference_interval: float = 0.1
    reference_start: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.route_lane_ids = [str(i) for i in self.route_lane_ids]
        self.traffic_light_ids = [str(i) for i in self.traffic_light_ids]
        self.human_future = _arr(self.human_future)
        self.centerline = _arr(self.centerline)
        self.command = _arr(self.command, np.int64)
        self.traffic_light_red = np.asarray(self.traffic_light_red, dtype=bool)
        if self.human_past_times_us is not None:
            self.human_past_times_us = _arr(self.human_past_times_us, np.int64)
        if self.reference_start is not None:
            self.reference_start = _arr(self.reference_start)
        if self.agent_input is None:
            self.agent_input = AgentInput(
                ego_poses=np.zeros((1, 3)),
                velocities=self.ego.velocity[None].copy(),
                accelerations=self.ego.acceleration[None].copy(),
                commands=self.command[None].copy(),
            )

    def _fail(self, what: str) -> SceneError:
        return SceneError(f"scene {self.token!r}: {what}")

    def validate(self) -> Scene:
        """Check shapes and finiteness; raise :class:`SceneError` naming the field. Returns self."""
        checks = [
            ("ego.pose", self.ego.pose, (3,)),
            ("ego.velocity", self.ego.velocity, (2,)),
            ("ego.acceleration", self.ego.acceleration, (2,)),
            ("human_future", self.human_future, (8, 3)),
            ("command", self.command, (4,)),
        ]
        for name, value, shape in checks:
            if value.shape != shape:
                raise self._fail(f"{name} has shape {value.shape}, expected {shape}")
            if not np.all(np.isfinite(value)):
                raise self._fail(f"{name} contains NaN/inf")
        if self.reference_start is not None and (
            self.reference_start.shape != (3,) or not np.all(np.isfinite(self.reference_start))
        ):
            raise self._fail(
                f"reference_start has shape {self.reference_start.shape} or NaN/inf, "
                "expected a finite (x, y, heading)"
            )
        past_t = self.human_past_times_us
        if past_t is not None and (past_t.shape != (4,) or np.any(np.diff(past_t) <= 0)):
            raise self._fail(
                f"human_past_times_us is {past_t.tolist()}, expected 4 increasing timestamps"
            )
        if self.centerline.ndim != 2 or self.centerline.shape[1] < 2 or len(self.centerline) < 2:
            raise self._fail(
                f"centerline has shape {self.centerline.shape}, expected [K>=2, 2]; "
                "the route could not be resolved on the map"
            )
        obs = self.observation
        n, t = len(obs.tokens), obs.num_steps
        if t < 41:
            raise self._fail(f"observation has {t} steps, expected >= 41 (4 s at 0.1 s)")
        shapes = {
            "observation.types": (len(obs.types),),
            "observation.size": obs.size.shape,
            "observation.xy": obs.xy.shape,
            "observation.heading": obs.heading.shape,
            "observation.velocity": obs.velocity.shape,
        }
        expected = {
            "observation.types": (n,),
            "observation.size": (n, 2),
            "observation.xy": (t, n, 2),
            "observation.heading": (t, n),
            "observation.velocity": (t, n, 2),
        }
        for name, shape in shapes.items():
            if shape != expected[name]:
                raise self._fail(f"{name} has shape {shape}, expected {expected[name]}")
        unknown = sorted(set(obs.types) - set(OBJECT_TYPES))
        if unknown:
            raise self._fail(f"observation.types has unknown classes {unknown}; use {OBJECT_TYPES}")
        if self.traffic_light_red.ndim != 2 or self.traffic_light_red.shape[1] != len(
            self.traffic_light_ids
        ):
            raise self._fail(
                f"traffic_light_red has shape {self.traffic_light_red.shape}, expected "
                f"[T, {len(self.traffic_light_ids)}]"
            )
        return self

    # -- NAVSIM-like accessors ------------------------------------------------------------------
    def get_future_trajectory(self) -> np.ndarray:
        """``[8, 3]`` logged future in the current ego frame (NAVSIM ``get_future_trajectory``)."""
        return self.human_future.copy()

    def get_agent_input(self) -> AgentInput:
        return self.agent_input  # type: ignore[return-value]
