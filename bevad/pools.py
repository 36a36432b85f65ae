"""How worker processes start: forked where that is safe, else from a forkserver.

A forked worker starts at once and inherits what the parent already built (imports, maps,
configs); a forkserver first imports its preload modules in a fresh process (seconds for torch)
while the parent waits, and every worker rebuilds its caches. Fork is unsafe only when another
native thread runs in the parent: the child gets a copy of every lock such a thread held
(OpenMP, OpenCV or BLAS thread pools), never released, and can hang. Python's own threads (a
progress bar's monitor) are fine: the interpreter resets its locks after a fork.

With ``OMP_NUM_THREADS=1`` importing numpy, OpenCV and torch starts no thread, so ``bevad
collect`` and ``bevad convert`` fork; without it numpy's BLAS starts a thread pool at import and
they use the forkserver.

A worker that dies (killed, out of memory, ``os._exit``) breaks a ``ProcessPoolExecutor``: every
job still in flight fails with ``BrokenProcessPool``, whichever one killed it. :func:`run_jobs`
runs those jobs again one at a time, each in a fresh one-worker pool, so a death is charged to
the job that causes it and the others complete.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool

__all__ = ["fork_is_safe", "run_jobs", "worker_context"]


def fork_is_safe() -> bool:
    """Whether this process runs no native thread besides Python's own (Linux; else False)."""
    if "fork" not in mp.get_all_start_methods():
        return False
    try:
        native = len(os.listdir("/proc/self/task"))
    except OSError:  # no way to count them here
        return False
    return native <= threading.active_count()


def worker_context(preload: Sequence[str], start_method: str | None = None):
    """The multiprocessing context for a pool: ``start_method`` if given, else fork when
    :func:`fork_is_safe`, else a forkserver that imports ``preload`` once (spawn where there is
    no forkserver)."""
    if start_method is None:
        if fork_is_safe():
            return mp.get_context("fork")
        start_method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    ctx = mp.get_context(start_method)
    if start_method == "forkserver":
        ctx.set_forkserver_preload(list(preload))
    return ctx


def run_jobs(
    fn: Callable,
    jobs: Sequence[tuple],
    *,
    workers: int,
    context,
    initializer: Callable | None = None,
) -> Iterator[tuple[int, object]]:
    """``fn(*jobs[i])`` in a pool of ``workers`` processes: yields ``(i, result)`` as jobs finish,
    ``(i, exception)`` for a job that raised or whose worker died. Jobs lost to another job's
    dying worker are rerun alone afterwards (see the module docstring); an interrupted caller
    leaves no queued job running."""
    casualties: list[int] = []
    pool = ProcessPoolExecutor(workers, mp_context=context, initializer=initializer)
    try:
        futures = {pool.submit(fn, *args): i for i, args in enumerate(jobs)}
        for fut in as_completed(futures):
            try:
                yield futures[fut], fut.result()
            except BrokenProcessPool:
                casualties.append(futures[fut])
            except Exception as err:
                yield futures[fut], err
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    for i in sorted(casualties):
        with ProcessPoolExecutor(1, mp_context=context, initializer=initializer) as solo:
            try:
                yield i, solo.submit(fn, *jobs[i]).result()
            except Exception as err:  # it died alone: this job killed its worker
                yield i, err
