import pytest
import torch
from torch import nn

from bevad.train.optim import build_optimizer, optimizer_mode, param_groups


class Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.backbone = nn.Linear(2, 2)
        self.head = nn.Linear(2, 1)
        self.frozen = nn.Linear(2, 2)
        self.frozen.requires_grad_(False)


def test_groups_by_pattern_first_match_wins():
    groups = param_groups(Net(), 2e-4, {"backbone.*": 0.1, "*weight": 0.5})
    by_name = {g["name"]: (len(g["params"]), g["lr"]) for g in groups}
    assert by_name == {
        "backbone.*": (2, pytest.approx(2e-5)),
        "*weight": (1, 1e-4),
        "default": (1, 2e-4),
    }


def test_frozen_model_is_an_error():
    net = nn.Linear(2, 2).requires_grad_(False)
    with pytest.raises(ValueError, match="no trainable parameters"):
        build_optimizer(net)
    with pytest.raises(ValueError, match="optim.lr must be > 0"):
        build_optimizer(nn.Linear(2, 2), lr=0.0)


def test_schedule_free_eval_mode_switch_and_step_changes_weights():
    net = nn.Linear(2, 1)
    opt = build_optimizer(net, lr=0.1, weight_decay=0.0)
    before = net.weight.detach().clone()
    for _ in range(3):
        opt.zero_grad()
        net(torch.ones(4, 2)).sum().backward()
        opt.step()
    assert not torch.equal(before, net.weight)
    train_w = net.weight.detach().clone()
    with optimizer_mode(opt, "eval"):
        eval_w = net.weight.detach().clone()
    # Bit for bit (the lerp back alone rounds): a run that validates equals its resumed copy.
    assert torch.equal(net.weight.detach(), train_w)
    assert not torch.equal(eval_w, train_w)  # eval sees the averaged (x) sequence
    with pytest.raises(ValueError, match="mode must be"):
        with optimizer_mode(opt, "test"):
            pass
