"""coplan.sim.sensors: occlusion geometry, field of view, noise, misses, tracker ids, tables."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from coplan.data import schema
from coplan.errors import ConfigError, ShapeError
from coplan.geometry import box_corners
from coplan.sim.sensors import (DetectionStatus, Detections, InfrastructureSensorConfig, Observer,
                                VehicleSensorConfig, infrastructure_view, observe, pack_polygons,
                                vehicle_view, visible_fraction)
from coplan.sim.truth import GroundTruth
from coplan.types import AgentState, AgentType, SubType, Tag

X0, Y0 = 400_000.0, 4_700_000.0  # UTM-like map frame, as in V2X-Seq
CAR = (4.5, 1.9, 1.5)
TRUCK = (12.0, 2.5, 3.6)

# A perfect sensor: no noise, no misses, no breaks (tests switch on one effect at a time).
CLEAN = dict(position_noise=0.0, heading_noise=0.0, velocity_noise=0.0, size_noise=0.0, miss_probability=0.0,
             frame_drop_probability=0.0, track_break_probability=0.0)


def make_truth(agents: list[dict], frames: int = 20, dt: float = 0.1, ego_id: str | None = "ego") -> GroundTruth:
    """Agents moving at constant velocity, positions relative to (X0, Y0).

    Each dict: id, xy (start [m]), v ([m/s], default 0), size (l, w, h), sub_type, present ([T] bool).
    """
    a = len(agents)
    t = np.arange(frames) * dt
    states = np.zeros((a, frames, 5))
    sizes = np.zeros((a, 3))
    types = np.zeros(a, np.int8)
    subs = np.zeros(a, np.int8)
    present = np.ones((a, frames), bool)
    for i, spec in enumerate(agents):
        xy = np.asarray(spec["xy"], float) + [X0, Y0]
        v = np.asarray(spec.get("v", (0.0, 0.0)), float)
        states[i, :, :2] = xy + v * t[:, None]
        states[i, :, AgentState.HEADING] = spec.get("heading", math.atan2(v[1], v[0]) if v.any() else 0.0)
        states[i, :, 3:] = v
        sizes[i] = spec.get("size", CAR)
        sub = SubType(spec.get("sub_type", SubType.CAR))
        subs[i] = sub
        types[i] = AgentType.PEDESTRIAN if sub == SubType.PEDESTRIAN else AgentType.VEHICLE
        if "present" in spec:
            present[i] = spec["present"]
    states[~present] = 0.0
    z = np.where(present, 0.5 * sizes[:, 2:3], 0.0)
    return GroundTruth(ids=np.array([s["id"] for s in agents]), types=types, sub_types=subs, sizes=sizes,
                       timestamps=1.6e9 + t, states=states, z=z, present=present, ego_id=ego_id, dt=dt).validate()


def square(x0, y0, side):
    return np.array([[x0, y0], [x0 + side, y0], [x0 + side, y0 + side], [x0, y0 + side]], float) + [X0, Y0]


WALL = np.array([[10.0, -5.0], [11.0, -5.0], [11.0, 5.0], [10.0, 5.0]])


# ----------------------------------------------------------------------- visible_fraction
def test_box_directly_behind_wall_is_invisible():
    box = box_corners(np.array([[20.0, 0.0]]), 0.0, 4.0, 2.0)
    assert visible_fraction(np.zeros(2), box, [WALL]).tolist() == [0.0]


def test_box_beside_wall_is_fully_visible():
    box = box_corners(np.array([[20.0, 20.0], [5.0, 0.0]]), 0.0, 4.0, 2.0)  # beside, and in front of it
    assert visible_fraction(np.zeros(2), box, [WALL]).tolist() == [1.0, 1.0]


def test_partly_hidden_box_gives_hand_counted_fraction():
    # Wall x in [10, 11], y in [-5, 3]; box x in [18, 22], y in [4.5, 6.5]. Of the 4 corners and
    # the centre only the corner (18, 6.5) clears the wall (its sight line is at y = 3.61 at x = 10).
    wall = np.array([[10.0, -5.0], [11.0, -5.0], [11.0, 3.0], [10.0, 3.0]])
    box = box_corners(np.array([[20.0, 5.5]]), 0.0, 4.0, 2.0)
    frac = visible_fraction(np.zeros(2), box, [wall], samples_per_edge=1)
    assert frac.tolist() == pytest.approx([0.2])
    finer = visible_fraction(np.zeros(2), box, [wall], samples_per_edge=8)
    assert 0.0 < finer[0] < 1.0


def test_target_never_occludes_itself():
    boxes = box_corners(np.array([[20.0, 0.0], [30.0, 30.0]]), 0.3, 4.5, 1.9)
    # the targets' own boxes passed as occluders: matched automatically, or by owner
    assert visible_fraction(np.zeros(2), boxes, boxes).tolist() == [1.0, 1.0]
    assert visible_fraction(np.zeros(2), boxes, boxes, occluder_owner=np.array([0, 1])).tolist() == [1.0, 1.0]
    # ... but a box does hide a box behind it
    behind = box_corners(np.array([[20.0, 0.0], [40.0, 0.0]]), 0.0, 4.5, 1.9)
    assert visible_fraction(np.zeros(2), behind, behind).tolist() == [1.0, 0.0]


def test_occluder_containing_the_observer_is_ignored():
    own_box = box_corners(np.array([[0.0, 0.0]]), 0.0, 4.5, 1.9)[0]
    box = box_corners(np.array([[20.0, 0.0]]), 0.0, 4.0, 2.0)
    assert visible_fraction(np.zeros(2), box, [own_box]).tolist() == [1.0]


def test_polygons_of_different_vertex_counts_and_concave_buildings():
    # an L-shaped building: the notch lets the sight line through, the arm does not
    ell = np.array([[10.0, -5.0], [14.0, -5.0], [14.0, -1.0], [11.0, -1.0], [11.0, 5.0], [10.0, 5.0]])
    targets = box_corners(np.array([[13.0, 4.0], [25.0, -2.5]]), 0.0, 0.6, 0.6)
    frac = visible_fraction(np.array([12.5, 20.0]), targets, [ell, WALL + [0.0, 40.0]])
    assert frac[0] == 1.0  # inside the notch, seen from above the notch
    assert visible_fraction(np.zeros(2), targets[1:], [ell]).tolist() == [0.0]
    assert pack_polygons([ell, WALL]).shape == (2, 6, 2)


def test_height_model_sees_over_low_occluders_only_from_high_up():
    car = box_corners(np.array([[10.0, 0.0]]), 0.0, 4.5, 1.9)  # 1.5 m tall, between observer and target
    target = box_corners(np.array([[20.0, 0.0]]), 0.0, 4.5, 1.9)
    kw = dict(target_heights=np.array([0.75]), occluder_heights=np.array([1.5]))
    assert visible_fraction(np.zeros(2), target, car, observer_height=1.9, **kw).tolist() == [0.0]
    assert visible_fraction(np.zeros(2), target, car, observer_height=6.0, **kw).tolist() == [1.0]
    # a building (infinite height) blocks whatever the mounting height
    assert visible_fraction(np.zeros(2), target, car, observer_height=6.0, target_heights=np.array([0.75]),
                            occluder_heights=np.array([np.inf])).tolist() == [0.0]
    # with no heights the 2-D test blocks
    assert visible_fraction(np.zeros(2), target, car).tolist() == [0.0]


def _brute_force(observer, targets, occluders, per_edge, heights=None):
    """Reference: one sight line at a time, scalar segment-intersection tests.

    ``heights`` = (observer height, target sample heights [A], occluder heights [M]) for the
    2.5-D test: a crossing blocks when the sight line is lower than the occluder somewhere
    over its footprint (lowest where it enters or leaves, or at the sample point inside it).
    """
    def cross(a, b):
        return a[0] * b[1] - a[1] * b[0]

    out = []
    for i, tgt in enumerate(targets):
        pts = [tgt[k] + j / per_edge * (tgt[(k + 1) % 4] - tgt[k]) for k in range(4) for j in range(per_edge)]
        pts.append(tgt.mean(axis=0))
        seen = 0
        for q in pts:
            r = q - observer
            blocked = False
            for m, poly in enumerate(occluders):
                if m == i:
                    continue
                ts = []
                for k in range(len(poly)):
                    e0, e1 = poly[k], poly[(k + 1) % len(poly)]
                    s = e1 - e0
                    den = cross(r, s)
                    if den == 0:
                        continue
                    t = cross(e0 - observer, s) / den
                    u = cross(e0 - observer, r) / den
                    if 1e-9 < t < 1 - 1e-9 and 0 <= u < 1:
                        ts.append(t)
                if not ts:
                    continue
                if heights is None:
                    blocked = True
                    continue
                h0, h_t, h_o = heights[0], heights[1][i], heights[2][m]
                t_out = 1.0 if len(ts) % 2 else max(ts)
                lowest = min(h0 + (h_t - h0) * min(ts), h0 + (h_t - h0) * t_out)
                blocked |= lowest < h_o
            seen += not blocked
        out.append(seen / len(pts))
    return np.array(out)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("observer_height", [None, 1.9, 6.0])
def test_visible_fraction_matches_brute_force_on_random_scenes(seed, observer_height):
    rng = np.random.default_rng(seed)
    n = 25
    length = rng.uniform(0.6, 12, n)
    boxes = box_corners(rng.uniform(-40, 40, (n, 2)), rng.uniform(-np.pi, np.pi, n), length,
                        rng.uniform(0.6, 2.6, n))
    top = np.where(length > 6, 3.6, rng.uniform(1.2, 2.0, n))
    observer = np.array([0.5, -0.3])
    far = np.hypot(*(boxes - observer).transpose(2, 0, 1)).min(axis=1) > 3.0  # observer outside every box
    boxes, top = boxes[far], top[far]
    kw, heights = {}, None
    if observer_height is not None:
        heights = (observer_height, top / 2, top)
        kw = dict(observer_height=observer_height, target_heights=top / 2, occluder_heights=top)
    fast = visible_fraction(observer, boxes, boxes, occluder_owner=np.arange(len(boxes)), samples_per_edge=2, **kw)
    np.testing.assert_allclose(fast, _brute_force(observer, boxes, boxes, 2, heights))
    assert 0.0 < fast.mean() < 1.0


def test_visible_fraction_rejects_bad_shapes():
    with pytest.raises(ShapeError, match="target_corners"):
        visible_fraction(np.zeros(2), np.zeros((3, 2)), [WALL])
    with pytest.raises(ShapeError, match="observer_xy"):
        visible_fraction(np.zeros(3), np.zeros((1, 4, 2)), [WALL])
    with pytest.raises(ShapeError, match="occluder_heights"):
        visible_fraction(np.zeros(2), np.zeros((1, 4, 2)), [WALL], observer_height=2.0)


# ------------------------------------------------------------------------- sensor views
def test_range_limit_of_the_vehicle_sensor():
    truth = make_truth([{"id": "ego", "xy": (0, 0)}, {"id": "near", "xy": (69.0, 0)},
                        {"id": "far", "xy": (0, 71.0)}], frames=3)
    det = vehicle_view(truth, "ego", VehicleSensorConfig(**CLEAN), np.random.default_rng(0))
    assert (det.status[1] == DetectionStatus.DETECTED).all()
    assert (det.status[2] == DetectionStatus.OUT_OF_VIEW).all()
    assert set(det.agent.tolist()) == {0, 1}


def test_field_of_view_is_centred_on_the_ego_heading():
    truth = make_truth([{"id": "ego", "xy": (0, 0), "heading": math.pi / 2}, {"id": "ahead", "xy": (0, 20.0)},
                        {"id": "behind", "xy": (0, -20.0)}], frames=2)
    det = vehicle_view(truth, "ego", VehicleSensorConfig(fov=math.pi, **CLEAN), np.random.default_rng(0))
    assert (det.status[1] == DetectionStatus.DETECTED).all()
    assert (det.status[2] == DetectionStatus.OUT_OF_VIEW).all()


def test_infrastructure_sees_target_that_a_truck_hides_from_the_vehicle():
    # ego at the origin, a truck 15 m ahead, a car 30 m ahead behind it; the pole at the
    # junction 25 m to the side looks down on the car past the truck.
    truth = make_truth([{"id": "ego", "xy": (0, 0)}, {"id": "truck", "xy": (15.0, 0), "size": TRUCK,
                                                       "sub_type": SubType.TRUCK},
                        {"id": "car", "xy": (30.0, 0)}], frames=5)
    rng = np.random.default_rng(0)
    veh = vehicle_view(truth, "ego", VehicleSensorConfig(**CLEAN), rng)
    inf = infrastructure_view(truth, InfrastructureSensorConfig(**CLEAN), rng, position=[X0 + 25.0, Y0 + 25.0])
    assert (veh.status[2] == DetectionStatus.OCCLUDED).all()
    assert (inf.status[2] == DetectionStatus.DETECTED).all()
    assert np.nanmean(inf.visible[2]) > np.nanmean(veh.visible[2])
    # even in line with the ego but high up, the pole sees over cars (not over the truck)
    line = make_truth([{"id": "ego", "xy": (0, 0)}, {"id": "car1", "xy": (15.0, 0)}, {"id": "car2", "xy": (30.0, 0)}],
                      frames=2)
    veh = vehicle_view(line, "ego", VehicleSensorConfig(**CLEAN), rng)
    inf = infrastructure_view(line, InfrastructureSensorConfig(**CLEAN), rng, position=[X0 - 5.0, Y0])
    assert (veh.status[2] == DetectionStatus.OCCLUDED).all()
    assert (inf.status[2] == DetectionStatus.DETECTED).all()


def test_buildings_hide_agents_from_both_sensors():
    truth = make_truth([{"id": "ego", "xy": (0, 0)}, {"id": "hidden", "xy": (30.0, 30.0)}], frames=2)
    building = square(10.0, 10.0, 12.0)
    veh = vehicle_view(truth, "ego", VehicleSensorConfig(**CLEAN), np.random.default_rng(0), [building])
    inf = infrastructure_view(truth, InfrastructureSensorConfig(**CLEAN), np.random.default_rng(0), [building],
                              position=[X0 - 2.0, Y0 - 2.0])
    assert (veh.status[1] == DetectionStatus.OCCLUDED).all()
    assert (inf.status[1] == DetectionStatus.OCCLUDED).all()
    free = vehicle_view(truth, "ego", dataclasses.replace(VehicleSensorConfig(**CLEAN)), np.random.default_rng(0))
    assert (free.status[1] == DetectionStatus.DETECTED).all()


def _one_target(frames: int):
    return make_truth([{"id": "ego", "xy": (0, 0), "v": (5.0, 0.0)},
                       {"id": "car", "xy": (-10.0, 20.0), "v": (5.0, 0.0)}], frames=frames)  # keeps pace


@pytest.mark.parametrize("config", [VehicleSensorConfig(miss_probability=0.0, track_break_probability=0.0),
                                    InfrastructureSensorConfig(miss_probability=0.0, frame_drop_probability=0.0,
                                                               track_break_probability=0.0)],
                         ids=["vehicle", "infrastructure"])
def test_noise_statistics_match_the_config(config):
    truth = _one_target(2000)
    if config.view == "infrastructure":  # a fixed sensor: keep the target in range
        truth = dataclasses.replace(truth, states=np.broadcast_to(truth.states[:, :1], truth.states.shape).copy())
    rng = np.random.default_rng(3)
    det = (vehicle_view(truth, "ego", config, rng) if config.view == "vehicle"
           else infrastructure_view(truth, config, rng, position=[X0, Y0 + 5.0]))
    rows = det.agent == 1
    assert rows.sum() == 2000
    err = det.states[rows] - truth.states[1, det.frame[rows]]
    err[:, AgentState.HEADING] = (err[:, AgentState.HEADING] + np.pi) % (2 * np.pi) - np.pi
    for col, sigma in ((AgentState.X, config.position_noise), (AgentState.Y, config.position_noise),
                       (AgentState.HEADING, config.heading_noise), (AgentState.VX, config.velocity_noise),
                       (AgentState.VY, config.velocity_noise)):
        assert abs(err[:, col].std() / sigma - 1.0) < 0.2, AgentState(col).name
        assert abs(err[:, col].mean()) < 4 * sigma / math.sqrt(2000)
    size_err = det.sizes[rows] - truth.sizes[1]
    assert abs(size_err.std() / config.size_noise - 1.0) < 0.2


def test_miss_rate_matches_miss_probability():
    truth = _one_target(4000)
    cfg = VehicleSensorConfig(**{**CLEAN, "miss_probability": 0.25})
    det = vehicle_view(truth, "ego", cfg, np.random.default_rng(4))
    missed = (det.status[1] == DetectionStatus.MISSED).mean()
    assert missed == pytest.approx(0.25, abs=0.025)
    assert (det.agent == 1).sum() == (det.status[1] == DetectionStatus.DETECTED).sum()


def test_infrastructure_drops_whole_frames():
    truth = make_truth([{"id": "ego", "xy": (0, 0)}, {"id": "a", "xy": (10, 0)}, {"id": "b", "xy": (0, 10)}],
                       frames=3000)
    cfg = InfrastructureSensorConfig(**{**CLEAN, "frame_drop_probability": 0.2})
    det = infrastructure_view(truth, cfg, np.random.default_rng(5), position=[X0 + 5, Y0 + 5])
    empty = np.setdiff1d(np.arange(3000), det.frame)
    assert empty.size / 3000 == pytest.approx(0.2, abs=0.025)
    assert (det.status[:, empty] == DetectionStatus.DROPPED).all()
    assert np.isin(np.arange(3000), det.frame).sum() == 3000 - empty.size


def test_track_breaks_give_new_ids_that_map_to_the_same_agent():
    truth = _one_target(400)
    cfg = VehicleSensorConfig(**{**CLEAN, "track_break_probability": 0.05})
    det = vehicle_view(truth, "ego", cfg, np.random.default_rng(6))
    ids = det.ids_of("car")
    assert len(ids) > 5
    assert all(det.truth_of[s] == "car" for s in ids)
    assert len(set(ids)) == len(ids) and det.ids_of("ego") == ["100000"]
    # an id once given up never comes back, and each id is one contiguous run of frames
    for s in ids:
        frames = det.frame[det.sensor_id == s]
        assert np.all(np.diff(frames) == 1)


def test_short_gaps_keep_the_id_and_long_gaps_give_a_new_one():
    present = np.ones(40, bool)
    present[10:13] = False  # 3 frames unseen <= max_gap_frames=5: same id
    present[25:32] = False  # 7 frames unseen: new id
    truth = make_truth([{"id": "ego", "xy": (0, 0)}, {"id": "car", "xy": (20.0, 5.0), "present": present}], frames=40)
    det = vehicle_view(truth, "ego", VehicleSensorConfig(**CLEAN, max_gap_frames=5), np.random.default_rng(0))
    ids = det.ids_of("car")
    assert len(ids) == 2
    first = det.frame[det.sensor_id == ids[0]]
    assert first.min() == 0 and first.max() == 24 and 11 not in first
    assert det.frame[det.sensor_id == ids[1]].min() == 32


def _busy_truth(seed: int = 0, agents: int = 30, frames: int = 50) -> GroundTruth:
    rng = np.random.default_rng(seed)
    specs = [{"id": "ego", "xy": (0.0, 0.0), "v": (8.0, 0.0)}]
    for i in range(agents):
        big = i % 7 == 0
        specs.append({"id": f"veh{i}", "xy": tuple(rng.uniform(-60, 60, 2)), "v": tuple(rng.uniform(-8, 8, 2)),
                      "size": TRUCK if big else CAR, "sub_type": SubType.TRUCK if big else SubType.CAR})
    return make_truth(specs, frames=frames)


def test_same_seed_same_detections_other_seed_differs():
    truth = _busy_truth()
    buildings = [square(-40, -40, 20), square(20, 20, 20)]

    def run(seed):
        rng = np.random.default_rng(seed)
        return (vehicle_view(truth, "ego", VehicleSensorConfig(), rng, buildings),
                infrastructure_view(truth, InfrastructureSensorConfig(), rng, buildings, position=[X0, Y0]))

    for a, b in zip(run(11), run(11)):
        for f in dataclasses.fields(Detections):
            va, vb = getattr(a, f.name), getattr(b, f.name)
            if isinstance(va, np.ndarray):
                np.testing.assert_array_equal(va, vb, err_msg=f.name)
            else:
                assert va == vb, f.name
    other = run(12)[0]
    assert not np.array_equal(other.states, run(11)[0].states)


def test_ego_row_is_always_present_and_exact():
    present = np.ones(50, bool)
    present[45:] = False  # the ego leaves: no sensor, no rows
    truth = _busy_truth()
    truth = dataclasses.replace(truth, present=truth.present.copy())
    truth.present[0] = present
    det = vehicle_view(truth, "ego", VehicleSensorConfig(miss_probability=0.5, frame_drop_probability=0.5),
                       np.random.default_rng(2))
    own = det.is_self
    np.testing.assert_array_equal(det.frame[own], np.arange(45))
    np.testing.assert_array_equal(det.states[own], truth.states[0, :45])
    np.testing.assert_array_equal(det.sizes[own], np.broadcast_to(truth.sizes[0], (45, 3)))
    assert set(det.sensor_id[own].tolist()) == {"100000"}
    assert not np.isin(det.frame, np.arange(45, 50)).any()
    assert (det.status[0, :45] == DetectionStatus.SELF).all()
    # it is never its own target, and the infrastructure sees it like anyone else
    inf = infrastructure_view(truth, InfrastructureSensorConfig(**CLEAN), np.random.default_rng(2), position=[X0, Y0])
    assert (inf.agent == 0).any() and not inf.is_self.any()


def test_sensor_ids_are_prefix_free_between_the_views():
    truth = _busy_truth(frames=30)
    veh = vehicle_view(truth, None, VehicleSensorConfig(track_break_probability=0.05), np.random.default_rng(1))
    inf = infrastructure_view(truth, InfrastructureSensorConfig(track_break_probability=0.05),
                              np.random.default_rng(1), position=[X0, Y0])
    assert all(len(s) == 6 and s[0] == "1" for s in veh.truth_of)
    assert all(len(s) == 6 and s[0] == "2" for s in inf.truth_of)
    assert not set(veh.truth_of) & set(inf.truth_of)
    veh.validate()
    inf.validate()


def test_rows_are_sorted_by_frame_then_agent_with_one_row_per_agent_and_frame():
    det = vehicle_view(_busy_truth(), "ego", VehicleSensorConfig(), np.random.default_rng(0))
    key = det.frame * 1000 + det.agent
    assert np.all(np.diff(key) > 0)
    assert det.detected.sum() == det.num_rows


def test_to_table_follows_the_schema_and_tags_every_id_of_an_agent():
    truth = _one_target(300)
    cfg = VehicleSensorConfig(**{**CLEAN, "track_break_probability": 0.03})
    det = vehicle_view(truth, "ego", cfg, np.random.default_rng(8))
    table = det.to_table(truth, {"car": Tag.TARGET_AGENT}, "sim", "C")
    assert list(table.columns) == list(schema.TRAJECTORY_COLUMNS) + [schema.LINE_COLUMN]
    assert len(table) == det.num_rows
    assert set(table.loc[table["tag"] == Tag.AV, "id"]) == {"100000"}
    assert set(table.loc[table["tag"] == Tag.TARGET_AGENT, "id"]) == set(det.ids_of("car"))
    assert len(det.ids_of("car")) > 1
    np.testing.assert_allclose(table["timestamp"].to_numpy(), truth.timestamps[det.frame])
    shifted = det.to_table(truth, None, "sim", "C", t_offset=0.013)
    np.testing.assert_allclose(shifted["timestamp"].to_numpy() - table["timestamp"].to_numpy(), 0.013, atol=1e-6)
    assert (shifted["tag"] != Tag.TARGET_AGENT).all()
    with pytest.raises(KeyError, match="nobody"):
        det.to_table(truth, {"nobody": Tag.TARGET_AGENT}, "sim", "C")


def test_window_lines_up_with_the_truth_window():
    present = np.ones(50, bool)
    present[:30] = False
    truth = _busy_truth()
    truth = dataclasses.replace(truth, present=truth.present.copy())
    truth.present[3] = present  # absent from the first window
    det = vehicle_view(truth, "ego", VehicleSensorConfig(), np.random.default_rng(0))
    sub_truth = truth.window(0, 20)
    sub = det.window(truth, 0, 20)
    assert sub.num_agents == sub_truth.num_agents == truth.num_agents - 1
    np.testing.assert_array_equal(sub_truth.ids[sub.agent], truth.ids[det.agent[det.frame < 20]])
    sub.to_table(sub_truth, None, "sim", "C")


def test_infrastructure_needs_a_position():
    truth = _one_target(3)
    with pytest.raises(ConfigError, match="position"):
        infrastructure_view(truth, InfrastructureSensorConfig(), np.random.default_rng(0))
    placed = InfrastructureSensorConfig(position=(X0, Y0 + 5.0), **CLEAN)
    det = infrastructure_view(truth, placed, np.random.default_rng(0), position=[X0 + 1e4, Y0])  # config wins
    np.testing.assert_allclose(det.observer_xy[0], [X0, Y0 + 5.0])
    assert det.num_rows == 6


def test_observe_takes_any_observer():
    truth = _one_target(4)
    det = observe(truth, Observer.fixed(truth, [X0, Y0 + 5.0]), InfrastructureSensorConfig(**CLEAN),
                  np.random.default_rng(0))
    assert det.view == "infrastructure" and det.observer_index is None and det.num_rows == 8
    with pytest.raises(TypeError, match="Generator"):
        observe(truth, Observer.riding(truth, 0), VehicleSensorConfig(), 42)
    with pytest.raises(ConfigError, match="not among"):
        vehicle_view(truth, "nobody", VehicleSensorConfig(), np.random.default_rng(0))


@pytest.mark.parametrize("cls,field,value", [
    (VehicleSensorConfig, "max_range", -1.0),
    (VehicleSensorConfig, "fov", 7.0),
    (VehicleSensorConfig, "position_noise", -0.1),
    (VehicleSensorConfig, "heading_noise", float("nan")),
    (VehicleSensorConfig, "miss_probability", 1.5),
    (VehicleSensorConfig, "track_break_probability", -0.01),
    (VehicleSensorConfig, "max_gap_frames", 2.5),
    (VehicleSensorConfig, "min_visible_fraction", 2.0),
    (VehicleSensorConfig, "samples_per_edge", 0),
    (VehicleSensorConfig, "id_base", 123456),
    (VehicleSensorConfig, "road_users_occlude", "yes"),
    (InfrastructureSensorConfig, "frame_drop_probability", 1.01),
    (InfrastructureSensorConfig, "mount_height", -6.0),
    (InfrastructureSensorConfig, "position", (1.0, 2.0, 3.0)),
    (InfrastructureSensorConfig, "position", "centre"),
])
def test_config_validation_errors_name_the_field(cls, field, value):
    with pytest.raises(ConfigError, match=rf"{cls.__name__}\.{field}"):
        cls(**{field: value})


def test_too_many_track_ids_for_the_id_range_is_an_error():
    truth = _one_target(30)
    cfg = VehicleSensorConfig(**{**CLEAN, "track_break_probability": 1.0, "id_base": 10})
    with pytest.raises(ConfigError, match="id_base"):
        vehicle_view(truth, "ego", cfg, np.random.default_rng(0))


def test_bad_buildings_are_rejected_with_their_index():
    truth = _one_target(2)
    with pytest.raises(ShapeError, match=r"buildings\[1\]"):
        vehicle_view(truth, "ego", VehicleSensorConfig(), np.random.default_rng(0),
                     [square(30, 30, 5), np.zeros((2, 2))])


# ------------------------------------------------------------- frames batched = frame by frame
def _frame_by_frame(truth, observer, config, rng, buildings):
    """Reference for ``observe``'s field-of-view and occlusion stage: one frame at a time, as
    ``visible_fraction`` would do it in the observer's frame. Returns (status, visible)."""
    from coplan.geometry import wrap_angle
    from coplan.sim import sensors as S

    a, t = truth.num_agents, truth.num_frames
    bld = S.pack_polygons(buildings)
    k_occ = max(4, bld.shape[1])
    bld = S._pad_vertices(bld, k_occ)
    status = np.full((a, t), int(DetectionStatus.ABSENT), dtype=np.int8)
    visible = np.full((a, t), np.nan)
    not_self = np.ones(a, dtype=bool)
    if observer.agent_index is not None:
        not_self[observer.agent_index] = False
    dropped = rng.random(t) < config.frame_drop_probability
    x, y, heading = (truth.states[..., k] for k in (AgentState.X, AgentState.Y, AgentState.HEADING))
    top = truth.z + 0.5 * truth.sizes[:, 2:3]
    sample_h = truth.z + (config.target_height_fraction - 0.5) * truth.sizes[:, 2:3]
    for f in np.flatnonzero(observer.active):
        users = np.flatnonzero(truth.present[:, f] & not_self)
        if users.size == 0:
            continue
        if dropped[f]:
            status[users, f] = DetectionStatus.DROPPED
            continue
        origin = observer.xy[f]
        dx, dy = x[users, f] - origin[0], y[users, f] - origin[1]
        in_view = np.hypot(dx, dy) <= config.max_range
        if config.fov < 2 * math.pi:
            in_view &= np.abs(wrap_angle(np.arctan2(dy, dx) - observer.heading[f])) <= 0.5 * config.fov
        status[users[~in_view], f] = DetectionStatus.OUT_OF_VIEW
        tgt_u = np.flatnonzero(in_view)
        if tgt_u.size == 0:
            continue
        boxes = S._pad_vertices(box_corners(np.stack([dx, dy], axis=-1), heading[users, f],
                                            truth.sizes[users, 0], truth.sizes[users, 1]), k_occ)
        centre = bld.mean(axis=1)
        radius = np.hypot(*(bld - centre[:, None]).transpose(2, 0, 1)).max(axis=1)
        near = np.flatnonzero(np.hypot(*(centre - origin).T) - radius <= config.max_range)
        polys = np.concatenate([boxes, bld[near] - origin])
        first = 0 if config.road_users_occlude else users.size
        owner = np.full(polys.shape[0], -1)
        owner[tgt_u] = np.arange(tgt_u.size)
        heights = np.concatenate([top[users, f], np.full(near.size, config.building_height)])
        frac = S._visibility_local(boxes[tgt_u], polys[first:], owner[first:], config.samples_per_edge,
                                   config.mount_height, sample_h[users[tgt_u], f], heights[first:])
        visible[users[tgt_u], f] = frac
        seen = frac >= config.min_visible_fraction - 1e-12
        status[users[tgt_u][seen], f] = DetectionStatus.DETECTED
        status[users[tgt_u][~seen], f] = DetectionStatus.OCCLUDED
    return status, visible


