"""Simulated datasets: written in the TFD layout, read back by coplan.data, deterministic per seed."""
import dataclasses
import filecmp
import json

import numpy as np
import pytest

pytest.importorskip("libsumo")

from coplan.data import TFDDataset, build_samples, segment_map  # noqa: E402
from coplan.errors import ConfigError  # noqa: E402
from coplan.data.intentions import read_intentions  # noqa: E402
from coplan.sim.dataset import SimDatasetConfig, simulate_dataset  # noqa: E402
from coplan.types import Tag  # noqa: E402

CONFIG = SimDatasetConfig(scenes_per_run=2, warmup=40.0, val_fraction=0.5)


@pytest.fixture(scope="module")
def dataset(sim_dataset):
    """The session's simulated dataset (tests/conftest.py), written with ``CONFIG``."""
    return sim_dataset


def test_simulated_dataset_reads_back_through_the_data_path(dataset):
    out, report = dataset
    ds = TFDDataset(out)
    assert ds.layout == "data" and set(ds.splits) == {"train", "val"}
    assert sum(report.scenes.values()) == sum(ds.num_scenes(s) for s in ds.splits) >= 3
    sid = ds.scene_ids("train")[0]
    fragment = ds.load(sid, "train")
    assert fragment.cooperative is not None and fragment.traffic_lights is not None
    result = build_samples(fragment, segment_map(ds.hdmap(fragment.intersect_id)))
    assert len(result.samples) + len(result.skipped) == 20
    for sample in result.samples[::7]:
        sample.scene.validate()


def test_vehicle_view_has_one_av_and_a_target_infrastructure_only_others(dataset):
    out, _ = dataset
    ds = TFDDataset(out)
    for split in ds.splits:
        for sid in ds.scene_ids(split):
            f = ds.load(sid, split)
            assert f.vehicle.loc[f.vehicle["tag"] == Tag.AV, "id"].nunique() == 1
            assert (f.vehicle["tag"] == Tag.TARGET_AGENT).any()
            assert set(f.infrastructure["tag"]) == {Tag.OTHERS}
            # 10 s at 10 Hz.
            assert f.vehicle["timestamp"].max() - f.vehicle["timestamp"].min() == pytest.approx(9.9, abs=1e-6)


def test_cooperative_view_uses_ground_truth_ids_and_both_sides(dataset):
    out, _ = dataset
    ds = TFDDataset(out)
    sid = ds.scene_ids("train")[0]
    coop = ds.load(sid, "train").cooperative
    meta = json.loads((out / "simulation.json").read_text())
    scene = next(s for r in meta["runs"] for s in r["scenes"] if s["id"] == sid)
    assert scene["ego"] in set(coop["id"]) and scene["target"] in set(coop["id"])
    assert set(coop["from_side"]) <= {"1", "2"}
    seen_by_vehicle = coop[coop["from_side"] == "1"]
    assert (seen_by_vehicle["car_side_id"] != "-1").all()


def test_intentions_never_include_target_or_av(dataset):
    out, _ = dataset
    ds = TFDDataset(out)
    sid = ds.scene_ids("train")[0]
    f = ds.load(sid, "train")
    coop = f.cooperative
    protected = set(coop.loc[coop["tag"].isin([Tag.AV, Tag.TARGET_AGENT]), "road_side_id"]) - {"-1"}
    intents = read_intentions(out, "train", sid)
    assert sorted(intents) == list(range(30, 50))
    for ids, xy in intents.values():
        assert not protected & set(ids.tolist())
        assert xy.shape == (len(ids), 25, 2) and np.isfinite(xy).all()


def test_same_seed_gives_identical_files(dataset, tmp_path):
    out, _ = dataset
    again = tmp_path / "again"
    simulate_dataset(again, 4, seed=7, config=CONFIG)
    rel = "cooperative-vehicle-infrastructure/vehicle-trajectories/train/data"
    names = sorted(p.name for p in (out / rel).iterdir())
    assert names == sorted(p.name for p in (again / rel).iterdir())
    match, mismatch, errors = filecmp.cmpfiles(out / rel, again / rel, names, shallow=False)
    assert not mismatch and not errors


def test_bad_configuration_is_rejected():
    with pytest.raises(ConfigError, match="scenes_per_run"):
        SimDatasetConfig(scenes_per_run=0)
    with pytest.raises(ConfigError, match="val_fraction"):
        dataclasses.replace(CONFIG, val_fraction=1.5)
    with pytest.raises(ConfigError, match="scenes must be >= 1"):
        simulate_dataset("/nonexistent-never-written", 0)


