"""coplan.sim.networks: parametrised SUMO intersections, presets, cache, resolve, buildings."""
from __future__ import annotations

import dataclasses
import math
import sys

import numpy as np
import pytest

sumolib = pytest.importorskip("sumolib")

from coplan.errors import ConfigError, CoplanError  # noqa: E402
from coplan.geometry import points_in_polygon  # noqa: E402
from coplan.sim import networks  # noqa: E402
from coplan.sim.networks import (NETWORKS, IntersectionSpec, NetworkFiles,  # noqa: E402
                                 build_network, load_buildings, resolve_network)


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("nets")


@pytest.fixture(scope="module")
def built(out_dir) -> dict[str, NetworkFiles]:
    return {name: build_network(spec, out_dir) for name, spec in NETWORKS.items()}


@pytest.fixture(scope="module")
def nets(built):
    return {name: sumolib.net.readNet(str(f.net_path), withInternal=True, withPedestrianConnections=True)
            for name, f in built.items()}


def _road_lanes(edge):
    return [lane for lane in edge.getLanes() if "pedestrian" not in lane.getPermissions()
            and "passenger" in lane.getPermissions()]


def _distance_to_line(point, shape) -> float:
    a, b = np.asarray(shape[0], dtype=float), np.asarray(shape[-1], dtype=float)
    u = (b - a) / np.linalg.norm(b - a)
    r = np.asarray(point, dtype=float) - a
    return float(abs(u[0] * r[1] - u[1] * r[0]))


def _normal_edges_at(node, incoming: bool):
    edges = node.getIncoming() if incoming else node.getOutgoing()
    return [e for e in edges if e.getFunction() == ""]


def test_presets_cover_the_three_kinds():
    assert set(NETWORKS) == {"signalised_4way", "t_junction", "priority_4way"}
    assert all(spec.kind == name for name, spec in NETWORKS.items())
    assert abs(NETWORKS["signalised_4way"].x0 - 4.26e5) < 1e5 and abs(NETWORKS["signalised_4way"].y0 - 4.736e6) < 1e5


def test_signalised_4way_has_left_turn_lanes_and_tls(nets):
    net = nets["signalised_4way"]
    spec = NETWORKS["signalised_4way"]
    centre = net.getNode("C")
    assert centre.getType() == "traffic_light"
    assert [tls.getID() for tls in net.getTrafficLights()] == ["C"]
    for arm in "ENWS":
        road = _road_lanes(net.getEdge(f"{arm}_in"))
        assert len(road) == spec.lanes + 1  # through lanes + the turn bay
        bay, through = road[-1], road[:-1]
        assert {c.getDirection() for c in bay.getOutgoing()} == {"l"}
        for lane in through:
            assert "l" not in {c.getDirection() for c in lane.getOutgoing()}
            assert "s" in {c.getDirection() for c in lane.getOutgoing()}
        # every movement into the junction is signal-controlled
        assert all(c.getTLSID() == "C" for lane in road for c in lane.getOutgoing())
        # the approach upstream of the bay has the through lanes only, lined up with them
        approach = _road_lanes(net.getEdge(f"{arm}_approach"))
        assert len(approach) == spec.lanes
        for up, down in zip(approach, through):
            assert _distance_to_line(up.getShape()[-1], down.getShape()) < 0.01
    all_dirs = {c.getDirection() for e in _normal_edges_at(centre, True) for l in e.getLanes()
                for c in l.getOutgoing()}
    assert "t" not in all_dirs  # no U-turns


def test_t_junction_has_three_arms(nets):
    net = nets["t_junction"]
    centre = net.getNode("C")
    incoming = {e.getID() for e in _normal_edges_at(centre, True)}
    outgoing = {e.getID() for e in _normal_edges_at(centre, False)}
    assert incoming == {"E_in", "W_in", "S_in"}
    assert outgoing == {"E_out", "W_out", "S_out"}
    assert not net.hasEdge("N_in") and not net.hasEdge("N_out")
    stem_dirs = {c.getDirection() for l in _road_lanes(net.getEdge("S_in")) for c in l.getOutgoing()}
    assert stem_dirs == {"l", "r"}
    assert centre.getType() == "priority"


def test_priority_4way_has_no_traffic_light(nets):
    net = nets["priority_4way"]
    centre = net.getNode("C")
    assert centre.getType() == "priority"
    assert list(net.getTrafficLights()) == []
    links = {(l.getEdge().getID(), c.getDirection()): c.getState()
             for e in _normal_edges_at(centre, True) for l in _road_lanes(e) for c in l.getOutgoing()}
    # the east-west road is major: its straight movements have right of way ...
    assert links[("E_in", "s")] == "M" and links[("W_in", "s")] == "M"
    # ... the north-south road yields
    assert links[("N_in", "s")] == "m" and links[("S_in", "s")] == "m"
    assert all(c.getTLSID() == "" for e in _normal_edges_at(centre, True) for l in e.getLanes()
               for c in l.getOutgoing())


