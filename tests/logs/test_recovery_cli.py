"""Recovery end to end: ``bevad convert --recover`` and ``score --scenes`` skipping bad logs."""

import logging

import numpy as np
import pytest
from mcap.reader import make_reader

from bevad.cli import main
from bevad.data.dataset import BevADDataset
from bevad.logs.reader import LogReader
from bevad.logs.writer import write_episode
from bevad.world.testing import synthetic_episode

N = 120


@pytest.fixture(scope="module")
def long_log(tmp_path_factory):
    """120 frames with noise images (render-free, so the test stays fast)."""
    info, frames = synthetic_episode(num_frames=N, width=48, height=24, render=False)
    rng = np.random.default_rng(0)
    for f in frames:
        f.images = rng.integers(0, 255, (6, 24, 48, 3), dtype=np.uint8)
    path = tmp_path_factory.mktemp("logs") / "long.mcap"
    return write_episode(path, info, frames, {"lanes": []})


def test_120_frame_log_chunks_crc_colour_map(long_log):
    with open(long_log, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        data_end_crc = None
    assert len(summary.chunk_indexes) >= 6
    assert "/map/marker" in topics
    from mcap.records import DataEnd
    from mcap.stream_reader import StreamReader

    with open(long_log, "rb") as f:
        data_end_crc = next(
            r.data_section_crc for r in StreamReader(f).records if isinstance(r, DataEnd)
        )
    assert data_end_crc != 0
    reader = LogReader(long_log)
    assert reader.jpeg_sampling == "444" and reader.complete


def test_convert_recover_gives_a_third_of_a_half_cut_log(long_log, tmp_path, capsys):
    cut = tmp_path / "half.mcap"
    cut.write_bytes(long_log.read_bytes()[: long_log.stat().st_size // 2])
    args = ["convert", str(cut), "--height", "24", "--width", "48", "--quiet"]
    assert main([*args, "--out", str(tmp_path / "strict")]) == 1
    assert f"failed  {cut}: LogTruncatedError" in capsys.readouterr().err
    assert main([*args, "--out", str(tmp_path / "ds"), "--recover"]) == 1  # partial: still 1
    err = capsys.readouterr().err
    assert f"recovered {cut}: recovered frames 0-" in err and "end of the file is lost" in err
    ds = BevADDataset(tmp_path / "ds")
    assert len(ds) >= N // 3
    assert ds.episodes[0].length == len(ds)


def test_convert_recover_keeps_the_longest_intact_run(long_log, tmp_path, capsys):
    with open(long_log, "rb") as f:
        c = make_reader(f).get_summary().chunk_indexes[4]  # after the static chunk: frames 30-39
    data = bytearray(long_log.read_bytes())
    data[c.chunk_start_offset + c.chunk_length // 2] ^= 0xFF
    bad = tmp_path / "hole.mcap"
    bad.write_bytes(bytes(data))
    args = ["convert", str(bad), "--out", str(tmp_path / "ds"), "--height", "24", "--width", "48"]
    assert main([*args, "--quiet", "--recover"]) == 1
    err = capsys.readouterr().err
    assert "recovered frames 40-119 (80 of 120 frames; lost 10 (30-39)" in err
    assert "30 intact frame(s) outside the longest run left out" in err
    assert len(BevADDataset(tmp_path / "ds")) == 80


def test_score_scenes_skips_a_bad_log_with_converts_message(long_log, tmp_path, caplog, capsys):
    from navsim_adapter.scene_io import load_scenes

    cut = tmp_path / "cut.mcap"
    cut.write_bytes(long_log.read_bytes()[:5000])
    with caplog.at_level(logging.WARNING):
        assert load_scenes([cut]) == []
    scenes_msg = next(r.getMessage() for r in caplog.records if "skipping" in r.getMessage())
    main(["convert", str(cut), "--out", str(tmp_path / "ds"), "--quiet"])
    convert_line = next(
        line for line in capsys.readouterr().err.splitlines() if line.startswith("  failed")
    )
    reason = convert_line.split(f"{cut}: ", 1)[1]
    assert scenes_msg == f"skipping {cut}: {reason}"
