"""The sample builder on the hand-made fixture (tests/fixtures/tfd_mini, ground truth in manifest.json)."""
import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from coplan.config import MapConfig, SampleConfig
from coplan.data.mapfeatures import crop_map, segment_map
from coplan.data.samples import SkipReason, build_samples
from coplan.data.tfd import TFDDataset
from coplan.geometry import point_segment_distance
from coplan.types import LaneRelation, LightColor, PlanState, Provenance, Tag

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "tfd_mini"
MANIFEST = json.loads((FIXTURE / "manifest.json").read_text())


@pytest.fixture(scope="module")
def dataset():
    return TFDDataset(FIXTURE)


@pytest.fixture(scope="module")
def map_data(dataset):
    return segment_map(dataset.hdmap("yizhuang#1-1"))


@pytest.fixture(scope="module")
def built(dataset, map_data):
    return {sid: build_samples(dataset.load(sid, "train"), map_data) for sid in dataset.scene_ids("train")}


def agent(scene_id, name):
    return next(a for a in MANIFEST["scenes"][scene_id]["agents"] if a["name"] == name)


def test_twenty_samples_per_fragment_at_frames_30_to_49(built):
    for result in built.values():
        assert [s.frame for s in result.samples] == list(range(30, 50))
        assert not result.skipped and not result.corrupt


def test_every_sample_validates_and_uses_the_5hz_grid(built):
    for result in built.values():
        for sample in result.samples:
            scene = sample.scene.validate()
            assert scene.fused.num_steps == 16 and scene.future.shape[1] == 25
            assert np.allclose(np.diff(scene.fused.timestamps), 0.2)
            assert scene.timestamp == pytest.approx(result.arrays.t0 + 0.1 * sample.frame)


def test_target_first_and_av_last(built):
    for sid, result in built.items():
        for sample in result.samples:
            scene = sample.scene
            assert scene.fused.tags[scene.ego_index] == Tag.AV and scene.ego_index == scene.fused.num_agents - 1
            assert scene.fused.tags[scene.target_indices[0]] == Tag.TARGET_AGENT
            assert scene.target_ids[0] == agent(sid, "target")["vehicle_ids"][0]
            assert set(scene.fused.tags[scene.target_indices]) <= {Tag.TARGET_AGENT, Tag.AGENT_2, Tag.AGENT_3}


def test_fusion_fills_the_target_occlusion_gap(built):
    sid = "10001"
    start, end = agent(sid, "target")["vehicle_gap_frames"][0]  # 14..27 occluded in the vehicle view
    sample = built[sid].samples[0]  # frame 30: history frames 0, 2, ..., 30
    scene = sample.scene
    frames = 30 + 2 * np.arange(-15, 1)
    in_gap = (frames >= start) & (frames <= end)
    ti = scene.target_indices[0]
    vi = scene.vehicle.index_of(agent(sid, "target")["vehicle_ids"][0])
    assert not scene.vehicle.valid[vi, in_gap].any() and scene.vehicle.valid[vi, ~in_gap].all()
    assert scene.fused.valid[ti].all()
    assert (scene.provenance[ti, in_gap] == Provenance.INFRASTRUCTURE).all()
    outside = scene.provenance[ti, ~in_gap]
    assert set(outside) <= {Provenance.VEHICLE, Provenance.BOTH} and Provenance.BOTH in set(outside)
    partner = scene.infra_partner[ti]
    assert scene.infrastructure.ids[partner] == agent(sid, "target")["infrastructure_id"]


def test_av_own_infrastructure_track_is_not_among_raw_infrastructure_tracks(built):
    for sid, result in built.items():
        ego_infra = agent(sid, "ego")["infrastructure_id"]
        for sample in result.samples:
            assert ego_infra not in set(sample.scene.infrastructure.ids)
            assert sample.scene.infra_partner[sample.scene.ego_index] == -1


def test_infrastructure_only_car_becomes_a_fused_track(built):
    leaver = agent("10001", "leaver")["infrastructure_id"]
    seen = [leaver in set(s.scene.fused.ids) for s in built["10001"].samples]
    assert any(seen)
    scene = built["10001"].samples[seen.index(True)].scene
    row = scene.fused.index_of(leaver)
    assert set(scene.provenance[row][scene.fused.valid[row]]) == {Provenance.INFRASTRUCTURE}
    assert scene.fused.tags[row] == Tag.OTHERS


