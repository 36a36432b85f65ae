"""Imitation learning for BevAD on streams of consecutive frames (paper section 3, supplement).

Launch::

    bevad train recipes/configs/bevad_m.yaml tiny=true steps=200 data.dataset=runs/demo/data
    torchrun --nproc_per_node 2 -m recipes.train_il recipes/configs/bevad_m.yaml tiny=true

One optimizer step consumes a ``[B, n]`` batch of snippets: the perception stack runs along each
snippet with the streaming BEV memory (the previous BEV is reused, detached, never recomputed),
every frame is planned and supervised, and the loss is the sum of the named terms (planning x100,
detection x1). ``stage`` picks the paper's two stages: ``perception`` (detection supervision
only, to warm up the BEV) then ``planning``/``joint`` with ``freeze_bev`` on or off. With
``freeze_bev`` and ``data.bev_cache`` (``bevad cache-bev``), the tokenizer and planner train from
the cached features of the frozen perception, and perception and detection do not run.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import sys
import time
from collections import OrderedDict
from pathlib import Path

import torch
from tensordict.nn import InteractionType, set_interaction_type
from tqdm.auto import tqdm

from bevad.config import ConfigError, config_to_dict, save_config
from bevad.data.registry import make_replay_buffer
from bevad.policy import BevADPolicy, make_policy
from bevad.train import (
    MetricLogger,
    build_optimizer,
    init_distributed,
    load_checkpoint,
    optimizer_mode,
    save_checkpoint,
)
from bevad.train.checkpoint import (
    CheckpointError,
    config_differences,
    rng_state,
    set_rng_state,
)
from recipes.config import TrainConfig, config_warnings, load_train_config
from recipes.run_dir import check_run_dir, clear_run, trim_logs_after
from recipes.validation import L2_METRICS, open_loop_metrics
from tensordict_specs import keys as K
from tensordict_specs.specs import Horizons

log = logging.getLogger(__name__)

__all__ = ["ILRecipe", "recipe_main"]

_PERCEPTION_STAGES = ("perception", "detection", "map")
#: the loss terms of the perception stages (stage=perception trains these alone)
_PERCEPTION_TERMS = ("loss_det", "loss_map")


class ILRecipe:
    """The imitation-learning recipe: ``setup()``, ``train()``, ``save_checkpoint()``, ``cleanup()``.

    Args:
        cfg: the resolved training config.

    Keyword Args:
        resume: continue from ``<output_dir>/checkpoints/last`` (model, optimizer, sampler,
            augmentation and RNG state, step), exactly.
        overwrite: replace the run already in ``output_dir`` (without it, or ``resume``, a
            non-empty ``output_dir`` is refused before anything is built).
    """

    def __init__(self, cfg: TrainConfig, *, resume: bool = False, overwrite: bool = False):
        check_run_dir(cfg.output_dir, resume=resume, overwrite=overwrite)
        self.cfg = cfg
        self.resume = resume
        self.overwrite = overwrite
        self.run_dir = Path(cfg.output_dir)
        self.step = 0
        self.dist = init_distributed(cfg.device)
        self.device = self.dist.device
        if cfg.precision == "bf16" and self.device.type == "cpu":
            log.warning("bf16 autocast on CPU is slow; precision=fp32 is usually faster here")
        self.autocast_dtype = self._autocast_dtype()

    # --- setup -----------------------------------------------------------------------------------
    def setup(self) -> None:
        """Build, in dependency order: data, policy, loss, optimizer, logger; then resume."""
        for warning in config_warnings(self.cfg):
            log.warning(warning)
        if self.overwrite and self.dist.is_main:
            clear_run(self.run_dir)
        self.dist.barrier()
        if self.cfg.num_threads > 0:
            torch.set_num_threads(self.cfg.num_threads)
        torch.manual_seed(self.cfg.seed + self.dist.rank)
        self._setup_data()
        self._setup_policy()
        self._setup_loss()
        self._setup_optimizer()
        self._setup_logger()
        if self.resume:
            self._resume()
        elif self.dist.is_main:
            save_config(self.cfg, self.run_dir)

    def _setup_data(self) -> None:
        d = self.cfg.data
        common = dict(
            batch_size=d.batch_size,
            snippet_length=d.snippet_length,
            val_fraction=d.val_fraction,
            rank=self.dist.rank,
            world_size=self.dist.world_size,
        )
        self.buffer = make_replay_buffer(
            d.dataset,
            seed=self.cfg.seed,
            split=d.split,
            shards=d.shards or None,
            augment=d.augmentation if d.augment else False,
            prefetch=d.prefetch or None,
            bev_cache=d.bev_cache or None,
            drive_off_weight=d.drive_off_weight,
            **common,
        )
        self.val_buffer = None
        self.pdms = None
        if d.val_split and self.cfg.val_every > 0:
            try:
                self.val_buffer = make_replay_buffer(
                    d.dataset,
                    seed=self.cfg.seed + 1,
                    split=d.val_split,
                    bev_cache=d.bev_cache or None,
                    **common,
                )
                # Every validation replays these snippets: the curve measures the model, not the draw.
                self._val_start = self.val_buffer.sampler.state_dict()
            except ValueError as err:  # e.g. too few episodes for a val split
                log.warning("validation disabled: %s", err)
        self._add_map_targets()
        self._add_route_inputs()
        if self.val_buffer is not None and self.cfg.val_pdms_scenes > 0 and self.dist.is_main:
            self._setup_pdms()
        self._check_data_matches_policy()

    def _add_map_targets(self) -> None:
        """The map head's targets on the sample path, after the augmentation (not from a BEV
        cache: the frozen map head is left out of that training chain; nor without perception,
        which makes the BEV the head reads)."""
        p = self.cfg.policy
        if not p.map.enabled or self.cfg.data.bev_cache or p.perception is None:
            return
        from bevad.data.map_targets import MapTargets

        grid = p.perception.bev.grid
        for buffer in (self.buffer, self.val_buffer):
            if buffer is not None:
                buffer.append_transform(MapTargets(buffer.dataset.episodes, grid, p.map.scale))

    def _add_route_inputs(self) -> None:
        """``obs.route`` on the sample path for a planner conditioned on a route target point,
        after the augmentation (from a BEV cache too), as the closed-loop env gives it."""
        if self.cfg.policy.planner.target_point <= 0:
            return
        from bevad.data.route_inputs import RouteAhead, episode_routes

        routes: dict[int, dict] = {}  # one read of the logs per dataset
        for buffer in (self.buffer, self.val_buffer):
            if buffer is not None:
                dataset = buffer.dataset
                if id(dataset) not in routes:
                    routes[id(dataset)] = episode_routes(dataset.episodes)
                buffer.append_transform(RouteAhead(routes[id(dataset)]))

    def _setup_pdms(self) -> None:
        from recipes.pdms_validation import PDMSValidator

        dataset = self.val_buffer.dataset
        ids = self.val_buffer.sampler.episodes
        logs = [Path(e.source) for e in dataset.episodes if ids is None or e.episode in ids]
        self.pdms = PDMSValidator(logs, self.cfg.val_pdms_scenes)
        if not len(self.pdms):
            log.warning("PDMS validation disabled: no scenes in the validation logs %s", logs)
            self.pdms = None
        else:
            log.info("PDMS validation on %d held-out scenes", len(self.pdms))

    def _check_data_matches_policy(self) -> None:
        """The dataset's contract against the policy's: plan horizons, cameras and image size."""
        contract = self.buffer.dataset.contract_config()
        differ = Horizons.of(self.cfg.policy.planner).mismatches(Horizons.of(contract))
        if differ:
            raise ConfigError(
                "the policy's plan horizons differ from the dataset's (policy vs dataset): "
                + "; ".join(differ)
                + "; set policy.planner.<name> to the dataset's value (or convert again)"
            )
        perception = self.cfg.policy.perception
        if perception is None:
            return
        want = (perception.num_cameras, perception.image_height, perception.image_width)
        have = (contract.num_cameras, contract.image_height, contract.image_width)
        if want != have:
            raise ConfigError(
                f"the dataset has {have[0]} cameras at {have[1]}x{have[2]} but the policy expects "
                f"{want[0]} at {want[1]}x{want[2]}; set policy.perception.num_cameras="
                f"{have[0]} policy.perception.image_height={have[1]} "
                f"policy.perception.image_width={have[2]} (or convert at the policy's size)"
            )

    def _setup_policy(self) -> None:
        policy = make_policy(self.cfg.policy)
        if self.cfg.init_from:
            self._init_from(policy)
        if self.cfg.freeze_bev:
            for name in _PERCEPTION_STAGES:
                if name in policy.module:
                    policy.module[name].requires_grad_(False)
        self.policy: BevADPolicy = policy.to(self.device)
        self._train_mode()
        # The chain a training step runs: the whole policy, or from cached BEV features only the
        # stages after perception (detection and the map head are frozen with it: left out too).
        self.train_chain = self.policy
        if self.buffer.bev_cache is not None:
            self._check_bev_cache()
            stages = [n for n in self.policy.module.keys() if n not in _PERCEPTION_STAGES]
            self.train_chain = BevADPolicy(
                OrderedDict((n, self.policy.module[n]) for n in stages), config=self.policy.config
            )
        self.model = self.train_chain
        if self.dist.is_distributed:
            from torch.nn.parallel import DistributedDataParallel

            # The perception stack runs once per frame of a snippet, so its parameters are used
            # several times per backward; the graph is the same every step, which static_graph
            # tells DDP (it also copes with stage-unused parameters).
            self.model = DistributedDataParallel(self.train_chain, static_graph=True)
        n_train = sum(p.numel() for p in self.policy.parameters() if p.requires_grad)
        n_all = sum(p.numel() for p in self.policy.parameters())
        log.info(
            "policy %s: %.2fM parameters (%.2fM trainable)",
            self.cfg.policy.name,
            n_all / 1e6,
            n_train / 1e6,
        )

    def _train_mode(self) -> None:
        """Training mode, except frozen stages: a frozen perception is a fixed function (no
        dropout), which is also how ``bevad cache-bev`` computes its features."""
        self.policy.train()
        if self.cfg.freeze_bev:
            for name in _PERCEPTION_STAGES:
                if name in self.policy.module:
                    self.policy.module[name].eval()

    def _check_bev_cache(self) -> None:
        from bevad.data.bev_cache import perception_fingerprint

        perception = self.policy.module["perception"]
        fingerprint = perception_fingerprint(perception, self.policy.config.to_dict()["perception"])
        self.buffer.bev_cache.check(fingerprint=fingerprint)
        log.info("training from the BEV cache %s", self.buffer.bev_cache.path)

    def _init_from(self, policy: BevADPolicy) -> None:
        """Start from another run's weights where names and shapes agree (stage 2 after stage 1).

        Stage 1 trains perception and detection only, so a stage-2 config may change the
        tokenizer or planner sizes; those tensors keep their fresh init and are listed.
        """
        ck = load_checkpoint(self.cfg.init_from)
        own = policy.state_dict()
        parts = set(self.cfg.init_parts)
        fits = {
            k: v
            for k, v in ck["model_state"].items()
            if k in own and own[k].shape == v.shape and (not parts or k.split(".")[1] in parts)
        }
        if not fits:
            raise CheckpointError(
                f"init_from={self.cfg.init_from}: none of its weights fit this policy"
                + (f" (init_parts={sorted(parts)})" if parts else "")
            )
        policy.load_state_dict(fits, strict=False)
        skipped = sorted(set(own) - set(fits))
        log.info(
            "initialised %d of %d tensors from %s; kept fresh: %s",
            len(fits),
            len(own),
            ck["dir"],
            ", ".join(sorted({k.split(".")[1] for k in skipped})) or "none",
        )

    def _setup_loss(self) -> None:
        self.loss_module = self.train_chain.loss_module().to(self.device)

    def _setup_optimizer(self) -> None:
        self.trainable = [p for p in self.policy.parameters() if p.requires_grad]
        o = self.cfg.optim
        self.optimizer = build_optimizer(
            self.policy,
            lr=o.lr,
            weight_decay=o.weight_decay,
            lr_scales={"*lora_*": o.lora_lr_scale},
            warmup_steps=o.warmup_steps,
        )

    def _setup_logger(self) -> None:
        self.metrics = MetricLogger(
            self.run_dir / "logs",
            backend=self.cfg.logger,
            experiment="metrics",
            enabled=self.dist.is_main,
        )
        self.metrics.log_hparams(config_to_dict(self.cfg))

    def _resume(self) -> None:
        try:
            ck = load_checkpoint(self.run_dir)
        except CheckpointError as err:
            raise CheckpointError(f"cannot resume: {err}") from None
        saved_policy = ck["config"].get("policy", {})
        diffs = config_differences(saved_policy, self.cfg.policy.to_dict(), "policy.")
        if diffs:
            raise CheckpointError(
                f"checkpoint {ck['dir']} was made with an incompatible policy config:\n  "
                + "\n  ".join(diffs)
            )
        extra = ck.get("extra", {})
        self.policy.load_state_dict(extra.get("train_weights", ck["model_state"]))
        self.optimizer.load_state_dict(ck["optimizer"])
        # checkpoints before per-rank streams hold rank 0's only
        ranks = extra.get("ranks") or [
            {"sampler": extra["sampler"], "transform": extra.get("transform"), "rng": ck["rng"]}
        ]
        if len(ranks) != self.dist.world_size:
            raise CheckpointError(
                f"checkpoint {ck['dir']} was written by {len(ranks)} rank(s), this run has "
                f"{self.dist.world_size}: resume with the same number of processes"
            )
        mine = ranks[self.dist.rank]
        self.buffer.sampler.load_state_dict(mine["sampler"])
        if mine.get("transform") is not None and self.buffer.transform is not None:
            self.buffer.transform.load_state_dict(mine["transform"])
        set_rng_state(mine["rng"])
        self.step = ck["step"]
        self.metrics.history = list(extra.get("metrics_history", []))
        self.metrics.load_window_state(extra.get("metrics_window"))
        if self.dist.is_main:
            trim_logs_after(self.run_dir / "logs", self.step)
        log.info("resumed from %s at step %d", ck["dir"], self.step)

    # --- training --------------------------------------------------------------------------------
    def _autocast_dtype(self) -> torch.dtype | None:
        p = self.cfg.precision
        if p == "bf16" or (
            p == "auto" and self.device.type == "cuda" and torch.cuda.is_bf16_supported()
        ):
            return torch.bfloat16
        return None

    def _autocast(self):
        if self.autocast_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self.autocast_dtype)

    def _stage_loss(self, losses) -> torch.Tensor:
        stage = self.cfg.stage
        terms = [k for k in losses.keys() if str(k).startswith("loss_")]
        if stage == "perception":
            terms = [k for k in terms if str(k).startswith(_PERCEPTION_TERMS)]
        elif stage == "planning":
            terms = [k for k in terms if not str(k).startswith(_PERCEPTION_TERMS)]
        if not terms:
            raise ConfigError(f"stage={stage} has no loss terms with this policy config")
        return sum(losses[k] for k in terms)

    def train_step(self, batch) -> dict[str, float]:
        """One optimizer step on a ``[B, n]`` batch; returns the scalars to log."""
        batch = batch.to(self.device)
        with self._autocast():
            out = self.model(batch)
            losses = self.loss_module(out)
            loss = self._stage_loss(losses)
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"step {self.step}: the loss is {loss.item()} "
                f"({ {k: float(v) for k, v in losses.items()} }); lower optim.lr or check the data"
            )
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        clip = self.cfg.optim.grad_clip
        grad_norm = torch.nn.utils.clip_grad_norm_(self.trainable, clip if clip > 0 else math.inf)
        self.optimizer.step()
        # The global batch's losses: each rank's mean, averaged like DDP averages the gradients.
        names = sorted(str(k) for k in losses.keys())
        local = torch.stack([losses[k].detach().float() for k in names] + [loss.detach().float()])
        values = self.dist.all_reduce_mean(local).tolist()
        scalars = {f"train/{k}": v for k, v in zip(names, values[:-1], strict=True)}
        scalars["train/loss"] = values[-1]
        scalars["train/grad_norm"] = float(grad_norm)
        scalars["train/lr"] = self.optimizer.param_groups[-1]["lr"]
        return scalars

    def train(self) -> dict[str, float]:
        """Run until ``steps``; returns the last logged scalars."""
        cfg = self.cfg
        frames_per_step = cfg.data.batch_size * cfg.data.snippet_length * self.dist.world_size
        bar = tqdm(
            total=cfg.steps,
            initial=self.step,
            desc="train",
            disable=not (cfg.progress and self.dist.is_main),
            dynamic_ncols=True,
        )
        last: dict[str, float] = {}
        while self.step < cfg.steps:
            t0 = time.perf_counter()
            batch = self.buffer.sample()
            t1 = time.perf_counter()
            if cfg.log_samples:
                self._log_samples(batch)
            scalars = self.train_step(batch)
            t2 = time.perf_counter()
            self.step += 1
            scalars["time/data_s"] = t1 - t0
            scalars["time/compute_s"] = t2 - t1
            scalars["train/samples_per_s"] = frames_per_step / max(t2 - t0, 1e-9)
            self.metrics.update(**scalars)
            bar.update(1)
            bar.set_postfix(
                loss=f"{scalars['train/loss']:.3f}", fps=f"{scalars['train/samples_per_s']:.1f}"
            )
            if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                last = self.metrics.flush(self.step)
            if (
                cfg.val_every
                and self.val_buffer is not None
                and (self.step % cfg.val_every == 0 or self.step == cfg.steps)
            ):
                val = self.validate()
                self.metrics.update(**val)
                last.update(self.metrics.flush(self.step))
            if self.step % cfg.save_every == 0 or self.step == cfg.steps:
                self.save_checkpoint()
        bar.close()
        return last

    def _log_samples(self, batch) -> None:
        path = self.run_dir / "logs" / f"samples_rank{self.dist.rank}.txt"
        path.parent.mkdir(parents=True, exist_ok=True)
        starts = zip(batch[K.EPISODE][:, 0].tolist(), batch[K.FRAME][:, 0].tolist(), strict=True)
        with path.open("a") as f:
            f.writelines(f"{self.step} {e} {fr}\n" for e, fr in starts)

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Open-loop L2 (path @10 m / @20 m, trajectory @1 s / @2 s) on held-out snippets, and
        PDMS on held-out scenes (rank 0)."""
        self.policy.eval()
        self.val_buffer.sampler.load_state_dict(self._val_start)
        sums = torch.zeros(len(L2_METRICS))
        counts = torch.zeros(len(L2_METRICS))
        with (
            optimizer_mode(self.optimizer, "eval"),
            set_interaction_type(InteractionType.DETERMINISTIC),
        ):
            for _ in range(self.cfg.val_batches):
                batch = self.val_buffer.sample().to(self.device)
                with self._autocast():
                    out = self.train_chain(batch)
                metrics = open_loop_metrics(out)
                for i, name in enumerate(L2_METRICS):
                    if name in metrics:  # absent where no target point is valid
                        sums[i] += metrics[name]
                        counts[i] += 1
            # Rank 0 only, outside the all-reduce: every rank must reduce the same tensors.
            pdms = self.pdms(self.policy) if self.pdms is not None else {}
        self._train_mode()
        sums = self.dist.all_reduce_mean(sums)
        counts = self.dist.all_reduce_mean(counts)
        out = {
            f"eval/{n}": float(sums[i] / counts[i])
            for i, n in enumerate(L2_METRICS)
            if counts[i] > 0
        }
        out.update({f"eval/{k}": v for k, v in pdms.items()})
        return out

    def save_checkpoint(self) -> Path | None:
        """Write ``checkpoints/<step>`` (rank 0 only) with everything ``--resume`` needs."""
        transform = self.buffer.transform
        # Each rank draws its own snippets, augmentations and dropout: rank 0 writes the
        # checkpoint with every rank's streams, so that each resumes its own.
        ranks = self.dist.gather_object(
            {
                "sampler": self.buffer.sampler.state_dict(),
                "transform": transform.state_dict() if transform is not None else None,
                "rng": rng_state(),
            }
        )
        if not self.dist.is_main:
            self.dist.barrier()  # the checkpoint is complete when the barrier opens
            return None
        extra = {
            "ranks": ranks,
            "metrics_history": self.metrics.history,
            # A checkpoint inside a logging window: resume continues the window's means exactly.
            "metrics_window": self.metrics.window_state(),
            # Schedule-free AdamW trains on one weight sequence (y) and evaluates on another (x).
            # The checkpoint's model file holds x, for inference; resume needs y, bit for bit.
            "train_weights": {
                k: v.detach().cpu().clone() for k, v in self.policy.state_dict().items()
            },
        }
        optimizer_state = self.optimizer.state_dict()  # in train mode, as resume needs it
        with optimizer_mode(self.optimizer, "eval"):
            path = save_checkpoint(
                self.run_dir,
                self.step,
                self.policy,
                config_to_dict(self.cfg),
                optimizer=optimizer_state,
                extra_state=extra,
                model_config=self.policy.config.to_dict(),
            )
        log.info("saved %s", path)
        self.dist.barrier()
        return path

    def cleanup(self) -> None:
        # The DDP reducer holds the gloo process group. Released here, while the group is still
        # registered, the group's last reference is its Python handle, whose destructor drops
        # the GIL; released after `destroy_process_group` (at the end of `recipe_main`), the
        # reducer destroys the group with the GIL held while a gloo thread waits for the GIL to
        # free the last barrier's tensors: a deadlock seen in the two-node test.
        self.model = None
        gc.collect()
        self.dist.close()


def recipe_main(
    cfg: TrainConfig, *, resume: bool = False, overwrite: bool = False
) -> dict[str, float]:
    """Set up, train and clean up; returns the last logged scalars."""
    recipe = ILRecipe(cfg, resume=resume, overwrite=overwrite)
    try:
        recipe.setup()
        return recipe.train()
    finally:
        recipe.cleanup()


def main(argv: list[str] | None = None) -> int:
    """``python -m recipes.train_il CONFIG [key=value ...] [--resume | --overwrite]`` (what
    torchrun launches)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    resume, overwrite = "--resume" in argv, "--overwrite" in argv
    argv = [a for a in argv if a not in ("--resume", "--overwrite")]
    path = argv[0] if argv and "=" not in argv[0] else None
    overrides = [a for a in argv if a is not path]
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    recipe_main(load_train_config(path, overrides), resume=resume, overwrite=overwrite)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