@pytest.mark.parametrize("kind, cfg", [
    ("vehicle", dict()),
    ("vehicle", dict(fov=2.0, max_range=45.0, samples_per_edge=3)),
    ("vehicle", dict(road_users_occlude=False, frame_drop_probability=0.2)),
    ("infrastructure", dict(building_height=4.0, target_height_fraction=0.9)),
    ("infrastructure", dict(fov=3.5, fov_heading=2.0, mount_height=1.2, frame_drop_probability=0.1)),
])
def test_observe_batches_frames_exactly_like_frame_by_frame(kind, cfg):
    """observe processes all frames at once (in batches); the statuses and visible fractions
    must be bit-identical to processing the frames one by one."""
    truth = _busy_truth(agents=30, frames=40, seed=5)
    buildings = [square(-40, -40, 20), square(20, 20, 20),
                 np.array([[-5.0, 25.0], [5.0, 25.0], [5.0, 35.0], [0.0, 30.0], [-5.0, 35.0]]) + [X0, Y0]]
    cfg = dict(cfg, miss_probability=0.0)
    if kind == "vehicle":
        config = VehicleSensorConfig(**cfg)
        observer = Observer.riding(truth, 0)
    else:
        config = InfrastructureSensorConfig(**cfg)
        observer = Observer.fixed(truth, [X0 + 3.0, Y0 - 2.0], config.fov_heading)
    det = observe(truth, observer, config, np.random.default_rng(3), buildings)
    status, visible = _frame_by_frame(truth, observer, config, np.random.default_rng(3), buildings)
    if observer.agent_index is not None:
        status[observer.agent_index, observer.active & truth.present[observer.agent_index]] = DetectionStatus.SELF
    np.testing.assert_array_equal(det.status, status)
    assert np.array_equal(det.visible, visible, equal_nan=True)
    assert (status == DetectionStatus.OCCLUDED).any() and (status == DetectionStatus.DETECTED).any()


