"""Closed-loop steering diagnosis: the policy's planned path against the expert's, state by state.

While a saved policy drives, the env also lets the privileged expert plan from the same state
(``EnvConfig(expert_plan=True)``; the expert does not drive). At every planning call this records
the lateral offset of both paths at 5, 10 and 20 m ahead, and how far the ego is from the
expert's reference line (the expert's path at 1 m ahead, negated). Two numbers say why a policy
leaves its lanes:

* ``slope``: least-squares slope of the policy's lateral offset at 10 m on the expert's. 1 means
  the policy turns as much as the expert would from that state; well below 1, it under-steers
  (curves and corrections alike).
* the mean absolute difference at 10 m, binned by how far the ego is off the line: if it is small
  on the line and grows off it, the policy follows roads it has seen but has not learned to come
  back (compounding error; see :mod:`bevad.world.perturbation`); if it is large already on the
  line, the policy does not read the road.

And the speed: at every call the controller's desired speed of both plans (the mean planned speed
at 0.4 and 1.0 s, :class:`bevad.control.LongitudinalController`) and the ego's. ``hold_share``
is the share of calls at which the policy's desired speed is below the controller's brake
threshold (0.4 m/s) while the expert's is above 1 m/s: the policy holds where the expert would go
(a standstill it never leaves, or a stop-and-go crawl); ``speed_ratio`` the policy's mean desired
speed over the expert's from the same states.

Routes as in ``benchmarks/overfit_drive.py`` (the same flags re-plan the routes ``bevad collect``
planned), ``--heldout N`` routes of the held-out maps, or the first ``--routes N`` of a
worldbench suite (``--suite worldbench-v2``, with its criteria)::

    python benchmarks/plan_vs_expert.py --policy CKPT --episodes 4 --seed 500 \\
        --scenario RouteFollowing --scenario HighwayMerge --max-ticks 1200

Prints one JSON line per route and one for all routes.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from bevad.closed_loop.criteria import CriteriaConfig
from bevad.closed_loop.driver import drive, expert_plan_agent, load_policy_agent
from bevad.closed_loop.env import EXPERT_DISTANCE, EXPERT_PATH, EnvConfig
from bevad.control import LongitudinalController, distance_to_speed
from bevad.world.collect import WorldSource
from bevad.world.routes import heldout_split
from tensordict_specs import keys as K

AHEAD = (5, 10, 20)  # metres: path points 1 m apart, point k is k + 1 m ahead
BINS = (0.0, 0.3, 0.8, float("inf"))  # metres off the expert's line


DESIRED = LongitudinalController()  # its desired_speed is what the controller follows
BRAKE_BELOW = DESIRED.cfg.brake_speed  # m/s: a desired speed below this brakes


class Recorder:
    """Wraps a planner; keeps per call (route slot, policy lateral, expert lateral, offset,
    policy desired speed, expert desired speed, ego speed)."""

    def __init__(self, planner):
        self.planner = planner
        self.rows: list[tuple] = []

    def __call__(self, td):
        out = self.planner(td)
        pol = out.get(K.PLAN_PATH).detach().numpy()
        exp = td.get(EXPERT_PATH).numpy()
        pol_v = [DESIRED.desired_speed(v) for v in out.get(K.PLAN_SPEED).detach().numpy()]
        exp_v = [
            DESIRED.desired_speed(v) for v in distance_to_speed(td.get(EXPERT_DISTANCE).numpy())
        ]
        ego_v = td.get(K.OBS_EGO_SPEED).numpy()[:, 0]
        idx = [a - 1 for a in AHEAD]
        for b in range(pol.shape[0]):
            if not np.any(exp[b]):  # slot idle (no route)
                continue
            self.rows.append((b, pol[b, idx, 1], exp[b, idx, 1], -float(exp[b, 0, 1]),
                              float(pol_v[b]), float(exp_v[b]), float(ego_v[b])))  # fmt: skip
        return out


def summarize(rows) -> dict:
    if not rows:
        return {"calls": 0}
    pol = np.stack([r[1] for r in rows])
    exp = np.stack([r[2] for r in rows])
    off = np.abs([r[3] for r in rows])
    k = AHEAD.index(10)
    slope = float((pol[:, k] * exp[:, k]).sum() / max((exp[:, k] ** 2).sum(), 1e-9))
    out = {"calls": len(rows), "slope_10m": round(slope, 3)}
    for a, name in zip(range(len(AHEAD)), AHEAD, strict=True):
        out[f"mae_{name}m"] = round(float(np.abs(pol[:, a] - exp[:, a]).mean()), 3)
    for lo, hi in zip(BINS[:-1], BINS[1:], strict=True):
        m = (off >= lo) & (off < hi)
        key = f"mae_10m_off_{lo:g}-{hi:g}"
        out[key] = round(float(np.abs(pol[m, k] - exp[m, k]).mean()), 3) if m.any() else None
        out[f"share_off_{lo:g}-{hi:g}"] = round(float(m.mean()), 3)
    pol_v, exp_v, ego_v = (np.array([r[i] for r in rows]) for i in (4, 5, 6))
    out["desired_speed_policy"] = round(float(pol_v.mean()), 2)
    out["desired_speed_expert"] = round(float(exp_v.mean()), 2)
    out["speed_ratio"] = round(float(pol_v.mean() / max(exp_v.mean(), 1e-6)), 3)
    out["ego_speed"] = round(float(ego_v.mean()), 2)
    out["hold_share"] = round(float(((pol_v < BRAKE_BELOW) & (exp_v > 1.0)).mean()), 3)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", help="saved policy directory")
    p.add_argument(
        "--expert-plan",
        action="store_true",
        help="calibration: drive the expert's own plan through the same path (slope 1, error 0)",
    )
    p.add_argument("--episodes", type=int, help="as given to bevad collect")
    p.add_argument("--seed", type=int, default=0, help="as given to bevad collect")
    p.add_argument("--scenario", action="append", default=None, help="as given to bevad collect")
    p.add_argument("--heldout", type=int, help="drive N held-out routes instead")
    p.add_argument("--suite", help="drive the first --routes routes of this worldbench suite")
    p.add_argument("--routes", type=int, default=16, help="routes of --suite")
    p.add_argument("--max-ticks", type=int, default=1200, help="20 Hz ticks per route at most")
    p.add_argument(
        "--dump", help="also write every call (route, policy/expert lateral, offset) here"
    )
    args = p.parse_args(argv)
    if sum(x is not None for x in (args.episodes, args.heldout, args.suite)) != 1:
        p.error("give one of --episodes (training routes), --heldout N or --suite NAME")
    criteria = CriteriaConfig()
    if args.suite:
        from bevad.suites.worldbench import worldbench_criteria, worldbench_routes

        routes, criteria = worldbench_routes(args.suite)[: args.routes], worldbench_criteria()
    elif args.heldout:
        routes = heldout_split(args.heldout, seed=0)
    else:
        scenarios = tuple(args.scenario) if args.scenario else None
        routes = [t.spec for t in WorldSource().plan(args.episodes, None, args.seed, scenarios)]
    torch.set_grad_enabled(False)
    if args.expert_plan:
        agent, size = expert_plan_agent(), {}
    elif args.policy:
        agent, size = load_policy_agent(args.policy)
    else:
        p.error("give --policy DIR or --expert-plan")
    recorder = Recorder(agent.planner)
    agent.planner = recorder
    criteria.max_ticks = args.max_ticks
    env = EnvConfig(criteria=criteria, expert_plan=True, **size)
    every, dump = [], []
    for i, route in enumerate(routes):  # one route at a time: the rows belong to it
        recorder.rows = []
        (rec,) = drive([route], agent, env, num_envs=1, progress=False, index_offset=i)
        every += recorder.rows
        dump += [[i, *map(float, r[1]), *map(float, r[2]), *r[3:]] for r in recorder.rows]
        line = {"route": i, "scenario": rec.scenario_name, "RC": round(rec.route_completion, 1)}
        print(json.dumps({**line, **summarize(recorder.rows)}), flush=True)
    recorder.rows = every
    if args.dump:
        np.savetxt(
            args.dump,
            np.array(dump),
            delimiter=",",
            fmt="%.4f",
            header="route,"
            + ",".join([f"policy_{a}m" for a in AHEAD] + [f"expert_{a}m" for a in AHEAD])
            + ",offset,policy_desired_speed,expert_desired_speed,ego_speed",
        )
    print(json.dumps({"route": "all", **summarize(recorder.rows)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
