"""Open-loop replay: a checkpoint's lateral plan on logged frames, through the closed-loop call path.

Each episode of a dataset is fed to the policy frame by frame in order (``--stride 2``: every
other frame, the memory step of 5 Hz closed-loop planning; ``--stride 1``: the 10 Hz step of
training), with ``is_init`` on its first frame, exactly as the closed-loop driver calls it. At
every frame whose target path reaches 10 m it compares the planned lateral offset at 10 m with
the logged one. On the training episodes this says whether the policy fits steering on states
it has seen; ``benchmarks/plan_vs_expert.py`` says what it does on the states it drives into::

    python benchmarks/replay_lateral.py --policy CKPT --dataset runs/of/data --stride 2

Prints JSON: frames, least-squares slope of planned on logged lateral, correlation, mean absolute
error and the mean absolute logged lateral (metres); the mean planned and logged speed 1 s ahead
and their mean absolute difference (m/s).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from bevad.data.dataset import BevADDataset
from bevad.policy import BevADPolicy
from tensordict_specs import keys as K

AT = 9  # path point 10 m ahead (points 1 m apart)
AT_T = 4  # trajectory step 1.0 s ahead (steps 0.2 s apart)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, help="saved policy directory")
    p.add_argument("--dataset", required=True, help="converted dataset (e.g. the training data)")
    p.add_argument("--stride", type=int, default=2, help="frames between planning calls")
    p.add_argument("--episodes", type=int, default=None, help="at most this many episodes")
    p.add_argument("--every", type=int, default=1, help="every k-th episode of the dataset")
    args = p.parse_args(argv)
    torch.set_grad_enabled(False)
    policy = BevADPolicy.from_pretrained(args.policy).eval()
    ds = BevADDataset(args.dataset)
    planned, logged, v_plan, v_log = [], [], [], []
    for e in list(range(0, len(ds.episodes), args.every))[: args.episodes]:
        ep = ds.episode(e)
        for i in range(0, ep.shape[0], args.stride):
            td = ep[i : i + 1].clone()
            td.set(K.IS_INIT, torch.tensor([[i == 0]]))
            out = policy(td)
            if bool(ep[i].get(K.TARGET_PATH_VALID)[AT]):
                planned.append(float(out.get(K.PLAN_PATH)[0, AT, 1]))
                logged.append(float(ep[i].get(K.TARGET_PATH)[AT, 1]))
            if bool(ep[i].get(K.TARGET_TRAJECTORY_VALID)[AT_T]):
                v_plan.append(float(out.get(K.PLAN_SPEED)[0, AT_T]))
                v_log.append(float(ep[i].get(K.TARGET_SPEED)[AT_T]))
    pl, lg, vp, vl = map(np.array, (planned, logged, v_plan, v_log))
    print(
        json.dumps(
            {
                "frames": len(pl),
                "slope": round(float((pl * lg).sum() / max((lg * lg).sum(), 1e-9)), 3),
                "corr": round(float(np.corrcoef(pl, lg)[0, 1]), 3),
                "mae_10m": round(float(np.abs(pl - lg).mean()), 3),
                "mean_abs_logged_10m": round(float(np.abs(lg).mean()), 3),
                "speed_1s_planned": round(float(vp.mean()), 3),
                "speed_1s_logged": round(float(vl.mean()), 3),
                "speed_1s_mae": round(float(np.abs(vp - vl).mean()), 3),
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
