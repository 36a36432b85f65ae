import pytest

from navsim_adapter.leaderboard import Leaderboard, LeaderboardError, read_average_row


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
    md = db.to_markdown("v1.1")
    assert md.splitlines()[2].startswith("| 1 | human | v1.1 | navtest | 5 |")
    assert "| 20.60 |" in md.splitlines()[3] and "68.00" in md.splitlines()[3]
    page = db.to_html("v2", title="<x>")
    assert "&lt;x&gt;" in page and "<td>epdms</td>" in page and "human" not in page
    # persisted
    assert len(Leaderboard(tmp_path / "lb.sqlite").entries()) == 3


def test_errors(tmp_path):
    db = Leaderboard(tmp_path / "lb.sqlite")
    with pytest.raises(LeaderboardError, match="metric_version 'v3'"):
        db.add("x", "v3", "s", {"score": 1.0}, num_scenes=1)
    with pytest.raises(LeaderboardError, match="need a 'score'"):
        db.add("x", "v1.1", "s", {}, num_scenes=1)
    junk = tmp_path / "junk.sqlite"
    junk.write_text("not a database" * 100)
    with pytest.raises(LeaderboardError, match="not a leaderboard SQLite"):
        Leaderboard(junk)
    csv = tmp_path / "r.csv"
    csv.write_text("token,valid,score\na,True,0.5\n")
    with pytest.raises(LeaderboardError, match="no 'average' row"):
        read_average_row(csv)
