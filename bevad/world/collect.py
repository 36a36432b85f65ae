"""``bevad collect``: run scenario episodes with the privileged expert and log each as one MCAP file.

    bevad collect --out logs/ --episodes 8 --seed 0
    bevad collect --out logs/ --split train_250 --workers 2
    bevad collect --out logs/ --episodes 4 --scenario RedLight --scenario StopSign --height 256 --width 512

Each episode ``i`` gets its own seed (from ``--seed`` and ``i``) and the fixed name
``episode_<i>.mcap``, so a run can be stopped and started again: complete logs are skipped (never
overwritten), partial ``*.mcap.partial`` files are removed, and the files that result are byte for
byte those of an uninterrupted run. Episodes run in a process pool (``--workers``), or on Ray
(``--backend ray``, ``pip install 'bevad[ray]'``): a local Ray instance with ``--workers`` CPUs,
or an existing cluster given by ``--ray-address`` or ``RAY_ADDRESS``. A Ray task ships only its
episode's plan (the source and settings are put in the object store once) and writes its log
under ``--out`` itself, so on a multi-node cluster ``--out`` must be a shared filesystem. A task
whose worker dies is retried (``--ray-retries``); it rewrites its own ``.partial`` file, so the
log is the same as if nothing had happened. At the end a table gives episodes, frames and
expert success per scenario.

An episode that raises does not end the run: its partial log is removed, the failure (scenario,
map, seed, error and traceback) goes to ``failures.jsonl`` in the output directory and to the
summary, the other episodes still run, and the command exits with status 1 naming the failed
episodes. Running the same command again retries exactly those (they have no log yet).

Where the episodes come from is an :class:`EpisodeSource`: :class:`WorldSource` runs the built-in
world (scenario sampler, traffic, expert); tests and benchmarks use a synthetic source.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from tqdm.auto import tqdm

from bevad.logs.reader import LogError, LogReader
from bevad.logs.records import CameraSpec, EpisodeInfo, Frame, StaticScene
from bevad.logs.writer import LogWriter
from bevad.pools import run_jobs, worker_context
from bevad.ray_cluster import RayUnavailableError, connect_ray
from bevad.world.render import RenderConfig, Renderer
from bevad.world.rig import RigConfig, build_rig

if TYPE_CHECKING:
    from bevad.world.sim import WorldConfig

__all__ = [
    "CollectConfig",
    "CollectError",
    "CollectResult",
    "Episode",
    "EpisodeSource",
    "EpisodeFailure",
    "EpisodeTask",
    "WorldSource",
    "add_parser",
    "collect",
    "episode_path",
    "episode_seed",
    "format_summary",
    "longest_first",
    "run",
]

log = logging.getLogger(__name__)

BACKENDS = ("process", "ray")
FAILURES_FILE = "failures.jsonl"  # one JSON line per failed episode of the latest run


class CollectError(ValueError):
    """Bad collection settings or an output directory in a state we will not touch."""


@dataclass(frozen=True)
class EpisodeTask:
    """One episode to collect: its index in the run, its seed, and what the source planned."""

    index: int
    seed: int
    scenario: str = ""
    spec: Any = None  # the source's own description (route + scenario parameters), picklable
    expert: dict[str, Any] | None = (
        None  # ExpertConfig fields a versioned suite pins (None: today's)
    )


@dataclass
class Episode:
    """What a source hands the logger: facts, the map and the frames (images not yet drawn).

    The logged outcome is ``outcome()`` when given (called after the last logged frame, also when
    ``max_frames`` cuts the episode short), else ``info.outcome``.
    """

    info: EpisodeInfo
    map_dict: dict | None
    scene: StaticScene
    frames: Iterable[Frame]
    outcome: Callable[[], dict] | None = None  # the outcome once the frames are consumed (or cut)


class EpisodeSource(Protocol):
    """Plans and simulates episodes (must be picklable for worker processes)."""

    def plan(
        self, episodes: int | None, split: str | None, seed: int, scenarios: Sequence[str] | None
    ) -> list[EpisodeTask]:
        """The run's episodes, in order, with per-episode seeds."""
        ...

    def run(self, task: EpisodeTask, cameras: list[CameraSpec]) -> Episode:
        """Simulate one planned episode recorded by ``cameras``."""
        ...


