import argparse
import sys

import pytest

from bevad.logs.reader import LogReader
from bevad.world import collect as C
from bevad.world.collect import CollectConfig, CollectError, collect, episode_path, format_summary
from bevad.world.testing import SyntheticSource


def _cfg(out, **kw):
    base = dict(out=out, episodes=5, seed=7, width=64, height=32, progress=False)
    base.update(kw)
    return CollectConfig(**base)


def _files(d):
    return {p.name: p.read_bytes() for p in sorted(d.glob("*.mcap"))}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    result = collect(_cfg(out), SyntheticSource(num_frames=3))
    return out, result


def test_collect_writes_one_readable_log_per_episode(reference):
    out, result = reference
    assert [e.index for e in result.episodes] == [0, 1, 2, 3, 4]
    assert sorted(_files(out)) == [f"episode_{i:06d}.mcap" for i in range(5)]
    reader = LogReader(episode_path(out, 1))
    assert reader.info.scenario == "SyntheticJunction" and reader.num_frames == 3
    assert reader.info.seed == C.episode_seed(7, 1)
    assert reader.cameras[0].width == 64 and len(reader.cameras) == 6
    rows = {r["scenario"]: r for r in result.table()}
    assert rows["SyntheticStraight"]["episodes"] == 3 and rows["SyntheticJunction"]["episodes"] == 2
    assert rows["total"] == {
        "scenario": "total",
        "episodes": 5,
        "frames": 15,
        "finished": 5,
        "success": 4,
        "success_rate": 0.8,
        "cut": 0,
        "cut_rc": None,
    }
    text = format_summary(result)
    assert "SyntheticStraight" in text and "4/5" in text


def test_episodes_cut_by_max_frames_are_neither_success_nor_failure(tmp_path):
    """--max-frames ends episodes before their route does: reported as cut with the route
    completion the world gave, and left out of the success rate (issue 12.6)."""
    result = collect(_cfg(tmp_path, max_frames=2), SyntheticSource(num_frames=3))
    assert all(e.cut and e.frames == 2 for e in result.episodes)
    total = result.table()[-1]
    assert (total["cut"], total["finished"], total["success"]) == (5, 0, 0)
    assert total["success_rate"] is None and total["cut_rc"] == pytest.approx(1.0)
    assert "0/0" in format_summary(result) and "5 (RC 100 %)" in format_summary(result)
    # the same facts come back when a resumed run finds the logs complete
    again = collect(_cfg(tmp_path, max_frames=2), SyntheticSource(num_frames=3))
    assert all(e.skipped and e.cut for e in again.episodes)
    assert again.table() == result.table()


def test_resumed_collection_equals_uninterrupted(reference, tmp_path):
    ref_dir, _ = reference
    ref = _files(ref_dir)
    # an "interrupted" run: two complete logs, one partial file from a killed worker
    collect(_cfg(tmp_path, episodes=2), SyntheticSource(num_frames=3))
    kept = {p: p.stat().st_mtime_ns for p in tmp_path.glob("*.mcap")}
    (tmp_path / "episode_000002.mcap.partial").write_bytes(b"\x89MCAP0\r\n half a log")
    result = collect(_cfg(tmp_path), SyntheticSource(num_frames=3))
    assert [e.skipped for e in result.episodes] == [True, True, False, False, False]
    assert not list(tmp_path.glob("*.partial"))
    assert {p: p.stat().st_mtime_ns for p in kept} == kept  # complete logs are not rewritten
    assert _files(tmp_path) == ref  # byte for byte
    assert result.table() == collect(_cfg(tmp_path), SyntheticSource(num_frames=3)).table()


@pytest.mark.slow
def test_process_pool_gives_the_same_files(reference, tmp_path):
    ref_dir, _ = reference
    result = collect(_cfg(tmp_path, workers=2), SyntheticSource(num_frames=3))
    assert len(result.episodes) == 5
    assert _files(tmp_path) == _files(ref_dir)


def test_a_broken_complete_name_is_never_overwritten(tmp_path):
    episode_path(tmp_path, 0).write_bytes(b"not a log")
    with pytest.raises(
        CollectError, match=r"episode_000000\.mcap exists but is not a complete log.*delete it"
    ):
        collect(_cfg(tmp_path), SyntheticSource(num_frames=2))
    assert episode_path(tmp_path, 0).read_bytes() == b"not a log"


