"""Stream sampler vs TorchRL's stock SliceSampler, conversion speed, dataset size per frame.

    OMP_NUM_THREADS=1 python benchmarks/bench_sampler.py                 # defaults below
    python benchmarks/bench_sampler.py --frames 3000 --cameras 6 --height 128 --width 256

Builds a synthetic dataset (episodes of contract rows with random images) in a temporary
directory through the real :class:`bevad.data.dataset.BevADDataset` append path, then samples
``[B, n]`` snippet batches from ``TensorDictReplayBuffer(TensorStorage(load_memmap(...)))`` with
:class:`bevad.data.sampler.StreamSampler` and with the stock
``SliceSampler(slice_len=n, traj_key="episode", cache_values=True)``, interleaved round by round
so both see the same machine load; reports the median frames/s of each. It also times the
conversion of hand-made frames (resize + targets + validate, one core) and the bytes per stored
frame. The temporary dataset is deleted at the end.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import SliceSampler, TensorDictReplayBuffer, TensorStorage

from bevad.data.dataset import BevADDataset
from bevad.data.frames import ConvertConfig, episode_to_tensordict
from bevad.data.registry import make_replay_buffer
from bevad.data.sampler import StreamSampler
from bevad.data.storage import SnippetStorage
from bevad.geometry import camera_to_ego
from bevad.logs.records import CameraSpec, EgoState, EpisodeInfo, Frame, ObjectState
from tensordict_specs import frame_spec, random_tensordict, validate
from tensordict_specs import keys as K


def _info(n_cam: int, h: int, w: int, scenario: str = "synthetic", seed: int = 0) -> EpisodeInfo:
    intr = np.array([[w / 2, 0, w / 2], [0, w / 2, h / 2], [0, 0, 1.0]])
    cams = [
        CameraSpec(f"CAM_{i}", w, h, intr, camera_to_ego(1.0, 0, 1.5, yaw=2 * np.pi * i / n_cam))
        for i in range(n_cam)
    ]
    return EpisodeInfo(scenario, [], {}, "synthetic", seed, np.zeros((2, 2)), [], cams, "bench")


def build_dataset(
    root: Path, frames: int, episode_len: int, n_cam: int, h: int, w: int
) -> BevADDataset:
    cfg = ConvertConfig(image_height=h, image_width=w)
    spec = frame_spec(cfg.contract(n_cam))
    ds = BevADDataset.create(root, cfg)
    chunk = random_tensordict(spec, (episode_len,), seed=0)
    chunk[K.FRAME] = torch.arange(episode_len)
    chunk[K.OBS_IMAGES] = torch.randint(0, 256, chunk[K.OBS_IMAGES].shape, dtype=torch.uint8)
    for e in range(frames // episode_len):
        ds.append(chunk, _info(n_cam, h, w, seed=e), source=f"synthetic-{e}", sha256=f"{e:064x}")
    return ds


def warm_page_cache(root: Path) -> None:
    """Flush the freshly written dataset and read it once, so every sampler sees a warm cache."""
    os.sync()
    for f in root.rglob("*.memmap"):
        with open(f, "rb") as fh:
            while fh.read(1 << 24):
                pass


def bench_samplers(ds: BevADDataset, snippets: int, length: int, rounds: int, batches: int) -> dict:
    warm_page_cache(ds.root / "frames")
    frames = TensorDict.load_memmap(ds.root / "frames")
    plain = TensorStorage(frames)
    buffers = {
        # what make_replay_buffer builds: StreamSampler + block-copy storage with buffer reuse
        "stream+snippet_storage": TensorDictReplayBuffer(
            storage=SnippetStorage(frames),
            sampler=StreamSampler(length, seed=0),
            batch_size=snippets * length,
        ),
        "stream+snippet_storage(no reuse)": TensorDictReplayBuffer(
            storage=SnippetStorage(frames, reuse_buffers=False),
            sampler=StreamSampler(length, seed=0),
            batch_size=snippets * length,
        ),
        "stream+TensorStorage": TensorDictReplayBuffer(
            storage=plain, sampler=StreamSampler(length, seed=0), batch_size=snippets * length
        ),
        "stock SliceSampler": TensorDictReplayBuffer(
            storage=plain,
            sampler=SliceSampler(slice_len=length, traj_key=K.EPISODE, cache_values=True),
            batch_size=snippets * length,
        ),
    }
    spec = ds.spec()
    for name, rb in buffers.items():  # warm-up and contract check
        batch = rb.sample()
        if name.startswith("stream"):
            validate(batch, spec)
    rates: dict[str, list[float]] = {name: [] for name in buffers}
    cpu_rates: dict[str, list[float]] = {name: [] for name in buffers}
    for _ in range(rounds):
        for name, rb in buffers.items():
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(batches):
                batch = rb.sample()
                if name.startswith("stock"):
                    batch = batch.reshape(snippets, length)
                del batch
            frames_done = batches * snippets * length
            rates[name].append(frames_done / (time.perf_counter() - t0))
            cpu_rates[name].append(frames_done / max(time.process_time() - c0, 1e-9))
    med = {name: statistics.median(v) for name, v in rates.items()}
    cpu = {name: statistics.median(v) for name, v in cpu_rates.items()}
    return med, rates, cpu


def bench_conversion(
    n_cam: int, h: int, w: int, scale: int = 1, frames: int = 100, objects: int = 20
) -> float:
    """Frames/s on one core of :func:`episode_to_tensordict` (images given, no JPEG decode)."""
    rng = np.random.default_rng(0)
    info = _info(n_cam, h * scale, w * scale)
    out = []
    for i in range(frames):
        objs = [
            ObjectState(
                j,
                "vehicle",
                "car",
                np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), 0.8]),
                np.array([4.5, 1.9, 1.6]),
                0.0,
                np.zeros(2),
            )
            for j in range(objects)
        ]
        out.append(
            Frame(
                int(i * 1e8),
                i,
                EgoState(np.array([i * 0.5, 0, 0.0]), 5.0, np.array([5.0, 0]), np.zeros(2), 0.0),
                3,
                1,
                objs,
                [],
                np.zeros((0, 3)),
                {},
                rng.integers(0, 256, (n_cam, h * scale, w * scale, 3), dtype=np.uint8),
            )
        )
    cfg = ConvertConfig(image_height=h, image_width=w)
    t0, c0 = time.perf_counter(), time.process_time()
    episode_to_tensordict(info, out, cfg)
    return frames / (time.perf_counter() - t0), frames / (time.process_time() - c0)


def bench_mcap_conversion(tmp: Path, logs: int, frames: int, h: int, w: int) -> dict:
    """Frames/s of ``convert_logs`` on real MCAP logs (JPEG decode + targets + append)."""
    from bevad.data.convert import convert_logs
    from bevad.logs.writer import write_episode
    from bevad.world.testing import synthetic_episode

    paths = []
    for seed in range(logs):
        info, fr = synthetic_episode(num_frames=frames, width=w, height=h, seed=seed)
        paths.append(write_episode(tmp / f"ep{seed}.mcap", info, fr, {}))
    mb = sum(p.stat().st_size for p in paths) / 1e6
    out = {"log_mb": mb}
    for workers in (1, 2):
        cfg = ConvertConfig(image_height=h, image_width=w)
        t0, c0 = time.perf_counter(), time.process_time()
        report = convert_logs(paths, tmp / f"ds{workers}", cfg, workers=workers, progress=False)
        out[workers] = report.frames / (time.perf_counter() - t0)
        if workers == 1:
            out["cpu"] = report.frames / (time.process_time() - c0)
    # The on-the-fly JPEG mode: convert without images, then sample snippets decoded from the logs.
    lazy_cfg = ConvertConfig(image_height=h, image_width=w, images="mcap")
    t0 = time.perf_counter()
    report = convert_logs(paths, tmp / "lazy", lazy_cfg, progress=False)
    out["lazy_convert"] = report.frames / (time.perf_counter() - t0)
    rb = make_replay_buffer(tmp / "lazy", batch_size=4, snippet_length=20, seed=0)
    rb.sample()
    t0 = time.perf_counter()
    for _ in range(5):
        rb.sample()
    out["lazy_sample"] = 5 * 4 * 20 / (time.perf_counter() - t0)
    out["lazy_bytes"] = sum(f.stat().st_size for f in (tmp / "lazy" / "frames").rglob("*.memmap"))
    out["lazy_bytes"] /= report.frames
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=3000)
    p.add_argument("--episode-len", type=int, default=150)
    p.add_argument("--cameras", type=int, default=6)
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=256)
    p.add_argument("--snippets", type=int, default=8, help="B snippets per batch")
    p.add_argument("--length", type=int, default=20, help="n frames per snippet")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--batches", type=int, default=10, help="batches per round per sampler")
    p.add_argument("--mcap-logs", type=int, default=4, help="MCAP logs for the conversion timing")
    p.add_argument("--mcap-frames", type=int, default=100, help="frames per MCAP log")
    args = p.parse_args()
    torch.manual_seed(0)
    print(f"load average at the start: {os.getloadavg()[0]:.1f} (on {os.cpu_count()} cores)")
    tmp = Path(tempfile.mkdtemp(prefix="bevad_bench_sampler_"))
    try:
        t0 = time.perf_counter()
        ds = build_dataset(
            tmp / "ds", args.frames, args.episode_len, args.cameras, args.height, args.width
        )
        size = sum(f.stat().st_size for f in (tmp / "ds" / "frames").rglob("*.memmap"))
        print(
            f"dataset: {len(ds)} frames, {args.cameras}x3x{args.height}x{args.width} uint8, "
            f"{size / 1e9:.2f} GB, {size / len(ds) / 1e6:.3f} MB/frame (built in {time.perf_counter() - t0:.0f} s)"
        )
        med, allr, cpu = bench_samplers(ds, args.snippets, args.length, args.rounds, args.batches)
        stock, stock_cpu = med["stock SliceSampler"], cpu["stock SliceSampler"]
        print(
            f"sampler, batches of [B={args.snippets}, n={args.length}] (median of {args.rounds} rounds; "
            "wall clock, and per CPU-second of this process):"
        )
        for name, rate in med.items():
            print(
                f"  {name:34s} {rate:7.0f} frames/s ({rate / stock:5.2f}x stock)  "
                f"{cpu[name]:7.0f} frames/CPU-s ({cpu[name] / stock_cpu:5.2f}x)  "
                f"rounds {[round(x) for x in allr[name]]}"
            )
        conv, conv_cpu = bench_conversion(args.cameras, args.height, args.width)
        print(
            f"episode_to_tensordict (no resize, targets + validate): {conv:.0f} frames/s wall, "
            f"{conv_cpu:.0f} frames/CPU-s"
        )
        conv2, conv2_cpu = bench_conversion(args.cameras, args.height, args.width, scale=2)
        print(
            f"episode_to_tensordict with 2x INTER_AREA down-scale: {conv2:.0f} frames/s wall, "
            f"{conv2_cpu:.0f} frames/CPU-s"
        )
        shutil.rmtree(tmp / "ds")
        m = bench_mcap_conversion(tmp, args.mcap_logs, args.mcap_frames, args.height, args.width)
        print(
            f"bevad convert of {args.mcap_logs} MCAP logs x {args.mcap_frames} frames ({m['log_mb']:.1f} MB, "
            f"JPEG decode + targets + append): workers=1 {m[1]:.0f} frames/s ({m['cpu']:.0f} frames/CPU-s), "
            f"workers=2 {m[2]:.0f} frames/s (pool start-up included)"
        )
        print(
            f"--images mcap: convert {m['lazy_convert']:.0f} frames/s, {m['lazy_bytes'] / 1e3:.1f} KB/frame "
            f"stored, sampling [4, 20] snippets with JPEG decode {m['lazy_sample']:.0f} frames/s"
        )
        print(f"load average at the end: {os.getloadavg()[0]:.1f} (on {os.cpu_count()} cores)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
