import pytest
import torch

from bevad.geometry import camera_to_ego
from bevad.modules.backbone import BackboneConfig, ImageEncoder, ImageEncoderModule
from bevad.modules.bev_encoder import (
    BEVEncoder,
    BEVEncoderConfig,
    BEVEncoderModule,
    BEVGrid,
    ego_dynamics,
)
from tensordict_specs import ContractConfig, ContractError, observation_spec, random_tensordict
from tensordict_specs import keys as K

SPEC = observation_spec(ContractConfig(num_cameras=6, image_height=32, image_width=64))


def _cfg(**kw):
    # 16 x 16 cells of 4 m over +-32 m
    return BEVEncoderConfig.tiny(bev_height=16, bev_width=16, embed_dim=32, ffn_dim=32, **kw)


def _encoder(**kw):
    torch.manual_seed(0)
    return BEVEncoder(_cfg(**kw))


def _features(b=1, n=6, c=32, requires_grad=False):
    # an 8 x 16 map for 32 x 64 images: normalised image coordinates do not depend on the stride
    g = torch.Generator().manual_seed(1)
    return torch.randn(b, n, c, 8, 16, generator=g).requires_grad_(requires_grad)


def test_grid_convention():
    g = BEVGrid(16, 16, (-32.0, 32.0), (-32.0, 32.0))
    centres = g.cell_centres()
    assert centres[0, 0].tolist() == [30.0, 30.0]  # front-left
    assert centres[15, 15].tolist() == [-30.0, -30.0]  # back-right
    assert centres[5, 7].tolist() == [10.0, 2.0]
    uv = g.ego_to_normalized(centres)
    torch.testing.assert_close(uv[5, 7], torch.tensor([7.5 / 16, 5.5 / 16]))
    torch.testing.assert_close(g.normalized_to_ego(uv), centres)
    assert g.cell_size == (4.0, 4.0)


def test_front_cell_samples_front_camera_not_back():
    enc = _encoder(num_layers=1)
    td = random_tensordict(SPEC, (1,))
    feats = _features(requires_grad=True)
    bev, visible = enc(
        feats,
        td[K.OBS_INTRINSICS],
        td[K.OBS_CAM2EGO],
        image_size=(32, 64),
        dynamics=ego_dynamics(td),
    )
    assert visible[0, 5, 7] and visible[0, 10, 7]
    probe = torch.randn(32)  # not a plain sum: the final LayerNorm makes that constant
    (grad,) = torch.autograd.grad(bev[0, :, 5, 7] @ probe, feats, retain_graph=True)
    per_camera = grad[0].abs().flatten(1).sum(-1)
    # the rig's camera 0 looks forward, camera 3 backward (fixtures._camera_rig)
    assert per_camera[0] > 0
    assert per_camera[3] == 0 and per_camera[1:].sum() == 0
    (grad_back,) = torch.autograd.grad(bev[0, :, 10, 7] @ probe, feats)
    per_camera = grad_back[0].abs().flatten(1).sum(-1)
    assert per_camera[3] > 0 and per_camera[0] == 0


def test_anchors_behind_or_outside_are_invalid():
    enc = _encoder()
    td = random_tensordict(SPEC, (1,))
    uv, valid = enc.project_pillars(td[K.OBS_INTRINSICS], td[K.OBS_CAM2EGO], (32, 64))
    q_front = 5 * 16 + 7
    assert valid[0, 0, q_front].all() and not valid[0, 3, q_front].any()
    inside = valid.unsqueeze(-1)
    assert ((uv >= 0) & (uv <= 1) | ~inside).all()
    assert (uv[~valid] == -2.0).all()  # parked far off the map: reads zeros


def test_unseen_cells_are_zeroed():
    enc = _encoder()
    front_only = torch.as_tensor(camera_to_ego(0.0, 0.0, 1.6), dtype=torch.float32).view(1, 1, 4, 4)
    intr = torch.tensor([[32.0, 0, 32], [0, 32.0, 16], [0, 0, 1]]).view(1, 1, 3, 3)
    bev, visible = enc(
        _features(n=1), intr, front_only, image_size=(32, 64), dynamics=torch.zeros(1, 12)
    )
    assert visible[0, :8].any() and not visible[0, 8:].any()  # nothing behind the car is seen
    assert (bev[0][:, ~visible[0]] == 0).all()
    assert (bev[0][:, visible[0]].abs().sum(0) > 0).all()


@pytest.mark.parametrize("batch", [(2,), (2, 3)])
def test_module_shapes_on_fixtures(batch):
    torch.manual_seed(0)
    img = ImageEncoderModule(ImageEncoder(BackboneConfig.tiny(), 32), num_cameras=6)
    mod = BEVEncoderModule(_encoder(), num_cameras=6)
    td = mod(img(random_tensordict(SPEC, batch)))
    assert td[K.BEV_FEATURES].shape == (*batch, 32, 16, 16)
    assert td[K.BEV_VISIBLE].shape == (*batch, 16, 16) and td[K.BEV_VISIBLE].dtype == torch.bool


