"""Reader and writer of V2X-Seq TFD trajectory and traffic-light CSV files, and the dataset layout.

The tables this module returns follow ``coplan.data.schema`` exactly:

* a *trajectory table* has the columns ``schema.TRAJECTORY_COLUMNS`` (plus
  ``schema.COOPERATIVE_EXTRA_COLUMNS`` for the cooperative view) and ``line``; one row per
  object per frame, in file order, with a ``RangeIndex``. Dtypes: ``city``, ``id``,
  ``intersect_id`` and the cooperative extras are ``object`` str; ``timestamp`` [s Unix],
  ``x``, ``y``, ``z``, ``length``, ``width``, ``height`` [m], ``theta`` [rad, as written],
  ``v_x``, ``v_y`` [m/s] are float64; ``type``, ``sub_type``, ``tag`` are int8 codes of
  ``AgentType``, ``SubType``, ``Tag``; ``line`` is int64 (1-based file line, header = 1; -1
  for rows that did not come from a file).
* a *traffic-light table* has ``schema.TRAFFIC_LIGHT_COLUMNS`` and ``line``: ``city``,
  ``direction``, ``lane_id``, ``intersect_id`` object str; ``timestamp`` [s], ``x``, ``y`` [m]
  float64; ``color_i`` int8 ``LightColor`` codes (UNKNOWN for an empty cell); ``remain_i``
  float64 [s] (NaN for an empty cell).

Reading is vectorised. Files without quote characters go through pandas' C parser with
typed columns; anything that parser rejects, and every file with quoted fields, goes
through an exact tokenizer (the ``csv`` module) that keeps the line of every record, so
that each ``DataFormatError`` names the file, the 1-based line and the field. Both paths
reach the same result on the same file (property-tested in tests/coplan/test_parsers_fuzz.py).

Empty fields. What the official release (V2X-Seq-TFD-Example, read as shipped) leaves
empty, and what the reader does with it; any other empty cell is a ``DataFormatError``
naming the file, the line and the field:

    ===================  ==========================  ================================  =========================================
    file                 field                       empty where                       coplan
    ===================  ==========================  ================================  =========================================
    vehicle, cooperative sub_type                    every row of the AV (tag AV)      ``ReaderConfig.av_sub_type`` (CAR)
    vehicle, cooperative length, width, height       every row of the AV               ``ReaderConfig.av_length`` / ``av_width``
                                                                                       / ``av_height`` (4.6, 1.85, 1.5 m)
    vehicle, cooperative type                        (never seen; allowed on AV rows)  ``ReaderConfig.av_type`` (VEHICLE)
    cooperative          vic_tag                     every row of the AV               kept as '' (a free-text column)
    cooperative          road_side_id                never empty: -1 at frames the     kept as written ('-1')
                                                     infrastructure did not match
    traffic-light        color_i, remain_i           allowed by the format             UNKNOWN and NaN; the sample builder
                                                                                       carries each lane's state forward
    ===================  ==========================  ================================  =========================================

The AV's fills are logged once per file (never per row) and counted in
``table.attrs["av_rows_filled"]``. Numbers may be written in scientific notation
(``8.15583248400328e-05``); they read exactly.

Dataset layout (``TFDDataset``)::

    <root>/cooperative-vehicle-infrastructure/
        vehicle-trajectories/<split>/data/<scene>.csv        layout "data"
        vehicle-trajectories/<split>/<scene>.csv             layout "flat"
        infrastructure-trajectories/<split>/[data/]<scene>.csv
        cooperative-trajectories/<split>/[data/]<scene>.csv  (optional)
        traffic-light/<split>/[data/]<scene>.csv             (optional)
    <root>/maps/<city>_hdmap<N>.json

Example::

    ds = TFDDataset("/data/V2X-Seq-TFD")
    frag = ds.load(ds.scene_ids("val")[0], "val")   # Fragment, validated
    hdmap = ds.hdmap(frag.intersect_id)              # HDMap, parsed once per dataset
"""
from __future__ import annotations

import codecs
import csv
import io
import logging
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Mapping

import numpy as np
import pandas as pd

from coplan.config import ReaderConfig
from coplan.data import schema
from coplan.data.hdmap import HDMap, read_hdmap
from coplan.errors import ConfigError, CorruptSceneError, DataFormatError, DimensionWarning, LayoutError
from coplan.geometry import MAX_COORDINATE
from coplan.types import LightColor, Tag

logger = logging.getLogger(__name__)

__all__ = [
    "Fragment",
    "TFDDataset",
    "as_traffic_light_table",
    "as_trajectory_table",
    "read_traffic_light_csv",
    "read_trajectory_csv",
    "tables_equal",
    "write_fragment",
    "write_traffic_light_csv",
    "write_trajectory_csv",
]

# ------------------------------------------------------------------------ column specs
_FLOAT = "float"  # finite float64, required
_FLOAT_OPT = "float_opt"  # float64, empty cell (or 'nan') -> NaN, +-inf rejected
_STR = "str"  # str, may be empty
_STR_REQ = "str_req"  # non-empty str
_ENUM = "enum"  # upper-case name -> int8 code, matched case-insensitively


@dataclass(frozen=True)
class _Col:
    """How one CSV column is read and written."""

    name: str
    kind: str
    codes: Mapping[str, int] | None = None  # _ENUM: name -> code
    empty_code: int | None = None  # _ENUM: code of an empty cell (None: empty is an error)

    @property
    def is_text(self) -> bool:
        return self.kind in (_STR, _STR_REQ)


def _trajectory_spec(cooperative: bool) -> tuple[_Col, ...]:
    enums = {"type": schema.TYPE_CODES, "sub_type": schema.SUB_TYPE_CODES, "tag": schema.TAG_CODES}
    cols = []
    for name in schema.TRAJECTORY_COLUMNS:
        if name in schema.TRAJECTORY_FLOAT_COLUMNS:
            cols.append(_Col(name, _FLOAT))
        elif name in enums:
            cols.append(_Col(name, _ENUM, enums[name]))
        else:  # city, id, intersect_id
            cols.append(_Col(name, _STR_REQ))
    if cooperative:
        cols.extend(_Col(name, _STR) for name in schema.COOPERATIVE_EXTRA_COLUMNS)
    return tuple(cols)


def _traffic_light_spec() -> tuple[_Col, ...]:
    cols = []
    for name in schema.TRAFFIC_LIGHT_COLUMNS:
        if name in ("timestamp", "x", "y"):
            cols.append(_Col(name, _FLOAT))
        elif name.startswith("color_"):
            cols.append(_Col(name, _ENUM, schema.LIGHT_CODES, empty_code=int(LightColor.UNKNOWN)))
        elif name.startswith("remain_"):
            cols.append(_Col(name, _FLOAT_OPT))
        elif name in ("city", "intersect_id"):
            cols.append(_Col(name, _STR_REQ))
        else:  # direction, lane_id
            cols.append(_Col(name, _STR))
    return tuple(cols)


# Trajectory columns the release leaves empty on the AV's rows -> the ReaderConfig field that fills them.
_AV_FILLABLE: dict[str, str] = {"type": "av_type", "sub_type": "av_sub_type", "length": "av_length",
                                "width": "av_width", "height": "av_height"}

_TRAJECTORY_SPEC = _trajectory_spec(cooperative=False)
_COOPERATIVE_SPEC = _trajectory_spec(cooperative=True)
_TRAFFIC_LIGHT_SPEC = _traffic_light_spec()

_NON_FINITE_WORDS = frozenset(
    s + w for s in ("", "+", "-") for w in ("nan", "inf", "infinity", "nan(ind)", "1.#inf", "1.#ind"))


def _names_by_code(codes: Mapping[str, int]) -> np.ndarray:
    """Object array ``names[code] -> name`` (codes are small non-negative ints)."""
    out = np.full(max(codes.values()) + 1, None, dtype=object)
    for name, code in codes.items():
        out[code] = name
    return out


# ------------------------------------------------------------------------------ errors
def _err(msg: str, path: Path | None, row: int | None = None, fld: str | None = None) -> DataFormatError:
    return DataFormatError(msg, path=path, row=row, field=fld)


def _fmt_names(names) -> str:
    return ", ".join(repr(n) for n in names)


# ---------------------------------------------------------------------------- tokenize
def _read_raw(path: Path, what: str, columns: tuple[str, ...]) -> bytes:
    """Bytes of ``path`` without a UTF-8 BOM; DataFormatError for a 0-byte or blank file."""
    raw = path.read_bytes()
    if not raw:
        raise _err(f"{what} file is empty (0 bytes); expected a header line "
                   f"{','.join(columns)} and data rows", path)
    if raw.startswith(codecs.BOM_UTF8):
        raw = raw[len(codecs.BOM_UTF8):]
    if raw.isspace():
        raise _err(f"{what} file is empty (only whitespace); expected a header line "
                   f"{','.join(columns)} and data rows", path)
    return raw


def _decode(raw: bytes, path: Path) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise _err(f"not valid UTF-8 text (byte {exc.object[exc.start:exc.start + 1]!r} "
                   f"at offset {exc.start}): {exc.reason}", path, line) from None


def _parse_header(raw: bytes, spec: tuple[_Col, ...], path: Path, what: str) -> list[str]:
    """Column names of line 1 (whitespace stripped), checked against ``spec``."""
    first = raw.split(b"\n", 1)[0].rstrip(b"\r")
    text = _decode(first, path)
    expected = [c.name for c in spec]
    if not text.strip():
        raise _err(f"line 1 is blank; expected the header {','.join(expected)}", path, 1)
    try:
        names = [n.strip() for n in next(csv.reader([text]))]
    except csv.Error as exc:
        raise _err(f"malformed header: {exc}", path, 1) from None
    seen, dupes = set(), []
    for n in names:
        if n in seen and n not in dupes:
            dupes.append(n)
        seen.add(n)
    missing = [n for n in expected if n not in seen]
    extra = [n for n in names if n not in expected]
    problems = []
    if missing:
        problems.append(f"missing column(s) {_fmt_names(missing)}")
    if extra:
        hint = (" (an unnamed column: was the file written with its index?)" if "" in extra else "")
        problems.append(f"unexpected column(s) {_fmt_names(extra)}{hint}")
    if dupes:
        problems.append(f"duplicated column(s) {_fmt_names(dupes)}")
    if problems:
        if what == "trajectory" and not missing and set(extra) <= set(schema.COOPERATIVE_EXTRA_COLUMNS):
            problems.append("this looks like a cooperative-view file: read it with cooperative=True")
        raise _err(f"bad {what} header: {'; '.join(problems)}; expected the columns "
                   f"{','.join(expected)} (any order)", path, 1, (missing or extra or dupes)[0])
    return names


