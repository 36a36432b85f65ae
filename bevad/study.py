"""``bevad study``: PDMS and DS of BevAD planners against training steps and data size.

    bevad study tiny --budget-hours 2 --out runs/study          # about 2 hours on 2 CPU cores
    bevad study tiny --data runs/demo/data --out runs/study2    # reuse a converted dataset
    bevad study tiny --smoke --out /tmp/study                   # every stage, well under a minute

The paper's ablations train planners on a frozen, pre-trained BEV (stage 2); so does the study:

1. data: ``--data DATASET`` (a converted dataset; its manifest names the logs), or collect and
   convert ``--episodes`` world episodes (``bevad collect`` + ``bevad convert``);
2. stage 1: detection-only BEV pre-training (``perception_pretrain tiny=true``), or with
   ``--stage1 map`` ``bevad_m`` end to end with the map head (the BEV that drives here), or
   ``--perception RUN`` to reuse one;
3. the frozen-BEV feature cache of that perception (:mod:`bevad.data.bev_cache`);
4. planner runs from the cache (``point_path_speed`` / ``diffusion_path_speed``, ``tiny=true``),
   one per (planner, data size, seed): data sizes are the cumulative scaling splits ``scaling_k``
   of the training episodes or the world's ``train_n``; ``--variants`` add the paper's tokenizer
   and representation ablations on the largest size; the runs on the largest size save
   checkpoints along the way (the steps axis); tokenizer and planner start fresh, only stage 1's
   perception and detection are loaded;
5. every checkpoint is scored open loop (PDMS on the evaluation scenes) and closed loop (DS,
   SR, RC, IR_s, IR_d on the evaluation routes), with constant velocity, an ego-status MLP, the
   expert and the lane follower as references; each score is stored with its run;
6. ``report.md`` (means over seeds), ``results.json`` and four plots: PDMS and DS against steps
   and data size.

    # the paper's tables, two seeds side by side (one core each) in one --out
    bevad study tiny --out runs/s --data D --perception P --seeds 0 --variants point:p1_full &
    bevad study tiny --out runs/s --data D --perception P --seeds 1 --variants point:p1_full

Evaluation sets: ``--eval-scenes`` are the held-out (``val``) episodes' logs of the dataset by
default, or a directory of logs (e.g. a ``worldtest`` collection); ``--routes N`` are N routes
on the held-out maps (``heldout_split``). ``worldtest`` / ``worldbench`` plug in through these
two options.

``--budget-hours`` sets the training steps: after stage 1 and the cache, a few cached steps are
timed and the steps per run are chosen so that training takes about half the budget (evaluation
and stage 1 take the rest; the report gives the time each stage took).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from bevad.files import file_lock, write_json
from bevad.study_report import write_report

log = logging.getLogger(__name__)

__all__ = ["StudyConfig", "run_study"]

#: planner kind -> the stage-2 config that trains it (path + speed, frozen BEV)
PLANNER_CONFIGS = {"point": "point_path_speed", "diffusion": "diffusion_path_speed"}

#: the paper's stage-2 ablations on top of a planner's config (``--variants point:p1_full``)
VARIANTS = {
    # tokenizer (paper Table 2): no masking, no patchifying: every BEV cell is a scene token
    "p1_full": ["policy.tokenizer.pool=1", "policy.tokenizer.unshuffle=1",
                "policy.tokenizer.mask_mode=none", "policy.tokenizer.masking=never"],
    "p1_masked": ["policy.tokenizer.pool=1", "policy.tokenizer.unshuffle=1"],
    # representation (paper Table 3): temporal waypoints instead of path + speed
    "trajectory": ["policy.planner.representation=entangled"],
    # not the paper's: drive-offs from standstill drawn 3x as often (docs/study.md, section 11)
    "drive_off": ["data.drive_off_weight=3"],
    # not the paper's: conditioned on the route point 30 m (16 m) ahead (docs/model.md, target point)
    "target_point": ["policy.planner.target_point=30"],
    "target_point_16": ["policy.planner.target_point=16"],
    # not the reference's for the point estimator: no ego speed at inference (docs/study.md, 14)
    "ego_off": ["policy.head.ego_status_at_inference=false"],
    # not the paper's: distances as an offset from constant velocity (docs/model.md, speed anchor)
    "speed_anchor": ["policy.planner.speed_anchor=3.0"],
}  # fmt: skip


def variant_overrides(variant: str) -> list[str]:
    """The overrides of a variant; ``a+b`` composes variants (``target_point_16+ego_off``).

    Raises:
        ValueError: naming the parts that are not in :data:`VARIANTS`.
    """
    parts = [v for v in variant.split("+") if v] if variant else []
    unknown = [v for v in parts if v not in VARIANTS]
    if unknown or (variant and not parts):
        raise ValueError(
            f"unknown variant {variant!r} ({', '.join(unknown) or 'empty'}); "
            f"variants: {sorted(VARIANTS)}, composed with '+'"
        )
    return [o for v in parts for o in VARIANTS[v]]


#: what the planners load from the stage-1 run: tokenizer and planner always start fresh
INIT_PARTS = "[perception,detection]"

#: ``--drive``: which checkpoints drive closed loop
DRIVE_CHOICES = ("all", "last", "largest", "none")

#: Stage-1 recipes (recipe, run directory under ``--out``, overrides): the paper's detection-only
#: BEV pre-training, or ``bevad_m`` end to end with the map head on the BEV (a deviation: the BEV
#: that drives here, docs/study.md 12 and 15).
STAGE1_RECIPES = {
    "detection": ("perception_pretrain", "bev_pretrain", ()),
    "map": ("bevad_m", "bev_map_pretrain", ("policy.map.enabled=true", "policy.map.weight=5")),
}


@dataclass(frozen=True)
class StudyRun:
    """One planner run: a planner kind on a data split, optionally a variant, one seed."""

    planner: str
    split: str
    variant: str = ""
    seed: int = 0

    @property
    def name(self) -> str:
        return "_".join(filter(None, (self.planner, self.split, self.variant, f"seed{self.seed}")))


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
        perception: a stage-1 run or checkpoint to reuse (empty: train one for
            ``perception_steps``); only its perception and detection weights are used.
        perception_steps: stage-1 training steps.
        stage1: the stage-1 recipe (:data:`STAGE1_RECIPES`): ``detection`` (the paper's
            ``perception_pretrain``) or ``map`` (``bevad_m`` with the map head; section 15 of
            docs/study.md found 300 steps about as good as 1500 for the planner).
        draws: augmentation draws of the BEV cache (1: no augmentation).
        planners: planner kinds (``point``, ``diffusion``).
        data_sizes: training splits, smallest first: ``scaling_k`` (cumulative scaling split k of
            5; ``scaling_4`` is every train episode) or ``train_n`` (the world's first ``n``
            route instances, for logs collected with ``--split train_N``); ints mean ``scaling_k``.
        variants: ``planner:variant`` runs on the largest data size (:data:`VARIANTS`).
        seeds: seeds of the planner runs (empty: ``seed``); data, stage 1, cache and the
            evaluation sets use ``seed``.
        steps: training steps per run (set from ``budget_hours`` when that is > 0).
        checkpoints: checkpoints along the steps axis (on the largest data size).
        batch_size / snippet_length: snippets per step, frames per snippet.
        eval_scenes: logs to score open loop (``val``: the dataset's held-out episodes, or a
            directory of logs).
        eval_split: a worldtest version (``worldtest-v2``): score its curated tokens of the logs
            in ``eval_scenes`` (empty: every ``scene_stride``-th frame).
        scene_stride: frames between scoring scenes of a log.
        max_scenes: scoring scenes at most, evenly spread (0: all).
        routes: closed-loop routes.
        route_suite: a worldbench version whose first ``routes`` routes are driven (empty: routes
            on the held-out maps, ``heldout_split``).
        max_ticks: ticks per route at most (20 Hz).
        drive: which checkpoints are driven closed loop: ``all``, ``last`` (the last checkpoint
            of every run: the closed-loop data-scaling curve), ``largest`` (the last checkpoint
            of the largest data size and of the variants) or ``none``.
        seed: seed of data, stage 1, cache and evaluation.
        threads: torch threads.
        controller: ``KEY=VALUE`` overrides of the PID controller the planners drive with
            (:class:`bevad.control.ControllerConfig`, e.g. ``brake_speed=0.2``; the references
            do not use it). Part of the evaluation key when given.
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
    stage1: str = "detection"
    draws: int = 4
    planners: tuple[str, ...] = ("point", "diffusion")
    data_sizes: tuple = ("scaling_1", "scaling_2", "scaling_3", "scaling_4")
    variants: tuple[str, ...] = ()
    seeds: tuple[int, ...] = ()
    steps: int = 2000
    checkpoints: int = 4
    batch_size: int = 8
    snippet_length: int = 4
    eval_scenes: str = "val"
    eval_split: str = ""
    scene_stride: int = 5
    max_scenes: int = 0
    routes: int = 4
    route_suite: str = ""
    max_ticks: int = 400
    drive: str = "all"
    seed: int = 0
    threads: int = 1
    controller: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.data_sizes = tuple(
            f"scaling_{k}" if isinstance(k, int) else k for k in self.data_sizes
        )
        self.seeds = tuple(self.seeds) or (self.seed,)
        problems = [f"planner {p!r}" for p in self.planners if p not in PLANNER_CONFIGS]
        for spec in self.variants:
            kind, _, variant = spec.partition(":")
            try:
                known = bool(variant_overrides(variant))  # every variant has overrides; "" none
            except ValueError:
                known = False
            if kind not in PLANNER_CONFIGS or not known:
                problems.append(f"variant {spec!r} (planner:variant[+variant])")
        self.controller = tuple(self.controller)
        if self.controller:
            self.controller_config()  # unknown keys and bad values fail here, before training
        for split in self.data_sizes:
            k = split.split("_", 1)[-1]
            if not (split.startswith(("scaling_", "train_")) and k.isdigit()) or (
                split.startswith("scaling_") and int(k) > 4
            ):
                problems.append(f"data size {split!r} (scaling_0..4 or train_<n>)")
        if self.stage1 not in STAGE1_RECIPES:
            problems.append(f"stage1 {self.stage1!r} ({', '.join(STAGE1_RECIPES)})")
        if self.drive not in DRIVE_CHOICES:
            problems.append(f"drive {self.drive!r} ({', '.join(DRIVE_CHOICES)})")
        if problems:
            raise ValueError(
                f"study: unknown {', '.join(problems)}; planners: {sorted(PLANNER_CONFIGS)}, "
                f"variants: {sorted(VARIANTS)}"
            )

    @classmethod
    def smoke(cls, out: Path) -> StudyConfig:
        """Every stage at the smallest size that still exercises it."""
        return cls(
            out=out, budget_hours=0, episodes=3, max_frames=70, height=32, width=64,
            perception_steps=2, draws=1, planners=("point",), data_sizes=(3, 4),
            variants=("point:trajectory",), steps=4, checkpoints=2, batch_size=2, snippet_length=3,
            scene_stride=20, max_scenes=2, routes=1, max_ticks=30,
        )  # fmt: skip

    def study_runs(self) -> list[StudyRun]:
        """Every planner run, in training order (seed by seed)."""
        largest = self.data_sizes[-1]
        runs = []
        for seed in self.seeds:
            runs += [
                StudyRun(k, split, "", seed) for k in self.planners for split in self.data_sizes
            ]
            for spec in self.variants:
                kind, variant = spec.split(":")
                runs.append(StudyRun(kind, largest, variant, seed))
        return runs

    def drives(self, run: StudyRun) -> bool:
        """Whether any checkpoint of ``run`` is driven (``all`` drives every one, the others the
        last)."""
        if self.drive == "largest":
            return run.split == self.data_sizes[-1]
        return self.drive in ("all", "last")

    def controller_config(self):
        """The planners' :class:`bevad.control.ControllerConfig` (None: the defaults)."""
        from bevad.config import load_config
        from bevad.control import ControllerConfig

        return (
            load_config(ControllerConfig, overrides=list(self.controller))
            if self.controller
            else None
        )

    def reference_key(self) -> dict:
        """What makes two reference evaluations comparable."""
        keys = ("eval_scenes", "eval_split", "scene_stride", "max_scenes", "routes", "route_suite",
                "max_ticks", "seed", "height", "width")  # fmt: skip
        return {k: getattr(self, k) for k in keys}

    def eval_key(self) -> dict:
        """What makes two planner evaluations comparable (a stored one is reused only if it
        matches): the reference key and, when given, the controller overrides."""
        key = self.reference_key()
        if self.controller:
            key["controller"] = list(self.controller)
        return key


