"""The on-disk training dataset: one memmapped TensorDict of frames plus a JSON manifest.

Layout of a dataset directory::

    DATASET/
      manifest.json    format version, software version, conversion config, contract config,
                       one record per episode (source log, sha256, rows, scenario, parameters)
      frames/          TensorDict.memmap of every row ([N_frames]), episodes stored contiguously
      .lock            taken while a writer appends

Readers open it with ``TensorDict.load_memmap(DATASET / "frames")`` (what
:class:`BevADDataset` and the replay buffer do), so there is no loader code between the disk and
TorchRL. Appending grows each leaf file in place (tensordict's memmap layout is one raw C-order
file per leaf plus ``meta.json`` with the shapes), so converting more logs never copies the
frames already there. Writes go frames first, then the ``meta.json`` shapes, then the manifest;
an interrupted append leaves extra bytes that the next append truncates.

Splits are views: a split is a list of episodes, and the sampler draws its snippets from those
episodes' rows of the one storage. Nothing is copied (see :mod:`bevad.data.splits`).

Examples:
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     ds = BevADDataset.create(d + "/ds", ConvertConfig(image_height=8, image_width=16))
    ...     (len(ds), ds.manifest["format_version"], ds.config.image_width)
    (0, 1, 16)
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

import bevad
from bevad.config import config_to_dict
from bevad.data.frames import ConvertConfig, validate_rows
from bevad.data.targets import TargetConfig
from bevad.files import file_lock, write_json
from tensordict_specs import ContractConfig, frame_spec
from tensordict_specs import keys as K

log = logging.getLogger(__name__)

__all__ = [
    "AlreadyConvertedError",
    "BevADDataset",
    "DatasetError",
    "EpisodeRecord",
    "FORMAT_VERSION",
    "RowRange",
    "write_rows",
]

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
FRAMES = "frames"


class DatasetError(ValueError):
    """A dataset directory is missing, malformed or incompatible (names the path and the fix)."""


class AlreadyConvertedError(DatasetError):
    """A source log is already in the dataset (matched by sha256)."""


@dataclass
class EpisodeRecord:
    """One converted episode in the manifest.

    Attributes:
        episode: the ``episode`` column value of its rows (0, 1, ... in append order).
        start: first row in ``frames``.
        length: number of rows.
        source: path of the source log as given.
        sha256: hex digest of the source log file.
        scenario / abilities / parameters / map_id / seed: from the log's EpisodeInfo.
        software_version: version of the software that wrote the log.
        converted_by: bevad version that converted it.
        outcome: the expert's result from the log (success, infractions, route completion).
    """

    episode: int
    start: int
    length: int
    source: str
    sha256: str
    scenario: str = ""
    abilities: list[str] = field(default_factory=list)
    parameters: dict[str, Any] = field(default_factory=dict)
    map_id: str = ""
    seed: int = 0
    software_version: str = ""
    converted_by: str = ""
    outcome: dict[str, Any] = field(default_factory=dict)


def _jsonable(value: Any) -> Any:
    """Parameters from the world may hold numpy scalars/arrays: make them JSON."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _config_json(cfg: ConvertConfig) -> dict:
    """The config as it reads back from the manifest (tuples become lists)."""
    return json.loads(json.dumps(config_to_dict(cfg)))


def _leaf_files(root: Path, td: TensorDictBase) -> dict[tuple[str, ...], Path]:
    out = {}
    for key in td.keys(include_nested=True, leaves_only=True):
        key = (key,) if isinstance(key, str) else tuple(key)
        out[key] = root.joinpath(*key[:-1], key[-1] + ".memmap")
    return out


def _set_length(root: Path, length: int) -> None:
    """Rewrite every ``meta.json`` under ``root`` with leading dimension ``length``."""
    for meta_path in root.rglob("meta.json"):
        meta = json.loads(meta_path.read_text())
        for value in meta.values():
            if isinstance(value, dict) and "shape" in value and "dtype" in value:
                value["shape"][0] = length
        meta["shape"][0] = length
        write_json(meta_path, meta)


