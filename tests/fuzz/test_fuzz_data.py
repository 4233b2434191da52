"""Fuzzing of every input format coplan reads, end to end (issue 15).

Each example corrupts a valid file and runs it through the whole data path a user runs:

* TFD CSVs in the simulator's layout (``tests/fixtures/tfd_mini``) and in the real release's
  (``tests/fixtures/v2x_seq_example``: empty AV fields, scientific notation):
  ``TFDDataset.load`` -> ``build_samples`` -> every sample's ``Scene``;
* HD-map JSON: ``read_hdmap`` -> ``segment_map``;
* CommonRoad XML (``tests/fixtures/commonroad``): ``coplan.sim.commonroad.load_recording`` -> ``scene()``.

What may come out: a result whose arrays are finite where valid; a ``CoplanError`` whose
message names the file (and a ``DataFormatError`` its line or field); ``CoplanWarning``s.
Anything else (a foreign exception, a NaN, a foreign warning) fails the example.

Profiles: the default run takes a few examples per target (``SHORT``, 56 in all); the slow
profile (``pytest -m slow tests/fuzz``) runs ``SLOW`` (6,000 in all). Both are derandomized,
so every run sees the same examples; ``--hypothesis-show-statistics`` prints the counts.
"""
from __future__ import annotations

import json
import re
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from coplan.errors import CoplanError, CoplanWarning, DataFormatError  # noqa: E402

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
VIEWS = "cooperative-vehicle-infrastructure"

SHORT = {"tfd_sim": 16, "tfd_real": 12, "map": 16, "commonroad": 12}
SLOW = {"tfd_sim": 2200, "tfd_real": 1400, "map": 2000, "commonroad": 400}


def _settings(n: int):
    return settings(max_examples=n, deadline=None, derandomize=True, database=None,
                    suppress_health_check=list(HealthCheck))


# -------------------------------------------------------------------------- mutations
_WEIRD = ["", " ", "nan", "NaN", "inf", "-inf", "1e300", "-1e300", "1e200", "0", "-0.0", "0.0", "1e-320",
          "300.0", "-5", "99999999999999999999", "1.7e9", "x", "AV", "TARGET_AGENT", "OTHERS", "VEHICLE",
          "PEDESTRIAN", "CAR", '"', '""', "a,b", "\u00e9", "12,", "(1, 2)", "#", "0x10", "1_000"]
_WEIRD_BYTES = [b"\xff", b"\x00", b"\xef\xbb\xbf", b"\r", b"\n\n", b",", b'"', b"\xc3\x28"]


def _cell_value(draw) -> str:
    return draw(st.one_of(st.sampled_from(_WEIRD),
                          st.floats(allow_nan=True, allow_infinity=True).map(repr),
                          st.integers(-10**20, 10**20).map(str),
                          st.text(max_size=6)))


@st.composite
def csv_mutations(draw, header: list[str], num_rows: int):
    """A list of edits to a CSV's lines (applied by ``_apply_csv``)."""
    # About half the edits keep the file well-formed (numbers stay numbers), so that the checks
    # after parsing and the sample builder see odd but readable data.
    kinds = st.sampled_from(["nudge"] * 6 + ["tag"] * 2 + ["delete", "swap", "shift", "column"]
                            + ["cell", "cell", "duplicate", "truncate", "bytes", "stray_time", "header"])
    edits = []
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(kinds)
        row = draw(st.integers(1, max(1, num_rows)))
        if kind == "cell":
            edits.append((kind, row, draw(st.integers(0, len(header) - 1)), _cell_value(draw)))
        elif kind == "nudge":  # a number scaled or moved, still a number
            edits.append((kind, row, draw(st.integers(0, len(header) - 1)),
                          draw(st.sampled_from([0.0, -1.0, 0.5, 2.0, 10.0, 1e3, 1e6])),
                          draw(st.sampled_from([0.0, 0.01, -0.1, 1.0, 5.0, 50.0, -300.0, 1e4]))))
        elif kind == "tag":
            edits.append((kind, row, draw(st.sampled_from(["AV", "TARGET_AGENT", "AGENT_1", "OTHERS"])),
                          draw(st.booleans())))
        elif kind in ("delete", "duplicate"):
            edits.append((kind, row))
        elif kind == "swap":
            edits.append((kind, row, draw(st.integers(1, max(1, num_rows)))))
        elif kind == "truncate":
            edits.append((kind, draw(st.floats(0.0, 1.0))))
        elif kind == "bytes":
            edits.append((kind, draw(st.floats(0.0, 1.0)), draw(st.sampled_from(_WEIRD_BYTES))))
        elif kind == "column":  # one column of every row of one id (or of the file)
            edits.append((kind, row, draw(st.sampled_from(header)), _cell_value(draw), draw(st.booleans())))
        elif kind == "shift":
            edits.append((kind, draw(st.sampled_from([0.04, 0.5, 1.5, 3.0, 30.0, 3600.0, -3600.0, 1e9]))))
        elif kind == "stray_time":
            edits.append((kind, row, draw(st.sampled_from(["0", "0.0", "1.0", "1e12", "-1.7e9"]))))
        else:
            edits.append((kind, draw(st.integers(0, len(header) - 1)), draw(st.sampled_from(["", "x", "id", "tag"]))))
    return edits


