"""worldtest: the curation rule on hand-built cases, the shipped file, split determinism, and
``bevad score --split worldtest`` scoring exactly the listed tokens."""

from __future__ import annotations

import csv
import json
from collections import Counter

import pytest

from bevad.suites import files
from bevad.suites.files import SuiteError, load_suite, parse_name
from bevad.suites.worldtest import (
    CurationRule,
    curate,
    curate_one,
    log_paths,
    select_scenes,
    split_tokens,
)
from bevad.world.maps import EVAL_MAPS
from bevad.world.scenarios import scenario_names

OK = {"score": 1.0, "nc": 1.0, "dac": 1.0}


def test_curation_rule_hand_cases():
    rule = CurationRule()
    # driving straight on at the current speed already scores 0.8: trivial, dropped
    assert curate_one({"score": 0.8}, OK, 8.0, 30.0, rule) == "trivial"
    # constant velocity fails (0.5), the expert's log is clean: kept
    assert curate_one({"score": 0.5}, OK, 8.0, 30.0, rule) == "kept"
    # the expert's own log collides or leaves the road: dropped, whatever CV scores
    assert curate_one({"score": 0.5}, {**OK, "nc": 0.5}, 8.0, 30.0, rule) == "expert_failed"
    assert curate_one({"score": 0.1}, {**OK, "dac": 0.0}, 8.0, 30.0, rule) == "expert_failed"
    # standing with a future that does not move: nothing to decide
    assert curate_one({"score": 0.5}, OK, 0.0, 0.2, rule) == "standing_still"
    # standing now but pulling away within 4 s: a decision, kept
    assert curate_one({"score": 0.5}, OK, 0.0, 6.0, rule) == "kept"
    # slowing to a stop from speed (future 0.5 m away but moving now): kept
    assert curate_one({"score": 0.5}, OK, 3.0, 0.5, rule) == "kept"
    # the threshold is the rule's
    assert curate_one({"score": 0.85}, OK, 8.0, 30.0, CurationRule(cv_threshold=0.9)) == "kept"


def test_curate_counts_and_errors():
    tokens = ["a", "b", "c", "d"]
    cv = {"a": {"score": 0.9}, "b": {"score": 0.3}, "c": {"score": 0.3}, "d": {"score": 0.3}}
    human = {"a": OK, "b": OK, "c": {**OK, "nc": 0.0}, "d": OK}
    motion = {"a": (5.0, 20.0), "b": (5.0, 20.0), "c": (5.0, 20.0), "d": (0.0, 0.0)}
    fate, counts = curate(tokens, cv, human, motion)
    assert fate == {"a": "trivial", "b": "kept", "c": "expert_failed", "d": "standing_still"}
    assert counts == {
        "scenes": 4,
        "kept": 1,
        "expert_failed": 1,
        "standing_still": 1,
        "trivial": 1,
    }
    with pytest.raises(SuiteError, match="lack a score row"):
        curate(["a", "zz"], cv, human, motion)
    with pytest.raises(SuiteError, match="NaN"):
        curate(["a"], {"a": {"score": float("nan")}}, human, motion)


def test_suite_names_and_versions():
    assert parse_name("worldtest") == ("worldtest", None)
    assert parse_name("worldbench-v3") == ("worldbench", "v3")
    with pytest.raises(SuiteError, match="unknown suite 'navtest'"):
        load_suite("navtest")
    with pytest.raises(SuiteError, match="no version 'v999'"):
        load_suite("worldtest-v999")


