"""Walk an MCAP file's records past damage, chunk by chunk, checking every CRC the file carries.

The mcap library parses the records; this module only decides what to do when it fails. A chunk
whose CRC does not match is skipped (its messages are lost, the records after it are read). When
the record framing itself is broken (a cut file, a damaged length field), the walk resumes at the
next chunk: the summary's chunk index gives its offset when the summary is intact, else the bytes
are scanned for the next chunk record whose CRC matches (a random match is a 1 in 2**32 event, on
top of a plausible length and compression name). Every skipped stretch is reported as a
:class:`Damage`.

Examples:
    >>> import io
    >>> from mcap.writer import Writer
    >>> buf = io.BytesIO()
    >>> w = Writer(buf, enable_data_crcs=True)
    >>> w.start()
    >>> ch = w.register_channel("/a", "json", w.register_schema("s", "jsonschema", b"{}"))
    >>> for t in range(3):
    ...     w.add_message(ch, log_time=t, data=b"{}", publish_time=t)
    ...     w.flush()  # one chunk per message
    >>> w.finish()
    >>> data = bytearray(buf.getvalue())
    >>> damage = []
    >>> times = [r.log_time for _, _, r in walk_records(bytes(data), damage) if hasattr(r, "log_time")]
    >>> times, damage
    ([0, 1, 2], [])
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

from mcap.records import Chunk, DataEnd, McapRecord
from mcap.stream_reader import StreamReader, breakup_chunk

__all__ = ["MAGIC", "Damage", "attachment_crc_ok", "summary_crc_ok", "walk_records"]

MAGIC = b"\x89MCAP0\r\n"
_CHUNK_OPCODE = 0x06
_FOOTER_OPCODE = 0x02
_OPCODE_MIN, _OPCODE_MAX = 0x01, 0x10  # header ... data end
_CHUNK_FIXED = 8 + 8 + 8 + 4  # start time, end time, uncompressed size, uncompressed crc
_COMPRESSIONS = (b"", b"lz4", b"zstd")
_FOOTER_TAIL = 8 + 8 + 4  # summary_start, summary_offset_start, summary_crc


@dataclass(frozen=True)
class Damage:
    """A stretch of the file that could not be read: where it starts and what was wrong."""

    offset: int
    what: str

    def __str__(self) -> str:
        return f"byte {self.offset}: {self.what}"


def _chunk_at(data: bytes, pos: int) -> bool:
    """Whether a whole chunk record with a matching CRC starts at ``pos``."""
    if pos + 9 + _CHUNK_FIXED + 4 > len(data) or data[pos] != _CHUNK_OPCODE:
        return False
    length = int.from_bytes(data[pos + 1 : pos + 9], "little")
    if length < _CHUNK_FIXED + 4 + 8 or pos + 9 + length > len(data):
        return False
    name_at = pos + 9 + _CHUNK_FIXED
    name_len = int.from_bytes(data[name_at : name_at + 4], "little")
    if data[name_at + 4 : name_at + 4 + name_len] not in _COMPRESSIONS:
        return False
    try:
        one = io.BytesIO(data[pos : pos + 9 + length])
        record = next(StreamReader(one, skip_magic=True, emit_chunks=True).records)
        if not isinstance(record, Chunk) or record.uncompressed_crc == 0:
            return False
        breakup_chunk(record, validate_crc=True)
    except Exception:
        return False
    return True


def _next_chunk(data: bytes, start: int, chunk_offsets: Sequence[int]) -> int | None:
    """Offset of the first intact chunk at or after ``start`` (index first, then a byte scan)."""
    for offset in chunk_offsets:
        if offset >= start and _chunk_at(data, offset):
            return offset
    pos = start
    while (pos := data.find(bytes([_CHUNK_OPCODE]), pos)) != -1:
        if _chunk_at(data, pos):
            return pos
        pos += 1
    return None


def walk_records(
    data: bytes, damage: list[Damage], chunk_offsets: Sequence[int] = ()
) -> Iterator[tuple[int, int, McapRecord]]:
    """Yield ``(start, end, record)`` for every readable record of an MCAP file's bytes.

    Records inside a chunk are yielded with the chunk's byte range, and only when the chunk's CRC
    matches. The data section CRC (``DataEnd``) is checked when the file carries one. The walk
    frames each record itself (opcode + length) and lets the mcap library parse its bytes, so a
    length that runs past the file is caught before it swallows the records after it.

    Args:
        data: the whole file.
        damage: receives a :class:`Damage` per skipped chunk or stretch.
        chunk_offsets: chunk start offsets from an intact summary, to resume at.
    """
    offsets = sorted(chunk_offsets)
    pos: int | None = len(MAGIC)
    while pos is not None and pos < len(data):
        start = pos
        end = start + 9 + int.from_bytes(data[start + 1 : start + 9], "little")
        try:
            if start + 9 > len(data) or end > len(data):
                raise EOFError(f"record of {end - start} bytes runs past the end of the file")
            if not _OPCODE_MIN <= data[start] <= _OPCODE_MAX:
                raise ValueError(f"unknown record opcode {data[start]:#04x}")
            if data[start] == _FOOTER_OPCODE:
                return
            one = io.BytesIO(data[start:end])
            record = next(StreamReader(one, skip_magic=True, emit_chunks=True).records)
        except Exception as err:
            pos = _next_chunk(data, start + 1, offsets)
            skipped = "to the end of the file" if pos is None else f"up to byte {pos}"
            damage.append(
                Damage(
                    start, f"cut or damaged record ({type(err).__name__}: {err}); skipped {skipped}"
                )
            )
            continue
        pos = end
        if isinstance(record, Chunk):
            try:
                inner = breakup_chunk(record, validate_crc=True)
            except Exception as err:
                damage.append(Damage(start, f"chunk skipped ({type(err).__name__}: {err})"))
                continue
            for r in inner:
                yield start, end, r
            continue
        if isinstance(record, DataEnd) and record.data_section_crc != 0:
            actual = zlib.crc32(data[:start])
            if actual != record.data_section_crc:
                damage.append(
                    Damage(
                        start,
                        f"data section CRC mismatch (file says {record.data_section_crc:#010x}, "
                        f"bytes give {actual:#010x})",
                    )
                )
        yield start, end, record


def summary_crc_ok(data: bytes) -> bool:
    """Whether the summary section matches the footer's CRC (True when the file has none)."""
    if len(data) < 2 * len(MAGIC) + 9 + _FOOTER_TAIL:
        return False
    start, _, crc = struct.unpack("<QQI", data[-len(MAGIC) - _FOOTER_TAIL : -len(MAGIC)])
    if crc == 0 or start == 0:
        return True
    if start > len(data):
        return False
    return zlib.crc32(data[start : len(data) - len(MAGIC) - 4]) == crc


def attachment_crc_ok(raw: bytes) -> bool:
    """Whether an attachment record's bytes (opcode to CRC) match its CRC (True when it has none)."""
    crc = int.from_bytes(raw[-4:], "little")
    return crc == 0 or zlib.crc32(raw[9:-4]) == crc
