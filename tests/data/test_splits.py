import pytest

from bevad.data.dataset import EpisodeRecord
from bevad.data.splits import SplitError, resolve_split, scaling_splits, train_val_split


def _eps(n, scenarios=("a", "b", "c", "c")):
    return [
        EpisodeRecord(i, 0, 10, f"{i}.mcap", f"{i:064x}", scenario=scenarios[i % len(scenarios)])
        for i in range(n)
    ]


def test_train_val_disjoint_and_stable_under_append():
    small = train_val_split(_eps(100), 0.2)
    assert not set(small["train"]) & set(small["val"])
    assert set(small["train"]) | set(small["val"]) == set(range(100))
    assert 8 <= len(small["val"]) <= 35
    big = train_val_split(_eps(300), 0.2)
    assert set(small["val"]) <= set(big["val"]) and set(small["train"]) <= set(big["train"])
    assert train_val_split(_eps(2), 0.01)["val"] != []  # tiny datasets still get one val episode


def test_scaling_splits_cumulative_doubling_same_mix():
    eps = _eps(192)  # scenarios a, b: 48 each; c: 96
    splits = scaling_splits(eps, num_splits=5)
    assert [len(s) for s in splits] == [12, 24, 48, 96, 192]
    # uneven counts round up per scenario: 40/16 -> 3, 80/16 -> 5
    assert len(scaling_splits(_eps(160), num_splits=5)[0]) == 3 + 3 + 5
    for small, big in zip(splits, splits[1:], strict=False):
        assert set(small) <= set(big)
    scen = {e.episode: e.scenario for e in eps}
    for s in splits:
        counts = {k: sum(scen[i] == k for i in s) for k in "abc"}
        assert counts["c"] == counts["a"] + counts["b"] and counts["a"] == counts["b"]


def test_scaling_splits_from_world_membership():
    eps = _eps(6)
    for e, k in zip(eps, [0, 1, 1, 2, 2, 2], strict=True):
        e.parameters["scaling_split"] = k
    assert scaling_splits(eps, num_splits=3) == [[0], [0, 1, 2], [0, 1, 2, 3, 4, 5]]


def test_resolve_split_names_and_errors():
    eps = _eps(40)
    assert resolve_split(eps, None) is None and resolve_split(eps, "all") is None
    train = resolve_split(eps, "train", val_fraction=0.25)
    assert set(resolve_split(eps, "scaling_4", val_fraction=0.25)) == set(train)
    assert resolve_split(eps, [3, 1]) == [1, 3]
    with pytest.raises(
        SplitError, match="unknown split 'tain'; valid: all, train, val, scaling_0.*train_<n>"
    ):
        resolve_split(eps, "tain")
    with pytest.raises(SplitError, match=r"episodes \[99\] are not in the dataset"):
        resolve_split(eps, [99])
    with pytest.raises(SplitError, match="split 'val' holds no episodes"):
        resolve_split(eps, "val", val_fraction=0.0)


def test_world_train_n_split_from_collect_log_names():
    eps = [
        EpisodeRecord(i, 0, 10, f"/logs/episode_{j:06d}.mcap", f"{i:064x}")
        for i, j in enumerate([3, 0, 7, 1, 2])
    ]
    assert resolve_split(eps, "train_2") == [1, 3]  # collection indices 0 and 1
    assert resolve_split(eps, "train_4") == [0, 1, 3, 4]
    with pytest.raises(SplitError, match="needs logs named episode_<index>.mcap"):
        resolve_split([*eps, EpisodeRecord(5, 0, 10, "/x/other.mcap", "f" * 64)], "train_2")
