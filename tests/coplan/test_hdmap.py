"""Tests of coplan.data.hdmap: point parsing, HD-map JSON reading / writing, HDMap checks."""
from __future__ import annotations

import copy
import dataclasses
import json
import logging
import re
from pathlib import Path

import numpy as np
import pytest

from coplan.data.hdmap import HDMap, Lane, parse_point, read_hdmap, write_hdmap
from coplan.errors import MapError
from coplan.types import LaneType, TurnDirection

X0, Y0 = 400000.0, 4700000.0  # [m] map origin of the test maps


def _pts(n: int, dx: float = 1.0, y: float = 0.0) -> list[str]:
    return [f"({X0 + dx * i!r}, {Y0 + y!r})" for i in range(n)]


def _lane(**over) -> dict:
    lane = {"has_traffic_control": True, "lane_type": "CITY_DRIVING", "turn_direction": "NONE",
            "is_intersection": False, "l_neighbor_id": "None", "r_neighbor_id": "None",
            "predecessors": [], "successors": [], "centerline": _pts(4),
            "left_boundary": _pts(4, y=1.75), "right_boundary": _pts(4, y=-1.75)}
    lane.update(over)
    return lane


def _doc() -> dict:
    return {
        "LANE": {
            "a": _lane(successors=["b"], r_neighbor_id="c"),
            "b": _lane(predecessors=["a", "outside_1"], turn_direction="LEFT", is_intersection=True,
                       centerline=_pts(6, dx=0.5)),
            "c": _lane(l_neighbor_id="a", lane_type="BIKING", has_traffic_control=False),
        },
        "STOPLINE": {"s1": {"centerline": ["(400000.0, 4700002.0)", "(400003.0, 4700002.0)"]}},
        "CROSSWALK": {"w1": {"polygon": ["(400010.0, 4700010.0)", "(400012.0, 4700010.0)",
                                         "(400012.0, 4700014.0)", "(400010.0, 4700014.0)"]}},
        "JUNCTION": {"j1": {"polygon": ["(399990.0, 4699990.0)", "(400030.0, 4699990.0)",
                                        "(400030.0, 4700030.0)"]}},
    }


def _write(tmp_path: Path, doc, name: str = "yizhuang_hdmap4.json") -> Path:
    path = tmp_path / name
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc, indent=1))
    return path


# ---------------------------------------------------------------------------- points
@pytest.mark.parametrize("text, expected", [
    ("(1.5, 2.5)", (1.5, 2.5)),
    ("(1.5,2.5)", (1.5, 2.5)),
    (" ( 1.5e5 , -2 ) ", (150000.0, -2.0)),
    ("(400000.123456789, 4700000.987654321, 12.5)", (400000.123456789, 4700000.987654321)),
    ("(-0.0, +3.)", (-0.0, 3.0)),
    ("(.5,\t1E-3)", (0.5, 0.001)),
    ([1.5, 2], (1.5, 2.0)),
    ([1, 2, 3], (1.0, 2.0)),
    ((4.0, 5.0), (4.0, 5.0)),
])
def test_point_parse_variants(text, expected):
    assert parse_point(text) == expected


@pytest.mark.parametrize("bad", ["", "1.5, 2.5", "(1.5)", "(1.5, 2.5", "(a, b)", "(1, 2, 3, 4)", "(1_0, 2)",
                                 "[1, 2]", "(1, 2) x", [1], [1, 2, 3, 4], [True, 2], ["1", "2"], None, 3.5,
                                 {"x": 1}])
def test_point_parse_rejects_with_file_and_field(bad):
    with pytest.raises(MapError, match=r"m\.json, field 'LANE/7/centerline\[3\]': bad point"):
        parse_point(bad, path="m.json", field="LANE/7/centerline[3]")


@pytest.mark.parametrize("bad", ["(nan, 1)", "(1, inf)", "(1e999, 1)", [float("nan"), 1.0], [1.0, float("inf")]])
def test_point_parse_rejects_non_finite(bad):
    with pytest.raises(MapError, match=r"non-finite"):
        parse_point(bad, path="m.json", field="f")


