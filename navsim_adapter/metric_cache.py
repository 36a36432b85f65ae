"""Official NAVSIM metric caches: find, unpickle and convert them into scoring scenes.

A metric cache (``pdms.md`` 4.3) holds one lzma pickle per token at
``<cache>/<log_name>/<scene_type>/<token>/metric_cache.pkl`` (``unknown`` as scene type in v1.1),
plus ``<cache>/metadata/*.csv`` listing those paths. Each pickle is a NAVSIM ``MetricCache``
made of nuPlan / NAVSIM objects, so **unpickling needs ``navsim`` and ``nuplan-devkit``
importable**; :class:`DevkitMissingError` says so when they are not.

The conversion :func:`cache_to_scene` reads public attributes only (the initial ``EgoState``'s
``rear_axle`` and ``dynamic_car_state``, the PDM-Closed ``trajectory.get_state_at_times``, the
``PDMObservation``'s per-step occupancy maps and ``unique_objects``, the ``PDMPath``
``discrete_path``, ``route_lane_ids``, and the ``PDMDrivableMap``'s tokens, map types and
polygons), so any object with those attributes converts; the tests use stand-ins. The cached
PDM-Closed trajectory becomes the scene's explicit EP reference, and the cached drivable map is
used as is (no new map query), so our scorer sees what NAVSIM's scorer sees.

Examples:
    >>> import lzma, pickle, tempfile, pathlib
    >>> root = pathlib.Path(tempfile.mkdtemp())
    >>> path = root / "log_a" / "unknown" / "tok1" / CACHE_FILE_NAME
    >>> path.parent.mkdir(parents=True)
    >>> _ = path.write_bytes(lzma.compress(pickle.dumps({"x": 1}), preset=0))
    >>> {k: v.name for k, v in find_cache_files(root).items()}
    {'tok1': 'metric_cache.pkl'}
    >>> load_cache_object(path)
    {'x': 1}
"""

from __future__ import annotations

import csv
import importlib
import logging
import lzma
import multiprocessing as mp
import pickle
from collections.abc import Iterable, Iterator, Sequence
from functools import partial
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.strtree import STRtree
from tqdm import tqdm

from bevad.geometry import world_to_local_poses, wrap_angle
from navsim_adapter import safe_pickle
from navsim_adapter.map_api import MapAPI, MapLayer, RowFlags
from navsim_adapter.scene import OBJECT_TYPES, EgoInit, Observation, Scene

__all__ = [
    "CACHE_FILE_NAME",
    "CachedMapAPI",
    "DevkitMissingError",
    "MetricCacheError",
    "cache_to_scene",
    "find_cache_files",
    "iter_metric_cache_scenes",
    "link_previous",
    "load_cache_object",
    "load_metric_cache_scenes",
    "merge_log_scene",
]

log = logging.getLogger(__name__)

CACHE_FILE_NAME = "metric_cache.pkl"
#: What to install when a cache refers to classes that cannot be imported.
INSTALL_HINT = (
    "install the NAVSIM devkit and nuplan-devkit in this environment: "
    "`pip install git+https://github.com/motional/nuplan-devkit.git@nuplan-devkit-v1.2` and "
    "`pip install -e <autonomousvision/navsim checkout>` (the NAVSIM version that wrote the cache; "
    "not `pip install navsim`, an unrelated PyPI project)"
)
_DEVKIT_PREFIXES = ("nuplan", "navsim")
_EXTRA_ALLOWED = {
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
    ("builtins", "slice"): slice,
}
for _cls in ("PosixPath", "WindowsPath", "PurePosixPath", "PureWindowsPath", "Path"):
    _EXTRA_ALLOWED[("pathlib", _cls)] = getattr(__import__("pathlib"), _cls)
# shapely 2 geometries pickle as from_wkb(bytes)
_EXTRA_ALLOWED[("shapely.io", "from_wkb")] = shapely.from_wkb
_EXTRA_ALLOWED[("shapely.wkb", "loads")] = shapely.from_wkb


