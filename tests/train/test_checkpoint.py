import random

import numpy as np
import pytest
import torch
from torch import nn

from bevad.train.checkpoint import (
    CheckpointError,
    config_differences,
    find_last_checkpoint,
    load_checkpoint,
    save_checkpoint,
    set_rng_state,
)
from bevad.train.optim import build_optimizer


def _model():
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2))


def test_roundtrip_weights_optimizer_rng(tmp_path):
    model = _model()
    opt = build_optimizer(model, lr=1e-2)
    model(torch.randn(5, 3)).sum().backward()
    opt.step()
    cfg = {"policy": {"preset": "tiny"}, "steps": 3}
    save_checkpoint(tmp_path, 1, model, cfg, optimizer=opt, extra_state={"sampler": {"seed": 7}})
    expected_draw = (random.random(), np.random.rand(), torch.rand(1))

    ck = load_checkpoint(tmp_path)
    assert ck["step"] == 1 and ck["config"] == cfg and ck["extra"] == {"sampler": {"seed": 7}}
    fresh = _model()
    fresh.load_state_dict(ck["model_state"])
    for a, b in zip(model.state_dict().values(), fresh.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b)
    opt2 = build_optimizer(fresh, lr=1e-2)
    opt2.load_state_dict(ck["optimizer"])
    set_rng_state(ck["rng"])
    assert (random.random(), np.random.rand()) == expected_draw[:2]
    torch.testing.assert_close(torch.rand(1), expected_draw[2])


def test_last_pointer_follows_latest(tmp_path):
    model = _model()
    save_checkpoint(tmp_path, 2, model, {})
    save_checkpoint(tmp_path, 4, model, {})
    assert find_last_checkpoint(tmp_path).name == "000004"
    assert find_last_checkpoint(tmp_path / "checkpoints" / "000002").name == "000002"
    assert (
        find_last_checkpoint(tmp_path / "checkpoints" / "000002" / "pretrained_model").name
        == "000002"
    )


def test_missing_and_incomplete(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint at"):
        load_checkpoint(tmp_path)
    step = save_checkpoint(tmp_path, 1, _model(), {})
    (step / "pretrained_model" / "train_config.yaml").unlink()
    with pytest.raises(CheckpointError, match="incomplete: train_config.yaml is missing"):
        load_checkpoint(tmp_path)
    (step / "pretrained_model" / "model.safetensors").write_bytes(b"garbage")
    (step / "pretrained_model" / "train_config.yaml").write_text("{}\n")
    with pytest.raises(CheckpointError, match="cannot read"):
        load_checkpoint(tmp_path)


def test_config_differences():
    saved = {"policy": {"width": 64, "layers": 2}, "seed": 1}
    current = {"policy": {"width": 128, "layers": 2}, "seed": 1, "new": True}
    assert config_differences(saved, current) == [
        "new: checkpoint has '<absent>', config has True",
        "policy.width: checkpoint has 64, config has 128",
    ]


def test_every_checkpoint_file_gets_the_same_mode(tmp_path):
    import os
    import stat

    old = os.umask(0o022)
    try:
        step_dir = save_checkpoint(tmp_path, 1, _model(), {"steps": 1}, model_config={"a": 1})
    finally:
        os.umask(old)
    modes = {
        p.relative_to(step_dir).as_posix(): stat.S_IMODE(p.stat().st_mode)
        for p in step_dir.rglob("*")
        if p.is_file()
    }
    assert modes["pretrained_model/model.safetensors"] == 0o644  # was 0600
    assert set(modes.values()) == {0o644}, modes
