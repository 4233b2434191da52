"""coplan.plan / coplan.predict_conditioned on real (fixture) scenes."""
import dataclasses
from pathlib import Path

import numpy as np
import pytest

import coplan
from coplan.data import TFDDataset, build_samples, segment_map
from coplan.errors import ConfigError, RouteError, ShapeError
from coplan.types import AgentState, PlanResult, Prediction

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "tfd_mini"


@pytest.fixture(scope="module")
def scene():
    ds = TFDDataset(FIXTURE)
    fragment = ds.load("10001", "train")
    return build_samples(fragment, segment_map(ds.hdmap(fragment.intersect_id))).sample(10).scene


@pytest.mark.parametrize("refine", ["none", "osqp", "casadi"])
def test_plan_returns_a_validated_result(scene, refine):
    result = coplan.plan(scene, config=coplan.PlanConfig(refine=refine))
    assert isinstance(result, PlanResult)
    c = result.candidates.states.shape[0]
    assert result.predictions.trajectories.shape[:2] == (c, scene.fused.num_agents - 1)
    assert result.scores.shape == (c, len(result.metric_names)) and result.total.shape == (c,)
    assert result.total[result.chosen_index] == pytest.approx(result.total.max())
    assert result.solver.solver == refine
    assert result.solver.fallback_reason is None
    assert {"route", "candidates", "prediction", "scoring", "refinement", "total"} <= set(result.timings)
    # The plan starts where the ego is.
    speed = np.hypot(*scene.ego_state[AgentState.VX:AgentState.VY + 1])
    assert np.linalg.norm(result.trajectory.xy[0] - scene.ego_state[:2]) <= 0.2 * speed + 0.5


def test_deadline_skips_refinement_and_says_so(scene):
    result = coplan.plan(scene, config=coplan.PlanConfig(deadline_ms=1e-3))
    assert result.solver.fallback_reason.startswith("deadline")
    np.testing.assert_array_equal(result.trajectory.states, result.candidates.states[result.chosen_index])


def test_predict_conditioned_batches_candidates(scene):
    plans = np.repeat(coplan.plan(scene, config=coplan.PlanConfig(refine="none")).candidates.states[:4], 1, axis=0)
    pred = coplan.predict_conditioned(scene, plans)
    assert pred.batch_shape == (4,) and pred.trajectories.shape[1] == scene.fused.num_agents - 1


class NaNPredictor:
    num_modes, future_steps = 1, 25

    def predict(self, scene, ego_plans=None):
        c, a = ego_plans.shape[0], scene.fused.num_agents - 1
        return Prediction(trajectories=np.full((c, a, 1, 25, 2), np.nan), probabilities=np.ones((c, a, 1)),
                          agent_ids=scene.fused.ids[:a], dt=0.2)


def test_nan_predictions_are_rejected(scene):
    with pytest.raises(ShapeError, match="non-finite"):
        coplan.plan(scene, predictor=NaNPredictor())


def test_ego_off_the_map_is_a_route_error(scene):
    states = scene.fused.states.copy()
    states[scene.ego_index, :, :2] += 5000.0
    far = dataclasses.replace(scene, fused=dataclasses.replace(scene.fused, states=states))
    with pytest.raises(RouteError):
        coplan.plan(far)


def test_bad_plan_config_is_rejected():
    with pytest.raises(ConfigError, match="refine must be one of"):
        coplan.PlanConfig(refine="gurobi")
