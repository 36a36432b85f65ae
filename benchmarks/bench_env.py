"""Closed-loop env throughput: env steps/s with rendering, one batched env vs one route at a time.

    OMP_NUM_THREADS=1 python benchmarks/bench_env.py --ticks 120 --batch 4

Each configuration drives the same held-out routes with the privileged expert (autopilot, so the
numbers are the world + renderer + referee, not a policy) for ``--ticks`` control ticks at 20 Hz
and reports route-steps per second (one route advanced by one 0.05 s tick = one step). Renderers
are built before timing (they are cached per map in a run). Results go in docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import platform
import time

import torch

from bevad.closed_loop.env import ClosedLoopEnv, EnvConfig
from bevad.world.routes import heldout_split


def measure(
    routes, batch: int, ticks: int, render: bool, height: int, width: int, interval: int = 1
) -> float:
    cfg = EnvConfig(
        image_height=height,
        image_width=width,
        render=render,
        render_interval=interval,
        autopilot=True,
    )
    cfg.criteria.max_ticks = None
    env = ClosedLoopEnv(routes[:batch], num_envs=batch, config=cfg, cycle=True)
    td = env.reset()  # builds the worlds and (cached) renderers
    action = env.action_spec.zero()
    start = time.perf_counter()
    for _ in range(ticks):
        td = env.step(td.update(action))["next"]
        done = td["done"].reshape(-1)
        if done.any():
            td = env.reset(td.clone(False).set("_reset", done.reshape(-1, 1)))
    return batch * ticks / (time.perf_counter() - start)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--ticks", type=int, default=200, help="control ticks per configuration")
    p.add_argument("--batch", type=int, default=4, help="routes in the batched env")
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=256)
    args = p.parse_args()
    torch.set_num_threads(1)
    routes = heldout_split(args.batch, seed=10_000)
    print(
        f"machine: {platform.processor() or platform.machine()}, torch threads 1, {args.height}x{args.width} x 6 cameras"
    )
    modes = {
        "render every tick": (True, 1),
        "render every 4th tick (5 Hz planner)": (True, 4),
        "no rendering": (False, 1),
    }
    results = {}
    for name, (render, interval) in modes.items():
        for batch in (1, args.batch):
            sps = measure(routes, batch, args.ticks, render, args.height, args.width, interval)
            results[name, batch] = sps
            print(f"{name:38s} routes in env={batch}  {sps:7.1f} route-steps/s")
    for name in modes:
        print(f"{name}: batched / one route = {results[name, args.batch] / results[name, 1]:.2f}x")


if __name__ == "__main__":
    main()
