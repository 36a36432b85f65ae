"""bevad: a TorchRL/TensorDict-modular framework for learning end-to-end driving planners."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("bevad")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
