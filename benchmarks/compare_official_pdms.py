"""PDMS v1.1 side by side with the official NAVSIM scoring step: every sub-score and the speed.

    OMP_NUM_THREADS=1 taskset -c 0 .venv/bin/python benchmarks/compare_official_pdms.py \
        --ref-python /work/ref-venv/bin/python \
        --ref-path /work/ref-navsim:/work/ref-nuplan --scenes 500 --plans 4

Needs a separate virtualenv with the official sources (navsim @ 3e8291b, branch v1.1, and
nuplan-devkit @ e924167 on ``--ref-path``, numpy 1.26.4, shapely, scipy, geopandas, ...; see
``docs/benchmarks.md``). Without it the script says so and exits 0: it is not part of the
project's install or CI.

Random scenes on a map with a roadblock of three lanes, an intersection with a lane connector
and a carpark (the drivable-map rows are handed to both scorers as is, like a metric cache's),
tracks of every class at random places, headings and speeds (standing, 0.02 m/s, moving; some
touching the ego at t = 0, some appearing late or leaving early), a PDM-Closed-like reference
whose own first state is off the ego pose in half the scenes, and plans that keep the lane,
change lanes, curve, or jitter (comfort failures). The official side rebuilds each scene as the
objects of a v1.1 metric cache (``official_pdms_driver.py``) and times ``pdm_score`` alone per
scoring; ours times ``score_batch`` on the same scenes. Both run in this one invocation, in
``--rounds`` alternating blocks of scenes (official, then ours, on each block), in the process
and core this script is started with.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import box

from bevad.geometry import local_to_world_poses
from navsim_adapter.metric_cache import CachedMapAPI
from navsim_adapter.pdms import ScorerConfig, score_batch
from navsim_adapter.scene import EgoInit, Observation, Scene
from navsim_adapter.simulation import LQRConfig

KEYS = {
    "nc": "no_at_fault_collisions",
    "dac": "drivable_area_compliance",
    "ep": "ego_progress",
    "ttc": "time_to_collision_within_bound",
    "comfort": "comfort",
    "ddc": "driving_direction_compliance",
    "score": "score",
}
KINDS = ["vehicle"] * 6 + ["pedestrian", "pedestrian", "bicycle", "traffic_cone", "barrier"]
SIZES = {
    "vehicle": (4.5, 2.0),
    "pedestrian": (0.7, 0.7),
    "bicycle": (1.8, 0.7),
    "traffic_cone": (0.5, 0.5),
    "barrier": (2.0, 0.6),
}

MAP_ROWS = [
    ("rb_0", "ROADBLOCK", box(-60.0, -1.75, 400.0, 8.75)),
    ("lane_0", "LANE", box(-60.0, -1.75, 400.0, 1.75)),
    ("lane_1", "LANE", box(-60.0, 1.75, 400.0, 5.25)),
    ("lane_2", "LANE", box(-60.0, 5.25, 400.0, 8.75)),
    ("int_0", "INTERSECTION", box(40.0, -12.0, 60.0, 8.75)),
    ("lc_0", "LANE_CONNECTOR", box(40.0, -1.75, 60.0, 1.75)),
    ("cp_0", "CARPARK_AREA", box(-20.0, -12.0, 40.0, -1.75)),
]
ROUTE = ["lane_0", "lc_0"]


def random_scene(rng: np.random.Generator, k: int, n_plans: int) -> tuple[Scene, list]:
    speed = float(rng.choice([0.0, rng.uniform(0.0, 3.0), rng.uniform(3.0, 15.0)]))
    ego_pose = np.array(
        [rng.uniform(-5.0, 30.0), float(rng.choice([0.0, 1.75, 3.5, -1.0])), rng.normal(0, 0.05)]
    )
    accel = np.array([rng.uniform(-2.0, 2.0), 0.0])
    # tracks, constant velocity along their heading, in the map frame
    n = int(rng.integers(0, 11))
    t = np.arange(51) * 0.1
    tokens, types, size = [], [], np.zeros((n, 2))
    xy, heading = np.zeros((51, n, 2)), np.zeros((51, n))
    vel, present = np.zeros((51, n, 2)), np.zeros((51, n), dtype=bool)
    for i in range(n):
        kind = str(rng.choice(KINDS))
        rel = np.array([rng.uniform(-15.0, 45.0), rng.uniform(-6.0, 10.0)])
        if rng.random() < 0.15:  # touching the ego at t = 0
            rel = np.array([rng.uniform(-2.0, 5.0), rng.uniform(-2.5, 2.5)])
        h = float(rng.choice([0.0, np.pi, rng.uniform(-np.pi, np.pi)]) + rng.normal(0, 0.1))
        v = 0.0
        if kind in ("vehicle", "pedestrian", "bicycle"):
            v = float(rng.choice([0.0, 0.02, rng.uniform(0.0, 12.0)]))
        d = np.array([np.cos(h), np.sin(h)])
        xy[:, i] = ego_pose[:2] + rel + t[:, None] * v * d
        heading[:, i], vel[:, i] = h, v * d
        first = int(rng.choice([0, 0, 0, rng.integers(1, 30)]))
        last = int(rng.choice([50, 50, rng.integers(first, 51)]))
        present[first : last + 1, i] = True
        tokens.append(f"s{k}_t{i}")
        types.append(kind)
        size[i] = SIZES[kind]
    obs = Observation(tokens, types, size, xy, heading, vel, present)
    # PDM-Closed-like reference: 40 poses at 0.1 s, its own t0 state sometimes off the ego pose
    ref_speed = rng.uniform(0.0, 15.0)
    ref_t = np.arange(1, 41) * 0.1
    ref_y = -ego_pose[1] * np.clip(ref_t / 3.0, 0, 1)  # back towards the route lane
    ref = np.stack([ref_speed * ref_t, ref_y, np.zeros(40)], -1)
    start = rng.normal(0, [0.1, 0.05, 0.01]) if rng.random() < 0.5 else None
    scene = Scene(
        token=f"scene_{k:05d}",
        log_name="random",
        map_api=CachedMapAPI(f"random:{k}", MAP_ROWS),
        ego=EgoInit(ego_pose, np.array([speed, 0.0]), accel),
        human_future=np.zeros((8, 3)),
        observation=obs,
        route_lane_ids=ROUTE,
        centerline=np.array([[-60.0, 0.0], [400.0, 0.0]]),
        command=np.array([0, 0, 0, 1]),
        timestamp_us=1_000_000_000 + k * 10_000_000,
        reference_poses=ref,
        reference_interval=0.1,
        reference_start=start,
    )
    return scene, [random_plan(rng) for _ in range(n_plans)]


def random_plan(rng: np.random.Generator) -> np.ndarray:
    t = np.arange(1, 9) * 0.5
    v = rng.uniform(0.0, 18.0)
    kind = rng.integers(0, 4)
    if kind == 0:  # keep the lane
        poses = np.stack([v * t, np.zeros(8), np.zeros(8)], -1)
    elif kind == 1:  # lateral move
        y = rng.uniform(-8.0, 9.0) * np.clip(t / rng.uniform(1.0, 4.0), 0, 1)
        poses = np.stack([v * t, y, np.arctan2(np.gradient(y), np.gradient(v * t) + 1e-9)], -1)
    elif kind == 2:  # constant curvature
        kappa = rng.uniform(-0.1, 0.1)
        s = v * t
        h = kappa * s
        x = np.where(abs(kappa) > 1e-6, np.sin(h) / (kappa + 1e-12), s)
        y = np.where(abs(kappa) > 1e-6, (1 - np.cos(h)) / (kappa + 1e-12), 0.0)
        poses = np.stack([x, y, h], -1)
    else:  # jittery
        poses = np.stack([v * t, np.zeros(8), np.zeros(8)], -1) + rng.normal(
            0, [0.8, 0.3, 0.1], (8, 3)
        )
    # a NAVSIM Trajectory holds float32 poses; give both scorers the same values
    return poses.astype(np.float32).astype(np.float64)


def export(scene: Scene, plans: list) -> dict:
    origin = scene.ego.pose
    if scene.reference_start is None:
        start = origin
    else:
        start = local_to_world_poses(scene.reference_start[None], origin)[0]
    ref_world = np.concatenate([start[None], local_to_world_poses(scene.reference_poses, origin)])
    obs = scene.observation
    tracks = [
        {
            "token": tok,
            "type": obs.types[i],
            "length": float(obs.size[i, 0]),
            "width": float(obs.size[i, 1]),
            "xy": obs.xy[:, i].tolist(),
            "heading": obs.heading[:, i].tolist(),
            "velocity": obs.velocity[:, i].tolist(),
            "present": obs.present[:, i].tolist(),
        }
        for i, tok in enumerate(obs.tokens)
    ]
    return {
        "t0": scene.timestamp_us,
        "ego_pose": origin.tolist(),
        "ego_velocity": scene.ego.velocity.tolist(),
        "ego_acceleration": scene.ego.acceleration.tolist(),
        "ref_world": ref_world.tolist(),
        "tracks": tracks,
        "centerline": scene.centerline.tolist(),
        "route": list(scene.route_lane_ids),
        "map_ids": [r[0] for r in MAP_ROWS],
        "map_types": [r[1] for r in MAP_ROWS],
        "map_wkb": [shapely.to_wkb(r[2]).hex() for r in MAP_ROWS],
        "plans": [p.tolist() for p in plans],
    }


def score_ours(
    scenes: list[Scene], plans: list[list], chunk: int, solver: str = "pinv"
) -> tuple[list[dict], float]:
    cfg = ScorerConfig(version="v1.1", lqr=LQRConfig(solver=solver))
    rows: list[dict] = []
    seconds = 0.0
    n_plans = len(plans[0])
    for j in range(n_plans):  # one scoring per (scene, plan), like the official loop
        out: dict[str, dict] = {}
        for i in range(0, len(scenes), chunk):
            part = scenes[i : i + chunk]
            p = {s.token: plans[i + k][j] for k, s in enumerate(part)}
            start = time.perf_counter()
            for r in score_batch(part, p, cfg):
                out[r["token"]] = r
            seconds += time.perf_counter() - start
        rows.append(out)
    # back to the official order: scene-major, plan-minor
    ordered = [rows[j][s.token] for s in scenes for j in range(n_plans)]
    return ordered, seconds


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ref-python", default=os.environ.get("NAVSIM_REF_PYTHON", ""))
    ap.add_argument("--ref-path", default=os.environ.get("NAVSIM_REF_PATH", ""))
    ap.add_argument("--scenes", type=int, default=500)
    ap.add_argument("--plans", type=int, default=4)
    ap.add_argument("--chunk", type=int, default=64, help="scenes per score_batch call (ours)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--solver",
        nargs="+",
        default=["pinv"],
        choices=["pinv", "solve"],
        help="our LQR least-squares solver(s) to time and compare (pinv is the default)",
    )
    ap.add_argument(
        "--rounds",
        type=int,
        default=4,
        help="alternate official and ours over this many blocks of scenes (load drift)",
    )
    ap.add_argument("--out", type=Path, default=None, help="write the comparison as JSON here")
    args = ap.parse_args()
    ref_python = shutil.which(args.ref_python) if args.ref_python else None
    ref_dirs = [Path(p) for p in args.ref_path.split(os.pathsep) if p]
    if (
        not ref_python
        or not ref_dirs
        or not all((d / n).is_dir() for d, n in zip(ref_dirs, ["navsim", "nuplan"], strict=False))
    ):
        print(
            "skipped: the official side needs --ref-python (a virtualenv with numpy 1.26) and "
            "--ref-path <navsim checkout>:<nuplan-devkit checkout>; see docs/benchmarks.md"
        )
        return 0
    rng = np.random.default_rng(args.seed)
    pairs = [random_scene(rng, k, args.plans) for k in range(args.scenes)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(map(str, ref_dirs)))
    driver = Path(__file__).with_name("official_pdms_driver.py")
    # Rounds of consecutive scenes, each scored by the official step and then by ours, so that
    # a change of the machine's load during the run weighs on both sides alike.
    size = -(-len(pairs) // max(1, args.rounds))
    official_rows: list[dict] = []
    official_seconds, official_wall = 0.0, 0.0
    ours: dict[str, list[dict]] = {solver: [] for solver in args.solver}
    our_seconds = dict.fromkeys(args.solver, 0.0)
    loads = [os.getloadavg()[0]]
    for lo in range(0, len(pairs), size):
        block = pairs[lo : lo + size]
        with tempfile.TemporaryDirectory() as tmp:
            src, dst = Path(tmp) / "scenes.json", Path(tmp) / "official.json"
            src.write_text(json.dumps([export(s, p) for s, p in block]))
            wall = time.perf_counter()
            subprocess.run([ref_python, str(driver), str(src), str(dst)], check=True, env=env)
            official_wall += time.perf_counter() - wall
            official = json.loads(dst.read_text())
        official_rows += official["rows"]
        official_seconds += official["seconds"]
        for solver in args.solver:
            rows, seconds = score_ours(
                [s for s, _ in block], [p for _, p in block], args.chunk, solver
            )
            ours[solver] += rows
            our_seconds[solver] += seconds
        loads.append(os.getloadavg()[0])
    report: dict = {"scorings": len(pairs) * args.plans, "official_numpy": official["numpy"]}
    report["rounds"] = -(-len(pairs) // size)
    report["load_average_1min_per_round"] = loads
    report["official_scorings_per_s"] = report["scorings"] / official_seconds
    report["official_wall_s_incl_building"] = official_wall
    bad = []
    for solver in args.solver:
        rows = ours[solver]
        n = len(rows)
        part: dict = {"columns": {}}
        for key, col in KEYS.items():
            a = np.array([r[key] for r in rows])
            b = np.array([r[col] for r in official_rows])
            diff = np.abs(a - b)
            part["columns"][key] = {
                "max_abs_diff": float(diff.max()),
                "mismatches_1e-6": int((diff > 1e-6).sum()),
                "distinct_values": int(len(np.unique(np.round(b, 6)))),
                "mean_official": float(b.mean()),
            }
        part["ours_scorings_per_s"] = n / our_seconds[solver]
        part["speed_ratio"] = part["ours_scorings_per_s"] / report["official_scorings_per_s"]
        mism = [
            (i, {k: (rows[i][k], official_rows[i][c]) for k, c in KEYS.items()})
            for i in range(n)
            if any(abs(rows[i][k] - official_rows[i][c]) > 1e-6 for k, c in KEYS.items())
        ]
        part["first_mismatches"] = mism[:5]
        bad += mism
        report[f"ours_{solver}"] = part
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0 if not bad else 1


if __name__ == "__main__":
    sys.exit(main())
