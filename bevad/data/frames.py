"""One episode of world records -> contract rows: images resized once, observations, targets.

:func:`episode_to_tensordict` is the heart of ``bevad convert``. It takes plain records
(:class:`~bevad.logs.records.EpisodeInfo` and a list of :class:`~bevad.logs.records.Frame`), so it
is tested with hand-made frames and does not care where they came from (an MCAP log, the
simulator, a test).

Images: every camera is resized to the dataset size with ``cv2.INTER_AREA`` (the right filter for
down-scaling) and stored as ``uint8 [N_cam, 3, H, W]``. Pixel convention (OpenCV's, the rig's):
the centre of pixel ``(row i, col j)`` is ``(u, v) = (j, i)`` and the image spans
``u in [-0.5, W - 0.5]``. A resize by ``sx = W_out / W_in`` (which ``cv2.resize`` does edge to
edge) maps ``u + 0.5 -> (u + 0.5) * sx``, hence ``fx' = fx * sx`` and
``cx' = (cx + 0.5) * sx - 0.5`` (the same with ``sy`` for ``fy``, ``cy``).

Examples:
    >>> import numpy as np
    >>> K = np.array([[100.0, 0, 64], [0, 100.0, 32], [0, 0, 1]])
    >>> scale_intrinsics(K, 0.5, 0.25).tolist()
    [[50.0, 0.0, 31.75], [0.0, 25.0, 7.625], [0.0, 0.0, 1.0]]
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
from tensordict import TensorDict

from bevad.data.targets import TargetConfig, episode_targets
from bevad.geometry import se2_to_se3
from tensordict_specs import ContractConfig, frame_spec, validate
from tensordict_specs import keys as K

__all__ = [
    "ConversionError",
    "ConvertConfig",
    "episode_to_tensordict",
    "resize_images",
    "scale_intrinsics",
    "validate_rows",
]


#: where the images of a dataset live: in the memmap, or in the source MCAP logs
IMAGE_MODES = ("decoded", "mcap")


class ConversionError(ValueError):
    """An episode cannot be converted (names the episode/frame and what is wrong)."""


@dataclass
class ConvertConfig:
    """How logs become dataset rows.

    Args:
        image_height: H of the stored images (pixels).
        image_width: W of the stored images (pixels).
        images: ``"decoded"`` stores the resized images in the memmap (fast to sample);
            ``"mcap"`` stores every other column and decodes the JPEGs from the source logs on
            each sample (:class:`bevad.data.lazy_images.McapImageStorage`), for data too large
            to decode up front.
        targets: horizons and box settings of the training targets.
    """

    image_height: int = 128
    image_width: int = 256
    images: str = "decoded"
    targets: TargetConfig = field(default_factory=TargetConfig)

    def __post_init__(self) -> None:
        if self.images not in IMAGE_MODES:
            raise ValueError(
                f"ConvertConfig.images (--images) must be one of {IMAGE_MODES}, got {self.images!r}"
            )
        for name in ("image_height", "image_width"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(
                    f"ConvertConfig.{name} (--height/--width) must be > 0, got {value!r}"
                )

    def contract(self, num_cameras: int) -> ContractConfig:
        """The :class:`~tensordict_specs.ContractConfig` that rows of this config satisfy."""
        t = self.targets
        return ContractConfig(
            num_cameras=num_cameras,
            image_height=self.image_height,
            image_width=self.image_width,
            num_trajectory_steps=t.num_trajectory_steps,
            trajectory_dt=t.trajectory_dt,
            num_path_points=t.num_path_points,
            path_spacing=t.path_spacing,
            num_navsim_poses=t.num_navsim_poses,
            navsim_dt=t.navsim_dt,
            max_boxes=t.max_boxes,
        )


def scale_intrinsics(intrinsics: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Pinhole ``[..., 3, 3]`` after resizing by ``sx`` (width) and ``sy`` (height).

    Exact in the OpenCV pixel convention: ``fx*sx``, ``(cx + 0.5)*sx - 0.5`` (and ``y`` alike).
    """
    out = np.array(intrinsics, dtype=np.float64, copy=True)
    out[..., 0, :] *= sx
    out[..., 1, :] *= sy
    out[..., 0, 2] += 0.5 * sx - 0.5
    out[..., 1, 2] += 0.5 * sy - 0.5
    return out


