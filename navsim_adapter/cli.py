"""``bevad score`` and ``bevad leaderboard``.

    bevad score --scenes logs/ --planner constant_velocity --out runs/cv.csv
    bevad score --scenes logs/ --planner human --version v2 --workers 2
    bevad score --scenes navsim_logs/test --maps-root $NUPLAN_MAPS_ROOT --submission submission.pkl
    bevad score --scenes data/val.scenes.pkl --planner runs/bevad_s/checkpoint  # via a loader hook
    bevad score --metric-cache $NAVSIM_EXP_ROOT/metric_cache --submission submission.pkl
    bevad score --metric-cache cache/ --scenes navsim_logs/test --maps-root maps/ --planner human
    bevad score --scenes runs/wt --split worldtest --planner human --version v2 --two-stage
    bevad score --metric-cache cache/ --two-stage --two-stage-split navhard_two_stage.yaml \
        --synthetic-scenes navhard_two_stage/synthetic_scene_pickles --submission sub.pkl --version v2
    bevad leaderboard add --db lb.sqlite --name cv --results runs/cv.csv --split world-val
    bevad leaderboard show --db lb.sqlite --format md
    bevad leaderboard show --db lb.sqlite --format html --out leaderboard.html

``bevad score`` writes NAVSIM's per-token CSV (with an ``average`` row; errors in
``<out>.errors.csv``) and prints a summary. A scene whose plan is bad (wrong number of poses, NaN,
missing token) or whose data is unusable is reported invalid; the rest are scored.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from navsim_adapter.pdms import ScorerConfig
from navsim_adapter.plugins import SCENE_SPLITS, load_entry_points
from navsim_adapter.simulation import LQRConfig

__all__ = ["add_parser", "run_compile", "run_leaderboard", "run_score"]

log = logging.getLogger(__name__)


def add_parser(subparsers) -> None:
    """Register ``score``, ``leaderboard`` and ``compile-metric-cache`` (idempotent)."""
    if "score" not in subparsers.choices:
        _add_score(subparsers)
    if "leaderboard" not in subparsers.choices:
        _add_leaderboard(subparsers)
    if "compile-metric-cache" not in subparsers.choices:
        _add_compile(subparsers)


def _add_compile(subparsers) -> None:
    p = subparsers.add_parser(
        "compile-metric-cache",
        help="decode an official metric cache once into a compiled store that score reads",
        description="Decode every token of an official NAVSIM metric cache once and write "
        "<cache>/compiled/ (memmapped columns with checksums); `bevad score --metric-cache` "
        "then reads it while it is intact and up to date.",
    )
    p.add_argument("cache", help="the metric cache directory")
    p.add_argument("--out", help="store directory (default <cache>/compiled, where score looks)")
    p.add_argument("--workers", type=int, default=1, help="processes decoding the pickles")
    p.add_argument(
        "--cache-module",
        action="append",
        default=[],
        help="extra module allowed in metric-cache pickles besides navsim/nuplan (repeatable)",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run_compile)


def run_compile(args: argparse.Namespace) -> int:
    """``bevad compile-metric-cache``: write the compiled store and say how many tokens."""
    from navsim_adapter.compiled_cache import compile_metric_cache
    from navsim_adapter.metric_cache import MetricCacheError

    try:
        out = compile_metric_cache(
            args.cache,
            args.out,
            extra_modules=args.cache_module,
            workers=args.workers,
            progress=not args.no_progress,
        )
    except MetricCacheError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    manifest = json.loads((Path(out) / "manifest.json").read_text())
    print(f"compiled {manifest['tokens']} tokens into {out}")
    if manifest["errors"]:
        print(f"{len(manifest['errors'])} cache files could not be read", file=sys.stderr)
    return 0


def _add_score(subparsers) -> None:
    p = subparsers.add_parser(
        "score",
        help="open-loop PDMS v1.1 / EPDMS of a planner or a submission",
        description="Score a planner or a submission on NAVSIM-style scenes (PDMS v1.1 or EPDMS v2).",
    )
    p.add_argument(
        "--scenes",
        nargs="+",
        help="world .mcap logs, OpenScene .pkl logs, *.scenes.pkl files or directories "
        "(optional with --metric-cache: then only tokens in both are scored)",
    )
    p.add_argument(
        "--metric-cache",
        help="an official NAVSIM metric cache directory: score against its observation, map, "
        "route and PDM-Closed reference (unpickling needs navsim + nuplan-devkit)",
    )
    p.add_argument(
        "--cache-module",
        action="append",
        default=[],
        help="extra module allowed in metric-cache pickles besides navsim/nuplan (repeatable)",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--planner",
        help="constant_velocity | human | pdm_closed | ego_mlp:WEIGHTS | a checkpoint path",
    )
    src.add_argument("--submission", help="a NAVSIM submission .pkl, or .json / .csv / .parquet")
    p.add_argument(
        "--version",
        choices=("v1.1", "v2"),
        default="v1.1",
        help="metric set (default v1.1, the navtest leaderboard)",
    )
    p.add_argument("--out", default="results.csv", help="per-scene CSV (default results.csv)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all CPUs)")
    p.add_argument("--backend", choices=("process", "ray"), default="process")
    p.add_argument(
        "--ray-address",
        default=None,
        help="existing Ray cluster for --backend ray (default: RAY_ADDRESS, else a local one)",
    )
    p.add_argument("--chunk-size", type=int, default=64, help="scenes per task")
    p.add_argument(
        "--stride", type=int, default=5, help="world logs: frames between scenes (5 = 0.5 s)"
    )
    p.add_argument("--maps-root", help="OpenScene logs: NUPLAN_MAPS_ROOT with the nuPlan GPKG maps")
    p.add_argument(
        "--references",
        help="explicit EP references {token: [40, 3] ego-frame poses at 0.1 s} in any submission "
        "format (e.g. from a metric cache); PDM-Closed is planned for tokens without one",
    )
    p.add_argument(
        "--no-navsim-exact",
        action="store_true",
        help="use the corrected LQR banded matrix instead of NAVSIM's",
    )
    p.add_argument(
        "--solver",
        choices=("pinv", "solve"),
        default="pinv",
        help="LQR least squares (pinv as NAVSIM; solve is faster, same numbers)",
    )
    p.add_argument(
        "--no-human-filter", action="store_true", help="v2: disable the human false-positive filter"
    )
    p.add_argument("--leaderboard", help="also add the result to this leaderboard SQLite file")
    p.add_argument("--name", help="leaderboard entry name (default: planner or submission name)")
    p.add_argument(
        "--split",
        default="custom",
        help="leaderboard split label; worldtest[-vN] also scores exactly that shipped split's "
        "curated tokens of the logs in --scenes (collected with bevad collect --split worldtest)",
    )
    p.add_argument(
        "--two-stage",
        action="store_true",
        help="v2: EPDMS two-stage pseudo-simulation (world logs: synthetic starts rendered from "
        "the world; NAVSIM: --metric-cache + --two-stage-split), reactive traffic",
    )
    p.add_argument(
        "--two-stage-split",
        help="NAVSIM data: a *_two_stage.yaml train_test_split with reactive_all_mapping",
    )
    p.add_argument(
        "--synthetic-scenes",
        help="NAVSIM data: the synthetic_scene_pickles directory (agent input of stage 2)",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run_score)


def _add_leaderboard(subparsers) -> None:
    p = subparsers.add_parser(
        "leaderboard", help="keep and render a local PDMS leaderboard (SQLite)"
    )
    sub = p.add_subparsers(dest="lb_command", metavar="ACTION", required=True)
    add = sub.add_parser("add", help="add a results CSV as an entry")
    add.add_argument("--db", required=True, help="leaderboard SQLite file (created if missing)")
    add.add_argument("--name", required=True)
    add.add_argument("--results", required=True, help="CSV written by bevad score (or NAVSIM)")
    add.add_argument("--split", default="custom")
    add.add_argument("--config", default="{}", help="JSON object describing the run")
    add.add_argument(
        "--replace", action="store_true", help="replace an entry of the same name, version, split"
    )
    show = sub.add_parser("show", help="render the leaderboard")
    show.add_argument("--db", required=True)
    show.add_argument("--version", choices=("v1.1", "v2"), default="v1.1")
    show.add_argument("--split", default=None)
    show.add_argument("--format", choices=("md", "html"), default="md")
    show.add_argument("--out", help="write to this file instead of stdout")
    p.set_defaults(func=run_leaderboard)


def _config(args) -> ScorerConfig:
    return ScorerConfig(
        version=args.version,
        navsim_exact=not args.no_navsim_exact,
        human_penalty_filter=not args.no_human_filter,
        lqr=LQRConfig(navsim_exact=not args.no_navsim_exact, solver=args.solver),
    )


def _split(args: argparse.Namespace):
    """``(split name, scene sources, select)``: a plugin's split checks and narrows ``--scenes``.

    Splits are not navsim_adapter's: the world's ``worldtest`` comes from bevad through the
    ``bevad.scene_splits`` entry point (:mod:`navsim_adapter.plugins`). Any other ``--split`` is
    only a leaderboard label (no selection).
    """
    if args.split is None:
        return None, args.scenes, None
    resolvers = load_entry_points(SCENE_SPLITS)
    if not resolvers:
        log.warning(
            "no %r entry point is installed (pip install -e . again?): --split %s is only a "
            "leaderboard label, no scenes are checked or selected",
            SCENE_SPLITS,
            args.split,
        )
    for resolve in resolvers.values():
        found = resolve(args.split, args.scenes, stride=args.stride, metric_cache=args.metric_cache)
        if found is not None:
            return found
    return args.split, args.scenes, None


def run_score(args: argparse.Namespace) -> int:
    from navsim_adapter.baselines import load_planner
    from navsim_adapter.runner import format_summary, write_results_csv

    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    workers = args.workers or os.cpu_count() or 1
    if args.chunk_size < 1 or args.stride < 1:
        raise ValueError("--chunk-size and --stride must be >= 1")
    cfg = _config(args)
    provider = None
    if args.maps_root:
        from navsim_adapter.openscene import nuplan_map_provider

        provider = nuplan_map_provider(args.maps_root)
    if not args.scenes and not args.metric_cache:
        raise ValueError("give --scenes (logs, scene files) and/or --metric-cache DIR")
    if args.two_stage or args.two_stage_split or args.synthetic_scenes:
        return _run_two_stage(args, cfg, workers, provider)
    split, sources, select = _split(args)
    planner = None
    if args.planner:
        planner = load_planner(args.planner)
    # Camera planners (a BevAD checkpoint) need the images and calibration of world logs.
    cameras = bool(getattr(planner, "requires_cameras", False))
    logs = _logs_to_score_apart(args, planner, select, sources, workers)
    if logs is not None:
        rows = _score_logs_apart(args, cfg, planner, logs, cameras, workers)
    else:
        rows = _score_loaded(args, cfg, planner, select, sources, provider, cameras, workers)
    out = write_results_csv(rows, args.out, cfg)
    print(format_summary(rows, cfg))
    print(f"per-scene results: {out}")
    bad = [r for r in rows if not r["valid"]]
    for r in bad[:10]:
        print(f"  invalid {r['token']}: {r['error']}", file=sys.stderr)
    if len(bad) > 10:
        print(f"  ... and {len(bad) - 10} more in {out}.errors.csv", file=sys.stderr)
    if args.leaderboard:
        from navsim_adapter.leaderboard import Leaderboard, read_results

        results = read_results(out)
        name = args.name or args.planner or Path(args.submission).stem
        config = {
            "planner": args.planner,
            "submission": args.submission,
            "navsim_exact": cfg.navsim_exact,
            "solver": args.solver,
        }
        Leaderboard(args.leaderboard).add(
            name,
            results.version,
            split,
            results.metrics,
            num_scenes=results.num_scenes,
            scene_set=results.scene_set,
            config=config,
        )
        print(f"added {name!r} to {args.leaderboard}")
    return 0


def _logs_to_score_apart(args, planner, select, sources, workers: int) -> list | None:
    """The world logs to read and score one per worker (:func:`navsim_adapter.runner.score_logs`),
    or None where the scenes must first be loaded here: one worker, Ray, a metric cache, a split
    that selects scenes, a submission (its tokens are checked against the scenes first), a
    planner that plans in this process, or sources that are not all world logs."""
    from navsim_adapter.scene_io import world_logs_only

    if (
        workers < 2
        or args.backend != "process"
        or args.metric_cache
        or select is not None
        or planner is None
        or getattr(planner, "plan_in_process", False)
    ):
        return None
    logs = world_logs_only(sources)
    return logs if logs is not None and len(logs) > 1 else None


def _score_logs_apart(args, cfg, planner, logs, cameras: bool, workers: int) -> list[dict]:
    from navsim_adapter.runner import score_logs
    from navsim_adapter.scene import SceneError
    from navsim_adapter.scene_io import world_log_reader
    from navsim_adapter.submission import read_submission

    tokens, rows = score_logs(
        logs,
        world_log_reader(stride=args.stride, cameras=cameras),
        planner=planner,
        cfg=cfg,
        references=read_submission(args.references) if args.references else None,
        workers=workers,
        chunk_size=args.chunk_size,
        progress=not args.no_progress,
    )
    if len(set(tokens)) != len(tokens):
        dup = sorted({t for t in tokens if tokens.count(t) > 1})[:5]
        raise SceneError(f"duplicate scene tokens {dup}: a source was given twice?")
    if not rows:
        raise ValueError(
            f"no scenes in {args.scenes}: logs too short (a scene needs 1.5 s history + 5 s future)?"
        )
    return rows


def _score_loaded(args, cfg, planner, select, sources, provider, cameras: bool, workers: int):
    """Rows of the scenes loaded here first (every source kind, submissions, metric caches)."""
    from navsim_adapter.runner import score_scenes
    from navsim_adapter.scene_io import load_scenes
    from navsim_adapter.submission import read_submission

    plans = None
    if args.metric_cache:
        log_scenes = (
            load_scenes(
                args.scenes,
                stride=args.stride,
                map_provider=provider,
                cameras=cameras,
                workers=workers,
            )
            if args.scenes
            else None
        )
        scenes = _cached_scenes(args, log_scenes, workers)
    else:
        scenes = load_scenes(
            sources, stride=args.stride, map_provider=provider, cameras=cameras, workers=workers
        )
    if select is not None:
        scenes = select(scenes)
    if not scenes and args.metric_cache:
        raise ValueError(
            f"nothing to score: no readable token of --metric-cache {args.metric_cache} is in "
            f"--scenes {args.scenes} (see the notes above)"
        )
    if not scenes:
        raise ValueError(
            f"no scenes in {args.scenes}: logs too short (a scene needs 1.5 s history + 5 s future)?"
        )
    if args.planner is None:
        plans = read_submission(args.submission)
        unknown = sorted(set(plans) - {s.token for s in scenes})
        if len(unknown) == len(plans):
            raise ValueError(
                f"none of the {len(plans)} tokens of {args.submission} (e.g. {unknown[:3]}) is "
                f"among the {len(scenes)} scenes to score (e.g. {[s.token for s in scenes[:3]]}); "
                "was it made for other scenes?"
            )
        if unknown and args.metric_cache:
            print(
                f"metric cache: {len(unknown)} submission tokens have no cache entry, ignored: "
                f"{unknown[:10]}",
                file=sys.stderr,
            )
        elif unknown:
            log.warning(
                "%d submission tokens are not in the scenes (e.g. %s); ignored",
                len(unknown),
                unknown[:3],
            )
    references = read_submission(args.references) if args.references else None
    if planner is not None and getattr(planner, "plan_in_process", False):
        # A torch planner plans here, once, in batches; worker processes only score.
        plans = dict(zip([s.token for s in scenes], planner.plan_batch(scenes), strict=True))
        planner = None
    return score_scenes(
        scenes,
        planner=planner,
        plans=plans,
        cfg=cfg,
        references=references,
        workers=workers,
        backend=args.backend,
        ray_address=args.ray_address,
        chunk_size=args.chunk_size,
        progress=not args.no_progress,
    )


def run_leaderboard(args: argparse.Namespace) -> int:
    from navsim_adapter.leaderboard import Leaderboard, read_results

    if args.lb_command == "add":
        try:
            config = json.loads(args.config)
        except json.JSONDecodeError as err:
            raise ValueError(f"--config is not valid JSON: {err}") from None
        if not isinstance(config, dict):
            raise ValueError(f"--config must be a JSON object, got {args.config!r}")
        # Read and check everything before the database is opened (or created).
        results = read_results(args.results)
        db = Leaderboard(args.db)
        entry = db.add(
            args.name,
            results.version,
            args.split,
            results.metrics,
            num_scenes=results.num_scenes,
            scene_set=results.scene_set,
            config=config,
            replace=args.replace,
        )
        print(
            f"entry {entry}: {args.name} ({results.version}, {args.split}, "
            f"{results.num_scenes} scenes) score {100 * results.metrics['score']:.2f} %"
        )
        return 0
    db = Leaderboard(args.db, create=False)
    text = (
        db.to_markdown(args.version, args.split)
        if args.format == "md"
        else db.to_html(args.version, args.split)
    )
    if args.out:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}")
    else:
        print(text, end="")
    return 0


def _run_two_stage(args: argparse.Namespace, cfg: ScorerConfig, workers: int, provider) -> int:
    """``bevad score --two-stage``: world logs (groups built per log) or NAVSIM's mapping."""
    from dataclasses import replace

    from navsim_adapter.baselines import load_planner
    from navsim_adapter.plugins import TWO_STAGE_READERS
    from navsim_adapter.submission import read_submission
    from navsim_adapter.two_stage import (
        format_two_stage_summary,
        score_two_stage_logs,
        write_two_stage_csv,
    )

    if not args.two_stage:
        raise ValueError("--two-stage-split / --synthetic-scenes need --two-stage")
    if cfg.version != "v2":
        raise ValueError("--two-stage is EPDMS: add --version v2")
    cfg = replace(cfg, traffic="reactive")
    planner = load_planner(args.planner) if args.planner else None
    plans = read_submission(args.submission) if args.submission else None
    cameras = bool(getattr(planner, "requires_cameras", False))
    errors: list[str] = []
    if args.metric_cache:
        result = _two_stage_navsim(args, cfg, planner, plans, workers, provider, cameras)
    else:
        if args.two_stage_split:
            raise ValueError("--two-stage-split reads NAVSIM data: give --metric-cache DIR too")
        split, sources, select = _split(args)
        readers = load_entry_points(TWO_STAGE_READERS)
        from navsim_adapter.scene_io import _expand

        files = list(_expand(sources))
        logs = [p for p in files if p.suffix.lstrip(".") in readers]
        other = [p for p in files if p.suffix.lstrip(".") not in readers]
        if other:
            raise ValueError(
                f"--two-stage builds its synthetic scenes from world logs: {len(other)} inputs are "
                f"not one ({[str(p) for p in other[:3]]}); readers installed for "
                f"{sorted(readers) or 'nothing (pip install -e . again?)'}"
            )
        if not logs:
            raise ValueError(f"no world logs in {args.scenes}")
        tokens = getattr(select, "tokens", None)
        kw = {"stride": args.stride, "cameras": cameras}
        if tokens is not None:
            kw["tokens"] = tokens
        by_suffix: dict[str, list] = {}
        for p in logs:
            by_suffix.setdefault(p.suffix.lstrip("."), []).append(p)
        parts = []
        for suffix, paths in by_suffix.items():
            res, errs = score_two_stage_logs(
                paths,
                readers[suffix],
                planner=planner,
                plans=plans,
                cfg=cfg,
                workers=workers,
                reader_kw=kw,
                progress=not args.no_progress,
            )
            parts.append(res)
            errors += errs
        result = parts[0]
        for res in parts[1:]:
            result.rows += res.rows
            result.groups += res.groups
        if tokens is not None:
            have = {g["token"] for g in result.groups}
            missing = [t for t in tokens if t not in have]
            if missing:
                print(
                    f"two-stage: {len(missing)} of the {len(tokens)} tokens of {split} have no "
                    f"group (their log ends before stage 2 starts), e.g. {missing[:3]}",
                    file=sys.stderr,
                )
        from navsim_adapter.two_stage import summarize

        result.summary = summarize(result.groups, cfg.keys)
    for err in errors[:10]:
        print(f"two-stage: {err}", file=sys.stderr)
    out = write_two_stage_csv(result, args.out, cfg)
    print(format_two_stage_summary(result, cfg))
    print(f"per-scene results: {out} (groups: {out}.groups.csv)")
    return 0


