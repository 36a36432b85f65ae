import numpy as np
import pytest

from bevad.geometry import invert_se3, project_points, se2_to_se3, transform_points
from bevad.logs.records import ObjectState, StaticScene, TrafficLightState
from bevad.world.render import RenderConfig, Renderer, RenderError, clip_polygon_near
from bevad.world.rig import RigConfig, build_rig
from bevad.world.testing import synthetic_lights, synthetic_objects, synthetic_scene

W, H = 128, 64


def _rig(width=W, height=H):
    return build_rig(RigConfig(width=width, height=height))


def _box(tid, kind, x, y, size, yaw=0.0, category="vehicle"):
    size = np.asarray(size, float)
    return ObjectState(tid, category, kind, np.array([x, y, size[2] / 2]), size, yaw, np.zeros(2))


def _corners(obj):
    length, w, h = obj.size
    sx, sy, sz = np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")
    local = np.stack([sx.ravel() * length / 2, sy.ravel() * w / 2, sz.ravel() * h / 2], -1)
    c, s = np.cos(obj.yaw), np.sin(obj.yaw)
    xy = local[:, :2] @ np.array([[c, s], [-s, c]])
    return np.concatenate([xy, local[:, 2:]], 1) + obj.center


def _changed(a, b):
    return np.abs(a.astype(int) - b.astype(int)).sum(-1) > 0


EMPTY = StaticScene([(np.array([[-500, -500], [500, -500], [500, 500], [-500, 500.0]]), "road")])


@pytest.mark.parametrize(
    "pose,x,y,yaw",
    [
        ((0.0, 0.0, 0.0), 15.0, 0.5, 0.3),  # front camera
        ((10.0, -4.0, 1.0), 10.0 + 8 * np.cos(1.9), -4.0 + 8 * np.sin(1.9), -0.4),  # front-left
        ((-3.0, 2.0, -2.5), -3.0 - 12 * np.cos(-2.5), 2.0 - 12 * np.sin(-2.5), 1.2),  # back
    ],
)
def test_projected_box_corners_land_on_drawn_box(pose, x, y, yaw):
    """The drawn box's pixel extent equals the extent of its corners projected with the rig."""
    cams = _rig()
    renderer = Renderer(cams, EMPTY)
    obj = _box(1, "construction", x, y, (3.0, 2.0, 1.5), yaw, "static_object")
    pose = np.array(pose)
    empty = renderer.render(pose, [])
    drawn = renderer.render(pose, [obj])
    ego_pts = transform_points(invert_se3(se2_to_se3(pose)), _corners(obj))
    hits = 0
    for i, cam in enumerate(cams):
        uv, _, ok = project_points(ego_pts, cam.intrinsics, cam.cam2ego)
        mask = _changed(empty[i], drawn[i])
        inside = (uv[:, 0] > 0) & (uv[:, 0] < W) & (uv[:, 1] > 0) & (uv[:, 1] < H)
        if not ok.all() or not inside.all():
            continue  # this camera sees the box partly or not at all
        hits += 1
        rows, cols = np.nonzero(mask)
        # OpenCV pixels: pixel (row i, col j) covers u in [j - 0.5, j + 0.5)
        np.testing.assert_allclose(
            [cols.min() - 0.5, cols.max() + 0.5, rows.min() - 0.5, rows.max() + 0.5],
            [uv[:, 0].min(), uv[:, 0].max(), uv[:, 1].min(), uv[:, 1].max()],
            atol=1.0,
        )
        # every projected corner has a drawn pixel within one pixel of it
        for u, v in uv:
            r0, c0 = round(v), round(u)
            assert mask[max(r0 - 1, 0) : r0 + 2, max(c0 - 1, 0) : c0 + 2].any()
    assert hits >= 1


def test_projected_corner_lands_on_the_drawn_pixel_to_sub_pixel():
    """OpenCV pixel centres end to end: the projected corner's nearest pixel is the drawn edge.

    The box face 9.3 m ahead of the front camera spans u in (46.30, 75.79), v from 26.68 down.
    Pixel j covers u in [j - 0.5, j + 0.5); cv2 fills every pixel the face overlaps, so columns
    round(46.30) = 46 to round(75.79) = 76 and rows from round(26.68) = 27. With the old
    pixel-corner intrinsics (cx = W / 2) the corner would read u = 46.80, pixel 47: one off.
    """
    cams = _rig()
    renderer = Renderer(cams, EMPTY)
    box = _box(1, "block", 12.0, 0.25, (2.0, 3.0, 2.0), 0.0, "static_object")
    pose = np.zeros(3)
    mask = _changed(renderer.render(pose, [])[0], renderer.render(pose, [box])[0])
    corners = np.array([[11.0, 1.75, 2.0], [11.0, -1.25, 2.0]])  # near face, top left / right
    uv, _, _ = project_points(corners, cams[0].intrinsics, cams[0].cam2ego)
    np.testing.assert_allclose(uv, [[46.301, 26.684], [75.785, 26.684]], atol=1e-3)
    row = mask[30]  # a row through the face
    assert list(np.nonzero(row)[0]) == list(range(46, 77))
    assert round(uv[0, 0]) == 46 and round(uv[1, 0]) == 76
    col = mask[:, 60]
    assert np.nonzero(col)[0].min() == 27  # the top edge at v = 26.68
    assert cams[0].intrinsics[0, 2] == W / 2 - 0.5


