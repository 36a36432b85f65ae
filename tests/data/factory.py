"""Hand-made episodes (EpisodeInfo + Frames) for the data tests: no world, no MCAP needed."""

from __future__ import annotations

import numpy as np

from bevad.geometry import camera_to_ego
from bevad.logs.records import CameraSpec, EgoState, EpisodeInfo, Frame, ObjectState


def cameras(n: int = 2, height: int = 16, width: int = 32) -> list[CameraSpec]:
    """``n`` pinhole cameras spread in yaw, principal point at the image centre."""
    K = np.array([[width / 2.0, 0, width / 2.0], [0, width / 2.0, height / 2.0], [0, 0, 1.0]])
    return [
        CameraSpec(
            f"CAM_{i}", width, height, K.copy(), camera_to_ego(1.0, 0.0, 1.5, yaw=2 * np.pi * i / n)
        )
        for i in range(n)
    ]


def info(cams: list[CameraSpec], scenario: str = "straight", seed: int = 0) -> EpisodeInfo:
    return EpisodeInfo(
        scenario=scenario,
        abilities=[],
        parameters={},
        map_id="test_map",
        seed=seed,
        route=np.zeros((2, 2)),
        route_lane_ids=[],
        cameras=cams,
        software_version="test",
    )


def frames_from_poses(
    poses: np.ndarray,
    speeds: np.ndarray,
    cams: list[CameraSpec],
    *,
    dt: float = 0.1,
    objects=None,
    seed: int = 0,
) -> list[Frame]:
    """Frames at ``1 / dt`` Hz following ``poses [T, 3]`` with random images."""
    rng = np.random.default_rng(seed)
    out = []
    for i, (pose, v) in enumerate(zip(poses, speeds, strict=True)):
        imgs = rng.integers(0, 256, (len(cams), cams[0].height, cams[0].width, 3), dtype=np.uint8)
        out.append(
            Frame(
                timestamp_ns=int(round(1e9 + i * dt * 1e9)),
                index=i,
                ego=EgoState(
                    pose=np.asarray(pose, float),
                    speed=float(v),
                    velocity=np.array([v, 0.0]),
                    acceleration=np.zeros(2),
                    yaw_rate=0.0,
                ),
                command=3,
                navsim_command=1,
                objects=list(objects[i]) if objects is not None else [],
                traffic_lights=[],
                expert_plan=np.zeros((0, 3)),
                control={"steer": 0.0, "throttle": 0.0, "brake": 0.0},
                images=imgs,
            )
        )
    return out


def straight(
    n: int = 60, speed: float = 5.0, heading: float = 0.3, origin=(10.0, -4.0)
) -> np.ndarray:
    """World poses of a constant-speed straight drive at 10 Hz."""
    s = speed * 0.1 * np.arange(n)
    return np.stack(
        [origin[0] + s * np.cos(heading), origin[1] + s * np.sin(heading), np.full(n, heading)], -1
    )


def circle(n: int = 60, speed: float = 5.0, radius: float = 20.0) -> np.ndarray:
    """World poses of a constant-speed left turn on a circle about the origin, 10 Hz."""
    ang = speed * 0.1 * np.arange(n) / radius
    return np.stack([radius * np.sin(ang), radius * (1 - np.cos(ang)), ang], -1)


def car(
    track_id: int,
    x: float,
    y: float,
    yaw: float = 0.0,
    vx: float = 0.0,
    vy: float = 0.0,
    category="vehicle",
):
    return ObjectState(
        track_id=track_id,
        category=category,
        kind="car",
        center=np.array([x, y, 0.8]),
        size=np.array([4.5, 1.9, 1.6]),
        yaw=yaw,
        velocity=np.array([vx, vy]),
    )


def episode(
    n: int = 60, *, cams=None, scenario: str = "straight", seed: int = 0, poses=None, speed=5.0
):
    cams = cams or cameras()
    poses = straight(n, speed) if poses is None else poses
    return info(cams, scenario, seed), frames_from_poses(
        poses, np.full(len(poses), speed), cams, seed=seed
    )


def write_fake_log(
    path, n: int = 30, *, seed: int = 0, scenario: str = "straight", cams=None, poses=None
):
    """A stand-in log file (a pickle of info + frames) for converter tests."""
    import pickle

    inf, frames = episode(n, cams=cams, scenario=scenario, seed=seed, poses=poses)
    with open(path, "wb") as f:
        pickle.dump((inf, frames), f)
    return path


def read_fake_log(path):
    """``read`` function for :func:`bevad.data.convert.convert_logs` over fake logs."""
    import pickle

    with open(path, "rb") as f:
        return pickle.load(f)