def resize_images(
    images: np.ndarray, height: int, width: int, out: np.ndarray | None = None
) -> np.ndarray:
    """RGB ``uint8 [N_cam, H_in, W_in, 3]`` -> ``uint8 [N_cam, 3, height, width]`` (INTER_AREA).

    Args:
        images: the decoded camera images.
        height: output height.
        width: output width.
        out: optional ``[N_cam, 3, height, width]`` array to write into.

    Returns:
        The resized images (``out`` when given).
    """
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ConversionError(
            f"images must be uint8 [N_cam, H, W, 3], got {images.dtype} {list(images.shape)}"
        )
    if out is None:
        out = np.empty((images.shape[0], 3, height, width), np.uint8)
    if images.shape[1:3] == (height, width):
        out[...] = images.transpose(0, 3, 1, 2)
        return out
    for i, img in enumerate(images):
        out[i] = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)
    return out


def validate_rows(
    rows: TensorDict, contract: ContractConfig, where: str | None = None, *, images: bool = True
) -> TensorDict:
    """``validate`` against ``frame_spec(contract)``, checking images by dtype and shape only.

    A uint8 image cannot leave [0, 255], so its range check (a full pass over the largest leaf)
    is skipped; every other leaf gets the full check.

    Args:
        rows: dataset rows, any batch dims.
        contract: the contract they follow.
        where: named at the start of an error.

    Keyword Args:
        images: whether rows must hold ``obs.images`` (False for ``images="mcap"`` datasets).

    Returns:
        ``rows``.
    """
    spec = frame_spec(contract)
    image_spec = spec[K.OBS_IMAGES]
    del spec[K.OBS_IMAGES]
    validate(rows, spec, where=where)
    if not images:
        return rows
    images = rows.get(K.OBS_IMAGES, None)
    want = tuple(image_spec.shape)
    if images is None or images.dtype != torch.uint8 or tuple(images.shape[-len(want) :]) != want:
        got = "missing" if images is None else f"{images.dtype} {list(images.shape)}"
        raise ConversionError(
            f"{where or 'rows'}: obs.images is {got}, expected uint8 [..., {want}]"
        )
    return rows


def _one_hot(index: int, n: int, what: str, frame_index: int) -> np.ndarray:
    if not 0 <= int(index) < n:
        raise ConversionError(f"frame {frame_index}: {what} index {index} is outside [0, {n})")
    out = np.zeros(n, bool)
    out[int(index)] = True
    return out