def _apply_csv(raw: bytes, edits) -> bytes:
    text = raw.decode("utf-8")
    lines = text.splitlines()
    header = lines[0].split(",")
    rows = lines[1:]
    tail: list[tuple[float, bytes]] = []
    cut = None
    for edit in edits:
        kind = edit[0]
        if not rows and kind not in ("truncate", "bytes", "header", "shift"):
            continue
        if kind == "cell":
            _, r, c, v = edit
            cells = rows[(r - 1) % len(rows)].split(",")
            cells[min(c, len(cells) - 1)] = v
            rows[(r - 1) % len(rows)] = ",".join(cells)
        elif kind == "nudge":
            _, r, c, scale, offset = edit
            cells = rows[(r - 1) % len(rows)].split(",")
            c = min(c, len(cells) - 1)
            try:
                cells[c] = repr(float(cells[c]) * scale + offset)
            except ValueError:
                continue  # a text column
            rows[(r - 1) % len(rows)] = ",".join(cells)
        elif kind == "tag":
            _, r, tag, whole_track = edit
            if "tag" not in header or "id" not in header:
                continue
            t, k = header.index("tag"), header.index("id")
            who = rows[(r - 1) % len(rows)].split(",")
            for i, line in enumerate(rows):
                cells = line.split(",")
                if max(t, k) < len(cells) and (i == (r - 1) % len(rows) or (whole_track and cells[k] == who[k])):
                    cells[t] = tag
                    rows[i] = ",".join(cells)
        elif kind == "delete":
            del rows[(edit[1] - 1) % len(rows)]
        elif kind == "duplicate":
            r = (edit[1] - 1) % len(rows)
            rows.insert(r, rows[r])
        elif kind == "swap":
            a, b = (edit[1] - 1) % len(rows), (edit[2] - 1) % len(rows)
            rows[a], rows[b] = rows[b], rows[a]
        elif kind == "truncate":
            cut = edit[1]
        elif kind == "bytes":
            tail.append((edit[1], edit[2]))
        elif kind == "column":
            _, r, name, v, one_id = edit
            if name not in header:
                continue
            c = header.index(name)
            key = header.index("id") if "id" in header else (header.index("lane_id") if "lane_id" in header else 0)
            who = rows[(r - 1) % len(rows)].split(",")
            target = who[key] if key < len(who) else None
            for i, line in enumerate(rows):
                cells = line.split(",")
                if c < len(cells) and (not one_id or (key < len(cells) and cells[key] == target)):
                    cells[c] = v
                    rows[i] = ",".join(cells)
        elif kind == "shift":
            if "timestamp" not in header:
                continue
            c = header.index("timestamp")
            for i, line in enumerate(rows):
                cells = line.split(",")
                try:
                    cells[c] = repr(float(cells[c]) + edit[1])
                except (ValueError, IndexError):
                    continue
                rows[i] = ",".join(cells)
        elif kind == "stray_time":
            if "timestamp" in header:
                cells = rows[(edit[1] - 1) % len(rows)].split(",")
                if header.index("timestamp") < len(cells):
                    cells[header.index("timestamp")] = edit[2]
                    rows[(edit[1] - 1) % len(rows)] = ",".join(cells)
        else:
            header[min(edit[1], len(header) - 1)] = edit[2]
    out = ("\n".join([",".join(header)] + rows) + "\n").encode("utf-8")
    for where, blob in tail:
        k = int(where * len(out))
        out = out[:k] + blob + out[k:]
    if cut is not None:
        out = out[: int(cut * len(out))]
    return out


