"""The expert's own log scored open loop: which scenes fail NC / DAC / DDC, per scenario.

    nice -n 10 python benchmarks/expert_log_scores.py --episodes 48 --seed 1 --max-frames 150

Plans the episodes as ``bevad collect --episodes N --seed S`` does, simulates them with the expert
(without rendering: the human planner needs no images), turns each into scorer scenes as
``bevad score --scenes LOGS --planner human`` does (``bevad.navsim_scenes``) and scores
the logged ego future. Prints the mean NC, DAC, DDC and PDMS, the same per scenario, and every
failing scene with its scenario and map; ``--csv`` writes every scene's row. The same numbers come
from collecting the logs and scoring them, only slower. ``--only 4,30`` scores only those
episode indices (of the same plan, so their seeds and tokens are unchanged); ``--road-edge 0``
scores the same episodes on roads that end at the edge line (the maps before the paved edge).
``--suite worldtest-v2`` scores the full-length episodes of a shipped worldtest version instead
(every scene, before curation; its tokens are the suite's).
"""

from __future__ import annotations

import argparse
import csv
from collections import defaultdict

import numpy as np

from bevad.navsim_scenes import map_api_from_roadmap, scenes_from_frames
from bevad.world.collect import WorldSource
from bevad.world.lane_graph import RoadMap
from bevad.world.sim import World
from navsim_adapter.baselines import load_planner
from navsim_adapter.runner import score_scenes

METRICS = ("nc", "dac", "ddc")


def _means(rows) -> str:
    return ", ".join(
        f"{k.upper()} {float(np.mean([r[k] for r in rows])):.4f}" for k in (*METRICS, "score")
    )


def _episodes(args):
    """(index, instance, seed, log name) of the episodes to simulate."""
    if args.suite:
        from bevad.suites import load_suite

        suite = load_suite(args.suite)
        for k, (e, inst) in enumerate(zip(suite.entries, suite.instances, strict=True)):
            yield k, inst, inst.seed, e["log"]
        return
    for task in WorldSource().plan(args.episodes, None, args.seed, None):
        yield task.index, task.spec, task.seed, f"episode_{task.index:06d}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=48)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--max-frames", type=int, default=150)
    p.add_argument("--only", default="", help="comma-separated episode indices to score")
    p.add_argument("--suite", default="", help="a worldtest version's episodes (full length)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--csv", default="", help="write every scene's row here")
    p.add_argument(
        "--road-edge",
        type=float,
        default=None,
        help="score on the maps with this paved road edge (m) instead of their own (0: none)",
    )
    args = p.parse_args()
    only = {int(i) for i in args.only.split(",") if i.strip()}
    scenes, owner, apis = [], {}, {}
    for index, spec, seed, name in _episodes(args):
        if only and index not in only:
            continue
        world = World(spec, seed=seed)
        frames = [world.reset()]
        while not world.done and (args.suite or len(frames) < args.max_frames):
            frames.append(world.step())
        mid = world.map.map_id
        if mid not in apis:  # through the map dict, as a log's map attachment
            d = world.map.to_dict()
            if args.road_edge is not None:
                d["meta"]["road_edge"] = args.road_edge
            apis[mid] = map_api_from_roadmap(RoadMap.from_dict(d))
        for s in scenes_from_frames(frames, world.info, apis[mid], name):
            owner[s.token] = (spec.scenario, mid, index)
            scenes.append(s)
    rows = score_scenes(scenes, planner=load_planner("human"), workers=args.workers, progress=False)
    print(f"{len(rows)} scenes: {_means(rows)}")
    per_scenario = defaultdict(list)
    for r in rows:
        per_scenario[owner[r["token"]][0]].append(r)
    for scenario, rs in sorted(per_scenario.items()):
        print(f"  {scenario}: {len(rs)} scenes: {_means(rs)}")
    failing = defaultdict(list)
    for r in rows:
        bad = {k: r[k] for k in METRICS if r[k] < 1}
        if bad:
            failing[owner[r["token"]]].append(f"{r['token']} {bad}")
    for (scenario, mid, index), lines in sorted(failing.items()):
        print(f"{scenario} (episode {index}, {mid}): {len(lines)} scenes")
        for line in lines:
            print(f"  {line}")
    if args.csv:
        with open(args.csv, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["token", "scenario", "map", *METRICS, "score"])
            for r in rows:
                sc, mid, _ = owner[r["token"]]
                w.writerow([r["token"], sc, mid, *(r[k] for k in METRICS), r["score"]])


if __name__ == "__main__":
    main()