def _image_overrides(cfg: StudyConfig) -> list[str]:
    return [
        "tiny=true",
        f"policy.perception.image_height={cfg.height}",
        f"policy.perception.image_width={cfg.width}",
        f"num_threads={cfg.threads}",
        "device=cpu",
        "progress=false",
    ]


def _write_json(path: Path, data) -> None:
    write_json(path, data, default=float)


def _dataset(cfg: StudyConfig) -> Path:
    if cfg.data:
        return Path(cfg.data)
    from bevad.data.convert import convert_logs
    from bevad.data.frames import ConvertConfig
    from bevad.world.collect import CollectConfig, collect

    with file_lock(cfg.out / ".data.lock"):
        if not (cfg.out / "data" / "manifest.json").is_file():
            collect(
                CollectConfig(
                    out=cfg.out / "logs", episodes=cfg.episodes, seed=cfg.seed, width=cfg.width,
                    height=cfg.height, workers=1, max_frames=cfg.max_frames,
                )
            )  # fmt: skip
            convert_logs(
                [cfg.out / "logs"],
                cfg.out / "data",
                ConvertConfig(image_height=cfg.height, image_width=cfg.width),
            )
    return cfg.out / "data"


def _pretrain(cfg: StudyConfig, data: Path) -> Path:
    if cfg.perception:
        return Path(cfg.perception)
    from recipes.config import load_train_config
    from recipes.train_il import recipe_main

    run = cfg.out / STAGE1_RECIPES[cfg.stage1][1]
    with file_lock(cfg.out / ".pretrain.lock"):
        if not (run / "checkpoints" / "last").is_file():
            recipe_main(load_train_config(*stage1_recipe(cfg, data, run)))
    return run


