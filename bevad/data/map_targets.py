"""``target.map``: the map's drivable area and lane centrelines in each sample's BEV frame.

:class:`MapTargets` is a transform on the sample path (after :class:`~bevad.data.augmentation.
BEVAugmentation`, which composes its virtual pose into ``obs.ego2world``), so the rasters are cut
at the pose of the (augmented) BEV frame and line up with the BEV the encoder builds. They are
not stored in the dataset: every episode names its map (``EpisodeRecord.map_id``) and the
world's maps are rebuilt from their id (:func:`bevad.world.maps.make_map`), then rasterised once
(:class:`bevad.world.bev_raster.MapRaster`); one affine warp a frame cuts the view.

Examples:
    >>> from tensordict import TensorDict
    >>> from bevad.modules.bev_encoder import BEVGrid
    >>> from bevad.world.bev_raster import pose_on_lane
    >>> from bevad.world.maps import make_map
    >>> lane = next(l for l in make_map("town01").lanes.values() if l.kind == "driving")
    >>> td = TensorDict({K.EPISODE: torch.zeros(1, 2, dtype=torch.long),
    ...                  K.OBS_EGO2WORLD: torch.tensor(pose_on_lane(lane, 0.5)).expand(1, 2, 4, 4)}, [1, 2])
    >>> grid = BEVGrid(32, 32, (-32.0, 32.0), (-32.0, 32.0))
    >>> target = MapTargets({0: "town01"}, grid, scale=2)(td)[K.TARGET_MAP]
    >>> target.shape, bool(target[0, 0, :, 31:33, 31:33].all())  # road and lane under the ego
    (torch.Size([1, 2, 2, 64, 64]), True)
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from bevad.data.dataset import DatasetError
from tensordict_specs import keys as K
from tensordict_specs.validate import require_keys

__all__ = ["MapTargets"]


class MapTargets(Transform):
    """Adds ``target.map`` bool ``[..., 2, H*scale, W*scale]`` to a sampled batch.

    Args:
        episodes: the dataset's episode records (``dataset.episodes``), or a mapping from the
            ``episode`` column's value to a map id.
        grid: the BEV grid the map head predicts over (:class:`bevad.modules.bev_encoder.BEVGrid`).
        scale: target pixels per BEV cell side.

    Raises:
        DatasetError: (on a batch) for an episode the dataset does not list, or a map id that is
            not a built-in map (the message names both).
        ContractError: for a batch without ``episode`` or ``obs.ego2world``.
    """

    def __init__(self, episodes, grid, scale: int = 2):
        super().__init__(in_keys=[K.EPISODE, K.OBS_EGO2WORLD], out_keys=[K.TARGET_MAP])
        if isinstance(episodes, dict):
            self.map_ids = {int(e): str(m) for e, m in episodes.items()}
        else:
            self.map_ids = {int(r.episode): str(r.map_id) for r in episodes}
        if int(scale) != scale or scale < 1:
            raise ValueError(f"scale must be an int >= 1, got {scale!r}")
        self.grid, self.scale = grid, int(scale)
        self._rasters: dict = {}

    def _raster(self, episode: int):
        from bevad.world.bev_raster import MapRaster
        from bevad.world.lane_graph import MapError
        from bevad.world.maps import make_map

        if episode not in self.map_ids:
            raise DatasetError(
                f"episode {episode} is not in the dataset the map targets were made for"
            )
        map_id = self.map_ids[episode]
        if map_id not in self._rasters:
            try:
                self._rasters[map_id] = MapRaster(make_map(map_id))
            except MapError as err:
                raise DatasetError(
                    f"episode {episode}: no map targets for map {map_id!r} ({err}); the map head "
                    "needs episodes of the built-in world (set policy.map.enabled=false)"
                ) from err
        return self._rasters[map_id]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        require_keys(td, self.in_keys, "MapTargets")
        episodes = td.get(K.EPISODE).reshape(-1).tolist()
        poses = td.get(K.OBS_EGO2WORLD).reshape(-1, 4, 4).double().cpu().numpy()
        h, w = self.grid.height * self.scale, self.grid.width * self.scale
        out = np.empty((len(episodes), 2, h, w), bool)
        for i, (ep, pose) in enumerate(zip(episodes, poses, strict=True)):
            out[i] = self._raster(int(ep)).view(pose, self.grid, self.scale)
        td.set(K.TARGET_MAP, torch.from_numpy(out).reshape(*td.batch_size, 2, h, w))
        return td

    _call = forward

    def __repr__(self) -> str:
        g = self.grid
        return f"{type(self).__name__}(grid={g.height}x{g.width}, scale={self.scale})"
