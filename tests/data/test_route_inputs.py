"""bevad/data/route_inputs.py: the route ahead of each sample, in its (augmented) BEV frame."""

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from bevad.data.augmentation import AugmentationConfig, BEVAugmentation, apply_bev_transform
from bevad.data.dataset import DatasetError, EpisodeRecord
from bevad.data.route_inputs import RouteAhead, episode_routes
from bevad.geometry import route_ahead, se2_to_se3
from bevad.world.maps import make_map
from bevad.world.path import RoutePath
from tensordict_specs import keys as K
from tensordict_specs.validate import ContractError


def _batch(poses, episodes):
    e2w = torch.tensor(se2_to_se3(np.asarray(poses, np.float64)), dtype=torch.float32)
    return TensorDict({K.OBS_EGO2WORLD: e2w, K.EPISODE: torch.as_tensor(episodes)}, e2w.shape[:-2])


def test_route_ahead_is_the_routes_arc_length_samples_as_the_env_takes_them():
    """Against RoutePath.sample, which the closed-loop env's obs.route uses: a turn route of
    town01, the ego 0.6 m off it and yawed, and near the end (where the route goes straight on)."""
    road = make_map("town01")
    conn = next(ln for ln in road.lanes.values() if ln.is_connector and ln.turn == "left")
    path = RoutePath(road, [conn.predecessors[0], conn.id, conn.successors[0]])
    for s0 in (5.0, path.segments[1].s0 + 2.0, path.length - 3.0):
        on = path.sample(s0)
        normal = np.array([-math.sin(on[2]), math.cos(on[2])])
        pose = np.array([*(on[:2] + 0.6 * normal), on[2] + 0.1])
        got = route_ahead(path.points, pose, 30, 2.0)
        s, _ = path.project(pose[:2])
        world = path.sample(s + 2.0 * np.arange(1, 31))[:, :2]
        d, c, sn = world - pose[:2], math.cos(pose[2]), math.sin(pose[2])
        want = np.stack([c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]], -1)
        np.testing.assert_allclose(got, want, atol=1e-6)
    # beyond the end: straight on along the last segment, spaced 2 m
    tail = route_ahead(path.points, path.sample(path.length)[:3].copy(), 3, 2.0)
    np.testing.assert_allclose(tail, [[2.0, 0.0], [4.0, 0.0], [6.0, 0.0]], atol=0.05)
    with pytest.raises(ValueError, match="at least 2 points"):
        route_ahead(np.zeros((1, 2)), np.zeros(3))


def test_route_inputs_have_the_batch_shape_and_values():
    routes = {0: np.array([[0.0, 0.0], [200.0, 0.0]]), 3: np.array([[0.0, 0.0], [0.0, 200.0]])}
    td = _batch(
        [[[10.0, 1.0, 0.0], [20.0, 0.0, 0.0]], [[0.0, 5.0, math.pi / 2]] * 2], [[0, 0], [3, 3]]
    )
    out = RouteAhead(routes, num_points=4)(td)[K.OBS_ROUTE]
    assert out.shape == (2, 2, 4, 2) and out.dtype == torch.float32
    torch.testing.assert_close(
        out[0, 0], torch.tensor([[2.0, -1.0], [4.0, -1.0], [6.0, -1.0], [8.0, -1.0]])
    )
    torch.testing.assert_close(
        out[1, 1], torch.tensor([[2.0, 0.0], [4.0, 0.0], [6.0, 0.0], [8.0, 0.0]])
    )


def test_route_inputs_follow_the_augmented_frame():
    """After BEVAugmentation the route is cut at the virtual ego: on a straight route (where the
    lateral shift does not move the projection) that is the plain route moved into the BEV frame."""
    route = {0: np.array([[-50.0, 3.0], [300.0, 3.0]])}
    td = _batch([[[10.0, 3.0, 0.0], [30.0, 2.5, 0.0]]] * 2, [[0, 0], [0, 0]])  # along the route
    aug = BEVAugmentation(AugmentationConfig(speed_noise=0.0), seed=1)(td.clone())
    got = RouteAhead(route)(aug)[K.OBS_ROUTE]
    plain = RouteAhead(route)(td.clone())
    want = apply_bev_transform(plain, aug[K.AUG_BEV_FROM_EGO])[K.OBS_ROUTE]
    torch.testing.assert_close(got, want, atol=1e-4, rtol=0)
    assert not torch.allclose(got, plain[K.OBS_ROUTE], atol=0.1)


def test_bad_inputs_name_what_is_wrong(tmp_path):
    ra = RouteAhead({0: np.array([[0.0, 0.0], [10.0, 0.0]])})
    with pytest.raises(DatasetError, match="episode 5 is not in the dataset"):
        ra(_batch([[0.0, 0.0, 0.0]], [5]))
    with pytest.raises(ContractError, match="obs.ego2world: missing"):
        ra(TensorDict({K.EPISODE: torch.zeros(1, dtype=torch.long)}, [1]))
    with pytest.raises(ValueError, match="num_points"):
        RouteAhead({}, num_points=0)
    with pytest.raises(ValueError, match="spacing"):
        RouteAhead({}, spacing=0.0)
    gone = EpisodeRecord(
        episode=2, start=0, length=1, source=str(tmp_path / "gone.mcap"), sha256=""
    )
    with pytest.raises(DatasetError, match=r"episode 2: cannot read its route .*gone.mcap"):
        episode_routes([gone])