# -------------------------------------------------------------------------- the oracle
def _located(exc: CoplanError, paths: list[Path]) -> bool:
    """The error names one of the input files; a DataFormatError also its line or field."""
    msg = str(exc)
    if not any(p.name in msg for p in paths):
        return False
    if isinstance(exc, DataFormatError):
        return exc.path is not None and (exc.row is not None or exc.field is not None
                                         or "UTF-8" in msg or "empty" in msg or "header" in msg
                                         or "not a readable" in msg)
    return True


def _finite(name: str, arr, valid=None) -> None:
    a = np.asarray(arr)
    if a.dtype.kind != "f":
        return
    if valid is not None:
        a = a[np.asarray(valid, bool)]
    assert np.isfinite(a).all(), f"{name}: NaN or inf in a result"


def _check_tracks(name: str, tracks) -> None:
    _finite(f"{name}.states", tracks.states, tracks.valid)
    _finite(f"{name}.sizes", tracks.sizes)
    _finite(f"{name}.timestamps", tracks.timestamps)


def _check_scene(scene) -> None:
    scene.validate()
    for name in ("fused", "vehicle", "infrastructure"):
        _check_tracks(name, getattr(scene, name))
    _finite("map.lane_segments", scene.map.lane_segments)
    _finite("map.polygons", scene.map.polygons)
    if scene.future is not None:
        _finite("future", scene.future, scene.future_valid)


# Outcomes per target ("result", "error: <class>", "warning: <class>"), written as JSON to the file
# named by $COPLAN_FUZZ_REPORT at the end of the module (for the counts in a report).
OUTCOMES: dict[str, dict[str, int]] = {}


@pytest.fixture(scope="module", autouse=True)
def _outcome_report():
    yield
    import os

    out = os.environ.get("COPLAN_FUZZ_REPORT")
    if out and OUTCOMES:
        Path(out).write_text(json.dumps(OUTCOMES, indent=1, sort_keys=True))


def _count(target: str, key: str) -> None:
    OUTCOMES.setdefault(target, {})
    OUTCOMES[target][key] = OUTCOMES[target].get(key, 0) + 1


def _run(paths: list[Path], body, target: str) -> str:
    """Run ``body()``; returns "result" or "error" and fails on anything the module docstring
    does not allow."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            body()
            outcome = "result"
            _count(target, "result")
        except CoplanError as exc:
            assert _located(exc, paths), f"{type(exc).__name__} without file/line/field: {exc}"
            outcome = "error"
            _count(target, f"error: {type(exc).__name__}")
    for w in caught:
        _count(target, f"warning: {w.category.__name__}")
    foreign = [w for w in caught if not issubclass(w.category, CoplanWarning)]
    assert not foreign, f"foreign warning(s): {[f'{w.category.__name__}: {w.message}' for w in foreign]}"
    return outcome


# -------------------------------------------------------------------------- TFD CSVs
_SEGMENTED: dict = {}


def _segmented(ds, intersect_id: str):
    """The fixture's segmented map, once per process (the TFD fuzz leaves the map alone)."""
    from coplan.data import segment_map

    key = (str(ds.map_path(intersect_id)),)
    if key not in _SEGMENTED:
        _SEGMENTED[key] = segment_map(ds.hdmap(intersect_id))
    return _SEGMENTED[key]