@pytest.mark.parametrize("name", list(NETWORKS))
def test_networks_have_crossings_and_sidewalks(nets, name):
    net, spec = nets[name], NETWORKS[name]
    crossings = [e for e in net.getEdges(withInternal=True) if e.getFunction() == "crossing"]
    assert len(crossings) == len(spec.arms)
    assert all(e.getToNode().getID() == "C" for e in crossings)
    assert all(abs(e.getLanes()[0].getWidth() - spec.crossing_width) < 1e-6 for e in crossings)
    walkingareas = [e for e in net.getEdges(withInternal=True) if e.getFunction() == "walkingarea"]
    assert any(e.getToNode().getID() == "C" for e in walkingareas)
    for edge in net.getEdges(withInternal=False):
        sidewalk = edge.getLanes()[0]
        assert sidewalk.getPermissions() == {"pedestrian"}, edge.getID()
        assert abs(sidewalk.getWidth() - spec.sidewalk_width) < 1e-6
        # pedestrians stay off the road lanes
        assert all("pedestrian" not in l.getPermissions() for l in edge.getLanes()[1:])
    if spec.bike_lane_width > 0:
        bike = net.getEdge("E_in").getLanes()[1]
        assert bike.getPermissions() == {"bicycle"}


def _occupied_points(net) -> np.ndarray:
    """Points on and at the borders of every lane (roads, sidewalks, crossings, walking
    areas, internal lanes) plus the junction outlines, ~1 m apart."""
    pts = []
    for edge in net.getEdges(withInternal=True):
        for lane in edge.getLanes():
            shape = np.asarray(lane.getShape(), dtype=float)
            if edge.getFunction() == "walkingarea":
                pts.append(shape)
                continue
            if shape.shape[0] < 2 or np.allclose(shape[0], shape[-1]):
                continue
            length = np.linalg.norm(np.diff(shape, axis=0), axis=1).sum()
            s = np.linspace(0, 1, max(2, int(length) + 1))
            cum = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(shape, axis=0), axis=1))]) / length
            c = np.stack([np.interp(s, cum, shape[:, 0]), np.interp(s, cum, shape[:, 1])], axis=1)
            d = np.gradient(c, axis=0)
            n = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.linalg.norm(d, axis=1, keepdims=True)
            half = lane.getWidth() / 2
            pts += [c, c + half * n, c - half * n]
    for node in net.getNodes():
        if node.getShape():
            pts.append(np.asarray(node.getShape(), dtype=float))
    return np.concatenate(pts)


@pytest.mark.parametrize("name", list(NETWORKS))
def test_buildings_at_corners_outside_roads(built, nets, name):
    spec = NETWORKS[name]
    buildings = load_buildings(built[name].buildings_path)
    assert len(buildings) == (3 if spec.kind == "t_junction" else 4)
    occupied = _occupied_points(nets[name])
    centre = np.array([spec.x0, spec.y0])
    quadrants = set()
    for b in buildings:
        assert b.shape == (4, 2) and b.dtype == np.float64
        assert not points_in_polygon(occupied, b).any()
        # near the junction, within setback + size + road width of the centre
        rel = b.mean(axis=0) - centre
        assert np.abs(rel).max() < 60.0
        quadrants.add((np.sign(rel[0]), np.sign(rel[1])))
    if spec.kind != "t_junction":
        assert quadrants == {(1, 1), (-1, 1), (-1, -1), (1, -1)}
    else:  # the two corners beside the stem, and the block across from it
        assert {(1.0, -1.0), (-1.0, -1.0)} <= quadrants


def test_build_is_deterministic(built, tmp_path):
    spec = NETWORKS["t_junction"]
    again = build_network(spec, tmp_path)
    first = built["t_junction"]
    assert again.net_path.read_bytes() == first.net_path.read_bytes()
    assert again.buildings_path.read_bytes() == first.buildings_path.read_bytes()
    assert b"generated on" not in again.net_path.read_bytes()[:2000]
    # cached: a second call reuses the files, a missing file triggers a rebuild
    mtime = again.net_path.stat().st_mtime_ns
    assert build_network(spec, tmp_path) == again
    assert again.net_path.stat().st_mtime_ns == mtime
    again.buildings_path.unlink()
    rebuilt = build_network(spec, tmp_path)
    assert rebuilt.buildings_path.is_file()
    assert rebuilt.net_path.read_bytes() == first.net_path.read_bytes()


def test_spec_change_gives_a_new_cache_entry(built, out_dir):
    wider = dataclasses.replace(NETWORKS["priority_4way"], lane_width=3.2)
    assert wider.fingerprint() != NETWORKS["priority_4way"].fingerprint()
    files = build_network(wider, out_dir)
    assert files.net_path != built["priority_4way"].net_path
    net = sumolib.net.readNet(str(files.net_path))
    assert abs(net.getEdge("E_in").getLanes()[1].getWidth() - 3.2) < 1e-6


