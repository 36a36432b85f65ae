"""BEV camera augmentation (BevAD supplement, "Camera Augmentation") and speed-input noise.

Instead of warping images, the augmentation moves the BEV frame. Per snippet it draws a virtual
ego pose ``(0, dy, yaw)`` in the real ego frame, with ``yaw ~ U(-22.5 deg, 22.5 deg)`` and
``dy ~ U(-0.75 m, 0.75 m)``, and composes ``T_bev<-ego`` (the inverse of that pose) into every
camera mount and every target:

* ``obs.cam2ego <- T_bev<-ego @ cam2ego``, so the BEV encoder lifts the (untouched) images into
  the augmented grid (paper: ``T_Bev<-Cam_i = T_Bev<-Car . T_Car<-Cam_i``);
* trajectory, NAVSIM trajectory, path and box centres are mapped by ``T_bev<-ego``; headings and
  box yaws lose ``yaw``; box velocities are rotated by ``-yaw``;
* ``obs.ego2world <- ego2world @ T_ego<-bev``, so temporal alignment through the world frame
  (BEV memory warping) stays exact in the augmented frame;
* the transform used is written to ``aug.bev_from_ego`` ``[..., 4, 4]`` so it can be undone
  (e.g. to score plans in the car frame): :func:`apply_bev_transform` with its inverse.

The draw is constant within a snippet (the last batch dim is time), as the memory needs a
consistent frame along a stream. Ego velocity, acceleration and yaw rate stay in the car frame:
they describe the vehicle, as the reference's dynamics input does. Speed noise is per frame: the
speed input (and velocity x) gets ``U(-0.2, 0.2)`` m/s added and is clipped to ``[0, 20]``; the
targets keep the noise-free speed.

Examples:
    >>> import math, torch
    >>> from tensordict import TensorDict
    >>> from tensordict_specs import keys as K
    >>> td = TensorDict({K.TARGET_PATH: torch.tensor([[[1.0, 0.0]]])}, batch_size=[1])
    >>> T = bev_from_ego(torch.tensor([math.pi / 2]), torch.tensor([0.0]))
    >>> (apply_bev_transform(td, T)[K.TARGET_PATH].round(decimals=5) + 0.0).tolist()
    [[[0.0, -1.0]]]
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from bevad.geometry import invert_se3, wrap_angle
from tensordict_specs import keys as K

__all__ = [
    "AugmentationConfig",
    "BEVAugmentation",
    "add_speed_noise",
    "apply_bev_transform",
    "bev_from_ego",
]

_POSE_KEYS = (K.TARGET_TRAJECTORY, K.TARGET_NAVSIM_TRAJECTORY)  # [..., N, 3] (x, y, heading)
_POINT_KEYS = (K.TARGET_PATH, K.OBS_ROUTE)  # [..., N, 2]


@dataclass
class AugmentationConfig:
    """Ranges of the BEV augmentation (paper values by default).

    Args:
        max_yaw_deg: yaw drawn from ``U(-max_yaw_deg, max_yaw_deg)`` degrees.
        max_lateral_m: lateral offset drawn from ``U(-max_lateral_m, max_lateral_m)`` metres.
        speed_noise: speed input noise ``U(-speed_noise, speed_noise)`` m/s (0 disables).
        max_speed: the noisy speed input is clipped to ``[0, max_speed]``.
    """

    max_yaw_deg: float = 22.5
    max_lateral_m: float = 0.75
    speed_noise: float = 0.2
    max_speed: float = 20.0

    def __post_init__(self) -> None:
        for name in ("max_yaw_deg", "max_lateral_m", "speed_noise", "max_speed"):
            if getattr(self, name) < 0:
                raise ValueError(
                    f"AugmentationConfig.{name} must be >= 0, got {getattr(self, name)!r}"
                )


def bev_from_ego(yaw: torch.Tensor, lateral: torch.Tensor) -> torch.Tensor:
    """``T_bev<-ego`` ``[..., 4, 4]`` for a virtual ego at ``(0, lateral, yaw)`` in the ego frame."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    ego_from_bev = torch.zeros(*yaw.shape, 4, 4, dtype=torch.float64)
    ego_from_bev[..., 0, 0], ego_from_bev[..., 0, 1] = c, -s
    ego_from_bev[..., 1, 0], ego_from_bev[..., 1, 1] = s, c
    ego_from_bev[..., 1, 3] = lateral
    ego_from_bev[..., 2, 2] = ego_from_bev[..., 3, 3] = 1.0
    return invert_se3(ego_from_bev)


