"""Submission formats and the restricted unpickler."""

import os
import pickle

import numpy as np
import pytest

from navsim_adapter import safe_pickle
from navsim_adapter.submission import SubmissionError, read_submission, write_submission


@pytest.mark.parametrize("suffix", [".pkl", ".json", ".csv"])
def test_round_trip(tmp_path, suffix):
    plans = {"tok_a": np.arange(24.0).reshape(8, 3) / 7, "tok_b": np.zeros((8, 3))}
    path = write_submission(tmp_path / f"sub{suffix}", plans, {"team_name": "t"})
    back = read_submission(path)
    assert set(back) == set(plans)
    for tok in plans:
        np.testing.assert_allclose(back[tok], plans[tok], atol=1e-6)  # NAVSIM poses are float32


def test_pickle_uses_navsim_class_paths(tmp_path):
    path = write_submission(tmp_path / "sub.pkl", {"t": np.zeros((8, 3))}, {"team_name": "me"})
    raw = path.read_bytes()
    assert b"navsim.common.dataclasses" in raw and b"Trajectory" in raw
    assert b"nuplan.planning.simulation.trajectory.trajectory_sampling" in raw
    data = safe_pickle.load(path)
    assert (
        data["team_name"] == "me" and data["predictions"][0]["t"].trajectory_sampling.num_poses == 8
    )


class Exploit:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_malicious_pickle_is_refused_before_running(tmp_path):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"predictions": [{"t": Exploit()}]}))
    with pytest.raises(
        safe_pickle.UnsafePickleError, match=r"refers to posix\.system|refers to os\.system"
    ):
        read_submission(path)


def test_structure_errors(tmp_path):
    p = tmp_path / "two_seeds.pkl"
    safe_pickle.dump({"predictions": [{}, {}]}, p)
    with pytest.raises(SubmissionError, match="2 seeds"):
        read_submission(p)
    p = tmp_path / "bad.json"
    p.write_text('{"predictions": {"t": [[1, 2]]}}')
    with pytest.raises(SubmissionError, match=r"token 't' has poses of shape \(1, 2\)"):
        read_submission(p)
    with pytest.raises(SubmissionError, match="unknown submission format '.txt'"):
        read_submission(tmp_path / "x.txt")
    with pytest.raises(FileNotFoundError):
        read_submission(tmp_path / "missing.pkl")
    p = tmp_path / "bad.csv"
    p.write_text("token,x\n")
    with pytest.raises(SubmissionError, match="CSV needs columns"):
        read_submission(p)


def test_parquet_needs_pyarrow_or_round_trips(tmp_path):
    plans = {"t": np.ones((8, 3))}
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        with pytest.raises(SubmissionError, match="parquet needs pyarrow"):
            write_submission(tmp_path / "x.parquet", plans)
    else:
        back = read_submission(write_submission(tmp_path / "x.parquet", plans))
        np.testing.assert_allclose(back["t"], 1.0)