# ------------------------------------------------------------------------------ read
def test_read_map_fields_and_shapes(tmp_path):
    m = read_hdmap(_write(tmp_path, _doc()))
    assert set(m.lanes) == {"a", "b", "c"}
    a, b, c = m.lanes["a"], m.lanes["b"], m.lanes["c"]
    assert a.centerline.shape == (4, 2) and a.centerline.dtype == np.float64
    assert b.centerline.shape == (6, 2)
    np.testing.assert_array_equal(a.left_boundary[:, 1], Y0 + 1.75)
    assert a.successors == ("b",) and a.predecessors == () and a.r_neighbor_id == "c" and a.l_neighbor_id is None
    assert b.turn_direction is TurnDirection.LEFT and b.is_intersection is True
    assert c.lane_type is LaneType.BIKING and c.has_traffic_control is False
    assert m.stop_lines["s1"].shape == (2, 2)
    assert m.crosswalks["w1"].shape == (4, 2) and m.junctions["j1"].shape == (3, 2)
    assert m.source == tmp_path / "yizhuang_hdmap4.json"


def test_read_map_with_only_lanes(tmp_path):
    m = read_hdmap(_write(tmp_path, {"LANE": {"a": _lane()}}))
    assert m.stop_lines == {} and m.crosswalks == {} and m.junctions == {}


def test_booleans_may_be_strings(tmp_path):
    doc = {"LANE": {"a": _lane(has_traffic_control="True", is_intersection="false")}}
    lane = read_hdmap(_write(tmp_path, doc)).lanes["a"]
    assert lane.has_traffic_control is True and lane.is_intersection is False


def test_bad_boolean_rejected(tmp_path):
    doc = {"LANE": {"a": _lane(is_intersection="yes")}}
    with pytest.raises(MapError, match=r"field 'LANE/a/is_intersection': expected a boolean.*'yes'"):
        read_hdmap(_write(tmp_path, doc))


@pytest.mark.parametrize("missing", ["None", None, "", "none"])
def test_missing_neighbor_variants(tmp_path, missing):
    doc = {"LANE": {"a": _lane(l_neighbor_id=missing, r_neighbor_id=missing)}}
    lane = read_hdmap(_write(tmp_path, doc)).lanes["a"]
    assert lane.l_neighbor_id is None and lane.r_neighbor_id is None


def test_integer_ids_become_strings(tmp_path):
    doc = {"LANE": {"5": _lane(successors=[6], l_neighbor_id=7)}}
    lane = read_hdmap(_write(tmp_path, doc)).lanes["5"]
    assert lane.successors == ("6",) and lane.l_neighbor_id == "7"


def test_unknown_lane_type_lists_allowed(tmp_path):
    doc = {"LANE": {"a": _lane(lane_type="HIGHWAY")}}
    with pytest.raises(MapError, match=r"field 'LANE/a/lane_type': unknown value 'HIGHWAY'; expected one of "
                                       r"CITY_DRIVING, BIKING, LEFT_TURN_WAITING_ZONE"):
        read_hdmap(_write(tmp_path, doc))


def test_unknown_turn_direction_lists_allowed(tmp_path):
    doc = {"LANE": {"a": _lane(turn_direction="BACKWARDS")}}
    with pytest.raises(MapError, match=r"field 'LANE/a/turn_direction'.*NONE, LEFT, RIGHT, UTURN"):
        read_hdmap(_write(tmp_path, doc))


def test_enum_names_case_insensitive(tmp_path):
    doc = {"LANE": {"a": _lane(lane_type="left_turn_waiting_zone", turn_direction="Uturn")}}
    lane = read_hdmap(_write(tmp_path, doc)).lanes["a"]
    assert lane.lane_type is LaneType.LEFT_TURN_WAITING_ZONE and lane.turn_direction is TurnDirection.UTURN


def test_lane_with_one_point_rejected(tmp_path):
    doc = {"LANE": {"a": _lane(), "lane_77": _lane(centerline=_pts(1))}}
    with pytest.raises(MapError, match=r"field 'LANE/lane_77/centerline': lane 'lane_77' centerline has 1 "
                                       r"point\(s\), expected at least 2"):
        read_hdmap(_write(tmp_path, doc))


def test_bad_point_error_names_field_path(tmp_path):
    pts = _pts(5)
    pts[3] = "(400003.0; 4700000.0)"
    doc = {"LANE": {"a": _lane(), "b": _lane(centerline=pts)}}
    with pytest.raises(MapError, match=r"yizhuang_hdmap4\.json, field 'LANE/b/centerline\[3\]': bad point "
                                       r"'\(400003\.0; 4700000\.0\)'") as info:
        read_hdmap(_write(tmp_path, doc))
    assert info.value.field == "LANE/b/centerline[3]"


