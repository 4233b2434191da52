"""Tests of coplan.data.fusion: the devkit's PP-VIC stitching of the vehicle and infrastructure views."""
from __future__ import annotations

import logging

import numpy as np
import pandas as pd
import pytest

from coplan.config import FusionConfig, TimeConfig
from coplan.data.fusion import (FUSED_COLUMNS, FusionResult, bev_iou, frame_index, fuse,
                                identity_precision_recall)
from coplan.data.schema import TRAJECTORY_COLUMNS
from coplan.errors import DataFormatError, ShapeError
from coplan.types import AgentType, Provenance, SubType, Tag

T0 = 1_626_000_000.0  # [s] Unix time of frame 0
DT = 0.1  # [s]
FAR = 1000.0  # [m] where the AV parks when a test does not need it near anything


# ---------------------------------------------------------------------------- helpers
def track(track_id: str, frames, x, y=0.0, *, type_=AgentType.VEHICLE, sub_type=SubType.CAR, tag=Tag.OTHERS,
          length=4.0, width=2.0, time_offset=0.0) -> pd.DataFrame:
    """Rows of one track at ``frames`` (x, y scalars or per-frame arrays [m]); trajectory-table dtypes."""
    frames = np.asarray(list(frames), dtype=np.int64)
    n = frames.size
    x = np.broadcast_to(np.asarray(x, dtype=np.float64), (n,))
    y = np.broadcast_to(np.asarray(y, dtype=np.float64), (n,))
    offset = np.broadcast_to(np.asarray(time_offset, dtype=np.float64), (n,))
    return pd.DataFrame({
        "city": np.full(n, "yizhuang", dtype=object),
        "timestamp": T0 + frames * DT + offset,
        "id": np.full(n, track_id, dtype=object),
        "type": np.full(n, int(type_), dtype=np.int8),
        "sub_type": np.full(n, int(sub_type), dtype=np.int8),
        "tag": np.full(n, int(tag), dtype=np.int8),
        "x": x.copy(), "y": y.copy(), "z": np.zeros(n),
        "length": np.full(n, float(length)), "width": np.full(n, float(width)), "height": np.full(n, 1.5),
        "theta": np.zeros(n), "v_x": np.zeros(n), "v_y": np.zeros(n),
        "intersect_id": np.full(n, "yizhuang#4", dtype=object),
        "line": np.full(n, -1, dtype=np.int64),
    })


def table(*tracks: pd.DataFrame) -> pd.DataFrame:
    """Concatenate tracks into one trajectory table (empty tracks allowed)."""
    if not tracks:
        return track("none", [], 0.0)
    return pd.concat(tracks, ignore_index=True)


def av(frames=range(50), x=FAR, y=FAR) -> pd.DataFrame:
    return track("av", frames, x, y, tag=Tag.AV)


def rows_of(result: FusionResult, fused_id: str) -> pd.DataFrame:
    return result.table[result.table["id"] == fused_id].sort_values("frame")


# ------------------------------------------------------------------------ primitives
def test_frame_index_rounds_to_nearest_frame_half_to_earlier():
    t = T0 + np.array([0.0, 0.04, 0.06, 0.1, 0.15, 0.2499, -0.1, 4.9])
    np.testing.assert_array_equal(frame_index(t, T0, DT), [0, 0, 1, 1, 1, 2, -1, 49])
    assert frame_index(t, T0, DT).dtype == np.int64