@dataclass
class CollectConfig:
    """Settings of one collection run.

    Args:
        out: output directory (created).
        episodes: number of episodes; or give ``split``.
        split: a named split of the scenario sampler instead of a count.
        seed: run seed; episode ``i`` uses :func:`episode_seed` ``(seed, i)``.
        scenarios: only these scenario types (None: all).
        width: image width of every camera.
        height: image height.
        workers: worker processes (1 runs in this process).
        backend: ``process`` (concurrent.futures) or ``ray``.
        ray_address: an existing Ray cluster (``auto``, ``ray://host:10001``, ...); None starts
            a local instance with ``workers`` CPUs unless ``RAY_ADDRESS`` is set.
        ray_retries: how often Ray reruns an episode whose worker died.
        jpeg_quality: JPEG quality of the logged images.
        compression: MCAP chunk compression (``zstd``, ``lz4``, ``none``).
        randomize_lighting: draw lighting and colours per episode (seeded by the episode).
        max_frames: cut each episode after this many frames (None: run to its end).
        steer_noise: perturb the expert's steering with short pulses so the logs show it
            recovering (:mod:`bevad.world.perturbation`); for training data only.
        noise_draw: which independent pulse schedule (1, 2, ...): the same episodes logged under
            several draws give several recoveries of each route.
        progress: show a tqdm bar.
    """

    out: Path = Path("logs")
    episodes: int | None = None
    split: str | None = None
    seed: int = 0
    scenarios: tuple[str, ...] | None = None
    width: int = 256
    height: int = 128
    workers: int = 1
    backend: str = "process"
    ray_address: str | None = None
    ray_retries: int = 3
    jpeg_quality: int = 90
    compression: str = "zstd"
    randomize_lighting: bool = False
    max_frames: int | None = None
    steer_noise: bool = False
    noise_draw: int = 1
    progress: bool = True

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if (self.episodes is None) == (self.split is None):
            raise CollectError("give exactly one of --episodes N or --split NAME")
        if self.episodes is not None and (not isinstance(self.episodes, int) or self.episodes < 1):
            raise CollectError(f"--episodes must be a positive int, got {self.episodes!r}")
        if not isinstance(self.workers, int) or self.workers < 1:
            raise CollectError(f"--workers must be >= 1, got {self.workers!r}")
        if self.backend not in BACKENDS:
            raise CollectError(f"--backend {self.backend!r}: use one of {', '.join(BACKENDS)}")
        if not isinstance(self.ray_retries, int) or self.ray_retries < 0:
            raise CollectError(f"--ray-retries must be >= 0, got {self.ray_retries!r}")
        if self.max_frames is not None and self.max_frames < 1:
            raise CollectError(f"--max-frames must be >= 1, got {self.max_frames}")
        if self.seed < 0:
            raise CollectError(f"--seed must be >= 0, got {self.seed}")
        if not isinstance(self.noise_draw, int) or self.noise_draw < 1:
            raise CollectError(f"--noise-draw must be an int >= 1, got {self.noise_draw!r}")
        if self.split is not None and self.split.startswith("worldtest") and self.steer_noise:
            raise CollectError("--steer-noise is for training data; worldtest is logged clean")
        RigConfig(width=self.width, height=self.height)  # validates the resolution


@dataclass
class EpisodeResult:
    """What one finished (or skipped) episode reports back."""

    index: int
    path: Path
    scenario: str
    frames: int
    success: bool | None
    skipped: bool = False
    cpu_seconds: float = 0.0  # CPU time the worker spent on it (simulate + render + write)
    cut: bool = False  # --max-frames ended it before the route did (success is then unknown)
    route_completion: float | None = None  # fraction of the route driven (the world's outcome)


@dataclass
class EpisodeFailure:
    """An episode that raised: what it was and the error (its log was not written)."""

    index: int
    seed: int
    scenario: str
    map_id: str
    error: str  # "ExceptionType: message"
    traceback: str

    def to_json(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "scenario": self.scenario,
            "map_id": self.map_id,
            "seed": self.seed,
            "error": self.error,
            "traceback": self.traceback,
        }

    def describe(self) -> str:
        where = f"{self.scenario}, {self.map_id}" if self.map_id else self.scenario
        return f"episode {self.index} ({where}, seed {self.seed}): {self.error}"