def test_non_finite_point_rejected(tmp_path):
    doc = {"LANE": {"a": _lane(right_boundary=["(1.0, 2.0)", "(NaN, 2.0)"])}}
    with pytest.raises(MapError, match=r"field 'LANE/a/right_boundary\[1\]'.*non-finite"):
        read_hdmap(_write(tmp_path, doc))


def test_invalid_json_reports_line(tmp_path):
    text = json.dumps(_doc(), indent=1).splitlines()
    text[5] = text[5] + " oops"
    with pytest.raises(MapError, match=r"line 6: invalid JSON") as info:
        read_hdmap(_write(tmp_path, "\n".join(text)))
    assert info.value.row == 6


def test_empty_map_file_rejected(tmp_path):
    with pytest.raises(MapError, match="empty file"):
        read_hdmap(_write(tmp_path, ""))


def test_unknown_top_level_key_warns(tmp_path, caplog):
    doc = _doc()
    doc["SIGNALS"] = {}
    with caplog.at_level(logging.WARNING, logger="coplan.data.hdmap"):
        m = read_hdmap(_write(tmp_path, doc))
    assert set(m.lanes) == {"a", "b", "c"}
    assert any("SIGNALS" in r.getMessage() for r in caplog.records)


def test_missing_lane_section_rejected(tmp_path):
    with pytest.raises(MapError, match=r"field 'LANE': no LANE key"):
        read_hdmap(_write(tmp_path, {"STOPLINE": {}}))


def test_top_level_must_be_object(tmp_path):
    with pytest.raises(MapError, match="expected a JSON object"):
        read_hdmap(_write(tmp_path, "[1, 2]"))


def test_missing_lane_key_rejected(tmp_path):
    lane = _lane()
    del lane["successors"]
    with pytest.raises(MapError, match=r"field 'LANE/a/successors': lane 'a' lacks key\(s\) 'successors'"):
        read_hdmap(_write(tmp_path, {"LANE": {"a": lane}}))


def test_missing_lane_type_defaults_to_city_driving(tmp_path, caplog):
    lane = _lane()
    del lane["lane_type"]
    with caplog.at_level(logging.WARNING, logger="coplan.data.hdmap"):
        m = read_hdmap(_write(tmp_path, {"LANE": {"a": lane}}))
    assert m.lanes["a"].lane_type is LaneType.CITY_DRIVING
    assert any("no lane_type" in r.getMessage() for r in caplog.records)


def test_boundaries_absent_are_empty(tmp_path):
    lane = _lane()
    del lane["left_boundary"], lane["right_boundary"]
    m = read_hdmap(_write(tmp_path, {"LANE": {"a": lane}}))
    assert m.lanes["a"].left_boundary.shape == (0, 2) and m.lanes["a"].right_boundary.dtype == np.float64


def test_duplicate_lane_id_rejected(tmp_path):
    text = '{"LANE": {"a": %s, "a": %s}}' % (json.dumps(_lane()), json.dumps(_lane()))
    with pytest.raises(MapError, match=r"field 'a': duplicated JSON key 'a'"):
        read_hdmap(_write(tmp_path, text))


def test_points_as_json_lists_and_with_z(tmp_path):
    doc = {"LANE": {"a": _lane(centerline=[[X0, Y0], [X0 + 1, Y0, 3.0]]),
                    "b": _lane(centerline=[f"({X0}, {Y0}, 1.0)", f"({X0 + 2}, {Y0}, 2.0)"])}}
    m = read_hdmap(_write(tmp_path, doc))
    np.testing.assert_array_equal(m.lanes["a"].centerline, [[X0, Y0], [X0 + 1, Y0]])
    np.testing.assert_array_equal(m.lanes["b"].centerline, [[X0, Y0], [X0 + 2, Y0]])


def test_fast_and_slow_point_paths_agree(tmp_path):
    rng = np.random.default_rng(0)
    xy = rng.uniform([X0, Y0], [X0 + 500, Y0 + 500], (30, 2))
    canonical = [f"({x!r}, {y!r})" for x, y in xy.tolist()]
    variant = [f" ( {x!r} ,{y!r} ) " for x, y in xy.tolist()]  # not canonical: per-point path
    a = read_hdmap(_write(tmp_path, {"LANE": {"a": _lane(centerline=canonical)}}, "a.json"))
    b = read_hdmap(_write(tmp_path, {"LANE": {"a": _lane(centerline=variant)}}, "b.json"))
    np.testing.assert_array_equal(a.lanes["a"].centerline, xy)
    assert a.equals(b)