def test_future_comes_from_the_vehicle_file(dataset, built):
    sid = "10002"
    fragment = dataset.load(sid, "train")
    sample = built[sid].samples[5]
    scene = sample.scene
    target_id = agent(sid, "target")["vehicle_ids"][0]
    rows = fragment.vehicle[fragment.vehicle["id"] == target_id].sort_values("timestamp")
    t0 = fragment.vehicle["timestamp"].min()
    frames = np.rint((rows["timestamp"].to_numpy() - t0) / 0.1).astype(int)
    want_frames = sample.frame + 2 * np.arange(1, 26)
    ti = scene.fused.index_of(target_id)
    for k, f in enumerate(want_frames):
        hit = np.flatnonzero(frames == f)
        if f >= 100 or hit.size == 0:
            assert not scene.future_valid[ti, k]
        else:
            assert scene.future_valid[ti, k]
            np.testing.assert_allclose(scene.future[ti, k], rows[["x", "y"]].to_numpy()[hit[0]])


def test_ego_plan_is_a_quintic_fit_ending_on_the_ego_future(built):
    for result in built.values():
        for sample in result.samples:
            scene, plan = sample.scene, sample.ego_plan
            fut, ok = scene.future[scene.ego_index], scene.future_valid[scene.ego_index]
            last = np.flatnonzero(ok)[-1]
            np.testing.assert_allclose(plan.xy[last], fut[last], atol=1e-6)
            assert plan.states.shape == (25, len(PlanState)) and plan.t0 == pytest.approx(scene.timestamp)
            # The plan is smooth: its first step is within one step of travel of the current position.
            speed = np.linalg.norm(scene.ego_state[3:5])
            assert np.linalg.norm(plan.xy[0] - scene.ego_state[:2]) <= speed * 0.2 + 0.5


def test_map_segments_have_21_points_and_respect_the_crop_radius(dataset, map_data):
    cfg = SampleConfig(map=MapConfig(crop_radius=30.0))
    result = build_samples(dataset.load("10001", "train"), map_data, cfg)
    for sample in result.samples[::5]:
        m = sample.scene.map
        assert m.lane_segments.shape[1:] == (21, 2) and m.polygons.shape[1:] == (21, 2)
        d = point_segment_distance(sample.scene.ego_state[None, :2], m.lane_segments)[0]
        assert (d <= 30.0).all() and 0 < m.num_lanes < map_data.num_lanes
        ref = crop_map(map_data, sample.scene.ego_state[:2], 30.0)
        assert sorted(zip(ref.lane_ids, ref.lane_piece)) == sorted(zip(m.lane_ids, m.lane_piece))


def test_segment_map_lane_graph_links_successor_lanes(dataset, map_data):
    hd = dataset.hdmap("yizhuang#1-1")
    lane = next(lane for lane in hd.lanes.values() if lane.successors and lane.successors[0] in hd.lanes)
    last = np.flatnonzero(map_data.lane_ids == lane.id)[-1]
    first_succ = np.flatnonzero(map_data.lane_ids == lane.successors[0])[0]
    edges = {(int(a), int(b), int(r)) for (a, b), r in zip(map_data.lane_edges, map_data.lane_edge_type)}
    assert (last, first_succ, LaneRelation.SUCCESSOR) in edges
    assert (first_succ, last, LaneRelation.PREDECESSOR) in edges
    # Segment length never exceeds the configured 20 m.
    seg_len = np.linalg.norm(np.diff(map_data.lane_segments, axis=1), axis=-1).sum(axis=1)
    assert seg_len.max() <= 20.0 + 1e-6


def test_traffic_light_state_is_carried_forward_over_missing_rows(dataset, built):
    sid = "10001"
    lane, (start, end) = next(iter(MANIFEST["scenes"][sid]["traffic_light_missing_frames"].items()))
    sample = next(s for s in built[sid].samples if s.frame == 46)  # history frames 16..46, rows 40..46 missing
    lights = sample.scene.traffic_lights
    row = int(np.flatnonzero(lights.lane_ids == lane)[0])
    frames = 46 + 2 * np.arange(-15, 1)
    missing = (frames >= start) & (frames <= end)
    assert (lights.colors[row] != LightColor.UNKNOWN).all()
    before = np.flatnonzero(~missing)[-1]
    assert (lights.colors[row, missing] == lights.colors[row, before]).all()
    # The remaining time counts down while carried.
    rem = lights.remaining[row, missing]
    assert np.all(np.isnan(rem) | (rem <= lights.remaining[row, before]))


def test_corrupt_scene_av_far_from_every_agent_is_reported(dataset, map_data):
    fragment = dataset.load("10001", "train")
    veh = fragment.vehicle.copy()
    av = veh["tag"] == Tag.AV
    veh.loc[av, "x"] += 5000.0
    result = build_samples(dataclasses.replace(fragment, vehicle=veh), map_data)
    assert result.corrupt and len(result.skipped) == 20
    assert {s.reason for s in result.skipped} == {SkipReason.AV_FAR_FROM_AGENTS}


