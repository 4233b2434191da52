"""coplan.data.v2x: link delay, noise and packet loss; shared predictions; coplan.sim.intentions: from the truth."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd
import pytest

from coplan.errors import ConfigError
from coplan.sim.sensors import DetectionStatus, InfrastructureSensorConfig, infrastructure_view
from coplan.sim.truth import GroundTruth
from coplan.data.v2x import V2XLinkConfig, apply_link, apply_link_to_prediction
from coplan.sim.intentions import intentions_from_truth
from coplan.types import AgentState, AgentType, Prediction, SubType, V2XMeta

X0, Y0 = 400_000.0, 4_700_000.0
CLEAN_INFRA = InfrastructureSensorConfig(position_noise=0.0, heading_noise=0.0, velocity_noise=0.0, size_noise=0.0,
                                         miss_probability=0.0, frame_drop_probability=0.0,
                                         track_break_probability=0.0, position=(X0, Y0))


def make_truth(velocities, frames: int = 100, dt: float = 0.1, present=None) -> GroundTruth:
    """One car per velocity, starting on a row 8 m apart (y), moving at constant velocity."""
    v = np.asarray(velocities, float)
    a = v.shape[0]
    t = np.arange(frames) * dt
    states = np.zeros((a, frames, 5))
    start = np.stack([np.full(a, -20.0), 8.0 * np.arange(a) - 8.0 * (a // 2)], axis=-1) + [X0, Y0]
    states[..., :2] = start[:, None] + v[:, None] * t[None, :, None]
    states[..., AgentState.HEADING] = np.arctan2(v[:, 1], v[:, 0])[:, None]
    states[..., 3:] = v[:, None]
    present = np.ones((a, frames), bool) if present is None else present
    states[~present] = 0.0
    return GroundTruth(ids=np.array([f"car{i}" for i in range(a)]), types=np.full(a, AgentType.VEHICLE, np.int8),
                       sub_types=np.full(a, SubType.CAR, np.int8), sizes=np.tile([4.5, 1.9, 1.5], (a, 1)),
                       timestamps=1.6e9 + t, states=states, z=np.where(present, 0.75, 0.0), present=present,
                       ego_id="car0", dt=dt).validate()


@pytest.fixture
def truth():
    return make_truth([(5.0, 0.0), (4.0, 0.5), (3.0, -0.2)])


@pytest.fixture
def infra(truth):
    return infrastructure_view(truth, CLEAN_INFRA, np.random.default_rng(0))


# ------------------------------------------------------------------------------ config
@pytest.mark.parametrize("field,value", [("delay", -0.1), ("delay", float("inf")), ("position_noise", -1.0),
                                         ("heading_noise", float("nan")), ("velocity_noise", -0.5),
                                         ("packet_loss", 1.2), ("packet_loss", "some")])
def test_link_config_validation_names_the_field(field, value):
    with pytest.raises(ConfigError, match=rf"V2XLinkConfig\.{field}"):
        V2XLinkConfig(**{field: value})


def test_meta_records_capture_time_and_delay():
    assert V2XLinkConfig(delay=0.5).meta(100.0) == V2XMeta(timestamp=99.5, delay=0.5)


# -------------------------------------------------------------------------------- tracks
def test_perfect_link_changes_nothing(infra):
    out = apply_link(infra, V2XLinkConfig(), np.random.default_rng(0))
    for f in ("frame", "agent", "sensor_id", "states", "sizes", "capture_frame", "status"):
        np.testing.assert_array_equal(getattr(out, f), getattr(infra, f), err_msg=f)


def test_delay_shifts_detections_by_delay_over_dt_frames(truth, infra):
    out = apply_link(infra, V2XLinkConfig(delay=0.5), np.random.default_rng(0))
    shift = 5
    assert out.frame.min() == shift
    np.testing.assert_array_equal(out.frame, out.capture_frame + shift)
    # the row the vehicle has at frame f carries the state captured at f - 5
    np.testing.assert_array_equal(out.states, truth.states[out.agent, out.frame - shift])
    # the last 5 captured frames have not arrived yet
    assert out.capture_frame.max() == truth.num_frames - 1 - shift
    assert out.num_rows == infra.num_rows - 5 * truth.num_agents
    assert (out.status[:, :shift] == DetectionStatus.DROPPED).all()
    np.testing.assert_array_equal(out.status[:, shift:], infra.status[:, :-shift])
    out.validate()


def test_delay_that_is_not_whole_frames_is_rejected_for_detections(infra):
    with pytest.raises(ConfigError, match="delay"):
        apply_link(infra, V2XLinkConfig(delay=0.25), np.random.default_rng(0))


def test_delay_shifts_table_content_onto_the_arrival_time(truth, infra):
    table = infra.to_table(truth, None, "sim", "C")
    out = apply_link(table, V2XLinkConfig(delay=0.5), np.random.default_rng(0), dt=truth.dt)
    assert list(out.columns) == list(table.columns) and list(out.dtypes) == list(table.dtypes)
    # at time t the table holds the state of t - 0.5 s
    first_t = out["timestamp"].min()
    assert first_t == pytest.approx(truth.timestamps[5])
    late = out[np.isclose(out["timestamp"], truth.timestamps[50], rtol=0.0, atol=1e-4)]
    early = table[np.isclose(table["timestamp"], truth.timestamps[45], rtol=0.0, atol=1e-4)]
    assert len(late) == truth.num_agents
    np.testing.assert_array_equal(late[["id", "x", "y"]].to_numpy(), early[["id", "x", "y"]].to_numpy())
    assert out["timestamp"].max() == pytest.approx(truth.timestamps[-1])
    # any delay works on a table
    odd = apply_link(table, V2XLinkConfig(delay=0.25), np.random.default_rng(0))
    assert odd["timestamp"].min() == pytest.approx(truth.timestamps[0] + 0.25)


def test_packet_loss_drops_whole_messages_at_the_configured_rate():
    truth = make_truth([(0.0, 0.0), (0.0, 0.0)], frames=4000)
    infra = infrastructure_view(truth, CLEAN_INFRA, np.random.default_rng(0))
    out = apply_link(infra, V2XLinkConfig(packet_loss=0.3), np.random.default_rng(1))
    per_frame = np.bincount(out.frame, minlength=truth.num_frames)
    assert set(per_frame.tolist()) <= {0, 2}  # a message is lost whole
    assert (per_frame == 0).mean() == pytest.approx(0.3, abs=0.025)
    assert (out.status == DetectionStatus.DROPPED).sum() == 2 * (per_frame == 0).sum()
    table = infra.to_table(truth, None, "sim", "C")
    t_out = apply_link(table, V2XLinkConfig(packet_loss=0.3), np.random.default_rng(1))
    kept = t_out["timestamp"].nunique() / table["timestamp"].nunique()
    assert kept == pytest.approx(0.7, abs=0.025)
    assert (t_out.groupby("timestamp").size() == 2).all()


def test_link_noise_has_the_configured_std():
    truth = make_truth([(0.0, 0.0)] * 3, frames=1000)
    infra = infrastructure_view(truth, CLEAN_INFRA, np.random.default_rng(0))
    link = V2XLinkConfig(position_noise=0.2, heading_noise=0.05, velocity_noise=0.3)
    out = apply_link(infra, link, np.random.default_rng(2))
    err = out.states - infra.states
    for col, sigma in ((AgentState.X, 0.2), (AgentState.Y, 0.2), (AgentState.HEADING, 0.05),
                       (AgentState.VX, 0.3), (AgentState.VY, 0.3)):
        assert abs(err[:, col].std() / sigma - 1.0) < 0.2, AgentState(col).name


def test_link_is_deterministic_per_seed(truth, infra):
    link = V2XLinkConfig(delay=0.2, position_noise=0.2, packet_loss=0.2)
    a = apply_link(infra, link, np.random.default_rng(5))
    b = apply_link(infra, link, np.random.default_rng(5))
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.frame, b.frame)
    table = infra.to_table(truth, None, "sim", "C")
    pd.testing.assert_frame_equal(apply_link(table, link, np.random.default_rng(5)),
                                  apply_link(table, link, np.random.default_rng(5)))


def test_apply_link_rejects_other_inputs(infra):
    with pytest.raises(TypeError, match="Detections or a trajectory DataFrame"):
        apply_link(np.zeros(3), V2XLinkConfig(), np.random.default_rng(0))
    with pytest.raises(TypeError, match="V2XLinkConfig"):
        apply_link(infra, {"delay": 0.5}, np.random.default_rng(0))


# --------------------------------------------------------------------------- predictions
def _line_prediction(f: int = 25, dt: float = 0.2) -> Prediction:
    steps = np.arange(1, f + 1) * dt
    traj = np.stack([10.0 * steps, np.zeros(f)], axis=-1)[None, None]  # 10 m/s along x
    return Prediction(trajectories=np.repeat(traj, 2, axis=0), probabilities=np.ones((2, 1)),
                      agent_ids=np.array(["a", "b"]), dt=dt, t0=100.0)


def test_shared_prediction_is_stamped_with_the_arrival_time_and_noised():
    pred = _line_prediction()
    out = apply_link_to_prediction(pred, V2XLinkConfig(delay=0.5, position_noise=0.2), np.random.default_rng(0))
    out.validate()
    assert out.t0 == pytest.approx(100.5)
    err = out.trajectories - pred.trajectories
    assert err.shape == pred.trajectories.shape
    assert abs(err.std() / 0.2 - 1.0) < 0.2
    np.testing.assert_array_equal(out.probabilities, pred.probabilities)


def test_realigned_prediction_lies_on_the_arrival_time_grid():
    pred = _line_prediction()
    out = apply_link_to_prediction(pred, V2XLinkConfig(delay=0.5), np.random.default_rng(0), realign=True)
    # the point i of the result is at time t0 + 0.5 + (i+1)*0.2: x = 10 m/s * (0.5 + (i+1)*0.2)
    expected = 10.0 * (0.5 + np.arange(1, 26) * 0.2)
    np.testing.assert_allclose(out.trajectories[0, 0, :, 0], expected)
    assert out.t0 == pytest.approx(100.5)


# ---------------------------------------------------------------------------- intentions
def test_intentions_leave_out_the_targets_and_have_the_model_shape(truth):
    pred = intentions_from_truth(truth, 30, 25, 2, 1.0, np.random.default_rng(0), exclude={"car1"})
    assert pred.trajectories.shape == (2, 1, 25, 2)
    assert pred.agent_ids.tolist() == ["car0", "car2"]
    np.testing.assert_array_equal(pred.probabilities, np.ones((2, 1)))
    assert pred.dt == pytest.approx(0.2) and pred.t0 == truth.timestamps[30]


def test_noise_free_intentions_are_the_ground_truth_future(truth):
    pred = intentions_from_truth(truth, 10, 25, 2, 0.0, np.random.default_rng(0))
    frames = 10 + 2 * np.arange(1, 26)  # frames 12 .. 60
    np.testing.assert_allclose(pred.trajectories[:, 0], truth.states[:, frames, :2])
    # past the end of the run the points continue at constant velocity
    late = intentions_from_truth(truth, 80, 25, 2, 0.0, np.random.default_rng(0))
    true_line = truth.states[:, 0, :2][:, None] + truth.states[:, 0, 3:][:, None] * (
        (80 + 2 * np.arange(1, 26)) * truth.dt)[None, :, None]
    np.testing.assert_allclose(late.trajectories[:, 0], true_line, atol=1e-6)


def test_intentions_hold_course_when_the_agent_leaves():
    present = np.ones((1, 100), bool)
    present[0, 40:] = False
    truth = make_truth([(5.0, 1.0)], present=present)
    pred = intentions_from_truth(truth, 30, 10, 2, 0.0, np.random.default_rng(0))
    expect = truth.states[0, 39, :2] + (np.arange(32, 51, 2) - 39)[:, None] * truth.dt * np.array([5.0, 1.0])
    np.testing.assert_allclose(pred.trajectories[0, 0, 4:], expect[4:], atol=1e-6)
    assert intentions_from_truth(truth, 50, 10, 2, 0.0, np.random.default_rng(0)).trajectories.shape == (0, 1, 10, 2)


def test_intention_noise_grows_with_the_horizon():
    truth = make_truth([(5.0, 0.0)] * 400, frames=60)
    pred = intentions_from_truth(truth, 0, 25, 2, 1.0, np.random.default_rng(3))
    frames = 2 * np.arange(1, 26)
    err = pred.trajectories[:, 0] - truth.states[:, frames, :2]  # [A,F,2]
    std = err.std(axis=(0, 2))
    assert std[-1] == pytest.approx(1.0, rel=0.2)  # the endpoint std is the configured noise
    assert std[0] == pytest.approx(1.0 / math.sqrt(25), rel=0.2)
    assert np.all(np.diff(std[::6]) > 0)


def test_intentions_name_agents_by_infrastructure_ids(truth):
    cfg = dataclasses.replace(CLEAN_INFRA, track_break_probability=0.05)
    infra = infrastructure_view(truth, cfg, np.random.default_rng(0))
    pred = intentions_from_truth(truth, 30, 25, 2, 0.5, np.random.default_rng(0), exclude={"car2"}, detections=infra)
    rows = infra.frame == 30
    expected = infra.sensor_id[rows][truth.ids[infra.agent[rows]] != "car2"]
    assert pred.agent_ids.tolist() == expected.tolist()
    assert all(s.startswith("2") for s in pred.agent_ids)


@pytest.mark.parametrize("kwargs,field", [({"frame": 100}, "frame"), ({"horizon_steps": 0}, "horizon_steps"),
                                          ({"step": 0}, "step"), ({"noise": -1.0}, "noise"),
                                          ({"exclude": "car1"}, "exclude")])
def test_intention_arguments_are_checked(truth, kwargs, field):
    args = dict(frame=10, horizon_steps=25, step=2, noise=0.0, rng=np.random.default_rng(0))
    args.update(kwargs)
    with pytest.raises(ConfigError, match=field):
        intentions_from_truth(truth, **args)