def test_polygons_need_enough_points(tmp_path):
    doc = _doc()
    doc["CROSSWALK"]["w1"]["polygon"] = doc["CROSSWALK"]["w1"]["polygon"][:2]
    with pytest.raises(MapError, match=r"field 'CROSSWALK/w1/polygon': crosswalk 'w1' has 2 point\(s\), "
                                       r"expected at least 3"):
        read_hdmap(_write(tmp_path, doc))
    doc = _doc()
    del doc["STOPLINE"]["s1"]["centerline"]
    with pytest.raises(MapError, match=r"field 'STOPLINE/s1/centerline': stopline 's1' lacks the key"):
        read_hdmap(_write(tmp_path, doc))


def test_section_must_be_object(tmp_path):
    doc = _doc()
    doc["JUNCTION"] = ["j1"]
    with pytest.raises(MapError, match=r"field 'JUNCTION': expected an object"):
        read_hdmap(_write(tmp_path, doc))


# -------------------------------------------------------------------------- HDMap
def test_map_round_trip(tmp_path):
    m = read_hdmap(_write(tmp_path, _doc()))
    out = write_hdmap(m, tmp_path / "copy.json")
    back = read_hdmap(out)
    assert back.equals(m)
    raw = json.loads(out.read_text())
    assert raw["LANE"]["a"]["l_neighbor_id"] == "None"
    assert raw["LANE"]["a"]["has_traffic_control"] is True
    assert raw["LANE"]["c"]["lane_type"] == "BIKING"
    assert raw["LANE"]["a"]["centerline"][0] == f"({X0!r}, {Y0!r})"


def test_map_round_trip_exact_floats(tmp_path):
    rng = np.random.default_rng(3)
    pts = rng.uniform(-1e7, 1e7, (50, 2))
    lane = Lane(id="x", has_traffic_control=False, lane_type=LaneType.BIKING, turn_direction=TurnDirection.RIGHT,
                is_intersection=True, l_neighbor_id=None, r_neighbor_id="y", predecessors=("p",),
                successors=(), centerline=pts)
    m = HDMap(lanes={"x": lane}, stop_lines={}, crosswalks={"c": pts[:5].copy()}, junctions={})
    back = read_hdmap(write_hdmap(m, tmp_path / "m.json"))
    assert back.equals(m)
    np.testing.assert_array_equal(back.lanes["x"].centerline, pts)


def test_dangling_references_counted(tmp_path):
    m = read_hdmap(_write(tmp_path, _doc()))
    assert m.dangling_references == 1
    assert m.dangling() == [("b", "predecessors", "outside_1")]


def test_bounds(tmp_path):
    m = read_hdmap(_write(tmp_path, _doc()))
    assert m.bounds() == (399990.0, 4699990.0, 400030.0, 4700030.0)
    with pytest.raises(MapError, match="no points"):
        HDMap(lanes={}, stop_lines={}, crosswalks={}, junctions={}).bounds()


def test_equals_detects_differences(tmp_path):
    m = read_hdmap(_write(tmp_path, _doc()))
    other = copy.deepcopy(m)
    assert m.equals(other)
    lanes = dict(other.lanes)
    lanes["a"] = dataclasses.replace(lanes["a"], successors=("c",))
    assert not m.equals(dataclasses.replace(other, lanes=lanes))
    moved = {"s1": m.stop_lines["s1"] + 1e-6}
    assert not m.equals(dataclasses.replace(other, stop_lines=moved))
    assert m.equals(dataclasses.replace(other, source=None))


def test_validate_rejects_bad_shapes_and_ids():
    good = np.array([[0.0, 0.0], [1.0, 0.0]])
    lane = Lane(id="a", has_traffic_control=True, lane_type=LaneType.CITY_DRIVING,
                turn_direction=TurnDirection.NONE, is_intersection=False, l_neighbor_id=None,
                r_neighbor_id=None, predecessors=(), successors=(), centerline=good)
    HDMap(lanes={"a": lane}, stop_lines={}, crosswalks={}, junctions={}).validate()
    with pytest.raises(MapError, match=r"field 'LANE/a/centerline': expected an \[N,2\] float64 array"):
        HDMap(lanes={"a": dataclasses.replace(lane, centerline=good.T.copy()[:, :1])}, stop_lines={},
              crosswalks={}, junctions={}).validate()
    with pytest.raises(MapError, match=r"field 'LANE/b': lane is stored under 'b' but its id is 'a'"):
        HDMap(lanes={"b": lane}, stop_lines={}, crosswalks={}, junctions={}).validate()
    with pytest.raises(MapError, match=r"field 'LANE/a/l_neighbor_id'.*'None'"):
        HDMap(lanes={"a": dataclasses.replace(lane, l_neighbor_id="None")}, stop_lines={}, crosswalks={},
              junctions={}).validate()
    with pytest.raises(MapError, match=r"LANE/a/centerline\[1\]'?: non-finite"):
        HDMap(lanes={"a": dataclasses.replace(lane, centerline=np.array([[0.0, 0.0], [np.inf, 0.0]]))},
              stop_lines={}, crosswalks={}, junctions={}).validate()


