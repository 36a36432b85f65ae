"""EPDMS two-stage: Gaussian weights and aggregation by hand, reactive IDM traffic, NAVSIM's files."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from navsim_adapter.pdms import ScorerConfig, score_batch
from navsim_adapter.scene import Observation
from navsim_adapter.testing import agent, straight_scene
from navsim_adapter.traffic import IDMConfig, reactive_observation
from navsim_adapter.two_stage import (
    TwoStageError,
    TwoStageGroup,
    gaussian_weights,
    groups_from_mapping,
    read_synthetic_scene,
    read_two_stage_mapping,
    score_two_stage,
)

V2 = ScorerConfig(version="v2")


def _plan(speed: float, y: float = 0.0) -> np.ndarray:
    t = np.arange(1, 9) * 0.5
    return np.stack([speed * t, np.linspace(y / 8, y, 8), np.zeros(8)], -1)


def test_gaussian_weights_match_a_hand_computation():
    starts = np.array([[40.0, 0.0], [40.0, 1.0], [38.0, 0.0], [40.0, -0.3]])
    end = np.array([40.2, 0.1])
    raw = [math.exp(-((x - 40.2) ** 2 + (y - 0.1) ** 2) / (2 * 0.1)) for x, y in starts]
    expected = [r / sum(raw) for r in raw]
    assert np.allclose(gaussian_weights(end, starts), expected, rtol=0, atol=1e-15)
    # every start ~4 m away or more: exp(-80) sums to ~0 -> uniform, as NAVSIM does
    assert np.allclose(gaussian_weights(np.array([0.0, 0.0]), starts), 0.25)
    assert np.allclose(gaussian_weights(np.array([np.nan, 0.0]), starts), 0.25)


def _groups():
    """Two groups on the straight road: original at t=0, previous 0.5 s before, 3 synthetic pairs."""

    def scene(token, x0, y=0.0, speed=10.0, ts=0):
        s = straight_scene(speed, token=token, y=y, timestamp_us=ts)
        s.ego.pose[0] = x0
        s.human_past[:, 0] += x0
        return s

    groups = []
    for g, base in enumerate((0, 10_000_000)):
        orig = scene(f"o{g}", 0.0, ts=base)
        prev = scene(f"p{g}", -5.0, ts=base - 500_000)
        pairs = []
        for k, (dx, dy, v) in enumerate(((0.0, 0.0, 10.0), (0.0, 1.0, 10.0), (-1.0, 0.0, 7.0))):
            now = scene(f"s{g}{k}n", 40.0 + dx, y=dy, speed=v, ts=base + 4_000_000)
            prv = scene(f"s{g}{k}p", 35.0 + dx, y=dy, speed=v, ts=base + 3_500_000)
            pairs.append((now, prv))
        groups.append(TwoStageGroup(orig, prev, pairs))
    return groups


def test_two_stage_aggregation_matches_a_hand_computation():
    groups = _groups()
    plans = {s.token: _plan(10.0) for g in groups for s in (g.original, g.previous)}
    plans.update({s.token: _plan(9.0, 0.4) for g in groups for p in g.synthetic for s in p})
    plans["o1"] = _plan(9.8, 0.5)  # ends at (39.2, 0.5): nearest to the slow start at 39
    res = score_two_stage(groups, plans=plans, cfg=V2, workers=1, progress=False)
    rows = {r["token"]: r for r in res.rows}
    assert {r["stage"] for r in res.rows} == {1, 2}
    for g, grow in zip(groups, res.groups, strict=True):
        halves = []
        for first, pick in ((g.original, 0), (g.previous, 1)):
            end = first.ego.pose[:2] + plans[first.token][-1, :2]  # heading 0: ego frame = map
            starts = [p[pick] for p in g.synthetic]
            raw = [
                math.exp(-(((s.ego.pose[0] - end[0]) ** 2) + (s.ego.pose[1] - end[1]) ** 2) / 0.2)
                for s in starts
            ]
            w = [r / sum(raw) for r in raw] if sum(raw) > 1e-8 else [1 / len(raw)] * len(raw)
            s2 = sum(wk * rows[s.token]["score"] for wk, s in zip(w, starts, strict=True))
            halves.append(rows[first.token]["score"] * s2)
            for wk, s in zip(w, starts, strict=True):
                if g is groups[0]:  # the row's weight is the one of the first group using it
                    assert rows[s.token]["weight"] == pytest.approx(wk, abs=1e-12)
        assert grow["score"] == pytest.approx((halves[0] + halves[1]) / 2, abs=1e-12)
    assert res.summary["score"]["combined"] == pytest.approx(
        np.mean([g["score"] for g in res.groups]), abs=1e-12
    )
    # EC of a pair is computed from the two plans and given to both rows
    assert rows["o0"]["ec"] == rows["p0"]["ec"] and np.isfinite(rows["o0"]["ec"])
    assert rows["s00n"]["ec"] == rows["s00p"]["ec"]


def test_two_stage_bad_input_is_a_clear_error():
    g = _groups()[0]
    plans = {s.token: _plan(10.0) for s in (g.original, g.previous)}
    with pytest.raises(TwoStageError, match="no synthetic scenes"):
        score_two_stage([TwoStageGroup(g.original, g.previous, [])], plans=plans, cfg=V2)
    now, prev = g.synthetic[0]
    prev.timestamp_us = now.timestamp_us - 2_000_000
    with pytest.raises(TwoStageError, match="2.000 s apart"):
        score_two_stage([g], plans=plans, cfg=V2)
    with pytest.raises(TwoStageError, match="version='v2'"):
        score_two_stage([g], plans=plans, cfg=ScorerConfig())
    with pytest.raises(TwoStageError, match="no two-stage groups"):
        score_two_stage([], plans=plans, cfg=V2)
    with pytest.raises(ValueError, match="traffic='bogus'"):
        ScorerConfig(version="v2", traffic="bogus")
    with pytest.raises(ValueError, match="EPDMS"):
        ScorerConfig(traffic="reactive")


def _follower(speed: float = 10.0, x0: float = -20.0) -> Observation:
    t = np.arange(41) * 0.1
    xy = np.stack([x0 + speed * t, np.zeros(41)], -1)[:, None]
    vel = np.tile([[speed, 0.0]], (41, 1, 1))
    return Observation(
        ["car"],
        ["vehicle"],
        np.array([[4.6, 1.9]]),
        xy,
        np.zeros((41, 1)),
        vel,
        np.ones((41, 1), bool),
    )


def _standing_ego(x: float = 0.0, y: float = 0.0) -> np.ndarray:
    ego = np.zeros((41, 11))
    ego[:, 0], ego[:, 1] = x, y
    return ego


def test_reactive_traffic_brakes_for_the_ego():
    obs = _follower()  # logged: drives through the standing ego at 10 m/s
    out = reactive_observation(obs, _standing_ego())
    ego_rear = -1.127  # the Pacifica's rear bumper, rear axle at x = 0
    car_front = out.xy[:, 0, 0] + 4.6 / 2
    assert obs.xy[-1, 0, 0] + 2.3 > ego_rear  # the log would have hit it
    assert car_front.max() < ego_rear  # the reactive car stops behind the ego
    assert np.all(np.diff(out.xy[:, 0, 0]) >= -1e-9)  # never backwards
    speed = np.hypot(*out.velocity[-1, 0])
    gap = ego_rear - car_front[-1]
    assert speed < 1.0 and 0.5 < gap < 3.0  # closing in on IDM's 1 m jam gap at walking pace
    # decelerates at a bounded rate once it reacts (IDM, not a teleport)
    v = np.diff(out.xy[:, 0, 0]) / 0.1
    assert np.all(np.diff(v) > -IDMConfig().decel_max * 6 * 0.1)


def test_reactive_traffic_replays_the_log_when_the_ego_is_not_in_the_way():
    obs = _follower()
    assert np.array_equal(reactive_observation(obs, _standing_ego(y=3.5)).xy, obs.xy)  # other lane
    assert np.array_equal(reactive_observation(obs, _standing_ego(x=-40.0)).xy, obs.xy)  # behind
    parked = _follower(speed=0.0)
    assert np.array_equal(reactive_observation(parked, _standing_ego(x=-12.0)).xy, parked.xy)


def test_reactive_scoring_changes_only_the_vehicles_in_conflict():
    # A car 12 m behind at 14 m/s closes on an ego that brakes; the walker ahead replays.
    scene = straight_scene(
        8.0, [agent("car", x=-12.0, vx=14.0), agent("pedestrian", x=60.0, y=4.0)], token="r"
    )
    braking = np.stack([np.cumsum(np.full(8, 1.0)), np.zeros(8), np.zeros(8)], -1)
    log = score_batch([scene], {"r": braking}, V2, keep_states=True)[0]
    react = score_batch([scene], {"r": braking}, ScorerConfig(version="v2", traffic="reactive"))[0]
    assert log["valid"] and react["valid"]
    from navsim_adapter.pdms import _scoring_observation

    cfg = ScorerConfig(version="v2", traffic="reactive")
    obs = _scoring_observation(scene, cfg, log["states"])
    replay = _scoring_observation(scene, V2)
    car = obs.tokens.index(replay.tokens[0])
    assert obs.xy[-1, car, 0] < replay.xy[-1, car, 0] - 1.0  # the car was held back
    walker = [i for i, t in enumerate(obs.types) if t == "pedestrian"][0]
    assert np.array_equal(obs.xy[:, walker], replay.xy[:, walker])


# -- NAVSIM's files -------------------------------------------------------------------------------
def _synthetic_pickle(path, token="a" * 17, in_global=False):
    """A file in NAVSIM v2's ``Scene.save_to_disk`` layout (4 history frames, no sensors)."""
    frames = []
    for k in range(4):
        frames.append(
            {
                "token": f"{k:016x}",
                "timestamp": 1_000_000 + 500_000 * k,
                "roadblock_ids": ["100"],
                "traffic_lights": [],
                "annotations": {
                    "boxes": np.zeros((0, 7)),
                    "names": [],
                    "velocity_3d": np.zeros((0, 3)),
                    "instance_tokens": [],
                    "track_tokens": [],
                },
                "ego_status": {
                    "ego_pose": np.array([5.0 * (k - 3) + (100.0 if in_global else 0.0), 0.0, 0.0]),
                    "ego_velocity": np.array([10.0, 0.0]),
                    "ego_acceleration": np.array([0.0, 0.0]),
                    "driving_command": np.array([0, 1, 0, 0]),
                    "in_global_frame": in_global,
                },
                "lidar_path": None,
                "camera_dict": {"cam_f0": {"data_path": f"log/CAM_F0/{k}.jpg"}, "cam_b0": {}},
            }
        )
    data = {
        "scene_metadata": {
            "log_name": "2021.05.25.14.16.10_veh-35_01100_01664",
            "scene_token": token,
            "map_name": "us-nv-las-vegas-strip",
            "initial_token": "0" * 16,
            "num_history_frames": 4,
            "num_future_frames": 0,
            "corresponding_original_scene": "b" * 16,
            "corresponding_original_initial_token": "c" * 16,
        },
        "frames": frames,
        "extended_traffic_light_data": None,
        "extended_detections_tracks": None,
    }
    with open(path, "wb") as f:
        pickle.dump(data, f, protocol=pickle.HIGHEST_PROTOCOL)
    return path