def test_resolve_network_accepts_presets_and_net_paths(built, out_dir, tmp_path):
    assert resolve_network("priority_4way", out_dir) == built["priority_4way"]
    net_copy = tmp_path / "map.net.xml"
    net_copy.write_bytes(built["priority_4way"].net_path.read_bytes())
    files = resolve_network(str(net_copy), out_dir)
    assert files.net_path == net_copy and files.spec is None and files.buildings_path is None
    poly = tmp_path / "map.poly.xml"
    poly.write_bytes(built["priority_4way"].buildings_path.read_bytes())
    assert resolve_network(net_copy, out_dir).buildings_path == poly


def test_unknown_network_name_lists_presets(tmp_path):
    with pytest.raises(ConfigError, match=r"'roundabout'.*signalised_4way, t_junction, priority_4way"):
        resolve_network("roundabout", tmp_path)
    with pytest.raises(ConfigError, match=r"missing\.net\.xml.*signalised_4way"):
        resolve_network(str(tmp_path / "missing.net.xml"), tmp_path)
    not_a_net = tmp_path / "routes.xml"
    not_a_net.write_text("<routes><vType id='car'/></routes>")
    with pytest.raises(ConfigError, match=r"not a SUMO network.*'routes'"):
        resolve_network(not_a_net, tmp_path)
    garbage = tmp_path / "garbage.net.xml"
    garbage.write_text("this is not xml")
    with pytest.raises(ConfigError, match="not a SUMO network"):
        resolve_network(garbage, tmp_path)


@pytest.mark.parametrize("field, value", [
    ("kind", "roundabout"),
    ("lanes", 0),
    ("lanes", 2.0),
    ("arm_length", -5.0),
    ("arm_length", 40.0),  # too short for the junction and the turn bay
    ("speed_limit", math.nan),
    ("lane_width", True),
    ("sidewalk_width", 0.2),
    ("building_size", 0.0),
    ("left_turn_lane", "yes"),
    ("signalised", False),  # a signalised_4way is always signalised
])
def test_invalid_spec_field_named(field, value):
    kwargs = {"kind": "signalised_4way", field: value}
    with pytest.raises(ConfigError, match=rf"IntersectionSpec\.{field}"):
        IntersectionSpec(**kwargs)


def test_crossings_need_sidewalks():
    with pytest.raises(ConfigError, match=r"IntersectionSpec\.crossings"):
        IntersectionSpec(kind="priority_4way", sidewalk_width=0.0, crossings=True)
    IntersectionSpec(kind="priority_4way", sidewalk_width=0.0, crossings=False)


def test_t_junction_may_be_signalised(tmp_path):
    spec = IntersectionSpec(kind="t_junction", lanes=1, signalised=True, arm_length=80.0)
    net = sumolib.net.readNet(str(build_network(spec, tmp_path).net_path))
    assert net.getNode("C").getType() == "traffic_light"


def test_build_network_rejects_non_spec(tmp_path):
    with pytest.raises(ConfigError, match="IntersectionSpec"):
        build_network("signalised_4way", tmp_path)


def test_missing_sumo_names_the_package(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "sumo", None)  # import sumo -> ImportError
    monkeypatch.delenv("SUMO_HOME", raising=False)
    monkeypatch.setattr(sys, "executable", str(tmp_path / "python"))
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(CoplanError, match="pip install eclipse-sumo"):
        networks.find_sumo_binary("netconvert")


def test_load_buildings_reads_polygon_files(tmp_path):
    poly = tmp_path / "b.poly.xml"
    poly.write_text('<additional><poly id="a" shape="0,0 4,0 4,3 0,3 0,0"/>'
                    '<poly id="line" shape="0,0 1,1"/><poly id="b" shape="10,10,0 12,10,0 11,12,0"/>'
                    '</additional>')
    a, b = load_buildings(poly)
    np.testing.assert_array_equal(a, [[0, 0], [4, 0], [4, 3], [0, 3]])
    np.testing.assert_array_equal(b, [[10, 10], [12, 10], [11, 12]])
    with pytest.raises(ConfigError, match="does not exist"):
        load_buildings(tmp_path / "nope.xml")
    (tmp_path / "geo.xml").write_text('<additional><poly id="g" geo="1" shape="1,2 3,4 5,6"/></additional>')
    with pytest.raises(ConfigError, match="geo"):
        load_buildings(tmp_path / "geo.xml")


def test_network_coordinates_are_utm_like(nets):
    net = nets["signalised_4way"]
    assert net.getLocationOffset() == [0.0, 0.0]
    x, y = net.getNode("C").getCoord()
    assert (x, y) == (NETWORKS["signalised_4way"].x0, NETWORKS["signalised_4way"].y0)


def test_bay_node_internal_lanes_keep_through_lanes_straight(nets):
    net = nets["signalised_4way"]
    # the through lanes cross the bay opening without a lateral jog
    for lane in _road_lanes(net.getEdge("E_approach")):
        via = [c.getViaLaneID() for c in lane.getOutgoing()]
        straight = [net.getLane(v) for v in via if v and len(net.getLane(v).getShape()) == 2]
        assert straight, lane.getID()
        ys = {round(p[1], 2) for p in straight[0].getShape()}
        assert len(ys) == 1
