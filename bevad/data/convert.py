"""``bevad convert``: MCAP logs -> the memmapped training dataset, in parallel, appendable.

    bevad convert logs/*.mcap --out data/train --workers 2
    bevad convert logs/ --out data/train --height 128 --width 256

Each log is read (:class:`bevad.logs.reader.LogReader`), its JPEGs decoded and resized once, its
targets computed from the logged future (:func:`bevad.data.frames.episode_to_tensordict`), and
the rows appended to the dataset (:class:`bevad.data.dataset.BevADDataset`). The manifest records
every source log with its sha256, the conversion config and the software version.

* Converting more logs into an existing dataset appends them; a log whose sha256 is already there
  (or that appears twice in the input) is refused with a message naming the earlier episode, and
  the other logs still convert.
* A log that cannot be read (corrupt, truncated, not MCAP) is reported and skipped; the rest
  convert. The command exits with status 1 when any log was skipped, 0 otherwise.
* ``--recover`` converts what is intact of a damaged or cut log instead of skipping it
  (:class:`bevad.logs.reader.LogReader` with ``recover=True``): the longest run of consecutive
  intact frames becomes the episode (training targets come from the logged future, so a gap
  cannot be bridged), and the report names the frames kept and lost. It still exits with 1.
* ``--images mcap`` stores every column but the images and decodes the JPEGs from the source
  logs at sampling time (for data too large to decode up front); the logs must stay in place.
* ``--workers N`` decodes N logs at a time in a process pool. Each worker writes its log's rows
  straight into the dataset, into a range reserved from the frame count in the log's summary;
  the parent only commits the manifest, in input order, so the dataset is byte for byte the one
  a single worker makes. Rows are the dataset's only once the manifest names them: a worker or
  a parent that dies leaves no half-committed episode, and a dying worker costs only its own
  log (the logs in flight beside it are converted again, :func:`bevad.pools.run_jobs`). (A
  custom ``read`` or ``--recover``, where the count is not known up front, stages each log's rows
  and the parent appends them.)
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from tensordict import TensorDict
from tqdm.auto import tqdm

from bevad.data.dataset import (
    AlreadyConvertedError,
    BevADDataset,
    DatasetError,
    EpisodeRecord,
    RowRange,
    write_rows,
)
from bevad.data.frames import ConvertConfig, episode_to_tensordict
from bevad.data.targets import TargetConfig
from bevad.logs.reader import skip_message
from bevad.pools import run_jobs, worker_context

log = logging.getLogger(__name__)

__all__ = ["ConvertReport", "convert_logs", "expand_inputs", "read_mcap_episode", "sha256_file"]

#: ``read(path) -> (EpisodeInfo, list[Frame])`` or ``(info, frames, note)`` where ``note`` says
#: what a recovering read left out; the default reads MCAP logs.
ReadFn = Callable[[str], tuple]


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def read_mcap_episode(path: str, decode_images: bool = True, recover: bool = False) -> tuple:
    """``(EpisodeInfo, list[Frame], note)`` of one MCAP log, images decoded (RGB uint8) if asked.

    With ``recover`` a damaged or cut log gives its longest run of consecutive intact frames, and
    ``note`` says which frames were kept and which lost (None for a complete log).
    """
    from bevad.logs.reader import LogError, LogReader

    reader = LogReader(path, decode_images=decode_images, recover=recover)
    if reader.complete:
        return reader.info, list(reader.frames()), None
    frames = list(reader.frames())
    runs: list[list] = []
    for f in frames:
        if runs and f.index == runs[-1][-1].index + 1:
            runs[-1].append(f)
        else:
            runs.append([f])
    if not runs:
        raise LogError(f"{path}: no intact frame to recover ({reader.describe_lost()})")
    best = max(runs, key=len)
    total = reader.num_frames
    note = (
        f"recovered frames {best[0].index}-{best[-1].index} ({len(best)} of "
        f"{total if total is not None else 'an unknown number of'} frames; "
        f"lost {reader.describe_lost()}"
        + (
            f"; {len(frames) - len(best)} intact frame(s) outside the longest run left out"
            if len(runs) > 1
            else ""
        )
        + ")"
    )
    return reader.info, best, note


def expand_inputs(inputs: Iterable[str | Path]) -> list[Path]:
    """Files as given, directories expanded to their ``*.mcap`` files (sorted).

    Raises:
        FileNotFoundError: an input does not exist, or a directory holds no ``.mcap`` file.
    """
    out: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise FileNotFoundError(f"{p}: directory holds no .mcap logs")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such log file or directory")
    return out


@dataclass
class ConvertReport:
    """What a conversion did: converted episodes, refused duplicates, failed logs."""

    converted: list[EpisodeRecord] = field(default_factory=list)
    refused: list[tuple[str, str]] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)
    recovered: list[tuple[str, str]] = field(default_factory=list)
    frames: int = 0
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.refused and not self.failed and not self.recovered

    def summary(self) -> str:
        rate = self.frames / self.seconds if self.seconds > 0 else 0.0
        lines = [
            f"converted {len(self.converted)} log(s), {self.frames} frames in {self.seconds:.1f} s "
            f"({rate:.1f} frames/s); refused {len(self.refused)}; failed {len(self.failed)}"
            + (f"; recovered {len(self.recovered)}" if self.recovered else "")
        ]
        lines += [f"  recovered {p}: {m}" for p, m in self.recovered]
        lines += [f"  refused {p}: {m}" for p, m in self.refused]
        lines += [f"  failed  {p}: {m}" for p, m in self.failed]
        return "\n".join(lines)


def _convert_one(path: str, cfg: ConvertConfig, read: ReadFn) -> tuple:
    """``(info, rows, note)`` of one log (``note``: what a recovering read left out, or None)."""
    info, frames, *note = read(path)
    return info, episode_to_tensordict(info, frames, cfg), (note[0] if note else None)


def planned_frames(path: str | Path) -> int | None:
    """Frames a complete log announces in its summary, None when it cannot tell (cheap: the
    footer, the summary and the one metadata record they index, no chunk is decompressed)."""
    from mcap.reader import make_reader

    from bevad.logs import schema as S

    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            if reader.get_summary() is None:
                return None
            for m in reader.iter_metadata():
                if m.name == S.METADATA_OUTCOME:
                    return int(m.metadata["num_frames"])
    except Exception:  # damaged or not MCAP: the conversion itself reports why
        return None
    return None


def _write_worker(path: str, cfg: ConvertConfig, read: ReadFn, where: RowRange) -> tuple:
    """Pool worker: one log into its reserved rows of the dataset (the parent only commits).
    Returns ``(path, info, rows, cameras, note, error)``."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        info, rows, note = _convert_one(path, cfg, read)
        n_cam = write_rows(rows, where, source=path)
        return path, info, int(rows.batch_size[0]), n_cam, note, None
    except Exception as err:  # any reader/decoder failure is reported per log
        return path, None, 0, 0, None, f"{type(err).__name__}: {err}"


