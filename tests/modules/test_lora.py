import pytest
import torch
from torch import nn

from bevad.modules.lora import (
    LoRAConv2d,
    LoRALinear,
    apply_lora,
    lora_parameters,
    merge_lora,
    unmerge_lora,
)


def _net():
    torch.manual_seed(0)
    return nn.Sequential(
        nn.Conv2d(3, 8, 3, stride=2, padding=1),
        nn.ReLU(),
        nn.Conv2d(8, 8, 3, padding=1, groups=2),  # grouped: stays frozen, not wrapped
        nn.Flatten(),
        nn.Linear(8 * 4 * 4, 5),
    )


def _randomize_b(module):
    with torch.no_grad():
        for sub in module.modules():
            if isinstance(sub, (LoRALinear, LoRAConv2d)):
                sub.lora_B.weight.normal_()


def test_fresh_adapter_is_identity_and_base_frozen():
    net = _net()
    x = torch.randn(2, 3, 8, 8)
    before = net(x)
    apply_lora(net, r=4, alpha=8, dropout=0.0)
    assert torch.equal(net(x), before)
    assert isinstance(net[0], LoRAConv2d) and isinstance(net[4], LoRALinear)
    assert isinstance(net[2], nn.Conv2d)  # grouped conv left alone
    trainable = {n for n, p in net.named_parameters() if p.requires_grad}
    assert trainable == {"0.lora_A.weight", "0.lora_B.weight", "4.lora_A.weight", "4.lora_B.weight"}
    assert {id(p) for p in lora_parameters(net)} == {
        id(p) for p in net.parameters() if p.requires_grad
    }


def test_merge_equals_adapter_output_and_unmerge_restores():
    net = apply_lora(_net(), r=3, alpha=6)
    _randomize_b(net)
    net.eval()
    x = torch.randn(2, 3, 8, 8)
    adapted = net(x)
    base_weights = [net[0].base.weight.clone(), net[4].base.weight.clone()]
    merge_lora(net)
    assert net[0].merged and net[4].merged
    torch.testing.assert_close(net(x), adapted, rtol=1e-5, atol=1e-5)
    merge_lora(net)  # idempotent
    torch.testing.assert_close(net(x), adapted, rtol=1e-5, atol=1e-5)
    unmerge_lora(net)
    torch.testing.assert_close(net[0].base.weight, base_weights[0])
    torch.testing.assert_close(net[4].base.weight, base_weights[1])
    torch.testing.assert_close(net(x), adapted, rtol=1e-5, atol=1e-5)


def test_scaling_is_alpha_over_r():
    lin = nn.Linear(2, 2, bias=False)
    layer = LoRALinear(lin, r=1, alpha=4.0)
    with torch.no_grad():
        layer.lora_A.weight.fill_(1.0)
        layer.lora_B.weight.fill_(1.0)
    x = torch.tensor([[1.0, 2.0]])
    # update = 4 * B A x = 4 * (1 + 2) per output
    torch.testing.assert_close(layer(x) - lin(x), torch.tensor([[12.0, 12.0]]))


def test_gradients_reach_only_adapters():
    net = apply_lora(_net(), r=2, alpha=2)
    net(torch.randn(2, 3, 8, 8)).sum().backward()
    for name, p in net.named_parameters():
        if p.requires_grad:
            assert p.grad is not None, name
        else:
            assert p.grad is None, name
    # B starts at zero, so A's grad is zero at step one but B's is not
    assert net[4].lora_B.weight.grad.abs().sum() > 0


def test_bad_arguments():
    with pytest.raises(ValueError, match="unsupported target"):
        apply_lora(_net(), r=2, alpha=2, target=(nn.LayerNorm,))
    with pytest.raises(ValueError, match="no layer of type"):
        apply_lora(nn.Sequential(nn.ReLU()), r=2, alpha=2)
    with pytest.raises(ValueError, match="rank r must be a positive int"):
        LoRALinear(nn.Linear(2, 2), r=0, alpha=1)
    with pytest.raises(ValueError, match="groups=1"):
        LoRAConv2d(nn.Conv2d(4, 4, 3, groups=2), r=1, alpha=1)
