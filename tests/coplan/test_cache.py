"""Preprocessing cache: keys, stale and partial entries, parallel workers, the whole data path."""
import dataclasses
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from coplan.config import MapConfig, SampleConfig
from coplan.data.cache import load_samples, preprocess, read_entry
from coplan.errors import CacheError

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "tfd_mini"


@pytest.fixture()
def root(tmp_path):
    dst = tmp_path / "tfd"
    shutil.copytree(FIXTURE, dst)
    return dst


def test_full_data_path_from_csv_to_cached_samples(root):
    report = preprocess(root, "train", workers=1)
    assert (report.scenes, report.built, report.samples) == (3, 3, 60)
    assert not report.corrupt_scenes and not report.skipped_samples
    result = load_samples(report.cache_dir, "train", "10001")
    for sample in result.samples:
        sample.scene.validate()
    assert result.sample(0).scene.fused.num_steps == 16


def test_second_run_reuses_valid_entries(root):
    preprocess(root, "train")
    again = preprocess(root, "train")
    assert (again.reused, again.built, again.rebuilt_stale, again.rebuilt_partial) == (3, 0, 0, 0)


def test_changed_source_file_makes_entry_stale_and_rebuilt(root, caplog):
    preprocess(root, "train")
    csv = next((root / "cooperative-vehicle-infrastructure/infrastructure-trajectories/train/data").glob("10002.csv"))
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join(lines[:-1]) + "\n")  # drop the last row
    with caplog.at_level(logging.WARNING):
        again = preprocess(root, "train")
    assert (again.rebuilt_stale, again.reused) == (1, 2)
    assert "stale cache entry" in caplog.text and "10002.pkl" in caplog.text


def test_changed_config_makes_every_entry_stale(root):
    preprocess(root, "train")
    again = preprocess(root, "train", config=SampleConfig(map=MapConfig(crop_radius=100.0)))
    assert again.rebuilt_stale == 3


def test_truncated_entry_is_detected_as_partial_and_rebuilt(root):
    report = preprocess(root, "train")
    entry = report.cache_dir / "train" / "10003.pkl"
    data = entry.read_bytes()
    entry.write_bytes(data[: len(data) // 2])
    with pytest.raises(CacheError, match="partial cache entry"):
        read_entry(entry)
    again = preprocess(root, "train")
    assert (again.rebuilt_partial, again.reused) == (1, 2)
    read_entry(entry)  # whole again


def test_foreign_file_is_not_read_as_an_entry(tmp_path):
    bogus = tmp_path / "x.pkl"
    bogus.write_bytes(b"not a cache entry at all, but long enough to hold a header" * 2)
    with pytest.raises(CacheError, match="not a coplan cache entry"):
        read_entry(bogus)


def test_two_workers_give_the_same_samples_as_one(root, tmp_path):
    one = preprocess(root, "train", cache_dir=tmp_path / "c1", workers=1)
    two = preprocess(root, "train", cache_dir=tmp_path / "c2", workers=2)
    assert one.samples == two.samples
    a = load_samples(one.cache_dir, "train", "10001").sample(7).scene
    b = load_samples(two.cache_dir, "train", "10001").sample(7).scene
    for field in dataclasses.fields(a.fused):
        np.testing.assert_array_equal(getattr(a.fused, field.name), getattr(b.fused, field.name))
    np.testing.assert_array_equal(a.future, b.future)


def test_corrupt_scene_is_counted_in_the_report(root):
    csv = root / "cooperative-vehicle-infrastructure/vehicle-trajectories/train/data/10001.csv"
    text = csv.read_text().replace("TARGET_AGENT", "OTHERS")
    csv.write_text(text)
    report = preprocess(root, "train")
    assert report.corrupt_scenes == [("10001", "no_target_agent")]
    assert report.samples == 40
