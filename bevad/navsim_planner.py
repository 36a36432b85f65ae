"""A BevAD policy as a NAVSIM-style planner: scene agent input -> 8 poses at 0.5 s.

``navsim_adapter`` scores plans and never imports training code, so the bridge lives here and is
registered through the ``bevad.planner_loaders`` entry point: ``bevad score --planner RUN_DIR``
loads a checkpoint with :func:`load_checkpoint_planner`.

The policy sees what a camera agent gets: the current images, the calibration, the ego state
and the command (all from the scene's sensor payload, which world logs fill in). Its BEV memory
starts fresh on every scene (``is_init``), since scenes are scored independently.

The plan is converted to NAVSIM's 4 s horizon: the disentangled planner's travelled-distance
profile covers 3 s (15 x 0.2 s); beyond it the last speed is held, and each pose is placed along
the planned path at its distance (straight on past the path's end), heading along the path. For
entangled / NAVSIM representations the planned trajectory is used the same way.

Examples:
    >>> import numpy as np
    >>> path = np.stack([np.arange(1.0, 31.0), np.zeros(30)], -1)
    >>> distance = 2.0 * 0.2 * np.arange(1, 16)           # 2 m/s for 3 s
    >>> poses = plan_to_navsim_poses(path, distance)
    >>> poses[:, 0].round(3).tolist()
    [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type

from bevad.data.frames import resize_images, scale_intrinsics
from bevad.geometry import wrap_angle
from navsim_adapter.baselines import Planner
from tensordict_specs import keys as K

__all__ = ["BevADPlanner", "load_checkpoint_planner", "plan_to_navsim_poses"]

#: NAVSIM command (left, straight, right, unknown) -> CARLA road option when a scene lacks one.
_NAVSIM_TO_CARLA = {0: 0, 1: 3, 2: 1, 3: 3}


def _along_path(path: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Poses ``[N, 3]`` at arc lengths ``s`` along ``path`` (origin prepended), straight past the end."""
    pts = np.concatenate([np.zeros((1, 2)), np.asarray(path, np.float64)[:, :2]], 0)
    seg = np.diff(pts, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    keep = seg_len > 1e-6
    pts = np.concatenate([pts[:1], pts[1:][keep]], 0)
    if len(pts) < 2:
        return np.stack([s, np.zeros_like(s), np.zeros_like(s)], -1)
    seg, seg_len = np.diff(pts, axis=0), np.linalg.norm(np.diff(pts, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg_len)])
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    idx = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(seg) - 1)
    offset = s - arc[idx]
    direction = seg[idx] / seg_len[idx, None]
    xy = pts[idx] + offset[:, None] * direction
    return np.concatenate([xy, heading[idx, None]], -1)


def plan_to_navsim_poses(
    path: np.ndarray,
    distance: np.ndarray,
    dt: float = 0.2,
    num_poses: int = 8,
    pose_dt: float = 0.5,
) -> np.ndarray:
    """Path ``[N_p, 2]`` + travelled distances ``[N_t]`` (at ``dt``, 2 dt, ...) -> ``[num_poses, 3]``."""
    d = np.maximum.accumulate(
        np.maximum(np.concatenate([[0.0], np.asarray(distance, np.float64)]), 0.0)
    )
    t = dt * np.arange(len(d))
    last_speed = (d[-1] - d[-2]) / dt if len(d) > 1 else 0.0
    query = pose_dt * np.arange(1, num_poses + 1)
    s = np.where(
        query <= t[-1], np.interp(query, t, d), d[-1] + (query - t[-1]) * max(last_speed, 0.0)
    )
    poses = _along_path(path, s)
    poses[:, 2] = wrap_angle(poses[:, 2])
    return poses


