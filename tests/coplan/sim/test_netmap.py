"""coplan.sim.netmap: SUMO network -> V2X-Seq HD map."""
from __future__ import annotations

import subprocess

import numpy as np
import pytest

sumolib = pytest.importorskip("sumolib")
pytest.importorskip("coplan.data.hdmap", reason="coplan.data.hdmap (the HD-map types) is not importable yet")

from coplan.data.hdmap import read_hdmap  # noqa: E402
from coplan.errors import ConfigError  # noqa: E402
from coplan.geometry import point_segment_distance  # noqa: E402
from coplan.sim.netmap import net_to_hdmap, offset_polyline, write_net_hdmap  # noqa: E402
from coplan.sim.networks import NETWORKS, build_network, find_sumo_binary  # noqa: E402
from coplan.types import LaneType, TurnDirection  # noqa: E402


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("nets")
    return {name: build_network(spec, out) for name, spec in NETWORKS.items()}


@pytest.fixture(scope="module")
def maps(built):
    return {name: net_to_hdmap(f.net_path, buildings=f.buildings_path) for name, f in built.items()}


@pytest.mark.parametrize("name", list(NETWORKS))
def test_netmap_lanes_connected(maps, name):
    hdmap = maps[name]
    lanes = hdmap.lanes
    assert hdmap.dangling_references == 0
    for lane in lanes.values():
        for s in lane.successors:
            assert lane.id in lanes[s].predecessors, (lane.id, s)
        for p in lane.predecessors:
            assert lane.id in lanes[p].successors, (p, lane.id)
        # a successor starts where its predecessor ends
        for s in lane.successors:
            assert np.linalg.norm(lanes[s].centerline[0] - lane.centerline[-1]) < 0.05
    internal = [l for l in lanes.values() if l.id.startswith(":")]
    assert internal and all(l.predecessors and l.successors for l in internal)
    assert all(l.is_intersection == (l.id.startswith(":C_")) for l in lanes.values())


def test_netmap_turn_directions(maps):
    lanes = maps["signalised_4way"].lanes
    at_c = [l for l in lanes.values() if l.is_intersection]
    dirs = {(l.turn_direction, l.lane_type) for l in at_c}
    for d in (TurnDirection.LEFT, TurnDirection.RIGHT, TurnDirection.NONE):
        assert (d, LaneType.CITY_DRIVING) in dirs
    assert all(l.turn_direction != TurnDirection.UTURN for l in at_c)
    assert all(l.turn_direction == TurnDirection.NONE for l in lanes.values() if not l.id.startswith(":"))
    # the turn bay (leftmost lane of E_in) leads into left-turning junction lanes only
    bay = lanes["E_in_4"]
    assert bay.successors and all(lanes[s].turn_direction == TurnDirection.LEFT for s in bay.successors)
    # left turns bend left: from the bay's heading to the exit lane's heading is +90 deg
    lane = lanes[bay.successors[0]]
    while lane.id.startswith(":"):
        lane = lanes[lane.successors[0]]
    assert lane.id.startswith("S_out")
    h0 = np.arctan2(*(bay.centerline[-1] - bay.centerline[-2])[::-1])
    h1 = np.arctan2(*(lane.centerline[1] - lane.centerline[0])[::-1])
    assert np.isclose(np.angle(np.exp(1j * (h1 - h0))), np.pi / 2, atol=1e-6)


@pytest.mark.parametrize("name", list(NETWORKS))
def test_netmap_boundaries_are_half_width_from_centerline(maps, built, name):
    net = sumolib.net.readNet(str(built[name].net_path), withInternal=True)
    for lane in maps[name].lanes.values():
        half = net.getLane(lane.id).getWidth() / 2
        c = lane.centerline
        assert lane.left_boundary.shape == c.shape == lane.right_boundary.shape
        for side, boundary in ((1.0, lane.left_boundary), (-1.0, lane.right_boundary)):
            d = point_segment_distance(boundary, c[None])[:, 0]
            # exact on straight pieces; a mitred joint sits a few cm further out
            np.testing.assert_allclose(d, half, atol=0.1, err_msg=lane.id)
            # on the correct side of the driving direction
            t = np.diff(c, axis=0)
            r = boundary[:-1] - c[:-1]
            assert np.all(side * (t[:, 0] * r[:, 1] - t[:, 1] * r[:, 0]) > 0), lane.id
        if c.shape[0] == 2:  # straight lanes: exactly half a width
            np.testing.assert_allclose(np.linalg.norm(lane.left_boundary - c, axis=1), half, atol=1e-6)


