"""Valid random tensordicts for a spec: test fixtures and notebook toys."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict
from torchrl.data import Binary, Bounded, Composite, OneHot

from tensordict_specs import keys as K

__all__ = ["random_tensordict"]


def _random_leaf(spec, batch: tuple[int, ...], gen: torch.Generator) -> torch.Tensor:
    shape = (*batch, *spec.shape)
    if isinstance(spec, OneHot):
        n = spec.shape[-1]
        idx = torch.randint(n, shape[:-1], generator=gen)
        return torch.nn.functional.one_hot(idx, n).to(spec.dtype)
    if isinstance(spec, Binary):
        return torch.rand(shape, generator=gen) < 0.5
    if isinstance(spec, Bounded):
        low, high = spec.space.low.min().item(), spec.space.high.max().item()
        if spec.dtype.is_floating_point:
            return (low + (high - low) * torch.rand(shape, generator=gen)).to(spec.dtype)
        return torch.randint(int(low), int(high) + 1, shape, generator=gen).to(spec.dtype)
    if spec.dtype.is_floating_point:
        return torch.randn(shape, generator=gen).to(spec.dtype)
    if spec.dtype == torch.bool:
        return torch.rand(shape, generator=gen) < 0.5
    return torch.randint(0, 10, shape, generator=gen).to(spec.dtype)


def _eye(n: int, batch: tuple[int, ...], lead: tuple[int, ...] = ()) -> torch.Tensor:
    return torch.eye(n).expand(*batch, *lead, n, n).clone()


def random_tensordict(
    spec: Composite, batch_size: Sequence[int] = (), *, seed: int = 0
) -> TensorDict:
    """A tensordict of random values that passes :func:`tensordict_specs.validate` for ``spec``.

    Geometry leaves get plausible values rather than noise: ``cam2ego``/``ego2world`` are proper
    rigid transforms, intrinsics are a pinhole with the principal point at the image centre, box
    masks are a prefix, and ``is_init`` is set at the first step of a ``[B, T]`` stream.

    Args:
        spec: a per-frame ``Composite`` spec.
        batch_size: leading batch dims, e.g. ``()``, ``(B,)`` or ``(B, T)``.

    Keyword Args:
        seed: seed of the private generator (global RNG state is not touched).

    Returns:
        A ``TensorDict`` with ``batch_size``.

    Examples:
        >>> from tensordict_specs import ContractConfig, plan_spec
        >>> td = random_tensordict(plan_spec(ContractConfig()), (4,))
        >>> td["plan", "path"].shape
        torch.Size([4, 30, 2])
    """
    batch = tuple(batch_size)
    gen = torch.Generator().manual_seed(seed)
    td = TensorDict({}, batch_size=batch)
    for key, leaf in spec.items(include_nested=True, leaves_only=True):
        td[key] = _random_leaf(leaf, batch, gen)
    if K.OBS_CAM2EGO in td.keys(True):
        n = td[K.OBS_CAM2EGO].shape[-3]
        td[K.OBS_CAM2EGO] = _camera_rig(n).expand(*batch, n, 4, 4).clone()
    if K.OBS_INTRINSICS in td.keys(True):
        img = spec[K.OBS_IMAGES].shape if K.OBS_IMAGES in spec.keys(True) else (1, 3, 128, 256)
        h, w = img[-2], img[-1]
        intr = torch.tensor([[w / 2.0, 0.0, w / 2.0], [0.0, w / 2.0, h / 2.0], [0.0, 0.0, 1.0]])
        n = td[K.OBS_INTRINSICS].shape[-3]
        td[K.OBS_INTRINSICS] = intr.expand(*batch, n, 3, 3).clone()
    if K.OBS_EGO2WORLD in td.keys(True):
        td[K.OBS_EGO2WORLD] = _eye(4, batch)
    if K.IS_INIT in td.keys(True):
        is_init = torch.zeros(*batch, 1, dtype=torch.bool)
        if len(batch) >= 2:
            is_init[..., 0, :] = True
        else:
            is_init[...] = True
        td[K.IS_INIT] = is_init
    for mask_key in (K.TARGET_BOX_MASK, K.TARGET_PATH_VALID, K.TARGET_TRAJECTORY_VALID):
        if mask_key in td.keys(True):
            m = td[mask_key].shape[-1]
            count = torch.randint(0, m + 1, batch, generator=gen)
            td[mask_key] = torch.arange(m).expand(*batch, m) < count.unsqueeze(-1)
    return td


def _camera_rig(n: int) -> torch.Tensor:
    """``n`` cameras evenly spread in yaw around the roof, OpenCV optical frames."""
    from bevad.geometry import camera_to_ego

    mounts = [camera_to_ego(0.0, 0.0, 1.6, yaw=2 * torch.pi * i / n) for i in range(n)]
    return torch.stack([torch.as_tensor(m, dtype=torch.float32) for m in mounts])
