"""``bevad demo``: the whole flow at a small size on one CPU machine.

    bevad demo                      # about 14 minutes on 2 idle CPU cores
    bevad demo --tiny               # about a minute: a smoke test of every stage
    bevad demo --episodes 48 --perception-steps 1500 --routes 16   # bigger

Stages, each through the same Python API the subcommands use. Training is two-stage, as the
paper trains its ablations (a frozen, pre-trained BEV under a planner trained on its own):

1. collect: the world's privileged expert drives the ``train_<episodes>`` route instances, each
   once clean and ``noise_draws`` times with steering pulses it recovers from (``bevad collect
   --split train_N [--steer-noise --noise-draw K]``); and ``heldout`` episodes on the maps held
   out for evaluation (``--split heldout_N``), for the open-loop score;
2. convert: the training logs -> memmapped dataset with training targets (``bevad convert``);
3. perceive (stage 1): the ``bevad_m`` recipe with the ``tiny`` policy end to end, with the
   map head on (``policy.map.enabled``: the BEV learns the lanes; docs/study.md section 12);
4. cache: the frozen stage-1 BEV along every training stream (``bevad cache-bev``);
5. plan (stage 2): a fresh point planner on the cached BEV, conditioned on the route point 16 m
   ahead, without its ego-speed input at inference and with its distances predicted as an
   offset from constant velocity (``point_path_speed`` with the
   ``target_point_16+ego_off+speed_anchor`` variant of ``bevad study``; docs/study.md sections
   13-14 and 17);
6. score: open-loop PDMS on the held-out-map episodes for BevAD, constant velocity, the
   ego-status MLP (fitted on the clean training logs) and the expert's own log (``bevad score``);
7. drive: the first ``routes`` worldbench-v2 routes (held-out maps) with the policy (PID
   ``brake_speed=0.2``, docs/study.md section 13), the expert and the lane follower (``bevad
   drive``);
8. report: a terminal table and ``report.md`` with the loss curves, a BEV view of planned vs
   expert paths, and the scores.

The map head, the target point, ego speed off, the speed anchor and the lower brake threshold are not the paper's
(they are what made the planner drive in this world, docs/study.md); ``bevad train`` runs the
paper's presets unchanged.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bevad.demo_report import cut_routes, fits_range, pct, write_report

log = logging.getLogger(__name__)

__all__ = ["DemoConfig", "run_demo"]

#: the stage-2 planner: its config and the study variant it trains with
PLANNER_CONFIG = "point_path_speed"
PLANNER_VARIANT = "target_point_16+ego_off+speed_anchor"
#: the BEV-cache name of the demo's stage-1 perception
CACHE_NAME = "demo"
#: the agent names of the report
BEVAD = "bevad (tiny)"


@dataclass
class DemoConfig:
    """Sizes of a demo run.

    Args:
        out: output directory.
        episodes: training route instances (the world's ``train_<episodes>`` split).
        noise_draws: perturbed logs of every training instance on top of its clean one
            (steering pulses the expert recovers from; 0: clean logs only).
        heldout: episodes on the held-out maps, scored open loop.
        max_frames: frames per episode at most (10 Hz; 0: each runs to its route's end).
        height: image height of every camera.
        width: image width.
        perception_steps: stage-1 training steps (end to end, with the map head).
        perception_batch_size: stage-1 snippets per step.
        snippet_length: stage-1 frames per snippet.
        steps: stage-2 planner steps (from the cached BEV, one frame per sample).
        batch_size: stage-2 samples per step.
        routes: closed-loop routes per agent, on the held-out maps.
        route_suite: drive the first ``routes`` routes of this worldbench version (its
            criteria, docs/world_benchmarks.md; empty: ``routes`` drawn on the held-out maps).
        max_ticks: closed-loop ticks per route at most (20 Hz).
        brake_speed: the policy's PID brakes below this desired speed, m/s (the reference: 0.4).
        workers: processes for collection.
        seed: seed of everything.
        threads: torch threads for training and planning (0: torch's default, every core).
    """

    out: Path = Path("runs/demo")
    episodes: int = 16
    noise_draws: int = 1
    heldout: int = 8
    max_frames: int = 0
    height: int = 64
    width: int = 128
    perception_steps: int = 300
    perception_batch_size: int = 4
    snippet_length: int = 4
    steps: int = 1000
    batch_size: int = 32
    routes: int = 16
    route_suite: str = "worldbench-v2"
    max_ticks: int = 1200
    brake_speed: float = 0.2
    workers: int = 2
    seed: int = 0
    threads: int = 0

    @classmethod
    def tiny(cls, out: Path) -> DemoConfig:
        """Every stage at the smallest size that still exercises it (about a minute)."""
        return cls(
            out=out, episodes=3, noise_draws=1, heldout=1, max_frames=70, height=32, width=64,
            perception_steps=3, perception_batch_size=2, snippet_length=3, steps=4, batch_size=4,
            routes=1, route_suite="", max_ticks=40, workers=1, threads=1,
        )  # fmt: skip

    def __post_init__(self) -> None:
        problems = [
            f"{name}={getattr(self, name)!r} (>= {low})"
            for name, low in (
                ("episodes", 1),
                ("noise_draws", 0),
                ("heldout", 1),
                ("max_frames", 0),
                ("perception_steps", 1),
                ("steps", 1),
                ("routes", 1),
                ("max_ticks", 1),
            )  # fmt: skip
            if getattr(self, name) < low
        ]
        if problems:
            raise ValueError(f"demo: bad sizes: {', '.join(problems)}")

    @property
    def draws(self) -> list[int]:
        """The collection draws of every training instance: 0 clean, 1.. perturbed."""
        return list(range(self.noise_draws + 1))


def _stage(name: str):
    log.info("== %s ==", name)
    return time.perf_counter()


def _collect_one(cfg: DemoConfig, out: Path, split: str, draw: int = 0):
    from bevad.world.collect import CollectConfig, collect

    return collect(
        CollectConfig(
            out=out, split=split, seed=cfg.seed, width=cfg.width, height=cfg.height,
            workers=cfg.workers, max_frames=cfg.max_frames or None, steer_noise=draw > 0,
            noise_draw=max(draw, 1),
        )
    )  # fmt: skip


def _collect(cfg: DemoConfig) -> dict:
    train = [
        _collect_one(cfg, cfg.out / "logs" / f"draw{d}", f"train_{cfg.episodes}", d)
        for d in cfg.draws
    ]
    _collect_one(cfg, cfg.out / "heldout", f"heldout_{cfg.heldout}")
    return {"table": train[0].table()}


def _convert(cfg: DemoConfig) -> dict:
    from bevad.data.convert import convert_logs
    from bevad.data.frames import ConvertConfig

    report = convert_logs(
        [cfg.out / "logs" / f"draw{d}" for d in cfg.draws],
        cfg.out / "data",
        ConvertConfig(image_height=cfg.height, image_width=cfg.width),
    )
    return {
        "frames": report.frames,
        "converted": len(report.converted),
        "skipped": len(report.refused) + len(report.failed),
    }


def _common_overrides(cfg: DemoConfig) -> list[str]:
    return [
        "tiny=true",
        f"data.dataset={cfg.out / 'data'}",
        f"policy.perception.image_height={cfg.height}",
        f"policy.perception.image_width={cfg.width}",
        "data.split=all",  # the demo holds out maps, not episodes of its training maps
        "data.val_split=''",
        "val_every=0",
        f"seed={cfg.seed}",
        "device=cpu",
        f"num_threads={cfg.threads}",
    ]


def _perceive(cfg: DemoConfig) -> dict:
    from recipes.config import load_train_config
    from recipes.train_il import recipe_main

    overrides = [
        *_common_overrides(cfg),
        f"output_dir={cfg.out / 'perception'}",
        f"steps={cfg.perception_steps}",
        f"data.batch_size={cfg.perception_batch_size}",
        f"data.snippet_length={cfg.snippet_length}",
        "policy.map.enabled=true",
        "policy.map.weight=5",
        f"log_every={max(1, cfg.perception_steps // 50)}",
        f"save_every={cfg.perception_steps}",
    ]
    return {"last": recipe_main(load_train_config("bevad_m", overrides))}


def _perception_dir(cfg: DemoConfig) -> Path:
    from bevad.train.checkpoint import find_last_checkpoint

    return find_last_checkpoint(cfg.out / "perception") / "pretrained_model"


def _cache(cfg: DemoConfig) -> dict:
    from bevad.data.bev_cache import build_bev_cache
    from bevad.policy import BevADPolicy

    perception = _perception_dir(cfg)
    path = build_bev_cache(
        BevADPolicy.from_pretrained(perception), cfg.out / "data", draws=1, name=CACHE_NAME,
        checkpoint=str(perception), seed=cfg.seed,
    )  # fmt: skip
    return {"cache": str(path)}


def _plan(cfg: DemoConfig) -> dict:
    from bevad.study import INIT_PARTS, variant_overrides
    from recipes.config import load_train_config
    from recipes.train_il import recipe_main

    overrides = [
        *_common_overrides(cfg),
        f"output_dir={cfg.out / 'train'}",
        f"init_from={_perception_dir(cfg)}",
        f"init_parts={INIT_PARTS}",
        f"data.bev_cache={CACHE_NAME}",
        "data.augment=false",  # one un-augmented cache draw
        f"steps={cfg.steps}",
        f"data.batch_size={cfg.batch_size}",
        "data.snippet_length=1",
        f"log_every={max(1, cfg.steps // 50)}",
        f"save_every={cfg.steps}",
        *variant_overrides(PLANNER_VARIANT),
    ]
    return {"last": recipe_main(load_train_config(PLANNER_CONFIG, overrides))}


def _logs(directory: Path) -> list[Path]:
    return sorted(directory.glob("*.mcap"))


def _score(cfg: DemoConfig) -> dict:
    from bevad.navsim_planner import BevADPlanner
    from bevad.navsim_scenes import scenes_from_log
    from bevad.policy import BevADPolicy
    from navsim_adapter.baselines import (
        ConstantVelocityPlanner,
        EgoStatusMLPPlanner,
        HumanPlanner,
        fit_ego_mlps,
    )
    from navsim_adapter.runner import score_scenes

    scenes = [s for p in _logs(cfg.out / "heldout") for s in scenes_from_log(p, cameras=True)]
    if not scenes:
        raise ValueError(
            f"no scoring scenes in the held-out logs of {cfg.out / 'heldout'}: episodes need "
            "at least 6.5 s (65 frames) each; raise --max-frames"
        )
    # The MLP learns from the clean logs: the perturbed ones' futures carry the steering pulses.
    # Its reference is the mean of several fits (one fit's PDMS moves with its initial weights).
    train_scenes = [s for p in _logs(cfg.out / "logs" / "draw0") for s in scenes_from_log(p)]
    if not train_scenes:
        raise ValueError(f"no scenes to fit the ego-status MLP on in {cfg.out / 'logs' / 'draw0'}")
    mlps = fit_ego_mlps(train_scenes, epochs=50, lr=1e-3)

    def evaluate(planner) -> tuple[dict, dict]:
        plans = dict(zip([s.token for s in scenes], planner.plan_batch(scenes), strict=True))
        rows = score_scenes(scenes, plans=plans, workers=1, progress=False)
        valid = [r for r in rows if r.get("valid", True)]
        mean = lambda k: float(np.mean([r[k] for r in valid])) if valid else float("nan")  # noqa: E731
        return plans, {"pdms": mean("score"), "scenes": len(rows), "nc": mean("nc"),
                       "dac": mean("dac"), "ep": mean("ep")}  # fmt: skip

    results, plans_by = {}, {}
    plans_by[BEVAD], results[BEVAD] = evaluate(
        BevADPlanner(BevADPolicy.from_pretrained(cfg.out / "train"))
    )
    results["constant velocity"] = evaluate(ConstantVelocityPlanner())[1]
    fits = [evaluate(EgoStatusMLPPlanner(m))[1] for m in mlps]
    results["ego-status MLP"] = {
        **fits[0],
        **{k: float(np.mean([f[k] for f in fits])) for k in ("pdms", "nc", "dac", "ep")},
        "pdms_fits": [f["pdms"] for f in fits],
    }
    results["expert (log)"] = evaluate(HumanPlanner())[1]
    shown = scenes[:: max(1, len(scenes) // 8)][:8]
    panels = [{"expert": s.human_future, "bevad": plans_by[BEVAD][s.token]} for s in shown]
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
    from bevad.control import ControllerConfig
    from bevad.train.checkpoint import find_last_checkpoint
    from bevad.world.routes import heldout_split

    if cfg.route_suite:
        from bevad.suites.worldbench import worldbench_criteria, worldbench_routes

        routes = worldbench_routes(cfg.route_suite)[: cfg.routes]
        criteria = worldbench_criteria(max_ticks=cfg.max_ticks)
    else:
        routes = heldout_split(cfg.routes, seed=10_000 + cfg.seed)
        criteria = CriteriaConfig(max_ticks=cfg.max_ticks)
    env_cfg = EnvConfig(image_height=cfg.height, image_width=cfg.width, criteria=criteria)
    policy_dir = find_last_checkpoint(cfg.out / "train") / "pretrained_model"
    controller = ControllerConfig(brake_speed=cfg.brake_speed)
    out = {}
    for name, spec in (
        (BEVAD, AgentSpec(kind="policy", checkpoint=str(policy_dir), controller=controller)),
        ("lane follower", AgentSpec(kind="lane_follower")),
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


#: the stages in order: name -> function of the config
STAGES = {
    "collect": _collect,
    "convert": _convert,
    "perceive": _perceive,
    "cache": _cache,
    "plan": _plan,
    "score": _score,
    "drive": _drive,
}


def run_demo(cfg: DemoConfig) -> dict:
    """Run every stage; returns ``{"stages": ..., "timings": ..., "report": path}``."""
    import torch

    cfg.out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    stages, timings = {}, {}
    for name, fn in STAGES.items():
        t0 = _stage(name)
        stages[name] = fn(cfg)
        timings[name] = time.perf_counter() - t0
    report = write_report(cfg, stages, timings)
    return {"stages": stages, "timings": timings, "report": report}


def _print_summary(result: dict) -> None:
    score, drive = result["stages"]["score"]["results"], result["stages"]["drive"]
    print("\nopen loop (PDMS %, held-out maps)")
    for name, r in score.items():
        fits = f"  ({fits_range(r['pdms_fits'])})" if "pdms_fits" in r else ""
        print(f"  {name:20s} {100 * r['pdms']:.1f}{fits}")
    print("closed loop (held-out maps)")
    for name, r in drive.items():
        cut = f"  cut at the tick cap: {r['cut']} (RC {r['cut_RC']:.0f})" if r["cut"] else ""
        print(
            f"  {name:20s} DS {r['DS']:6.1f}  SR {pct(r['SR']):>5} of {r['ended']} ended  "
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


#: CLI options that set a DemoConfig field of the same name
_SIZE_OPTIONS = (
    "episodes", "noise_draws", "heldout", "max_frames", "perception_steps", "steps", "routes",
    "max_ticks", "workers", "seed",
)  # fmt: skip


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.tiny:
        cfg = DemoConfig.tiny(out)
    else:
        h, w = args.size
        cfg = DemoConfig(
            out=out, height=h, width=w, route_suite=args.route_suite,
            **{k: getattr(args, k) for k in _SIZE_OPTIONS},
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
    p.add_argument("--tiny", action="store_true", help="smallest run of every stage (~1 min)")
    p.add_argument("--overwrite", action="store_true", help="delete --out first if it is not empty")
    helps = {
        "episodes": "training route instances (the world's train_N split)",
        "noise_draws": "steering-noise logs per training instance beside its clean one",
        "heldout": "episodes on the held-out maps scored open loop",
        "max_frames": "frames per episode at most (0: to the route's end)",
        "perception_steps": "stage-1 (BEV, end to end) training steps",
        "steps": "stage-2 (planner, cached BEV) training steps",
        "routes": "closed-loop routes per agent",
        "max_ticks": "closed-loop ticks per route at most",
        "workers": "collection processes",
        "seed": "seed of everything",
    }
    for key in _SIZE_OPTIONS:
        default = getattr(d, key)
        p.add_argument(
            "--" + key.replace("_", "-"), type=int, default=default,
            help=f"{helps[key]} (default {default})",
        )  # fmt: skip
    p.add_argument(
        "--route-suite", default=d.route_suite,
        help="worldbench version whose first --routes routes are driven ('': routes drawn on "
        f"the held-out maps; default {d.route_suite})",
    )  # fmt: skip
    p.add_argument(
        "--size", type=_parse_size, default=(d.height, d.width), help="camera HxW (default 64x128)"
    )
    p.set_defaults(func=run)
