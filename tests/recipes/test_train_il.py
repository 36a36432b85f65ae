import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from bevad.config import ConfigError
from bevad.train.checkpoint import CheckpointError
from recipes.config import list_configs, load_train_config
from recipes.train_il import ILRecipe, recipe_main
from tensordict_specs import keys as K

sys.path.insert(0, str(Path(__file__).parent))
from conftest import MICRO


def _cfg(dataset, out, *extra):
    return load_train_config(
        None, [*MICRO, f"data.dataset={dataset}", f"output_dir={out}", "val_every=0", *extra]
    )


def _losses(recipe):
    return [(h["step"], h["train/loss"]) for h in recipe.metrics.history]


def test_trains_and_loss_is_finite(tiny_dataset, tmp_path):
    recipe = ILRecipe(_cfg(tiny_dataset, tmp_path, "steps=2", "log_every=1", "val_every=2"))
    recipe.setup()
    last = recipe.train()
    assert recipe.step == 2
    assert torch.isfinite(torch.tensor(last["train/loss"]))
    assert {"train/loss_path", "train/loss_speed", "train/loss_det_cls"} <= set(last)
    assert {"eval/l2_path_10m", "eval/l2_traj_1s"} <= set(last)
    assert (tmp_path / "config.yaml").is_file()
    from bevad.policy import BevADPolicy

    restored = BevADPolicy.from_pretrained(tmp_path)
    assert not restored.training and restored.config == recipe.policy.config
    assert (tmp_path / "checkpoints" / "last").read_text().strip() == "000002"


@pytest.mark.slow
def test_resume_continues_exactly(tiny_dataset, tmp_path):
    full = ILRecipe(_cfg(tiny_dataset, tmp_path / "full", "steps=4", "log_every=1"))
    full.setup()
    full.train()

    first = ILRecipe(_cfg(tiny_dataset, tmp_path / "cut", "steps=2", "log_every=1"))
    first.setup()
    first.train()
    second = ILRecipe(_cfg(tiny_dataset, tmp_path / "cut", "steps=4", "log_every=1"), resume=True)
    second.setup()
    assert second.step == 2
    second.train()
    assert _losses(first) == _losses(full)[:2]
    assert _losses(second) == _losses(full)  # the resumed run carries the history it resumed


@pytest.mark.slow
def test_resume_refuses_incompatible_checkpoint(tiny_dataset, tmp_path):
    recipe_main(_cfg(tiny_dataset, tmp_path, "steps=1"))
    other = ILRecipe(_cfg(tiny_dataset, tmp_path, "steps=2", "policy.head.ffn_dim=64"), resume=True)
    with pytest.raises(
        CheckpointError, match=r"incompatible policy config:\n  policy.head.ffn_dim"
    ):
        other.setup()
    with pytest.raises(ConfigError, match=r"--resume: output_dir=.*none holds no checkpoint"):
        ILRecipe(_cfg(tiny_dataset, tmp_path / "none", "steps=2"), resume=True)


def test_stages_and_freezing(tiny_dataset, tmp_path):
    pre = ILRecipe(_cfg(tiny_dataset, tmp_path / "pre", "steps=1", "stage=perception"))
    pre.setup()
    out = pre.train()
    assert out["train/loss"] == pytest.approx(
        sum(v for k, v in out.items() if k.startswith("train/loss_det"))
    )
    frozen = ILRecipe(
        _cfg(tiny_dataset, tmp_path / "plan", "steps=1", "stage=planning", "freeze_bev=true",
             f"init_from={tmp_path / 'pre'}")
    )  # fmt: skip
    frozen.setup()
    before = {k: v.clone() for k, v in frozen.policy.module["perception"].state_dict().items()}
    frozen.train()
    after = frozen.policy.module["perception"].state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_dataset_and_policy_must_agree(tiny_dataset, tmp_path):
    cfg = _cfg(tiny_dataset, tmp_path, "policy.perception.image_height=64")
    with pytest.raises(
        ConfigError, match=r"dataset has 6 cameras at 32x64 but the policy expects 6 at 64x64"
    ):
        ILRecipe(cfg).setup()
    cfg = _cfg(tiny_dataset, tmp_path / "h", "policy.planner.num_path_points=20")
    with pytest.raises(ConfigError, match=r"plan horizons differ .*num_path_points: 20 vs 30"):
        ILRecipe(cfg).setup()


