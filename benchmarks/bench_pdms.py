"""PDMS v1.1 scoring throughput: scenes/s by worker count, solver, and agents per scene.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_pdms.py --scenes 600 --workers 1 2

Scenes come from world-style episodes on the built-in maps (``bevad.world.testing.
world_episode``: the default map density of the world's generator) with extra agents scattered
along the route. The EP reference (PDM-Closed) is planned once first, as NAVSIM's metric cache
does, and passed as explicit references; the PDM-Closed cost is reported separately. All timings
of one run are side by side on the same machine (``navsim_exact`` on, i.e. NAVSIM's LQR matrix).
"""

from __future__ import annotations

import argparse
import os
import resource
import time

import numpy as np

from bevad.navsim_scenes import map_api_from_roadmap, scenes_from_frames
from bevad.world.testing import world_episode
from navsim_adapter.baselines import ConstantVelocityPlanner
from navsim_adapter.pdm_closed import plan_pdm_closed_batch
from navsim_adapter.pdms import ScorerConfig
from navsim_adapter.runner import score_scenes
from navsim_adapter.scene import Observation
from navsim_adapter.simulation import LQRConfig


def with_agents(scenes, n_agents: int, seed: int = 0):
    """Add ``n_agents`` constant-velocity vehicles 15-80 m around the ego (mostly off its path)."""
    rng = np.random.default_rng(seed)
    for s in scenes:
        obs = s.observation
        t = obs.num_steps
        ang = rng.uniform(-np.pi, np.pi, n_agents)
        dist = rng.uniform(15.0, 80.0, n_agents)
        xy0 = s.ego.pose[:2] + np.stack([np.cos(ang), np.sin(ang)], -1) * dist[:, None]
        heading = rng.uniform(-np.pi, np.pi, n_agents)
        speed = rng.uniform(0.0, 8.0, n_agents)
        vel = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[:, None]
        steps = np.arange(t)[:, None, None] * 0.1
        s.observation = Observation(
            tokens=obs.tokens + [f"extra_{i}" for i in range(n_agents)],
            types=obs.types + ["vehicle"] * n_agents,
            size=np.concatenate([obs.size, np.tile([4.5, 2.0], (n_agents, 1))]),
            xy=np.concatenate([obs.xy, xy0[None] + steps * vel[None]], axis=1),
            heading=np.concatenate([obs.heading, np.tile(heading, (t, 1))], axis=1),
            velocity=np.concatenate([obs.velocity, np.tile(vel, (t, 1, 1))], axis=1),
            present=np.concatenate([obs.present, np.ones((t, n_agents), bool)], axis=1),
        )
    return scenes


def build_scenes(n: int):
    scenes = []
    maps = ["town01", "town02", "town03", "town04", "town05"]
    k = 0
    while len(scenes) < n:
        info, frames, rm = world_episode(maps[k % len(maps)], num_frames=260, image_size=(8, 8))
        scenes += scenes_from_frames(frames, info, map_api_from_roadmap(rm), f"ep{k}", stride=1)
        k += 1
    return scenes[:n]


def timed(fn):
    """(result, wall seconds, CPU seconds of this process and its finished children)."""

    def cpu() -> float:
        me, kids = (
            resource.getrusage(resource.RUSAGE_SELF),
            resource.getrusage(resource.RUSAGE_CHILDREN),
        )
        return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime

    t0, c0 = time.perf_counter(), cpu()
    out = fn()
    return out, time.perf_counter() - t0, cpu() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=600)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--agents", type=int, nargs="+", default=[0, 20, 50, 100])
    args = ap.parse_args()
    print(f"machine: {os.cpu_count()} CPUs; OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}")
    scenes = build_scenes(args.scenes)
    refs_list, t_pdm, c_pdm = timed(lambda: plan_pdm_closed_batch(scenes))
    refs = {s.token: r for s, r in zip(scenes, refs_list, strict=True)}
    print(
        f"{len(scenes)} scenes; PDM-Closed reference (15 proposals, 1 process): "
        f"{len(scenes) / t_pdm:.1f} scenes/s wall, {1000 * c_pdm / len(scenes):.1f} CPU-ms/scene"
    )
    planner = ConstantVelocityPlanner()
    print(
        "| agents/scene | solver | workers | scenes/s (wall) | CPU-ms/scene | scenes/s per 2 free cores |"
    )
    print("|---|---|---|---|---|---|")
    for n_agents in args.agents:
        batch = with_agents(build_scenes(args.scenes) if n_agents else scenes, n_agents)
        for solver in ("pinv", "solve"):
            cfg = ScorerConfig(lqr=LQRConfig(solver=solver))
            for w in args.workers:
                _, dt, cpu_s = timed(
                    lambda cfg=cfg, w=w, batch=batch: score_scenes(
                        batch,
                        planner=planner,
                        cfg=cfg,
                        references=refs,
                        workers=w,
                        progress=False,
                        chunk_size=64,
                    )
                )
                ms = 1000 * cpu_s / len(batch)
                print(
                    f"| {n_agents + 1} | {solver} | {w} | {len(batch) / dt:.0f} | {ms:.2f} | {2000 / ms:.0f} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
