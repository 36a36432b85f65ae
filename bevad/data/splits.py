"""Dataset splits as lists of episodes: train/val, and the cumulative doubling scaling splits.

A split never copies frames: it is a list of episode ids, and the stream sampler draws its
snippets from those episodes' rows of the one memmap (``StreamSampler(episodes=...)``);
:meth:`bevad.data.dataset.BevADDataset.episode` gives any episode's rows as a slice view.

* **train / val** by episode. An episode is in val when a hash of its source log's sha256 (and
  the seed) falls below ``val_fraction``: the assignment of an episode never changes when more
  logs are appended, so a model trained earlier never sees a later val episode. Datasets too small
  to get a val episode by chance put their lowest-hash episode there.
* **scaling splits** (paper: five cumulative training splits, each about double the previous,
  with the same scenario distribution). If every episode's ``EpisodeInfo.parameters`` carries the
  world's split membership as ``scaling_split`` (the index of the smallest split containing it),
  that is used. Otherwise the splits are built here: within each scenario, train episodes are
  ordered by hash and split ``k`` of ``K`` takes the first ``ceil(n_s / 2^(K-1-k))`` of them, so
  each split holds every scenario in (close to) the full set's proportion, contains the smaller
  splits, and the largest one is the whole train split.

* **the world's own splits** ``train_<n>``: ``bevad collect --split train_<N>`` writes the
  master list of route-scenario instances in order as ``episode_<index>.mcap``, and the world's
  data-scaling split ``train_<n>`` is its first ``n`` instances
  (:func:`bevad.world.routes.data_scaling_splits`). ``train_<n>`` here selects the episodes whose
  source log is ``episode_<index>.mcap`` with ``index < n``: exactly the world's split, provided the
  logs came from one ``--split train_<N>`` collection with ``N >= n``.

Names accepted by :func:`resolve_split`: ``all``, ``train``, ``val``, ``scaling_0`` ...
``scaling_{K-1}`` (subsets of ``train``), ``train_<n>``, or an explicit list of episode ids.

Examples:
    >>> from bevad.data.dataset import EpisodeRecord
    >>> eps = [EpisodeRecord(i, 10 * i, 10, f"{i}.mcap", f"{i:064x}", scenario="a") for i in range(16)]
    >>> [len(s) for s in scaling_splits(eps, num_splits=5)]
    [1, 2, 4, 8, 16]
"""

from __future__ import annotations

import hashlib
import math
import re
from collections import defaultdict
from collections.abc import Sequence

from bevad.data.dataset import EpisodeRecord

__all__ = [
    "SplitError",
    "collection_index",
    "resolve_split",
    "scaling_splits",
    "split_names",
    "train_val_split",
]

#: EpisodeInfo.parameters key holding the world's scaling-split index of an episode.
SCALING_SPLIT_KEY = "scaling_split"
#: log names written by ``bevad collect`` (``episode_000123.mcap``)
_COLLECT_NAME = re.compile(r"episode_(\d+)\.mcap$")
_WORLD_SPLIT = re.compile(r"train_(\d+)$")


def collection_index(record: EpisodeRecord) -> int | None:
    """Position of an episode in its ``bevad collect`` run, from the log name (None if not one)."""
    m = _COLLECT_NAME.search(str(record.source).replace("\\", "/").rsplit("/", 1)[-1])
    return int(m.group(1)) if m else None


class SplitError(ValueError):
    """An unknown split name or an empty split (lists the valid names)."""


def _unit_hash(sha256: str, seed: int, salt: str) -> float:
    h = hashlib.sha256(f"{salt}:{seed}:{sha256}".encode()).digest()
    return int.from_bytes(h[:8], "big") / 2**64


def train_val_split(
    episodes: Sequence[EpisodeRecord], val_fraction: float = 0.1, seed: int = 0
) -> dict[str, list[int]]:
    """``{"train": [...], "val": [...]}`` episode ids, stable under appending.

    Args:
        episodes: the dataset's episode records.
        val_fraction: expected fraction of episodes in val, in ``[0, 1)``.
        seed: changes the assignment.

    Returns:
        Sorted episode ids per split.
    """
    if not 0 <= val_fraction < 1:
        raise SplitError(f"val_fraction must be in [0, 1), got {val_fraction}")
    scores = {e.episode: _unit_hash(e.sha256, seed, "val") for e in episodes}
    val = [e for e, s in scores.items() if s < val_fraction]
    if not val and val_fraction > 0 and len(scores) >= 2:
        val = [min(scores, key=scores.get)]
    train = [e for e in scores if e not in set(val)]
    return {"train": sorted(train), "val": sorted(val)}


