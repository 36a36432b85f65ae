"""``bevad study``: PDMS and DS of BevAD planners against training steps and data size.

    bevad study tiny --budget-hours 2 --out runs/study          # about 2 hours on 2 CPU cores
    bevad study tiny --data runs/demo/data --out runs/study2    # reuse a converted dataset
    bevad study tiny --smoke --out /tmp/study                   # every stage, well under a minute

The paper's ablations train planners on a frozen, pre-trained BEV (stage 2); so does the study:

1. data: ``--data DATASET`` (a converted dataset; its manifest names the logs), or collect and
   convert world episodes with the demo's stages (:mod:`bevad.demo`);
2. stage 1: detection-only BEV pre-training (``perception_pretrain tiny=true``), or
   ``--perception RUN`` to reuse one;
3. the frozen-BEV feature cache of that perception (:mod:`bevad.data.bev_cache`);
4. planner runs from the cache (``point_path_speed`` / ``diffusion_path_speed``, ``tiny=true``),
   one per (planner, data size): data sizes are the cumulative scaling splits ``scaling_k`` of the
   training episodes; the runs on the largest size save checkpoints along the way (the steps axis);
5. every checkpoint is scored open loop (PDMS on the evaluation scenes) and closed loop (DS on
   the evaluation routes), with constant velocity and the expert as reference lines;
6. ``report.md``, ``results.json`` and four plots: PDMS and DS against steps and data size.

Evaluation sets: ``--eval-scenes`` are the held-out (``val``) episodes' logs of the dataset by
default (the scenes ``bevad demo`` scores) or a directory of logs (e.g. a ``worldtest``
collection); ``--routes N`` are N routes on the held-out maps (``heldout_split``, as the demo
drives). ``worldtest`` / ``worldbench`` plug in through these two options.

``--budget-hours`` sets the training steps: after stage 1 and the cache, a few cached steps are
timed and the steps per run are chosen so that training takes about half the budget (evaluation
and stage 1 take the rest; the report gives the time each stage took).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)

__all__ = ["StudyConfig", "run_study"]

#: planner kind -> the stage-2 config that trains it (path + speed, frozen BEV)
PLANNER_CONFIGS = {"point": "point_path_speed", "diffusion": "diffusion_path_speed"}


@dataclass
class StudyConfig:
    """Sizes of a study.

    Args:
        out: output directory.
        budget_hours: wall-clock budget; sets ``steps`` (0: use ``steps`` as given).
        data: a converted dataset to reuse (empty: collect ``episodes`` episodes into ``out``).
        episodes: episodes to collect when ``data`` is empty.
        max_frames: frames per collected episode at most.
        height / width: camera image size.
        perception: a stage-1 run to reuse (empty: train one for ``perception_steps``).
        perception_steps: detection-only pre-training steps.
        draws: augmentation draws of the BEV cache (1: no augmentation).
        planners: planner kinds (``point``, ``diffusion``).
        data_sizes: scaling splits ``scaling_k`` to train on (of 5; 4 is every train episode).
        steps: training steps per run (set from ``budget_hours`` when that is > 0).
        checkpoints: checkpoints along the steps axis (on the largest data size).
        batch_size / snippet_length: snippets per step, frames per snippet.
        eval_scenes: logs to score open loop (``val``: the dataset's held-out episodes).
        scene_stride: frames between scoring scenes of a log.
        max_scenes: scoring scenes at most (0: all).
        routes: closed-loop routes on the held-out maps.
        max_ticks: ticks per route at most (20 Hz).
        seed: seed of everything.
        threads: torch threads.
    """

    out: Path = Path("runs/study")
    budget_hours: float = 2.0
    data: str = ""
    episodes: int = 48
    max_frames: int = 150
    height: int = 64
    width: int = 128
    perception: str = ""
    perception_steps: int = 600
    draws: int = 4
    planners: tuple[str, ...] = ("point", "diffusion")
    data_sizes: tuple[int, ...] = (1, 2, 3, 4)
    steps: int = 2000
    checkpoints: int = 4
    batch_size: int = 8
    snippet_length: int = 4
    eval_scenes: str = "val"
    scene_stride: int = 5
    max_scenes: int = 0
    routes: int = 4
    max_ticks: int = 400
    seed: int = 0
    threads: int = 1
    runs: list = field(default_factory=list, repr=False)

    @classmethod
    def smoke(cls, out: Path) -> StudyConfig:
        """Every stage at the smallest size that still exercises it."""
        return cls(
            out=out, budget_hours=0, episodes=3, max_frames=70, height=32, width=64,
            perception_steps=2, draws=1, planners=("point",), data_sizes=(3, 4), steps=4,
            checkpoints=2, batch_size=2, snippet_length=3, scene_stride=20, max_scenes=2,
            routes=1, max_ticks=30,
        )  # fmt: skip


def _image_overrides(cfg: StudyConfig) -> list[str]:
    return [
        "tiny=true",
        f"policy.perception.image_height={cfg.height}",
        f"policy.perception.image_width={cfg.width}",
        f"num_threads={cfg.threads}",
        "device=cpu",
        "progress=false",
    ]


def _dataset(cfg: StudyConfig) -> Path:
    if cfg.data:
        return Path(cfg.data)
    from bevad.demo import DemoConfig, _collect, _convert

    demo = DemoConfig(
        out=cfg.out, episodes=cfg.episodes, max_frames=cfg.max_frames, height=cfg.height,
        width=cfg.width, workers=1, seed=cfg.seed,
    )  # fmt: skip
    if not (cfg.out / "data" / "manifest.json").is_file():
        _collect(demo)
        _convert(demo)
    return cfg.out / "data"


def _pretrain(cfg: StudyConfig, data: Path) -> Path:
    if cfg.perception:
        return Path(cfg.perception)
    from recipes.config import load_train_config
    from recipes.train_il import recipe_main

    run = cfg.out / "bev_pretrain"
    if not (run / "checkpoints" / "last").is_file():
        train_cfg = load_train_config(
            "perception_pretrain",
            [*_image_overrides(cfg), f"data.dataset={data}", f"output_dir={run}",
             f"steps={cfg.perception_steps}", f"save_every={cfg.perception_steps}", "val_every=0",
             f"data.batch_size={cfg.batch_size}", f"data.snippet_length={cfg.snippet_length}",
             f"seed={cfg.seed}", "logger=csv"],
        )  # fmt: skip
        recipe_main(train_cfg)
    return run


def _cache(cfg: StudyConfig, data: Path, perception: Path) -> str:
    from bevad.data.bev_cache import BEVCache, BEVCacheError, build_bev_cache
    from bevad.policy import BevADPolicy

    name = f"study_{perception.resolve().name}"
    try:
        BEVCache(data / "bev_cache" / name)  # reused; the recipe checks that it still fits
    except BEVCacheError:
        policy = BevADPolicy.from_pretrained(perception)
        build_bev_cache(
            policy, data, draws=cfg.draws, name=name, checkpoint=str(perception),
            overwrite=True, seed=cfg.seed,
        )  # fmt: skip
    return name


def _planner_config(cfg: StudyConfig, kind: str, data: Path, perception: Path, cache: str,
                    size: int, steps: int, out: Path):  # fmt: skip
    from recipes.config import load_train_config

    save_every = max(1, steps // cfg.checkpoints)
    return load_train_config(
        PLANNER_CONFIGS[kind],
        [*_image_overrides(cfg), f"data.dataset={data}", f"init_from={perception}",
         f"data.bev_cache={cache}", f"data.split=scaling_{size}", f"steps={steps}",
         f"data.augment={'true' if cfg.draws > 1 else 'false'}",
         f"save_every={save_every}", "val_every=0", f"data.batch_size={cfg.batch_size}",
         f"data.snippet_length={cfg.snippet_length}", f"seed={cfg.seed}", f"output_dir={out}",
         f"log_every={max(1, steps // 50)}", "logger=csv"],
    )  # fmt: skip


def _calibrate_steps(cfg: StudyConfig, data, perception, cache, spent_s: float) -> int:
    """Steps per run so that all runs train in about half of what is left of the budget."""
    from recipes.train_il import ILRecipe

    probe = ILRecipe(
        _planner_config(
            cfg,
            cfg.planners[-1],
            data,
            perception,
            cache,
            cfg.data_sizes[-1],
            8,
            cfg.out / "calibration",
        )  # fmt: skip
    )
    probe.setup()
    probe.train_step(probe.buffer.sample())  # warm-up
    t0 = time.perf_counter()
    for _ in range(5):
        probe.train_step(probe.buffer.sample())
    step_s = (time.perf_counter() - t0) / 5
    probe.cleanup()
    runs = len(cfg.planners) * len(cfg.data_sizes)
    left = max(cfg.budget_hours * 3600 - spent_s, 60.0)
    steps = int(0.5 * left / (runs * step_s))
    log.info("calibration: %.3f s per cached step; %d runs of %d steps", step_s, runs, steps)
    return max(steps, cfg.checkpoints)


def _eval_scenes(cfg: StudyConfig, data: Path) -> list:
    from bevad.data.dataset import BevADDataset
    from bevad.data.splits import resolve_split
    from bevad.navsim_scenes import scenes_from_log

    if cfg.eval_scenes == "val":
        ds = BevADDataset(data)
        val = set(resolve_split(ds.episodes, "val", seed=0) or [])
        logs = [Path(e.source) for e in ds.episodes if e.episode in val]
    else:
        logs = sorted(Path(cfg.eval_scenes).glob("*.mcap"))
    scenes = [s for p in logs for s in scenes_from_log(p, stride=cfg.scene_stride, cameras=True)]
    if cfg.max_scenes:
        scenes = scenes[:: max(1, len(scenes) // cfg.max_scenes)][: cfg.max_scenes]
    if not scenes:
        raise ValueError(
            f"no scoring scenes in {cfg.eval_scenes} ({len(logs)} logs): episodes need at least "
            "6.5 s (65 frames); raise --max-frames or pass --eval-scenes"
        )
    return scenes


def _pdms(planner, scenes) -> float:
    from navsim_adapter.runner import score_scenes

    plans = dict(zip([s.token for s in scenes], planner.plan_batch(scenes), strict=True))
    rows = [r for r in score_scenes(scenes, plans=plans, workers=1, progress=False)]
    valid = [r["score"] for r in rows if r.get("valid", True)]
    return sum(valid) / len(valid) if valid else math.nan


def _drive(cfg: StudyConfig, spec) -> dict:
    from bevad.closed_loop.criteria import CriteriaConfig
    from bevad.closed_loop.driver import drive_parallel
    from bevad.closed_loop.env import EnvConfig
    from bevad.closed_loop.metrics import summarize
    from bevad.world.routes import heldout_split

    routes = heldout_split(cfg.routes, seed=10_000 + cfg.seed)
    criteria = CriteriaConfig()
    criteria.max_ticks = cfg.max_ticks
    env_cfg = EnvConfig(image_height=cfg.height, image_width=cfg.width, criteria=criteria)
    records = drive_parallel(
        routes, spec, env_cfg, workers=1, num_envs=len(routes), seed=cfg.seed, progress=False
    )
    s = summarize(records, num_routes=len(routes))
    return {"DS": s.driving_score, "SR": 100.0 * s.success_rate, "RC": s.route_completion}


def _evaluate(cfg: StudyConfig, checkpoint: Path, scenes) -> dict:
    from bevad.closed_loop.driver import AgentSpec
    from bevad.navsim_planner import BevADPlanner
    from bevad.policy import BevADPolicy

    pdms = _pdms(BevADPlanner(BevADPolicy.from_pretrained(checkpoint / "pretrained_model")), scenes)
    drive = _drive(cfg, AgentSpec(kind="policy", checkpoint=str(checkpoint / "pretrained_model")))
    return {"PDMS": pdms, **drive}


def _references(cfg: StudyConfig, scenes) -> dict:
    from bevad.closed_loop.driver import AgentSpec
    from navsim_adapter.baselines import ConstantVelocityPlanner, HumanPlanner

    return {
        "constant velocity": {"PDMS": _pdms(ConstantVelocityPlanner(), scenes)},
        "expert": {"PDMS": _pdms(HumanPlanner(), scenes), **_drive(cfg, AgentSpec(kind="expert"))},
    }


def _checkpoints(run: Path) -> list[tuple[int, Path]]:
    steps = sorted(p for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    return [(int(p.name), p) for p in steps]


def run_study(cfg: StudyConfig) -> dict:
    """Run every stage; returns the results written to ``results.json``."""
    import torch

    from bevad.data.dataset import BevADDataset
    from bevad.data.splits import resolve_split
    from recipes.train_il import recipe_main

    cfg.out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}

    def lap(name: str, t0: float) -> float:
        timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0
        return time.perf_counter()

    t = time.perf_counter()
    data = _dataset(cfg)
    t = lap("data", t)
    perception = _pretrain(cfg, data)
    t = lap("stage 1 (perception)", t)
    cache = _cache(cfg, data, perception)
    t = lap("BEV cache", t)
    steps = cfg.steps
    if cfg.budget_hours > 0:
        steps = _calibrate_steps(cfg, data, perception, cache, time.perf_counter() - t_start)
    t = lap("calibration", t)
    ds = BevADDataset(data)
    sizes = {
        k: len(resolve_split(ds.episodes, f"scaling_{k}", seed=cfg.seed)) for k in cfg.data_sizes
    }
    scenes = _eval_scenes(cfg, data)
    refs = _references(cfg, scenes)
    t = lap("evaluation", t)
    rows = []
    largest = max(cfg.data_sizes)
    for kind in cfg.planners:
        for size in cfg.data_sizes:
            run = cfg.out / "runs" / f"{kind}_scaling_{size}"
            if not (run / "checkpoints" / "last").is_file():
                recipe_main(_planner_config(cfg, kind, data, perception, cache, size, steps, run))
            t = lap("training", t)
            points = _checkpoints(run) if size == largest else _checkpoints(run)[-1:]
            for step, ckpt in points:
                row = {"planner": kind, "data_size": size, "episodes": sizes[size], "step": step}
                row.update(_evaluate(cfg, ckpt, scenes))
                rows.append(row)
                log.info("study: %s", row)
            t = lap("evaluation", t)
    results = {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
        "steps_per_run": steps,
        "num_scenes": len(scenes),
        "references": refs,
        "rows": rows,
        "timings_s": timings,
        "total_s": time.perf_counter() - t_start,
    }
    (cfg.out / "results.json").write_text(json.dumps(results, indent=1, default=float))
    results["report"] = _report(cfg, results)
    return results


def _plot(series: dict, references: dict, path: Path, *, xlabel: str, ylabel: str) -> Path:
    """One line per planner (markers at the evaluated points), references as dashed lines."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:
        raise ImportError("the study's plots need matplotlib: pip install 'bevad[viz]'") from err
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for name, (xs, ys) in series.items():
        ax.plot(xs, ys, marker="o", label=name)
    for i, (name, value) in enumerate(references.items()):
        ax.axhline(value, linestyle="--", color=f"C{len(series) + i}", label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(f"{ylabel} against {xlabel}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _report(cfg: StudyConfig, results: dict) -> Path:
    rows, refs = results["rows"], results["references"]
    largest = max(cfg.data_sizes)
    last = {(r["planner"], r["data_size"]): r for r in rows}  # the final checkpoint of each run
    plots = []
    for metric in ("PDMS", "DS"):
        ref_lines = {f"{n}": v[metric] for n, v in refs.items() if metric in v}
        by_steps = {
            kind: ([r["step"] for r in rows if r["planner"] == kind and r["data_size"] == largest],
                   [r[metric] for r in rows if r["planner"] == kind and r["data_size"] == largest])
            for kind in cfg.planners
        }  # fmt: skip
        by_data = {
            kind: ([last[kind, k]["episodes"] for k in cfg.data_sizes],
                   [last[kind, k][metric] for k in cfg.data_sizes])
            for kind in cfg.planners
        }  # fmt: skip
        for axis, series, xlabel in (
            ("steps", by_steps, f"training steps ({last[cfg.planners[0], largest]['episodes']} episodes)"),
            ("data", by_data, f"training episodes ({results['steps_per_run']} steps)"),
        ):  # fmt: skip
            path = cfg.out / f"{metric.lower()}_vs_{axis}.png"
            _plot(series, ref_lines, path, xlabel=xlabel, ylabel=metric)
            plots.append(path.name)
    lines = ["# bevad study", "", f"Sizes: {cfg}", "", f"Steps per run: {results['steps_per_run']}"]
    lines += ["", "## Timings", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in results["timings_s"].items()]
    lines += ["", f"## Results ({results['num_scenes']} scenes open loop, {cfg.routes} routes)", ""]
    lines += ["| planner | scaling split | episodes | step | PDMS | DS | SR % | RC |"]
    lines += ["|---|---|---|---|---|---|---|---|"]
    lines += [
        f"| {r['planner']} | {r['data_size']} | {r['episodes']} | {r['step']} | {r['PDMS']:.3f} | "
        f"{r['DS']:.1f} | {r['SR']:.1f} | {r['RC']:.1f} |"
        for r in rows
    ]
    lines += ["", "| reference | PDMS | DS |", "|---|---|---|"]
    lines += [
        f"| {n} | {v['PDMS']:.3f} | {v.get('DS', float('nan')):.1f} |" for n, v in refs.items()
    ]
    lines += [""] + [f"![{p}]({p})" for p in plots]
    path = cfg.out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(",") if v.strip())


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.smoke:
        cfg = StudyConfig.smoke(out)
    else:
        cfg = StudyConfig(
            out=out, budget_hours=args.budget_hours, data=args.data, episodes=args.episodes,
            perception=args.perception, planners=tuple(args.planners.split(",")),
            data_sizes=_ints(args.data_sizes), eval_scenes=args.eval_scenes, routes=args.routes,
            max_ticks=args.max_ticks, seed=args.seed,
        )  # fmt: skip
        if args.steps:
            cfg.steps, cfg.budget_hours = args.steps, 0.0
    unknown = sorted(set(cfg.planners) - set(PLANNER_CONFIGS))
    if unknown:
        raise ValueError(f"--planners: unknown {unknown}; choose from {sorted(PLANNER_CONFIGS)}")
    if not all(0 <= k <= 4 for k in cfg.data_sizes):
        raise ValueError(f"--data-sizes are scaling splits 0..4, got {cfg.data_sizes}")
    results = run_study(cfg)
    print(f"report: {results['report']}")
    return 0


def add_parser(subparsers) -> None:
    d = StudyConfig()
    p = subparsers.add_parser("study", help="PDMS and DS of planners against steps and data size")
    p.add_argument("preset", choices=("tiny",), help="policy size (tiny: the CPU preset)")
    p.add_argument("--out", default="runs/study", help="output directory (default runs/study)")
    p.add_argument("--budget-hours", type=float, default=d.budget_hours, help="wall-clock budget")
    p.add_argument("--steps", type=int, default=0, help="steps per run (overrides the budget)")
    p.add_argument("--data", default="", help="converted dataset to reuse (default: collect)")
    p.add_argument("--episodes", type=int, default=d.episodes, help="episodes to collect")
    p.add_argument("--perception", default="", help="stage-1 run to reuse (default: train one)")
    p.add_argument("--planners", default="point,diffusion", help="planner kinds, comma separated")
    p.add_argument("--data-sizes", default="1,2,3,4", help="scaling splits 0..4, comma separated")
    p.add_argument(
        "--eval-scenes", default="val", help="logs scored open loop: val (held-out) or a directory"
    )
    p.add_argument("--routes", type=int, default=d.routes, help="closed-loop held-out routes")
    p.add_argument("--max-ticks", type=int, default=d.max_ticks, help="ticks per route at most")
    p.add_argument("--seed", type=int, default=d.seed, help="seed of everything")
    p.add_argument("--smoke", action="store_true", help="every stage at the smallest size")
    p.set_defaults(func=run)
