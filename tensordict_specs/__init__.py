"""The data contract every stage of bevad shares: key names, Composite specs, validation.

Examples:
    >>> from tensordict_specs import ContractConfig, frame_spec, random_tensordict, validate
    >>> spec = frame_spec(ContractConfig(image_height=16, image_width=32))
    >>> td = random_tensordict(spec, batch_size=(2, 4))
    >>> _ = validate(td, spec)
"""

from tensordict_specs import keys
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
