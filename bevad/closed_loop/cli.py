"""``bevad drive``: closed-loop routes in the built-in world, or scoring of CARLA results.

    bevad drive --agent expert --routes 50                      # the privileged expert
    bevad drive --agent expert --routes worldbench --out runs/wb # the closed-loop benchmark
    bevad drive --agent expert-plan --routes worldbench         # expert plans through the PID
    bevad drive --agent lane_follower --routes 50 --workers 2
    bevad drive --policy runs/bevad_s/checkpoint --routes 220 --out runs/drive
    bevad drive --agent expert --routes 4 --record-mcap --out runs/drive   # MCAP log per route
    bevad drive --score-results results/*.json --num-routes 220 # real CARLA / Bench2Drive JSONs
    bevad drive --score-results lb2.json --min-speed-penalty drop   # an LB 2.0 run by B2D's rule

Routes come from the world's held-out split (maps never used for training):
``heldout_split(--routes, seed=--route-seed)``, or ``--routes worldbench`` drives the shipped
closed-loop benchmark (full-length routes, no tick cap; ``bevad.suites.worldbench``). The results table shows DS, SR, RC, the penalty,
IR_s, IR_d and the Bench2Drive abilities; ``--out`` also gets ``results.json`` in the CARLA
Leaderboard 2.0 format.

A route whose simulation (or agent) raises is scored as crashed and the others drive on; its
scenario, map, seed, error and traceback go to ``failures.jsonl`` in ``--out`` and the command
exits with status 1 naming it. ``--resume`` with the same ``--out`` keeps that run's completed
routes and drives only the failed and missing ones.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from bevad.closed_loop.metrics import ClosedLoopSummary

log = logging.getLogger(__name__)

FAILURES_FILE = "failures.jsonl"  # one JSON line per route that raised in the latest run


def _summary_dict(s: ClosedLoopSummary) -> dict:
    return {
        "num_routes": s.num_routes,
        "num_records": s.num_records,
        "driving_score": s.driving_score,
        "driving_score_std": s.driving_score_std,
        "success_rate": s.success_rate,
        "route_completion": s.route_completion,
        "infraction_penalty": s.penalty,
        "ir_s": s.ir_s,
        "ir_d": s.ir_d,
        "abilities": s.abilities,
        "infractions_per_km": s.infractions_per_km,
        "efficiency": s.efficiency,
        "missing": s.missing,
        "failed": [list(f) for f in s.failed],
        "started": s.started,
        "duplicates": s.duplicates,
        "score_disagreements": [list(d) for d in s.score_disagreements],
        "denominator": s.denominator,
    }


def _score(args: argparse.Namespace) -> int:
    from bevad.closed_loop.results import score_results

    thresholds = None
    if args.junction_thresholds:
        path = Path(args.junction_thresholds)
        if not path.is_file():
            raise FileNotFoundError(f"--junction-thresholds file {str(path)!r} does not exist")
        thresholds = {str(k): float(v) for k, v in json.loads(path.read_text()).items()}
    summary = score_results(
        args.score_results,
        num_routes=args.num_routes,
        routes_xml=args.routes_xml,
        junction_thresholds=thresholds,
        ability_version=args.ability_version,
        min_speed_penalty={"stored": None, "keep": True, "drop": False}[args.min_speed_penalty],
    )
    print(summary.table())
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.json").write_text(json.dumps(_summary_dict(summary), indent=2))
        print(f"wrote {out / 'summary.json'}")
    return 0


def _completed_records(out: Path, routes: list) -> dict:
    """Records of ``out``'s earlier run to keep on ``--resume``: every route it finished that
    did not raise (those are in its ``failures.jsonl``), checked to be this run's routes."""
    from bevad.closed_loop.results import load_records

    results = out / "results.json"
    if not results.is_file():
        log.info("--resume: %s has no results.json yet; driving every route", out)
        return {}
    failed_path = out / FAILURES_FILE
    failed = set()
    if failed_path.is_file():
        failed = {json.loads(line)["index"] for line in failed_path.read_text().splitlines()}
    records, _ = load_records(results)
    keep = {}
    for r in records:
        if not 0 <= r.index < len(routes) or r.scenario_name != routes[r.index].scenario:
            raise ValueError(
                f"--resume: {results} record {r.route_id} ({r.scenario_name}) is not route "
                f"{r.index} of this run; use the --routes/--route-seed of that run or a new --out"
            )
        if r.index not in failed:
            keep[r.index] = r
    return keep


def _contiguous(indices: list[int]) -> list[tuple[int, int]]:
    """``[a, b)`` stretches of sorted ``indices``: ``[0, 1, 2, 5]`` -> ``[(0, 3), (5, 6)]``."""
    runs: list[tuple[int, int]] = []
    for i in indices:
        if runs and runs[-1][1] == i:
            runs[-1] = (runs[-1][0], i + 1)
        else:
            runs.append((i, i + 1))
    return runs


