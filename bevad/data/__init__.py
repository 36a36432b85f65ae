"""Training data: logs -> memmapped TensorDict dataset, the stream sampler, BEV augmentation.

Importing this package registers the ``bevad:`` prefix with TorchRL's dataset registry
(``torchrl.data.datasets.load_dataset("bevad:DATASET_DIR", batch_size=8, snippet_length=20)``).

Modules: :mod:`~bevad.data.targets` (training targets from the logged future),
:mod:`~bevad.data.frames` (episode records -> contract rows), :mod:`~bevad.data.dataset` (the
on-disk dataset), :mod:`~bevad.data.convert` (``bevad convert``), :mod:`~bevad.data.sampler`
(stream sampler), :mod:`~bevad.data.storage` (block-copy snippet storage),
:mod:`~bevad.data.augmentation` (BEV camera augmentation), :mod:`~bevad.data.splits`,
:mod:`~bevad.data.registry` (TorchRL dataset + ``make_replay_buffer``).
"""

from bevad.data.augmentation import AugmentationConfig, BEVAugmentation, apply_bev_transform
from bevad.data.dataset import AlreadyConvertedError, BevADDataset, DatasetError, EpisodeRecord
from bevad.data.frames import ConversionError, ConvertConfig, episode_to_tensordict
from bevad.data.registry import BevADExperienceReplay, make_replay_buffer
from bevad.data.sampler import SamplerError, StreamSampler
from bevad.data.splits import SplitError, resolve_split, scaling_splits, train_val_split
from bevad.data.storage import SnippetStorage
from bevad.data.targets import TargetConfig

__all__ = [
    "AlreadyConvertedError",
    "AugmentationConfig",
    "BEVAugmentation",
    "BevADDataset",
    "BevADExperienceReplay",
    "ConversionError",
    "ConvertConfig",
    "DatasetError",
    "EpisodeRecord",
    "SamplerError",
    "SnippetStorage",
    "SplitError",
    "StreamSampler",
    "TargetConfig",
    "apply_bev_transform",
    "episode_to_tensordict",
    "make_replay_buffer",
    "resolve_split",
    "scaling_splits",
    "train_val_split",
]