def test_read_navsim_synthetic_scene_file(tmp_path):
    f = read_synthetic_scene(_synthetic_pickle(tmp_path / ("a" * 17 + ".pkl")))
    assert f.token == "a" * 17 and f.original_token == "b" * 16
    assert f.map_name == "us-nv-las-vegas-strip" and f.timestamp_us == 2_500_000
    assert f.agent_input.ego_poses[:, 0].tolist() == [-15.0, -10.0, -5.0, 0.0]
    assert f.agent_input.current_velocity.tolist() == [10.0, 0.0]
    assert f.camera_paths == {"cam_f0": "log/CAM_F0/3.jpg"}
    g = read_synthetic_scene(_synthetic_pickle(tmp_path / "g.pkl", in_global=True))
    assert g.agent_input.ego_poses[:, 0].tolist() == [-15.0, -10.0, -5.0, 0.0]  # made relative


def test_navsim_files_bad_input_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(pickle.dumps({"frames": []}))
    with pytest.raises(TwoStageError, match="not NAVSIM v2's synthetic scene layout"):
        read_synthetic_scene(bad)
    (tmp_path / "junk.pkl").write_bytes(b"\x00garbage")
    with pytest.raises(TwoStageError, match="junk.pkl"):
        read_synthetic_scene(tmp_path / "junk.pkl")
    (tmp_path / "s.yaml").write_text("data_split: test\n")
    with pytest.raises(TwoStageError, match="no 'reactive_all_mapping'"):
        read_two_stage_mapping(tmp_path / "s.yaml")
    (tmp_path / "m.yaml").write_text("reactive_all_mapping:\n- - 'a'\n  - 'b'\n")
    with pytest.raises(TwoStageError, match=r"reactive_all_mapping\[0\]"):
        read_two_stage_mapping(tmp_path / "m.yaml")


