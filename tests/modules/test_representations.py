"""Plan representations: normalisation by hand, encode/decode round trips, shared plan keys."""

import math

import pytest
import torch

from bevad.modules.representations import (
    DisentangledRepresentation,
    EntangledRepresentation,
    NavsimRepresentation,
    RepresentationError,
    denormalize_distance,
    denormalize_xy,
    make_representation,
    normalize_distance,
    normalize_xy,
    resample_polyline,
)
from tensordict_specs import keys as K

PLAN_KEYS = {K.PLAN_PATH, K.PLAN_SPEED, K.PLAN_DISTANCE, K.PLAN_TRAJECTORY, K.PLAN_TRAJECTORY_VALID}


def _arc(radius=20.0, speed=6.0, n=15, dt=0.2):
    """Constant-speed left turn on a circle: poses, distances, path points 1 m apart."""
    s = torch.arange(1, n + 1) * dt * speed
    phi = s / radius
    traj = torch.stack([radius * phi.sin(), radius * (1 - phi.cos()), phi], -1)
    sp = torch.arange(1, 31).float()
    path = torch.stack([radius * (sp / radius).sin(), radius * (1 - (sp / radius).cos())], -1)
    return traj, s, path


def test_normalisation_by_hand():
    xy = torch.tensor([[0.0, 0.0], [50.0, -25.0], [25.0, 12.5]])
    assert normalize_xy(xy).tolist() == [[-1.0, 0.0], [1.0, -1.0], [0.0, 0.5]]
    assert torch.allclose(denormalize_xy(normalize_xy(xy)), xy)
    d = torch.tensor([0.0, 20.0, 40.0])
    assert normalize_distance(d).tolist() == [-1.0, 0.0, 1.0]
    assert torch.allclose(denormalize_distance(normalize_distance(d)), d)


def test_disentangled_round_trip_and_rollout_batched():
    traj, dist, path = _arc()
    rep = DisentangledRepresentation()
    batch = {K.TARGET_PATH: path.expand(2, 3, 30, 2), K.TARGET_DISTANCE: dist.expand(2, 3, 15)}
    groups = rep.encode(batch)
    assert groups["path"].shape == (2, 3, 30, 2) and groups["distance"].shape == (2, 3, 15, 1)
    plan = rep.decode(groups)
    assert PLAN_KEYS <= set(plan)
    assert torch.allclose(plan[K.PLAN_PATH], batch[K.TARGET_PATH], atol=1e-5)
    assert torch.allclose(plan[K.PLAN_DISTANCE], batch[K.TARGET_DISTANCE], atol=1e-5)
    assert torch.allclose(plan[K.PLAN_SPEED], torch.full((2, 3, 15), 6.0), atol=1e-4)
    # the rollout along the 1 m polyline lies within chord error of the true arc
    assert torch.allclose(
        plan[K.PLAN_TRAJECTORY][..., :2], traj[:, :2].expand(2, 3, 15, 2), atol=0.02
    )
    assert torch.allclose(plan[K.PLAN_TRAJECTORY][..., 2], traj[:, 2].expand(2, 3, 15), atol=0.03)
    assert bool(plan[K.PLAN_TRAJECTORY_VALID].all())


def test_disentangled_rollout_past_path_end_is_invalid():
    rep = DisentangledRepresentation()
    path = torch.stack([torch.arange(1.0, 31.0), torch.zeros(30)], -1)
    dist = torch.linspace(3.0, 45.0, 15)  # beyond 30 m
    plan = rep.decode(rep.encode({K.TARGET_PATH: path, K.TARGET_DISTANCE: dist}))
    valid = plan[K.PLAN_TRAJECTORY_VALID]
    assert valid.tolist() == (dist <= 30.0 + 1e-4).tolist()
    assert plan[K.PLAN_TRAJECTORY][-1, 0].item() == pytest.approx(30.0)


def test_entangled_round_trip():
    traj, dist, _ = _arc()
    rep = EntangledRepresentation()
    groups = rep.encode({K.TARGET_TRAJECTORY: traj.expand(4, 15, 3)})
    assert groups["trajectory"].shape == (4, 15, 4)
    # sin / cos are raw
    assert torch.allclose(groups["trajectory"][0, :, 2], traj[:, 2].sin())
    plan = rep.decode(groups)
    assert PLAN_KEYS <= set(plan)
    assert torch.allclose(plan[K.PLAN_TRAJECTORY][0], traj, atol=1e-5)
    # arc length of the chords is a hair below the arc length
    assert torch.allclose(plan[K.PLAN_DISTANCE][0], dist, atol=0.01)
    assert plan[K.PLAN_PATH].shape == (4, 30, 2)
    # 10 m along a radius-20 arc: the chord from the origin is 2 R sin(s / 2R)
    assert plan[K.PLAN_PATH][0, 9].norm().item() == pytest.approx(40 * math.sin(0.25), abs=0.01)


