"""``bevad train`` / ``bevad validate`` through the real CLI (``bevad.cli.main``, in-process).

The stored loss curve ``tests/artifacts/train_il_losses.json`` pins what ``bevad train bevad_m``
(MICRO sizes, the ``tiny_dataset`` fixture, seed 0) logs for 2 steps and then 2 more after
``--resume``. It changes whenever the model, the loss, the optimizer, the sampler, the
augmentation or the synthetic data change on purpose; then regenerate it with::

    BEVAD_REGENERATE=1 .venv/bin/pytest tests/recipes/test_cli.py -k stored_losses

and commit the new file with the change that caused it (say why in the message). An unexpected
difference is a regression: something changed the numbers that should not have.
"""

import csv
import json
import os
import sys
from pathlib import Path

import pytest

from bevad.cli import main
from recipes.config import list_configs

sys.path.insert(0, str(Path(__file__).parent))
from conftest import MICRO

ARTIFACT = Path(__file__).resolve().parents[1] / "artifacts" / "train_il_losses.json"
#: The scalars compared against the stored curve.
TERMS = ("loss", "loss_path", "loss_speed", "loss_det_cls", "loss_det_box")


def _read_csv_losses(run_dir: Path) -> tuple[list[int], dict[str, list[float]]]:
    """``(steps, {term: values})`` from torchrl's CSVLogger files under ``<run>/logs``."""
    steps, out = None, {}
    for term in TERMS:
        path = run_dir / "logs" / "metrics" / "scalars" / "train" / f"{term}.csv"
        with path.open() as f:
            rows = [(int(step), float(value)) for step, value in csv.reader(f)]
        out[term] = [value for _, value in rows]
        assert steps is None or steps == [step for step, _ in rows], term
        steps = [step for step, _ in rows]
    return steps, out


def test_train_list_shows_every_config_with_its_description(capsys):
    assert main(["train", "--list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    configs = list_configs()
    assert len(lines) == len(configs) >= 25
    for line, (name, description) in zip(lines, configs, strict=True):
        assert line.split()[0] == name
        assert line.endswith(description) and description
    assert any(line.startswith("bevad_m ") for line in lines)
    assert any(line.startswith("perception_pretrain ") for line in lines)


def test_train_bad_override_is_a_clear_cli_error(capsys):
    assert main(["train", "bevad_m", "stepz=3"]) == 2
    err = capsys.readouterr().err
    assert "bevad train: error: unknown config key 'stepz'" in err
    assert main(["train", "no_such_config"]) == 2
    assert "config not found: no_such_config" in capsys.readouterr().err


def test_train_dry_run_builds_the_policy(capsys):
    assert main(["train", "bevad_m", "tiny=true", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("tiny: ") and "perception, detection, tokenizer, planner" in out


def test_train_then_resume_matches_stored_losses(tiny_dataset, tmp_path, capsys):
    args = [*MICRO, f"data.dataset={tiny_dataset}", f"output_dir={tmp_path}", "log_every=1",
            "val_every=0", "seed=0"]  # fmt: skip
    assert main(["train", "bevad_m", *args, "steps=2"]) == 0
    assert (tmp_path / "checkpoints" / "last").read_text().strip() == "000002"
    assert main(["train", "bevad_m", *args, "steps=4", "--resume"]) == 0
    assert (tmp_path / "checkpoints" / "last").read_text().strip() == "000004"
    printed = capsys.readouterr().out
    steps, got = _read_csv_losses(tmp_path)
    assert steps == [1, 2, 3, 4]  # the resumed run appends to the same CSV files
    printed_loss = [
        line.split()[1] for line in printed.splitlines() if line.split()[0] == "train/loss"
    ]
    assert printed_loss == [f"{got['loss'][1]:.4f}", f"{got['loss'][3]:.4f}"]
    if os.environ.get("BEVAD_REGENERATE"):
        ARTIFACT.parent.mkdir(parents=True, exist_ok=True)
        ARTIFACT.write_text(
            json.dumps({"config": "bevad_m", "steps": steps, "losses": got}, indent=1) + "\n"
        )
        pytest.skip(f"regenerated {ARTIFACT}")
    stored = json.loads(ARTIFACT.read_text())
    assert stored["steps"] == steps
    stored = stored["losses"]
    assert set(stored) == set(TERMS)
    for term in TERMS:
        # Small tolerance: other CPUs / BLAS builds round differently; any real change is far bigger.
        assert got[term] == pytest.approx(stored[term], rel=1e-3, abs=1e-4), term
