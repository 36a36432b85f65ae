"""OpenScene log pickles in the exact schema of ``navsim-data-schema.md`` §1 and §5 -> scenes."""

import pickle

import numpy as np
import pytest
from shapely.geometry import LineString, box

from navsim_adapter.map_api import MapAPI
from navsim_adapter.openscene import (
    OpenSceneError,
    quaternion_yaw,
    read_openscene_log,
    scenes_from_openscene_log,
)
from navsim_adapter.pdms import score_batch

LOG = "2021.10.11.08.31.07_veh-50_02360_02684"
SPEED = 5.0
CAMS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")


def fixture_map() -> MapAPI:
    """Roadblock 100 (lanes 1, 2) -> connector 101 (connector 10: 1 -> 3, intersection 300) -> 102 (lane 3)."""
    return MapAPI(
        "us-nv-las-vegas-strip",
        {
            "LANE": {
                "1": box(0, -1.75, 50, 1.75),
                "2": box(0, 1.75, 50, 5.25),
                "3": box(60, -1.75, 150, 1.75),
            },
            "LANE_CONNECTOR": {"10": box(50, -1.75, 60, 1.75)},
            "ROADBLOCK": {"100": box(0, -1.75, 50, 5.25), "102": box(60, -1.75, 150, 1.75)},
            "ROADBLOCK_CONNECTOR": {"101": box(50, -1.75, 60, 1.75)},
            "INTERSECTION": {"300": box(50, -1.75, 60, 5.25)},
            "CROSSWALK": {"500": box(62, -1.75, 64, 1.75)},
        },
        baselines={
            "1": LineString([(0, 0), (50, 0)]),
            "2": LineString([(0, 3.5), (50, 3.5)]),
            "10": LineString([(50, 0), (60, 0)]),
            "3": LineString([(60, 0), (150, 0)]),
        },
        parents={"1": "100", "2": "100", "10": "101", "3": "102"},
        successors={"1": ["10"], "10": ["3"]},
        speed_limits={"1": 10.0, "2": 10.0, "10": 8.0, "3": 10.0},
    )


def _frame(i: int) -> dict:
    x, yaw = 5.0 + SPEED * 0.5 * i, 0.0
    q = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    t = np.array([x, 0.0, 0.0])
    ego2global = np.eye(4)
    ego2global[:3, 3] = t
    n = 0 if i == 7 else 2
    anns = {
        "gt_boxes": np.array(
            [[10.0, 0.0, 0.8, 4.5, 2.0, 1.6, 0.0], [20.0, 6.0, 0.9, 0.6, 0.6, 1.7, np.pi / 2]]
        )[:n].reshape(n, 7),
        "gt_names": np.array(["vehicle", "pedestrian"])[:n],
        "gt_velocity_3d": np.array([[SPEED, 0.0, 0.0], [0.0, 0.0, 0.0]])[:n].reshape(n, 3),
        "instance_tokens": ["inst_car", "inst_ped"][:n],
        "track_tokens": ["track_car", "track_ped"][:n],
    }
    return {
        "token": f"{i:016x}",
        "frame_idx": i,
        "timestamp": 1633943481199607 + 500_000 * i,
        "log_name": LOG,
        "log_token": "a" * 16,
        "scene_name": "scene-0001",
        "scene_token": "b" * 16,
        "map_location": "us-nv-las-vegas-strip",
        "vehicle_name": "veh-50",
        "roadblock_ids": [] if i == 4 else ["100", "101", "102"],
        "can_bus": np.concatenate([t, q, np.zeros(11)]),
        "lidar_path": f"{LOG}/MergedPointCloud/{i:016x}.pcd",
        "lidar2ego_translation": np.zeros(3),
        "lidar2ego_rotation": [1.0, 0.0, 0.0, 0.0],
        "ego2global_translation": t,
        "ego2global_rotation": q,
        "ego_dynamic_state": [SPEED, 0.0, 0.0, 0.0],
        "traffic_lights": [(10, True)] if i == 3 else [(10, False)],
        "driving_command": np.array([0, 1, 0, 0], dtype=np.int64),
        "cams": {
            c: {
                "data_path": f"{LOG}/{c}/{i:016x}.jpg",
                "sensor2lidar_rotation": np.eye(3),
                "sensor2lidar_translation": np.zeros(3),
                "cam_intrinsic": np.eye(3),
                "distortion": np.zeros(5),
            }
            for c in CAMS
        },
        "sample_prev": None if i == 0 else f"{i - 1:016x}",
        "sample_next": None if i == 14 else f"{i + 1:016x}",
        "ego2global": ego2global,
        "lidar2ego": np.eye(4),
        "lidar2global": ego2global,
        "anns": anns,
    }


@pytest.fixture
def log_path(tmp_path):
    path = tmp_path / "navsim_logs" / "mini" / f"{LOG}.pkl"
    path.parent.mkdir(parents=True)
    with open(path, "wb") as f:
        pickle.dump([_frame(i) for i in range(15)], f)
    return path


