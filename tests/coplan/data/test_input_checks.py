"""Bad TFD input, as a new user meets it (issue 15): each case is a clear ``coplan.errors``
exception naming the file, line and field, or a documented repair with a ``CoplanWarning``."""
from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from coplan.data import TFDDataset, build_samples, segment_map
from coplan.errors import CorruptSceneError, DataFormatError, DimensionWarning, MapError, ShapeError

FIXTURE = Path(__file__).resolve().parents[2] / "fixtures" / "tfd_mini"
VIEWS = "cooperative-vehicle-infrastructure"
COLUMNS = "city,timestamp,id,type,sub_type,tag,x,y,z,length,width,height,theta,v_x,v_y,intersect_id".split(",")


@pytest.fixture()
def root(tmp_path) -> Path:
    out = tmp_path / "tfd"
    shutil.copytree(FIXTURE, out)
    return out


def _csv(root: Path, view: str = "vehicle", scene: str = "10001", split: str = "train") -> Path:
    return root / VIEWS / f"{view}-trajectories" / split / "data" / f"{scene}.csv"


def _edit(path: Path, edit) -> None:
    """Apply ``edit(cells: dict) -> dict | None`` to every data row of a trajectory CSV."""
    lines = path.read_text().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        cells = dict(zip(COLUMNS, line.split(",")))
        new = edit(cells)
        out.append(",".join((new or cells)[c] for c in COLUMNS))
    path.write_text("\n".join(out) + "\n")


def _line_of(path: Path, predicate) -> int:
    """1-based file line of the first data row where ``predicate(cells)`` holds."""
    for n, line in enumerate(path.read_text().splitlines()[1:], start=2):
        if predicate(dict(zip(COLUMNS, line.split(",")))):
            return n
    raise AssertionError("no such row")


# ------------------------------------------------------------------ item 2: swapped sizes
def test_swapped_length_and_width_are_repaired_with_a_dimension_warning(root):
    path = _csv(root)

    def swap(c):
        if c["id"] == "100003":  # a car, 4.6 x 1.9 m
            c["length"], c["width"] = "1.80", "4.50"

    _edit(path, swap)
    with pytest.warns(DimensionWarning, match=r"10001\.csv.*'100003' \(VEHICLE, 1\.8 m long, 4\.5 m wide\)"):
        fragment = TFDDataset(root).load("10001", "train")
    rows = fragment.vehicle[fragment.vehicle["id"] == "100003"]
    assert (rows["length"] == 4.5).all() and (rows["width"] == 1.8).all()
    others = fragment.vehicle[fragment.vehicle["id"] != "100003"]
    assert (others["length"] >= others["width"] - 0.1).all()  # the rest left as written
    # the samples carry the repaired box
    ds = TFDDataset(root)
    samples = build_samples(fragment, segment_map(ds.hdmap(fragment.intersect_id)))
    fused = samples.arrays.fused
    row = int(np.flatnonzero(fused.ids == "100003")[0]) if "100003" in fused.ids else None
    if row is not None:
        assert fused.sizes[row, 0] == pytest.approx(4.5) and fused.sizes[row, 1] == pytest.approx(1.8)


def test_a_box_too_wide_either_way_is_kept_and_warned(root):
    def wide(c):
        if c["id"] == "100003":
            c["length"], c["width"] = "5.00", "6.00"

    _edit(_csv(root), wide)
    with pytest.warns(DimensionWarning, match="whichever way round.*'100003'"):
        fragment = TFDDataset(root).load("10001", "train")
    assert (fragment.vehicle.loc[fragment.vehicle["id"] == "100003", "width"] == 6.0).all()


def test_plausible_boxes_give_no_dimension_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error", DimensionWarning)
        ds = TFDDataset(FIXTURE)
        for split in ds.splits:
            for sid in ds.scene_ids(split):
                ds.load(sid, split)


