"""Collection throughput: logged frames/s for render + JPEG encode + MCAP write (six cameras).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_collect.py --episodes 4 --frames 120

1. Simulates ``--episodes`` built-in world episodes once (expert driving; the simulator's own rate
   is reported separately), keeping at most ``--frames`` frames of each.
2. Logs them in this process, timing render, encode + write, and the total (logged frames/s per
   core) for each chunk compression.
3. Logs the same episodes through :func:`bevad.world.collect.collect` with 1 and then 2 worker
   processes, side by side, for the speed-up (logging only, the frames are replayed).
4. Optionally (``--mosaic PATH``) saves one frame of all six cameras as a 2 x 3 mosaic.
"""

from __future__ import annotations

import argparse
import os
import pickle
import platform
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from bevad.logs.writer import LogWriter
from bevad.world.collect import CollectConfig, Episode, EpisodeTask, WorldSource, collect
from bevad.world.render import Renderer
from bevad.world.rig import RigConfig, build_rig


class ReplaySource:
    """Hands out pre-simulated episodes (so a timing covers logging only).

    Each episode is pickled to its own file, so a worker unpickles only the episode it logs.
    """

    def __init__(self, episodes, directory: Path):
        self.paths = []
        self.meta = []
        for i, ep in enumerate(episodes):
            path = Path(directory) / f"replay_{i}.pkl"
            path.write_bytes(pickle.dumps(ep))
            self.paths.append(path)
            self.meta.append((ep[0].seed, ep[0].scenario))

    def plan(self, episodes, split, seed, scenarios):
        return [EpisodeTask(i, s, name) for i, (s, name) in enumerate(self.meta)]

    def run(self, task, cameras):
        info, map_dict, scene, frames = pickle.loads(self.paths[task.index].read_bytes())
        return Episode(replace(info, cameras=list(cameras)), map_dict, scene, frames)


def simulate(n: int, max_frames: int, seed: int, cameras):
    source = WorldSource()
    tasks = source.plan(n, None, seed, None)
    out, frames_total, t0 = [], 0, time.perf_counter()
    for task in tasks:
        ep = source.run(task, cameras)
        frames = []
        for f in ep.frames:
            frames.append(f)
            if len(frames) >= max_frames:
                break
        frames_total += len(frames)
        out.append((ep.info, ep.map_dict, ep.scene, frames))
    return out, frames_total / (time.perf_counter() - t0)


def mosaic(images: np.ndarray) -> np.ndarray:
    """[6, H, W, 3] rig-order images -> 2 x 3 mosaic (FL F FR / BL B BR), RGB."""
    top = np.concatenate([images[1], images[0], images[2]], axis=1)
    bottom = np.concatenate([images[4], images[3], images[5]], axis=1)
    return np.concatenate([top, bottom], axis=0)


def _workers(args, episodes, n_frames: int) -> None:
    """Logged frames/s of :func:`collect` with 1 and 2 workers on the same episodes."""
    # the collector with 1 and 2 workers, same episodes, side by side (wall clock). A warm-up run
    # starts the forkserver (it imports the collector once); its time is the one-off start-up.
    with tempfile.TemporaryDirectory() as store:
        source = ReplaySource(episodes, Path(store))
        (Path(store) / "t").mkdir()
        tiny = ReplaySource(
            [(i, m, sc, fr[:1]) for i, m, sc, fr in episodes[:2]], Path(store) / "t"
        )
        rates = {}
        for workers in (2, 1, 2):
            with tempfile.TemporaryDirectory() as d:
                cfg = CollectConfig(
                    out=Path(d),
                    episodes=len(episodes),
                    width=args.width,
                    height=args.height,
                    workers=workers,
                    progress=False,
                )
                t = time.perf_counter()
                if not rates:
                    collect(replace(cfg, episodes=2), tiny)
                    print(
                        f"[collect] pool start-up (forkserver, first use): {time.perf_counter() - t:.1f} s"
                    )
                    rates[0] = 0.0
                    continue
                result = collect(cfg, source)
                wall = time.perf_counter() - t
                rates[workers] = n_frames / wall
            cpu = sum(e.cpu_seconds for e in result.episodes)
            print(
                f"[collect, {workers} worker(s)] logged {rates[workers]:6.1f} frames/s (wall) | "
                f"{n_frames / cpu:6.1f} frames/s per worker CPU-second | workers got "
                f"{100 * cpu / (wall * workers):.0f} % of their cores"
            )
    print(f"speed-up with 2 workers (wall clock): {rates[2] / rates[1]:.2f}x")
    print(f"load average after: {os.getloadavg()[0]:.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=120, help="max frames kept per episode")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--height", type=int, default=128)
    ap.add_argument("--mosaic", type=Path, default=None, help="save a 2x3 camera mosaic here")
    ap.add_argument("--mosaic-frame", type=int, default=40)
    ap.add_argument("--skip-single", action="store_true", help="only the 1 vs 2 workers part")
    args = ap.parse_args()

    cameras = build_rig(RigConfig(width=args.width, height=args.height))
    t_sim = time.process_time()
    episodes, sim_fps = simulate(args.episodes, args.frames, args.seed, cameras)
    sim_cpu = sum(len(e[3]) for e in episodes) / (time.process_time() - t_sim)
    n_frames = sum(len(e[3]) for e in episodes)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    print(f"{args.episodes} episodes, {n_frames} frames, {args.width}x{args.height}, 6 cameras")
    print(
        f"simulation (expert + traffic, no rendering): {sim_cpu:.1f} frames/s per core (CPU), {sim_fps:.1f} wall"
    )

    if args.skip_single:
        return _workers(args, episodes, n_frames)
    # in-process, one core: render | encode + write | total, in CPU time of this process (the
    # per-core rate; the shared machine's wall clock is noisy) and in wall time
    print(f"load average before: {os.getloadavg()[0]:.1f}")
    for compression in ("lz4", "zstd", "none"):
        t_render = t_write = 0.0
        wall = time.perf_counter()
        size = 0
        with tempfile.TemporaryDirectory() as d:
            for i, (info, map_dict, scene, frames) in enumerate(episodes):
                renderer = Renderer(cameras, scene)
                path = Path(d) / f"{i}.mcap"
                writer = LogWriter(
                    path, replace(info, cameras=cameras), map_dict, compression=compression
                )
                for f in frames:
                    t = time.process_time()
                    f.images = renderer.render_frame(f)
                    t_render += time.process_time() - t
                    t = time.process_time()
                    writer.write_frame(f)
                    t_write += time.process_time() - t
                    if args.mosaic is not None and i == 0 and f.index == args.mosaic_frame:
                        args.mosaic.parent.mkdir(parents=True, exist_ok=True)
                        big = cv2.resize(
                            mosaic(f.images), None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST
                        )
                        cv2.imwrite(str(args.mosaic), big[..., ::-1])
                        args.mosaic = None
                    f.images = None
                t = time.process_time()
                writer.close()
                t_write += time.process_time() - t
                size += path.stat().st_size
        wall = time.perf_counter() - wall
        total = t_render + t_write
        print(
            f"[1 core, {compression:>4}] CPU: render {n_frames / t_render:6.1f} frames/s | "
            f"encode+write {n_frames / t_write:6.1f} frames/s | logged {n_frames / total:6.1f} "
            f"frames/s per core | wall {n_frames / wall:6.1f} frames/s | {size / n_frames / 1e3:.1f} kB/frame"
        )

    _workers(args, episodes, n_frames)


if __name__ == "__main__":
    main()
