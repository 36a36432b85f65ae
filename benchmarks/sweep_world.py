"""Seeded sweep of expert episodes over every scenario and map (no rendering): crashes, success.

    nice -n 10 python benchmarks/sweep_world.py --episodes 1000 --seed 91000 --workers 2 \
        --out sweep.jsonl

Each finished episode is appended to ``--out`` (JSON lines) as it comes, so an interrupted sweep
continues where it stopped when run again with the same arguments, and ``--report`` prints the
tables of whatever a file holds. Prints the per-scenario and per-map tables (Markdown, as in
``docs/world.md``) and every crash with its scenario, map, seed and traceback; exits 1 if any
episode crashed. The seed 91000 is used by no test except the slice test in
``tests/world/test_sweep.py`` (the sweep's first 50 episodes).
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import sys
import time
from dataclasses import asdict
from pathlib import Path

from bevad.world.sweep import SweepEpisode, SweepResult, run_sweep, sweep_plan


def _read(path: Path | None) -> list[SweepEpisode]:
    if path is None or not path.exists():
        return []
    return [SweepEpisode(**json.loads(line)) for line in path.read_text().splitlines() if line]


def _report(result: SweepResult, planned: int | None = None) -> None:
    print(result.format("scenario"))
    print()
    print(result.format("map_id"))
    for e in result.crashes:
        print(f"\nCRASH episode {e.index} ({e.scenario}, {e.map_id}, seed {e.seed}): {e.error}")
        print(e.traceback)
    of = f" of {planned}" if planned else ""
    print(f"\n{len(result.episodes)}{of} episodes, {len(result.crashes)} crashes")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=91_000, help="sampler seed (no test uses 91000)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--max-frames", type=int, default=None, help="cut episodes (default: none)")
    p.add_argument("--out", type=Path, help="JSON lines, one per episode (appended; resumable)")
    p.add_argument("--report", type=Path, help="only print the tables of this JSON lines file")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    if args.report:
        result = SweepResult(sorted(_read(args.report), key=lambda e: e.index))
        _report(result)
        return 1 if result.crashes else 0
    t0 = time.perf_counter()
    plan = sweep_plan(args.episodes, args.seed)
    earlier = [e for e in _read(args.out) if e.index < len(plan)]
    t_plan = time.perf_counter() - t0

    def save(eps: list[SweepEpisode]) -> None:
        if args.out:
            with open(args.out, "a") as f:
                f.writelines(json.dumps(asdict(e), default=str) + "\n" for e in eps)

    new = run_sweep(
        plan,
        workers=args.workers,
        max_frames=args.max_frames,
        skip={e.index for e in earlier},
        on_done=save,
    )
    result = SweepResult(sorted(earlier + new.episodes, key=lambda e: e.index))
    _report(result, len(plan))
    print(
        f"planned in {t_plan:.0f} s; {time.perf_counter() - t0:.0f} s in all with "
        f"{args.workers} workers on {platform.machine()} ({len(earlier)} from an earlier run)"
    )
    return 1 if result.crashes else 0


if __name__ == "__main__":
    sys.exit(main())
