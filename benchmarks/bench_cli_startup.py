"""Start-up time of the ``bevad`` command: ``--version``, ``--help`` and ``train --help``.

    python benchmarks/bench_cli_startup.py --repeats 5
    python benchmarks/bench_cli_startup.py --compare /path/to/other/checkout   # side by side

Each command runs in a fresh interpreter (``python -m bevad.cli ...``); the script reports the
median wall time and the median CPU time the child got (user + sys, from ``os.wait4``). On the
shared development box the wall time is dominated by waiting for a core, so the CPU time is the
figure to compare; ``--compare`` interleaves runs of another checkout (its source put first on
``PYTHONPATH``) so both see the same load.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

COMMANDS = (["--version"], ["--help"], ["train", "--help"])


def _run(args: list[str], source: str | None) -> tuple[float, float]:
    env = dict(os.environ)
    if source:
        env["PYTHONPATH"] = source + os.pathsep + env.get("PYTHONPATH", "")
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "bevad.cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"bevad {' '.join(args)} failed")
    return wall, usage.ru_utime + usage.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--compare", help="another source checkout, run interleaved")
    args = parser.parse_args()
    sources = {"this checkout": None}
    if args.compare:
        sources[args.compare] = args.compare
    for command in COMMANDS:
        times: dict[str, list[tuple[float, float]]] = {name: [] for name in sources}
        for _ in range(args.repeats):
            for name, source in sources.items():
                times[name].append(_run(command, source))
        for name, runs in times.items():
            wall = statistics.median(w for w, _ in runs)
            cpu = statistics.median(c for _, c in runs)
            print(f"bevad {' '.join(command):14s} {name:28s} wall {wall:6.2f} s  cpu {cpu:6.2f} s")


if __name__ == "__main__":
    main()