def _tfd_case(fixture: str, split: str, scene: str, data) -> None:
    from coplan.data import TFDDataset, build_samples

    base = FIXTURES / fixture
    files = {"vehicle": f"{VIEWS}/vehicle-trajectories/{split}/data/{scene}.csv",
             "infrastructure": f"{VIEWS}/infrastructure-trajectories/{split}/data/{scene}.csv",
             "traffic_light": f"{VIEWS}/traffic-light/{split}/{scene}.csv"}
    which = data.draw(st.lists(st.sampled_from(sorted(files)), min_size=1, max_size=2, unique=True))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "tfd"
        paths = []
        for view, rel in files.items():
            src, dst = base / rel, root / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            raw = src.read_bytes()
            if view in which:
                lines = raw.decode("utf-8").splitlines()
                raw = _apply_csv(raw, data.draw(csv_mutations(lines[0].split(","), len(lines) - 1)))
            dst.write_bytes(raw)
            paths.append(dst)
        (root / "maps").symlink_to(base / "maps", target_is_directory=True)

        def body():
            ds = TFDDataset(root)
            fragment = ds.load(scene, split, cooperative=False)
            samples = build_samples(fragment, _segmented(ds, fragment.intersect_id))
            for i in range(len(samples)):
                _check_scene(samples.sample(i).scene)

        _run(paths, body, f"tfd {fixture}")


def _tfd_sim(data):
    _tfd_case("tfd_mini", "val", "10004", data)


def _tfd_real(data):
    _tfd_case("v2x_seq_example", "val", "1001", data)


test_tfd_simulator_layout_short = _settings(SHORT["tfd_sim"])(given(data=st.data())(_tfd_sim))
test_tfd_release_layout_short = _settings(SHORT["tfd_real"])(given(data=st.data())(_tfd_real))
test_tfd_simulator_layout_slow = pytest.mark.slow(_settings(SLOW["tfd_sim"])(given(data=st.data())(_tfd_sim)))
test_tfd_release_layout_slow = pytest.mark.slow(_settings(SLOW["tfd_real"])(given(data=st.data())(_tfd_real)))


# -------------------------------------------------------------------------- map JSON
_MAP = FIXTURES / "tfd_mini" / "maps" / "yizhuang_hdmap1.json"
_POINT_VALUES = ["(1e300, 0)", "(-1e300, 1e300)", "(nan, 1)", "(inf, 0)", "(1, 2, 3, 4)", "(1,)", "()", "",
                 "(9.9e7, -9.9e7)", "(1e8, 0)", "(0, 0)", "(425944.0, 4735998.25)", "1, 2", "(1 2)", "(1e20, 5)"]
_JSON_VALUES = [None, True, 0, -1, 1.5, 1e300, "", "x", [], {}, ["(0, 0)"], [None], "LEFT", "STRAIGHT",
                "CITY_DRIVING", ["(0, 0)", "(0, 0)"], ["(0, 0)", "(1e300, 1e300)"]]


@st.composite
def map_mutations(draw, doc: dict):
    sections = [s for s in doc if isinstance(doc[s], dict) and doc[s]]
    edits = []
    for _ in range(draw(st.integers(1, 4))):
        section = draw(st.sampled_from(sections))
        key = draw(st.sampled_from(sorted(doc[section])))
        element = doc[section][key]
        fields = sorted(element) if isinstance(element, dict) else []
        kind = draw(st.sampled_from(["nudge"] * 5 + ["far", "reverse", "duplicate", "point", "point", "value",
                                                    "delete", "points"]))
        name = draw(st.sampled_from(fields)) if fields else None
        edits.append((kind, section, key, name, draw(st.integers(0, 50)),
                      draw(st.sampled_from(_POINT_VALUES)), draw(st.sampled_from(_JSON_VALUES)),
                      draw(st.floats(-1e9, 1e9))))
    text_edit = draw(st.one_of(st.none(), st.tuples(st.sampled_from(["truncate", "bytes"]), st.floats(0, 1),
                                                    st.sampled_from(_WEIRD_BYTES))))
    return edits, text_edit


