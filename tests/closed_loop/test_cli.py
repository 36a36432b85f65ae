import json

import pytest

from bevad.closed_loop import cli as drive_cli
from bevad.closed_loop.metrics import RouteRecord
from bevad.closed_loop.results import ResultsFileError, write_results_json


def main(argv):
    """Parse with the ``drive`` subcommand alone (the full ``bevad`` parser imports every job)."""
    import argparse

    parser = argparse.ArgumentParser(prog="bevad")
    drive_cli.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


def test_drive_is_registered_in_bevad_cli():
    from bevad.cli import SUBCOMMANDS

    assert SUBCOMMANDS["drive"][0] == "bevad.closed_loop.cli"


def test_score_results_prints_the_table(tmp_path, capsys):
    recs = [
        RouteRecord("RouteScenario_1_rep0", 100.0, scenario_name="Accident", route_length=300.0),
        RouteRecord(
            "RouteScenario_2_rep0",
            50.0,
            infractions={"collisions_vehicle": ["c"]},
            route_length=300.0,
        ),
    ]
    a = write_results_json(tmp_path / "a.json", recs[:1], 1)
    b = write_results_json(tmp_path / "b.json", recs[1:], 1)
    assert (
        main(
            [
                "drive",
                "--score-results",
                str(a),
                str(b),
                "--num-routes",
                "4",
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "Driving Score (DS)" in out and "32.50" in out  # (100 + 50 * 0.6) / 4
    assert "Success Rate (SR)           25.00 %" in out
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["ir_d"] == 0.25 and summary["num_routes"] == 4


def test_score_bench2drive_results_states_n_and_min_speed_rule(tmp_path, capsys):
    from tests.closed_loop import b2d_cases

    cases = b2d_cases.write_cases(tmp_path)
    assert main(["drive", "--score-results", str(cases["partial"] / "a.json")]) == 0
    out = capsys.readouterr().out
    assert "N = 220: Bench2Drive default" in out and "routes (records / planned)  217 / 220" in out
    lb2 = str(cases["lb2"] / "results.json")
    main(["drive", "--score-results", lb2, "--out", str(tmp_path / "o")])
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["driving_score"] == pytest.approx(83.5741) and summary["num_routes"] == 3
    main(
        [
            "drive",
            "--score-results",
            lb2,
            "--min-speed-penalty",
            "drop",
            "--out",
            str(tmp_path / "o"),
        ]
    )
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["driving_score"] == pytest.approx(90.0)  # 70, 100, 100 without the factor
    bad = str(cases["bad_not_an_object"] / "results.json")
    with pytest.raises(ResultsFileError, match="record 0 is a str, not a route record object"):
        main(["drive", "--score-results", bad])


def test_score_results_bad_file_is_a_clear_error(tmp_path):
    with pytest.raises(ResultsFileError, match="does not exist"):
        main(["drive", "--score-results", str(tmp_path / "missing.json")])


def test_drive_argument_errors():
    with pytest.raises(ValueError, match="--routes must be >= 1"):
        main(["drive", "--routes", "0"])
    with pytest.raises(ValueError, match="--record-mcap needs --out"):
        main(["drive", "--record-mcap"])
    with pytest.raises(ValueError, match="unknown config key 'brake'"):
        main(["drive", "--agent", "expert-plan", "--controller", "brake=0.2", "--routes", "1"])


def test_drive_lane_follower_writes_leaderboard_results(tmp_path, capsys):
    pytest.importorskip("bevad.world.sim")
    args = [
        "drive",
        "--agent",
        "lane_follower",
        "--routes",
        "2",
        "--batch",
        "2",
        "--max-ticks",
        "60",
        "--out",
        str(tmp_path),
    ]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "lane_follower: 2 routes" in out and "IR_s" in out
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["_checkpoint"]["progress"] == [2, 2] and len(doc["labels"]) == 15
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["agent"] == {"kind": "lane_follower", "checkpoint": None, "controller": []}
    assert [r["route_id"] for r in doc["_checkpoint"]["records"]] == [
        "RouteScenario_0_rep0",
        "RouteScenario_1_rep0",
    ]


def test_drive_exits_non_zero_naming_a_route_that_raised_and_resume_drives_only_it(
    tmp_path, capsys, monkeypatch
):
    pytest.importorskip("bevad.world.sim")
    from bevad.world.routes import heldout_split
    from bevad.world.sim import World

    bad_seed = heldout_split(3, seed=10_000)[1].seed
    step = World.step

    def flaky(self, control=None):
        if self.instance.seed == bad_seed and self._frame_index >= 3:
            raise FloatingPointError("deliberate crash")
        return step(self, control)

    monkeypatch.setattr(World, "step", flaky)
    argv = ["drive", "--routes", "3", "--max-ticks", "20", "--height", "16", "--width", "32"]
    argv += ["--batch", "2", "--out", str(tmp_path)]
    assert main(argv) == 1
    out = capsys.readouterr().out
    assert "FAILED RouteScenario_1_rep0" in out and "1 route(s) raised: RouteScenario_1_rep0" in out
    [line] = (tmp_path / "failures.jsonl").read_text().splitlines()
    assert json.loads(line)["error"] == "FloatingPointError: deliberate crash"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [f["route_id"] for f in summary["route_failures"]] == ["RouteScenario_1_rep0"]
    first = json.loads((tmp_path / "results.json").read_text())["_checkpoint"]["records"]

    monkeypatch.setattr(World, "step", step)  # fixed: --resume drives route 1 alone
    assert main([*argv, "--resume"]) == 0
    out = capsys.readouterr().out
    assert "expert: 1 routes in" in out and "(2 kept from the earlier run)" in out
    assert not (tmp_path / "failures.jsonl").exists()
    again = json.loads((tmp_path / "results.json").read_text())["_checkpoint"]["records"]
    assert [r["route_id"] for r in again] == [f"RouteScenario_{i}_rep0" for i in range(3)]
    assert again[0] == first[0] and again[2] == first[2]  # kept as they were
    assert not again[1]["status"].startswith("Failed - Simulation crashed")
    with pytest.raises(ValueError, match="--resume needs --out"):
        main(["drive", "--resume"])
