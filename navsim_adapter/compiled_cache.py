"""Compiled metric caches: a metric-cache directory decoded once into memmapped numpy columns.

Reading an official cache means one lzma pickle of nuPlan objects per token, decoded and
converted (:mod:`navsim_adapter.metric_cache`) at some 25 tokens/s: ten times slower than
scoring. :func:`compile_metric_cache` does that once and writes what the converted scenes
hold into ``<cache>/compiled/``: ``.npy`` columns (flat arrays with per-token offsets, map
polygons as de-duplicated WKB), a ``strings.json`` of ids, and a ``manifest.json`` with the
format version, every column's sha256 and the source files' sha256, size and mtime.

:func:`open_compiled` gives a :class:`CompiledMetricCache` only if the store is complete, every
column matches its checksum (else :class:`CompiledCacheError` naming the damaged file) and the
cache directory still holds exactly the compiled files with their sizes and mtimes;
``scenes_for_scoring`` (``bevad score --metric-cache``) then reads scenes from it, and from the
source otherwise. Scenes from the store equal those converted from the pickles, so scores are
identical (``tests/navsim_adapter/test_compiled_cache.py``).

Examples:
    >>> import tempfile
    >>> open_compiled(tempfile.mkdtemp()) is None  # nothing compiled there
    True
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import shapely

from navsim_adapter.metric_cache import (
    CachedMapAPI,
    find_cache_files,
    load_metric_cache_scenes,
)
from navsim_adapter.scene import OBJECT_TYPES, EgoInit, Observation, Scene

__all__ = [
    "COMPILED_DIR",
    "CompiledCacheError",
    "CompiledMetricCache",
    "compile_metric_cache",
    "open_compiled",
]

log = logging.getLogger(__name__)

COMPILED_DIR = "compiled"
FORMAT = "bevad-compiled-metric-cache/1"
_LAYERS = ("ROADBLOCK", "ROADBLOCK_CONNECTOR", "LANE", "LANE_CONNECTOR", "INTERSECTION",
           "CARPARK_AREA", "CROSSWALK", "STOP_LINE", "WALKWAYS")  # fmt: skip


class CompiledCacheError(ValueError):
    """A compiled store that cannot be used (damaged, incomplete, other format); names the file."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _source_entries(root: Path, files: dict[str, Path], with_hash: bool) -> dict[str, list]:
    out = {}
    for token, path in files.items():
        st = path.stat()
        rel = str(path.relative_to(root)) if path.is_relative_to(root) else str(path)
        out[token] = [rel, st.st_size, st.st_mtime_ns] + ([_sha256(path)] if with_hash else [])
    return out


# -- writing ---------------------------------------------------------------------------------
class _Columns:
    """Per-token pieces appended to flat lists, with offsets."""

    def __init__(self) -> None:
        self.cols: dict[str, list] = {}

    def add(self, name: str, value) -> None:
        self.cols.setdefault(name, []).append(np.asarray(value))

    def flat(self, name: str, empty_shape, dtype) -> tuple[np.ndarray, np.ndarray]:
        parts = self.cols.get(name, [])
        sizes = [len(p) for p in parts]
        off = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        data = np.concatenate(parts) if parts and off[-1] else np.zeros((0, *empty_shape))
        return data.astype(dtype).reshape(-1, *empty_shape), off


