"""Shared fixtures for planner tests: contract tensordicts with random scene tokens."""

import torch

from bevad.modules.configuration_bevad import PolicyConfig
from tensordict_specs import ContractConfig, merge, observation_spec, random_tensordict, target_spec
from tensordict_specs import keys as K


def planner_batch(cfg: PolicyConfig, batch_size=(2,), num_tokens=12, seed=0):
    """Observation + targets from the contract fixtures, plus scene tokens / mask / BEV."""
    contract = ContractConfig(
        num_cameras=1, image_height=8, image_width=8, max_boxes=6,
        bev_channels=cfg.scene.bev_channels, bev_height=cfg.scene.bev_height,
        bev_width=cfg.scene.bev_width, token_dim=cfg.scene.token_dim,
    )  # fmt: skip
    td = random_tensordict(
        merge(observation_spec(contract), target_spec(contract)), batch_size, seed=seed
    )
    g = torch.Generator().manual_seed(seed + 1)
    b = tuple(batch_size)
    d = cfg.scene.token_dim
    td[K.SCENE_TOKENS] = torch.randn(*b, num_tokens, d, generator=g)
    mask = torch.zeros(*b, num_tokens, dtype=torch.bool)
    mask[..., num_tokens // 2 :] = torch.rand(*b, num_tokens - num_tokens // 2, generator=g) < 0.5
    td[K.SCENE_MASK] = mask
    td[K.SCENE_POSITIONS] = torch.randn(*b, num_tokens, d, generator=g) * 0.1
    td[K.BEV_FEATURES] = torch.randn(
        *b, cfg.scene.bev_channels, cfg.scene.bev_height, cfg.scene.bev_width, generator=g
    )
    td[K.OBS_EGO_SPEED] = td[K.OBS_EGO_SPEED].abs() * 3
    # plausible metric targets: a gentle curve driven at a few m/s
    s = torch.arange(1, 31).float()
    curv = (torch.rand(*b, 1, generator=g) - 0.5) * 0.04
    td[K.TARGET_PATH] = torch.stack([s.expand(*b, 30), (curv * s**2).expand(*b, 30)], -1)
    v = 2 + 6 * torch.rand(*b, 1, generator=g)
    dist = v * torch.arange(1, 16).float() * 0.2
    td[K.TARGET_DISTANCE] = dist
    td[K.TARGET_TRAJECTORY] = torch.stack([dist, curv * dist**2, 2 * curv * dist], -1)
    td[K.TARGET_NAVSIM_TRAJECTORY] = torch.stack(
        [v * torch.arange(1, 9) * 0.5, torch.zeros(*b, 8), torch.zeros(*b, 8)], -1
    )
    td[K.TARGET_PATH_VALID] = torch.ones(*b, 30, dtype=torch.bool)
    td[K.TARGET_TRAJECTORY_VALID] = torch.ones(*b, 15, dtype=torch.bool)
    td[K.TARGET_BOXES][..., 3:6] = td[K.TARGET_BOXES][..., 3:6].abs() + 0.5
    return td