def test_bev_iou_known_values():
    a = np.array([[0.0, 0.0, 4.0, 2.0]])
    b = np.array([
        [0.0, 0.0, 4.0, 2.0],  # identical -> 1
        [2.0, 0.0, 4.0, 2.0],  # half overlap along x: 4 / (8 + 8 - 4) = 1/3
        [0.0, 1.0, 4.0, 2.0],  # half overlap along y: 1/3
        [10.0, 0.0, 4.0, 2.0],  # disjoint -> 0
        [0.0, 0.0, 2.0, 1.0],  # contained: 2 / 8
        [1.0, 0.5, 4.0, 2.0],  # 3 x 1.5 = 4.5 / (16 - 4.5)
    ])
    iou = bev_iou(a, b)
    assert iou.shape == (1, 6)
    np.testing.assert_allclose(iou[0], [1.0, 1 / 3, 1 / 3, 0.0, 0.25, 4.5 / 11.5])
    # length spans x, width spans y: a 4 x 2 box and its 2 x 4 rotation share a 2 x 2 square
    np.testing.assert_allclose(bev_iou(a, np.array([[0.0, 0.0, 2.0, 4.0]])), [[4 / 12]])
    # vectorised, symmetric, empty-safe
    np.testing.assert_allclose(bev_iou(b, a), iou.T)
    assert bev_iou(np.zeros((0, 4)), b).shape == (0, 6)
    assert bev_iou(np.array([[0.0, 0.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 0.0, 0.0]]))[0, 0] == 0.0
    with pytest.raises(ShapeError, match=r"\[N,4\]"):
        bev_iou(np.zeros((2, 3)), b)


# ------------------------------------------------------------------------- matching
def test_fusion_requires_same_class():
    veh = table(av(), track("v1", range(10), 0.0))
    ped = table(track("r1", range(10), 0.0, type_=AgentType.PEDESTRIAN, sub_type=SubType.PEDESTRIAN))
    res = fuse(veh, ped)
    assert res.matches == {} and res.pair_frames == {}
    assert res.stats["added_infra_tracks"] == 1
    same = table(track("r1", range(10), 0.0))
    assert fuse(veh, same).matches == {"v1": ("r1",)}


def test_fusion_iou_threshold():
    # Equal 4 m boxes offset d along x: IoU = (4 - d) / (4 + d).
    veh = table(av(), track("v1", range(10), 0.0))
    below = table(track("r1", range(10), 2.2))  # IoU 0.29
    above = table(track("r1", range(10), 2.0))  # IoU 0.333
    assert bev_iou(np.array([[0, 0, 4, 2]]), np.array([[2.2, 0, 4, 2]]))[0, 0] < 0.3
    assert fuse(veh, below).pair_frames == {}
    assert fuse(veh, above).pair_frames == {("v1", "r1"): 10}
    # the threshold comes from the config, and it is inclusive (a minimum IoU)
    assert fuse(veh, below, config=FusionConfig(iou_threshold=0.25)).matches == {"v1": ("r1",)}
    exact = float(bev_iou(np.array([[0, 0, 4, 2]]), np.array([[2.0, 0, 4, 2]]))[0, 0])
    assert fuse(veh, above, config=FusionConfig(iou_threshold=exact)).matches == {"v1": ("r1",)}
    assert fuse(veh, above, config=FusionConfig(iou_threshold=exact + 1e-9)).matches == {}


def test_fusion_hungarian_prefers_global_best():
    # Greedy would pair v1-r1 (0.88) and then v2-r2 (0.33): sum 1.21.
    # The assignment maximising the summed IoU is v1-r2 (0.68) + v2-r1 (0.60): sum 1.28.
    boxes_v = np.array([[0.25, 0, 4, 2], [-1.0, 0, 4, 2]])
    boxes_r = np.array([[0.0, 0, 4, 2], [1.0, 0, 4, 2]])
    iou = bev_iou(boxes_v, boxes_r)
    assert iou[0, 0] > iou[0, 1] and iou.min() >= 0.3
    assert iou[0, 1] + iou[1, 0] > iou[0, 0] + iou[1, 1]
    veh = table(av(), track("v1", range(10), 0.25), track("v2", range(10), -1.0))
    inf = table(track("r1", range(10), 0.0), track("r2", range(10), 1.0))
    res = fuse(veh, inf)
    assert res.pair_frames == {("v1", "r2"): 10, ("v2", "r1"): 10}
    assert res.matches == {"v1": ("r2",), "v2": ("r1",)}


