"""The real V2X-Seq example scenes (tests/fixtures/v2x_seq_example): read, fuse, build samples, and
match the dataset's own cooperative file.

The CSV files are unmodified copies of the official V2X-Seq-TFD-Example split (train/10002,
val/1001; see the fixture's NOTICE.md). Their 40 MB HD maps are not included: the maps in
``v2x_seq_example/maps`` are hand-made from the scenes' own tracks by
``tests/fixtures/make_v2x_seq_maps.py`` (one lane per moving vehicle track), so that samples
can be built; nothing here depends on the real map.
"""
import csv
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from coplan.cli import main
from coplan.config import JumpConfig, ReaderConfig
from coplan.data import TFDDataset, build_samples, segment_map
from coplan.data.cache import preprocess
from coplan.data.fusion import compare_with_cooperative, frame_index
from coplan.data.inspect import inspect_dataset
from coplan.data.samples import plausible_rows
from coplan.data.tfd import read_trajectory_csv
from coplan.errors import DataFormatError
from coplan.types import AgentType, LightColor, SubType, Tag

REAL = Path(__file__).resolve().parents[1] / "fixtures" / "v2x_seq_example"
COOP = REAL / "cooperative-vehicle-infrastructure"
SCENES = (("train", "10002"), ("val", "1001"))
# The official associations of the tagged agents, read off the cooperative files by hand.
OFFICIAL = {"10002": (("100022", "200015"),),
            "1001": (("100006", "200005"), ("100008", "200006"), ("100009", "200010"))}


@pytest.fixture(scope="module")
def dataset():
    return TFDDataset(REAL)


@pytest.fixture(scope="module")
def fragments(dataset):
    return {sid: dataset.load(sid, split) for split, sid in SCENES}


@pytest.fixture(scope="module")
def built(dataset, fragments):
    return {sid: build_samples(f, segment_map(dataset.hdmap(f.intersect_id))) for sid, f in fragments.items()}


def _raw_rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


# ------------------------------------------------------------------------------ reading
def test_every_real_scene_reads_with_the_av_defaults(dataset, fragments):
    assert dataset.splits == ("train", "val") and dataset.layout == "data"
    reader = ReaderConfig()
    for sid, frag in fragments.items():
        av = frag.vehicle[frag.vehicle["tag"] == Tag.AV]
        assert len(av) == 100 and av["id"].nunique() == 1
        assert (av["type"] == AgentType.VEHICLE).all() and (av["sub_type"] == SubType.CAR).all()
        assert (av[["length", "width", "height"]].to_numpy() == [reader.av_length, reader.av_width,
                                                                  reader.av_height]).all()
        assert frag.vehicle.attrs["av_rows_filled"] == 100 and frag.cooperative.attrs["av_rows_filled"] == 100
        others = frag.vehicle[frag.vehicle["tag"] != Tag.AV]
        assert (others["length"] != reader.av_length).any()  # the others keep their own sizes


def test_one_warning_per_file_never_per_row(caplog):
    with caplog.at_level(logging.WARNING, logger="coplan.data.tfd"):
        TFDDataset(REAL).load("10002", "train")
    filled = [r for r in caplog.records if "AV row(s) have an empty" in r.getMessage()]
    assert len(filled) == 2  # the vehicle and the cooperative file, once each
    assert {Path(r.getMessage().split(":")[0]).parent.parent.parent.name for r in filled} == \
        {"vehicle-trajectories", "cooperative-trajectories"}


def test_av_defaults_come_from_the_config():
    path = COOP / "vehicle-trajectories/val/data/1001.csv"
    table = read_trajectory_csv(path, reader=ReaderConfig(av_sub_type="VAN", av_length=5.0))
    av = table[table["tag"] == Tag.AV]
    assert (av["sub_type"] == SubType.VAN).all() and (av["length"] == 5.0).all() and (av["width"] == 1.85).all()


