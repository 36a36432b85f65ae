"""``bevad train`` / ``bevad validate`` through the real CLI (``bevad.cli.main``, in-process).

The stored loss curve ``tests/artifacts/train_il_losses.json`` pins what ``bevad train bevad_m``
(MICRO sizes, the ``tiny_dataset`` fixture, seed 0) logs for 4 steps: 3 steps, a kill before
step 3's checkpoint, then ``--resume`` from step 2 to step 4 (which equals an uninterrupted run). It changes whenever the model, the loss, the optimizer, the sampler, the
augmentation or the synthetic data change on purpose; then regenerate it with::

    BEVAD_REGENERATE=1 .venv/bin/pytest tests/recipes/test_cli.py -k stored_losses

and commit the new file with the change that caused it (say why in the message). An unexpected
difference is a regression: something changed the numbers that should not have.
"""

import csv
import json
import os
import shutil
import sys
from pathlib import Path

import pytest
import yaml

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


def _printed_values(printed: str, key: str) -> list[float]:
    """The values the end-of-training summaries printed for ``key``."""
    return [float(line.split()[1]) for line in printed.splitlines() if line.split()[:1] == [key]]


@pytest.mark.slow
def test_train_killed_then_resumed_matches_stored_losses(tiny_dataset, tmp_path, capsys):
    args = [*MICRO, f"data.dataset={tiny_dataset}", f"output_dir={tmp_path}", "log_every=1",
            "val_every=0", "seed=0", "save_every=2"]  # fmt: skip
    assert main(["train", "bevad_m", *args, "steps=3"]) == 0
    # A kill after step 3 but before its checkpoint: the logs hold step 3, the checkpoint not.
    shutil.rmtree(tmp_path / "checkpoints" / "000003")
    (tmp_path / "checkpoints" / "last").write_text("000002\n")
    assert main(["train", "bevad_m", *args, "steps=4", "--resume"]) == 0
    assert (tmp_path / "checkpoints" / "last").read_text().strip() == "000004"
    printed = capsys.readouterr().out
    steps, got = _read_csv_losses(tmp_path)
    assert steps == [1, 2, 3, 4]  # step 3 is logged once: the resumed run replaced it
    assert _printed_values(printed, "train/loss") == pytest.approx(
        [got["loss"][2], got["loss"][3]], rel=1e-3
    )
    assert f"last checkpoint: {tmp_path / 'checkpoints' / '000004'}" in printed
    assert f"output_dir={tmp_path} steps=8 --resume" in printed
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

    # The run is there now: training into it again is refused and changes nothing ...
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    assert main(["train", "bevad_m", *args, "steps=1"]) == 2
    err = capsys.readouterr().err
    assert f"output_dir={tmp_path} already holds a run with checkpoints up to step 4" in err
    assert "Traceback" not in err
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before
    # ... unless --overwrite says to replace it.
    assert main(["train", "bevad_m", *args, "steps=1", "--overwrite"]) == 0
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["000001", "last"]
    assert _read_csv_losses(tmp_path)[0] == [1]


def test_options_and_overrides_in_any_order(capsys):
    assert main(["train", "bevad_m", "--dry-run", "tiny=true"]) == 0
    first = capsys.readouterr().out
    assert main(["train", "--dry-run", "tiny=true", "bevad_m"]) == 0
    assert capsys.readouterr().out == first
    assert "output_dir: runs/tiny/bevad_m" in first
    with pytest.raises(SystemExit) as exc:
        main(["train", "bevad_m", "--dry-runn", "tiny=true"])
    assert exc.value.code == 2
    assert "unrecognized arguments: --dry-runn" in capsys.readouterr().err
    assert main(["train", "bevad_m", "bevad_s"]) == 2
    assert "one config at a time, got bevad_m, bevad_s" in capsys.readouterr().err


def test_print_config_shows_every_key_with_overrides_applied(capsys):
    assert main(["train", "bevad_m", "--print-config", "optim.lr=0.001", "tiny=true"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["optim"]["lr"] == 0.001
    assert printed["output_dir"] == "runs/tiny/bevad_m"
    assert printed["data"]["batch_size"] == 2 and printed["save_every"] == 100
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    assert "--print-config" in capsys.readouterr().out


@pytest.mark.parametrize(
    "override, message",
    [
        ("optim.lr=-1", "optim.lr = -1.0 must be > 0"),
        ("save_every=0", "save_every = 0 must be > 0"),
        ("val_every=-1", "val_every = -1 must be >= 0"),
        ("optim.weight_decay=-3", "optim.weight_decay = -3.0 must be >= 0"),
        ("data.val_fraction=1.5", "data.val_fraction = 1.5 must be in [0, 1)"),
        ("logger=csvv", "logger = 'csvv' is not one of csv, tensorboard"),
        ("device=gpu", "device = 'gpu' is not one of auto, cpu, cuda"),
        ("optim.grad_clip=-1", "optim.grad_clip = -1.0 must be >= 0"),
    ],
)
def test_validate_dry_run_and_train_refuse_the_same_values(override, message, tmp_path, capsys):
    assert main(["validate", "bevad_m", "--override", override]) == 2
    assert message in capsys.readouterr().err
    assert main(["train", "bevad_m", "--dry-run", override]) == 2
    assert message in capsys.readouterr().err
    out = tmp_path / "run"
    assert main(["train", "bevad_m", override, f"output_dir={out}"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not out.exists()  # refused before anything was built or written


def test_freezing_the_bev_without_init_from_warns(capsys):
    assert main(["validate", "point_path_speed"]) == 0
    assert "freeze_bev=true without init_from" in capsys.readouterr().out
    assert main(["validate", "point_path_speed", "--override", "init_from=runs/x"]) == 0
    assert "warning" not in capsys.readouterr().out
