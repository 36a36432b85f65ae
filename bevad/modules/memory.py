"""Streaming BEV memory and the perception stack that runs with it (paper supplement, "Model").

:class:`BEVMemory` holds the BEV of the previous step of every stream and hands it to the next
step, detached (no back-propagation through time) and warped into the current ego frame. Where
``is_init`` is True (a stream starts), or when the memory is empty, it hands over zeros and
``bev.prev_valid = False`` ("no history"), and the BEV encoder lets the current queries stand in.

:class:`StreamingBEV` chains image encoder -> memory read -> BEV encoder -> memory write:

* ``forward(td)`` with ``td.batch_size == [B]`` runs one step (closed loop: one call per tick; the
  memory persists across calls);
* ``forward(td)`` with ``[B, T]`` (or :meth:`StreamingBEV.forward_snippet`) runs a training
  snippet step by step along T and stacks the outputs, exactly as the same frames would be run
  one call at a time. A snippet whose first frame has ``is_init`` False continues the stream
  from the previous call (the stream sampler feeds consecutive snippets of each stream to the
  same batch slot).

``mode="recurrent"`` is the UniAD way the paper compares against: for every frame t of a
snippet, the BEVs of the ``history`` frames before it (within the snippet and the stream) are
recomputed from scratch without gradient, and the last one is the previous BEV of frame t. It
costs ``history`` extra no-grad BEV passes per trained frame; ``benchmarks/bench_memory.py``
measures both. In a single-step call (closed loop) both modes use the cached previous BEV, as
UniAD does at inference.

Ego-motion alignment (``ego_motion``): ``"pose"`` (default) warps the previous BEV with the
relative SE(2) between the two frames' ``obs.ego2world`` (composed with ``aug.bev_from_ego``
when the BEV camera augmentation built the BEV in a shifted / rotated frame); ``"dynamics"`` integrates it from the
mean speed and mean yaw rate of the two frames over ``dt`` with a mid-angle translation, as the
reference implementation does (it uses ground-truth poses only in a debug flag). Our simulator
and logs give exact poses, so ``"pose"`` is the default; ``"dynamics"`` is the choice for
data without good odometry.

Examples:
    >>> from tensordict_specs import ContractConfig, observation_spec, random_tensordict
    >>> cfg = PerceptionConfig.tiny(image_height=32, image_width=64)
    >>> cfg.bev.bev_height = cfg.bev.bev_width = 8
    >>> model = StreamingBEV.from_config(cfg)
    >>> spec = observation_spec(ContractConfig(image_height=32, image_width=64))
    >>> td = model(random_tensordict(spec, (2, 3)))
    >>> td["bev", "features"].shape, td["bev", "prev_valid"][0, :, 0].tolist()
    (torch.Size([2, 3, 64, 8, 8]), [False, True, True])
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from bevad.geometry import invert_se3, se2_matrix
from bevad.modules.backbone import ImageEncoder, ImageEncoderModule
from bevad.modules.bev_encoder import BEVEncoder, BEVEncoderModule, BEVGrid
from bevad.modules.configuration_bevad import MemoryConfig, PerceptionConfig
from tensordict_specs import ContractError
from tensordict_specs import keys as K
from tensordict_specs.accepted_keys import AcceptedKeysMixin

__all__ = [
    "BEVMemory",
    "MemoryConfig",
    "PerceptionConfig",
    "StreamingBEV",
    "relative_motion",
    "warp_bev",
]

log = logging.getLogger(__name__)


def relative_motion(
    ego_motion: str,
    *,
    prev_ego2world: torch.Tensor | None = None,
    ego2world: torch.Tensor | None = None,
    prev_speed_yaw: torch.Tensor | None = None,
    speed_yaw: torch.Tensor | None = None,
    dt: float = 0.2,
) -> torch.Tensor:
    """``[B, 3, 3]`` SE(2) map from current ego coordinates to the previous ego frame.

    Args:
        ego_motion: ``"pose"`` or ``"dynamics"``.

    Keyword Args:
        prev_ego2world: ``[B, 4, 4]`` (pose mode).
        ego2world: ``[B, 4, 4]`` (pose mode).
        prev_speed_yaw: ``[B, 2]`` speed and yaw rate of the previous frame (dynamics mode).
        speed_yaw: ``[B, 2]`` of the current frame (dynamics mode).
        dt: seconds between the frames (dynamics mode).

    Returns:
        ``T_prev<-cur`` as SE(2) matrices.

    Examples:
        >>> e0 = torch.eye(4)[None]
        >>> e1 = torch.eye(4)[None].clone(); e1[0, 0, 3] = 2.0  # moved 2 m forward
        >>> relative_motion("pose", prev_ego2world=e0, ego2world=e1)[0, :2, 2].tolist()
        [2.0, 0.0]
    """
    if ego_motion == "pose":
        rel = invert_se3(prev_ego2world) @ ego2world
        yaw = torch.atan2(rel[:, 1, 0], rel[:, 0, 0])
        return se2_matrix(torch.stack([rel[:, 0, 3], rel[:, 1, 3], yaw], -1))
    mean = 0.5 * (prev_speed_yaw + speed_yaw)
    dyaw = mean[:, 1] * dt
    dist = mean[:, 0] * dt
    return se2_matrix(
        torch.stack([dist * torch.cos(dyaw / 2), dist * torch.sin(dyaw / 2), dyaw], -1)
    )


def warp_bev(bev: torch.Tensor, cur_to_prev: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """Resample a previous BEV onto the current grid.

    Args:
        bev: ``[B, C, H, W]`` BEV built in the previous ego frame.
        cur_to_prev: ``[B, 3, 3]`` SE(2), current ego coordinates -> previous ego coordinates.
        grid: the BEV grid (same for both frames).

    Returns:
        ``[B, C, H, W]``; cells whose previous location falls off the grid are zero.

    Examples:
        >>> g = BEVGrid(4, 4, (-4.0, 4.0), (-4.0, 4.0))  # 2 m cells
        >>> bev = torch.zeros(1, 1, 4, 4); bev[0, 0, 1, 1] = 1.0
        >>> fwd = se2_matrix(torch.tensor([[2.0, 0.0, 0.0]]))  # the car drove 2 m forward
        >>> warp_bev(bev, fwd, g)[0, 0].nonzero().tolist()  # the content moves one row back
        [[2, 1]]
    """
    centres = grid.cell_centres(bev.device).view(1, -1, 2)
    rot, trans = cur_to_prev[:, :2, :2].to(bev.dtype), cur_to_prev[:, :2, 2].to(bev.dtype)
    prev_xy = centres @ rot.transpose(1, 2) + trans.unsqueeze(1)
    uv = grid.ego_to_normalized(prev_xy).view(bev.shape[0], grid.height, grid.width, 2)
    return F.grid_sample(
        bev, 2.0 * uv - 1.0, mode="bilinear", padding_mode="zeros", align_corners=False
    )


def _bev_from_ego(td: TensorDictBase, k: MemoryKeys) -> torch.Tensor | None:
    aug = td.get(k.aug_bev_from_ego, None)
    return None if aug is None else aug.float().detach()


def _bev2world(td: TensorDictBase, k: MemoryKeys) -> torch.Tensor:
    """``[B, 4, 4]`` pose of the frame the BEV is built in (the augmented BEV frame if any)."""
    ego2world = td.get(k.ego2world).float()
    aug = _bev_from_ego(td, k)
    return ego2world if aug is None else ego2world @ invert_se3(aug)


def _in_bev_frames(
    cur_to_prev: torch.Tensor, prev_aug: torch.Tensor | None, aug: torch.Tensor | None
) -> torch.Tensor:
    """Ego-frame SE(2) motion -> between the (augmented) BEV frames of the two steps."""
    if prev_aug is None and aug is None:
        return cur_to_prev
    rel = torch.zeros(
        *cur_to_prev.shape[:-2], 4, 4, dtype=cur_to_prev.dtype, device=cur_to_prev.device
    )
    rel[..., :2, :2] = cur_to_prev[..., :2, :2]
    rel[..., :2, 3] = cur_to_prev[..., :2, 2]
    rel[..., 2, 2] = rel[..., 3, 3] = 1.0
    if prev_aug is not None:
        rel = prev_aug @ rel
    if aug is not None:
        rel = rel @ invert_se3(aug)
    yaw = torch.atan2(rel[..., 1, 0], rel[..., 0, 0])
    return se2_matrix(torch.stack([rel[..., 0, 3], rel[..., 1, 3], yaw], -1))


def _speed_yaw(td: TensorDictBase, k: MemoryKeys) -> torch.Tensor:
    return torch.cat([td.get(k.ego_speed), td.get(k.ego_yaw_rate)], -1).float()


@dataclass
class MemoryKeys:
    """Keys :class:`BEVMemory` reads and writes (rename with ``set_keys``)."""

    is_init: str | tuple = K.IS_INIT
    ego2world: str | tuple = K.OBS_EGO2WORLD
    ego_speed: str | tuple = K.OBS_EGO_SPEED
    ego_yaw_rate: str | tuple = K.OBS_EGO_YAW_RATE
    aug_bev_from_ego: str | tuple = K.AUG_BEV_FROM_EGO
    prev_features: str | tuple = K.BEV_PREV_FEATURES
    prev_valid: str | tuple = K.BEV_PREV_VALID
    bev: str | tuple = K.BEV_FEATURES


class BEVMemory(AcceptedKeysMixin, nn.Module):
    """The previous BEV of each stream (batch slot), detached, plus its pose.

    Args:
        cfg: memory settings.
        grid: the BEV grid.
        channels: C of the BEV.

    State (not parameters, not saved): ``bev [B, C, H, W]``, ``ego2world [B, 4, 4]``,
    ``speed_yaw [B, 2]``, ``valid [B]``. A batch size change clears it (logged).
    """

    _AcceptedKeys = MemoryKeys

    def __init__(self, cfg: MemoryConfig, grid: BEVGrid, channels: int):
        super().__init__()
        self.cfg, self.grid, self.channels = cfg, grid, channels
        self.reset()
        self._init_keys()

    def _refresh_keys(self) -> None:
        k = self.tensor_keys
        self.in_keys = [*self._read_keys(), k.bev]
        self.out_keys = [k.prev_features, k.prev_valid]

    def reset(self) -> None:
        """Forget every stream."""
        self.bev = self.ego2world = self.speed_yaw = self.valid = self.bev_from_ego = None

    def _read_keys(self) -> list:
        k = self.tensor_keys
        if self.cfg.ego_motion == "pose":
            return [k.is_init, k.ego2world]
        return [k.is_init, k.ego_speed, k.ego_yaw_rate]

    def read(self, td: TensorDictBase) -> TensorDictBase:
        """Write ``bev.prev_features`` ``[B, C, H, W]`` and ``bev.prev_valid`` ``[B, 1]``.

        Args:
            td: one step, ``batch_size [B]``, with ``is_init`` and ``obs.ego2world`` (pose mode)
                or ``obs.ego.speed`` / ``obs.ego.yaw_rate`` (dynamics mode).

        Returns:
            ``td``.
        """
        k = self.tensor_keys
        missing = [K.key_name(key) for key in self._read_keys() if td.get(key, None) is None]
        if missing:
            raise ContractError([f"{m}: missing" for m in missing], type(self).__name__)
        b = td.batch_size[0]
        is_init = td.get(k.is_init).reshape(b).bool()
        if self.bev is not None and self.bev.shape[0] != b:
            log.info(
                "BEVMemory: batch size changed %d -> %d, clearing the memory", self.bev.shape[0], b
            )
            self.reset()
        h, w = self.grid.height, self.grid.width
        if self.bev is None:
            device = td.get(k.is_init).device
            prev = torch.zeros(b, self.channels, h, w, device=device)
            valid = torch.zeros(b, dtype=torch.bool, device=device)
        else:
            valid = self.valid & ~is_init
            if self.cfg.ego_motion == "pose":
                motion = relative_motion(
                    "pose", prev_ego2world=self.ego2world, ego2world=_bev2world(td, k)
                )
            else:
                motion = relative_motion(
                    "dynamics",
                    prev_speed_yaw=self.speed_yaw,
                    speed_yaw=_speed_yaw(td, k),
                    dt=self.cfg.dt,
                )
                motion = _in_bev_frames(motion, self.bev_from_ego, _bev_from_ego(td, k))
            prev = warp_bev(self.bev, motion, self.grid)
            prev = prev * valid.view(b, 1, 1, 1).to(prev.dtype)
        td.set(k.prev_features, prev)
        td.set(k.prev_valid, valid.view(b, 1))
        return td

    def write(self, td: TensorDictBase) -> None:
        """Store this step's ``bev.features`` (detached) and pose for the next step."""
        k = self.tensor_keys
        self.bev = td.get(k.bev).detach()
        if self.cfg.ego_motion == "pose":
            self.ego2world = _bev2world(td, k).detach()
        else:
            self.speed_yaw = _speed_yaw(td, k).detach()
            self.bev_from_ego = _bev_from_ego(td, k)
        self.valid = torch.ones(self.bev.shape[0], dtype=torch.bool, device=self.bev.device)


