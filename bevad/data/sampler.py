"""The stream sampler: batches of B snippets of n consecutive frames, for streaming training.

The paper trains on short streams (n around 20 frames at 10 Hz) so the BEV memory can reuse the
previous frame's BEV instead of recomputing it. :class:`StreamSampler` is a TorchRL
:class:`~torchrl.data.replay_buffers.Sampler` for a static dataset:

* it reads only the ``episode`` and ``frame`` columns once, precomputes every valid snippet start
  (``n`` rows of one episode with consecutive frame indices), and draws starts uniformly with its
  own seeded generator;
* it returns a ``[B, n]`` index, so the buffer gathers each field once and hands back a ``[B, n]``
  tensordict (TorchRL's stock ``SliceSampler`` first gathers every field, images included, just to
  read the done flags, then the buffer gathers them again; see ``docs/benchmarks.md``);
* ``is_init`` comes back True at each snippet's first frame only (through the sample info, which
  :class:`~torchrl.data.TensorDictReplayBuffer` writes into the batch);
* the episodes are dealt into ``shards`` disjoint sets of whole episodes (greedy balance by
  snippet count), each with its own generator; rank ``r`` of ``world_size`` owns shards
  ``r, r + world_size, ...`` and draws an equal share of its batch from each. So no two ranks
  ever draw the same frame, and the global batch depends on ``shards`` alone, not on how many
  processes or nodes share it: one process with ``shards=2`` and batch ``2B`` draws the same
  snippets as two ranks (on one node or two) with batch ``B`` each (default: one shard a rank);
* ``state_dict()`` / ``load_state_dict()`` save and restore the generator for exact resume.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.data import TensorDictReplayBuffer, TensorStorage
    >>> frames = TensorDict(
    ...     {"episode": torch.tensor([0] * 6 + [1] * 4), "frame": torch.tensor([*range(6), *range(4)])},
    ...     batch_size=[10],
    ... )
    >>> rb = TensorDictReplayBuffer(
    ...     storage=TensorStorage(frames), sampler=StreamSampler(3, seed=0), batch_size=2 * 3
    ... )
    >>> batch = rb.sample()
    >>> batch.batch_size, batch["is_init"][..., 0].tolist()
    (torch.Size([2, 3]), [[True, False, False], [True, False, False]])
    >>> bool((batch["frame"].diff(dim=1) == 1).all())
    True
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torchrl.data.replay_buffers import Sampler
from torchrl.data.replay_buffers.storages import Storage

from tensordict_specs import keys as K

__all__ = ["SamplerError", "StreamSampler", "distributed_rank", "drive_off_weights", "valid_starts"]


class SamplerError(ValueError):
    """A sampler setting does not fit the data (names the setting and the fix)."""


def distributed_rank(rank: int | None = None, world_size: int | None = None) -> tuple[int, int]:
    """``(rank, world_size)``: the given values, else torch.distributed's, else ``(0, 1)``."""
    dist = torch.distributed
    initialised = dist.is_available() and dist.is_initialized()
    if rank is None:
        rank = dist.get_rank() if initialised else 0
    if world_size is None:
        world_size = dist.get_world_size() if initialised else 1
    if world_size < 1 or not 0 <= rank < world_size:
        raise SamplerError(f"rank {rank} is not in [0, world_size={world_size})")
    return int(rank), int(world_size)


def valid_starts(episode: torch.Tensor, frame: torch.Tensor, length: int) -> torch.Tensor:
    """Rows ``s`` where rows ``s .. s + length - 1`` are one episode's consecutive frames.

    Args:
        episode: ``[N]`` episode id per row.
        frame: ``[N]`` frame index per row.
        length: snippet length n.

    Returns:
        ``[S]`` int64 start rows, ascending.
    """
    episode, frame = episode.reshape(-1), frame.reshape(-1)
    n = episode.numel()
    if n < length:
        return torch.zeros(0, dtype=torch.int64)
    # A step is "good" when the next row continues the same episode at the next frame.
    good = (episode[1:] == episode[:-1]) & (frame[1:] - frame[:-1] == 1)
    if length == 1:
        return torch.arange(n, dtype=torch.int64)
    # Count of good steps in each window of length-1 steps, via a cumulative sum.
    csum = torch.cat([torch.zeros(1, dtype=torch.int64), good.to(torch.int64).cumsum(0)])
    window = csum[length - 1 :] - csum[: n - length + 1]
    return torch.nonzero(window == length - 1).reshape(-1)


