import importlib.util

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from bevad.modules import backbone as bb
from bevad.modules.backbone import (
    BackboneConfig,
    BackboneError,
    ImageEncoder,
    ImageEncoderModule,
    ResNetBackbone,
    available_backbones,
    build_backbone,
    register_backbone,
)
from bevad.modules.lora import LoRAConv2d, lora_parameters
from tensordict_specs import ContractConfig, ContractError, observation_spec, random_tensordict
from tensordict_specs import keys as K

SPEC = observation_spec(ContractConfig(num_cameras=6, image_height=32, image_width=64))


def _module(cfg=None, **kw):
    torch.manual_seed(0)
    enc = ImageEncoder(cfg or BackboneConfig.tiny(), out_dim=24)
    return ImageEncoderModule(enc, num_cameras=6, image_size=(32, 64), **kw)


@pytest.mark.parametrize("batch", [(2,), (2, 3)])
def test_writes_image_features_for_any_leading_dims(batch):
    td = random_tensordict(SPEC, batch)
    out = _module()(td)
    assert out is td
    assert out[K.IMAGE_FEATURES].shape == (*batch, 6, 24, 2, 4)
    assert out[K.IMAGE_FEATURES].dtype == torch.float32


def test_normalisation_happens_inside():
    m = _module()
    images = torch.randint(0, 256, (1, 6, 3, 32, 64), dtype=torch.uint8)
    enc = m.encoder
    mean = torch.tensor(enc.cfg.mean).view(1, 3, 1, 1)
    std = torch.tensor(enc.cfg.std).view(1, 3, 1, 1)
    manual = (images.flatten(0, 1).float() / 255.0 - mean) / std
    want = enc.neck(enc.backbone(manual)).view(1, 6, 24, 2, 4)
    torch.testing.assert_close(enc(images), want, rtol=1e-4, atol=1e-4)


def test_contract_errors_name_the_key():
    m = _module()
    td = random_tensordict(SPEC, (2,))
    with pytest.raises(ContractError, match=r"(?s)ImageEncoderModule.*obs\.images: missing"):
        m(td.exclude(K.OBS_IMAGES))
    bad = TensorDict({K.OBS_IMAGES: torch.zeros(2, 6, 3, 30, 64, dtype=torch.uint8)}, [2])
    with pytest.raises(
        ContractError,
        match=r"obs\.images: shape \[2, 6, 3, 30, 64\], expected \[\.\.\., 6, 3, 32, 64\]",
    ):
        m(bad)
    five = TensorDict({K.OBS_IMAGES: torch.zeros(2, 5, 3, 32, 64, dtype=torch.uint8)}, [2])
    with pytest.raises(ContractError, match=r"obs\.images: shape"):
        m(five)
    floats = TensorDict({K.OBS_IMAGES: torch.zeros(2, 6, 3, 32, 64)}, [2])
    with pytest.raises(
        ContractError, match=r"obs\.images: dtype torch\.float32, expected torch\.uint8"
    ):
        m(floats)


def test_resnet_stride_and_width():
    net = ResNetBackbone(width=8, blocks=(1, 2, 1), norm="batch")
    assert net(torch.zeros(2, 3, 64, 32)).shape == (2, 32, 4, 2)
    with pytest.raises(BackboneError, match="blocks must be 3 positive ints"):
        ResNetBackbone(blocks=(1, 1))
    with pytest.raises(BackboneError, match="norm must be"):
        ResNetBackbone(width=8, blocks=(1, 1, 1), norm="layer")


def test_registry():
    assert {"resnet", "timm", "torch_hub"} <= set(available_backbones())
    with pytest.raises(BackboneError, match="unknown backbone 'nope'; registered: .*resnet"):
        build_backbone("nope")

    name = "test_identity_conv"
    if name not in bb._REGISTRY:

        @register_backbone(name)
        def _factory(channels: int = 4):
            conv = nn.Conv2d(3, channels, 16, stride=16)
            conv.out_channels, conv.stride = channels, 16
            return conv

    enc = ImageEncoder(BackboneConfig(name=name, kwargs={"channels": 5}), out_dim=7)
    assert enc(torch.zeros(1, 2, 3, 32, 32, dtype=torch.uint8)).shape == (1, 2, 7, 2, 2)
    with pytest.raises(BackboneError, match="already registered"):
        register_backbone("resnet")(lambda: None)


@pytest.mark.skipif(importlib.util.find_spec("timm") is not None, reason="timm is installed")
def test_timm_missing_gives_install_hint():
    with pytest.raises(BackboneError, match="optional package 'timm': pip install timm"):
        build_backbone("timm", model_name="resnet18")


def test_local_weights_only(tmp_path):
    with pytest.raises(BackboneError, match="not a local directory"):
        build_backbone(
            "torch_hub", repo_dir=str(tmp_path / "missing"), model="m", out_channels=4, stride=16
        )
    with pytest.raises(BackboneError, match="weights file not found"):
        bb._local_weights(str(tmp_path / "w.pt"), "test")
    state = {"w": torch.ones(2)}
    torch.save(state, tmp_path / "w.pt")
    torch.testing.assert_close(
        bb._local_weights(str(tmp_path / "w.pt"), "test")["w"], torch.ones(2)
    )


def test_lora_on_backbone_and_gradients():
    cfg = BackboneConfig.tiny()
    cfg.lora.enabled, cfg.lora.r, cfg.lora.alpha = True, 2, 4.0
    m = _module(cfg)
    enc = m.encoder
    assert isinstance(enc.backbone.stem[0], LoRAConv2d)
    assert {id(p) for p in enc.backbone_parameters()} == {
        id(p) for p in lora_parameters(enc.backbone)
    }
    m(random_tensordict(SPEC, (1,)))[K.IMAGE_FEATURES].square().mean().backward()
    trainable = [(n, p) for n, p in m.named_parameters() if p.requires_grad]
    assert all(not p.requires_grad for n, p in enc.backbone.named_parameters() if "lora_" not in n)
    for name, p in trainable:
        assert p.grad is not None, name


def test_gradients_reach_every_parameter():
    m = _module()
    m(random_tensordict(SPEC, (2,)))[K.IMAGE_FEATURES].square().mean().backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert len(list(m.encoder.backbone_parameters())) == len(list(m.encoder.backbone.parameters()))


def test_config_presets_and_validation():
    assert BackboneConfig.paper().kwargs == {"width": 64, "blocks": [2, 2, 2]}
    assert BackboneConfig.paper().lora.r == 32 and BackboneConfig.paper().lora.alpha == 64
    with pytest.raises(ValueError, match="mean/std must be 3 values"):
        BackboneConfig(std=[1.0, 0.0, 1.0])
