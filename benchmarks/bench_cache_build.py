"""Frozen-BEV cache build speed: episodes one at a time vs side by side as a batch of streams.

    .venv/bin/python benchmarks/bench_cache_build.py --checkpoint RUN_OR_CKPT --dataset DATA \
        --streams 1 16 --threads 2 [--json out.json]

``build_bev_cache`` runs the frozen perception along every episode with its streaming memory.
One episode at a time, each perception call sees a batch of one stream (times the draws), too
small to keep a CPU's cores busy; ``streams=N`` runs up to N lanes side by side, each lane a
share of the episodes back to back (at least three a lane), padded only at the end. The same
frames are cached at every ``--streams`` value (``tests/recipes/test_bev_cache.py`` checks the
features are equal), so only the wall clock differs. Each setting caches the whole dataset (pick a small one) under a
temporary name, the settings alternating ``--repeats`` times in one process, so machine load
hits them alike.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="stage-1 run or checkpoint")
    ap.add_argument("--dataset", required=True, help="converted dataset (bevad convert)")
    ap.add_argument("--streams", type=int, nargs="+", default=[1, 16])
    ap.add_argument("--draws", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    import torch

    from bevad.data import bev_cache
    from bevad.data.dataset import BevADDataset
    from bevad.policy import BevADPolicy

    torch.set_num_threads(args.threads)
    policy = BevADPolicy.from_pretrained(args.checkpoint)
    dataset = BevADDataset(args.dataset)
    frames = len(dataset)
    results = {s: [] for s in args.streams}
    try:
        for _ in range(args.repeats):
            for streams in args.streams:
                t0 = time.perf_counter()
                bev_cache.build_bev_cache(
                    policy, args.dataset, draws=args.draws, streams=streams,
                    name=f".bench_streams{streams}", overwrite=True, progress=False,
                )  # fmt: skip
                results[streams].append(time.perf_counter() - t0)
    finally:
        import shutil

        for streams in args.streams:
            shutil.rmtree(
                dataset.root / "bev_cache" / f".bench_streams{streams}", ignore_errors=True
            )
    base = min(results[args.streams[0]])
    rows = {
        s: {
            "seconds": min(t),
            "frames_per_s": frames * args.draws / min(t),
            "speedup": base / min(t),
        }
        for s, t in results.items()
    }
    print(
        f"{len(dataset.episodes)} episodes, {frames} frames x {args.draws} draws, {args.threads} threads"
    )
    print("| streams | seconds | frames/s | speedup |\n|---|---|---|---|")
    for s, r in rows.items():
        print(f"| {s} | {r['seconds']:.1f} | {r['frames_per_s']:.1f} | {r['speedup']:.2f}x |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"rows": rows, "episodes": len(dataset.episodes), "frames": frames, "draws": args.draws,
                 "threads": args.threads, "machine": platform.processor() or platform.machine(),
                 "cpus": os.cpu_count(), "load": os.getloadavg()},
                f, indent=1,
            )  # fmt: skip


if __name__ == "__main__":
    main()
