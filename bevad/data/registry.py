"""The converted dataset as a TorchRL dataset and replay buffer, and the ``bevad:`` entry.

:class:`BevADExperienceReplay` is a :class:`torchrl.data.datasets.BaseDatasetExperienceReplay`
(so a :class:`~torchrl.data.TensorDictReplayBuffer`) over a dataset made by ``bevad convert``:
``SnippetStorage(TensorDict.load_memmap(DATASET / "frames"))`` (``McapImageStorage`` for a
dataset converted with ``--images mcap``) + :class:`StreamSampler` + optional
:class:`BEVAugmentation`. Each ``sample()`` returns ``[B, n]`` snippets that pass
``tensordict_specs.validate`` against the dataset's frame spec.

Importing :mod:`bevad.data` registers the ``bevad`` prefix with TorchRL's dataset registry, so
torchrl users open a converted dataset in one line::

    import bevad.data  # registers "bevad:"
    from torchrl.data.datasets import load_dataset
    rb = load_dataset("bevad:data/train", batch_size=8, snippet_length=20, split="train")
    snippets = rb.sample()  # [8, 20]

The id after ``bevad:`` is a dataset directory; a bare name is looked up under ``root``
(default ``$BEVAD_DATA`` or ``~/.cache/torchrl/bevad``).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from pathlib import Path

from tensordict import TensorDict
from torchrl.data.replay_buffers.writers import ImmutableDatasetWriter

with warnings.catch_warnings():
    # torchrl.data.datasets imports torchrl.collectors, whose own classes trip torchrl's
    # WeightUpdaterBase deprecation warning at class creation (nothing we use or can fix).
    warnings.filterwarnings("ignore", "Creating .* which inherits from WeightUpdaterBase")
    from torchrl.data.datasets import BaseDatasetExperienceReplay, register_dataset
from torchrl.envs.transforms import Compose, Transform

from bevad.data.augmentation import AugmentationConfig, BEVAugmentation
from bevad.data.bev_cache import BEVCache, CachedBEVDraws, frames_without_images, resolve_cache_path
from bevad.data.dataset import FRAMES, BevADDataset, DatasetError
from bevad.data.lazy_images import McapImageStorage
from bevad.data.sampler import StreamSampler, drive_off_weights
from bevad.data.splits import resolve_split
from bevad.data.storage import SnippetStorage

__all__ = ["BevADExperienceReplay", "default_root", "make_replay_buffer"]

PREFIX = "bevad"


def default_root() -> Path:
    """Where bare dataset names are looked up: ``$BEVAD_DATA`` or ``~/.cache/torchrl/bevad``."""
    env = os.environ.get("BEVAD_DATA")
    return Path(env) if env else Path.home() / ".cache" / "torchrl" / PREFIX


class BevADExperienceReplay(BaseDatasetExperienceReplay):
    """A converted bevad dataset served as ``[B, n]`` snippets.

    Args:
        dataset_id: a dataset directory, or a name under ``root``.

    Keyword Args:
        batch_size: B, snippets per batch (the buffer's frame batch size is ``B * n``).
        snippet_length: n, consecutive frames per snippet.
        split: ``"all"``/None, ``"train"``, ``"val"``, ``"scaling_k"`` or a list of episode ids
            (see :mod:`bevad.data.splits`); a view, nothing is copied.
        seed: seeds the sampler, the augmentation and the split hashing.
        augment: True (paper ranges) or an :class:`AugmentationConfig` to add the BEV camera
            augmentation on the sample path; ``rb.set_augmentation(False)`` switches it off.
        transform: further transforms, run after the augmentation.
        root: directory of named datasets (default :func:`default_root`).
        val_fraction: fraction of episodes in ``val``.
        rank: this process's rank (default: torch.distributed's, else 0).
        world_size: number of ranks (same default rule, else 1).
        shards: disjoint episode streams (default: one per rank); fixing it makes the global
            batch independent of the number of processes (see :class:`StreamSampler`).
        prefetch: batches prepared ahead in background threads.
        order: ``"random"`` (training) or ``"sequential"`` (evaluation: each non-overlapping
            snippet once per epoch, see :class:`StreamSampler`).
        reuse_buffers: let the storage reuse output buffers that nothing references any more.
        bev_cache: a frozen-BEV feature cache (a name under ``DATASET/bev_cache/`` or a path,
            see :mod:`bevad.data.bev_cache`): samples carry its ``bev.features`` instead of
            ``obs.images``, and ``augment`` picks one of its augmented draws per snippet.
        drive_off_weight: draw snippets starting where the expert drives off from standstill
            this many times as often (:func:`bevad.data.sampler.drive_off_weights`; 1: uniform).

    Raises:
        DatasetError: the directory is not a converted dataset (the message says how to make
            one); SplitError / SamplerError for a bad split or snippet setting.
    """

    def __init__(
        self,
        dataset_id: str | Path,
        *,
        batch_size: int = 8,
        snippet_length: int = 20,
        split: str | Sequence[int] | None = None,
        seed: int = 0,
        augment: bool | AugmentationConfig = False,
        transform: Transform | None = None,
        root: str | Path | None = None,
        val_fraction: float = 0.1,
        rank: int | None = None,
        world_size: int | None = None,
        shards: int | None = None,
        prefetch: int | None = None,
        order: str = "random",
        reuse_buffers: bool = True,
        bev_cache: str | Path | None = None,
        drive_off_weight: float = 1.0,
    ):
        self.dataset_id = str(dataset_id)
        self.root = Path(root) if root is not None else default_root()
        self._path = _find_dataset(Path(dataset_id).expanduser(), self.root)
        if int(batch_size) < 1:
            raise ValueError(f"batch_size (snippets per batch) must be >= 1, got {batch_size}")
        self.dataset = BevADDataset(self._path)
        if not self.dataset.episodes:
            raise DatasetError(
                f"{self._path} holds no episodes yet; run `bevad convert LOGS --out {self._path}`"
            )
        self.split = split
        self.episodes = resolve_split(
            self.dataset.episodes, split, val_fraction=val_fraction, seed=seed
        )
        self.num_snippets, self.snippet_length = int(batch_size), int(snippet_length)
        weights = None
        if drive_off_weight != 1.0:
            weights = drive_off_weights(frames_without_images(self.dataset), drive_off_weight)
        sampler = StreamSampler(
            snippet_length,
            episodes=self.episodes,
            seed=seed,
            rank=rank,
            world_size=world_size,
            shards=shards,
            order=order,
            start_weights=weights,
        )
        transforms: list[Transform] = []
        aug_cfg = None
        if augment:
            aug_cfg = augment if isinstance(augment, AugmentationConfig) else AugmentationConfig()
        self.bev_cache = None
        if bev_cache:
            self.bev_cache = BEVCache(resolve_cache_path(self._path, bev_cache))
            self.bev_cache.check(dataset=self.dataset, augmentation=aug_cfg)
            transforms.append(
                CachedBEVDraws(self.bev_cache, self.dataset, augment=bool(augment), seed=seed)
            )
        elif aug_cfg is not None:
            transforms.append(BEVAugmentation(aug_cfg, seed=seed))
        if transform is not None:
            transforms.append(transform)
        frames = TensorDict.load_memmap(self._path / FRAMES)
        n = len(self.dataset)
        if frames.batch_size[0] != n:  # ignore rows of an interrupted append
            frames = frames[:n]
        if self.bev_cache is not None:  # the features stand in for the images: never read them
            storage = SnippetStorage(
                frames_without_images(self.dataset), reuse_buffers=reuse_buffers
            )
        elif self.dataset.config.images == "mcap":
            contract = self.dataset.contract_config()
            storage = McapImageStorage(
                frames,
                episodes=self.dataset.episodes,
                num_cameras=contract.num_cameras,
                height=contract.image_height,
                width=contract.image_width,
                reuse_buffers=reuse_buffers,
            )
        else:
            storage = SnippetStorage(frames, reuse_buffers=reuse_buffers)
        super().__init__(
            storage=storage,
            sampler=sampler,
            writer=ImmutableDatasetWriter(),
            batch_size=self.num_snippets * self.snippet_length,
            transform=Compose(*transforms) if transforms else None,
            prefetch=prefetch,
        )

    @property
    def data_path(self) -> Path:
        return self._path

    @property
    def data_path_root(self) -> Path:
        return self.root

    def _is_downloaded(self) -> bool:
        return (self._path / "manifest.json").is_file()

    def spec(self):
        """The per-frame contract spec the samples satisfy."""
        return self.dataset.spec()

    def set_augmentation(self, enabled: bool) -> None:
        """Switch the BEV camera augmentation on (training) or off (evaluation)."""
        found = False
        for t in self.transform.transforms if self.transform is not None else ():
            if isinstance(t, (BEVAugmentation, CachedBEVDraws)):
                t.set_enabled(enabled)
                found = True
        if enabled and not found:
            raise ValueError("this buffer was built without augmentation; pass augment=True")


def _find_dataset(path: Path, root: Path) -> Path:
    """``path`` as given (relative to the working directory) first, then under ``root``."""
    if path.is_absolute() or path.exists():
        return path
    named = root / path
    if named.exists():
        return named
    raise DatasetError(
        f"dataset {path} not found; tried {path.resolve()} (relative to the working directory) "
        f"and {named} (named datasets under $BEVAD_DATA or ~/.cache/torchrl/bevad); "
        f"make one with `bevad convert LOGS... --out {path}`"
    )


def make_replay_buffer(
    dataset_dir: str | Path,
    batch_size: int,
    snippet_length: int = 20,
    seed: int = 0,
    *,
    transform: Transform | None = None,
    split: str | Sequence[int] | None = None,
    augment: bool | AugmentationConfig = False,
    **kwargs,
) -> BevADExperienceReplay:
    """One call from a dataset directory to a buffer of ``[batch_size, snippet_length]`` snippets.

    Args:
        dataset_dir: made by ``bevad convert``.
        batch_size: B, snippets per batch.
        snippet_length: n, frames per snippet.
        seed: sampler / augmentation seed.

    Keyword Args:
        transform: extra transforms on the sample path.
        split: see :class:`BevADExperienceReplay`.
        augment: add the BEV camera augmentation (training only).
        **kwargs: the other :class:`BevADExperienceReplay` options (rank, world_size, prefetch,
            order, val_fraction, reuse_buffers).

    Returns:
        The buffer; ``rb.sample()`` gives a ``[B, n]`` tensordict, ``rb.sampler.state_dict()``
        and ``rb.transform.state_dict()`` resume it exactly, ``rb.set_augmentation(False)``
        turns the augmentation off for evaluation.
    """
    return BevADExperienceReplay(
        dataset_dir,
        batch_size=batch_size,
        snippet_length=snippet_length,
        split=split,
        seed=seed,
        augment=augment,
        transform=transform,
        **kwargs,
    )


register_dataset(PREFIX, BevADExperienceReplay, replace=True)
