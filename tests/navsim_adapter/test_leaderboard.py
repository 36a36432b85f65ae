import csv
import sqlite3

import pytest

from navsim_adapter.leaderboard import Leaderboard, LeaderboardError, read_results
from navsim_adapter.pdms import V1_COLUMNS


def _results_csv(path, tokens, score="0.5", **columns):
    """A bevad-score-like CSV: one row per token, then the average row."""
    header = ["token", "valid", *V1_COLUMNS]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for t in tokens:
            w.writerow([t, "True", *(["1.0"] * (len(V1_COLUMNS) - 1)), "0.5"])
        avg = {c: columns.get(c, "0.9") for c in V1_COLUMNS}
        avg["score"] = score
        w.writerow(["average", "True", *(avg[c] for c in V1_COLUMNS)])
    return path


def test_entries_sorted_and_rendered(tmp_path):
    db = Leaderboard(tmp_path / "lb.sqlite")
    db.add(
        "cv",
        "v1.1",
        "navtest",
        {"score": 0.206, "no_at_fault_collisions": 0.68},
        num_scenes=5,
        config={"a": 1},
    )
    db.add("human", "v1.1", "navtest", {"score": 0.948}, num_scenes=5)
    db.add("epdms", "v2", "navhard", {"score": 0.5}, num_scenes=3)
    assert [e["name"] for e in db.entries("v1.1")] == ["human", "cv"]
    assert db.entries("v1.1")[1]["config"] == {"a": 1}
    md = db.to_markdown("v1.1").splitlines()
    assert md[0] == "**v1.1, split navtest: 5 scenes** (scores in %)"
    assert md[2] == "| # | name | PDMS | NC | DAC | DDC | TTC | EP | C | split | scenes | date |"
    assert md[4].startswith("| 1 | human | 94.80 |  |")
    assert md[5].startswith("| 2 | cv | 20.60 | 68.00 |")
    assert md[4].split(" | ")[-3:-1] == ["navtest", "5"]
    page = db.to_html("v2", title="<x>")
    assert "&lt;x&gt;" in page and ">epdms</td>" in page and "human" not in page
    # persisted
    assert len(Leaderboard(tmp_path / "lb.sqlite").entries()) == 3


def test_ranked_only_against_the_same_split_and_scene_set(tmp_path):
    db = Leaderboard(tmp_path / "lb.sqlite")
    few = read_results(_results_csv(tmp_path / "few.csv", ["a"], score="0.99"))
    many = read_results(_results_csv(tmp_path / "many.csv", list("abcdefghijkl"), score="0.6"))
    other = read_results(_results_csv(tmp_path / "other.csv", list("mnopqrstuvwx"), score="0.7"))
    assert (few.num_scenes, many.num_scenes) == (1, 12) and many.scene_set != other.scene_set
    for name, r in (("lucky", few), ("fair", many), ("fair2", other)):
        db.add(name, r.version, "val", r.metrics, num_scenes=r.num_scenes, scene_set=r.scene_set)
    groups = db.groups("v1.1")
    assert [[(e["name"], e["rank"]) for e in g["entries"]] for g in groups] == [
        [("fair2", 1)],
        [("fair", 1)],
        [("lucky", 1)],
    ]
    assert [g["num_scenes"] for g in groups] == [12, 12, 1]
    md = db.to_markdown("v1.1")
    assert md.count("| # | name |") == 3 and "split val: 1 scene" in md


