"""The on-the-fly JPEG mode: images decoded from the source MCAP logs at sampling time.

A dataset converted with ``bevad convert --images mcap`` stores every column except
``obs.images`` (targets, calibration, ego state, timestamps: a few KB per frame) and keeps the
source logs as the image store. :class:`McapImageStorage` gathers the stored columns like
:class:`~bevad.data.storage.SnippetStorage` and adds ``obs.images`` by reading each snippet's
time window from its log (the MCAP chunk index seeks to it) and decoding and resizing the JPEGs
exactly as ``bevad convert`` would, so samples are identical to a decoded dataset's. It serves
data too large to decode up front (e.g. on a GPU box with many cores and fast storage); JPEG
decoding costs roughly 10-100x the memmap read (``docs/benchmarks.md``).

Examples:
    >>> McapImageStorage.__mro__[1].__name__
    'SnippetStorage'
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence

import cv2
import numpy as np
import torch
from tensordict import TensorDictBase

from bevad.data.dataset import EpisodeRecord
from bevad.data.storage import SnippetStorage
from tensordict_specs import keys as K

__all__ = ["McapImageStorage"]


class _OpenLog:
    """A seekable MCAP reader over one log and its camera image topics (in rig order)."""

    def __init__(self, path: str):
        from mcap.reader import make_reader

        from bevad.logs import schema as S
        from bevad.logs.reader import LogReader

        reader = LogReader(path, decode_images=False)
        cameras = reader.cameras
        self.time_offset = reader.log_time_offset_ns  # MCAP time = offset + frame timestamp
        self.topics = {S.camera_image_topic(c.name): i for i, c in enumerate(cameras)}
        self.file = open(path, "rb")
        self.reader = make_reader(self.file)
        self.path = path

    def close(self) -> None:
        self.file.close()


class McapImageStorage(SnippetStorage):
    """A :class:`SnippetStorage` whose ``obs.images`` come from the source logs.

    Args:
        storage: the stored rows (no ``obs.images``), e.g. ``TensorDict.load_memmap(...)``.

    Keyword Args:
        episodes: the dataset's :class:`~bevad.data.dataset.EpisodeRecord` list (source paths).
        num_cameras: N_cam of the rows.
        height: stored image height.
        width: stored image width.
        max_open_logs: logs kept open at once (least recently used are closed).
        **kwargs: passed to :class:`SnippetStorage`.
    """

    def __init__(
        self,
        storage: TensorDictBase,
        *,
        episodes: Sequence[EpisodeRecord],
        num_cameras: int,
        height: int,
        width: int,
        max_open_logs: int = 16,
        **kwargs,
    ):
        super().__init__(storage, **kwargs)
        self._sources = {e.episode: e.source for e in episodes}
        self._shape = (int(num_cameras), 3, int(height), int(width))
        self._open: OrderedDict[str, _OpenLog] = OrderedDict()
        self._max_open = int(max_open_logs)
        self._lock = threading.Lock()

    def _log(self, episode: int) -> _OpenLog:
        path = self._sources.get(episode)
        if path is None:
            raise KeyError(f"episode {episode} has no source log in the manifest")
        if path in self._open:
            self._open.move_to_end(path)
            return self._open[path]
        try:
            opened = _OpenLog(path)
        except (OSError, ValueError) as err:
            raise FileNotFoundError(
                f"cannot read images of episode {episode} from {path}: {err}. An images='mcap' "
                "dataset needs its source logs in place"
            ) from err
        self._open[path] = opened
        while len(self._open) > self._max_open:
            self._open.popitem(last=False)[1].close()
        return opened

    def _decode_into(self, out: np.ndarray, episode: int, stamps: np.ndarray) -> None:
        """Fill ``out [len(stamps), N_cam, 3, H, W]`` with the images logged at ``stamps``."""
        log = self._log(episode)
        where = {int(t): i for i, t in enumerate(stamps)}
        found = np.zeros((len(stamps), len(log.topics)), bool)
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

        h, w = self._shape[2:]
        for _, channel, message in log.reader.iter_messages(
            topics=list(log.topics),
            starting_at=log.time_offset + int(stamps.min()),
            ending_at=log.time_offset + int(stamps.max()),
        ):
            row = where.get(int(message.log_time) - log.time_offset)
            if row is None:
                continue
            cam = log.topics[channel.topic]
            data = CompressedImage.FromString(message.data).data
            bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(
                    f"{log.path}: {channel.topic} at {message.log_time} ns is not a decodable JPEG"
                )
            rgb = bgr[..., ::-1]
            if rgb.shape[:2] != (h, w):
                rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
            out[row, cam] = rgb.transpose(2, 0, 1)
            found[row, cam] = True
        if not found.all():
            missing = int((~found).sum())
            raise ValueError(
                f"{log.path}: {missing} camera image(s) of the sampled frames are missing"
            )

    def get(self, index):
        rows = super().get(index)
        batch = rows.batch_size
        episode = rows.get(K.EPISODE).reshape(-1).numpy()
        stamps = rows.get(K.TIMESTAMP).reshape(-1).numpy()
        images = np.empty((episode.size, *self._shape), np.uint8)
        with self._lock:  # prefetch threads share the open readers
            for ep in np.unique(episode):
                sel = np.nonzero(episode == ep)[0]
                # Overlapping snippets share frames: decode each frame once.
                uniq, inverse = np.unique(stamps[sel], return_inverse=True)
                block = np.empty((uniq.size, *self._shape), np.uint8)
                self._decode_into(block, int(ep), uniq)
                images[sel] = block[inverse]
        rows.set(K.OBS_IMAGES, torch.from_numpy(images).reshape(*batch, *self._shape))
        return rows

    def close(self) -> None:
        """Close the open logs."""
        for log in self._open.values():
            log.close()
        self._open.clear()

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass
