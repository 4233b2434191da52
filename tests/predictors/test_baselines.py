"""Constant-velocity baselines: exactness, shapes, lane following, fallbacks, bad input."""
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from coplan.data import TFDDataset, segment_map
from coplan.errors import ConfigError, ShapeError
from coplan.geometry import FrenetFrame
from coplan.types import (AgentState, AgentTracks, AgentType, MapData, PlanState, Prediction, Provenance, Scene,
                          SubType, Tag, TrafficLights, TurnDirection)
from predictors.base import Predictor, predicted_agents
from predictors.baselines import DEFAULT_CV_MODES, ConstantVelocity, ConstantVelocityLane, current_states

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "tfd_mini"
T, F, DT = 16, 25, 0.2
ORIGIN = np.array([426000.0, 4736000.0])  # UTM-like, as in V2X-Seq
SUB = {AgentType.VEHICLE: SubType.CAR, AgentType.BICYCLE: SubType.CYCLIST, AgentType.PEDESTRIAN: SubType.PEDESTRIAN}


# ----------------------------------------------------------------------------- helpers
def make_scene(xy, vel, types=None, valid=None, map_data=None, heading=None, future=None) -> Scene:
    """Scene of A agents (the last one is the ego) with history xy [A,T,2], vel [A,T,2]."""
    xy, vel = np.asarray(xy, float), np.asarray(vel, float)
    a, t = xy.shape[:2]
    types = np.full(a, AgentType.VEHICLE) if types is None else np.asarray(types)
    valid = np.ones((a, t), bool) if valid is None else np.asarray(valid, bool)
    if heading is None:
        heading = np.arctan2(vel[..., 1], vel[..., 0])
    states = np.concatenate([xy, heading[..., None], vel], axis=-1)
    states = np.where(valid[..., None], states, 0.0)
    tags = np.full(a, Tag.OTHERS, np.int8)
    tags[0], tags[-1] = Tag.TARGET_AGENT, Tag.AV
    stamps = 1634009001.0 + DT * np.arange(t)
    tracks = AgentTracks(ids=np.array([f"{100 + i}" for i in range(a)]), types=types.astype(np.int8),
                         sub_types=np.array([SUB[AgentType(x)] for x in types], np.int8), tags=tags,
                         sizes=np.tile([4.5, 1.8, 1.5], (a, 1)), states=states, z=np.zeros((a, t)), valid=valid,
                         timestamps=stamps)
    fv = None if future is None else np.ones(np.asarray(future).shape[:2], bool)
    return Scene(scene_id="synthetic@30", city="PEK", vehicle=tracks, infrastructure=AgentTracks.empty(stamps),
                 fused=tracks, provenance=np.where(valid, Provenance.VEHICLE, Provenance.NONE).astype(np.int8),
                 infra_partner=np.full(a, -1, np.int32), ego_index=a - 1,
                 map=MapData.empty() if map_data is None else map_data, traffic_lights=TrafficLights.empty(t),
                 target_indices=np.array([0], np.int32), future=None if future is None else np.asarray(future, float),
                 future_valid=fv).validate()


def straight_agents(a=4, speed=(3.0, -1.5), seed=0):
    """A agents moving at constant velocity; returns history xy [A,T,2], vel, and true future [A,F,2]."""
    rng = np.random.default_rng(seed)
    p0 = ORIGIN + rng.uniform(-50, 50, size=(a, 2))
    v = np.asarray(speed, float) + rng.normal(size=(a, 2))
    t_hist = DT * (np.arange(T) - (T - 1))  # ..., -0.2, 0
    t_fut = DT * np.arange(1, F + 1)
    xy = p0[:, None] + v[:, None] * t_hist[:, None]
    fut = p0[:, None] + v[:, None] * t_fut[:, None]
    return xy, np.broadcast_to(v[:, None], xy.shape).copy(), fut


@pytest.fixture(scope="module")
def fixture_map() -> MapData:
    return segment_map(TFDDataset(FIXTURE).hdmap("yizhuang#1-1"))


def lane_chain(map_data: MapData, lane_ids) -> np.ndarray:
    """Centreline of the given HD-map lanes, in order, as one polyline."""
    parts = []
    for lid in lane_ids:
        idx = np.flatnonzero(map_data.lane_ids == lid)
        parts += [map_data.lane_segments[i] for i in idx[np.argsort(map_data.lane_piece[idx])]]
    return np.concatenate(parts)


# ---------------------------------------------------------------------------- CV
def test_cv_implements_the_protocol():
    assert isinstance(ConstantVelocity(), Predictor) and isinstance(ConstantVelocityLane(), Predictor)


