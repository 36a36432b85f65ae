"""Policy config: presets, overrides, and errors that quote the field and the value."""

import pytest

from bevad.config import ConfigError
from bevad.modules.configuration_bevad import (
    PRESETS,
    DetectionConfig,
    LossConfig,
    PlannerConfig,
    PlanningHeadConfig,
    PolicyConfig,
    PolicyConfigError,
    SceneConfig,
    policy_config,
)


def test_presets_registered_and_paper_sizes():
    assert sorted(PRESETS) == ["paper", "tiny"]
    paper = policy_config("paper")
    assert (
        paper.head.num_layers,
        paper.head.d_model,
        paper.head.num_heads,
        paper.head.ffn_dim,
    ) == (8, 512, 8, 2048)
    assert (
        paper.head.dropout == 0.1 and paper.head.ego_dropout == 0.5 and paper.head.bev_points == 16
    )
    assert (paper.planner.num_train_timesteps, paper.planner.num_inference_steps) == (1000, 2)
    assert (paper.planner.num_path_points, paper.planner.num_trajectory_steps) == (30, 15)
    assert (paper.detection.num_queries, paper.detection.num_layers) == (900, 3)
    assert (paper.loss.plan_weight, paper.loss.det_weight) == (100.0, 1.0)
    assert paper.scene.bev_channels == paper.perception.bev.embed_dim == paper.tokenizer.in_dim


def test_overrides_and_null_stages():
    cfg = policy_config("tiny", ["planner.num_inference_steps=10", "perception=null"])
    assert cfg.planner.num_inference_steps == 10 and cfg.perception is None
    assert policy_config(cfg) is cfg


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (
            lambda: PlanningHeadConfig(dropout=1.0),
            r"PlanningHeadConfig.dropout = 1.0 must lie in \[0, 1\)",
        ),
        (
            lambda: PlanningHeadConfig(num_layers=0),
            "PlanningHeadConfig.num_layers = 0 must be a positive number",
        ),
        (
            lambda: PlannerConfig(representation="bezier"),
            "PlannerConfig.representation = 'bezier' is not one of",
        ),
        (
            lambda: PlannerConfig(num_inference_steps=2000),
            r"num_inference_steps = 2000 must lie in \[1, num_train",
        ),
        (
            lambda: PlannerConfig(solver="euler"),
            "PlannerConfig.solver = 'euler' is not one of ddim, dpm2m",
        ),
        (
            lambda: PlannerConfig(target_point=5.0),
            "PlannerConfig.target_point = 5.0 must be 0 .off. or a positive multiple of the route's 2 m",
        ),
        (
            lambda: PlannerConfig(target_point=-2.0),
            r"PlannerConfig.target_point = -2.0 must be 0",
        ),
        (
            lambda: PlannerConfig(target_point=30.0, target_count=4),
            r"PlannerConfig.target_count = 4 must be an integer >= 1 that splits target_point = 30 m",
        ),
        (
            lambda: PlannerConfig(target_point=32.0, target_count=0),
            r"PlannerConfig.target_count = 0 must be an integer >= 1",
        ),
        (
            lambda: DetectionConfig(d_model=30, num_heads=8),
            "DetectionConfig.num_heads = 8 must divide d_model = 30",
        ),
        (lambda: LossConfig(plan_weight=-1.0), "LossConfig.plan_weight = -1.0 must be >= 0"),
        (
            lambda: SceneConfig(bev_range=0.0),
            "SceneConfig.bev_range = 0.0 must be a positive number",
        ),
        (
            lambda: PolicyConfig(perception=None, tokenizer=None, scene=SceneConfig(token_dim=256)),
            "PolicyConfig.scene.token_dim = 256 must equal head.d_model = 512",
        ),
    ],
)
def test_bad_values_quote_field_and_value(build, message):
    with pytest.raises(PolicyConfigError, match=message):
        build()


def test_override_errors_name_the_key():
    with pytest.raises(
        ConfigError, match="scene.token_dim = 128 must equal tokenizer.d_model = 64"
    ):
        policy_config("tiny", ["tokenizer.d_model=64"])
    with pytest.raises(PolicyConfigError, match="unknown policy preset 'big'"):
        policy_config("big")