def _scene_columns(scenes: Sequence[Scene]) -> tuple[dict[str, np.ndarray], dict]:
    c = _Columns()
    strings: list[str] = []
    string_idx: dict[str, int] = {}
    polys: list[bytes] = []
    poly_idx: dict[bytes, int] = {}

    def sid(s: str) -> int:
        if s not in string_idx:
            string_idx[s] = len(strings)
            strings.append(s)
        return string_idx[s]

    def pid(geom) -> int:
        wkb = shapely.to_wkb(geom)
        if wkb not in poly_idx:
            poly_idx[wkb] = len(polys)
            polys.append(wkb)
        return poly_idx[wkb]

    meta = {"token": [], "log_name": [], "previous_token": [], "map_name": [], "route": []}
    ego, ts, obs_steps, light_steps = [], [], [], []
    past_flags = []
    for s in scenes:
        if not isinstance(s.map_api, CachedMapAPI):
            raise TypeError(f"scene {s.token!r}: only metric-cache scenes can be compiled")
        meta["token"].append(s.token)
        meta["log_name"].append(s.log_name)
        meta["previous_token"].append(s.previous_token)
        meta["map_name"].append(s.map_api.name)
        meta["route"].append(list(s.route_lane_ids))
        ego.append(np.r_[s.ego.pose, s.ego.velocity, s.ego.acceleration])
        ts.append(s.timestamp_us)
        c.add("reference", s.reference_poses)
        if s.reference_start is None or s.reference_poses is None:
            raise TypeError(f"scene {s.token!r}: a metric-cache scene has its reference and start")
        c.add("reference_start", [s.reference_start])
        c.add("human_future", s.human_future)
        c.add("centerline", s.centerline[:, :2])
        has_past = s.human_past is not None
        has_t = s.human_past_times_us is not None
        past_flags.append((has_past, has_t))
        c.add("human_past", s.human_past if has_past else np.zeros((0, 3)))
        c.add("human_past_dyn", s.human_past_dynamics if has_past else np.zeros((0, 4)))
        c.add("human_past_t", s.human_past_times_us if has_t else np.zeros(0, np.int64))
        o = s.observation
        obs_steps.append(o.num_steps)
        c.add("track_token", [sid(t) for t in o.tokens])
        c.add("track_type", [OBJECT_TYPES.index(t) for t in o.types])
        c.add("track_size", o.size.reshape(-1, 2))
        # Per-step values only where the track is present (T-major within each track).
        pres = o.present.T  # [N, T]
        c.add("track_present", pres.reshape(-1))
        c.add("track_xy", o.xy.transpose(1, 0, 2)[pres])
        c.add("track_heading", o.heading.T[pres])
        # A cache holds each track's first-seen velocity only (the scene repeats it per step).
        if not np.array_equal(o.velocity, np.broadcast_to(o.velocity[:1], o.velocity.shape)):
            raise TypeError(f"scene {s.token!r}: per-step velocities are not a metric cache's")
        c.add("track_velocity", o.velocity[0].reshape(-1, 2))
        rows = s.map_api._rows
        c.add("row_id", [sid(i) for i, _, _ in rows])
        c.add("row_type", [_LAYERS.index(t) for _, t, _ in rows])
        c.add("row_poly", [pid(p) for _, _, p in rows])
        lights = list(s.traffic_light_ids)
        c.add("light_id", [sid(i) for i in lights])
        c.add("light_poly", [pid(s.map_api.get_polygon(i, "LANE_CONNECTOR")) for i in lights])
        light_steps.append(len(s.traffic_light_red))
        c.add("light_red", s.traffic_light_red.reshape(-1))
    arrays: dict[str, np.ndarray] = {
        "ego": np.asarray(ego, dtype=np.float64).reshape(-1, 7),
        "timestamp_us": np.asarray(ts, dtype=np.int64),
        "obs_steps": np.asarray(obs_steps, dtype=np.int64),
        "light_steps": np.asarray(light_steps, dtype=np.int64),
        "past_flags": np.asarray(past_flags, dtype=bool).reshape(-1, 2),
    }
    specs = {
        "reference": ((3,), np.float64),
        "reference_start": ((3,), np.float64),
        "human_future": ((3,), np.float64),
        "centerline": ((2,), np.float64),
        "human_past": ((3,), np.float64),
        "human_past_dyn": ((4,), np.float64),
        "human_past_t": ((), np.int64),
        "track_token": ((), np.int64),
        "track_type": ((), np.int8),
        "track_size": ((2,), np.float64),
        "track_present": ((), bool),
        "track_xy": ((2,), np.float64),
        "track_heading": ((), np.float64),
        "track_velocity": ((2,), np.float64),
        "row_id": ((), np.int64),
        "row_type": ((), np.int8),
        "row_poly": ((), np.int64),
        "light_id": ((), np.int64),
        "light_poly": ((), np.int64),
        "light_red": ((), bool),
    }
    for name, (shape, dtype) in specs.items():
        arrays[name], arrays[f"{name}_off"] = c.flat(name, shape, dtype)
    arrays["poly_off"] = np.concatenate([[0], np.cumsum([len(p) for p in polys])]).astype(np.int64)
    arrays["poly_wkb"] = np.frombuffer(b"".join(polys), dtype=np.uint8)
    meta["strings"] = strings
    return arrays, meta


