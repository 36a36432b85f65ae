"""Stand-ins for the nuPlan / NAVSIM classes a metric cache holds, with the same public attributes.

They live in an importable module so lzma pickles of them unpickle (allowed with
``extra_modules=("tests.navsim_adapter.devkit_standins",)``). :func:`metric_cache_from_scene`
builds a ``MetricCache``-like object from one of our scenes, the way NAVSIM's metric caching
would store it: the GT observation as one occupancy map of box polygons per 0.1 s step, the
first appearance of each track in ``unique_objects``, the drivable map's rows, the route and
centerline, and a reference trajectory of ``EgoState`` s.
"""

from __future__ import annotations

import lzma
import math
import pickle
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

import numpy as np
from shapely.geometry import Polygon

from bevad.geometry import local_to_world_poses, rear_axle_to_center
from navsim_adapter.map_api import DrivableMap
from navsim_adapter.scene import AGENT_TYPES, Scene


@dataclass
class TimePoint:
    time_us: int


@dataclass
class StateSE2:
    x: float
    y: float
    heading: float


@dataclass
class StateVector2D:
    x: float
    y: float


@dataclass
class DynamicCarState:
    rear_axle_velocity_2d: StateVector2D
    rear_axle_acceleration_2d: StateVector2D


@dataclass
class EgoState:
    rear_axle: StateSE2
    dynamic_car_state: DynamicCarState
    time_point: TimePoint

    @property
    def time_us(self) -> int:
        return self.time_point.time_us


def ego_state(pose, dyn, time_us: int) -> EgoState:
    return EgoState(
        StateSE2(*map(float, pose)),
        DynamicCarState(StateVector2D(*map(float, dyn[:2])), StateVector2D(*map(float, dyn[2:]))),
        TimePoint(int(time_us)),
    )


@dataclass
class InterpolatedTrajectory:
    """Linear interpolation of position and dynamics, angular interpolation of heading."""

    states: list[EgoState]

    @property
    def start_time(self) -> TimePoint:
        return self.states[0].time_point

    @property
    def end_time(self) -> TimePoint:
        return self.states[-1].time_point

    def get_sampled_trajectory(self) -> list[EgoState]:
        return list(self.states)

    def get_state_at_times(self, times: list[TimePoint]) -> list[EgoState]:
        t = np.array([s.time_us for s in self.states], dtype=np.float64)
        arr = np.array(
            [
                [
                    s.rear_axle.x,
                    s.rear_axle.y,
                    s.rear_axle.heading,
                    s.dynamic_car_state.rear_axle_velocity_2d.x,
                    s.dynamic_car_state.rear_axle_velocity_2d.y,
                    s.dynamic_car_state.rear_axle_acceleration_2d.x,
                    s.dynamic_car_state.rear_axle_acceleration_2d.y,
                ]
                for s in self.states
            ]
        )
        arr[:, 2] = np.unwrap(arr[:, 2])
        q = np.array([tp.time_us for tp in times], dtype=np.float64)
        if len(q) and not (t[0] <= q.min() and q.max() <= t[-1]):
            raise AssertionError("requested times outside the trajectory")
        v = np.stack([np.interp(q, t, arr[:, j]) for j in range(7)], -1)
        v[:, 2] = np.arctan2(np.sin(v[:, 2]), np.cos(v[:, 2]))
        return [ego_state(row[:3], row[3:], tp.time_us) for row, tp in zip(v, times, strict=True)]


class TrackedObjectType(Enum):
    VEHICLE = 0
    PEDESTRIAN = 1
    BICYCLE = 2
    TRAFFIC_CONE = 3
    BARRIER = 4
    CZONE_SIGN = 5
    GENERIC_OBJECT = 6
    EGO = 7

    @property
    def fullname(self) -> str:
        return self.name.lower()


@dataclass
class OrientedBox:
    center: StateSE2
    length: float
    width: float
    height: float = 1.5

    def all_corners(self) -> list[tuple[float, float]]:
        """FRONT_LEFT, REAR_LEFT, REAR_RIGHT, FRONT_RIGHT (nuPlan's order)."""
        c, s = math.cos(self.center.heading), math.sin(self.center.heading)
        out = []
        for lon, lat in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
            dx, dy = lon * self.length / 2, lat * self.width / 2
            out.append((self.center.x + c * dx - s * dy, self.center.y + s * dx + c * dy))
        return out

    @property
    def geometry(self) -> Polygon:
        return Polygon(self.all_corners())