def scaling_splits(
    episodes: Sequence[EpisodeRecord], num_splits: int = 5, seed: int = 0
) -> list[list[int]]:
    """Cumulative, doubling episode subsets with the same scenario mix (see module doc).

    Args:
        episodes: the records to split (usually the train split's).
        num_splits: K; split ``K - 1`` is all of ``episodes``.
        seed: changes which episodes go first.

    Returns:
        K sorted lists of episode ids, each containing the previous one.
    """
    if num_splits < 1:
        raise SplitError(f"num_splits must be >= 1, got {num_splits}")
    episodes = list(episodes)
    given = [e.parameters.get(SCALING_SPLIT_KEY) for e in episodes]
    if episodes and all(isinstance(g, int) for g in given):
        return [
            sorted(e.episode for e, g in zip(episodes, given, strict=True) if g <= k)
            for k in range(num_splits)
        ]
    by_scenario: dict[str, list[EpisodeRecord]] = defaultdict(list)
    for e in episodes:
        by_scenario[e.scenario].append(e)
    for members in by_scenario.values():
        members.sort(key=lambda e: (_unit_hash(e.sha256, seed, "scaling"), e.episode))
    out = []
    for k in range(num_splits):
        divisor = 2 ** (num_splits - 1 - k)
        chosen = [e.episode for m in by_scenario.values() for e in m[: math.ceil(len(m) / divisor)]]
        out.append(sorted(chosen))
    return out


def split_names(num_scaling_splits: int = 5) -> list[str]:
    """Every split name :func:`resolve_split` accepts."""
    return [
        "all",
        "train",
        "val",
        *(f"scaling_{k}" for k in range(num_scaling_splits)),
        "train_<n>",
    ]


def resolve_split(
    episodes: Sequence[EpisodeRecord],
    split: str | Sequence[int] | None,
    *,
    val_fraction: float = 0.1,
    num_scaling_splits: int = 5,
    seed: int = 0,
) -> list[int] | None:
    """Episode ids of a named split (``None`` or ``"all"``: every episode, returned as None).

    Raises:
        SplitError: an unknown name, an episode id not in the dataset, or an empty split.
    """
    if split is None or split == "all":
        return None
    known = {e.episode for e in episodes}
    if not isinstance(split, str):
        ids = sorted(int(i) for i in split)
        unknown = sorted(set(ids) - known)
        if unknown:
            raise SplitError(
                f"episodes {unknown} are not in the dataset (it has 0..{len(known) - 1})"
            )
        return ids
    world = _WORLD_SPLIT.match(split)
    if world is not None:
        n = int(world.group(1))
        index = {e.episode: collection_index(e) for e in episodes}
        unnamed = [e for e, i in index.items() if i is None]
        if unnamed:
            raise SplitError(
                f"split {split!r} needs logs named episode_<index>.mcap by `bevad collect --split "
                f"train_<N>`; episodes {unnamed[:5]} come from other files"
            )
        ids = sorted(e for e, i in index.items() if i < n)
        if not ids:
            raise SplitError(f"split {split!r} holds no episodes ({len(known)} in the dataset)")
        return ids
    tv = train_val_split(episodes, val_fraction, seed)
    if split in tv:
        ids = tv[split]
    elif (
        split.startswith("scaling_") and split[8:].isdigit() and int(split[8:]) < num_scaling_splits
    ):
        train = [e for e in episodes if e.episode in set(tv["train"])]
        ids = scaling_splits(train, num_scaling_splits, seed)[int(split[8:])]
    else:
        raise SplitError(
            f"unknown split {split!r}; valid: {', '.join(split_names(num_scaling_splits))}"
        )
    if not ids:
        raise SplitError(f"split {split!r} holds no episodes ({len(known)} in the dataset)")
    return ids
