"""MCAP episode logs: the schema, a writer and a reader (frames as contract TensorDicts).

See :mod:`bevad.logs.schema` for the topics and ``docs/world.md`` (log schema) for the layout.
"""

from bevad.logs.reader import (
    LogCorruptError,
    LogError,
    LogReader,
    LogTruncatedError,
    frame_to_tensordict,
    skip_message,
)
from bevad.logs.schema import SCHEMA_VERSION
from bevad.logs.writer import LogWriteError, LogWriter, write_episode

__all__ = [
    "SCHEMA_VERSION",
    "LogCorruptError",
    "LogError",
    "LogReader",
    "LogTruncatedError",
    "LogWriteError",
    "LogWriter",
    "frame_to_tensordict",
    "skip_message",
    "write_episode",
]