def test_fusion_keeps_vehicle_row_on_matched_frame():
    veh = table(av(), track("v1", range(10), 0.0, 0.0))
    inf = table(track("r1", range(10), 0.3, 0.1, time_offset=0.02))
    res = fuse(veh, inf)
    rows = rows_of(res, "v1")
    assert len(rows) == 10
    np.testing.assert_array_equal(rows["x"], 0.0)  # vehicle values, not averaged
    np.testing.assert_array_equal(rows["y"], 0.0)
    np.testing.assert_allclose(rows["timestamp"], T0 + np.arange(10) * DT)
    assert (rows["provenance"] == Provenance.BOTH).all()
    assert (rows["infra_id"] == "r1").all() and (rows["vehicle_id"] == "v1").all()
    assert res.stats["replaced_infra_rows"] == 10 and res.stats["filled_rows"] == 0


def test_fusion_fills_gaps_from_infrastructure():
    gap = [3, 4, 5]
    veh = table(av(), track("v1", [f for f in range(12) if f not in gap], 0.0))
    inf = table(track("r1", range(12), 0.5))
    res = fuse(veh, inf)
    rows = rows_of(res, "v1")
    np.testing.assert_array_equal(rows["frame"], np.arange(12))
    filled = rows[rows["frame"].isin(gap)]
    assert (filled["provenance"] == Provenance.INFRASTRUCTURE).all()
    np.testing.assert_array_equal(filled["x"], 0.5)  # infrastructure values where the vehicle missed
    assert (filled["infra_id"] == "r1").all() and (filled["vehicle_id"] == "v1").all()
    assert res.stats["filled_rows"] == 3


def test_fusion_adds_unmatched_infrastructure_tracks():
    veh = table(av(), track("v1", range(10), 0.0))
    inf = table(track("r1", range(10), 0.0), track("r9", range(4, 10), 50.0, 50.0))
    res = fuse(veh, inf)
    rows = rows_of(res, "r9")
    assert len(rows) == 6
    assert (rows["provenance"] == Provenance.INFRASTRUCTURE).all()
    assert (rows["tag"] == Tag.OTHERS).all() and (rows["vehicle_id"] == "").all() and (rows["infra_id"] == "r9").all()
    assert res.stats["added_infra_tracks"] == 1 and res.stats["added_infra_rows"] == 6
    assert res.id_map["r9"] == "r9" and res.id_map["r1"] == "v1"


# ---------------------------------------------------------------- sequence-level rules
def test_fusion_rejects_mutual_exclusion_keeps_longer():
    # v1 and v2 are seen together on frames 0-19; r1 sits on v1 for 12 frames, then on v2 for 8.
    veh = table(av(), track("v1", range(20), 0.0), track("v2", range(20), 30.0))
    r_x = np.where(np.arange(20) < 12, 0.0, 30.0)
    inf = table(track("r1", range(20), r_x))
    res = fuse(veh, inf)
    assert res.pair_frames == {("v1", "r1"): 12, ("v2", "r1"): 8}
    assert res.matches == {"v1": ("r1",)}
    assert res.rejected == [("v2", "r1", "mutual_exclusion")]
    # r1's rows on v2's frames fill nothing: v1 keeps its own rows, v2 stays alone
    assert (rows_of(res, "v2")["provenance"] == Provenance.VEHICLE).all()
    assert len(rows_of(res, "v1")) == 20


def test_fusion_rejects_mutual_exclusion_symmetric_for_infrastructure():
    # r1 and r2 are seen together; v1 sits on r1 for 15 frames, on r2 for 5.
    veh = table(av(), track("v1", range(20), np.where(np.arange(20) < 15, 0.0, 30.0)))
    inf = table(track("r1", range(20), 0.0), track("r2", range(20), 30.0))
    res = fuse(veh, inf)
    assert res.matches == {"v1": ("r1",)}
    assert res.rejected == [("v1", "r2", "mutual_exclusion")]


