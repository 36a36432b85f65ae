"""Official metric caches: reading, conversion to scenes, and scores equal to direct scoring."""

import csv
import importlib.util
import lzma
import pickle

import numpy as np
import pytest

from navsim_adapter.compiled_cache import scenes_for_scoring
from navsim_adapter.metric_cache import (
    DevkitMissingError,
    MetricCacheError,
    cache_to_scene,
    find_cache_files,
    load_cache_object,
    load_metric_cache_scenes,
    merge_log_scene,
)
from navsim_adapter.pdm_closed import plan_pdm_closed
from navsim_adapter.pdms import ScorerConfig, score_batch
from navsim_adapter.testing import agent, straight_scene
from tests.navsim_adapter import devkit_standins as dk

STANDINS = ("tests.navsim_adapter.devkit_standins",)


def _scene(token="tok_a", timestamp_us=10_000_000):
    agents = [
        agent("car", x=28.0, vx=6.0, token="lead"),
        agent("traffic_cone", x=45.0, y=3.5, length=0.5, width=0.5, token="cone"),
        agent("pedestrian", x=35.0, y=-3.0, vy=1.2, length=0.6, width=0.6, first_step=8),
        agent("car", x=-15.0, y=3.5, vx=12.0, heading=0.0, token="overtaker", last_step=30),
    ]
    return straight_scene(10.0, agents, token=token, timestamp_us=timestamp_us)


def _plans(scene):
    t = np.arange(1, 9) * 0.5
    zeros = np.zeros(8)
    return {
        "human": scene.human_future,
        "cv": np.stack([10.0 * t, zeros, zeros], -1),
        "fast": np.stack([16.0 * t, zeros, zeros], -1),  # runs into the lead car
        "swerve": np.stack([10.0 * t, 3.5 * np.clip(t / 2, 0, 1), zeros], -1),
        "offroad": np.stack([8.0 * t, -3.0 * np.clip(t / 2, 0, 1), -0.3 * np.ones(8)], -1),
        "stop": np.stack([np.minimum(10.0 * t - 1.25 * t**2, 20.0), zeros, zeros], -1),
    }


@pytest.fixture(scope="module")
def scene_and_ref():
    scene = _scene()
    return scene, plan_pdm_closed(scene)


def _write(tmp_path, scene, ref, version="v1.1"):
    cache = dk.metric_cache_from_scene(scene, ref, version=version, root=tmp_path)
    return dk.write_cache(cache, tmp_path, scene.log_name, scene.token)


@pytest.mark.parametrize("version", ["v1.1", "v2"])
def test_scores_from_cache_equal_direct_scoring(tmp_path, scene_and_ref, version):
    scene, ref = scene_and_ref
    _write(tmp_path, scene, ref, version)
    scenes, errors = load_metric_cache_scenes(tmp_path, extra_modules=STANDINS, progress=False)
    assert errors == {} and list(scenes) == [scene.token]
    conv = scenes[scene.token]
    np.testing.assert_allclose(conv.reference_poses, ref, atol=1e-9)
    np.testing.assert_allclose(conv.ego.pose, scene.ego.pose)
    assert conv.observation.tokens == sorted(scene.observation.tokens)
    cfg = ScorerConfig(version=version)
    plans = _plans(scene)
    seen = set()
    for name, plan in plans.items():
        direct = score_batch([scene], {scene.token: plan}, cfg, references={scene.token: ref})[0]
        cached = score_batch([conv], {scene.token: plan}, cfg)[0]
        assert direct["valid"] and cached["valid"], (name, direct["error"], cached["error"])
        for k in cfg.keys:
            assert cached[k] == pytest.approx(direct[k], abs=1e-9, nan_ok=True), (name, k)
        seen.add(tuple(round(direct[k], 6) for k in cfg.keys))
    assert len(seen) >= 4  # the plans exercise different metric outcomes
    if version == "v2":
        np.testing.assert_allclose(conv.human_future, scene.human_future, atol=1e-6)
        np.testing.assert_allclose(conv.human_past, scene.human_past)


