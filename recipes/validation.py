"""Open-loop validation metrics of the reference: L2 of the path at 10 m / 20 m and of the
trajectory at 1 s / 2 s, over valid target points only.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict_specs import keys as K
    >>> path = torch.zeros(1, 30, 2)
    >>> td = TensorDict({K.PLAN_PATH: path + torch.tensor([3.0, 4.0]), K.TARGET_PATH: path,
    ...                  K.TARGET_PATH_VALID: torch.ones(1, 30, dtype=torch.bool)}, [1])
    >>> open_loop_metrics(td)["l2_path_10m"]
    5.0
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from tensordict_specs import keys as K

__all__ = ["L2_METRICS", "open_loop_metrics"]

#: every metric :func:`open_loop_metrics` can return, in a fixed order.
L2_METRICS = ("l2_path_10m", "l2_path_20m", "l2_traj_1s", "l2_traj_2s")


def _l2_at(td: TensorDictBase, plan_key, target_key, valid_key, index: int) -> float | None:
    if plan_key not in td.keys(True) or target_key not in td.keys(True):
        return None
    plan, target = td[plan_key][..., :2].float(), td[target_key][..., :2].float()
    if plan.shape[-2] <= index:
        return None
    err = (plan[..., index, :] - target[..., index, :]).norm(dim=-1)
    valid = (
        td[valid_key][..., index]
        if valid_key in td.keys(True)
        else torch.ones_like(err, dtype=torch.bool)
    )
    if not valid.any():
        return None
    return float(err[valid].mean())


def open_loop_metrics(
    td: TensorDictBase, path_spacing: float = 1.0, trajectory_dt: float = 0.2
) -> dict[str, float]:
    """``l2_path_10m``, ``l2_path_20m``, ``l2_traj_1s``, ``l2_traj_2s`` (metres) where defined.

    Args:
        td: model output with plan keys next to the target keys, any batch shape.
        path_spacing: metres between path points (point i lies at (i + 1) * spacing).
        trajectory_dt: seconds between trajectory poses (pose i at (i + 1) * dt).
    """
    out = {}
    for name, metres in (("l2_path_10m", 10.0), ("l2_path_20m", 20.0)):
        v = _l2_at(
            td, K.PLAN_PATH, K.TARGET_PATH, K.TARGET_PATH_VALID, round(metres / path_spacing) - 1
        )
        if v is not None:
            out[name] = v
    for name, secs in (("l2_traj_1s", 1.0), ("l2_traj_2s", 2.0)):
        v = _l2_at(
            td,
            K.PLAN_TRAJECTORY,
            K.TARGET_TRAJECTORY,
            K.TARGET_TRAJECTORY_VALID,
            round(secs / trajectory_dt) - 1,
        )
        if v is not None:
            out[name] = v
    return out
