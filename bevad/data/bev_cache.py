"""Frozen-BEV feature cache: the frozen perception's BEV per frame, for planner-only training.

The paper trains its ablations (tokenizer, representation, S, data scaling) on a frozen,
pre-trained BEV (stage 2). Running the image backbone and the BEV encoder for every training
step is then wasted work: their output for a frame never changes. ``bevad cache-bev`` runs the
frozen perception once over a converted dataset and stores ``bev.features`` beside the frames;
the recipe (``data.bev_cache=NAME``) then trains the tokenizer and planner from the stored
features, without images::

    bevad cache-bev --checkpoint runs/bev_pretrain --dataset runs/world/data --draws 4
    bevad train recipes/configs/point_path_speed.yaml init_from=runs/bev_pretrain \\
        data.dataset=runs/world/data data.bev_cache=default

How the features are computed:

* **along each stream, with its memory**: every episode is one stream, run frame by frame in
  order with the streaming BEV memory (``is_init`` only at its first frame), so a frame's cached
  feature is what the memory-carrying encoder produces at that frame in closed loop. (End-to-end
  training restarts the memory at every sampled snippet; from the cache, a snippet's first frame
  carries the memory of the frames before it. ``docs/data.md`` lists this deviation.)
* **for K augmentation draws**: draw 0 is the un-augmented frame; draws 1..K-1 each pick one BEV
  camera augmentation per episode (yaw, lateral shift; constant along the stream, as the memory
  needs) and per-frame speed noise, with :class:`~bevad.data.augmentation.BEVAugmentation`. The
  augmented inputs the encoder saw (``aug.bev_from_ego``, the noisy ``obs.ego.speed`` and
  ``obs.ego.velocity``) are stored with the features, and the sample path applies the same draw
  to the targets, so the planner sees exactly the batch an uncached run with that draw sees.
  With augmentation on, the sampler picks one of draws 1..K-1 per snippet; off, it uses draw 0.
* in **eval mode** (no dropout): a frozen perception is a fixed function.

Layout::

    DATASET/bev_cache/NAME/
      info.json   perception fingerprint (sha256 of its weights + config), the checkpoint it came
                  from, draws, dtype, augmentation ranges, seed, and a digest of the dataset
      draws/      TensorDict memmap, batch [K, N_frames]: bev.features, aug.bev_from_ego,
                  obs.ego.speed, obs.ego.velocity

A cache is refused (:class:`BEVCacheError`, naming the cache and what differs) when the training
run's perception is not the one it was built with, when the dataset has changed since, or when the
run asks for augmentation ranges the cache did not draw.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.transforms import Transform
from tqdm.auto import tqdm

from bevad.data.augmentation import AugmentationConfig, BEVAugmentation, apply_bev_transform
from bevad.data.dataset import FRAMES, BevADDataset, DatasetError
from tensordict_specs import keys as K

log = logging.getLogger(__name__)

__all__ = [
    "BEVCache",
    "BEVCacheError",
    "CachedBEVDraws",
    "build_bev_cache",
    "perception_fingerprint",
    "resolve_cache_path",
]

CACHE_DIR = "bev_cache"
INFO = "info.json"
DRAWS = "draws"
FORMAT_VERSION = 1
#: what a draw stores besides the features: the augmented inputs the encoder saw
_DRAW_INPUTS = (K.AUG_BEV_FROM_EGO, K.OBS_EGO_SPEED, K.OBS_EGO_VELOCITY)
#: perception config fields that do not change the features (checks, what is kept in memory)
_NON_FEATURE_FIELDS = ("validate_inputs", "keep_image_features")
_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


class BEVCacheError(DatasetError):
    """A BEV cache is missing, stale or was built with another perception (names the cache)."""


def _feature_config(perception_config: dict) -> dict:
    return {k: v for k, v in perception_config.items() if k not in _NON_FEATURE_FIELDS}


def perception_fingerprint(perception: torch.nn.Module, perception_config: dict) -> str:
    """sha256 of the perception stack's weights (names, shapes, dtypes, bytes) and its config.

    Args:
        perception: the ``perception`` stage (:class:`~bevad.modules.memory.StreamingBEV`).
        perception_config: its config as a plain dict (``PolicyConfig.to_dict()["perception"]``).

    Returns:
        A hex digest; equal digests mean the stage computes the same features.
    """
    h = hashlib.sha256()
    h.update(json.dumps(_feature_config(perception_config), sort_keys=True).encode())
    for name, t in sorted(perception.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{list(t.shape)};".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def dataset_digest(dataset: BevADDataset) -> str:
    """sha256 of the dataset's rows as the manifest lists them (episodes, sources, lengths)."""
    rows = [(e.episode, e.start, e.length, e.sha256) for e in dataset.episodes]
    return hashlib.sha256(json.dumps([len(dataset), rows]).encode()).hexdigest()


