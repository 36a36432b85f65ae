"""Fan-out scoring: chunks of scenes over a process pool (default) or Ray, plus result files.

Workers are forked, so they see the scenes without pickling them; each chunk plans (when a
planner is given) and scores its scenes in one vectorised :func:`~navsim_adapter.pdms.score_batch`
call. Chunks are formed per log so EPDMS's extended comfort finds the previous frame.
:func:`score_logs` reads and scores each world log in the same worker instead (``bevad score
--workers N`` on logs): only the rows come back, the same rows.

Examples:
    >>> from navsim_adapter.testing import straight_scene
    >>> from navsim_adapter.baselines import ConstantVelocityPlanner
    >>> rows = score_scenes([straight_scene()], planner=ConstantVelocityPlanner(), workers=1, progress=False)
    >>> rows[0]["valid"]
    True
"""

from __future__ import annotations

import csv
import logging
import math
import multiprocessing as mp
import os
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bevad.ray_cluster import RayUnavailableError, connect_ray
from navsim_adapter.pdms import ScorerConfig, average_row, score_batch
from navsim_adapter.scene import Scene

__all__ = ["format_summary", "score_logs", "score_scenes", "write_results_csv"]

log = logging.getLogger(__name__)

_STATE: dict = {}


def _chunks(scenes: Sequence[Scene], chunk_size: int) -> list[list[int]]:
    by_log: dict[str, list[int]] = {}
    for i, s in enumerate(scenes):
        by_log.setdefault(s.log_name, []).append(i)
    out: list[list[int]] = []
    for idx in by_log.values():
        out.extend(idx[i : i + chunk_size] for i in range(0, len(idx), chunk_size))
    return out


def _score_chunk(idx: list[int]) -> list[dict]:
    scenes = [_STATE["scenes"][i] for i in idx]
    planner, plans, cfg, refs = _STATE["planner"], _STATE["plans"], _STATE["cfg"], _STATE["refs"]
    if planner is not None:
        plans = {}
        try:
            outs = planner.plan_batch(scenes)
            plans = {s.token: p for s, p in zip(scenes, outs, strict=True)}
        except Exception as err:  # one failing planner call must not stop the run
            log.warning("planner failed on a chunk (%s); planning scene by scene", err)
            for s in scenes:
                try:
                    plans[s.token] = planner.plan(s)
                except Exception as err_one:
                    plans[s.token] = _PlannerFailure(
                        f"planner raised {type(err_one).__name__}: {err_one}"
                    )
        errors = {t: p.message for t, p in plans.items() if isinstance(p, _PlannerFailure)}
        plans = {t: p for t, p in plans.items() if not isinstance(p, _PlannerFailure)}
    else:
        errors = {}
    rows = score_batch(scenes, plans, cfg, refs, keep_states=_STATE.get("keep_states", False))
    for r in rows:
        if r["token"] in errors:
            r["error"] = errors[r["token"]]
    return rows


def _score_chunk_with(state: dict, idx: list[int]) -> list[dict]:
    """A Ray task: the run's state (from the object store) into this worker, then one chunk.

    Module level on purpose: Ray pickles it by reference, so ``_STATE`` here is the module's own
    (a nested function would be pickled by value with a private copy of ``_STATE``)."""
    _STATE.update(state)
    return _score_chunk(idx)


class _PlannerFailure:
    def __init__(self, message: str) -> None:
        self.message = message


def _init_worker() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def _read_and_score(path) -> tuple[list[str], list[dict]]:
    """A worker of :func:`score_logs`: one log read and scored here, ``(tokens, rows)`` back."""
    scenes = _STATE["read"](path)
    _STATE["scenes"] = scenes  # this worker's own copy of the state (forked)
    rows: list[dict | None] = [None] * len(scenes)
    for idx in _chunks(scenes, _STATE["chunk_size"]):
        for i, row in zip(idx, _score_chunk(idx), strict=True):
            rows[i] = row
    return [s.token for s in scenes], rows