def test_fusion_mutual_exclusion_tie_rejects_both():
    veh = table(av(), track("v1", range(20), 0.0), track("v2", range(20), 30.0))
    inf = table(track("r1", range(20), np.where(np.arange(20) < 10, 0.0, 30.0)))
    res = fuse(veh, inf)
    assert res.matches == {}
    assert res.rejected == [("v1", "r1", "mutual_exclusion"), ("v2", "r1", "mutual_exclusion")]


def test_fusion_rejects_fewer_than_three_frames():
    veh = table(av(), track("v1", [0, 1], 0.0))
    res = fuse(veh, table(track("r1", [0, 1], 0.0)))
    assert res.rejected == [("v1", "r1", "too_few_frames")] and res.matches == {}
    assert res.id_map["r1"] == "r1"  # left as a track of its own
    veh3 = table(av(), track("v1", [0, 1, 2], 0.0))
    assert fuse(veh3, table(track("r1", [0, 1, 2], 0.0))).matches == {"v1": ("r1",)}


def test_fusion_rejects_under_quarter_of_track():
    # Both tracks are seen on 40 frames; r1 overlaps v1 (IoU >= 0.3) on only 9 of them (< 10 = 25 %).
    frames = np.arange(40)
    veh = table(av(), track("v1", frames, 0.0))
    inf9 = table(track("r1", frames, np.where(frames < 9, 0.0, 3.0)))
    res = fuse(veh, inf9)
    assert res.pair_frames == {("v1", "r1"): 9}
    assert res.rejected == [("v1", "r1", "too_small_fraction")]
    inf10 = table(track("r1", frames, np.where(frames < 10, 0.0, 3.0)))
    assert fuse(veh, inf10).matches == {"v1": ("r1",)}


def test_fusion_fraction_uses_shorter_track():
    # 10 matched frames are 20 % of the vehicle's 50 but all of the infrastructure's 10: accepted.
    veh = table(av(), track("v1", range(50), 0.0))
    inf = table(track("r1", range(20, 30), 0.0))
    assert fuse(veh, inf).matches == {"v1": ("r1",)}
    # ... and rejected once both tracks are long
    inf_long = table(track("r1", range(50), np.where((np.arange(50) >= 20) & (np.arange(50) < 30), 0.0, 3.0)))
    assert fuse(veh, inf_long).rejected == [("v1", "r1", "too_small_fraction")]


# ----------------------------------------------------------------------- identities
def test_fusion_unifies_broken_vehicle_track_keeps_older_id():
    # The vehicle loses the car on frames 20-21 and re-acquires it as v2; the infrastructure saw it throughout.
    veh = table(av(), track("v1", range(20), 0.0, tag=Tag.TARGET_AGENT), track("v2", range(22, 50), 0.0))
    inf = table(track("r1", range(50), 0.4))
    res = fuse(veh, inf)
    assert res.id_map["v1"] == res.id_map["v2"] == res.id_map["r1"] == "v1"  # tie on frame 0 -> the vehicle id
    rows = rows_of(res, "v1")
    np.testing.assert_array_equal(rows["frame"], np.arange(50))
    assert (rows["tag"] == Tag.TARGET_AGENT).all()  # the target tag survives on every row
    assert rows.loc[rows["frame"].isin([20, 21]), "provenance"].eq(Provenance.INFRASTRUCTURE).all()
    assert set(rows["vehicle_id"]) == {"v1", "v2"}
    assert res.matches == {"v1": ("r1",), "v2": ("r1",)}
    # When the infrastructure saw the car first, its id is the older one.
    inf_early = table(track("r7", range(50), 0.4))
    veh_late = table(av(), track("v1", range(3, 20), 0.0), track("v2", range(22, 50), 0.0))
    res2 = fuse(veh_late, inf_early)
    assert res2.id_map["v1"] == res2.id_map["v2"] == "r7"
    early = res2.table[(res2.table["frame"] < 3) & (res2.table["id"] != "av")]
    assert set(early["id"]) == {"r7"} and (early["provenance"] == Provenance.INFRASTRUCTURE).all()
    assert (early["vehicle_id"] == "v2").all()  # the primary vehicle track: the longer one


