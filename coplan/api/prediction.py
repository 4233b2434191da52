"""Stage 3 of ``coplan.plan``: predicting the others under the candidates, within the time there is.

Which candidates the predictor is conditioned on, in this order of cost:

* **every candidate** (the default): one batched ``predict(scene, candidates)``;
* **drafted, then the best in full**: a ``predictors.base.DraftPredictor`` (Co-MTP) drafts every
  candidate (its decoder's initial regression, without the refinement CNN); after scoring, the
  ``PlanConfig.refined_candidates`` best are predicted again in full and everything is scored
  again, until the best candidate has its full prediction (at most ``MAX_ROUNDS`` rounds);
* **two-stage** (``PlanConfig.conditioned_candidates = M``, for large lattices): every candidate
  is first scored on the prior (``default_predictor``, constant velocity); the predictor is
  conditioned on the M best by that score plus the emergency stop, and only those can be chosen;
  the others keep the prior's prediction in ``PlanResult.predictions``;
* **the prior alone**: constant velocity for every candidate.

With ``PlanConfig.deadline_ms`` the whole call has a budget. Before predicting, the stage
estimates what the predictor will take for n candidates from its past calls in this process
(``LatencyModel``: a fixed cost plus a cost per candidate) and degrades in a fixed order when
the conditioned prediction would not fit: (1) fewer conditioned candidates (two-stage with a
smaller M), (2) then the prior alone. ``PredictionInfo.degraded`` (in ``PlanResult.prediction_info``)
says which step it took and why. A predictor not seen before has no estimate: its first call runs
as configured (and is measured).
"""
from __future__ import annotations

import time
import weakref
from dataclasses import dataclass

import numpy as np

from coplan.candidates import CandidateSet
from coplan.errors import ShapeError
from coplan.api.config import PlanConfig
from coplan.route import Route
from coplan.api.sight import VehicleSight
from coplan.types import Prediction, PredictionInfo, Scene, Trajectory
from planners.safety import SafetyGates
from planners.scoring import ScoreTable, candidate_safety, score_candidates
from predictors.base import DraftPredictor, Predictor
from predictors.baselines import ConstantVelocity

MAX_ROUNDS = 3  # full predictions of the best candidates before the drafted choice is accepted
RESERVE_S = 0.010  # [s] kept free of the deadline for scoring and refinement when nothing was measured yet


def layer_gates(candidates: CandidateSet, scene: Scene, route: Route, config: PlanConfig) -> SafetyGates:
    """The safety layer's gates of ``candidates`` under ``config.safety``, sighted with ``config.sensor``
    (``planners.scoring.candidate_safety`` with ``VehicleSight``)."""
    return candidate_safety(candidates, scene, route, config.scoring, config.safety, sight=VehicleSight(config.sensor))


def default_predictor() -> Predictor:
    """The predictor ``plan`` uses when none is given, and the prior of two-stage scoring: constant
    velocity with 6 modes."""
    return ConstantVelocity(num_modes=6)


def predict_conditioned(scene: Scene, plans: Trajectory | np.ndarray, predictor: Predictor | None = None, *,
                        draft: bool = False) -> Prediction:
    """The others' futures conditioned on each ego plan: ``Prediction`` [C,A,K,F,2].

    ``plans`` is a Trajectory with states [C,F,k] (or a bare array); all C are predicted in
    one batched call (``draft``: the ``DraftPredictor``'s cheaper draft). NaN predictions are
    rejected with ``ShapeError``.
    """
    predictor = predictor or default_predictor()
    states = plans.states if isinstance(plans, Trajectory) else np.asarray(plans, dtype=np.float64)
    if states.ndim != 3:
        raise ShapeError(f"plans must be [C,F,k], got shape {states.shape}")
    prediction = predictor.predict_draft(scene, states) if draft else predictor.predict(scene, states)
    if not isinstance(prediction, Prediction):
        raise ShapeError(f"the predictor must return a coplan.types.Prediction, got {type(prediction).__name__}")
    if prediction.batch_shape != (states.shape[0],):
        raise ShapeError(f"the predictor returned batch {prediction.batch_shape} for {states.shape[0]} plans")
    return prediction.validate("predict_conditioned")


