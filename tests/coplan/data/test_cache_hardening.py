"""The sample cache meets broken files and a broken cache folder (issue 15): coplan errors naming
the path, never IsADirectoryError / FileExistsError / UnicodeDecodeError / IndexError."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from coplan.data.cache import preprocess, remove_stale_tmp
from coplan.errors import CacheError, DataFormatError

FIXTURE = Path(__file__).resolve().parents[2] / "fixtures" / "tfd_mini"
VEHICLE = "cooperative-vehicle-infrastructure/vehicle-trajectories/{split}/data/{scene}.csv"


@pytest.fixture()
def root(tmp_path) -> Path:
    out = tmp_path / "tfd"
    shutil.copytree(FIXTURE, out)
    return out


def _vehicle(root: Path, scene: str = "10004", split: str = "val") -> Path:
    return root / VEHICLE.format(split=split, scene=scene)


def test_a_vehicle_file_that_is_not_utf8_is_a_bad_scene(root, tmp_path):
    path = _vehicle(root)
    path.write_bytes(path.read_bytes().replace(b"PEK", b"P\xffK", 1))
    report = preprocess(root, "val", cache_dir=tmp_path / "cache")
    assert [b["scene"] for b in report.bad_scenes] == ["10004"]
    assert "10004.csv" in report.bad_scenes[0]["message"] and "UTF-8" in report.bad_scenes[0]["message"]
    with pytest.raises(DataFormatError, match=r"10004\.csv.*UTF-8"):
        preprocess(root, "val", cache_dir=tmp_path / "cache", strict=True)


def test_a_short_first_row_is_a_bad_scene_naming_its_line(root, tmp_path):
    path = _vehicle(root)
    lines = path.read_text().splitlines()
    lines[1] = ",".join(lines[1].split(",")[:5])
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError, match=r"10004\.csv, line 2"):
        preprocess(root, "val", cache_dir=tmp_path / "cache", strict=True)
    report = preprocess(root, "val", cache_dir=tmp_path / "cache")
    assert [b["scene"] for b in report.bad_scenes] == ["10004"]


def test_a_directory_where_an_entry_should_be_is_a_cache_error(root, tmp_path):
    cache = tmp_path / "cache"
    (cache / "val" / "10004.pkl").mkdir(parents=True)
    with pytest.raises(CacheError, match=r"10004\.pkl is a directory where a cache entry should be") as info:
        preprocess(root, "val", cache_dir=cache)
    assert info.value.kind == "foreign"
    assert (cache / "val" / "10004.pkl").is_dir()  # not ours to delete


def test_a_file_where_the_split_folder_should_be_is_a_cache_error(root, tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "val").write_text("not a folder")
    with pytest.raises(CacheError, match=r"val is a file where the cache folder .*val should be"):
        preprocess(root, "val", cache_dir=cache)
    (cache / "val").unlink()
    cache.rmdir()
    cache.write_text("not a folder either")
    with pytest.raises(CacheError, match=r"cache is a file where the cache folder"):
        preprocess(root, "val", cache_dir=cache)


def test_cache_errors_cross_worker_processes_intact():
    import pickle

    exc = pickle.loads(pickle.dumps(CacheError("x.pkl: bad", kind="partial")))
    assert isinstance(exc, CacheError) and exc.kind == "partial" and str(exc) == "x.pkl: bad"


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid  # reaped: no process has it now (pids are not reused this fast)


def test_stale_temporary_files_are_removed_and_live_ones_kept(root, tmp_path):
    cache = tmp_path / "cache"
    split, maps = cache / "val", cache / "maps"
    split.mkdir(parents=True)
    maps.mkdir()
    dead = split / f".10004.pkl.{_dead_pid()}.tmp"  # its writer crashed
    old = split / f".10004.pkl.{os.getpid()}.tmp"  # a live pid, but written 2 h ago
    live = split / f".10001.pkl.{os.getpid()}.tmp"  # being written now
    dead_map = maps / f".abc.npz.{_dead_pid()}.12345.tmp"
    for f in (dead, old, live, dead_map):
        f.write_bytes(b"half")
    two_hours_ago = time.time() - 7200
    os.utime(old, (two_hours_ago, two_hours_ago))
    assert remove_stale_tmp(split) == 2
    assert not dead.exists() and not old.exists() and live.exists()
    preprocess(root, "val", cache_dir=cache)  # also cleans maps/
    assert not dead_map.exists() and live.exists()
    assert (split / "10004.pkl").is_file()