def test_windows_token_route_and_future(log_path):
    scenes = scenes_from_openscene_log(log_path, map_provider=lambda loc: fixture_map())
    # windows start at 0 and 1; the second one's current frame (4) has no route -> dropped
    assert [s.token for s in scenes] == [f"{3:016x}"]
    s = scenes[0].validate()
    np.testing.assert_allclose(s.human_future[:, 0], 0.5 * np.arange(1, 9) * SPEED)
    np.testing.assert_allclose(s.human_future[:, 1:], 0.0, atol=1e-12)
    assert s.route_lane_ids == ["1", "2", "10", "3"]
    np.testing.assert_allclose(s.centerline[[0, -1]], [[0, 0], [150, 0]])
    np.testing.assert_allclose(s.agent_input.ego_poses[:, 0], [-7.5, -5.0, -2.5, 0.0])


def test_boxes_move_to_the_map_frame_and_interpolate(log_path):
    s = scenes_from_openscene_log(log_path, map_provider=lambda loc: fixture_map())[0]
    obs = s.observation
    car = obs.tokens.index("track_car")
    # frame 3: ego at x = 12.5, car 10 m ahead -> 22.5; frame 4 (step 5): 25.0; step 3 is linear
    np.testing.assert_allclose(obs.xy[0, car], [22.5, 0.0])
    np.testing.assert_allclose(obs.xy[5, car], [25.0, 0.0])
    np.testing.assert_allclose(obs.xy[3, car, 0], 22.5 + 0.3 * SPEED)
    assert obs.present[:, car].all() and obs.types[car] == "vehicle"
    # frame 7 (step 20) has no annotations: tracks are interpolated across the gap
    assert obs.present[20, car]


def test_red_light_on_route_repeated_to_10_hz(log_path):
    s = scenes_from_openscene_log(log_path, map_provider=lambda loc: fixture_map())[0]
    assert s.traffic_light_ids == ["10"] and "10" in s.route_lane_ids
    assert s.traffic_light_red[:5, 0].all() and not s.traffic_light_red[5:, 0].any()
    assert s.traffic_light_red.shape == (41, 1)


def test_scores_the_logged_future(log_path):
    s = scenes_from_openscene_log(log_path, map_provider=lambda loc: fixture_map())[0]
    row = score_batch([s], {s.token: s.human_future})[0]
    assert row["valid"] and row["nc"] == 1.0 and row["dac"] == 1.0


def test_quaternion_and_errors(log_path, tmp_path):
    assert quaternion_yaw(np.array([1.0, 0, 0, 0])) == 0.0
    with pytest.raises(OpenSceneError, match="need the nuPlan maps"):
        scenes_from_openscene_log(log_path)
    bad = tmp_path / "bad.pkl"
    frames = [_frame(0)]
    del frames[0]["ego2global_rotation"]
    bad.write_bytes(pickle.dumps(frames))
    with pytest.raises(OpenSceneError, match=r"frame 0 .* lacks keys \['ego2global_rotation'\]"):
        read_openscene_log(bad)
    no_anns = tmp_path / "test.pkl"
    frames = [_frame(i) for i in range(14)]
    for f in frames:
        f.pop("anns")
    no_anns.write_bytes(pickle.dumps(frames))
    with pytest.raises(OpenSceneError, match="no 'anns'"):
        scenes_from_openscene_log(no_anns, map_provider=lambda loc: fixture_map())


# -- nuPlan GPKG maps (navsim-data-schema.md §4, §5) -------------------------------------------
LOCATIONS = {
    "sg-one-north": "9.17.1964",
    "us-ma-boston": "9.12.1817",
    "us-nv-las-vegas-strip": "9.15.1915",
    "us-pa-pittsburgh-hazelwood": "9.17.1937",
}


def _write_layer(pyogrio, path, layer, geoms, fields, geometry_type, append=True):
    import shapely

    names = list(fields)
    pyogrio.raw.write(
        path,
        shapely.to_wkb(np.array(geoms, dtype=object)) if geoms else None,
        [np.asarray(fields[k]) for k in names],
        names,
        layer=layer,
        driver="GPKG",
        geometry_type=geometry_type,
        crs="EPSG:32611",
        append=append,
    )