def test_cv_exact_on_straight_line():
    xy, vel, fut = straight_agents(a=4)
    scene = make_scene(xy, vel)
    pred = ConstantVelocity().predict(scene)
    rows = predicted_agents(scene)
    assert pred.trajectories.shape == (3, 1, F, 2)
    assert list(pred.agent_ids) == list(scene.fused.ids[rows])
    np.testing.assert_allclose(pred.trajectories[:, 0], fut[rows], rtol=0, atol=1e-8)
    np.testing.assert_array_equal(pred.probabilities, 1.0)
    assert pred.t0 == scene.timestamp and pred.dt == DT


def test_cv_extrapolates_from_last_valid_step():
    xy, vel, fut = straight_agents(a=3)
    valid = np.ones((3, T), bool)
    valid[0, -3:] = False  # the current step and the two before are missing
    scene = make_scene(xy, vel, valid=valid)
    for predictor in (ConstantVelocity(), ConstantVelocityLane()):
        pred = predictor.predict(scene)
        np.testing.assert_allclose(pred.trajectories[0, 0], fut[0], atol=1e-8)
    now, _, _ = current_states(scene)
    np.testing.assert_allclose(now[0], xy[0, -1], atol=1e-8)


@pytest.mark.parametrize("batch", ["none", "candidates"])
@pytest.mark.parametrize("c", [1, 8])
@pytest.mark.parametrize("predictor", [ConstantVelocity(num_modes=6), ConstantVelocityLane(num_modes=3)],
                         ids=["cv", "cv_lane"])
def test_cv_conditioned_shape(predictor, c, batch, fixture_samples):
    sample = fixture_samples[5]
    scene = sample.scene
    a, k = len(predicted_agents(scene)), predictor.num_modes
    base = predictor.predict(scene)
    if batch == "none":
        pred = base
        assert pred.batch_shape == () and pred.trajectories.shape == (a, k, F, 2)
    else:
        plans = np.repeat(sample.ego_plan.states[None], c, axis=0)
        plans[:, :, PlanState.X] += np.arange(c)[:, None]  # C different candidates
        pred = predictor.predict(scene, plans)
        assert pred.batch_shape == (c,) and pred.trajectories.shape == (c, a, k, F, 2)
        assert pred.probabilities.shape == (c, a, k)
        np.testing.assert_array_equal(pred.trajectories, np.broadcast_to(base.trajectories, pred.trajectories.shape))
        assert pred.trajectories.flags.writeable
    np.testing.assert_allclose(pred.probabilities.sum(-1), 1.0)
    assert pred.validate() is pred


def test_cv_modes_spread_speed_and_yaw_rate():
    xy, vel, fut = straight_agents(a=2)
    scene = make_scene(xy, vel)
    pred = ConstantVelocity(num_modes=6).predict(scene)
    tr = pred.trajectories[0]  # [K,F,2]
    np.testing.assert_allclose(tr[0], fut[0], atol=1e-8)  # mode 0 is plain CV
    start = xy[0, -1]
    travelled = np.linalg.norm(tr[:, -1] - start, axis=-1)
    straight = np.linalg.norm(fut[0, -1] - start)
    assert travelled[3] == pytest.approx(0.5 * straight) and travelled[4] == pytest.approx(1.3 * straight)
    np.testing.assert_allclose(tr[5], np.broadcast_to(start, tr[5].shape))  # standing still
    # +0.2 rad/s for 5 s: the direction of motion turns by 1 rad to the left; chord = 2 R sin(phi / 2)
    d = np.diff(np.concatenate([start[None], tr[1]]), axis=0)
    turn = np.arctan2(d[-1, 1], d[-1, 0]) - np.arctan2(vel[0, -1, 1], vel[0, -1, 0])
    assert np.angle(np.exp(1j * turn)) == pytest.approx(0.2 * 4.9, abs=1e-9)  # last chord: heading at t = 4.9 s
    speed = np.linalg.norm(vel[0, -1])
    assert np.linalg.norm(tr[1, -1] - start) == pytest.approx(2 * speed / 0.2 * np.sin(0.5), rel=1e-9)
    weights = np.array([m.weight for m in DEFAULT_CV_MODES[:6]])
    np.testing.assert_allclose(pred.probabilities[0], weights / weights.sum())
    with pytest.raises(ConfigError, match="num_modes=11"):
        ConstantVelocity(num_modes=11)


# ---------------------------------------------------------------------- CV lane
def test_cv_lane_follows_curve(fixture_map):
    """A car 5 m into the north->east left-turn connector, at 6 m/s along it."""
    path = lane_chain(fixture_map, ["31001_1_-1", "39002_1_-1", "31002_1_1"])
    frame = FrenetFrame(path)
    connector_start = lane_chain(fixture_map, ["39002_1_-1"])[0]
    entry = float(frame.project(connector_start)[0])  # arc length where the turn begins (60 m)
    speed = 6.0  # [m/s]
    s_now = entry + 5.0
    s_hist = s_now + speed * DT * (np.arange(T) - (T - 1))
    s_fut = s_now + speed * DT * np.arange(1, F + 1)
    hist_xy, hist_h = frame.to_cartesian(s_hist, np.zeros(T))
    fut_xy, _ = frame.to_cartesian(s_fut, np.zeros(F))
    hist_vel = speed * np.stack([np.cos(hist_h), np.sin(hist_h)], -1)
    ego_xy = np.broadcast_to(ORIGIN + [0.0, -60.0], (T, 2))
    scene = make_scene(np.stack([hist_xy, ego_xy]), np.stack([hist_vel, np.zeros((T, 2))]), map_data=fixture_map)

    lane_pred = ConstantVelocityLane()
    matched = lane_pred.match_lanes(fixture_map, hist_xy[-1:], hist_h[-1:])
    assert fixture_map.lane_ids[matched[0]] == "39002_1_-1"
    assert fixture_map.turn_direction[matched[0]] == TurnDirection.LEFT
    err_lane = np.linalg.norm(lane_pred.predict(scene).trajectories[0, 0] - fut_xy, axis=-1)
    err_cv = np.linalg.norm(ConstantVelocity().predict(scene).trajectories[0, 0] - fut_xy, axis=-1)
    assert err_lane.mean() < 0.1 * err_cv.mean() and err_lane[-1] < 0.1 * err_cv[-1]
    assert err_lane.max() < 0.25  # [m] on the centreline all the way round the turn
    assert err_cv[-1] > 5.0  # CV leaves the turn


def test_cv_lane_branches_at_junction(fixture_map):
    """A car on the last piece of N.in1 at 8 m/s: straight and left branches, uniform probability."""
    path = lane_chain(fixture_map, ["31001_1_-1", "39001_1_-1"])
    frame = FrenetFrame(path)
    s_now = 60.0 - 4.0  # 4 m before the end of the 60 m approach lane
    s_hist = s_now + 8.0 * DT * (np.arange(T) - (T - 1))
    xy, h = frame.to_cartesian(s_hist, np.zeros(T))
    vel = 8.0 * np.stack([np.cos(h), np.sin(h)], -1)
    ego = np.broadcast_to(ORIGIN + [0.0, -60.0], (T, 2))
    scene = make_scene(np.stack([xy, ego]), np.stack([vel, np.zeros((T, 2))]), map_data=fixture_map)
    left = lane_chain(fixture_map, ["39002_1_-1", "31002_1_1"])
    straight = lane_chain(fixture_map, ["39001_1_-1", "31003_1_1"])

    pred2 = ConstantVelocityLane(num_modes=2).predict(scene)
    np.testing.assert_allclose(pred2.probabilities[0], [0.5, 0.5])
    end = pred2.trajectories[0, :, -1]  # [2,2] 40 m on: 36 m into the junction
    dist = lambda chain, p: np.linalg.norm(chain - p, axis=-1).min()  # noqa: E731  (vertices ~1 m apart)
    assert dist(straight, end[0]) < 1.0 and dist(left, end[0]) > 5.0  # mode 0: straight (straightest first)
    assert dist(left, end[1]) < 1.0 and dist(straight, end[1]) > 5.0  # mode 1: the left turn
    pred1 = ConstantVelocityLane(num_modes=1).predict(scene)
    np.testing.assert_allclose(pred1.trajectories[0, 0], pred2.trajectories[0, 0])
    pred3 = ConstantVelocityLane(num_modes=3).predict(scene)  # 3rd mode: straight at half speed
    np.testing.assert_allclose(pred3.probabilities[0], [1 / 3, 0.5, 1 / 6])
    np.testing.assert_allclose(pred3.trajectories[0, :2], pred2.trajectories[0])


def test_cv_lane_falls_back_for_pedestrians(fixture_map):
    """Pedestrians and bicycles on a lane, and a car 5 m off every lane, move exactly as CV."""
    path = lane_chain(fixture_map, ["31001_1_-1", "39002_1_-1", "31002_1_1"])
    frame = FrenetFrame(path)
    s_hist = 65.0 + 1.5 * DT * (np.arange(T) - (T - 1))  # 5 m into the left-turn connector
    xy, h = frame.to_cartesian(s_hist, np.zeros(T))
    vel = 1.5 * np.stack([np.cos(h), np.sin(h)], -1)
    far_xy = np.broadcast_to(ORIGIN + [300.0, 300.0], (T, 2))  # far from every lane
    far_vel = np.broadcast_to([5.0, 0.0], (T, 2))
    ego = np.broadcast_to(ORIGIN + [0.0, -60.0], (T, 2))
    scene = make_scene(np.stack([xy, xy, far_xy, ego]), np.stack([vel, vel, far_vel, np.zeros((T, 2))]),
                       types=[AgentType.PEDESTRIAN, AgentType.BICYCLE, AgentType.VEHICLE, AgentType.VEHICLE],
                       map_data=fixture_map)
    for k in (1, 6):
        lane = ConstantVelocityLane(num_modes=k).predict(scene)
        cv = ConstantVelocity(num_modes=k).predict(scene)
        np.testing.assert_array_equal(lane.trajectories, cv.trajectories)
        np.testing.assert_array_equal(lane.probabilities, cv.probabilities)
    # the same car on the lane does follow it
    car = make_scene(np.stack([xy, ego]), np.stack([vel, np.zeros((T, 2))]), map_data=fixture_map)
    diff = ConstantVelocityLane().predict(car).trajectories - ConstantVelocity().predict(car).trajectories
    assert np.abs(diff).max() > 0.5  # [m]


def test_cv_lane_without_map_is_cv():
    xy, vel, fut = straight_agents(a=3)
    scene = make_scene(xy, vel)
    np.testing.assert_array_equal(ConstantVelocityLane(num_modes=2).predict(scene).trajectories,
                                  ConstantVelocity(num_modes=2).predict(scene).trajectories)


def test_scene_with_only_the_ego_gives_an_empty_prediction():
    xy, vel, _ = straight_agents(a=1)
    scene = make_scene(xy, vel)
    for predictor in (ConstantVelocity(num_modes=2), ConstantVelocityLane(num_modes=2)):
        pred = predictor.predict(scene)
        assert pred.trajectories.shape == (0, 2, F, 2) and pred.agent_ids.shape == (0,)


# ---------------------------------------------------------------------- bad input
@pytest.mark.parametrize("predictor", [ConstantVelocity(), ConstantVelocityLane()], ids=["cv", "cv_lane"])
def test_baselines_reject_nan(predictor, fixture_samples):
    xy, vel, _ = straight_agents(a=3)
    scene = make_scene(xy, vel)
    states = scene.fused.states.copy()
    states[1, 7, AgentState.VX] = np.nan
    bad = dataclasses.replace(scene, fused=dataclasses.replace(scene.fused, states=states))
    with pytest.raises(ShapeError, match=r"agent id '101'.*non-finite states at history steps \[7\]"):
        predictor.predict(bad)
    valid = scene.fused.valid.copy()
    valid[0] = False
    empty = dataclasses.replace(scene, fused=dataclasses.replace(scene.fused, valid=valid))
    with pytest.raises(ShapeError, match="agent id '100' has no valid history step"):
        predictor.predict(empty)
    sample = fixture_samples[0]
    plans = sample.ego_plan.states[None].copy()
    plans[0, 3, 0] = np.nan
    with pytest.raises(ShapeError, match="non-finite"):
        predictor.predict(sample.scene, plans)
    with pytest.raises(ShapeError, match=r"\[C,F,k\]"):
        predictor.predict(sample.scene, sample.ego_plan.states)


def test_baselines_reject_bad_config():
    for kwargs in ({"num_modes": 0}, {"future_steps": 0}, {"dt": 0.0}):
        with pytest.raises(ConfigError):
            ConstantVelocity(**kwargs)
        with pytest.raises(ConfigError):
            ConstantVelocityLane(**kwargs)
    with pytest.raises(ConfigError, match="lateral_time_constant"):
        ConstantVelocityLane(lateral_time_constant=0.0)


def test_baselines_on_fixture_samples_validate(fixture_samples):
    for predictor in (ConstantVelocity(num_modes=6), ConstantVelocityLane(num_modes=6)):
        for sample in fixture_samples[::7]:
            pred = predictor.predict(sample.scene)
            assert isinstance(pred, Prediction)
            assert pred.trajectories.shape[:2] == (sample.scene.fused.num_agents - 1, 6)
            assert sample.scene.fused.ids[sample.scene.ego_index] not in set(pred.agent_ids)