def drive_off_weights(
    frames, weight: float, *, max_speed: float = 0.1, min_distance: float = 1.0
) -> torch.Tensor:
    """``[rows]`` sampling weights that draw frames where the expert drives off from standstill
    ``weight`` times as often as any other frame.

    A drive-off frame: ego speed below ``max_speed`` m/s and a logged travel of more than
    ``min_distance`` m by the end of the plan horizon. At standstill the logs mostly show the
    expert waiting (lights, signs, leads), so a planner that cannot yet tell why plans a creep
    between stay and go, which the controller's brake rule holds at zero: the car never
    restarts (docs/study.md, section 11). Up-weighting the drive-offs is the data-side remedy.

    Args:
        frames: the dataset's frames (``obs.ego.speed`` and ``target.distance`` are read).
        weight: relative weight of a drive-off frame (1: uniform).

    Keyword Args:
        max_speed: below this ego speed (m/s) a frame is at standstill.
        min_distance: the logged travel (m) over the horizon that counts as driving off.

    Raises:
        SamplerError: for a weight that is not positive.

    Examples:
        >>> from tensordict import TensorDict
        >>> f = TensorDict({("obs", "ego", "speed"): torch.tensor([[0.0], [0.0], [5.0]]),
        ...                 ("target", "distance"): torch.tensor([[0.0, 2.0], [0.0, 0.5], [1.0, 2.0]])}, [3])
        >>> drive_off_weights(f, 4.0).tolist()
        [4.0, 1.0, 1.0]
    """
    if not weight > 0:
        raise SamplerError(f"the drive-off weight must be > 0, got {weight!r}")
    speed = frames.get(K.OBS_EGO_SPEED).reshape(-1)
    travelled = frames.get(K.TARGET_DISTANCE)[..., -1].reshape(-1)
    drive_off = (speed < max_speed) & (travelled > min_distance)
    return torch.where(drive_off, float(weight), 1.0).to(torch.float64)


def _partition_episodes(counts: dict[int, int], world_size: int) -> list[list[int]]:
    """Greedy longest-first assignment of episodes to ranks, balancing snippet counts."""
    loads = [0] * world_size
    parts: list[list[int]] = [[] for _ in range(world_size)]
    for ep, count in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])):
        r = min(range(world_size), key=lambda i: (loads[i], i))
        parts[r].append(ep)
        loads[r] += count
    return [sorted(p) for p in parts]