def stage1_recipe(cfg: StudyConfig, data: Path, run: Path) -> tuple[str, list[str]]:
    """The stage-1 recipe name and its overrides (``cfg.stage1``), training into ``run``."""
    recipe, _, extra = STAGE1_RECIPES[cfg.stage1]
    overrides = [*_image_overrides(cfg), f"data.dataset={data}", f"output_dir={run}",
                 f"steps={cfg.perception_steps}", f"save_every={cfg.perception_steps}",
                 "val_every=0", f"data.batch_size={cfg.batch_size}",
                 f"data.snippet_length={cfg.snippet_length}", f"seed={cfg.seed}", "logger=csv",
                 *extra]  # fmt: skip
    return recipe, overrides


def cache_name(perception: Path) -> str:
    """The study's BEV-cache name for a perception: ``study_RUN_STEP_DIGEST`` for
    ``RUN/checkpoints/STEP/pretrained_model`` (``study_DIR_DIGEST`` otherwise). The digest of the
    resolved path tells apart perceptions whose run directories share a name (``a/train`` and
    ``b/train``), which would otherwise reuse each other's cache."""
    path = perception.resolve()
    if path.name == "pretrained_model":
        label = f"{path.parents[2].name}_{path.parent.name}"
    else:
        label = path.name
    return f"study_{label}_{hashlib.sha1(str(path).encode()).hexdigest()[:8]}"