def test_an_empty_field_outside_the_av_keeps_its_error(tmp_path):
    src = COOP / "vehicle-trajectories/val/data/1001.csv"
    lines = src.read_text().splitlines()
    header = lines[0].split(",")
    row = next(i for i, line in enumerate(lines) if ",OTHERS," in line)
    for column in ("sub_type", "width"):
        cells = lines[row].split(",")
        cells[header.index(column)] = ""
        path = tmp_path / f"{column}.csv"
        path.write_text("\n".join(lines[:row] + [",".join(cells)] + lines[row + 1:]) + "\n")
        with pytest.raises(DataFormatError, match=rf"line {row + 1}, field '{column}'.*only the AV's rows may leave "
                                                  rf"it empty"):
            read_trajectory_csv(path)


def test_numbers_in_scientific_notation_read_exactly(fragments):
    path = COOP / "vehicle-trajectories/train/data/10002.csv"
    rows = _raw_rows(path)
    hits = [(i, k) for i, r in enumerate(rows) for k, v in r.items() if "e-" in v]
    assert hits, "the real file writes some numbers in scientific notation"
    table = fragments["10002"].vehicle
    for i, column in hits:
        assert table[column].iloc[i] == float(rows[i][column])


def test_intersect_ids_name_their_map_files(dataset, fragments):
    assert fragments["10002"].intersect_id == "yizhuang#4-1_po"
    assert dataset.map_path("yizhuang#4-1_po").name == "yizhuang_hdmap4.json"
    assert dataset.map_path(fragments["1001"].intersect_id).name == "yizhuang_hdmap12.json"


def test_cooperative_file_holds_the_av_and_the_tagged_agents_only(fragments):
    for sid, frag in fragments.items():
        coop = frag.cooperative
        vehicle_tagged = frag.vehicle[frag.vehicle["tag"] != Tag.OTHERS]
        assert set(coop["tag"]) == set(vehicle_tagged["tag"])
        assert set(coop["car_side_id"]) == set(vehicle_tagged["id"])  # renumbered ids, sources named
        assert not set(coop["id"]) & set(frag.vehicle["id"])
        av = coop[coop["tag"] == Tag.AV]
        assert (av["vic_tag"] == "").all() and (av["road_side_id"] == "-1").all()
        tagged = coop[coop["tag"] != Tag.AV]
        assert (tagged["road_side_id"] == "-1").any() or sid == "10002"


def test_dataset_root_may_be_the_folder_around_it(tmp_path):
    shutil.copytree(REAL, tmp_path / "V2X-Seq-TFD-Example")
    ds = TFDDataset(tmp_path)
    assert ds.root == tmp_path / "V2X-Seq-TFD-Example" and ds.scene_ids("val") == ["1001"]


def test_maps_folder_can_live_elsewhere(tmp_path):
    shutil.copytree(COOP, tmp_path / "ds" / "cooperative-vehicle-infrastructure")
    ds = TFDDataset(tmp_path / "ds", maps=REAL / "maps")
    assert ds.map_path("yizhuang#12-1_po") == REAL / "maps" / "yizhuang_hdmap12.json"


# ------------------------------------------------------------------------------- fusion
@pytest.mark.parametrize("split,sid", SCENES)
def test_fusion_makes_the_official_associations(fragments, split, sid):
    frag = fragments[sid]
    comparison = compare_with_cooperative(frag.vehicle, frag.infrastructure, frag.cooperative)
    assert comparison.official == OFFICIAL[sid]
    assert comparison.coplan == OFFICIAL[sid]
    assert (comparison.recall, comparison.precision) == (1.0, 1.0)
    assert comparison.frames_agree == comparison.frames > 0
    assert comparison.points_fused == comparison.points and comparison.offset_max == 0.0
    assert comparison.target_frames_equal and len(comparison.target_frames) == 100