def test_target_missing_at_current_step_skips_that_sample_only(dataset, map_data):
    fragment = dataset.load("10001", "train")
    veh, infra = fragment.vehicle, fragment.infrastructure
    t0 = veh["timestamp"].min()
    target = agent("10001", "target")
    drop_v = (veh["id"] == target["vehicle_ids"][0]) & (np.rint((veh["timestamp"] - t0) / 0.1) == 35)
    drop_i = (infra["id"] == target["infrastructure_id"]) & (np.rint((infra["timestamp"] - t0) / 0.1) == 35)
    frag = dataclasses.replace(fragment, vehicle=veh[~drop_v], infrastructure=infra[~drop_i])
    result = build_samples(frag, map_data)
    assert [(s.frame, s.reason) for s in result.skipped] == [(35, SkipReason.TARGET_NOT_AT_CURRENT)]
    assert len(result.samples) == 19


def test_fragment_without_target_agent_gives_no_sample(dataset, map_data):
    fragment = dataset.load("10001", "train")
    veh = fragment.vehicle.copy()
    veh.loc[veh["tag"] == Tag.TARGET_AGENT, "tag"] = np.int8(Tag.OTHERS)
    result = build_samples(dataclasses.replace(fragment, vehicle=veh), map_data)
    assert result.corrupt and result.skipped[0].reason == SkipReason.NO_TARGET and result.skipped[0].frame is None


def test_test_obs_split_has_no_future(dataset, map_data, tmp_path):
    fragment = dataset.load("10004", "val")
    t0 = fragment.vehicle["timestamp"].min()
    obs = lambda df: df[df["timestamp"] < t0 + 4.95]  # noqa: E731 - the 50 observed frames
    frag = dataclasses.replace(fragment, split="test_obs", vehicle=obs(fragment.vehicle),
                               infrastructure=obs(fragment.infrastructure))
    result = build_samples(frag, map_data)
    assert len(result.samples) == 20
    assert all(s.scene.future is None and s.ego_plan is None for s in result.samples)


# ------------------------------------------------------------------------ jumps
def _track_table(xy: np.ndarray, agent_type: int = 2, track_id: str = "p") -> pd.DataFrame:
    n = len(xy)
    return pd.DataFrame({"id": [track_id] * n, "type": np.full(n, agent_type, np.int8), "x": xy[:, 0], "y": xy[:, 1]})


def _walk(n: int = 40, speed: float = 1.5) -> np.ndarray:
    """A pedestrian walking along x at ``speed`` m/s, one row per 0.1 s frame."""
    return np.stack([speed * 0.1 * np.arange(n), np.zeros(n)], axis=1)


def test_plausible_rows_drop_a_one_frame_spike_only():
    from coplan.config import JumpConfig
    from coplan.data.samples import plausible_rows

    xy = _walk()
    xy[17] += [0.0, 6.0]  # 60 m/s for a pedestrian
    keep = plausible_rows(_track_table(xy), np.arange(40), 0.1, JumpConfig())
    assert np.flatnonzero(~keep).tolist() == [17]


def test_plausible_rows_cost_a_small_persistent_offset_one_row():
    from coplan.config import JumpConfig
    from coplan.data.samples import plausible_rows

    xy = _walk()
    xy[30:] += [0.0, 1.4]  # a 1.4 m sideways step: beyond 8 m/s x 0.1 s + 0.5 m, within it after 0.2 s
    keep = plausible_rows(_track_table(xy), np.arange(40), 0.1, JumpConfig())
    assert np.flatnonzero(~keep).tolist() == [30]  # the first row after the step, of the shorter piece


def test_plausible_rows_keep_the_longer_side_of_an_identity_switch():
    from coplan.config import JumpConfig
    from coplan.data.samples import plausible_rows

    xy = _walk()
    xy[:12] += [40.0, 25.0]  # the first 12 rows were another pedestrian, far away
    keep = plausible_rows(_track_table(xy), np.arange(40), 0.1, JumpConfig())
    assert np.flatnonzero(~keep).tolist() == list(range(12))
    assert plausible_rows(_track_table(xy), np.arange(40), 0.1, JumpConfig(enabled=False)).all()
    # A vehicle's limit (40 m/s) makes the same 0.1 s steps of a walking pace plausible.
    assert plausible_rows(_track_table(_walk(), agent_type=0), np.arange(40), 0.1, JumpConfig()).all()