def test_bearing_candidates_cover_every_overlapping_pair():
    """The bearing prefilter may keep extra pairs, never drop one whose bearings overlap
    (wrap-around at +-pi, wide occluders, several groups)."""
    from coplan.sim.sensors import _WIDE_HALF, _bearing_candidates

    rng = np.random.default_rng(0)
    nt, no, groups = 300, 200, 7
    t_group, o_group = np.sort(rng.integers(0, groups, nt)), np.sort(rng.integers(0, groups, no))
    t_ang, o_ang = rng.uniform(-np.pi, np.pi, nt), rng.uniform(-np.pi, np.pi, no)
    t_ang[:10], o_ang[:10] = np.pi, -np.pi  # on the seam
    t_half = rng.choice([0.01, 0.2, 1.0, np.pi], nt)
    o_half = rng.choice([0.01, 0.1, _WIDE_HALF - 1e-12, _WIDE_HALF, 2.0, np.pi], no)
    ai, mi = _bearing_candidates(t_group, t_ang, t_half, o_group, o_ang, o_half)
    assert (np.diff(ai) >= 0).all()
    got = set(zip(ai.tolist(), mi.tolist()))
    assert len(got) == ai.size  # no pair twice
    d = t_ang[:, None] - o_ang[None, :]
    overlap = (np.abs(np.mod(d + np.pi, 2.0 * np.pi) - np.pi) <= t_half[:, None] + o_half[None, :] + 1e-9) & \
        (t_group[:, None] == o_group[None, :])
    want = set(zip(*(k.tolist() for k in np.nonzero(overlap))))
    assert want <= got
    assert all(t_group[i] == o_group[j] for i, j in got)
    assert len(got) < 0.8 * (t_group[:, None] == o_group[None, :]).sum()  # and it does prune
