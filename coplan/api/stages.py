"""The stages of ``coplan.plan``, numbered as they run, each timed in ``PlanResult.timings`` [s].

0. ``validate``: the scene check at entry;
1. ``route``: the ego's route through the lane graph (``coplan.route.ego_route``);
2. ``candidates``: the quintic/quartic Frenet lattice (``coplan.candidates.generate_candidates``);
3. ``prediction``: the others under the candidates, in one batched predictor call (drafted then the
   best few in full, two-stage, or degraded to the deadline: ``coplan.api.prediction``);
   before it, ``safety``: the safety layer's gates of the candidates (``planners.safety``: kinematic
   envelope, occluded conflict zones; they do not depend on the prediction);
4. ``scoring``: gates x weighted average (``planners.scoring``); when every candidate is gated,
   ``creep``: slow creep candidates are scored too (``coplan.api.creep``); with a previous plan,
   the hysteresis keeps its choice unless another candidate is clearly better (``keep_previous``);
   ``map_check``: the chosen candidate is confirmed inside the map's drivable area (``confirm_on_map``);
5. ``refinement``: OSQP QP or CasADi NLP of the best candidate against its predicted agents
   (``refine_problem`` -> ``refiner_for(config).refine``), given the lattice's own Frenet
   coordinates of the candidate (no re-projection); ``skip_reason`` says when it does not run, and
   ``check_drivable`` rejects a refined plan that leaves the map's drivable area (lanes and junction
   polygons) farther than the candidate does.

The emergency stop is in every candidate set (``generate_candidates`` appends it; two-stage scoring
conditions it; the deadline's prior-only path scores it; a creep set is added to it, never instead):
``run_stages`` checks that exactly one is there.

``run_stages`` runs 0-4; ``coplan.api.pipeline.plan`` and ``plan_differentiable`` run stage 5 their
own way and close with ``assemble_result``.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from coplan.candidates import CandidateKind, CandidateSet, generate_candidates
from coplan.errors import CoplanError, ConfigError, ShapeError
from coplan.api import creep
from coplan.api.config import PlanConfig
from coplan.api.prediction import layer_gates, predict_and_score
from coplan.route import Route, ego_route
from coplan.types import (AgentState, PlanResult, PlanState, Prediction, PredictionInfo, SafetyInfo, Scene,
                          SolverInfo, Trajectory)
from planners.metrics import drivable_area_compliance
from planners.refine.casadi import NLPRefiner
from planners.refine.osqp import QPRefiner
from planners.refine.problem import RefineProblem, obstacles_from_prediction, select_obstacle_modes
from planners.safety import FollowingConfig, SafetyGates
from planners.scoring import GATE_METRICS, Metric, ScoreTable, score_candidates
from predictors.base import Predictor

log = logging.getLogger(__name__)

# One refiner per (kind, config) per process, so warm starts carry across calls.
_REFINERS: dict[tuple, object] = {}


def reset_refiners() -> None:
    """Forget every cached refiner (its OSQP workspaces, their warm starts and adapted step sizes): the
    next ``plan`` call starts from fresh planner state, as a new episode should (a refiner's ``reset``
    zeroes the warm start only)."""
    _REFINERS.clear()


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
    best candidate (``best``, its ``reference`` trajectory), the timings so far and the start time;
    the safety layer's ``gates``, why the plan creeps (``crept``, None when it does not) and whether
    the hysteresis kept the previous choice (``kept_previous``, None without a previous plan)."""

    route: Route
    candidates: CandidateSet
    prediction: Prediction
    table: ScoreTable
    best: int
    reference: Trajectory
    timings: dict[str, float]
    t_start: float
    info: PredictionInfo | None = None
    gates: SafetyGates | None = None
    crept: str | None = None
    kept_previous: bool | None = None

    def choose(self, index: int) -> None:
        """Make candidate ``index`` the chosen one (``best`` and its ``reference``)."""
        traj = self.candidates.trajectory
        self.best = int(index)
        self.reference = Trajectory(states=traj.states[self.best], dt=traj.dt, t0=traj.t0, columns=traj.columns)


