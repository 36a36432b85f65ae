"""Open-loop scores against closed-loop driving over many planners (issue 18, docs/correlation.md).

    S=runs/corr
    python benchmarks/correlation_study.py collect --out $S                # worldtest subset logs
    python benchmarks/correlation_study.py open --out $S --planner expert --planner cv ...
    python benchmarks/correlation_study.py drive --out $S --planner expert --planner cv ...
    python benchmarks/correlation_study.py report --out $S                 # CSV, JSON, plot

Each planner is scored **open loop** on a subset of ``worldtest-v2`` (PDMS v1.1, EPDMS v2 one
stage, EPDMS two-stage, L2 of the plan's pose at 1 / 2 / 3 s against the logged one, means over
the curated tokens) and **driven closed loop** on a subset of ``worldbench-v2`` (DS, SR, RC);
``report`` joins them into one row per planner (``rows.csv`` / ``rows.json``) and computes
Pearson and Spearman of each open-loop metric with DS and SR, with 95 % percentile-bootstrap
intervals over planners (:mod:`bevad.correlation`), and a scatter plot.

**Subsets** (the whole split does not fit 2 shared cores for ~15 planners): the worldtest
episodes are, per scenario, the first episode of the suite (in its order) that has curated
tokens (16 episodes, every scenario); they are collected with the expert worldtest-v2 pins
(:class:`bevad.world.collect.WorldSource` reads the suite's ``expert``), so the suite's tokens
exist in them. The worldbench routes are its first 16 (one per scenario), driven in full.

**Planners** (``--planner NAME``, each defined in both loops by the same rule):

- ``expert``: open loop the logged future (``human``), closed loop ``expert-plan`` (the expert's
  plan through decode, driver and PID).
- ``rot<deg>``: the expert's plan turned ``deg`` degrees left about the ego (open loop the logged
  poses rotated, yaw included; closed loop ``("expert", "path")`` rotated at every replan).
- ``speed<f>``: the expert's plan with its distance profile times ``f`` (open loop the logged
  poses resampled at ``f`` times their arclength at each time, extrapolated along the last
  heading past the end; closed loop ``("expert", "distance")`` times ``f``).
- ``cv``: constant velocity (open loop NAVSIM's; closed loop a straight 30 m path ahead at the
  current speed, which from a standstill never moves).
- ``lane_follower``: the route centre line at up to 8 m/s, slower in curves
  (:class:`bevad.closed_loop.driver.LaneFollowerAgent`); open loop the scene's route
  centre line from the ego's projection, speed from the current one towards the same target at
  +2 / -3 m/s^2.
- ``bevad:<run>:<step>``: a BevAD checkpoint ``<runs>/<run>/train/checkpoints/<step>/pretrained_model``
  (``--runs``, default ``runs/`` of the working directory, read only), open loop on the logged
  cameras, closed loop at its own image size; ``--seed`` seeds torch before sampling.

Results are cached per planner and seed as JSON under ``--out`` (``open/<name>_s<seed>.json``,
``drive/<name>_s<seed>.json``); a stage skips what exists (``--force`` redoes it).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import resource
import sys
import time
from pathlib import Path

import numpy as np

log = logging.getLogger("correlation_study")

RUNS = Path("runs")  # where docs/study.md trains its checkpoints
OPEN_KEYS = ("PDMS", "EPDMS", "EPDMS_2stage", "L2_1s", "L2_2s", "L2_3s")
CLOSED_KEYS = ("DS", "SR", "RC")
CAMERA_PLANNERS = ("bevad:",)


def _cpu() -> float:
    s = resource.getrusage(resource.RUSAGE_SELF)
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


# --- the worldtest subset ----------------------------------------------------------------------
def subset_episodes(suite_name: str = "worldtest-v2") -> list[int]:
    """Per scenario, the index of the suite's first episode with curated tokens (suite order)."""
    from bevad.suites import load_suite

    suite = load_suite(suite_name)
    seen, out = set(), []
    for e, x in zip(suite.entries, suite.instances, strict=True):
        if e["tokens"] and x.scenario not in seen:
            seen.add(x.scenario)
            out.append(int(e["log"].rsplit("_", 1)[1]))
    return sorted(out)


def subset_tokens(suite_name: str = "worldtest-v2") -> list[str]:
    from bevad.suites import load_suite

    keep = {f"episode_{i:06d}" for i in subset_episodes(suite_name)}
    return [t for e in load_suite(suite_name).entries if e["log"] in keep for t in e["tokens"]]