def test_clip_polygon_near_hand_computed():
    # a unit square in the x-z plane from z=-1 to z=1, clipped at z=0.5: keeps z in [0.5, 1]
    sq = np.array([[0.0, 0, -1], [1, 0, -1], [1, 0, 1], [0, 0, 1]])
    out = clip_polygon_near(sq, 0.5)
    assert out[:, 2].min() == pytest.approx(0.5)
    assert sorted(map(tuple, out.round(9))) == [(0, 0, 0.5), (0, 0, 1), (1, 0, 0.5), (1, 0, 1)]
    assert len(clip_polygon_near(sq, 2.0)) == 0
    np.testing.assert_array_equal(clip_polygon_near(sq, -5.0), sq)


def test_ground_under_and_behind_camera_is_clipped_not_smeared():
    """A road that passes under the car fills the bottom of the front image and nothing above."""
    cams = _rig()
    road = np.array([[-50.0, -4], [50, -4], [50, 4], [-50, 4]])
    behind = np.array([[-50.0, 6], [-2, 6], [-2, 12], [-50, 12]])  # only behind the front camera
    img = Renderer(cams, StaticScene([(road, "road"), (behind, "parking")])).render(np.zeros(3), [])
    base = Renderer(cams, StaticScene([(road, "road")])).render(np.zeros(3), [])
    front = img[0]
    road_rgb = front[-1, W // 2]
    assert (np.abs(front[-1].astype(int) - road_rgb).sum(-1) < 3).mean() > 0.5  # bottom row: road
    assert front[: H // 2 - 1].std(axis=(0, 1)).sum() > 0  # sky gradient above, untouched
    assert not _changed(base[0], img[0]).any()  # the polygon behind never reaches the front view
    assert _changed(base[3], img[3]).any()  # ...but the back camera sees it


def test_box_straddling_the_near_plane_is_clipped():
    """A long wall from behind the car to ahead of it, along its left side, draws in front."""
    cams = _rig()
    renderer = Renderer(cams, EMPTY)
    wall = _box(1, "barrier", 5.0, 2.5, (20.0, 0.3, 2.0), 0.0, "static_object")
    empty, drawn = renderer.render(np.zeros(3), []), renderer.render(np.zeros(3), [wall])
    mask = _changed(empty[0], drawn[0])
    # the wall reaches the left image border of the front camera (it continues past the view)
    assert mask[:, 0].any() and mask.sum() > 50


def test_occlusion_near_box_hides_far_box():
    cams = _rig()
    renderer = Renderer(cams, EMPTY)
    near = _box(1, "construction", 8.0, 0.0, (2.0, 2.0, 1.5), 0.0, "static_object")
    far = _box(2, "truck", 20.0, 0.0, (9.0, 2.5, 3.5))
    both = renderer.render(np.zeros(3), [far, near])
    swapped = renderer.render(np.zeros(3), [near, far])
    alone = renderer.render(np.zeros(3), [near])
    np.testing.assert_array_equal(both, swapped)  # order of the list does not matter
    uv, _, _ = project_points(np.array([[7.0, 0.0, 0.7]]), cams[0].intrinsics, cams[0].cam2ego)
    u, v = (int(c) for c in uv[0])
    np.testing.assert_array_equal(both[0, v, u], alone[0, v, u])
    far_only = renderer.render(np.zeros(3), [far])
    assert _changed(far_only[0], both[0]).any()  # the truck shows above the near box


def test_actor_classes_look_different():
    cams = _rig()
    renderer = Renderer(cams, EMPTY)
    empty = renderer.render(np.zeros(3), [])
    kinds = [
        ("car", "vehicle", (4.5, 1.9, 1.6)),
        ("truck", "vehicle", (9.0, 2.5, 3.4)),
        ("emergency", "vehicle", (5.0, 2.0, 2.0)),
        ("pedestrian", "person", (0.5, 0.6, 1.75)),
        ("cyclist", "bike", (1.8, 0.6, 1.7)),
        ("cone", "static_object", (0.4, 0.4, 0.7)),
        ("barrier", "static_object", (0.4, 2.0, 1.0)),
        ("stop_sign", "traffic_sign.stop", (0.1, 0.8, 2.3)),
    ]
    signatures = []
    for kind, cat, size in kinds:
        yaw = np.pi if kind == "stop_sign" else 0.3
        img = renderer.render(np.zeros(3), [_box(3, kind, 8.0, 0.0, size, yaw, cat)])[0]
        mask = _changed(empty[0], img)
        assert mask.sum() > 10, kind
        signatures.append(np.concatenate([img[mask].mean(0), [mask.sum() ** 0.5]]))
    sig = np.array(signatures)
    dist = np.linalg.norm(sig[:, None] - sig[None], axis=-1)
    assert (dist + np.eye(len(kinds)) * 1e9).min() > 5.0


def test_traffic_light_shows_its_state():
    cams = _rig(256, 128)
    renderer = Renderer(cams, EMPTY)

    def light(state):
        tl = TrafficLightState(1, state, np.array([12.0, 0.0, 3.0]), [1])
        return renderer.render(np.zeros(3), [], [tl])[0].astype(int)

    red, green = light("red"), light("green")
    red_px = ((red[..., 0] > 200) & (red[..., 1] < 80)).sum()
    green_px = ((green[..., 1] > 200) & (green[..., 0] < 80)).sum()
    assert red_px > 0 and green_px > 0
    assert ((green[..., 0] > 200) & (green[..., 1] < 80)).sum() == 0
    with pytest.raises(RenderError, match="state 'blue'"):
        renderer.render(np.zeros(3), [], [TrafficLightState(1, "blue", np.array([5.0, 0, 3]))])


def test_horizon_and_sky():
    cams = _rig()
    img = Renderer(cams, StaticScene()).render(np.zeros(3), [])
    front = img[0].astype(int)
    # a level camera at 1.5 m: rays above the optical axis see sky (blue), below see the ground
    assert (front[: H // 2 - 1, :, 2] > front[: H // 2 - 1, :, 0]).all()
    assert (front[H // 2 + 2 :, :, 1] > front[H // 2 + 2 :, :, 2]).all()  # green-ish off-road


def test_randomized_lighting_is_seeded():
    cams = _rig()
    scene = synthetic_scene()
    objs, lights = synthetic_objects(), synthetic_lights()
    a = Renderer(cams, scene, RenderConfig(randomize=True, seed=3)).render(
        np.zeros(3), objs, lights
    )
    b = Renderer(cams, scene, RenderConfig(randomize=True, seed=3)).render(
        np.zeros(3), objs, lights
    )
    c = Renderer(cams, scene, RenderConfig(randomize=True, seed=4)).render(
        np.zeros(3), objs, lights
    )
    plain = Renderer(cams, scene).render(np.zeros(3), objs, lights)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a.astype(int) - c).mean() > 1.0
    assert np.abs(a.astype(int) - plain).mean() > 1.0


def test_full_synthetic_scene_renders_every_camera():
    cams = _rig()
    img = Renderer(cams, synthetic_scene()).render(
        np.array([-5.0, -1.75, 0.0]), synthetic_objects(), synthetic_lights()
    )
    assert img.shape == (6, H, W, 3) and img.dtype == np.uint8
    assert all(img[i].std() > 5 for i in range(6))


def test_bad_inputs_are_named():
    cams = _rig()
    with pytest.raises(RenderError, match=r"polygons\[0\].*unknown surface 'lava'"):
        Renderer(cams, StaticScene([(np.zeros((3, 2)), "lava")]))
    with pytest.raises(RenderError, match=r"lines\[0\].*unknown style"):
        Renderer(cams, StaticScene(lines=[(np.zeros((2, 2)), "pink_zigzag")]))
    with pytest.raises(RenderError, match=r"polygons\[0\].*\[K>=3, 2\]"):
        Renderer(cams, StaticScene([(np.zeros((2, 2)), "road")]))
    with pytest.raises(RenderError, match="one image size"):
        Renderer(cams[:1] + _rig(64, 32)[1:], StaticScene())
    with pytest.raises(RenderError, match="ego_pose"):
        Renderer(cams, StaticScene()).render(np.zeros(2), [])
    with pytest.raises(RenderError, match="near"):
        RenderConfig(near=0.0)