def test_reference_keeps_its_own_first_state_and_past_frame_times(scene_and_ref):
    # A cached PDM-Closed trajectory whose first state is not the ego pose: the scene keeps it
    # as reference_start (ego frame); the reference poses from 0.1 s on are unchanged. The
    # logged past frames bring their real timestamps for HC.
    scene, ref = scene_and_ref
    cache = dk.metric_cache_from_scene(scene, ref, version="v2")
    first = cache.trajectory.states[0]
    cache.trajectory.states[0] = dk.ego_state([0.3, -0.2, 0.01], np.zeros(4), first.time_us)
    past = cache.past_human_trajectory.states
    past[1] = dk.ego_state(
        [past[1].rear_axle.x, past[1].rear_axle.y, 0.0], np.zeros(4), past[1].time_us + 40
    )
    conv = cache_to_scene(cache, scene.token, scene.log_name)
    np.testing.assert_allclose(conv.reference_start, [0.3, -0.2, 0.01], atol=1e-12)
    np.testing.assert_allclose(conv.reference_poses, ref, atol=1e-9)
    t0 = scene.timestamp_us
    assert conv.human_past_times_us.tolist() == [
        t0 - 1_500_000,
        t0 - 1_000_000 + 40,
        t0 - 500_000,
        t0,
    ]
    default = cache_to_scene(dk.metric_cache_from_scene(scene, ref), scene.token, scene.log_name)
    np.testing.assert_allclose(default.reference_start, np.zeros(3), atol=1e-12)


def _red_light_scene():
    from shapely.geometry import box

    from navsim_adapter.map_api import MapAPI

    m = MapAPI(
        "junction",
        {
            "ROADBLOCK": {"rb_0": box(-60, -1.75, 20, 1.75), "rb_1": box(40, -1.75, 400, 1.75)},
            "ROADBLOCK_CONNECTOR": {"rbc_0": box(20, -1.75, 40, 1.75)},
            "INTERSECTION": {"int_0": box(20, -1.75, 40, 1.75)},
            "LANE": {"lane_0": box(-60, -1.75, 20, 1.75), "lane_2": box(40, -1.75, 400, 1.75)},
            "LANE_CONNECTOR": {"lc_0": box(20, -1.75, 40, 1.75)},
        },
        parents={"lane_0": "rb_0", "lane_2": "rb_1", "lc_0": "rbc_0"},
    )
    red = np.zeros((41, 1), dtype=bool)
    red[:20] = True  # red for the first 2 s
    scene = straight_scene(
        10.0, [agent("car", x=70.0, vx=5.0)], token="junction_tok", map_api=m,
        traffic_light_ids=["lc_0"], traffic_light_red=red,
    )  # fmt: skip
    scene.route_lane_ids = ["lane_0", "lc_0", "lane_2"]
    return scene


def test_v2_red_lights_from_the_cached_observation(tmp_path):
    scene = _red_light_scene()
    ref = plan_pdm_closed(scene)
    _write(tmp_path, scene, ref, "v2")
    conv = load_metric_cache_scenes(tmp_path, extra_modules=STANDINS, progress=False)[0][
        scene.token
    ]
    assert conv.traffic_light_ids == ["red_light:0"]
    assert conv.traffic_light_red[:, 0].tolist() == [True] * 20 + [False] * 21
    cfg = ScorerConfig(version="v2", human_penalty_filter=False)
    tlc = []
    for name, plan in _plans(scene).items():
        direct = score_batch([scene], {scene.token: plan}, cfg, references={scene.token: ref})[0]
        cached = score_batch([conv], {scene.token: plan}, cfg)[0]
        for k in cfg.keys:
            assert cached[k] == pytest.approx(direct[k], abs=1e-9, nan_ok=True), (name, k)
        tlc.append(direct["tlc"])
    assert 0.0 in tlc and 1.0 in tlc  # running the red light and stopping before it


@pytest.fixture(scope="module")
def world_scenes():
    from bevad.navsim_scenes import map_api_from_roadmap, scenes_from_frames
    from bevad.world.testing import world_episode

    info, frames, rm = world_episode("town01", num_frames=120, image_size=(8, 8))
    scenes = scenes_from_frames(frames, info, map_api_from_roadmap(rm), "ep0", stride=10)
    from navsim_adapter.pdm_closed import plan_pdm_closed_batch

    return scenes, plan_pdm_closed_batch(scenes)


