"""The data contract every stage of bevad shares: key names, Composite specs, validation.

Examples:
    >>> from tensordict_specs import ContractConfig, frame_spec, random_tensordict, validate
    >>> spec = frame_spec(ContractConfig(image_height=16, image_width=32))
    >>> td = random_tensordict(spec, batch_size=(2, 4))
    >>> _ = validate(td, spec)
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING

from tensordict_specs import keys

# The specs need torch and torchrl; the key names do not. They load on first use, so that
# ``from tensordict_specs import keys`` (the log writer in a collection worker) stays torch-free.
_LAZY = {
    "random_tensordict": "tensordict_specs.fixtures",
    "ContractConfig": "tensordict_specs.specs",
    "action_spec": "tensordict_specs.specs",
    "frame_spec": "tensordict_specs.specs",
    "merge": "tensordict_specs.specs",
    "model_output_spec": "tensordict_specs.specs",
    "observation_spec": "tensordict_specs.specs",
    "plan_spec": "tensordict_specs.specs",
    "target_spec": "tensordict_specs.specs",
    "ContractError": "tensordict_specs.validate",
    "check": "tensordict_specs.validate",
    "validate": "tensordict_specs.validate",
}

if TYPE_CHECKING:
    from tensordict_specs.fixtures import random_tensordict
    from tensordict_specs.specs import (
        ContractConfig,
        action_spec,
        frame_spec,
        merge,
        model_output_spec,
        observation_spec,
        plan_spec,
        target_spec,
    )
    from tensordict_specs.validate import ContractError, check, validate


class _Package(types.ModuleType):
    """The package module: ``validate`` stays the function when its submodule loads (importing
    ``tensordict_specs.validate`` sets the package attribute of that name to the module)."""

    def __setattr__(self, name: str, value) -> None:
        if name == "validate" and isinstance(value, types.ModuleType):
            value = value.validate
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'tensordict_specs' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])


__all__ = [
    "ContractConfig",
    "ContractError",
    "action_spec",
    "check",
    "frame_spec",
    "keys",
    "merge",
    "model_output_spec",
    "observation_spec",
    "plan_spec",
    "random_tensordict",
    "target_spec",
    "validate",
]
