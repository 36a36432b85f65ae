"""Submissions: NAVSIM's pickle (``pdms.md`` 5.4), JSON, and parquet (pyarrow) or CSV.

All readers return ``{token: [T, 3] float64 poses}``. The pickle is read with
:mod:`navsim_adapter.safe_pickle`, so opening someone else's file cannot run code or allocate
what it does not carry; it is written so the official devkit reads it
(``navsim.common.dataclasses.Trajectory`` objects).

What makes the whole file unusable raises :class:`SubmissionError` (``bevad score`` exits 2): an
empty, truncated or garbage file, a wrong structure, no plans at all, or poses that are not
numbers. A plan of the wrong shape (no headings, 5 poses) or with NaN / absurd coordinates is
returned as it is, and the scorer makes only its scene invalid (``pdms.check_plan``).

Examples:
    >>> import numpy as np, tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> plans = {"a1b2": np.zeros((8, 3))}
    >>> for name in ("sub.pkl", "sub.json", "sub.csv"):
    ...     _ = write_submission(d / name, plans)
    ...     assert read_submission(d / name)["a1b2"].shape == (8, 3)
"""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from navsim_adapter import safe_pickle
from navsim_adapter.safe_pickle import Trajectory, TrajectorySampling

__all__ = ["SubmissionError", "read_submission", "write_submission"]

FORMATS = (".pkl", ".json", ".csv", ".parquet")
_META = ("team_name", "authors", "email", "institution", "country / region")


class SubmissionError(ValueError):
    """A submission file that cannot be read (format, structure, a bad entry)."""


#: more numbers than any plan holds (NAVSIM: 8 x 3); a bound before numpy sizes nested lists.
_MAX_POSE_VALUES = 4096


def _flat_numbers(poses) -> bool:
    """Whether ``poses`` is a list of rows of plain numbers (not nested references that numpy
    would expand: a 30-byte pickle can name a list of itself 8^30 times)."""
    rows = 0
    for row in poses:
        items = row if isinstance(row, (list, tuple)) else [row]
        rows += len(items)
        if rows > _MAX_POSE_VALUES:
            return False
        if not all(
            isinstance(v, (int, float, np.number)) and not isinstance(v, bool) for v in items
        ):
            return False
    return True


def _poses(token: str, value, path: Path) -> np.ndarray:
    """The poses of one plan as float64 (any shape: the scorer judges the shape)."""
    poses = getattr(value, "poses", value)
    if isinstance(poses, np.ndarray):
        ok = not poses.dtype.hasobject and poses.size <= _MAX_POSE_VALUES
    else:
        ok = isinstance(poses, (list, tuple)) and _flat_numbers(poses)
    if ok:
        try:
            return np.asarray(poses, dtype=np.float64)
        except (TypeError, ValueError):
            pass
    raise SubmissionError(
        f"{path}: token {token!r} has poses that are not a [T, 3] table of numbers "
        f"(got {type(poses).__name__}); expected (x, y, heading) rows"
    )


def _load_pickle(path: Path):
    if path.stat().st_size == 0:
        raise SubmissionError(f"{path}: the file is empty (not a submission pickle)")
    try:
        return safe_pickle.load(path)
    except safe_pickle.UnsafePickleError as err:
        raise SubmissionError(f"{path}: refused: {err}") from None
    except MemoryError:
        raise SubmissionError(f"{path}: unpickling it needs more memory than there is") from None
    except Exception as err:  # truncated or garbage bytes raise many types (EOFError, ...)
        raise SubmissionError(
            f"{path}: not a readable submission pickle ({type(err).__name__}: {err})"
        ) from None