def test_offset_polyline_is_exact_on_a_right_angle():
    pts = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    left = offset_polyline(pts, 1.0)
    np.testing.assert_allclose(left, [[0, 1], [9, 1], [9, 10]], atol=1e-12)
    right = offset_polyline(pts, -1.0)
    np.testing.assert_allclose(right, [[0, -1], [11, -1], [11, 10]], atol=1e-12)


@pytest.mark.parametrize("name", list(NETWORKS))
def test_netmap_has_stoplines_crosswalks_junction(maps, name):
    hdmap, spec = maps[name], NETWORKS[name]
    assert list(hdmap.junctions) == ["C"]
    junction = hdmap.junctions["C"]
    assert junction.shape[0] >= 4
    assert np.abs(junction.mean(axis=0) - [spec.x0, spec.y0]).max() < 5.0
    assert len(hdmap.crosswalks) == len(spec.arms)
    for poly in hdmap.crosswalks.values():
        assert poly.shape == (4, 2)
        sides = np.linalg.norm(np.diff(np.vstack([poly, poly[:1]]), axis=0), axis=1)
        assert np.isclose(sides[1], spec.crossing_width, atol=1e-6)
    # one stop line per vehicle lane entering C, across its end, one lane wide
    entering = [l for l in hdmap.lanes.values() if not l.id.startswith(":")
                and any(hdmap.lanes[s].is_intersection for s in l.successors)]
    assert sorted(hdmap.stop_lines) == sorted(f"stop_{l.id}" for l in entering)
    for lane in entering:
        seg = hdmap.stop_lines[f"stop_{lane.id}"]
        assert seg.shape == (2, 2)
        np.testing.assert_allclose(seg.mean(axis=0), lane.centerline[-1], atol=1e-6)
        np.testing.assert_allclose(seg, [lane.left_boundary[-1], lane.right_boundary[-1]], atol=1e-6)
    # no stop line where the turn bay opens
    assert not any("approach" in k for k in hdmap.stop_lines)


def test_netmap_lane_types_and_skipped_lanes(maps):
    lanes = maps["signalised_4way"].lanes
    assert "E_in_0" not in lanes and "E_out_0" not in lanes  # sidewalks
    assert not any("_c" in k or "_w" in k for k in lanes if k.startswith(":C"))  # crossings, walking areas
    assert lanes["E_in_1"].lane_type == LaneType.BIKING
    assert lanes["E_in_2"].lane_type == LaneType.CITY_DRIVING
    assert any(l.lane_type == LaneType.BIKING and l.is_intersection for l in lanes.values())
    assert all(l.lane_type == LaneType.CITY_DRIVING for l in maps["priority_4way"].lanes.values())


def test_netmap_neighbours_and_traffic_control(maps):
    lanes = maps["signalised_4way"].lanes
    # SUMO index 0 is rightmost; the bicycle lane is not a neighbour of the car lanes
    assert (lanes["E_in_2"].r_neighbor_id, lanes["E_in_2"].l_neighbor_id) == (None, "E_in_3")
    assert (lanes["E_in_3"].r_neighbor_id, lanes["E_in_3"].l_neighbor_id) == ("E_in_2", "E_in_4")
    assert (lanes["E_in_4"].r_neighbor_id, lanes["E_in_4"].l_neighbor_id) == ("E_in_3", None)
    assert all(l.l_neighbor_id is None and l.r_neighbor_id is None
               for l in lanes.values() if l.id.startswith(":"))
    assert all(lanes[f"E_in_{k}"].has_traffic_control for k in range(1, 5))
    assert not lanes["E_approach_2"].has_traffic_control and not lanes["E_out_2"].has_traffic_control
    assert all(l.has_traffic_control for l in lanes.values() if l.is_intersection)
    assert not any(l.has_traffic_control for l in maps["priority_4way"].lanes.values())


def test_netmap_map_frame_is_the_net_frame(maps, built):
    lane = maps["priority_4way"].lanes["E_in_1"]
    net = sumolib.net.readNet(str(built["priority_4way"].net_path))
    np.testing.assert_array_equal(lane.centerline, np.asarray(net.getLane("E_in_1").getShape()))
    assert 4e5 < lane.centerline[0, 0] < 5e5 and 4.7e6 < lane.centerline[0, 1] < 4.8e6