def score_logs(
    paths: Sequence[str | Path],
    read,
    *,
    planner=None,
    plans: Mapping[str, np.ndarray] | None = None,
    cfg: ScorerConfig | None = None,
    references: Mapping[str, np.ndarray] | None = None,
    workers: int = 2,
    chunk_size: int = 64,
    progress: bool = True,
) -> tuple[list[str], list[dict]]:
    """Read and score each log in one worker process; only the rows travel back.

    The rows are those of ``score_scenes(scenes, ...)`` on every log's ``read(path)`` scenes in
    ``paths`` order (chunks are formed per log either way), but no scene is pickled to the
    parent and then to a second pool: a worker scores the scenes it has just read, with the
    map indexes its read built. Logs go to the pool largest file first.

    Args:
        paths: log files, each of one log (distinct log names: chunks are formed per log).
        read: ``read(path) -> list[Scene]``, run in the workers (forked: it, the planner, the
            plans and the references are not pickled).
        planner: a planner, run in the workers; or give ``plans``.
        plans: precomputed plans by token.
        cfg: scorer configuration.
        references: explicit EP references by token.
        workers: processes.
        chunk_size: scenes per :func:`~navsim_adapter.pdms.score_batch` call, as in
            :func:`score_scenes`.
        progress: a tqdm bar over the logs.

    Returns:
        ``(tokens, rows)``: every scene's token and its row, in ``paths`` then scene order.
    """
    if (planner is None) == (plans is None):
        raise ValueError("give exactly one of planner= or plans=")
    paths = list(paths)
    big_first = sorted(range(len(paths)), key=lambda i: -Path(paths[i]).stat().st_size)
    _STATE.update(
        read=read,
        planner=planner,
        plans=plans,
        cfg=cfg or ScorerConfig(),
        refs=references,
        chunk_size=chunk_size,
    )
    results: dict[int, tuple[list[str], list[dict]]] = {}
    bar = tqdm(total=len(paths), desc="score", unit="log", disable=not progress)
    try:
        # a worker that dies fails the run (BrokenProcessPool) instead of leaving a log unscored
        pool = ProcessPoolExecutor(
            min(workers, len(paths)), mp_context=mp.get_context("fork"), initializer=_init_worker
        )
        try:
            futures = {pool.submit(_read_and_score, paths[i]): i for i in big_first}
            for fut in as_completed(futures):
                results[futures[fut]] = fut.result()
                bar.update(1)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
    finally:
        bar.close()
        _STATE.clear()
    tokens = [t for i in range(len(paths)) for t in results[i][0]]
    rows = [r for i in range(len(paths)) for r in results[i][1]]
    return tokens, rows


