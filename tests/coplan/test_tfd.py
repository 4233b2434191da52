"""Tests of coplan.data.tfd: TFD CSV reader / writer, Fragment, TFDDataset layout discovery."""
from __future__ import annotations

import dataclasses
import json
import logging
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from coplan.data import schema
from coplan.data.tfd import (
    Fragment,
    TFDDataset,
    as_traffic_light_table,
    as_trajectory_table,
    read_traffic_light_csv,
    read_trajectory_csv,
    tables_equal,
    write_fragment,
    write_traffic_light_csv,
    write_trajectory_csv,
)
from coplan.errors import ConfigError, DataFormatError, LayoutError
from coplan.types import AgentType, LightColor, SubType, Tag

T0 = 1626000000.0  # [s] Unix time of the first frame
HEADER = ",".join(schema.TRAJECTORY_COLUMNS)
TL_HEADER = ",".join(schema.TRAFFIC_LIGHT_COLUMNS)


# --------------------------------------------------------------------------- builders
def _row(ts, oid, type_="VEHICLE", sub="CAR", tag="OTHERS", x=400000.5, y=4700000.25, theta=0.5,
         intersect="yizhuang#4-1", city="PEK") -> str:
    return (f"{city},{ts!r},{oid},{type_},{sub},{tag},{x!r},{y!r},0.1,4.5,1.8,1.5,{theta!r},1.0,-0.5,"
            f"{intersect}")


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


def _csv(tmp_path: Path, rows: list[str], header: str = HEADER, name: str = "scene.csv") -> Path:
    return _write(tmp_path / name, "\n".join([header, *rows]) + "\n")


def _valid_rows(frames: int = 3) -> list[str]:
    rows = []
    for k in range(frames):
        ts = T0 + 0.1 * k
        rows.append(_row(ts, "1", tag="AV", x=400000.0 + k))
        rows.append(_row(ts, "2", tag="TARGET_AGENT", x=400010.0 + k))
        rows.append(_row(ts, "3", type_="PEDESTRIAN", sub="PEDESTRIAN", x=400020.0 + 0.1 * k))
    return rows


def _trajectory_table(ids_tags: dict[str, str], frames: int, *, intersect="yizhuang#4-1", city="PEK",
                      seed: int = 0, cooperative: bool = False) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(frames):
        for oid, tag in ids_tags.items():
            rows.append(dict(city=city, timestamp=T0 + 0.1 * k, id=oid, type="VEHICLE", sub_type="CAR", tag=tag,
                             x=400000.0 + rng.normal() * 10, y=4700000.0 + rng.normal() * 10, z=rng.normal(),
                             length=4.5, width=1.8, height=1.5, theta=float(rng.uniform(-np.pi, np.pi)),
                             v_x=rng.normal(), v_y=rng.normal(), intersect_id=intersect))
            if cooperative:
                rows[-1].update(vic_tag="car", from_side="veh", car_side_id=oid, road_side_id="")
    return as_trajectory_table(pd.DataFrame(rows), cooperative=cooperative)


def _traffic_light_table(frames: int, *, intersect="yizhuang#4-1") -> pd.DataFrame:
    rows = []
    for k in range(frames):
        rows.append(dict(city="PEK", timestamp=T0 + 0.1 * k, x=400005.0, y=4700005.0, direction="E",
                         lane_id="lane_1", color_1="RED" if k < 2 else "GREEN", remain_1=3.0 - 0.1 * k,
                         color_2="" if k % 2 else "YELLOW", remain_2=np.nan, color_3="", remain_3=np.nan,
                         intersect_id=intersect))
    return as_traffic_light_table(pd.DataFrame(rows))


def _fragment(scene_id="7", split="train", frames=5, *, cooperative=True, lights=True) -> Fragment:
    return Fragment(
        scene_id=scene_id, split=split,
        vehicle=_trajectory_table({"10": "AV", "11": "TARGET_AGENT", "12": "AGENT_2", "13": "OTHERS"}, frames),
        infrastructure=_trajectory_table({"900": "OTHERS", "901": "OTHERS"}, frames, seed=1),
        cooperative=_trajectory_table({"10": "AV", "11": "TARGET_AGENT"}, frames, seed=2, cooperative=True)
        if cooperative else None,
        traffic_lights=_traffic_light_table(frames) if lights else None)


def _minimal_map(path: Path) -> Path:
    doc = {"LANE": {"l1": {"has_traffic_control": True, "lane_type": "CITY_DRIVING", "turn_direction": "NONE",
                           "is_intersection": False, "l_neighbor_id": "None", "r_neighbor_id": "None",
                           "predecessors": [], "successors": [], "centerline": ["(0.0, 0.0)", "(1.0, 0.0)"]}}}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))
    return path


# ----------------------------------------------------------------------- reader: happy
def test_reader_returns_schema_columns_and_dtypes(tmp_path):
    table = read_trajectory_csv(_csv(tmp_path, _valid_rows()))
    assert list(table.columns) == [*schema.TRAJECTORY_COLUMNS, schema.LINE_COLUMN]
    for name in ("city", "id", "intersect_id"):
        assert table[name].dtype == object
    for name in schema.TRAJECTORY_FLOAT_COLUMNS:
        assert table[name].dtype == np.float64
    for name in ("type", "sub_type", "tag"):
        assert table[name].dtype == np.int8
    assert table["line"].dtype == np.int64
    assert isinstance(table.index, pd.RangeIndex)
    assert table["line"].tolist() == list(range(2, 11))
    assert table["tag"].tolist()[:3] == [Tag.AV, Tag.TARGET_AGENT, Tag.OTHERS]
    assert table["type"].iloc[2] == AgentType.PEDESTRIAN and table["sub_type"].iloc[2] == SubType.PEDESTRIAN