@dataclass
class Agent:
    track_token: str
    tracked_object_type: TrackedObjectType
    box: OrientedBox
    velocity: StateVector2D


@dataclass
class StaticObject:
    track_token: str
    tracked_object_type: TrackedObjectType
    box: OrientedBox


class PDMOccupancyMap:
    def __init__(self, tokens: list[str], geometries) -> None:
        self._tokens = list(tokens)
        self._token_to_idx = {t: i for i, t in enumerate(self._tokens)}
        self._geometries = np.array(list(geometries), dtype=object)

    @property
    def tokens(self) -> list[str]:
        return self._tokens

    def __getitem__(self, token: str):
        return self._geometries[self._token_to_idx[token]]

    def __len__(self) -> int:
        return len(self._tokens)


class SemanticMapLayer(Enum):
    LANE = 0
    INTERSECTION = 1
    ROADBLOCK = 8
    LANE_CONNECTOR = 10
    CARPARK_AREA = 12


class PDMDrivableMap(PDMOccupancyMap):
    def __init__(self, tokens, map_types, geometries) -> None:
        super().__init__(tokens, geometries)
        self._map_types = list(map_types)

    @property
    def map_types(self) -> list[SemanticMapLayer]:
        return self._map_types


class PDMObservation:
    """Only ``__getitem__(step)`` (no ``__len__``), ``unique_objects`` and ``red_light_token``."""

    def __init__(self, occupancy_maps, unique_objects) -> None:
        self._occupancy_maps = list(occupancy_maps)
        self._unique_objects = dict(unique_objects)
        self._red_light_token = "red_light"

    def __getitem__(self, time_idx: int) -> PDMOccupancyMap:
        # like the devkit: an out-of-range step is an AssertionError, not an IndexError
        assert 0 <= time_idx < len(self._occupancy_maps), f"index {time_idx} out of range!"
        return self._occupancy_maps[time_idx]

    @property
    def unique_objects(self) -> dict:
        return self._unique_objects

    @property
    def red_light_token(self) -> str:
        return self._red_light_token


@dataclass
class PDMPath:
    discrete_path: list[StateSE2]


@dataclass
class Trajectory:
    poses: np.ndarray


@dataclass
class MapParameters:
    map_root: str
    map_version: str
    map_name: str


@dataclass
class MetricCache:
    file_path: Path
    trajectory: InterpolatedTrajectory
    ego_state: EgoState
    observation: PDMObservation
    centerline: PDMPath
    route_lane_ids: list[str]
    drivable_area_map: PDMDrivableMap
    # v2 additions (None in a v1.1 cache object)
    log_name: str | None = None
    timepoint: TimePoint | None = None
    human_trajectory: Trajectory | None = None
    past_human_trajectory: InterpolatedTrajectory | None = None
    map_parameters: MapParameters | None = None
    extra: dict = field(default_factory=dict)


