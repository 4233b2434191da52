"""The predict-then-plan API: ``coplan.plan`` and ``coplan.predict_conditioned``.

    import coplan
    result = coplan.plan(scene)                       # constant-velocity predictor, OSQP refinement
    result = coplan.plan(scene, predictor=my_predictor, config=coplan.PlanConfig(refine="casadi"))
    result.trajectory          # Trajectory [25,6] the refined plan (PlanState columns)
    result.predictions         # Prediction [C,A,K,25,2]: the others' futures under each candidate
    result.scores, result.metric_names, result.total, result.solver, result.timings

The stages, each timed in ``PlanResult.timings``:

1. ``route``: the ego's route through the lane graph (``coplan.route.ego_route``);
2. ``candidates``: the quintic/quartic Frenet lattice (``coplan.candidates.generate_candidates``);
3. ``prediction``: one batched predictor call conditioned on every candidate;
4. ``scoring``: gates x weighted average (``planners.scoring``);
5. ``refinement``: OSQP QP or CasADi NLP of the best candidate against its predicted
   agents (``planners.refine_qp`` / ``planners.refine_nlp``); a failed solve keeps the
   candidate and says why in ``PlanResult.solver.fallback_reason``.

This module is the only place (with ``coplan.cli``) where the core, ``predictors`` and
``planners`` meet.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from coplan.candidates import LatticeConfig, generate_candidates
from coplan.errors import ConfigError, ShapeError
from coplan.route import ego_route
from coplan.types import AgentState, PlanResult, PlanState, Prediction, Scene, SolverInfo, Trajectory
from planners.refine_nlp import NLPConfig, NLPRefiner
from planners.refine_qp import QPRefiner, RefineConfig, RefineProblem, obstacles_from_prediction
from planners.scoring import ScoringConfig, score_candidates
from predictors.base import Predictor

REFINERS = ("osqp", "casadi", "none")


@dataclass(frozen=True)
class PlanConfig:
    """Everything ``plan`` needs, with units.

    lattice:        candidate lattice (terminal offsets x speeds x horizons, limits)
    scoring:        gate thresholds and metric weights
    refine:         "osqp" (QP, warm-started), "casadi" (kinematic-bicycle NLP) or "none"
    refine_config:  the QP's weights, tolerances and limits (``refine="osqp"``)
    nlp_config:     the NLP's weights, tolerances and limits (``refine="casadi"``)
    route_lookahead: [m] route length ahead of the ego
    obstacle_top_k: modes per predicted agent handed to the refiner as obstacles
    deadline_ms:    anytime mode: when the budget is spent before refinement, the best
                    scored candidate is returned unrefined and ``solver.fallback_reason`` says so
    """

    lattice: LatticeConfig = field(default_factory=LatticeConfig)
    scoring: ScoringConfig = field(default_factory=ScoringConfig)
    refine: str = "osqp"
    refine_config: RefineConfig = field(default_factory=RefineConfig)
    nlp_config: NLPConfig = field(default_factory=NLPConfig)
    route_lookahead: float = 100.0  # [m]
    obstacle_top_k: int = 2
    deadline_ms: float | None = None  # [ms]

    def __post_init__(self):
        if self.refine not in REFINERS:
            raise ConfigError(f"PlanConfig.refine must be one of {REFINERS}, got {self.refine!r}")
        if self.deadline_ms is not None and self.deadline_ms <= 0:
            raise ConfigError(f"PlanConfig.deadline_ms must be positive, got {self.deadline_ms}")
        if self.obstacle_top_k < 1:
            raise ConfigError(f"PlanConfig.obstacle_top_k must be >= 1, got {self.obstacle_top_k}")


# One refiner per (kind, config) per process, so warm starts carry across calls.
_REFINER_CACHE: dict[tuple, object] = {}


def _refiner(config: PlanConfig):
    key = (config.refine, config.refine_config if config.refine == "osqp" else config.nlp_config)
    if key not in _REFINER_CACHE:
        _REFINER_CACHE[key] = QPRefiner(key[1]) if config.refine == "osqp" else NLPRefiner(key[1])
    return _REFINER_CACHE[key]


def default_predictor() -> Predictor:
    """The predictor ``plan`` uses when none is given: constant velocity with 6 modes."""
    from predictors.baselines import ConstantVelocity

    return ConstantVelocity(num_modes=6)


def predict_conditioned(scene: Scene, plans: Trajectory | np.ndarray, predictor: Predictor | None = None) -> Prediction:
    """The others' futures conditioned on each ego plan: ``Prediction`` [C,A,K,F,2].

    ``plans`` is a Trajectory with states [C,F,k] (or a bare array); all C are predicted in
    one batched call. NaN predictions are rejected with ``ShapeError``.
    """
    predictor = predictor or default_predictor()
    states = plans.states if isinstance(plans, Trajectory) else np.asarray(plans, dtype=np.float64)
    if states.ndim != 3:
        raise ShapeError(f"plans must be [C,F,k], got shape {states.shape}")
    prediction = predictor.predict(scene, states)
    if prediction.batch_shape != (states.shape[0],):
        raise ShapeError(f"the predictor returned batch {prediction.batch_shape} for {states.shape[0]} plans")
    return prediction.validate("predict_conditioned")


def _current_plan_state(scene: Scene) -> np.ndarray:
    """[6] the ego's current state in ``PlanState`` columns (accel from the last two steps)."""
    ego = scene.fused
    e, s = scene.ego_index, scene.ego_state
    v = s[AgentState.VX:AgentState.VY + 1]
    speed = float(np.hypot(*v))
    accel = 0.0
    if ego.valid[e, -2]:
        prev = ego.states[e, -2, AgentState.VX:AgentState.VY + 1]
        accel = (speed - float(np.hypot(*prev))) / scene.dt
    out = np.zeros(len(PlanState))
    out[PlanState.X], out[PlanState.Y] = s[AgentState.X], s[AgentState.Y]
    out[PlanState.HEADING], out[PlanState.SPEED], out[PlanState.ACCEL] = s[AgentState.HEADING], speed, accel
    return out


