"""Cost of the world simulation per logged 10 Hz frame, without rendering.

CPU time (``time.process_time``, so a shared machine's load does not inflate it) of the
world simulation. Runs full expert episodes (one per scenario, seeded) and times ``World.step()``: traffic, right of
way, collision checks, the expert's decision and the frame record. A second pass drives the same
episodes with a fixed external control (no expert) to split the expert's share.

    OMP_NUM_THREADS=1 python benchmarks/bench_world_sim.py --per-scenario 1 --seed 0
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

from bevad.world.routes import sample_instances
from bevad.world.scenarios import scenario_names
from bevad.world.sim import World


def run(per_scenario: int, seed: int, max_frames: int) -> dict:
    insts = sample_instances(per_scenario * len(scenario_names()), seed=seed)
    expert_ms, external_ms, frames, ok = [], [], 0, 0
    for inst in insts:
        world = World(inst)
        world.reset()
        n = 0
        while not world.done and n < max_frames:
            t0 = time.process_time()
            world.step()
            expert_ms.append((time.process_time() - t0) * 1e3)
            n += 1
        frames += n
        ok += world.info.outcome["success"]
        world = World(inst)
        world.reset()
        for _ in range(min(n, 60)):
            if world.done:
                break
            t0 = time.process_time()
            world.step({"steer": 0.0, "throttle": 0.2, "brake": 0.0})
            external_ms.append((time.process_time() - t0) * 1e3)
    return {
        "episodes": len(insts),
        "frames": frames,
        "expert_success": ok / len(insts),
        "ms_per_frame_expert_mean": round(statistics.mean(expert_ms), 2),
        "ms_per_frame_expert_median": round(statistics.median(expert_ms), 2),
        "ms_per_frame_external_mean": round(statistics.mean(external_ms), 2),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--per-scenario", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-frames", type=int, default=400)
    args = p.parse_args()
    print(json.dumps(run(args.per_scenario, args.seed, args.max_frames), indent=2))


if __name__ == "__main__":
    main()