def _fmt(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise SubmissionError(f"{path}: unknown submission format {suffix!r}; use one of {FORMATS}")
    return suffix


def write_submission(
    path: str | Path, plans: Mapping[str, np.ndarray], metadata: Mapping[str, str] | None = None
) -> Path:
    """Write ``{token: [8, 3] poses}`` as ``.pkl`` (NAVSIM), ``.json``, ``.csv`` or ``.parquet``."""
    path = Path(path)
    fmt = _fmt(path)
    meta = {k: str((metadata or {}).get(k, "")) for k in _META}
    if fmt == ".pkl":
        sampling = TrajectorySampling()
        preds = {tok: Trajectory(np.asarray(p, np.float32), sampling) for tok, p in plans.items()}
        return safe_pickle.dump({**meta, "predictions": [preds]}, path)
    if fmt == ".json":
        body = {**meta, "predictions": {tok: np.asarray(p).tolist() for tok, p in plans.items()}}
        path.write_text(json.dumps(body))
        return path
    rows = [
        (tok, i, float(x), float(y), float(h))
        for tok, p in plans.items()
        for i, (x, y, h) in enumerate(np.asarray(p, dtype=np.float64))
    ]
    if fmt == ".parquet":
        pa, pq = _pyarrow(path)
        cols = list(zip(*rows, strict=True)) if rows else [[]] * 5
        table = pa.table(dict(zip(("token", "pose_index", "x", "y", "heading"), cols, strict=True)))
        pq.write_table(table, path)
        return path
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["token", "pose_index", "x", "y", "heading"])
        w.writerows(rows)
    return path


def _pyarrow(path: Path):
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise SubmissionError(
            f"{path}: parquet needs pyarrow (pip install pyarrow); or use .csv / .json"
        ) from None
    return pa, pq


def read_submission(path: str | Path) -> dict[str, np.ndarray]:
    """Read a submission in any supported format -> ``{token: [T, 3] poses}``.

    Raises:
        FileNotFoundError: the file is missing.
        SubmissionError: the format or structure is wrong, the file is empty or unreadable, or
            it holds no plans (names the file and the entry).
    """
    path = Path(path)
    fmt = _fmt(path)
    if not path.is_file():
        raise FileNotFoundError(f"submission not found: {path}")
    plans = _read(path, fmt)
    if not plans:
        raise SubmissionError(f"{path}: the submission holds no plans (no tokens)")
    return plans


def _read(path: Path, fmt: str) -> dict[str, np.ndarray]:
    if fmt == ".pkl":
        data = _load_pickle(path)
        preds = data.get("predictions") if isinstance(data, dict) else None
        if isinstance(preds, dict):  # a bare {token: Trajectory}
            preds = [preds]
        if not isinstance(preds, list) or not preds or not all(isinstance(p, dict) for p in preds):
            raise SubmissionError(
                f"{path}: expected a dict with 'predictions': [{{token: Trajectory}}, ...] (NAVSIM v1.1)"
            )
        if len(preds) > 1:
            raise SubmissionError(
                f"{path}: {len(preds)} seeds in 'predictions'; score one seed at a time (as NAVSIM's "
                "run_pdm_score_from_submission does)"
            )
        return {str(tok): _poses(tok, v, path) for tok, v in preds[0].items()}
    if fmt == ".json":
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise SubmissionError(f"{path}: not valid JSON ({err})") from None
        preds = data.get("predictions") if isinstance(data, dict) else None
        if not isinstance(preds, dict):
            raise SubmissionError(
                f"{path}: expected {{'predictions': {{token: [[x, y, heading], ...]}}}}"
            )
        return {str(tok): _poses(tok, v, path) for tok, v in preds.items()}
    if fmt == ".parquet":
        pa, pq = _pyarrow(path)
        table = pq.read_table(path).to_pydict()
        rows = zip(
            table["token"],
            table["pose_index"],
            table["x"],
            table["y"],
            table["heading"],
            strict=True,
        )
    else:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            need = {"token", "pose_index", "x", "y", "heading"}
            if not need <= set(reader.fieldnames or []):
                raise SubmissionError(
                    f"{path}: CSV needs columns {sorted(need)}, got {reader.fieldnames}"
                )
            rows = [(r["token"], r["pose_index"], r["x"], r["y"], r["heading"]) for r in reader]
    grouped: dict[str, dict[int, tuple[float, float, float]]] = {}
    for tok, i, x, y, h in rows:
        try:
            grouped.setdefault(str(tok), {})[int(i)] = (float(x), float(y), float(h))
        except ValueError as err:
            raise SubmissionError(f"{path}: token {tok!r} row {i!r}: {err}") from None
    return {tok: np.array([p[i] for i in sorted(p)]) for tok, p in grouped.items()}
