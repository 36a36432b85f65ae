from pathlib import Path

import pytest

from bevad.train.metrics import MetricLogger


def test_window_means_and_csv(tmp_path):
    logger = MetricLogger(tmp_path, backend="csv", experiment="exp")
    logger.update(**{"train/loss": 2.0})
    logger.update(**{"train/loss": 4.0, "time/data_s": 0.5})
    assert logger.flush(10) == {"train/loss": 3.0, "time/data_s": 0.5}
    assert logger.flush(11) == {}
    files = sorted(str(p.relative_to(tmp_path)) for p in Path(tmp_path).rglob("*.csv"))
    assert any(f.endswith("train/loss.csv") for f in files)
    assert logger.history == [{"step": 10, "train/loss": 3.0, "time/data_s": 0.5}]


def test_disabled_writes_nothing(tmp_path):
    logger = MetricLogger(tmp_path / "x", enabled=False)
    logger.update(a=1.0)
    assert logger.flush(1) == {"a": 1.0}
    assert not (tmp_path / "x").exists()


def test_unknown_backend():
    with pytest.raises((ValueError, NotImplementedError)):
        MetricLogger("/tmp/unused", backend="carrier-pigeon")
