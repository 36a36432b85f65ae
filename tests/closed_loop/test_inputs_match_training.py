"""Closed loop gives the policy exactly what training gave it (issue 13, "diagnose before tuning").

A route is driven with a :class:`PlanningAgent` whose planner records what it is handed (the
driver's input path: env observation -> ``PlanningAgent._replan``); the env logs the same route to
MCAP, the log goes through ``convert_logs`` and the training replay buffer, and the two
tensordicts are compared key by key, frame by frame: images (after the resize to the policy's
size; the log's JPEG is the only difference: the closed-loop image through the same codec is
the training image bit for bit), camera order, intrinsics, cam2ego, ego
state, commands, ``is_init``, ego2world and the route ahead (``obs.route``, which training cuts
from the log's route with :class:`~bevad.data.route_inputs.RouteAhead`). Image normalisation happens inside the policy
(``ImageEncoder``) on both paths, so equal uint8 images mean equal normalised images.
"""

import cv2
import numpy as np
import pytest
import torch

pytest.importorskip("bevad.world.sim")

from bevad.closed_loop.driver import PlanningAgent, drive
from bevad.closed_loop.env import EnvConfig
from bevad.data.convert import convert_logs
from bevad.data.frames import ConvertConfig
from bevad.data.registry import make_replay_buffer
from bevad.data.route_inputs import RouteAhead
from bevad.world.routes import heldout_split
from tensordict_specs import keys as K

H, W = 16, 32
TICKS = 16  # 20 Hz control ticks -> 9 logged 10 Hz frames (the reset frame and every 2nd tick)

EXACT_KEYS = [
    K.OBS_INTRINSICS,
    K.OBS_CAM2EGO,
    K.OBS_COMMAND,
    K.OBS_NAVSIM_COMMAND,
    K.IS_INIT,
]
CLOSE_KEYS = [
    K.OBS_EGO_SPEED,
    K.OBS_EGO_VELOCITY,
    K.OBS_EGO_ACCELERATION,
    K.OBS_EGO_YAW_RATE,
    K.OBS_EGO2WORLD,
]
ROUTE_ATOL = 1e-4  # m: float32 poses (measured: under 4e-6 m)


class RecordingPlanner:
    """Records every input tensordict; plans 4 m/s straight ahead so the ego moves."""

    def __init__(self):
        self.inputs = []

    def __call__(self, td):
        self.inputs.append(td.clone())
        b = td.batch_size[0]
        path = torch.stack([torch.arange(1.0, 31.0), torch.zeros(30)], -1).expand(b, 30, 2)
        td.set(K.PLAN_PATH, path.clone())
        td.set(K.PLAN_SPEED, torch.full((b, 15), 4.0))
        return td


@pytest.fixture(scope="module")
def both_paths(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("inputs")
    route = heldout_split(1, seed=10_000)
    planner = RecordingPlanner()
    # model_interval 2: the planner runs at 10 Hz, on the same ticks the env logs its frames
    agent = PlanningAgent(planner, model_interval=2)
    cfg = EnvConfig(image_height=H, image_width=W, record_dir=str(tmp / "logs"))
    cfg.criteria.max_ticks = TICKS
    drive(route, agent, cfg, num_envs=1, progress=False)
    report = convert_logs([tmp / "logs"], tmp / "data", ConvertConfig(H, W), progress=False)
    assert len(report.converted) == 1, report
    n = report.frames
    rb = make_replay_buffer(tmp / "data", batch_size=1, snippet_length=n, split=None)
    rb.append_transform(RouteAhead(rb.dataset.episodes))
    return planner.inputs, rb.sample()[0], n


def test_the_planner_sees_one_frame_per_logged_frame(both_paths):
    closed, _, n = both_paths
    assert n == TICKS // 2 + 1
    # the planner ran on the reset frame and every 2nd tick; the last call falls on the final tick
    assert len(closed) >= n - 1


@pytest.mark.parametrize("key", EXACT_KEYS + CLOSE_KEYS, ids=K.key_name)
def test_closed_loop_inputs_equal_training_inputs(both_paths, key):
    closed, train, _ = both_paths
    for i, obs in enumerate(closed):
        got, want = obs.get(key)[0], train.get(key)[i]
        assert got.shape == want.shape and got.dtype == want.dtype, (i, got.shape, want.shape)
        if key in EXACT_KEYS:
            assert torch.equal(got, want), f"{K.key_name(key)} differs at frame {i}"
        else:
            torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-5, msg=f"frame {i}")


def _jpeg_round_trip(images: torch.Tensor, quality: int = 90) -> torch.Tensor:
    """``[N_cam, 3, H, W]`` uint8 through the log's JPEG encode (LogWriter) and decode (LogReader)."""
    from bevad.logs.writer import encode_jpeg

    out = []
    for rgb in images.permute(0, 2, 3, 1).numpy():
        buf = np.frombuffer(encode_jpeg(rgb, quality), np.uint8)
        out.append(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy())
    return torch.from_numpy(np.stack(out)).permute(0, 3, 1, 2)


def test_images_equal_up_to_the_logs_jpeg_in_camera_order(both_paths):
    closed, train, _ = both_paths
    for i, obs in enumerate(closed):
        got = obs.get(K.OBS_IMAGES)[0]
        want = train.get(K.OBS_IMAGES)[i]
        assert got.shape == want.shape == (6, 3, H, W) and got.dtype == want.dtype == torch.uint8
        # JPEG is the only difference: the closed-loop image through the log's codec is the
        # training image, bit for bit (same size, so the converter's resize is the identity)
        assert torch.equal(_jpeg_round_trip(got), want), f"frame {i}"
        # and camera order: each camera matches itself far better than any other camera
        g, w = got.float(), want.float()
        cross = (g[:, None] - w[None]).abs().mean(dim=(2, 3, 4))  # [cam_closed, cam_train]
        assert bool((cross.argmin(dim=1) == torch.arange(6)).all()), cross


def test_the_route_ahead_in_training_is_the_closed_loop_route(both_paths):
    closed, train, _ = both_paths
    for i, obs in enumerate(closed):
        got, want = obs.get(K.OBS_ROUTE)[0], train.get(K.OBS_ROUTE)[i]
        assert got.shape == want.shape == (K.ROUTE_POINTS, 2), (got.shape, want.shape)
        torch.testing.assert_close(got, want, atol=ROUTE_ATOL, rtol=0, msg=f"frame {i}")