# ------------------------------------------------------------------ item 3: silently accepted
def test_two_target_agents_at_the_same_time_are_a_corrupt_scene(root):
    path = _csv(root)
    _edit(path, lambda c: {**c, "tag": "TARGET_AGENT"} if c["id"] == "100003" else None)
    line = _line_of(path, lambda c: c["id"] == "100003")
    with pytest.raises(CorruptSceneError, match=rf"10001\.csv, line {line}, field 'tag'.*2 different ids are "
                                                r"tagged TARGET_AGENT") as info:
        TFDDataset(root).load("10001", "train")
    assert info.value.reason == "several_target_agents"


def test_a_target_reidentified_under_a_new_id_is_one_target(root):
    # The TARGET_AGENT's rows after 5 s carry a new id: the vehicle's sensor re-identified it.
    path = _csv(root)
    t0 = float(path.read_text().splitlines()[1].split(",")[1])
    _edit(path, lambda c: {**c, "id": "199999"} if c["id"] == "100002" and float(c["timestamp"]) > t0 + 5 else None)
    fragment = TFDDataset(root).load("10001", "train")
    assert set(fragment.vehicle.loc[fragment.vehicle["tag"] == 1, "id"]) == {"100002", "199999"}


def test_an_av_at_300_m_per_s_names_line_and_field(root):
    path = _csv(root)
    t0 = float(path.read_text().splitlines()[1].split(",")[1])
    hit = lambda c: c["tag"] == "AV" and abs(float(c["timestamp"]) - (t0 + 2.0)) < 1e-3  # noqa: E731
    _edit(path, lambda c: {**c, "v_x": "300.0"} if hit(c) else None)
    line = _line_of(path, hit)
    with pytest.raises(DataFormatError, match=rf"10001\.csv, line {line}, field 'v_x'.*300\.\d* m/s"):
        TFDDataset(root).load("10001", "train")


def test_a_shifted_infrastructure_clock_is_refused(root):
    path = _csv(root, "infrastructure")
    _edit(path, lambda c: {**c, "timestamp": f"{float(c['timestamp']) + 3600.0:.2f}"})
    with pytest.raises(DataFormatError,
                       match=r"infrastructure.*10001\.csv, line \d+, field 'timestamp'.*3600.* s outside.*shifted"):
        TFDDataset(root).load("10001", "train")


def test_a_view_that_starts_late_is_not_a_shifted_clock(root):
    # The infrastructure missed the first 3 s (and the lights the last 3 s): missing frames, not a shift.
    t0 = float(_csv(root).read_text().splitlines()[1].split(",")[1])
    path = _csv(root, "infrastructure")
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:1] + [x for x in lines[1:] if float(x.split(",")[1]) >= t0 + 3.0]) + "\n")
    lights = root / VIEWS / "traffic-light" / "train" / "10001.csv"
    lines = lights.read_text().splitlines()
    lights.write_text("\n".join(lines[:1] + [x for x in lines[1:] if float(x.split(",")[1]) < t0 + 7.0]) + "\n")
    fragment = TFDDataset(root).load("10001", "train")
    assert fragment.infrastructure["timestamp"].min() >= t0 + 3.0


def test_a_traffic_light_lane_going_back_in_time_is_refused(root):
    path = root / VIEWS / "traffic-light" / "train" / "10001.csv"
    lines = path.read_text().splitlines()
    lines[1], lines[40] = lines[40], lines[1]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError, match=r"10001\.csv, line \d+, field 'timestamp'.*lane_id"):
        TFDDataset(root).load("10001", "train")


def test_a_map_point_at_1e300_is_a_map_error(root):
    path = root / "maps" / "yizhuang_hdmap1.json"
    text = path.read_text()
    first = text.index('"(') + 2
    path.write_text(text[:first] + "1e300" + text[text.index(",", first):])
    ds = TFDDataset(root)
    with pytest.raises(MapError, match=r"yizhuang_hdmap1\.json, field '.*\[0\]'.*beyond the plausible range"):
        ds.hdmap("yizhuang#1-1")


