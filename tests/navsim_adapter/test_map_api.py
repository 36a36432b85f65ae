import pytest
from shapely.geometry import box

from navsim_adapter.map_api import (
    DRIVABLE_BIT,
    LANE_BIT,
    DrivableMap,
    MapAPI,
    MapError,
    MapLayer,
)
from navsim_adapter.testing import straight_map


def test_layers_ids_and_queries():
    m = straight_map()
    assert m.ids("LANE") == ["lane_0", "lane_1"]
    assert m.ids_at(5.0, 3.5, MapLayer.LANE) == ["lane_1"]
    assert m.ids_at(5.0, 1.75, MapLayer.LANE) == []  # on the shared edge: strict containment
    assert m.children("rb_0") == ["lane_0", "lane_1"]
    assert m.proximal_ids(1000.0, 0.0, 100.0, "ROADBLOCK") == []
    assert m.get_polygon("nope", "LANE") is None


def test_drivable_map_rows_follow_navsim():
    m = straight_map()
    d = DrivableMap(m, 0.0, 0.0)
    assert d.ids.tolist() == ["rb_0", "lane_0", "lane_1"]
    # Row bits: the roadblock is drivable, the lanes are lanes; lane rows found by their id.
    assert d.index.code[d.rows].tolist() == [DRIVABLE_BIT, LANE_BIT, LANE_BIT]
    assert d.index.lane_rows == {"lane_0": [1], "lane_1": [2]}
    far = DrivableMap(m, 1000.0, 0.0)  # the roadblock ends at x = 400: nothing within 100 m
    assert len(far) == 0


def test_round_trip_and_errors():
    m = straight_map()
    back = MapAPI.from_dict(m.to_dict())
    assert back.ids("LANE") == m.ids("LANE") and back.parents == m.parents
    assert back.get_polygon("lane_0", "LANE").equals(m.get_polygon("lane_0", "LANE"))
    with pytest.raises(MapError, match="unknown map layer 'ROADS'"):
        MapAPI("x", {"ROADS": {"1": box(0, 0, 1, 1)}})
    with pytest.raises(MapError, match="not Polygons"):
        MapAPI("x", {"LANE": {"1": "oops"}})