def test_split_and_scenario_filter(tmp_path):
    result = collect(_cfg(tmp_path, episodes=None, split="small"), SyntheticSource(num_frames=2))
    assert len(result.episodes) == 4
    only = collect(
        _cfg(tmp_path / "f", scenarios=("SyntheticJunction",)), SyntheticSource(num_frames=2)
    )
    assert {e.scenario for e in only.episodes} == {"SyntheticJunction"}
    assert [e.index for e in only.episodes] == [1, 3]
    with pytest.raises(CollectError, match="unknown split 'huge'"):
        collect(_cfg(tmp_path, episodes=None, split="huge"), SyntheticSource())
    with pytest.raises(CollectError, match="no episodes"):
        collect(_cfg(tmp_path / "g", scenarios=("Nope",)), SyntheticSource())


def test_bad_settings_are_named(tmp_path):
    with pytest.raises(CollectError, match="exactly one of --episodes N or --split NAME"):
        CollectConfig(out=tmp_path, episodes=2, split="small")
    with pytest.raises(CollectError, match="--workers"):
        CollectConfig(out=tmp_path, episodes=2, workers=0)
    with pytest.raises(CollectError, match="--backend 'dask'"):
        CollectConfig(out=tmp_path, episodes=2, backend="dask")
    with pytest.raises(CollectError, match="--episodes"):
        CollectConfig(out=tmp_path, episodes=0)
    with pytest.raises(ValueError, match="width"):
        CollectConfig(out=tmp_path, episodes=1, width=2)


def test_ray_backend_without_ray_says_how_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError, as when absent
    with pytest.raises(CollectError, match=r"pip install 'bevad\[ray\]'"):
        collect(_cfg(tmp_path, backend="ray"), SyntheticSource(num_frames=2))


