import math

import pytest

from bevad.cli import main
from bevad.demo import DemoConfig, run_demo


@pytest.mark.slow
def test_demo_tiny_runs_every_stage(tmp_path):
    result = run_demo(DemoConfig.tiny(tmp_path / "demo"))
    stages = result["stages"]
    assert set(result["timings"]) == {"collect", "convert", "train", "score", "drive"}
    assert stages["convert"]["converted"] == 3 and stages["convert"]["frames"] == 210
    assert math.isfinite(stages["train"]["last"]["train/loss"])
    scores = stages["score"]["results"]
    assert set(scores) == {"bevad (tiny)", "constant velocity", "ego-status MLP", "expert (log)"}
    assert scores["expert (log)"]["pdms"] > 0.9  # the logged expert drives well
    assert all(0.0 <= r["pdms"] <= 1.0 for r in scores.values())
    assert set(stages["drive"]) == {"bevad (tiny)", "expert"}
    report = result["report"].read_text()
    for section in ("## Collection", "## Training", "## Open loop", "## Closed loop"):
        assert section in report
    assert (tmp_path / "demo" / "loss.png").stat().st_size > 0
    assert (tmp_path / "demo" / "plans.png").stat().st_size > 0


def test_demo_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "demo"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["demo", "--tiny", "--out", str(out)]) == 2
    assert "is not empty; pass --overwrite" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "mine"


def test_demo_bad_size(capsys):
    with pytest.raises(SystemExit):
        main(["demo", "--size", "64by128"])
    assert "--size must look like 64x128" in capsys.readouterr().err