def test_comparison_detects_a_missed_association(fragments):
    frag = fragments["1001"]
    infra = frag.infrastructure[frag.infrastructure["id"] != "200006"]
    comparison = compare_with_cooperative(frag.vehicle, infra, frag.cooperative)
    assert comparison.recall == pytest.approx(2 / 3) and comparison.frames_agree < comparison.frames


# ------------------------------------------------------------------------------ samples
@pytest.mark.parametrize("split,sid", SCENES)
def test_samples_find_the_av_and_the_target(fragments, built, split, sid):
    result = built[sid]
    assert len(result.specs) == 20 and not result.skipped
    coop = fragments[sid].cooperative
    target_source = coop[coop["tag"] == Tag.TARGET_AGENT]["car_side_id"].iloc[0]
    t0 = fragments[sid].vehicle["timestamp"].min()
    coop_frames = frame_index(coop[coop["tag"] == Tag.TARGET_AGENT]["timestamp"].to_numpy(), t0, 0.1)
    for i in (0, len(result.specs) - 1):
        scene = result.sample(i).scene
        scene.validate()
        assert scene.fused.tags[scene.ego_index] == Tag.AV
        target = scene.target_indices[0]
        assert scene.fused.tags[target] == Tag.TARGET_AGENT and scene.fused.ids[target] == target_source
    # The TARGET_AGENT's fused track covers the observed frames the cooperative file gives it.
    arrays = result.arrays
    row = int(np.flatnonzero(arrays.fused.ids == target_source)[0])
    observed = coop_frames[coop_frames < arrays.fused.num_frames]
    assert arrays.fused.valid[row, observed].all()


def test_traffic_lights_are_carried_forward_and_counted(fragments, built):
    lights = fragments["10002"].traffic_lights
    t0 = fragments["10002"].vehicle["timestamp"].min()
    frames = np.unique(frame_index(lights["timestamp"].to_numpy(), t0, 0.1))
    assert lights["lane_id"].nunique() == 6 and len(frames) == 96  # 4 of 100 frames have no row
    checks = built["10002"].checks
    assert checks["light_frames_missing"] == 50 - int((frames < 50).sum()) == 2
    colors = built["10002"].arrays.light_colors
    first = int(frames.min())  # frame 0 has no row yet: nothing to carry
    assert first == 1 and (colors[:, :first] == LightColor.UNKNOWN).all()
    assert (colors[:, first:] != LightColor.UNKNOWN).all()  # known at every later observed frame


def test_position_jumps_are_left_out_counted_and_kept_for_the_benchmark(fragments, built):
    """Track 100027 of train/10002 (a cyclist) jumps ~10 m in 0.1 s near frames 89-92, as released."""
    frag, result = fragments["10002"], built["10002"]
    t0 = frag.vehicle["timestamp"].min()
    veh = frag.vehicle
    rows = veh["id"] == "100027"
    xy = veh.loc[rows, ["x", "y"]].to_numpy()
    frames = frame_index(veh.loc[rows, "timestamp"].to_numpy(), t0, 0.1)
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert steps.max() > 7.0  # the source jumps
    keep = plausible_rows(veh, frame_index(veh["timestamp"].to_numpy(), t0, 0.1), 0.1, JumpConfig())
    dropped = frames[~keep[rows.to_numpy()]]
    assert set(dropped.tolist()) <= set(range(88, 94)) and dropped.size
    arrays = result.arrays
    r = int(np.flatnonzero(arrays.fused.ids == "100027")[0])
    assert arrays.future_jump[r, dropped].all() and not arrays.future_valid[r, dropped].any()
    kept_steps = np.linalg.norm(np.diff(xy[keep[rows.to_numpy()]], axis=0), axis=1)
    assert kept_steps.max() < 3.0
    assert result.checks["jump_rows_vehicle"] >= dropped.size and result.checks["jump_tracks"] >= 1
    off = plausible_rows(veh, frame_index(veh["timestamp"].to_numpy(), t0, 0.1), 0.1, JumpConfig(enabled=False))
    assert off.all()


