"""Reader and writer of V2X-Seq HD-map JSON files (``maps/<city>_hdmap<N>.json``).

File format (top-level keys; only ``LANE`` is required)::

    {"LANE": {<lane id>: {"has_traffic_control": bool, "lane_type": "CITY_DRIVING",
                          "turn_direction": "NONE", "is_intersection": bool,
                          "l_neighbor_id": <id> | "None", "r_neighbor_id": <id> | "None",
                          "predecessors": [<id>, ...], "successors": [<id>, ...],
                          "centerline": ["(x, y)", ...],
                          "left_boundary": [...], "right_boundary": [...]}},   (boundaries optional)
     "STOPLINE":  {<id>: {"centerline": ["(x, y)", ...]}},
     "CROSSWALK": {<id>: {"polygon": ["(x, y)", ...]}},
     "JUNCTION":  {<id>: {"polygon": ["(x, y)", ...]}}}

Points are strings ``"(x, y)"`` (an optional third value, z, is ignored; any spacing and
float syntax) or JSON lists ``[x, y(, z)]``. Coordinates are global metric map coordinates
[m]. Booleans may be JSON booleans or the strings "True" / "False"; a missing neighbour is
``"None"``, ``null`` or ``""``. Errors are ``MapError`` with the file, the JSON line where
known, and a field path such as ``LANE/<id>/centerline[3]``.

Size: a released map (41 MB, 25k lanes, about 0.8 M points) reads in about 1 s. Points in
the canonical form ``"(x, y)"`` are joined per list while the JSON is decoded and then
converted in vectorised batches; any other form is parsed point by point (slower, same
values). ``coplan.data.mapcache`` reads and segments each map once and caches the result.

Example::

    m = read_hdmap("maps/yizhuang_hdmap4.json")
    lane = m.lanes["lane_12"]          # Lane; lane.centerline is [N,2] float64 [m]
    write_hdmap(m, "copy.json")        # read_hdmap("copy.json").equals(m)
"""
from __future__ import annotations

import json
import logging
import math
import re
import warnings
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from coplan.data import schema
from coplan.errors import MapError
from coplan.geometry import MAX_COORDINATE
from coplan.types import LaneType, TurnDirection

logger = logging.getLogger(__name__)

__all__ = ["HDMap", "Lane", "parse_point", "read_hdmap", "write_hdmap"]

SECTIONS: tuple[str, ...] = ("LANE", "STOPLINE", "CROSSWALK", "JUNCTION")
_POINTS_KEY = {"STOPLINE": "centerline", "CROSSWALK": "polygon", "JUNCTION": "polygon"}
_MIN_POINTS = {"LANE": 2, "STOPLINE": 2, "CROSSWALK": 3, "JUNCTION": 3}
_LANE_REQUIRED = ("has_traffic_control", "turn_direction", "is_intersection", "l_neighbor_id",
                  "r_neighbor_id", "predecessors", "successors", "centerline")
_LANE_KEYS = frozenset(_LANE_REQUIRED + ("lane_type", "left_boundary", "right_boundary"))

# One number in Python float syntax (finite literals only; no nan / inf / underscores).
_NUM = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"
_POINT_RE = re.compile(rf"\s*\(\s*({_NUM})\s*,\s*({_NUM})\s*(?:,\s*({_NUM})\s*)?\)\s*")
# Fast path over the point strings of many polylines joined by "\n": the canonical shape
# "(x, y)" / "(x, y, z)" (one space after each comma, none elsewhere), as in the released
# maps and as ``write_hdmap`` writes. It is checked with whole-text scans (no per-point
# Python work); anything else takes the exact per-point path.
_NUMBER_CHARS = "+-0123456789.eE"
_DELETE_NUMBERS = str.maketrans("", "", _NUMBER_CHARS)
_SEPARATORS_TO_SPACE = str.maketrans("(),\n", "    ")
_FAST_BATCH_POINTS = 1 << 20  # points per batch: bounds the joined text to ~40 MB whatever the map size
_NON_FINITE_RE = re.compile(r"nan|inf", re.IGNORECASE)
_EMPTY_XY = np.zeros((0, 2), dtype=np.float64)