def test_navsim_mapping_groups_and_scores(tmp_path):
    yaml_text = (
        "defaults:\n- scene_filter: navhard_two_stage\ndata_split: test\nreactive_all_mapping:\n"
        "- - 'o0'\n  - 'p0'\n  - - - 's00n'\n      - 's00p'\n    - - 's01n'\n      - 's01p'\n"
        "    - - 'missing_n'\n      - 'missing_p'\n"
    )
    (tmp_path / "navhard_two_stage.yaml").write_text(yaml_text)
    mapping = read_two_stage_mapping(tmp_path / "navhard_two_stage.yaml")
    assert mapping == [
        ("o0", "p0", [("s00n", "s00p"), ("s01n", "s01p"), ("missing_n", "missing_p")])
    ]
    g0 = _groups()[0]
    scenes = {s.token: s for s in (g0.original, g0.previous, *[x for p in g0.synthetic for x in p])}
    syn = {"s00n": read_synthetic_scene(_synthetic_pickle(tmp_path / "x.pkl", token="s00n"))}
    groups, notes = groups_from_mapping(mapping, scenes, syn)
    assert len(groups) == 1 and len(groups[0].synthetic) == 2
    assert any("missing_n" in n for n in notes)
    assert groups[0].synthetic[0][0].agent_input is syn["s00n"].agent_input
    plans = {t: _plan(10.0) for t in scenes}
    res = score_two_stage(groups, plans=plans, cfg=V2, workers=1, progress=False)
    assert res.groups[0]["valid"] and 0.0 <= res.summary["score"]["combined"] <= 1.0
