"""Two-stage groups from world logs: perturbed starts, their cameras, history, and the CLI."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from shapely.geometry import LineString, Point

from bevad.geometry import local_to_world_poses, project_points, world_to_local_poses
from bevad.navsim_scenes import map_api_from_roadmap, scenes_from_frames
from bevad.two_stage_scenes import (
    DEFAULT_STARTS,
    STAGE_TWO_DELAY,
    SyntheticStart,
    groups_from_frames,
)
from bevad.world.render import Renderer
from bevad.world.testing import world_episode
from navsim_adapter.pdms import ScorerConfig, score_batch


@pytest.fixture(scope="module")
def episode():
    return world_episode("town02", num_frames=120, lead_gap=12.0, image_size=(128, 64))


@pytest.fixture(scope="module")
def groups(episode):
    info, frames, road_map = episode
    api = map_api_from_roadmap(road_map)
    tokens = ["ep_00020", "ep_00025"]
    return groups_from_frames(
        frames, info, api, "ep", tokens=tokens, cameras=info.cameras, road_map=road_map
    )


def _starts(group):
    return {now.token.split("_")[2]: (now, prev) for now, prev in group.synthetic}


def test_groups_have_the_previous_scene_and_every_start(groups):
    assert [g.token for g in groups] == ["ep_00020", "ep_00025"]
    g = groups[0]
    assert g.previous.token == "ep_00015"
    assert sorted(_starts(g)) == sorted(s.name for s in DEFAULT_STARTS)
    for now, prev in g.synthetic:
        assert now.timestamp_us - prev.timestamp_us == 500_000
        assert now.timestamp_us - g.original.timestamp_us == STAGE_TWO_DELAY * 100_000
        assert now.validate() and prev.validate()
    # f = 1 starts are one trajectory: group 2's prev is group 1's now (built and rendered once)
    assert _starts(groups[1])["l"][1] is _starts(g)["l"][0]
    assert _starts(groups[1])["slow"][1] is not _starts(g)["slow"][0]  # anchored per group


def test_perturbed_start_and_history_are_one_trajectory(episode, groups):
    info, frames, _ = episode
    starts = _starts(groups[0])
    j = 20 + STAGE_TWO_DELAY
    logged = np.asarray(frames[j].ego.pose)
    now_l, prev_l = starts["l"]
    # 1 m to the left of the logged pose, same heading
    left = world_to_local_poses(now_l.ego.pose[None], logged)[0]
    np.testing.assert_allclose(left, [0.0, 1.0, 0.0], atol=1e-6)
    # the history is the logged history shifted the same way, relative to the new pose
    for k, d in enumerate((-15, -10, -5, 0)):
        hist_world = local_to_world_poses(now_l.agent_input.ego_poses[k : k + 1], now_l.ego.pose)
        off = world_to_local_poses(hist_world, np.asarray(frames[j + d].ego.pose))[0]
        np.testing.assert_allclose(off, [0.0, 1.0, 0.0], atol=0.05)
    # the prev scene is that trajectory 0.5 s earlier
    np.testing.assert_allclose(prev_l.ego.pose, now_l.human_past[2], atol=1e-9)
    # the slow start: 2 m behind, 0.8 x the speed, its 4 s history 0.8 x as long
    slow = starts["slow"][0]
    path = LineString([f.ego.pose[:2] for f in frames])
    assert path.distance(Point(*slow.ego.pose[:2])) < 0.02  # on the logged path ...
    along = path.project(Point(*logged[:2])) - path.project(Point(*slow.ego.pose[:2]))
    assert along == pytest.approx(2.0, abs=0.02)  # ... 2 m behind along it
    np.testing.assert_allclose(slow.ego.velocity, 0.8 * np.asarray(frames[j].ego.velocity[:2]))
    travelled = np.hypot(*(slow.human_past[-1, :2] - slow.human_past[0, :2]))
    logged_travel = np.hypot(*(np.subtract(frames[j].ego.pose, frames[j - 15].ego.pose)[:2]))
    assert travelled == pytest.approx(0.8 * logged_travel, rel=0.02)


def test_a_stage_two_start_renders_from_its_perturbed_pose(episode, groups):
    """The lead car's box projects where it is drawn in each start's front camera."""
    info, frames, road_map = episode
    j = 20 + STAGE_TWO_DELAY
    car = frames[j].objects[0]
    cam = info.cameras[0]  # the front camera
    renderer = Renderer(info.cameras, road_map.static_scene())
    us = {}
    for name, (now, _) in _starts(groups[0]).items():
        if name not in ("c", "l", "r"):
            continue
        img = now.agent_input.cameras["images"][0].astype(int)
        empty = renderer.render(now.ego.pose, [], frames[j].traffic_lights)[0].astype(int)
        drawn = np.abs(img - empty).sum(-1) > 60  # the car's pixels (JPEG noise is smaller)
        assert drawn.sum() > 20
        centre = world_to_local_poses(np.r_[car.center[:2], car.yaw][None], now.ego.pose)[0]
        pt = np.array([[centre[0], centre[1], float(car.center[2])]])
        uv, _, ok = project_points(pt, np.asarray(cam.intrinsics), np.asarray(cam.cam2ego))
        u, v = uv[0]
        assert ok[0]
        rows, cols = np.nonzero(drawn)
        assert cols.min() - 1 <= u <= cols.max() + 1 and rows.min() - 1 <= v <= rows.max() + 1
        us[name] = (u, cols.mean())
    # 1 m to the left the car appears further right, as drawn
    assert us["l"][0] > us["c"][0] > us["r"][0]
    assert us["l"][1] > us["c"][1] > us["r"][1]


def test_the_unperturbed_start_scores_as_the_logged_scene(episode, groups):
    info, frames, road_map = episode
    api = map_api_from_roadmap(road_map)
    j = 20 + STAGE_TWO_DELAY
    logged = {s.token: s for s in scenes_from_frames(frames, info, api, "ep")}[f"ep_{j:05d}"]
    c = _starts(groups[0])["c"][0]
    cfg = ScorerConfig(version="v2", traffic="reactive", human_penalty_filter=False)
    plan = c.human_future
    a = score_batch([c], [plan], cfg)[0]
    b = score_batch([replace(logged, previous_token=None)], [plan], cfg)[0]
    for k in cfg.keys:
        assert a[k] == pytest.approx(b[k], abs=1e-9, nan_ok=True), k


def test_a_start_inside_an_object_is_dropped_and_bad_starts_are_refused(episode):
    info, frames, road_map = episode
    api = map_api_from_roadmap(road_map)
    into_car = SyntheticStart("bump", longitudinal=12.0)  # where the lead car is
    (g,) = groups_from_frames(
        frames, info, api, "ep", tokens=["ep_00020"], starts=(DEFAULT_STARTS[0], into_car)
    )
    assert [n.token for n, _ in g.synthetic] == ["ep_00060_c"]
    off_road = SyntheticStart("ditch", lateral=30.0)
    (g,) = groups_from_frames(
        frames, info, api, "ep", tokens=["ep_00020"], starts=(DEFAULT_STARTS[0], off_road)
    )
    assert len(g.synthetic) == 1
    with pytest.raises(ValueError, match="unique"):
        groups_from_frames(frames, info, api, "ep", starts=(into_car, into_car))
    with pytest.raises(ValueError, match="at least one"):
        groups_from_frames(frames, info, api, "ep", starts=())
    with pytest.raises(ValueError, match="road_map"):
        groups_from_frames(frames, info, api, "ep", cameras=info.cameras)


@pytest.mark.slow
def test_bevad_score_two_stage_on_world_logs(episode, tmp_path, capsys):
    import csv

    from bevad.cli import main
    from bevad.logs.writer import write_episode

    info, frames, road_map = episode
    write_episode(tmp_path / "logs" / "ep.mcap", info, frames, road_map.to_dict())
    out = tmp_path / "two.csv"
    args = ["score", "--scenes", str(tmp_path / "logs"), "--planner", "constant_velocity"]
    args += ["--version", "v2", "--two-stage", "--out", str(out), "--workers", "1"]
    assert main(args + ["--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "EPDMS v2 two-stage" in text and "combined" in text
    rows = list(csv.DictReader(out.read_text().splitlines()))
    assert [r["token"] for r in rows[-3:]] == ["stage_one", "stage_two", "combined"]
    assert {r["stage"] for r in rows[:-3]} == {"1", "2"}
    assert 0.0 <= float(rows[-1]["score"]) <= 1.0
    assert (tmp_path / "two.csv.groups.csv").exists()
    # clear errors: two-stage is EPDMS; NAVSIM's mapping needs a metric cache
    v1 = [a for a in args if a not in ("--version", "v2")]
    assert main(v1) == 2
    assert "--version v2" in capsys.readouterr().err
    assert main(args + ["--two-stage-split", "x.yaml"]) == 2
    assert "--metric-cache" in capsys.readouterr().err
