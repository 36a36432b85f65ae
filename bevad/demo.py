"""``bevad demo``: the whole flow at a small size on one CPU machine.

    bevad demo                      # about 10 minutes on 2 CPU cores
    bevad demo --tiny               # under a minute: a smoke test of every stage
    bevad demo --episodes 64 --steps 3000 --size 128x256 --routes 16   # bigger

Stages, each through the same Python API the subcommands use:

1. collect: the world's privileged expert drives scenario routes -> MCAP logs (``bevad collect``);
2. convert: logs -> memmapped dataset with training targets (``bevad convert``);
3. train: the ``bevad_m`` recipe with the ``tiny`` policy (``bevad train``);
4. score: open-loop PDMS on the held-out episodes for BevAD, constant velocity, the ego-status
   MLP (fitted on the training episodes) and the expert's own log (``bevad score``);
5. drive: closed-loop routes on held-out maps with the policy and the expert (``bevad drive``);
6. report: a terminal table and ``report.md`` with the loss curve, a BEV view of planned vs
   expert paths, and the scores.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["DemoConfig", "run_demo"]


@dataclass
class DemoConfig:
    """Sizes of a demo run.

    Args:
        out: output directory.
        episodes: world episodes to collect (about 1 in 10 is held out for scoring).
        max_frames: frames per episode at most (10 Hz).
        height: image height of every camera.
        width: image width.
        steps: training steps.
        batch_size: snippets per step.
        snippet_length: frames per snippet.
        routes: closed-loop routes per agent.
        max_ticks: closed-loop ticks per route at most (20 Hz).
        workers: processes for collection.
        seed: seed of everything.
        threads: torch threads for training and planning (0: torch's default). The tiny model
            is too small to gain from threads, and on a busy 2-core machine two OpenMP threads
            made a training step 4-10x slower than one (docs/benchmarks.md).
    """

    out: Path = Path("runs/demo")
    episodes: int = 12
    max_frames: int = 150
    height: int = 64
    width: int = 128
    steps: int = 250
    batch_size: int = 2
    snippet_length: int = 4
    routes: int = 3
    max_ticks: int = 400
    workers: int = 2
    seed: int = 0
    threads: int = 1

    @classmethod
    def tiny(cls, out: Path) -> DemoConfig:
        """Every stage at the smallest size that still exercises it (well under a minute)."""
        return cls(
            out=out, episodes=3, max_frames=70, height=32, width=64, steps=3,
            snippet_length=3, routes=1, max_ticks=40, workers=1,
        )  # fmt: skip


def _stage(name: str):
    log.info("== %s ==", name)
    return time.perf_counter()


def _collect(cfg: DemoConfig) -> dict:
    from bevad.world.collect import CollectConfig, collect

    result = collect(
        CollectConfig(
            out=cfg.out / "logs", episodes=cfg.episodes, seed=cfg.seed, width=cfg.width,
            height=cfg.height, workers=cfg.workers, max_frames=cfg.max_frames,
        )
    )  # fmt: skip
    return {"table": result.table()}


def _convert(cfg: DemoConfig) -> dict:
    from bevad.data.convert import convert_logs
    from bevad.data.frames import ConvertConfig

    report = convert_logs(
        [cfg.out / "logs"],
        cfg.out / "data",
        ConvertConfig(image_height=cfg.height, image_width=cfg.width),
    )
    return {
        "frames": report.frames,
        "converted": len(report.converted),
        "skipped": len(report.refused) + len(report.failed),
    }


def _train(cfg: DemoConfig) -> dict:
    from recipes.config import load_train_config
    from recipes.train_il import recipe_main

    overrides = [
        "tiny=true",
        f"data.dataset={cfg.out / 'data'}",
        f"output_dir={cfg.out / 'train'}",
        f"steps={cfg.steps}",
        f"data.batch_size={cfg.batch_size}",
        f"data.snippet_length={cfg.snippet_length}",
        f"policy.perception.image_height={cfg.height}",
        f"policy.perception.image_width={cfg.width}",
        f"log_every={max(1, cfg.steps // 50)}",
        f"val_every={max(1, cfg.steps // 5)}",
        f"save_every={cfg.steps}",
        f"seed={cfg.seed}",
        "device=cpu",
    ]
    train_cfg = load_train_config("bevad_m", overrides)
    last = recipe_main(train_cfg)
    return {"last": last}


def _split_logs(cfg: DemoConfig) -> tuple[list[Path], list[Path]]:
    from bevad.data.dataset import BevADDataset
    from bevad.data.splits import resolve_split

    ds = BevADDataset(cfg.out / "data")
    val = set(resolve_split(ds.episodes, "val", seed=0) or [])
    train = [Path(e.source) for e in ds.episodes if e.episode not in val]
    held = [Path(e.source) for e in ds.episodes if e.episode in val]
    return train, held


def _score(cfg: DemoConfig) -> dict:
    from bevad.navsim_planner import BevADPlanner
    from bevad.navsim_scenes import scenes_from_log
    from bevad.policy import BevADPolicy
    from navsim_adapter.baselines import (
        ConstantVelocityPlanner,
        EgoStatusMLPPlanner,
        HumanPlanner,
        fit_ego_mlp,
    )
    from navsim_adapter.ego_mlp import EgoStatusMLP
    from navsim_adapter.runner import score_scenes

    train_logs, held_logs = _split_logs(cfg)
    scenes = [s for p in held_logs for s in scenes_from_log(p, cameras=True)]
    if not scenes:
        raise ValueError(
            f"no scoring scenes in the held-out logs {[p.name for p in held_logs]}: episodes need "
            "at least 6.5 s (65 frames) each; raise --max-frames"
        )
    train_scenes = [s for p in train_logs for s in scenes_from_log(p)]
    mlp = EgoStatusMLP()
    if train_scenes:
        fit_ego_mlp(mlp, train_scenes, epochs=50, lr=1e-3)
    planners = {
        "bevad (tiny)": BevADPlanner(BevADPolicy.from_pretrained(cfg.out / "train")),
        "constant velocity": ConstantVelocityPlanner(),
        "ego-status MLP": EgoStatusMLPPlanner(mlp),
        "expert (log)": HumanPlanner(),
    }
    results, plans_by = {}, {}
    for name, planner in planners.items():
        plans = dict(zip([s.token for s in scenes], planner.plan_batch(scenes), strict=True))
        rows = score_scenes(scenes, plans=plans, workers=1, progress=False)
        valid = [r for r in rows if r.get("valid", True)]
        results[name] = {
            "pdms": float(np.mean([r["score"] for r in valid])) if valid else float("nan"),
            "scenes": len(rows),
            **{
                k: float(np.mean([r[k] for r in valid]))
                for k in ("nc", "dac", "ep")
                if valid and k in valid[0]
            },
        }
        plans_by[name] = plans
    shown = scenes[:: max(1, len(scenes) // 8)][:8]
    panels = [{"expert": s.human_future, "bevad": plans_by["bevad (tiny)"][s.token]} for s in shown]
    return {
        "results": results,
        "panels": panels,
        "panel_titles": [s.token for s in shown],
        "num_scenes": len(scenes),
    }


def _drive(cfg: DemoConfig) -> dict:
    from bevad.closed_loop.criteria import CriteriaConfig
    from bevad.closed_loop.driver import AgentSpec, drive_parallel
    from bevad.closed_loop.env import EnvConfig
    from bevad.closed_loop.metrics import summarize
    from bevad.train.checkpoint import find_last_checkpoint
    from bevad.world.routes import heldout_split

    routes = heldout_split(cfg.routes, seed=10_000 + cfg.seed)
    criteria = CriteriaConfig()
    criteria.max_ticks = cfg.max_ticks
    env_cfg = EnvConfig(image_height=cfg.height, image_width=cfg.width, criteria=criteria)
    policy_dir = find_last_checkpoint(cfg.out / "train") / "pretrained_model"
    out = {}
    for name, spec in (
        ("bevad (tiny)", AgentSpec(kind="policy", checkpoint=str(policy_dir))),
        ("expert", AgentSpec(kind="expert")),
    ):
        records = drive_parallel(
            routes, spec, env_cfg, workers=1, num_envs=len(routes), seed=cfg.seed
        )
        s = summarize(records, num_routes=len(routes))
        out[name] = {
            "DS": s.driving_score,
            "RC": s.route_completion,
            "IR_s": s.ir_s,
            "IR_d": s.ir_d,
            **cut_routes(records),
        }
    return out


def cut_routes(records) -> dict:
    """SR over the routes that ended on their own, and the routes the tick cap cut.

    A route cut at ``max_ticks`` (failure ``TickRuntime``) was neither finished nor failed: it
    counts in neither the numerator nor the denominator of SR, and is reported with its route
    completion (issue 12.6: the demo showed the expert at SR 33 % on routes it was only cut on).

    Returns:
        ``{"SR": percent or None, "ended": n, "cut": n, "cut_RC": mean RC percent or None}``.
    """
    cut = [r for r in records if r.failure == "TickRuntime"]
    ended = [r for r in records if r.failure != "TickRuntime"]
    return {
        "SR": 100.0 * float(np.mean([r.success for r in ended])) if ended else None,
        "ended": len(ended),
        "cut": len(cut),
        "cut_RC": float(np.mean([r.route_completion for r in cut])) if cut else None,
    }


def _pct(value, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _collection_rows(table: list[dict]) -> list[str]:
    """Markdown rows: expert success among the finished episodes, the cut ones apart."""
    out = []
    for r in table:
        rate = "-" if r["success_rate"] is None else f"{r['success_rate']:.0%}"
        cut = f"{r['cut']} (RC {r['cut_rc']:.0%})" if r["cut_rc"] is not None else str(r["cut"])
        out.append(
            f"| {r['scenario']} | {r['episodes']} | {r['frames']} | {r['success']}/{r['finished']}"
            f" ({rate}) | {cut} |"
        )
    return out


def _loss_curve(cfg: DemoConfig) -> tuple[list[float], list[float]]:
    import csv

    path = next((cfg.out / "train" / "logs").rglob("train/loss.csv"), None)
    if path is None:
        return [], []
    steps, values = [], []
    with path.open() as f:
        for row in csv.reader(f):
            try:
                steps.append(float(row[0]))
                values.append(float(row[1]))
            except (ValueError, IndexError):
                continue
    return steps, values


def _report(cfg: DemoConfig, stages: dict, timings: dict) -> Path:
    from bevad.report_plots import bev_plan_view, line_chart

    lines = ["# bevad demo", ""]
    lines += [f"Sizes: {cfg}", ""]
    lines += ["## Timings", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in timings.items()]
    lines += [
        "",
        "## Collection",
        "",
        f"Episodes are cut at {cfg.max_frames} frames to keep the demo small. Expert success "
        "counts only the episodes that reached their route's end (or failed) before that; the "
        "cut ones are neither, and are listed with their mean route completion.",
        "",
        f"| scenario | episodes | frames | expert success (finished) | cut at {cfg.max_frames} "
        "frames (RC) |",
        "|---|---|---|---|---|",
    ]
    lines += _collection_rows(stages["collect"]["table"])
    steps, losses = _loss_curve(cfg)
    if steps:
        line_chart(
            {"train/loss": (steps, losses)},
            cfg.out / "loss.png",
            title="training loss",
            x_label="optimizer step",
            y_label="loss",
            log_y=True,
        )
        lines += ["", "## Training", "", "![loss curve](loss.png)", ""]
    last = stages["train"]["last"]
    lines += [
        f"- {k}: {v:.4f}" for k, v in sorted(last.items()) if k.startswith(("train/loss", "eval/"))
    ]
    score = stages["score"]
    lines += [
        "",
        f"## Open loop (PDMS on {score['num_scenes']} held-out scenes, in %)",
        "",
        "| planner | PDMS | NC | DAC | EP |",
        "|---|---|---|---|---|",
    ]
    for name, r in score["results"].items():
        # Percent, as `bevad score` and the leaderboard print them.
        lines.append(
            f"| {name} | {100 * r['pdms']:.1f} | {100 * r.get('nc', float('nan')):.1f} | "
            f"{100 * r.get('dac', float('nan')):.1f} | {100 * r.get('ep', float('nan')):.1f} |"
        )
    if score["panels"]:
        bev_plan_view(score["panels"], cfg.out / "plans.png", titles=score.get("panel_titles"))
        lines += [
            "",
            "Planned (BevAD) vs expert paths, ego frame, x up:",
            "",
            "![plans](plans.png)",
        ]
    lines += [
        "",
        f"## Closed loop ({cfg.routes} held-out routes, at most {cfg.max_ticks} ticks)",
        "",
        f"Routes still running at {cfg.max_ticks} ticks are cut: SR counts only the routes that "
        "ended on their own; DS and RC count every route.",
        "",
        f"| agent | DS | SR % (ended) | RC | IR_s | IR_d | cut at {cfg.max_ticks} ticks (RC) |",
        "|---|---|---|---|---|---|---|",
    ]
    lines += [
        f"| {n} | {r['DS']:.1f} | {_pct(r['SR'])} ({r['ended']}) | {r['RC']:.1f} | "
        f"{r['IR_s']:.2f} | {r['IR_d']:.2f} | "
        + (f"{r['cut']} (RC {r['cut_RC']:.0f} %) |" if r["cut"] else "0 |")
        for n, r in stages["drive"].items()
    ]
    path = cfg.out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    (cfg.out / "report.json").write_text(
        json.dumps(
            {
                "timings": timings,
                "score": score["results"],
                "drive": stages["drive"],
                "train": last,
            },
            indent=2,
            default=float,
        )
    )
    return path


def run_demo(cfg: DemoConfig) -> dict:
    """Run every stage; returns ``{"stages": ..., "timings": ..., "report": path}``."""
    import torch

    cfg.out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    stages, timings = {}, {}
    for name, fn in (
        ("collect", _collect),
        ("convert", _convert),
        ("train", _train),
        ("score", _score),
        ("drive", _drive),
    ):
        t0 = _stage(name)
        stages[name] = fn(cfg)
        timings[name] = time.perf_counter() - t0
    report = _report(cfg, stages, timings)
    return {"stages": stages, "timings": timings, "report": report}


def _print_summary(result: dict) -> None:
    score, drive = result["stages"]["score"]["results"], result["stages"]["drive"]
    print("\nopen loop (PDMS %, held-out scenes)")
    for name, r in score.items():
        print(f"  {name:20s} {100 * r['pdms']:.1f}")
    print("closed loop (held-out routes)")
    for name, r in drive.items():
        cut = f"  cut at the tick cap: {r['cut']} (RC {r['cut_RC']:.0f})" if r["cut"] else ""
        print(
            f"  {name:20s} DS {r['DS']:6.1f}  SR {_pct(r['SR']):>5} of {r['ended']} ended  "
            f"RC {r['RC']:5.1f}{cut}"
        )
    print("time: " + ", ".join(f"{k} {v:.0f}s" for k, v in result["timings"].items()))
    print(f"report: {result['report']}")


def _parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--size must look like 64x128 (height x width), got {text!r}"
        ) from None
    return h, w


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.tiny:
        cfg = DemoConfig.tiny(out)
    else:
        h, w = args.size
        cfg = DemoConfig(
            out=out, episodes=args.episodes, max_frames=args.max_frames, height=h, width=w,
            steps=args.steps, routes=args.routes, max_ticks=args.max_ticks, workers=args.workers,
            seed=args.seed,
        )  # fmt: skip
    if out.exists() and any(out.iterdir()) and not args.overwrite:
        raise FileExistsError(f"{out} is not empty; pass --overwrite or choose another --out")
    if args.overwrite and out.exists():
        import shutil

        shutil.rmtree(out)
    _print_summary(run_demo(cfg))
    return 0


def add_parser(subparsers) -> None:
    d = DemoConfig()
    p = subparsers.add_parser("demo", help="run the whole flow small, on one CPU machine")
    p.add_argument("--out", default="runs/demo", help="output directory (default runs/demo)")
    p.add_argument("--tiny", action="store_true", help="smallest run of every stage (< 1 min)")
    p.add_argument("--overwrite", action="store_true", help="delete --out first if it is not empty")
    p.add_argument(
        "--episodes", type=int, default=d.episodes, help=f"world episodes (default {d.episodes})"
    )
    p.add_argument(
        "--max-frames", type=int, default=d.max_frames, help="frames per episode at most"
    )
    p.add_argument(
        "--size", type=_parse_size, default=(d.height, d.width), help="camera HxW (default 64x128)"
    )
    p.add_argument("--steps", type=int, default=d.steps, help=f"training steps (default {d.steps})")
    p.add_argument("--routes", type=int, default=d.routes, help="closed-loop routes per agent")
    p.add_argument("--max-ticks", type=int, default=d.max_ticks, help="closed-loop ticks per route")
    p.add_argument("--workers", type=int, default=d.workers, help="collection processes")
    p.add_argument("--seed", type=int, default=d.seed, help="seed of everything")
    p.set_defaults(func=run)
