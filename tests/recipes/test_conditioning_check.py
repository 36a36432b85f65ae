"""The synthetic conditioning check's targets, by hand."""

import math

import torch

from recipes.conditioning_check import CURVATURE, synthetic_batch
from tensordict_specs import keys as K


def test_targets_are_the_known_function_of_speed_and_command():
    td = synthetic_batch(64, torch.Generator().manual_seed(0))
    v = td[K.OBS_EGO_SPEED][:, 0]
    t = torch.arange(1, 16) * 0.2
    assert torch.allclose(td[K.TARGET_DISTANCE], v[:, None] * t[None])
    cmd = td[K.OBS_COMMAND].float().argmax(-1)
    path = td[K.TARGET_PATH]
    for i in range(64):
        k = CURVATURE[int(cmd[i])]
        # points 1 m apart along the arc: the chord of the first metre is 2 sin(k / 2) / k
        chord = path[i, 0].norm().item()
        expected = 1.0 if k == 0 else 2 * math.sin(abs(k) / 2) / abs(k)
        assert abs(chord - expected) < 1e-5
        # the path bends to the side of the command's curvature (left is +y)
        if k == 0:
            assert torch.equal(path[i, :, 1], torch.zeros(30))
        else:
            assert math.copysign(1.0, path[i, -1, 1].item()) == math.copysign(1.0, k)
