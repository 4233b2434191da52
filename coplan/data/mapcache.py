"""Segmented HD maps, built once per map and then cached: in this process and on disk.

A real V2X-Seq map (about 41 MB of JSON, 25k lanes) takes seconds to read and segment,
and every scene of an intersection uses it. ``load_segmented_map`` does that work once:

* In process: a memo keyed by the map file's content digest and the ``MapConfig``
  fingerprint returns the very same ``MapData`` object on later calls (a ``stat`` of the
  file and two dictionary look-ups). Files with identical bytes share one entry. The memo
  keeps the ``MEMO_MAPS`` most recently used maps (about 125 MiB each at real size).
* On disk (with ``cache_dir``): one entry per map content and config,
  ``<cache_dir>/map-<content digest>-<config fingerprint>.npz``, an uncompressed numpy
  ``.npz`` archive of the ``MapData`` arrays plus its key. Entries hold plain arrays only
  and are read with ``allow_pickle=False``: no code runs on load. The key is a hash of the
  map file's bytes, the ``MapConfig`` fingerprint and the code version (a hash of the
  source of ``hdmap.py``, ``mapfeatures.py``, ``geometry.py`` and ``types.py``). An entry
  whose key differs is *stale*; one that cannot be read whole or fails the ``MapData``
  checks is *partial*. Both are logged as a warning and rebuilt, never read silently.
  (A changed map file has another content digest, so it gets an entry of its own; the old
  entry is left in place and never read for the new file.)
  Entries are written to a temporary name and renamed into place (``os.replace``), so an
  interrupted run leaves no half-written entry under the final name.

Example::

    map_data = load_segmented_map(Path("maps/yizhuang_hdmap4.json"), MapConfig(), Path("cache/maps"))
"""
from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import threading
import time
import zipfile
from collections import OrderedDict
from functools import lru_cache
from pathlib import Path

import numpy as np

from coplan.config import MapConfig, fingerprint
from coplan.errors import CoplanError
from coplan.types import MapData

log = logging.getLogger(__name__)

__all__ = ["MEMO_MAPS", "clear_memo", "code_version", "entry_path", "file_digest", "load_segmented_map", "map_key",
           "source_digest"]

MEMO_MAPS = 8  # segmented maps kept in process (least recently used dropped first)
_FORMAT = 1  # bump when the entry layout changes
# Modules whose source decides what a segmented map contains: any edit invalidates entries.
_CODE_MODULES = ("data/hdmap.py", "data/mapfeatures.py", "geometry.py", "types.py")
_KEY_MEMBER = "__key__"
_FORMAT_MEMBER = "__format__"

_LOCK = threading.Lock()
_DIGESTS: dict[tuple[str, int, int], str] = {}  # (resolved path, size, mtime) -> content digest
_MEMO: OrderedDict[tuple[str, str], MapData] = OrderedDict()  # (content digest, config fp) -> map


def source_digest(modules: tuple[str, ...]) -> str:
    """Hex digest of the source of ``modules`` (paths relative to the ``coplan`` package):
    the code version a cache entry was built with."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for rel in modules:
        h.update(rel.encode())
        h.update((root / rel).read_bytes())
    return h.hexdigest()[:16]


@lru_cache(maxsize=1)
def code_version() -> str:
    """Hex digest of the source of the modules that decide what a segmented map contains."""
    return source_digest(_CODE_MODULES)


def file_digest(path: Path) -> str:
    """Hash of the file's bytes, remembered per (path, size, mtime) so a file is hashed once per process."""
    st = path.stat()
    stamp = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    digest = _DIGESTS.get(stamp)
    if digest is None:
        h = hashlib.blake2b(digest_size=16)
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 22), b""):
                h.update(block)
        digest = _DIGESTS[stamp] = h.hexdigest()
    return digest


def map_key(digest: str, config: MapConfig) -> str:
    """Hex key of an entry: the map's content digest, the config fingerprint and the code version."""
    h = hashlib.sha256()
    for part in (digest, fingerprint(config), code_version(), str(_FORMAT)):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


def entry_path(path: Path, config: MapConfig, cache_dir: Path) -> Path:
    """Where the on-disk entry of the map file ``path`` under ``config`` lives."""
    return Path(cache_dir) / f"map-{file_digest(Path(path))}-{fingerprint(config)}.npz"


