"""Files shared by cooperating processes: an exclusive lock, and JSON written whole or not at all.

Two ``bevad convert`` runs into one dataset, or two ``bevad study`` processes sharing one
``--out``, take :func:`file_lock` around what only one of them may do; a reader never sees half a
JSON file written by :func:`write_json` (it writes a temporary file beside it and renames it).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Iterator
from pathlib import Path

__all__ = ["file_lock", "write_json"]


@contextlib.contextmanager
def file_lock(path: str | Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (created with its parents) while in the block."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def write_json(path: str | Path, data, **dumps) -> None:
    """``json.dumps(data, indent=1, **dumps)`` to ``path``, atomically (temp file, then rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, **dumps))
    os.replace(tmp, path)
