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
    shown = capsys.readouterr().out
    assert "**v1.1, split custom: 2 scenes, scene set " in shown
    row = next(line for line in shown.splitlines() if line.startswith("| 1 | cv |"))
    assert row.split(" | ")[-3:-1] == ["custom", "2"]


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
    assert ">human</td>" in html.read_text()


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


def test_leaderboard_user_errors_change_nothing(tmp_path, capsys):
    typo = tmp_path / "typo.db"
    assert main(["leaderboard", "show", "--db", str(typo)]) == 2
    err = capsys.readouterr().err
    assert f"no leaderboard at {typo}" in err and "Traceback" not in err
    assert not typo.exists()
    bad = tmp_path / "bad.csv"
    bad.write_text("token,valid,score\na,True,0.5\naverage,True,great\n")
    db = tmp_path / "lb.sqlite"
    add = ["leaderboard", "add", "--db", str(db), "--results", str(bad), "--name"]
    assert main([*add, "x"]) == 2
    assert "average score = 'great' is not a number" in capsys.readouterr().err
    assert not db.exists()  # refused before the database was created
    bad.write_text("token,valid,score\na,True,0.5\naverage,True,0.5\n")
    assert main([*add, ""]) == 2
    assert "non-empty name" in capsys.readouterr().err
    assert main([*add, "x"]) == 0
    assert "(v1.1, custom, 1 scenes) score 50.00 %" in capsys.readouterr().out
    before = db.read_bytes()
    assert main([*add, "x"]) == 2
    assert "'x' is already on the board for v1.1 / custom" in capsys.readouterr().err
    assert db.read_bytes() == before
    assert main([*add, "x", "--replace"]) == 0


def _score_submission(scene_file, sub, out):
    return main(["score", "--scenes", str(scene_file), "--submission", str(sub), "--out",
                 str(out), "--workers", "1", "--no-progress"])  # fmt: skip


@pytest.mark.parametrize(
    "content, message",
    [
        (b"", "the file is empty"),
        (b"\x80\x04\x95garbage", "not a readable submission pickle"),
        (b"\x80\x04\x95\x1f\x00\x00\x00\x00\x00\x00\x00\x8c\x08builtins\x94\x8c\tbytearray"
         b"\x94\x93\x94\x8a\x06\x00\x00\x00\x00\x00\x10\x85\x94R\x94.", "builtins.bytearray"),
    ],
)  # fmt: skip
def test_unusable_submissions_exit_2_without_a_traceback(
    scene_file, tmp_path, capsys, content, message
):
    sub = tmp_path / "sub.pkl"
    sub.write_bytes(content)
    out = tmp_path / "out.csv"
    assert _score_submission(scene_file, sub, out) == 2
    err = capsys.readouterr().err
    assert message in err and str(sub) in err and "Traceback" not in err
    assert not out.exists()


def test_empty_or_foreign_submissions_exit_2(scene_file, tmp_path, capsys):
    empty = write_submission(tmp_path / "empty.json", {})
    assert _score_submission(scene_file, empty, tmp_path / "o.csv") == 2
    assert "holds no plans" in capsys.readouterr().err
    foreign = write_submission(tmp_path / "foreign.json", {"elsewhere": cv(10.0)})
    assert _score_submission(scene_file, foreign, tmp_path / "o.csv") == 2
    assert "none of the 1 tokens" in capsys.readouterr().err
    assert not (tmp_path / "o.csv").exists()


def test_absurd_or_headless_plans_make_only_their_scene_invalid(scene_file, tmp_path, capsys):
    plans = {"free": cv(10.0) * 1e30, "blocked": cv(10.0)[:, :2]}
    sub = write_submission(tmp_path / "sub.json", plans)
    out = tmp_path / "out.csv"
    assert _score_submission(scene_file, sub, out) == 0
    rows = read_rows(out)
    assert [r["valid"] for r in rows[:2]] == ["False", "False"]
    errors = {r["token"]: r["error"] for r in read_rows(tmp_path / "out.csv.errors.csv")}
    assert "reaches 4e+31 m" in errors["free"]
    assert "shape (8, 2)" in errors["blocked"]


def test_a_split_without_its_plugin_is_only_a_label_and_says_so(monkeypatch, caplog):
    import argparse

    from navsim_adapter import cli

    monkeypatch.setattr(cli, "load_entry_points", lambda group: {})
    args = argparse.Namespace(split="worldtest", scenes=["logs"], stride=5, metric_cache=None)
    with caplog.at_level("WARNING"):
        assert cli._split(args) == ("worldtest", ["logs"], None)
    assert "bevad.scene_splits" in caplog.text and "only a leaderboard label" in caplog.text
    assert cli._split(argparse.Namespace(split=None, scenes=["x"])) == (None, ["x"], None)