def score_scenes(
    scenes: Sequence[Scene],
    *,
    planner=None,
    plans: Mapping[str, np.ndarray] | None = None,
    cfg: ScorerConfig | None = None,
    references: Mapping[str, np.ndarray] | None = None,
    workers: int | None = None,
    backend: str = "process",
    ray_address: str | None = None,
    chunk_size: int = 64,
    progress: bool = True,
    keep_states: bool = False,
) -> list[dict]:
    """Score ``scenes`` with a planner (``plan_batch``) or a ``{token: poses}`` mapping.

    Args:
        scenes: the scenes.
        planner: a :class:`~navsim_adapter.baselines.Planner`; or give ``plans``.
        plans: precomputed plans (a submission).
        cfg: scorer configuration.
        references: explicit EP references by token (see :func:`score_batch`).
        workers: processes (default: CPU count); 1 runs in this process.
        backend: ``process`` or ``ray``.
        ray_address: an existing Ray cluster for ``backend="ray"`` (default: ``RAY_ADDRESS``,
            else a local instance with ``workers`` CPUs). The scenes, planner and settings are put
            in the object store once; each task ships a list of scene indices.
        chunk_size: scenes per task.
        progress: show a tqdm bar.
        keep_states: valid rows also carry the plan and the agent's simulated states
            (:func:`~navsim_adapter.pdms.score_batch`).

    Returns:
        Rows in scene order.
    """
    if (planner is None) == (plans is None):
        raise ValueError("give exactly one of planner= or plans=")
    if backend not in ("process", "ray"):
        raise ValueError(f"backend {backend!r}: use 'process' or 'ray'")
    cfg = cfg or ScorerConfig()
    workers = workers or os.cpu_count() or 1
    chunks = _chunks(scenes, chunk_size)
    _STATE.update(
        scenes=scenes,
        planner=planner,
        plans=plans,
        cfg=cfg,
        refs=references,
        keep_states=keep_states,
    )
    bar = tqdm(total=len(scenes), desc="score", unit="scene", disable=not progress)
    results: dict[int, dict] = {}
    try:
        if backend == "ray":
            results = _run_ray(chunks, bar, ray_address, workers)
        elif workers == 1 or len(chunks) == 1:
            for idx in chunks:
                for i, row in zip(idx, _score_chunk(idx), strict=True):
                    results[i] = row
                bar.update(len(idx))
        else:
            ctx = mp.get_context("fork")
            # the largest chunks first (a log's chunk is as large as its scenes): the small ones
            # fill the gaps instead of one worker scoring a large log alone at the end
            big_first = sorted(chunks, key=len, reverse=True)
            with ctx.Pool(min(workers, len(chunks)), initializer=_init_worker) as pool:
                for idx, rows in zip(big_first, pool.imap(_score_chunk, big_first), strict=True):
                    for i, row in zip(idx, rows, strict=True):
                        results[i] = row
                    bar.update(len(idx))
    finally:
        bar.close()
        _STATE.clear()
    return [results[i] for i in range(len(scenes))]


def _run_ray(chunks: list[list[int]], bar, address: str | None, num_cpus: int) -> dict[int, dict]:
    try:
        ray = connect_ray(address, num_cpus)
    except RayUnavailableError as err:
        raise ValueError(str(err)) from err
    state = ray.put(dict(_STATE))  # once; every task gets the same object-store copy

    # Scoring is a pure function of the chunk: a task whose worker died is simply rerun.
    task = ray.remote(max_retries=3)(_score_chunk_with)
    futures = {task.remote(state, idx): idx for idx in chunks}
    results: dict[int, dict] = {}
    pending = list(futures)
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        idx = futures[done[0]]
        for i, row in zip(idx, ray.get(done[0]), strict=True):
            results[i] = row
        bar.update(len(idx))
    return results


def write_results_csv(
    rows: Sequence[Mapping], path: str | Path, cfg: ScorerConfig | None = None
) -> Path:
    """NAVSIM's per-token CSV (``token, valid, <metrics>, score``) with an ``average`` row.

    Error messages of invalid rows go to ``<path>.errors.csv`` (token, error) next to it.
    """
    cfg = cfg or ScorerConfig()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = cfg.keys
    avg = average_row(rows, keys)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["token", "valid", *cfg.columns])
        for r in [*rows, avg]:
            w.writerow([r["token"], r["valid"], *(_fmt(r[k]) for k in keys)])
    errors = [(r["token"], r["error"]) for r in rows if r.get("error")]
    err_path = path.with_name(path.name + ".errors.csv")
    if errors:
        with open(err_path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["token", "error"])
            w.writerows(errors)
    elif err_path.exists():
        err_path.unlink()
    return path


def _fmt(value) -> str:
    value = float(value)
    return "nan" if math.isnan(value) else repr(value)


def format_summary(rows: Sequence[Mapping], cfg: ScorerConfig | None = None) -> str:
    """A small table: each metric's mean (in %), valid and invalid counts."""
    cfg = cfg or ScorerConfig()
    avg = average_row(rows, cfg.keys)
    valid = sum(bool(r["valid"]) for r in rows)
    name = "PDMS v1.1" if cfg.version == "v1.1" else "EPDMS v2"
    width = max(len(c) for c in cfg.columns)
    lines = [f"{name}: {valid} valid / {len(rows) - valid} invalid of {len(rows)} scenes"]
    for key, col in zip(cfg.keys, cfg.columns, strict=True):
        lines.append(f"  {col:<{width}}  {100 * avg[key]:6.2f}")
    return "\n".join(lines)
