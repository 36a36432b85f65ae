import pytest
import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer, TensorStorage

from bevad.data.dataset import BevADDataset
from bevad.data.sampler import SamplerError, StreamSampler, distributed_rank, valid_starts
from tensordict_specs import keys as K
from tensordict_specs import validate
from tests.data.conftest import LENGTHS


def _rb(ds_dir, n=5, b=4, **kw):
    frames = TensorDict.load_memmap(ds_dir / "frames")
    return TensorDictReplayBuffer(
        storage=TensorStorage(frames), sampler=StreamSampler(n, **kw), batch_size=b * n
    )


def _frames(lengths):
    """Bookkeeping columns only: ``lengths[i]`` consecutive frames of episode ``i``."""
    episode = torch.cat([torch.full((n,), i) for i, n in enumerate(lengths)])
    frame = torch.cat([torch.arange(n) for n in lengths])
    return TensorDict({K.EPISODE: episode, K.FRAME: frame}, [len(episode)])


def test_valid_starts_hand_case():
    episode = torch.tensor([0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2])
    frame = torch.tensor([0, 1, 2, 0, 1, 2, 3, 0, 1, 3, 4])  # episode 2 has a gap after frame 1
    assert valid_starts(episode, frame, 3).tolist() == [0, 3, 4]
    assert valid_starts(episode, frame, 2).tolist() == [0, 1, 3, 4, 5, 7, 9]
    assert valid_starts(episode, frame, 1).tolist() == list(range(11))
    assert valid_starts(episode, frame, 12).numel() == 0


def test_snippets_are_contiguous_single_episode_with_is_init_at_start(small_dataset):
    rb = _rb(small_dataset, n=6, b=5, seed=1)
    spec = BevADDataset(small_dataset).spec()
    for _ in range(10):
        batch = rb.sample()
        assert batch.batch_size == (5, 6)
        validate(batch, spec)
        assert (batch[K.FRAME].diff(dim=1) == 1).all()
        assert (batch[K.EPISODE] == batch[K.EPISODE][:, :1]).all()
        assert batch[K.IS_INIT][:, 0].all() and not batch[K.IS_INIT][:, 1:].any()


def test_uniform_over_valid_starts(small_dataset):
    rb = _rb(small_dataset, n=10, b=50, seed=0)
    counts = torch.zeros(sum(LENGTHS), dtype=torch.int64)
    for _ in range(200):
        counts += torch.bincount(rb.sample()["index"][:, 0], minlength=counts.numel())
    starts = rb.sampler.starts(rb.storage)
    assert starts.numel() == sum(n - 10 + 1 for n in LENGTHS)
    assert set(counts.nonzero().reshape(-1).tolist()) == set(starts.tolist())
    expected = 200 * 50 / starts.numel()
    assert counts[starts].float().std() / expected < 0.2  # binomial noise ~ 1/sqrt(95) ~ 0.10


def test_seeded_and_resumable(small_dataset):
    a, b = _rb(small_dataset, seed=3), _rb(small_dataset, seed=3)
    assert torch.equal(a.sample()["index"], b.sample()["index"])
    a.sample()
    state = a.sampler.state_dict()
    after = [a.sample()["index"] for _ in range(3)]
    c = _rb(small_dataset, seed=99)
    c.sampler.load_state_dict(state)
    assert all(torch.equal(x, c.sample()["index"]) for x in after)
    with pytest.raises(SamplerError, match="snippet_length=5, this one 7"):
        StreamSampler(7).load_state_dict(state)


def test_dumps_loads_round_trip(small_dataset, tmp_path):
    a = _rb(small_dataset, seed=4)
    a.sample()
    a.sampler.dumps(tmp_path / "s")
    nxt = a.sample()["index"]
    b = _rb(small_dataset, seed=0)
    b.sampler.loads(tmp_path / "s")
    assert torch.equal(b.sample()["index"], nxt)


def test_two_ranks_draw_disjoint_episodes(small_dataset):
    seen = []
    for rank in (0, 1):
        rb = _rb(small_dataset, n=5, b=8, seed=0, rank=rank, world_size=2)
        eps = set()
        for _ in range(30):
            eps |= set(rb.sample()[K.EPISODE].reshape(-1).tolist())
        seen.append(eps)
    assert not seen[0] & seen[1]
    assert seen[0] | seen[1] == set(range(len(LENGTHS)))
    # balanced by snippet count: 26+21+36+8+29+24 = 144 -> 72/72 is possible
    loads = []
    for rank in (0, 1):
        rb = _rb(small_dataset, rank=rank, world_size=2)
        loads.append(rb.sampler.starts(rb.storage).numel())
    assert abs(loads[0] - loads[1]) <= 8


def test_split_restriction_and_errors(small_dataset):
    rb = _rb(small_dataset, n=5, b=4, episodes=[2])
    assert rb.sample()[K.EPISODE].unique().tolist() == [2]
    with pytest.raises(SamplerError, match="not a multiple of snippet_length 5"):
        rb.sampler.sample(rb.storage, 7)
    with pytest.raises(SamplerError, match="no episode in the split has 20 consecutive frames"):
        _rb(small_dataset, n=20, b=1, episodes=[3]).sample()
    with pytest.raises(SamplerError, match=r"fewer than shards=8 \(world_size=8\)"):
        _rb(small_dataset, n=5, b=1, rank=0, world_size=8).sample()
    with pytest.raises(SamplerError, match="rank 2 is not in"):
        StreamSampler(5, rank=2, world_size=2)
    with pytest.raises(SamplerError, match="snippet_length must be >= 1"):
        StreamSampler(0)


