"""Scoring from metric caches: scenes/s of reading + converting + scoring, vs scoring scenes directly.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_metric_cache.py --scenes 300 --agents 20

Scenes are the world-style scenes of ``bench_pdms.py`` (built-in maps, a lead vehicle plus
``--agents`` extra vehicles). Each is written as a NAVSIM-layout metric cache (lzma preset 0
pickles of the devkit stand-ins in ``tests/navsim_adapter/devkit_standins.py``, with the
PDM-Closed reference planned once), then read back. Timed side by side in one process:
find + unpickle + convert, scoring the converted scenes (constant-velocity planner, 1 worker),
and scoring the original scenes with the same explicit references (the baseline).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

from bench_pdms import build_scenes, timed, with_agents  # noqa: E402

from navsim_adapter.baselines import ConstantVelocityPlanner  # noqa: E402
from navsim_adapter.metric_cache import load_metric_cache_scenes  # noqa: E402
from navsim_adapter.pdm_closed import plan_pdm_closed_batch  # noqa: E402
from navsim_adapter.runner import score_scenes  # noqa: E402
from tests.navsim_adapter import devkit_standins as dk  # noqa: E402

STANDINS = ("tests.navsim_adapter.devkit_standins",)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=300)
    ap.add_argument("--agents", type=int, default=20)
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args()
    print(f"machine: {os.cpu_count()} CPUs; OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}")
    scenes = with_agents(build_scenes(args.scenes), args.agents)
    refs = {s.token: r for s, r in zip(scenes, plan_pdm_closed_batch(scenes), strict=True)}
    planner = ConstantVelocityPlanner()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        paths = []
        for s in scenes:
            cache = dk.metric_cache_from_scene(s, refs[s.token], root=root)
            paths.append(dk.write_cache(cache, root, s.log_name, s.token))
        dk.write_metadata(root, paths)
        size = sum(p.stat().st_size for p in paths) / len(paths)
        (cached, errors), t_read, c_read = timed(
            lambda: load_metric_cache_scenes(root, extra_modules=STANDINS, progress=False)
        )
        assert not errors, errors
        _, t_read2, _ = timed(
            lambda: load_metric_cache_scenes(
                root, extra_modules=STANDINS, progress=False, workers=2
            )
        )
    conv = list(cached.values())
    _, t_conv, c_conv = timed(
        lambda: score_scenes(conv, planner=planner, workers=args.workers, progress=False)
    )
    rows_direct, t_dir, c_dir = timed(
        lambda: score_scenes(
            scenes, planner=planner, references=refs, workers=args.workers, progress=False
        )
    )
    n = len(scenes)
    print(f"{n} scenes, {args.agents + 1} agents/scene, {size / 1024:.1f} KiB per cache file")
    print("| step | scenes/s (wall) | CPU-ms/scene |")
    print("|---|---|---|")
    print(f"| read + convert cache | {n / t_read:.0f} | {1000 * c_read / n:.2f} |")
    print(f"| read + convert cache, 2 processes | {n / t_read2:.0f} | |")
    print(f"| score converted scenes | {n / t_conv:.0f} | {1000 * c_conv / n:.2f} |")
    tot, ctot = t_read + t_conv, c_read + c_conv
    print(f"| **from metric cache, total** | **{n / tot:.0f}** | {1000 * ctot / n:.2f} |")
    print(f"| score scenes directly (baseline) | {n / t_dir:.0f} | {1000 * c_dir / n:.2f} |")
    mean = sum(r["score"] for r in rows_direct) / n
    print(f"mean PDMS (constant velocity) {mean:.4f}")


if __name__ == "__main__":
    main()
