"""Steering pulses for a perturbed collection: the schedule, the world, the log and the CLI."""

import math

import numpy as np
import pytest

from bevad.logs.reader import LogReader
from bevad.world.collect import CollectConfig, CollectError, collect, episode_path
from bevad.world.perturbation import SteeringNoise, SteeringNoiseConfig
from bevad.world.routes import sample_instances
from bevad.world.sim import World, WorldConfig


def _schedule(cfg, seed=0, n=400, speed=10.0, wheelbase=3.0):
    noise = SteeringNoise(cfg, seed)
    return np.array([noise.step(0.1 * k, speed, wheelbase) for k in range(n)])


def test_pulses_are_half_sines_within_the_cap_after_the_warmup():
    cfg = SteeringNoiseConfig(rate=0.5, warmup=2.0)
    x = _schedule(cfg)
    assert np.all(x[:20] == 0.0)  # 2 s of warmup at 10 Hz
    assert np.abs(x).max() <= cfg.max_wheel_angle + 1e-12
    on = np.flatnonzero(x != 0.0)
    assert len(on) > 0
    # split into pulses: each has one sign, rises then falls (a half sine), and lasts 0.6-1.5 s
    pulses = np.split(on, np.flatnonzero(np.diff(on) > 1) + 1)
    for p in pulses:
        v = x[p]
        assert np.all(np.sign(v) == np.sign(v[0]))
        peak = int(np.argmax(np.abs(v)))
        assert np.all(np.diff(np.abs(v[: peak + 1])) >= -1e-12)
        assert np.all(np.diff(np.abs(v[peak:])) <= 1e-12)
        assert 6 <= len(p) <= 15  # 0.6-1.5 s
    gaps = np.diff([p[0] for p in pulses]) - np.array([len(p) for p in pulses[:-1]])
    assert np.all(gaps >= 10)  # min_gap = 1 s between pulses
    # the peak lateral acceleration v^2 tan(delta) / L is within the configured range
    peaks = [np.abs(x[p]).max() for p in pulses]
    lat = [10.0**2 * math.tan(a) / 3.0 for a in peaks]
    assert max(lat) <= cfg.lateral_accel[1] + 1e-9


def test_the_schedule_is_seeded_and_independent_of_the_speed():
    cfg = SteeringNoiseConfig(rate=0.5, warmup=0.0)
    np.testing.assert_array_equal(_schedule(cfg, seed=3), _schedule(cfg, seed=3))
    assert not np.array_equal(_schedule(cfg, seed=3), _schedule(cfg, seed=4))
    # below min_speed no pulse starts; the random stream still advances the same way
    assert np.all(_schedule(cfg, speed=0.5) == 0.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"duration": (1.0, 0.5)}, "duration"),
        ({"lateral_accel": (0.0, 1.0)}, "lateral_accel"),
        ({"rate": -1.0}, "rate"),
        ({"max_wheel_angle": 0.0}, "max_wheel_angle"),
    ],
)
def test_bad_settings_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SteeringNoiseConfig(**kwargs)


@pytest.fixture(scope="module")
def inst():
    return sample_instances(1, seed=500, scenarios=["RouteFollowing"])[0]


def _drive(inst, config, n=10_000):
    world = World(inst, config=config)
    frames = [world.reset()]
    while not world.done and len(frames) < n:
        frames.append(world.step())
    return world, frames


@pytest.mark.slow
def test_the_world_applies_and_records_the_pulse_and_the_expert_recovers(inst):
    cfg = WorldConfig(steer_noise=SteeringNoiseConfig(rate=1.0), noise_draw=2)
    world, frames = _drive(inst, cfg)
    noise = np.array([f.control["steer_noise"] for f in frames])
    assert (noise != 0).sum() >= 5 and np.all(noise[:20] == 0)
    _, again = _drive(inst, cfg)  # same draw: the same episode
    np.testing.assert_array_equal(noise, [f.control["steer_noise"] for f in again])
    _, other = _drive(
        inst, WorldConfig(steer_noise=SteeringNoiseConfig(rate=1.0), noise_draw=3), n=80
    )
    assert not np.array_equal(noise[:80], [f.control["steer_noise"] for f in other][:80])
    clean_world, clean = _drive(inst, WorldConfig())
    assert all("steer_noise" not in f.control for f in clean)
    # the pulses push the ego off the clean line, and the expert still completes the route
    m = min(len(frames), len(clean))
    dev = [
        np.linalg.norm(a.ego.pose[:2] - b.ego.pose[:2])
        for a, b in zip(frames[:m], clean[:m], strict=True)
    ]
    assert max(dev) > 0.2
    assert world.outcome()["success"] and clean_world.outcome()["success"]


def test_perturbed_collection_logs_the_noise_and_refuses_worldtest(tmp_path):
    cfg = CollectConfig(
        out=tmp_path / "logs",
        episodes=1,
        seed=500,
        scenarios=("RouteFollowing",),
        width=32,
        height=16,
        max_frames=40,
        steer_noise=True,
        progress=False,
    )
    collect(cfg)
    frames = list(LogReader(episode_path(cfg.out, 0)).frames())
    assert len(frames) == 40 and all("steer_noise" in f.control for f in frames)
    with pytest.raises(CollectError, match="noise-draw"):
        CollectConfig(out=tmp_path, episodes=1, steer_noise=True, noise_draw=0)
    with pytest.raises(CollectError, match="worldtest is logged clean"):
        CollectConfig(out=tmp_path, split="worldtest", steer_noise=True)
