"""``obs.route``: the route ahead of each sample, as the closed-loop env gives it to a policy.

The closed-loop env hands every policy the route ahead (``obs.route``: points 2 m apart along
the route, from 2 m beyond the ego's projection on it, in the ego frame). A planner conditioned
on it (``PlannerConfig.target_point``) needs the same input in training. :class:`RouteAhead` is a
transform on the sample path (after :class:`~bevad.data.augmentation.BEVAugmentation`, which
composes its virtual pose into ``obs.ego2world``), so the route is cut in the augmented BEV frame,
like every other input and target. It is not stored in the dataset: every episode's log carries
its route polyline once (``EpisodeInfo.route``), read when the transform is built.

Examples:
    >>> from tensordict import TensorDict
    >>> from bevad.geometry import se2_to_se3
    >>> route = np.array([[0.0, 0.0], [100.0, 0.0]])
    >>> td = TensorDict({K.EPISODE: torch.zeros(1, dtype=torch.long),
    ...                  K.OBS_EGO2WORLD: torch.tensor(se2_to_se3(np.array([5.0, 1.0, 0.0])),
    ...                                                dtype=torch.float32)[None]}, [1])
    >>> RouteAhead({0: route}, num_points=3)(td)[K.OBS_ROUTE][0].tolist()
    [[2.0, -1.0], [4.0, -1.0], [6.0, -1.0]]
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from bevad.data.dataset import DatasetError
from bevad.geometry import route_ahead
from tensordict_specs import keys as K
from tensordict_specs.validate import require_keys

__all__ = ["RouteAhead", "episode_routes"]


def episode_routes(episodes) -> dict[int, np.ndarray]:
    """``{episode: route polyline [R, 2]}`` read from each episode's source log.

    Raises:
        DatasetError: a source log that is gone or unreadable, or a route shorter than 2 points
            (names the episode and the log).
    """
    from bevad.logs.reader import LogError, LogReader

    out = {}
    for record in episodes:
        try:
            info = LogReader(record.source, recover=True, decode_images=False).info
        except LogError as err:
            raise DatasetError(
                f"episode {record.episode}: cannot read its route from the source log "
                f"{record.source} ({err}); obs.route needs the logs the dataset was converted from"
            ) from err
        route = np.asarray(info.route, dtype=np.float64).reshape(-1, 2)
        if len(route) < 2:
            raise DatasetError(
                f"episode {record.episode}: the log {record.source} has a route of {len(route)} "
                "point(s); obs.route needs at least 2"
            )
        out[int(record.episode)] = route
    return out


class RouteAhead(Transform):
    """Adds ``obs.route`` float32 ``[..., N_r, 2]`` (the route ahead, ego frame) to a batch.

    Args:
        episodes: the dataset's episode records (``dataset.episodes``; routes are read from their
            source logs), or a mapping from the ``episode`` column's value to a world polyline.
        num_points: N_r (the env's ``EnvConfig.route_points``).
        spacing: metres between points (the env's ``EnvConfig.route_spacing``).

    Raises:
        DatasetError: (on a batch) for an episode without a route.
        ContractError: for a batch without ``episode`` or ``obs.ego2world``.
    """

    def __init__(
        self, episodes, num_points: int = K.ROUTE_POINTS, spacing: float = K.ROUTE_SPACING
    ):
        super().__init__(in_keys=[K.EPISODE, K.OBS_EGO2WORLD], out_keys=[K.OBS_ROUTE])
        if int(num_points) != num_points or num_points < 1:
            raise ValueError(f"num_points must be an int >= 1, got {num_points!r}")
        if not spacing > 0:
            raise ValueError(f"spacing must be > 0, got {spacing!r}")
        if isinstance(episodes, dict):
            self.routes = {
                int(e): np.asarray(r, np.float64).reshape(-1, 2) for e, r in episodes.items()
            }
        else:
            self.routes = episode_routes(episodes)
        self.num_points, self.spacing = int(num_points), float(spacing)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        require_keys(tensordict, self.in_keys, "RouteAhead")
        episodes = tensordict.get(K.EPISODE).reshape(-1).tolist()
        e2w = tensordict.get(K.OBS_EGO2WORLD).reshape(-1, 4, 4).double().cpu().numpy()
        out = np.empty((len(episodes), self.num_points, 2), np.float32)
        for i, episode in enumerate(episodes):
            route = self.routes.get(int(episode))
            if route is None:
                raise DatasetError(
                    f"episode {episode} is not in the dataset the route inputs were made for"
                )
            pose = np.array([e2w[i, 0, 3], e2w[i, 1, 3], np.arctan2(e2w[i, 1, 0], e2w[i, 0, 0])])
            out[i] = route_ahead(route, pose, self.num_points, self.spacing)
        shape = (*tensordict.batch_size, self.num_points, 2)
        tensordict.set(K.OBS_ROUTE, torch.from_numpy(out).reshape(shape))
        return tensordict

    _call = forward

    def __repr__(self) -> str:
        return f"{type(self).__name__}(num_points={self.num_points}, spacing={self.spacing})"