@dataclass
class CollectResult:
    """All episodes of a run, in index order, and the ones that failed."""

    episodes: list[EpisodeResult] = field(default_factory=list)
    failures: list[EpisodeFailure] = field(default_factory=list)

    def table(self) -> list[dict[str, Any]]:
        """Rows per scenario, then a total: episodes, frames, ``finished`` (ran to the route's
        end), expert ``success`` and ``success_rate`` among the finished ones, ``cut`` (ended by
        --max-frames: neither success nor failure) and their mean route completion ``cut_rc``."""
        keys = ("episodes", "frames", "finished", "success", "cut")
        rows: dict[str, dict[str, Any]] = {}
        rc: dict[str, list[float]] = {}
        for e in self.episodes:
            r = rows.setdefault(e.scenario, {"scenario": e.scenario, **dict.fromkeys(keys, 0)})
            r["episodes"] += 1
            r["frames"] += e.frames
            r["cut"] += int(e.cut)
            r["finished"] += int(not e.cut)
            r["success"] += int(bool(e.success) and not e.cut)
            if e.cut and e.route_completion is not None:
                rc.setdefault(e.scenario, []).append(e.route_completion)
        out = [rows[k] for k in sorted(rows)]
        total = {"scenario": "total", **{k: sum(r[k] for r in out) for k in keys}}
        rc["total"] = [v for k in rows for v in rc.get(k, [])]
        for r in [*out, total]:
            r["success_rate"] = r["success"] / r["finished"] if r["finished"] else None
            done = rc.get(r["scenario"], [])
            r["cut_rc"] = float(np.mean(done)) if done else None
        return [*out, total]


def episode_seed(seed: int, index: int) -> int:
    """The seed of episode ``index`` of a run seeded ``seed`` (independent streams per episode).

    Examples:
        >>> episode_seed(0, 1) == episode_seed(0, 1) != episode_seed(0, 2)
        True
    """
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, np.uint32)[0])


def episode_path(out: Path, index: int) -> Path:
    """``out/episode_<index:06d>.mcap``."""
    return Path(out) / f"episode_{index:06d}.mcap"


def format_summary(result: CollectResult) -> str:
    """The per-scenario table as aligned text, then the failed episodes (if any)."""
    rows = result.table()
    failed = [f"FAILED {f.describe()}" for f in result.failures]
    if not rows[:-1]:
        return "\n".join(["no episode completed", *failed])
    width = max([len("scenario"), *(len(r["scenario"]) for r in rows)])
    lines = [
        f"{'scenario':<{width}}  episodes   frames  expert success (finished)  cut by --max-frames"
    ]
    for r in rows:
        if r["scenario"] == "total":
            lines.append("-" * len(lines[0]))
        cut = f"  {r['cut']} (RC {100 * r['cut_rc']:.0f} %)" if r["cut_rc"] is not None else ""
        rate = f"{100 * r['success_rate']:5.1f} %" if r["success_rate"] is not None else "    -  "
        lines.append(
            f"{r['scenario']:<{width}}  {r['episodes']:>8} {r['frames']:>8}  "
            f"{r['success']:>4}/{r['finished']:<4} ({rate}){cut}"
        )
    return "\n".join([*lines, *failed])


# --- one episode (runs in a worker) ------------------------------------------------------------
_RENDERERS: dict[tuple, Renderer] = {}


def _renderer(scene_key: str, scene: StaticScene, cameras: list[CameraSpec]) -> Renderer:
    """Cache renderers per map and rig in each worker (scene preparation is the costly part)."""
    key = (scene_key, cameras[0].width, cameras[0].height, len(cameras))
    if key not in _RENDERERS:
        if len(_RENDERERS) > 8:
            _RENDERERS.clear()
        _RENDERERS[key] = Renderer(cameras, scene, RenderConfig())
    return _RENDERERS[key]


