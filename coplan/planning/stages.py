"""The stages of ``coplan.plan``, numbered as they run, each timed in ``PlanResult.timings`` [s].

0. ``validate``: the scene check at entry;
1. ``route``: the ego's route through the lane graph (``coplan.route.ego_route``);
2. ``candidates``: the quintic/quartic Frenet lattice (``coplan.candidates.generate_candidates``);
3. ``prediction``: the others under the candidates, in one batched predictor call (drafted then the
   best few in full, two-stage, or degraded to the deadline: ``coplan.planning.prediction``);
4. ``scoring``: gates x weighted average (``planners.scoring``);
5. ``refinement``: OSQP QP or CasADi NLP of the best candidate against its predicted agents
   (``refine_problem`` -> ``refiner_for(config).refine``), given the lattice's own Frenet
   coordinates of the candidate (no re-projection); ``skip_reason`` says when it does not run.

``run_stages`` runs 0-4; ``coplan.planning.plan`` and ``plan_differentiable`` run stage 5 their
own way and close with ``assemble_result``.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from coplan.candidates import CandidateSet, generate_candidates
from coplan.errors import ConfigError, ShapeError
from coplan.planning.config import PlanConfig
from coplan.planning.prediction import predict_and_score
from coplan.route import Route, ego_route
from coplan.types import AgentState, PlanResult, PlanState, Prediction, PredictionInfo, Scene, SolverInfo, Trajectory
from planners.refine.casadi import NLPRefiner
from planners.refine.osqp import QPRefiner
from planners.refine.problem import RefineProblem, obstacles_from_prediction, select_obstacle_modes
from planners.scoring import ScoreTable, score_candidates
from predictors.base import Predictor

# One refiner per (kind, config) per process, so warm starts carry across calls.
_REFINERS: dict[tuple, object] = {}


def refiner_for(config: PlanConfig, kind: str | None = None):
    """The refiner of ``config`` (``kind``: "osqp", "casadi" or "osqp-differentiable"), one per
    (kind, refiner config) per process, so that warm starts carry across calls."""
    kind = config.refine if kind is None else kind
    if kind == "osqp-differentiable":  # the KKT backward needs the polished (exact) active set
        key = (kind, dataclasses.replace(config.refine_config, polish=True))
    else:
        key = (kind, config.refine_config if kind == "osqp" else config.nlp_config)
    if key not in _REFINERS:
        _REFINERS[key] = NLPRefiner(key[1]) if kind == "casadi" else QPRefiner(key[1])
    return _REFINERS[key]


def reset_refiners() -> None:
    """Forget this process's refiners (``refiner_for``): their solver workspaces, adapted step sizes
    and warm starts. The next plan builds fresh ones, so it no longer depends on the plans made
    before it (each closed-loop benchmark episode starts so: its result depends on its own plans)."""
    _REFINERS.clear()


def current_plan_state(scene: Scene) -> np.ndarray:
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


@dataclass
class Stages:
    """What stages 0-4 produced: the route, the candidates, their prediction and score table, the
    best candidate (``best``, its ``reference`` trajectory), the timings so far and the start time."""

    route: Route
    candidates: CandidateSet
    prediction: Prediction
    table: ScoreTable
    best: int
    reference: Trajectory
    timings: dict[str, float]
    t_start: float
    info: PredictionInfo | None = None


def run_stages(scene: Scene, predictor: Predictor | None, config: PlanConfig, goal_xy,
                 predict: Callable[[Scene, Trajectory], Prediction] | None = None) -> Stages:
    """Stages 0-4 (validate, route, candidates, prediction, scoring), each timed.

    ``predict``: ``(scene, candidates) -> Prediction`` instead of ``predict_conditioned`` with
    ``predictor`` (the differentiable path passes its torch predictor's detached output).
    """
    if not isinstance(scene, Scene):
        raise ShapeError(f"plan expects a coplan.types.Scene, got {type(scene).__name__}")
    if not isinstance(config, PlanConfig):
        raise ConfigError(f"config must be a PlanConfig, got {type(config).__name__}")
    t_start = time.perf_counter()
    timings: dict[str, float] = {}

    def lap(name: str, since: float) -> float:
        now = time.perf_counter()
        timings[name] = now - since
        return now

    # 0. validate
    scene.validate()
    t = lap("validate", t_start)
    # 1. route
    route = ego_route(scene, goal_xy=goal_xy, lookahead=config.route_lookahead)
    t = lap("route", t)
    # 2. candidates
    candidates = generate_candidates(scene, route, config.lattice)
    t = lap("candidates", t)
    info = None
    if predict is None:
        # 3. prediction and 4. scoring (drafted, two-stage or degraded to the deadline: prediction.py)
        deadline_at = None if config.deadline_ms is None else t_start + config.deadline_ms / 1000.0
        staged = predict_and_score(scene, route, candidates, predictor, config, deadline_at=deadline_at, lap=lap)
        prediction, table, info = staged.prediction, staged.table, staged.info
    else:
        # 3. prediction
        prediction = predict(scene, candidates.trajectory)
        t = lap("prediction", t)
        # 4. scoring; the prediction was validated (finite) right above: scoring skips its own NaN scan
        table = score_candidates(candidates, scene, route, prediction, config.scoring, validated=True)
        lap("scoring", t)
    best = int(table.best_index)
    traj = candidates.trajectory
    reference = Trajectory(states=traj.states[best], dt=traj.dt, t0=traj.t0, columns=traj.columns)
    return Stages(route, candidates, prediction, table, best, reference, timings, t_start, info)


def skip_reason(stages: Stages, config: PlanConfig) -> SolverInfo | None:
    """Why refinement does not run (emergency fallback, ``refine="none"``, deadline), or None."""
    if stages.table.fallback_reason is not None:
        return SolverInfo(solver="none", status="not_run", converged=False,
                          fallback_reason=stages.table.fallback_reason)
    if config.refine == "none":
        return SolverInfo(solver="none", status="not_run", converged=True)
    if config.deadline_ms is not None and time.perf_counter() > stages.t_start + config.deadline_ms / 1000.0:
        return SolverInfo(solver=config.refine, status="not_run", converged=False,
                          fallback_reason=f"deadline of {config.deadline_ms:g} ms reached before refinement")
    return None


def agent_sizes(scene: Scene, agent_ids: np.ndarray) -> np.ndarray:
    """[A,2] length, width [m] of the predicted agents (matched by id; unknown ids 4.5 x 1.9 m)."""
    lookup = {str(i): n for n, i in enumerate(scene.fused.ids.tolist())}
    rows = np.array([lookup.get(str(i), -1) for i in np.asarray(agent_ids).tolist()], dtype=np.int64)
    sizes = scene.fused.sizes[np.maximum(rows, 0), :2] if rows.size else np.zeros((0, 2))
    return np.where(rows[:, None] >= 0, sizes, np.array([4.5, 1.9]))


def refine_problem(scene: Scene, stages: Stages, config: PlanConfig) -> RefineProblem:
    """The refinement problem of the chosen candidate against its own predicted agents (route frame)."""
    best, cands, pred, route = stages.best, stages.candidates, stages.prediction, stages.route
    centres, radii, weights = obstacles_from_prediction(
        pred.trajectories[best], pred.probabilities[best], agent_sizes(scene, pred.agent_ids),
        top_k=config.obstacle_top_k, min_probability=config.obstacle_min_probability)
    # the modes the scorer's oriented-box check found the candidate never touches (one row per
    # (agent, mode), in obstacles_from_prediction's order): the QP keeps at least the candidate's
    # distance to them instead of their conservative circle's
    agent, mode = select_obstacle_modes(pred.probabilities[best], top_k=config.obstacle_top_k,
                                        min_probability=config.obstacle_min_probability)
    collides = np.ones(pred.probabilities.shape[1:], dtype=bool)  # [A,K]; the scorer drops the ego's own id
    scored = np.flatnonzero(np.asarray(pred.agent_ids).astype(str) != str(scene.fused.ids[scene.ego_index]))
    if stages.table.collisions.collides.shape[1] == scored.size:
        collides[scored] = stages.table.collisions.collides[best]
    # the lattice's own Frenet coordinates: row 0 the start, rows 1..F the candidate (no re-projection)
    frenet = np.empty((cands.s.shape[1] + 1, 2))
    frenet[0] = cands.start.s, cands.start.d
    frenet[1:, 0], frenet[1:, 1] = cands.s[best], cands.d[best]
    left, right = route.width_at(frenet[1:, 0])
    # the corridor of the ego's CENTRE: its box stays inside the lane (the scorer's drivable-area
    # tolerance is for the candidates, not room for the refinement to use up), and the corridor is
    # never tighter than the candidate itself (which passed the drivable-area gate)
    half = 0.5 * route.ego_width
    left = np.maximum(left - half, np.maximum(frenet[1:, 1], 0.0))
    right = np.maximum(right - half, np.maximum(-frenet[1:, 1], 0.0))
    # the red-light line bounds the centre so that the front bumper stays behind it, when the
    # candidate stays behind it (one that is committed to the junction drives on)
    stop_s = None
    if route.stop_s is not None and cands.s[best].max() <= route.stop_s - 0.5 * route.ego_length + 1e-6:
        stop_s = route.stop_s - 0.5 * route.ego_length
    return RefineProblem.create(
        stages.reference, current_plan_state(scene), frame=route.frenet, left=left, right=right,
        obstacles=centres, obstacle_radii=radii, obstacle_weights=weights, stop_s=stop_s,
        accel_min=-config.lattice.max_decel, accel_max=config.lattice.max_accel, frenet=frenet,
        obstacle_clear=~collides[agent, mode])


def assemble_result(stages: Stages, trajectory: Trajectory, solver: SolverInfo) -> PlanResult:
    """The ``PlanResult`` of stages 0-4 and the refined ``trajectory`` (checked at this exit boundary)."""
    stages.timings["total"] = time.perf_counter() - stages.t_start
    table = stages.table
    result = PlanResult(trajectory=trajectory, candidates=stages.candidates.trajectory,
                        predictions=stages.prediction, scores=table.table, metric_names=tuple(table.metric_names),
                        total=table.total, chosen_index=stages.best, solver=solver, timings=stages.timings,
                        prediction_info=stages.info)
    # The exit boundary: the refined trajectory is checked; the candidates and the prediction were
    # validated where they were made (lattice, predict_conditioned) and nothing changed them since,
    # so their O(C A K F) finiteness scans are not repeated.
    trajectory.validate("PlanResult.trajectory")
    c = stages.candidates.num_candidates
    if table.table.shape != (c, len(table.metric_names)) or table.total.shape != (c,):
        raise ShapeError(f"PlanResult: score table {table.table.shape} / total {table.total.shape} do not match "
                         f"{c} candidates")
    return result