def _transform_xy(T: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Apply the planar part of ``T [..., 4, 4]`` to points ``[..., N, 2]``."""
    rot = T[..., None, :2, :2]
    return (rot @ xy[..., None])[..., 0] + T[..., None, :2, 3]


def _yaw_of(T: torch.Tensor) -> torch.Tensor:
    return torch.atan2(T[..., 1, 0], T[..., 0, 0])


def apply_bev_transform(td: TensorDictBase, bev_from_ego_: torch.Tensor) -> TensorDictBase:
    """Express a frame (or a batch of them) in the BEV frame given by ``T_bev<-ego``.

    Args:
        td: contract data with any batch dims; absent keys are skipped.
        bev_from_ego_: ``[*td.batch_size, 4, 4]`` (or broadcastable) planar rigid transforms.

    Returns:
        A new tensordict (the input is not modified) with cameras, targets, ``ego2world`` and
        ``aug.bev_from_ego`` updated (the latter composes with an earlier augmentation).
    """
    out = td.clone(False)
    keys = set(td.keys(include_nested=True, leaves_only=True))
    T = bev_from_ego_.to(torch.float64).expand(*td.batch_size, 4, 4)
    yaw = _yaw_of(T)
    if K.OBS_CAM2EGO in keys:
        cam = td.get(K.OBS_CAM2EGO)
        out.set(K.OBS_CAM2EGO, (T[..., None, :, :] @ cam.double()).to(cam.dtype))
    if K.OBS_EGO2WORLD in keys:
        e2w = td.get(K.OBS_EGO2WORLD)
        out.set(K.OBS_EGO2WORLD, (e2w.double() @ invert_se3(T)).to(e2w.dtype))
    for key in _POSE_KEYS:
        if key in keys:
            p = td.get(key)
            xy = _transform_xy(T, p[..., :2].double())
            h = wrap_angle(p[..., 2].double() + yaw[..., None])
            out.set(key, torch.cat([xy, h[..., None]], -1).to(p.dtype))
    for key in _POINT_KEYS:
        if key in keys:
            p = td.get(key)
            out.set(key, _transform_xy(T, p.double()).to(p.dtype))
    if K.TARGET_BOXES in keys:
        b = td.get(K.TARGET_BOXES)
        xy = _transform_xy(T, b[..., :2].double())
        byaw = wrap_angle(b[..., 6].double() + yaw[..., None])
        out.set(
            K.TARGET_BOXES, torch.cat([xy, b[..., 2:6].double(), byaw[..., None]], -1).to(b.dtype)
        )
    if K.TARGET_BOX_VELOCITY in keys:
        v = td.get(K.TARGET_BOX_VELOCITY)
        rot = T[..., None, :2, :2]
        out.set(K.TARGET_BOX_VELOCITY, (rot @ v.double()[..., None])[..., 0].to(v.dtype))
    prior = td.get(K.AUG_BEV_FROM_EGO, None)
    total = T if prior is None else T @ prior.double()
    out.set(K.AUG_BEV_FROM_EGO, total.to(torch.float32))
    return out


def add_speed_noise(
    td: TensorDictBase, noise: torch.Tensor, max_speed: float = 20.0
) -> TensorDictBase:
    """Add ``noise [*batch, 1]`` to the speed input and velocity x, clipped to ``[0, max_speed]``."""
    out = td.clone(False)
    keys = set(td.keys(include_nested=True, leaves_only=True))
    if K.OBS_EGO_SPEED in keys:
        sp = td.get(K.OBS_EGO_SPEED)
        out.set(K.OBS_EGO_SPEED, (sp + noise.to(sp.dtype)).clamp(0.0, max_speed))
    if K.OBS_EGO_VELOCITY in keys:
        v = td.get(K.OBS_EGO_VELOCITY).clone()
        v[..., :1] = (v[..., :1] + noise.to(v.dtype)).clamp(0.0, max_speed)
        out.set(K.OBS_EGO_VELOCITY, v)
    return out


class BEVAugmentation(Transform):
    """Random BEV frame per snippet + speed noise, on the replay buffer's sample path.

    Switched with ``enabled`` (or :meth:`set_enabled`), not with ``train()``/``eval()``:
    TorchRL's replay buffers put every transform in eval mode when they take it. Build evaluation
    buffers without it, or call ``aug.set_enabled(False)``.

    Args:
        cfg: the ranges (paper defaults).

    Keyword Args:
        seed: seed of the transform's own generator (global RNG untouched).
        enabled: apply the augmentation (False: identity).

    Examples:
        >>> from tensordict_specs import ContractConfig, frame_spec, random_tensordict
        >>> td = random_tensordict(frame_spec(ContractConfig(image_height=4, image_width=8)), (2, 3))
        >>> out = BEVAugmentation(seed=0)(td)
        >>> out["aug", "bev_from_ego"].shape  # one transform per snippet, repeated over time
        torch.Size([2, 3, 4, 4])
        >>> bool((out["aug", "bev_from_ego"][:, 0] == out["aug", "bev_from_ego"][:, 2]).all())
        True
    """

    def __init__(
        self, cfg: AugmentationConfig | None = None, *, seed: int = 0, enabled: bool = True
    ):
        super().__init__(in_keys=[], out_keys=[])
        self.cfg = cfg or AugmentationConfig()
        self.seed = int(seed)
        self.enabled = bool(enabled)
        self._generator = torch.Generator().manual_seed(self.seed)

    def set_enabled(self, enabled: bool = True) -> BEVAugmentation:
        """Turn the augmentation on (training) or off (evaluation); returns ``self``."""
        self.enabled = bool(enabled)
        return self

    def sample_transform(self, batch_size: torch.Size) -> torch.Tensor:
        """``T_bev<-ego`` ``[*batch_size, 4, 4]``, one draw per snippet (last dim is time)."""
        lead = tuple(batch_size[:-1]) if len(batch_size) >= 1 else ()
        u = torch.rand(*lead, 2, generator=self._generator, dtype=torch.float64) * 2 - 1
        yaw = u[..., 0] * math.radians(self.cfg.max_yaw_deg)
        lateral = u[..., 1] * self.cfg.max_lateral_m
        T = bev_from_ego(yaw, lateral)
        if len(batch_size) >= 1:
            T = T[..., None, :, :].expand(*batch_size, 4, 4)
        return T

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self.enabled:
            return tensordict
        out = apply_bev_transform(tensordict, self.sample_transform(tensordict.batch_size))
        if self.cfg.speed_noise > 0:
            noise = (
                torch.rand(*tensordict.batch_size, 1, generator=self._generator) * 2 - 1
            ) * self.cfg.speed_noise
            out = add_speed_noise(out, noise, self.cfg.max_speed)
        return out

    _call = forward

    def get_extra_state(self):
        # The generator rides along in state_dict(), so a resumed run draws the same transforms.
        return {"generator": self._generator.get_state(), "seed": self.seed}

    def set_extra_state(self, state) -> None:
        self._generator.set_state(state["generator"])
        self.seed = int(state["seed"])

    def __repr__(self) -> str:
        c = self.cfg
        return (
            f"{type(self).__name__}(yaw=+-{c.max_yaw_deg} deg, lateral=+-{c.max_lateral_m} m, "
            f"speed_noise=+-{c.speed_noise} m/s, enabled={self.enabled})"
        )