def run_episode(task: EpisodeTask, source: EpisodeSource, cfg: CollectConfig) -> EpisodeResult:
    """Simulate, render and log one episode into ``episode_path(cfg.out, task.index)``."""
    cpu0 = time.process_time()
    cameras = build_rig(RigConfig(width=cfg.width, height=cfg.height))
    episode = source.run(task, cameras)
    renderer = _renderer(episode.info.map_id, episode.scene, cameras)
    if cfg.randomize_lighting:
        renderer.randomize(task.seed)  # seeded by the episode: resumed runs draw the same
    else:
        renderer.reset_lighting()
    path = episode_path(cfg.out, task.index)
    with LogWriter(
        path,
        episode.info,
        episode.map_dict,
        scene=episode.scene,  # the map areas and markings for Foxglove's /map/marker
        jpeg_quality=cfg.jpeg_quality,
        compression=cfg.compression,
    ) as writer:
        stopped = False
        for frame in episode.frames:
            frame.images = renderer.render_frame(frame)
            writer.write_frame(frame)
            frame.images = None  # keep memory flat on long episodes
            if cfg.max_frames is not None and writer.num_frames >= cfg.max_frames:
                stopped = True
                break
        outcome = episode.outcome() if episode.outcome is not None else episode.info.outcome
        writer.close(outcome)
    success = outcome.get("success")
    cut = stopped and not outcome.get("reason")  # the world had not ended the episode itself
    return EpisodeResult(
        task.index,
        path,
        episode.info.scenario,
        writer.num_frames,
        success,
        cpu_seconds=time.process_time() - cpu0,
        cut=bool(cut),
        route_completion=outcome.get("route_completion"),
    )


def run_isolated(
    task: EpisodeTask, source: EpisodeSource, cfg: CollectConfig
) -> EpisodeResult | EpisodeFailure:
    """:func:`run_episode`, with an exception returned as an :class:`EpisodeFailure` (and no
    partial log left behind) so that one bad episode does not end the run."""
    try:
        return run_episode(task, source, cfg)
    except Exception as err:
        path = episode_path(cfg.out, task.index)
        path.with_name(path.name + ".partial").unlink(missing_ok=True)
        log.error(
            "episode %d (%s) failed: %s: %s", task.index, task.scenario, type(err).__name__, err
        )
        return _failure(task, err, traceback.format_exc())


def _failure(task: EpisodeTask, err: BaseException, tb: str) -> EpisodeFailure:
    return EpisodeFailure(
        task.index,
        int(task.seed),
        task.scenario,
        str(getattr(task.spec, "map_id", "") or ""),
        f"{type(err).__name__}: {err}",
        tb,
    )


def _existing(path: Path, task: EpisodeTask, cfg: CollectConfig) -> EpisodeResult:
    """Summarise a complete log already on disk (resume), checking it belongs to this run."""
    try:
        reader = LogReader(path, decode_images=False)
    except LogError as err:
        raise CollectError(
            f"{path} exists but is not a complete log ({err}); it is never overwritten: "
            f"delete it to collect episode {task.index} again"
        ) from err
    cam = reader.cameras[0]
    mismatch = []
    if (cam.width, cam.height) != (cfg.width, cfg.height):
        mismatch.append(f"images {cam.width}x{cam.height}, this run asks {cfg.width}x{cfg.height}")
    if reader.info.seed != task.seed or (task.scenario and reader.info.scenario != task.scenario):
        mismatch.append(
            f"episode {reader.info.scenario} seed {reader.info.seed}, this run plans "
            f"{task.scenario} seed {task.seed} (another --seed or --split?)"
        )
    if mismatch:
        raise CollectError(
            f"{path} belongs to another collection run ({'; '.join(mismatch)}); "
            f"use a new --out directory (logs are never overwritten)"
        )
    return EpisodeResult(
        task.index,
        path,
        reader.info.scenario,
        int(reader.num_frames or 0),
        reader.info.outcome.get("success"),
        skipped=True,
        cut=cfg.max_frames is not None
        and int(reader.num_frames or 0) >= cfg.max_frames
        and not reader.info.outcome.get("reason"),
        route_completion=reader.info.outcome.get("route_completion"),
    )


def _worker_init() -> None:
    # one BLAS/OpenMP thread per worker: the pool already uses the cores
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - cv2 is a dependency
        pass


def _mp_context():
    """How workers start (:func:`bevad.pools.worker_context`). ``bevad collect`` imports no
    torch and starts no thread pool before the workers, so they are forked: they start at once
    and inherit the maps the plan built (a forkserver would import the collector first and every
    worker would build each map again: serial time on top of the episodes). Where fork is unsafe
    they come from a forkserver that imported the collector once."""
    return worker_context(["bevad.world.collect", "bevad.logs.writer"])