def test_distributed_defaults_without_process_group():
    assert distributed_rank() == (0, 1)
    assert distributed_rank(1, 4) == (1, 4)


def test_sequential_order_visits_non_overlapping_snippets_once_per_epoch(small_dataset):
    rb = _rb(small_dataset, n=10, b=4, order="sequential")
    starts = rb.sampler.starts(rb.storage)
    # non-overlapping windows per episode: floor(len / 10) of them (30, 25, 40, 12, 33, 28)
    assert starts.numel() == 3 + 2 + 4 + 1 + 3 + 2
    seen = []
    while True:
        seen += rb.sample()["index"][:, 0].tolist()
        if rb.sampler.ran_out:
            break
    assert seen[: starts.numel()] == starts.tolist()  # in storage order, each once
    assert len(seen) == 16 and seen[15:] == starts[:1].tolist()  # last batch filled from the start
    rb.sample()
    assert not rb.sampler.ran_out
    with pytest.raises(SamplerError, match="order must be 'random' or 'sequential'"):
        StreamSampler(5, order="shuffled")


def test_shards_make_the_global_batch_independent_of_the_rank_count(small_dataset):
    one = _rb(small_dataset, n=5, b=4, seed=3, rank=0, world_size=1, shards=2)
    two = [_rb(small_dataset, n=5, b=2, seed=3, rank=r, world_size=2, shards=2) for r in (0, 1)]
    for _ in range(6):
        whole = one.sample()
        halves = [rb.sample() for rb in two]
        # one process draws shard 0's share, then shard 1's: exactly what the two ranks draw
        assert torch.equal(whole[K.FRAME], torch.cat([h[K.FRAME] for h in halves]))
        assert torch.equal(whole[K.EPISODE], torch.cat([h[K.EPISODE] for h in halves]))
    eps = [set(torch.cat([rb.sample()[K.EPISODE][:, 0] for _ in range(20)]).tolist()) for rb in two]
    assert eps[0] and eps[1] and not eps[0] & eps[1]


def test_default_shards_keep_the_per_rank_streams(small_dataset):
    for r in (0, 1):
        plain = _rb(small_dataset, n=5, b=2, seed=4, rank=r, world_size=2)
        sharded = _rb(small_dataset, n=5, b=2, seed=4, rank=r, world_size=2, shards=2)
        for _ in range(3):
            assert torch.equal(plain.sample()[K.FRAME], sharded.sample()[K.FRAME])


def test_shard_errors_and_state(small_dataset, tmp_path):
    with pytest.raises(SamplerError, match="shards=3 must be a positive multiple of world_size=2"):
        StreamSampler(5, rank=0, world_size=2, shards=3)
    rb = _rb(small_dataset, n=5, b=3, rank=0, world_size=1, shards=2)
    with pytest.raises(SamplerError, match="3 snippets per batch do not split evenly over"):
        rb.sample()
    rb = _rb(small_dataset, n=5, b=4, seed=9, rank=0, world_size=1, shards=2)
    rb.sample()
    rb.sampler.dumps(tmp_path)
    want = rb.sample()[K.FRAME]
    fresh = _rb(small_dataset, n=5, b=4, seed=9, rank=0, world_size=1, shards=2)
    fresh.sampler.loads(tmp_path)
    assert torch.equal(fresh.sample()[K.FRAME], want)
    other = StreamSampler(5, seed=9, rank=0, world_size=1, shards=1)
    with pytest.raises(SamplerError, match="checkpoint sampler has shards=2, this one 1"):
        other.load_state_dict(rb.sampler.state_dict())


def test_start_weights_draw_rows_in_proportion_and_never_a_zero_weight():
    from bevad.data.sampler import drive_off_weights

    frames = _frames([40])  # one 40-frame episode
    weights = torch.zeros(40, dtype=torch.float64)
    weights[[3, 7]] = torch.tensor([1.0, 3.0], dtype=torch.float64)
    sampler = StreamSampler(1, seed=0, start_weights=weights)
    rows, _ = sampler.sample(TensorStorage(frames), 4000)
    drawn = rows.reshape(-1)
    assert set(drawn.tolist()) == {3, 7}
    assert (drawn == 7).float().mean().item() == pytest.approx(0.75, abs=0.03)
    # the drive-off weighting: standstill frames whose plan travels > 1 m, the others 1
    td = TensorDict({K.OBS_EGO_SPEED: torch.tensor([[0.0], [0.05], [0.0], [3.0]]),
                     K.TARGET_DISTANCE: torch.tensor([[0.0, 1.5], [0.2, 0.9], [0.0, 0.0], [0.6, 4.0]])},
                    [4])  # fmt: skip
    assert drive_off_weights(td, 5.0).tolist() == [5.0, 1.0, 1.0, 1.0]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"start_weights": torch.tensor([1.0, -1.0])}, "finite and >= 0"),
        ({"start_weights": torch.tensor([1.0, float("nan")])}, "finite and >= 0"),
        ({"start_weights": torch.ones(5), "order": "sequential"}, "sequential order has none"),
    ],
)
def test_bad_start_weights_are_refused(kwargs, message):
    with pytest.raises(SamplerError, match=message):
        StreamSampler(1, **kwargs)


def test_start_weights_must_cover_the_storage_and_some_start():
    frames = _frames([10])
    with pytest.raises(SamplerError, match="start_weights has 5 entries, the storage 10 rows"):
        StreamSampler(1, start_weights=torch.ones(5)).sample(TensorStorage(frames), 2)
    with pytest.raises(SamplerError, match="every snippet start has weight 0"):
        StreamSampler(1, start_weights=torch.zeros(10)).sample(TensorStorage(frames), 2)