def test_values_are_checked_when_added(tmp_path):
    db = Leaderboard(tmp_path / "lb.sqlite")
    with pytest.raises(LeaderboardError, match="metric_version 'v3'"):
        db.add("x", "v3", "s", {"score": 1.0}, num_scenes=1)
    with pytest.raises(LeaderboardError, match="need a 'score'"):
        db.add("x", "v1.1", "s", {}, num_scenes=1)
    with pytest.raises(LeaderboardError, match=r"metric score = 'high' is not a number"):
        db.add("x", "v1.1", "s", {"score": "high"}, num_scenes=1)
    with pytest.raises(LeaderboardError, match=r"metric score = nan must be a finite number"):
        db.add("x", "v1.1", "s", {"score": float("nan")}, num_scenes=1)
    with pytest.raises(LeaderboardError, match=r"metric comfort = inf must be a finite number"):
        db.add("x", "v1.1", "s", {"score": 0.5, "comfort": float("inf")}, num_scenes=1)
    with pytest.raises(LeaderboardError, match="non-empty name"):
        db.add("  ", "v1.1", "s", {"score": 0.5}, num_scenes=1)
    db.add("x", "v1.1", "s", {"score": 0.5}, num_scenes=1)
    with pytest.raises(LeaderboardError, match=r"'x' is already on the board for v1.1 / s"):
        db.add("x", "v1.1", "s", {"score": 0.9}, num_scenes=1)
    assert [e["metrics"]["score"] for e in db.entries()] == [0.5]  # unchanged
    db.add("x", "v1.1", "s", {"score": 0.9}, num_scenes=1, replace=True)
    assert [e["metrics"]["score"] for e in db.entries()] == [0.9]
    db.add("x", "v1.1", "other split", {"score": 0.1}, num_scenes=1)  # another split: fine
    assert len(db.entries()) == 2


def test_results_csv_errors_name_the_problem(tmp_path):
    bad = _results_csv(tmp_path / "bad.csv", ["a"], score="excellent")
    with pytest.raises(LeaderboardError, match=r"average score = 'excellent' is not a number"):
        read_results(bad)
    big = _results_csv(tmp_path / "big.csv", ["a"], ego_progress="3.5")
    with pytest.raises(LeaderboardError, match=r"average ego_progress = '3.5' must be .* \[0, 1\]"):
        read_results(big)
    csv_path = tmp_path / "r.csv"
    csv_path.write_text("token,valid,score\na,True,0.5\n")
    with pytest.raises(LeaderboardError, match="no 'average' row"):
        read_results(csv_path)
    csv_path.write_text("token,valid,score\naverage,True,0.5\n")
    with pytest.raises(LeaderboardError, match="no scene rows"):
        read_results(csv_path)
    with pytest.raises(FileNotFoundError, match="results CSV not found"):
        read_results(tmp_path / "missing.csv")


def test_markdown_escapes_pipes_and_newlines(tmp_path):
    db = Leaderboard(tmp_path / "lb.sqlite")
    db.add("a|b\nc", "v1.1", "s|1", {"score": 0.5}, num_scenes=1)
    rows = [line for line in db.to_markdown().splitlines() if line.startswith("| 1 ")]
    assert rows == [rows[0]] and "a\\|b c" in rows[0] and "s\\|1" in rows[0]
    assert rows[0].replace("\\|", "").count("|") == 13  # 12 cells, the table is intact


def test_show_never_creates_a_database_and_junk_is_refused(tmp_path):
    with pytest.raises(LeaderboardError, match=r"no leaderboard at .*typo.db"):
        Leaderboard(tmp_path / "typo.db", create=False)
    assert not (tmp_path / "typo.db").exists()
    junk = tmp_path / "junk.sqlite"
    junk.write_text("not a database" * 100)
    with pytest.raises(LeaderboardError, match="not a leaderboard SQLite"):
        Leaderboard(junk)


def test_an_old_board_without_scene_sets_still_opens(tmp_path):
    path = tmp_path / "old.sqlite"
    with sqlite3.connect(path) as con:
        con.execute(
            "CREATE TABLE entries (id INTEGER PRIMARY KEY AUTOINCREMENT, name TEXT NOT NULL, "
            "metric_version TEXT NOT NULL, split TEXT NOT NULL, date TEXT NOT NULL, "
            "num_scenes INTEGER NOT NULL, config TEXT NOT NULL, metrics TEXT NOT NULL)"
        )
        con.execute(
            "INSERT INTO entries (name, metric_version, split, date, num_scenes, config, metrics) "
            "VALUES ('old', 'v1.1', 's', 'd', 4, '{}', '{\"score\": 0.4}')"
        )
    db = Leaderboard(path)
    assert [(e["name"], e["scene_set"]) for e in db.entries()] == [("old", "")]
    assert db.groups()[0]["num_scenes"] == 4