def write_fixture_maps(root):
    pyogrio = pytest.importorskip("pyogrio")
    import json

    root.mkdir(parents=True, exist_ok=True)
    (root / "nuplan-maps-v1.0.json").write_text(
        json.dumps({k: {"version": v, "layers": {}} for k, v in LOCATIONS.items()})
    )
    for loc, ver in LOCATIONS.items():
        d = root / loc / ver
        d.mkdir(parents=True)
        path = d / "map.gpkg"
        pyogrio.raw.write(
            path,
            None,
            [np.array(["projectedCoordSystem"]), np.array(["epsg:32611"])],
            ["key", "value"],
            layer="meta",
            driver="GPKG",
        )
        if loc != "us-nv-las-vegas-strip":
            _write_layer(
                pyogrio, path, "lane_connectors", [], {"fid": np.zeros(0, np.int64)}, "LineString"
            )
            continue
        i64 = lambda *v: np.array(v, dtype=np.int64)  # noqa: E731
        _write_layer(
            pyogrio,
            path,
            "lanes_polygons",
            [box(0, -1.75, 50, 1.75), box(0, 1.75, 50, 5.25), box(60, -1.75, 150, 1.75)],
            {
                "fid": i64(1, 2, 3),
                "lane_fid": i64(1, 2, 3),
                "lane_group_fid": i64(100, 100, 102),
                "lane_index": i64(1, 0, 0),
                "speed_limit_mps": np.array([10.0, 10.0, np.nan]),
                "left_boundary_fid": i64(900, 901, 902),
                "right_boundary_fid": i64(903, 904, 905),
            },
            "Polygon",
        )
        _write_layer(
            pyogrio,
            path,
            "lane_connectors",
            [LineString([(50, 0), (60, 0)])],
            {
                "fid": i64(10),
                "exit_lane_fid": i64(1),
                "entry_lane_fid": i64(3),
                "lane_group_connector_fid": i64(101),
                "speed_limit_mps": np.array([8.0]),
                "traffic_light_stop_line_fids": np.array(["400"], dtype=object),
                "intersection_fid": i64(300),
            },
            "LineString",
        )
        _write_layer(
            pyogrio,
            path,
            "gen_lane_connectors_scaled_width_polygons",
            [box(50, -1.75, 60, 1.75)],
            {
                "fid": i64(20),
                "lane_connector_fid": i64(10),
                "left_boundary_fid": i64(906),
                "right_boundary_fid": i64(907),
            },
            "Polygon",
        )
        _write_layer(
            pyogrio,
            path,
            "baseline_paths",
            [
                LineString([(0, 0), (50, 0)]),
                LineString([(0, 3.5), (50, 3.5)]),
                LineString([(60, 0), (150, 0)]),
                LineString([(50, 0), (60, 0)]),
            ],
            {
                "fid": i64(30, 31, 32, 33),
                "lane_fid": np.array([1.0, 2.0, 3.0, np.nan]),
                "lane_connector_fid": np.array([np.nan, np.nan, np.nan, 10.0]),
            },
            "LineString",
        )
        _write_layer(
            pyogrio,
            path,
            "boundaries",
            [LineString([(0, -1.75), (50, -1.75)])],
            {"fid": i64(900)},
            "LineString",
        )
        _write_layer(
            pyogrio,
            path,
            "lane_groups_polygons",
            [box(0, -1.75, 50, 5.25), box(60, -1.75, 150, 1.75)],
            {"fid": i64(100, 102)},
            "Polygon",
        )
        _write_layer(
            pyogrio,
            path,
            "lane_group_connectors",
            [box(50, -1.75, 60, 1.75)],
            {
                "fid": i64(101),
                "from_lane_group_fid": i64(100),
                "to_lane_group_fid": i64(102),
                "intersection_fid": i64(300),
            },
            "Polygon",
        )
        _write_layer(
            pyogrio, path, "intersections", [box(50, -1.75, 60, 5.25)], {"fid": i64(300)}, "Polygon"
        )
        _write_layer(
            pyogrio,
            path,
            "stop_polygons",
            [box(49, -1.75, 50, 1.75)],
            {"fid": i64(400), "stop_polygon_type_fid": i64(2)},
            "Polygon",
        )
        for name, fid, poly in (
            ("crosswalks", 500, box(62, -1.75, 64, 1.75)),
            ("walkways", 501, box(0, -4, 50, -2)),
            ("carpark_areas", 502, box(0, -12, 20, -5)),
            ("road_segments", 503, box(0, -1.75, 50, 5.25)),
            ("generic_drivable_areas", 504, box(150, -5, 160, 5)),
        ):
            _write_layer(pyogrio, path, name, [poly], {"fid": i64(fid)}, "Polygon")
    return root


@pytest.mark.slow
def test_nuplan_gpkg_map_and_scoring(tmp_path, log_path):
    from navsim_adapter.openscene import nuplan_map_provider

    provider = nuplan_map_provider(write_fixture_maps(tmp_path / "maps"))
    m = provider("las_vegas")  # NAVSIM's rename to us-nv-las-vegas-strip
    assert sorted(m.ids("LANE")) == ["1", "2", "3"] and m.ids("LANE_CONNECTOR") == ["10"]
    assert m.successors["1"] == ["10"] and m.successors["10"] == ["3"]  # lane 1 -> 10 -> 3
    assert m.children("101") == ["10"] and m.parents["3"] == "102"
    assert m.speed_limits["10"] == 8.0 and "3" not in m.speed_limits  # NULL speed limit
    assert m.ids("CARPARK_AREA") == ["502"] and m.ids("INTERSECTION") == ["300"]
    scenes = scenes_from_openscene_log(log_path, map_provider=provider)
    s = scenes[0].validate()
    assert s.route_lane_ids == ["1", "2", "10", "3"]
    assert "10" in s.route_lane_ids and s.traffic_light_red[0, s.traffic_light_ids.index("10")]
    row = score_batch([s], {s.token: s.human_future})[0]
    assert row["valid"] and row["dac"] == 1.0 and row["nc"] == 1.0
