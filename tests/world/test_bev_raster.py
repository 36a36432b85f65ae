"""bevad/world/bev_raster.py: a map's road and centrelines cut out in a BEV frame's grid."""

import numpy as np
import pytest
import torch

from bevad.data.augmentation import bev_from_ego
from bevad.modules.bev_encoder import BEVGrid
from bevad.world.bev_raster import MapRaster, pose_on_lane
from bevad.world.maps import make_map

GRID = BEVGrid(32, 32, (-32.0, 32.0), (-32.0, 32.0))  # 2 m cells; scale 4 -> 0.5 m pixels


@pytest.fixture(scope="module")
def town():
    road = make_map("town01")

    # a long straight driving lane: the centreline ahead of a pose at its start is known
    def straightness(lane):
        d = lane.centerline[-1] - lane.centerline[0]
        return np.linalg.norm(d) / lane.s[-1]

    lanes = [x for x in road.lanes.values() if x.kind == "driving" and not x.is_connector]
    lane = max((x for x in lanes if x.s[-1] > 40.0), key=straightness)
    assert straightness(lane) > 0.999
    return road, MapRaster(road), lane


def _column(y: float, scale: int = 4) -> float:
    """Pixel column (fractional) of ego y at the grid's resolution times ``scale``."""
    return (GRID.y_range[1] - y) / (GRID.cell_size[1] / scale) - 0.5


def test_the_ego_on_a_lane_stands_on_road_and_centreline_and_the_lane_runs_ahead(town):
    _, raster, lane = town
    pose = pose_on_lane(lane, 0.1)
    view = raster.view(pose, GRID, scale=4)
    assert view.shape == (2, 128, 128) and view.dtype == bool
    centre = round(_column(0.0))  # 63 or 64: the ego's column
    rows_ahead = range(64 - 2 * 20, 64)  # 0-20 m ahead, 0.5 m rows, front first
    cols = [np.flatnonzero(view[1, r, centre - 4 : centre + 5]) for r in rows_ahead]
    assert all(len(c) for c in cols)  # the centreline band stays within 2 m of the ego's line
    assert view[0, 60:68, 60:68].all()  # road under the ego


def test_a_laterally_shifted_bev_frame_moves_the_lane_by_the_shift(town):
    _, raster, lane = town
    ego2world = pose_on_lane(lane, 0.1)
    # an augmented BEV frame 2 m to the ego's left (apply_bev_transform: frame2world = e2w @ T^-1)
    t = bev_from_ego(torch.tensor(0.0, dtype=torch.float64), torch.tensor(2.0, dtype=torch.float64))
    frame2world = ego2world @ np.linalg.inv(t.numpy())
    plain = raster.view(ego2world, GRID, scale=4)[1, 44]  # the row 10 m ahead
    shifted = raster.view(frame2world, GRID, scale=4)[1, 44]

    def bands(row):  # centre column of each centreline band crossing the row
        edges = np.flatnonzero(np.diff(np.r_[0, row.astype(int), 0]))
        return (edges[0::2] + edges[1::2] - 1) / 2

    # seen from 2 m further left, every lane lies 2 m further right (y - 2): 4 columns
    moved = bands(shifted)
    for c in bands(plain):
        if 8 <= c <= 119:  # bands that stay in view
            assert np.abs(moved - (c + 4.0)).min() <= 1.0
    assert np.abs(bands(plain) - _column(0.0)).min() <= 1.0  # the ego's own lane at its column


@pytest.mark.parametrize(
    "pose, scale, message",
    [
        (np.eye(3), 1, r"finite \[4, 4\] pose, got shape \(3, 3\)"),
        (np.full((4, 4), np.nan), 1, "finite"),
        (np.eye(4), 0, "scale must be an int >= 1"),
        (np.eye(4), 1.5, "scale must be an int >= 1"),
    ],
)
def test_bad_views_are_refused(town, pose, scale, message):
    with pytest.raises(ValueError, match=message):
        town[1].view(pose, GRID, scale=scale)