@pytest.mark.parametrize(
    "override, message",
    [
        ("stepz=3", r"unknown config key 'stepz'.*valid keys here: .*steps"),
        ("policy.head.num_layer=3", r"unknown config key 'policy.head.num_layer'"),
        ("steps=many", r"bad value for config key 'steps'"),
        ("stage=warmup", r"stage = 'warmup' is not one of perception, planning, joint"),
        ("policy.planner.kind=gan", r"PlannerConfig.kind = 'gan' is not one of"),
    ],
)
def test_bad_override_is_a_clear_error(override, message):
    with pytest.raises(ValueError, match=message):
        load_train_config("bevad_m", [override])


@pytest.mark.slow
def test_every_shipped_config_loads_and_builds():
    from bevad.policy import make_policy

    names = [name for name, _ in list_configs()]
    assert len(names) >= 25
    sizes = {}
    for name in names:
        paper = load_train_config(name)
        assert paper.policy.name == "paper", name
        # The paper-size policy itself, on the meta device: every shape is checked, no weight is
        # allocated (all configs in ~10 s instead of minutes).
        with torch.device("meta"):
            big = make_policy(paper.policy)
        assert "planner" in big.module.keys(), name
        sizes[name] = sum(p.numel() for p in big.parameters())
        tiny = load_train_config(name, ["tiny=true"])
        policy = make_policy(tiny.policy)
        assert "planner" in policy.module.keys(), name
    # BevAD-M at paper size with the built-in ResNet (docs/model.md): 66.2M parameters; the point
    # estimator has no diffusion-step conditioning, the low-resolution BEV shrinks the encoder
    assert sizes["bevad_m"] == pytest.approx(66.2e6, rel=0.01)
    assert sizes["point_path_speed"] < sizes["diffusion_path_speed"]
    assert sizes["lowres_bev"] < sizes["bevad_m"]


@pytest.mark.slow
def test_ddp_two_processes_see_different_snippets(tiny_dataset, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--standalone",
        "-m", "recipes.train_il", *MICRO, f"data.dataset={tiny_dataset}", f"output_dir={tmp_path}",
        "steps=2", "val_every=0", "log_samples=true", "device=cpu",
    ]  # fmt: skip
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    seen = [
        set((tmp_path / "logs" / f"samples_rank{r}.txt").read_text().splitlines()) for r in (0, 1)
    ]
    assert all(len(s) == 4 for s in seen)  # 2 steps x batch 2
    episodes = [{line.split()[1] for line in s} for s in seen]
    assert not episodes[0] & episodes[1]
    assert (tmp_path / "checkpoints" / "last").read_text().strip() == "000002"


def test_init_from_keeps_mismatched_stages_fresh(tiny_dataset, tmp_path, caplog):
    recipe_main(_cfg(tiny_dataset, tmp_path / "pre", "steps=1", "stage=perception"))
    cfg = _cfg(
        tiny_dataset, tmp_path / "traj", "steps=1", "stage=planning", "freeze_bev=true",
        "policy.planner.representation=entangled", f"init_from={tmp_path / 'pre'}",
    )  # fmt: skip
    recipe = ILRecipe(cfg)
    with caplog.at_level("INFO", logger="recipes.train_il"):
        recipe.setup()
    assert any("kept fresh: planner" in r.getMessage() for r in caplog.records)
    pre = load_checkpoint_weights(tmp_path / "pre")
    got = recipe.policy.state_dict()
    perception = [k for k in pre if k.startswith("module.perception.")]
    assert perception and all(torch.equal(pre[k], got[k]) for k in perception)


