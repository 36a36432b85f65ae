import numpy as np
import pytest
import torch

from navsim_adapter.baselines import (
    EgoStatusMLP,
    EgoStatusMLPPlanner,
    PlannerError,
    ego_status_features,
    fit_ego_mlp,
    fit_ego_mlps,
    load_planner,
    register_checkpoint_loader,
)
from navsim_adapter.testing import straight_scene


def test_constant_velocity_and_human():
    s = straight_scene(6.0)
    np.testing.assert_allclose(
        load_planner("constant_velocity").plan(s)[:, 0], np.arange(1, 9) * 3.0
    )
    np.testing.assert_allclose(load_planner("human").plan(s), s.human_future)
    assert load_planner("human").requires_scene


def test_pdm_closed_planner_gives_eight_poses():
    plan = load_planner("pdm_closed").plan(straight_scene(8.0))
    assert plan.shape == (8, 3) and plan[-1, 0] > plan[0, 0] > 0


def test_ego_mlp_learns_constant_velocity(tmp_path):
    torch.manual_seed(0)
    scenes = [straight_scene(float(v)) for v in np.linspace(2.0, 12.0, 24)]
    x = np.stack([ego_status_features(s.agent_input) for s in scenes])
    y = np.stack([s.human_future for s in scenes])
    model = EgoStatusMLP(hidden=32)
    losses = model.fit(x, y, epochs=40, batch_size=12, lr=1e-2)
    assert losses[-1] < 0.25 * losses[0]
    path = model.save(tmp_path / "mlp.safetensors")
    assert tuple(x.shape) == (24, 8)
    with pytest.raises(ValueError, match=r"expected \[N, 8\]"):
        model.fit(x[:, :4], y)
    big = EgoStatusMLP()
    assert (
        sum(p.numel() for p in big.parameters())
        == 8 * 512 + 512 + 2 * (512 * 512 + 512) + 512 * 24 + 24
    )
    small_loaded = EgoStatusMLP(hidden=32)
    small_loaded.load_state_dict(
        torch.load if False else __import__("safetensors.torch").torch.load_file(str(path))
    )
    planner = EgoStatusMLPPlanner(small_loaded)
    plan = planner.plan_batch([straight_scene(7.0)])[0]
    assert plan.shape == (8, 3) and abs(plan[-1, 0] - 28.0) < 6.0


def test_fit_ego_mlp_is_fit_on_the_scenes_features_and_futures():
    scenes = [straight_scene(float(v)) for v in (3.0, 6.0, 9.0)]
    x = np.stack([ego_status_features(s.get_agent_input()) for s in scenes])
    y = np.stack([s.human_future for s in scenes])
    torch.manual_seed(0)
    a = EgoStatusMLP(hidden=16)
    torch.manual_seed(0)
    b = EgoStatusMLP(hidden=16)
    assert fit_ego_mlp(a, scenes, epochs=3, lr=1e-2) == b.fit(x, y, epochs=3, lr=1e-2)
    with pytest.raises(ValueError, match="no scenes to fit on"):
        fit_ego_mlp(a, [])


def test_checkpoint_loader_hook(tmp_path):
    ckpt = tmp_path / "policy"
    ckpt.mkdir()

    class Fake:
        name = "fake"

    def loader(path):
        return Fake() if path == ckpt else None

    register_checkpoint_loader(loader)
    assert isinstance(load_planner(str(ckpt)), Fake)
    with pytest.raises(PlannerError, match="ego_mlp' needs weights"):
        load_planner("ego_mlp")


def test_the_planners_without_a_model_import_no_torch():
    """Scoring the built-in planners (and its forked workers) never imports torch: only the
    ego-status MLP needs it (``navsim_adapter.ego_mlp``, still reachable from baselines)."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from navsim_adapter.baselines import load_planner\n"
        "import navsim_adapter.cli, navsim_adapter.runner, navsim_adapter.scene_io\n"
        "for name in ('constant_velocity', 'human', 'pdm_closed'):\n"
        "    load_planner(name)\n"
        "assert 'torch' not in sys.modules, 'torch imported'\n"
        "from navsim_adapter.baselines import EgoStatusMLP\n"
        "assert EgoStatusMLP.__module__ == 'navsim_adapter.ego_mlp'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_seeded_ego_mlp_is_reproducible_and_leaves_the_global_rng_alone():
    torch.manual_seed(123)
    before = torch.get_rng_state()
    a, b = EgoStatusMLP(hidden=16, seed=7), EgoStatusMLP(hidden=16, seed=7)
    assert torch.equal(torch.get_rng_state(), before)
    for pa, pb, pc in zip(
        a.parameters(), b.parameters(), EgoStatusMLP(hidden=16, seed=8).parameters(), strict=True
    ):
        assert torch.equal(pa, pb) and pa.shape == pc.shape
    assert not torch.equal(a.net[0].weight, EgoStatusMLP(hidden=16, seed=8).net[0].weight)
    # without a seed the weights come from (and advance) the global RNG, as nn.Module does
    torch.manual_seed(0)
    c = EgoStatusMLP(hidden=16)
    assert not torch.equal(c.net[0].weight, EgoStatusMLP(hidden=16).net[0].weight)


def test_fit_ego_mlps_fits_one_reproducible_model_per_seed():
    scenes = [straight_scene(float(v)) for v in (3.0, 6.0, 9.0)]
    first = fit_ego_mlps(scenes, seeds=(0, 1), epochs=2, lr=1e-2)
    again = fit_ego_mlps(scenes, seeds=(0, 1), epochs=2, lr=1e-2)
    assert len(first) == 2
    for m, n in zip(first, again, strict=True):
        assert torch.equal(m.net[-1].weight, n.net[-1].weight) and not m.training
    assert not torch.equal(first[0].net[-1].weight, first[1].net[-1].weight)
    with pytest.raises(ValueError, match="no seeds"):
        fit_ego_mlps(scenes, seeds=())
    with pytest.raises(ValueError, match="no scenes to fit on"):
        fit_ego_mlps([])
