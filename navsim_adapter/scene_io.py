"""Save and load scenes (``*.scenes.pkl``), and load scenes from any supported source.

A scene file is a pickle of plain types (numpy arrays, lists, dicts, WKB bytes for the map),
read back with the restricted unpickler, so a scene file from elsewhere cannot run code. Maps are
stored once per file however many scenes share them.

Examples:
    >>> import tempfile, pathlib
    >>> from navsim_adapter.testing import straight_scene, agent
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "x.scenes.pkl"
    >>> _ = save_scenes([straight_scene(agents=[agent("car", x=9.0)])], path)
    >>> [s.token for s in load_scenes([path])]
    ['scene_0']
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import multiprocessing as mp
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from navsim_adapter import safe_pickle
from navsim_adapter.map_api import MapAPI
from navsim_adapter.plugins import SCENE_READERS, load_entry_points
from navsim_adapter.scene import AgentInput, EgoInit, Observation, Scene, SceneError

__all__ = [
    "SCENE_FILE_SUFFIX",
    "load_scenes",
    "register_scene_reader",
    "save_scenes",
    "scene_from_dict",
    "scene_reader",
    "scene_to_dict",
]

log = logging.getLogger(__name__)

SCENE_FILE_SUFFIX = ".scenes.pkl"
SCENE_FILE_VERSION = 1

#: ``suffix -> reader(path, *, stride, cameras) -> list[Scene]`` registered in this process; the
#: ``bevad.scene_readers`` entry points are looked up for the suffixes not registered here.
_SCENE_READERS: dict[str, Callable[..., list[Scene]]] = {}


def register_scene_reader(suffix: str, reader: Callable[..., list[Scene]]) -> Callable:
    """Read files ending in ``suffix`` (e.g. ``".mcap"``) with ``reader``. Returns the reader."""
    _SCENE_READERS[suffix.lstrip(".")] = reader
    return reader


def scene_reader(suffix: str) -> Callable[..., list[Scene]]:
    """The reader of ``suffix`` files: registered here, else a ``bevad.scene_readers`` entry point.

    World logs (``.mcap``) are read by bevad (``bevad.navsim_scenes.scenes_from_log``), which
    declares that entry point; navsim_adapter itself never imports the world.
    """
    name = suffix.lstrip(".")
    if name not in _SCENE_READERS:
        found = load_entry_points(SCENE_READERS)
        if name not in found:
            raise SceneError(
                f"no scene reader for .{name} files: none is registered "
                f"(navsim_adapter.scene_io.register_scene_reader) and no {SCENE_READERS!r} entry "
                f"point is named {name!r} (found: {sorted(found) or 'none'}); world logs are read "
                "by bevad: reinstall it (pip install -e .) if its entry points are missing"
            )
        _SCENE_READERS[name] = found[name]  # type: ignore[assignment]
    return _SCENE_READERS[name]


def scene_to_dict(scene: Scene) -> dict:
    """Plain-type form of a scene; the map is referenced by name."""
    out = {f.name: getattr(scene, f.name) for f in dataclasses.fields(scene)}
    out["map_api"] = scene.map_api.name
    out["ego"] = dataclasses.asdict(scene.ego)
    out["observation"] = dataclasses.asdict(scene.observation)
    ai = scene.agent_input
    out["agent_input"] = None if ai is None else {**dataclasses.asdict(ai), "cameras": None}
    return out


def scene_from_dict(data: dict, maps: dict[str, MapAPI]) -> Scene:
    data = dict(data)
    name = data["map_api"]
    if name not in maps:
        raise SceneError(
            f"scene {data.get('token')!r} refers to map {name!r}, which the file lacks"
        )
    data["map_api"] = maps[name]
    data["ego"] = EgoInit(**data["ego"])
    data["observation"] = Observation(**data["observation"])
    if data.get("agent_input") is not None:
        data["agent_input"] = AgentInput(**data["agent_input"])
    return Scene(**data)


def save_scenes(scenes: Sequence[Scene], path: str | Path) -> Path:
    """Write scenes (without camera images) to ``path``."""
    maps = {s.map_api.name: s.map_api for s in scenes}
    body = {
        "version": SCENE_FILE_VERSION,
        "maps": {k: m.to_dict() for k, m in maps.items()},
        "scenes": [scene_to_dict(s) for s in scenes],
    }
    return safe_pickle.dump(body, path)


def _load_scene_file(path: Path) -> list[Scene]:
    body = safe_pickle.load(path)
    if not isinstance(body, dict) or body.get("version") != SCENE_FILE_VERSION:
        raise SceneError(f"{path}: not a bevad scene file (version {SCENE_FILE_VERSION} expected)")
    maps = {k: MapAPI.from_dict(v) for k, v in body["maps"].items()}
    return [scene_from_dict(d, maps) for d in body["scenes"]]


def _expand(paths: Iterable[str | Path]) -> list[Path]:
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(q for q in p.rglob("*") if q.suffix in (".mcap", ".pkl") and q.is_file())
            if not found:
                raise FileNotFoundError(
                    f"{p}: no .mcap logs, OpenScene .pkl logs or scene files in it"
                )
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise FileNotFoundError(f"scene source not found: {p}")
    return out


def _read_world_log(path: Path, *, stride: int, cameras: bool) -> list[Scene]:
    return scene_reader(".mcap")(path, stride=stride, cameras=cameras)


def world_log_reader(*, stride: int = 5, cameras: bool = False) -> Callable[[Path], list[Scene]]:
    """``read(path) -> scenes`` of one world log, as :func:`load_scenes` reads it (picklable)."""
    return functools.partial(_read_world_log, stride=stride, cameras=cameras)


def world_logs_only(paths: Iterable[str | Path]) -> list[Path] | None:
    """The files of ``paths`` if every one is a world log (``.mcap``) with its own log name
    (file stem), else None: then each log's scenes can be read and scored apart
    (:func:`navsim_adapter.runner.score_logs`)."""
    files = _expand(paths)
    stems = [p.stem for p in files]
    if any(p.suffix != ".mcap" for p in files) or len(set(stems)) != len(stems):
        return None
    return files


def load_scenes(
    paths: Iterable[str | Path],
    *,
    stride: int = 5,
    map_provider=None,
    cameras: bool = False,
    workers: int = 1,
) -> list[Scene]:
    """Scenes from world logs (``.mcap``), scene files (``.scenes.pkl``) or OpenScene logs (``.pkl``).

    Args:
        paths: files or directories (searched recursively).
        stride: world logs: frames between scene starts (5 = 0.5 s).
        map_provider: OpenScene logs: ``map_location -> MapAPI`` (see
            :func:`navsim_adapter.openscene.nuplan_map_provider`).
        cameras: world logs: keep the decoded images and calibration in the agent input (for
            camera planners, ``Planner.requires_cameras``).
        workers: world logs are read by this many processes, one log per task (decoding a log
            costs ~50x pickling its scenes back, and the parent would otherwise read them all
            while the scoring pool waits).

    Returns:
        Every scene, in file order.
    """
    files = list(_expand(paths))
    logs = [p for p in files if p.suffix == ".mcap"]
    read = world_log_reader(stride=stride, cameras=cameras)
    if workers > 1 and len(logs) > 1:
        # the largest logs first, so that no worker is left decoding a long one alone at the end
        big_first = sorted(logs, key=lambda p: -p.stat().st_size)
        with mp.get_context("fork").Pool(min(workers, len(logs))) as pool:
            world = dict(zip(big_first, pool.imap(read, big_first), strict=True))
    else:
        world = {}
    scenes: list[Scene] = []
    for path in files:
        if path.suffix == ".mcap":
            scenes.extend(world[path] if path in world else read(path))
        elif path.name.endswith(SCENE_FILE_SUFFIX):
            scenes.extend(_load_scene_file(path))
        else:
            from navsim_adapter.openscene import scenes_from_openscene_log

            scenes.extend(scenes_from_openscene_log(path, map_provider=map_provider))
    tokens = [s.token for s in scenes]
    if len(set(tokens)) != len(tokens):
        dup = sorted({t for t in tokens if tokens.count(t) > 1})[:5]
        raise SceneError(f"duplicate scene tokens {dup}: a source was given twice?")
    log.info("loaded %d scenes", len(scenes))
    return scenes