def test_fusion_chain_never_joins_copresent_vehicle_tracks():
    # Every pair passes the pairwise checks, but the chain v1 - r1 - v2 - r2 - v3 would put v1 and
    # v3, seen together on frames 0-4, into one fused track: the weakest join is refused.
    veh = table(av(), track("v1", range(0, 10), 0.0), track("v2", range(10, 30), 0.0),
                track("v3", list(range(0, 5)) + list(range(30, 40)), np.r_[np.full(5, 50.0), np.zeros(10)]))
    inf = table(track("r1", range(0, 20), 0.0), track("r2", range(20, 40), 0.0))
    res = fuse(veh, inf)
    assert res.pair_frames == {("v1", "r1"): 10, ("v2", "r1"): 10, ("v2", "r2"): 10, ("v3", "r2"): 10}
    assert res.rejected == [("v3", "r2", "mutual_exclusion")]
    assert res.id_map["v1"] == res.id_map["v2"] == res.id_map["r1"] == res.id_map["r2"] == "v1"
    assert res.id_map["v3"] == "v3"
    assert res.table.groupby(["frame", "id"]).size().max() == 1  # never two rows of one track in a frame


def test_fusion_with_empty_infrastructure():
    veh = table(av(), track("v1", range(10), 0.0))
    res = fuse(veh, table())
    assert len(res.table) == 60 and (res.table["provenance"] == Provenance.VEHICLE).all()
    assert (res.table["infra_id"] == "").all()
    assert res.matches == {} and res.ego_infra_id is None and len(res.infrastructure) == 0
    assert res.id_map == {"av": "av", "v1": "v1"}


def test_fusion_renames_infrastructure_id_that_clashes_with_a_vehicle_id():
    veh = table(av(), track("7", range(10), 0.0))
    inf = table(track("7", range(10), 80.0))  # another object that happens to carry the same id
    res = fuse(veh, inf)
    assert res.vehicle_id_map["7"] == "7" and res.infra_id_map["7"] == "infra-7"
    assert res.stats["renamed_infra_ids"] == 1
    assert set(res.table["id"]) == {"av", "7", "infra-7"}


# ------------------------------------------------------------------------ the ego
def test_fusion_drops_ego_infrastructure_track():
    xs = np.linspace(0.0, 20.0, 50)
    veh = table(track("av", range(50), xs, 0.0, tag=Tag.AV), track("v1", range(50), 0.0, 30.0))
    inf = table(track("e", range(50), xs + 0.8, 0.5),  # the AV seen by the infrastructure
                track("near", range(50), xs, 7.0),  # a car 7 m beside it
                track("r1", range(50), 0.2, 30.0))
    res = fuse(veh, inf)
    assert res.ego_infra_id == "e"
    assert "e" not in set(res.infrastructure["id"]) and "e" not in set(res.table["infra_id"])
    assert "e" not in set(res.table["id"])
    assert res.infra_id_map["e"] == "av"
    assert res.stats["ego_rows_dropped"] == 50
    assert set(res.infrastructure["id"]) == {"near", "r1"}
    assert "frame" in res.infrastructure.columns
    # the AV row never matches, even with an infrastructure box on it
    assert all(v != "av" for v in res.matches)
    # beyond ego_radius nothing is dropped
    inf_far = table(track("e", range(50), xs, 6.5), track("r1", range(50), 0.2, 30.0))
    assert fuse(veh, inf_far).ego_infra_id is None


def test_fusion_requires_av_row():
    veh = table(track("v1", range(10), 0.0))
    with pytest.raises(DataFormatError, match="no AV row"):
        fuse(veh, table(track("r1", range(10), 0.0)))


