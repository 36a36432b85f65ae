import numpy as np
import pytest
import torch
from tensordict import TensorDict

from bevad.control import PIDControl, StreamController, trajectory_to_path
from tensordict_specs import keys as K


def _arc(radius, n, step):
    ang = step * np.arange(1, n + 1) / radius
    return np.stack([radius * np.sin(ang), radius * (1 - np.cos(ang)), ang], axis=1)


def _plan_td(batch=(3,), speed=5.0):
    n = int(np.prod(batch))
    radii = np.resize([20.0, 60.0, -30.0, -1e4], n)
    path = np.stack([_arc(r, 30, 1.0)[:, :2] for r in radii])
    traj = np.stack([_arc(r, 15, speed * 0.2) for r in radii])
    return TensorDict(
        {
            K.PLAN_PATH: torch.tensor(path, dtype=torch.float32).reshape(*batch, 30, 2),
            K.PLAN_SPEED: torch.full((*batch, 15), speed),
            K.PLAN_TRAJECTORY: torch.tensor(traj, dtype=torch.float32).reshape(*batch, 15, 3),
            K.OBS_EGO_SPEED: torch.full((*batch, 1), speed * 0.9),
            K.IS_INIT: torch.ones(*batch, 1, dtype=torch.bool),
        },
        batch_size=batch,
    )


def test_module_matches_per_stream_controllers_and_shapes():
    td = _plan_td()
    module = PIDControl()
    out = module(td.clone())
    for key in (K.ACTION_STEER, K.ACTION_THROTTLE, K.ACTION_BRAKE):
        assert out[key].shape == (3, 1) and out[key].dtype == torch.float32
    for i in range(3):
        ref = StreamController().step(
            float(td[K.OBS_EGO_SPEED][i, 0]),
            path=td[K.PLAN_PATH][i].double().numpy(),
            speed_profile=td[K.PLAN_SPEED][i].double().numpy(),
        )
        got = (out[K.ACTION_STEER][i, 0], out[K.ACTION_THROTTLE][i, 0], out[K.ACTION_BRAKE][i, 0])
        np.testing.assert_allclose([float(g) for g in got], ref, atol=1e-6)
    assert (
        out[K.ACTION_STEER][0, 0] > out[K.ACTION_STEER][1, 0] > 0 > out[K.ACTION_STEER][2, 0]
    )  # left arc, right arc


def test_trajectory_representation_matches_path_representation():
    td = _plan_td()
    a = PIDControl(representation="path")(td.clone())
    b = PIDControl(representation="trajectory")(td.clone())
    torch.testing.assert_close(a[K.ACTION_STEER], b[K.ACTION_STEER], atol=3e-3, rtol=0)
    # chord vs arc length of 1 m steps on a 20 m radius: 5e-4 m/s of speed
    torch.testing.assert_close(a[K.ACTION_THROTTLE], b[K.ACTION_THROTTLE], atol=2e-3, rtol=0)


def test_state_is_per_stream_and_reset_on_is_init():
    module = PIDControl()
    td = _plan_td()
    first = module(td.clone())[K.ACTION_STEER].clone()
    td[K.IS_INIT] = torch.zeros(3, 1, dtype=torch.bool)
    second = module(td.clone())[K.ACTION_STEER].clone()
    assert not torch.equal(first, second)  # integral and derivative terms kick in
    td[K.IS_INIT] = torch.tensor([[True], [False], [False]])
    third = module(td.clone())[K.ACTION_STEER]
    assert third[0] == first[0]  # stream 0 restarted, the others kept their windows
    assert third[1] != first[1]


def test_two_batch_dims_and_renamed_keys():
    td = _plan_td(batch=(2, 2))
    td.rename_key_(K.PLAN_PATH, ("plan", "other_path"))
    out = PIDControl().set_keys(path=("plan", "other_path"))(td)
    assert out[K.ACTION_BRAKE].shape == (2, 2, 1)
    with pytest.raises(ValueError, match="unknown key 'plan'; accepted"):
        PIDControl().set_keys(plan=K.PLAN_PATH)


def test_missing_key_error_names_it():
    td = _plan_td().exclude(K.PLAN_SPEED)
    with pytest.raises(KeyError, match="missing key 'plan.speed'"):
        PIDControl()(td)
    with pytest.raises(ValueError, match="representation must be one of"):
        PIDControl(representation="bezier")


def test_trajectory_path_helper_used_by_module_is_consistent():
    traj = _arc(1e6, 15, 1.0)  # straight, 15 m
    path, valid = trajectory_to_path(traj, num_points=60)
    assert valid.sum() == 15
    np.testing.assert_allclose(path[:, 0], np.arange(1.0, 61.0), atol=1e-6)