def collect(cfg: CollectConfig, source: EpisodeSource | None = None) -> CollectResult:
    """Collect the run's episodes into ``cfg.out`` (resumable; see the module docstring).

    Args:
        cfg: the run settings.
        source: where episodes come from; defaults to the built-in world (:class:`WorldSource`).

    Returns:
        Every episode of the run (collected now or found complete), in index order.
    """
    if source is None:
        world = None
        if cfg.steer_noise:
            from bevad.world.perturbation import SteeringNoiseConfig
            from bevad.world.sim import WorldConfig

            world = WorldConfig(steer_noise=SteeringNoiseConfig(), noise_draw=cfg.noise_draw)
        source = WorldSource(world)
    cfg.out.mkdir(parents=True, exist_ok=True)
    for partial in sorted(cfg.out.glob("*.mcap.partial")):
        log.info("removing partial log %s (interrupted run)", partial)
        partial.unlink()
    tasks = source.plan(cfg.episodes, cfg.split, cfg.seed, cfg.scenarios)
    if not tasks:
        raise CollectError(
            f"no episodes to collect for split={cfg.split!r} scenarios={cfg.scenarios!r}"
        )
    failures_path = cfg.out / FAILURES_FILE
    failures_path.unlink(missing_ok=True)  # failed episodes have no log: this run retries them
    results: dict[int, EpisodeResult] = {}
    failures: list[EpisodeFailure] = []
    todo = []
    for task in tasks:
        path = episode_path(cfg.out, task.index)
        if path.exists():
            results[task.index] = _existing(path, task, cfg)
        else:
            todo.append(task)
    if results:
        log.info("resuming: %d of %d episodes already complete", len(results), len(tasks))
    bar = tqdm(
        total=len(tasks), initial=len(results), desc="collect", unit="ep", disable=not cfg.progress
    )
    try:
        for res in _execute(todo, source, cfg):
            bar.update(1)
            if isinstance(res, EpisodeFailure):
                failures.append(res)
                with open(
                    failures_path, "a"
                ) as f:  # written as they happen: a killed run keeps them
                    f.write(json.dumps(res.to_json(), sort_keys=True) + "\n")
                bar.set_postfix(failed=len(failures))
                continue
            results[res.index] = res
            bar.set_postfix(frames=sum(r.frames for r in results.values()), failed=len(failures))
    finally:
        bar.close()
    return CollectResult(
        [results[i] for i in sorted(results)], sorted(failures, key=lambda f: f.index)
    )


def longest_first(tasks: list[EpisodeTask], source: EpisodeSource) -> list[EpisodeTask]:
    """``tasks`` ordered by the source's ``cost(task)`` (expected work), largest first.

    A pool hands out tasks in submission order, so the long episodes start first and the short
    ones fill the gaps: no worker is left running one long episode alone at the end. A source
    without ``cost`` keeps its order. Each episode writes its own log from its own seed, so the
    order changes no output.
    """
    cost = getattr(source, "cost", None)
    if cost is None or len(tasks) < 2:
        return list(tasks)
    costs = {t.index: float(cost(t)) for t in tasks}
    return sorted(tasks, key=lambda t: -costs[t.index])  # stable: ties keep the plan's order


def _execute(tasks: list[EpisodeTask], source: EpisodeSource, cfg: CollectConfig):
    if not tasks:
        return
    if cfg.backend == "ray" or cfg.workers > 1:
        tasks = longest_first(tasks, source)
    if cfg.backend == "ray":
        yield from _execute_ray(tasks, source, cfg)
        return
    if cfg.workers == 1:
        for task in tasks:
            yield run_isolated(task, source, cfg)
        return
    jobs = [(task, source, cfg) for task in tasks]
    for i, result in run_jobs(
        run_isolated, jobs, workers=cfg.workers, context=_mp_context(), initializer=_worker_init
    ):
        if isinstance(result, BaseException):  # the worker itself died (e.g. killed)
            tb = "".join(traceback.format_exception(result))
            result = _failure(tasks[i], result, tb)
        yield result


