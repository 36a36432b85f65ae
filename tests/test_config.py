from dataclasses import dataclass, field

import pytest
import yaml

from bevad.config import ConfigError, load_config, save_config


@dataclass
class Optim:
    lr: float = 2e-4
    weight_decay: float = 0.01


@dataclass
class Job:
    steps: int = 10
    name: str = "run"
    optim: Optim = field(default_factory=Optim)


def test_defaults_yaml_and_override_order(tmp_path):
    path = tmp_path / "job.yaml"
    path.write_text("steps: 5\noptim:\n  lr: 0.1\n")
    cfg = load_config(Job, path, ["optim.lr=0.5"])
    assert cfg == Job(steps=5, name="run", optim=Optim(lr=0.5))
    assert isinstance(cfg, Job)


def test_unknown_key_lists_valid_ones():
    with pytest.raises(
        ConfigError, match=r"unknown config key 'optim.lrr'.*valid keys here: lr, weight_decay"
    ):
        load_config(Job, overrides=["optim.lrr=1"])


def test_unknown_top_level_key_in_file(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("stepz: 3\n")
    with pytest.raises(
        ConfigError, match=r"unknown config key 'stepz' \(from .*bad.yaml\).*name, optim, steps"
    ):
        load_config(Job, path)


def test_wrong_type():
    with pytest.raises(ConfigError, match=r"bad value for config key 'steps'.*'abc'"):
        load_config(Job, overrides=["steps=abc"])


def test_malformed_override_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="must look like key.sub=value"):
        load_config(Job, overrides=["steps"])
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(Job, tmp_path / "nope.yaml")


def test_save_config_roundtrip(tmp_path):
    cfg = load_config(Job, overrides=["steps=7"])
    out = save_config(cfg, tmp_path / "run")
    assert yaml.safe_load(out.read_text()) == {
        "steps": 7,
        "name": "run",
        "optim": {"lr": 2e-4, "weight_decay": 0.01},
    }
    assert load_config(Job, out) == cfg