def _tokenize_fast(raw: bytes, header: list[str], spec: tuple[_Col, ...]
                   ) -> tuple[dict[str, np.ndarray], np.ndarray] | None:
    """Typed read through pandas' C parser; None when the exact path must decide.

    Returns float64 arrays for ``_FLOAT`` columns and object arrays of str for the others,
    and the file line of every row. Only used for files without quote characters or
    stray carriage returns, where every physical line is one record.
    """
    if b'"' in raw:
        return None
    if b"\r" in raw:
        raw = raw.replace(b"\r\n", b"\n")
        if b"\r" in raw:
            return None
    kinds = {c.name: c.kind for c in spec}
    # Columns the release leaves empty on the AV's rows are read as text and filled first.
    dtypes = {n: (np.float64 if kinds[n] == _FLOAT and n not in _AV_FILLABLE else object) for n in header}
    try:
        df = pd.read_csv(io.BytesIO(raw), header=0, names=header, dtype=dtypes, na_filter=False,
                         skip_blank_lines=False, engine="c", low_memory=False, encoding="utf-8")
    except (ValueError, OverflowError, pd.errors.EmptyDataError):  # ParserError, UnicodeDecodeError
        return None
    n = len(df)
    if not isinstance(df.index, pd.RangeIndex) or list(df.columns) != header:
        return None  # pandas took a column as index (a row with one field too many)
    last = df[header[-1]]
    if n and last.dtype == object and (last.to_numpy() == "").any():
        # pandas pads a short row with '' cells; a padded row always ends in ''. Every row
        # has at most len(header) fields (else ParserError), so the comma total decides.
        if raw.count(b",") != (len(header) - 1) * (n + 1):
            return None
    columns = {name: df[name].to_numpy() for name in header}
    return columns, np.arange(2, n + 2, dtype=np.int64)


