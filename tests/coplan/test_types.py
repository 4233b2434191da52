import dataclasses

import numpy as np
import pytest

from coplan.config import FusionConfig, MapConfig, SampleConfig, TimeConfig
from coplan.errors import ConfigError, ShapeError
from coplan.geometry import wrap_angle
from coplan.types import (AgentTracks, MapData, PlanState, Prediction, Provenance, Scene, TrafficLights,
                          Trajectory)


def make_tracks(a=3, t=4, seed=0) -> AgentTracks:
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(a, t, 5))
    states[..., 2] = wrap_angle(states[..., 2])
    return AgentTracks(ids=np.array([str(i) for i in range(a)]), types=np.zeros(a, np.int8),
                       sub_types=np.zeros(a, np.int8), tags=np.full(a, 6, np.int8), sizes=np.ones((a, 3)),
                       states=states, z=np.zeros((a, t)), valid=np.ones((a, t), bool),
                       timestamps=np.arange(t) * 0.2 + 100.0)


def make_scene(a=3, t=4) -> Scene:
    tracks = make_tracks(a, t)
    return Scene(scene_id="s@30", city="PEK", vehicle=tracks, infrastructure=AgentTracks.empty(tracks.timestamps),
                 fused=tracks, provenance=np.full((a, t), Provenance.VEHICLE, np.int8),
                 infra_partner=np.full(a, -1, np.int32), ego_index=a - 1, map=MapData.empty(),
                 traffic_lights=TrafficLights.empty(t), target_indices=np.array([0], np.int32))


def test_wrap_angle_range_is_half_open():
    a = wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi, 0.5, -7.0]))
    assert np.all(a > -np.pi) and np.all(a <= np.pi)
    assert a[0] == pytest.approx(np.pi) and a[1] == pytest.approx(np.pi)


def test_agent_tracks_validate_accepts_good_tracks():
    tracks = make_tracks()
    assert tracks.validate() is tracks
    assert tracks.xy.shape == (3, 4, 2) and tracks.speed.shape == (3, 4)


def test_agent_tracks_validate_names_field_and_shape():
    tracks = make_tracks()
    bad = dataclasses.replace(tracks, states=tracks.states[:, :, :4])
    with pytest.raises(ShapeError, match=r"states dim 2 must be 5"):
        bad.validate()


def test_agent_tracks_validate_rejects_nan_with_index():
    tracks = make_tracks()
    states = tracks.states.copy()
    states[1, 2, 0] = np.nan
    with pytest.raises(ShapeError, match=r"states has 1 non-finite values, first at index \(1, 2, 0\)"):
        dataclasses.replace(tracks, states=states).validate()


def test_agent_tracks_validate_rejects_unknown_codes_and_duplicate_ids():
    tracks = make_tracks()
    with pytest.raises(ShapeError, match="outside Tag"):
        dataclasses.replace(tracks, tags=np.array([0, 1, 9], np.int8)).validate()
    with pytest.raises(ShapeError, match="unique"):
        dataclasses.replace(tracks, ids=np.array(["a", "a", "b"])).validate()


def test_agent_tracks_select_and_index_of():
    tracks = make_tracks()
    sub = tracks.select(np.array([2, 0]))
    assert list(sub.ids) == ["2", "0"] and sub.states.shape == (2, 4, 5)
    assert tracks.index_of("1") == 1
    with pytest.raises(KeyError, match="'x' not among 3"):
        tracks.index_of("x")


def test_scene_validate_checks_provenance_against_valid():
    scene = make_scene()
    scene.validate()
    prov = scene.provenance.copy()
    prov[0, 0] = Provenance.NONE
    with pytest.raises(ShapeError, match="provenance must be NONE exactly where"):
        dataclasses.replace(scene, provenance=prov).validate()


def test_scene_validate_future_pairs_and_ego_index():
    scene = make_scene()
    with pytest.raises(ShapeError, match="both be given"):
        dataclasses.replace(scene, future=np.zeros((3, 25, 2))).validate()
    with pytest.raises(ShapeError, match="ego_index 5 outside"):
        dataclasses.replace(scene, ego_index=5).validate()
    assert scene.ego.num_agents == 1 and scene.ego_state.shape == (5,)


@pytest.mark.parametrize("batch", [(), (4,)])
def test_prediction_validate_batch_shapes(batch):
    traj = np.zeros(batch + (2, 6, 25, 2))
    prob = np.full(batch + (2, 6), 1 / 6)
    pred = Prediction(trajectories=traj, probabilities=prob, agent_ids=np.array(["a", "b"]), dt=0.2)
    assert pred.validate().batch_shape == batch
    with pytest.raises(ShapeError, match="sum to 1"):
        Prediction(traj, prob * 2, np.array(["a", "b"]), 0.2).validate()


def test_trajectory_named_columns_checked():
    traj = Trajectory(states=np.zeros((25, len(PlanState))), dt=0.2, t0=1.0).validate()
    assert traj.column(PlanState.SPEED).shape == (25,)
    assert traj.times[0] == pytest.approx(1.2)
    from coplan.types import AgentState
    with pytest.raises(ShapeError, match="columns are PlanState"):
        traj.column(AgentState.VX)


def test_config_rejects_bad_values():
    with pytest.raises(ConfigError, match="whole multiple"):
        TimeConfig(dt=0.15)
    with pytest.raises(ConfigError, match="iou_threshold"):
        FusionConfig(iou_threshold=0.0)
    with pytest.raises(ConfigError, match="segment_points"):
        MapConfig(segment_points=1)
    with pytest.raises(ConfigError, match="history"):
        TimeConfig(first_current_frame=10)


def test_config_fingerprint_changes_with_any_field():
    base = SampleConfig()
    assert base.fingerprint() == SampleConfig().fingerprint()
    other = dataclasses.replace(base, map=MapConfig(crop_radius=100.0))
    assert other.fingerprint() != base.fingerprint()
    assert TimeConfig().stride == 2 and TimeConfig().history_s == pytest.approx(3.0)