def _stage_worker(path: str, cfg: ConvertConfig, read: ReadFn, stage: str) -> tuple:
    """Pool worker: one log into a staged memmap. Returns ``(path, info, dir, note, error)``."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        info, rows, note = _convert_one(path, cfg, read)
        rows.memmap(stage, num_threads=0)
        return path, info, stage, note, None
    except Exception as err:  # any reader/decoder failure is reported per log
        return path, None, None, None, f"{type(err).__name__}: {err}"


def convert_logs(
    inputs: Sequence[str | Path],
    out: str | Path,
    cfg: ConvertConfig | None = None,
    *,
    workers: int = 1,
    read: ReadFn | None = None,
    progress: bool = True,
    start_method: str | None = None,
    recover: bool = False,
) -> ConvertReport:
    """Convert logs into the dataset at ``out`` (created, or appended to).

    Args:
        inputs: log files (directories are expanded to their ``*.mcap``).
        out: the dataset directory.
        cfg: image size and target settings; an existing dataset must have been made with the
            same (default :class:`ConvertConfig`).

    Keyword Args:
        workers: logs decoded at a time (a process pool when > 1).
        read: ``read(path) -> (EpisodeInfo, list[Frame])``; must be importable for workers > 1.
            Default: :func:`read_mcap_episode` (without image decoding for ``images="mcap"``).
        progress: show a tqdm bar.
        start_method: multiprocessing start method of the pool. By default workers are forked
            when no native thread runs here (:func:`bevad.pools.worker_context`), else they
            come from a forkserver that imported torch once; ``"spawn"`` imports it in each.
        recover: convert the intact part of damaged or cut logs (the default reader only; see
            :func:`read_mcap_episode`); each is listed in ``report.recovered``.

    Returns:
        A :class:`ConvertReport`.

    Raises:
        DatasetError: ``out`` is not a dataset, or one converted with other settings.
        ValueError: ``workers`` < 1.
    """
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    cfg = cfg or ConvertConfig()
    default_read = read is None
    if read is None:
        read = partial(read_mcap_episode, decode_images=cfg.images == "decoded", recover=recover)
    # Absolute sources: an images="mcap" dataset reopens them at sampling time.
    paths = [p.resolve() for p in expand_inputs(inputs)]
    ds = BevADDataset.create(out, cfg, exist_ok=True)
    report = ConvertReport()
    t0 = time.perf_counter()

    todo: list[tuple[str, str]] = []
    seen: dict[str, str] = {}
    for p in paths:
        try:
            digest = sha256_file(p)
        except OSError as err:
            report.failed.append((str(p), f"cannot read: {err}"))
            continue
        prior = ds.find_source(digest)
        if prior is not None:
            report.refused.append(
                (str(p), f"already converted as episode {prior.episode} (from {prior.source})")
            )
        elif digest in seen:
            report.refused.append((str(p), f"same content as {seen[digest]} in this call"))
        else:
            seen[digest] = str(p)
            todo.append((str(p), digest))

    def _append(path: str, digest: str, info, rows, note) -> None:
        try:
            rec = ds.append(rows, info, source=path, sha256=digest)
        except AlreadyConvertedError as err:  # another process appended it meanwhile
            report.refused.append((path, str(err)))
            return
        _converted(report, path, rec, note)

    bar = tqdm(total=len(todo), desc="convert", unit="log", disable=not progress)
    in_place = default_read and not recover and workers > 1 and len(todo) > 1
    if in_place:
        _convert_in_place(ds, todo, cfg, read, workers, start_method, report, bar)
    elif workers == 1 or len(todo) <= 1:
        for path, digest in todo:
            try:
                info, rows, note = _convert_one(path, cfg, read)
            except Exception as err:  # report and go on with the next log
                report.failed.append((path, f"{type(err).__name__}: {err}"))
                log.warning(skip_message(path, err))
            else:
                _append(path, digest, info, rows, note)
            bar.update(1)
    else:
        staging = Path(out) / ".staging"
        staging.mkdir(exist_ok=True)
        digests = dict(todo)
        try:
            ctx = worker_context(["bevad.data.convert"], start_method)
            jobs = [(path, cfg, read, str(staging / digest)) for path, digest in todo]
            for i, result in run_jobs(_stage_worker, jobs, workers=workers, context=ctx):
                if isinstance(result, BaseException):  # its worker died (e.g. out of memory)
                    result = (todo[i][0], None, None, None, _worker_failed(result))
                path, info, stage, note, error = result
                if error is not None:
                    _skipped(report, path, error)
                else:
                    rows = TensorDict.load_memmap(stage)
                    _append(path, digests[path], info, rows, note)
                    shutil.rmtree(stage, ignore_errors=True)
                bar.update(1)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    bar.close()
    # Keep episodes in input order in the report (pool results arrive out of order).
    order = {p: i for i, (p, _) in enumerate(todo)}
    report.converted.sort(key=lambda r: order.get(r.source, 0))
    report.seconds = time.perf_counter() - t0
    return report


def _convert_in_place(ds, todo, cfg, read, workers, start_method, report, bar) -> None:
    """The pool path for MCAP logs: each log's rows go straight into a range of the dataset
    reserved from its summary's frame count (:meth:`BevADDataset.reserve`); the parent commits
    them in input order, so the dataset equals a one-worker conversion byte for byte. The
    dataset is locked for the whole run."""
    staging = ds.root / ".staging"
    with ds.lock():
        ds._reload_manifest()
        kept = []
        for path, digest in todo:  # another process may have converted some meanwhile
            try:
                ds._refuse_known(path, digest)
            except AlreadyConvertedError as err:
                report.refused.append((path, str(err)))
                bar.update(1)
            else:
                kept.append((path, digest))
        # a log without a readable summary gets no rows: reading it fails as with one worker
        lengths = [planned_frames(path) or 0 for path, _ in kept]
        staging.mkdir(exist_ok=True)
        try:
            ranges = ds.reserve(lengths, staging)
            ctx = worker_context(["bevad.data.convert"], start_method)
            done: dict[int, tuple] = {}
            nxt = 0
            jobs = [(path, cfg, read, where) for (path, _), where in zip(kept, ranges, strict=True)]
            for i, result in run_jobs(_write_worker, jobs, workers=workers, context=ctx):
                if isinstance(result, BaseException):  # its worker died (e.g. out of memory)
                    result = (kept[i][0], None, 0, 0, None, _worker_failed(result))
                done[i] = result
                bar.update(1)
                while nxt in done:  # commit in input order as far as the logs are done
                    _commit(ds, ranges[nxt], kept[nxt][1], done.pop(nxt), report)
                    nxt += 1
        finally:
            ds.finish()
            shutil.rmtree(staging, ignore_errors=True)


def _skipped(report: ConvertReport, path: str, error: str) -> None:
    """Book one log a worker could not convert (it is reported and the others go on)."""
    report.failed.append((path, error))
    log.warning("skipping %s: %s", path, error)


def _worker_failed(err: BaseException) -> str:
    return f"worker failed: {type(err).__name__}: {err}"


def _converted(report: ConvertReport, path: str, rec, note: str | None) -> None:
    """Book one converted log (and what was recovered of it) in the report."""
    if note is not None:
        report.recovered.append((path, note))
        log.warning("%s: %s", path, note)
    report.converted.append(rec)
    report.frames += rec.length


def _commit(ds, where, digest: str, result: tuple, report: ConvertReport) -> None:
    path, info, length, n_cam, note, error = result
    if error is not None:
        _skipped(report, path, error)
        return
    try:
        rec = ds.commit(where, length, n_cam, info, source=path, sha256=digest)
    except AlreadyConvertedError as err:
        report.refused.append((path, str(err)))
        return
    except DatasetError as err:
        report.failed.append((path, str(err)))
        return
    _converted(report, path, rec, note)


def _check_out_dir(out: Path) -> None:
    """``--out`` must be a directory or creatable as one (not a file, not under a file)."""
    for path in (out, *out.parents):
        if path.exists():
            if not path.is_dir():
                where = "is a file" if path == out else f"is under {path}, which is a file"
                raise ValueError(
                    f"--out {out} {where}; give a dataset directory (new or made by bevad convert)"
                )
            return


def run(args: argparse.Namespace) -> int:
    _check_out_dir(Path(args.out))
    cfg = ConvertConfig(
        image_height=args.height, image_width=args.width, images=args.images, targets=TargetConfig()
    )
    report = convert_logs(
        args.logs,
        args.out,
        cfg,
        workers=args.workers,
        progress=not args.quiet,
        recover=args.recover,
    )
    print(report.summary(), file=sys.stdout if report.ok else sys.stderr)
    print(f"dataset: {args.out} ({len(BevADDataset(args.out))} frames)")
    return 0 if report.ok else 1


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "convert",
        help="convert MCAP logs into a memmapped training dataset (appends; refuses duplicates)",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    p.add_argument("logs", nargs="+", help="MCAP log files or directories of them")
    p.add_argument("--out", required=True, help="dataset directory (created or appended to)")
    p.add_argument("--height", type=int, default=128, help="stored image height (default 128)")
    p.add_argument("--width", type=int, default=256, help="stored image width (default 256)")
    p.add_argument("--workers", type=int, default=1, help="logs converted in parallel (default 1)")
    p.add_argument(
        "--images",
        choices=("decoded", "mcap"),
        default="decoded",
        help="store decoded images (default) or decode them from the logs at sampling time",
    )
    p.add_argument(
        "--recover",
        action="store_true",
        help="convert the intact frames of damaged or cut logs instead of skipping them",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
