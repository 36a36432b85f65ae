import math

import numpy as np
import pytest

from bevad.cli import main
from bevad.demo import DemoConfig, run_demo
from bevad.policy import BevADPolicy


@pytest.mark.slow
def test_demo_tiny_runs_every_stage(tmp_path):
    cfg = DemoConfig.tiny(tmp_path / "demo")
    result = run_demo(cfg)
    stages = result["stages"]
    assert list(result["timings"]) == [
        "collect", "convert", "perceive", "cache", "plan", "score", "drive"
    ]  # fmt: skip
    # every training instance clean and perturbed (a perturbed twin with no pulse is refused)
    convert = stages["convert"]
    assert convert["converted"] + convert["skipped"] == 2 * cfg.episodes
    assert convert["frames"] == 70 * convert["converted"]
    assert math.isfinite(stages["perceive"]["last"]["train/loss_map"])  # the map head trains
    assert math.isfinite(stages["plan"]["last"]["train/loss"])
    assert "bev_cache/demo" in stages["cache"]["cache"]
    scores = stages["score"]["results"]
    assert set(scores) == {"bevad (tiny)", "constant velocity", "ego-status MLP", "expert (log)"}
    expert = scores["expert (log)"]
    assert expert["nc"] == 1.0 and expert["dac"] == 1.0  # the logged expert drives clean
    assert all(0.0 <= r["pdms"] <= 1.0 for r in scores.values())
    # the MLP reference is the mean of its seeded fits
    fits = scores["ego-status MLP"]["pdms_fits"]
    assert len(fits) == 3 and scores["ego-status MLP"]["pdms"] == pytest.approx(np.mean(fits))
    assert set(stages["drive"]) == {"bevad (tiny)", "lane follower", "expert"}
    report = result["report"].read_text()
    for section in ("## Collection", "## Training", "## Open loop", "## Closed loop"):
        assert section in report
    assert "stage 1 train/loss_map" in report and "stage 2 train/loss" in report
    assert (tmp_path / "demo" / "loss.png").stat().st_size > 0
    assert (tmp_path / "demo" / "plans.png").stat().st_size > 0
    planner = BevADPolicy.from_pretrained(tmp_path / "demo" / "train").config.planner
    assert planner.kind == "point" and planner.target_point == 16.0  # the demo's stage 2


def test_demo_refuses_bad_sizes(capsys):
    with pytest.raises(ValueError, match=r"episodes=0 \(>= 1\), steps=-1 \(>= 1\)"):
        DemoConfig(episodes=0, steps=-1)
    assert main(["demo", "--heldout", "0", "--out", "/nonexistent/never"]) == 2
    assert "heldout=0 (>= 1)" in capsys.readouterr().err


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


def test_demo_score_refuses_to_fit_the_mlp_on_no_scenes(tmp_path, monkeypatch):
    import bevad.navsim_scenes
    from bevad import demo

    # held-out logs give scenes, the clean training logs none (episodes shorter than 6.5 s)
    monkeypatch.setattr(demo, "_logs", lambda d: [d / "x.mcap"] if d.name == "heldout" else [])
    monkeypatch.setattr(bevad.navsim_scenes, "scenes_from_log", lambda p, **kw: [object()])
    with pytest.raises(ValueError, match=r"no scenes to fit the ego-status MLP on in .*draw0"):
        demo._score(DemoConfig(out=tmp_path))