def test_previous_bev_used_only_when_valid():
    enc = _encoder().eval()
    td = random_tensordict(SPEC, (2,))
    args = (_features(b=2), td[K.OBS_INTRINSICS], td[K.OBS_CAM2EGO])
    kw = dict(image_size=(32, 64), dynamics=ego_dynamics(td))
    p1, p2 = torch.randn(2, 32, 16, 16), torch.randn(2, 32, 16, 16)
    none = torch.zeros(2, dtype=torch.bool)
    a, _ = enc(*args, **kw, prev_bev=p1, prev_valid=none)
    b, _ = enc(*args, **kw, prev_bev=p2, prev_valid=none)
    c, _ = enc(*args, **kw)
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(a, c)
    d, _ = enc(*args, **kw, prev_bev=p1, prev_valid=torch.tensor([True, False]))
    assert not torch.allclose(d[0], a[0]) and torch.allclose(d[1], a[1])


def test_dynamics_change_the_bev():
    enc = _encoder().eval()
    td = random_tensordict(SPEC, (1,))
    args = (_features(), td[K.OBS_INTRINSICS], td[K.OBS_CAM2EGO])
    a, _ = enc(*args, image_size=(32, 64), dynamics=torch.zeros(1, 12))
    b, _ = enc(*args, image_size=(32, 64), dynamics=torch.ones(1, 12))
    assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="no dynamics were given"):
        enc(*args, image_size=(32, 64))


def test_gradients_reach_every_parameter():
    enc = _encoder()
    td = random_tensordict(SPEC, (2,))
    opt = torch.optim.SGD(enc.parameters(), lr=0.1)

    def loss():
        bev, _ = enc(
            _features(b=2),
            td[K.OBS_INTRINSICS],
            td[K.OBS_CAM2EGO],
            image_size=(32, 64),
            dynamics=ego_dynamics(td),
            prev_bev=torch.randn(2, 32, 16, 16),
            prev_valid=torch.ones(2, dtype=torch.bool),
        )
        return bev.square().mean()

    # Deformable DETR zero-initialises the offset / weight layers, which blocks the positional
    # embedding's gradient at the very first step only: check after one update.
    loss().backward()
    opt.step()
    opt.zero_grad()
    loss().backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_contract_errors_name_the_key():
    mod = BEVEncoderModule(_encoder(), num_cameras=6)
    td = random_tensordict(SPEC, (2,))
    td[K.IMAGE_FEATURES] = _features(b=2)
    with pytest.raises(ContractError, match=r"obs\.intrinsics: missing"):
        mod(td.exclude(K.OBS_INTRINSICS))
    with pytest.raises(ContractError, match=r"image\.features: missing"):
        mod(td.exclude(K.IMAGE_FEATURES))
    bad = td.clone()
    bad[K.OBS_CAM2EGO] = bad[K.OBS_CAM2EGO][:, :5]
    with pytest.raises(ContractError, match=r"obs\.cam2ego: shape \[2, 5, 4, 4\]"):
        mod(bad)
    wrong_c = td.clone()
    wrong_c[K.IMAGE_FEATURES] = _features(b=2, c=16)
    with pytest.raises(
        ContractError,
        match=r"image\.features: shape \[2, 6, 16, 8, 16\], expected \[\.\.\., 6, 32, h, w\]",
    ):
        mod(wrong_c)
    with pytest.raises(ContractError, match=r"obs\.images: missing \(needed for the image size\)"):
        mod(td.exclude(K.OBS_IMAGES))


def test_config_presets_and_validation():
    paper = BEVEncoderConfig.paper()
    assert (
        paper.embed_dim,
        paper.ffn_dim,
        paper.num_layers,
        paper.num_heads,
        paper.num_points,
    ) == (256, 512, 3, 8, 8)
    assert (paper.bev_height, paper.bev_width, paper.num_pillar_points) == (100, 100, 4)
    assert tuple(paper.x_range) == (-40.0, 40.0) and tuple(paper.z_range) == (-2.0, 6.0)
    assert BEVEncoderConfig.low_res().grid.cell_size == (3.2, 3.2)
    with pytest.raises(ValueError, match="divisible by num_heads"):
        BEVEncoderConfig(embed_dim=30)
    with pytest.raises(ValueError, match="multiple of num_pillar_points"):
        BEVEncoderConfig(num_points=6)
    with pytest.raises(ValueError, match="x_range must be"):
        BEVEncoderConfig(x_range=(5.0, -5.0))


def test_rebatched_cross_attention_equals_full():
    enc = _encoder().eval()
    td = random_tensordict(SPEC, (2,))
    args = (_features(b=2), td[K.OBS_INTRINSICS], td[K.OBS_CAM2EGO])
    kw = dict(image_size=(32, 64), dynamics=ego_dynamics(td))
    fast, _ = enc(*args, **kw)
    for layer in enc.layers:
        layer.spatial.rebatch = False
    full, _ = enc(*args, **kw)
    torch.testing.assert_close(fast, full, rtol=1e-4, atol=1e-5)