@pytest.mark.parametrize("version", ["v1.1", "v2"])
def test_world_episode_through_a_turn_scores_the_same(tmp_path, world_scenes, version):
    """A built-in-world turn: lanes, lane connectors, an intersection and a carpark in the map."""
    scenes, refs = world_scenes
    for s, r in zip(scenes, refs, strict=True):
        _write(tmp_path, s, r, version)
    conv, errors = load_metric_cache_scenes(tmp_path, extra_modules=STANDINS, progress=False)
    assert not errors and set(conv) == {s.token for s in scenes}
    cfg = ScorerConfig(version=version)
    t = np.arange(1, 9)[:, None] * np.array([[3.0, 0.0, 0.0]])
    for name, plans in {
        "human": {s.token: s.human_future for s in scenes},
        "straight": {s.token: t for s in scenes},  # leaves the road in the turn
        "left": {
            s.token: t + np.array([[0.0, 0.4, 0.05]]) * np.arange(1, 9)[:, None] for s in scenes
        },
    }.items():
        refd = {s.token: r for s, r in zip(scenes, refs, strict=True)}
        direct = score_batch(scenes, plans, cfg, references=refd)
        cached = score_batch([conv[s.token] for s in scenes], plans, cfg)
        for a, b in zip(direct, cached, strict=True):
            assert a["valid"] and b["valid"], (name, a["error"], b["error"])
            for k in cfg.keys:
                assert b[k] == pytest.approx(a[k], abs=1e-9, nan_ok=True), (name, a["token"], k)


def test_conversion_reads_observation_exactly(tmp_path, scene_and_ref):
    scene, ref = scene_and_ref
    conv = cache_to_scene(dk.metric_cache_from_scene(scene, ref), scene.token, "log")
    obs, src = conv.observation, scene.observation
    order = [src.tokens.index(t) for t in obs.tokens]
    np.testing.assert_array_equal(obs.present, src.present[:, order])
    m = obs.present
    np.testing.assert_allclose(obs.xy[m], src.xy[:, order][m], atol=1e-9)
    np.testing.assert_allclose(obs.heading[m], src.heading[:, order][m], atol=1e-9)
    np.testing.assert_allclose(obs.size, src.size[order])
    np.testing.assert_allclose(obs.first_speed(), src.first_speed()[order])
    assert obs.types == [src.types[i] for i in order]
    assert sorted(conv.map_api.ids("ROADBLOCK")) == ["rb_0"]
    assert conv.route_lane_ids == ["lane_0"]
    assert conv.command.tolist() == [0, 0, 0, 1]


def test_metadata_index_reroots_stale_paths(tmp_path, scene_and_ref):
    scene, ref = scene_and_ref
    path = _write(tmp_path, scene, ref)
    stale = "/elsewhere/exp/metric_cache/" + "/".join(path.parts[-4:])
    dk.write_metadata(tmp_path, [stale])
    assert find_cache_files(tmp_path) == {scene.token: path}
    dk.write_metadata(tmp_path, ["/elsewhere/log_x/unknown/nope/metric_cache.pkl"], "b.csv")
    with pytest.raises(MetricCacheError, match="nope.*re-run metric caching"):
        find_cache_files(tmp_path)


def test_token_filter_and_previous_token_link(tmp_path, scene_and_ref):
    _, ref = scene_and_ref
    a, b = _scene("tok_a", 10_000_000), _scene("tok_b", 10_500_000)
    for s in (a, b):
        _write(tmp_path, s, ref)
    scenes, _ = load_metric_cache_scenes(tmp_path, extra_modules=STANDINS, progress=False)
    assert scenes["tok_b"].previous_token == "tok_a" and scenes["tok_a"].previous_token is None
    par, _ = load_metric_cache_scenes(tmp_path, extra_modules=STANDINS, progress=False, workers=2)
    assert list(par) == list(scenes) and par["tok_b"].previous_token == "tok_a"
    np.testing.assert_array_equal(par["tok_a"].observation.xy, scenes["tok_a"].observation.xy)
    only, _ = load_metric_cache_scenes(
        tmp_path, ["tok_b", "missing"], extra_modules=STANDINS, progress=False
    )
    assert list(only) == ["tok_b"]
    listed, notes = scenes_for_scoring(tmp_path, None, STANDINS, progress=False)
    assert [s.token for s in listed] == ["tok_a", "tok_b"]
    assert len(notes) == 1 and "no human future" in notes[0] and "--no-human-filter" in notes[0]


