"""Stage 3 of coplan.plan (coplan.api.prediction): drafts, two-stage scoring and the deadline."""
import time

import numpy as np
import pytest

import coplan
from coplan.candidates import generate_candidates
from coplan.api.prediction import LatencyModel, default_predictor
from coplan.route import ego_route
from coplan.types import Prediction
from predictors.base import DraftPredictor



class Drafting:
    """Constant velocity whose draft is the full prediction moved 1 m sideways (a DraftPredictor);
    it records the candidates of each call."""

    num_modes, future_steps = 6, 25

    def __init__(self):
        self.cv = default_predictor()
        self.full_calls, self.draft_calls = [], []

    def predict(self, scene, ego_plans=None):
        self.full_calls.append(None if ego_plans is None else np.asarray(ego_plans).copy())
        return self.cv.predict(scene, ego_plans)

    def predict_draft(self, scene, ego_plans):
        self.draft_calls.append(np.asarray(ego_plans).copy())
        p = self.cv.predict(scene, ego_plans)
        return Prediction(p.trajectories + np.array([0.0, 1.0]), p.probabilities, p.agent_ids, p.dt, p.t0)


class Slow:
    """Constant velocity that sleeps ``per_candidate`` seconds per candidate (a stand-in for a costly model)."""

    num_modes, future_steps = 6, 25

    def __init__(self, per_candidate: float):
        self.cv, self.per_candidate, self.sizes = default_predictor(), per_candidate, []

    def predict(self, scene, ego_plans=None):
        n = 1 if ego_plans is None else len(ego_plans)
        self.sizes.append(n)
        time.sleep(self.per_candidate * n)
        return self.cv.predict(scene, ego_plans)


def test_a_drafting_predictor_ranks_on_the_draft_and_predicts_the_best_few_in_full(scene):
    predictor = Drafting()
    assert isinstance(predictor, DraftPredictor)
    result = coplan.plan(scene, predictor, coplan.PlanConfig(refined_candidates=3))
    info = result.prediction_info
    c = result.candidates.states.shape[0]
    assert len(predictor.draft_calls) == 1 and predictor.draft_calls[0].shape[0] == c
    assert 1 <= len(predictor.full_calls) <= 3 and all(len(x) <= 4 for x in predictor.full_calls)
    assert info.conditioned.all() and info.refined[result.chosen_index] and 3 <= info.refined.sum() <= 12
    full = default_predictor().predict(scene, result.candidates.states)
    shift = result.predictions.trajectories - full.trajectories
    np.testing.assert_allclose(shift[info.refined], 0.0, atol=1e-9)  # the best few: the full prediction
    np.testing.assert_allclose(shift[~info.refined][..., 1], 1.0)  # the others: the draft
    assert {"prediction", "scoring", "prediction_best"} <= set(result.timings)


def test_refined_candidates_zero_predicts_every_candidate_in_full(scene):
    predictor = Drafting()
    result = coplan.plan(scene, predictor, coplan.PlanConfig(refined_candidates=0))
    assert not predictor.draft_calls and len(predictor.full_calls) == 1
    assert result.prediction_info.refined.all()


def test_two_stage_scoring_conditions_the_prior_best_and_the_emergency_stop(scene):
    predictor = Slow(0.0)
    config = coplan.PlanConfig(conditioned_candidates=4)
    result = coplan.plan(scene, predictor, config)
    info = result.prediction_info
    assert predictor.sizes == [5] and info.conditioned.sum() == 5 and info.prior == "ConstantVelocity"
    prior = coplan.plan(scene, None, coplan.PlanConfig())
    emergency = generate_candidates(scene, ego_route(scene), config.lattice).emergency_index
    ranked = [i for i in np.lexsort((np.arange(len(prior.total)), -prior.total)) if i != emergency]
    assert set(np.flatnonzero(info.conditioned)) == set(ranked[:4]) | {emergency}  # the prior's 4 best + the stop
    assert info.conditioned[result.chosen_index]  # only a conditioned candidate can be chosen
    np.testing.assert_allclose(result.predictions.trajectories[~info.conditioned],
                               prior.predictions.trajectories[~info.conditioned])  # the others keep the prior


def test_the_deadline_conditions_fewer_candidates_then_only_the_prior(scene):
    slow = Slow(0.02)  # 20 ms per candidate
    first = coplan.plan(scene, slow, coplan.PlanConfig(deadline_ms=60_000))  # measured, fits
    c = first.candidates.states.shape[0]
    assert slow.sizes == [c] and first.prediction_info.degraded is None
    fewer = coplan.plan(scene, slow, coplan.PlanConfig(deadline_ms=200))
    n = slow.sizes[-1]
    assert 2 <= n < c and fewer.prediction_info.conditioned.sum() == n
    assert fewer.prediction_info.degraded.startswith("deadline") and "two-stage" in fewer.prediction_info.degraded
    calls = len(slow.sizes)
    alone = coplan.plan(scene, slow, coplan.PlanConfig(deadline_ms=20))
    assert len(slow.sizes) == calls  # the slow predictor was not called at all
    assert not alone.prediction_info.conditioned.any() and "prior" in alone.prediction_info.degraded


def test_latency_model_fits_a_fixed_cost_and_a_cost_per_candidate():
    model = LatencyModel()
    assert model.estimate(10) is None
    model.observe(10, 0.12)
    assert model.estimate(20) == pytest.approx(0.24)  # one size seen: proportional
    for n in (5, 40, 10, 80, 20):
        model.observe(n, 0.02 + 0.01 * n)
    assert model.estimate(100) == pytest.approx(1.02, rel=0.05)
