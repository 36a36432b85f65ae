"""bevad/data/map_targets.py: map rasters at each sample's (augmented) BEV frame pose."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from bevad.data.augmentation import AugmentationConfig, BEVAugmentation
from bevad.data.dataset import DatasetError
from bevad.data.map_targets import MapTargets
from bevad.modules.bev_encoder import BEVGrid
from bevad.world.bev_raster import MapRaster, pose_on_lane
from bevad.world.maps import make_map
from tensordict_specs import keys as K
from tensordict_specs.validate import ContractError

GRID = BEVGrid(16, 16, (-16.0, 16.0), (-16.0, 16.0))


@pytest.fixture(scope="module")
def town():
    road = make_map("town01")
    lanes = [x for x in road.lanes.values() if x.kind == "driving" and not x.is_connector]
    poses = np.stack([pose_on_lane(lane, f) for lane in lanes[:3] for f in (0.2, 0.5)])
    return MapRaster(road), torch.from_numpy(poses).float().reshape(2, 3, 4, 4)


def _batch(poses, episodes):
    return TensorDict(
        {K.OBS_EGO2WORLD: poses.clone(), K.EPISODE: torch.as_tensor(episodes)}, poses.shape[:2]
    )


def test_targets_are_the_raster_view_at_each_frame_pose(town):
    raster, poses = town
    td = MapTargets({0: "town01", 1: "town01"}, GRID, scale=2)(_batch(poses, [[0] * 3, [1] * 3]))
    target = td[K.TARGET_MAP]
    assert target.shape == (2, 3, 2, 32, 32) and target.dtype == torch.bool
    for b in range(2):
        for t in range(3):
            expected = raster.view(poses[b, t].double().numpy(), GRID, 2)
            assert np.array_equal(target[b, t].numpy(), expected)
    # every pose stands on a lane: road and centreline under the ego's cells
    assert target[:, :, :, 15:17, 15:17].all()


def test_targets_follow_the_augmented_frame(town):
    """After BEVAugmentation the rasters are cut at ego2world @ T_ego<-bev, so a yawed and
    shifted BEV frame sees the lane turned and shifted the other way."""
    raster, poses = town
    aug = BEVAugmentation(AugmentationConfig(speed_noise=0.0), seed=3)
    td = aug(_batch(poses, [[0] * 3, [0] * 3]))
    bev_from_ego = td[K.AUG_BEV_FROM_EGO].double()
    td = MapTargets({0: "town01"}, GRID, scale=2)(td)
    plain = MapTargets({0: "town01"}, GRID, scale=2)(_batch(poses, [[0] * 3, [0] * 3]))
    for b in range(2):
        pose = poses[b, 0].double() @ torch.linalg.inv(bev_from_ego[b, 0])
        expected = raster.view(pose.numpy(), GRID, 2)
        assert np.array_equal(td[K.TARGET_MAP][b, 0].numpy(), expected)
        assert not torch.equal(td[K.TARGET_MAP][b, 0], plain[K.TARGET_MAP][b, 0])


def test_bad_inputs_name_what_is_wrong(town):
    _, poses = town
    targets = MapTargets({0: "town01", 1: "synthetic-0"}, GRID)
    with pytest.raises(DatasetError, match=r"episode 7 is not in the dataset"):
        targets(_batch(poses, [[7] * 3, [0] * 3]))
    with pytest.raises(DatasetError, match=r"episode 1: no map targets for map 'synthetic-0'"):
        targets(_batch(poses, [[1] * 3, [0] * 3]))
    with pytest.raises(ContractError, match=r"episode: missing"):
        targets(TensorDict({K.OBS_EGO2WORLD: poses}, [2, 3]))
    with pytest.raises(ValueError, match=r"scale must be an int >= 1"):
        MapTargets({0: "town01"}, GRID, scale=0)