def _two_stage_navsim(args, cfg, planner, plans, workers, provider, cameras):
    """NAVSIM data: the mapping's tokens from the metric cache, stage-2 input from the pickles."""
    from navsim_adapter.scene_io import load_scenes
    from navsim_adapter.two_stage import (
        TwoStageError,
        groups_from_mapping,
        read_synthetic_scene,
        read_two_stage_mapping,
        score_two_stage,
    )

    if not args.two_stage_split:
        raise ValueError(
            "--two-stage on a metric cache needs --two-stage-split (NAVSIM's "
            "navhard_two_stage.yaml, whose reactive_all_mapping names the groups)"
        )
    mapping = read_two_stage_mapping(args.two_stage_split)
    log_scenes = (
        load_scenes(args.scenes, map_provider=provider, cameras=cameras, workers=workers)
        if args.scenes
        else None
    )
    scenes = _cached_scenes(args, log_scenes, workers)
    by_token = {s.token: s for s in scenes}
    files = {}
    if args.synthetic_scenes:
        root = Path(args.synthetic_scenes)
        if not root.is_dir():
            raise TwoStageError(f"--synthetic-scenes {root} is not a directory")
        for _, _, pairs in mapping:
            for tok in (t for p in pairs for t in p):
                f = root / f"{tok}.pkl"
                if f.exists():
                    files[tok] = read_synthetic_scene(f)
    groups, notes = groups_from_mapping(mapping, by_token, files)
    for note in notes[:20]:
        print(f"two-stage: {note}", file=sys.stderr)
    if not groups:
        raise TwoStageError(
            f"none of the {len(mapping)} groups of {args.two_stage_split} has its scenes in "
            f"--metric-cache {args.metric_cache}"
        )
    return score_two_stage(
        groups,
        planner=planner,
        plans=plans,
        cfg=cfg,
        workers=workers,
        progress=not args.no_progress,
    )


def _cached_scenes(args: argparse.Namespace, log_scenes, workers: int) -> list:
    """The scenes of ``--metric-cache`` (with ``--scenes`` logs for their sensors), notes to stderr."""
    from navsim_adapter.compiled_cache import scenes_for_scoring  # loaded only for a cache

    scenes, notes = scenes_for_scoring(
        args.metric_cache,
        log_scenes,
        args.cache_module,
        progress=not args.no_progress,
        workers=workers,
    )
    for note in notes:
        print(f"metric cache: {note}", file=sys.stderr)
    return scenes
