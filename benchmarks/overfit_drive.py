"""Drive the routes a policy was trained on, in closed loop (the overfit check of issue 13).

A policy that cannot drive the very routes it imitated cannot drive held-out ones; this separates
"does not fit" from "does not generalise". The routes are re-planned exactly as ``bevad collect``
planned them (same ``--episodes``, ``--seed`` and ``--scenario`` flags give the same instances),
and driven by a saved policy or the expert::

    bevad collect --out runs/of/logs --episodes 4 --seed 500 --scenario RouteFollowing \\
        --scenario HighwayMerge --width 128 --height 64
    bevad convert runs/of/logs --out runs/of/data --height 64 --width 128
    bevad train recipes/configs/bevad_m.yaml tiny=true data.dataset=runs/of/data data.split=all \\
        "data.val_split=''" output_dir=runs/of/train ...
    python benchmarks/overfit_drive.py --episodes 4 --seed 500 --scenario RouteFollowing \\
        --scenario HighwayMerge --policy runs/of/train/checkpoints/000500/pretrained_model

Prints one line per route (scenario, RC, how it ended, infraction counts) and DS / RC / IR_s /
IR_d as JSON. ``--max-ticks`` caps each route (20 Hz ticks); a capped route ends as
``TickRuntime``.
"""

from __future__ import annotations

import argparse
import json

from bevad.closed_loop.criteria import CriteriaConfig
from bevad.closed_loop.driver import AgentSpec, drive_parallel
from bevad.closed_loop.env import EnvConfig
from bevad.closed_loop.metrics import summarize
from bevad.world.collect import WorldSource


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, required=True, help="as given to bevad collect")
    p.add_argument("--seed", type=int, default=0, help="as given to bevad collect")
    p.add_argument("--scenario", action="append", default=None, help="as given to bevad collect")
    p.add_argument("--policy", default=None, help="saved policy directory (default: the expert)")
    p.add_argument("--max-ticks", type=int, default=2000, help="20 Hz ticks per route at most")
    p.add_argument("--height", type=int, default=64)
    p.add_argument("--width", type=int, default=128)
    args = p.parse_args(argv)
    scenarios = tuple(args.scenario) if args.scenario else None
    tasks = WorldSource().plan(args.episodes, None, args.seed, scenarios)
    criteria = CriteriaConfig()
    criteria.max_ticks = args.max_ticks
    env = EnvConfig(image_height=args.height, image_width=args.width, criteria=criteria)
    spec = AgentSpec(kind="policy", checkpoint=args.policy) if args.policy else AgentSpec("expert")
    records = drive_parallel(
        [t.spec for t in tasks], spec, env, workers=1, num_envs=len(tasks), seed=0, progress=False
    )
    for r in records:
        counts = {k: len(v) for k, v in r.infractions.items() if v}
        print(r.index, r.scenario_name, f"RC {r.route_completion:.1f}", r.failure, counts)
    s = summarize(records, num_routes=len(records))
    print(
        json.dumps(
            {"DS": s.driving_score, "RC": s.route_completion, "IR_s": s.ir_s, "IR_d": s.ir_d}
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