def test_init_parts_loads_only_the_named_parts(tiny_dataset, tmp_path):
    recipe_main(_cfg(tiny_dataset, tmp_path / "e2e", "steps=1"))  # every part trained
    pre = load_checkpoint_weights(tmp_path / "e2e")
    cfg = _cfg(
        tiny_dataset, tmp_path / "s2", "steps=1", "stage=planning", "freeze_bev=true",
        f"init_from={tmp_path / 'e2e'}", "init_parts=[perception,detection]",
    )  # fmt: skip
    recipe = ILRecipe(cfg)
    recipe.setup()
    got = recipe.policy.state_dict()
    for part, loaded in (("perception", True), ("detection", True), ("tokenizer", False),
                         ("planner", False)):  # fmt: skip
        keys = [k for k in pre if k.startswith(f"module.{part}.")]
        assert keys, part
        same = [torch.equal(pre[k], got[k]) for k in keys]
        assert all(same) if loaded else not all(same), part


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["init_from=runs/x", "init_parts=[backbone]"], "init_parts = 'backbone' is not one of"),
        (["init_parts=[perception]"], "needs init_from"),
        (["data.drive_off_weight=0"], r"data.drive_off_weight = 0(\.0)? must be > 0"),
    ],
)
def test_init_parts_errors_name_the_problem(overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_train_config("point_path_speed", overrides)


def test_tiny_shrinks_the_batch_unless_overridden():
    cfg = load_train_config("bevad_m", ["tiny=true"])
    assert (cfg.data.batch_size, cfg.data.snippet_length, cfg.num_threads) == (2, 4, 1)
    cfg = load_train_config("bevad_m", ["tiny=true", "data.batch_size=3"])
    assert cfg.data.batch_size == 3
    assert load_train_config("bevad_m").data.batch_size == 16


def load_checkpoint_weights(path):
    from bevad.train.checkpoint import load_checkpoint

    return load_checkpoint(path)["model_state"]


def test_map_head_trains_from_map_targets_on_the_sample_path(tiny_dataset, tmp_path):
    """With policy.map.enabled the recipe adds MapTargets after the augmentation; stage=perception
    then trains the BEV on the perception terms alone (here the map term, detection off)."""
    import json
    import shutil

    data = tmp_path / "data"
    shutil.copytree(tiny_dataset, data)
    manifest = json.loads((data / "manifest.json").read_text())
    for episode in manifest["episodes"]:  # synthetic logs: lend them a built-in map
        episode["map_id"] = "town01"
    (data / "manifest.json").write_text(json.dumps(manifest))
    recipe = ILRecipe(
        _cfg(data, tmp_path / "run", "steps=2", "log_every=1", "stage=perception",
             "policy.map.enabled=true", "policy.detection.enabled=false")
    )  # fmt: skip
    recipe.setup()
    assert "MapTargets" in repr(recipe.buffer.transform)
    out = recipe.train()
    assert out["train/loss"] == pytest.approx(out["train/loss_map"]) and out["train/loss_map"] > 0
    sample = recipe.buffer.sample()
    assert sample[K.TARGET_MAP].shape == (2, 3, 2, 32, 32)  # 16 x 16 BEV, scale 2
    with pytest.raises(ConfigError, match=r"policy.detection.enabled and policy.map.enabled"):
        _cfg(data, tmp_path / "x", "stage=perception", "policy.detection.enabled=false")


def test_a_target_point_planner_trains_on_the_route_ahead_of_each_sample(tiny_dataset, tmp_path):
    """With policy.planner.target_point the recipe adds RouteAhead (the routes of the source
    logs) after the augmentation, and the planner trains on it."""
    recipe = ILRecipe(
        _cfg(tiny_dataset, tmp_path / "run", "steps=1", "policy.planner.target_point=10")
    )
    recipe.setup()
    assert "RouteAhead" in repr(recipe.buffer.transform)
    sample = recipe.buffer.sample()
    route = sample[K.OBS_ROUTE]
    assert route.shape == (*sample.batch_size, K.ROUTE_POINTS, 2) and torch.isfinite(route).all()
    assert (route[..., 0].diff(dim=-1) > 0).float().mean() > 0.9  # the route runs ahead
    assert torch.isfinite(torch.tensor(recipe.train()["train/loss"]))