# ------------------------------------------------------------------ latency estimates
class LatencyModel:
    """Seconds a predictor takes for n candidates, ``fixed + per_candidate * n``, from its past calls.

    Each call updates an exponential moving average of (n, seconds) and of their products, and the
    line through them is refitted (least squares over the averaged moments); one call sized n gives
    the estimate seconds * n / n-ish until calls of other sizes arrive.
    """

    def __init__(self, decay: float = 0.3):
        self.decay = decay
        self.moments: np.ndarray | None = None  # averages of 1, n, s, n*n, n*s

    def observe(self, n: int, seconds: float) -> None:
        m = np.array([1.0, n, seconds, n * n, n * seconds])
        self.moments = m if self.moments is None else (1 - self.decay) * self.moments + self.decay * m

    def estimate(self, n: int) -> float | None:
        """[s] for n candidates, or None before any call."""
        if self.moments is None:
            return None
        w, mn, ms, mnn, mns = self.moments
        var = mnn / w - (mn / w) ** 2
        if var <= 1e-9 * max(1.0, mnn):  # one size seen: proportional to n, as the cost mostly is
            return ms / w * n / max(mn / w, 1.0)
        slope = max((mns / w - mn / w * ms / w) / var, 0.0)
        return max(ms / w - slope * mn / w, 0.0) + slope * n


_LATENCY: "weakref.WeakKeyDictionary[object, dict[str, LatencyModel]]" = weakref.WeakKeyDictionary()


def _latency(predictor: Predictor, kind: str) -> LatencyModel:
    try:
        models = _LATENCY.setdefault(predictor, {})
    except TypeError:  # not weak-referenceable: estimates of a fresh model each call
        models = {}
    return models.setdefault(kind, LatencyModel())


def _timed(predictor: Predictor, kind: str, scene: Scene, plans: Trajectory, draft: bool = False) -> Prediction:
    t = time.perf_counter()
    out = predict_conditioned(scene, plans, predictor, draft=draft)
    _latency(predictor, kind).observe(plans.states.shape[0], time.perf_counter() - t)
    return out


# ------------------------------------------------------------------ the stage
@dataclass
class PredictionStage:
    """What stage 3 (and its scoring) produced: the prediction [C,...], the score table, how, and the
    safety layer's gates of the candidates."""

    prediction: Prediction
    table: ScoreTable
    info: PredictionInfo
    gates: SafetyGates


def _subset(traj: Trajectory, rows: np.ndarray) -> Trajectory:
    return Trajectory(states=traj.states[rows], dt=traj.dt, t0=traj.t0, columns=traj.columns)


def _merge(base: Prediction, rows: np.ndarray, part: Prediction) -> Prediction:
    """``base`` [C,...] with ``rows`` replaced by ``part`` [len(rows),...] (the same agents)."""
    if not np.array_equal(np.asarray(base.agent_ids), np.asarray(part.agent_ids)):
        raise ShapeError("predictions of one scene name different agents; cannot merge them")
    traj, prob = np.array(base.trajectories, copy=True), np.array(base.probabilities, copy=True)
    traj[rows], prob[rows] = part.trajectories, part.probabilities
    return Prediction(trajectories=traj, probabilities=prob, agent_ids=base.agent_ids, dt=base.dt, t0=base.t0)