def test_reader_keeps_float_precision_and_theta_as_written(tmp_path):
    x, theta = 400123.12345678912, 4.5  # theta outside (-pi, pi] must not be re-wrapped
    table = read_trajectory_csv(_csv(tmp_path, [_row(T0 + 0.1, "1", x=x, theta=theta)]))
    assert table["x"].iloc[0] == x
    assert table["theta"].iloc[0] == theta
    assert table["timestamp"].iloc[0] == T0 + 0.1


def test_reader_keeps_ids_as_strings_stripping_whitespace(tmp_path):
    rows = [_row(T0, " 007 "), _row(T0, "1e3"), _row(T0, "a-b")]
    table = read_trajectory_csv(_csv(tmp_path, rows))
    assert table["id"].tolist() == ["007", "1e3", "a-b"]
    assert all(type(v) is str for v in table["id"])


def test_reader_matches_names_case_insensitively(tmp_path):
    table = read_trajectory_csv(_csv(tmp_path, [_row(T0, "1", type_="Vehicle", sub="car", tag="av"),
                                                _row(T0, "2", type_=" bicycle ", sub="Cyclist", tag="Agent_3")]))
    assert table["type"].tolist() == [AgentType.VEHICLE, AgentType.BICYCLE]
    assert table["sub_type"].tolist() == [SubType.CAR, SubType.CYCLIST]
    assert table["tag"].tolist() == [Tag.AV, Tag.AGENT_3]


def test_reader_accepts_columns_in_any_order(tmp_path):
    ref = read_trajectory_csv(_csv(tmp_path, _valid_rows(), name="a.csv"))
    cols = list(schema.TRAJECTORY_COLUMNS)[::-1]
    df = pd.read_csv(tmp_path / "a.csv", dtype=str, keep_default_na=False)[cols]
    df.to_csv(tmp_path / "b.csv", index=False)
    table = read_trajectory_csv(tmp_path / "b.csv")
    assert tables_equal(table, ref)


def test_reader_line_numbers_skip_blank_lines(tmp_path):
    rows = _valid_rows(1)
    path = _write(tmp_path / "s.csv", HEADER + "\n" + rows[0] + "\n\n   \n" + rows[1] + "\n" + rows[2] + "\n\n")
    table = read_trajectory_csv(path)
    assert table["line"].tolist() == [2, 5, 6]


def test_reader_accepts_crlf_and_bom(tmp_path):
    rows = _valid_rows(2)
    path = tmp_path / "crlf.csv"
    path.write_bytes(b"\xef\xbb\xbf" + ("\r\n".join([HEADER, *rows]) + "\r\n").encode())
    ref = read_trajectory_csv(_csv(tmp_path, rows))
    got = read_trajectory_csv(path)
    assert tables_equal(got, ref)
    assert got["line"].tolist() == ref["line"].tolist()


def test_reader_accepts_quoted_fields(tmp_path):
    rows = [_row(T0, '"a,b"'), _row(T0, '"say ""hi"""')]
    table = read_trajectory_csv(_csv(tmp_path, rows))
    assert table["id"].tolist() == ["a,b", 'say "hi"']
    assert table["line"].tolist() == [2, 3]


def test_fast_and_exact_paths_agree(tmp_path):
    path = _csv(tmp_path, _valid_rows(20))
    fast = read_trajectory_csv(path)
    exact = read_trajectory_csv(path, _exact=True)
    assert tables_equal(fast, exact)
    assert fast["line"].tolist() == exact["line"].tolist()


def test_cooperative_reader_reads_extra_columns(tmp_path):
    header = ",".join(schema.COOPERATIVE_COLUMNS)
    rows = [_row(T0, "1", tag="AV") + ",car,veh,1,", _row(T0, "2") + ",vic,inf,,88"]
    table = read_trajectory_csv(_csv(tmp_path, rows, header=header), cooperative=True)
    assert list(table.columns) == [*schema.COOPERATIVE_COLUMNS, "line"]
    assert table["road_side_id"].tolist() == ["", "88"]
    assert table["car_side_id"].tolist() == ["1", ""]
    assert table["vic_tag"].dtype == object


# ---------------------------------------------------------------------- reader: errors
def test_reader_rejects_zero_byte_file(tmp_path):
    path = _write(tmp_path / "empty.csv", "")
    with pytest.raises(DataFormatError, match=r"empty\.csv: trajectory file is empty \(0 bytes\)"):
        read_trajectory_csv(path)


def test_reader_rejects_header_only_file(tmp_path):
    path = _write(tmp_path / "h.csv", HEADER + "\n")
    with pytest.raises(DataFormatError, match=r"h\.csv, line 1: .*empty: it has a header but no data rows") as info:
        read_trajectory_csv(path)
    assert info.value.row == 1 and info.value.path == path


