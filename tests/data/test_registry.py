import pytest
import torch
from torchrl.data.datasets import load_dataset

import bevad.data  # noqa: F401  (registers "bevad:")
from bevad.data import BevADExperienceReplay, DatasetError, make_replay_buffer
from tensordict_specs import keys as K
from tensordict_specs import validate


def test_load_dataset_one_line(small_dataset):
    rb = load_dataset(f"bevad:{small_dataset}", batch_size=3, snippet_length=4)
    assert isinstance(rb, BevADExperienceReplay)
    batch = rb.sample()
    assert batch.batch_size == (3, 4)
    validate(batch, rb.spec())
    assert rb.data_path == small_dataset and rb._is_downloaded()


def test_named_dataset_under_root(small_dataset, monkeypatch):
    monkeypatch.setenv("BEVAD_DATA", str(small_dataset.parent))
    rb = load_dataset(f"bevad:{small_dataset.name}", batch_size=2, snippet_length=3)
    assert rb.sample().batch_size == (2, 3)
    with pytest.raises(DatasetError, match="dataset missing not found; tried .*`bevad convert"):
        load_dataset("bevad:missing", batch_size=2)


def test_a_relative_dataset_is_found_from_the_working_directory_first(
    small_dataset, monkeypatch, tmp_path
):
    monkeypatch.setenv("BEVAD_DATA", str(tmp_path / "named"))
    monkeypatch.chdir(small_dataset.parent.parent)
    relative = small_dataset.relative_to(small_dataset.parent.parent)
    rb = make_replay_buffer(relative, batch_size=2, snippet_length=3)
    assert rb.sample().batch_size == (2, 3)
    with pytest.raises(DatasetError) as err:
        make_replay_buffer("bad/nope", batch_size=2, snippet_length=3)
    msg = str(err.value)
    assert str(small_dataset.parent.parent / "bad" / "nope") in msg  # the working directory
    assert str(tmp_path / "named" / "bad" / "nope") in msg  # and the named-dataset root


def test_make_replay_buffer_split_augment_and_eval(small_dataset):
    rb = make_replay_buffer(
        small_dataset, batch_size=4, snippet_length=5, seed=0, split=[1, 4], augment=True
    )
    batch = rb.sample()
    assert set(batch[K.EPISODE].unique().tolist()) <= {1, 4}
    assert batch[K.IS_INIT][:, 0].all() and not batch[K.IS_INIT][:, 1:].any()
    T = batch[K.AUG_BEV_FROM_EGO]
    assert not torch.allclose(T, torch.eye(4).expand_as(T))
    validate(batch, rb.spec())
    rb.set_augmentation(False)
    plain = rb.sample()
    assert plain.get(K.AUG_BEV_FROM_EGO, None) is None
    val = make_replay_buffer(small_dataset, 2, 5, split="val", val_fraction=0.3)
    train = make_replay_buffer(small_dataset, 2, 5, split="train", val_fraction=0.3)
    assert not set(val.episodes) & set(train.episodes)


def test_prefetch_gives_the_same_batches(small_dataset):
    a = make_replay_buffer(small_dataset, 2, 5, seed=7, prefetch=2)
    b = make_replay_buffer(small_dataset, 2, 5, seed=7)
    for _ in range(3):
        assert torch.equal(a.sample()[K.FRAME], b.sample()[K.FRAME])


def test_transforms_see_snippet_is_init(small_dataset):
    from torchrl.envs.transforms import Transform

    seen = []

    class Record(Transform):
        def forward(self, tensordict):
            seen.append(tensordict[K.IS_INIT][..., 0].clone())
            return tensordict

    rb = make_replay_buffer(small_dataset, 3, 4, transform=Record())
    rb.sample()
    assert seen[0].tolist() == [[True, False, False, False]] * 3


def test_sequential_validation_buffer(small_dataset):
    rb = make_replay_buffer(small_dataset, 2, 10, split="val", val_fraction=0.3, order="sequential")
    batch = rb.sample()
    assert batch.batch_size == (2, 10)
    assert set(batch[K.EPISODE].reshape(-1).tolist()) <= set(rb.episodes)