_MAX_STEPS = 1000  # observation steps probed when the object has no __len__


class MetricCacheError(ValueError):
    """A metric cache that cannot be found, read or converted; names the file and the field."""


class DevkitMissingError(MetricCacheError, ImportError):
    """Unpickling a cache needs NAVSIM / nuPlan classes that are not importable here."""


# -- finding and unpickling ------------------------------------------------------------------------
def find_cache_files(root: str | Path) -> dict[str, Path]:
    """``{token: path}`` of a cache directory, from ``metadata/*.csv`` when present, else a scan.

    The metadata CSV (header line first, one path per line) may hold absolute paths from the
    machine that wrote the cache; a path that does not exist is re-rooted at ``root`` by its last
    four parts (``<log>/<type>/<token>/metric_cache.pkl``). The token is the parent folder's name.
    """
    root = Path(root)
    if not root.is_dir():
        raise MetricCacheError(f"metric cache {root} is not a directory")
    out: dict[str, Path] = {}
    csvs = sorted((root / "metadata").glob("*.csv"))
    for meta in csvs:
        with open(meta, newline="") as f:
            rows = list(csv.reader(f))
        for row in rows[1:]:
            if not row or not row[0].strip():
                continue
            path = Path(row[0].strip())
            if not path.is_file():
                path = root.joinpath(*path.parts[-4:])
            if not path.is_file():
                raise MetricCacheError(
                    f"{meta}: listed cache file {row[0]!r} exists neither as given nor under "
                    f"{root}; re-run metric caching or remove the stale metadata CSV"
                )
            out[path.parent.name] = path
    if not csvs:
        for path in sorted(root.rglob(CACHE_FILE_NAME)):
            out[path.parent.name] = path
    if not out:
        raise MetricCacheError(
            f"metric cache {root} has no {CACHE_FILE_NAME} files "
            "(expected <cache>/<log>/unknown/<token>/metric_cache.pkl)"
        )
    return out


class _CacheUnpickler(pickle.Unpickler):
    """Admits numpy, builtin containers, paths, shapely WKB and classes of allowed modules.

    Globals of ``nuplan.*``, ``navsim.*`` (and ``extra_modules``) are imported normally; anything
    else (``os.system``, ``builtins.eval`` ...) is refused before it is called. Devkit classes
    still run their own ``__setstate__``, so a cache from an untrusted source is only as safe as
    the devkit's pickling code.
    """

    def __init__(self, file, path: Path, modules: tuple[str, ...]) -> None:
        super().__init__(file)
        self._path = path
        self._modules = modules

    def find_class(self, module: str, name: str):
        key = (module, name)
        if key in safe_pickle._ALLOWED:
            return safe_pickle._ALLOWED[key]
        if _EXTRA_ALLOWED.get(key) is not None:
            return _EXTRA_ALLOWED[key]
        top = module.split(".")[0]
        if not any(module == m or module.startswith(m + ".") for m in self._modules):
            raise safe_pickle.UnsafePickleError(
                f"{self._path}: pickle refers to {module}.{name}, which a metric cache may not "
                f"contain (allowed: numpy, builtin containers, shapely, {', '.join(self._modules)})"
            )
        try:
            obj = importlib.import_module(module)
        except ImportError as err:
            if top in _DEVKIT_PREFIXES:
                raise DevkitMissingError(
                    f"{self._path}: unpickling the metric cache needs {module}.{name} "
                    f"({err}); {INSTALL_HINT}"
                ) from None
            raise MetricCacheError(
                f"{self._path}: cannot import {module} for {name}: {err}"
            ) from None
        for part in name.split("."):
            obj = getattr(obj, part)
        return obj


