"""One way for a module to name the keys it reads and writes: TorchRL's accepted-keys pattern.

A module lists every key it reads or writes, by name, in a nested ``_AcceptedKeys`` dataclass
whose defaults are the contract's keys (:mod:`tensordict_specs.keys`), as TorchRL's losses do.
``set_keys(name=key)`` renames some of them (``None`` restores the default); the current keys are
``module.tensor_keys``; ``in_keys`` / ``out_keys`` are rebuilt from them by the module's
``_refresh_keys``. An unknown name raises one ``ValueError`` listing the accepted ones.

Examples:
    >>> from dataclasses import dataclass
    >>> from tensordict_specs import keys as K
    >>> class Scale(AcceptedKeysMixin):
    ...     @dataclass
    ...     class _AcceptedKeys:
    ...         speed: str | tuple = K.OBS_EGO_SPEED
    ...         out: str | tuple = "scaled"
    ...     def __init__(self):
    ...         self._init_keys()
    ...     def _refresh_keys(self):
    ...         self.in_keys, self.out_keys = [self.tensor_keys.speed], [self.tensor_keys.out]
    >>> Scale().set_keys(speed="obs.ego.v").in_keys
    [('obs', 'ego', 'v')]
    >>> Scale().set_keys(sped="x")
    Traceback (most recent call last):
    ...
    ValueError: Scale.set_keys: unknown key 'sped'; accepted: ['speed', 'out']
"""

from __future__ import annotations

import dataclasses
from typing import Any

from tensordict_specs.keys import parse_key

__all__ = ["AcceptedKeysMixin"]


class AcceptedKeysMixin:
    """Mixin for TensorDict modules (and the loss): ``_AcceptedKeys``, ``tensor_keys``, ``set_keys``.

    A subclass defines a nested ``@dataclass class _AcceptedKeys`` (name -> default key), calls
    :meth:`_init_keys` in ``__init__`` and implements :meth:`_refresh_keys`.
    """

    _AcceptedKeys: type
    tensor_keys: Any

    @property
    def default_keys(self) -> Any:
        """The contract's keys for every accepted name (a fresh ``_AcceptedKeys``)."""
        return self._AcceptedKeys()

    def _init_keys(self) -> None:
        self.tensor_keys = self._AcceptedKeys()
        self._refresh_keys()

    def set_keys(self, **renames: str | tuple[str, ...] | None):
        """Rename keys by name, e.g. ``set_keys(command=("obs", "navsim_command"))``; returns self.

        A dotted string is a nested key (``"plan.smoothed_path"``); None restores the default.

        Raises:
            ValueError: on an unknown name, listing the accepted ones (nothing is renamed).
        """
        valid = [f.name for f in dataclasses.fields(self._AcceptedKeys)]
        unknown = [name for name in renames if name not in valid]
        if unknown:
            raise ValueError(
                f"{type(self).__name__}.set_keys: unknown key {unknown[0]!r}; accepted: {valid}"
            )
        defaults = self._AcceptedKeys()
        for name, key in renames.items():
            value = getattr(defaults, name) if key is None else parse_key(key)
            setattr(self.tensor_keys, name, value)
        self._refresh_keys()
        return self

    def _refresh_keys(self) -> None:
        """Set ``in_keys`` / ``out_keys`` from ``tensor_keys``."""
        raise NotImplementedError
