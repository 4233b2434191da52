"""predictors.oracle.GroundTruthFuture: the scene's true future as a one-mode prediction."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from coplan.errors import ConfigError, ShapeError
from predictors.base import Predictor, predicted_agents
from predictors.oracle import GroundTruthFuture



def test_the_oracle_returns_the_true_future_with_probability_one(scene):
    oracle = GroundTruthFuture()
    assert isinstance(oracle, Predictor)
    pred = oracle.predict(scene)
    rows = predicted_agents(scene)
    assert pred.trajectories.shape == (rows.size, 1, 25, 2) and np.all(pred.probabilities == 1.0)
    assert list(pred.agent_ids) == list(scene.fused.ids[rows])
    valid = scene.future_valid[rows]
    assert valid.any()
    np.testing.assert_array_equal(pred.trajectories[:, 0][valid], scene.future[rows][valid])
    batched = oracle.predict(scene, np.zeros((3, 25, 6)))
    assert batched.batch_shape == (3,)
    np.testing.assert_array_equal(batched.trajectories[2], pred.trajectories)


def test_missing_truth_holds_the_last_position_or_extrapolates(scene):
    rows = predicted_agents(scene)
    valid = scene.future_valid.copy()
    a, b = rows[0], rows[1]
    valid[a, 10:] = False  # the truth ends after step 10: the last true position is held
    valid[b] = False  # no truth at all: constant velocity from the current state
    future = scene.future.copy()
    future[a, 3] = [1e6, 1e6]  # an invalid step's value is never used
    valid[a, 3] = False
    pred = GroundTruthFuture().predict(dataclasses.replace(scene, future=future, future_valid=valid))
    traj = pred.trajectories[:, 0]
    np.testing.assert_array_equal(traj[0, 10:], np.repeat(scene.future[a, 9][None], 15, axis=0))
    np.testing.assert_array_equal(traj[0, 3], scene.future[a, 2])
    v = scene.fused.states[b, -1, 3:5]
    steps = np.diff(traj[1], axis=0)
    np.testing.assert_allclose(steps, np.broadcast_to(v * scene.dt, steps.shape), atol=1e-9)


def test_a_scene_without_truth_is_refused(scene):
    with pytest.raises(ConfigError, match="ground_truth_future"):
        GroundTruthFuture().predict(dataclasses.replace(scene, future=None, future_valid=None))
    with pytest.raises(ShapeError, match="future steps"):
        GroundTruthFuture(future_steps=30).predict(scene)
    with pytest.raises(ConfigError, match="future_steps"):
        GroundTruthFuture(future_steps=0)