def episode_to_tensordict(
    info, frames: Sequence, cfg: ConvertConfig | None = None, *, episode: int = 0
) -> TensorDict:
    """Contract rows ``[T]`` for one episode: observations, bookkeeping and targets.

    Args:
        info: the episode's :class:`~bevad.logs.records.EpisodeInfo` (cameras in rig order).
        frames: its :class:`~bevad.logs.records.Frame` records in time order, with images
            (not needed when ``cfg.images == "mcap"``).
        cfg: image size and target settings (default :class:`ConvertConfig`).

    Keyword Args:
        episode: the value of the ``episode`` column (the dataset sets it on append).

    Returns:
        A ``TensorDict`` with batch size ``[T]`` that passes
        ``validate(td, frame_spec(cfg.contract(N_cam)))`` (without ``obs.images`` when
        ``cfg.images == "mcap"``); ``is_init`` is True at the first frame.

    Raises:
        ConversionError: no frames, a frame without images, a camera count or command index
            that does not match, or timestamps that do not increase.
    """
    cfg = cfg or ConvertConfig()
    frames = list(frames)
    if not frames:
        raise ConversionError("episode has no frames")
    cameras = list(info.cameras)
    n_cam = len(cameras)
    if n_cam == 0:
        raise ConversionError("episode info lists no cameras")
    h, w = cfg.image_height, cfg.image_width
    n = len(frames)
    decoded = cfg.images == "decoded"
    images = np.empty((n, n_cam, 3, h, w), np.uint8) if decoded else None
    for i, fr in enumerate(frames if decoded else ()):
        if fr.images is None:
            raise ConversionError(f"frame {fr.index} has no images (log without camera data?)")
        if len(fr.images) != n_cam:
            raise ConversionError(
                f"frame {fr.index} has {len(fr.images)} images but the episode lists {n_cam} cameras"
            )
        resize_images(fr.images, h, w, out=images[i])
    if decoded:
        src_h, src_w = np.asarray(frames[0].images).shape[1:3]
    else:  # images stay in the log: scale from the calibrated size
        src_h, src_w = cameras[0].height, cameras[0].width
    intr = np.stack([np.asarray(c.intrinsics, dtype=np.float64) for c in cameras])
    intr = scale_intrinsics(intr, w / src_w, h / src_h)
    cam2ego = np.stack([np.asarray(c.cam2ego, dtype=np.float64) for c in cameras])

    stamps = np.array([fr.timestamp_ns for fr in frames], dtype=np.int64)
    if np.any(np.diff(stamps) <= 0):
        bad = int(np.argmax(np.diff(stamps) <= 0))
        raise ConversionError(
            f"frame timestamps must increase: frame {frames[bad + 1].index} is not after "
            f"frame {frames[bad].index}"
        )
    times = (stamps - stamps[0]) * 1e-9
    poses = np.stack([np.asarray(fr.ego.pose, dtype=np.float64) for fr in frames])
    speeds = np.array([fr.ego.speed for fr in frames], dtype=np.float64)
    targets = episode_targets(
        times,
        poses,
        speeds,
        [fr.objects for fr in frames],
        cfg.targets,
        traffic_lights=[fr.traffic_lights for fr in frames],
        perturbed=[fr.control.get("steer_noise", 0.0) != 0.0 for fr in frames],
    )

    contract = cfg.contract(n_cam)
    n_cmd, n_nav = len(contract.commands), len(contract.navsim_commands)
    data = {
        K.OBS_INTRINSICS: torch.from_numpy(intr.astype(np.float32)).expand(n, n_cam, 3, 3).clone(),
        K.OBS_CAM2EGO: torch.from_numpy(cam2ego.astype(np.float32)).expand(n, n_cam, 4, 4).clone(),
        K.OBS_EGO_SPEED: torch.tensor(speeds, dtype=torch.float32)[:, None],
        K.OBS_EGO_VELOCITY: torch.tensor(
            np.stack([np.asarray(fr.ego.velocity, dtype=np.float32)[:2] for fr in frames])
        ),
        K.OBS_EGO_ACCELERATION: torch.tensor(
            np.stack([np.asarray(fr.ego.acceleration, dtype=np.float32)[:2] for fr in frames])
        ),
        K.OBS_EGO_YAW_RATE: torch.tensor([[fr.ego.yaw_rate] for fr in frames], dtype=torch.float32),
        K.OBS_COMMAND: torch.from_numpy(
            np.stack([_one_hot(fr.command, n_cmd, "command", fr.index) for fr in frames])
        ),
        K.OBS_NAVSIM_COMMAND: torch.from_numpy(
            np.stack(
                [_one_hot(fr.navsim_command, n_nav, "navsim_command", fr.index) for fr in frames]
            )
        ),
        K.OBS_EGO2WORLD: torch.from_numpy(se2_to_se3(poses).astype(np.float32)),
        K.IS_INIT: torch.zeros(n, 1, dtype=torch.bool),
        K.EPISODE: torch.full((n,), int(episode), dtype=torch.int64),
        K.FRAME: torch.tensor([fr.index for fr in frames], dtype=torch.int64),
        K.TIMESTAMP: torch.from_numpy(stamps),
    }
    data[K.IS_INIT][0] = True
    if decoded:
        data[K.OBS_IMAGES] = torch.from_numpy(images)
    for key, value in targets.items():
        data[key] = torch.from_numpy(value)
    td = TensorDict({}, batch_size=[n])
    for key, value in data.items():
        td[key] = value
    return validate_rows(
        td, contract, where=f"episode {info.scenario!r} (seed {info.seed})", images=decoded
    )