def _execute_ray(tasks: list[EpisodeTask], source: EpisodeSource, cfg: CollectConfig):
    try:
        ray = connect_ray(cfg.ray_address, cfg.workers)
    except RayUnavailableError as err:
        raise CollectError(f"{err} (or use the default --backend process)") from err
    # max_retries reruns a task whose worker process died; run_isolated turns an episode that
    # raised into a recorded failure, so only deaths that outlive the retries surface here.
    remote = ray.remote(num_cpus=1, max_retries=cfg.ray_retries)(run_isolated)
    source_ref, cfg_ref = ray.put(source), ray.put(cfg)  # once, not pickled into every task
    pending = {remote.remote(task, source_ref, cfg_ref): task for task in tasks}
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            task = pending.pop(done[0])
            try:
                yield ray.get(done[0])
            except Exception as err:  # the worker died more often than it was retried
                yield _failure(task, err, traceback.format_exc())
    finally:  # an interrupted run leaves no task writing behind the user's back
        for ref in pending:
            ray.cancel(ref, force=True)
        if pending:  # cancelling is asynchronous: let the killed tasks be gone before returning
            ray.wait(list(pending), num_returns=len(pending), timeout=60)


# --- the built-in world ------------------------------------------------------------------------
_SPLIT = re.compile(r"^(train|heldout)_(\d+)$")
_MAP_CACHE: dict[str, tuple[dict, StaticScene]] = {}


@dataclass
class WorldSource:
    """Episodes from the built-in world: the route generator plans, :class:`World` runs the expert.

    ``--episodes N`` samples ``N`` route-scenario instances (uniform over scenarios) with the run
    seed; ``--split train_<n>`` is the data-scaling split of size ``n`` (a prefix of every larger
    one) and ``--split heldout_<n>`` draws from the maps held out for closed-loop evaluation. The
    episode seed is the instance's own seed, so an episode does not depend on how it was asked for.
    ``world`` holds the episode settings (e.g. steering pulses for a perturbed collection).
    """

    world: WorldConfig | None = None  # None: the defaults

    def plan(self, episodes, split, seed, scenarios):
        from bevad.world import routes

        if split is not None and split.startswith("worldtest"):
            from bevad.suites import load_suite

            suite = load_suite(split)  # the shipped, versioned episode list
            pinned = suite.data.get("expert")  # the expert settings the version was built with
            instances_i = [
                (int(e["log"].rsplit("_", 1)[1]), x)  # the index its log name and tokens carry
                for e, x in zip(suite.entries, suite.instances, strict=True)
                if not scenarios or x.scenario in scenarios
            ]
            return [EpisodeTask(i, int(x.seed), x.scenario, x, pinned) for i, x in instances_i]
        elif split is not None:
            m = _SPLIT.match(split)
            if m is None:
                raise CollectError(
                    f"unknown split {split!r}: use train_<n> (data-scaling splits), heldout_<n> "
                    "or worldtest (the open-loop test set)"
                )
            n = int(m.group(2))
            if m.group(1) == "train":
                instances = routes.data_scaling_splits(sizes=(n,), seed=seed)[split]
            else:
                instances = routes.heldout_split(n, seed=10_000 + seed)
            if scenarios:
                instances_i = [(i, x) for i, x in enumerate(instances) if x.scenario in scenarios]
            else:
                instances_i = list(enumerate(instances))
        else:
            instances = routes.sample_instances(
                episodes, seed=seed, scenarios=list(scenarios) if scenarios else None
            )
            instances_i = list(enumerate(instances))
        return [EpisodeTask(i, int(x.seed), x.scenario, x) for i, x in instances_i]

    def cost(self, task: EpisodeTask) -> float:
        """The planned route's length in metres: what the episode's frame count follows (the
        expert drives it at roughly the scenario's speed), known before it runs."""
        from bevad.world.maps import make_map
        from bevad.world.path import RoutePath

        x = task.spec
        return RoutePath(make_map(x.map_id), x.route_lanes, x.start_s, x.end_s, x.change_at).length

    def run(self, task, cameras):
        from bevad.world.sim import World

        expert = None
        if task.expert:
            from bevad.world.expert import ExpertConfig

            expert = ExpertConfig(**task.expert)
        world = World(task.spec, seed=task.seed, config=self.world, expert_config=expert)
        first = world.reset()
        if world.map.map_id not in _MAP_CACHE:
            _MAP_CACHE[world.map.map_id] = (world.map.to_dict(), world.static_scene)
        map_dict, scene = _MAP_CACHE[world.map.map_id]
        info = world.info
        info.cameras = list(cameras)

        def frames():
            yield first
            while not world.done:
                yield world.step()

        return Episode(info, map_dict, scene, frames(), outcome=world.outcome)