def metric_cache_from_scene(
    scene: Scene, reference: np.ndarray, *, version: str = "v1.1", root: Path | None = None
) -> MetricCache:
    """The metric cache NAVSIM would store for ``scene`` with ``reference`` as PDM-Closed.

    Args:
        scene: the scene (``human_past`` needed for v2).
        reference: ``[40, 3]`` ego-frame poses at 0.1 s.
        version: ``"v1.1"`` or ``"v2"`` (adds log name, human trajectories, map parameters).
        root: the cache directory, for ``file_path``.
    """
    t0 = int(scene.timestamp_us)
    origin = scene.ego.pose
    dyn0 = np.r_[scene.ego.velocity, scene.ego.acceleration]
    ref_world = local_to_world_poses(np.asarray(reference, dtype=np.float64), origin)
    states = [ego_state(origin, dyn0, t0)] + [
        ego_state(p, np.zeros(4), t0 + (k + 1) * 100_000) for k, p in enumerate(ref_world)
    ]
    obs = scene.observation
    first = obs.first_index()
    unique = {}
    for k, tok in enumerate(obs.tokens):
        f = first[k]
        box = OrientedBox(StateSE2(*obs.xy[f, k], obs.heading[f, k]), *obs.size[k])
        kind = TrackedObjectType[obs.types[k].upper()]
        if obs.types[k] in AGENT_TYPES:
            unique[tok] = Agent(tok, kind, box, StateVector2D(*obs.velocity[f, k]))
        else:
            unique[tok] = StaticObject(tok, kind, box)
    maps = []
    for t in range(obs.num_steps):
        toks, geoms = [], []
        for k, tok in enumerate(obs.tokens):
            if obs.present[t, k]:
                toks.append(tok)
                box = OrientedBox(StateSE2(*obs.xy[t, k], obs.heading[t, k]), *obs.size[k])
                geoms.append(box.geometry)
        if version == "v2":  # v2 inserts red on-route lane connectors as "red_light_<k>"
            red = scene.traffic_light_red
            for j, lid in enumerate(scene.traffic_light_ids):
                if lid in scene.route_lane_ids and len(red) and red[min(t, len(red) - 1), j]:
                    toks.append(f"red_light_{sum(x.startswith('red_light') for x in toks)}")
                    geoms.append(scene.map_api.get_polygon(lid, "LANE_CONNECTOR"))
        maps.append(PDMOccupancyMap(toks, geoms))
    if version == "v2":
        maps = maps[:41]  # the v2 observation covers the 4 s proposal horizon only
    line = scene.centerline
    d = np.diff(line, axis=0)
    heads = np.r_[np.arctan2(d[:, 1], d[:, 0]), np.arctan2(d[-1, 1], d[-1, 0])]
    path = PDMPath(
        [StateSE2(float(x), float(y), float(h)) for (x, y), h in zip(line, heads, strict=True)]
    )
    center = rear_axle_to_center(origin)
    dm = DrivableMap(scene.map_api, float(center[0]), float(center[1]), 100.0)
    drivable = PDMDrivableMap(
        list(dm.ids), [SemanticMapLayer[str(t)] for t in dm.types], list(dm.geoms)
    )
    file_path = (root or Path(".")) / scene.log_name / "unknown" / scene.token / "metric_cache.pkl"
    cache = MetricCache(
        file_path=file_path,
        trajectory=InterpolatedTrajectory(states),
        ego_state=states[0],
        observation=PDMObservation(maps, unique),
        centerline=path,
        route_lane_ids=list(scene.route_lane_ids),
        drivable_area_map=drivable,
    )
    if version == "v2":
        cache.log_name = scene.log_name
        cache.timepoint = TimePoint(t0)
        cache.human_trajectory = Trajectory(np.asarray(scene.human_future, dtype=np.float32))
        cache.map_parameters = MapParameters("maps", "nuplan-maps-v1.0", scene.map_api.name)
        if scene.human_past is None:
            return cache
        past_t = t0 + np.array([-1_500_000, -1_000_000, -500_000, 0])
        cache.past_human_trajectory = InterpolatedTrajectory(
            [
                ego_state(p, dd, t)
                for p, dd, t in zip(
                    scene.human_past, scene.human_past_dynamics, past_t, strict=True
                )
            ]
        )
    return cache


def write_cache(cache: MetricCache, root: Path, log_name: str, token: str) -> Path:
    """Write ``cache`` as NAVSIM does: an lzma (preset 0) pickle in the cache layout."""
    path = Path(root) / log_name / "unknown" / token / "metric_cache.pkl"
    path.parent.mkdir(parents=True, exist_ok=True)
    with lzma.open(path, "wb", preset=0) as f:
        pickle.dump(cache, f)
    return path


def write_metadata(root: Path, paths: list[Path], name: str = "metric_cache_metadata_node_0.csv"):
    """``<root>/metadata/<name>``: a header line, then one cache path per line."""
    meta = Path(root) / "metadata"
    meta.mkdir(parents=True, exist_ok=True)
    lines = ["file_name", *map(str, paths)]
    (meta / name).write_text("\n".join(lines) + "\n")
    return meta / name