def load_cache_object(path: str | Path, extra_modules: Sequence[str] = ()):
    """Unpickle one lzma (or plain) ``metric_cache.pkl``; returns the ``MetricCache`` object.

    Args:
        path: the file.
        extra_modules: further module prefixes whose classes may appear (test stand-ins).

    Raises:
        DevkitMissingError: the pickle needs ``navsim`` / ``nuplan`` and they are not installed.
        MetricCacheError: not an lzma pickle, or a class outside the allowed modules.
    """
    path = Path(path)
    modules = (*_DEVKIT_PREFIXES, *extra_modules)
    with open(path, "rb") as raw:
        magic = raw.read(6)
    opener = lzma.open if magic == b"\xfd7zXZ\x00" else open
    try:
        with opener(path, "rb") as f:
            return _CacheUnpickler(f, path, modules).load()
    except (lzma.LZMAError, EOFError, pickle.UnpicklingError) as err:
        if isinstance(err, safe_pickle.UnsafePickleError):
            raise MetricCacheError(str(err)) from None
        raise MetricCacheError(f"{path}: not a readable metric cache pickle ({err})") from None


# -- conversion --------------------------------------------------------------------------------
class _AllRowsIndex(RowFlags):
    """A drivable index whose rows are always all selected (the cache already chose them)."""

    def __init__(self, ids: list[str], types: list[str], geoms: list[Polygon]) -> None:
        self.ids = np.array(ids, dtype=object)
        self.types = np.array(types, dtype=object)
        self.geoms = np.array(geoms, dtype=object)
        shapely.prepare(self.geoms)
        self.selector = np.zeros(len(ids), dtype=np.int64)
        # One selector covering the plane: any window selects every cached row.
        self.sel_tree = STRtree(np.array([shapely.box(-1e12, -1e12, 1e12, 1e12)], dtype=object))
        self._set_flags()


class CachedMapAPI(MapAPI):
    """A :class:`MapAPI` whose drivable map is exactly a cached ``PDMDrivableMap``'s rows.

    Args:
        name: map name.
        rows: ``(id, layer name, polygon)`` in the cache's order.
        extra_layers: more polygons by layer (red-light lane connectors), not drivable rows.
    """

    def __init__(self, name: str, rows: Sequence[tuple[str, str, Polygon]], extra_layers=None):
        layers: dict[str, dict[str, Polygon]] = {}
        for oid, layer, poly in rows:
            layers.setdefault(layer, {})[oid] = poly
        for layer, objs in (extra_layers or {}).items():
            layers.setdefault(layer, {}).update(objs)
        super().__init__(name, layers)
        self._rows = [(str(i), str(t), p) for i, t, p in rows]

    def _drivable_index(self):
        if getattr(self, "_drivable", None) is None:
            ids, types, geoms = (
                (list(x) for x in zip(*self._rows, strict=True)) if self._rows else ([], [], [])
            )
            self._drivable = _AllRowsIndex(ids, types, geoms)
        return self._drivable


def _xy(obj) -> tuple[float, float]:
    return float(obj.x), float(obj.y)


def _pose(state) -> np.ndarray:
    """Map-frame rear-axle pose of an ``EgoState``."""
    ra = state.rear_axle
    return np.array([float(ra.x), float(ra.y), float(ra.heading)])


def _dynamics(state) -> np.ndarray:
    dyn = state.dynamic_car_state
    return np.array([*_xy(dyn.rear_axle_velocity_2d), *_xy(dyn.rear_axle_acceleration_2d)])


def _time_us(state) -> int:
    tp = getattr(state, "time_point", None)
    return int(tp.time_us if tp is not None else state.time_us)


def _states_at(trajectory, time_point_cls, times_us: Sequence[int]) -> list:
    start = getattr(trajectory, "start_time", None)
    end = getattr(trajectory, "end_time", None)
    if start is not None and end is not None:  # NAVSIM clips requested times to the window
        times_us = [min(max(t, int(start.time_us)), int(end.time_us)) for t in times_us]
    return trajectory.get_state_at_times([time_point_cls(int(t)) for t in times_us])


def _type_name(obj) -> str:
    kind = obj.tracked_object_type
    name = getattr(kind, "fullname", None) or getattr(kind, "name", str(kind))
    return str(name).lower()


def _layer_name(layer) -> str:
    return str(getattr(layer, "name", layer)).upper()


