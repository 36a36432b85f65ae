"""How much of a damaged episode log the reader recovers (the damage table in docs/world.md).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_log_damage.py --frames 150

Simulates and logs one built-in world episode with the default writer (128 x 256 x 6 cameras, 1 s
chunks), then damages copies of it: truncation at 10 / 50 / 90 % of the bytes, and one flipped
byte in the middle of the first chunk (the static scene) and of the second (the first second of
frames), the summary intact. For each it prints the frames
written before the damage (frames whose chunk ends before the cut; the flip: none), the frames
``LogReader(path, recover=True)`` reads, the frames it reports lost, and the frames
``bevad convert --recover`` keeps (the longest run of consecutive intact frames).
"""

from __future__ import annotations

import argparse
import logging
import platform
import tempfile
from dataclasses import replace
from pathlib import Path

from mcap.reader import make_reader

from bevad.data.convert import convert_logs
from bevad.data.frames import ConvertConfig
from bevad.logs.reader import LogReader
from bevad.logs.writer import LogWriter
from bevad.world.collect import WorldSource
from bevad.world.render import Renderer
from bevad.world.rig import RigConfig, build_rig


def write_log(path: Path, frames_wanted: int, seed: int, width: int, height: int) -> int:
    cameras = build_rig(RigConfig(width=width, height=height))
    source = WorldSource()
    task = source.plan(1, None, seed, None)[0]
    ep = source.run(task, cameras)
    renderer = Renderer(cameras, ep.scene)
    with LogWriter(path, replace(ep.info, cameras=cameras), ep.map_dict, scene=ep.scene) as w:
        for f in ep.frames:
            f.images = renderer.render_frame(f)
            w.write_frame(f)
            f.images = None
            if w.num_frames >= frames_wanted:
                break
    return w.num_frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--height", type=int, default=128)
    args = ap.parse_args()
    logging.disable(logging.WARNING)  # the reader warns once per damaged log
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        log = d / "episode.mcap"
        n = write_log(log, args.frames, args.seed, args.width, args.height)
        data = log.read_bytes()
        with open(log, "rb") as f:
            chunks = make_reader(f).get_summary().chunk_indexes
        ends = sorted(c.chunk_start_offset + c.chunk_length for c in chunks)
        per_chunk = n / (len(chunks) - 1)  # the first chunk holds the static scene
        print(f"machine: {platform.machine()}; log: {n} frames, {len(data) / 1e6:.2f} MB, ")
        print(f"{len(chunks)} chunks ({per_chunk:.1f} frames each), {args.width}x{args.height}")
        cases = []
        for frac in (0.1, 0.5, 0.9):
            cut = int(len(data) * frac)
            whole = max(sum(1 for e in ends if e <= cut) - 1, 0)
            written = min(n, round(whole * per_chunk))
            cases.append((f"truncated at {frac:.0%}", data[:cut], written))
        for k, what in ((0, "chunk 1 (static scene)"), (1, "chunk 2 (frames 0-9)")):
            flipped = bytearray(data)
            flipped[chunks[k].chunk_start_offset + chunks[k].chunk_length // 2] ^= 0xFF
            cases.append((f"one byte flipped in {what}", bytes(flipped), 0))
        print(
            "| damage | frames written before the damage | recovered by LogReader(recover=True) "
            "| reported lost | kept by `bevad convert --recover` |"
        )
        print("|---|---|---|---|---|")
        for i, (name, blob, written) in enumerate(cases):
            path = d / f"damaged_{i}.mcap"
            path.write_bytes(blob)
            reader = LogReader(path, recover=True, decode_images=False)
            lost = len(reader.lost_frames)
            tail = "" if reader.num_frames is not None else " + the unknown tail"
            report = convert_logs(
                [path],
                d / f"ds_{i}",
                ConvertConfig(image_height=args.height // 2, image_width=args.width // 2),
                progress=False,
                recover=True,
            )
            print(
                f"| {name} | {written} of {n} | {reader.num_recovered} | {lost}{tail} | "
                f"{report.frames} |"
            )


if __name__ == "__main__":
    main()