def _cache(cfg: StudyConfig, data: Path, perception: Path) -> str:
    from bevad.data.bev_cache import BEVCache, BEVCacheError, build_bev_cache
    from bevad.policy import BevADPolicy

    name = cache_name(perception)
    with file_lock(cfg.out / ".cache.lock"):
        try:
            BEVCache(data / "bev_cache" / name)  # reused; the recipe checks that it still fits
        except BEVCacheError:
            policy = BevADPolicy.from_pretrained(perception)
            build_bev_cache(
                policy, data, draws=cfg.draws, name=name, checkpoint=str(perception),
                overwrite=True, seed=cfg.seed,
            )  # fmt: skip
    return name


def _planner_config(cfg: StudyConfig, run: StudyRun, data: Path, perception: Path, cache: str,
                    steps: int, out: Path):  # fmt: skip
    from recipes.config import load_train_config

    save_every = max(1, steps // cfg.checkpoints)
    return load_train_config(
        PLANNER_CONFIGS[run.planner],
        [*_image_overrides(cfg), f"data.dataset={data}", f"init_from={perception}",
         f"init_parts={INIT_PARTS}", f"data.bev_cache={cache}", f"data.split={run.split}",
         f"steps={steps}", f"data.augment={'true' if cfg.draws > 1 else 'false'}",
         f"save_every={save_every}", "val_every=0", f"data.batch_size={cfg.batch_size}",
         f"data.snippet_length={cfg.snippet_length}", f"seed={run.seed}", f"output_dir={out}",
         f"log_every={max(1, steps // 50)}", "logger=csv", *variant_overrides(run.variant)],
    )  # fmt: skip


def _calibrate_steps(cfg: StudyConfig, data, perception, cache, spent_s: float) -> int:
    """Steps per run so that all runs train in about half of what is left of the budget."""
    from recipes.train_il import ILRecipe

    probe_run = StudyRun(cfg.planners[-1], cfg.data_sizes[-1], "", cfg.seeds[0])
    probe = ILRecipe(
        _planner_config(cfg, probe_run, data, perception, cache, 8, cfg.out / "calibration")
    )
    probe.setup()
    probe.train_step(probe.buffer.sample())  # warm-up
    t0 = time.perf_counter()
    for _ in range(5):
        probe.train_step(probe.buffer.sample())
    step_s = (time.perf_counter() - t0) / 5
    probe.cleanup()
    runs = len(cfg.study_runs())
    left = max(cfg.budget_hours * 3600 - spent_s, 60.0)
    steps = int(0.5 * left / (runs * step_s))
    log.info("calibration: %.3f s per cached step; %d runs of %d steps", step_s, runs, steps)
    return max(steps, cfg.checkpoints)


def _eval_scenes(cfg: StudyConfig, data: Path) -> list:
    from bevad.data.dataset import BevADDataset
    from bevad.data.splits import resolve_split
    from bevad.navsim_scenes import scenes_from_log

    if cfg.eval_split:
        from bevad.suites import load_suite
        from bevad.suites.worldtest import log_paths, split_tokens

        suite = load_suite(cfg.eval_split)
        tokens = split_tokens(suite)
        if cfg.max_scenes:
            tokens = tokens[:: max(1, len(tokens) // cfg.max_scenes)][: cfg.max_scenes]
        wanted = set(tokens)
        needed = {e["log"] for e in suite.entries if wanted & set(e["tokens"])}
        logs = [p for p in log_paths([cfg.eval_scenes], suite) if p.stem in needed]
        by_token = {
            s.token: s
            for p in logs
            for s in scenes_from_log(p, stride=suite.data["stride"], cameras=True)
            if s.token in wanted
        }
        missing = sorted(wanted - set(by_token))
        if missing:
            raise ValueError(
                f"{suite.full_name}: {len(missing)} curated tokens are not in the logs of "
                f"{cfg.eval_scenes}, e.g. {missing[:3]} (collect them with `bevad collect --split "
                f"{suite.full_name}`)"
            )
        return [by_token[t] for t in tokens]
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


def _routes(cfg: StudyConfig) -> list:
    if cfg.route_suite:
        from bevad.suites.worldbench import worldbench_routes

        return worldbench_routes(cfg.route_suite)[: cfg.routes]
    from bevad.world.routes import heldout_split

    return heldout_split(cfg.routes, seed=10_000 + cfg.seed)


def _drive(cfg: StudyConfig, spec) -> dict:
    from bevad.closed_loop.criteria import CriteriaConfig
    from bevad.closed_loop.driver import drive_parallel
    from bevad.closed_loop.env import EnvConfig
    from bevad.closed_loop.metrics import summarize

    routes = _routes(cfg)
    if cfg.route_suite:
        from bevad.suites.worldbench import worldbench_criteria

        criteria = worldbench_criteria()
    else:
        criteria = CriteriaConfig()
    criteria.max_ticks = cfg.max_ticks
    env_cfg = EnvConfig(image_height=cfg.height, image_width=cfg.width, criteria=criteria)
    records = drive_parallel(
        routes, spec, env_cfg, workers=1, num_envs=len(routes), seed=cfg.seed, progress=False
    )
    s = summarize(records, num_routes=len(routes))
    return {
        "DS": s.driving_score, "SR": 100.0 * s.success_rate, "RC": s.route_completion,
        "IR_s": s.ir_s, "IR_d": s.ir_d,
    }  # fmt: skip


def _evaluate(cfg: StudyConfig, checkpoint: Path, scenes, drive: bool) -> dict:
    from bevad.closed_loop.driver import AgentSpec
    from bevad.navsim_planner import BevADPlanner
    from bevad.policy import BevADPolicy

    model = checkpoint / "pretrained_model"
    out = {"PDMS": _pdms(BevADPlanner(BevADPolicy.from_pretrained(model)), scenes)}
    if drive:
        spec = AgentSpec(kind="policy", checkpoint=str(model), controller=cfg.controller_config())
        out.update(_drive(cfg, spec))
    return out


#: How the stored references were made; a study made under an older version computes them again.
#: 2: the ego-status MLP is the mean of seeded fits, on pulse-free futures (docs/study.md 16).
REFERENCES_VERSION = 2


def _references(cfg: StudyConfig, data: Path, scenes) -> dict:
    """Constant velocity, ego-status MLPs fitted on the study's training logs (the mean PDMS of
    ``MLP_REFERENCE_SEEDS`` fits) and the expert's log open loop; the expert and the lane
    follower closed loop. Computed once per ``--out``."""

    from bevad.closed_loop.driver import AgentSpec
    from bevad.data.dataset import BevADDataset
    from bevad.navsim_scenes import scenes_from_log
    from navsim_adapter.baselines import (
        MLP_REFERENCE_SEEDS,
        ConstantVelocityPlanner,
        EgoStatusMLPPlanner,
        HumanPlanner,
        fit_ego_mlps,
    )

    path = cfg.out / "references.json"
    with file_lock(cfg.out / ".references.lock"):
        if path.is_file():
            stored = json.loads(path.read_text())
            if (
                stored.get("eval_key") == cfg.reference_key()
                and stored.get("version") == REFERENCES_VERSION
            ):
                return stored["references"]
        logs = {Path(e.source) for e in BevADDataset(data).episodes}
        # the futures the planners learn from: none that runs into a steering pulse
        train = [
            s
            for p in sorted(logs)
            for s in scenes_from_log(p, stride=cfg.scene_stride, pulse_free=True)
        ]
        mlps = fit_ego_mlps(train, epochs=50, lr=1e-3)
        mlp_pdms = [_pdms(EgoStatusMLPPlanner(m), scenes) for m in mlps]
        mlp_mean = sum(mlp_pdms) / len(mlp_pdms)
        refs = {
            "constant velocity": {"PDMS": _pdms(ConstantVelocityPlanner(), scenes)},
            # the mean over fits: one fit's PDMS moves with its initial weights
            "ego-status MLP": {"PDMS": mlp_mean, "PDMS_fits": mlp_pdms},
            "expert": {"PDMS": _pdms(HumanPlanner(), scenes), **_drive(cfg, AgentSpec("expert"))},
            "lane follower": _drive(cfg, AgentSpec("lane_follower")),
        }
        _write_json(
            path,
            {
                "eval_key": cfg.reference_key(),
                "version": REFERENCES_VERSION,
                "mlp_seeds": list(MLP_REFERENCE_SEEDS),
                "references": refs,
                "num_scenes": len(scenes),
            },
        )
    return refs


def _checkpoints(run: Path) -> list[tuple[int, Path]]:
    steps = sorted(p for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    return [(int(p.name), p) for p in steps]


def _train(cfg: StudyConfig, run: StudyRun, data, perception, cache, steps: int) -> Path:
    """Train one run unless it reached ``steps``: a run stopped after a checkpoint is resumed,
    one stopped before any is started again. Its wall time and samples/s (of the steps trained
    in this call) go to ``train_time.json``."""
    from recipes.train_il import recipe_main

    out = cfg.out / "runs" / run.name
    last = out / "checkpoints" / "last"
    done = int(last.read_text()) if last.is_file() else 0
    if done < steps:
        if done:
            log.info("study: %s stopped at step %d of %d, resuming", run.name, done, steps)
        t0 = time.perf_counter()
        recipe_main(
            _planner_config(cfg, run, data, perception, cache, steps, out),
            resume=done > 0, overwrite=done == 0 and out.is_dir(),
        )  # fmt: skip
        seconds = time.perf_counter() - t0
        frames = (steps - done) * cfg.batch_size * cfg.snippet_length
        _write_json(out / "train_time.json", {
            "seconds": seconds, "steps": steps - done, "frames": frames,
            "samples_per_s": frames / seconds, "threads": cfg.threads,
        })  # fmt: skip
    return out


def _evaluate_run(cfg: StudyConfig, run: StudyRun, out: Path, scenes, episodes: int) -> list:
    """Score a run's checkpoints (every one on the largest data size, else the last), once:
    each evaluation is stored in ``eval/<step>.json`` with the evaluation sets it used."""
    points = _checkpoints(out)
    if run.split != cfg.data_sizes[-1] or run.variant:
        points = points[-1:]
    rows = []
    for step, ckpt in points:
        path = out / "eval" / f"{step:06d}.json"
        stored = json.loads(path.read_text()) if path.is_file() else {}
        drive = cfg.drives(run) and (cfg.drive == "all" or step == points[-1][0])
        if stored.get("eval_key") != cfg.eval_key() or (drive and "DS" not in stored):
            stored = {"eval_key": cfg.eval_key(), **asdict(run), "step": step,
                      "episodes": episodes, **_evaluate(cfg, ckpt, scenes, drive)}  # fmt: skip
            path.parent.mkdir(exist_ok=True)
            _write_json(path, stored)
            log.info("study: %s", {k: v for k, v in stored.items() if k != "eval_key"})
        rows.append(stored)
    return rows


def collect_rows(cfg: StudyConfig) -> list[dict]:
    """Every stored evaluation under ``out/runs`` with this study's evaluation sets (also those of
    another process sharing ``out`` with other seeds), with the run's training speed."""
    rows = []
    for path in sorted((cfg.out / "runs").glob("*/eval/*.json")):
        row = json.loads(path.read_text())
        if row.pop("eval_key", None) != cfg.eval_key():
            continue
        timing = path.parent.parent / "train_time.json"
        if timing.is_file():
            row["samples_per_s"] = json.loads(timing.read_text())["samples_per_s"]
        rows.append(row)
    return rows


def run_study(cfg: StudyConfig) -> dict:
    """Run every stage; returns the results written to ``results.json``."""
    import torch

    from bevad.data.dataset import BevADDataset
    from bevad.data.splits import resolve_split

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
    episodes = {k: len(resolve_split(ds.episodes, k, seed=cfg.seed)) for k in cfg.data_sizes}
    scenes = _eval_scenes(cfg, data)
    refs = _references(cfg, data, scenes)
    t = lap("evaluation", t)
    for run in cfg.study_runs():
        out = _train(cfg, run, data, perception, cache, steps)
        t = lap("training", t)
        _evaluate_run(cfg, run, out, scenes, episodes[run.split])
        t = lap("evaluation", t)
    return write_results(cfg, refs, num_scenes=len(scenes), steps=steps, timings=timings,
                         total_s=time.perf_counter() - t_start)  # fmt: skip


def write_results(cfg: StudyConfig, refs: dict, **extra) -> dict:
    """``results.json`` and ``report.md`` from every stored evaluation under ``out``."""
    results = {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
        "references": refs,
        "rows": collect_rows(cfg),
        **extra,
    }
    _write_json(cfg.out / "results.json", results)
    results["report"] = write_report(cfg, results)
    return results


def _list(text: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in text.split(",") if v.strip())


def _sizes(text: str) -> tuple[str, ...]:
    return tuple(f"scaling_{v}" if v.isdigit() else v for v in _list(text))


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.smoke:
        cfg = StudyConfig.smoke(out)
    else:
        cfg = StudyConfig(
            out=out, budget_hours=args.budget_hours, data=args.data, episodes=args.episodes,
            perception=args.perception, perception_steps=args.perception_steps,
            stage1=args.stage1, draws=args.draws, planners=_list(args.planners),
            data_sizes=_sizes(args.data_sizes), variants=_list(args.variants),
            seeds=tuple(int(v) for v in _list(args.seeds)), checkpoints=args.checkpoints,
            batch_size=args.batch_size, snippet_length=args.snippet_length,
            eval_scenes=args.eval_scenes, eval_split=args.eval_split, max_scenes=args.max_scenes,
            routes=args.routes, route_suite=args.route_suite, max_ticks=args.max_ticks,
            drive=args.drive, seed=args.seed, threads=args.threads,
            controller=tuple(args.controller),
        )  # fmt: skip
        if args.steps:
            cfg.steps, cfg.budget_hours = args.steps, 0.0
    if args.report_only:
        stored = cfg.out / "references.json"
        if not stored.is_file():
            raise FileNotFoundError(f"--report-only: no study under {cfg.out} ({stored} missing)")
        stored = json.loads(stored.read_text())
        results = write_results(
            cfg, stored["references"], steps=cfg.steps, num_scenes=stored.get("num_scenes", "?")
        )
    else:
        results = run_study(cfg)
    print(f"report: {results['report']}")
    return 0


def add_parser(subparsers) -> None:
    d = StudyConfig()
    p = subparsers.add_parser(
        "study",
        help="PDMS and DS of planners against steps and data size",
        description=__doc__.split("\n\n", 1)[1].split("\n\nThe paper", 1)[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("preset", choices=("tiny",), help="policy size (tiny: the CPU preset)")
    p.add_argument("--out", default="runs/study", help="output directory (default runs/study)")
    p.add_argument("--budget-hours", type=float, default=d.budget_hours, help="wall-clock budget")
    p.add_argument("--steps", type=int, default=0, help="steps per run (overrides the budget)")
    p.add_argument("--data", default="", help="converted dataset to reuse (default: collect)")
    p.add_argument("--episodes", type=int, default=d.episodes, help="episodes to collect")
    p.add_argument(
        "--perception", default="", help="stage-1 run or checkpoint to reuse (default: train one)"
    )
    p.add_argument(
        "--stage1", choices=tuple(STAGE1_RECIPES), default=d.stage1,
        help="stage-1 recipe: detection (the paper's) or map (bevad_m with the map head)",
    )  # fmt: skip
    p.add_argument("--perception-steps", type=int, default=d.perception_steps, help="stage-1 steps")
    p.add_argument("--draws", type=int, default=d.draws, help="augmentation draws of the BEV cache")
    p.add_argument("--planners", default="point,diffusion", help="planner kinds, comma separated")
    p.add_argument(
        "--data-sizes", default="1,2,3,4",
        help="training splits, smallest first: scaling split numbers 0..4 or train_<n>",
    )  # fmt: skip
    p.add_argument(
        "--variants", default="",
        help=f"planner:variant runs on the largest size, comma separated ({', '.join(VARIANTS)})",
    )  # fmt: skip
    p.add_argument("--seeds", default="", help="seeds of the planner runs (default: --seed)")
    p.add_argument(
        "--checkpoints", type=int, default=d.checkpoints, help="points on the steps axis"
    )
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="snippets per step")
    p.add_argument(
        "--snippet-length", type=int, default=d.snippet_length, help="frames per snippet"
    )
    p.add_argument(
        "--eval-scenes", default="val", help="logs scored open loop: val (held-out) or a directory"
    )
    p.add_argument(
        "--eval-split", default="", help="score the curated tokens of this worldtest version"
    )
    p.add_argument("--max-scenes", type=int, default=0, help="scoring scenes at most (0: all)")
    p.add_argument("--routes", type=int, default=d.routes, help="closed-loop routes")
    p.add_argument(
        "--route-suite", default="", help="drive the first --routes of this worldbench version"
    )
    p.add_argument("--max-ticks", type=int, default=d.max_ticks, help="ticks per route at most")
    p.add_argument(
        "--drive", choices=DRIVE_CHOICES, default=d.drive,
        help="which checkpoints drive: all, last (each run's last), largest (the last of the "
        "largest size and the variants), none",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=d.seed, help="seed of data, stage 1 and evaluation")
    p.add_argument("--threads", type=int, default=d.threads, help="torch threads")
    p.add_argument(
        "--controller", nargs="*", default=[], metavar="KEY=VALUE",
        help="PID controller overrides for the planners' drives, e.g. brake_speed=0.2",
    )  # fmt: skip
    p.add_argument(
        "--report-only", action="store_true",
        help="rebuild report.md from the evaluations stored under --out",
    )  # fmt: skip
    p.add_argument("--smoke", action="store_true", help="every stage at the smallest size")
    p.set_defaults(func=run)