def _occupancy_polygons(occ) -> tuple[list[str], list]:
    tokens = [str(t) for t in occ.tokens]
    geoms = getattr(occ, "geometries", None)
    if geoms is None:
        geoms = getattr(occ, "_geometries", None)  # NAVSIM keeps them here; tokens may repeat
    if geoms is None:
        geoms = [occ[t] for t in tokens]
    return tokens, list(geoms)


def _box_centers_headings(
    polys: Sequence[Polygon],
    size: np.ndarray,
    steps: np.ndarray,
    cols: np.ndarray,
    first_h: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``[M, 2]`` and headings ``[M]`` of rectangle polygons, vectorised.

    Of the four axis directions of each rectangle that fit its track's ``length x width`` (a
    square fits all four), the one nearest the track's previous heading is taken, so headings
    stay continuous; the polygon, which is all the scorer uses per step, is the same for each.
    A track's first appearance takes ``first_h`` (NAVSIM reads the first-seen box).
    """
    m = len(polys)
    if m == 0:
        return np.zeros((0, 2)), np.zeros(0)
    arr = np.asarray(polys, dtype=object)
    if np.all(shapely.get_num_coordinates(arr) == 5):
        c = shapely.get_coordinates(arr).reshape(m, 5, 2)[:, :4]
    else:
        c = np.stack([np.asarray(p.exterior.coords)[:4] for p in polys])
    centers = c.mean(1)
    e1, e2 = c[:, 0] - c[:, 1], c[:, 1] - c[:, 2]
    base = np.arctan2(e1[:, 1], e1[:, 0])
    l1, l2 = np.hypot(*e1.T), np.hypot(*e2.T)
    length, width = size[cols, 0], size[cols, 1]
    even = np.abs(l1 - length) + np.abs(l2 - width)  # e1 along the heading
    odd = np.abs(l1 - width) + np.abs(l2 - length)
    fit = np.stack([even, odd, even, odd], 1)
    ok = fit <= fit.min(1, keepdims=True) + 1e-6
    cands = base[:, None] + np.arange(4) * (np.pi / 2)
    headings = np.zeros(m)
    last_h = np.full(len(first_h), np.nan)
    for step in np.unique(steps):
        rows = np.nonzero(steps == step)[0]
        k = cols[rows]
        new = np.isnan(last_h[k])
        hint = np.where(new, first_h[k], last_h[k])
        err = np.abs(wrap_angle(cands[rows] - hint[:, None]))
        err[~ok[rows]] = np.inf
        h = wrap_angle(cands[rows, np.argmin(err, 1)])
        h = np.where(new, first_h[k], h)
        headings[rows] = h
        last_h[k] = h
    return centers, headings


def _observation(obs, where: str) -> tuple[Observation, list[list[Polygon]]]:
    """Tracks over the occupancy maps, and the red-light polygons of each step."""
    n_steps = len(obs) if hasattr(type(obs), "__len__") else None
    maps = []
    i = 0
    while (n_steps is None or i < n_steps) and i < _MAX_STEPS:
        try:
            maps.append(obs[i])
        except (IndexError, AssertionError):  # the devkit asserts the index is in range
            break
        i += 1
    red_prefix = str(getattr(obs, "red_light_token", "red_light"))
    unique = dict(obs.unique_objects)
    tokens = sorted(unique)  # sorted like nothing in particular: only membership matters
    col = {t: k for k, t in enumerate(tokens)}
    n, t_n = len(tokens), len(maps)
    xy = np.zeros((t_n, n, 2))
    heading = np.zeros((t_n, n))
    vel = np.zeros((t_n, n, 2))
    present = np.zeros((t_n, n), dtype=bool)
    size = np.zeros((n, 2))
    first_h = np.zeros(n)
    types = []
    for tok in tokens:
        o = unique[tok]
        k = col[tok]
        box = o.box
        size[k] = (float(box.length), float(box.width))
        first_h[k] = float(box.center.heading)
        v = getattr(o, "velocity", None)  # StaticObject has none
        vel[:, k] = _xy(v) if v is not None else (0.0, 0.0)
        kind = _type_name(o)
        if kind not in OBJECT_TYPES:
            raise MetricCacheError(f"{where}: object {tok!r} has unknown type {kind!r}")
        types.append(kind)
    reds: list[list[Polygon]] = []
    steps, cols, polys = [], [], []
    for step, occ in enumerate(maps):
        step_reds = []
        for tok, poly in zip(*_occupancy_polygons(occ), strict=True):
            if tok.startswith(red_prefix):
                step_reds.append(poly)
            elif tok not in col:
                raise MetricCacheError(
                    f"{where}: observation step {step} has track {tok!r}, which is not in "
                    "observation.unique_objects"
                )
            else:
                steps.append(step)
                cols.append(col[tok])
                polys.append(poly)
        reds.append(step_reds)
    steps_a, cols_a = np.asarray(steps, dtype=np.int64), np.asarray(cols, dtype=np.int64)
    centers, heads = _box_centers_headings(polys, size, steps_a, cols_a, first_h)
    xy[steps_a, cols_a] = centers
    heading[steps_a, cols_a] = heads
    present[steps_a, cols_a] = True
    keep = present.any(0)
    idx = np.nonzero(keep)[0]
    observation = Observation(
        [tokens[i] for i in idx],
        [types[i] for i in idx],
        size[idx],
        xy[:, idx],
        heading[:, idx],
        vel[:, idx],
        present[:, idx],
    )
    return observation, reds


def _red_lights(reds: list[list[Polygon]]):
    """Distinct red-light polygons as pseudo lane connectors, and their per-step status."""
    ids: list[str] = []
    polys: dict[str, Polygon] = {}
    by_wkb: dict[bytes, str] = {}
    for step in reds:
        for poly in step:
            key = shapely.to_wkb(poly)
            if key not in by_wkb:
                by_wkb[key] = f"red_light:{len(ids)}"
                ids.append(by_wkb[key])
                polys[by_wkb[key]] = poly
    status = np.zeros((len(reds), len(ids)), dtype=bool)
    for t, step in enumerate(reds):
        for poly in step:
            status[t, ids.index(by_wkb[shapely.to_wkb(poly)])] = True
    return ids, polys, status


def cache_to_scene(cache, token: str, log_name: str | None = None) -> Scene:
    """A scoring :class:`Scene` from one ``MetricCache``-like object (public attributes only).

    Args:
        cache: the unpickled ``MetricCache`` (or anything with its attributes).
        token: the scene token (the cache folder's name).
        log_name: the log (``cache.log_name`` in v2; else the cache's grandparent folder).

    Returns:
        A scene with the cached GT observation, drivable map, route, centerline, and the cached
        PDM-Closed trajectory as ``reference_poses`` (``[40, 3]`` ego frame at 0.1 s). v2 caches
        also give the human future (EPDMS filter) and the logged past (HC). v1 caches have no
        human future: ``human_future`` is then zeros, which only matters for the ``human``
        planner and the v2 filter (give ``--scenes`` logs to fill it, :func:`merge_log_scene`).
    """
    where = f"metric cache {token!r}"
    try:
        ego_state = cache.ego_state
        origin = _pose(ego_state)
        dyn = _dynamics(ego_state)
        t0 = _time_us(ego_state)
        tp_cls = type(ego_state.time_point)
        # t0 too: NAVSIM interpolates the reference from its own first state (pdms.md 1.1)
        ref_states = _states_at(cache.trajectory, tp_cls, [t0 + k * 100_000 for k in range(41)])
        ref_world = np.stack([_pose(s) for s in ref_states])
        path = cache.centerline
        if hasattr(path, "discrete_path"):
            centerline = np.array([_xy(s) for s in path.discrete_path])
        else:
            centerline = np.asarray(path.linestring.coords)[:, :2]
        dm = cache.drivable_area_map
        dm_tokens, dm_geoms = _occupancy_polygons(dm)
        types = getattr(dm, "map_types", None)
        dm_types = [_layer_name(t) for t in (dm._map_types if types is None else types)]
        observation, reds = _observation(cache.observation, where)
        route = [str(r) for r in cache.route_lane_ids]
    except AttributeError as err:
        raise MetricCacheError(
            f"{where}: missing attribute ({err}); is this a NAVSIM MetricCache?"
        ) from None
    for lay in dm_types:
        MapLayer.parse(lay)
    light_ids, light_polys, light_status = _red_lights(reds)
    params = getattr(cache, "map_parameters", None)
    map_name = str(getattr(params, "map_name", None) or "metric_cache")
    map_api = CachedMapAPI(
        f"{map_name}:{token}",
        list(zip(dm_tokens, dm_types, dm_geoms, strict=True)),
        extra_layers={MapLayer.LANE_CONNECTOR.value: light_polys} if light_polys else None,
    )
    human = np.zeros((8, 3))
    human_traj = getattr(cache, "human_trajectory", None)
    if human_traj is not None:
        human = np.asarray(human_traj.poses, dtype=np.float64)[:8]
    past = past_dyn = past_t = None
    past_traj = getattr(cache, "past_human_trajectory", None)
    if past_traj is not None:
        sampled = getattr(past_traj, "get_sampled_trajectory", None)
        past_states = list(sampled()) if sampled is not None else []
        if len(past_states) != 4:  # not the 4 logged frames: sample where they should be
            past_states = _states_at(past_traj, tp_cls, [t0 + k * 500_000 for k in (-3, -2, -1, 0)])
        past = np.stack([_pose(s) for s in past_states])
        past_dyn = np.stack([_dynamics(s) for s in past_states])
        past_t = np.array([_time_us(s) for s in past_states], dtype=np.int64)
        if np.any(np.diff(past_t) <= 0):
            past_t = None
    if log_name is None:
        log_name = str(getattr(cache, "log_name", None) or Path(str(cache.file_path)).parts[-4])
    return Scene(
        token=token,
        log_name=log_name,
        map_api=map_api,
        ego=EgoInit(origin, dyn[:2], dyn[2:]),
        human_future=human,
        observation=observation,
        route_lane_ids=[*route, *light_ids],
        centerline=centerline,
        command=np.array([0, 0, 0, 1]),
        traffic_light_ids=light_ids,
        traffic_light_red=light_status if light_ids else np.zeros((41, 0), dtype=bool),
        human_past=past,
        human_past_dynamics=past_dyn,
        human_past_times_us=past_t,
        timestamp_us=t0,
        reference_poses=world_to_local_poses(ref_world[1:], origin),
        reference_interval=0.1,
        reference_start=world_to_local_poses(ref_world[:1], origin)[0],
    )


def link_previous(scenes: Sequence) -> None:
    """EPDMS EC: the token of the same log 0.45-0.55 s earlier, when the cache has it.

    Works on anything with ``token``, ``log_name``, ``timestamp_us`` and ``previous_token``.
    """
    by_log: dict[str, list[Scene]] = {}
    for s in scenes:
        by_log.setdefault(s.log_name, []).append(s)
    for group in by_log.values():
        group.sort(key=lambda s: s.timestamp_us)
        for prev, cur in zip(group, group[1:], strict=False):
            if (
                cur.previous_token is None
                and 450_000 <= cur.timestamp_us - prev.timestamp_us < 550_000
            ):
                cur.previous_token = prev.token


def _convert_chunk(items, extra_modules: tuple[str, ...]) -> list[tuple[str, object]]:
    out: list[tuple[str, object]] = []
    for token, path in items:
        try:
            obj = load_cache_object(path, extra_modules)
            log_name = getattr(obj, "log_name", None) or Path(path).parts[-4]
            out.append((token, cache_to_scene(obj, token, str(log_name))))
        except DevkitMissingError:
            raise
        except MetricCacheError as err:
            out.append((token, str(err)))
    return out


def iter_metric_cache_scenes(
    root: str | Path,
    tokens: Iterable[str] | None = None,
    *,
    extra_modules: Sequence[str] = (),
    progress: bool = True,
    workers: int = 1,
) -> Iterator[tuple[str, Scene | str]]:
    """Read and convert a cache directory token by token, in cache order.

    Yields ``(token, Scene)``, or ``(token, message)`` for a file that could not be converted;
    only a few chunks of scenes are in flight at a time, so memory stays bounded however large
    the cache. ``previous_token`` links are not set (they need the whole log; see
    :func:`load_metric_cache_scenes`). Arguments as there.
    """
    files = find_cache_files(root)
    if tokens is not None:
        wanted = set(tokens)
        files = {t: p for t, p in files.items() if t in wanted}
    items = list(files.items())
    size = max(1, min(32, len(items) // (4 * max(workers, 1))))
    chunks = [items[i : i + size] for i in range(0, len(items), size)]
    bar = tqdm(total=len(items), desc="metric cache", unit="scene", disable=not progress)
    job = partial(_convert_chunk, extra_modules=tuple(extra_modules))
    try:
        if workers > 1 and len(chunks) > 1:
            # lzma + unpickling dominate; forked workers read files in parallel. Chunks are
            # handed out a few at a time so that finished scenes never pile up in the parent.
            ctx = mp.get_context("fork")
            n_proc = min(workers, len(chunks))
            with ctx.Pool(n_proc) as pool:
                for lo in range(0, len(chunks), 4 * n_proc):
                    for out in pool.imap(job, chunks[lo : lo + 4 * n_proc]):
                        bar.update(len(out))
                        yield from out
        else:
            for chunk in chunks:
                out = job(chunk)
                bar.update(len(out))
                yield from out
    finally:
        bar.close()


def load_metric_cache_scenes(
    root: str | Path,
    tokens: Iterable[str] | None = None,
    *,
    extra_modules: Sequence[str] = (),
    progress: bool = True,
    workers: int = 1,
) -> tuple[dict[str, Scene], dict[str, str]]:
    """Read and convert a cache directory.

    Args:
        root: the cache directory.
        tokens: only these tokens (the others are not unpickled).
        extra_modules: module prefixes allowed besides ``nuplan`` / ``navsim``.
        progress: show a tqdm bar.
        workers: processes reading files in parallel (fork).

    Returns:
        ``(scenes, errors)``: ``{token: Scene}`` in cache order and ``{token: message}`` for files
        that could not be converted. A missing devkit raises :class:`DevkitMissingError` at once.
    """
    scenes: dict[str, Scene] = {}
    errors: dict[str, str] = {}
    for token, value in iter_metric_cache_scenes(
        root, tokens, extra_modules=extra_modules, progress=progress, workers=workers
    ):
        if isinstance(value, str):
            log.warning("%s", value)
            errors[token] = value
        else:
            scenes[token] = value
    link_previous(list(scenes.values()))
    return scenes, errors


def merge_log_scene(cache_scene: Scene, log_scene: Scene) -> Scene:
    """The cache scene with what a planner sees from the log (agent input, command, human future).

    The cache decides everything that is scored (observation, map, route, centerline, reference);
    the log gives the planner input and, for v1 caches, the human future and past.
    """
    import dataclasses

    has_human = bool(np.any(cache_scene.human_future))
    return dataclasses.replace(
        cache_scene,
        log_name=log_scene.log_name,
        command=log_scene.command,
        agent_input=log_scene.agent_input,
        human_future=cache_scene.human_future if has_human else log_scene.human_future,
        human_past=cache_scene.human_past
        if cache_scene.human_past is not None
        else log_scene.human_past,
        human_past_dynamics=(
            cache_scene.human_past_dynamics
            if cache_scene.human_past is not None
            else log_scene.human_past_dynamics
        ),
        human_past_times_us=(
            cache_scene.human_past_times_us
            if cache_scene.human_past is not None
            else log_scene.human_past_times_us
        ),
        previous_token=cache_scene.previous_token or log_scene.previous_token,
    )