def test_reader_rejects_missing_columns_names_all(tmp_path):
    cols = [c for c in schema.TRAJECTORY_COLUMNS if c not in ("z", "v_y")]
    path = _csv(tmp_path, [",".join(["0"] * len(cols))], header=",".join(cols))
    with pytest.raises(DataFormatError, match=r"line 1, field 'z': .*missing column\(s\) 'z', 'v_y'") as info:
        read_trajectory_csv(path)
    assert info.value.field == "z"


def test_reader_rejects_extra_columns_names_them(tmp_path):
    path = _csv(tmp_path, [_row(T0, "1") + ",5"], header=HEADER + ",score")
    with pytest.raises(DataFormatError, match=r"line 1, field 'score': .*unexpected column\(s\) 'score'"):
        read_trajectory_csv(path)


def test_reader_hints_at_cooperative_file(tmp_path):
    path = _csv(tmp_path, [_row(T0, "1") + ",car,veh,1,2"], header=",".join(schema.COOPERATIVE_COLUMNS))
    with pytest.raises(DataFormatError, match="cooperative=True"):
        read_trajectory_csv(path)


def test_reader_rejects_duplicated_header_column(tmp_path):
    path = _csv(tmp_path, [_row(T0, "1") + ",1"], header=HEADER + ",x")
    with pytest.raises(DataFormatError, match=r"duplicated column\(s\) 'x'"):
        read_trajectory_csv(path)


def test_reader_rejects_written_index_column(tmp_path):
    path = _csv(tmp_path, ["0," + _row(T0, "1")], header="," + HEADER)
    with pytest.raises(DataFormatError, match="written with its index"):
        read_trajectory_csv(path)


def test_reader_rejects_unparseable_number_with_line_and_field(tmp_path):
    rows = _valid_rows()
    rows[4] = rows[4].replace("4.5,1.8", "4.5,abc", 1)
    with pytest.raises(DataFormatError, match=r"scene\.csv, line 6, field 'width': cannot parse 'abc'") as info:
        read_trajectory_csv(_csv(tmp_path, rows))
    assert (info.value.row, info.value.field) == (6, "width")


def test_reader_rejects_nan_with_line_and_field(tmp_path):
    rows = _valid_rows()
    rows[2] = rows[2].replace(",0.1,4.5,", ",nan,4.5,", 1)
    with pytest.raises(DataFormatError, match=r"line 4, field 'z': non-finite value 'nan'"):
        read_trajectory_csv(_csv(tmp_path, rows))


@pytest.mark.parametrize("value", ["inf", "-Infinity", "1e999"])
def test_reader_rejects_inf_with_line_and_field(tmp_path, value):
    rows = _valid_rows()
    rows[7] = _row(T0 + 0.2, "2", tag="TARGET_AGENT", x=1.0).replace("1.0,4700000.25", f"{value},4700000.25")
    with pytest.raises(DataFormatError, match=r"line 9, field 'x': (non-finite|value .* overflows)"):
        read_trajectory_csv(_csv(tmp_path, rows))


def test_reader_rejects_empty_number_cell(tmp_path):
    rows = _valid_rows()
    rows[0] = rows[0].replace(",1.0,-0.5,", ",,-0.5,", 1)
    with pytest.raises(DataFormatError, match=r"line 2, field 'v_x': empty cell, expected a number"):
        read_trajectory_csv(_csv(tmp_path, rows))


@pytest.mark.parametrize("column, kwargs, allowed", [
    ("type", {"type_": "TRUCKK"}, "VEHICLE, BICYCLE, PEDESTRIAN"),
    ("sub_type", {"sub": "SPACESHIP"}, "CAR, TRUCK, VAN, BUS"),
    ("tag", {"tag": "EGO"}, "AV, TARGET_AGENT, AGENT_2"),
])
def test_reader_rejects_unknown_enum_lists_allowed(tmp_path, column, kwargs, allowed):
    rows = _valid_rows()
    rows[5] = _row(T0 + 0.1, "3", **kwargs)
    with pytest.raises(DataFormatError, match=rf"line 7, field '{column}': unknown {column} .*expected one of "
                                              rf"{re.escape(allowed)}"):
        read_trajectory_csv(_csv(tmp_path, rows))


def test_reader_rejects_duplicate_timestamp(tmp_path):
    rows = _valid_rows()
    rows.append(_row(T0 + 0.1, "2", tag="TARGET_AGENT"))  # line 11 repeats (id 2, T0 + 0.1) of line 6
    with pytest.raises(DataFormatError, match=r"line 11, field 'timestamp': duplicated \(id, timestamp\) = "
                                              r"\('2', .*\) at lines 6 and 11"):
        read_trajectory_csv(_csv(tmp_path, rows))


def test_reader_rejects_non_monotonic_timestamps(tmp_path):
    rows = [_row(T0, "1"), _row(T0 + 0.2, "1"), _row(T0 + 0.1, "1"), _row(T0, "2")]
    with pytest.raises(DataFormatError, match=r"line 4, field 'timestamp': timestamps of id '1' are not "
                                              r"increasing in file order.*line 3"):
        read_trajectory_csv(_csv(tmp_path, rows))


def test_reader_rejects_short_row_naming_missing_field(tmp_path):
    rows = _valid_rows()
    rows[3] = rows[3].rsplit(",", 1)[0]  # drop intersect_id
    with pytest.raises(DataFormatError, match=r"line 5, field 'intersect_id': row has 15 fields, expected 16"):
        read_trajectory_csv(_csv(tmp_path, rows))