def plan(scene: Scene, predictor: Predictor | None = None, config: PlanConfig = PlanConfig(), *,
         goal_xy: np.ndarray | None = None) -> PlanResult:
    """Plan the ego's next 5 s in ``scene`` (see the module docstring for the stages).

    Args:
        scene: the current scene (global frame), e.g. a ``Sample.scene`` or a simulator step.
        predictor: any ``predictors.base.Predictor``; default constant velocity (6 modes).
        config: ``PlanConfig``.
        goal_xy: [2] a point to route towards (chooses the branch at forks); default: keep
            the lane, straight ahead where it can.
    Returns:
        ``PlanResult`` (validated). No feasible candidate: the emergency stop is chosen and
        ``solver.fallback_reason`` says so.
    Raises:
        RouteError: the ego is off the map or has no route.
        ShapeError: a malformed scene or NaN predictions.
    """
    t_start = time.perf_counter()
    deadline = None if config.deadline_ms is None else t_start + config.deadline_ms / 1000.0
    timings: dict[str, float] = {}

    def lap(name: str, since: float) -> float:
        now = time.perf_counter()
        timings[name] = now - since
        return now

    scene.validate()
    t = lap("validate", t_start)
    route = ego_route(scene, goal_xy=goal_xy, lookahead=config.route_lookahead)
    t = lap("route", t)
    candidates = generate_candidates(scene, route, config.lattice)
    t = lap("candidates", t)
    prediction = predict_conditioned(scene, candidates.trajectory, predictor)
    t = lap("prediction", t)
    table = score_candidates(candidates, scene, route, prediction, config.scoring)
    t = lap("scoring", t)
    best = int(table.best_index)
    states = candidates.trajectory.states
    reference = Trajectory(states=states[best], dt=candidates.trajectory.dt, t0=candidates.trajectory.t0)

    if table.fallback_reason is not None:
        solver = SolverInfo(solver="none", status="not_run", converged=False, fallback_reason=table.fallback_reason)
        trajectory = reference
    elif config.refine == "none":
        solver = SolverInfo(solver="none", status="not_run", converged=True)
        trajectory = reference
    elif deadline is not None and time.perf_counter() > deadline:
        solver = SolverInfo(solver=config.refine, status="not_run", converged=False,
                            fallback_reason=f"deadline of {config.deadline_ms:g} ms reached before refinement")
        trajectory = reference
    else:
        trajectory, solver = _refine(scene, route, reference, prediction, best, config)
    lap("refinement", t)
    timings["total"] = time.perf_counter() - t_start
    result = PlanResult(trajectory=trajectory, candidates=candidates.trajectory, predictions=prediction,
                        scores=table.table, metric_names=tuple(table.metric_names), total=table.total,
                        chosen_index=best, solver=solver, timings=timings)
    return result.validate()


def _refine(scene: Scene, route, reference: Trajectory, prediction: Prediction, best: int,
            config: PlanConfig) -> tuple[Trajectory, SolverInfo]:
    """Refine ``reference`` against the predicted agents of its own candidate."""
    rows = np.array([scene.fused.index_of(i) if i in set(scene.fused.ids) else -1 for i in prediction.agent_ids])
    sizes = np.where(rows[:, None] >= 0, scene.fused.sizes[np.maximum(rows, 0), :2], np.array([4.5, 1.9]))
    centres, radii, weights = obstacles_from_prediction(prediction.trajectories[best], prediction.probabilities[best],
                                                        sizes, top_k=config.obstacle_top_k)
    s_ref = route.frenet.project(reference.xy)[0]
    left, right = route.width_at(s_ref)
    problem = RefineProblem.create(
        reference, _current_plan_state(scene), frame=route.frenet, left=left, right=right,
        obstacles=centres, obstacle_radii=radii, obstacle_weights=weights, stop_s=route.stop_s,
        accel_min=-config.lattice.max_decel, accel_max=config.lattice.max_accel)
    return _refiner(config).refine(problem)


__all__ = ["PlanConfig", "plan", "predict_conditioned", "default_predictor"]
