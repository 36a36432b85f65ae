"""EP normalisation, v1.1 and v2 (``pdms.md`` 1.7, 2.2)."""

import numpy as np
from shapely.geometry import LineString

from navsim_adapter.metrics.boxes import ego_corners
from navsim_adapter.metrics.progress import (
    normalize_progress_v1,
    normalize_progress_v2,
    raw_progress,
)
from navsim_adapter.testing import kinematic_states


def test_raw_progress_is_centre_arc_length_clipped_at_zero():
    line = LineString([(-50, 0), (200, 0)])
    fwd = ego_corners(kinematic_states(10.0)[..., :3])
    back = ego_corners(kinematic_states(5.0, heading=np.pi)[..., :3])
    np.testing.assert_allclose(raw_progress(fwd, line), [40.0])
    np.testing.assert_allclose(raw_progress(back, line), [0.0])


def test_v1_above_threshold_divides_by_best_masked():
    # reference 20 m, agent 10 m: max 20 > 5 -> agent EP 0.5
    np.testing.assert_allclose(
        normalize_progress_v1(np.array([20.0, 10.0]), np.ones(2)), [1.0, 0.5]
    )


def test_v1_reference_with_a_collision_does_not_count():
    # reference masked to 0 -> the agent normalises by itself
    np.testing.assert_allclose(
        normalize_progress_v1(np.array([20.0, 10.0]), np.array([0.0, 1.0])), [0.0, 1.0]
    )
    # NC 0.5 halves the masked progress
    np.testing.assert_allclose(
        normalize_progress_v1(np.array([20.0, 10.0]), np.array([0.5, 1.0])), [1.0, 1.0]
    )


def test_v1_below_threshold_gives_one_except_masked_out():
    # max(4, 3) = 4 <= 5: everybody 1, the agent with NC*DAC = 0 gets 0
    np.testing.assert_allclose(normalize_progress_v1(np.array([4.0, 3.0]), np.ones(2)), [1.0, 1.0])
    np.testing.assert_allclose(
        normalize_progress_v1(np.array([4.0, 3.0]), np.array([1.0, 0.0])), [1.0, 0.0]
    )
    # exactly 5.0 is not above the threshold
    np.testing.assert_allclose(normalize_progress_v1(np.array([5.0, 2.0]), np.ones(2)), [1.0, 1.0])


def test_v2_does_not_mask_the_agent_itself():
    raw = np.array([20.0, 10.0])
    np.testing.assert_allclose(normalize_progress_v2(raw, np.array([1.0, 0.0])), [1.0, 0.5])
    np.testing.assert_allclose(
        normalize_progress_v2(np.array([20.0, 30.0]), np.array([1.0, 0.0])), [1.0, 1.0]
    )
    np.testing.assert_allclose(
        normalize_progress_v2(np.array([4.0, 3.0]), np.array([1.0, 0.0])), [1.0, 1.0]
    )