def compile_metric_cache(
    cache_dir: str | Path,
    out_dir: str | Path | None = None,
    *,
    extra_modules: Sequence[str] = (),
    workers: int = 1,
    progress: bool = True,
) -> Path:
    """Decode every token of ``cache_dir`` once and write the compiled store.

    Args:
        cache_dir: an official metric-cache directory.
        out_dir: where to write (default ``<cache_dir>/compiled``, where scoring looks).
        extra_modules: module prefixes allowed in the pickles besides ``nuplan`` / ``navsim``.
        workers: processes decoding the pickles.
        progress: show a progress bar.

    Returns:
        The store's directory. Tokens that could not be converted are listed in the manifest's
        ``errors`` and reported again when scoring from the store.
    """
    root = Path(cache_dir)
    out = Path(out_dir) if out_dir is not None else root / COMPILED_DIR
    files = find_cache_files(root)
    source = _source_entries(root, files, with_hash=True)
    scenes, errors = load_metric_cache_scenes(
        root, extra_modules=extra_modules, progress=progress, workers=workers
    )
    arrays, strings = _scene_columns(list(scenes.values()))
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.json"
    manifest_path.unlink(missing_ok=True)  # an interrupted compile leaves no valid store
    columns = {}
    for name, arr in arrays.items():
        path = out / f"{name}.npy"
        np.save(path, np.ascontiguousarray(arr), allow_pickle=False)
        columns[name] = {"file": path.name, "sha256": _sha256(path)}
    (out / "strings.json").write_text(json.dumps(strings))
    manifest = {
        "format": FORMAT,
        "tokens": len(scenes),
        "columns": columns,
        "strings": {"file": "strings.json", "sha256": _sha256(out / "strings.json")},
        "source": {"root": str(root.resolve()), "files": source},
        "errors": errors,
    }
    manifest_path.write_text(json.dumps(manifest))
    return out


# -- reading ---------------------------------------------------------------------------------
class CompiledMetricCache:
    """A checked compiled store; :meth:`scenes` rebuilds the converted scenes from its columns."""

    def __init__(self, path: Path, manifest: dict, arrays: dict[str, np.ndarray], meta: dict):
        self.path = path
        self.errors: dict[str, str] = dict(manifest.get("errors", {}))
        self._a = arrays
        self._m = meta
        self.tokens: list[str] = list(meta["token"])
        self._index = {t: i for i, t in enumerate(self.tokens)}
        self._polys: dict[int, object] = {}

    def _span(self, name: str, i: int) -> np.ndarray:
        off = self._a[f"{name}_off"]
        return self._a[name][off[i] : off[i + 1]]

    def _poly(self, k: int):
        if k not in self._polys:
            off = self._a["poly_off"]
            self._polys[k] = shapely.from_wkb(self._a["poly_wkb"][off[k] : off[k + 1]].tobytes())
        return self._polys[k]

    def scene(self, token: str) -> Scene:
        i = self._index[token]
        a, m, strings = self._a, self._m, self._m["strings"]
        ego = np.array(a["ego"][i])
        steps = int(a["obs_steps"][i])
        size = np.array(self._span("track_size", i))
        n = len(size)
        present = np.array(self._span("track_present", i)).reshape(n, steps)
        xy, heading = np.zeros((n, steps, 2)), np.zeros((n, steps))
        vel = np.repeat(np.array(self._span("track_velocity", i))[:, None], steps, axis=1)
        xy[present] = self._span("track_xy", i)
        heading[present] = self._span("track_heading", i)
        obs = Observation(
            [strings[k] for k in self._span("track_token", i)],
            [OBJECT_TYPES[k] for k in self._span("track_type", i)],
            size,
            xy.transpose(1, 0, 2),
            heading.T,
            vel.transpose(1, 0, 2),
            present.T.copy(),
        )
        rows = [
            (strings[r], _LAYERS[t], self._poly(int(p)))
            for r, t, p in zip(
                self._span("row_id", i),
                self._span("row_type", i),
                self._span("row_poly", i),
                strict=True,
            )
        ]
        lights = [strings[k] for k in self._span("light_id", i)]
        light_polys = {
            lid: self._poly(int(p))
            for lid, p in zip(lights, self._span("light_poly", i), strict=True)
        }
        map_api = CachedMapAPI(
            m["map_name"][i],
            rows,
            extra_layers={"LANE_CONNECTOR": light_polys} if light_polys else None,
        )
        red = np.array(self._span("light_red", i)).reshape(int(a["light_steps"][i]), len(lights))
        has_past, has_t = (bool(x) for x in a["past_flags"][i])
        return Scene(
            token=token,
            log_name=m["log_name"][i],
            map_api=map_api,
            ego=EgoInit(ego[:3], ego[3:5], ego[5:7]),
            human_future=np.array(self._span("human_future", i)),
            observation=obs,
            route_lane_ids=list(m["route"][i]),
            centerline=np.array(self._span("centerline", i)),
            command=np.array([0, 0, 0, 1]),
            traffic_light_ids=lights,
            traffic_light_red=red,
            human_past=np.array(self._span("human_past", i)) if has_past else None,
            human_past_dynamics=np.array(self._span("human_past_dyn", i)) if has_past else None,
            human_past_times_us=np.array(self._span("human_past_t", i)) if has_t else None,
            timestamp_us=int(a["timestamp_us"][i]),
            previous_token=m["previous_token"][i],
            reference_poses=np.array(self._span("reference", i)),
            reference_interval=0.1,
            reference_start=np.array(self._span("reference_start", i))[0],
        )

    def scenes(self, tokens: Iterable[str] | None = None) -> dict[str, Scene]:
        """``{token: Scene}`` in store order (only ``tokens`` that the store has, if given)."""
        wanted = None if tokens is None else set(tokens)
        return {t: self.scene(t) for t in self.tokens if wanted is None or t in wanted}


