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

4. ``ceiling``: the machine's own limit, measured in the same rounds: a pure-Python + numpy
   loop, ``--ceiling-units`` units in 1 process vs half of them in each of 2 processes at once.
   No command can beat this ratio; a command's speed-up over the ceiling's is the share of its
   work that the second worker really got. On a loaded box the ceiling falls towards 1x: the
   kernel's autogroup scheduler gives a session the same share however many processes it runs.

Each command's CPU time splits into its main process's (imports, planning, committing: serial)
and its workers'; ``bound on 2 free cores`` = CPU(1 worker) / (parent CPU + workers' CPU / 2),
the speed-up two idle cores would give (Amdahl), which the load does not change.

Each run records its wall time, the CPU time of its processes (``RUSAGE_CHILDREN``) and the load
average before it. With ``--logs DIR`` convert and score read those logs (e.g. the 48 episodes
of ``bevad collect --episodes 48 --seed 0``) instead of the collected ones.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# `bevad ...` as the console script runs it, and the main process's own CPU time (imports, the
# parent's serial part) written to $BENCH_PARENT_CPU at exit, apart from its workers'.
_WRAP = """
import atexit, os, resource, sys
def _cpu():
    ru = resource.getrusage(resource.RUSAGE_SELF)
    with open(os.environ["BENCH_PARENT_CPU"], "w") as f:
        f.write(str(ru.ru_utime + ru.ru_stime))
atexit.register(_cpu)
from bevad.cli import main
sys.exit(main(sys.argv[1:]))
"""
BEVAD = [sys.executable, "-c", _WRAP]


_CEILING = """
import sys, time
import numpy as np
from concurrent.futures import ProcessPoolExecutor

def unit(seed):
    rng = np.random.default_rng(seed)
    a, acc = rng.standard_normal((64, 64)), 0.0
    for i in range(300000):  # Python loop + small numpy ops, like the simulator and the scorer
        acc += float((a[i % 64] * a[(i * 7) % 64]).sum()) * 1e-9
    return acc

units, procs = int(sys.argv[1]), int(sys.argv[2])
if procs == 1:
    [unit(s) for s in range(units)]
else:
    import multiprocessing as mp
    with ProcessPoolExecutor(procs, mp_context=mp.get_context("fork")) as pool:
        list(pool.map(unit, range(units)))
"""


def _cpu_children() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _run(cmd: list[str]) -> tuple[float, float, float | None]:
    """``(wall s, CPU s, parent CPU s)`` of one command: user + system time of all its
    processes, and of its main process alone (None for the ceiling script)."""
    with tempfile.NamedTemporaryFile("r", suffix=".cpu") as note:
        env = dict(os.environ, OMP_NUM_THREADS="1", BENCH_PARENT_CPU=note.name)
        cpu0, t0 = _cpu_children(), time.perf_counter()
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        wall, cpu = time.perf_counter() - t0, _cpu_children() - cpu0
        text = Path(note.name).read_text().strip()
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return wall, cpu, float(text) if text else None


def _digests(directory: Path) -> dict[str, str]:
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(directory.glob("*.mcap"))
    }