def _union_of_keys(name: str, *parts: type) -> type:
    """A keys dataclass with every field of ``parts`` (the first default of a shared name wins)."""
    fields: dict[str, tuple] = {}
    for part in parts:
        for f in dataclasses.fields(part):
            fields.setdefault(f.name, (f.name, f.type, dataclasses.field(default=f.default)))
    return dataclasses.make_dataclass(name, list(fields.values()))


#: Keys :class:`StreamingBEV` reads and writes: the union of its three parts' keys (``set_keys`` on
#: the stage renames a key in every part that uses it).
PerceptionKeys = _union_of_keys(
    "PerceptionKeys",
    ImageEncoderModule._AcceptedKeys,
    BEVEncoderModule._AcceptedKeys,
    MemoryKeys,
)


class StreamingBEV(AcceptedKeysMixin, TensorDictModuleBase):
    """Images -> image features -> BEV, with the streaming (or recurrent) memory.

    Reads ``obs.images``, ``obs.intrinsics``, ``obs.cam2ego``, ``obs.ego.*``, ``obs.command``,
    ``obs.ego2world``, ``is_init``; writes ``image.features`` (optional), ``bev.prev_features``,
    ``bev.prev_valid``, ``bev.features``, ``bev.visible``. Works on ``[B]`` (one step) and
    ``[B, T]`` (a snippet, step by step); an unbatched ``[]`` tensordict is treated as ``B = 1``.

    Args:
        image_encoder: writes ``image.features``.
        bev_encoder: writes ``bev.features``.
        memory: the cache of previous BEVs.

    Keyword Args:
        keep_image_features: keep ``image.features`` in the output.
    """

    def __init__(
        self,
        image_encoder: ImageEncoderModule,
        bev_encoder: BEVEncoderModule,
        memory: BEVMemory,
        *,
        keep_image_features: bool = True,
    ):
        super().__init__()
        self.image_encoder, self.bev_encoder, self.memory = image_encoder, bev_encoder, memory
        self.keep_image_features = keep_image_features
        self._init_keys()

    _AcceptedKeys = PerceptionKeys

    def set_keys(self, **renames):
        """Rename keys of the stage, in every part that reads or writes them; returns self."""
        super().set_keys(**renames)  # checks the names, updates tensor_keys
        current = dataclasses.asdict(self.tensor_keys)
        for part in (self.image_encoder, self.bev_encoder, self.memory):
            names = {f.name for f in dataclasses.fields(part._AcceptedKeys)}
            part.set_keys(**{name: current[name] for name in renames if name in names})
        self._refresh_keys()
        return self

    def _refresh_keys(self) -> None:
        k = self.tensor_keys
        self.in_keys = list(
            dict.fromkeys(
                [*self.image_encoder.in_keys, *self.bev_encoder.in_keys, k.ego2world, k.is_init]
            )
        )
        self.out_keys = [k.prev_features, k.prev_valid, k.bev, k.visible]
        if self.keep_image_features:
            self.out_keys.insert(0, k.image_features)

    @classmethod
    def from_config(cls, cfg: PerceptionConfig) -> StreamingBEV:
        """Build the three parts from a :class:`PerceptionConfig`."""
        size = (cfg.image_height, cfg.image_width)
        image = ImageEncoderModule(
            ImageEncoder(cfg.backbone, cfg.bev.embed_dim),
            num_cameras=cfg.num_cameras,
            image_size=size,
            validate_inputs=cfg.validate_inputs,
        )
        bev = BEVEncoderModule(
            BEVEncoder(cfg.bev),
            num_cameras=cfg.num_cameras,
            image_size=size,
            validate_inputs=cfg.validate_inputs,
        )
        memory = BEVMemory(cfg.memory, cfg.bev.grid, cfg.bev.embed_dim)
        return cls(image, bev, memory, keep_image_features=cfg.keep_image_features)

    @property
    def mode(self) -> str:
        """``"streaming"`` or ``"recurrent"`` (from the memory config)."""
        return self.memory.cfg.mode

    def train(self, mode: bool = True) -> StreamingBEV:
        """Switch train/eval and clear the memory (the reference does the same)."""
        super().train(mode)
        self.memory.reset()
        return self

    def reset(self) -> None:
        """Forget every stream (e.g. before a new closed-loop episode)."""
        self.memory.reset()

    def _encode(self, td: TensorDictBase, memory: BEVMemory) -> TensorDictBase:
        memory.read(td)
        self.image_encoder(td)
        self.bev_encoder(td)
        memory.write(td)
        if not self.keep_image_features:
            td.exclude(self.tensor_keys.image_features, inplace=True)
        return td

    def forward_step(self, td: TensorDictBase) -> TensorDictBase:
        """One step of ``[B]`` streams; the memory carries over to the next call."""
        return self._encode(td, self.memory)

    def forward_snippet(self, td: TensorDictBase) -> TensorDictBase:
        """A ``[B, T]`` snippet, step by step along T; outputs are stacked to ``[B, T, ...]``."""
        if td.batch_dims != 2:
            raise ValueError(
                f"StreamingBEV.forward_snippet expects batch_size [B, T], got {list(td.batch_size)}"
            )
        steps = []
        with self._checked_once(td):
            for t in range(td.batch_size[1]):
                frame = td[:, t]
                if self.mode == "recurrent":
                    self._encode(frame, self._recurrent_history(td, t))
                else:
                    self._encode(frame, self.memory)
                steps.append(frame.select(*self.out_keys, strict=False))
        td.update(torch.stack(steps, dim=1))
        return td

    @contextlib.contextmanager
    def _checked_once(self, td: TensorDictBase):
        """Check a whole snippet's inputs once, then run its steps without per-step checks."""
        image, bev = self.image_encoder, self.bev_encoder
        flags = (image.validate_inputs, bev.validate_inputs)
        if flags[0]:
            image.check_inputs(td)
        if flags[1]:
            bev.check_inputs(td, bev._image_size(td), features=False)
        image.validate_inputs = bev.validate_inputs = False
        try:
            yield
        finally:
            image.validate_inputs, bev.validate_inputs = flags

    def forward_window(self, td: TensorDictBase) -> TensorDictBase:
        """One UniAD training sample: a ``[B, T]`` window, supervised at its last frame only.

        The BEVs of the last ``history`` frames before the last one are rebuilt without gradient
        (starting with no history), then the last frame is encoded with gradient. This is the
        recurrent baseline of ``benchmarks/bench_memory.py`` (T = history + 1); the persistent
        memory is not touched.

        Args:
            td: ``[B, T]`` consecutive frames.

        Returns:
            The last frame, ``[B]``, with the output keys written.
        """
        if td.batch_dims != 2:
            raise ValueError(
                f"StreamingBEV.forward_window expects batch_size [B, T], got {list(td.batch_size)}"
            )
        last = td.batch_size[1] - 1
        with self._checked_once(td):
            return self._encode(td[:, last], self._recurrent_history(td, last))

    def _recurrent_history(self, td: TensorDictBase, t: int) -> BEVMemory:
        """A fresh memory holding frame ``t - 1``'s BEV, recomputed without gradient (UniAD).

        The chain starts ``history`` frames back (or at the snippet start) with no history, like
        a UniAD sample; an ``is_init`` inside the chain resets it as usual.
        """
        memory = BEVMemory(self.memory.cfg, self.memory.grid, self.memory.channels)
        memory.set_keys(**dataclasses.asdict(self.memory.tensor_keys))
        with torch.no_grad():
            for s in range(max(0, t - self.memory.cfg.history), t):
                self._encode(td[:, s], memory)
        return memory

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """Dispatch on ``td.batch_size``: ``[]`` / ``[B]`` one step, ``[B, T]`` a snippet."""
        if td.batch_dims == 0:
            out = self.forward_step(td.unsqueeze(0))
            td.update(out.select(*self.out_keys, strict=False).squeeze(0))
            return td
        if td.batch_dims == 1:
            return self.forward_step(td)
        if td.batch_dims == 2:
            return self.forward_snippet(td)
        raise ValueError(
            f"StreamingBEV: batch_size must be [], [B] or [B, T], got {list(td.batch_size)}"
        )
