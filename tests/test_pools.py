"""``bevad.pools.run_jobs``: a worker that dies costs only its own job (issue 19)."""

import multiprocessing as mp
import os
import time

import pytest

from bevad.pools import run_jobs

pytestmark = pytest.mark.skipif("fork" not in mp.get_all_start_methods(), reason="needs fork")


def _square_or_die(x: int, die: bool) -> int:
    if die:
        os._exit(13)  # the worker is gone without a word, as under the OOM killer
    time.sleep(0.05 * (x % 3))  # the jobs beside it are still in flight when it dies
    return x * x


def _raise(x: int) -> int:
    raise ValueError(f"bad job {x}")


def test_every_job_but_the_one_that_kills_its_worker_completes():
    jobs = [(x, x == 2) for x in range(6)]
    out = dict(run_jobs(_square_or_die, jobs, workers=2, context=mp.get_context("fork")))
    assert sorted(out) == list(range(6))  # every job reported, once
    assert isinstance(out[2], Exception) and "terminated abruptly" in str(out[2])
    assert {i: v for i, v in out.items() if i != 2} == {0: 0, 1: 1, 3: 9, 4: 16, 5: 25}


def test_a_job_that_raises_is_reported_with_its_exception_and_the_pool_goes_on():
    out = dict(run_jobs(_raise, [(1,), (2,)], workers=2, context=mp.get_context("fork")))
    assert [str(out[i]) for i in (0, 1)] == ["bad job 1", "bad job 2"]


def test_no_jobs_yields_nothing():
    assert list(run_jobs(_raise, [], workers=2, context=mp.get_context("fork"))) == []
