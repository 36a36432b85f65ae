"""Pickles that cannot run code: a restricted unpickler and a pickler that names NAVSIM classes.

``load(path)`` admits only numpy arrays/scalars/dtypes, builtin containers and the two NAVSIM
classes a submission holds (``Trajectory``, ``TrajectorySampling``), which are rebuilt as local
stand-ins; any other global (``os.system``, ``builtins.eval`` ...) raises
:class:`UnsafePickleError` before anything is called. The admitted callables cannot allocate more
than the pickle itself carries: ``bytearray`` is not admitted (``bytearray(10**13)`` would
allocate 10 TB from 30 bytes), ``numpy.ndarray`` cannot be called directly, and an array's state
must match its shape before numpy allocates it (``copyreg._reconstructor`` only rebuilds plain
objects). ``dump(obj, path)`` writes the stand-ins
under NAVSIM's module paths, so the official devkit unpickles them as its own classes.

Examples:
    >>> import io, pickle
    >>> buf = io.BytesIO(); pickle.dump({"a": 1}, buf)
    >>> loads(buf.getvalue())
    {'a': 1}
    >>> class Evil:
    ...     def __reduce__(self):
    ...         return (eval, ("print('pwned')",))
    >>> loads(pickle.dumps(Evil()))
    Traceback (most recent call last):
    ...
    navsim_adapter.safe_pickle.UnsafePickleError: pickle refers to builtins.eval, which is not allowed (only numpy arrays, builtin containers and NAVSIM Trajectory / TrajectorySampling)
"""

from __future__ import annotations

import io
import math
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
_RECONSTRUCT = np.ndarray.__reduce__(np.zeros(1))[0]  # numpy's _reconstruct(subtype, shape, dtype)
_SCALAR = np.float64(0).__reduce__()[0]
#: the most bytes one array or scalar in a submission may hold (a plan is 8 x 3 float64 = 192 B;
#: 64 MiB leaves room for any real pickle and refuses what would exhaust memory).
MAX_ARRAY_BYTES = 64 << 20


class _NotCallable:
    """A class a pickle may name as an argument (``_reconstruct(ndarray, ...)``) but not call."""

    def __init__(self, name: str, real: type) -> None:
        self.name, self.real = name, real

    def __call__(self, *args, **kwargs):
        raise UnsafePickleError(
            f"pickle calls {self.name}(...) directly, which allocates whatever it is told; "
            "only numpy's own array pickling is allowed"
        )


_NDARRAY = _NotCallable("numpy.ndarray", np.ndarray)


def _check_array_state(state) -> None:
    """Refuse an ndarray state whose data does not fill its shape (numpy would allocate the
    shape first: ``(10**12,)`` objects from a one-element list)."""
    if not isinstance(state, tuple) or len(state) not in (4, 5):
        raise UnsafePickleError(f"array state must be a 4- or 5-tuple, got {type(state).__name__}")
    shape, dtype, data = state[-4], state[-3], state[-1]
    if not isinstance(shape, tuple) or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise UnsafePickleError(f"array shape {shape!r} is not a tuple of sizes")
    if not isinstance(dtype, np.dtype):
        raise UnsafePickleError(f"array dtype {dtype!r} is not a numpy dtype")
    count = int(np.prod(shape, dtype=object)) if shape else 1
    if dtype.hasobject:
        if dtype.shape or dtype.fields or not isinstance(data, list) or len(data) != count:
            raise UnsafePickleError(
                f"object array of shape {shape} needs a list of {count} items as its data"
            )
    elif count * dtype.itemsize > MAX_ARRAY_BYTES:
        raise UnsafePickleError(
            f"array of shape {shape} x {dtype} is over {MAX_ARRAY_BYTES >> 20} MiB"
        )


class _CheckedArray(np.ndarray):
    """What ``_reconstruct`` builds while unpickling: an ndarray that checks its state first.

    It pickles (and behaves) as a plain ndarray; ``np.asarray`` returns the plain array.
    """

    def __setstate__(self, state) -> None:
        _check_array_state(state)
        super().__setstate__(state)

    def __reduce_ex__(self, protocol):
        return np.asarray(self).__reduce_ex__(protocol)


def _reconstruct(subtype, shape, dtype):
    """numpy's ``_reconstruct`` for plain ndarrays only, bounded in size (numpy writes (0,))."""
    if subtype is not _NDARRAY:
        raise UnsafePickleError(f"_reconstruct of {subtype!r}: only numpy.ndarray is allowed")
    if not isinstance(shape, tuple) or math.prod(int(n) for n in shape) > 1:
        raise UnsafePickleError(f"_reconstruct with shape {shape!r}: numpy itself writes (0,)")
    return _RECONSTRUCT(_CheckedArray, shape, dtype)


def _scalar(dtype, data=None):
    if not isinstance(dtype, np.dtype) or dtype.itemsize > MAX_ARRAY_BYTES:
        raise UnsafePickleError(f"numpy scalar of dtype {dtype!r} is not allowed")
    return _SCALAR(dtype, data) if data is not None else _SCALAR(dtype)


def _reconstructor(cls, base, state):
    """``copyreg._reconstructor`` for plain objects (``object.__new__(cls)``) only."""
    if base is not object or not isinstance(cls, type) or cls not in _STANDINS.values():
        raise UnsafePickleError(
            f"copyreg._reconstructor({cls!r}, {base!r}): only NAVSIM stand-ins are rebuilt"
        )
    return object.__new__(cls)


def _encode(text, encoding="latin1"):
    """``_codecs.encode`` as numpy's protocol-2 pickles use it: latin-1 text to bytes."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise UnsafePickleError(f"_codecs.encode with {encoding!r}: only latin1 text is allowed")
    return text.encode("latin1")


_ALLOWED = {
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): np.dtype,
    ("copyreg", "_reconstructor"): _reconstructor,
    ("builtins", "object"): object,
    ("collections", "OrderedDict"): __import__("collections").OrderedDict,
    ("_codecs", "encode"): _encode,  # bytes in protocol-2 array pickles
}
# protocol 0-2 pickles name Python 2 modules (the stock unpickler maps them; find_class sees them raw)
_ALLOWED[("copy_reg", "_reconstructor")] = _reconstructor
_ALLOWED[("__builtin__", "object")] = object
for _mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
    _ALLOWED[(_mod, "_reconstruct")] = _reconstruct
    _ALLOWED[(_mod, "scalar")] = _scalar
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
        if path is None and obj is _RECONSTRUCT:
            path = ("numpy.core.multiarray", "_reconstruct")  # readable by numpy 1.x and 2.x
        elif path is None and obj is _SCALAR:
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
