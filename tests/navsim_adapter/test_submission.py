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
        SubmissionError, match=r"evil.pkl: refused: pickle refers to (posix|os)\.system"
    ):
        read_submission(path)
    with pytest.raises(safe_pickle.UnsafePickleError, match=r"refers to (posix|os)\.system"):
        safe_pickle.load(path)


def test_structure_errors(tmp_path):
    p = tmp_path / "two_seeds.pkl"
    safe_pickle.dump({"predictions": [{}, {}]}, p)
    with pytest.raises(SubmissionError, match="2 seeds"):
        read_submission(p)
    p = tmp_path / "bad.json"
    p.write_text('{"predictions": {"t": [["a", 2, 3]]}}')
    with pytest.raises(SubmissionError, match=r"token 't' has poses that are not a \[T, 3\] table"):
        read_submission(p)
    # A plan without headings is read as it is: the scorer makes only its scene invalid.
    p.write_text('{"predictions": {"t": [[1, 2]], "u": [[1, 2, 3]]}}')
    assert read_submission(p)["t"].shape == (1, 2)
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


def _write(path, data: bytes):
    path.write_bytes(data)
    return path


@pytest.mark.parametrize(
    "data, message",
    [
        (b"", "the file is empty"),
        (b"\x80\x04garbage", "not a readable submission pickle"),
        (pickle.dumps({"predictions": [{"t": np.zeros((8, 3))}]})[:-10], "not a readable"),
        (safe_pickle.dumps({"predictions": [{}]}), "holds no plans"),
    ],
)
def test_unusable_pickles_are_clear_errors(tmp_path, data, message):
    with pytest.raises(SubmissionError, match=message):
        read_submission(_write(tmp_path / "s.pkl", data))


class _Alloc:
    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return (self.func, self.args)


def test_constructors_that_allocate_are_refused_before_they_run(tmp_path):
    import copyreg

    from numpy._core.multiarray import _reconstruct

    bomb = pickle.dumps(_Alloc(bytearray, 10**13), protocol=4)
    assert len(bomb) < 60  # 60 bytes that would ask for 10 TB
    cases = {
        "builtins.bytearray": bomb,
        r"numpy.ndarray\(...\) directly": pickle.dumps(_Alloc(np.ndarray, (10**6, 10**6))),
        r"shape \(1000000000000,\)": pickle.dumps(
            _Alloc(_reconstruct, np.ndarray, (10**12,), b"b")
        ),
        "only NAVSIM stand-ins": pickle.dumps(
            _Alloc(copyreg._reconstructor, object, object, None), protocol=2
        ),
    }
    for message, data in cases.items():
        with pytest.raises(SubmissionError, match=message):
            read_submission(_write(tmp_path / "bomb.pkl", data))


class _ObjectArrayBomb:
    def __reduce__(self):
        from numpy._core.multiarray import _reconstruct

        state = (1, (10**12,), np.dtype("O"), False, [1])
        return (_reconstruct, (np.ndarray, (0,), b"b"), state)


def test_array_state_must_fill_its_shape_before_numpy_allocates(tmp_path):
    path = _write(tmp_path / "s.pkl", pickle.dumps({"predictions": [{"t": _ObjectArrayBomb()}]}))
    with pytest.raises(SubmissionError, match=r"needs a list of 1000000000000 items"):
        read_submission(path)


def test_every_pickle_protocol_still_round_trips(tmp_path):
    plans = {"t": np.arange(24.0).reshape(8, 3)}
    for protocol in range(6):
        data = {"predictions": [{"t": safe_pickle.Trajectory(plans["t"])}]}
        path = _write(tmp_path / f"p{protocol}.pkl", safe_pickle.dumps(data, protocol=protocol))
        np.testing.assert_array_equal(read_submission(path)["t"], plans["t"])
        plain = _write(
            tmp_path / f"n{protocol}.pkl", pickle.dumps({"predictions": [plans]}, protocol)
        )
        np.testing.assert_array_equal(read_submission(plain)["t"], plans["t"])


def test_self_referencing_poses_are_refused_without_expanding_them(tmp_path):
    row = [1.0, 2.0, 3.0]
    nested = [row]
    for _ in range(40):
        nested = [nested] * 8  # 8^40 elements if numpy expanded it
    path = _write(tmp_path / "s.pkl", pickle.dumps({"predictions": [{"t": nested}]}))
    with pytest.raises(SubmissionError, match="not a \\[T, 3\\] table of numbers"):
        read_submission(path)


@pytest.mark.parametrize("suffix", [".json", ".csv"])
def test_empty_submissions_are_refused(tmp_path, suffix):
    path = write_submission(tmp_path / f"empty{suffix}", {})
    with pytest.raises(SubmissionError, match="holds no plans"):
        read_submission(path)
