"""``bevad score`` / ``bevad leaderboard`` through the real CLI."""

import csv

import numpy as np
import pytest

from bevad.cli import main
from navsim_adapter.scene_io import save_scenes
from navsim_adapter.submission import write_submission
from navsim_adapter.testing import agent, straight_scene


def cv(speed):
    return np.stack([np.arange(1, 9) * 0.5 * speed, np.zeros(8), np.zeros(8)], -1)


@pytest.fixture
def scene_file(tmp_path):
    ref = cv(10.0)
    scenes = [
        straight_scene(10.0, token="free", reference_poses=ref, reference_interval=0.5),
        straight_scene(
            10.0,
            [agent("car", x=25.0)],
            token="blocked",
            reference_poses=cv(0.0),
            reference_interval=0.5,
        ),
    ]
    return save_scenes(scenes, tmp_path / "two.scenes.pkl")


def read_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_score_planner_writes_navsim_csv_and_leaderboard(scene_file, tmp_path, capsys):
    out = tmp_path / "cv.csv"
    db = tmp_path / "lb.sqlite"
    rc = main(
        [
            "score",
            "--scenes",
            str(scene_file),
            "--planner",
            "constant_velocity",
            "--out",
            str(out),
            "--workers",
            "1",
            "--no-progress",
            "--leaderboard",
            str(db),
            "--name",
            "cv",
        ]
    )
    assert rc == 0
    rows = read_rows(out)
    assert list(rows[0]) == [
        "token",
        "valid",
        "no_at_fault_collisions",
        "drivable_area_compliance",
        "ego_progress",
        "time_to_collision_within_bound",
        "comfort",
        "driving_direction_compliance",
        "score",
    ]
    assert [r["token"] for r in rows] == ["free", "blocked", "average"]
    assert float(rows[1]["no_at_fault_collisions"]) == 0.0
    assert float(rows[2]["score"]) == pytest.approx(
        (float(rows[0]["score"]) + float(rows[1]["score"])) / 2
    )
    text = capsys.readouterr().out
    assert "PDMS v1.1: 2 valid / 0 invalid of 2 scenes" in text
    assert main(["leaderboard", "show", "--db", str(db)]) == 0
    assert "| 1 | cv | v1.1 | custom | 2 |" in capsys.readouterr().out


def test_score_submission_with_bad_entries(scene_file, tmp_path, capsys):
    sub = write_submission(tmp_path / "sub.json", {"free": cv(10.0), "blocked": cv(10.0)[:5]})
    out = tmp_path / "sub.csv"
    assert (
        main(
            [
                "score",
                "--scenes",
                str(scene_file),
                "--submission",
                str(sub),
                "--out",
                str(out),
                "--workers",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    rows = read_rows(out)
    assert rows[0]["valid"] == "True" and rows[1]["valid"] == "False" and rows[1]["score"] == "nan"
    errors = read_rows(tmp_path / "sub.csv.errors.csv")
    assert errors[0]["token"] == "blocked" and "shape (5, 3)" in errors[0]["error"]
    assert "invalid blocked" in capsys.readouterr().err


def test_score_v2_and_html_leaderboard(scene_file, tmp_path):
    out = tmp_path / "v2.csv"
    db = tmp_path / "lb.sqlite"
    assert (
        main(
            [
                "score",
                "--scenes",
                str(scene_file),
                "--planner",
                "human",
                "--version",
                "v2",
                "--out",
                str(out),
                "--workers",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    assert "traffic_light_compliance" in read_rows(out)[0]
    assert (
        main(
            [
                "leaderboard",
                "add",
                "--db",
                str(db),
                "--name",
                "human",
                "--results",
                str(out),
                "--split",
                "toy",
            ]
        )
        == 0
    )
    html = tmp_path / "lb.html"
    assert (
        main(
            [
                "leaderboard",
                "show",
                "--db",
                str(db),
                "--version",
                "v2",
                "--format",
                "html",
                "--out",
                str(html),
            ]
        )
        == 0
    )
    assert "<td>human</td>" in html.read_text()


def test_clear_errors(scene_file, tmp_path, capsys):
    assert (
        main(["score", "--scenes", str(tmp_path / "nope"), "--planner", "human", "--no-progress"])
        == 2
    )
    assert "scene source not found" in capsys.readouterr().err
    assert (
        main(["score", "--scenes", str(scene_file), "--planner", "warp_drive", "--no-progress"])
        == 2
    )
    assert "unknown planner 'warp_drive'" in capsys.readouterr().err
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    assert (
        main(["score", "--scenes", str(scene_file), "--planner", str(ckpt), "--no-progress"]) == 2
    )
    assert "no registered checkpoint loader" in capsys.readouterr().err


def test_explicit_references_file(tmp_path, capsys):
    scenes = [straight_scene(10.0, token="free")]
    path = save_scenes(scenes, tmp_path / "one.scenes.pkl")
    t = np.arange(1, 41) * 0.1
    far = np.stack([20.0 * t, np.zeros(40), np.zeros(40)], -1)  # a reference twice as fast
    refs = write_submission(tmp_path / "refs.json", {"free": far})
    out = tmp_path / "r.csv"
    assert (
        main(
            [
                "score",
                "--scenes",
                str(path),
                "--planner",
                "human",
                "--references",
                str(refs),
                "--out",
                str(out),
                "--workers",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    ep = float(read_rows(out)[0]["ego_progress"])
    assert 0.45 < ep < 0.6  # ~40 m of the human vs ~80 m of the reference