def test_write_rejects_invalid_map(tmp_path):
    lane = Lane(id="a", has_traffic_control=True, lane_type=LaneType.CITY_DRIVING,
                turn_direction=TurnDirection.NONE, is_intersection=False, l_neighbor_id=None,
                r_neighbor_id=None, predecessors=(), successors=(), centerline=np.zeros((1, 2)))
    with pytest.raises(MapError, match=r"field 'LANE/a/centerline': expected at least 2 points"):
        write_hdmap(HDMap(lanes={"a": lane}, stop_lines={}, crosswalks={}, junctions={}), tmp_path / "m.json")
    assert not (tmp_path / "m.json").exists()


def test_large_map_parses(tmp_path):
    # 300 lanes x 50 points x 3 polylines through the vectorised path (no timing assert)
    rng = np.random.default_rng(1)
    lanes = {}
    for i in range(300):
        xy = rng.uniform([X0, Y0], [X0 + 1000, Y0 + 1000], (50, 2))
        pts = [f"({x!r}, {y!r})" for x, y in xy.tolist()]
        lanes[f"lane_{i}"] = _lane(centerline=pts, left_boundary=pts, right_boundary=pts,
                                   successors=[f"lane_{i + 1}"])
    m = read_hdmap(_write(tmp_path, {"LANE": lanes}))
    assert m.num_lanes == 300 and m.dangling_references == 1
    assert all(lane.centerline.shape == (50, 2) for lane in m.lanes.values())


# ------------------------------------------------------------- fast path, real-size maps
def _synthetic_map_module():
    import importlib.util
    import sys

    name = "coplan_bench_synthetic_map"
    if name not in sys.modules:
        path = Path(__file__).resolve().parents[2] / "bench" / "synthetic_map.py"
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # its dataclasses look their module up
        spec.loader.exec_module(module)
    return sys.modules[name]


def test_fast_path_values_equal_python_float(tmp_path, monkeypatch):
    # Canonical points in every float syntax the released files and write_hdmap use; they
    # must all take the vectorised path.
    import coplan.data.hdmap as hdmap_module

    def no_slow_path(*args):
        raise AssertionError("the per-point path was taken for canonical points")

    monkeypatch.setattr(hdmap_module, "_parse_polyline_slow", no_slow_path)
    rng = np.random.default_rng(3)
    # Largest magnitude 9.9e7: read_hdmap refuses coordinates beyond MAX_COORDINATE (1e8 m).
    xs = np.concatenate([rng.uniform(-1e6, 5e6, 200), rng.normal(0, 1e-3, 50), [0.0, -0.0, 1e-300, 9.9e7]]).tolist()
    texts = [f"({x!r}, {y:.15g})" for x, y in zip(xs, xs[::-1])]
    texts += [f"({x:.6e}, {y:+.3E})" for x, y in zip(xs[:40], xs[40:80])]
    texts += ["(5., .5)", "(00012, 1e0001)", "(-7, +8)"]
    m = read_hdmap(_write(tmp_path, {"LANE": {"a": _lane(centerline=texts)}}))
    expected = [tuple(float(v) for v in t.strip("()").split(", ")) for t in texts]
    assert m.lanes["a"].centerline.tolist() == [list(e) for e in expected]


def test_fast_path_with_z_drops_it(tmp_path):
    pts = [f"({X0 + i!r}, {Y0!r}, {0.5 * i!r})" for i in range(5)]
    m = read_hdmap(_write(tmp_path, {"LANE": {"a": _lane(centerline=pts, left_boundary=pts, right_boundary=pts)}}))
    np.testing.assert_array_equal(m.lanes["a"].centerline, [[X0 + i, Y0] for i in range(5)])