def run_collect(args) -> None:
    from bevad.suites import load_suite
    from bevad.world.collect import CollectConfig, WorldSource, collect

    keep = set(subset_episodes(args.split))

    class Subset(WorldSource):
        def plan(self, episodes, split, seed, scenarios):
            return [t for t in super().plan(episodes, split, seed, scenarios) if t.index in keep]

    size = load_suite(args.split).data["images"]
    cfg = CollectConfig(
        out=Path(args.out) / "logs",
        split=args.split,
        width=size["width"],
        height=size["height"],
        workers=args.workers,
        progress=False,
    )
    t0, c0 = time.perf_counter(), _cpu()
    res = collect(cfg, source=Subset())
    print(
        f"collected {len(res.episodes)} episodes ({sum(e.frames for e in res.episodes)} frames) "
        f"in {time.perf_counter() - t0:.0f} s wall, {_cpu() - c0:.0f} CPU-s; "
        f"{len(res.failures)} failed"
    )


# --- open-loop planners ------------------------------------------------------------------------
def rotate_poses(poses: np.ndarray, degrees: float) -> np.ndarray:
    """``[N, 3]`` ego-frame poses turned ``degrees`` (left positive) about the ego origin."""
    a = math.radians(degrees)
    c, s = math.cos(a), math.sin(a)
    out = np.array(poses, dtype=np.float64, copy=True)
    x, y = out[:, 0].copy(), out[:, 1].copy()
    out[:, 0], out[:, 1] = c * x - s * y, s * x + c * y
    out[:, 2] = out[:, 2] + a
    return out


def scale_progress(poses: np.ndarray, factor: float) -> np.ndarray:
    """``[N, 3]`` poses at 0.5 s re-timed so the ego covers ``factor`` times the arclength by each
    time (the same path, driven ``factor`` times as far); past the last pose the path goes on
    straight along its last heading."""
    poses = np.asarray(poses, dtype=np.float64)
    pts = np.vstack([[0.0, 0.0], poses[:, :2]])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    yaw = np.concatenate([[0.0], poses[:, 2]])
    want = factor * s[1:]
    out = np.empty_like(poses)
    for k, w in enumerate(want):
        if w <= s[-1]:
            i = int(np.clip(np.searchsorted(s, w, side="right") - 1, 0, len(seg) - 1))
            f = 0.0 if seg[i] == 0 else (w - s[i]) / seg[i]
            out[k, :2] = pts[i] + f * (pts[i + 1] - pts[i])
            out[k, 2] = yaw[i] + f * (yaw[i + 1] - yaw[i])
        else:
            extra = w - s[-1]
            out[k, :2] = pts[-1] + extra * np.array([math.cos(yaw[-1]), math.sin(yaw[-1])])
            out[k, 2] = yaw[-1]
    return out


_LANE_FOLLOWERS: dict = {}


def lane_follow_poses(scene, cruise: float = 8.0, lat_accel: float = 2.0) -> np.ndarray:
    """The lane follower's open-loop plan: the route centre line ahead of the ego (``[8, 3]``)."""
    from bevad.closed_loop.driver import LaneFollowerAgent

    ego = np.asarray(scene.ego.pose, dtype=np.float64)
    line = np.asarray(scene.centerline, dtype=np.float64)
    c, s = math.cos(ego[2]), math.sin(ego[2])
    d = line - ego[:2]
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
    k = int(np.argmin(np.linalg.norm(local, axis=1)))
    ahead = local[k:]
    if len(ahead) < 2 or np.linalg.norm(ahead[-1] - ahead[0]) < 1.0:
        ahead = np.array([[0.0, 0.0], [1.0, 0.0]])
    ahead = np.vstack([[0.0, 0.0], ahead])
    key = (cruise, lat_accel)
    if key not in _LANE_FOLLOWERS:  # one agent (its PID is not used here)
        _LANE_FOLLOWERS[key] = LaneFollowerAgent(cruise, lat_accel)
    path, target = _LANE_FOLLOWERS[key].plan(ahead)
    v = float(np.linalg.norm(scene.ego.velocity))
    dist, dt = [], 0.1
    travelled = 0.0
    for step in range(1, 41):
        a = 2.0 if target[0] > v else -3.0
        v = min(v + a * dt, target[0]) if a > 0 else max(v + a * dt, target[0])
        travelled += v * dt
        if step % 5 == 0:
            dist.append(travelled)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    sp = np.concatenate([[0.0], np.cumsum(seg)])
    heading = np.arctan2(np.diff(path[:, 1]), np.diff(path[:, 0]))
    out = np.zeros((8, 3))
    for i, w in enumerate(dist):
        if w <= sp[-1]:
            j = int(np.clip(np.searchsorted(sp, w, side="right") - 1, 0, len(seg) - 1))
            f = 0.0 if seg[j] == 0 else (w - sp[j]) / seg[j]
            out[i, :2] = path[j] + f * (path[j + 1] - path[j])
            out[i, 2] = heading[j]
        else:
            out[i, :2] = path[-1] + (w - sp[-1]) * np.array(
                [math.cos(heading[-1]), math.sin(heading[-1])]
            )
            out[i, 2] = heading[-1]
    return out


