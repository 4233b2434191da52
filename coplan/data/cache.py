"""On-disk cache of preprocessed samples, and the parallel preprocessing that fills it.

Layout: ``<cache_dir>/<split>/<scene_id>.pkl``, one file per fragment holding its samples
and skip report, and ``<cache_dir>/maps/`` holding each segmented HD map once
(``coplan.data.mapcache``: a released map reads and segments in ~2.5 s, loads in ~0.1 s). Every file carries a header with its key: a hash of the sample config,
the bytes of every source file (vehicle, infrastructure, traffic-light CSVs and the map)
and the code version (a hash of the data-path modules' source). A file whose key differs
is *stale*; a file that is truncated or fails its checksum is *partial*. Both are
detected, logged and rebuilt, never read silently.

Files are written to a temporary name (``.<name>.<pid>.tmp``) and renamed into place, so an
interrupted run leaves no half-written entry under the final name; ``preprocess`` removes the
temporary files a crashed run left (their process is gone, or they are older than an hour:
``remove_stale_tmp``). A directory where an entry should be, or a file where a cache folder
should be, is a ``CacheError`` naming it (never deleted: it is not ours). Entries are Python pickles: only read
caches you (or your own jobs) wrote.
"""
from __future__ import annotations

import csv
import hashlib
import logging
import os
import pickle
import re
import struct
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

from coplan.config import SampleConfig
from coplan.data.mapcache import file_digest, source_digest
from coplan.data.samples import FragmentSamples, Skipped, build_samples
from coplan.errors import CacheError, CorruptSceneError, DataFormatError, LayoutError

log = logging.getLogger(__name__)

_MAGIC = b"COPLANC1"
_HEADER = struct.Struct("<8s32sQ32s")  # magic, key digest, payload length, payload sha256

# Modules whose source decides what a sample contains: any edit invalidates the cache.
_CODE_MODULES = ("config.py", "types.py", "geometry.py", "candidates.py",
                 "data/schema.py", "data/tfd.py", "data/hdmap.py", "data/fusion.py",
                 "data/mapfeatures.py", "data/samples.py", "data/cache.py")


@lru_cache(maxsize=1)
def code_version() -> str:
    """Hex digest of the data-path source files (changes whenever that code changes)."""
    return source_digest(_CODE_MODULES)


def cache_key(config: SampleConfig, sources: dict[str, Path]) -> bytes:
    """32-byte key of one fragment's entry: config, source file contents and code version."""
    h = hashlib.sha256()
    h.update(config.fingerprint().encode())
    h.update(code_version().encode())
    for name in sorted(sources):
        h.update(name.encode())
        h.update(file_digest(Path(sources[name])).encode())
    return h.digest()