def _check_emergency(candidates: CandidateSet, scene: Scene) -> None:
    n = int((candidates.labels.kind == CandidateKind.EMERGENCY).sum())
    if n != 1:
        raise CoplanError(f"scene {scene.scene_id}: the candidate set holds {n} emergency stops, expected exactly 1 "
                          f"(the planner's last resort must always be there)")


def run_stages(scene: Scene, predictor: Predictor | None, config: PlanConfig, goal_xy,
               predict: Callable[[Scene, Trajectory], Prediction] | None = None,
               previous: PlanResult | None = None) -> Stages:
    """Stages 0-4 (validate, route, candidates, safety, prediction, scoring, creep, hysteresis), each timed.

    ``predict``: ``(scene, candidates) -> Prediction`` instead of ``predict_conditioned`` with
    ``predictor`` (the differentiable path passes its torch predictor's detached output).
    ``previous``: the previous call's ``PlanResult`` for the hysteresis (``keep_previous``).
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
    _check_emergency(candidates, scene)
    t = lap("candidates", t)
    # 3a. the safety layer's gates (independent of the prediction)
    gates = layer_gates(candidates, scene, route, config)
    t = lap("safety", t)
    info = None
    if predict is None:
        # 3. prediction and 4. scoring (drafted, two-stage or degraded to the deadline: prediction.py)
        deadline_at = None if config.deadline_ms is None else t_start + config.deadline_ms / 1000.0
        staged = predict_and_score(scene, route, candidates, predictor, config, deadline_at=deadline_at, lap=lap,
                                   gates=gates)
        prediction, table, info = staged.prediction, staged.table, staged.info
    else:
        # 3. prediction
        prediction = predict(scene, candidates.trajectory)
        t = lap("prediction", t)
        # 4. scoring; the prediction was validated (finite) right above: scoring skips its own NaN scan
        table = score_candidates(candidates, scene, route, prediction, config.scoring, validated=True, safety=gates)
        lap("scoring", t)
    traj = candidates.trajectory
    best = int(table.best_index)
    stages = Stages(route, candidates, prediction, table, best,
                    Trajectory(states=traj.states[best], dt=traj.dt, t0=traj.t0, columns=traj.columns), timings,
                    t_start, info, gates)
    if _needs_creep(scene, stages, config):
        t = time.perf_counter()
        _creep(scene, stages, config)
        lap("creep", t)
    stages.kept_previous = keep_previous(scene, stages, previous, config)
    t = time.perf_counter()
    confirm_on_map(scene, stages, config)
    lap("map_check", t)
    return stages


MAP_CHECKS = 8  # candidates (the chosen one, then the next best) checked against the map at once


def confirm_on_map(scene: Scene, stages: Stages, config: PlanConfig) -> None:
    """Confirm the chosen candidate inside the map's drivable area (lanes and junction polygons,
    ``planners.metrics.drivable_area_compliance`` on ``scene.map``), where the scorer's gate reads the
    route's corridor (an approximation of it: smoothed reference, arc-approximated corners, the straight
    extension past the map's end). The chosen candidate and the next best ones (``MAP_CHECKS`` in all)
    are checked: every corner within ``ScoringConfig.drivable_tolerance`` of the area, or no farther
    out than the ego already is, over the steps before the end of the map's lane graph
    (``Route.map_end_s``: a cropped map says nothing beyond it). Those that fail get their
    DRIVABLE_AREA column set to 0 (and their total with it) and the first that passes is chosen;
    when none passes, the least violating one (the table unchanged). Not for the emergency stop or a creep (their own
    gates decided), nor without map lanes."""
    table = stages.table
    if scene.map.num_lanes == 0 or table.fallback_reason is not None or stages.crept is not None:
        return
    cands = stages.candidates
    ok = (table.gates > 0) & (cands.labels.kind != CandidateKind.EMERGENCY)
    if stages.info is not None:
        ok &= stages.info.conditioned
    ego_size = scene.fused.sizes[scene.ego_index, :2]
    tol = config.scoring.drivable_tolerance
    # the map says nothing past the end of its lane graph (a cropped map): the steps whose box reaches
    # beyond ``route.map_end_s`` are the route corridor's to judge (the scorer's gate), not the map's
    on_map = cands.s <= stages.route.map_end_s - 0.5 * stages.route.ego_length  # [C,F]

    def violation(states: np.ndarray, mask: np.ndarray) -> np.ndarray:  # [R,F,6], [R,F] -> [R] [m]
        corners = drivable_area_compliance(states, ego_size, scene.map, tolerance=tol).corner_violation  # [R,F,4]
        return np.where(mask[..., None], corners, 0.0).reshape(states.shape[0], -1).max(axis=1)

    # one map query for the chosen candidate and the ego now (its current box repeated over the plan's steps)
    now = np.broadcast_to(current_plan_state(scene), cands.states.shape[1:])
    first = violation(np.stack([cands.states[stages.best], now]), np.stack([on_map[stages.best], np.ones_like(on_map[0])]))
    limit = max(tol, float(first[1]))
    if first[0] <= limit + 1e-9:
        return
    order = [i for i in np.lexsort((np.arange(cands.num_candidates), -table.total)).tolist()
             if ok[i] and i != stages.best]
    rows = np.array([stages.best] + order[:MAP_CHECKS - 1])
    more = violation(cands.states[rows[1:]], on_map[rows[1:]]) if rows.size > 1 else np.zeros(0)
    viol = np.concatenate([first[:1], more])
    passing = viol <= limit + 1e-9
    if passing.any():  # those that leave the map fail the drivable-area gate; else the least violating is kept
        column = table.table.copy()
        column[rows[~passing], Metric.DRIVABLE_AREA] = 0.0
        gates = column[:, list(GATE_METRICS)].prod(axis=1)
        stages.table = dataclasses.replace(table, table=column, gates=gates, total=gates * table.weighted)
    pick = int(rows[np.flatnonzero(passing)[0]]) if passing.any() else int(rows[np.argmin(viol)])
    log.info("scene %s: candidate %d leaves the map's drivable area by %.2f m (limit %.2f m): candidate %d "
             "instead", scene.scene_id, int(rows[0]), float(viol[0]), limit, pick)
    stages.choose(pick)


def _creep(scene: Scene, stages: Stages, config: PlanConfig) -> None:
    """Offer creep candidates (``coplan.api.creep``); one that passes every gate replaces the
    emergency stop or the standstill, and the result lists the creeps after the lattice."""
    cands, table = stages.candidates, stages.table
    targets = creep.creep_targets(scene, stages.route, stages.gates, config.lattice, distance=config.creep.distance,
                                  following=config.scoring.following or FollowingConfig())
    extra = creep.creep_candidates(scene, stages.route, cands, targets, config.lattice, config.creep.speed)
    if extra is None:
        return
    n, emergency = extra.num_candidates - 1, cands.emergency_index  # the creeps, then their emergency stop
    rows = np.full(extra.num_candidates, emergency)  # the others as predicted under the emergency stop
    own = Prediction(trajectories=np.asarray(stages.prediction.trajectories)[rows],
                     probabilities=np.asarray(stages.prediction.probabilities)[rows],
                     agent_ids=stages.prediction.agent_ids, dt=stages.prediction.dt, t0=stages.prediction.t0)
    gates = layer_gates(extra, scene, stages.route, config)
    scored = score_candidates(extra, scene, stages.route, own, config.scoring, validated=True, safety=gates)
    passing = (scored.gates > 0) & (extra.labels.kind != CandidateKind.EMERGENCY)
    if not passing.any():
        if table.fallback_reason is not None:
            stages.table = dataclasses.replace(table, fallback_reason=table.fallback_reason
                                               + f"; none of the {n} creep candidates is safe either")
        return
    pick = int(np.flatnonzero(passing)[np.argmax(scored.total[passing])])
    why = table.fallback_reason or "the best candidate stands still"
    stages.candidates = creep.concat_candidates(cands, extra.select(np.arange(n)))
    stages.prediction = creep.extend_prediction(stages.prediction, n, emergency)
    stages.info = creep.extend_info(stages.info, n, emergency)
    stages.table = creep.concat_tables(table, scored, best=cands.num_candidates + pick)
    stages.gates = stages.table.safety
    stages.choose(cands.num_candidates + pick)
    moved = float(extra.s[pick, -1] - extra.start.s)
    stages.crept = (f"every moving lattice candidate is gated ({why}); crept instead: "
                    f"{extra.labels.describe(pick)} at <= {config.creep.speed:g} m/s, {moved:.1f} m over the plan")


def _needs_creep(scene: Scene, stages: Stages, config: PlanConfig) -> bool:
    """Creep when the lattice falls back to the emergency stop, or when the ego (slower than a creep) is
    to stand still: its chosen candidate gains less than ``CreepConfig.trigger_progress``."""
    if not config.creep.enabled:
        return False
    if stages.table.fallback_reason is not None:
        return True
    return (stages.candidates.start.s_dot < config.creep.speed
            and float(stages.table.progress_m[stages.best]) < config.creep.trigger_progress)


def keep_previous(scene: Scene, stages: Stages, previous: PlanResult | None, config: PlanConfig) -> bool | None:
    """The hysteresis: keep the candidate closest to the previous plan's continuation unless the best
    candidate's total is higher by more than ``config.hysteresis_margin``.

    The previous plan (its refined trajectory) is compared at the new candidates' times it covers:
    the mean distance of the positions [m]. Only a candidate that could be chosen is kept (all gates
    passed, not the emergency stop, conditioned, and, when drafting, predicted in full). Returns True
    when it changed the choice, False when the best stays, None without a usable previous plan
    (none given, not covering now, or farther than ``hysteresis_max_offset`` from the ego now, or the
    plan fell back to the emergency stop or a creep).
    """
    if previous is None:
        return None
    if not isinstance(previous, PlanResult):
        raise ConfigError(f"previous must be the PlanResult of the previous plan call or None, "
                          f"got {type(previous).__name__}")
    table = stages.table
    if table.fallback_reason is not None or stages.crept is not None:
        return None
    prev = previous.trajectory
    p_times = prev.t0 + prev.dt * np.arange(1, prev.states.shape[0] + 1)
    now = scene.timestamp
    traj = stages.candidates.trajectory
    times = traj.t0 + traj.dt * np.arange(1, traj.states.shape[1] + 1)
    cover = times <= p_times[-1] + 1e-9
    if now < prev.t0 - 1e-9 or not cover.any():
        return None
    pxy = prev.xy

    def at(t):
        return np.stack([np.interp(t, p_times, pxy[:, 0]), np.interp(t, p_times, pxy[:, 1])], axis=-1)

    if np.linalg.norm(at(np.array([now]))[0] - scene.ego_state[:2]) > config.hysteresis_max_offset:
        return None
    dist = np.linalg.norm(traj.xy[:, cover] - at(times[cover])[None], axis=-1).mean(axis=1)  # [C]
    ok = (table.gates > 0) & (stages.candidates.labels.kind != CandidateKind.EMERGENCY)
    if stages.info is not None:
        ok &= stages.info.conditioned
        if not stages.info.refined.all() and stages.info.refined.any():  # drafting: full predictions only
            ok &= stages.info.refined
    if not ok.any():
        return None
    kept = int(np.flatnonzero(ok)[np.argmin(dist[ok])])
    if kept == stages.best or table.total[kept] < table.total[stages.best] - config.hysteresis_margin:
        return False
    stages.choose(kept)
    return True


def skip_reason(stages: Stages, config: PlanConfig) -> SolverInfo | None:
    """Why refinement does not run (emergency fallback, a creep, ``refine="none"``, deadline), or None."""
    if stages.table.fallback_reason is not None:
        return SolverInfo(solver="none", status="not_run", converged=False,
                          fallback_reason=stages.table.fallback_reason)
    if stages.crept is not None:
        return SolverInfo(solver="none", status="not_run", converged=True, fallback_reason=stages.crept)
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
        hit = stages.table.collisions.collides[best]
        if stages.table.following is not None:  # rear-end modes of a lead the ego can stop for (the scorer's rule)
            hit = hit & ~stages.table.following.avoidable[best]
        collides[scored] = hit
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


def check_drivable(scene: Scene, stages: Stages, trajectory: Trajectory, solver: SolverInfo,
                   config: PlanConfig) -> tuple[Trajectory, SolverInfo]:
    """Reject a refined plan that leaves the drivable area: the map's lanes and junction polygons
    (``planners.metrics.drivable_area_compliance`` on ``scene.map``), beyond
    ``ScoringConfig.drivable_tolerance`` and farther than the unrefined candidate. The candidate is
    kept then, and ``solver.fallback_reason`` says so."""
    if solver.fallback_reason is not None or scene.map.num_lanes == 0:
        return trajectory, solver
    ego_size = scene.fused.sizes[scene.ego_index, :2]
    tol = config.scoring.drivable_tolerance
    both = drivable_area_compliance(np.stack([trajectory.states, stages.reference.states]), ego_size, scene.map,
                                    tolerance=tol).max_violation
    refined, candidate = float(both[0]), float(both[1])
    if refined <= tol or refined <= candidate + 1e-6:
        return trajectory, solver
    return stages.reference, dataclasses.replace(
        solver, fallback_reason=f"the refined plan leaves the drivable area by {refined:.2f} m (tolerance {tol:g} m, "
                                f"the candidate {candidate:.2f} m): kept the candidate")


def assemble_result(stages: Stages, trajectory: Trajectory, solver: SolverInfo) -> PlanResult:
    """The ``PlanResult`` of stages 0-4 and the refined ``trajectory`` (checked at this exit boundary)."""
    stages.timings["total"] = time.perf_counter() - stages.t_start
    table = stages.table
    gates = stages.gates if stages.gates is not None else SafetyGates.passing(stages.candidates.num_candidates)
    safety = SafetyInfo(envelope_gated=~gates.envelope, occlusion_gated=~gates.occlusion, lead_ids=gates.lead_ids,
                        occluded_zones=sum(z.occluded for z in gates.zones), phantoms=gates.phantoms,
                        infrastructure_clear=gates.infrastructure_clear, crept=stages.crept is not None,
                        kept_previous=stages.kept_previous)
    result = PlanResult(trajectory=trajectory, candidates=stages.candidates.trajectory,
                        predictions=stages.prediction, scores=table.table, metric_names=tuple(table.metric_names),
                        total=table.total, chosen_index=stages.best, solver=solver, timings=stages.timings,
                        prediction_info=stages.info, safety=safety)
    # The exit boundary: the refined trajectory is checked; the candidates and the prediction were
    # validated where they were made (lattice, predict_conditioned) and nothing changed them since,
    # so their O(C A K F) finiteness scans are not repeated.
    trajectory.validate("PlanResult.trajectory")
    c = stages.candidates.num_candidates
    if table.table.shape != (c, len(table.metric_names)) or table.total.shape != (c,):
        raise ShapeError(f"PlanResult: score table {table.table.shape} / total {table.total.shape} do not match "
                         f"{c} candidates")
    return result
