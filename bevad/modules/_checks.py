"""Contract checks shared by the perception modules (one error naming every bad key)."""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence

from tensordict import TensorDictBase
from torchrl.data import Composite

from tensordict_specs import ContractConfig, ContractError, check, observation_spec
from tensordict_specs import keys as K

__all__ = ["check_bev_features", "check_observation"]


def subspec(spec: Composite, keys: Sequence) -> Composite:
    """The part of ``spec`` holding ``keys`` (nested keys kept nested)."""
    out = Composite()
    for key in keys:
        out[key] = spec[key]
    return out


@functools.lru_cache(maxsize=64)
def _observation_subspec(
    num_cameras: int, height: int, width: int, keys: tuple, names: tuple = ()
) -> Composite:
    # building torchrl specs costs far more than checking a tensordict: build each one once
    cfg = ContractConfig(num_cameras=num_cameras, image_height=height, image_width=width)
    spec = subspec(observation_spec(cfg), keys)
    if not names:
        return spec
    renamed = dict(names)
    out = Composite()
    for key in keys:
        out[renamed.get(key, key)] = spec[key]
    return out


def check_observation(
    td: TensorDictBase,
    keys: Sequence,
    *,
    num_cameras: int,
    image_size: tuple[int, int],
    where: str,
    extra_problems: Sequence[str] = (),
    names: Mapping | None = None,
) -> None:
    """Raise :class:`ContractError` if any of the observation ``keys`` breaks the contract.

    Args:
        td: the input tensordict.
        keys: observation keys to check (from :mod:`tensordict_specs.keys`).

    Keyword Args:
        num_cameras: expected N_cam.
        image_size: expected ``(H, W)``.
        where: the checking module's name, put at the start of the message.
        extra_problems: further problem lines found by the caller (e.g. a model-output key).
        names: contract key -> the key the module reads instead (``set_keys``); the renamed
            key is checked against the contract key's spec.
    """
    renamed = tuple((k, v) for k, v in (names or {}).items() if k in keys and k != v)
    spec = _observation_subspec(
        int(num_cameras), int(image_size[0]), int(image_size[1]), tuple(keys), renamed
    )
    problems = check(td, spec) + list(extra_problems)
    if problems:
        raise ContractError(problems, where)


def check_bev_features(td: TensorDictBase, key, channels: int, where: str):
    """``td[key]``, a ``[*td.batch_size, channels, H, W]`` BEV; else :class:`ContractError`
    naming the key (missing, or its shape against the expected one)."""
    bev = td.get(key, None)
    if bev is None:
        raise ContractError([f"{K.key_name(key)}: missing"], where)
    if bev.dim() != td.batch_dims + 3 or bev.shape[-3] != channels:
        raise ContractError(
            [f"{K.key_name(key)}: shape {list(bev.shape)}, expected [..., {channels}, H, W]"],
            where,
        )
    return bev