def clear_memo() -> None:
    """Forget the in-process memo (the on-disk entries stay)."""
    with _LOCK:
        _MEMO.clear()
        _DIGESTS.clear()


def _write_entry(entry: Path, key: str, map_data: MapData) -> None:
    entry.parent.mkdir(parents=True, exist_ok=True)
    tmp = entry.with_name(f".{entry.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    arrays = {f.name: getattr(map_data, f.name) for f in dataclasses.fields(MapData)}
    try:
        with open(tmp, "wb") as fh:
            np.savez(fh, **{_KEY_MEMBER: np.array(key), _FORMAT_MEMBER: np.array(_FORMAT)}, **arrays)
        os.replace(tmp, entry)
    finally:
        tmp.unlink(missing_ok=True)


class _BadEntry(Exception):
    def __init__(self, kind: str, why: str):
        super().__init__(why)
        self.kind, self.why = kind, why


def _read_entry(entry: Path, key: str) -> MapData:
    """The MapData of an entry; ``_BadEntry`` (kind "stale" or "partial") when it cannot be trusted."""
    try:
        with np.load(entry, allow_pickle=False) as archive:
            names = set(archive.files)
            if _KEY_MEMBER not in names:
                raise _BadEntry("partial", "it has no key")
            if str(archive[_KEY_MEMBER]) != key:
                raise _BadEntry("stale", "its map file, MapConfig or code version differs")
            fields = [f.name for f in dataclasses.fields(MapData)]
            missing = [n for n in fields if n not in names]
            if missing:
                raise _BadEntry("partial", f"it lacks the field(s) {', '.join(missing)}")
            map_data = MapData(**{n: archive[n] for n in fields})
    except _BadEntry:
        raise
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile) as exc:  # truncated or corrupt zip
        raise _BadEntry("partial", f"it cannot be read whole ({type(exc).__name__}: {exc})") from None
    try:
        return map_data.validate(f"map cache entry {entry}")
    except CoplanError as exc:
        raise _BadEntry("partial", f"its arrays fail the MapData checks ({exc})") from None


def _build(path: Path, config: MapConfig) -> MapData:
    from coplan.data.hdmap import read_hdmap
    from coplan.data.mapfeatures import segment_map

    start = time.perf_counter()
    hdmap = read_hdmap(path)
    map_data = segment_map(hdmap, config)
    log.info("segmented map %s: %d lanes -> %d lane segments, %d polygons in %.1f s", path, hdmap.num_lanes,
             map_data.num_lanes, map_data.num_polygons, time.perf_counter() - start)
    return map_data


def load_segmented_map(path: Path, config: MapConfig, cache_dir: Path | None = None) -> MapData:
    """The whole map of the HD-map file ``path``, segmented with ``config`` (``segment_map``).

    Read and segmented once, then served from the in-process memo (the same object) and,
    with ``cache_dir``, from an on-disk ``.npz`` entry there (see the module docstring);
    a stale or partial entry is logged as a warning and rebuilt. Without ``cache_dir``
    only the in-process memo is used. A cache that cannot be written is logged as a
    warning; the map is still returned.

    Raises:
        MapError: the file is not a valid map (``read_hdmap``).
        OSError: the file cannot be read.
    """
    path = Path(path)
    digest = file_digest(path)
    memo_key = (digest, fingerprint(config))
    with _LOCK:
        hit = _MEMO.get(memo_key)
        if hit is not None:
            _MEMO.move_to_end(memo_key)
            return hit
    map_data = None
    if cache_dir is not None:
        key = map_key(digest, config)
        entry = entry_path(path, config, Path(cache_dir))
        if entry.exists():
            try:
                map_data = _read_entry(entry, key)
                log.debug("map %s read from the cache entry %s", path, entry)
            except _BadEntry as exc:
                log.warning("%s map cache entry %s for %s: %s; rebuilding", exc.kind, entry, path, exc.why)
        if map_data is None:
            map_data = _build(path, config)
            try:
                _write_entry(entry, key, map_data)
            except OSError as exc:
                log.warning("could not write the map cache entry %s (%s); continuing without it", entry, exc)
    else:
        map_data = _build(path, config)
    with _LOCK:
        _MEMO[memo_key] = map_data
        _MEMO.move_to_end(memo_key)
        while len(_MEMO) > MEMO_MAPS:
            _MEMO.popitem(last=False)
    return map_data
