"""Collection throughput: logged frames/s for render + JPEG encode + MCAP write (six cameras).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_collect.py --episodes 4 --frames 120

1. Simulates ``--episodes`` built-in world episodes once (expert driving; the simulator's own rate
   is reported separately), keeping at most ``--frames`` frames of each.
2. Logs them in this process, timing render, encode + write, and the total (logged frames/s per
   core) for each chunk compression.
3. Logs the same episodes through :func:`bevad.world.collect.collect` with 1 and then 2 worker
   processes, side by side, for the speed-up (logging only, the frames are replayed).
4. Optionally (``--mosaic PATH``) saves one frame of all six cameras as a 2 x 3 mosaic.

``--sampling`` instead compares JPEG chroma sampling side by side (zstd chunks, the same rendered
frames, 4:2:0 and 4:4:4 interleaved twice): encode + write frames/s, kB/frame, and how many
pixels of the lit red lamps stay red after decoding.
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


def _red(rgb: np.ndarray) -> np.ndarray:
    """Pixels a red lamp is drawn with (meshes.LAMP_ON['red'] and its shading), as a mask."""
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    return (r > 180) & (g < 90) & (b < 90)


def _sampling(args, episodes, cameras) -> None:
    """4:2:0 vs 4:4:4: write speed, size and red-lamp colour, on the same rendered frames."""
    rendered = []
    for info, map_dict, scene, frames in episodes:
        renderer = Renderer(cameras, scene)
        imgs = [renderer.render_frame(f) for f in frames]
        rendered.append((info, map_dict, frames, imgs))
    n_frames = sum(len(e[2]) for e in rendered)
    stats = {"420": [0.0, 0, 0, 0], "444": [0.0, 0, 0, 0]}  # cpu s, bytes, red px, red kept
    with tempfile.TemporaryDirectory() as d:
        for rep in range(2):
            for sampling in ("420", "444"):
                for i, (info, map_dict, frames, imgs) in enumerate(rendered):
                    path = Path(d) / f"{rep}_{sampling}_{i}.mcap"
                    t = time.process_time()
                    with LogWriter(
                        path, replace(info, cameras=cameras), map_dict, jpeg_sampling=sampling
                    ) as w:
                        for f, img in zip(frames, imgs, strict=True):
                            f.images = img
                            w.write_frame(f)
                            f.images = None
                    stats[sampling][0] += time.process_time() - t
                    if rep == 0:
                        stats[sampling][1] += path.stat().st_size
                        from bevad.logs.reader import LogReader

                        for f, img in zip(LogReader(path).frames(), imgs, strict=True):
                            lamp = _red(img)
                            stats[sampling][2] += int(lamp.sum())
                            stats[sampling][3] += int((lamp & _red(f.images)).sum())
    for sampling, (cpu, size, red, kept) in stats.items():
        print(
            f"[zstd, JPEG {sampling}] encode+write {2 * n_frames / cpu:6.1f} frames/s per core | "
            f"{size / n_frames / 1e3:.1f} kB/frame | red lamp pixels kept red: "
            f"{kept}/{red} = {100 * kept / max(red, 1):.1f} %"
        )
    ratio = stats["444"][1] / stats["420"][1]
    speed = stats["420"][0] / stats["444"][0]
    print(f"4:4:4 vs 4:2:0: {ratio:.3f}x bytes, {speed:.3f}x write speed")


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
    ap.add_argument("--sampling", action="store_true", help="only JPEG 4:2:0 vs 4:4:4")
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
    if args.sampling:
        return _sampling(args, episodes, cameras)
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
