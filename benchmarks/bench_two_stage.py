"""Two-stage EPDMS of worldtest, rendering included: wall clock and CPU per phase.

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/bevad collect --split worldtest --out runs/wt --workers 2
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_two_stage.py --logs runs/wt --workers 2 \
        --planner constant_velocity --json two_stage.json [--max-logs 40]

What ``bevad score --scenes runs/wt --split worldtest --version v2 --two-stage`` runs, in this
process: one log per task (``navsim_adapter.two_stage.score_two_stage_logs``) reads the log,
builds the groups of its curated tokens (stage-2 scenes cut from the log and **rendered** from
the perturbed ego: six cameras, JPEG-coded as the log's images, whatever the planner), plans and
scores both stages with reactive traffic. ``--max-logs`` takes the first N logs of the split
that have tokens (a subset when the whole split costs too much on a shared machine); the
projection to the whole split scales the measured CPU seconds per group by the split's group
count and divides by the workers.

A second pass over a few logs splits the CPU time into phases (reading the log, building and
rendering stage 2, scoring) with one worker.

The load average before the run is recorded: on a shared machine wall clock is a poor figure,
the CPU seconds (this process and its workers) are the better one.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path


def _cpu() -> float:
    s = resource.getrusage(resource.RUSAGE_SELF)
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--logs", required=True, help="worldtest logs (bevad collect --split worldtest)"
    )
    ap.add_argument("--planner", default="constant_velocity")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--max-logs", type=int, default=None)
    ap.add_argument("--phase-logs", type=int, default=3, help="logs of the per-phase pass")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    from bevad.suites.files import load_suite
    from bevad.suites.worldtest import split_tokens
    from bevad.two_stage_scenes import STATS, groups_from_log
    from navsim_adapter.baselines import load_planner
    from navsim_adapter.pdms import ScorerConfig
    from navsim_adapter.two_stage import score_two_stage, score_two_stage_logs

    suite = load_suite("worldtest")
    tokens = split_tokens(suite)
    with_tokens = [e["log"] for e in suite.entries if e["tokens"]]
    found = {p.stem: p for p in Path(args.logs).rglob("*.mcap")}
    logs = [found[name] for name in with_tokens if name in found]
    if args.max_logs:
        logs = logs[: args.max_logs]
    if not logs:
        raise SystemExit(f"no worldtest logs in {args.logs}: bevad collect --split worldtest first")
    split_groups = len(tokens)
    cfg = ScorerConfig(version="v2", traffic="reactive")
    planner = load_planner(args.planner)
    kw = {"stride": 5, "cameras": True, "tokens": tokens}
    load = os.getloadavg()
    c0, t0 = _cpu(), time.perf_counter()
    res, errors = score_two_stage_logs(
        logs, groups_from_log, planner=planner, cfg=cfg, workers=args.workers, reader_kw=kw
    )
    wall, cpu = time.perf_counter() - t0, _cpu() - c0
    n_groups = len(res.groups)
    stage2 = sum(r["stage"] == 2 for r in res.rows)
    per_group_cpu = cpu / n_groups
    out = {
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "load_before": [round(x, 2) for x in load],
        "planner": args.planner,
        "workers": args.workers,
        "logs": len(logs),
        "groups": n_groups,
        "stage1_scenes": len(res.rows) - stage2,
        "stage2_scenes": stage2,
        "wall_s": round(wall, 1),
        "cpu_s": round(cpu, 1),
        "cpu_s_per_group": round(per_group_cpu, 3),
        "split_groups": split_groups,
        "projected_split_cpu_s": round(per_group_cpu * split_groups, 0),
        "projected_split_wall_s_on_workers": round(per_group_cpu * split_groups / args.workers, 0),
        "errors": errors[:5],
        "epdms": {k: round(v, 4) for k, v in res.summary["score"].items()},
    }
    # Phases, one worker, in this process.
    phase = {"read_s": 0.0, "build_render_s": 0.0, "score_s": 0.0, "groups": 0}
    for path in logs[: args.phase_logs]:
        t = time.process_time()
        groups = groups_from_log(path, stride=5, cameras=True, tokens=[])  # read + stage 1 only
        t_read = time.process_time() - t
        t = time.process_time()
        groups = groups_from_log(path, stride=5, cameras=True, tokens=tokens)
        t_build = time.process_time() - t - t_read
        t = time.process_time()
        if groups:
            score_two_stage(groups, planner=planner, cfg=cfg, workers=1, progress=False)
        phase["score_s"] += time.process_time() - t
        phase["read_s"] += t_read
        phase["build_render_s"] += max(t_build, 0.0)
        phase["groups"] += len(groups)
    out["phases_one_worker"] = {k: round(v, 2) for k, v in phase.items()}
    out["stats"] = dict(STATS)
    print(json.dumps(out, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    print(
        f"{n_groups} groups ({len(res.rows) - stage2} + {stage2} scenes) in {wall:.0f} s wall, "
        f"{cpu:.0f} CPU-s ({per_group_cpu:.2f} CPU-s/group); the split's {split_groups} groups: "
        f"~{per_group_cpu * split_groups / args.workers:.0f} s on {args.workers} workers",
        file=sys.stderr,
    )


if __name__ == "__main__":
    main()