# ------------------------------------------------------------------------------- types
@dataclass(frozen=True, eq=False)
class Lane:
    """One HD-map lane, global frame.

    Fields:
        id                   lane id (the key in the file)
        has_traffic_control  bool
        lane_type            ``LaneType``
        turn_direction       ``TurnDirection``
        is_intersection      bool
        l_neighbor_id        id of the left neighbour, or None
        r_neighbor_id        id of the right neighbour, or None
        predecessors         tuple of lane ids
        successors           tuple of lane ids
        centerline           [N,2] float64 [m], N >= 2, in driving direction
        left_boundary        [M,2] float64 [m]; [0,2] when the file has none
        right_boundary       [M,2] float64 [m]; [0,2] when the file has none
    """

    id: str
    has_traffic_control: bool
    lane_type: LaneType
    turn_direction: TurnDirection
    is_intersection: bool
    l_neighbor_id: str | None
    r_neighbor_id: str | None
    predecessors: tuple[str, ...]
    successors: tuple[str, ...]
    centerline: np.ndarray
    left_boundary: np.ndarray = dc_field(default_factory=lambda: np.zeros((0, 2), dtype=np.float64))
    right_boundary: np.ndarray = dc_field(default_factory=lambda: np.zeros((0, 2), dtype=np.float64))

    def __repr__(self) -> str:
        return (f"Lane(id={self.id!r}, {self.lane_type.name}, turn={self.turn_direction.name}, "
                f"{self.centerline.shape[0]} centerline points)")

    @property
    def num_points(self) -> int:
        return int(self.centerline.shape[0])

    def equals(self, other: object) -> bool:
        """Same attributes and bit-identical point arrays (shape and dtype included)."""
        if not isinstance(other, Lane):
            return False
        return (self.id == other.id and self.has_traffic_control == other.has_traffic_control
                and self.lane_type == other.lane_type and self.turn_direction == other.turn_direction
                and self.is_intersection == other.is_intersection
                and self.l_neighbor_id == other.l_neighbor_id and self.r_neighbor_id == other.r_neighbor_id
                and tuple(self.predecessors) == tuple(other.predecessors)
                and tuple(self.successors) == tuple(other.successors)
                and _arrays_equal(self.centerline, other.centerline)
                and _arrays_equal(self.left_boundary, other.left_boundary)
                and _arrays_equal(self.right_boundary, other.right_boundary))


