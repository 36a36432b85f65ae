"""Do the workers pay off? ``bevad collect``, ``convert`` and ``score`` with 1 and 2 workers.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_workers.py --episodes 8 --max-frames 150 \
        --rounds 2 --json workers.json

Runs the real commands a user runs (separate processes, start-up and pool start-up included) on
the same inputs, alternating ``--workers 1`` and ``--workers 2`` in ``--rounds`` rounds so that a
load change weighs on both sides, and reports wall-clock rates and the speed-up per command:

1. ``bevad collect --episodes E --max-frames F`` (simulate + render six cameras + JPEG + MCAP),
   each run into a fresh directory; the logs of the 1- and 2-worker runs must be byte-identical.
2. ``bevad convert`` of those logs (JPEG decode + targets + memmap append) into a fresh dataset.
3. ``bevad score --planner constant_velocity`` of those logs (PDM-Closed EP reference included).

The load average before each run is recorded: the figures mean something only on a quiet machine
(the speed-up with 2 workers cannot exceed the number of free cores).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BEVAD = [sys.executable, "-m", "bevad.cli"]


def _run(cmd: list[str]) -> float:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return wall


def _digests(directory: Path) -> dict[str, str]:
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(directory.glob("*.mcap"))
    }


def _frames(logs: Path) -> int:
    from bevad.logs.reader import LogReader

    return sum(LogReader(p, decode_images=False).num_frames for p in sorted(logs.glob("*.mcap")))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--max-frames", type=int, default=150)
    ap.add_argument("--seed", type=int, default=4242)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--only", nargs="+", default=["collect", "convert", "score"])
    ap.add_argument("--dir", type=Path, default=None, help="work directory (default: a temp dir)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    root = Path(args.dir or tempfile.mkdtemp(prefix="bench_workers_"))
    root.mkdir(parents=True, exist_ok=True)
    collect = [
        *BEVAD, "collect", "--episodes", str(args.episodes), "--seed", str(args.seed),
        "--width", str(args.width), "--height", str(args.height),
        "--max-frames", str(args.max_frames), "--no-progress",
    ]  # fmt: skip
    results: dict[str, dict[int, list[dict]]] = {}
    logs = root / "logs"
    if not logs.exists():  # the inputs of convert and score, made once
        _run([*collect, "--out", str(logs), "--workers", "2"])
    frames = _frames(logs)
    print(f"{args.episodes} episodes, {frames} frames, in {root}", flush=True)

    reference = _digests(logs)
    for rnd in range(args.rounds):
        for workers in (1, 2) if rnd % 2 == 0 else (2, 1):
            for what in args.only:
                out = root / f"{what}_{rnd}_{workers}"
                shutil.rmtree(out, ignore_errors=True)
                w = ["--workers", str(workers)]
                if what == "collect":
                    cmd = [*collect, "--out", str(out), *w]
                elif what == "convert":
                    cmd = [*BEVAD, "convert", str(logs), "--out", str(out), "--quiet", *w]
                    cmd += ["--height", str(args.height), "--width", str(args.width)]
                else:
                    out.mkdir()
                    cmd = [*BEVAD, "score", "--scenes", str(logs), "--planner",
                           "constant_velocity", "--out", str(out / "r.csv"), "--no-progress", *w]  # fmt: skip
                load = os.getloadavg()[0]
                wall = _run(cmd)
                if what == "collect" and _digests(out) != reference:
                    raise SystemExit(f"{out}: logs differ from {logs} (same seed and sizes)")
                row = {"wall_s": wall, "load_before": load}
                results.setdefault(what, {}).setdefault(workers, []).append(row)
                print(f"round {rnd} {what:8s} workers={workers}: {wall:7.1f} s (load {load:.1f})")
                shutil.rmtree(out, ignore_errors=True)

    print(f"\n{platform.machine()}, {os.cpu_count()} CPUs, python {platform.python_version()}")
    print("| command | workers | wall s (median) | frames/s | speed-up |\n|---|---|---|---|---|")
    summary = {}
    for what, by_workers in results.items():
        med = {
            w: sorted(r["wall_s"] for r in rows)[len(rows) // 2] for w, rows in by_workers.items()
        }
        for w in sorted(med):
            speed = med[1] / med[w]
            print(f"| {what} | {w} | {med[w]:.1f} | {frames / med[w]:.1f} | {speed:.2f}x |")
        summary[what] = {"median_wall_s": med, "speedup_2": med[1] / med[2]}
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "frames": frames,
                    "args": vars(args) | {"dir": str(root), "json": None},
                    "results": results,
                    "summary": summary,
                },
                indent=1,
                default=str,
            )  # fmt: skip
        )
    if args.dir is None:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
