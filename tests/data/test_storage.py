import torch
from tensordict import TensorDict

from bevad.data.storage import SnippetStorage


def _frames(n=40):
    return TensorDict(
        {
            "img": torch.arange(n * 3 * 160 * 160, dtype=torch.int64)
            .reshape(n, 3, 160, 160)
            .to(torch.uint8),  # > 64 KB rows
            ("t", "x"): torch.randn(n, 5),
            "is_init": (torch.arange(n) % 10 == 0)[:, None],
            "episode": torch.arange(n) // 10,
        },
        batch_size=[n],
    )


def test_block_copy_matches_fancy_index():
    frames = _frames()
    s = SnippetStorage(frames)
    idx = torch.tensor([[3, 4, 5, 6], [20, 21, 22, 23], [3, 4, 5, 6]])
    out = s.get(idx)
    ref = frames[idx]
    assert out.batch_size == (3, 4)
    for key in ref.keys(True, True):
        if key != "is_init":
            assert torch.equal(out[key], ref[key]), key
    assert out["is_init"][..., 0].tolist() == [[True, False, False, False]] * 3
    # non-contiguous index: the stock path
    odd = torch.tensor([[1, 5], [2, 9]])
    assert torch.equal(s.get(odd)["img"], frames[odd]["img"])
    assert torch.equal(s.get(torch.tensor([1, 2]))["img"], frames[torch.tensor([1, 2])]["img"])


def test_buffers_reused_only_when_released():
    frames = _frames()
    s = SnippetStorage(frames, max_buffers=2)
    idx_a = torch.tensor([[0, 1, 2]])
    idx_b = torch.tensor([[30, 31, 32]])
    held = s.get(idx_a)
    assert list(s._pool._buffers) == [("img", (1, 3, 3, 160, 160), torch.uint8)]  # images pooled
    view = held["img"][:, 1]  # a view keeps the memory alive too
    expected = view.clone()
    for _ in range(5):
        s.get(idx_b)  # every later batch must go to other memory
    assert torch.equal(view, expected) and torch.equal(held["img"], frames[idx_a]["img"])
    reused_before = s._pool.reused
    del held, view
    s.get(idx_b)
    s.get(idx_b)
    assert s._pool.reused > reused_before  # released buffers are recycled