def test_shipped_worldtest_file():
    suite = load_suite("worldtest")
    assert suite.full_name.startswith("worldtest-v")
    assert {i.map_id for i in suite.instances} <= set(EVAL_MAPS)
    per = Counter(i.scenario for i in suite.instances)
    assert set(per) == set(scenario_names()) and min(per.values()) >= 3
    tokens = split_tokens(suite)
    assert len(tokens) == len(set(tokens)) == suite.data["counts"]["kept"] > 0
    # every listed token is a scene of its own episode's log at the suite's stride
    for e in suite.entries:
        for t in e["tokens"]:
            log, frame = t.rsplit("_", 1)
            assert log == e["log"] and int(frame) % suite.data["stride"] == 0
    counts = suite.data["counts"]
    dropped = counts["expert_failed"] + counts["standing_still"] + counts["trivial"]
    assert counts["scenes"] == counts["kept"] + dropped
    per_scenario = counts["per_scenario"].values()
    for key in ("scenes", "kept", "trivial"):
        assert sum(row[key] for row in per_scenario) == counts[key]
    assert counts["episodes"] == len(suite.entries)


# --- logs: determinism and scoring exactly the listed tokens ------------------------------------
def _collect(out, indices, max_frames):
    from bevad.world.collect import CollectConfig, WorldSource, run_episode

    suite = load_suite("worldtest")
    tasks = WorldSource().plan(None, suite.full_name, 0, None)
    cfg = CollectConfig(
        out=out, split=suite.full_name, max_frames=max_frames, progress=False,
        width=suite.data["images"]["width"], height=suite.data["images"]["height"],
    )  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    return [run_episode(tasks[i], WorldSource(), cfg).path for i in indices]


@pytest.mark.slow
def test_worldtest_logs_are_byte_identical_across_runs(tmp_path):
    a = _collect(tmp_path / "a", [0, 1], max_frames=20)
    b = _collect(tmp_path / "b", [0, 1], max_frames=20)
    assert [p.name for p in a] == ["episode_000000.mcap", "episode_000001.mcap"]
    for pa, pb in zip(a, b, strict=True):
        assert pa.read_bytes() == pb.read_bytes()


@pytest.fixture
def tiny_suite(tmp_path, monkeypatch):
    """A worldtest-v99 over two episodes cut at 75 frames (2 scenes each: frames 15 and 20), one token listed per episode."""
    real = load_suite("worldtest")
    logs = _collect(tmp_path / "logs", [0, 1], max_frames=75)
    data = json.loads(json.dumps(real.data))
    data["version"] = "v99"
    data["episodes"] = data["episodes"][:2]
    data["episodes"][0]["tokens"] = ["episode_000000_00020"]
    data["episodes"][1]["tokens"] = ["episode_000001_00015"]
    monkeypatch.setattr(files, "DATA_DIR", tmp_path / "data")
    files.write_suite(data)
    return tmp_path / "logs", logs


@pytest.mark.slow
def test_score_split_scores_exactly_the_listed_tokens(tiny_suite, tmp_path):
    from bevad.cli import main

    logs, _ = tiny_suite
    out = tmp_path / "cv.csv"
    rc = main(
        ["score", "--scenes", str(logs), "--split", "worldtest-v99", "--planner",
         "constant_velocity", "--out", str(out), "--workers", "1", "--no-progress"]
    )  # fmt: skip
    assert rc == 0
    with open(out) as f:
        tokens = [r["token"] for r in csv.DictReader(f) if r["token"] != "average"]
    assert tokens == ["episode_000000_00020", "episode_000001_00015"]
    # without --split the same logs give all their scenes
    out2 = tmp_path / "all.csv"
    main(["score", "--scenes", str(logs), "--planner", "constant_velocity", "--out", str(out2),
          "--workers", "1", "--no-progress"])  # fmt: skip
    with open(out2) as f:
        assert sum(r["token"] != "average" for r in csv.DictReader(f)) == 4


@pytest.mark.slow
def test_score_split_refuses_logs_of_another_run(tiny_suite):
    logs, paths = tiny_suite
    suite = load_suite("worldtest-v99")
    assert log_paths([logs], suite) == paths
    bad = json.loads(json.dumps(suite.data))
    bad["episodes"][1]["instance"]["seed"] += 1
    files.write_suite(bad)
    with pytest.raises(SuiteError, match="seed"):
        log_paths([logs], "worldtest-v99")
    paths[0].unlink()
    with pytest.raises(SuiteError, match=r"episode_000000\.mcap missing"):
        log_paths([logs], "worldtest-v99")