def test_raw_future_is_ten_hertz_and_keeps_jumps_on_request(built):
    result = built["10002"]
    i = len(result.specs) - 1
    assert result.specs[i].frame == 49
    xy, valid = result.raw_future(i)
    xy_all, valid_all = result.raw_future(i, include_jumps=True)
    scene = result.sample(i).scene
    assert xy.shape == (scene.fused.num_agents, 50, 2)
    assert np.allclose(xy[valid][None], xy_all[valid][None]) and (valid_all >= valid).all()
    assert (valid_all & ~valid).any()  # the jumps of the future part
    # Every second raw frame is the 5 Hz ground truth of the sample.
    assert np.array_equal(valid[:, 1::2], scene.future_valid)
    assert np.allclose(xy[:, 1::2][scene.future_valid], scene.future[scene.future_valid])


# ------------------------------------------------------------------------ the commands
def test_inspect_reads_every_real_scene_and_matches_the_cooperative_file():
    summary = inspect_dataset(REAL)
    for split in ("train", "val"):
        s = summary["splits"][split]
        assert s["bad_scenes"] == [] and s["corrupt_scenes"] == [] and s["samples"] == 20
        coop = s["against_cooperative"]
        assert (coop["recall"], coop["precision"], coop["target_frames_equal_scenes"]) == (1.0, 1.0, 1)
        assert s["repairs"]["av_rows_filled"] == 200
    assert summary["splits"]["train"]["repairs"]["jump_tracks"] >= 2


def test_inspect_counts_a_bad_scene_and_goes_on(tmp_path):
    root = tmp_path / "real"
    shutil.copytree(REAL, root)
    path = root / "cooperative-vehicle-infrastructure/infrastructure-trajectories/train/data/10002.csv"
    lines = path.read_text().splitlines()
    lines[10] = lines[10].replace(",VEHICLE,", ",SPACESHIP,")
    path.write_text("\n".join(lines) + "\n")
    summary = inspect_dataset(root)
    bad = summary["splits"]["train"]["bad_scenes"]
    assert len(bad) == 1 and bad[0]["scene"] == "10002" and bad[0]["line"] == 11 and bad[0]["field"] == "type"
    assert bad[0]["file"] == str(path) and "SPACESHIP" in bad[0]["message"]
    assert summary["splits"]["val"]["samples"] == 20  # the other scene is read
    with pytest.raises(DataFormatError, match="SPACESHIP"):
        inspect_dataset(root, strict=True)


def test_preprocess_reports_a_bad_scene_and_builds_the_others(tmp_path):
    root = tmp_path / "real"
    shutil.copytree(REAL, root)
    (root / "cooperative-vehicle-infrastructure/infrastructure-trajectories/val/data/1001.csv").unlink()
    (root / "cooperative-vehicle-infrastructure/vehicle-trajectories/val/data/77.csv").write_text("")
    shutil.copy(root / "cooperative-vehicle-infrastructure/infrastructure-trajectories/train/data/10002.csv",
                root / "cooperative-vehicle-infrastructure/infrastructure-trajectories/val/data/77.csv")
    report = preprocess(root, "val", cache_dir=tmp_path / "cache")
    assert report.built == 0 and [b["scene"] for b in report.bad_scenes] == ["77", "1001"]
    assert report.bad_scenes[0]["kind"] == "DataFormatError" and "empty" in report.bad_scenes[0]["message"]
    assert report.bad_scenes[1]["kind"] == "LayoutError"
    assert preprocess(root, "train", cache_dir=tmp_path / "cache").built == 1
    with pytest.raises(Exception, match="1001.csv has no infrastructure file"):
        preprocess(root, "val", cache_dir=tmp_path / "cache", strict=True)


def test_cli_inspect_on_the_real_scenes(capsys):
    assert main(["data", "inspect", str(REAL), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert out.count("associations recall 1.000") == 2 and "0 bad" in out
    assert "TARGET_AGENT frames identical in 1/1 scenes" in out