def _tokenize_exact(raw: bytes, header: list[str], path: Path
                    ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Exact tokenizer: object arrays of str per column and the first file line of each record.

    Blank (whitespace-only) lines are skipped; quoted fields may span lines. Raises
    DataFormatError for malformed quoting and for records with the wrong field count.
    """
    text = _decode(raw, path)
    reader = csv.reader(io.StringIO(text, newline=""))
    rows: list[list[str]] = []
    starts: list[int] = []
    prev = 0
    try:
        for row in reader:
            start, prev = prev + 1, reader.line_num
            if not row or (len(row) == 1 and not row[0].strip()):
                continue
            rows.append(row)
            starts.append(start)
    except csv.Error as exc:
        raise _err(f"malformed CSV: {exc}", path, prev + 1) from None
    ncol = len(header)
    body, lines = rows[1:], np.asarray(starts[1:], dtype=np.int64)
    lens = np.fromiter(map(len, body), dtype=np.int64, count=len(body))
    bad = np.flatnonzero(lens != ncol)
    if bad.size:
        i = int(bad[0])
        got = int(lens[i])
        if got < ncol:
            detail = f"missing field(s) {_fmt_names(header[got:])}"
            fld = header[got]
        else:
            detail = f"{got - ncol} value(s) beyond the last column {header[-1]!r}"
            fld = None
        raise _err(f"row has {got} fields, expected {ncol} ({detail}); "
                   f"{bad.size} row(s) have the wrong number of fields", path, int(lines[i]), fld)
    if body:
        table = np.empty((len(body), ncol), dtype=object)
        table[:] = body
    else:
        table = np.empty((0, ncol), dtype=object)
    return {name: table[:, j] for j, name in enumerate(header)}, lines


# ----------------------------------------------------------------------------- convert
def _first_bad(mask: np.ndarray, lines: np.ndarray) -> tuple[int, int, int]:
    """(index, line, count) of the first True in ``mask``."""
    idx = np.flatnonzero(mask)
    return int(idx[0]), int(lines[idx[0]]), int(idx.size)


def _describe_bad_number(s: str) -> str:
    t = s.strip()
    if not t:
        return "empty cell, expected a number"
    if t.lower() in _NON_FINITE_WORDS:
        return f"non-finite value {s!r} (NaN and inf are not allowed)"
    try:
        v = float(t)
    except ValueError:
        return f"cannot parse {s!r} as a number"
    if np.isinf(v):
        return f"value {s!r} overflows float64"
    return f"cannot parse {s!r} as a number"


def _to_float(values: np.ndarray, lines: np.ndarray, name: str, path: Path | None) -> np.ndarray:
    """float64 [R]; every value must be finite."""
    if values.dtype.kind == "f":
        out = values.astype(np.float64, copy=False)
        bad = ~np.isfinite(out)
        if bad.any():
            i, line, k = _first_bad(bad, lines)
            raise _err(f"non-finite value {float(out[i])!r} (NaN and inf are not allowed; "
                       f"{k} such value(s) in this column)", path, line, name)
        return out
    out = pd.to_numeric(pd.Series(values, dtype=object), errors="coerce").to_numpy(dtype=np.float64)
    bad = ~np.isfinite(out)
    if bad.any():
        i, line, k = _first_bad(bad, lines)
        hint = " (only the AV's rows may leave it empty)" if name in _AV_FILLABLE and not str(values[i]).strip() \
            else ""
        raise _err(f"{_describe_bad_number(str(values[i]))}{hint} ({k} bad value(s) in this column)",
                   path, line, name)
    return out


def _to_float_opt(values: np.ndarray, lines: np.ndarray, name: str, path: Path | None) -> np.ndarray:
    """float64 [R]; an empty cell or 'nan' gives NaN, inf and text are errors."""
    s = pd.Series(values, dtype=object).str.strip()
    empty = (s == "") | (s.str.lower() == "nan")
    out = pd.to_numeric(s.mask(empty, "nan"), errors="coerce").to_numpy(dtype=np.float64)
    bad = ~np.isfinite(out) & ~empty.to_numpy()
    if bad.any():
        i, line, k = _first_bad(bad, lines)
        raise _err(f"{_describe_bad_number(str(values[i]))}; leave the cell empty when unknown "
                   f"({k} bad value(s) in this column)", path, line, name)
    return out


def _to_str(values: np.ndarray, lines: np.ndarray, col: _Col, path: Path | None) -> np.ndarray:
    """object [R] of str, surrounding whitespace stripped; empty cells rejected for _STR_REQ."""
    codes, uniques = pd.factorize(values)
    stripped = np.array([str(u).strip() for u in uniques] + [""], dtype=object)  # [-1] unused
    if col.kind == _STR_REQ:
        empty_u = np.flatnonzero(stripped[:-1] == "")
        if empty_u.size:
            i, line, k = _first_bad(codes == empty_u[0], lines)
            raise _err(f"empty value; expected a non-empty {col.name} ({k} empty cell(s))",
                       path, line, col.name)
    return stripped[codes]


def _to_enum(values: np.ndarray, lines: np.ndarray | None, col: _Col, path: Path | None) -> np.ndarray:
    """int8 [R] codes; names are matched case-insensitively. ``lines=None``: in-memory table
    (the message gives the 0-based row position instead of a file line)."""
    codes, uniques = pd.factorize(values)
    mapped = np.empty(len(uniques), dtype=np.int16)
    for k, u in enumerate(uniques):
        key = str(u).strip().upper() if isinstance(u, str) else None
        if key == "" and col.empty_code is not None:
            mapped[k] = col.empty_code
        elif key in col.codes:
            mapped[k] = col.codes[key]
        else:
            rows = np.arange(len(values)) if lines is None else lines
            i, line, count = _first_bad(codes == k, rows)
            allowed = ", ".join(col.codes) + (" or empty" if col.empty_code is not None else "")
            what = "empty value" if key == "" else f"unknown {col.name} {u!r}"
            if key == "" and col.name in _AV_FILLABLE:
                what += " (only the AV's rows may leave it empty)"
            where = f" at row {i}" if lines is None else ""
            raise _err(f"{what}{where}; expected one of {allowed} (case-insensitive; "
                       f"{count} such cell(s))", path, None if lines is None else line, col.name)
    if (codes < 0).any():  # missing values (None / NaN) in an in-memory table
        i = int(np.flatnonzero(codes < 0)[0])
        raise _err(f"missing value at row {i}; expected one of {', '.join(col.codes)}", path, None, col.name)
    return mapped.astype(np.int8)[codes]


def _fill_av_defaults(columns: dict[str, np.ndarray], reader: ReaderConfig, path: Path | None) -> int:
    """Fill the empty ``_AV_FILLABLE`` cells of the AV's rows (tag AV) in place; returns the rows filled.

    The release leaves type / sub_type and the box size of the AV empty ("Empty fields" in
    the module docstring); every other empty cell keeps its error. One warning per file.
    """
    tags = pd.Series(columns["tag"], dtype=object).str.strip().str.upper().to_numpy()
    is_av = tags == "AV"
    if not is_av.any():
        return 0
    filled = np.zeros(is_av.shape, dtype=bool)
    names = []
    for name, attr in _AV_FILLABLE.items():
        values = columns[name]
        if values.dtype != object:  # already parsed as numbers: nothing is empty
            continue
        empty = is_av & (pd.Series(values, dtype=object).str.strip().to_numpy() == "")
        if empty.any():
            values = values.copy()
            default = getattr(reader, attr)
            values[empty] = default if isinstance(default, str) else repr(float(default))
            columns[name] = values
            filled |= empty
            names.append(name)
    n = int(filled.sum())
    if n:
        logger.warning("%s: %d AV row(s) have an empty %s, as the V2X-Seq release ships them; filled with "
                       "the AV defaults (%s %s, %g x %g x %g m; coplan.config.ReaderConfig)",
                       path, n, "/".join(names), reader.av_type, reader.av_sub_type, reader.av_length,
                       reader.av_width, reader.av_height)
    return n


def _convert(columns: dict[str, np.ndarray], lines: np.ndarray, spec: tuple[_Col, ...],
             path: Path | None) -> dict[str, np.ndarray]:
    out = {}
    for col in spec:
        v = columns[col.name]
        if col.kind == _FLOAT:
            out[col.name] = _to_float(v, lines, col.name, path)
        elif col.kind == _FLOAT_OPT:
            out[col.name] = _to_float_opt(v, lines, col.name, path)
        elif col.kind == _ENUM:
            out[col.name] = _to_enum(v, lines, col, path)
        else:
            out[col.name] = _to_str(v, lines, col, path)
    return out


def _check_time_order(ids: np.ndarray, ts: np.ndarray, lines: np.ndarray, path: Path | None,
                      key: str = "id") -> None:
    """Duplicated (key, timestamp) pairs and per-key timestamps that do not increase in file order
    (``key``: the track ``id``, or a traffic-light file's ``lane_id``)."""
    n = ids.shape[0]
    if n < 2:
        return
    idc, _ = pd.factorize(ids)
    order = np.lexsort((np.arange(n), ts, idc))  # by id, then timestamp, then file order
    same = (idc[order[1:]] == idc[order[:-1]]) & (ts[order[1:]] == ts[order[:-1]])
    if same.any():
        k = np.flatnonzero(same)
        first, second = order[k], order[k + 1]
        j = int(np.argmin(second))
        a, b = int(first[j]), int(second[j])
        raise _err(f"duplicated ({key}, timestamp) = ({ids[a]!r}, {float(ts[a])!r}) at lines {int(lines[a])} "
                   f"and {int(lines[b])} ({k.size} duplicate row(s) in the file)",
                   path, int(lines[b]), "timestamp")
    order = np.argsort(idc, kind="stable")  # by id, file order kept within an id
    same_id = idc[order[1:]] == idc[order[:-1]]
    back = same_id & (ts[order[1:]] < ts[order[:-1]])
    if back.any():
        k = np.flatnonzero(back)
        later, earlier = order[k + 1], order[k]
        j = int(np.argmin(later))
        a, b = int(earlier[j]), int(later[j])
        raise _err(f"timestamps of {key} {ids[b]!r} are not increasing in file order: {float(ts[b])!r} "
                   f"comes after {float(ts[a])!r} (line {int(lines[a])}); {k.size} such row(s)",
                   path, int(lines[b]), "timestamp")


def _frame(data: dict[str, np.ndarray], spec: tuple[_Col, ...], lines: np.ndarray) -> pd.DataFrame:
    """DataFrame in schema order with schema dtypes (object str, never pandas' str dtype)."""
    cols = {}
    for col in spec:
        v = data[col.name]
        if col.is_text:
            cols[col.name] = pd.Series(v, dtype=object, copy=False)
        elif col.kind == _ENUM:
            cols[col.name] = np.asarray(v, dtype=np.int8)
        else:
            cols[col.name] = np.asarray(v, dtype=np.float64)
    cols[schema.LINE_COLUMN] = np.asarray(lines, dtype=np.int64)
    return pd.DataFrame(cols)


def _read_table(path: str | Path, spec: tuple[_Col, ...], *, what: str, allow_no_rows: bool,
                exact: bool = False, reader: ReaderConfig | None = None) -> tuple[pd.DataFrame, Path]:
    """Read and convert one CSV; ``reader`` (trajectory files only) fills the AV's empty fields,
    and the number of rows it filled goes to ``table.attrs["av_rows_filled"]``."""
    path = Path(path)
    raw = _read_raw(path, what, tuple(c.name for c in spec))
    header = _parse_header(raw, spec, path, what)
    tokens = None if exact else _tokenize_fast(raw, header, spec)
    if tokens is None:
        tokens = _tokenize_exact(raw, header, path)
    columns, lines = tokens
    if lines.size == 0 and not allow_no_rows:
        raise _err(f"{what} file is empty: it has a header but no data rows", path, 1)
    filled = _fill_av_defaults(columns, reader, path) if reader is not None else 0
    table = _frame(_convert(columns, lines, spec, path), spec, lines)
    if reader is not None:
        table.attrs["av_rows_filled"] = filled
    return table, path


# ------------------------------------------------------------------------------ readers
def read_trajectory_csv(path: str | Path, *, cooperative: bool = False, reader: ReaderConfig = ReaderConfig(),
                        _exact: bool = False) -> pd.DataFrame:
    """Read a TFD trajectory CSV (vehicle, infrastructure or, with ``cooperative=True``, cooperative view).

    Returns a trajectory table (see the module docstring): R rows in file order, columns
    ``schema.TRAJECTORY_COLUMNS`` [+ ``schema.COOPERATIVE_EXTRA_COLUMNS``] + ``line``.
    Columns may appear in any order in the file; ids are kept as written (surrounding
    whitespace stripped); ``theta`` is not re-wrapped. The AV's empty type, sub_type and
    size cells get ``reader``'s defaults ("Empty fields" in the module docstring), with one
    warning per file; ``table.attrs["av_rows_filled"]`` counts the rows filled.

    Raises:
        DataFormatError: naming the file, line and field, for an empty file (0 bytes or
            header only), missing / unexpected / duplicated columns, a row with the wrong
            number of fields, unparseable or non-finite numbers, unknown type / sub_type /
            tag names, empty city / id / intersect_id, duplicated (id, timestamp) pairs and
            per-id timestamps that do not increase strictly in file order.
        FileNotFoundError: when ``path`` does not exist.

    ``_exact=True`` forces the exact tokenizer (used by the tests to compare both paths).
    """
    spec = _COOPERATIVE_SPEC if cooperative else _TRAJECTORY_SPEC
    table, p = _read_table(path, spec, what="cooperative trajectory" if cooperative else "trajectory",
                           allow_no_rows=False, exact=_exact, reader=reader)
    _check_time_order(table["id"].to_numpy(), table["timestamp"].to_numpy(), table["line"].to_numpy(), p)
    return table


def read_traffic_light_csv(path: str | Path, *, _exact: bool = False) -> pd.DataFrame:
    """Read a TFD traffic-light CSV into a traffic-light table (see the module docstring).

    An empty colour cell reads as ``LightColor.UNKNOWN``, an empty remain cell as NaN. A
    header-only file is valid (no lights seen) and gives an empty table with the schema
    dtypes.

    Raises:
        DataFormatError: naming the file, line and field, for a 0-byte file, bad header,
            wrong field counts, unknown colour names, unparseable or infinite remain values,
            non-finite timestamp / x / y, a (lane_id, timestamp) pair twice, or a lane's
            timestamps not increasing in file order.
    """
    table, p = _read_table(path, _TRAFFIC_LIGHT_SPEC, what="traffic-light", allow_no_rows=True,
                           exact=_exact)
    _check_time_order(table["lane_id"].to_numpy(), table["timestamp"].to_numpy(), table["line"].to_numpy(), p,
                      key="lane_id")
    return table


# ---------------------------------------------------------------------- in-memory tables
def _as_table(frame: pd.DataFrame, spec: tuple[_Col, ...], what: str, path: Path | None) -> pd.DataFrame:
    """Copy of ``frame`` coerced to the schema dtypes; DataFormatError naming the row and field."""
    data, lines = _coerce_table(frame, spec, what, path)
    return _frame(data, spec, lines)


def _coerce_table(frame: pd.DataFrame, spec: tuple[_Col, ...], what: str, path: Path | None
                  ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The checks and coercions of ``_as_table``: (column name -> array with the schema dtype, lines)."""
    if not isinstance(frame, pd.DataFrame):
        raise _err(f"expected a pandas DataFrame ({what} table), got {type(frame).__name__}", path)
    names = [c.name for c in spec]
    missing = [n for n in names if n not in frame.columns]
    extra = [str(n) for n in frame.columns if n not in names and n != schema.LINE_COLUMN]
    if missing or extra:
        parts = ([f"missing column(s) {_fmt_names(missing)}"] if missing else []) + \
                ([f"unexpected column(s) {_fmt_names(extra)}"] if extra else [])
        raise _err(f"{what} table: {'; '.join(parts)}", path, None, (missing or extra)[0])
    rows = np.arange(len(frame), dtype=np.int64)
    where = f"{what} table"
    data = {}
    for col in spec:
        s = frame[col.name]
        v = s.to_numpy()
        if col.kind in (_FLOAT, _FLOAT_OPT):
            if v.dtype.kind not in "iuf":
                raise _err(f"{where}: column must be numeric, got dtype {s.dtype}", path, None, col.name)
            f = v.astype(np.float64)
            bad = ~np.isfinite(f) if col.kind == _FLOAT else np.isinf(f)
            if bad.any():
                i, _, k = _first_bad(bad, rows)
                raise _err(f"{where}: non-finite value {float(f[i])!r} at row {i} ({k} such value(s))",
                           path, None, col.name)
            data[col.name] = f
        elif col.kind == _ENUM:
            if v.dtype.kind in "iu":
                c = v.astype(np.int64)
                valid = sorted(set(col.codes.values()) | ({col.empty_code} if col.empty_code is not None else set()))
                known = np.zeros(valid[-1] - valid[0] + 1, dtype=bool)  # codes are small ints
                known[np.asarray(valid) - valid[0]] = True
                inside = (c >= valid[0]) & (c <= valid[-1])
                bad = ~(inside & known[np.where(inside, c - valid[0], 0)])
                if bad.any():
                    i, _, k = _first_bad(bad, rows)
                    raise _err(f"{where}: code {int(c[i])} at row {i} is not one of {valid} "
                               f"({k} such value(s))", path, None, col.name)
                data[col.name] = c.astype(np.int8)
            elif v.dtype.kind in "OUT" or isinstance(s.dtype, pd.StringDtype):
                data[col.name] = _to_enum(v.astype(object), None, col, path)
            else:
                raise _err(f"{where}: column must hold int codes or names, got dtype {s.dtype}",
                           path, None, col.name)
        else:
            obj = v.astype(object)
            if len(obj) and pd.api.types.infer_dtype(obj, skipna=False) != "string":
                i = next(i for i, x in enumerate(obj) if not isinstance(x, str))
                raise _err(f"{where}: expected str values, got {type(obj[i]).__name__} {obj[i]!r} "
                           f"at row {i}", path, None, col.name)
            if col.kind == _STR_REQ:
                empty = obj == ""
                if empty.any():
                    i, _, k = _first_bad(empty, rows)
                    raise _err(f"{where}: empty value at row {i} ({k} empty)", path, None, col.name)
            data[col.name] = obj
    if schema.LINE_COLUMN in frame.columns:
        lines = frame[schema.LINE_COLUMN].to_numpy().astype(np.int64)
    else:
        lines = np.full(len(frame), -1, dtype=np.int64)
    return data, lines


def _schema_problem(table: object, spec: tuple[_Col, ...]) -> tuple[str, str | None] | None:
    """(message, column) of the first way ``table`` differs from the schema, or None."""
    if not isinstance(table, pd.DataFrame):
        return f"expected a DataFrame, got {type(table).__name__}", None
    names = [c.name for c in spec] + [schema.LINE_COLUMN]
    if list(table.columns) != names:
        return f"columns must be {names}, got {[str(c) for c in table.columns]}", None
    for col in spec:
        want = np.dtype(object) if col.is_text else np.dtype(np.int8) if col.kind == _ENUM else np.dtype(np.float64)
        got = table[col.name].dtype
        if got != want:
            return f"column dtype must be {want}, got {got} (coerce with as_trajectory_table / " \
                   f"as_traffic_light_table)", col.name
    if table[schema.LINE_COLUMN].dtype != np.int64:
        return f"column dtype must be int64, got {table[schema.LINE_COLUMN].dtype}", schema.LINE_COLUMN
    return None


def as_trajectory_table(frame: pd.DataFrame, *, cooperative: bool | None = None) -> pd.DataFrame:
    """A copy of ``frame`` with the schema's trajectory-table columns, order and dtypes.

    For tables built in memory (simulator output, tests): string columns may have pandas'
    ``str`` dtype, enum columns may hold codes or names; ``line`` is kept when present and
    set to -1 otherwise. ``cooperative=None`` decides from the columns present.

    Raises:
        DataFormatError: missing / unexpected columns, non-numeric or non-finite floats,
            unknown codes or names, non-str or empty required strings (``field`` names
            the column; the message gives the 0-based row position).
    """
    if cooperative is None:
        cooperative = any(c in frame.columns for c in schema.COOPERATIVE_EXTRA_COLUMNS)
    spec = _COOPERATIVE_SPEC if cooperative else _TRAJECTORY_SPEC
    return _as_table(frame, spec, "cooperative trajectory" if cooperative else "trajectory", None)


def as_traffic_light_table(frame: pd.DataFrame) -> pd.DataFrame:
    """A copy of ``frame`` with the schema's traffic-light columns, order and dtypes (see
    ``as_trajectory_table``)."""
    return _as_table(frame, _TRAFFIC_LIGHT_SPEC, "traffic-light", None)


def tables_equal(a: pd.DataFrame | None, b: pd.DataFrame | None) -> bool:
    """True when both tables hold the same columns (same order), dtypes and values; ``line``
    and the index are ignored, NaN equals NaN."""
    if a is None or b is None:
        return a is None and b is None
    a = a.drop(columns=schema.LINE_COLUMN, errors="ignore").reset_index(drop=True)
    b = b.drop(columns=schema.LINE_COLUMN, errors="ignore").reset_index(drop=True)
    if list(a.columns) != list(b.columns) or list(a.dtypes) != list(b.dtypes):
        return False
    return bool(a.equals(b))


# ------------------------------------------------------------------ bulk float formatting
# The writer writes every float as ``repr`` does: the shortest decimal string that reads back
# to the same float64 (of several that short, the nearest to it), positional for decimal point
# positions -4 < point <= 16 and with an exponent otherwise. Calling repr per value dominated
# writing; ``_float_cells`` spells the same strings for a whole column at once, the digits
# from integer and error-free float arithmetic (``_shortest_digits``). Values where that
# arithmetic could be off by a hair (near-ties, powers of two, subnormals and extreme
# magnitudes) are left to repr itself, so the text is repr's byte for byte (tested against
# repr in tests/coplan/test_tfd.py).
_FMT_EPS = 1e-9  # [units of the last of 17 or 18 digits] margin for the exactness of the arithmetic path
_POW10_I64 = 10 ** np.arange(19, dtype=np.int64)
_SPLITTER = 134217729.0  # 2**27 + 1 (Dekker)
_LOG10_2 = 0.30102999566398120
# _QUADS[i]: the 4 ASCII digits of i ("0000".."9999") as one little-endian uint32
_QUADS = (48 + np.arange(10000)[:, None] // 10 ** np.arange(3, -1, -1) % 10).astype(np.uint8).view("<u4")[:, 0]
_pow10_table: tuple[np.ndarray, ...] | None = None


def _pow10_neg() -> tuple[np.ndarray, ...]:
    """(hi, lo, hi_head, hi_tail, offset): ``10**-s == hi[s + offset] + lo[s + offset]`` to
    ~2**-106 relative, ``hi == hi_head + hi_tail`` split in 26-bit halves (Dekker)."""
    global _pow10_table
    if _pow10_table is None:
        offset = 360
        hi, lo = np.ones(2 * offset + 1), np.zeros(2 * offset + 1)
        for s in range(-300, 301):  # others are never looked up
            num, den = (10 ** -s, 1) if s <= 0 else (1, 10 ** s)
            h = num / den  # int true division: correctly rounded
            hn, hd = h.as_integer_ratio()
            hi[s + offset], lo[s + offset] = h, (num * hd - hn * den) / (den * hd)  # the rest, rounded
        t = _SPLITTER * hi
        head = t - (t - hi)
        _pow10_table = (hi, lo, head, hi - head, offset)
    return _pow10_table


def _shortest_digits(v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Shortest round-trip digits of finite non-zero ``v`` [n] (as repr chooses them).

    Returns (digits int64 [n], decimal exponent int64 [n]: |v| = digits * 10**exponent,
    number of digits [n], ok bool [n]); where ``ok`` is False the arithmetic could not decide
    and the caller uses repr.

    With |v| = m * 2**q (2**52 <= m < 2**53), y = |v| * 10**-s has 17 or 18 digits before the
    point and is known as a + b + c to ~1e-13 (Dekker's exact product with 10**-s held as a
    double-double). The floats next to v are 2**q away (for m = 2**52 the one below is only
    2**(q-1) away: left to repr), so the decimals that read back as v are the integers strictly
    within w = 2**(q-1) * 10**-s = y / (2 m) of y. Of these, repr takes one with the most
    trailing zeros, the nearest to y. Any decision within ``_FMT_EPS`` of a boundary (a
    decimal on the edge of that interval, two equally near ones) is left to repr.
    """
    bits = np.abs(v).view(np.uint64)
    biased = (bits >> np.uint64(52)).astype(np.int64)  # 0 for subnormals
    mant = bits & np.uint64((1 << 52) - 1)
    ok = (biased > 200) & (biased < 1848) & (mant != 0)  # |v| in ~[1e-248, 1e248], not a power of two
    av = np.where(ok, np.abs(v), 1.5)
    e2 = np.where(ok, biased - 1022, 1)  # |v| = f * 2**e2, f in [0.5, 1)
    hi_t, lo_t, head_t, tail_t, offset = _pow10_neg()
    s = np.floor((e2 - 1) * _LOG10_2).astype(np.int64) - 16  # 10**(s+16) <= |v| < 10**(s+18)
    idx = s + offset
    ph, ph_head, ph_tail = hi_t[idx], head_t[idx], tail_t[idx]
    a = av * ph  # Dekker: av * ph == a + b exactly
    t = _SPLITTER * av
    ah = t - (t - av)
    al = av - ah
    b = ((ah * ph_head - a) + ah * ph_tail + al * ph_head) + al * ph_tail
    t = b + av * lo_t[idx]  # y - a; a >= 1e16 > 2**53 is an integer
    n_frac = np.rint(t)
    r = t - n_frac  # y = n + r, |r| <= 1/2
    n = a.astype(np.int64) + n_frac.astype(np.int64)
    w = a / (2.0 * np.where(ok, (mant | np.uint64(1 << 52)).astype(np.float64), 1.0))  # y / (2 m)
    lo, hi = r - w, r + w  # the integers n + d with lo < d < hi read back as v
    lo_f, hi_f = np.floor(lo), np.floor(hi)
    ok &= (lo - lo_f > _FMT_EPS) & (lo_f + 1.0 - lo > _FMT_EPS) & (hi - hi_f > _FMT_EPS) & \
        (hi_f + 1.0 - hi > _FMT_EPS)
    # k: the largest power of ten with a multiple among the integers before+1 .. last (k >= 0
    # as n itself is one of them). There is one for 10**k exactly when last % 10**k < span =
    # last - before (at most ~225), which grows with k: count the k where it holds. For k >= 3
    # that needs last % 1000 < span and k - 3 trailing zeros in last // 1000.
    before, last = n + lo_f.astype(np.int64), n + hi_f.astype(np.int64)
    span = last - before
    q3 = last // 1000
    r3 = last - q3 * 1000
    r2 = r3 - r3 // 100 * 100
    k = (r2 - r2 // 10 * 10 < span).astype(np.int64) + (r2 < span) + (r3 < span)
    rows = np.flatnonzero(r3 < span)
    q = q3[rows]
    for _ in range(15):  # k <= 18
        tens = q // 10
        zero = q == tens * 10
        rows, q = rows[zero], tens[zero]
        if rows.size == 0:
            break
        k[rows] += 1
    # the multiples of 10**k just below (or at) and above n: quot * p and (quot + 1) * p
    p = _POW10_I64[k]
    quot = n // p
    rem = n - quot * p
    up = p - rem <= last - n  # (quot + 1) * p qualifies; quot * p does when rem < n - before
    # the nearer of the two to y = n + r when both qualify (at k = 0 one below n may be as
    # near as n when y is halfway: left to repr)
    ok &= ~((k == 0) & (np.abs(np.abs(r) - 0.5) <= _FMT_EPS))
    both = np.flatnonzero(up & (rem < n - before))
    if both.size:
        dn = -rem[both].astype(np.float64) - r[both]  # quot * p - y
        du = dn + p[both].astype(np.float64)
        ok[both] &= np.abs(np.abs(dn) - np.abs(du)) > _FMT_EPS
        up[both] = np.abs(du) < np.abs(dn)
    digits = quot + up
    # digits of n (17 or 18) less k, plus one where quot + 1 reaches the next power of ten
    nd = np.clip(17 + (n >= _POW10_I64[17]) - k, 0, 17)
    nd += digits >= _POW10_I64[nd]
    ok &= (digits > 0) & (nd <= 17) & (digits % 10 != 0)
    return np.where(ok, digits, 1), s + k, np.where(ok, nd, 1), ok


def _repr_digits(x: float) -> tuple[int, int]:
    """(digits, exponent) of ``repr(abs(x))``: abs(x) == digits * 10**exponent, no trailing zeros."""
    text = repr(abs(float(x)))
    mant, _, exp = text.partition("e")
    whole, _, frac = mant.partition(".")
    digits = (whole + frac).lstrip("0").rstrip("0") or "0"
    trailing = len((whole + frac).lstrip("0")) - len((whole + frac).lstrip("0").rstrip("0"))
    return int(digits), int(exp or 0) - len(frac) + trailing


# The text of a float is laid out in 45 fixed slots, of which the valid ones, in order, spell
# repr: sign, "0.000" (for 0.000ddd), 17 x (digit, "."), then "e", the exponent's sign and 3 digits.
_SLOTS = 45
_SLOT_TEMPLATE = np.frombuffer(b"-0.000" + b"0." * 17 + b"e+000", dtype=np.uint8)


def _slot_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Valid-slot patterns: body [18*18, 34] by (digits shown, point after digit + 1),
    head/tail [2*5*3, 11] by (sign, leading kind, exponent kind); exponent texts [700, 5]."""
    body = np.zeros((18, 18, 17, 2), dtype=bool)
    for shown in range(18):
        body[shown, :, :shown, 0] = True
        for dot in range(1, 18):
            body[shown, dot, dot - 1, 1] = True
    ends = np.zeros((2, 5, 3, 11), dtype=bool)
    ends[1, :, :, 0] = True  # "-"
    for zeros in range(4):  # leading kind 1 + zeros: "0." and that many zeros
        ends[:, 1 + zeros, :, 1:3 + zeros] = True
    ends[:, :, 1, 6:8] = ends[:, :, 1, 9:11] = True  # "e-05"
    ends[:, :, 2, 6:11] = True  # "e-100"
    exps = np.array([list(f"e{e:+03d}".ljust(5, "0").encode()) if abs(e) < 100 else list(f"e{e:+04d}".encode())
                     for e in range(-350, 350)], dtype=np.uint8)
    # two-digit exponents are shown as slots "e", sign, (hundreds unused), tens, ones
    two = np.abs(np.arange(-350, 350)) < 100
    exps[two, 3:5] = exps[two, 2:4]
    return body.reshape(18 * 18, 34), ends.reshape(30, 11), exps


_SLOT_TABLES = _slot_tables()


def _float_cells(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``repr`` of every value of a float64 array, in slots: (chars uint8 [n,45], valid bool [n,45]).

    Row i's text is ``chars[i][valid[i]]``, exactly ``repr(float(v[i]))``; NaN gives no valid
    slot (an empty cell). The repr digits come from ``_shortest_digits`` (or repr itself where
    that cannot decide), the layout follows repr's rules: positional for decimal point
    positions -4 < point <= 16 ("0.0001", "12.5", "120.0"), else "d.ddde+XX".
    """
    v = np.asarray(v, dtype=np.float64).ravel()
    n = v.size
    finite = np.isfinite(v)
    digits = np.zeros(n, dtype=np.int64)  # zero: "0.0", as digits 0 with point 1
    exp10 = np.zeros(n, dtype=np.int64)
    nd = np.ones(n, dtype=np.int64)
    todo = np.flatnonzero(finite & (v != 0.0))
    digits[todo], exp10[todo], nd[todo], ok = _shortest_digits(v[todo])
    for i in todo[~ok].tolist():  # what the arithmetic left undecided
        digits[i], exp10[i] = _repr_digits(v[i])
        nd[i] = len(str(digits[i]))
    point = nd + exp10  # nd digits, |v| = 0.<digits> * 10**point
    use_exp = (point <= -4) | (point > 16)
    positional = ~use_exp
    chars = np.empty((n, _SLOTS), dtype=np.uint8)
    chars[:] = _SLOT_TEMPLATE
    # the digits, left-aligned in 17 places (4 groups of 4 and a first one)
    left = digits * _POW10_I64[17 - nd]
    quads = np.empty((n, 5), dtype="<u4")
    for c, div in enumerate((10 ** 16, 10 ** 12, 10 ** 8, 10 ** 4, 1)):
        q = left // div
        quads[:, c] = _QUADS.take(q)
        left -= q * div
    chars[:, 6:40:2] = quads.view(np.uint8)[:, 3:]
    body_t, ends_t, exps_t = _SLOT_TABLES
    # digit places shown: nd, or up to the "0" after the point of "120.0"; the point follows
    # digit point-1 (positional, point >= 1) or the first digit (exponent, nd > 1)
    shown = np.where(positional & (point >= nd), point + 1, nd)
    dot = np.where(positional, np.maximum(point, 0), (nd > 1).astype(np.int64))
    lead = np.where(positional & (point <= 0), 1 - point, 0)
    kind = np.where(use_exp, 1 + (np.abs(point - 1) >= 100), 0)
    shown[~finite] = dot[~finite] = lead[~finite] = kind[~finite] = 0
    ei = np.flatnonzero(use_exp & finite)
    if ei.size:
        chars[ei, 40:45] = exps_t.take(point[ei] - 1 + 350, axis=0)
    valid = np.empty((n, _SLOTS), dtype=bool)
    ends = ends_t.take(((np.signbit(v) & finite) * 5 + lead) * 3 + kind, axis=0)
    valid[:, :6] = ends[:, :6]
    valid[:, 6:40] = body_t.take(shown * 18 + dot, axis=0)
    valid[:, 40:] = ends[:, 6:]
    return chars, valid


# ------------------------------------------------------------------------------ writers
_NEEDS_QUOTING = re.compile(r'[,"\r\n]')
_DEDUPE_BELOW = 0.9  # format the distinct values of a float column only when fewer than this share
_DEDUPE_PROBE = 512  # rows looked at first, to skip counting the distinct values of columns without repeats
_FMT_BATCH = 8192  # values per _float_cells call (bounds its temporaries)


def _text_cells(uniques: list[str], codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """UTF-8 bytes of ``uniques[codes]`` in slots: (chars uint8 [n,W], valid bool [n,W])."""
    encoded = [u.encode("utf-8") for u in uniques]
    width = max(1, max(map(len, encoded), default=1))
    chars = np.frombuffer(b"".join(e.ljust(width, b"\0") for e in encoded), dtype=np.uint8).reshape(-1, width) \
        if encoded else np.zeros((0, width), dtype=np.uint8)
    lengths = np.fromiter(map(len, encoded), dtype=np.int64, count=len(encoded))
    valid = np.arange(width)[None, :] < lengths[:, None]
    return chars.take(codes, axis=0), valid.take(codes, axis=0)


def _float_column_cells(columns: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """``_float_cells`` of float64 columns, without the slots no row of a column uses.

    A column's repeated values are formatted once (by bit pattern, so that -0.0 and 0.0 stay
    apart); all columns go through ``_float_cells`` together, in batches of ``_FMT_BATCH``.
    """
    values, codes = [], []
    for v in columns:
        bits = v.view(np.uint64)
        code = None
        if np.unique(bits[:_DEDUPE_PROBE]).size < _DEDUPE_BELOW * min(v.size, _DEDUPE_PROBE):  # repeats: worth it
            code, uniq = pd.factorize(bits)
            if uniq.size < _DEDUPE_BELOW * v.size:
                v = np.asarray(uniq, dtype=np.uint64).view(np.float64)
            else:
                code = None
        values.append(v)
        codes.append(code)
    flat = np.concatenate(values) if values else np.zeros(0)
    batches = [_float_cells(flat[i:i + _FMT_BATCH]) for i in range(0, flat.size, _FMT_BATCH)]
    chars = np.concatenate([b[0] for b in batches]) if batches else np.zeros((0, _SLOTS), dtype=np.uint8)
    valid = np.concatenate([b[1] for b in batches]) if batches else np.zeros((0, _SLOTS), dtype=bool)
    out, at = [], 0
    for vals, code in zip(values, codes):
        c, ok = chars[at:at + vals.size], valid[at:at + vals.size]
        at += vals.size
        keep = np.flatnonzero(ok.any(axis=0))
        c, ok = c[:, keep], ok[:, keep]
        out.append((c, ok) if code is None else (c.take(code, axis=0), ok.take(code, axis=0)))
    return out


def _cell_strings(chars: np.ndarray, valid: np.ndarray) -> list[str]:
    """The text of every row of a slot array, as str."""
    raw = chars[valid].tobytes()
    ends = np.cumsum(valid.sum(axis=1)).tolist()
    return [raw[a:b].decode("utf-8") for a, b in zip([0] + ends[:-1], ends)]


def _write_table(table: pd.DataFrame, path: str | Path, spec: tuple[_Col, ...], what: str) -> Path:
    """Write ``table`` as CSV: floats exactly as ``repr`` writes them (``_float_cells``), enum codes
    as names, text as is (quoted by the csv module when it holds a comma, quote or line break)."""
    path = Path(path)
    data, _ = _coerce_table(table, spec, what, path)
    n = len(table)
    cells: list[tuple[np.ndarray, np.ndarray]] = []  # per column: chars [n,W], valid [n,W]
    quote = False
    for col in spec:
        v = data[col.name]
        if col.kind == _ENUM:
            codes = dict(col.codes)
            if col.empty_code is not None:
                codes[""] = col.empty_code
            names = _names_by_code(codes)
            cells.append(_text_cells(["" if x is None else x for x in names.tolist()], v.astype(np.int64)))
        elif col.is_text:
            codes, uniques = pd.factorize(v)
            uniques = list(uniques)
            padded = [u for u in uniques if u != u.strip()]
            if padded:
                i = int(np.flatnonzero(v == padded[0])[0])
                raise _err(f"{what} table: value {padded[0]!r} at row {i} has surrounding whitespace, "
                           f"which the reader strips; it would not survive a round trip",
                           path, None, col.name)
            quote = quote or any(_NEEDS_QUOTING.search(u) for u in uniques)
            cells.append(_text_cells(uniques, codes))
        else:  # formatted below, all together; NaN (only _FLOAT_OPT columns hold it) gives an empty cell
            cells.append(None)
    floats = [k for k, c in enumerate(cells) if c is None]
    for k, c in zip(floats, _float_column_cells([data[spec[k].name] for k in floats])):
        cells[k] = c
    header = [c.name for c in spec]
    if quote:
        with open(path, "w", encoding="utf-8", newline="") as fh:
            writer = csv.writer(fh, lineterminator="\n")
            writer.writerow(header)
            writer.writerows(zip(*(_cell_strings(c, ok) for c, ok in cells)))
    else:
        # every row: the cells' slots, each followed by a separator; its text is the valid slots
        widths = [c.shape[1] + 1 for c, _ in cells]
        ends = np.cumsum(widths) - 1  # separator positions
        chars = np.empty((n, int(ends[-1]) + 1), dtype=np.uint8)
        valid = np.empty(chars.shape, dtype=bool)
        for (c, ok), e in zip(cells, ends.tolist()):
            chars[:, e - c.shape[1]:e] = c
            valid[:, e - c.shape[1]:e] = ok
        chars[:, ends] = ord(",")
        chars[:, ends[-1]] = ord("\n")
        valid[:, ends] = True
        body = chars[valid].tobytes()
        with open(path, "wb") as fh:
            fh.write((",".join(header) + "\n").encode("utf-8") + body)
    logger.debug("wrote %d %s rows to %s", n, what, path)
    return path


def write_trajectory_csv(table: pd.DataFrame, path: str | Path) -> Path:
    """Write a trajectory table as a TFD CSV; the inverse of ``read_trajectory_csv``.

    The cooperative columns are written when the table has them. Codes are written as
    upper-case names, floats in their shortest round-trip form, no index, no ``line``
    column. ``read_trajectory_csv(write_trajectory_csv(t, p))`` equals ``t`` except ``line``.

    Raises:
        DataFormatError: when ``table`` is not a valid trajectory table, or a string has
            surrounding whitespace (the reader would strip it).
    """
    cooperative = any(c in table.columns for c in schema.COOPERATIVE_EXTRA_COLUMNS)
    spec = _COOPERATIVE_SPEC if cooperative else _TRAJECTORY_SPEC
    return _write_table(table, path, spec, "cooperative trajectory" if cooperative else "trajectory")


def write_traffic_light_csv(table: pd.DataFrame, path: str | Path) -> Path:
    """Write a traffic-light table as a TFD CSV; the inverse of ``read_traffic_light_csv``
    (UNKNOWN colours and NaN remain times are written as empty cells)."""
    return _write_table(table, path, _TRAFFIC_LIGHT_SPEC, "traffic-light")


# ----------------------------------------------------------------------------- fragment
_VIEWS = ("vehicle", "infrastructure", "cooperative", "traffic_light")


@dataclass(frozen=True, eq=False)
class Fragment:
    """One cooperative TFD scene (~10 s at 10 Hz; ``test_obs`` scenes hold the observed part only).

    Fields:
        scene_id        the scene's file stem
        split           "train", "val" or "test_obs"
        vehicle         trajectory table of the vehicle view (holds the AV and the TARGET_AGENT)
        infrastructure  trajectory table of the infrastructure view (tags OTHERS)
        cooperative     cooperative trajectory table (reference fusion), or None when absent
        traffic_lights  traffic-light table, or None when absent
        sources         view name ("vehicle", "infrastructure", "cooperative",
                        "traffic_light") -> file it was read from; empty when built in memory
    """

    scene_id: str
    split: str
    vehicle: pd.DataFrame
    infrastructure: pd.DataFrame
    cooperative: pd.DataFrame | None = None
    traffic_lights: pd.DataFrame | None = None
    sources: dict[str, Path] = field(default_factory=dict)

    def __repr__(self) -> str:
        views = ", ".join(f"{v}={len(t)} rows" for v in _VIEWS if (t := self._table(v)) is not None)
        return f"Fragment(scene_id={self.scene_id!r}, split={self.split!r}, {views})"

    def _table(self, view: str) -> pd.DataFrame | None:
        return {"vehicle": self.vehicle, "infrastructure": self.infrastructure,
                "cooperative": self.cooperative, "traffic_light": self.traffic_lights}[view]

    def _first(self, column: str) -> str:
        if len(self.vehicle) == 0:
            raise _err(f"scene {self.scene_id}: the vehicle table has no rows", self.sources.get("vehicle"),
                       None, column)
        return str(self.vehicle[column].iloc[0])

    @property
    def city(self) -> str:
        """City of the scene (the vehicle table's first row)."""
        return self._first("city")

    @property
    def intersect_id(self) -> str:
        """Intersection id, e.g. ``yizhuang#4-1`` (the vehicle table's first row)."""
        return self._first("intersect_id")

    def equals(self, other: object) -> bool:
        """Same scene id, split and tables (exact dtypes and values); ``line`` and ``sources``
        are not compared."""
        if not isinstance(other, Fragment):
            return False
        return (self.scene_id == other.scene_id and self.split == other.split
                and all(tables_equal(self._table(v), other._table(v)) for v in _VIEWS))

    def validate(self) -> "Fragment":
        """Check the scene can give samples; returns self.

        Raises:
            CorruptSceneError: no AV row, no TARGET_AGENT row, or two ids tagged TARGET_AGENT
                at the same timestamp (``reason`` "no_av", "no_target_agent",
                "several_target_agents"); several target ids one after the other are one target
                re-identified, and accepted.
            DataFormatError: more than one AV id; city / intersect_id differing within or
                between views; a view's timestamps spanning more than ``MAX_FRAGMENT_SPAN_S``
                (20 s) or lying more than ``MAX_VIEW_OFFSET_S`` (2 s) outside the vehicle
                view's time range (a shifted clock); the AV faster than ``MAX_AV_SPEED`` (70 m/s); an x or
                y beyond ``MAX_COORDINATE`` (1e8 m). Each names the file, line and field.
        """
        specs = {"vehicle": _TRAJECTORY_SPEC, "infrastructure": _TRAJECTORY_SPEC,
                 "cooperative": _COOPERATIVE_SPEC, "traffic_light": _TRAFFIC_LIGHT_SPEC}
        for view in _VIEWS:
            table = self._table(view)
            if table is None and view in ("cooperative", "traffic_light"):
                continue
            problem = _schema_problem(table, specs[view])
            if problem is not None:
                raise _err(f"scene {self.scene_id}: {view} table: {problem[0]}", self.sources.get(view),
                           None, problem[1])
        vpath = self.sources.get("vehicle")
        tags = self.vehicle["tag"].to_numpy()
        av_ids = pd.unique(self.vehicle["id"].to_numpy()[tags == int(Tag.AV)])
        if av_ids.size == 0:
            raise CorruptSceneError(f"scene {self.scene_id}: no AV row (tag AV) in the vehicle table",
                                    scene_id=self.scene_id, reason="no_av", path=vpath, field="tag")
        if av_ids.size > 1:
            raise _err(f"scene {self.scene_id}: {av_ids.size} different ids are tagged AV "
                       f"({_fmt_names(av_ids.tolist())}); expected exactly one", vpath, None, "tag")
        if not (tags == int(Tag.TARGET_AGENT)).any():
            raise CorruptSceneError(f"scene {self.scene_id}: no TARGET_AGENT row in the vehicle table",
                                    scene_id=self.scene_id, reason="no_target_agent", path=vpath, field="tag")
        self._check_one_target()
        self._check_times()
        self._check_av_speed(av_ids[0])
        for view in ("vehicle", "infrastructure", "cooperative"):
            table = self._table(view)
            if table is not None:
                _check_coordinates(table, self.sources.get(view))
        for column in ("city", "intersect_id"):
            seen = {view: sorted(set(self._table(view)[column].tolist())) for view in _VIEWS
                    if self._table(view) is not None and len(self._table(view))}
            reference = self._first(column)
            bad = [view for view, values in seen.items() if values != [reference]]
            if bad:
                detail = "; ".join(f"{v}: {_fmt_names(vals)}" for v, vals in seen.items())
                raise _err(f"scene {self.scene_id}: inconsistent {column} between or within views "
                           f"({detail}); expected the single value {reference!r} of the vehicle "
                           f"view's first row", self.sources.get(bad[0]), None, column)
        return self


    def _check_one_target(self) -> None:
        """One TARGET_AGENT: ids tagged TARGET_AGENT never seen at the same timestamp.

        Several ids one after the other are one target the vehicle's sensor re-identified
        after losing it (the simulator writes them so; the sample builder treats every
        TARGET_AGENT row as the target); two ids at the same time are two targets."""
        table = self.vehicle
        target = table[table["tag"].to_numpy() == int(Tag.TARGET_AGENT)]
        ids = pd.unique(target["id"].to_numpy())
        if ids.size < 2:
            return
        stamp = np.round(target["timestamp"].to_numpy() * 1000.0)  # [ms]: one file, one clock
        pairs = pd.DataFrame({"t": stamp, "id": target["id"].to_numpy()}).drop_duplicates()
        clash = pairs["t"].duplicated(keep=False).to_numpy()
        if not clash.any():
            logger.info("%s: scene %s: the TARGET_AGENT has %d ids one after the other (%s): re-identified",
                        self.sources.get("vehicle"), self.scene_id, ids.size, _fmt_names(ids.tolist()))
            return
        both = pairs[clash]
        t = both["t"].iloc[0]
        at = both[both["t"] == t]["id"].tolist()
        i = int(np.flatnonzero((stamp == t) & (target["id"].to_numpy() == at[1]))[0])
        raise CorruptSceneError(
            f"scene {self.scene_id}: {len(at)} different ids are tagged TARGET_AGENT at timestamp {t / 1000.0!r} "
            f"({_fmt_names(at)}); the format has one target per scene",
            scene_id=self.scene_id, reason="several_target_agents", path=self.sources.get("vehicle"),
            field="tag", row=_line_of(target, i))

    def _check_times(self) -> None:
        """Every view's timestamps spanning at most ``MAX_FRAGMENT_SPAN_S`` (a stray row at time 0)
        and lying within the vehicle view's time range widened by ``MAX_VIEW_OFFSET_S`` on each
        side (a shifted clock). A view may start late or end early (missing frames)."""
        vehicle = self.vehicle["timestamp"].to_numpy()
        start, end = float(vehicle.min()), float(vehicle.max())
        for view in _VIEWS:
            table = self._table(view)
            if table is None or len(table) == 0:
                continue
            path = self.sources.get(view)
            ts = table["timestamp"].to_numpy()
            if float(ts.max() - ts.min()) > MAX_FRAGMENT_SPAN_S:
                # The row farthest from the median time is the odd one out.
                i = int(np.argmax(np.abs(ts - np.median(ts))))
                raise _err(f"scene {self.scene_id}: {view} timestamps span {float(ts.max() - ts.min()):.6g} s "
                           f"({float(ts.min())!r} .. {float(ts.max())!r}); a fragment spans at most "
                           f"{MAX_FRAGMENT_SPAN_S:g} s (10 s in V2X-Seq); timestamp {float(ts[i])!r} is the "
                           f"farthest from the median {float(np.median(ts))!r}", path, _line_of(table, i),
                           "timestamp")
            outside = np.maximum(start - ts, ts - end)  # [s] > 0: before or after the vehicle view
            if view != "vehicle" and float(outside.max()) > MAX_VIEW_OFFSET_S:
                i = int(np.argmax(outside))
                raise _err(f"scene {self.scene_id}: the {view} view has timestamp {float(ts[i])!r} s, "
                           f"{float(outside[i]):.6g} s outside the vehicle view's {start!r} .. {end!r}; "
                           f"expected within {MAX_VIEW_OFFSET_S:g} s of it (are its timestamps shifted?)",
                           path, _line_of(table, i), "timestamp")

    def _check_av_speed(self, av_id: str) -> None:
        """The AV's own speed ``hypot(v_x, v_y)`` at most ``MAX_AV_SPEED`` in every row."""
        table = self.vehicle
        rows = np.flatnonzero(table["id"].to_numpy() == av_id)
        speed = np.hypot(table["v_x"].to_numpy()[rows], table["v_y"].to_numpy()[rows])
        if speed.size and float(speed.max()) > MAX_AV_SPEED:
            i = int(rows[np.argmax(speed)])
            vx, vy = float(table["v_x"].iloc[i]), float(table["v_y"].iloc[i])
            raise _err(f"scene {self.scene_id}: the AV {av_id!r} moves at {float(speed.max()):.6g} m/s "
                       f"(v_x {vx!r}, v_y {vy!r}); expected at most {MAX_AV_SPEED:g} m/s",
                       self.sources.get("vehicle"), _line_of(table, i), "v_x" if abs(vx) >= abs(vy) else "v_y")


def _line_of(table: pd.DataFrame, i: int) -> int | None:
    """File line of a table's i-th row (None for a table built in memory without lines)."""
    if schema.LINE_COLUMN not in table.columns:
        return None
    return int(table[schema.LINE_COLUMN].iloc[i])


def _check_coordinates(table: pd.DataFrame, path: Path | None) -> None:
    """x, y within ``MAX_COORDINATE`` m (farther is not on Earth; it overflows arc lengths)."""
    for name in ("x", "y"):
        v = np.abs(table[name].to_numpy())
        if v.size and float(v.max()) > MAX_COORDINATE:
            i = int(np.argmax(v))
            raise _err(f"{name} = {float(table[name].iloc[i])!r} m is beyond the plausible range "
                       f"+-{MAX_COORDINATE:g} m", path, _line_of(table, i), name)


# Widest plausible box per agent type [m] (``repair_swapped_sizes``); other types are not checked
# (a pedestrian's box is about square, so its length and width cannot be told apart).
MAX_WIDTH = {"VEHICLE": 3.5, "BICYCLE": 1.5}


def repair_swapped_sizes(table: pd.DataFrame, path: Path | None = None) -> pd.DataFrame:
    """Swap ``length`` and ``width`` of the tracks whose box is turned by 90 degrees.

    A track (one id) is *swapped* when its median width is wider than any agent of its type
    (``MAX_WIDTH``: 3.5 m for a VEHICLE, 1.5 m for a BICYCLE) while its median length is
    shorter than its width and would itself be a plausible width: then swapping is the only
    reading that makes sense (a car 1.8 m long and 4.5 m wide is a car 4.5 m long and 1.8 m
    wide), and it is done in every row of the track. A track too wide whichever way round
    (both sides wider than ``MAX_WIDTH``) is kept as it is. Either case issues one
    ``DimensionWarning`` per file naming the file, the track ids and their median sizes.
    Left as they are, such boxes block the neighbouring lanes and make every plan an
    emergency stop. Returns ``table`` itself when nothing is swapped, else a copy.
    """
    if len(table) == 0:
        return table
    codes, ids = pd.factorize(table["id"].to_numpy())
    types = table["type"].to_numpy()
    length, width = table["length"].to_numpy(), table["width"].to_numpy()
    med = pd.DataFrame({"c": codes, "l": length, "w": width}).groupby("c")[["l", "w"]].median()
    first_type = pd.Series(types).groupby(codes).first()
    swap, odd = [], []
    for name, limit in MAX_WIDTH.items():
        of_type = first_type.index[first_type.to_numpy() == schema.TYPE_CODES[name]]
        m = med.loc[of_type]
        too_wide = m["w"].to_numpy() > limit
        turned = too_wide & (m["l"].to_numpy() < m["w"].to_numpy()) & (m["l"].to_numpy() <= limit)
        swap += [(int(c), name) for c in of_type[turned]]
        odd += [(int(c), name) for c in of_type[too_wide & ~turned]]
    if not swap and not odd:
        return table

    def describe(items):
        shown = ", ".join(f"{ids[c]!r} ({name}, {med.at[c, 'l']:.3g} m long, {med.at[c, 'w']:.3g} m wide)"
                          for c, name in items[:5])
        return shown + (f" and {len(items) - 5} more" if len(items) > 5 else "")

    where = f"{path}: " if path is not None else ""
    if swap:
        warnings.warn(DimensionWarning(
            f"{where}{len(swap)} track(s) with length and width swapped: {describe(swap)}; wider than any "
            f"agent of the type (MAX_WIDTH {MAX_WIDTH}), so length and width were exchanged in every row"),
            stacklevel=3)
    if odd:
        warnings.warn(DimensionWarning(
            f"{where}{len(odd)} track(s) too wide for their type whichever way round: {describe(odd)}; "
            f"kept as written"), stacklevel=3)
    if not swap:
        return table
    rows = np.isin(codes, [c for c, _ in swap])
    out = table.copy()
    out.loc[rows, "length"], out.loc[rows, "width"] = width[rows], length[rows]
    out.attrs = dict(table.attrs)
    return out


# Plausibility limits of a fragment (``Fragment.validate``).
MAX_FRAGMENT_SPAN_S = 20.0  # [s] V2X-Seq fragments span 10 s; the simulator's too
MAX_VIEW_OFFSET_S = 2.0  # [s] how far a view's timestamps may lie outside the vehicle view's range (V2X-Seq: ms)
MAX_AV_SPEED = 70.0  # [m/s] 252 km/h: faster is a unit or a file error


# ------------------------------------------------------------------------------ dataset
_INTERSECT_RE = re.compile(r"\s*([^#\s]+)#(\d+)(?:-.*)?\s*")
_NUMBER_CHUNK = re.compile(r"(\d+)")


def _scene_sort_key(scene_id: str):
    """Natural order: '2' < '10'; integer ids sort numerically."""
    return tuple((0, int(c), c) if c.isdigit() else (1, 0, c) for c in _NUMBER_CHUNK.split(scene_id) if c)


def _has_csv(folder: Path) -> bool:
    return folder.is_dir() and any(p.is_file() for p in folder.glob("*.csv"))


class TFDDataset:
    """Lazy view of a V2X-Seq TFD cooperative dataset on disk (layout in the module docstring).

    Construction only looks at folders; files are read by ``load``. HD maps are parsed on
    first use and cached per dataset.

    Args:
        root:   the dataset root (the folder holding cooperative-vehicle-infrastructure/ and
                maps/), the cooperative-vehicle-infrastructure folder itself, or a folder with
                exactly one such root inside it (an unpacked archive such as
                ``V2X-Seq-TFD-Example/``; the one found is logged).
        reader: the values that fill what the release leaves empty (``ReaderConfig``).
        maps:   the folder of the HD-map files; default ``<root>/maps``.

    Attributes:
        root              dataset root: the folder that holds cooperative-vehicle-infrastructure
                          and maps (the parent of the folder passed, when that folder is the
                          cooperative-vehicle-infrastructure folder itself)
        cooperative_root  the cooperative-vehicle-infrastructure folder
        maps_root         the folder the HD maps are read from
        layout            "data" (``<split>/data/<scene>.csv``) or "flat" (``<split>/<scene>.csv``),
                          as found for the vehicle view
        splits            present splits among ("train", "val", "test_obs"), in that order

    Raises:
        LayoutError: naming every path looked for, when there is no
            cooperative-vehicle-infrastructure folder, no split folder, or no split with CSVs.
    """

    def __init__(self, root: str | Path, *, reader: ReaderConfig = ReaderConfig(), maps: str | Path | None = None):
        given = Path(root).expanduser()
        looked = [given / schema.COOPERATIVE_ROOT, given / schema.VIEW_FOLDERS["vehicle"]]
        inner = sorted(p.parent for p in given.glob(f"*/{schema.COOPERATIVE_ROOT}") if p.is_dir()) \
            if given.is_dir() else []
        if looked[0].is_dir():
            coop = looked[0]
        elif (given.name == schema.COOPERATIVE_ROOT and given.is_dir()) or looked[1].is_dir():
            coop = given
        elif len(inner) == 1:
            coop = inner[0] / schema.COOPERATIVE_ROOT
            logger.info("%s holds one V2X-Seq TFD root, %s: reading it", given, inner[0])
        else:
            several = f"; it holds several roots ({', '.join(str(p) for p in inner)}): name one" if inner else ""
            raise LayoutError(f"{given} is not a V2X-Seq TFD root: no folder "
                              f"{looked[0]} (nor {looked[1]}, when the root is the "
                              f"{schema.COOPERATIVE_ROOT} folder itself){several}")
        self.cooperative_root: Path = coop
        self.root: Path = coop.parent
        self.reader: ReaderConfig = reader
        self.maps_root: Path = Path(maps).expanduser() if maps is not None else self.root / schema.MAPS_FOLDER
        vehicle_root = coop / schema.VIEW_FOLDERS["vehicle"]
        self.splits: tuple[str, ...] = tuple(s for s in schema.SPLITS if (vehicle_root / s).is_dir())
        if not self.splits:
            others = sorted(p.name for p in vehicle_root.iterdir() if p.is_dir()) if vehicle_root.is_dir() else []
            raise LayoutError(f"no split folder under {vehicle_root}: looked for "
                              f"{', '.join(str(vehicle_root / s) for s in schema.SPLITS)}"
                              + (f"; found only {_fmt_names(others)}" if others else ""))
        self._split_layout: dict[str, str] = {}
        for split in self.splits:
            found = self._resolve(vehicle_root / split)
            if found is not None:
                self._split_layout[split] = found[1]
        if not self._split_layout:
            raise LayoutError("no vehicle CSV files in any split: looked in " + ", ".join(
                f"{vehicle_root / s / 'data'} and {vehicle_root / s}" for s in self.splits))
        layouts = sorted(set(self._split_layout.values()))
        self.layout: str = self._split_layout[next(s for s in self.splits if s in self._split_layout)]
        if len(layouts) > 1:
            logger.warning("TFD dataset %s mixes layouts between splits: %s", coop, self._split_layout)
        logger.info("TFD dataset %s: layout %r (%s), splits %s", coop, self.layout,
                    "<split>/data/<scene>.csv" if self.layout == "data" else "<split>/<scene>.csv",
                    ", ".join(self.splits))
        self._scene_cache: dict[str, list[str]] = {}
        self._vehicle_dirs: dict[str, Path] = {}
        self._maps: dict[Path, HDMap] = {}

    def __repr__(self) -> str:
        return f"TFDDataset(root={str(self.root)!r}, layout={self.layout!r}, splits={self.splits})"

    # -- folders
    @staticmethod
    def _resolve(base: Path) -> tuple[Path, str] | None:
        """(folder holding the CSVs, layout) for a ``<view>/<split>`` folder, or None."""
        has_data, has_flat = _has_csv(base / "data"), _has_csv(base)
        if has_data and has_flat:
            logger.warning("%s holds CSV files both in data/ and directly; reading data/", base)
        if has_data:
            return base / "data", "data"
        if has_flat:
            return base, "flat"
        return None

    def _check_split(self, split: str) -> None:
        if split not in self.splits:
            looked = self.cooperative_root / schema.VIEW_FOLDERS["vehicle"] / split
            raise LayoutError(f"split {split!r} is absent: no folder {looked}; present splits: "
                              f"{', '.join(self.splits)}")

    def _vehicle_dir(self, split: str) -> Path:
        if split in self._vehicle_dirs:
            return self._vehicle_dirs[split]
        self._check_split(split)
        base = self.cooperative_root / schema.VIEW_FOLDERS["vehicle"] / split
        found = self._resolve(base)
        if found is None:
            raise LayoutError(f"split {split!r} has no vehicle CSV files: looked in {base / 'data'} "
                              f"and {base}")
        self._vehicle_dirs[split] = found[0]
        return found[0]

    def _candidates(self, view: str, split: str, scene_id: str) -> list[Path]:
        base = self.cooperative_root / schema.VIEW_FOLDERS[view] / split
        first, second = base / "data", base
        if self._split_layout.get(split) == "flat":
            first, second = second, first
        return [first / f"{scene_id}.csv", second / f"{scene_id}.csv"]

    # -- listing
    def scene_ids(self, split: str, *, require_infrastructure: bool = True) -> list[str]:
        """Scene ids of ``split`` in natural order (numeric when the ids are integers).

        ``require_infrastructure=False`` lists every vehicle file's scene and only warns
        about those without an infrastructure file (loading one raises ``LayoutError``),
        so that a summary can count them as bad scenes and go on.

        Raises:
            LayoutError: the split is absent (lists the present ones), holds no CSV, or
                (``require_infrastructure``) a vehicle file has no infrastructure file (names both).
        """
        if split in self._scene_cache:
            return list(self._scene_cache[split])
        vdir = self._vehicle_dir(split)
        ids = sorted((p.stem for p in vdir.glob("*.csv") if p.is_file()), key=_scene_sort_key)
        infra_base = self.cooperative_root / schema.VIEW_FOLDERS["infrastructure"] / split
        infra = {p.stem for d in (infra_base / "data", infra_base) if d.is_dir()
                 for p in d.glob("*.csv") if p.is_file()}
        missing = [s for s in ids if s not in infra]
        if missing and not require_infrastructure:
            logger.warning("%d of %d vehicle scenes of %s have no infrastructure file (first: %s)",
                           len(missing), len(ids), split, missing[0])
            return ids
        if missing:
            s = missing[0]
            raise LayoutError(f"vehicle file {vdir / (s + '.csv')} has no infrastructure file: looked for "
                              f"{' and '.join(str(p) for p in self._candidates('infrastructure', split, s))}"
                              f" ({len(missing)} of {len(ids)} vehicle scenes lack one)")
        orphans = len(infra - set(ids))
        if orphans:
            logger.warning("%d infrastructure scenes in %s have no vehicle file; they are ignored",
                           orphans, infra_base)
        self._scene_cache[split] = ids
        return list(ids)

    def num_scenes(self, split: str) -> int:
        """Number of scenes in ``split`` (see ``scene_ids``)."""
        return len(self.scene_ids(split))

    def paths(self, scene_id: str, split: str) -> dict[str, Path]:
        """Files of one scene: "vehicle" and "infrastructure", plus "cooperative" and
        "traffic_light" when present.

        Raises:
            LayoutError: naming the paths looked for, when the vehicle or the
                infrastructure file is absent.
        """
        vfile = self._vehicle_dir(split) / f"{scene_id}.csv"
        if not vfile.is_file():
            raise LayoutError(f"scene {scene_id!r} is not in split {split!r}: no file {vfile}")
        out = {"vehicle": vfile}
        for view in ("infrastructure", "cooperative", "traffic_light"):
            cands = self._candidates(view, split, scene_id)
            hit = next((p for p in cands if p.is_file()), None)
            if hit is not None:
                out[view] = hit
            elif view == "infrastructure":
                raise LayoutError(f"vehicle file {vfile} has no infrastructure file: looked for "
                                  f"{' and '.join(str(p) for p in cands)}")
        return out

    # -- loading
    def load(self, scene_id: str, split: str, *, validate: bool = True, cooperative: bool = True) -> Fragment:
        """Read one scene's files into a ``Fragment`` (validated unless ``validate=False``).

        With ``validate`` (the default) tracks whose length and width are swapped are repaired
        first, with a ``DimensionWarning`` (``repair_swapped_sizes``), then ``Fragment.validate``
        runs; ``validate=False`` returns the tables exactly as read.

        ``cooperative=False`` skips the cooperative-view file (reference only; the sample
        builder does not read it), leaving ``Fragment.cooperative`` None.
        """
        paths = self.paths(scene_id, split)
        if not cooperative:
            paths.pop("cooperative", None)
        def trajectories(view: str, cooperative: bool = False) -> pd.DataFrame:
            table = read_trajectory_csv(paths[view], cooperative=cooperative, reader=self.reader)
            return repair_swapped_sizes(table, paths[view]) if validate else table

        frag = Fragment(
            scene_id=scene_id, split=split,
            vehicle=trajectories("vehicle"),
            infrastructure=trajectories("infrastructure"),
            cooperative=trajectories("cooperative", True) if "cooperative" in paths else None,
            traffic_lights=(read_traffic_light_csv(paths["traffic_light"])
                            if "traffic_light" in paths else None),
            sources=dict(paths))
        return frag.validate() if validate else frag

    def iter_fragments(self, split: str, *, validate: bool = True) -> Iterator[Fragment]:
        """Yield every scene of ``split`` in ``scene_ids`` order (each read when reached)."""
        for scene_id in self.scene_ids(split):
            yield self.load(scene_id, split, validate=validate)

    # -- maps
    def map_path(self, intersect_id: str) -> Path:
        """HD-map file of an intersection: ``yizhuang#4-1`` -> ``<maps_root>/yizhuang_hdmap4.json``.

        Raises:
            DataFormatError: ``intersect_id`` is not of the form ``<city>#<N>[-<k>]``.
            LayoutError: the map file is absent (names the expected file).
        """
        m = _INTERSECT_RE.fullmatch(str(intersect_id))
        if m is None:
            raise DataFormatError(f"intersect_id {intersect_id!r} is not of the form <name>#<N>[-<k>] "
                                  f"(e.g. 'yizhuang#4-1')", field="intersect_id")
        maps = self.maps_root
        path = maps / f"{m.group(1)}_hdmap{m.group(2)}.json"
        if not path.is_file():
            present = sorted(p.name for p in maps.glob("*.json")) if maps.is_dir() else []
            raise LayoutError(f"no HD map for intersect_id {intersect_id!r}: expected {path}"
                              + (f"; {maps} holds {', '.join(present)}" if present
                                 else f"; {maps} has no map files" if maps.is_dir()
                                 else f"; there is no folder {maps}"))
        return path

    def hdmap(self, intersect_id: str) -> HDMap:
        """The parsed HD map of an intersection (read once per dataset, then cached)."""
        path = self.map_path(intersect_id)
        if path not in self._maps:
            self._maps[path] = read_hdmap(path)
        return self._maps[path]


def bad_scene_record(split: str, scene_id: str, exc: Exception) -> dict:
    """JSON-ready description of a scene whose files do not read: split, scene, file, line,
    field (from a ``DataFormatError``; None where unknown), kind (the error class) and message."""
    path = getattr(exc, "path", None)
    return {"split": split, "scene": scene_id, "file": None if path is None else str(path),
            "line": getattr(exc, "row", None), "field": getattr(exc, "field", None),
            "kind": type(exc).__name__, "message": str(exc)}


# ----------------------------------------------------------------------------- writing
def write_fragment(fragment: Fragment, root: str | Path, *, layout: str = "data") -> dict[str, Path]:
    """Write a fragment's views under ``root`` in the TFD layout (folders are created).

    ``root`` is the dataset root (or the cooperative-vehicle-infrastructure folder itself).
    With ``layout="data"`` trajectory files go to ``<view>/<split>/data/<scene>.csv``; with
    ``"flat"`` to ``<view>/<split>/<scene>.csv``. Traffic lights always go to
    ``traffic-light/<split>/<scene>.csv``, as in the released dataset. Existing files are
    overwritten. Returns view name -> written file; ``TFDDataset(root).load(...)`` gives a
    fragment that ``equals`` this one.

    Raises:
        ConfigError: unknown layout or split, or a scene id that is not a plain file name.
        DataFormatError: a table that is not a valid trajectory / traffic-light table.
    """
    if layout not in ("data", "flat"):
        raise ConfigError(f"layout must be 'data' or 'flat', got {layout!r}")
    if fragment.split not in schema.SPLITS:
        raise ConfigError(f"fragment split must be one of {', '.join(schema.SPLITS)}, got {fragment.split!r}")
    sid = str(fragment.scene_id)
    if not sid or sid != sid.strip() or any(c in sid for c in "/\\\0") or sid in (".", ".."):
        raise ConfigError(f"scene id {sid!r} cannot be used as a file name")
    root = Path(root)
    coop = root if root.name == schema.COOPERATIVE_ROOT else root / schema.COOPERATIVE_ROOT
    out: dict[str, Path] = {}
    for view in _VIEWS:
        table = fragment._table(view)
        if table is None:
            continue
        folder = coop / schema.VIEW_FOLDERS[view] / fragment.split
        if layout == "data" and view != "traffic_light":
            folder = folder / "data"
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{sid}.csv"
        if view == "traffic_light":
            write_traffic_light_csv(table, path)
        elif view == "cooperative":
            _write_table(table, path, _COOPERATIVE_SPEC, "cooperative trajectory")
        else:
            _write_table(table, path, _TRAJECTORY_SPEC, f"{view} trajectory")
        out[view] = path
    logger.debug("wrote scene %s (%s) to %s: %s", sid, fragment.split, coop, ", ".join(out))
    return out