def test_merge_log_scene_takes_planner_input_from_the_log(scene_and_ref):
    scene, ref = scene_and_ref
    conv = cache_to_scene(dk.metric_cache_from_scene(scene, ref), scene.token, "log")
    merged = merge_log_scene(conv, scene)
    np.testing.assert_array_equal(merged.human_future, scene.human_future)
    assert merged.command.tolist() == [0, 1, 0, 0]
    assert merged.agent_input is scene.agent_input
    assert merged.observation is conv.observation and merged.map_api is conv.map_api


def _lzma(tmp_path, payload: bytes, name="tok"):
    path = tmp_path / "log" / "unknown" / name / "metric_cache.pkl"
    path.parent.mkdir(parents=True)
    path.write_bytes(lzma.compress(payload, preset=0))
    return path


@pytest.mark.skipif(
    importlib.util.find_spec("navsim") is not None, reason="navsim is installed here"
)
def test_missing_devkit_names_what_to_install(tmp_path):
    payload = b"\x80\x04cnavsim.planning.metric_caching.metric_cache\nMetricCache\n)\x81."
    path = _lzma(tmp_path, payload)
    with pytest.raises(DevkitMissingError, match="nuplan-devkit.*navsim"):
        load_cache_object(path)
    with pytest.raises(DevkitMissingError):  # fatal for a whole directory, not per token
        load_metric_cache_scenes(tmp_path, progress=False)


def test_unsafe_and_corrupt_pickles_are_refused(tmp_path):
    evil = pickle.dumps(print)  # refers to builtins.print
    path = _lzma(tmp_path, evil, "evil")
    with pytest.raises(MetricCacheError, match="builtins.print.*may not contain"):
        load_cache_object(path)
    bad = tmp_path / "log" / "unknown" / "bad" / "metric_cache.pkl"
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"\xfd7zXZ\x00garbage")
    with pytest.raises(MetricCacheError, match="not a readable metric cache"):
        load_cache_object(bad)
    _, errors = load_metric_cache_scenes(tmp_path, progress=False)
    assert set(errors) == {"evil", "bad"}


def test_empty_or_missing_cache_dir(tmp_path):
    with pytest.raises(MetricCacheError, match="no metric_cache.pkl"):
        find_cache_files(tmp_path)
    with pytest.raises(MetricCacheError, match="not a directory"):
        find_cache_files(tmp_path / "nope")


def test_non_cache_object_is_a_clear_error():
    with pytest.raises(MetricCacheError, match="missing attribute.*MetricCache"):
        cache_to_scene(object(), "t")


def _read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_cli_scores_a_submission_against_the_cache(tmp_path, scene_and_ref, capsys):
    from bevad.cli import main
    from navsim_adapter.submission import write_submission

    scene, ref = scene_and_ref
    cache = tmp_path / "cache"
    for s in (scene, _scene("tok_b", 20_000_000)):
        _write(cache, s, ref)
    sub = write_submission(
        tmp_path / "sub.pkl", {scene.token: _plans(scene)["cv"], "not_cached": np.zeros((8, 3))}
    )
    out = tmp_path / "res.csv"
    args = ["score", "--metric-cache", str(cache), "--submission", str(sub), "--out", str(out)]
    rc = main([*args, "--workers", "1", "--no-progress", "--cache-module", STANDINS[0]])
    assert rc == 0
    rows = _read(out)
    assert list(rows[0]) == ["token", "valid", *ScorerConfig().columns]
    assert [r["token"] for r in rows] == ["tok_a", "tok_b", "average"]
    direct = score_batch([scene], {scene.token: _plans(scene)["cv"]}, references={scene.token: ref})
    assert float(rows[0]["score"]) == pytest.approx(direct[0]["score"], abs=1e-9)
    assert rows[1]["valid"] == "False"  # cached but no plan: invalid, not fatal
    err = capsys.readouterr()
    assert "not_cached" in err.out + err.err