def _routes_suite(args: argparse.Namespace):
    """The worldbench suite ``--routes`` names, or None for a count of held-out routes."""
    from bevad.suites.files import is_suite, load_suite

    if is_suite(args.routes):
        suite = load_suite(args.routes)
        if suite.name != "worldbench":
            raise ValueError(
                f"--routes {args.routes} is the open-loop test set: bevad score --split worldtest"
            )
        if args.max_ticks is not None:
            raise ValueError(f"{suite.full_name} routes are never cut: leave out --max-ticks")
        return suite
    try:
        n = int(args.routes)
    except ValueError:
        raise ValueError(
            f"--routes must be a number of held-out routes or worldbench[-vN], got {args.routes!r}"
        ) from None
    if n < 1:
        raise ValueError(f"--routes must be >= 1, got {args.routes}")
    return None


def _drive(args: argparse.Namespace) -> int:
    from bevad.closed_loop.criteria import CriteriaConfig
    from bevad.closed_loop.driver import AgentSpec, drive_parallel
    from bevad.closed_loop.env import EnvConfig
    from bevad.closed_loop.metrics import summarize
    from bevad.closed_loop.results import write_results_json
    from bevad.config import load_config
    from bevad.control import ControllerConfig
    from bevad.world.routes import heldout_split

    suite = _routes_suite(args)
    if args.workers < 1 or args.batch < 1:
        raise ValueError(f"--workers and --batch must be >= 1, got {args.workers} and {args.batch}")
    if args.record_mcap and not args.out:
        raise ValueError("--record-mcap needs --out DIR for the logs")
    if args.resume and not args.out:
        raise ValueError("--resume needs --out DIR (the run to resume)")
    kind = "policy" if args.policy else args.agent
    spec = AgentSpec(
        kind=kind, checkpoint=args.policy, model_interval=args.model_interval, device=args.device,
        controller=load_config(ControllerConfig, overrides=args.controller) if args.controller else None,
    )  # fmt: skip
    criteria = CriteriaConfig.leaderboard() if args.leaderboard_criteria else CriteriaConfig()
    if suite is not None:
        criteria.max_ticks = None  # worldbench routes are never cut (their time-out still holds)
    if args.max_ticks is not None:
        if args.max_ticks < 1:
            raise ValueError(f"--max-ticks must be >= 1, got {args.max_ticks}")
        criteria.max_ticks = args.max_ticks
    out = Path(args.out) if args.out else None
    config = EnvConfig(
        image_height=args.height,
        image_width=args.width,
        criteria=criteria,
        record_dir=str(out / "logs") if (out and args.record_mcap) else None,
        wrong_lane_angle=None if args.no_wrong_lane else 120.0,
    )
    if suite is not None:
        from bevad.suites.worldbench import worldbench_routes

        routes = worldbench_routes(suite)
    else:
        routes = heldout_split(int(args.routes), seed=args.route_seed)
    kept = _completed_records(out, routes) if args.resume else {}
    todo = [i for i in range(len(routes)) if i not in kept]
    start = time.perf_counter()
    records, failures = list(kept.values()), []
    for a, b in _contiguous(todo):
        records += drive_parallel(
            routes[a:b],
            spec,
            config,
            workers=args.workers,
            num_envs=args.batch,
            seed=args.seed,
            index_offset=a,
            failures=failures,
        )
    records.sort(key=lambda r: r.index)
    elapsed = time.perf_counter() - start
    summary = summarize(records, num_routes=len(routes))
    resumed = f" ({len(kept)} kept from the earlier run)" if kept else ""
    print(f"{kind}: {len(todo)} routes in {elapsed:.1f} s{resumed}")
    print(summary.table())
    for f in failures:
        print(
            f"FAILED {f['route_id']} ({f['scenario']}, {f['map_id']}, seed {f['seed']}): {f['error']}"
        )
    if out:
        out.mkdir(parents=True, exist_ok=True)
        failures_path = out / FAILURES_FILE
        failures_path.unlink(missing_ok=True)
        if failures:
            failures_path.write_text(
                "".join(json.dumps(f, sort_keys=True) + "\n" for f in failures)
            )
        from bevad.world.rig import default_mounts  # here: the module stays free of torch

        path = write_results_json(
            out / "results.json",
            records,
            len(routes),
            sensors=[mount.name for mount in default_mounts()],
        )
        doc = _summary_dict(summary)
        # what drove: a run with non-default controller settings must say so
        doc["agent"] = {"kind": kind, "checkpoint": args.policy, "controller": args.controller}
        doc["route_failures"] = [{k: v for k, v in f.items() if k != "traceback"} for f in failures]
        (out / "summary.json").write_text(json.dumps(doc, indent=2))
        print(f"wrote {path} and {out / 'summary.json'}")
    if failures:
        where = f"; tracebacks in {out / FAILURES_FILE}" if out else ""
        again = "; rerun with --resume to drive only those" if out else ""
        names = ", ".join(f["route_id"] for f in failures)
        print(f"{len(failures)} route(s) raised: {names}{where}{again}")
        return 1
    return 0