class _Open:
    """Open-loop planner of a study name (``navsim_adapter.baselines.Planner`` protocol)."""

    requires_scene = True
    requires_cameras = False

    def __init__(self, name: str, fn=None, inner=None):
        self.name, self.fn, self.inner = name, fn, inner
        if inner is not None:
            self.requires_cameras = bool(getattr(inner, "requires_cameras", False))
            self.plan_in_process = bool(getattr(inner, "plan_in_process", False))

    def plan(self, scene):
        return self.plan_batch([scene])[0]

    def plan_batch(self, scenes):
        if self.inner is not None:
            return self.inner.plan_batch(scenes)
        return [self.fn(s) for s in scenes]


def _checkpoint(name: str, runs: Path) -> Path:
    _, run, step = name.split(":")
    return runs / run / "train" / "checkpoints" / f"{int(step):06d}" / "pretrained_model"


def open_planner(name: str, runs: Path = RUNS):
    from navsim_adapter.baselines import ConstantVelocityPlanner

    if name == "expert":
        return _Open(name, lambda s: s.get_future_trajectory())
    if m := re.fullmatch(r"rot(-?[0-9.]+)", name):
        deg = float(m.group(1))
        return _Open(name, lambda s: rotate_poses(s.get_future_trajectory(), deg))
    if m := re.fullmatch(r"speed([0-9.]+)", name):
        f = float(m.group(1))
        return _Open(name, lambda s: scale_progress(s.get_future_trajectory(), f))
    if name == "cv":
        return _Open(name, inner=ConstantVelocityPlanner())
    if name == "lane_follower":
        return _Open(name, lane_follow_poses)
    if name.startswith("bevad:"):
        from bevad.navsim_planner import BevADPlanner
        from bevad.policy import BevADPolicy

        return _Open(name, inner=BevADPlanner(BevADPolicy.from_pretrained(_checkpoint(name, runs))))
    raise ValueError(
        f"unknown planner {name!r}: expert, rot<deg>, speed<f>, cv, lane_follower, "
        "bevad:<run>:<step>"
    )


def _mean(rows, key="score") -> float:
    vals = [float(r[key]) for r in rows if r.get("valid", True) and r.get(key) is not None]
    vals = [v for v in vals if math.isfinite(v)]
    return float(np.mean(vals)) if vals else math.nan