@pytest.mark.parametrize("name", list(NETWORKS))
def test_netmap_round_trips_through_hdmap_json(maps, built, tmp_path, name):
    path = tmp_path / f"{name}.json"
    written = write_net_hdmap(built[name].net_path, path)
    assert written.equals(maps[name])
    back = read_hdmap(path)
    assert back.equals(maps[name])
    assert set(back.lanes) == set(maps[name].lanes)


def test_netmap_drops_degenerate_lanes_and_links_around_them(tmp_path):
    # a split without a lane change makes netconvert emit 0.1 m internal lanes whose
    # shape is a single repeated point
    (tmp_path / "d.nod.xml").write_text(
        '<nodes><node id="a" x="0" y="0"/><node id="b" x="200" y="0"/></nodes>')
    (tmp_path / "d.edg.xml").write_text(
        '<edges><edge id="ab" from="a" to="b" numLanes="2"><split pos="100" lanes="0 1"/></edge></edges>')
    subprocess.run([str(find_sumo_binary("netconvert")), "-n", "d.nod.xml", "-e", "d.edg.xml",
                    "-o", "d.net.xml", "--no-turnarounds"], cwd=tmp_path, check=True, capture_output=True)
    hdmap = net_to_hdmap(tmp_path / "d.net.xml")
    assert set(hdmap.lanes) == {"ab_0", "ab_1", "ab.100_0", "ab.100_1"}
    assert hdmap.lanes["ab_0"].successors == ("ab.100_0",)
    assert hdmap.lanes["ab.100_1"].predecessors == ("ab_1",)
    assert hdmap.junctions == {} and hdmap.stop_lines == {}


def test_netmap_rejects_what_is_not_a_net(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        net_to_hdmap(tmp_path / "missing.net.xml")
    bad = tmp_path / "bad.net.xml"
    bad.write_text("<net><edge id='x'")
    with pytest.raises(ConfigError, match="bad.net.xml"):
        net_to_hdmap(bad)


def test_netmap_rejects_buildings_of_another_frame(built):
    files = built["priority_4way"]
    spec = NETWORKS["priority_4way"]
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])  # not offset
    with pytest.raises(ConfigError, match="another coordinate frame"):
        net_to_hdmap(files.net_path, buildings=[square])
    net_to_hdmap(files.net_path, buildings=[square + [spec.x0 + 30, spec.y0 + 30]])


_TINY_OSM = """<?xml version="1.0" encoding="UTF-8"?>
<osm version="0.6">
 <bounds minlat="39.780" minlon="116.500" maxlat="39.790" maxlon="116.510"/>
 <node id="1" lat="39.7850" lon="116.5050"/>
 <node id="2" lat="39.7850" lon="116.5000"/>
 <node id="3" lat="39.7850" lon="116.5100"/>
 <node id="4" lat="39.7800" lon="116.5050"/>
 <node id="5" lat="39.7900" lon="116.5050"/>
 <way id="100"><nd ref="2"/><nd ref="1"/><nd ref="3"/><tag k="highway" v="secondary"/><tag k="lanes" v="4"/></way>
 <way id="101"><nd ref="4"/><nd ref="1"/><nd ref="5"/><tag k="highway" v="residential"/></way>
</osm>
"""


def test_netmap_converts_an_osm_import(tmp_path):
    # the import recipe of the coplan.sim.networks docstring, on a two-road crossing
    (tmp_path / "map.osm").write_text(_TINY_OSM)
    subprocess.run([str(find_sumo_binary("netconvert")), "--osm-files", "map.osm", "-o", "map.net.xml",
                    "--sidewalks.guess", "--crossings.guess", "--tls.guess", "--geometry.remove",
                    "--junctions.join", "--no-turnarounds", "--offset.disable-normalization"],
                   cwd=tmp_path, check=True, capture_output=True)
    hdmap = net_to_hdmap(tmp_path / "map.net.xml")
    hdmap.validate()
    assert hdmap.dangling_references == 0
    assert len(hdmap.junctions) == 1 and hdmap.stop_lines
    turns = {l.turn_direction for l in hdmap.lanes.values() if l.is_intersection}
    assert {TurnDirection.LEFT, TurnDirection.RIGHT, TurnDirection.NONE} <= turns
    x, y = next(iter(hdmap.lanes.values())).centerline[0]
    assert 4e5 < x < 5e5 and 4.4e6 < y < 4.41e6  # UTM zone 50 (Beijing), not normalised
