"""Pickles that cannot run code: a restricted unpickler and a pickler that names NAVSIM classes.

``load(path)`` admits only numpy arrays/scalars/dtypes, builtin containers and the two NAVSIM
classes a submission holds (``Trajectory``, ``TrajectorySampling``), which are rebuilt as local
stand-ins; any other global (``os.system``, ``builtins.eval`` ...) raises
:class:`UnsafePickleError` before anything is called. ``dump(obj, path)`` writes the stand-ins
under NAVSIM's module paths, so the official devkit unpickles them as its own classes.

Examples:
    >>> import io, pickle
    >>> buf = io.BytesIO(); pickle.dump({"a": 1}, buf)
    >>> loads(buf.getvalue())
    {'a': 1}
    >>> class Evil:
    ...     def __reduce__(self):
    ...         return (print, ("pwned",))
    >>> loads(pickle.dumps(Evil()))
    Traceback (most recent call last):
    ...
    navsim_adapter.safe_pickle.UnsafePickleError: pickle refers to builtins.print, which is not allowed (only numpy arrays, builtin containers and NAVSIM Trajectory / TrajectorySampling)
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path

import numpy as np

__all__ = [
    "Trajectory",
    "TrajectorySampling",
    "UnsafePickleError",
    "dump",
    "dumps",
    "load",
    "loads",
]


class UnsafePickleError(pickle.UnpicklingError, ValueError):
    """A pickle that refers to a global outside the allow-list."""


class _StandIn:
    """Plain attribute bag restored from a pickled dataclass state."""

    _navsim_path: tuple[str, str]

    def __setstate__(self, state) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict, slots)
            state = {**(state[0] or {}), **(state[1] or {})}
        if not isinstance(state, dict):
            raise UnsafePickleError(
                f"{type(self).__name__} state must be a dict, got {type(state)}"
            )
        self.__dict__.update(state)

    def __getstate__(self):
        return dict(self.__dict__)

    def __eq__(self, other) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        a, b = self.__dict__, other.__dict__
        return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


class TrajectorySampling(_StandIn):
    """nuPlan ``TrajectorySampling`` (num_poses, time_horizon, interval_length)."""

    _navsim_path = (
        "nuplan.planning.simulation.trajectory.trajectory_sampling",
        "TrajectorySampling",
    )

    def __init__(self, num_poses: int = 8, time_horizon: float = 4.0, interval_length: float = 0.5):
        self.num_poses = int(num_poses)
        self.time_horizon = float(time_horizon)
        self.interval_length = float(interval_length)


class Trajectory(_StandIn):
    """NAVSIM ``Trajectory``: ``poses [T, 3]`` and its sampling."""

    _navsim_path = ("navsim.common.dataclasses", "Trajectory")

    def __init__(self, poses: np.ndarray, trajectory_sampling: TrajectorySampling | None = None):
        self.poses = np.asarray(poses, dtype=np.float32)
        self.trajectory_sampling = trajectory_sampling or TrajectorySampling()


_STANDINS = {cls._navsim_path: cls for cls in (Trajectory, TrajectorySampling)}
_ALLOWED = {
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("copyreg", "_reconstructor"): __import__("copyreg")._reconstructor,
    ("builtins", "object"): object,
    ("collections", "OrderedDict"): __import__("collections").OrderedDict,
    ("_codecs", "encode"): __import__("_codecs").encode,  # bytes in protocol-2 array pickles
    ("builtins", "bytearray"): bytearray,
}
for _mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
    _ALLOWED[(_mod, "_reconstruct")] = np.ndarray.__reduce__(np.zeros(1))[0]
    _ALLOWED[(_mod, "scalar")] = np.float64(0).__reduce__()[0]
_FROMBUFFER = np.zeros(1).__reduce_ex__(5)[0]  # protocol-5 arrays rebuild through this
for _mod in ("numpy.core.numeric", "numpy._core.numeric"):
    _ALLOWED[(_mod, "_frombuffer")] = _FROMBUFFER
# numpy dtype classes such as numpy.dtypes.Float64DType appear in numpy >= 1.25 pickles
for _name in dir(getattr(np, "dtypes", object())):
    if _name.endswith("DType"):
        _ALLOWED[("numpy.dtypes", _name)] = getattr(np.dtypes, _name)


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        key = (module, name)
        if key in _STANDINS:
            return _STANDINS[key]
        if key in _ALLOWED:
            return _ALLOWED[key]
        raise UnsafePickleError(
            f"pickle refers to {module}.{name}, which is not allowed (only numpy arrays, builtin "
            "containers and NAVSIM Trajectory / TrajectorySampling)"
        )


def loads(data: bytes):
    """Unpickle ``data`` with the allow-list."""
    return _RestrictedUnpickler(io.BytesIO(data)).load()


def load(path: str | Path):
    """Unpickle a file with the allow-list; a missing file raises ``FileNotFoundError``."""
    with open(path, "rb") as f:
        return _RestrictedUnpickler(f).load()


class _NavsimPickler(pickle._Pickler):  # the pure-Python pickler lets us name globals freely
    def save_global(self, obj, name=None):
        path = getattr(obj, "_navsim_path", None) if isinstance(obj, type) else None
        if path is None and obj is _ALLOWED[("numpy.core.multiarray", "_reconstruct")]:
            path = ("numpy.core.multiarray", "_reconstruct")  # readable by numpy 1.x and 2.x
        elif path is None and obj is _ALLOWED[("numpy.core.multiarray", "scalar")]:
            path = ("numpy.core.multiarray", "scalar")
        if path is None:
            return super().save_global(obj, name)
        module, qualname = path
        if self.proto >= 4:
            self.save(module)
            self.save(qualname)
            self.write(pickle.STACK_GLOBAL)
        else:
            self.write(pickle.GLOBAL + f"{module}\n{qualname}\n".encode())
        self.memoize(obj)


def dumps(obj, protocol: int = 4) -> bytes:
    """Pickle ``obj``; stand-ins are written under NAVSIM's class paths."""
    buf = io.BytesIO()
    _NavsimPickler(buf, protocol=protocol).dump(obj)
    return buf.getvalue()


def dump(obj, path: str | Path, protocol: int = 4) -> Path:
    path = Path(path)
    path.write_bytes(dumps(obj, protocol))
    return path