def test_fusion_rejects_tables_without_schema_columns():
    veh = table(av(), track("v1", range(5), 0.0)).drop(columns=["width"])
    with pytest.raises(DataFormatError, match=r"vehicle table lacks 1 .*'width'"):
        fuse(veh, table())


# ------------------------------------------------------------------------- time
def test_fusion_ignores_frames_after_observed_part():
    veh = table(av(range(60)), track("v1", range(60), 0.0), track("v2", range(60), 40.0))
    r2_x = np.where(np.arange(60) < 50, 60.0, 40.0)  # r2 sits on v2 only after frame 49
    inf = table(track("r1", range(60), 0.0), track("r2", range(60), r2_x))
    res = fuse(veh, inf)
    assert res.table["frame"].max() == 49
    assert res.pair_frames == {("v1", "r1"): 50}
    assert "v2" not in res.matches
    assert res.stats["vehicle_rows_outside"] == 30 and res.stats["infra_rows_outside"] == 20
    assert res.infrastructure["frame"].max() == 59  # the raw infrastructure view keeps every row
    short = fuse(veh, inf, time=TimeConfig(observed_frames=40, first_current_frame=30, last_current_frame=39))
    assert short.table["frame"].max() == 39


def test_fusion_infrastructure_duplicate_in_bin_keeps_nearest_centre():
    veh = table(av(), track("v1", range(5), 0.0))
    inf = table(track("r1", range(5), 0.0, time_offset=0.0),
                track("r1", [2], 3.5, time_offset=0.04))  # a second r1 row in bin 2, farther from its centre
    veh_gap = table(av(), track("v1", [0, 1, 3, 4], 0.0))
    res = fuse(veh_gap, inf)
    assert res.stats["infra_duplicate_rows"] == 1
    filled = res.table[(res.table["frame"] == 2) & (res.table["id"] == "v1")]
    assert len(filled) == 1 and filled["x"].iloc[0] == 0.0
    assert len(res.infrastructure) == 6  # raw view keeps both
    assert fuse(veh, inf).stats["replaced_infra_rows"] == 5


# ----------------------------------------------------------------------- outputs
def test_fusion_provenance_values():
    veh = table(av(), track("v1", [f for f in range(20) if f not in (5, 6)], 0.0), track("v2", range(20), 30.0))
    inf = table(track("r1", range(15), 0.3), track("r9", range(10), 60.0))
    res = fuse(veh, inf)
    t = res.table
    assert t["provenance"].dtype == np.int8
    assert set(t["provenance"].unique()) == {Provenance.VEHICLE, Provenance.BOTH, Provenance.INFRASTRUCTURE}
    v1 = rows_of(res, "v1").set_index("frame")["provenance"]
    assert (v1.loc[[0, 1, 2, 3, 4, 7, 14]] == Provenance.BOTH).all()
    assert (v1.loc[[5, 6]] == Provenance.INFRASTRUCTURE).all()
    assert (v1.loc[15:] == Provenance.VEHICLE).all()  # r1 no longer sees it
    assert (rows_of(res, "v2")["provenance"] == Provenance.VEHICLE).all()
    assert (rows_of(res, "r9")["provenance"] == Provenance.INFRASTRUCTURE).all()
    assert (rows_of(res, "av")["provenance"] == Provenance.VEHICLE).all()
    assert not (t["provenance"] == Provenance.NONE).any()
    # infra_id is set exactly on rows an infrastructure row stands behind
    assert ((t["infra_id"] != "") == (t["provenance"] != Provenance.VEHICLE)).all()


