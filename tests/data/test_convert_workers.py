"""``bevad convert --workers N`` writes rows in place (issue 19): workers fill ranges reserved from
each log's summary, the parent commits them in input order. The dataset is byte for byte the
one-worker dataset, and a worker that dies leaves no half-committed rows."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from bevad.data.convert import convert_logs, planned_frames
from bevad.data.dataset import BevADDataset
from bevad.data.frames import ConvertConfig
from bevad.logs.writer import write_episode
from bevad.world.testing import synthetic_episode

CFG = ConvertConfig(image_height=16, image_width=32)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    paths = []
    for seed, n in enumerate((9, 12, 7, 10)):
        info, frames = synthetic_episode(num_frames=n, width=64, height=32, seed=seed)
        paths.append(write_episode(d / f"ep{seed}.mcap", info, frames, {}))
    cut = d / "cut.mcap"
    cut.write_bytes(paths[1].read_bytes()[: paths[1].stat().st_size // 2])
    return paths, cut


def _files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != ".lock"
    }


def test_planned_frames_reads_the_summary(logs):
    (a, b, *_), cut = logs
    assert (planned_frames(a), planned_frames(b), planned_frames(cut)) == (9, 12, None)


@pytest.mark.slow
def test_pool_writes_in_place_the_one_worker_dataset(logs, tmp_path):
    """A failed log in the middle (its range is dropped, the later rows move down), then a
    second call that appends to the dataset: both byte-identical to one worker's."""
    (a, b, c, d), cut = logs
    kw = dict(progress=False)
    first, second = [a, cut, b, c], [d, a]  # a again: refused
    for workers, out in ((1, tmp_path / "one"), (2, tmp_path / "two")):
        report = convert_logs(first, out, CFG, workers=workers, **kw)
        assert [Path(e.source) for e in report.converted] == [a, b, c]
        assert [Path(p) for p, _ in report.failed] == [cut]
        report = convert_logs(second, out, CFG, workers=workers, **kw)
        assert [Path(e.source) for e in report.converted] == [d]
        assert [Path(p) for p, _ in report.refused] == [a]
    one, two = _files(tmp_path / "one"), _files(tmp_path / "two")
    assert one == two and any(k.endswith(".memmap") for k in one)
    ds = BevADDataset(tmp_path / "two")
    assert [e.length for e in ds.episodes] == [9, 12, 7, 10] and len(ds) == 38
    assert ds.frames["episode"].tolist() == [0] * 9 + [1] * 12 + [2] * 7 + [3] * 10
    assert not (tmp_path / "two" / ".staging").exists()


_DIE = textwrap.dedent(
    """
    import os, sys
    from pathlib import Path
    import bevad.data.convert as C
    from bevad.data.dataset import BevADDataset
    from bevad.data.frames import ConvertConfig

    logs = [Path(p) for p in sys.argv[1:5]]
    out = Path(sys.argv[5])
    real = C.write_rows

    def dying(rows, where, *, source):
        n = real(rows, where, source=source)  # the rows are in the file...
        if Path(source).name == logs[1].name:
            os._exit(13)  # ...and the worker is gone before the parent hears of them
        return n

    C.write_rows = dying  # the forked workers inherit it
    cfg = ConvertConfig(image_height=16, image_width=32)
    report = C.convert_logs(logs, out, cfg, workers=2, progress=False, start_method="fork")
    failed = sorted(Path(p).name for p, e in report.failed if "worker failed" in e)
    assert logs[1].name in failed, report.summary()
    ds = BevADDataset(out)
    names = [Path(e.source).name for e in ds.episodes]
    assert logs[1].name not in names
    # rows past the manifest were cut: every leaf file holds exactly the committed rows
    n = len(ds)
    for leaf in (out / "frames").rglob("*.memmap"):
        meta_rows = ds.frames.get(tuple(leaf.relative_to(out / "frames").with_suffix("").parts))
        assert leaf.stat().st_size == n * meta_rows[0].numel() * meta_rows.element_size(), leaf
    print(" ".join(names))
    """
)


@pytest.mark.slow
def test_a_dead_worker_leaves_no_half_committed_rows(logs, tmp_path):
    """A worker killed after writing its rows (os._exit): its log is reported failed, the
    others (also those in flight when it died) are committed, the dataset holds only whole
    committed episodes, equal to one worker converting just those, and a rerun converts the
    rest."""
    (a, b, c, d), _ = logs
    out = tmp_path / "ds"
    env = dict(os.environ, OMP_NUM_THREADS="1")  # no native thread: fork is safe
    proc = subprocess.run(
        [sys.executable, "-c", _DIE, str(a), str(b), str(c), str(d), str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    kept = proc.stdout.split()
    # the logs in flight beside the dying one were converted again: only its own is lost
    assert kept == [a.name, c.name, d.name]
    by_name = {p.name: p for p in (a, b, c, d)}
    ref = tmp_path / "ref"
    convert_logs([by_name[k] for k in kept], ref, CFG, progress=False)
    assert _files(out) == _files(ref)
    rerun = convert_logs([a, b, c, d], out, CFG, workers=2, progress=False)
    assert sorted(Path(e.source).name for e in rerun.converted) == sorted(
        {a.name, b.name, c.name, d.name} - set(kept)
    )
    assert len(BevADDataset(out)) == 38