def _check_folder(folder: Path) -> None:
    """Make ``folder`` (and its parents); ``CacheError`` naming it when a file is in the way."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as exc:
        blocker = next((p for p in [folder, *folder.parents] if p.exists() and not p.is_dir()), folder)
        raise CacheError(f"{blocker} is a file where the cache folder {folder} should be; move it away or "
                         f"choose another cache folder (--cache)", kind="foreign") from exc


def write_entry(path: Path, key: bytes, result: FragmentSamples) -> None:
    """Atomically write one fragment's samples under ``path``.

    Raises:
        CacheError (kind "foreign"): a directory is where the entry should be, a file is where
            one of its folders should be, or the entry cannot be written (the message says which).
    """
    payload = pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL)
    header = _HEADER.pack(_MAGIC, key, len(payload), hashlib.sha256(payload).digest())
    _check_folder(path.parent)
    if path.is_dir():
        raise CacheError(f"{path} is a directory where a cache entry should be; remove it or choose another "
                         f"cache folder (--cache)", kind="foreign")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(header)
            fh.write(payload)
        os.replace(tmp, path)
    except OSError as exc:
        raise CacheError(f"{path}: cannot write the cache entry ({type(exc).__name__}: {exc})",
                         kind="foreign") from exc
    finally:
        tmp.unlink(missing_ok=True)


STALE_TMP_S = 3600.0  # [s] a temporary file older than this is left over from a crashed run


_TMP_PID = re.compile(r"\.(\d+)(?:\.\d+)?\.tmp$")  # ".<name>.<pid>[.<thread>].tmp"


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process
    except (OverflowError, ValueError):
        return False  # not a pid this system can have
    return True


def remove_stale_tmp(folder: Path, *, max_age_s: float = STALE_TMP_S) -> int:
    """Remove the temporary files an interrupted write left in ``folder``; returns how many.

    Entries are written as ``.<name>.<pid>[.<thread>].tmp`` and renamed into place
    (``write_entry``, ``coplan.data.mapcache``). One is stale when the process ``pid`` is not
    running on this machine or the file is older than ``max_age_s`` (1 h): a live writer renames
    its file within seconds. ``preprocess`` calls this on the split's folder and on ``maps/``.
    """
    import time

    removed = 0
    if not folder.is_dir():
        return 0
    now = time.time()
    for tmp in folder.glob(".*.tmp"):
        pid = _TMP_PID.search(tmp.name)
        try:
            stale = (now - tmp.stat().st_mtime > max_age_s) or (pid is not None and not _pid_alive(int(pid[1])))
            if stale and tmp.is_file():
                tmp.unlink()
                removed += 1
        except OSError:
            continue  # gone meanwhile, or not ours to remove
    if removed:
        log.info("removed %d stale temporary file(s) from %s", removed, folder)
    return removed


def read_entry(path: Path, key: bytes | None = None) -> FragmentSamples:
    """Read one entry; ``CacheError`` saying *stale* or *partial* when it cannot be trusted.

    ``key=None`` skips the staleness check (used to read a cache whose sources are gone).
    """
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except OSError as exc:
        raise CacheError(f"{path}: unreadable cache entry ({exc})", kind="foreign") from exc
    if len(raw) < _HEADER.size:
        raise CacheError(f"{path}: partial cache entry ({len(raw)} bytes, header needs {_HEADER.size})",
                         kind="partial")
    magic, stored_key, length, digest = _HEADER.unpack_from(raw)
    if magic != _MAGIC:
        raise CacheError(f"{path}: not a coplan cache entry (bad magic {magic!r})", kind="foreign")
    if key is not None and stored_key != key:
        raise CacheError(f"{path}: stale cache entry (config, source files or code version changed)",
                         kind="stale")
    payload = raw[_HEADER.size:]
    if len(payload) != length or hashlib.sha256(payload).digest() != digest:
        raise CacheError(f"{path}: partial cache entry (payload {len(payload)} of {length} bytes or checksum "
                         "mismatch)", kind="partial")
    return pickle.loads(payload)


@dataclass
class PreprocessReport:
    """What ``preprocess`` did, for the CLI summary (all counts are fragments unless named samples)."""

    split: str
    cache_dir: Path
    scenes: int = 0
    built: int = 0
    reused: int = 0
    rebuilt_stale: int = 0
    rebuilt_partial: int = 0
    samples: int = 0
    skipped_samples: dict[str, int] = field(default_factory=dict)
    corrupt_scenes: list[tuple[str, str]] = field(default_factory=list)  # (scene id, reasons)
    bad_scenes: list[dict] = field(default_factory=list)  # scenes whose files do not read (bad_scene_record)
    seconds: float = 0.0

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["cache_dir"] = str(self.cache_dir)
        return d


# Worker state: each process opens the dataset once and keeps segmented maps.
_WORKER: dict = {}


def _worker_init(root: str, config: SampleConfig, maps: str | None = None, cache_dir: str | None = None) -> None:
    """Per-process state: the dataset, the config and, given ``cache_dir`` (the run's cache
    folder), the on-disk map cache ``<cache_dir>/maps``; without it maps are memoised in
    process only (``coplan.data.mapcache``)."""
    from coplan.data.tfd import TFDDataset

    _WORKER["dataset"] = TFDDataset(root, reader=config.reader, maps=maps)
    _WORKER["config"] = config
    _WORKER["map_cache"] = None if cache_dir is None else Path(cache_dir) / "maps"


def _segmented_map(intersect_id: str):
    """The segmented map of an intersection: read and segmented once per map file content and
    process (then memoised, and cached on disk when the worker has a map cache)."""
    from coplan.data.mapcache import load_segmented_map

    return load_segmented_map(_WORKER["dataset"].map_path(intersect_id), _WORKER["config"].map,
                              _WORKER.get("map_cache"))


def _map_path(ds, scene_id: str, split: str) -> Path:
    """The map file of a scene, from the intersect_id of its vehicle file's first row (no full parse)."""
    vehicle = Path(ds.paths(scene_id, split)["vehicle"])
    try:
        with open(vehicle, newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            header = [h.strip() for h in next(reader, [])]
            row = next(reader, None)
        column = header.index("intersect_id") if "intersect_id" in header else None
        if row is not None and column is not None and column < len(row):
            return ds.map_path(row[column].strip())
    except (UnicodeDecodeError, csv.Error):
        pass
    # Not UTF-8, no data row, no intersect_id column or a short first row: the reader names
    # the file, line and field (and, if the file reads after all, gives the intersect_id).
    return ds.map_path(ds.load(scene_id, split).intersect_id)


def _process_one(args: tuple[str, str, str, bool]) -> tuple[str, str, FragmentSamples | dict]:
    """Build or reuse one fragment's entry.

    Returns (scene id, outcome, result): outcome "built", "reused", "rebuilt_stale",
    "rebuilt_partial" with the ``FragmentSamples``, or "bad" with ``bad_scene_record``
    (nothing is written for a scene that does not read). ``strict`` re-raises instead.
    """
    from coplan.data.tfd import bad_scene_record

    split, scene_id, cache_dir, strict = args
    ds, config = _WORKER["dataset"], _WORKER["config"]
    try:
        sources = dict(ds.paths(scene_id, split))
        sources.pop("cooperative", None)  # reference only: not an input of the samples
        sources["map"] = _map_path(ds, scene_id, split)
        key = cache_key(config, {k: v for k, v in sources.items() if v is not None})
        path = Path(cache_dir) / split / f"{scene_id}.pkl"
        outcome = "built"
        if path.exists():
            try:
                return scene_id, "reused", read_entry(path, key)
            except CacheError as exc:
                log.warning("%s; rebuilding", exc)
                outcome = "rebuilt_stale" if exc.kind == "stale" else "rebuilt_partial"
        try:
            fragment = ds.load(scene_id, split, cooperative=False)
        except CorruptSceneError as exc:
            log.warning("%s; counted as a corrupt scene", exc)
            result = FragmentSamples(scene_id, None, [], [Skipped(scene_id, None, exc.reason)], config)
        else:
            result = build_samples(fragment, _segmented_map(fragment.intersect_id), config)
    except (DataFormatError, LayoutError) as exc:
        if strict:
            raise
        log.warning("bad scene %s/%s: %s", split, scene_id, exc)
        return scene_id, "bad", bad_scene_record(split, scene_id, exc)
    write_entry(path, key, result)
    return scene_id, outcome, result


def preprocess(root: str | Path, split: str, *, cache_dir: str | Path | None = None,
               config: SampleConfig = SampleConfig(), workers: int = 1, progress: bool = False,
               limit: int | None = None, maps: str | Path | None = None, strict: bool = False) -> PreprocessReport:
    """Preprocess every fragment of ``split`` into the cache (reusing valid entries).

    Args:
        root: V2X-Seq TFD root (see ``TFDDataset``).
        split: "train", "val" or "test_obs".
        cache_dir: where entries go; default ``<root>/.coplan-cache``.
        workers: processes; 1 runs in this process.
        progress: show a tqdm progress bar.
        limit: only the first ``limit`` scenes (for quick looks).
        maps: the folder of the HD maps (default ``<root>/maps``).
        strict: raise the first bad scene's error; by default a scene whose files do not read
            is reported in ``PreprocessReport.bad_scenes`` (file, line, field) and skipped.
    """
    import time

    from tqdm import tqdm

    from coplan.data.tfd import TFDDataset

    start = time.perf_counter()
    ds = TFDDataset(root, reader=config.reader, maps=maps)
    cache_dir = Path(cache_dir) if cache_dir is not None else Path(ds.root) / ".coplan-cache"
    ids = ds.scene_ids(split, require_infrastructure=strict)[:limit]
    report = PreprocessReport(split=split, cache_dir=cache_dir, scenes=len(ids))
    jobs = [(split, sid, str(cache_dir), strict) for sid in ids]
    _check_folder(cache_dir / split)
    for folder in (cache_dir / split, cache_dir / "maps"):
        remove_stale_tmp(folder)
    maps = None if maps is None else str(maps)
    if workers <= 1:
        _worker_init(str(root), config, maps, str(cache_dir))
        results = map(_process_one, jobs)
        pool = None
    else:
        pool = ProcessPoolExecutor(max_workers=workers, initializer=_worker_init, initargs=(str(root), config, maps, str(cache_dir)))
        results = pool.map(_process_one, jobs, chunksize=max(1, len(jobs) // (8 * workers)))
    try:
        for scene_id, outcome, result in tqdm(results, total=len(jobs), disable=not progress,
                                              desc=f"preprocess {split}", unit="scene"):
            if outcome == "bad":
                report.bad_scenes.append(result)
                continue
            setattr(report, outcome, getattr(report, outcome) + 1)
            report.samples += len(result.samples)
            for s in result.skipped:
                report.skipped_samples[s.reason] = report.skipped_samples.get(s.reason, 0) + 1
            if result.corrupt:
                reasons = sorted({s.reason for s in result.skipped})
                report.corrupt_scenes.append((scene_id, ",".join(reasons)))
    finally:
        if pool is not None:
            pool.shutdown()
    report.seconds = time.perf_counter() - start
    return report


def load_samples(cache_dir: str | Path, split: str, scene_id: str) -> FragmentSamples:
    """Read one fragment's cached samples (no staleness check: use ``preprocess`` to refresh)."""
    return read_entry(Path(cache_dir) / split / f"{scene_id}.pkl")