def test_lights_table_without_signalised_lanes_is_an_empty_typed_table(tmp_path):
    """A priority junction has no signalised incoming lane: a header-only traffic-light file."""
    import pandas as pd

    from coplan.data import Fragment, write_fragment
    from coplan.data.tfd import as_trajectory_table
    from coplan.sim.dataset import traffic_light_table as _lights_table
    from coplan.sim.traffic import LightStates

    lights = LightStates(tls_ids=np.array(["J0"]), link_index=np.array([0]), lanes=np.array(["not_incoming_0"]),
                         via_lanes=np.array([""]), timestamps=np.arange(10) * 0.1, colors=np.ones((10, 1), np.int8),
                         remain=np.ones((10, 1)))
    table = _lights_table(lights, 0, 10, {"other_lane_0": (0.0, 0.0, "EAST")})
    assert len(table) == 0 and table["timestamp"].dtype == np.float64 and table["color_1"].dtype == np.int8
    rows = as_trajectory_table(pd.DataFrame({
        "city": ["SIM", "SIM"], "timestamp": [1.0, 1.0], "id": ["1", "2"], "type": ["VEHICLE", "VEHICLE"],
        "sub_type": ["CAR", "CAR"], "tag": ["AV", "TARGET_AGENT"], "x": [0.0, 9.0], "y": [0.0, 0.0],
        "z": [0.0, 0.0], "length": [4.0, 4.0], "width": [2.0, 2.0], "height": [1.5, 1.5], "theta": [0.0, 0.0],
        "v_x": [0.0, 0.0], "v_y": [0.0, 0.0], "intersect_id": ["sumo#1-1", "sumo#1-1"]}))
    write_fragment(Fragment(scene_id="1", split="train", vehicle=rows, infrastructure=rows, cooperative=None,
                            traffic_lights=table), tmp_path)
    back = TFDDataset(tmp_path).load("1", "train")
    assert len(back.traffic_lights) == 0 and back.traffic_lights["color_1"].dtype == np.int8


def _first_sample_with_intentions(out):
    ds = TFDDataset(out)
    for split in ds.splits:
        for sid in ds.scene_ids(split):
            fragment = ds.load(sid, split)
            samples = build_samples(fragment, segment_map(ds.hdmap(fragment.intersect_id))).samples
            intents = read_intentions(out, split, sid)
            for sample in samples:
                ids, xy = intents[sample.frame]
                if len(ids):
                    return sample, ids, xy
    raise AssertionError("no intentions in the simulated dataset")


def test_attach_intentions_renames_infrastructure_ids_to_fused_tracks(dataset):
    from coplan.data.intentions import attach_intentions

    out, _ = dataset
    sample, ids, xy = _first_sample_with_intentions(out)
    scene = attach_intentions(sample.scene, ids, xy)
    pred = scene.infra_prediction
    assert pred is not None and pred.trajectories.shape[1:] == (1, 25, 2)
    fused_ids = list(scene.fused.ids)
    infra_ids = list(scene.infrastructure.ids)
    for name, traj in zip(pred.agent_ids, pred.trajectories[:, 0]):
        row = fused_ids.index(name)
        assert row != scene.ego_index
        partner = scene.infra_partner[row]
        assert partner >= 0
        k = list(ids).index(infra_ids[partner])  # the intention of the stitched infrastructure track
        np.testing.assert_array_equal(traj, xy[k])
    # Every intention whose infrastructure track is stitched in this scene is kept.
    stitched = {infra_ids[p] for p in scene.infra_partner if p >= 0}
    assert len(pred.agent_ids) == len(set(ids) & stitched - {infra_ids[scene.infra_partner[scene.ego_index]]}
                                      if scene.infra_partner[scene.ego_index] >= 0 else set(ids) & stitched)
    assert pred.t0 == scene.timestamp and pred.dt == scene.dt


def test_attach_intentions_rejects_bad_arrays(dataset):
    from coplan.errors import ShapeError
    from coplan.data.intentions import attach_intentions

    out, _ = dataset
    sample, ids, xy = _first_sample_with_intentions(out)
    with pytest.raises(ShapeError, match="must be"):
        attach_intentions(sample.scene, ids[:-1], xy)
    bad = xy.copy()
    bad[0, 3, 0] = np.nan
    with pytest.raises(ShapeError, match="non-finite"):
        attach_intentions(sample.scene, ids, bad)
    none = attach_intentions(sample.scene, np.array(["no-such-id"]), xy[:1])
    assert none.infra_prediction is None