def test_cli_planner_on_logs_scores_tokens_in_both(tmp_path, scene_and_ref, capsys):
    from bevad.cli import main
    from navsim_adapter.scene_io import save_scenes

    scene, ref = scene_and_ref
    cache = tmp_path / "cache"
    _write(cache, scene, ref)
    _write(cache, _scene("cache_only", 30_000_000), ref)
    logs = save_scenes([scene, _scene("log_only", 40_000_000)], tmp_path / "logs.scenes.pkl")
    out = tmp_path / "res.csv"
    rc = main(
        [
            "score", "--metric-cache", str(cache), "--scenes", str(logs), "--planner", "human",
            "--out", str(out), "--workers", "1", "--no-progress", "--cache-module", STANDINS[0],
        ]
    )  # fmt: skip
    assert rc == 0
    rows = _read(out)
    assert [r["token"] for r in rows] == [scene.token, "average"]
    direct = score_batch([scene], {scene.token: scene.human_future}, references={scene.token: ref})
    assert float(rows[0]["score"]) == pytest.approx(direct[0]["score"], abs=1e-9)
    text = "".join(capsys.readouterr())
    assert "log_only" in text and "cache_only" in text
    only_log = save_scenes([_scene("log_only", 40_000_000)], tmp_path / "other.scenes.pkl")
    args = ["score", "--metric-cache", str(cache), "--scenes", str(only_log), "--planner", "human"]
    assert main([*args, "--no-progress", "--cache-module", STANDINS[0]]) == 2
    assert "nothing to score" in capsys.readouterr().err


_DEVKIT = importlib.util.find_spec("navsim") is not None and importlib.util.find_spec("nuplan")


@pytest.mark.skipif(
    not _DEVKIT, reason="needs the NAVSIM devkit and nuplan-devkit (not installed here)"
)
def test_real_metric_cache_round_trip(tmp_path, scene_and_ref):  # pragma: no cover - needs devkit
    from navsim.planning.metric_caching.metric_cache import MetricCache
    from nuplan.common.actor_state.ego_state import EgoState
    from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint
    from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters
    from nuplan.planning.simulation.trajectory.interpolated_trajectory import (
        InterpolatedTrajectory,
    )

    scene, ref = scene_and_ref
    stand = dk.metric_cache_from_scene(scene, ref)

    def real_state(s):
        return EgoState.build_from_rear_axle(
            StateSE2(s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading),
            StateVector2D(*dk_xy(s.dynamic_car_state.rear_axle_velocity_2d)),
            StateVector2D(*dk_xy(s.dynamic_car_state.rear_axle_acceleration_2d)),
            0.0,
            TimePoint(s.time_point.time_us),
            get_pacifica_parameters(),
        )

    def dk_xy(v):
        return v.x, v.y

    states = [real_state(s) for s in stand.trajectory.states]
    import dataclasses

    fields = dict(
        file_path=stand.file_path,
        trajectory=InterpolatedTrajectory(states),
        ego_state=states[0],
        observation=stand.observation,
        centerline=stand.centerline,
        route_lane_ids=stand.route_lane_ids,
        drivable_area_map=stand.drivable_area_map,
    )
    for f in dataclasses.fields(MetricCache):  # v2 adds fields the conversion may lack
        fields.setdefault(f.name, None)
    real = MetricCache(**fields)
    path = tmp_path / scene.log_name / "unknown" / scene.token / "metric_cache.pkl"
    path.parent.mkdir(parents=True)
    with lzma.open(path, "wb", preset=0) as f:
        pickle.dump(real, f)
    obj = load_cache_object(path, STANDINS)
    conv = cache_to_scene(obj, scene.token)
    np.testing.assert_allclose(conv.reference_poses, ref, atol=1e-6)
    plan = _plans(scene)["cv"]
    direct = score_batch([scene], {scene.token: plan}, references={scene.token: ref})[0]
    assert score_batch([conv], {scene.token: plan})[0]["score"] == pytest.approx(direct["score"])


def test_cli_needs_scenes_or_a_cache_and_reports_a_missing_devkit(tmp_path, capsys):
    from bevad.cli import main

    assert main(["score", "--submission", "x.pkl", "--no-progress"]) == 2
    assert "--scenes" in capsys.readouterr().err
    if importlib.util.find_spec("navsim") is None:
        payload = b"\x80\x04cnavsim.planning.metric_caching.metric_cache\nMetricCache\n)\x81."
        _lzma(tmp_path, payload)
        sub = tmp_path / "s.json"
        sub.write_text("{}")
        rc = main(["score", "--metric-cache", str(tmp_path), "--submission", str(sub)])
        assert rc == 2
        assert "nuplan-devkit" in capsys.readouterr().err
