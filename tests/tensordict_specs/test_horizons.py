"""The horizon fields are declared once (``Horizons``) and reach the three configs that carry them."""

from __future__ import annotations

from dataclasses import fields

import pytest

from bevad.config import load_config, save_config
from bevad.data.targets import TargetConfig
from bevad.modules.configuration_bevad import PlannerConfig, PolicyConfig
from tensordict_specs.specs import HORIZONS, ContractConfig, Horizons

NAMES = [f.name for f in fields(Horizons)]
CARRIERS = [ContractConfig, TargetConfig, PlannerConfig]


@pytest.mark.parametrize("cls", CARRIERS, ids=lambda c: c.__name__)
def test_each_config_inherits_the_horizons_and_declares_none_itself(cls):
    assert issubclass(cls, Horizons)
    assert not set(NAMES) & set(vars(cls).get("__annotations__", {}))
    assert Horizons.of(cls()) == HORIZONS
    assert NAMES == [
        "num_trajectory_steps",
        "trajectory_dt",
        "num_path_points",
        "path_spacing",
        "num_navsim_poses",
        "navsim_dt",
    ]


def test_a_flat_override_reaches_the_horizons_and_a_saved_config_loads_back(tmp_path):
    cfg = load_config(PolicyConfig, None, ["planner.num_path_points=20", "planner.navsim_dt=0.25"])
    got = Horizons.of(cfg.planner)
    assert (got.num_path_points, got.navsim_dt, got.trajectory_dt) == (20, 0.25, 0.2)
    # a contract compares on the horizons only, whatever else the two configs hold
    assert cfg.planner.mismatches(ContractConfig(image_height=8)) == [
        "num_path_points: 20 vs 30",
        "navsim_dt: 0.25 vs 0.5",
    ]
    path = save_config(cfg, tmp_path)
    assert "num_path_points: 20" in path.read_text()
    assert Horizons.of(load_config(PolicyConfig, path).planner) == got
