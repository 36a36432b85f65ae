"""Check a tensordict against a contract spec and report every problem at once.

Stock ``spec.is_in`` raises a bare ``KeyError`` on a missing key and a ``RuntimeError`` on a
trailing shape that does not broadcast, and never says why it returned False. Users need one error
that names each bad key and what is wrong with it, so :func:`check` walks the leaves itself.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Bounded, Composite, OneHot, TensorSpec

from tensordict_specs.keys import key_name

__all__ = ["ContractError", "check", "require_keys", "validate"]


class ContractError(ValueError):
    """A tensordict breaks the data contract. ``problems`` lists one line per bad key."""

    def __init__(self, problems: list[str], where: str | None = None):
        self.problems = list(problems)
        head = f"{where}: " if where else ""
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(
            f"{head}tensordict breaks the data contract ({len(self.problems)} problem"
            f"{'s' if len(self.problems) != 1 else ''}):\n{lines}"
        )


def _leaf_problems(name: str, value: torch.Tensor, spec: TensorSpec) -> list[str]:
    problems = []
    if not isinstance(value, torch.Tensor):
        return [f"{name}: expected a tensor, got {type(value).__name__}"]
    if value.dtype != spec.dtype:
        problems.append(f"{name}: dtype {value.dtype}, expected {spec.dtype}")
    trailing = tuple(spec.shape)
    shape = tuple(value.shape)
    if len(shape) < len(trailing) or (trailing and shape[-len(trailing) :] != trailing):
        problems.append(
            f"{name}: shape {list(shape)}, expected [..., {', '.join(map(str, trailing))}]"
            if trailing
            else f"{name}: shape {list(shape)}"
        )
        return problems
    if problems:
        return problems
    if value.is_floating_point() and value.numel() and not torch.isfinite(value).all():
        bad = int((~torch.isfinite(value)).sum())
        problems.append(f"{name}: {bad} non-finite value(s) (NaN or inf)")
        return problems
    if isinstance(spec, OneHot):
        sums = value.to(torch.int64).sum(-1)
        if value.numel() and not bool((sums == 1).all()):
            problems.append(
                f"{name}: not one-hot (some rows have {int(sums.min())}..{int(sums.max())} ones)"
            )
    elif isinstance(spec, Bounded) and not isinstance(spec, Binary) and value.numel():
        low, high = spec.space.low, spec.space.high
        lo_bad = (value < low.to(value.dtype)).any()
        hi_bad = (value > high.to(value.dtype)).any()
        if lo_bad or hi_bad:
            problems.append(
                f"{name}: values in [{value.min().item():g}, {value.max().item():g}], expected "
                f"within [{low.min().item():g}, {high.max().item():g}]"
            )
    return problems


def check(td: TensorDictBase, spec: Composite) -> list[str]:
    """Every way ``td`` breaks ``spec``, one human-readable line per key (empty if none).

    Args:
        td: data, unbatched or with any leading batch dims (``[B]``, ``[B, T]``).
        spec: a per-frame (unbatched) ``Composite`` from :mod:`tensordict_specs.specs`.

    Returns:
        A list of problems, each starting with the dotted key name.
    """
    problems = []
    for key, leaf_spec in spec.items(include_nested=True, leaves_only=True):
        name = key_name(key)
        value = td.get(key, None)
        if value is None:
            problems.append(f"{name}: missing")
            continue
        problems.extend(_leaf_problems(name, value, leaf_spec))
    return problems


def validate(td: TensorDictBase, spec: Composite, *, where: str | None = None) -> TensorDictBase:
    """Raise one :class:`ContractError` listing every problem, or return ``td`` unchanged.

    Args:
        td: data to check, unbatched or batched.
        spec: a per-frame ``Composite`` spec.

    Keyword Args:
        where: who is checking (a module or file name), put at the start of the message.

    Returns:
        ``td`` itself, so calls can be chained.

    Raises:
        ContractError: if any key is missing or has the wrong dtype, trailing shape or range, a
            one-hot leaf is not one-hot, or a float leaf holds NaN/inf.

    Examples:
        >>> from tensordict_specs import ContractConfig, observation_spec, random_tensordict
        >>> spec = observation_spec(ContractConfig(image_height=8, image_width=16))
        >>> td = random_tensordict(spec, batch_size=(2, 3))
        >>> validate(td, spec) is td
        True
    """
    problems = check(td, spec)
    if problems:
        raise ContractError(problems, where)
    return td


def require_keys(td: TensorDictBase, keys, where: str | None = None) -> None:
    """Raise one :class:`ContractError` naming each of ``keys`` that ``td`` lacks.

    For a transform or module that only needs its inputs present (their shapes are its own
    business), where a full spec would be more than it checks.

    Examples:
        >>> from tensordict import TensorDict
        >>> try:
        ...     require_keys(TensorDict({"a": torch.zeros(1)}, [1]), ["a", ("obs", "b")], "T")
        ... except ContractError as err:
        ...     print(err.problems)
        ['obs.b: missing']
    """
    missing = [f"{key_name(k)}: missing" for k in keys if td.get(k, None) is None]
    if missing:
        raise ContractError(missing, where)
