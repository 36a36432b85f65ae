"""Scalars through TorchRL's loggers (CSV by default), namespaced ``train/``, ``eval/``, ``time/``."""

from __future__ import annotations

import logging
from collections import defaultdict
from pathlib import Path

from torchrl.record.loggers import get_logger

log = logging.getLogger(__name__)

__all__ = ["MetricLogger"]


class MetricLogger:
    """Average scalars over a logging window and write them through a TorchRL logger.

    Args:
        log_dir: directory for the logger's files.
        backend: ``"csv"`` (default, always available), ``"tensorboard"``, ``"wandb"``,
            ``"mlflow"`` or ``"none"``.
        experiment: experiment name (the CSV logger writes under ``log_dir/experiment``).
        enabled: False on non-zero distributed ranks, so only rank 0 writes.
    """

    def __init__(
        self,
        log_dir: str | Path,
        backend: str = "csv",
        experiment: str = "run",
        enabled: bool = True,
    ):
        self.enabled = enabled and backend != "none"
        self._sums: dict[str, float] = defaultdict(float)
        self._counts: dict[str, int] = defaultdict(int)
        self.history: list[dict[str, float]] = []
        self._logger = None
        if self.enabled:
            try:
                self._logger = get_logger(
                    backend, logger_name=str(log_dir), experiment_name=experiment
                )
            except ImportError as err:
                raise ValueError(
                    f"logger backend '{backend}' needs a package that is not installed ({err}); "
                    "use logger=csv or install it"
                ) from err

    def update(self, **values: float) -> None:
        """Accumulate scalars for the current window."""
        for k, v in values.items():
            self._sums[k] += float(v)
            self._counts[k] += 1

    def flush(self, step: int) -> dict[str, float]:
        """Write the window's means at ``step`` and start a new window; returns the means."""
        means = {k: self._sums[k] / self._counts[k] for k in self._sums}
        self._sums.clear()
        self._counts.clear()
        if means:
            self.history.append({"step": step, **means})
            if self._logger is not None:
                self._logger.log_metrics(means, step=step)
        return means

    def window_state(self) -> dict[str, dict[str, float]]:
        """The scalars accumulated since the last flush (saved with a checkpoint)."""
        return {"sums": dict(self._sums), "counts": dict(self._counts)}

    def load_window_state(self, state: dict | None) -> None:
        """Continue a window saved by :meth:`window_state` (None: start an empty one)."""
        self._sums.clear()
        self._counts.clear()
        if state:
            self._sums.update(state["sums"])
            self._counts.update(state["counts"])

    def log_hparams(self, config: dict) -> None:
        if self._logger is not None:
            self._logger.log_hparams(config)
