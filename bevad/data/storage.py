"""A TensorStorage that gathers ``[B, n]`` snippets with one block copy per snippet.

A snippet is ``n`` consecutive rows of the memmap, so each leaf can be copied as ``B`` contiguous
blocks instead of a per-row fancy index (measured about 3x faster on 6x3x128x256 images, see
``docs/benchmarks.md``). Most of what remains is the kernel faulting in a freshly allocated
~100 MB batch, so the storage keeps a few output buffers and reuses one only when nothing outside
the pool references its memory any more (its storage use count is back to the pool's own
reference): a batch the caller still holds, or any view of it, is never overwritten.

``is_init`` is written True at each snippet's first frame (before any transform runs). Any
other index (a flat index, a non-contiguous ``[B, n]`` index) falls back to
:meth:`TensorStorage.get`.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> s = SnippetStorage(TensorDict({"x": torch.arange(10)}, batch_size=[10]))
    >>> s.get(torch.tensor([[2, 3, 4], [6, 7, 8]]))["x"].tolist()
    [[2, 3, 4], [6, 7, 8]]
"""

from __future__ import annotations

import threading

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorStorage

from tensordict_specs import keys as K

__all__ = ["SnippetStorage"]

# Leaves with rows smaller than this are gathered with one fancy index (fewer kernel calls).
_BLOCK_COPY_MIN_BYTES = 1 << 16


#: buffer reuse needs torch's storage use count (private API); without it every batch is fresh
CAN_REUSE_BUFFERS = hasattr(torch._C, "_storage_Use_Count")


def _storage_refs(t: torch.Tensor) -> int:
    """References to ``t``'s memory, minus the probe itself (private torch API, pinned by tests)."""
    return torch._C._storage_Use_Count(t.untyped_storage()._cdata) - 1


class _BufferPool:
    """Reusable output buffers per (leaf, shape, dtype); thread safe (prefetch uses threads)."""

    def __init__(self, max_per_leaf: int):
        self.max_per_leaf = max_per_leaf
        self._buffers: dict[tuple, list[torch.Tensor]] = {}
        self._lock = threading.Lock()
        self.reused = 0

    def take(self, key, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
        with self._lock:
            pool = self._buffers.setdefault((key, shape, dtype), [])
            for buf in pool:
                if _storage_refs(buf) == 1:  # only the pool holds it
                    self.reused += 1
                    return buf.view(shape)  # hand out an alias so the caller's ref counts
            buf = torch.empty(shape, dtype=dtype)
            if len(pool) < self.max_per_leaf:
                pool.append(buf)
                return buf.view(shape)
            return buf


class SnippetStorage(TensorStorage):
    """:class:`~torchrl.data.TensorStorage` with a fast path for contiguous ``[B, n]`` indices.

    Args:
        storage: the rows, e.g. ``TensorDict.load_memmap(DATASET / "frames")``.

    Keyword Args:
        reuse_buffers: keep up to ``max_buffers`` output buffers per leaf and reuse free ones.
        max_buffers: buffers kept per leaf (the batch in use, one in prefetch, one spare).
        **kwargs: passed to :class:`~torchrl.data.TensorStorage`.
    """

    def __init__(
        self,
        storage: TensorDictBase,
        *,
        reuse_buffers: bool = True,
        max_buffers: int = 3,
        **kwargs,
    ):
        super().__init__(storage, **kwargs)
        self._pool = _BufferPool(max_buffers) if reuse_buffers and CAN_REUSE_BUFFERS else None

    def get(self, index):
        if (
            isinstance(index, torch.Tensor)
            and index.ndim == 2
            and index.numel()
            and isinstance(self._storage, TensorDictBase)
            and bool((index.diff(dim=1) == 1).all())
            and int(index.max()) < len(self)
            and int(index.min()) >= 0
        ):
            return self._gather_snippets(index)
        return super().get(index)

    def _gather_snippets(self, index: torch.Tensor) -> TensorDictBase:
        b, n = index.shape
        starts = index[:, 0].tolist()
        flat = index.reshape(-1)
        out = TensorDict({}, batch_size=[b, n])
        for key, leaf in self._storage.items(include_nested=True, leaves_only=True):
            shape = (b, n, *leaf.shape[1:])
            if key == K.IS_INIT:  # a snippet is a stream: it starts at its first frame
                is_init = torch.zeros(shape, dtype=leaf.dtype)
                is_init[:, 0] = True
                out.set(key, is_init)
                continue
            row_bytes = leaf[0].numel() * leaf.element_size() if leaf.ndim > 1 else 0
            if row_bytes < _BLOCK_COPY_MIN_BYTES:
                out.set(key, leaf[flat].reshape(shape))
                continue
            dst = (
                self._pool.take(key, shape, leaf.dtype)
                if self._pool is not None
                else torch.empty(shape, dtype=leaf.dtype)
            )
            for i, s in enumerate(starts):
                dst[i].copy_(leaf[s : s + n])
            out.set(key, dst)
        return out