def run_open(args) -> None:
    import torch

    from bevad.navsim_scenes import scenes_from_log
    from bevad.two_stage_scenes import groups_from_log
    from navsim_adapter.pdms import ScorerConfig, reference_poses
    from navsim_adapter.runner import score_scenes
    from navsim_adapter.two_stage import score_two_stage

    out = Path(args.out)
    (out / "open").mkdir(parents=True, exist_ok=True)
    todo = [
        n
        for n in args.planner
        if args.force or not (out / "open" / f"{_safe(n)}_s{args.seed}.json").exists()
    ]
    if not todo:
        print("open: every planner is done")
        return
    cameras = any(n.startswith(CAMERA_PLANNERS) for n in todo)
    tokens = subset_tokens(args.split)
    logs = sorted((out / "logs").glob("episode_*.mcap"))
    t0, c0 = time.perf_counter(), _cpu()
    by_token = {}
    groups = []
    for p in logs:
        for s in scenes_from_log(p, stride=5, cameras=cameras):
            by_token[s.token] = s
        groups += groups_from_log(p, stride=5, cameras=cameras, tokens=set(tokens))
    missing = [t for t in tokens if t not in by_token]
    if missing:
        raise SystemExit(
            f"{len(missing)} of the subset's {len(tokens)} tokens are not in {out / 'logs'} "
            f"(e.g. {missing[:3]}): the logs do not match {args.split}"
        )
    scenes = [by_token[t] for t in tokens]
    # PDM-Closed (the EP reference) is planned once per scene, stage 2 included, and reused by
    # every planner (score_scenes plans it for scenes without scene.reference_poses)
    every = {s.token: s for s in scenes}
    for g in groups:
        for sc in (g.original, g.previous, *[x for pair in g.synthetic for x in pair]):
            if sc is not None:
                every.setdefault(sc.token, sc)
    refs_path = out / "open" / "pdm_references.npz"  # the same scenes with or without images
    refs = dict(np.load(refs_path)) if refs_path.exists() else {}
    todo_refs = [sc for t, sc in every.items() if t not in refs]
    if todo_refs:
        planned = reference_poses(todo_refs, ScorerConfig(version="v2"))
        for sc, ref in zip(todo_refs, planned, strict=True):
            if isinstance(ref, tuple):  # else a SceneError: the row is invalid when scored
                refs[sc.token] = ref[0]
        np.savez(refs_path, **refs)
    for t, sc in every.items():
        if t in refs:
            sc.reference_poses, sc.reference_interval = refs[t], 0.1
    print(
        f"open: {len(scenes)} scenes, {len(groups)} two-stage groups "
        f"({sum(len(g.synthetic) for g in groups)} synthetic pairs) from {len(logs)} logs in "
        f"{time.perf_counter() - t0:.0f} s wall, {_cpu() - c0:.0f} CPU-s"
    )
    v1, v2 = ScorerConfig(version="v1.1"), ScorerConfig(version="v2")
    for name in todo:
        t1, c1 = time.perf_counter(), _cpu()
        torch.manual_seed(args.seed)
        planner = open_planner(name, Path(args.runs))
        plans = dict(zip(tokens, planner.plan_batch(scenes), strict=True))
        row: dict = {"planner": name, "seed": args.seed, "scenes": len(scenes)}
        r1 = score_scenes(scenes, plans=plans, cfg=v1, workers=1, progress=False)
        r2 = score_scenes(scenes, plans=plans, cfg=v2, workers=1, progress=False)
        row["PDMS"], row["EPDMS"] = _mean(r1), _mean(r2)
        for k in v1.keys[:-1]:
            row[f"v1_{k}"] = _mean(r1, k)
        for k in v2.keys[:-1]:
            row[f"v2_{k}"] = _mean(r2, k)
        for sec in (1, 2, 3):
            i = 2 * sec - 1
            row[f"L2_{sec}s"] = float(
                np.mean(
                    [np.linalg.norm(plans[s.token][i, :2] - s.human_future[i, :2]) for s in scenes]
                )
            )
        torch.manual_seed(args.seed)
        res = score_two_stage(groups, planner=planner, cfg=v2, workers=1, progress=False)
        row["EPDMS_2stage"] = float(res.summary["score"]["combined"])
        row["EPDMS_stage_one"] = float(res.summary["score"]["stage_one"])
        row["EPDMS_stage_two"] = float(res.summary["score"]["stage_two"])
        row["groups"] = len(res.groups)
        row["wall_s"], row["cpu_s"] = time.perf_counter() - t1, _cpu() - c1
        (out / "open" / f"{_safe(name)}_s{args.seed}.json").write_text(json.dumps(row, indent=1))
        print(
            f"open {name} seed {args.seed}: PDMS {row['PDMS']:.3f} EPDMS {row['EPDMS']:.3f} "
            f"2-stage {row['EPDMS_2stage']:.3f} L2@3s {row['L2_3s']:.2f} m "
            f"({row['wall_s']:.0f} s wall, {row['cpu_s']:.0f} CPU-s)"
        )