def _check_layout(root: Path, existing: TensorDictBase, rows: TensorDictBase) -> dict:
    """``rows``' leaf files under ``root``; refuses other keys, dtypes or trailing shapes."""
    ex_keys = set(_leaf_files(root, existing))
    new_files = _leaf_files(root, rows)
    if set(new_files) != ex_keys:
        missing = sorted(".".join(k) for k in ex_keys - set(new_files))
        extra = sorted(".".join(k) for k in set(new_files) - ex_keys)
        raise DatasetError(
            f"rows do not match the dataset's keys (missing {missing}, extra {extra})"
        )
    for key, path in new_files.items():
        a, b = existing.get(key), rows.get(key)
        if a.dtype != b.dtype or a.shape[1:] != b.shape[1:]:
            raise DatasetError(
                f"{'.'.join(key)}: rows are {b.dtype} {list(b.shape[1:])} but the dataset holds "
                f"{a.dtype} {list(a.shape[1:])}; convert into a new --out with these settings"
            )
        if not path.is_file():
            raise DatasetError(f"dataset file {path} is missing; the dataset is damaged")
    return new_files


def _row_bytes(t: torch.Tensor) -> int:
    return math.prod(t.shape[1:]) * t.element_size()


def _grow_memmap(root: Path, existing: TensorDictBase, rows: TensorDictBase) -> None:
    """Append ``rows`` to the memmap at ``root`` in place (``existing`` is its loaded view)."""
    old = existing.batch_size[0]
    new_files = _check_layout(root, existing, rows)
    for key, path in new_files.items():
        a, b = existing.get(key), rows.get(key)
        expected = old * _row_bytes(a)
        with open(path, "r+b") as f:
            f.truncate(expected)  # drop bytes of an interrupted append
            f.seek(expected)
            f.write(b.contiguous().numpy().tobytes())
    _set_length(root, old + rows.batch_size[0])


