"""Compiled metric caches: compile speed, and scoring a navtest-sized cache from the compiled store.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_compiled_cache.py --tokens 12146 \
        --base 600 --workers 2 --source-sample 600

A synthetic cache of ``--tokens`` tokens (navtest has 12,146) in the NAVSIM layout: the
world-style scenes of ``bench_pdms.py`` (a lead vehicle plus ``--agents`` vehicles, PDM-Closed
reference planned once) as lzma pickles of the devkit stand-ins; ``--base`` distinct scenes are
pickled and each pickle is reused for ``tokens / base`` tokens (the token and log come from the
path, as in NAVSIM). Timed side by side in one process: ``compile_metric_cache`` with
``--workers`` processes; ``scenes_for_scoring`` + ``score_scenes`` (constant velocity,
``--workers`` processes) from the compiled store; and, for the ratio, reading ``--source-sample``
tokens from the pickles as scoring does without a store.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

from bench_pdms import build_scenes, timed, with_agents  # noqa: E402

from navsim_adapter.baselines import ConstantVelocityPlanner  # noqa: E402
from navsim_adapter.compiled_cache import compile_metric_cache, scenes_for_scoring  # noqa: E402
from navsim_adapter.metric_cache import load_metric_cache_scenes  # noqa: E402
from navsim_adapter.pdm_closed import plan_pdm_closed_batch  # noqa: E402
from navsim_adapter.pdms import ScorerConfig  # noqa: E402
from navsim_adapter.runner import score_scenes  # noqa: E402
from navsim_adapter.simulation import LQRConfig  # noqa: E402
from tests.navsim_adapter import devkit_standins as dk  # noqa: E402

STANDINS = ("tests.navsim_adapter.devkit_standins",)


def build_cache(root: Path, args) -> list[Path]:
    """``args.tokens`` cache files under ``root`` from ``args.base`` distinct scenes."""
    scenes = with_agents(build_scenes(args.base), args.agents)
    refs = plan_pdm_closed_batch(scenes)
    blobs = []
    for s, ref in zip(scenes, refs, strict=True):
        path = dk.write_cache(dk.metric_cache_from_scene(s, ref, root=root), root, "x", "x")
        blobs.append(path.read_bytes())
    shutil.rmtree(root / "x")
    paths = []
    for i in range(args.tokens):
        path = root / f"log_{i // 200:03d}" / "unknown" / f"tok{i:06d}" / "metric_cache.pkl"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(blobs[i % len(blobs)])
        paths.append(path)
    dk.write_metadata(root, paths)
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tokens", type=int, default=12146)
    ap.add_argument("--base", type=int, default=600)
    ap.add_argument("--agents", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--source-sample", type=int, default=600)
    ap.add_argument("--dir", type=Path, default=None, help="keep the cache here (default: tmp)")
    ap.add_argument(
        "--reuse",
        action="store_true",
        help="the cache in --dir exists already: only compile and score (no rebuilding)",
    )
    ap.add_argument(
        "--score-only",
        action="store_true",
        help="with --reuse: keep the compiled store there too, only time reading and scoring",
    )
    ap.add_argument("--solver", default="pinv", choices=["pinv", "solve"])
    args = ap.parse_args()
    print(f"machine: {os.cpu_count()} CPUs; OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}")
    print(f"load average at start: {os.getloadavg()}")
    tmp = tempfile.mkdtemp() if args.dir is None else str(args.dir)
    root = Path(tmp)
    try:
        if args.reuse:
            paths = sorted(root.glob("log_*/unknown/*/metric_cache.pkl"))
        else:
            paths = build_cache(root, args)
        size = sum(p.stat().st_size for p in paths)
        kw = dict(extra_modules=STANDINS, progress=False, workers=args.workers)
        rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        if args.score_only:
            out, t_comp, c_comp = root / "compiled", float("nan"), float("nan")
        else:
            out, t_comp, c_comp = timed(lambda: compile_metric_cache(root, **kw))
        rss_compile = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        rss_workers = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        store = sum(p.stat().st_size for p in out.iterdir())
        (scenes_c, notes), t_open, c_open = timed(lambda: scenes_for_scoring(root, progress=False))
        assert not [n for n in notes if "compiled" in n], notes
        planner = ConstantVelocityPlanner()
        cfg = ScorerConfig(lqr=LQRConfig(solver=args.solver))
        rows, t_score, c_score = timed(
            lambda: score_scenes(
                scenes_c, planner=planner, cfg=cfg, workers=args.workers, progress=False
            )
        )
        sample = [p.parent.name for p in paths[: args.source_sample]]
        (src, _), t_src, c_src = timed(
            lambda: load_metric_cache_scenes(root, sample, extra_modules=STANDINS, progress=False)
        )
    finally:
        if args.dir is None:
            shutil.rmtree(tmp, ignore_errors=True)
    n = len(paths)
    print(f"peak RSS (MiB): this process {rss_before:.0f} before the compile, {rss_compile:.0f} "
          f"after it; largest decoding worker {rss_workers:.0f}; after scoring "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f}")  # fmt: skip
    built = "a reused cache" if args.reuse else f"{args.base} distinct scenes"
    print(f"{n} tokens ({built}, {args.agents + 1} tracks each)")
    print(f"cache {size / 2**20:.0f} MiB of pickles; compiled store {store / 2**20:.0f} MiB")
    print("| step | wall s | tokens/s (wall) | CPU-ms/token (this process + children) |")
    print("|---|---|---|---|")
    print(f"| compile ({args.workers} processes) | {t_comp:.1f} | {n / t_comp:.0f} | "
          f"{1000 * c_comp / n:.2f} |")  # fmt: skip
    print(f"| open + check + rebuild scenes from the store | {t_open:.1f} | {n / t_open:.0f} | "
          f"{1000 * c_open / n:.2f} |")  # fmt: skip
    print(f"| score ({args.workers} processes, solver {args.solver}) | {t_score:.1f} | {n / t_score:.0f} | "
          f"{1000 * c_score / n:.2f} |")  # fmt: skip
    total = t_open + t_score
    print(f"| **from the compiled store, total** | **{total:.1f}** | **{n / total:.0f}** | |")
    print(f"| read + convert pickles, {len(src)} tokens (1 process) | {t_src:.1f} | "
          f"{len(src) / t_src:.0f} | {1000 * c_src / len(src):.2f} |")  # fmt: skip
    print(f"mean PDMS (constant velocity) {sum(r['score'] for r in rows) / n:.4f}")
    print(f"load average at end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
