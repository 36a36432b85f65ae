"""The ego-status MLP (NAVSIM's ``EgoStatusMLPAgent`` network), apart from
:mod:`navsim_adapter.baselines` because defining it needs torch: ``bevad score --planner
ego_mlp:W`` imports it, the other planners never do (``navsim_adapter.baselines.EgoStatusMLP``
still resolves here; its planner is ``baselines.EgoStatusMLPPlanner``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

__all__ = ["EgoStatusMLP"]


class EgoStatusMLP(nn.Module):
    """NAVSIM ``EgoStatusMLPAgent``: 8 inputs -> 3 hidden layers of 512 -> 8 x 3 poses.

    Examples:
        >>> model = EgoStatusMLP()
        >>> tuple(model(torch.zeros(2, 8)).shape)
        (2, 8, 3)
    """

    def __init__(self, hidden: int = 512, num_poses: int = 8, *, seed: int | None = None) -> None:
        super().__init__()
        self.num_poses = num_poses
        # A seed draws the initial weights from their own RNG, so a reference fit is the same on
        # every run (its PDMS moves by ~0.02 with the draw) and the caller's RNG is left alone.
        if seed is None:
            self.net = self._layers(hidden, num_poses)
        else:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                self.net = self._layers(hidden, num_poses)

    @staticmethod
    def _layers(hidden: int, num_poses: int) -> nn.Sequential:
        return nn.Sequential(
            nn.Linear(8, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, num_poses * 3),
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``[B, 8]`` -> ``[B, num_poses, 3]``."""
        return self.net(features).view(-1, self.num_poses, 3)

    def fit(
        self,
        features: np.ndarray,
        targets: np.ndarray,
        *,
        epochs: int = 10,
        batch_size: int = 64,
        lr: float = 1e-4,
        seed: int = 0,
    ) -> list[float]:
        """Train with L1 loss and Adam (NAVSIM's recipe) on arrays.

        Args:
            features: ``[N, 8]`` from :func:`ego_status_features`.
            targets: ``[N, 8, 3]`` logged future poses.
            epochs: passes over the data.
            batch_size: minibatch size.
            lr: Adam learning rate (NAVSIM: 1e-4).
            seed: shuffling seed.

        Returns:
            Mean loss per epoch.
        """
        x = torch.as_tensor(np.asarray(features), dtype=torch.float32)
        y = torch.as_tensor(np.asarray(targets), dtype=torch.float32)
        if x.ndim != 2 or x.shape[1] != 8 or y.shape[1:] != (self.num_poses, 3) or len(x) != len(y):
            raise ValueError(
                f"EgoStatusMLP.fit: features {tuple(x.shape)} / targets {tuple(y.shape)}; expected "
                f"[N, 8] and [N, {self.num_poses}, 3]"
            )
        opt = torch.optim.Adam(self.parameters(), lr=lr)
        gen = torch.Generator().manual_seed(seed)
        losses = []
        self.train()
        for _ in range(epochs):
            perm = torch.randperm(len(x), generator=gen)
            total = 0.0
            for i in range(0, len(x), batch_size):
                idx = perm[i : i + batch_size]
                loss = torch.nn.functional.l1_loss(self(x[idx]), y[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(idx)
            losses.append(total / len(x))
        self.eval()
        return losses

    def save(self, path: str | Path) -> Path:
        from safetensors.torch import save_file

        path = Path(path)
        save_file(self.state_dict(), str(path))
        return path

    @classmethod
    def load(cls, path: str | Path) -> EgoStatusMLP:
        from safetensors.torch import load_file

        model = cls()
        model.load_state_dict(load_file(str(path)))
        return model.eval()