@pytest.mark.parametrize("bad", [
    "(1 2, 3)", "(1, 2 3)", "(, 1)", "(1, )", "1(2, 3)", "(2, 3)4", "(1,, 2)", "(1e5e5, 2)", "(1-2, 3)",
    "(1.2.3, 4)", "(+, 1)", "(e, 1)", "(1, 2)\n(3, 4)", "(1, 2", "1, 2)", "(1,2 3)", "(1, 2, )",
    # pairs whose number counts make up for each other, so that only the shape checks catch them
    ("(,1 2)",), ("(, 1)", "(1,2 3)"), ("1(2, 3)", "(, 4)"), ("(2, 3)4", "(, 5)"), ("(1, )", "(2,3 4)"),
    ("(1, 2 3)", "(4, )"),
])
def test_malformed_point_among_canonical_ones_names_its_field(tmp_path, bad):
    # The whole-text checks of the fast path must not let any of these through: the
    # per-point path then rejects the first, naming the point.
    pts = _pts(50)
    for i, text in enumerate((bad,) if isinstance(bad, str) else bad):
        pts[17 + i] = text
    with pytest.raises(MapError, match=r"LANE/a/centerline\[17\].*bad point"):
        read_hdmap(_write(tmp_path, {"LANE": {"a": _lane(centerline=pts)}}))


def test_points_are_parsed_in_batches_with_the_same_result(tmp_path, monkeypatch):
    import coplan.data.hdmap as hdmap_module

    mod = _synthetic_map_module()
    path = mod.write_synthetic_map(tmp_path / "m.json", lanes=200, junctions=4, crosswalks=5).path
    whole = read_hdmap(path)
    monkeypatch.setattr(hdmap_module, "_FAST_BATCH_POINTS", 97)  # many batches, cut inside lanes' lists
    assert read_hdmap(path).equals(whole)
    # One non-canonical batch takes the per-point path alone and gives the same values.
    doc = json.loads(path.read_text())
    lane = next(iter(doc["LANE"].values()))
    lane["centerline"] = [p.replace(", ", " , ") for p in lane["centerline"]]
    assert read_hdmap(_write(tmp_path, doc, "variant.json")).equals(whole)


def test_synthetic_map_reads_with_the_counts_asked_for(tmp_path):
    mod = _synthetic_map_module()
    info = mod.write_synthetic_map(tmp_path / "m.json", lanes=500, crosswalks=12, junctions=9, points_per_lane=7,
                                   seed=5)
    m = read_hdmap(info.path)
    assert (m.num_lanes, len(m.crosswalks), len(m.junctions)) == (500, 12, 9) == (info.lanes, info.crosswalks,
                                                                                    info.junctions)
    assert len(m.stop_lines) == info.stop_lines > 0
    assert all(lane.centerline.shape == lane.left_boundary.shape == (7, 2) for lane in m.lanes.values())
    # Topology references itself: no dangling ids, relations are mutual, successors start where lanes end.
    assert m.dangling_references == 0
    for lane in m.lanes.values():
        assert all(lane.id in m.lanes[s].predecessors for s in lane.successors)
        assert all(lane.id in m.lanes[p].successors for p in lane.predecessors)
        if lane.l_neighbor_id is not None:
            assert m.lanes[lane.l_neighbor_id].r_neighbor_id == lane.id
        for s in lane.successors:
            assert np.linalg.norm(lane.centerline[-1] - m.lanes[s].centerline[0]) < 0.05
    turns = {lane.turn_direction for lane in m.lanes.values() if lane.is_intersection}
    assert {TurnDirection.NONE, TurnDirection.LEFT, TurnDirection.RIGHT} <= turns
    xmin, ymin, xmax, ymax = m.bounds()
    assert 4.1e5 < xmin < xmax < 4.3e5 and 4.7e6 < ymin < ymax < 4.8e6
    text = info.path.read_text()
    assert re.search(r'"\(4\d{5}\.\d{7,}, 47\d{5}\.\d{6,}\)"', text)  # many decimals, like the real files


def test_synthetic_map_is_deterministic_for_a_seed(tmp_path):
    mod = _synthetic_map_module()
    kw = dict(lanes=300, crosswalks=6, junctions=6)
    a = mod.write_synthetic_map(tmp_path / "a.json", seed=1, **kw).path.read_bytes()
    b = mod.write_synthetic_map(tmp_path / "b.json", seed=1, **kw).path.read_bytes()
    c = mod.write_synthetic_map(tmp_path / "c.json", seed=2, **kw).path.read_bytes()
    assert a == b and a != c
    with pytest.raises(ValueError, match="too few"):
        mod.build_synthetic_map(lanes=10, junctions=9)