class BevADDataset:
    """A converted dataset: memmapped frames ``[N]`` and the manifest of their episodes.

    Open an existing one with ``BevADDataset(path)``; make a new one with :meth:`create`.

    Args:
        root: the dataset directory (holding ``manifest.json``).

    Raises:
        DatasetError: if ``root`` is not a dataset or was written by an incompatible version.
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        manifest = self.root / MANIFEST
        if not manifest.is_file():
            raise DatasetError(
                f"{self.root} is not a bevad dataset (no {MANIFEST}); create one with "
                f"`bevad convert LOGS... --out {self.root}`"
            )
        try:
            self.manifest = json.loads(manifest.read_text())
        except json.JSONDecodeError as err:
            raise DatasetError(f"{manifest} is not valid JSON: {err}") from err
        version = self.manifest.get("format_version")
        if version != FORMAT_VERSION:
            raise DatasetError(
                f"{manifest}: format_version {version!r}, this bevad reads {FORMAT_VERSION}; "
                "re-convert the logs"
            )
        self._frames: TensorDictBase | None = None

    # --- creation ---------------------------------------------------------------------------
    @classmethod
    def create(
        cls, root: str | Path, cfg: ConvertConfig, *, exist_ok: bool = False
    ) -> BevADDataset:
        """Make an empty dataset for rows converted with ``cfg`` (or open it if ``exist_ok``).

        Raises:
            DatasetError: ``root`` already holds a dataset (and not ``exist_ok``), holds one made
                with a different config, or is a non-empty directory that is not a dataset.
        """
        root = Path(root)
        if (root / MANIFEST).is_file():
            if not exist_ok:
                raise DatasetError(f"{root} already holds a dataset")
            ds = cls(root)
            ds.check_config(cfg)
            return ds
        if root.exists() and any(root.iterdir()):
            raise DatasetError(f"{root} is a non-empty directory that is not a bevad dataset")
        root.mkdir(parents=True, exist_ok=True)
        write_json(
            root / MANIFEST,
            {
                "format_version": FORMAT_VERSION,
                "software_version": bevad.__version__,
                "config": _config_json(cfg),
                "contract": None,  # set by the first append (camera count comes from the logs)
                "num_frames": 0,
                "episodes": [],
            },
        )
        return cls(root)

    def check_config(self, cfg: ConvertConfig) -> None:
        """Refuse to mix rows converted with another image size or target settings."""
        mine, theirs = self.manifest["config"], _config_json(cfg)
        if mine != theirs:
            diff = sorted(
                f"{k}: dataset {mine.get(k)!r} vs requested {theirs.get(k)!r}"
                for k in set(mine) | set(theirs)
                if mine.get(k) != theirs.get(k)
            )
            raise DatasetError(
                f"{self.root} was converted with other settings ({'; '.join(diff)}); "
                "use the same --height/--width or a new --out"
            )

    # --- reading ----------------------------------------------------------------------------
    @property
    def config(self) -> ConvertConfig:
        """The conversion config recorded in the manifest."""
        raw = dict(self.manifest["config"])
        targets = dict(raw.get("targets", {}))
        if "traffic_light_size" in targets:
            targets["traffic_light_size"] = tuple(targets["traffic_light_size"])
        raw["targets"] = TargetConfig(**targets)
        return ConvertConfig(**raw)

    def contract_config(self) -> ContractConfig:
        """The contract the rows satisfy (camera count from the first converted log)."""
        contract = self.manifest.get("contract")
        if contract is None:
            raise DatasetError(f"{self.root} holds no episodes yet")
        return self.config.contract(int(contract["num_cameras"]))

    def spec(self):
        """Per-frame ``Composite`` spec of the rows (``frame_spec``)."""
        return frame_spec(self.contract_config())

    @property
    def frames(self) -> TensorDictBase:
        """All rows ``[N]``, memory-mapped read-only from ``frames/`` (no data is loaded)."""
        if self._frames is None:
            if not self.manifest["episodes"]:
                raise DatasetError(f"{self.root} holds no episodes yet")
            td = TensorDict.load_memmap(self.root / FRAMES)
            n = int(self.manifest["num_frames"])
            # Rows past the manifest belong to an interrupted append: not part of the dataset.
            self._frames = td if td.batch_size[0] == n else td[:n]
        return self._frames

    def __len__(self) -> int:
        return int(self.manifest["num_frames"])

    @property
    def episodes(self) -> list[EpisodeRecord]:
        """Every episode, in storage order."""
        return [EpisodeRecord(**e) for e in self.manifest["episodes"]]

    def episode(self, index: int) -> TensorDictBase:
        """Rows of one episode as a view (a slice of the memmap, nothing copied)."""
        eps = self.manifest["episodes"]
        if not 0 <= index < len(eps):
            raise DatasetError(f"episode {index} is not in {self.root} (it has {len(eps)})")
        e = eps[index]
        return self.frames[e["start"] : e["start"] + e["length"]]

    def find_source(self, sha256: str) -> EpisodeRecord | None:
        """The episode converted from a log with this sha256, if any."""
        for e in self.manifest["episodes"]:
            if e["sha256"] == sha256:
                return EpisodeRecord(**e)
        return None

    # --- writing ----------------------------------------------------------------------------
    @contextlib.contextmanager
    def lock(self):
        """Exclusive writer lock (a second ``bevad convert`` into the same dataset waits)."""
        with file_lock(self.root / ".lock"):
            yield

    def _reload_manifest(self) -> None:
        self.manifest = json.loads((self.root / MANIFEST).read_text())
        self._frames = None

    def append(self, rows: TensorDictBase, info, *, source: str, sha256: str) -> EpisodeRecord:
        """Add one episode's rows ``[T]`` (from :func:`~bevad.data.frames.episode_to_tensordict`).

        Args:
            rows: the episode's rows; their ``episode`` column is overwritten.
            info: the episode's :class:`~bevad.logs.records.EpisodeInfo`.

        Keyword Args:
            source: the source log path, recorded in the manifest.
            sha256: the source log's hex digest; a digest already present is refused.

        Returns:
            The new :class:`EpisodeRecord`.

        Raises:
            AlreadyConvertedError: the log is already in the dataset.
            DatasetError: the rows' keys, dtypes or shapes do not match the dataset.
        """
        with self.lock():
            self._reload_manifest()
            self._refuse_known(source, sha256)
            n_cam = self._check_cameras(rows, source)
            validate_rows(
                rows,
                self.config.contract(n_cam),
                where=source,
                images=self.config.images == "decoded",
            )
            episode = len(self.manifest["episodes"])
            start = int(self.manifest["num_frames"])
            rows = rows.clone(False)
            rows.set(K.EPISODE, torch.full((rows.batch_size[0],), episode, dtype=torch.int64))
            frames_dir = self.root / FRAMES
            if start == 0:
                if frames_dir.exists():
                    shutil.rmtree(frames_dir)  # leftovers of an interrupted first append
                rows.memmap(frames_dir, num_threads=0, copy_existing=True)
                # every meta.json in the one format (the pool path's first commit writes it so)
                _set_length(frames_dir, int(rows.batch_size[0]))
            else:
                existing = TensorDict.load_memmap(frames_dir)
                if existing.batch_size[0] > start:
                    _set_length(frames_dir, start)
                    existing = TensorDict.load_memmap(frames_dir)
                _grow_memmap(frames_dir, existing, rows)
            record = self._add_record(episode, start, int(rows.batch_size[0]), info, source, sha256)
            self._write_manifest(record, n_cam)
        log.debug("appended %s as episode %d (%d frames)", source, episode, record.length)
        return record

    def _refuse_known(self, source: str, sha256: str) -> None:
        prior = self.find_source(sha256)
        if prior is not None:
            raise AlreadyConvertedError(
                f"{source}: already converted into {self.root} as episode {prior.episode} "
                f"(from {prior.source}, sha256 {sha256[:12]}...); skipped. Remove it from the "
                "input list, or convert into a new --out"
            )

    def _check_cameras(self, rows_or_count, source: str) -> int:
        n_cam = (
            rows_or_count
            if isinstance(rows_or_count, int)
            else int(rows_or_count.get(K.OBS_INTRINSICS).shape[1])
        )
        contract = self.manifest.get("contract")
        if contract is not None and int(contract["num_cameras"]) != n_cam:
            raise DatasetError(
                f"{source}: {n_cam} cameras, but {self.root} holds {contract['num_cameras']}"
            )
        return n_cam

    def _add_record(self, episode, start, length, info, source, sha256) -> EpisodeRecord:
        return EpisodeRecord(
            episode=episode,
            start=start,
            length=length,
            source=str(source),
            sha256=sha256,
            scenario=str(info.scenario),
            abilities=list(info.abilities),
            parameters=_jsonable(dict(info.parameters)),
            map_id=str(info.map_id),
            seed=int(info.seed),
            software_version=str(info.software_version),
            converted_by=bevad.__version__,
            outcome=_jsonable(dict(getattr(info, "outcome", {}) or {})),
        )

    def _write_manifest(self, record: EpisodeRecord, n_cam: int) -> None:
        """The manifest gains ``record`` (the commit point: rows past it are not the dataset's)."""
        self.manifest["episodes"].append(asdict(record))
        self.manifest["num_frames"] = record.start + record.length
        self.manifest["contract"] = {"num_cameras": n_cam}
        self.manifest["software_version"] = bevad.__version__
        write_json(self.root / MANIFEST, self.manifest)
        self._frames = None

    # --- parallel writers: rows written in place by workers, committed here -----------------
    def reserve(self, lengths: Sequence[int], staging: str | Path) -> list[RowRange]:
        """Row ranges after the dataset's rows for episodes of ``lengths`` rows, in order.

        Workers write each range themselves (:func:`write_rows`); :meth:`commit` then makes it
        an episode, in order. Nothing is committed here: rows a worker wrote belong to the
        dataset only once the manifest names them, so a worker or a parent that dies leaves the
        dataset as it was (the next append drops the extra bytes). The caller holds
        :meth:`lock` from here to the last commit and :meth:`finish`.

        Args:
            lengths: rows per episode (from each log's summary).
            staging: a directory for one-row layout templates (when the dataset has no rows
                yet, each worker writes one there and the first commit takes its layout).
        """
        self._reload_manifest()
        start = int(self.manifest["num_frames"])
        episode = len(self.manifest["episodes"])
        frames_dir = self.root / FRAMES
        if start == 0:
            shutil.rmtree(frames_dir, ignore_errors=True)  # leftovers of an interrupted append
            frames_dir.mkdir()
        else:
            self._truncate(start)
        out = []
        for i, n in enumerate(lengths):
            template = str(Path(staging) / f"template_{i}") if start == 0 else None
            out.append(RowRange(str(self.root), int(n), episode + i, template, offset=0))
        offset = start
        for i, r in enumerate(out):
            out[i] = dataclasses.replace(r, offset=offset)
            offset += r.length
        return out

    def commit(self, where: RowRange, length: int, n_cam: int, info, *, source: str, sha256: str):
        """Make the ``length`` rows a worker wrote into ``where`` the next episode.

        Ranges are committed in the order they were reserved. After one that never came (its
        log failed), the rows move down to the end of the dataset and take the next episode
        number, so the rows stay contiguous and the episodes numbered in order.

        Raises:
            AlreadyConvertedError, DatasetError: as :meth:`append` (the rows are then dropped).
        """
        self._refuse_known(source, sha256)
        self._check_cameras(n_cam, source)
        start = int(self.manifest["num_frames"])
        episode = len(self.manifest["episodes"])
        frames_dir = self.root / FRAMES
        if start == 0:
            if where.template is None:
                raise DatasetError(f"{source}: no layout template for the first rows")
            template = Path(where.template)
            for meta in template.rglob("meta.json"):
                target = frames_dir / meta.relative_to(template)
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(meta, target)
        if where.offset != start or where.episode != episode:
            _move_rows(frames_dir, where.offset, start, length, episode)
        _set_length(frames_dir, start + length)
        record = self._add_record(episode, start, length, info, source, sha256)
        self._write_manifest(record, n_cam)
        log.debug("committed %s as episode %d (%d frames)", source, episode, length)
        return record

    def finish(self) -> None:
        """After the last commit: drop rows past the manifest (ranges never committed)."""
        self._reload_manifest()
        if int(self.manifest["num_frames"]) > 0:
            self._truncate(int(self.manifest["num_frames"]))
        else:  # nothing committed: no rows, no layout
            shutil.rmtree(self.root / FRAMES, ignore_errors=True)

    def _truncate(self, length: int) -> None:
        """Leaf files and shapes back to ``length`` rows (what an interrupted write added goes)."""
        frames_dir = self.root / FRAMES
        existing = TensorDict.load_memmap(frames_dir)
        if existing.batch_size[0] != length:
            _set_length(frames_dir, length)
            existing = TensorDict.load_memmap(frames_dir)
        for key, path in _leaf_files(frames_dir, existing).items():
            with open(path, "r+b") as f:
                f.truncate(length * _row_bytes(existing.get(key)))


@dataclass(frozen=True)
class RowRange:
    """Rows ``[offset, offset + length)`` of a dataset's frames that one worker writes, as
    episode ``episode``; ``template``: where it also writes a one-row copy of its rows (the
    layout, for a dataset with no rows yet), else None."""

    root: str
    length: int
    episode: int
    template: str | None
    offset: int = 0


def _episode_key() -> tuple[str, ...]:
    return (K.EPISODE,) if isinstance(K.EPISODE, str) else tuple(K.EPISODE)


def _pwrite(path: Path, data: np.ndarray, offset: int) -> None:
    view = memoryview(np.ascontiguousarray(data)).cast("B")
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        while view:
            n = os.pwrite(fd, view, offset)
            view, offset = view[n:], offset + n
    finally:
        os.close(fd)


def write_rows(rows: TensorDictBase, where: RowRange, *, source: str) -> int:
    """In a worker: check one episode's rows and write them into their reserved range.

    The rows are validated against the dataset's contract, their ``episode`` column set to the
    planned episode, and each leaf written at its offset in the dataset's file (no staging
    copy, nothing pickled back). Nothing is committed: :meth:`BevADDataset.commit` does that.

    Returns:
        The number of cameras of the rows.

    Raises:
        DatasetError: more rows than reserved, or keys/dtypes/shapes unlike the dataset's.
        ContractError: rows that break the contract.
    """
    n = int(rows.batch_size[0])
    if n > where.length:
        raise DatasetError(
            f"{source}: {n} rows, but its summary announced {where.length}; the log is "
            "inconsistent (convert it with --workers 1)"
        )
    ds = BevADDataset(where.root)
    n_cam = int(rows.get(K.OBS_INTRINSICS).shape[1])
    contract = ds.manifest.get("contract")
    if contract is not None and int(contract["num_cameras"]) != n_cam:
        raise DatasetError(
            f"{source}: {n_cam} cameras, but {ds.root} holds {contract['num_cameras']}"
        )
    validate_rows(
        rows, ds.config.contract(n_cam), where=source, images=ds.config.images == "decoded"
    )
    rows = rows.clone(False)
    rows.set(K.EPISODE, torch.full((n,), where.episode, dtype=torch.int64))
    frames_dir = ds.root / FRAMES
    if where.template is None:
        files = _check_layout(frames_dir, TensorDict.load_memmap(frames_dir), rows)
    else:
        rows[:1].memmap(where.template, num_threads=0)
        files = _leaf_files(frames_dir, rows)
    for key, path in files.items():
        leaf = rows.get(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        _pwrite(path, leaf.contiguous().numpy(), where.offset * _row_bytes(leaf))
    return n_cam


def _move_rows(frames_dir: Path, src: int, dst: int, length: int, episode: int) -> None:
    """Rows ``[src, src + length)`` to ``[dst, ...)`` (dst <= src) and their episode number."""
    layout = TensorDict.load_memmap(frames_dir)
    for key, path in _leaf_files(frames_dir, layout).items():
        if src != dst:
            rb = _row_bytes(layout.get(key))
            mm = np.memmap(path, dtype=np.uint8, mode="r+")
            mm[dst * rb : (dst + length) * rb] = mm[src * rb : (src + length) * rb]
            mm.flush()
            del mm
    path = _leaf_files(frames_dir, layout)[_episode_key()]
    _pwrite(path, np.full(length, episode, dtype=np.int64), dst * 8)