# --- CLI ---------------------------------------------------------------------------------------
def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "collect",
        help="run scenarios with the expert and write one MCAP log per episode",
        description="Run scenario episodes with the privileged expert; write one MCAP log each.\n\n"
        + __doc__.split("\n\n")[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, required=True, help="output directory for the .mcap logs")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--episodes", type=int, help="number of episodes")
    what.add_argument(
        "--split",
        help="train_<n> (data-scaling split, n episodes), heldout_<n> (held-out maps) or "
        "worldtest[-vN] (the shipped open-loop test set, at its own image size)",
    )
    p.add_argument("--seed", type=int, default=0, help="sampler seed; episode seeds derive from it")
    p.add_argument(
        "--scenario", action="append", dest="scenarios", help="only this scenario type (repeatable)"
    )
    p.add_argument(
        "--width", type=int, help="camera image width (default 256; worldtest: its own, 128)"
    )
    p.add_argument(
        "--height", type=int, help="camera image height (default 128; worldtest: its own, 64)"
    )
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    p.add_argument("--backend", choices=BACKENDS, default="process", help="process pool or Ray")
    p.add_argument(
        "--ray-address",
        default=None,
        help="existing Ray cluster to run on (default: RAY_ADDRESS, else a local instance)",
    )
    p.add_argument(
        "--ray-retries", type=int, default=3, help="reruns of an episode whose Ray worker died"
    )
    p.add_argument("--jpeg-quality", type=int, default=90)
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
    p.add_argument("--randomize-lighting", action="store_true", help="per-episode lighting/colours")
    p.add_argument("--max-frames", type=int, default=None, help="cut each episode after N frames")
    p.add_argument(
        "--steer-noise",
        action="store_true",
        help="perturb the expert's steering with short pulses so the logs show it recovering "
        "(training data; the pulse frames are left out of the targets)",
    )
    p.add_argument(
        "--noise-draw", type=int, default=1, help="which independent pulse schedule (1, 2, ...)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _image_size(args: argparse.Namespace) -> tuple[int, int]:
    """``(width, height)``: as given, else the worldtest split's own size, else 256 x 128."""
    if args.split and args.split.startswith("worldtest"):
        from bevad.suites import load_suite

        size = load_suite(args.split).data["images"]
        if (args.width, args.height) not in ((None, None), (size["width"], size["height"])):
            raise CollectError(
                f"{args.split} is logged at {size['width']}x{size['height']}; leave out "
                f"--width/--height (got {args.width}x{args.height})"
            )
        return size["width"], size["height"]
    return args.width or 256, args.height or 128


def run(args: argparse.Namespace) -> int:
    width, height = _image_size(args)
    cfg = CollectConfig(
        out=args.out,
        episodes=args.episodes,
        split=args.split,
        seed=args.seed,
        scenarios=tuple(args.scenarios) if args.scenarios else None,
        width=width,
        height=height,
        workers=args.workers,
        backend=args.backend,
        ray_address=args.ray_address,
        ray_retries=args.ray_retries,
        jpeg_quality=args.jpeg_quality,
        compression=args.compression,
        randomize_lighting=args.randomize_lighting,
        max_frames=args.max_frames,
        steer_noise=args.steer_noise,
        noise_draw=args.noise_draw,
        progress=not args.no_progress,
    )
    result = collect(cfg)
    print(format_summary(result))
    skipped = sum(e.skipped for e in result.episodes)
    print(f"{len(result.episodes)} logs in {cfg.out} ({skipped} already complete)")
    if result.failures:
        names = ", ".join(str(f.index) for f in result.failures)
        print(
            f"{len(result.failures)} episode(s) failed: {names}; errors and tracebacks in "
            f"{cfg.out / FAILURES_FILE}; run the same command again to retry only those"
        )
        return 1
    return 0