def test_reader_rejects_long_row(tmp_path):
    rows = _valid_rows()
    rows[1] = rows[1] + ",extra"
    with pytest.raises(DataFormatError, match=r"line 3: row has 17 fields, expected 16"):
        read_trajectory_csv(_csv(tmp_path, rows))


def test_reader_rejects_long_first_row(tmp_path):
    # pandas alone would silently take the first column as the index here
    rows = _valid_rows()
    rows[0] = rows[0] + ",extra"
    with pytest.raises(DataFormatError, match=r"line 2: row has 17 fields"):
        read_trajectory_csv(_csv(tmp_path, rows))


def test_reader_rejects_empty_id(tmp_path):
    rows = _valid_rows()
    rows[8] = _row(T0 + 0.2, "  ")
    with pytest.raises(DataFormatError, match=r"line 10, field 'id': empty value"):
        read_trajectory_csv(_csv(tmp_path, rows))


def test_reader_rejects_unterminated_quote(tmp_path):
    rows = _valid_rows()
    rows[2] = rows[2].replace("PEK", '"PEK', 1)
    with pytest.raises(DataFormatError, match=r"scene\.csv"):
        read_trajectory_csv(_csv(tmp_path, rows))


def test_reader_rejects_invalid_utf8(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_bytes((HEADER + "\n" + _valid_rows()[0] + "\n").encode() + b"PEK\xff\xfe,1\n")
    with pytest.raises(DataFormatError, match=r"line 3: not valid UTF-8"):
        read_trajectory_csv(path)


# -------------------------------------------------------------------------- traffic light
def _tl_rows() -> list[str]:
    return [f"PEK,{T0!r},400005.0,4700005.0,E,lane_1,RED,3.5,,,green,,yizhuang#4-1",
            f"PEK,{T0 + 0.1!r},400005.0,4700005.0,E,lane_1,Yellow,2.0,RED,1.5,GREEN,0.5,yizhuang#4-1"]


def test_traffic_light_reader_maps_empty_cells(tmp_path):
    table = read_traffic_light_csv(_csv(tmp_path, _tl_rows(), header=TL_HEADER))
    assert list(table.columns) == [*schema.TRAFFIC_LIGHT_COLUMNS, "line"]
    assert table["color_1"].tolist() == [LightColor.RED, LightColor.YELLOW]
    assert table["color_2"].tolist() == [LightColor.UNKNOWN, LightColor.RED]
    assert table["color_3"].tolist() == [LightColor.GREEN, LightColor.GREEN]
    assert np.isnan(table["remain_2"].iloc[0]) and table["remain_2"].iloc[1] == 1.5
    assert np.isnan(table["remain_3"].iloc[0])
    for c in ("color_1", "color_2", "color_3"):
        assert table[c].dtype == np.int8
    for c in ("remain_1", "timestamp", "x", "y"):
        assert table[c].dtype == np.float64
    for c in ("city", "direction", "lane_id", "intersect_id"):
        assert table[c].dtype == object


def test_traffic_light_header_only_is_empty_table(tmp_path):
    table = read_traffic_light_csv(_write(tmp_path / "tl.csv", TL_HEADER + "\n"))
    assert len(table) == 0
    assert list(table.columns) == [*schema.TRAFFIC_LIGHT_COLUMNS, "line"]
    assert table["color_1"].dtype == np.int8 and table["remain_1"].dtype == np.float64
    assert table["lane_id"].dtype == object and table["line"].dtype == np.int64


def test_traffic_light_zero_byte_file_rejected(tmp_path):
    with pytest.raises(DataFormatError, match=r"tl\.csv: traffic-light file is empty \(0 bytes\)"):
        read_traffic_light_csv(_write(tmp_path / "tl.csv", ""))


def test_traffic_light_unknown_colour_rejected(tmp_path):
    rows = _tl_rows()
    rows[1] = rows[1].replace("Yellow", "BLUE")
    with pytest.raises(DataFormatError, match=r"line 3, field 'color_1': unknown color_1 'BLUE'; expected one of "
                                              r"RED, YELLOW, GREEN or empty"):
        read_traffic_light_csv(_csv(tmp_path, rows, header=TL_HEADER))


@pytest.mark.parametrize("column, old, new", [("x", "400005.0", "nan"), ("y", "4700005.0", "inf"),
                                              ("timestamp", repr(T0 + 0.1), "")])
def test_traffic_light_nonfinite_position_or_time_rejected(tmp_path, column, old, new):
    rows = _tl_rows()
    rows[1] = rows[1].replace(old, new, 1)
    with pytest.raises(DataFormatError, match=rf"line 3, field '{column}'"):
        read_traffic_light_csv(_csv(tmp_path, rows, header=TL_HEADER))


def test_traffic_light_bad_remain_rejected(tmp_path):
    rows = _tl_rows()
    rows[0] = rows[0].replace("RED,3.5", "RED,soon")
    with pytest.raises(DataFormatError, match=r"line 2, field 'remain_1': cannot parse 'soon'.*leave the cell empty"):
        read_traffic_light_csv(_csv(tmp_path, rows, header=TL_HEADER))


# --------------------------------------------------------------------------------- writer
def test_trajectory_round_trip(tmp_path):
    table = _trajectory_table({"1": "AV", "2": "TARGET_AGENT", "x y": "OTHERS", "q,\"z\"": "AGENT_5"}, 6)
    path = write_trajectory_csv(table, tmp_path / "t.csv")
    back = read_trajectory_csv(path)
    assert tables_equal(back, table)
    assert back["line"].tolist() == list(range(2, 2 + len(table)))
    assert "line" not in path.read_text().splitlines()[0]


def test_cooperative_round_trip(tmp_path):
    table = _trajectory_table({"1": "AV", "2": "TARGET_AGENT"}, 4, cooperative=True)
    back = read_trajectory_csv(write_trajectory_csv(table, tmp_path / "c.csv"), cooperative=True)
    assert tables_equal(back, table)


def test_traffic_light_round_trip(tmp_path):
    table = _traffic_light_table(5)
    path = write_traffic_light_csv(table, tmp_path / "tl.csv")
    text = path.read_text().splitlines()
    assert text[0] == TL_HEADER
    assert ",," in text[2]  # UNKNOWN colour and NaN remain are empty cells
    assert tables_equal(read_traffic_light_csv(path), table)


def test_writer_writes_upper_case_names_and_repr_floats(tmp_path):
    table = _trajectory_table({"1": "AV"}, 1)
    text = write_trajectory_csv(table, tmp_path / "t.csv").read_text().splitlines()
    cells = text[1].split(",")
    assert cells[3:6] == ["VEHICLE", "CAR", "AV"]
    assert cells[6] == repr(float(table["x"].iloc[0]))


def test_writer_rejects_nan_and_padded_strings(tmp_path):
    table = _trajectory_table({"1": "AV"}, 2)
    bad = table.copy()
    bad.loc[1, "y"] = np.nan
    with pytest.raises(DataFormatError, match=r"field 'y': trajectory table: non-finite value nan at row 1"):
        write_trajectory_csv(bad, tmp_path / "t.csv")
    bad = table.copy()
    bad.loc[0, "id"] = " 1"
    with pytest.raises(DataFormatError, match=r"field 'id'.*surrounding whitespace"):
        write_trajectory_csv(bad, tmp_path / "t.csv")


def test_as_trajectory_table_accepts_names_codes_and_str_dtype():
    df = pd.DataFrame({c: [] for c in schema.TRAJECTORY_COLUMNS})
    frame = pd.DataFrame(dict(city=["PEK"], timestamp=[T0], id=pd.Series(["5"], dtype="str"), type=["vehicle"],
                              sub_type=[int(SubType.VAN)], tag=["AV"], x=[1], y=[2.0], z=[0.0], length=[1.0],
                              width=[1.0], height=[1.0], theta=[0.0], v_x=[0.0], v_y=[0.0],
                              intersect_id=["yizhuang#1-1"]))
    table = as_trajectory_table(frame)
    assert table["id"].dtype == object and table["x"].dtype == np.float64
    assert table["sub_type"].tolist() == [SubType.VAN] and table["type"].tolist() == [AgentType.VEHICLE]
    assert table["line"].tolist() == [-1]
    with pytest.raises(DataFormatError, match="missing column"):
        as_trajectory_table(df.drop(columns=["x"]))
    with pytest.raises(DataFormatError, match=r"field 'tag'.*code 42 at row 0"):
        as_trajectory_table(frame.assign(tag=[42]))


# ------------------------------------------------------------------------------- fragment
def test_fragment_properties_and_validate():
    frag = _fragment().validate()
    assert frag.city == "PEK" and frag.intersect_id == "yizhuang#4-1"


def test_fragment_equals_ignores_line_and_sources():
    a = _fragment()
    b = dataclasses.replace(a, vehicle=a.vehicle.assign(line=np.arange(len(a.vehicle)) + 2),
                            sources={"vehicle": Path("x.csv")})
    assert a.equals(b)
    assert not a.equals(dataclasses.replace(a, scene_id="8"))
    assert not a.equals(dataclasses.replace(a, traffic_lights=None))
    changed = a.infrastructure.copy()
    changed.loc[0, "x"] += 1e-9
    assert not a.equals(dataclasses.replace(a, infrastructure=changed))


def test_fragment_equals_compares_dtypes():
    a = _fragment()
    b = dataclasses.replace(a, vehicle=a.vehicle.astype({"tag": np.int64}))
    assert not a.equals(b)


def test_fragment_rejects_no_av():
    a = _fragment()
    veh = a.vehicle.copy()
    veh.loc[veh["tag"] == Tag.AV, "tag"] = np.int8(Tag.OTHERS)
    with pytest.raises(DataFormatError, match=r"field 'tag': scene 7: no AV row"):
        dataclasses.replace(a, vehicle=veh, sources={"vehicle": Path("v.csv")}).validate()


def test_fragment_rejects_two_av_ids():
    a = _fragment()
    veh = a.vehicle.copy()
    veh.loc[veh["id"] == "12", "tag"] = np.int8(Tag.AV)
    with pytest.raises(DataFormatError, match=r"2 different ids are tagged AV \('10', '12'\)"):
        dataclasses.replace(a, vehicle=veh).validate()


def test_fragment_rejects_no_target_agent():
    a = _fragment()
    veh = a.vehicle[a.vehicle["tag"] != Tag.TARGET_AGENT].reset_index(drop=True)
    with pytest.raises(DataFormatError, match="no TARGET_AGENT row"):
        dataclasses.replace(a, vehicle=veh).validate()


@pytest.mark.parametrize("column, value", [("intersect_id", "yizhuang#5-1"), ("city", "SHA")])
def test_fragment_rejects_inconsistent_views(column, value):
    a = _fragment()
    infra = as_trajectory_table(a.infrastructure.assign(**{column: value}))
    frag = dataclasses.replace(a, infrastructure=infra, sources={"infrastructure": Path("/d/i.csv")})
    with pytest.raises(DataFormatError, match=rf"i\.csv, field '{column}': .*inconsistent {column}.*"
                                              rf"infrastructure: '{value}'"):
        frag.validate()


def test_fragment_rejects_wrong_dtypes():
    a = _fragment()
    with pytest.raises(DataFormatError, match=r"field 'x'.*dtype must be float64"):
        dataclasses.replace(a, vehicle=a.vehicle.astype({"x": np.float32})).validate()
    # pandas >= 3 infers its "str" dtype for new string columns; the schema wants object
    with pytest.raises(DataFormatError, match=r"field 'city'.*dtype must be object, got str.*as_trajectory_table"):
        dataclasses.replace(a, vehicle=a.vehicle.assign(city="PEK")).validate()


# -------------------------------------------------------------------------------- dataset
def _dataset(tmp_path: Path, *, layout="data", splits=("train", "val", "test_obs"), scenes=("2", "10", "1"),
             frames=None) -> Path:
    root = tmp_path / "tfd"
    for split in splits:
        for sid in scenes:
            n = frames or (3 if split == "test_obs" else 6)
            write_fragment(_fragment(sid, split, n), root, layout=layout)
    _minimal_map(root / "maps" / "yizhuang_hdmap4.json")
    return root


@pytest.mark.parametrize("layout", ["data", "flat"])
def test_layout_detected_and_logged(tmp_path, caplog, layout):
    root = _dataset(tmp_path, layout=layout)
    with caplog.at_level(logging.INFO, logger="coplan.data.tfd"):
        ds = TFDDataset(root)
    assert ds.layout == layout
    assert ds.root == root
    assert ds.splits == ("train", "val", "test_obs")
    assert any(f"layout {layout!r}" in r.getMessage() and r.levelno == logging.INFO for r in caplog.records)


def test_layout_with_data_level(tmp_path):
    root = _dataset(tmp_path, layout="data", splits=("train",))
    ds = TFDDataset(root)
    paths = ds.paths("2", "train")
    coop = root / schema.COOPERATIVE_ROOT
    assert paths["vehicle"] == coop / "vehicle-trajectories" / "train" / "data" / "2.csv"
    assert paths["infrastructure"] == coop / "infrastructure-trajectories" / "train" / "data" / "2.csv"
    assert paths["traffic_light"] == coop / "traffic-light" / "train" / "2.csv"


def test_layout_without_data_level(tmp_path):
    root = _dataset(tmp_path, layout="flat", splits=("val",))
    ds = TFDDataset(root)
    assert ds.layout == "flat"
    assert ds.paths("10", "val")["vehicle"] == root / schema.COOPERATIVE_ROOT / "vehicle-trajectories" / "val" / "10.csv"
    assert ds.load("10", "val").equals(_fragment("10", "val", 6))


def test_traffic_light_with_data_level_found(tmp_path):
    root = _dataset(tmp_path, splits=("train",))
    tl = root / schema.COOPERATIVE_ROOT / "traffic-light" / "train"
    (tl / "data").mkdir()
    for p in tl.glob("*.csv"):
        p.rename(tl / "data" / p.name)
    ds = TFDDataset(root)
    assert ds.paths("1", "train")["traffic_light"] == tl / "data" / "1.csv"
    assert ds.load("1", "train").traffic_lights is not None


@pytest.mark.parametrize("layout", ["data", "flat"])
@pytest.mark.parametrize("split", ["train", "val", "test_obs"])
def test_fragment_round_trip(tmp_path, layout, split):
    frag = _fragment("42", split, frames=3 if split == "test_obs" else 8)
    written = write_fragment(frag, tmp_path / "root", layout=layout)
    assert set(written) == {"vehicle", "infrastructure", "cooperative", "traffic_light"}
    loaded = TFDDataset(tmp_path / "root").load("42", split)
    assert loaded.equals(frag)
    assert loaded.sources == written
    assert loaded.vehicle["line"].tolist() == list(range(2, 2 + len(frag.vehicle)))


def test_root_can_be_the_cooperative_folder(tmp_path):
    root = _dataset(tmp_path, splits=("train",))
    ds = TFDDataset(root / schema.COOPERATIVE_ROOT)
    assert ds.root == root
    assert ds.scene_ids("train") == ["1", "2", "10"]
    assert ds.map_path("yizhuang#4-1") == root / "maps" / "yizhuang_hdmap4.json"


def test_scene_ids_natural_numeric_order(tmp_path):
    root = _dataset(tmp_path, splits=("train",), scenes=("10", "9", "100", "1"))
    ds = TFDDataset(root)
    assert ds.scene_ids("train") == ["1", "9", "10", "100"]
    assert ds.num_scenes("train") == 4


def test_test_obs_split_has_fewer_frames(tmp_path):
    root = _dataset(tmp_path)
    ds = TFDDataset(root)
    n_obs = ds.load("1", "test_obs").vehicle["timestamp"].nunique()
    n_val = ds.load("1", "val").vehicle["timestamp"].nunique()
    assert n_obs < n_val


def test_iter_fragments_yields_all_in_order(tmp_path):
    ds = TFDDataset(_dataset(tmp_path, splits=("val",)))
    assert [f.scene_id for f in ds.iter_fragments("val")] == ["1", "2", "10"]


def test_optional_views_absent_are_none(tmp_path):
    frag = _fragment("5", "train", cooperative=False, lights=False)
    written = write_fragment(frag, tmp_path)
    assert set(written) == {"vehicle", "infrastructure"}
    loaded = TFDDataset(tmp_path).load("5", "train")
    assert loaded.cooperative is None and loaded.traffic_lights is None
    assert loaded.equals(frag)


def test_load_is_lazy(tmp_path):
    root = _dataset(tmp_path, splits=("train",))
    bad = root / schema.COOPERATIVE_ROOT / "vehicle-trajectories" / "train" / "data" / "2.csv"
    bad.write_text("garbage")
    ds = TFDDataset(root)  # nothing is read yet
    assert ds.scene_ids("train") == ["1", "2", "10"]
    ds.load("1", "train")
    with pytest.raises(DataFormatError, match=r"2\.csv"):
        ds.load("2", "train")


def test_layout_error_names_paths(tmp_path):
    (tmp_path / "somewhere").mkdir()
    with pytest.raises(LayoutError, match=rf"{re.escape(str(tmp_path / 'somewhere' / schema.COOPERATIVE_ROOT))}.*"
                                          r"vehicle-trajectories"):
        TFDDataset(tmp_path / "somewhere")


def test_layout_error_when_no_split_folder(tmp_path):
    (tmp_path / schema.COOPERATIVE_ROOT / "vehicle-trajectories" / "training").mkdir(parents=True)
    with pytest.raises(LayoutError, match=r"no split folder.*train.*val.*test_obs.*found only 'training'"):
        TFDDataset(tmp_path)


def test_missing_split_lists_present(tmp_path):
    ds = TFDDataset(_dataset(tmp_path, splits=("train", "val")))
    with pytest.raises(LayoutError, match=r"split 'test_obs' is absent: no folder .*vehicle-trajectories/test_obs; "
                                          r"present splits: train, val"):
        ds.scene_ids("test_obs")


def test_empty_split_folder_is_layout_error(tmp_path):
    root = _dataset(tmp_path, splits=("train",))
    empty = root / schema.COOPERATIVE_ROOT / "vehicle-trajectories" / "val" / "data"
    empty.mkdir(parents=True)
    ds = TFDDataset(root)
    assert ds.splits == ("train", "val")
    with pytest.raises(LayoutError, match=rf"split 'val' has no vehicle CSV files: looked in {re.escape(str(empty))}"):
        ds.scene_ids("val")


def test_no_csv_anywhere_is_layout_error(tmp_path):
    (tmp_path / schema.COOPERATIVE_ROOT / "vehicle-trajectories" / "train" / "data").mkdir(parents=True)
    with pytest.raises(LayoutError, match="no vehicle CSV files in any split"):
        TFDDataset(tmp_path)


def test_vehicle_without_infrastructure_names_both(tmp_path):
    root = _dataset(tmp_path, splits=("train",))
    infra = root / schema.COOPERATIVE_ROOT / "infrastructure-trajectories" / "train" / "data" / "10.csv"
    infra.unlink()
    ds = TFDDataset(root)
    vfile = root / schema.COOPERATIVE_ROOT / "vehicle-trajectories" / "train" / "data" / "10.csv"
    with pytest.raises(LayoutError, match=rf"vehicle file {re.escape(str(vfile))} has no infrastructure file: "
                                          rf"looked for {re.escape(str(infra))}"):
        ds.scene_ids("train")
    with pytest.raises(LayoutError, match=re.escape(str(infra))):
        ds.paths("10", "train")


def test_unknown_scene_names_path(tmp_path):
    ds = TFDDataset(_dataset(tmp_path, splits=("train",)))
    with pytest.raises(LayoutError, match=r"scene '99' is not in split 'train': no file .*99\.csv"):
        ds.load("99", "train")


def test_map_path_from_intersect_id(tmp_path):
    ds = TFDDataset(_dataset(tmp_path, splits=("train",)))
    assert ds.map_path("yizhuang#4-1") == ds.root / "maps" / "yizhuang_hdmap4.json"
    assert ds.map_path("yizhuang#4") == ds.root / "maps" / "yizhuang_hdmap4.json"


def test_map_path_missing_names_expected_file(tmp_path):
    ds = TFDDataset(_dataset(tmp_path, splits=("train",)))
    expected = ds.root / "maps" / "yizhuang_hdmap12.json"
    with pytest.raises(LayoutError, match=rf"expected {re.escape(str(expected))}.*yizhuang_hdmap4\.json"):
        ds.map_path("yizhuang#12-3")
    with pytest.raises(DataFormatError, match="not of the form"):
        ds.map_path("yizhuang-12")


def test_hdmap_parsed_once_and_cached(tmp_path):
    ds = TFDDataset(_dataset(tmp_path, splits=("train",)))
    m1 = ds.hdmap("yizhuang#4-1")
    m2 = ds.hdmap("yizhuang#4-2")
    assert m1 is m2
    assert set(m1.lanes) == {"l1"}


def test_write_fragment_rejects_bad_arguments(tmp_path):
    frag = _fragment()
    with pytest.raises(ConfigError, match="layout must be"):
        write_fragment(frag, tmp_path, layout="nested")
    with pytest.raises(ConfigError, match="split must be one of"):
        write_fragment(dataclasses.replace(frag, split="test"), tmp_path)
    with pytest.raises(ConfigError, match="cannot be used as a file name"):
        write_fragment(dataclasses.replace(frag, scene_id="../x"), tmp_path)


# ------------------------------------------------------------------ bulk float formatting
def _hard_floats(seed: int = 0, n: int = 20000) -> np.ndarray:
    """float64 values that stress a shortest round-trip formatter."""
    rng = np.random.default_rng(seed)
    bits = rng.integers(0, 2**63, n, dtype=np.uint64) | (rng.integers(0, 2, n, dtype=np.uint64) << np.uint64(63))
    random_bits = bits.view(np.float64)
    parts = [
        random_bits[np.isfinite(random_bits)],  # every exponent, subnormals included
        rng.random(n) * 1e-310, -rng.random(200) * 5e-324 * 2**20,  # subnormals
        np.array([0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, 2.225073858507201e-308,
                  1.7976931348623157e308, -1.7976931348623157e308, 0.1, 0.2, 0.3, 1 / 3, 2 / 3,
                  1e16, 1e-5, 1e-4, 0.0001234, 9999999999999998.0, 1e15, 123456789012345678.0, 1.5e300]),
        10.0 ** np.arange(-323, 309), 2.0 ** np.arange(-1074, 1024),
        np.nextafter(10.0 ** np.arange(-300, 300), np.inf), np.nextafter(10.0 ** np.arange(-300, 300), -np.inf),
        np.nextafter(2.0 ** np.arange(-1000, 1000), np.inf), np.nextafter(2.0 ** np.arange(-1000, 1000), -np.inf),
        rng.integers(-2**62, 2**62, n).astype(np.float64), rng.integers(-10**6, 10**6, n).astype(np.float64),
        np.concatenate([np.round(rng.standard_normal(n // 8) * 10.0 ** rng.integers(-12, 20, n // 8), k)
                        for k in range(8)]),  # short decimals
        np.array([float(f"{m:.{d}g}") for d in (15, 16, 17)
                  for m in rng.random(2000) * 10.0 ** rng.integers(-5, 18, 2000)]),
        np.array([2.0**48 + 0.125 + k for k in range(-500, 500)] + [(2**52 + 2 * k + 1) / 8 for k in range(500)]),
        T0 + np.arange(n) * 0.1, 400000.0 + rng.random(n) * 100.0, rng.standard_normal(n),  # what a scene holds
        rng.choice([-1.0, 1.0], n) * 10.0 ** rng.uniform(-300, 300, n),
    ]
    return np.concatenate(parts)


def test_bulk_float_formatter_spells_repr_exactly():
    from coplan.data.tfd import _float_cells

    values = _hard_floats()
    values = np.concatenate([values, -values])
    chars, valid = _float_cells(values)
    got = [bytes(c[ok]).decode("ascii") for c, ok in zip(chars, valid)]
    want = list(map(repr, values.tolist()))
    bad = [(w, g) for w, g in zip(want, got) if w != g]
    assert not bad, bad[:10]
    chars, valid = _float_cells(np.array([np.nan, 1.0, np.nan]))
    assert valid.sum(axis=1).tolist() == [0, 3, 0]  # NaN: an empty cell


@pytest.mark.parametrize("seed", [0, 1])
def test_writer_floats_read_back_bit_identical_and_as_repr(tmp_path, seed):
    values = _hard_floats(seed, n=4000)
    values = values[np.isfinite(values)]
    n = values.size // 9
    rng = np.random.default_rng(seed)
    cols = {c: rng.permutation(values)[:n] for c in ("x", "y", "z", "length", "width", "height", "theta", "v_x", "v_y")}
    frame = pd.DataFrame({"city": "PEK", "timestamp": T0 + np.arange(n) * 0.1, "id": "7", "type": "VEHICLE",
                          "sub_type": "CAR", "tag": "OTHERS", **cols, "intersect_id": "yizhuang#4-1"})
    table = as_trajectory_table(frame)
    path = write_trajectory_csv(table, tmp_path / "f.csv")
    for back in (read_trajectory_csv(path), read_trajectory_csv(path, _exact=True)):
        for c in cols:
            assert np.array_equal(back[c].to_numpy().view(np.uint64), table[c].to_numpy().view(np.uint64)), c
    # the same bytes as writing every float with repr
    lines = [",".join(schema.TRAJECTORY_COLUMNS)]
    for r in table.itertuples(index=False):
        d = r._asdict()
        lines.append(",".join([d["city"], repr(d["timestamp"]), d["id"], "VEHICLE", "CAR", "OTHERS"]
                              + [repr(float(d[c])) for c in cols] + [d["intersect_id"]]))
    assert path.read_text(encoding="utf-8") == "\n".join(lines) + "\n"


def test_writer_keeps_negative_zero_and_nan_remain_cells(tmp_path):
    table = _traffic_light_table(4)
    table.loc[0, "x"] = -0.0
    table.loc[1, "remain_2"] = -0.0
    path = write_traffic_light_csv(table, tmp_path / "tl.csv")
    back = read_traffic_light_csv(path)
    assert np.signbit(back["x"].iloc[0]) and np.signbit(back["remain_2"].iloc[1])
    assert tables_equal(back, table)
    assert path.read_text().splitlines()[1].split(",")[2] == "-0.0"