@dataclass(frozen=True, eq=False)
class HDMap:
    """One intersection's HD map, global frame; every point array is [N,2] float64 [m].

    Fields:
        lanes       lane id -> ``Lane``
        stop_lines  stop-line id -> [N,2] polyline, N >= 2
        crosswalks  crosswalk id -> [N,2] polygon outline, N >= 3
        junctions   junction id -> [N,2] polygon outline, N >= 3
        source      the file it was read from, or None

    Maps are cut around an intersection, so neighbour / predecessor / successor ids may
    name lanes that are not in the map; ``dangling_references`` counts them.
    """

    lanes: dict[str, Lane]
    stop_lines: dict[str, np.ndarray]
    crosswalks: dict[str, np.ndarray]
    junctions: dict[str, np.ndarray]
    source: Path | None = None

    def __repr__(self) -> str:
        return (f"HDMap({len(self.lanes)} lanes, {len(self.stop_lines)} stop lines, {len(self.crosswalks)} "
                f"crosswalks, {len(self.junctions)} junctions, source={str(self.source) if self.source else None!r})")

    @property
    def num_lanes(self) -> int:
        return len(self.lanes)

    def dangling(self) -> list[tuple[str, str, str]]:
        """(lane id, relation, missing id) for every reference to a lane absent from the map;
        relation is one of l_neighbor_id, r_neighbor_id, predecessors, successors."""
        out = []
        for lane in self.lanes.values():
            for rel in ("l_neighbor_id", "r_neighbor_id"):
                ref = getattr(lane, rel)
                if ref is not None and ref not in self.lanes:
                    out.append((lane.id, rel, ref))
            for rel in ("predecessors", "successors"):
                out.extend((lane.id, rel, ref) for ref in getattr(lane, rel) if ref not in self.lanes)
        return out

    @property
    def dangling_references(self) -> int:
        """Number of neighbour / predecessor / successor ids that name lanes absent from the map."""
        return len(self.dangling())

    def equals(self, other: object) -> bool:
        """Same lanes and polygons (ids, order-insensitive; arrays bit-identical); ``source``
        is not compared."""
        if not isinstance(other, HDMap):
            return False
        if self.lanes.keys() != other.lanes.keys():
            return False
        if not all(self.lanes[k].equals(other.lanes[k]) for k in self.lanes):
            return False
        for name in ("stop_lines", "crosswalks", "junctions"):
            a, b = getattr(self, name), getattr(other, name)
            if a.keys() != b.keys() or not all(_arrays_equal(a[k], b[k]) for k in a):
                return False
        return True

    def _all_points(self) -> list[np.ndarray]:
        arrays = [a for lane in self.lanes.values()
                  for a in (lane.centerline, lane.left_boundary, lane.right_boundary)]
        arrays += [*self.stop_lines.values(), *self.crosswalks.values(), *self.junctions.values()]
        return [a for a in arrays if a.size]

    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) [m] over every point of the map.

        Raises:
            MapError: the map has no points.
        """
        arrays = self._all_points()
        if not arrays:
            raise MapError("the map has no points, so it has no bounds", path=self.source)
        pts = np.concatenate(arrays, axis=0)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    def validate(self) -> "HDMap":
        """Check ids, enum values, shapes ([N,2] float64, finite, enough points); returns self.

        References to lanes absent from the map are allowed (maps are cut); they are
        counted in ``dangling_references`` and logged at DEBUG.

        Raises:
            MapError: naming the element (``LANE/<id>/centerline`` ...).
        """
        for key, lane in self.lanes.items():
            where = f"LANE/{key}"
            if not isinstance(lane, Lane):
                raise MapError(f"expected a Lane, got {type(lane).__name__}", path=self.source, field=where)
            if lane.id != key:
                raise MapError(f"lane is stored under {key!r} but its id is {lane.id!r}",
                               path=self.source, field=where)
            for name, enum in (("lane_type", LaneType), ("turn_direction", TurnDirection)):
                value = getattr(lane, name)
                if not isinstance(value, enum):
                    raise MapError(f"expected a {enum.__name__}, got {value!r}", path=self.source,
                                   field=f"{where}/{name}")
            for name in ("has_traffic_control", "is_intersection"):
                if not isinstance(getattr(lane, name), (bool, np.bool_)):
                    raise MapError(f"expected a bool, got {getattr(lane, name)!r}", path=self.source,
                                   field=f"{where}/{name}")
            for name in ("l_neighbor_id", "r_neighbor_id"):
                ref = getattr(lane, name)
                if ref is not None and not _is_lane_ref(ref):
                    raise MapError(f"expected a lane id or None, got {ref!r} (ids must be non-empty, "
                                   f"without surrounding whitespace, and not 'None' / 'null')",
                                   path=self.source, field=f"{where}/{name}")
            for name in ("predecessors", "successors"):
                refs = getattr(lane, name)
                if not isinstance(refs, tuple) or not all(_is_lane_ref(r) for r in refs):
                    raise MapError(f"expected a tuple of lane ids, got {refs!r} (ids must be non-empty, "
                                   f"without surrounding whitespace, and not 'None' / 'null')",
                                   path=self.source, field=f"{where}/{name}")
            _check_points(lane.centerline, f"{where}/centerline", _MIN_POINTS["LANE"], self.source)
            _check_points(lane.left_boundary, f"{where}/left_boundary", 0, self.source)
            _check_points(lane.right_boundary, f"{where}/right_boundary", 0, self.source)
        for section, attr in (("STOPLINE", "stop_lines"), ("CROSSWALK", "crosswalks"),
                              ("JUNCTION", "junctions")):
            for key, arr in getattr(self, attr).items():
                _check_points(arr, f"{section}/{key}/{_POINTS_KEY[section]}", _MIN_POINTS[section],
                              self.source)
        if logger.isEnabledFor(logging.DEBUG):  # counting walks every reference of the map
            n = self.dangling_references
            if n:
                logger.debug("map %s: %d references to lanes outside the map", self.source or "<memory>", n)
        return self


def _is_lane_ref(ref: object) -> bool:
    """A lane id that survives a write / read round trip."""
    return isinstance(ref, str) and ref != "" and ref == ref.strip() and ref.lower() not in ("none", "null")


def _arrays_equal(a: np.ndarray, b: np.ndarray) -> bool:
    return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.shape == b.shape
            and a.dtype == b.dtype and bool(np.array_equal(a, b)))


def _check_points(arr: object, where: str, min_points: int, path: Path | None) -> None:
    if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.shape[1] != 2 or arr.dtype != np.float64:
        desc = (f"shape {arr.shape} dtype {arr.dtype}" if isinstance(arr, np.ndarray)
                else type(arr).__name__)
        raise MapError(f"expected an [N,2] float64 array, got {desc}", path=path, field=where)
    if arr.shape[0] < min_points:
        raise MapError(f"expected at least {min_points} points, got {arr.shape[0]}", path=path, field=where)
    if not np.isfinite(arr).all():
        i = int(np.argwhere(~np.isfinite(arr))[0, 0])
        raise MapError(f"non-finite coordinate at point {i}", path=path, field=f"{where}[{i}]")
    if arr.size and np.abs(arr).max() > MAX_COORDINATE:
        i = int(np.argmax(np.abs(arr).max(axis=1)))
        raise MapError(f"coordinate {arr[i].tolist()} at point {i} is beyond the plausible range "
                       f"+-{MAX_COORDINATE:g} m", path=path, field=f"{where}[{i}]")


# ------------------------------------------------------------------------------ points
def parse_point(s: Any, *, path: str | Path | None = None, field: str | None = None) -> tuple[float, float]:
    """(x, y) [m] of one map point.

    Accepts a string ``"(x, y)"`` or ``"(x, y, z)"`` with any spacing and float syntax
    (``" ( 1.5e5 , -2 ) "``), or a JSON list / tuple ``[x, y]`` / ``[x, y, z]`` of numbers;
    z is ignored.

    Raises:
        MapError: naming ``path``, ``field`` and the bad value, for anything else and for
            NaN / inf coordinates.
    """
    if isinstance(s, str):
        m = _POINT_RE.fullmatch(s)
        if m is None:
            why = ("non-finite coordinate (NaN / inf)" if _NON_FINITE_RE.search(s)
                   else 'expected "(x, y)" or "(x, y, z)"')
            raise MapError(f"bad point {s[:200]!r}: {why}", path=path, field=field)
        x, y = float(m.group(1)), float(m.group(2))
    elif isinstance(s, (list, tuple)):
        if len(s) not in (2, 3) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in s):
            raise MapError(f"bad point {s!r}: expected a list [x, y] or [x, y, z] of numbers",
                           path=path, field=field)
        try:
            x, y = float(s[0]), float(s[1])
        except OverflowError:  # a JSON integer too large for a float
            raise MapError(f"bad point {s!r}: coordinate out of float range", path=path, field=field) from None
        if len(s) == 3 and not math.isfinite(float(s[2])):
            raise MapError(f"bad point {s!r}: non-finite z", path=path, field=field)
    else:
        raise MapError(f"bad point {s!r}: expected a string \"(x, y)\" or a list [x, y], "
                       f"got {type(s).__name__}", path=path, field=field)
    if not (math.isfinite(x) and math.isfinite(y)):
        raise MapError(f"bad point {s!r}: non-finite coordinate (NaN / inf)", path=path, field=field)
    return x, y


class _JoinedPoints:
    """The point strings of one JSON list, joined by "\n" while the JSON is decoded.

    A real-size map holds millions of point strings; joining each list as soon as its
    object is decoded keeps them from all living at once (a few hundred bytes of object
    overhead per point otherwise). Only lists of strings none of which holds a "\n" are
    joined, so ``strings()`` gives the original list back exactly.
    """

    __slots__ = ("text", "count")

    def __init__(self, text: str, count: int):
        self.text, self.count = text, count

    def __len__(self) -> int:
        return self.count

    def strings(self) -> list[str]:
        return self.text.split("\n")


def _parse_polyline_slow(points: list, path: Path | None, where: str) -> np.ndarray:
    out = np.empty((len(points), 2), dtype=np.float64)
    for i, p in enumerate(points):
        out[i] = parse_point(p, path=path, field=f"{where}[{i}]")
    return out


def _parse_canonical(joined: str, total: int) -> np.ndarray | None:
    """[total,2] float64 from ``total`` canonical points "(x, y)" (or "(x, y, z)"; z dropped)
    joined by "\n"; None when the text is not exactly that (the caller then parses point by
    point, which also names the bad point).

    The checks, each one scan of the text, leave exactly the strings that match
    ``(N, N)`` / ``(N, N, N)`` point by point, N a non-empty run of ``[-+0-9.eE]``:
    without the number characters every point reads "(, )" and the newlines separate
    exactly ``total`` of them; each comma is followed by its space; no number between the
    separators is empty ("(,", ", ,", " )"). So each point holds its ``dims`` numbers plus,
    possibly, runs before its "(" or after its ")"; the float conversion must then give
    exactly dims * total values, which leaves no room for such runs, and it rejects any run
    that is not one float literal. The values equal Python's ``float`` of each component.
    """
    commas = joined.count(",")
    dims = 2 if commas == total else 3 if commas == 2 * total else 0
    if not dims:
        return None
    shape = "(" + ", " * (dims - 1) + ")"
    if joined.count(", ") != (dims - 1) * total or "(," in joined or ", ," in joined or " )" in joined:
        return None
    if joined.translate(_DELETE_NUMBERS) != (shape + "\n") * (total - 1) + shape:
        return None
    try:
        with warnings.catch_warnings():  # numpy < 2.3 warns (instead of raising) on unparsed text
            warnings.simplefilter("error", DeprecationWarning)
            flat = np.fromstring(joined.translate(_SEPARATORS_TO_SPACE), dtype=np.float64, sep=" ")
    except (ValueError, DeprecationWarning):
        return None
    if flat.size != dims * total:
        return None
    xy = flat.reshape(total, dims)[:, :2]
    if not np.isfinite(xy).all():
        return None  # the per-point path names the non-finite point
    return np.ascontiguousarray(xy)


def _parse_batch(polylines: list[tuple[str, list | _JoinedPoints]], path: Path | None) -> list[np.ndarray]:
    counts = [len(pts) for _, pts in polylines]
    total = sum(counts)
    if total == 0:
        return [_EMPTY_XY.copy() for _ in polylines]
    try:
        joined = "\n".join(pts.text if type(pts) is _JoinedPoints else "\n".join(pts)
                           for _, pts in polylines if len(pts))
    except TypeError:  # a non-string point somewhere (JSON list or garbage)
        joined = None
    xy = _parse_canonical(joined, total) if joined is not None else None
    if xy is None:
        return [_parse_polyline_slow(pts.strings() if type(pts) is _JoinedPoints else pts, path, where)
                for where, pts in polylines]
    return [a.copy() for a in np.split(xy, np.cumsum(counts)[:-1])]


def _parse_polylines(polylines: list[tuple[str, list | _JoinedPoints]], path: Path | None) -> list[np.ndarray]:
    """[N_i,2] float64 arrays for (field path, list of points) pairs.

    Polylines are parsed in batches of about ``_FAST_BATCH_POINTS`` points. A batch whose
    points are all canonical "(x, y)" strings is converted in one vectorised pass
    (``_parse_canonical``); any other batch point by point (``parse_point``), which accepts
    every documented point form and gives the exact field of a bad point.
    """
    out: list[np.ndarray] = []
    start, points = 0, 0
    for i, (_, pts) in enumerate(polylines):
        points += len(pts)
        if points >= _FAST_BATCH_POINTS or i == len(polylines) - 1:
            out += _parse_batch(polylines[start:i + 1], path)
            start, points = i + 1, 0
    return out


# ------------------------------------------------------------------------------ fields
def _parse_bool(value: Any, path: Path, where: str) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.strip().lower() in ("true", "false"):
        return value.strip().lower() == "true"
    raise MapError(f"expected a boolean (true / false or \"True\" / \"False\"), got {value!r}",
                   path=path, field=where)


def _parse_enum(value: Any, codes: Mapping[str, int], enum, path: Path, where: str):
    key = value.strip().upper() if isinstance(value, str) else None
    if key not in codes:
        raise MapError(f"unknown value {value!r}; expected one of {', '.join(codes)}",
                       path=path, field=where)
    return enum(codes[key])


def _parse_ref(value: Any, path: Path, where: str) -> str | None:
    if value is None:
        return None
    if isinstance(value, str):
        v = value.strip()
        return None if v == "" or v.lower() in ("none", "null") else v
    if isinstance(value, int) and not isinstance(value, bool):
        return str(value)
    raise MapError(f"expected a lane id or 'None', got {value!r}", path=path, field=where)


def _parse_refs(value: Any, path: Path, where: str) -> tuple[str, ...]:
    if value is None or (isinstance(value, str) and value.strip().lower() in ("", "none", "null")):
        return ()
    if not isinstance(value, list):
        raise MapError(f"expected a list of lane ids, got {value!r}", path=path, field=where)
    refs = (_parse_ref(v, path, f"{where}[{i}]") for i, v in enumerate(value))
    return tuple(r for r in refs if r is not None)


def _point_list(value: Any, path: Path, where: str) -> list | _JoinedPoints:
    if not isinstance(value, (list, _JoinedPoints)):
        raise MapError(f"expected a list of points, got {type(value).__name__} {str(value)[:100]!r}",
                       path=path, field=where)
    return value


# ------------------------------------------------------------------------------- read
class _DuplicateKey(Exception):
    def __init__(self, key: str):
        super().__init__(key)
        self.key = key


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict:
    d = dict(pairs)
    if len(d) != len(pairs):
        seen = set()
        for k, _ in pairs:
            if k in seen:
                raise _DuplicateKey(k)
            seen.add(k)
    return d


_POINT_FIELDS = frozenset(("centerline", "left_boundary", "right_boundary", "polygon"))


def _decode_object(pairs: list[tuple[str, Any]]) -> dict:
    """JSON object hook: rejects duplicated keys and joins the point lists (``_JoinedPoints``)."""
    d = _no_duplicates(pairs)
    for key in _POINT_FIELDS.intersection(d):
        pts = d[key]
        if type(pts) is list and len(pts) > 1:
            try:
                text = "\n".join(pts)
            except TypeError:  # not all strings: left for the per-point path
                continue
            if text.count("\n") == len(pts) - 1:
                d[key] = _JoinedPoints(text, len(pts))
    return d


def _load_json(path: Path) -> Any:
    raw = path.read_bytes()
    if not raw or raw.isspace():
        raise MapError("empty file; expected a JSON object with a LANE key", path=path)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise MapError(f"not valid UTF-8 text at byte offset {exc.start}: {exc.reason}",
                       path=path, row=raw.count(b"\n", 0, exc.start) + 1) from None
    del raw  # a real map's bytes need not stay alive next to its text and its parsed document
    try:
        return json.loads(text, object_pairs_hook=_decode_object)
    except json.JSONDecodeError as exc:
        raise MapError(f"invalid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})",
                       path=path, row=exc.lineno) from None
    except _DuplicateKey as exc:
        raise MapError(f"duplicated JSON key {exc.key!r} (a later value would silently replace "
                       f"an earlier one)", path=path, field=exc.key) from None
    except RecursionError:
        raise MapError("JSON nested too deeply", path=path) from None


def _section(doc: dict, name: str, path: Path) -> dict:
    value = doc.get(name, {})
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise MapError(f"expected an object (id -> element), got {type(value).__name__}",
                       path=path, field=name)
    for key, item in value.items():
        if not isinstance(item, dict):
            raise MapError(f"expected an object, got {type(item).__name__} {str(item)[:100]!r}",
                           path=path, field=f"{name}/{key}")
    return value


def read_hdmap(path: str | Path) -> HDMap:
    """Parse an HD-map JSON file into a validated ``HDMap`` (format in the module docstring).

    Unknown top-level keys are logged as a warning and ignored; a lane without
    ``lane_type`` is a CITY_DRIVING lane (logged once per file); unknown lane keys are
    ignored; 'None' / null entries inside predecessor / successor lists are dropped.

    Raises:
        MapError: invalid JSON (with its line), no LANE object, a lane missing a required
            key, bad booleans, unknown lane_type / turn_direction (listing the allowed
            values), bad or non-finite points (field ``LANE/<id>/centerline[i]``), a lane
            with fewer than 2 centerline points, a stop line with fewer than 2 or a
            crosswalk / junction with fewer than 3 points, duplicated JSON keys.
    """
    path = Path(path)
    doc = _load_json(path)
    if not isinstance(doc, dict):
        raise MapError(f"expected a JSON object with a LANE key at the top level, got {type(doc).__name__}",
                       path=path)
    if "LANE" not in doc:
        raise MapError(f"no LANE key at the top level (keys: {', '.join(map(repr, doc)) or 'none'})",
                       path=path, field="LANE")
    unknown = [k for k in doc if k not in SECTIONS]
    if unknown:
        logger.warning("%s: ignoring unknown top-level key(s) %s", path, ", ".join(map(repr, unknown)))
    lanes_doc = _section(doc, "LANE", path)
    others = {name: _section(doc, name, path) for name in SECTIONS[1:]}

    # Gather every polyline first so that all points are parsed in one vectorised pass.
    polylines: list[tuple[str, list]] = []
    no_type = 0

    def add(where: str, pts: Any, need: int, what: str) -> None:
        pts = _point_list(pts, path, where)
        if len(pts) < need:
            raise MapError(f"{what} has {len(pts)} point(s), expected at least {need}", path=path, field=where)
        polylines.append((where, pts))

    for lane_id, lane in lanes_doc.items():
        where = f"LANE/{lane_id}"
        missing = [k for k in _LANE_REQUIRED if k not in lane]
        if missing:
            raise MapError(f"lane {lane_id!r} lacks key(s) {', '.join(map(repr, missing))}",
                           path=path, field=f"{where}/{missing[0]}")
        no_type += "lane_type" not in lane
        add(f"{where}/centerline", lane["centerline"], _MIN_POINTS["LANE"], f"lane {lane_id!r} centerline")
        for key in ("left_boundary", "right_boundary"):
            pts = lane.get(key)
            add(f"{where}/{key}", [] if pts is None else pts, 0, f"lane {lane_id!r} {key}")
    for name, items in others.items():
        key = _POINTS_KEY[name]
        for item_id, item in items.items():
            where = f"{name}/{item_id}/{key}"
            if key not in item:
                raise MapError(f"{name.lower()} {item_id!r} lacks the key {key!r}", path=path, field=where)
            add(where, item[key], _MIN_POINTS[name], f"{name.lower()} {item_id!r}")
    arrays = iter(_parse_polylines(polylines, path))

    lanes: dict[str, Lane] = {}
    for lane_id, lane in lanes_doc.items():
        where = f"LANE/{lane_id}"
        lanes[lane_id] = Lane(
            id=lane_id,
            has_traffic_control=_parse_bool(lane["has_traffic_control"], path, f"{where}/has_traffic_control"),
            lane_type=(_parse_enum(lane["lane_type"], schema.LANE_TYPE_CODES, LaneType, path, f"{where}/lane_type")
                       if "lane_type" in lane else LaneType.CITY_DRIVING),
            turn_direction=_parse_enum(lane["turn_direction"], schema.TURN_CODES, TurnDirection, path,
                                       f"{where}/turn_direction"),
            is_intersection=_parse_bool(lane["is_intersection"], path, f"{where}/is_intersection"),
            l_neighbor_id=_parse_ref(lane["l_neighbor_id"], path, f"{where}/l_neighbor_id"),
            r_neighbor_id=_parse_ref(lane["r_neighbor_id"], path, f"{where}/r_neighbor_id"),
            predecessors=_parse_refs(lane["predecessors"], path, f"{where}/predecessors"),
            successors=_parse_refs(lane["successors"], path, f"{where}/successors"),
            centerline=next(arrays), left_boundary=next(arrays), right_boundary=next(arrays))
    parsed = {name: {item_id: next(arrays) for item_id in items} for name, items in others.items()}
    if no_type:
        logger.warning("%s: %d lane(s) have no lane_type; read as CITY_DRIVING", path, no_type)
    hdmap = HDMap(lanes=lanes, stop_lines=parsed["STOPLINE"], crosswalks=parsed["CROSSWALK"],
                  junctions=parsed["JUNCTION"], source=path)
    hdmap.validate()
    if logger.isEnabledFor(logging.DEBUG):
        logger.debug("read map %s: %d lanes, %d stop lines, %d crosswalks, %d junctions, %d dangling refs",
                     path, len(lanes), len(hdmap.stop_lines), len(hdmap.crosswalks), len(hdmap.junctions),
                     hdmap.dangling_references)
    return hdmap


# ------------------------------------------------------------------------------ write
def _points_to_json(arr: np.ndarray) -> list[str]:
    return [f"({x!r}, {y!r})" for x, y in arr.tolist()]


def write_hdmap(hdmap: HDMap, path: str | Path) -> Path:
    """Write ``hdmap`` (validated first) in the V2X-Seq JSON format; the inverse of ``read_hdmap``.

    Points are written as ``"(x, y)"`` strings with shortest round-trip floats, a missing
    neighbour as ``"None"``, booleans as JSON booleans and enums by name.

    Raises:
        MapError: when ``hdmap`` does not pass ``validate()``.
    """
    path = Path(path)
    hdmap.validate()
    doc: dict[str, dict] = {"LANE": {}, "STOPLINE": {}, "CROSSWALK": {}, "JUNCTION": {}}
    for lane_id, lane in hdmap.lanes.items():
        doc["LANE"][lane_id] = {
            "has_traffic_control": bool(lane.has_traffic_control),
            "lane_type": LaneType(lane.lane_type).name,
            "turn_direction": TurnDirection(lane.turn_direction).name,
            "is_intersection": bool(lane.is_intersection),
            "l_neighbor_id": "None" if lane.l_neighbor_id is None else lane.l_neighbor_id,
            "r_neighbor_id": "None" if lane.r_neighbor_id is None else lane.r_neighbor_id,
            "predecessors": list(lane.predecessors),
            "successors": list(lane.successors),
            "centerline": _points_to_json(lane.centerline),
            "left_boundary": _points_to_json(lane.left_boundary),
            "right_boundary": _points_to_json(lane.right_boundary),
        }
    for section, attr in (("STOPLINE", "stop_lines"), ("CROSSWALK", "crosswalks"), ("JUNCTION", "junctions")):
        for key, arr in getattr(hdmap, attr).items():
            doc[section][key] = {_POINTS_KEY[section]: _points_to_json(arr)}
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=1, ensure_ascii=False, allow_nan=False)
        fh.write("\n")
    logger.debug("wrote map %s: %d lanes", path, len(hdmap.lanes))
    return path
