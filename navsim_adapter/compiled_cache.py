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
import shutil
from collections.abc import Iterable, Sequence
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import shapely

from navsim_adapter.metric_cache import (
    CachedMapAPI,
    find_cache_files,
    iter_metric_cache_scenes,
    link_previous,
    load_metric_cache_scenes,
    merge_log_scene,
)
from navsim_adapter.scene import OBJECT_TYPES, EgoInit, Observation, Scene

__all__ = [
    "COMPILED_DIR",
    "CompiledCacheError",
    "CompiledMetricCache",
    "compile_metric_cache",
    "open_compiled",
    "scenes_for_scoring",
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
#: Per-token pieces of any length, stored flat with ``<name>_off`` offsets: (trailing shape, dtype).
_RAGGED = {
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
#: One row per token.
_FIXED = {
    "ego": ((7,), np.float64),
    "timestamp_us": ((), np.int64),
    "obs_steps": ((), np.int64),
    "light_steps": ((), np.int64),
    "past_flags": ((2,), bool),
}


class _ColumnFile:
    """One column appended to a raw file piece by piece, turned into ``.npy`` at the end."""

    def __init__(self, out: Path, name: str, shape: tuple, dtype, offsets: str | None) -> None:
        self.out, self.name, self.shape, self.dtype = out, name, shape, np.dtype(dtype)
        self.offsets = offsets  # name of the offsets column, None for one row per token
        self.raw = out / f"{name}.raw"
        self.file = open(self.raw, "wb")  # closed in finish()
        self.sizes: list[int] = []

    def append(self, value) -> None:
        arr = np.ascontiguousarray(np.asarray(value).astype(self.dtype).reshape(-1, *self.shape))
        self.file.write(arr.tobytes())
        self.sizes.append(len(arr))

    def finish(self) -> dict[str, Path]:
        """Write ``<name>.npy`` (and the offsets column); returns the files by column name."""
        self.file.close()
        path = self.out / f"{self.name}.npy"
        header = {
            "descr": np.lib.format.dtype_to_descr(self.dtype),
            "fortran_order": False,
            "shape": (sum(self.sizes), *self.shape),
        }
        with open(path, "wb") as f, open(self.raw, "rb") as raw:
            np.lib.format.write_array_header_1_0(f, header)
            shutil.copyfileobj(raw, f, 1 << 20)
        self.raw.unlink()
        files = {self.name: path}
        if self.offsets is not None:
            off = np.concatenate([[0], np.cumsum(self.sizes, dtype=np.int64)]).astype(np.int64)
            files[self.offsets] = self.out / f"{self.offsets}.npy"
            np.save(files[self.offsets], off, allow_pickle=False)
        return files


class _StoreWriter:
    """Appends converted scenes to the store's columns; only the current chunk is in memory.

    Strings and polygons are de-duplicated across the whole cache (a polygon by the sha1 of
    its WKB, so the index holds digests, not geometry); ids, logs and routes are small lists.
    """

    def __init__(self, out: Path) -> None:
        self.columns = {
            name: _ColumnFile(out, name, shape, dtype, f"{name}_off")
            for name, (shape, dtype) in _RAGGED.items()
        }
        self.columns.update(
            {
                name: _ColumnFile(out, name, shape, dtype, None)
                for name, (shape, dtype) in _FIXED.items()
            }
        )
        self.columns["poly_wkb"] = _ColumnFile(out, "poly_wkb", (), np.uint8, "poly_off")
        self.strings: list[str] = []
        self._string_idx: dict[str, int] = {}
        self._poly_idx: dict[bytes, int] = {}
        self.meta: dict[str, list] = {"token": [], "log_name": [], "map_name": [], "route": []}
        self.links: list[SimpleNamespace] = []  # what previous-token linking needs, per token

    def _sid(self, text: str) -> int:
        if text not in self._string_idx:
            self._string_idx[text] = len(self.strings)
            self.strings.append(text)
        return self._string_idx[text]

    def _pid(self, geom) -> int:
        wkb = shapely.to_wkb(geom)
        key = hashlib.sha1(wkb).digest()
        if key not in self._poly_idx:
            self._poly_idx[key] = len(self._poly_idx)
            self.columns["poly_wkb"].append(np.frombuffer(wkb, dtype=np.uint8))
        return self._poly_idx[key]

    def add(self, s: Scene) -> None:
        if not isinstance(s.map_api, CachedMapAPI):
            raise TypeError(f"scene {s.token!r}: only metric-cache scenes can be compiled")
        if s.reference_start is None or s.reference_poses is None:
            raise TypeError(f"scene {s.token!r}: a metric-cache scene has its reference and start")
        o = s.observation
        # A cache holds each track's first-seen velocity only (the scene repeats it per step).
        if not np.array_equal(o.velocity, np.broadcast_to(o.velocity[:1], o.velocity.shape)):
            raise TypeError(f"scene {s.token!r}: per-step velocities are not a metric cache's")
        add = lambda name, value: self.columns[name].append(value)  # noqa: E731
        self.meta["token"].append(s.token)
        self.meta["log_name"].append(s.log_name)
        self.meta["map_name"].append(s.map_api.name)
        self.meta["route"].append(list(s.route_lane_ids))
        self.links.append(
            SimpleNamespace(
                token=s.token,
                log_name=s.log_name,
                timestamp_us=s.timestamp_us,
                previous_token=s.previous_token,
            )
        )
        add("ego", np.r_[s.ego.pose, s.ego.velocity, s.ego.acceleration])
        add("timestamp_us", s.timestamp_us)
        add("reference", s.reference_poses)
        add("reference_start", [s.reference_start])
        add("human_future", s.human_future)
        add("centerline", s.centerline[:, :2])
        has_past = s.human_past is not None
        has_t = s.human_past_times_us is not None
        add("past_flags", [has_past, has_t])
        add("human_past", s.human_past if has_past else np.zeros((0, 3)))
        add("human_past_dyn", s.human_past_dynamics if has_past else np.zeros((0, 4)))
        add("human_past_t", s.human_past_times_us if has_t else np.zeros(0, np.int64))
        add("obs_steps", o.num_steps)
        add("track_token", [self._sid(t) for t in o.tokens])
        add("track_type", [OBJECT_TYPES.index(t) for t in o.types])
        add("track_size", o.size.reshape(-1, 2))
        # Per-step values only where the track is present (T-major within each track).
        pres = o.present.T  # [N, T]
        add("track_present", pres.reshape(-1))
        add("track_xy", o.xy.transpose(1, 0, 2)[pres])
        add("track_heading", o.heading.T[pres])
        add("track_velocity", o.velocity[0].reshape(-1, 2))
        rows = s.map_api._rows
        add("row_id", [self._sid(i) for i, _, _ in rows])
        add("row_type", [_LAYERS.index(t) for _, t, _ in rows])
        add("row_poly", [self._pid(p) for _, _, p in rows])
        lights = list(s.traffic_light_ids)
        add("light_id", [self._sid(i) for i in lights])
        add("light_poly", [self._pid(s.map_api.get_polygon(i, "LANE_CONNECTOR")) for i in lights])
        add("light_steps", len(s.traffic_light_red))
        add("light_red", s.traffic_light_red.reshape(-1))

    def finish(self) -> tuple[dict[str, Path], dict]:
        """Close every column; the files by column name and the strings / meta record."""
        files: dict[str, Path] = {}
        for column in self.columns.values():
            files.update(column.finish())
        link_previous(self.links)  # EC pairs need the whole log, so they are linked at the end
        meta = dict(self.meta)
        meta["previous_token"] = [r.previous_token for r in self.links]
        meta["strings"] = self.strings
        return files, meta


def compile_metric_cache(
    cache_dir: str | Path,
    out_dir: str | Path | None = None,
    *,
    extra_modules: Sequence[str] = (),
    workers: int = 1,
    progress: bool = True,
) -> Path:
    """Decode every token of ``cache_dir`` once and write the compiled store.

    The scenes are streamed into the columns as they are decoded (at most a few chunks of
    scenes in memory, whatever the cache's size).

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
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.json"
    manifest_path.unlink(missing_ok=True)  # an interrupted compile leaves no valid store
    writer = _StoreWriter(out)
    errors: dict[str, str] = {}
    for token, value in iter_metric_cache_scenes(
        root, extra_modules=extra_modules, progress=progress, workers=workers
    ):
        if isinstance(value, str):
            log.warning("%s", value)
            errors[token] = value
        else:
            writer.add(value)
    column_files, strings = writer.finish()
    columns = {
        name: {"file": path.name, "sha256": _sha256(path)} for name, path in column_files.items()
    }
    (out / "strings.json").write_text(json.dumps(strings))
    manifest = {
        "format": FORMAT,
        "tokens": len(strings["token"]),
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


# -- what `bevad score --metric-cache` scores: the compiled store if intact, else the pickles --
def _cached_scenes(cache_dir, wanted, extra_modules, progress, workers, notes: list[str]):
    """Scenes from the compiled store when it is intact and up to date, else from the pickles.

    A damaged or stale store is refused with a note naming the reason (and the file).
    """
    try:
        store = open_compiled(cache_dir)
    except CompiledCacheError as err:
        notes.append(f"compiled cache not used: {err}; reading the cache pickles instead")
        store = None
    if store is not None:
        scenes = store.scenes(wanted)
        log.info("metric cache: %d scenes from the compiled store %s", len(scenes), store.path)
        keep = None if wanted is None else set(wanted)
        errors = {t: e for t, e in store.errors.items() if keep is None or t in keep}
        return scenes, errors
    return load_metric_cache_scenes(
        cache_dir, wanted, extra_modules=extra_modules, progress=progress, workers=workers
    )


def scenes_for_scoring(
    cache_dir: str | Path,
    log_scenes: Sequence[Scene] | None = None,
    extra_modules: Sequence[str] = (),
    *,
    progress: bool = True,
    workers: int = 1,
) -> tuple[list[Scene], list[str]]:
    """The scenes ``bevad score --metric-cache`` scores, and notes on the token sets.

    With ``log_scenes`` (a planner on OpenScene logs), only tokens present in both the logs and
    the cache are scored, in log order, as ``run_pdm_score.py`` does; the others are reported,
    not fatal. Without, every cached token is scored (a submission then gives the plans).

    Returns:
        ``(scenes, notes)``; the notes name missing / unused tokens and unreadable cache files.
    """
    wanted = None if log_scenes is None else [s.token for s in log_scenes]
    notes: list[str] = []
    cached, errors = _cached_scenes(cache_dir, wanted, extra_modules, progress, workers, notes)
    if errors:
        notes.append(
            f"{len(errors)} cache files could not be read, skipped: {dict(list(errors.items())[:5])}"
        )
    if log_scenes is None:
        no_human = [t for t, sc in cached.items() if not np.any(sc.human_future)]
        if no_human:
            notes.append(
                f"{len(no_human)} cached tokens have no human future (v1.1 caches); v1.1 PDMS "
                "does not need it, EPDMS's human filter does: give --scenes logs or "
                "--no-human-filter for --version v2"
            )
        for note in notes:
            log.warning("%s", note)
        return list(cached.values()), notes
    all_cached = set(find_cache_files(cache_dir))
    missing = [s.token for s in log_scenes if s.token not in all_cached]
    unused = sorted(all_cached - {s.token for s in log_scenes})
    if missing:
        notes.append(f"{len(missing)} scene tokens have no metric cache, skipped: {missing[:10]}")
    if unused:
        notes.append(f"{len(unused)} cached tokens are not in the scenes, unused: {unused[:10]}")
    for note in notes:
        log.warning("%s", note)
    scenes = [merge_log_scene(cached[s.token], s) for s in log_scenes if s.token in cached]
    return scenes, notes