def test_select_scenes_names_missing_tokens():
    class S:
        def __init__(self, token):
            self.token = token

    suite = load_suite("worldtest")
    tokens = split_tokens(suite)
    scenes = [S(t) for t in reversed(tokens)] + [S("extra_00005")]
    assert [s.token for s in select_scenes(scenes, suite)] == tokens
    with pytest.raises(SuiteError, match=f"1 of its {len(tokens)} tokens"):
        select_scenes(scenes[1:], suite)


@pytest.mark.slow
def test_simulated_scenes_equal_the_collected_logs_scenes(tmp_path):
    """The token list is built from simulated episodes (no rendering); the logs that
    ``bevad collect --split worldtest`` writes hold the same scenes."""
    import numpy as np

    from bevad.navsim_scenes import _builtin_map_api, scenes_from_frames, scenes_from_log
    from bevad.world.sim import simulate_episode

    (path,) = _collect(tmp_path, [1], max_frames=80)
    inst = load_suite("worldtest").instances[1]
    frames, info = simulate_episode(inst, max_frames=80)
    simulated = scenes_from_frames(frames, info, _builtin_map_api(inst.map_id), path.stem)
    logged = scenes_from_log(path)
    assert [s.token for s in simulated] == [s.token for s in logged] != []
    for a, b in zip(simulated, logged, strict=True):
        np.testing.assert_allclose(a.human_future, b.human_future, atol=1e-4)
        np.testing.assert_allclose(a.ego.pose, b.ego.pose, atol=1e-4)
        np.testing.assert_allclose(a.observation.xy, b.observation.xy, atol=1e-4)


def test_build_keeps_only_rounds_complete_in_the_cache(tmp_path, monkeypatch):
    """A build stopped early keeps whole rounds (one episode per scenario each), and collect then
    writes exactly those episodes under the indices their tokens carry."""
    import pickle

    from bevad.suites.build import curate_worldtest
    from bevad.world.collect import WorldSource

    real = load_suite("worldtest")
    data = json.loads(json.dumps(real.data))
    data["version"] = "v98"
    monkeypatch.setattr(files, "DATA_DIR", tmp_path / "data")
    files.write_suite(data)
    n = len(scenario_names())
    cache = tmp_path / "cache"
    cache.mkdir()
    done = [*range(0, n), *range(2 * n, 3 * n), 3 * n]  # rounds 0 and 2, one episode of round 3
    for k in done:
        (cache / f"episode_{k:06d}.pkl").write_bytes(pickle.dumps(([], {}, {})))
    _, counts = curate_worldtest("v98", cache=cache, cached_rounds=True)
    suite = load_suite("worldtest-v98")
    assert [e["log"] for e in suite.entries] == [f"episode_{k:06d}" for k in done[:-1]]
    assert Counter(i.scenario for i in suite.instances) == Counter({s: 2 for s in scenario_names()})
    assert counts["episodes"] == 2 * n and suite.data["per_scenario"] == 2
    tasks = WorldSource().plan(None, "worldtest-v98", 0, None)
    assert [t.index for t in tasks] == done[:-1]
    assert [t.seed for t in tasks] == [i.seed for i in suite.instances]


def test_a_version_pins_the_expert_it_was_built_with():
    """worldtest-v2 was curated with the expert of its day (3 m standstill gap, no in-lane nudge
    past a busy lane): collecting it must drive that expert, or episodes end sooner and lose
    listed tokens. Later defaults do not leak into a shipped version."""
    from bevad.world.collect import WorldSource
    from bevad.world.expert import ExpertConfig

    tasks = WorldSource().plan(None, "worldtest-v2", 0, None)
    assert {t.expert["min_gap"] for t in tasks} == {3.0}
    assert ExpertConfig(**tasks[0].expert).busy_lane_nudge is False
    assert ExpertConfig().busy_lane_nudge is True  # today's default differs
    assert all(t.expert is None for t in WorldSource().plan(2, None, 0, None))
