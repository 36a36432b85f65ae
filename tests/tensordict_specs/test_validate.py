import pytest
import torch

from tensordict_specs import (
    ContractConfig,
    ContractError,
    action_spec,
    check,
    frame_spec,
    model_output_spec,
    observation_spec,
    plan_spec,
    random_tensordict,
    target_spec,
    validate,
)
from tensordict_specs import keys as K

CFG = ContractConfig(num_cameras=6, image_height=16, image_width=32, max_boxes=8)


@pytest.mark.parametrize("batch", [(), (3,), (2, 4)])
@pytest.mark.parametrize(
    "builder",
    [frame_spec, observation_spec, target_spec, plan_spec, model_output_spec, action_spec],
)
def test_fixture_passes_validate(builder, batch):
    spec = builder(CFG)
    td = random_tensordict(spec, batch)
    assert td.batch_size == torch.Size(batch)
    assert validate(td, spec) is td


def test_spec_shapes_follow_config():
    cfg = ContractConfig(num_cameras=3, image_height=20, image_width=40, num_trajectory_steps=5)
    spec = frame_spec(cfg)
    assert tuple(spec[K.OBS_IMAGES].shape) == (3, 3, 20, 40)
    assert spec[K.OBS_IMAGES].dtype == torch.uint8
    assert tuple(spec[K.TARGET_TRAJECTORY].shape) == (5, 3)
    assert tuple(spec[K.OBS_COMMAND].shape) == (6,)
    assert tuple(spec[K.OBS_NAVSIM_COMMAND].shape) == (4,)


@pytest.mark.parametrize("batch", [(), (2, 3)])
def test_every_defect_is_named(batch):
    spec = frame_spec(CFG)
    td = random_tensordict(spec, batch)
    del td[K.OBS_INTRINSICS]  # missing
    td[K.OBS_EGO_SPEED] = td[K.OBS_EGO_SPEED].double()  # dtype
    td[K.TARGET_PATH] = torch.zeros(*batch, 29, 2)  # trailing shape
    images = td[K.OBS_IMAGES].clone()
    td[K.OBS_IMAGES] = images.to(torch.float32)  # dtype on images too
    cmd = torch.zeros(*batch, 6, dtype=torch.bool)  # no option set
    td[K.OBS_COMMAND] = cmd
    traj = td[K.TARGET_TRAJECTORY].clone()
    traj.view(-1)[0] = float("nan")
    td[K.TARGET_TRAJECTORY] = traj
    labels = td[K.TARGET_LABELS].clone()
    labels[..., 0] = 99
    td[K.TARGET_LABELS] = labels

    with pytest.raises(ContractError) as info:
        validate(td, spec, where="test")
    problems = info.value.problems
    text = str(info.value)
    assert text.startswith("test: tensordict breaks the data contract (7 problems)")
    expected = {
        "obs.intrinsics: missing",
        "obs.ego.speed: dtype torch.float64, expected torch.float32",
        "obs.images: dtype torch.float32, expected torch.uint8",
    }
    assert expected <= set(problems)
    assert any(
        p.startswith("target.path: shape") and "expected [..., 30, 2]" in p for p in problems
    )
    assert any(p.startswith("obs.command: not one-hot") for p in problems)
    assert "target.trajectory: 1 non-finite value(s) (NaN or inf)" in problems
    assert any(p.startswith("target.labels: values in [") for p in problems)
    assert len(problems) == 7


def test_action_out_of_range():
    spec = action_spec()
    td = random_tensordict(spec, (4,))
    td[K.ACTION_STEER] = torch.full((4, 1), 1.5)
    assert check(td, spec) == ["action.steer: values in [1.5, 1.5], expected within [-1, 1]"]


def test_inf_counted():
    spec = plan_spec(CFG)
    td = random_tensordict(spec, (2,))
    td[K.PLAN_SPEED][0, :3] = float("inf")
    assert check(td, spec) == ["plan.speed: 3 non-finite value(s) (NaN or inf)"]


def test_fixture_geometry_is_rigid_and_seeded():
    spec = observation_spec(CFG)
    td = random_tensordict(spec, (2,), seed=3)
    rot = td[K.OBS_CAM2EGO][..., :3, :3]
    eye = torch.eye(3).expand_as(rot)
    torch.testing.assert_close(rot @ rot.transpose(-1, -2), eye, atol=1e-5, rtol=0)
    again = random_tensordict(spec, (2,), seed=3)
    assert (again == td).all()
    stream = random_tensordict(spec, (2, 5))
    assert stream[K.IS_INIT][:, 0].all() and not stream[K.IS_INIT][:, 1:].any()


def test_bad_contract_config():
    with pytest.raises(
        ValueError, match="ContractConfig.num_cameras must be a positive int, got 0"
    ):
        ContractConfig(num_cameras=0)
    with pytest.raises(ValueError, match="ContractConfig.trajectory_dt must be > 0"):
        ContractConfig(trajectory_dt=0.0)


def test_key_names_roundtrip():
    assert K.key_name(K.PLAN_TRAJECTORY) == "plan.trajectory"
    assert K.parse_key("plan.trajectory") == K.PLAN_TRAJECTORY
    assert K.parse_key("is_init") == K.IS_INIT


def test_key_names_load_without_torch_and_validate_stays_the_function():
    """``from tensordict_specs import keys`` (the log writer in a collection worker) imports no
    torch; the specs load on first use, and ``validate`` is the function even after its
    submodule was imported."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from tensordict_specs import keys\n"
        "assert 'torch' not in sys.modules and keys.NAVSIM_COMMANDS\n"
        "import tensordict_specs.validate\n"
        "from tensordict_specs import ContractConfig, frame_spec, random_tensordict, validate\n"
        "assert callable(validate) and validate.__module__ == 'tensordict_specs.validate'\n"
        "spec = frame_spec(ContractConfig(image_height=8, image_width=16))\n"
        "validate(random_tensordict(spec, batch_size=(2,)), spec)\n"
        "print('ok')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]