def test_split_polyline_refuses_a_point_at_1e300():
    from coplan.geometry import split_polyline

    with pytest.raises(ShapeError, match=r"more than 1000000 pieces.*point 1"):
        split_polyline(np.array([[0.0, 0.0], [1e300, 0.0]]), 20.0, 21)
    with pytest.raises(ShapeError):
        split_polyline(np.array([[0.0, 0.0], [1e300, 1e300], [-1e300, 0.0]]), 20.0, 21)


# ------------------------------------------------------------------ crashes -> coplan errors
def test_a_stray_timestamp_0_in_a_tracks_first_row_is_a_data_format_error(root):
    # Among real timestamps (~1.6e9 s), a 0 asked build_samples for a 1.6e10-frame grid (MemoryError).
    path = _csv(root)
    line = _line_of(path, lambda c: c["id"] == "100003")
    lines = path.read_text().splitlines()
    cells = lines[line - 1].split(",")
    cells[1] = "0.0"
    lines[line - 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    ds = TFDDataset(root)
    with pytest.raises(DataFormatError, match=rf"10001\.csv, line {line}, field 'timestamp'.*span"):
        ds.load("10001", "train")
    fragment = ds.load("10001", "train", validate=False)  # the sample builder bounds the span itself
    with pytest.raises(DataFormatError, match=r"10001\.csv, line \d+, field 'timestamp'.*at most 20 s"):
        build_samples(fragment, segment_map(ds.hdmap(fragment.intersect_id)))


def test_ego_frenet_state_refuses_an_overflowing_speed(fixture_samples):
    import dataclasses

    from coplan.candidates import ego_frenet_state
    from coplan.route import ego_route
    from coplan.types import AgentState

    scene = fixture_samples[0].scene
    route = ego_route(scene)
    states = scene.fused.states.copy()
    states[scene.ego_index, -1, AgentState.VX] = 1e200
    bad = dataclasses.replace(scene, fused=dataclasses.replace(scene.fused, states=states))
    with pytest.raises(ShapeError, match=r"ego velocity.*1e\+200.*'v_x'"):
        ego_frenet_state(bad, route)


def test_segment_map_refuses_a_lane_reaching_1e300():
    # An HDMap built in memory skips read_hdmap's checks; segmenting it asked numpy for a negative
    # repeat count (ValueError) before.
    from coplan.data.hdmap import read_hdmap
    import dataclasses

    m = read_hdmap(FIXTURE / "maps" / "yizhuang_hdmap1.json")
    lane_id = sorted(m.lanes)[0]
    lane = m.lanes[lane_id]
    far = lane.centerline.copy()
    far[-1] = [1e300, 0.0]
    bad = dataclasses.replace(m, lanes={**m.lanes, lane_id: dataclasses.replace(lane, centerline=far)})
    with pytest.raises(MapError, match=rf"yizhuang_hdmap1\.json, field 'LANE/{lane_id}/centerline'.*1e\+300"):
        segment_map(bad)


def test_a_commonroad_vertex_at_1e300_is_a_map_error(tmp_path):
    pytest.importorskip("commonroad")
    import re

    from coplan.data.commonroad import recorded_scenario

    src = FIXTURE.parent / "commonroad" / "USA_Peach-4_1_T-1_trimmed.xml"
    raw = src.read_bytes()
    m = re.search(rb"<lanelet id=\"(\d+)\">\s*<leftBound>\s*<point>\s*<x>([^<]+)</x>", raw)
    path = tmp_path / src.name
    path.write_bytes(raw[:m.start(2)] + b"1e300" + raw[m.end(2):])
    with pytest.raises(MapError, match=rf"{src.name}.*lanelet {m[1].decode()}/\w+_vertices\[0\].*beyond"):
        recorded_scenario(path)