def test_cli_parser_and_run(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(C, "WorldSource", lambda world=None: SyntheticSource(num_frames=2))
    parser = argparse.ArgumentParser()
    C.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(
        [
            "collect",
            "--out",
            str(tmp_path),
            "--episodes",
            "2",
            "--seed",
            "3",
            "--width",
            "64",
            "--height",
            "32",
            "--no-progress",
        ]
    )
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "total" in out and "2 logs in" in out
    assert LogReader(episode_path(tmp_path, 1)).info.seed == C.episode_seed(3, 1)
    with pytest.raises(SystemExit):
        parser.parse_args(["collect", "--out", str(tmp_path)])  # neither --episodes nor --split


@pytest.mark.slow
def test_world_source_plans_instances_and_splits():
    routes = pytest.importorskip("bevad.world.routes")
    src = C.WorldSource()
    tasks = src.plan(3, None, 0, None)
    insts = routes.sample_instances(3, seed=0)
    assert [t.scenario for t in tasks] == [i.scenario for i in insts]
    assert [t.seed for t in tasks] == [int(i.seed) for i in insts]
    split = src.plan(None, "train_4", 0, None)
    assert [t.spec.key() for t in split[:3]] == [t.spec.key() for t in tasks]  # prefix property
    with pytest.raises(CollectError, match="unknown split 'big'.*train_<n>"):
        src.plan(None, "big", 0, None)


@pytest.mark.slow
def test_bevad_collect_on_the_world_resumes_to_the_same_files(tmp_path, capsys):
    pytest.importorskip("bevad.world.sim")
    from bevad.cli import main

    common = [
        "--max-frames",
        "12",
        "--width",
        "64",
        "--height",
        "32",
        "--seed",
        "5",
        "--no-progress",
    ]
    assert main(["collect", "--out", str(tmp_path / "a"), "--episodes", "2", *common]) == 0
    assert "total" in capsys.readouterr().out
    assert main(["collect", "--out", str(tmp_path / "b"), "--episodes", "1", *common]) == 0
    assert main(["collect", "--out", str(tmp_path / "b"), "--episodes", "2", *common]) == 0
    assert _files(tmp_path / "b") == _files(tmp_path / "a")
    reader = LogReader(episode_path(tmp_path / "a", 1))
    assert reader.num_frames == 12 and reader.map_dict and "route_completion" in reader.info.outcome
    assert len(reader.info.route) > 1 and reader.info.abilities is not None
    assert (
        main(
            [
                "collect",
                "--out",
                str(tmp_path / "c"),
                "--episodes",
                "1",
                "--scenario",
                "NoSuchScenario",
                *common,
            ]
        )
        == 2
    )
    assert "NoSuchScenario" in capsys.readouterr().err


def test_resume_refuses_logs_of_another_run(reference, tmp_path):
    ref_dir, _ = reference
    (tmp_path / "episode_000000.mcap").write_bytes(episode_path(ref_dir, 0).read_bytes())
    with pytest.raises(
        CollectError, match=r"another collection run \(images 64x32, this run asks 32x16"
    ):
        collect(_cfg(tmp_path, width=32, height=16), SyntheticSource(num_frames=3))
    with pytest.raises(CollectError, match=r"another --seed or --split"):
        collect(_cfg(tmp_path, seed=8), SyntheticSource(num_frames=3))


def _failure_lines(out):
    import json

    path = out / C.FAILURES_FILE
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


@pytest.mark.parametrize("workers", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_a_failing_episode_is_recorded_and_the_others_still_run(reference, tmp_path, workers):
    ref_dir, _ = reference
    result = collect(_cfg(tmp_path, workers=workers), SyntheticSource(num_frames=3, raise_in=(2,)))
    assert [e.index for e in result.episodes] == [0, 1, 3, 4]
    assert [(f.index, f.scenario, f.seed) for f in result.failures] == [
        (2, "SyntheticStraight", C.episode_seed(7, 2))
    ]
    assert result.failures[0].error == "RuntimeError: synthetic crash in episode 2"
    assert "_crash_after" in result.failures[0].traceback  # where it raised, not only what
    # its partial log (two frames were written) is gone; the other logs equal the clean run's
    assert not list(tmp_path.glob("*.partial"))
    ref = _files(ref_dir)
    assert _files(tmp_path) == {k: v for k, v in ref.items() if k != "episode_000002.mcap"}
    [line] = _failure_lines(tmp_path)
    assert line["index"] == 2 and line["error"].startswith("RuntimeError") and line["traceback"]
    assert "FAILED episode 2 (SyntheticStraight, seed" in format_summary(result)
    rows = {r["scenario"]: r for r in result.table()}
    assert rows["total"]["episodes"] == 4


def test_a_rerun_retries_only_the_failed_episodes(reference, tmp_path):
    ref_dir, _ = reference
    collect(_cfg(tmp_path), SyntheticSource(num_frames=3, raise_in=(1, 3)))
    assert [f["index"] for f in _failure_lines(tmp_path)] == [1, 3]
    kept = {p: p.stat().st_mtime_ns for p in tmp_path.glob("*.mcap")}
    # still failing: only 1 and 3 run again (the others are skipped), 3 now succeeds
    again = collect(_cfg(tmp_path), SyntheticSource(num_frames=3, raise_in=(1,)))
    assert [e.index for e in again.episodes if not e.skipped] == [3]
    assert [f.index for f in again.failures] == [1]
    assert [f["index"] for f in _failure_lines(tmp_path)] == [1]
    assert {p: p.stat().st_mtime_ns for p in kept} == kept
    final = collect(_cfg(tmp_path), SyntheticSource(num_frames=3))
    assert [e.index for e in final.episodes if not e.skipped] == [1] and not final.failures
    assert not (tmp_path / C.FAILURES_FILE).exists()
    assert _files(tmp_path) == _files(ref_dir)


def test_cli_exits_non_zero_naming_the_failed_episodes(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(
        C, "WorldSource", lambda world=None: SyntheticSource(num_frames=2, raise_in=(0, 2))
    )
    from bevad.cli import main

    argv = ["collect", "--out", str(tmp_path), "--episodes", "3", "--width", "64"]
    assert main([*argv, "--height", "32", "--no-progress"]) == 1
    out = capsys.readouterr().out
    assert "2 episode(s) failed: 0, 2" in out and C.FAILURES_FILE in out
    assert "1 logs in" in out