def predict_and_score(scene: Scene, route: Route, candidates: CandidateSet, predictor: Predictor | None,
                      config: PlanConfig, *, deadline_at: float | None = None, lap=None,
                      gates: SafetyGates | None = None) -> PredictionStage:
    """Stages 3 and 4: the conditioned prediction (as the module docstring says) and the score table.

    Args:
        deadline_at: ``time.perf_counter()`` value by which the whole ``plan`` call should end (None:
            no deadline).
        lap: ``(stage name, since) -> now`` timer of the caller (timings of "prediction", "scoring",
            and, when drafting, "prediction_best" / "rescoring").
        gates: the safety layer's gates of ``candidates`` (``planners.scoring.candidate_safety``); None:
            computed here from ``config.safety`` (timed as "safety").
    """
    lap = lap or (lambda name, since: time.perf_counter())
    if gates is None:
        t = time.perf_counter()
        gates = layer_gates(candidates, scene, route, config)
        lap("safety", t)
    traj, c = candidates.trajectory, candidates.num_candidates
    predictor = predictor or default_predictor()
    emergency = candidates.emergency_index
    is_prior = isinstance(predictor, ConstantVelocity)  # already the cheapest: nothing to stage or degrade
    drafting = isinstance(predictor, DraftPredictor) and config.refined_candidates > 0
    kind = "draft" if drafting else "full"
    m = c if config.conditioned_candidates is None or is_prior else min(c, config.conditioned_candidates + 1)
    degraded = None
    if deadline_at is not None and not is_prior:
        left = deadline_at - time.perf_counter() - RESERVE_S
        model, best_model = _latency(predictor, kind), _latency(predictor, "full")

        def cost_of(n: int) -> float | None:  # conditioning n candidates (+ the best few in full, when drafting)
            est = model.estimate(n)
            if est is not None and drafting:
                est += best_model.estimate(min(n, config.refined_candidates)) or 0.0
            return est

        cost = cost_of(m)
        if cost is not None and cost > left:
            fits = [n for n in range(min(m, c) - 1, 1, -1) if (cost_of(n) or 0.0) <= left]
            if fits:
                degraded = (f"deadline: conditioning {m} candidates would take ~{1000 * cost:.0f} ms with "
                            f"{1000 * max(left, 0.0):.0f} ms left; conditioned {fits[0]} (two-stage)")
                m = fits[0]
            else:
                degraded = (f"deadline: conditioning would take ~{1000 * cost:.0f} ms (~"
                            f"{1000 * (cost_of(2) or 0.0):.0f} ms for 2 candidates) with "
                            f"{1000 * max(left, 0.0):.0f} ms left; planned on the constant-velocity prior")
                m = 0
    t = time.perf_counter()
    prior_rows = np.zeros(c, dtype=bool)
    if m >= c:  # every candidate conditioned
        prediction = _timed(predictor, kind, scene, traj, draft=drafting)
        t = lap("prediction", t)
    else:  # two-stage (or the prior alone, m = 0): rank everyone on the prior first
        prediction = predict_conditioned(scene, traj, default_predictor())
        if m == 0:
            prior_rows[:] = True
        else:
            first = score_candidates(candidates, scene, route, prediction, config.scoring, validated=True,
                                     safety=gates)
            order = [int(i) for i in np.lexsort((np.arange(c), -first.total)) if i != emergency]
            rows = np.sort(np.array(order[:m - 1] + [emergency]))  # the M best by the prior, and the emergency stop
            prediction = _merge(prediction, rows, _timed(predictor, kind, scene, _subset(traj, rows), draft=drafting))
            prior_rows[:] = True
            prior_rows[rows] = False
        t = lap("prediction", t)
    eligible = ~prior_rows if prior_rows.any() and not prior_rows.all() else None
    table = score_candidates(candidates, scene, route, prediction, config.scoring, validated=True, eligible=eligible,
                             safety=gates)
    t = lap("scoring", t)
    refined = np.zeros(c, dtype=bool) if drafting else ~prior_rows
    refined[prior_rows] = False
    if drafting and not prior_rows.all():
        for _ in range(MAX_ROUNDS):
            ranked = [int(i) for i in np.lexsort((np.arange(c), -table.total)) if not prior_rows[i]]
            todo = [i for i in ranked[:config.refined_candidates] if not refined[i]]
            if table.best_index not in todo and not refined[table.best_index] and not prior_rows[table.best_index]:
                todo.append(int(table.best_index))
            if not todo:
                break
            todo = np.sort(np.array(todo))
            prediction = _merge(prediction, todo, _timed(predictor, "full", scene, _subset(traj, todo)))
            refined[todo] = True
            table = score_candidates(candidates, scene, route, prediction, config.scoring, validated=True,
                                     eligible=eligible, safety=gates)
            if refined[table.best_index] or prior_rows[table.best_index]:
                break
        t = lap("prediction_best", t)
    info = PredictionInfo(conditioned=~prior_rows, refined=refined,
                          prior=type(default_predictor()).__name__ if prior_rows.any() else None, degraded=degraded)
    return PredictionStage(prediction, table, info, gates)