class StreamSampler(Sampler):
    """Uniform snippets of ``snippet_length`` consecutive frames from single episodes.

    The buffer's ``batch_size`` counts frames (TorchRL's convention): ``batch_size = B * n``
    gives ``B`` snippets and a ``[B, n]`` batch.

    Args:
        snippet_length: n, frames per snippet (paper: about 20).

    Keyword Args:
        episodes: restrict sampling to these episode ids (a split, see
            :mod:`bevad.data.splits`); ``None`` samples every episode.
        seed: seed of the sampler's own generator (the global RNG is not touched).
        rank: this process's rank; defaults to torch.distributed's when initialised, else 0.
        world_size: number of ranks; same default rule, else 1.
        shards: disjoint episode sets with their own generators (default ``world_size``); a
            multiple of ``world_size``. Fix it to make a run's data independent of its topology.
        episode_key: column with the episode id.
        frame_key: column with the frame index.
        order: ``"random"`` (training: uniform over every valid start, with replacement) or
            ``"sequential"`` (evaluation: non-overlapping snippets in storage order, each once
            per epoch; :attr:`ran_out` turns True on the batch that completes an epoch, which
            is filled up from the start of the next so batches keep their shape).
        start_weights: ``[rows]`` relative weight of a snippet starting at each storage row
            (``"random"`` order only; None: uniform), e.g. :func:`drive_off_weights`.

    Raises:
        SamplerError: on a bad length, rank or shard count, or (at the first sample) when there
            are fewer episodes with a full snippet than shards, or no valid snippet at all, or
            the batch does not split evenly over this rank's shards.
    """

    def __init__(
        self,
        snippet_length: int = 20,
        *,
        episodes: Sequence[int] | None = None,
        seed: int = 0,
        rank: int | None = None,
        world_size: int | None = None,
        shards: int | None = None,
        episode_key: str = K.EPISODE,
        frame_key: str = K.FRAME,
        order: str = "random",
        start_weights: torch.Tensor | None = None,
    ):
        if order not in ("random", "sequential"):
            raise SamplerError(f"order must be 'random' or 'sequential', got {order!r}")
        if start_weights is not None:
            start_weights = torch.as_tensor(start_weights, dtype=torch.float64).reshape(-1)
            if order != "random":
                raise SamplerError("start_weights weight random draws; sequential order has none")
            if not torch.isfinite(start_weights).all() or (start_weights < 0).any():
                raise SamplerError("start_weights must be finite and >= 0")
        self.start_weights = start_weights
        self.order = order
        self._cursor = 0
        self._ran_out = False
        if int(snippet_length) < 1:
            raise SamplerError(f"snippet_length must be >= 1, got {snippet_length}")
        self.snippet_length = int(snippet_length)
        self.episodes = None if episodes is None else sorted(int(e) for e in episodes)
        self.seed = int(seed)
        self.rank, self.world_size = distributed_rank(rank, world_size)
        self.shards = self.world_size if shards is None else int(shards)
        if self.shards < 1 or self.shards % self.world_size:
            raise SamplerError(
                f"shards={shards} must be a positive multiple of world_size={self.world_size}"
            )
        #: the shards this rank draws from, each with its own generator
        self.own_shards = list(range(self.rank, self.shards, self.world_size))
        self.episode_key, self.frame_key = episode_key, frame_key
        self._generators = [
            torch.Generator().manual_seed(self.seed * 1_000_003 + k) for k in self.own_shards
        ]
        self._starts: torch.Tensor | None = None
        self._shard_of_start: torch.Tensor | None = None
        self._positions: list[torch.Tensor] | None = None
        self._position_weights: list[torch.Tensor | None] = []  # per own shard, with _positions
        self._built_for = -1
        self.num_batches = 0

    # --- valid starts ---------------------------------------------------------------------------
    def _build(self, storage: Storage) -> torch.Tensor:
        data = storage._storage if hasattr(storage, "_storage") else storage
        n_rows = len(storage)
        # Read just the two bookkeeping columns (never the images).
        episode = data.get(self.episode_key)[:n_rows].reshape(-1).clone()
        frame = data.get(self.frame_key)[:n_rows].reshape(-1).clone()
        if self.start_weights is not None and self.start_weights.numel() != n_rows:
            raise SamplerError(
                f"start_weights has {self.start_weights.numel()} entries, the storage {n_rows} rows"
            )
        starts = valid_starts(episode, frame, self.snippet_length)
        start_ep = episode[starts]
        if self.episodes is not None:
            keep = torch.isin(start_ep, torch.tensor(self.episodes, dtype=episode.dtype))
            starts, start_ep = starts[keep], start_ep[keep]
        shard = torch.zeros(starts.numel(), dtype=torch.int64)
        if self.shards > 1:
            ids, counts = torch.unique(start_ep, return_counts=True)
            if len(ids) < self.shards:
                raise SamplerError(
                    f"{len(ids)} episode(s) have a full {self.snippet_length}-frame snippet, "
                    f"fewer than shards={self.shards} (world_size={self.world_size}): each "
                    f"shard needs its own episodes"
                )
            parts = _partition_episodes(
                dict(zip(ids.tolist(), counts.tolist(), strict=True)), self.shards
            )
            for k, part in enumerate(parts):
                shard[torch.isin(start_ep, torch.tensor(part, dtype=episode.dtype))] = k
            mine = torch.isin(shard, torch.tensor(self.own_shards))
            starts, shard = starts[mine], shard[mine]
        if self.order == "sequential" and starts.numel():
            starts = self._non_overlapping(starts, episode[starts])
            shard = torch.zeros(starts.numel(), dtype=torch.int64)  # one stream in storage order
        if starts.numel() == 0:
            raise SamplerError(
                f"no episode{' in the split' if self.episodes is not None else ''} has "
                f"{self.snippet_length} consecutive frames; lower snippet_length"
            )
        self._starts, self._shard_of_start, self._built_for = starts, shard, n_rows
        self._positions = None  # per own shard, filled at the first draw
        return starts

    def _non_overlapping(self, starts: torch.Tensor, start_ep: torch.Tensor) -> torch.Tensor:
        keep, last, last_ep = [], None, None
        for s_, e in zip(starts.tolist(), start_ep.tolist(), strict=True):
            if e != last_ep or s_ >= last + self.snippet_length:
                keep.append(s_)
                last, last_ep = s_, e
        return torch.tensor(keep, dtype=torch.int64)

    @property
    def ran_out(self) -> bool:
        """True right after the batch that completed a sequential epoch."""
        return self._ran_out

    def starts(self, storage: Storage) -> torch.Tensor:
        """``[S]`` valid snippet start rows of this rank (computed once per storage size)."""
        if self._starts is None or self._built_for != len(storage):
            self._build(storage)
        return self._starts

    def _sampleable_count(self, storage: Storage, batch_size: int) -> int:
        try:
            return int(self.starts(storage).numel())
        except SamplerError:
            return 0

    # --- sampling -------------------------------------------------------------------------------
    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        """``[B, n]`` row indices and ``{"is_init": [B, n, 1]}`` for ``batch_size = B * n``."""
        n = self.snippet_length
        if batch_size % n:
            raise SamplerError(
                f"batch_size {batch_size} (frames) is not a multiple of snippet_length {n}; "
                f"use batch_size = num_snippets * {n}"
            )
        starts = self.starts(storage)
        b = batch_size // n
        if self.order == "sequential":
            pick = (self._cursor + torch.arange(b)) % starts.numel()
            self._cursor += b
            self._ran_out = self._cursor >= starts.numel()
            if self._ran_out:  # the next epoch continues where the fill-up stopped
                self._cursor %= starts.numel()
        else:
            pick = self._draw(b)
        index = starts[pick][:, None] + torch.arange(n)
        is_init = torch.zeros(*index.shape, 1, dtype=torch.bool)
        is_init[:, 0] = True
        self.num_batches += 1
        return index, {K.IS_INIT: is_init}

    def _draw(self, b: int) -> torch.Tensor:
        """``b`` positions into :attr:`_starts`: an equal share from each own shard, in order."""
        per = len(self.own_shards)
        if b % per:
            raise SamplerError(
                f"{b} snippets per batch do not split evenly over this rank's {per} shards "
                f"(shards={self.shards}, world_size={self.world_size})"
            )
        picks = []
        if self._positions is None:
            self._positions = [
                torch.nonzero(self._shard_of_start == k).reshape(-1) for k in self.own_shards
            ]
            self._position_weights = [
                None if self.start_weights is None else self.start_weights[self._starts[pos]]
                for pos in self._positions
            ]
        for k, gen, positions, w in zip(
            self.own_shards, self._generators, self._positions, self._position_weights,
            strict=True,
        ):  # fmt: skip
            if positions.numel() == 0:
                raise SamplerError(f"shard {k} has no snippet of {self.snippet_length} frames")
            if w is None:
                pick = torch.randint(positions.numel(), (b // per,), generator=gen)
            elif not (w > 0).any():
                raise SamplerError(f"shard {k}: every snippet start has weight 0")
            else:
                pick = torch.multinomial(w, b // per, replacement=True, generator=gen)
            picks.append(positions[pick])
        return torch.cat(picks)

    # --- state ----------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "snippet_length": self.snippet_length,
            "seed": self.seed,
            "rank": self.rank,
            "world_size": self.world_size,
            "shards": self.shards,
            "episodes": self.episodes,
            "num_batches": self.num_batches,
            "order": self.order,
            "cursor": self._cursor,
            "generators": [g.get_state() for g in self._generators],
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        state_dict = {"shards": self.world_size, **state_dict}  # saved before shards existed
        if "generator" in state_dict:
            state_dict["generators"] = [state_dict["generator"]]
        for name in ("snippet_length", "rank", "world_size", "shards", "episodes", "order"):
            if state_dict.get(name) != getattr(self, name):
                raise SamplerError(
                    f"checkpoint sampler has {name}={state_dict.get(name)!r}, this one "
                    f"{getattr(self, name)!r}; build the sampler with the checkpoint's settings"
                )
        self.seed = int(state_dict["seed"])
        self.num_batches = int(state_dict["num_batches"])
        self._cursor = int(state_dict.get("cursor", 0))
        for gen, state in zip(self._generators, state_dict["generators"], strict=True):
            gen.set_state(state)

    def _empty(self) -> None:
        self._starts, self._shard_of_start, self._built_for = None, None, -1
        self._cursor, self._ran_out = 0, False

    def dumps(self, path: str | Path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        state = self.state_dict()
        torch.save(state.pop("generators"), path / "sampler_generator.pt")
        (path / "sampler_state.json").write_text(json.dumps(state))

    def loads(self, path: str | Path) -> None:
        path = Path(path)
        state = json.loads((path / "sampler_state.json").read_text())
        generators = torch.load(path / "sampler_generator.pt")
        state["generators"] = generators if isinstance(generators, list) else [generators]
        self.load_state_dict(state)

    def __repr__(self) -> str:
        split = "all" if self.episodes is None else f"{len(self.episodes)} episodes"
        return (
            f"{type(self).__name__}(snippet_length={self.snippet_length}, {split}, seed={self.seed}, "
            f"rank={self.rank}/{self.world_size}, shards={self.shards})"
        )
