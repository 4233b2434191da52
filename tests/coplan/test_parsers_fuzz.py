"""Property-based tests of the TFD CSV and HD-map parsers (hypothesis).

1. Random valid tables survive write -> read exactly (fast and exact reader paths agree).
2. Random corruptions of a valid CSV either parse or raise DataFormatError, never another
   exception type, and the fast and exact reader paths reach the same outcome.
3. The same for HD-map JSON (text and structural corruptions) and for ``parse_point``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from coplan.data import schema  # noqa: E402
from coplan.data.hdmap import HDMap, parse_point, read_hdmap  # noqa: E402
from coplan.data.tfd import (  # noqa: E402
    as_traffic_light_table,
    as_trajectory_table,
    read_traffic_light_csv,
    read_trajectory_csv,
    tables_equal,
    write_traffic_light_csv,
    write_trajectory_csv,
)
from coplan.errors import DataFormatError, MapError  # noqa: E402

FUZZ = settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
T0 = 1626000000.0  # [s]


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


# ------------------------------------------------------------------------- strategies
_CHARS = st.characters(blacklist_categories=("Cs", "Cc", "Zl", "Zp"), blacklist_characters="\x85")
# Strings that survive a round trip: no surrounding whitespace, no line breaks; commas and
# quotes are allowed (the writer quotes them).
_text = st.text(_CHARS, min_size=1, max_size=8).filter(lambda s: s == s.strip() and s != "")
_text_or_empty = st.one_of(st.just(""), _text)
_finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@st.composite
def trajectory_tables(draw, cooperative: bool | None = None) -> pd.DataFrame:
    coop = draw(st.booleans()) if cooperative is None else cooperative
    ids = draw(st.lists(_text, min_size=1, max_size=4, unique=True))
    frames = draw(st.integers(1, 5))
    city, intersect = draw(_text), draw(_text)
    rows = []
    for k in range(frames):
        ts = T0 + 0.1 * k + draw(st.floats(0, 0.05))  # strictly increasing per id
        for oid in ids:
            if k and not draw(st.booleans()):
                continue  # objects come and go
            row = dict(city=city, timestamp=ts, id=oid,
                       type=draw(st.sampled_from(list(schema.TYPE_CODES))),
                       sub_type=draw(st.sampled_from(list(schema.SUB_TYPE_CODES))),
                       tag=draw(st.sampled_from(list(schema.TAG_CODES))),
                       intersect_id=intersect)
            for c in ("x", "y", "z", "length", "width", "height", "theta", "v_x", "v_y"):
                row[c] = draw(_finite)
            if coop:
                row.update({c: draw(_text_or_empty) for c in schema.COOPERATIVE_EXTRA_COLUMNS})
            rows.append(row)
    return as_trajectory_table(pd.DataFrame(rows), cooperative=coop)


@st.composite
def traffic_light_tables(draw) -> pd.DataFrame:
    n = draw(st.integers(0, 6))
    rows = []
    for k in range(n):
        row = dict(city=draw(_text), timestamp=T0 + 0.1 * k, x=draw(_finite), y=draw(_finite),
                   direction=draw(_text_or_empty), lane_id=draw(_text_or_empty), intersect_id=draw(_text))
        for i in (1, 2, 3):
            row[f"color_{i}"] = draw(st.sampled_from(["", *schema.LIGHT_CODES]))
            row[f"remain_{i}"] = draw(st.one_of(st.just(float("nan")), _finite))
        rows.append(row)
    if not rows:
        frame = pd.DataFrame({c: pd.Series([], dtype=object) for c in schema.TRAFFIC_LIGHT_COLUMNS})
        for c in ("timestamp", "x", "y", "remain_1", "remain_2", "remain_3"):
            frame[c] = frame[c].astype(np.float64)
        for c in ("color_1", "color_2", "color_3"):
            frame[c] = frame[c].astype(np.int8)
        return as_traffic_light_table(frame)
    return as_traffic_light_table(pd.DataFrame(rows))


# --------------------------------------------------------------- (1) exact round trips
@FUZZ
@given(table=trajectory_tables())
def test_random_trajectory_tables_round_trip_exactly(scratch, table):
    coop = "vic_tag" in table.columns
    path = write_trajectory_csv(table, scratch / "rt.csv")
    back = read_trajectory_csv(path, cooperative=coop)
    assert tables_equal(back, table)
    assert back["line"].tolist() == list(range(2, 2 + len(table)))
    assert tables_equal(read_trajectory_csv(path, cooperative=coop, _exact=True), back)


@FUZZ
@given(table=traffic_light_tables())
def test_random_traffic_light_tables_round_trip_exactly(scratch, table):
    path = write_traffic_light_csv(table, scratch / "tl.csv")
    back = read_traffic_light_csv(path)
    assert tables_equal(back, table)
    assert tables_equal(read_traffic_light_csv(path, _exact=True), back)


# ----------------------------------------------------------------- (2) CSV corruption
def _valid_trajectory_text() -> str:
    rows = [",".join(schema.TRAJECTORY_COLUMNS)]
    for k in range(3):
        for oid, tag in (("1", "AV"), ("2", "TARGET_AGENT"), ("3", "OTHERS")):
            rows.append(f"PEK,{T0 + 0.1 * k!r},{oid},VEHICLE,CAR,{tag},{400000.5 + k},4700000.25,0.1,"
                        f"4.5,1.8,1.5,0.5,1.0,-0.5,yizhuang#4-1")
    return "\n".join(rows) + "\n"


def _valid_traffic_light_text() -> str:
    rows = [",".join(schema.TRAFFIC_LIGHT_COLUMNS)]
    for k in range(3):
        rows.append(f"PEK,{T0 + 0.1 * k!r},400005.0,4700005.0,E,lane_1,RED,3.5,,,GREEN,1.0,yizhuang#4-1")
    return "\n".join(rows) + "\n"


_GARBAGE = st.one_of(
    st.sampled_from(["nan", "NaN", "inf", "-inf", "", " ", '"', '""', ",", "\n", "\r", "\r\n", "\x00", "1e999",
                     "abc", "VEHICLE", "AV", "0x10", "1_0", "\ufeff", "é", "\n\n", ",,,"]),
    st.text(max_size=6),
)


@st.composite
def corrupted(draw, text: str) -> bytes:
    """``text`` with 1-3 random edits (cells, lines, columns, characters, truncation)."""
    lines = text.rstrip("\n").split("\n")
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["delete_cell", "replace_cell", "insert", "swap_cells", "swap_header",
                                   "truncate", "dup_line", "drop_line", "raw_bytes"]))
        i = draw(st.integers(0, len(lines) - 1)) if lines else 0
        if not lines:
            lines = [draw(_GARBAGE)]
            continue
        cells = lines[i].split(",")
        j = draw(st.integers(0, len(cells) - 1))
        if op == "delete_cell":
            del cells[j]
            lines[i] = ",".join(cells)
        elif op == "replace_cell":
            cells[j] = draw(_GARBAGE)
            lines[i] = ",".join(cells)
        elif op in ("swap_cells", "swap_header"):
            if op == "swap_header":
                i, cells = 0, lines[0].split(",")
                j = draw(st.integers(0, len(cells) - 1))
            k = draw(st.integers(0, len(cells) - 1))
            cells[j], cells[k] = cells[k], cells[j]
            lines[i] = ",".join(cells)
        elif op == "insert":
            pos = draw(st.integers(0, len(lines[i])))
            lines[i] = lines[i][:pos] + draw(_GARBAGE) + lines[i][pos:]
        elif op == "truncate":
            joined = "\n".join(lines)
            joined = joined[:draw(st.integers(0, len(joined)))]
            lines = joined.split("\n") if joined else []
        elif op == "dup_line":
            lines.insert(i, lines[i])
        elif op == "drop_line":
            del lines[i]
    data = ("\n".join(lines) + ("\n" if draw(st.booleans()) else "")).encode("utf-8")
    if draw(st.integers(0, 9)) == 0:  # invalid UTF-8 now and then
        pos = draw(st.integers(0, len(data)))
        data = data[:pos] + draw(st.binary(min_size=1, max_size=3)) + data[pos:]
    return data


def _outcome(read, path: Path, **kw):
    try:
        return read(path, **kw)
    except DataFormatError as exc:
        assert exc.path == path
        return None


@FUZZ
@given(data=corrupted(_valid_trajectory_text()), cooperative=st.booleans())
def test_corrupted_trajectory_csv_parses_or_raises_data_format_error(scratch, data, cooperative):
    path = scratch / "corrupt.csv"
    path.write_bytes(data)
    fast = _outcome(read_trajectory_csv, path, cooperative=cooperative)
    exact = _outcome(read_trajectory_csv, path, cooperative=cooperative, _exact=True)
    assert (fast is None) == (exact is None)
    if fast is not None:
        assert tables_equal(fast, exact) and fast["line"].tolist() == exact["line"].tolist()
        assert list(fast.columns)[:16] == list(schema.TRAJECTORY_COLUMNS)


@FUZZ
@given(data=corrupted(_valid_traffic_light_text()))
def test_corrupted_traffic_light_csv_parses_or_raises_data_format_error(scratch, data):
    path = scratch / "corrupt_tl.csv"
    path.write_bytes(data)
    fast = _outcome(read_traffic_light_csv, path)
    exact = _outcome(read_traffic_light_csv, path, _exact=True)
    assert (fast is None) == (exact is None)
    if fast is not None:
        assert tables_equal(fast, exact)


# ----------------------------------------------------------------- (3) map corruption
def _valid_map() -> dict:
    def lane(**over):
        d = {"has_traffic_control": True, "lane_type": "CITY_DRIVING", "turn_direction": "LEFT",
             "is_intersection": "False", "l_neighbor_id": "None", "r_neighbor_id": "b",
             "predecessors": ["z"], "successors": [],
             "centerline": ["(400000.0, 4700000.0)", "(400001.5, 4700000.5)", "(400003.0, 4700001.0)"],
             "left_boundary": ["(400000.0, 4700001.75)", "(400003.0, 4700002.75)"]}
        d.update(over)
        return d
    return {"LANE": {"a": lane(), "b": lane(l_neighbor_id="a", r_neighbor_id="None")},
            "STOPLINE": {"s": {"centerline": ["(400000.0, 4700002.0)", "(400003.0, 4700002.0)"]}},
            "CROSSWALK": {"c": {"polygon": ["(1.0, 2.0)", "(3.0, 2.0)", "(3.0, 5.0)"]}}}


_json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-10**20, 10**20), st.floats(), st.text(max_size=12),
              st.sampled_from(["None", "True", "(1, 2)", "(1,2,3)", "(nan, 1)", "CITY_DRIVING", "UTURN"])),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=5), inner, max_size=3)),
    max_leaves=8)


@st.composite
def structurally_corrupted_maps(draw) -> dict:
    doc = _valid_map()
    for _ in range(draw(st.integers(1, 3))):
        section = draw(st.sampled_from(["LANE", "STOPLINE", "CROSSWALK", "JUNCTION", "EXTRA"]))
        target = doc.setdefault(section, {})
        if not isinstance(target, dict) or not target or draw(st.integers(0, 5)) == 0:
            doc[section] = draw(_json_values)
            continue
        elem = target[draw(st.sampled_from(sorted(target)))]
        if not isinstance(elem, dict) or not elem:
            continue
        key = draw(st.sampled_from(sorted(elem)))
        if draw(st.booleans()):
            del elem[key]
        elif isinstance(elem[key], list) and elem[key] and draw(st.booleans()):
            elem[key][draw(st.integers(0, len(elem[key]) - 1))] = draw(_json_values)
        else:
            elem[key] = draw(_json_values)
    return doc


@st.composite
def textually_corrupted_maps(draw) -> bytes:
    text = json.dumps(_valid_map(), indent=1)
    for _ in range(draw(st.integers(1, 3))):
        pos = draw(st.integers(0, len(text)))
        op = draw(st.sampled_from(["delete", "insert", "truncate"]))
        if op == "delete":
            text = text[:pos] + text[pos + draw(st.integers(1, 8)):]
        elif op == "insert":
            text = text[:pos] + draw(st.one_of(st.text(max_size=6), st.sampled_from(
                ['"', "{", "}", "[", "]", ",", "NaN", "null", "\x00", "(", ")"]))) + text[pos:]
        else:
            text = text[:pos]
    return text.encode("utf-8")


def _map_outcome(path: Path):
    try:
        m = read_hdmap(path)
    except MapError as exc:
        assert exc.path == path
        return None
    assert isinstance(m, HDMap)
    m.validate()
    return m


@FUZZ
@given(doc=structurally_corrupted_maps())
def test_structurally_corrupted_map_parses_or_raises_map_error(scratch, doc):
    path = scratch / "map_s.json"
    path.write_text(json.dumps(doc))
    _map_outcome(path)


@FUZZ
@given(data=textually_corrupted_maps())
def test_textually_corrupted_map_parses_or_raises_map_error(scratch, data):
    path = scratch / "map_t.json"
    path.write_bytes(data)
    _map_outcome(path)


@settings(max_examples=200, deadline=None)
@given(value=st.one_of(st.text(max_size=40), _json_values,
                       st.builds(lambda x, y: f"({x}, {y})", st.text(max_size=8), st.text(max_size=8))))
def test_parse_point_returns_finite_pair_or_raises_map_error(value):
    try:
        x, y = parse_point(value, path="m.json", field="f")
    except MapError as exc:
        assert "m.json" in str(exc) and "'f'" in str(exc)
        return
    assert isinstance(x, float) and isinstance(y, float)
    assert np.isfinite(x) and np.isfinite(y)


@settings(max_examples=100, deadline=None)
@given(x=_finite, y=_finite)
def test_parse_point_inverts_repr(x, y):
    assert parse_point(f"({x!r}, {y!r})") == (x, y)