def test_fusion_table_schema_and_order():
    veh = table(av(), track("v1", range(10), 0.0), track("v2", range(10), 30.0))
    inf = table(track("r1", range(10), 0.0), track("r2", range(3, 10), 60.0))
    res = fuse(veh, inf)
    t = res.table
    assert tuple(t.columns) == FUSED_COLUMNS
    assert tuple(t.columns[:len(TRAJECTORY_COLUMNS)]) == TRAJECTORY_COLUMNS
    for c in ("type", "sub_type", "tag", "provenance"):
        assert t[c].dtype == np.int8, c
    assert t["frame"].dtype == np.int64 and t["line"].dtype == np.int64
    for c in ("id", "vehicle_id", "infra_id", "city"):
        assert all(isinstance(v, str) for v in t[c]), c
    keys = list(zip(t["frame"], t["id"]))
    assert keys == sorted(keys)
    assert set(res.stats) >= {"matched_pairs", "rejected_pairs", "filled_rows", "added_infra_tracks"}


def test_fusion_no_vehicle_row_lost(caplog):
    rng = np.random.default_rng(3)
    tracks = [av()]
    for k in range(12):
        frames = np.sort(rng.choice(55, size=rng.integers(5, 55), replace=False))
        tracks.append(track(f"v{k}", frames, 8.0 * k + rng.normal(0, 0.2, frames.size)))
    tracks.append(track("v3", [7], 100.0, time_offset=0.03))  # a second v3 row in frame bin 7
    veh = table(*tracks)
    inf = table(*[track(f"r{k}", range(50), 8.0 * k + 0.3) for k in range(0, 12, 2)])
    with caplog.at_level(logging.DEBUG, logger="coplan.data.fusion"):
        res = fuse(veh, inf)
    assert "kept over infrastructure track" in caplog.text
    observed = veh[frame_index(veh["timestamp"].to_numpy(), T0, DT) < 50]
    from_vehicle = res.table[res.table["provenance"] != Provenance.INFRASTRUCTURE]
    assert len(from_vehicle) == len(observed) == res.stats["vehicle_rows"]
    got = sorted(zip(from_vehicle["vehicle_id"], from_vehicle["timestamp"], from_vehicle["x"]))
    want = sorted(zip(observed["id"], observed["timestamp"], observed["x"]))
    assert got == want
    assert res.stats["vehicle_duplicate_rows"] == 1
    # every deduplicated infrastructure row is either replaced by a vehicle row or in the table
    n_inf = res.stats["replaced_infra_rows"] + res.stats["filled_rows"] + res.stats["added_infra_rows"]
    assert n_inf == 6 * 50