def open_compiled(cache_dir: str | Path, store: str | Path | None = None):
    """The compiled store of ``cache_dir`` if present, intact and up to date, else None.

    Raises:
        CompiledCacheError: the store exists but is damaged (a column or the manifest missing,
            unreadable or not matching its checksum), of another format, or out of date with
            the cache directory; the message names the file or what changed.
    """
    root = Path(cache_dir)
    path = Path(store) if store is not None else root / COMPILED_DIR
    manifest_path = path / "manifest.json"
    if not path.is_dir():
        return None
    if not manifest_path.is_file():
        raise CompiledCacheError(f"{manifest_path} is missing (an unfinished compile?)")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, ValueError) as err:
        raise CompiledCacheError(f"{manifest_path} is not readable JSON ({err})") from None
    if manifest.get("format") != FORMAT:
        raise CompiledCacheError(
            f"{manifest_path}: format {manifest.get('format')!r}, want {FORMAT!r}"
        )
    arrays = {}
    for name, col in manifest["columns"].items():
        file = path / col["file"]
        if not file.is_file() or _sha256(file) != col["sha256"]:
            raise CompiledCacheError(f"{file} is damaged or missing (checksum mismatch)")
        try:
            arrays[name] = np.load(file, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as err:
            raise CompiledCacheError(f"{file} is not a readable .npy column ({err})") from None
    strings_file = path / manifest["strings"]["file"]
    if not strings_file.is_file() or _sha256(strings_file) != manifest["strings"]["sha256"]:
        raise CompiledCacheError(f"{strings_file} is damaged or missing (checksum mismatch)")
    meta = json.loads(strings_file.read_text())
    current = _source_entries(root, find_cache_files(root), with_hash=False)
    compiled = {t: e[:3] for t, e in manifest["source"]["files"].items()}
    if current != compiled:
        changed = sorted(set(current) ^ set(compiled)) + sorted(
            t for t in set(current) & set(compiled) if current[t] != compiled[t]
        )
        raise CompiledCacheError(
            f"{path} is out of date with {root}: {len(changed)} cache files added, removed or "
            f"changed since it was compiled (e.g. {changed[:3]}); re-run "
            "`bevad compile-metric-cache`"
        )
    return CompiledMetricCache(path, manifest, arrays, meta)