class BevADPlanner(Planner):
    """Plan NAVSIM poses with a :class:`bevad.policy.BevADPolicy`.

    Args:
        policy: the policy (put in eval mode here).

    Keyword Args:
        batch_size: scenes per forward pass.
        device: torch device.
    """

    name = "bevad"
    requires_cameras = True
    plan_in_process = True  # torch models plan in the parent; forked scoring workers only score

    def __init__(self, policy, *, batch_size: int = 8, device: str = "cpu"):
        self.policy = policy.eval().to(device)
        self.batch_size = batch_size
        self.device = device
        perception = policy.config.perception
        self.image_size = (
            None if perception is None else (perception.image_height, perception.image_width)
        )

    def observation(self, scene) -> TensorDict:
        """The contract observation of one scene's agent input."""
        agent = scene.get_agent_input()
        sensors = agent.cameras or {}
        missing = [k for k in ("images", "intrinsics", "cam2ego") if k not in sensors]
        if missing:
            raise ValueError(
                f"scene {scene.token}: the agent input has no {', '.join(missing)}; BevAD needs "
                "camera images with calibration (build world scenes with cameras=True)"
            )
        images = np.asarray(sensors["images"])  # [N_cam, H, W, 3] RGB
        intrinsics = np.asarray(sensors["intrinsics"], np.float64)
        if self.image_size is not None and images.shape[1:3] != self.image_size:
            h0, w0 = images.shape[1:3]
            chw = resize_images(images, *self.image_size)  # -> [N_cam, 3, h, w]
            intrinsics = scale_intrinsics(
                intrinsics, self.image_size[1] / w0, self.image_size[0] / h0
            )
        else:
            chw = images.transpose(0, 3, 1, 2)
        velocity = np.asarray(agent.current_velocity, np.float32)
        command = sensors.get("carla_command")
        if command is None:
            command = _NAVSIM_TO_CARLA[int(np.argmax(agent.current_command))]
        f32 = lambda a: torch.as_tensor(np.asarray(a, np.float32))  # noqa: E731
        td = TensorDict(batch_size=[])
        td[K.OBS_IMAGES] = torch.from_numpy(np.ascontiguousarray(chw))
        td[K.OBS_INTRINSICS] = f32(intrinsics)
        td[K.OBS_CAM2EGO] = f32(sensors["cam2ego"])
        td[K.OBS_EGO_SPEED] = f32([sensors.get("speed", float(velocity[0]))])
        td[K.OBS_EGO_VELOCITY] = f32(velocity)
        td[K.OBS_EGO_ACCELERATION] = f32(agent.current_acceleration)
        td[K.OBS_EGO_YAW_RATE] = f32([sensors.get("yaw_rate", 0.0)])
        td[K.OBS_COMMAND] = torch.nn.functional.one_hot(
            torch.tensor(command), len(K.CARLA_COMMANDS)
        ).bool()
        td[K.OBS_NAVSIM_COMMAND] = torch.as_tensor(np.asarray(agent.current_command) > 0.5)
        td[K.OBS_EGO2WORLD] = torch.eye(4)
        td[K.IS_INIT] = torch.tensor([True])
        if "route" in sensors:  # the built-in world's scenes carry the route ahead
            td[K.OBS_ROUTE] = f32(sensors["route"])
        return td

    @torch.no_grad()
    def plan_batch(self, scenes: Sequence) -> list[np.ndarray]:
        out: list[np.ndarray] = []
        for start in range(0, len(scenes), self.batch_size):
            chunk = scenes[start : start + self.batch_size]
            td = torch.stack([self.observation(s) for s in chunk]).to(self.device)
            if "perception" in self.policy.module:
                self.policy.module["perception"].reset()
            with set_interaction_type(InteractionType.DETERMINISTIC):
                res = self.policy(td).to("cpu")
            for i in range(len(chunk)):
                if K.PLAN_NAVSIM_TRAJECTORY in res.keys(True):
                    out.append(res[K.PLAN_NAVSIM_TRAJECTORY][i].double().numpy())
                else:
                    out.append(
                        plan_to_navsim_poses(
                            res[K.PLAN_PATH][i].double().numpy(),
                            res[K.PLAN_DISTANCE][i].double().numpy(),
                            dt=self.policy.config.planner.trajectory_dt,
                        )
                    )
        return out


def load_checkpoint_planner(path: Path) -> BevADPlanner | None:
    """``bevad.planner_loaders`` entry point: a BevAD run/checkpoint/pretrained dir, else None."""
    from bevad.config import ConfigError
    from bevad.policy import BevADPolicy

    path = Path(path)
    if not path.is_dir():
        return None
    try:
        policy = BevADPolicy.from_pretrained(path)
    except ConfigError:
        return None
    return BevADPlanner(policy)