def _apply_map(doc: dict, edits) -> dict:
    for kind, section, key, name, i, point, value, offset in edits:
        element = doc[section].get(key)
        if not isinstance(element, dict) or name is None or name not in element:
            continue
        points = element[name]
        if kind == "point" and isinstance(points, list) and points:
            points[i % len(points)] = point
        elif kind == "points" and isinstance(points, list):
            element[name] = points[: i % 3]
        elif kind == "far" and isinstance(points, list) and points:  # a plausible number, far away
            points[i % len(points)] = f"({425944.0 + offset!r}, {4735998.25 - offset!r})"
        elif kind == "nudge" and isinstance(points, list) and points:  # a point moved by up to 1 km
            j = i % len(points)
            try:
                x, y = (float(v) for v in str(points[j]).strip("()").split(",")[:2])
            except ValueError:
                continue
            points[j] = f"({x + offset * 1e-6!r}, {y - offset * 1e-6!r})"
        elif kind == "reverse" and isinstance(points, list):
            element[name] = points[::-1]
        elif kind == "duplicate" and isinstance(points, list) and points:
            element[name] = [points[0]] * len(points)
        elif kind == "delete":
            del element[name]
        else:
            element[name] = value
    return doc


def _map_case(data):
    from coplan.data.hdmap import read_hdmap
    from coplan.data.mapfeatures import segment_map

    doc = json.loads(_MAP.read_text())
    edits, text_edit = data.draw(map_mutations(doc))
    raw = json.dumps(_apply_map(doc, edits)).encode("utf-8")
    if text_edit is not None:
        kind, where, blob = text_edit
        k = int(where * len(raw))
        raw = raw[:k] if kind == "truncate" else raw[:k] + blob + raw[k:]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "yizhuang_hdmap1.json"
        path.write_bytes(raw)

        def body():
            m = segment_map(read_hdmap(path))
            m.validate()
            for name in ("lane_segments", "lane_left", "lane_right", "polygons"):
                _finite(name, getattr(m, name))

        _run([path], body, "map json")


test_map_json_short = _settings(SHORT["map"])(given(data=st.data())(_map_case))
test_map_json_slow = pytest.mark.slow(_settings(SLOW["map"])(given(data=st.data())(_map_case)))


# -------------------------------------------------------------------------- CommonRoad XML
_XML = FIXTURES / "commonroad" / "USA_Peach-4_1_T-1_trimmed.xml"
_NUMBER = re.compile(rb">(-?[0-9][0-9.eE+-]*)<")
_XML_VALUES = [b"nan", b"inf", b"-inf", b"1e300", b"-1e300", b"0", b"-1", b"", b"x", b"1e8", b"0.0", b"3.5e1"]


@st.composite
def xml_mutations(draw, count: int):
    edits = []
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["number"] * 6 + ["delete_line"] * 2 + ["truncate", "bytes"]))
        edits.append((kind, draw(st.integers(0, count - 1)), draw(st.sampled_from(_XML_VALUES)),
                      draw(st.floats(0, 1)), draw(st.sampled_from(_WEIRD_BYTES))))
    return edits


def _apply_xml(raw: bytes, edits) -> bytes:
    for kind, i, value, where, blob in edits:
        numbers = list(_NUMBER.finditer(raw))
        if kind == "number" and numbers:
            m = numbers[i % len(numbers)]
            raw = raw[:m.start(1)] + value + raw[m.end(1):]
        elif kind == "delete_line":
            lines = raw.split(b"\n")
            del lines[int(where * (len(lines) - 1))]
            raw = b"\n".join(lines)
        elif kind == "truncate":
            raw = raw[: int(where * len(raw))]
        else:
            k = int(where * len(raw))
            raw = raw[:k] + blob + raw[k:]
    return raw


_XML_RAW: list[bytes] = []


def _commonroad_case(data):
    pytest.importorskip("commonroad")
    from coplan.sim.commonroad import load_recording

    if not _XML_RAW:
        _XML_RAW.append(_XML.read_bytes())
    raw = _XML_RAW[0]
    raw = _apply_xml(raw, data.draw(xml_mutations(len(_NUMBER.findall(raw)))))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / _XML.name
        path.write_bytes(raw)

        def body():
            _check_scene(load_recording(path).scene())

        _run([path], body, "commonroad xml")


test_commonroad_xml_short = _settings(SHORT["commonroad"])(given(data=st.data())(_commonroad_case))
test_commonroad_xml_slow = pytest.mark.slow(_settings(SLOW["commonroad"])(given(data=st.data())(_commonroad_case)))


def test_profiles_add_up_to_the_issue_s_counts():
    assert sum(SLOW.values()) >= 6000 and sum(SHORT.values()) >= 50