def test_navsim_round_trip_and_time_interpolation():
    rep = NavsimRepresentation()
    t = torch.arange(1, 9) * 0.5
    nav = torch.stack([4.0 * t, torch.zeros(8), torch.zeros(8)], -1)  # 4 m/s straight
    plan = rep.decode(rep.encode({K.TARGET_NAVSIM_TRAJECTORY: nav}))
    assert torch.allclose(plan[K.PLAN_NAVSIM_TRAJECTORY], nav, atol=1e-5)
    times = torch.arange(1, 16) * 0.2
    assert torch.allclose(plan[K.PLAN_TRAJECTORY][:, 0], 4.0 * times, atol=1e-4)
    assert torch.allclose(plan[K.PLAN_SPEED], torch.full((15,), 4.0), atol=1e-3)


def test_heading_wraps_through_pi():
    rep = NavsimRepresentation()
    nav = torch.zeros(8, 3)
    nav[:, 0] = torch.arange(1, 9).float()
    nav[:, 2] = torch.tensor([3.0, 3.1, -3.1, -3.0, -3.0, -3.0, -3.0, -3.0])
    plan = rep.decode(rep.encode({K.TARGET_NAVSIM_TRAJECTORY: nav}))
    yaw = plan[K.PLAN_TRAJECTORY][:, 2]
    # between 3.1 and -3.1 the interpolation goes through pi, never through 0
    assert bool((yaw[4:].cos() < -0.98).all())  # t >= 1 s, past the origin pose


def test_resample_polyline_by_hand():
    pts = torch.tensor([[3.0, 0.0], [3.0, 4.0]])
    xy, yaw, ok = resample_polyline(pts, torch.tensor([1.5, 5.0, 7.0, 9.0]))
    assert xy.tolist() == [[1.5, 0.0], [3.0, 2.0], [3.0, 4.0], [3.0, 4.0]]
    assert yaw.tolist() == pytest.approx([0.0, math.pi / 2, math.pi / 2, math.pi / 2])
    assert ok.tolist() == [True, True, True, False]
    # a stopped plan (all points at the origin) stays put with heading 0
    xy, yaw, ok = resample_polyline(torch.zeros(5, 2), torch.tensor([0.0, 1.0]))
    assert xy.abs().max().item() == 0.0 and yaw.tolist() == [0.0, 0.0]


def test_bad_inputs_raise():
    with pytest.raises(RepresentationError, match="unknown plan representation 'spline'"):
        make_representation("spline")
    rep = DisentangledRepresentation()
    with pytest.raises(
        RepresentationError, match=r"target.path: shape \[20, 2\], expected \[..., 30, 2\]"
    ):
        rep.encode({K.TARGET_PATH: torch.zeros(20, 2), K.TARGET_DISTANCE: torch.zeros(15)})


def test_valid_defaults_to_all_true_without_masks():
    rep = DisentangledRepresentation()
    valid = rep.valid({K.TARGET_PATH: torch.zeros(3, 30, 2), K.TARGET_DISTANCE: torch.zeros(3, 15)})
    assert valid["path"].shape == (3, 30) and valid["distance"].shape == (3, 15)
    assert bool(valid["path"].all() and valid["distance"].all())


def test_decoded_speed_is_the_central_difference_of_the_distance_profile():
    """plan.speed follows the reference: central differences, not the backward difference."""
    rep = DisentangledRepresentation()
    path = torch.stack([torch.arange(1.0, 31.0), torch.zeros(30)], -1)
    dist = torch.tensor([2.15, 2.37] + [2.37 + 1.4 * i for i in range(1, 14)])
    plan = rep.decode(rep.encode({K.TARGET_PATH: path, K.TARGET_DISTANCE: dist}))
    speed = plan[K.PLAN_SPEED]
    # by hand: 0.2 s -> (2.37 - 0) / 0.4; 0.4 s -> (3.77 - 2.15) / 0.4 (backward would be 1.1)
    assert speed[0].item() == pytest.approx(5.925, abs=1e-4)
    assert speed[1].item() == pytest.approx(4.05, abs=1e-4)
    assert torch.allclose(speed[2:], torch.full((13,), 7.0), atol=1e-4)  # 1.4 m per 0.2 s
    ent = EntangledRepresentation()
    traj = torch.stack([dist, torch.zeros(15), torch.zeros(15)], -1)
    assert torch.allclose(
        ent.decode(ent.encode({K.TARGET_TRAJECTORY: traj}))[K.PLAN_SPEED], speed, atol=1e-4
    )