def resolve_cache_path(dataset_dir: str | Path, cache: str | Path) -> Path:
    """A cache directory: ``cache`` itself if it holds ``info.json``, else ``DATASET/bev_cache/cache``."""
    path = Path(cache).expanduser()
    if (path / INFO).is_file():
        return path
    return Path(dataset_dir) / CACHE_DIR / str(cache)


class BEVCache:
    """An opened BEV cache: ``info`` and the memmapped draws ``[K, N]``.

    Args:
        path: the cache directory (see :func:`resolve_cache_path`).

    Raises:
        BEVCacheError: the directory is not a complete cache (it names the command to build one).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        info = self.path / INFO
        if not info.is_file():
            raise BEVCacheError(
                f"no BEV cache at {self.path} (no {INFO}; an interrupted build leaves none); build "
                f"it with `bevad cache-bev --checkpoint RUN --dataset DATASET --name {self.path.name}`"
            )
        self.info: dict[str, Any] = json.loads(info.read_text())
        if self.info.get("format_version") != FORMAT_VERSION:
            raise BEVCacheError(
                f"BEV cache {self.path}: format_version {self.info.get('format_version')!r}, this "
                f"bevad reads {FORMAT_VERSION}; rebuild it with `bevad cache-bev`"
            )
        self.draws: TensorDictBase = TensorDict.load_memmap(self.path / DRAWS)

    @property
    def num_draws(self) -> int:
        return int(self.info["draws"])

    def check(
        self,
        *,
        dataset: BevADDataset | None = None,
        fingerprint: str | None = None,
        augmentation: AugmentationConfig | None = None,
    ) -> None:
        """Refuse a cache that does not fit the run.

        Keyword Args:
            dataset: the dataset the run samples (must be the one the cache was built on).
            fingerprint: :func:`perception_fingerprint` of the run's perception.
            augmentation: the ranges the run augments with (None: no augmentation).

        Raises:
            BEVCacheError: naming the cache, what differs, and the command that fixes it.
        """
        rebuild = (
            f"rebuild it with `bevad cache-bev --checkpoint RUN --dataset DATASET "
            f"--name {self.path.name}`"
        )
        if dataset is not None and self.info["dataset_digest"] != dataset_digest(dataset):
            raise BEVCacheError(
                f"BEV cache {self.path} is stale: it was built on {self.info['num_frames']} frames "
                f"of {self.info['num_episodes']} episodes, the dataset {dataset.root} now holds "
                f"{len(dataset)} frames of {len(dataset.episodes)} episodes (or other logs); {rebuild}"
            )
        if fingerprint is not None and fingerprint != self.info["perception_sha256"]:
            raise BEVCacheError(
                f"BEV cache {self.path} was built with another perception: its features come from "
                f"{self.info['checkpoint'] or 'an unsaved policy'} (perception sha256 "
                f"{self.info['perception_sha256'][:12]}...), this run's perception has sha256 "
                f"{fingerprint[:12]}... (other weights or perception config). Set init_from to "
                f"that checkpoint, or {rebuild}"
            )
        if augmentation is not None:
            if self.num_draws < 2:
                raise BEVCacheError(
                    f"BEV cache {self.path} holds only the un-augmented draw; build it with "
                    "--draws 2 or more, or set data.augment=false"
                )
            built = self.info["augmentation"]
            if built != asdict(augmentation):
                raise BEVCacheError(
                    f"BEV cache {self.path} drew its augmentation with {built}, the run asks for "
                    f"{asdict(augmentation)}; use the cache's ranges (data.augmentation.*) or {rebuild}"
                )


def _episode_draws(
    rows: TensorDictBase, draws: int, cfg: AugmentationConfig, seed: int
) -> TensorDictBase:
    """``[K, T]`` augmented inputs of one episode: draw 0 unchanged, draws 1.. augmented."""
    inputs = rows.select(K.OBS_CAM2EGO, K.OBS_EGO2WORLD, K.OBS_EGO_SPEED, K.OBS_EGO_VELOCITY)
    length = rows.batch_size[0]
    plain = inputs.clone()
    plain.set(K.AUG_BEV_FROM_EGO, torch.eye(4).expand(length, 4, 4).clone())
    if draws == 1:
        return plain.unsqueeze(0)
    augmented = BEVAugmentation(cfg, seed=seed)(inputs.expand(draws - 1, length).clone())
    return torch.cat([plain.unsqueeze(0), augmented.select(*plain.keys(True, True))], 0)


def _empty_draws(path: Path, draws: int, frames: int, channels: int, grid: tuple[int, int], dtype):
    """Memory-mapped ``[K, N]`` draws on disk (sparse files, filled episode by episode)."""
    template = TensorDict(
        {
            K.BEV_FEATURES: torch.zeros(1, 1, channels, *grid, dtype=dtype),
            K.AUG_BEV_FROM_EGO: torch.zeros(1, 1, 4, 4),
            K.OBS_EGO_SPEED: torch.zeros(1, 1, 1),
            K.OBS_EGO_VELOCITY: torch.zeros(1, 1, 2),
        },
        batch_size=[1, 1],
    )
    return template.expand(draws, frames).memmap_like(path)


class _Lane:
    """Episodes run one after another in one row of the batch: the dataset rows in order, which
    of them start an episode (``is_init``), and the ``[K, len(rows)]`` augmented inputs of its
    episodes (:func:`_episode_draws` of each)."""

    def __init__(self, episodes, frames, draws: int, augmentation, seed: int) -> None:
        self.episodes = list(episodes)
        self.rows = torch.cat([torch.arange(e.start, e.start + e.length) for e in self.episodes])
        self.first = torch.zeros(len(self.rows), dtype=torch.bool)
        self.first[torch.tensor([0] + [e.length for e in self.episodes[:-1]]).cumsum(0)] = True
        self.inputs = torch.cat(
            [_episode_draws(frames[e.start : e.start + e.length], draws, augmentation,
                            seed * 1_000_003 + e.episode) for e in self.episodes],
            dim=1,
        )  # fmt: skip


def _lanes(episodes, streams: int, frames, draws: int, augmentation, seed: int) -> list[_Lane]:
    """Episodes spread over at most ``streams`` lanes of about equal length (longest first, each
    to the shortest lane so far), so that the batch pads little at the end. A lane gets three
    episodes or more: with one each, lanes are as unequal as the episodes, and padding the
    short ones cost more than the wider batch gained (docs/benchmarks.md)."""
    groups: list[list] = [[] for _ in range(max(1, min(streams, len(episodes) // 3)))]
    totals = [0] * len(groups)
    for ep in sorted(episodes, key=lambda e: -e.length):
        i = totals.index(min(totals))
        groups[i].append(ep)
        totals[i] += ep.length
    return [
        _Lane(sorted(g, key=lambda e: e.start), frames, draws, augmentation, seed)
        for g in groups
        if g
    ]


@torch.no_grad()
def build_bev_cache(
    policy,
    dataset_dir: str | Path,
    *,
    draws: int = 4,
    augmentation: AugmentationConfig | None = None,
    seed: int = 0,
    name: str = "default",
    dtype: str = "float32",
    chunk: int = 16,
    streams: int = 0,
    checkpoint: str = "",
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Run ``policy``'s frozen perception over every episode of a dataset and store the features.

    Args:
        policy: a :class:`~bevad.policy.BevADPolicy` with a ``perception`` stage.
        dataset_dir: made by ``bevad convert`` (decoded images).

    Keyword Args:
        draws: K; draw 0 is un-augmented, draws 1..K-1 augmented.
        augmentation: ranges of the augmented draws (paper defaults).
        seed: seeds the draws (episode ``e`` uses ``seed * 1_000_003 + e``).
        name: cache name under ``DATASET/bev_cache/``.
        dtype: stored feature dtype (``float32`` is exact; ``float16`` halves the disk).
        chunk: frames of each stream per perception call (the memory carries over between
            calls).
        streams: lanes run side by side as one batch (0: ``16 // draws``); each lane runs its
            share of the episodes one after another, ``is_init`` at each one's first frame. A
            frame's features do not depend on it, only the speed does (docs/benchmarks.md).
        checkpoint: where the weights came from, recorded in ``info.json``.
        overwrite: replace an existing cache of that name.
        progress: show a progress bar over frames.

    Returns:
        The cache directory.

    Raises:
        BEVCacheError: bad arguments, no perception stage, or the cache exists (and not
            ``overwrite``).
    """
    if draws < 1:
        raise BEVCacheError(f"--draws must be >= 1 (draw 0 is the un-augmented one), got {draws}")
    if dtype not in _DTYPES:
        raise BEVCacheError(f"--dtype must be one of {sorted(_DTYPES)}, got {dtype!r}")
    if "perception" not in policy.module:
        raise BEVCacheError("the policy has no perception stage (policy.perception is null)")
    augmentation = augmentation or AugmentationConfig()
    dataset = BevADDataset(dataset_dir)
    if dataset.config.images != "decoded":
        raise BEVCacheError(
            f"{dataset.root} stores images as {dataset.config.images!r}; cache-bev reads decoded "
            "images (convert with --images decoded)"
        )
    final = Path(dataset_dir) / CACHE_DIR / name
    if final.exists() and not overwrite:
        raise BEVCacheError(f"BEV cache {final} exists; pass --overwrite or another --name")
    perception = policy.module["perception"].eval()
    pcfg = policy.config.to_dict()["perception"]
    bev = policy.config.perception.bev
    tmp = final.with_name(f".{name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    out = _empty_draws(
        tmp / DRAWS, draws, len(dataset), bev.embed_dim, (bev.grid.height, bev.grid.width),
        _DTYPES[dtype],
    )  # fmt: skip
    frames = dataset.frames
    t0 = time.perf_counter()
    bar = tqdm(total=len(dataset), desc="cache-bev", unit="frame", disable=not progress)
    lanes = _lanes(
        dataset.episodes, streams or max(1, 16 // draws), frames, draws, augmentation, seed
    )
    perception.reset()
    for c0 in range(0, max((len(lane.rows) for lane in lanes), default=0), chunk):
        # A lane that has ended repeats its last frame; those outputs are dropped.
        steps = [torch.arange(c0, c0 + chunk).clamp(max=len(lane.rows) - 1) for lane in lanes]
        rows = torch.cat([lane.rows[i] for lane, i in zip(lanes, steps, strict=True)])
        td = frames[rows].exclude(K.IS_INIT).reshape(len(lanes), chunk)
        td = td.unsqueeze(1).expand(len(lanes), draws, chunk).reshape(-1, chunk)
        aug = torch.stack([lane.inputs[:, i] for lane, i in zip(lanes, steps, strict=True)])
        aug = aug.reshape(len(lanes) * draws, chunk)
        td = apply_bev_transform(td, aug.get(K.AUG_BEV_FROM_EGO))
        for key in (K.OBS_EGO_SPEED, K.OBS_EGO_VELOCITY):
            td.set(key, aug.get(key))
        first = torch.stack([lane.first[i] for lane, i in zip(lanes, steps, strict=True)])
        # is_init at each episode's first frame: a lane starts its next episode's stream there
        td.set(K.IS_INIT, first.unsqueeze(1).expand(len(lanes), draws, chunk).reshape(-1, chunk, 1))
        feats = perception(td).get(K.BEV_FEATURES).unflatten(0, (len(lanes), draws))
        aug = aug.unflatten(0, (len(lanes), draws))
        for g, lane in enumerate(lanes):
            n = min(chunk, len(lane.rows) - c0)
            if n <= 0:
                continue
            rows_out = lane.rows[c0 : c0 + n]
            out.get(K.BEV_FEATURES)[:, rows_out] = feats[g, :, :n].to(out.get(K.BEV_FEATURES).dtype)
            for key in _DRAW_INPUTS:
                out.get(key)[:, rows_out] = aug[g, :, :n].get(key).float()
            bar.update(n)
    bar.close()
    perception.reset()
    info = {
        "format_version": FORMAT_VERSION,
        "perception_sha256": perception_fingerprint(perception, pcfg),
        "checkpoint": str(checkpoint),
        "perception_config": pcfg,
        "draws": draws,
        "dtype": dtype,
        "augmentation": asdict(augmentation),
        "seed": seed,
        "num_frames": len(dataset),
        "num_episodes": len(dataset.episodes),
        "dataset_digest": dataset_digest(dataset),
        "feature_shape": [bev.embed_dim, bev.grid.height, bev.grid.width],
        "build_seconds": round(time.perf_counter() - t0, 2),
    }
    (tmp / INFO).write_text(json.dumps(info, indent=1))
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    log.info(
        "cached %d frames x %d draws of %s features in %s (%.0f s)",
        len(dataset), draws, info["feature_shape"], final, info["build_seconds"],
    )  # fmt: skip
    return final


class CachedBEVDraws(Transform):
    """Sample path of a cached run: each snippet gets one draw's features and augmentation.

    Reads ``episode`` and ``frame`` of a ``[B, n]`` batch; writes ``bev.features`` and, for an
    augmented draw, the draw's ``aug.bev_from_ego`` applied to the targets (as
    :func:`~bevad.data.augmentation.apply_bev_transform` does for an uncached run) and its noisy
    ``obs.ego.speed`` / ``obs.ego.velocity``.

    Args:
        cache: the opened cache.
        dataset: the dataset it was built on (episode start rows).

    Keyword Args:
        augment: pick one of draws 1..K-1 per snippet (else draw 0, un-augmented).
        seed: seed of the draw choice (its generator rides along in ``state_dict()``).
    """

    def __init__(
        self, cache: BEVCache, dataset: BevADDataset, *, augment: bool = True, seed: int = 0
    ):
        super().__init__(in_keys=[], out_keys=[])
        self.cache = cache
        self.enabled = bool(augment)
        if self.enabled and cache.num_draws == 2:
            # measured (docs/study.md, section 9): the planner then sees one fixed transform per
            # episode and never the plain frame, and fits steering half as well as without
            log.warning(
                "BEV cache %s has 2 draws: augmented training sees one fixed augmentation per "
                "episode and never the un-augmented frame; build more draws (--draws 4) or "
                "train with data.augment=false",
                cache.path,
            )
        self._starts = torch.tensor([e.start for e in dataset.episodes], dtype=torch.int64)
        self._generator = torch.Generator().manual_seed(int(seed))
        # Plain-tensor views of the memmaps: MemoryMappedTensor's Python-level __getitem__ cost
        # more than the copies here. The small per-frame inputs (76 bytes a frame) live in RAM.
        self._features = cache.draws.get(K.BEV_FEATURES).as_subclass(torch.Tensor)
        self._inputs = {
            key: cache.draws.get(key).as_subclass(torch.Tensor).clone() for key in _DRAW_INPUTS
        }

    def set_enabled(self, enabled: bool = True) -> CachedBEVDraws:
        """Augmented draws (training) or draw 0 (evaluation); returns ``self``."""
        self.enabled = bool(enabled)
        return self

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        b = tensordict.batch_size[0]
        if self.enabled and self.cache.num_draws > 1:
            draws = torch.randint(1, self.cache.num_draws, (b,), generator=self._generator)
        else:
            draws = torch.zeros(b, dtype=torch.int64)
        return self.apply(tensordict, draws)

    _call = forward

    def apply(self, tensordict: TensorDictBase, draws: torch.Tensor) -> TensorDictBase:
        """Fill a ``[B, n]`` batch from draw ``draws[i]`` for snippet ``i``."""
        if tensordict.batch_dims != 2:
            raise ValueError(
                f"CachedBEVDraws expects a [B, n] batch of snippets, got {list(tensordict.batch_size)}"
            )
        b, n = tensordict.batch_size
        starts = self._starts[tensordict.get(K.EPISODE)[:, 0]] + tensordict.get(K.FRAME)[:, 0]
        out = torch.empty(b, n, *self._features.shape[2:], dtype=torch.float32)
        for i, (k, s) in enumerate(zip(draws.tolist(), starts.tolist(), strict=True)):
            out[i].copy_(self._features[k, s : s + n])
        td = tensordict
        if bool((draws > 0).any()):
            rows = starts[:, None] + torch.arange(n)  # [B, n]
            inputs = {key: v[draws[:, None], rows] for key, v in self._inputs.items()}
            td = apply_bev_transform(td, inputs[K.AUG_BEV_FROM_EGO])
            td.set(K.OBS_EGO_SPEED, inputs[K.OBS_EGO_SPEED])
            td.set(K.OBS_EGO_VELOCITY, inputs[K.OBS_EGO_VELOCITY])
        td.set(K.BEV_FEATURES, out)
        return td

    def get_extra_state(self):
        return {"generator": self._generator.get_state()}

    def set_extra_state(self, state) -> None:
        self._generator.set_state(state["generator"])


def frames_without_images(dataset: BevADDataset) -> TensorDictBase:
    """The dataset's rows without ``obs.images`` (what a cached run reads)."""
    frames = TensorDict.load_memmap(dataset.root / FRAMES)
    n = len(dataset)
    frames = frames if frames.batch_size[0] == n else frames[:n]
    return frames.exclude(K.OBS_IMAGES)


# --- command line ----------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    from bevad.policy import BevADPolicy

    if args.threads:
        torch.set_num_threads(args.threads)
    policy = BevADPolicy.from_pretrained(args.checkpoint)
    path = build_bev_cache(
        policy, args.dataset, draws=args.draws, seed=args.seed, name=args.name, dtype=args.dtype,
        checkpoint=args.checkpoint, overwrite=args.overwrite, progress=not args.quiet,
    )  # fmt: skip
    print(f"BEV cache: {path}  (train with data.dataset={args.dataset} data.bev_cache={args.name})")
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "cache-bev",
        help="cache a frozen perception's BEV features in a dataset (planner-only training)",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    p.add_argument("--checkpoint", required=True, help="run dir or checkpoint of the perception")
    p.add_argument("--dataset", required=True, help="dataset directory (bevad convert)")
    p.add_argument("--draws", type=int, default=4, help="K: draw 0 plain + K-1 augmented (4)")
    p.add_argument("--name", default="default", help="cache name under DATASET/bev_cache/")
    p.add_argument("--dtype", choices=sorted(_DTYPES), default="float32", help="feature dtype")
    p.add_argument("--seed", type=int, default=0, help="seed of the augmentation draws")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--overwrite", action="store_true", help="replace a cache of that name")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
