"""Scenes from built-in world logs; the human/log agent scores high, constant velocity low."""

import numpy as np
import pytest

from bevad.navsim_scenes import map_api_from_roadmap, scenes_from_frames, scenes_from_log
from bevad.world.testing import world_episode
from navsim_adapter.pdms import ScorerConfig, average_row, reference_poses, score_batch


@pytest.fixture(scope="module")
def episode():
    return world_episode("town02", num_frames=120)


def test_scene_contents_from_frames(episode):
    info, frames, road_map = episode
    scenes = scenes_from_frames(frames, info, map_api_from_roadmap(road_map), "ep")
    assert [s.token for s in scenes][:2] == ["ep_00015", "ep_00020"]
    s = scenes[0].validate()
    assert s.observation.num_steps == 51 and s.observation.types == ["vehicle"]
    # the logged future at 6 m/s: the first pose is 3 m ahead in the ego frame
    np.testing.assert_allclose(s.human_future[0, 0], 3.0, atol=0.05)
    assert s.agent_input.ego_poses.shape == (4, 3)
    np.testing.assert_allclose(s.agent_input.ego_poses[-1], 0.0, atol=1e-9)
    assert scenes[1].previous_token == "ep_00015"
    # NAVSIM's on-route lanes: every lane of the route's roadblocks, not only the followed ones
    blocks = list(dict.fromkeys(road_map.lanes[i].roadblock_id for i in info.route_lane_ids))
    expected = [str(i) for b in blocks for i in road_map.roadblocks[b].lane_ids]
    assert sorted(s.route_lane_ids) == sorted(expected)
    assert set(map(str, info.route_lane_ids)) < set(s.route_lane_ids)  # neighbours too


def test_passing_in_a_same_direction_lane_is_not_oncoming(episode):
    from navsim_adapter.map_api import DrivableMap
    from navsim_adapter.metrics.areas import ego_areas
    from navsim_adapter.metrics.boxes import ego_corners

    info, frames, road_map = episode
    api = map_api_from_roadmap(road_map)
    s = scenes_from_frames(frames, info, api, "ep")[0]
    first = road_map.lanes[info.route_lane_ids[0]]
    side = first.left_id if first.left_id is not None else first.right_id
    assert side is not None and side not in info.route_lane_ids
    # the ego centred in the neighbouring lane of the same roadblock, heading along it
    pose = road_map.lanes[side].interpolate(road_map.lanes[side].length / 2)
    states = np.zeros((1, 1, 11))
    states[0, 0, :3] = pose
    states[0, 0, :3] -= 1.461 * np.array([np.cos(pose[2]), np.sin(pose[2]), 0.0])  # centre
    corners = ego_corners(states[..., :3])
    drivable = DrivableMap(api, float(pose[0]), float(pose[1]))
    on = ego_areas(corners, states[..., :2], drivable, s.route_lane_ids)
    off = ego_areas(corners, states[..., :2], drivable, [str(i) for i in info.route_lane_ids])
    assert not on.oncoming.any() and off.oncoming.all()


@pytest.mark.slow
def test_log_round_trip_and_human_beats_constant_velocity(episode, tmp_path):
    from bevad.logs.writer import write_episode

    info, frames, road_map = episode
    path = write_episode(tmp_path / "ep.mcap", info, frames, road_map.to_dict())
    scenes = scenes_from_log(path)
    assert len(scenes) == len(
        scenes_from_frames(frames, info, map_api_from_roadmap(road_map), "ep")
    )
    cfg = ScorerConfig()
    keys = cfg.keys
    # PDM-Closed once, reused for both agents as an explicit reference (a metric cache)
    refs = {
        s.token: poses for s, (poses, _) in zip(scenes, reference_poses(scenes, cfg), strict=True)
    }
    human = average_row(
        score_batch(scenes, {s.token: s.human_future for s in scenes}, cfg, refs), keys
    )

    def cv(s):
        v = float(np.hypot(*s.agent_input.current_velocity))
        return np.stack([np.arange(1, 9) * 0.5 * v, np.zeros(8), np.zeros(8)], -1)

    const = average_row(score_batch(scenes, {s.token: cv(s) for s in scenes}, cfg, refs), keys)
    print(f"world scenes: human PDMS {human['score']:.3f}, constant velocity {const['score']:.3f}")
    assert human["score"] > 0.85
    assert const["score"] < 0.6
    assert human["nc"] == 1.0 and human["dac"] == 1.0