def _median(values: list[float]) -> float:
    v = sorted(values)
    return v[len(v) // 2] if len(v) % 2 else 0.5 * (v[len(v) // 2 - 1] + v[len(v) // 2])


def _tree_digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != ".lock":
            h.update(str(p.relative_to(root)).encode())
            h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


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
    ap.add_argument("--only", nargs="+", default=["ceiling", "collect", "convert", "score"])
    ap.add_argument(
        "--logs", type=Path, default=None, help="logs for convert/score (default: a collection)"
    )
    ap.add_argument("--ceiling-units", type=int, default=4)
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
    if "collect" in args.only and not logs.exists():  # the reference for byte identity
        _run([*collect, "--out", str(logs), "--workers", "2"])
    reference = _digests(logs) if "collect" in args.only else {}
    inputs = args.logs or logs
    frames = {"collect": _frames(logs) if reference else 0, "convert": _frames(inputs)}
    frames["score"], frames["ceiling"] = frames["convert"], args.ceiling_units
    print(f"collect {args.episodes} episodes ({frames['collect']} frames); convert/score "
          f"{len(list(inputs.glob('*.mcap')))} logs ({frames['convert']} frames); in {root}",
          flush=True)  # fmt: skip

    for rnd in range(args.rounds):
        for workers in (1, 2) if rnd % 2 == 0 else (2, 1):
            for what in args.only:
                out = root / f"{what}_{rnd}_{workers}"
                shutil.rmtree(out, ignore_errors=True)
                w = ["--workers", str(workers)]
                if what == "ceiling":
                    cmd = [sys.executable, "-c", _CEILING, str(args.ceiling_units), str(workers)]
                elif what == "collect":
                    cmd = [*collect, "--out", str(out), *w]
                elif what == "convert":
                    cmd = [*BEVAD, "convert", str(inputs), "--out", str(out), "--quiet", *w]
                    cmd += ["--height", str(args.height), "--width", str(args.width)]
                else:
                    out.mkdir()
                    cmd = [*BEVAD, "score", "--scenes", str(inputs), "--planner",
                           "constant_velocity", "--out", str(out / "r.csv"), "--no-progress", *w]  # fmt: skip
                load = os.getloadavg()[0]
                wall, cpu, parent = _run(cmd)
                if what == "collect" and _digests(out) != reference:
                    raise SystemExit(f"{out}: logs differ from {logs} (same seed and sizes)")
                if what == "convert":  # byte-identical datasets whatever the worker count
                    digest = _tree_digest(out)
                    if results.get("convert_digest", digest) != digest:
                        raise SystemExit(f"{out}: the dataset differs from the other runs'")
                    results["convert_digest"] = digest
                row = {"wall_s": wall, "cpu_s": cpu, "parent_cpu_s": parent, "load_before": load}
                results.setdefault(what, {}).setdefault(workers, []).append(row)
                if args.json:  # so far, in case the run is stopped before the summary
                    partial = {k: v for k, v in results.items() if k != "convert_digest"}
                    args.json.write_text(json.dumps({"frames": frames, "results": partial}))
                print(f"round {rnd} {what:8s} workers={workers}: {wall:7.1f} s wall, "
                      f"{cpu:7.1f} s CPU, parent {parent or 0:5.1f} s (load {load:.1f})",
                      flush=True)  # fmt: skip
                shutil.rmtree(out, ignore_errors=True)
    results.pop("convert_digest", None)

    print(f"\n{platform.machine()}, {os.cpu_count()} CPUs, python {platform.python_version()}")
    print(
        "| command | workers | wall s (median) | CPU s (median) | parent CPU s | frames/s | "
        "speed-up | of the ceiling | bound on 2 free cores |\n|---|---|---|---|---|---|---|---|---|"
    )
    summary = {}
    ceiling = None
    for what, by_workers in results.items():
        med = {w: _median([r["wall_s"] for r in rows]) for w, rows in by_workers.items()}
        cpu = {w: _median([r["cpu_s"] for r in rows]) for w, rows in by_workers.items()}
        speed = med[1] / med[2]
        if what == "ceiling":
            ceiling = speed
        parent = {
            w: _median([r["parent_cpu_s"] or 0.0 for r in rows]) for w, rows in by_workers.items()
        }
        # Amdahl from CPU time, whatever the load: one worker needs cpu[1] on one free core;
        # with two free cores the parent's own CPU stays serial and the workers' CPU halves.
        bound = None
        if what != "ceiling":
            bound = cpu[1] / (parent[2] + (cpu[2] - parent[2]) / 2.0)
        for w in sorted(med):
            share = f"{(med[1] / med[w]) / ceiling:.0%}" if ceiling and w == 2 else ""
            bnd = f"{bound:.2f}x" if bound and w == 2 else ""
            print(
                f"| {what} | {w} | {med[w]:.1f} | {cpu[w]:.1f} | {parent[w]:.1f} | "
                f"{frames[what] / med[w]:.1f} | {med[1] / med[w]:.2f}x | {share} | {bnd} |"
            )
        loads = [r["load_before"] for rows in by_workers.values() for r in rows]
        summary[what] = {
            "median_wall_s": med,
            "median_cpu_s": cpu,
            "median_parent_cpu_s": parent,
            "speedup_2": speed,
            "cpu_bound_2": bound,
            "load_before": [min(loads), _median(loads), max(loads)],
        }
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