def run(args: argparse.Namespace) -> int:
    if args.score_results:
        return _score(args)
    return _drive(args)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "drive",
        help="closed-loop driving in the world (DS, SR, IR_s, IR_d, abilities), or score CARLA results",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    who = p.add_argument_group("agent")
    who.add_argument(
        "--agent",
        choices=["expert", "expert-plan", "lane_follower"],
        default="expert",
        help="baseline to drive (default: expert; expert-plan: the expert's plan through the "
        "policies' decode, driver and PID controller)",
    )
    who.add_argument(
        "--policy",
        metavar="DIR",
        help="a saved policy (BevADPolicy.save_pretrained directory); overrides --agent",
    )
    who.add_argument(
        "--model-interval",
        type=int,
        default=4,
        help="control ticks per planner call (4: 5 Hz plan at 20 Hz control)",
    )
    who.add_argument("--device", default="cpu", help="torch device of the policy")
    who.add_argument(
        "--controller", action="append", default=[], metavar="KEY=VALUE",
        help="a PID controller setting for --policy / expert-plan (repeatable), e.g. "
        "brake_speed=0.2 or desired_speed_indices=[1,4] (fields of "
        "bevad.control.ControllerConfig; default: BevAD's)",
    )  # fmt: skip
    where = p.add_argument_group("routes")
    where.add_argument(
        "--routes",
        default="20",
        help="held-out routes to drive (default 20), or worldbench[-vN] (the shipped benchmark)",
    )
    where.add_argument(
        "--route-seed", type=int, default=10_000, help="seed of the held-out route split"
    )
    where.add_argument("--seed", type=int, default=0, help="world seed offset (traffic, walkers)")
    where.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    where.add_argument(
        "--batch", type=int, default=4, help="routes run side by side in one batched env per worker"
    )
    where.add_argument(
        "--height", type=int, default=128, help="camera image height (a policy's own size wins)"
    )
    where.add_argument(
        "--width", type=int, default=256, help="camera image width (a policy's own size wins)"
    )
    where.add_argument(
        "--leaderboard-criteria",
        action="store_true",
        help="LB 2.0 thresholds (blocked after 180 s, no 4000-tick cap) instead of Bench2Drive's",
    )
    where.add_argument(
        "--max-ticks",
        type=int,
        help="end each route after this many 20 Hz ticks (Bench2Drive: 4000)",
    )
    where.add_argument(
        "--no-wrong-lane",
        action="store_true",
        help="count only off-road driving as 'outside route lanes', not wrong-way lanes",
    )
    outp = p.add_argument_group("output")
    outp.add_argument(
        "--out", metavar="DIR", help="write results.json (leaderboard format) and summary.json here"
    )
    outp.add_argument(
        "--record-mcap", action="store_true", help="write one MCAP log per route to OUT/logs"
    )
    outp.add_argument(
        "--resume",
        action="store_true",
        help="keep the completed routes of the run in --out, drive only its failed and missing ones",
    )
    score = p.add_argument_group("score CARLA results instead of driving")
    score.add_argument(
        "--score-results",
        nargs="+",
        metavar="FILE",
        help="CARLA Leaderboard 2.0 / Bench2Drive results JSONs (merged)",
    )
    score.add_argument(
        "--num-routes",
        type=int,
        help="planned routes N; missing routes count 0 (default: the routes XML's, else 220 for "
        "Bench2Drive records as merge_route_json.py, else the files' progress; printed)",
    )
    score.add_argument(
        "--routes-xml", metavar="XML", help="the routes XML: N and the scenario type of each route"
    )
    score.add_argument(
        "--junction-thresholds",
        metavar="JSON",
        help="{route id: (c+8)/#waypoints} for the Traffic_Signs junction check",
    )
    score.add_argument(
        "--ability-version",
        choices=["0.0.3", "0.0.4"],
        default="0.0.3",
        help="Bench2Drive multi-ability rule (default 0.0.3, as published)",
    )
    score.add_argument(
        "--min-speed-penalty",
        choices=["stored", "keep", "drop"],
        default="stored",
        help="stored: each record's stored DS, as the official tools (Bench2Drive leaves min speed "
        "out, LB 2.0 keeps it); keep / drop: recompute every DS with / without LB 2.0's min-speed "
        "factor",
    )
    p.set_defaults(func=run)