def test_world_logs_read_by_a_pool_equal_the_serial_read(tmp_path):
    """``load_scenes(workers=2)`` reads one log per process: same scenes, same order."""
    from bevad.logs.writer import write_episode
    from navsim_adapter.scene_io import load_scenes

    paths = []
    for i, town in enumerate(("town02", "town03", "town01")):
        info, frames, road_map = world_episode(town, num_frames=80)
        paths.append(write_episode(tmp_path / f"ep{i}.mcap", info, frames, road_map.to_dict()))
    serial, pooled = load_scenes(paths), load_scenes(paths, workers=2)
    assert len(serial) > 6
    assert [s.token for s in pooled] == [s.token for s in serial]
    for a, b in zip(serial, pooled, strict=True):
        np.testing.assert_array_equal(a.human_future, b.human_future)
        np.testing.assert_array_equal(a.observation.xy, b.observation.xy)
        assert a.route_lane_ids == b.route_lane_ids


def test_score_workers_read_and_score_each_log_and_give_the_one_worker_csv(tmp_path, monkeypatch):
    """``bevad score --workers 2`` on world logs scores each log in the worker that read it (no
    scene is loaded in the parent) and writes the CSV of one worker byte for byte, with a
    chunk size that splits a log into several chunks."""
    import navsim_adapter.scene_io as scene_io
    from bevad.cli import main
    from bevad.logs.writer import write_episode

    logs = tmp_path / "logs"
    for i, (town, n) in enumerate((("town02", 60), ("town03", 110), ("town01", 80))):
        info, frames, road_map = world_episode(town, num_frames=n)
        write_episode(logs / f"ep{i}.mcap", info, frames, road_map.to_dict())
    argv = ["score", "--scenes", str(logs), "--planner", "constant_velocity", "--no-progress"]
    argv += ["--chunk-size", "4"]
    assert main([*argv, "--out", str(tmp_path / "one.csv"), "--workers", "1"]) == 0

    def no_parent_loading(*args, **kwargs):
        raise AssertionError("the scenes were loaded in the parent")

    monkeypatch.setattr(scene_io, "load_scenes", no_parent_loading)
    assert main([*argv, "--out", str(tmp_path / "two.csv"), "--workers", "2"]) == 0
    one, two = (tmp_path / "one.csv").read_bytes(), (tmp_path / "two.csv").read_bytes()
    assert one.count(b"\n") > 10  # header, scenes of all three logs, the average
    assert two == one


def test_camera_payload_carries_the_route_ahead_as_the_env_gives_it(episode):
    """A planner conditioned on a route target point reads ``obs.route`` from the payload."""
    import dataclasses

    from bevad.geometry import route_ahead
    from bevad.navsim_scenes import _sensors
    from bevad.world.rig import RigConfig, build_rig
    from tensordict_specs import keys as K

    info, frames, _ = episode
    frame = dataclasses.replace(frames[30], images=np.zeros((6, 8, 16, 3), np.uint8))
    route = np.asarray(info.route, np.float64).reshape(-1, 2)
    out = _sensors(frame, build_rig(RigConfig(width=16, height=8)), route)
    assert out["route"].shape == (K.ROUTE_POINTS, 2)
    np.testing.assert_allclose(
        out["route"], route_ahead(route, np.asarray(frame.ego.pose), 30, 2.0), atol=0
    )
    # the ego drives along its route: the route ahead starts 2 m in front of it
    np.testing.assert_allclose(out["route"][0], [2.0, 0.0], atol=0.3)
    assert "route" not in _sensors(frame, build_rig(RigConfig(width=16, height=8)), route[:1])


def test_pulse_free_drops_the_scenes_whose_future_runs_into_a_steering_pulse(episode):
    import dataclasses

    info, frames, road_map = episode
    api = map_api_from_roadmap(road_map)
    # a pulse on frames 60-64: the scenes at frames 20-60 see it within their 4 s future
    pulsed = [
        dataclasses.replace(f, control={**f.control, "steer_noise": 0.3 if 60 <= k < 65 else 0.0})
        for k, f in enumerate(frames)
    ]
    every = [s.token for s in scenes_from_frames(pulsed, info, api, "ep")]
    kept = [s.token for s in scenes_from_frames(pulsed, info, api, "ep", pulse_free=True)]
    assert every == [s.token for s in scenes_from_frames(frames, info, api, "ep")]
    dropped = [f"ep_{i:05d}" for i in range(20, 65, 5)]
    assert kept == [t for t in every if t not in dropped] and len(kept) < len(every)
    # a clean log keeps every scene
    clean = scenes_from_frames(frames, info, api, "ep", pulse_free=True)
    assert [s.token for s in clean] == every