# ------------------------------------------------------------------- identity benchmark
def simulate_views(seed: int, num_agents: int = 30, num_frames: int = 50):
    """Ground-truth agents and the two noisy views of them; returns (vehicle, infra, truth_of)."""
    rng = np.random.default_rng(seed)
    kinds = rng.choice(3, size=num_agents, p=[0.7, 0.15, 0.15])
    kinds[0] = 0  # the AV is a car
    dims = {0: (4.6, 1.9, AgentType.VEHICLE, SubType.CAR), 1: (1.8, 0.7, AgentType.BICYCLE, SubType.CYCLIST),
            2: (0.6, 0.6, AgentType.PEDESTRIAN, SubType.PEDESTRIAN)}
    speed = {0: 8.0, 1: 4.0, 2: 1.3}
    # Agents on a 6 x 5 grid of lanes 12 m apart, moving along x (no two ever overlap).
    lane_y = 12.0 * (np.arange(num_agents) // 6)
    start_x = 40.0 * (np.arange(num_agents) % 6) + rng.uniform(0, 5, num_agents)
    t = np.arange(num_frames) * DT
    vehicle_tracks, infra_tracks, truth = [], [], {}
    for a in range(num_agents):
        length, width, type_, sub = dims[int(kinds[a])]
        x = start_x[a] + speed[int(kinds[a])] * t
        y = np.full(num_frames, lane_y[a]) + 0.3 * np.sin(t + a)
        tag = Tag.AV if a == 0 else Tag.TARGET_AGENT if a == 1 else Tag.OTHERS
        noise = 0.05 if type_ == AgentType.PEDESTRIAN else 0.15
        # vehicle view: drop-outs, a few unseen agents, occasional id switches
        if a == 0 or rng.random() < 0.9:
            seen = rng.random(num_frames) > 0.12
            if a != 0 and rng.random() < 0.3:
                cut = rng.integers(10, 40)
                seen[cut:cut + rng.integers(0, 4)] = False
                pieces = [(f"v{a}", np.arange(cut)), (f"v{a}s", np.arange(cut, num_frames))]
            else:
                pieces = [(f"v{a}", np.arange(num_frames))]
            for vid, frames in pieces:
                frames = frames[seen[frames]]
                vehicle_tracks.append(track(vid, frames, x[frames] + rng.normal(0, noise, frames.size),
                                            y[frames] + rng.normal(0, noise, frames.size), type_=type_,
                                            sub_type=sub, tag=tag, length=length, width=width))
                truth[vid] = f"agent{a}"
        # infrastructure view: other ids, its own noise, asynchronous clock, drop-outs
        if rng.random() < 0.9:
            frames = np.flatnonzero(rng.random(num_frames) > 0.08)
            rid = f"r{1000 + a}"
            infra_tracks.append(track(rid, frames, x[frames] + rng.normal(0, noise, frames.size),
                                      y[frames] + rng.normal(0, noise, frames.size), type_=type_, sub_type=sub,
                                      length=length * rng.uniform(0.95, 1.05), width=width * rng.uniform(0.95, 1.05),
                                      time_offset=rng.uniform(-0.03, 0.03, frames.size)))
            truth[rid] = f"agent{a}"
    return table(*vehicle_tracks), table(*infra_tracks), truth


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fusion_randomized_identity_precision_recall(seed):
    vehicle, infra, truth = simulate_views(seed)
    res = fuse(vehicle, infra)
    precision, recall = identity_precision_recall(res, truth)
    assert precision >= 0.95, (precision, res.rejected)
    assert recall >= 0.95, (recall, res.rejected)
    assert res.table.groupby(["frame", "id"]).size().max() == 1
    target = res.table[res.table["tag"] == Tag.TARGET_AGENT]
    assert target["id"].nunique() <= 1


def test_identity_precision_recall_known_values():
    veh = table(av(), track("v1", range(10), 0.0), track("v2", range(10), 30.0))
    inf = table(track("r1", range(10), 0.0), track("r2", range(10), 30.0))
    res = fuse(veh, inf)
    # truth: v1 and r1 are one agent; v2 and r2 are one agent -> perfect
    assert identity_precision_recall(res, {"v1": "a", "r1": "a", "v2": "b", "r2": "b"}) == (1.0, 1.0)
    # truth says v1, r1, v2 are one agent: 1 stitched pair of 2 correct... v1-r1 true, v2-r2 false
    p, r = identity_precision_recall(res, {"v1": "a", "r1": "a", "v2": "a", "r2": "b"})
    assert p == 0.5 and r == pytest.approx(1 / 3)


def test_fusion_drops_every_piece_of_a_broken_ego_infrastructure_track():
    """The roadside tracker breaks the AV's own track: both pieces are the AV and both are dropped."""
    frames = np.arange(50)
    x = frames * 1.0
    veh = table(track("av", frames, x, 0.0, tag=Tag.AV),
                track("t", frames, x, 20.0, tag=Tag.TARGET_AGENT))
    infra = table(track("r1", frames[:20], x[:20] + 0.3, 0.0), track("r2", frames[25:], x[25:] + 0.3, 0.0),
                  track("r3", frames, x + 0.1, 20.0))
    result = fuse(veh, infra)
    assert set(result.ego_infra_ids) == {"r1", "r2"} and result.ego_infra_id == result.ego_infra_ids[0]
    assert not set(result.infrastructure["id"]) & {"r1", "r2"}
    assert set(result.table["id"]) == {"av", "t"}
