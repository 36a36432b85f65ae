"""Run directories: refusal without --resume/--overwrite, what --overwrite removes, log trimming
on resume, the end-of-training summary (recipes/run_dir.py)."""

import csv

import pytest

from bevad.config import ConfigError
from recipes.config import load_train_config
from recipes.run_dir import check_run_dir, clear_run, run_summary, trim_logs_after


def _fake_run(root, steps=(2,)):
    (root / "checkpoints").mkdir(parents=True)
    for s in steps:
        (root / "checkpoints" / f"{s:06d}").mkdir()
    (root / "checkpoints" / "last").write_text(f"{steps[-1]:06d}\n")
    (root / "config.yaml").write_text("steps: 2\n")
    (root / "notes.txt").write_text("mine\n")
    return root


def _snapshot(root):
    return {p.relative_to(root): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def test_empty_or_missing_directories_are_accepted(tmp_path):
    check_run_dir(tmp_path / "new")
    check_run_dir(tmp_path)
    assert not (tmp_path / "new").exists()


def test_a_directory_holding_a_run_is_refused_and_left_alone(tmp_path):
    run = _fake_run(tmp_path / "run", steps=(2, 4))
    before = _snapshot(run)
    with pytest.raises(ConfigError) as err:
        check_run_dir(run)
    msg = str(err.value)
    assert f"output_dir={run} already holds a run with checkpoints up to step 4" in msg
    assert "--resume" in msg and "--overwrite" in msg
    assert _snapshot(run) == before
    check_run_dir(run, resume=True)
    check_run_dir(run, overwrite=True)
    assert _snapshot(run) == before  # checking never changes anything


def test_overwrite_refuses_a_directory_that_holds_no_run(tmp_path):
    (tmp_path / "thesis.tex").write_text("x")
    with pytest.raises(ConfigError, match=r"holds no bevad run \(thesis.tex\)"):
        check_run_dir(tmp_path, overwrite=True)
    with pytest.raises(ConfigError, match=r"already holds thesis.tex"):
        check_run_dir(tmp_path)


def test_resume_needs_a_checkpoint_and_a_file_is_no_directory(tmp_path):
    with pytest.raises(ConfigError, match="--resume: .* holds no checkpoint to continue"):
        check_run_dir(tmp_path, resume=True)
    (tmp_path / "f").write_text("")
    with pytest.raises(ConfigError, match=r"output_dir=.*f is a file"):
        check_run_dir(tmp_path / "f")


def test_clear_run_removes_only_what_a_run_writes(tmp_path):
    run = _fake_run(tmp_path)
    (run / "logs").mkdir()
    assert clear_run(run) == ["config.yaml", "checkpoints", "logs"]
    assert sorted(p.name for p in run.iterdir()) == ["notes.txt"]


def test_trim_logs_drops_rows_after_the_checkpoint(tmp_path):
    scalars = tmp_path / "metrics" / "scalars" / "train"
    scalars.mkdir(parents=True)
    with (scalars / "loss.csv").open("w", newline="") as f:
        csv.writer(f).writerows([[1, 0.5], [2, 0.4], [3, 0.3], [4, 0.2]])
    (scalars / "lr.csv").write_text("1,0.1\n2,0.1\n")
    (tmp_path / "samples_rank0.txt").write_text("0 1 5\n1 2 6\n2 3 7\n3 0 0\n")
    assert trim_logs_after(tmp_path, 2) == 2 + 2
    assert (scalars / "loss.csv").read_text().split() == ["1,0.5", "2,0.4"]
    assert (scalars / "lr.csv").read_text() == "1,0.1\n2,0.1\n"  # untouched
    assert (tmp_path / "samples_rank0.txt").read_text() == "0 1 5\n1 2 6\n"


def test_default_output_dir_is_per_config():
    assert load_train_config("bevad_m").output_dir == "runs/bevad_m"
    assert load_train_config("bevad_s", ["tiny=true"]).output_dir == "runs/tiny/bevad_s"
    assert load_train_config(None, ["steps=3"]).output_dir == "runs/train"
    assert load_train_config("bevad_m", ["output_dir=x/y"]).output_dir == "x/y"


def test_summary_names_the_run_its_checkpoints_and_the_next_commands(tmp_path):
    cfg = load_train_config("bevad_m", ["tiny=true", f"output_dir={tmp_path}", "steps=4"])
    (tmp_path / "checkpoints" / "000004").mkdir(parents=True)
    (tmp_path / "checkpoints" / "last").write_text("000004\n")
    import torch

    history = [{"step": 2, "eval/pdms": 0.7}, {"step": 4, "eval/pdms": 0.6}]
    (tmp_path / "checkpoints" / "000002").mkdir()
    torch.save(
        {"extra": {"metrics_history": history}},
        tmp_path / "checkpoints" / "000004" / "training_state.pt",
    )
    text = run_summary(
        cfg,
        {"train/loss": 1.23456, "eval/pdms": 0.6},
        config="bevad_m",
        overrides=["tiny=true", f"output_dir={tmp_path}", "steps=4"],
    )
    assert f"run: {tmp_path} (4 steps)" in text
    assert f"last checkpoint: {tmp_path / 'checkpoints' / '000004'}" in text
    assert f"best checkpoint: {tmp_path / 'checkpoints' / '000002'} (eval/pdms 0.7000)" in text
    assert "train/loss  1.235" in text
    assert f"bevad train bevad_m tiny=true output_dir={tmp_path} steps=8 --resume" in text
    assert f"bevad score --scenes LOGS --planner {tmp_path}" in text
    assert f"bevad drive --policy {tmp_path}" in text