# --- closed-loop agents ------------------------------------------------------------------------
def _expert_plan_agent(rotate: float = 0.0, factor: float = 1.0):
    import torch

    from bevad.closed_loop.driver import ExpertPlanPlanner, PlanningAgent
    from bevad.closed_loop.env import EXPERT_DISTANCE, EXPERT_PATH

    class Perturbed(ExpertPlanPlanner):
        def __call__(self, td):
            path = td.get(EXPERT_PATH)
            if rotate:
                a = math.radians(rotate)
                rot = torch.tensor(
                    [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=path.dtype
                )
                td.set(EXPERT_PATH, path @ rot.T)
            if factor != 1.0:
                td.set(EXPERT_DISTANCE, td.get(EXPERT_DISTANCE) * factor)
            return super().__call__(td)

    return PlanningAgent(Perturbed(), representation="path", needs_images=False)


class ConstantVelocityAgent:
    """Closed-loop constant velocity: a straight 30 m path ahead at the current speed."""

    autopilot = False
    model_interval = 1
    needs_images = False

    def __init__(self):
        from bevad.control import PIDControl

        self.control = PIDControl(None, representation="path")

    def reset(self) -> None:
        self.control.reset()

    def __call__(self, td, tick):
        import torch

        from tensordict_specs import keys as K

        b = td.batch_size[0]
        speed = td.get(K.OBS_EGO_SPEED).reshape(b, 1).float()
        path = torch.zeros(b, 30, 2)
        path[:, :, 0] = torch.arange(1.0, 31.0)
        td.set(K.PLAN_PATH, path)
        td.set(K.PLAN_SPEED, speed.expand(b, 15).clone())
        return self.control(td)


def drive_agent(name: str, runs: Path = RUNS):
    """``(agent, env settings)`` of a study name."""
    from bevad.closed_loop.driver import LaneFollowerAgent, load_policy_agent

    if name == "expert":
        return _expert_plan_agent(), {"expert_plan": True}
    if m := re.fullmatch(r"rot(-?[0-9.]+)", name):
        return _expert_plan_agent(rotate=float(m.group(1))), {"expert_plan": True}
    if m := re.fullmatch(r"speed([0-9.]+)", name):
        return _expert_plan_agent(factor=float(m.group(1))), {"expert_plan": True}
    if name == "cv":
        return ConstantVelocityAgent(), {}
    if name == "lane_follower":
        return LaneFollowerAgent(), {}
    if name.startswith("bevad:"):
        return load_policy_agent(str(_checkpoint(name, runs)))
    raise ValueError(f"unknown planner {name!r}")


def run_drive(args) -> None:
    from dataclasses import replace

    import torch

    from bevad.closed_loop.driver import drive
    from bevad.closed_loop.env import EnvConfig
    from bevad.closed_loop.metrics import summarize
    from bevad.suites.worldbench import worldbench_criteria, worldbench_routes

    torch.set_num_threads(1)
    out = Path(args.out) / "drive"
    out.mkdir(parents=True, exist_ok=True)
    routes = worldbench_routes(args.routes)[: args.num_routes]
    for name in args.planner:
        path = out / f"{_safe(name)}_s{args.seed}.json"
        if path.exists() and not args.force:
            print(f"drive {name} seed {args.seed}: done ({path})")
            continue
        t0, c0 = time.perf_counter(), _cpu()
        torch.manual_seed(args.seed)
        agent, env_kw = drive_agent(name, Path(args.runs))
        cfg = replace(EnvConfig(criteria=worldbench_criteria()), **env_kw)
        records = drive(routes, agent, cfg, num_envs=args.batch, seed=0, progress=False)
        s = summarize(records, num_routes=len(routes))
        row = {
            "planner": name,
            "seed": args.seed,
            "routes": len(routes),
            "DS": float(s.driving_score),
            "SR": 100.0 * float(s.success_rate),
            "RC": float(s.route_completion),
            "per_route_DS": [float(r.driving_score) for r in records],
            "wall_s": time.perf_counter() - t0,
            "cpu_s": _cpu() - c0,
        }
        path.write_text(json.dumps(row, indent=1))
        print(
            f"drive {name} seed {args.seed}: DS {row['DS']:.1f} SR {row['SR']:.1f} "
            f"RC {row['RC']:.1f} ({row['wall_s']:.0f} s wall, {row['cpu_s']:.0f} CPU-s)"
        )


# --- report ------------------------------------------------------------------------------------
def load_rows(out: Path) -> list[dict]:
    """One row per planner: open- and closed-loop values, means over the seeds run in both."""
    rows = []
    opened = {}
    for p in sorted((out / "open").glob("*_s*.json")):
        r = json.loads(p.read_text())
        opened.setdefault(r["planner"], []).append(r)
    driven = {}
    for p in sorted((out / "drive").glob("*_s*.json")):
        r = json.loads(p.read_text())
        driven.setdefault(r["planner"], []).append(r)
    for name in opened:
        if name not in driven:
            continue
        row = {"planner": name, "open_seeds": len(opened[name]), "drive_seeds": len(driven[name])}
        for k in OPEN_KEYS:
            vals = [r[k] for r in opened[name]]
            row[k] = float(np.mean(vals))
            row[f"{k}_spread"] = float(np.max(vals) - np.min(vals))
        for k in CLOSED_KEYS:
            vals = [r[k] for r in driven[name]]
            row[k] = float(np.mean(vals))
            row[f"{k}_spread"] = float(np.max(vals) - np.min(vals))
        rows.append(row)
    return rows


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(16, 4))
    for ax, key, label in zip(
        axes,
        ("PDMS", "EPDMS", "EPDMS_2stage", "L2_3s"),
        ("PDMS v1.1", "EPDMS v2 (one stage)", "EPDMS two-stage", "L2 at 3 s (m)"),
        strict=True,
    ):
        for r in rows:
            kind = r["planner"].split(":")[0]
            color = {"bevad": "tab:blue", "expert": "tab:green"}.get(kind, "tab:orange")
            if re.fullmatch(r"(rot|speed).*", kind):
                color = "tab:olive"
            ax.scatter(r[key], r["DS"], color=color, s=20)
            ax.annotate(r["planner"].replace("bevad:", ""), (r[key], r["DS"]), fontsize=6)
        ax.set_xlabel(label)
        ax.set_ylabel("DS (worldbench subset)")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def run_report(args) -> None:
    import csv

    from bevad.correlation import correlation_table

    out = Path(args.out)
    rows = load_rows(out)
    keys = sorted({k for r in rows for k in r})
    with open(out / "rows.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["planner", *[k for k in keys if k != "planner"]])
        w.writeheader()
        w.writerows(rows)
    table = correlation_table(rows, OPEN_KEYS, ("DS", "SR"), samples=args.bootstrap)
    (out / "rows.json").write_text(json.dumps({"rows": rows, "correlations": table}, indent=1))
    print("| planner | PDMS | EPDMS | EPDMS 2-stage | L2 1 s | L2 2 s | L2 3 s | DS | SR | RC |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in sorted(rows, key=lambda r: -r["DS"]):
        print(
            f"| {r['planner']} | {100 * r['PDMS']:.1f} | {100 * r['EPDMS']:.1f} | "
            f"{100 * r['EPDMS_2stage']:.1f} | {r['L2_1s']:.2f} | {r['L2_2s']:.2f} | "
            f"{r['L2_3s']:.2f} | {r['DS']:.1f} | {r['SR']:.1f} | {r['RC']:.1f} |"
        )
    print()
    print("| open loop | closed loop | n | Pearson r [95 % CI] | Spearman rho [95 % CI] |")
    print("|---|---|---|---|---|")
    for t in table:
        print(
            f"| {t['open']} | {t['closed']} | {t['n']} | {t['pearson']:+.2f} "
            f"[{t['pearson_lo']:+.2f}, {t['pearson_hi']:+.2f}] | {t['spearman']:+.2f} "
            f"[{t['spearman_lo']:+.2f}, {t['spearman_hi']:+.2f}] |"
        )
    if args.plot:
        _plot(rows, Path(args.plot))
        print(f"wrote {args.plot}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("stage", choices=("collect", "open", "drive", "report"))
    p.add_argument("--out", default="runs/corr")
    p.add_argument("--planner", action="append", default=[])
    p.add_argument("--seed", type=int, default=0, help="torch seed (sampling of learned planners)")
    p.add_argument("--runs", default=str(RUNS), help="where bevad:<run>:<step> checkpoints live")
    p.add_argument("--split", default="worldtest-v2")
    p.add_argument("--routes", default="worldbench-v2")
    p.add_argument("--num-routes", type=int, default=16)
    p.add_argument("--batch", type=int, default=4, help="routes side by side in one env")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--bootstrap", type=int, default=2000)
    p.add_argument("--plot", default="")
    p.add_argument("--force", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    {"collect": run_collect, "open": run_open, "drive": run_drive, "report": run_report}[
        args.stage
    ](args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
