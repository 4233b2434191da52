"""The predict-then-plan API: ``coplan.plan``, ``plan_differentiable`` and ``coplan.predict_conditioned``.

    import coplan
    result = coplan.plan(scene)                       # constant-velocity predictor, OSQP refinement
    result = coplan.plan(scene, predictor=my_predictor, config=coplan.PlanConfig(refine="casadi"))
    result = coplan.plan(scene, config=coplan.PlanConfig(lattice=LatticeConfig.compact()))   # ~32 candidates
    result.trajectory          # Trajectory [25,6] the refined plan (PlanState columns)
    result.predictions         # Prediction [C,A,K,25,2]: the others' futures under each candidate
    result.scores, result.metric_names, result.total, result.solver, result.timings

    diff = coplan.plan(scene, differentiable=True)    # == plan_differentiable(scene): a DifferentiablePlan
    diff.xy                    # torch [25,2] refined positions; backward() reaches diff.weights,
    diff.trajectories          # ... the chosen candidate's predicted trajectories [A,K,25,2]
    diff.probabilities         # ... and their mode probabilities [A,K]

The stages, each timed in ``PlanResult.timings`` [s]:

1. ``route``: the ego's route through the lane graph (``coplan.route.ego_route``);
2. ``candidates``: the quintic/quartic Frenet lattice (``coplan.candidates.generate_candidates``);
3. ``prediction``: one batched predictor call conditioned on every candidate;
4. ``scoring``: gates x weighted average (``planners.scoring``);
5. ``refinement``: OSQP QP or CasADi NLP of the best candidate against its predicted
   agents (``planners.refine_qp`` / ``planners.refine_nlp``), given the lattice's own Frenet
   coordinates of the candidate (no re-projection); a failed solve keeps the candidate and
   says why in ``PlanResult.solver.fallback_reason``.

(plus ``validate``, the scene check at entry, and ``total``). The differentiable path adds
``differentiable``, the torch refinement, to its ``result.timings``.

Gradients from a differentiable predictor: pass ``torch_predictor=`` to
:func:`plan_differentiable`, a callable ``(scene, ego_plans [C,F,6] ndarray) -> TorchPrediction``
whose tensors carry the autograd graph of your model (e.g. a Co-MTP forward run without
``torch.inference_mode``, mapped to global coordinates in torch). Its detached values drive
scoring and the choice of the candidate; the chosen candidate's slices
``trajectories[chosen]`` / ``probabilities[chosen]`` become the QP's obstacle centres and
slack prices, so ``diff.xy.sum().backward()`` reaches the model's parameters. Without it the
``predictor``'s numpy prediction is wrapped into leaf tensors (``diff.trajectories.grad``).

This module is the only place (with ``coplan.cli``) where the core, ``predictors`` and
``planners`` meet.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Literal, overload

import numpy as np

from coplan.candidates import CandidateSet, LatticeConfig, generate_candidates
from coplan.errors import ConfigError, ShapeError
from coplan.route import Route, ego_route
from coplan.types import AgentState, PlanResult, PlanState, Prediction, Scene, SolverInfo, Trajectory
from planners.refine_nlp import NLPConfig, NLPRefiner
from planners.refine_qp import (
    CostWeight, QPRefiner, RefineConfig, RefineProblem, obstacles_from_prediction, select_obstacle_modes,
)
from planners.scoring import ScoreTable, ScoringConfig, score_candidates
from predictors.base import Predictor

if TYPE_CHECKING:  # torch is imported only by the differentiable path
    import torch

REFINERS = ("osqp", "casadi", "none")


@dataclass(frozen=True)
class PlanConfig:
    """Everything ``plan`` needs, with units.

    lattice:        candidate lattice (terminal offsets x speeds x horizons, limits); the
                    candidate count C follows from it: ``LatticeConfig.compact()`` (C <= 31),
                    ``LatticeConfig.standard()`` (C <= 127), the default (~200-260)
    scoring:        gate thresholds and metric weights
    refine:         "osqp" (QP, warm-started), "casadi" (kinematic-bicycle NLP) or "none"
    refine_config:  the QP's weights, tolerances and limits (``refine="osqp"`` and the
                    differentiable path)
    nlp_config:     the NLP's weights, tolerances and limits (``refine="casadi"``)
    route_lookahead: [m] route length ahead of the ego
    obstacle_top_k: modes per predicted agent handed to the refiner as obstacles
    obstacle_min_probability: [-] modes less likely than this are not obstacles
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
    obstacle_min_probability: float = 0.05  # [-]
    deadline_ms: float | None = None  # [ms]

    def __post_init__(self):
        if self.refine not in REFINERS:
            raise ConfigError(f"PlanConfig.refine must be one of {REFINERS}, got {self.refine!r}")
        if self.deadline_ms is not None and self.deadline_ms <= 0:
            raise ConfigError(f"PlanConfig.deadline_ms must be positive, got {self.deadline_ms}")
        if self.obstacle_top_k < 1:
            raise ConfigError(f"PlanConfig.obstacle_top_k must be >= 1, got {self.obstacle_top_k}")
        if not 0.0 <= self.obstacle_min_probability <= 1.0:
            raise ConfigError(f"PlanConfig.obstacle_min_probability must be in [0, 1], "
                              f"got {self.obstacle_min_probability}")
        for name, cls in (("lattice", LatticeConfig), ("scoring", ScoringConfig), ("refine_config", RefineConfig),
                          ("nlp_config", NLPConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"PlanConfig.{name} must be a {cls.__name__}, "
                                  f"got {type(getattr(self, name)).__name__}")


# One refiner per (kind, config) per process, so warm starts carry across calls.
_REFINER_CACHE: dict[tuple, object] = {}


def _refiner(config: PlanConfig, kind: str | None = None):
    kind = config.refine if kind is None else kind
    if kind == "osqp-differentiable":  # the KKT backward needs the polished (exact) active set
        key = (kind, dataclasses.replace(config.refine_config, polish=True))
    else:
        key = (kind, config.refine_config if kind == "osqp" else config.nlp_config)
    if key not in _REFINER_CACHE:
        _REFINER_CACHE[key] = NLPRefiner(key[1]) if kind == "casadi" else QPRefiner(key[1])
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
    if not isinstance(prediction, Prediction):
        raise ShapeError(f"the predictor must return a coplan.types.Prediction, got {type(prediction).__name__}")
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


# ------------------------------------------------------------------------ the stages
@dataclass
class _Stages:
    """What stages 1-4 produced (internal)."""

    route: Route
    candidates: CandidateSet
    prediction: Prediction
    table: ScoreTable
    best: int
    reference: Trajectory
    timings: dict[str, float]
    t_start: float


def _plan_stages(scene: Scene, predictor: Predictor | None, config: PlanConfig, goal_xy,
                 predict: Callable[[Scene, Trajectory], Prediction] | None = None) -> _Stages:
    """Stages 1-4 (validate, route, candidates, prediction, scoring), each timed."""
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

    scene.validate()
    t = lap("validate", t_start)
    route = ego_route(scene, goal_xy=goal_xy, lookahead=config.route_lookahead)
    t = lap("route", t)
    candidates = generate_candidates(scene, route, config.lattice)
    t = lap("candidates", t)
    if predict is None:
        prediction = predict_conditioned(scene, candidates.trajectory, predictor)
    else:
        prediction = predict(scene, candidates.trajectory)
    t = lap("prediction", t)
    # the prediction was validated (finite) right above: scoring skips its own NaN scan
    table = score_candidates(candidates, scene, route, prediction, config.scoring, validated=True)
    lap("scoring", t)
    best = int(table.best_index)
    traj = candidates.trajectory
    reference = Trajectory(states=traj.states[best], dt=traj.dt, t0=traj.t0, columns=traj.columns)
    return _Stages(route, candidates, prediction, table, best, reference, timings, t_start)


def _skip_reason(stages: _Stages, config: PlanConfig) -> SolverInfo | None:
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


def _agent_sizes(scene: Scene, agent_ids: np.ndarray) -> np.ndarray:
    """[A,2] length, width [m] of the predicted agents (matched by id; unknown ids 4.5 x 1.9 m)."""
    lookup = {str(i): n for n, i in enumerate(scene.fused.ids.tolist())}
    rows = np.array([lookup.get(str(i), -1) for i in np.asarray(agent_ids).tolist()], dtype=np.int64)
    sizes = scene.fused.sizes[np.maximum(rows, 0), :2] if rows.size else np.zeros((0, 2))
    return np.where(rows[:, None] >= 0, sizes, np.array([4.5, 1.9]))


def _refine_problem(scene: Scene, stages: _Stages, config: PlanConfig) -> RefineProblem:
    """The refinement problem of the chosen candidate against its own predicted agents (route frame)."""
    best, cands, pred, route = stages.best, stages.candidates, stages.prediction, stages.route
    centres, radii, weights = obstacles_from_prediction(
        pred.trajectories[best], pred.probabilities[best], _agent_sizes(scene, pred.agent_ids),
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
        stages.reference, _current_plan_state(scene), frame=route.frenet, left=left, right=right,
        obstacles=centres, obstacle_radii=radii, obstacle_weights=weights, stop_s=stop_s,
        accel_min=-config.lattice.max_decel, accel_max=config.lattice.max_accel, frenet=frenet,
        obstacle_clear=~collides[agent, mode])


def _result(stages: _Stages, trajectory: Trajectory, solver: SolverInfo) -> PlanResult:
    stages.timings["total"] = time.perf_counter() - stages.t_start
    table = stages.table
    result = PlanResult(trajectory=trajectory, candidates=stages.candidates.trajectory,
                        predictions=stages.prediction, scores=table.table, metric_names=tuple(table.metric_names),
                        total=table.total, chosen_index=stages.best, solver=solver, timings=stages.timings)
    # The exit boundary: the refined trajectory is checked; the candidates and the prediction were
    # validated where they were made (lattice, predict_conditioned) and nothing changed them since,
    # so their O(C A K F) finiteness scans are not repeated.
    trajectory.validate("PlanResult.trajectory")
    c = stages.candidates.num_candidates
    if table.table.shape != (c, len(table.metric_names)) or table.total.shape != (c,):
        raise ShapeError(f"PlanResult: score table {table.table.shape} / total {table.total.shape} do not match "
                         f"{c} candidates")
    return result


# ------------------------------------------------------------------------ plan
@overload
def plan(scene: Scene, predictor: Predictor | None = ..., config: PlanConfig = ..., *,
         goal_xy: np.ndarray | None = ..., differentiable: Literal[False] = ...) -> PlanResult: ...


@overload
def plan(scene: Scene, predictor: Predictor | None = ..., config: PlanConfig = ..., *,
         goal_xy: np.ndarray | None = ..., differentiable: Literal[True]) -> "DifferentiablePlan": ...


def plan(scene: Scene, predictor: Predictor | None = None, config: PlanConfig = PlanConfig(), *,
         goal_xy: np.ndarray | None = None, differentiable: bool = False):
    """Plan the ego's next 5 s in ``scene`` (see the module docstring for the stages).

    Args:
        scene: the current scene (global frame), e.g. a ``Sample.scene`` or a simulator step.
        predictor: any ``predictors.base.Predictor``; default constant velocity (6 modes).
        config: ``PlanConfig``.
        goal_xy: [2] a point to route towards (chooses the branch at forks); default: keep
            the lane, straight ahead where it can.
        differentiable: True returns :func:`plan_differentiable`'s ``DifferentiablePlan``
            (torch tensors of the QP-refined plan with gradients; its ``.result`` is the
            ``PlanResult``) instead of the ``PlanResult``.
    Returns:
        ``PlanResult``. No feasible candidate: the emergency stop is chosen and
        ``solver.fallback_reason`` says so.
    Raises:
        RouteError: the ego is off the map or has no route.
        ShapeError: a malformed scene or NaN predictions.
    """
    if differentiable:
        return plan_differentiable(scene, predictor, config, goal_xy=goal_xy)
    stages = _plan_stages(scene, predictor, config, goal_xy)
    t = time.perf_counter()
    solver = _skip_reason(stages, config)
    if solver is None:
        # RefineProblem.create validated the problem: the refiner does not check it again
        trajectory, solver = _refiner(config).refine(_refine_problem(scene, stages, config), validate=False)
    else:
        trajectory = stages.reference
    stages.timings["refinement"] = time.perf_counter() - t
    return _result(stages, trajectory, solver)


# ------------------------------------------------------------- differentiable plan
@dataclass(frozen=True)
class TorchPrediction:
    """A prediction as torch tensors (the output of a differentiable predictor), global frame.

    trajectories  [C,A,K,F,2] positions [m] at t0 + (i+1) dt, conditioned on each of C plans
    probabilities [C,A,K] mode probabilities (sum to 1 over K)
    agent_ids     [A] str ids of the scene's fused tracks
    dt            [s]; t0 [s] the current time
    """

    trajectories: "torch.Tensor"
    probabilities: "torch.Tensor"
    agent_ids: np.ndarray
    dt: float
    t0: float = 0.0

    def to_prediction(self) -> Prediction:
        """The detached numpy ``Prediction`` (validated)."""
        import torch

        for name in ("trajectories", "probabilities"):
            if not isinstance(getattr(self, name), torch.Tensor):
                raise ShapeError(f"TorchPrediction.{name} must be a torch.Tensor, "
                                 f"got {type(getattr(self, name)).__name__}")
        tr = self.trajectories.detach().to("cpu", torch.float64).numpy()
        pr = self.probabilities.detach().to("cpu", torch.float64).numpy()
        return Prediction(trajectories=tr, probabilities=pr, agent_ids=np.asarray(self.agent_ids).astype(str),
                          dt=float(self.dt), t0=float(self.t0)).validate("TorchPrediction")


@dataclass(frozen=True)
class DifferentiablePlan:
    """What :func:`plan_differentiable` returns: the plan as torch tensors with an autograd graph.

    Fields:
        result         ``PlanResult`` of the same call (numpy; its ``trajectory`` is the QP solution)
        xy             [F,2] refined positions [m], global frame (dtype of ``weights``)
        sd             [F,2] refined Frenet (s, d) [m] on ``problem.frame`` (the route)
        weights        [W] the QP cost weights (``planners.refine_qp.CostWeight`` order)
        trajectories   [A,K,F,2] the chosen candidate's predicted trajectories [m]
        probabilities  [A,K] their mode probabilities
        obstacle_agent, obstacle_mode  [M] which (agent, mode) became each QP obstacle
        problem        the ``RefineProblem`` (None when refinement did not run)
        solver         ``SolverInfo`` of the differentiable solve (or why it did not run)

    ``xy`` and ``sd`` depend on ``weights``, ``trajectories`` and ``probabilities`` through the
    QP's KKT conditions (``planners.differentiable``). When refinement does not run (the
    emergency-stop fallback, ``deadline_ms``) they are the chosen candidate as constants and
    ``solver.fallback_reason`` says why. Which candidate is chosen, which modes become
    obstacles and which QP slots they fill are discrete and carry no gradient.
    """

    result: PlanResult
    xy: "torch.Tensor"
    sd: "torch.Tensor"
    weights: "torch.Tensor"
    trajectories: "torch.Tensor"
    probabilities: "torch.Tensor"
    obstacle_agent: np.ndarray
    obstacle_mode: np.ndarray
    problem: RefineProblem | None
    solver: SolverInfo
    _refiner: QPRefiner | None = field(default=None, repr=False)

    def refine(self, weights: "torch.Tensor | None" = None, trajectories: "torch.Tensor | None" = None,
               probabilities: "torch.Tensor | None" = None, *, output: str = "xy") -> "torch.Tensor":
        """Re-solve the same refinement (same scene, candidate and obstacle modes) with new inputs.

        Args:
            weights:       [W] cost weights (default ``self.weights``).
            trajectories:  [A,K,F,2] predicted trajectories of the chosen candidate (default ``self.trajectories``).
            probabilities: [A,K] their probabilities (default ``self.probabilities``).
            output:        "xy" -> [F,2] global positions, "sd" -> [F,2] Frenet (s, d).
        Returns:
            [F,2] tensor. This is the function to hand to ``torch.autograd.gradcheck`` or an
            optimiser loop that reuses one scene (``examples/learn_cost_weights.py``).
        """
        if self.problem is None:
            raise ConfigError(f"refinement did not run for this plan ({self.solver.fallback_reason}); "
                              "there is nothing to re-solve")
        w = self.weights if weights is None else weights
        tr = self.trajectories if trajectories is None else trajectories
        pr = self.probabilities if probabilities is None else probabilities
        if output not in ("xy", "sd"):
            raise ShapeError(f"output must be 'xy' or 'sd', received {output!r}")
        sd, _ = _differentiable_refine(self.problem, w, tr, pr, self.obstacle_agent, self.obstacle_mode, self._refiner)
        return sd if output == "sd" else _to_xy(self.problem, sd)


def _to_xy(problem: RefineProblem, sd: "torch.Tensor") -> "torch.Tensor":
    from planners.differentiable import frenet_to_cartesian

    return frenet_to_cartesian(problem.frame, sd[:, 0], sd[:, 1])


def _differentiable_refine(problem: RefineProblem, weights, trajectories, probabilities, agent, mode,
                           refiner: QPRefiner):
    """(sd [F,2], SolverInfo) of ``problem`` with its obstacles gathered from torch predictions [A,K,F,2]."""
    import torch

    from planners.differentiable import refine_differentiable

    f = problem.num_steps
    for name, t in (("weights", weights), ("trajectories", trajectories), ("probabilities", probabilities)):
        if not isinstance(t, torch.Tensor):
            raise ShapeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if trajectories.ndim != 4 or trajectories.shape[-2:] != (f, 2):
        raise ShapeError(f"trajectories must be [A,K,F={f},2] (the chosen candidate's prediction), "
                         f"received shape {list(trajectories.shape)}")
    if tuple(probabilities.shape) != tuple(trajectories.shape[:2]):
        raise ShapeError(f"probabilities must be [A,K] = {list(trajectories.shape[:2])}, "
                         f"received shape {list(probabilities.shape)}")
    if agent.size and (agent.max() >= trajectories.shape[0] or mode.max() >= trajectories.shape[1]):
        raise ShapeError(f"trajectories {list(trajectories.shape)} lack the obstacle modes of this plan "
                         f"(agent <= {agent.max()}, mode <= {mode.max()})")
    dtype = weights.dtype
    ai, mi = torch.as_tensor(agent, dtype=torch.long), torch.as_tensor(mode, dtype=torch.long)
    obstacles = trajectories.to(dtype)[ai, mi]  # [M,F,2] one circle per (agent, mode), as obstacles_from_prediction
    obstacle_weights = probabilities.to(dtype)[ai, mi].clamp(0.0, 1.0)
    return refine_differentiable(weights, obstacles, problem, output="sd", refiner=refiner, return_info=True,
                                 obstacle_weights=obstacle_weights)


def plan_differentiable(scene: Scene, predictor: Predictor | None = None, config: PlanConfig = PlanConfig(), *,
                        weights: "torch.Tensor | None" = None,
                        torch_predictor: Callable[[Scene, np.ndarray], TorchPrediction] | None = None,
                        goal_xy: np.ndarray | None = None) -> DifferentiablePlan:
    """``plan`` with the QP refinement as a differentiable layer: torch gradients of the refined plan.

    Stages 1-4 run as in :func:`plan`; the chosen candidate is refined with the OSQP QP of
    ``planners.refine_qp`` (``config.refine`` must be "osqp") through
    ``planners.differentiable.refine_differentiable`` (implicit KKT gradients).

    Args:
        scene, predictor, config, goal_xy: as :func:`plan` (``predictor`` is ignored when
            ``torch_predictor`` is given).
        weights: [W] float tensor of cost weights in ``CostWeight`` order (e.g. learnable
            ``log_w.exp()``); None: ``config.refine_config.weight_vector()`` as a float64 leaf
            with ``requires_grad=True``.
        torch_predictor: ``(scene, ego_plans [C,F,6] ndarray) -> TorchPrediction``, a
            predictor whose output tensors carry its autograd graph; None: ``predictor``'s
            numpy output becomes leaf tensors with ``requires_grad=True``.
    Returns:
        ``DifferentiablePlan``.

    Example (gradients of a loss on the refined plan):
        >>> diff = plan_differentiable(scene)
        >>> loss = ((diff.xy - expert_xy) ** 2).sum()          # expert_xy: torch [F,2]
        >>> loss.backward()
        >>> diff.weights.grad, diff.trajectories.grad           # [W], [A,K,F,2]
    """
    import torch

    if config.refine != "osqp":
        raise ConfigError(f"plan_differentiable refines with the QP: PlanConfig.refine must be 'osqp', "
                          f"got {config.refine!r}")
    torch_pred: list[TorchPrediction] = []

    def predict(sc: Scene, plans: Trajectory) -> Prediction:
        out = torch_predictor(sc, plans.states)
        if not isinstance(out, TorchPrediction):
            raise ShapeError(f"torch_predictor must return a TorchPrediction, got {type(out).__name__}")
        torch_pred.append(out)
        numpy_pred = out.to_prediction()
        if numpy_pred.batch_shape != (plans.states.shape[0],):
            raise ShapeError(f"torch_predictor returned batch {numpy_pred.batch_shape} for "
                             f"{plans.states.shape[0]} plans")
        return numpy_pred

    stages = _plan_stages(scene, predictor, config, goal_xy, predict if torch_predictor is not None else None)
    if weights is None:
        weights = torch.tensor(config.refine_config.weight_vector(), dtype=torch.float64, requires_grad=True)
    elif not isinstance(weights, torch.Tensor) or tuple(weights.shape) != (len(CostWeight),):
        raise ShapeError(f"weights must be a torch.Tensor [{len(CostWeight)}] (CostWeight order: "
                         f"{', '.join(c.name for c in CostWeight)}), received "
                         f"{type(weights).__name__} {list(getattr(weights, 'shape', []))}")
    dtype, best = weights.dtype, stages.best
    if torch_pred:
        trajectories = torch_pred[0].trajectories[best]
        probabilities = torch_pred[0].probabilities[best]
    else:
        trajectories = torch.tensor(stages.prediction.trajectories[best], dtype=dtype, requires_grad=True)
        probabilities = torch.tensor(stages.prediction.probabilities[best], dtype=dtype, requires_grad=True)
    agent, mode = select_obstacle_modes(stages.prediction.probabilities[best], top_k=config.obstacle_top_k,
                                        min_probability=config.obstacle_min_probability)
    t = time.perf_counter()
    skipped = _skip_reason(stages, config)
    problem, refiner = None, None
    if skipped is None:
        problem = _refine_problem(scene, stages, config)
        refiner = _refiner(config, "osqp-differentiable")
        sd, solver = _differentiable_refine(problem, weights, trajectories, probabilities, agent, mode, refiner)
        xy = _to_xy(problem, sd)
    else:
        solver = skipped
        xy = torch.as_tensor(stages.reference.xy, dtype=dtype)
        sd = torch.as_tensor(np.column_stack([stages.candidates.s[best], stages.candidates.d[best]]), dtype=dtype)
    stages.timings["differentiable"] = time.perf_counter() - t
    stages.timings["refinement"] = stages.timings["differentiable"]
    trajectory = stages.reference
    if problem is not None and solver.fallback_reason is None:
        from planners.refine_qp import frenet_to_trajectory

        trajectory = frenet_to_trajectory(problem.frame, sd[:, 0].detach().cpu().double().numpy(),
                                          sd[:, 1].detach().cpu().double().numpy(), problem.current, problem.dt,
                                          problem.reference.t0)
    result = _result(stages, trajectory, solver)
    return DifferentiablePlan(result=result, xy=xy, sd=sd, weights=weights, trajectories=trajectories,
                              probabilities=probabilities, obstacle_agent=agent, obstacle_mode=mode, problem=problem,
                              solver=solver, _refiner=refiner)


__all__ = ["PlanConfig", "plan", "plan_differentiable", "predict_conditioned", "default_predictor",
           "DifferentiablePlan", "TorchPrediction"]


# ============================================================================ demo and examples
# ``coplan demo`` and the examples/ scripts: which predictor, how a plan reads as a table, and
# how a plan does against what really happened next. Plotting lives in ``coplan.viz``, the
# bundled scene in ``coplan.resources``.

PREDICTOR_NAMES = ("comtp", "cv")


def load_predictor(name: str = "comtp", *, fresh_weights: bool = False, refine: bool = True) -> Predictor:
    """The predictor of ``coplan demo`` / the examples by name.

    Args:
        name: "comtp": the shipped small Co-MTP checkpoint (``predictors.load_pretrained()``);
              "cv": constant velocity with 6 modes (``default_predictor``).
        fresh_weights: with "comtp", an UNTRAINED small Co-MTP (seed 0) instead of the
              checkpoint: for checking the plumbing only, never for results.
        refine: with "comtp", False returns the decoder's initial regression without its
              refinement stage (faster; ``CoMTPPredictor.refine``).
    Raises:
        ConfigError: an unknown name, or "comtp" without the shipped checkpoint (the message
            says to use ``cv`` or ``fresh_weights``).
    """
    if name == "cv":
        return default_predictor()
    if name != "comtp":
        raise ConfigError(f"predictor must be one of {PREDICTOR_NAMES}, got {name!r}")
    if fresh_weights:
        from predictors.comtp import CoMTPConfig, CoMTPPredictor

        return CoMTPPredictor.from_config(CoMTPConfig.small(), seed=0, refine=refine)
    from predictors.comtp.checkpoint import CheckpointError, load_pretrained

    try:
        return load_pretrained(refine=refine)
    except CheckpointError as exc:
        raise ConfigError(f"the shipped Co-MTP checkpoint cannot be loaded ({exc}); use the constant-velocity "
                          f"predictor (--predictor cv) or an untrained model (--fresh-weights)") from exc


def predictor_label(predictor: Predictor) -> str:
    """A short human-readable name of a predictor (for printed tables and figure titles)."""
    if getattr(predictor, "checkpoint", None) is not None:
        return f"Co-MTP ({type(predictor).__name__}, shipped checkpoint)"
    name = type(predictor).__name__
    if name == "CoMTPPredictor":
        return "Co-MTP (untrained weights)"
    k = getattr(predictor, "num_modes", None)
    return f"{name}" + (f" ({k} modes)" if k else "")


def _candidate_facts(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[C] path length [m] (from the first plan step) and [C] terminal speed [m/s] of plans [C,F,6]."""
    xy = states[..., PlanState.X:PlanState.Y + 1]
    length = np.linalg.norm(np.diff(xy, axis=-2), axis=-1).sum(axis=-1)
    return length, states[..., -1, PlanState.SPEED]


def score_table_rows(result: PlanResult, top: int = 5) -> list[int]:
    """Candidate indices of the printed table: the ``top`` best by total score, then the chosen
    one if it is not among them (ties keep the lower index)."""
    order = np.lexsort((np.arange(len(result.total)), -result.total))
    rows = [int(i) for i in order[:top]]
    if result.chosen_index not in rows:
        rows.append(int(result.chosen_index))
    return rows


def format_score_table(result: PlanResult, top: int = 5) -> str:
    """The candidate score table as text: one line per candidate of ``score_table_rows``.

    Columns: rank by total, candidate index, path length [m] and terminal speed [m/s] of the
    candidate, every metric of ``result.metric_names`` (gates 0/1 or probabilities, weighted
    metrics in [0, 1]) and the total; the chosen one is marked ``*``.
    """
    rows = score_table_rows(result, top)
    rank = np.empty(len(result.total), np.int64)
    rank[np.lexsort((np.arange(len(result.total)), -result.total))] = np.arange(1, len(result.total) + 1)
    length, v_end = _candidate_facts(result.candidates.states)
    short = {"no_at_fault_collision": "no_coll", "drivable_area": "drivable", "red_light": "red_light",
             "feasible": "feasible", "progress": "progress", "ttc": "ttc", "comfort": "comfort",
             "lane_centring": "centring"}
    names = [short.get(n, n[:9]) for n in result.metric_names]
    head = f" {'rank':>4} {'cand':>4} {'len[m]':>6} {'v_end':>5} " + " ".join(f"{n:>9}" for n in names) + \
           f" {'total':>6}"
    lines = [head]
    for i in rows:
        mark = "*" if i == result.chosen_index else " "
        cells = " ".join(f"{v:9.3f}" for v in result.scores[i])
        lines.append(f"{mark}{rank[i]:>4d} {i:>4d} {length[i]:6.1f} {v_end[i]:5.1f} {cells} {result.total[i]:6.3f}")
    return "\n".join(lines)


def truth_metrics(trajectory: Trajectory | np.ndarray, ego_size, others_xy: np.ndarray, others_valid: np.ndarray,
                  others_sizes: np.ndarray, dt: float, *, others_ids: np.ndarray | None = None) -> dict:
    """How a plan does against what the others really did (their ground-truth futures).

    Args:
        trajectory:   the ego plan [F,6] (``PlanState``), step i at t0 + (i+1) dt.
        ego_size:     [2] length, width [m].
        others_xy:    [A,F',2] the others' true positions [m] at the same steps (F' >= F; the
                      first F are used).
        others_valid: [A,F'] bool, where they are known; agents never valid are ignored, gaps are
                      held at the nearest known position for the box tests (a collision counts
                      only at its first overlapping step, and only when that step is known).
        others_sizes: [A,2] length, width [m].
        dt:           [s] step.
        others_ids:   [A] names for the report (default the row numbers).
    Returns:
        dict: ``min_distance_m`` (smallest centre-to-centre distance at a known step) and
        ``min_distance_agent``; ``collision`` (the ego's box overlaps a true box) and
        ``collision_agents``; ``min_ttc_s`` (nuPlan TTC along the plan against the true motion,
        ``planners.metrics.time_to_collision``; inf when none within 3 s); ``progress_m`` (plan
        path length from its first step), ``end_speed`` [m/s], ``min_accel`` / ``max_accel`` [m/s^2].
    """
    from coplan.geometry import hold_last_valid
    from planners.metrics import collision_probability, time_to_collision

    states = trajectory.states if isinstance(trajectory, Trajectory) else np.asarray(trajectory, dtype=np.float64)
    xy = np.asarray(others_xy, dtype=np.float64)
    valid = np.asarray(others_valid, dtype=bool)
    ids = np.arange(len(xy)).astype(str) if others_ids is None else np.asarray(others_ids).astype(str)
    f = states.shape[0]
    xy, valid = xy[:, :f], valid[:, :f]
    known = valid.any(axis=1)
    xy, valid, ids, sizes = xy[known], valid[known], ids[known], np.asarray(others_sizes, dtype=np.float64)[known]
    length, v_end = _candidate_facts(states[None])
    out = {"progress_m": float(length[0]), "end_speed": float(v_end[0]),
           "min_accel": float(states[:, PlanState.ACCEL].min()), "max_accel": float(states[:, PlanState.ACCEL].max()),
           "min_distance_m": float("inf"), "min_distance_agent": None, "collision": False, "collision_agents": [],
           "min_ttc_s": float("inf")}
    if not len(xy):
        return out
    d = np.where(valid, np.linalg.norm(xy - states[None, :, :2], axis=-1), np.inf)
    a, _ = np.unravel_index(int(np.argmin(d)), d.shape)
    out["min_distance_m"], out["min_distance_agent"] = float(d.min()), str(ids[a])
    filled = np.stack([hold_last_valid(xy[..., k], valid) for k in range(2)], axis=-1)
    pred = Prediction(trajectories=filled[:, None], probabilities=np.ones((len(xy), 1)), agent_ids=ids, dt=dt)
    col = collision_probability(states, ego_size, pred, sizes)
    first = col.first_step[:, 0]
    hit = col.collides[:, 0] & valid[np.arange(len(xy)), np.maximum(first, 0)]
    out["collision"], out["collision_agents"] = bool(hit.any()), [str(i) for i in ids[hit]]
    ttc = time_to_collision(states, ego_size, pred, sizes, collisions=col)
    out["min_ttc_s"] = float(ttc.min_ttc_any)
    return out


def scene_truth_metrics(scene: Scene, trajectory: Trajectory | np.ndarray) -> dict:
    """``truth_metrics`` of a plan against ``scene.future`` (the others' ground truth; ego excluded).

    Raises ConfigError when the scene has no ground-truth future (online scenes).
    """
    if scene.future is None:
        raise ConfigError(f"scene {scene.scene_id} has no ground-truth future to evaluate against")
    others = np.flatnonzero(np.arange(scene.fused.num_agents) != scene.ego_index)
    return truth_metrics(trajectory, scene.fused.sizes[scene.ego_index, :2], scene.future[others],
                         scene.future_valid[others], scene.fused.sizes[others, :2], scene.dt,
                         others_ids=scene.fused.ids[others])


def prediction_shift(prediction: Prediction, a: int, b: int) -> dict[str, np.ndarray]:
    """How far the others' predicted futures move between candidates ``a`` and ``b``.

    Args:
        prediction: conditioned ``Prediction`` [C,A,K,F,2].
        a, b: candidate indices.
    Returns:
        dict of [A] arrays: ``mean_m`` / ``max_m`` the mean / max over modes and steps of the
        displacement of mode k between the two candidates [m] (modes matched by index),
        ``expected_m`` the displacement of the probability-weighted mean position at the last
        step [m]; ``agent_ids`` [A].
    """
    tr = prediction.trajectories
    if tr.ndim != 5:
        raise ShapeError(f"prediction_shift needs a conditioned prediction [C,A,K,F,2], got shape {tr.shape}")
    d = np.linalg.norm(tr[a] - tr[b], axis=-1)  # [A,K,F]
    pa, pb = prediction.probabilities[a], prediction.probabilities[b]
    mean_a = (pa[..., None, None] * tr[a]).sum(axis=1)
    mean_b = (pb[..., None, None] * tr[b]).sum(axis=1)
    return {"agent_ids": prediction.agent_ids, "mean_m": d.mean(axis=(1, 2)), "max_m": d.max(axis=(1, 2)),
            "expected_m": np.linalg.norm(mean_a[:, -1] - mean_b[:, -1], axis=-1)}


def run_demo(predictor: str = "comtp", *, fresh_weights: bool = False, config: PlanConfig = PlanConfig()):
    """Plan the bundled demo scene (``coplan.resources.demo_scene``) with the named predictor.

    Returns ``(scene, result, predictor, seconds)``: the scene (intentions attached), the
    ``PlanResult``, the predictor used and the wall time [s] of loading + planning.
    """
    from coplan.resources import demo_scene

    t = time.perf_counter()
    model = load_predictor(predictor, fresh_weights=fresh_weights)
    scene = demo_scene()
    result = plan(scene, model, config)
    return scene, result, model, time.perf_counter() - t


__all__ += ["PREDICTOR_NAMES", "load_predictor", "predictor_label", "score_table_rows", "format_score_table",
            "truth_metrics", "scene_truth_metrics", "prediction_shift", "run_demo"]


# ============================================================================ closed loop
# The closed-loop benchmark's rows (``coplan benchmark closed-loop``): which predictor, which
# scene, which PlanConfig. The episode loop and the online scenes live in
# ``coplan.sim.closed_loop`` / ``coplan.sim.online``; the episode metrics in
# ``planners.closed_loop_metrics``; this block brings them together.

#: row -> what it is (the benchmark table's legend)
CLOSED_LOOP_ROWS: dict[str, str] = {
    "a": "constant velocity (6 modes), fused V2X history",
    "b": "Co-MTP, vehicle view only (no infrastructure tracks, no intentions), unconditioned",
    "c": "Co-MTP, V2X history (fused), no intentions, unconditioned (one prediction for all candidates)",
    "d": "Co-MTP full: fused history + infrastructure intentions + candidate-conditioned prediction",
    "e": "IDM ego: SUMO drives it (its IDM car-following, junction model and red lights), no planner",
}
COMTP_ROWS = ("b", "c", "d")


class Unconditioned:
    """A predictor seen without the ego's candidates: it predicts once, unconditioned, and the
    same ``[A,K,F,2]`` prediction is broadcast to all C candidates (``[C,A,K,F,2]``)."""

    def __init__(self, predictor: Predictor):
        self.predictor = predictor
        self.num_modes = getattr(predictor, "num_modes", None)

    def predict(self, scene: Scene, ego_plans: Trajectory | np.ndarray | None = None) -> Prediction:
        pred = self.predictor.predict(scene, None)
        if ego_plans is None:
            return pred
        states = ego_plans.states if isinstance(ego_plans, Trajectory) else np.asarray(ego_plans)
        if states.ndim != 3:
            raise ShapeError(f"ego_plans must be [C,F,k], got shape {states.shape}")
        c = states.shape[0]
        return Prediction(trajectories=np.broadcast_to(pred.trajectories, (c,) + pred.trajectories.shape).copy(),
                          probabilities=np.broadcast_to(pred.probabilities, (c,) + pred.probabilities.shape).copy(),
                          agent_ids=pred.agent_ids, dt=pred.dt, t0=pred.t0)


class ClosedLoopPlanFn:
    """``(scene, goal_xy) -> Trajectory``: ``plan`` with a fixed predictor and config (the
    ``coplan.sim.closed_loop.PlannerFn`` of a benchmark row)."""

    def __init__(self, predictor: Predictor | None, config: PlanConfig):
        self.predictor = predictor
        self.config = config

    def __call__(self, scene: Scene, goal_xy: np.ndarray) -> Trajectory:
        return plan(scene, self.predictor, self.config, goal_xy=goal_xy).trajectory


def closed_loop_planner(row: str, predictor: Predictor | None = None, config: PlanConfig = PlanConfig()):
    """The ``coplan.sim.closed_loop.EgoDriver`` of a benchmark row (``CLOSED_LOOP_ROWS``).

    Args:
        row:       "a" .. "e".
        predictor: the Co-MTP predictor of rows b, c, d (e.g. ``predictors.load_pretrained()``;
                   required there, ignored by a and e). Row d uses it as it is (its variant
                   decides whether it reads the plans and the intentions); b and c wrap it in
                   ``Unconditioned``.
        config:    the planner's ``PlanConfig`` (rows a-d).
    Raises:
        ConfigError: an unknown row, or a Co-MTP row without a predictor.
    """
    from coplan.sim.closed_loop import EgoDriver

    if row not in CLOSED_LOOP_ROWS:
        raise ConfigError(f"row: expected one of {sorted(CLOSED_LOOP_ROWS)}, got {row!r}")
    if row == "e":
        return EgoDriver(name=row, planner=None, use_infrastructure=False, intentions=False)
    if row == "a":
        return EgoDriver(name=row, planner=ClosedLoopPlanFn(default_predictor(), config), use_infrastructure=True)
    if predictor is None:
        raise ConfigError(f"row {row!r} needs a Co-MTP predictor (predictors.load_pretrained())")
    if row == "b":
        return EgoDriver(name=row, planner=ClosedLoopPlanFn(Unconditioned(predictor), config),
                         use_infrastructure=False)
    if row == "c":
        return EgoDriver(name=row, planner=ClosedLoopPlanFn(Unconditioned(predictor), config),
                         use_infrastructure=True)
    return EgoDriver(name=row, planner=ClosedLoopPlanFn(predictor, config), use_infrastructure=True, intentions=True)


def closed_loop_metrics(trace, map_data=None):
    """``planners.closed_loop_metrics.EpisodeMetrics`` of a ``coplan.sim.closed_loop.EpisodeTrace``.

    The ego's recorded track while it is in the net becomes ``PlanState`` rows; every other
    road user is an "other" over its present frames; ``map_data`` gives the drivable area and
    the junctions (None: the scenario network's map).
    """
    from coplan.sim.closed_loop import network_files, online_context
    from planners.closed_loop_metrics import ego_plan_states, episode_metrics

    truth = trace.truth
    i = truth.ego_index
    if i is None:
        raise ConfigError(f"trace of scenario {trace.scenario.index}: the ego is not in its truth")
    frames = np.flatnonzero(truth.present[i])
    n = int(frames[-1]) + 1 if frames.size else 1
    st = truth.states[i, :n]
    ego = ego_plan_states(st[:, :2], st[:, AgentState.HEADING], st[:, AgentState.VX:AgentState.VY + 1], truth.dt)
    others = np.flatnonzero(np.arange(truth.num_agents) != i)
    if map_data is None:
        map_data = online_context(network_files(trace.scenario.net)).map
    return episode_metrics(
        ego, trace.ego_size, truth.dt, truth.states[others, :n, :2], truth.states[others, :n, AgentState.HEADING],
        truth.sizes[others, :2], truth.present[others, :n], route_xy=trace.route_xy, goal_s=trace.goal_s,
        map_data=map_data, tls_distance=trace.tls_distance[:n], tls_state=trace.tls_state[:n],
        lane_lateral=trace.lane_lateral[:n], lane_width=trace.lane_width[:n], others_ids=truth.ids[others])


_BENCH_WORKER: dict = {}


def _bench_init(ckpts: dict, fresh_weights: bool, plan_config: PlanConfig, torch_threads: int | None) -> None:
    _BENCH_WORKER.clear()
    _BENCH_WORKER.update(ckpts=dict(ckpts), fresh=fresh_weights, plan_config=plan_config, drivers={},
                         predictors={})
    if torch_threads is not None:
        import torch

        torch.set_num_threads(int(torch_threads))


def _bench_predictor(row: str):
    """(predictor, weights label) of a Co-MTP row, loaded once per worker and checkpoint."""
    from predictors.comtp.checkpoint import CheckpointError, load_pretrained

    path = _BENCH_WORKER["ckpts"].get(row)
    key = str(path) if path else ("fresh" if _BENCH_WORKER["fresh"] else "pretrained")
    if key not in _BENCH_WORKER["predictors"]:
        if path:
            pred, label = load_pretrained(path=path), str(path)
        elif _BENCH_WORKER["fresh"]:
            from predictors.comtp import CoMTPConfig, CoMTPPredictor

            pred, label = CoMTPPredictor.from_config(CoMTPConfig.small(), seed=0), "fresh (UNTRAINED) small config"
        else:
            try:
                pred, label = load_pretrained(), "pretrained (shipped small)"
            except CheckpointError as exc:
                raise ConfigError(f"row {row!r}: {exc}; pass a checkpoint (--ckpt-{row} PATH), or --fresh-weights "
                                  f"to check the plumbing with an untrained model") from exc
        _BENCH_WORKER["predictors"][key] = (pred, label)
    return _BENCH_WORKER["predictors"][key]


def _bench_task(task: tuple) -> dict:
    """One episode of the benchmark in this worker: its JSON-ready record."""
    from coplan.sim.closed_loop import run_episode
    from coplan.sim.v2x import V2XLinkConfig

    row, delay, scenario, closed_loop, nets_dir = task
    if row not in _BENCH_WORKER["drivers"]:
        predictor, weights = _bench_predictor(row) if row in COMTP_ROWS else (None, None)
        _BENCH_WORKER["drivers"][row] = (closed_loop_planner(row, predictor, _BENCH_WORKER["plan_config"]), weights)
    driver, weights = _BENCH_WORKER["drivers"][row]
    t0 = time.perf_counter()
    try:
        trace = run_episode(driver, scenario, V2XLinkConfig(delay=delay), closed_loop, nets_dir=nets_dir)
        metrics = closed_loop_metrics(trace)
    except Exception as exc:  # one broken episode must not end a long benchmark: recorded, counted in "errors"
        import logging
        import traceback

        logging.getLogger(__name__).warning("closed-loop episode %d row %s delay %g raised %r", scenario.index, row,
                                            delay, exc)
        return {"row": row, "delay": delay, "scenario": scenario.as_dict(), "weights": weights, "status": "error",
                "reason": f"{type(exc).__name__}: {exc}", "error_type": type(exc).__name__,
                "traceback": traceback.format_exc(), "wall_s": time.perf_counter() - t0}
    return {"row": row, "delay": delay, "scenario": scenario.as_dict(), "weights": weights,
            "status": "goal" if trace.reached_goal else ("failed" if trace.failed else "timeout"),
            "reason": trace.reason, "error_type": trace.error_type, "duration_s": trace.duration,
            "metrics": metrics.as_dict(), "sumo_collisions": [list(c) for c in trace.sumo_collisions],
            "plan_s": trace.plan_times.tolist(), "scene_s": trace.scene_times.tolist(),
            "wall_s": time.perf_counter() - t0}


@dataclass(frozen=True)
class ClosedLoopBenchmark:
    """Result of ``run_closed_loop_benchmark``: per-episode ``records`` (dicts) and the
    ``summary`` rows ``(row, delay) -> planners.closed_loop_metrics.summarize`` dict."""

    records: list
    summary: dict
    config: dict

    def markdown(self) -> str:
        """The table: one line per (row, delay), columns ``SUMMARY_COLUMNS``, then the legend."""
        from planners.closed_loop_metrics import SUMMARY_COLUMNS

        lines = ["| row | delay [s] | " + " | ".join(SUMMARY_COLUMNS) + " |", "|" + "---|" * (len(SUMMARY_COLUMNS) + 2)]
        for (row, delay), s in sorted(self.summary.items()):
            cells = [f"{s[c]:d}" if isinstance(s[c], int) else ("-" if not np.isfinite(s[c]) else f"{s[c]:.3g}")
                     for c in SUMMARY_COLUMNS]
            lines.append(f"| {row} | {delay:g} | " + " | ".join(cells) + " |")
        legend = [f"- {r}: {CLOSED_LOOP_ROWS[r]}" for r in sorted({r for r, _ in self.summary})]
        weights = sorted({str(x["weights"]) for x in self.records if x["weights"]})
        if weights:
            legend.append("- Co-MTP weights: " + "; ".join(weights))
        return "\n".join(lines + [""] + legend)

    def as_json(self) -> dict:
        return {"config": self.config, "summary": [{"row": r, "delay": d, **s} for (r, d), s in
                                                   sorted(self.summary.items())], "episodes": self.records}


def run_closed_loop_benchmark(scenarios: int, seed: int, *, rows=("a", "b", "c", "d", "e"), delays=(0.0, 0.5),
                              workers: int = 1, ckpts: dict | None = None, fresh_weights: bool = False,
                              plan_config: PlanConfig = PlanConfig(), closed_loop=None, presets=None,
                              nets_dir=None, torch_threads: int | None = 1,
                              progress: bool = False) -> ClosedLoopBenchmark:
    """The closed-loop benchmark: every row x delay on the same held-out scenarios.

    Args:
        scenarios:     number of scenarios (``coplan.sim.closed_loop.make_scenarios``).
        seed:          benchmark seed (scenario seeds are derived from it, never 101-103 / 901-903).
        rows:          subset of ``CLOSED_LOOP_ROWS``.
        delays:        V2X delays [s] (whole 0.1 s frames).
        workers:       processes, one SUMO each (1: in this process).
        ckpts:         row -> Co-MTP checkpoint path for rows b / c / d (default ``load_pretrained()``).
        fresh_weights: rows b / c / d without a checkpoint use an UNTRAINED small Co-MTP (plumbing
                       checks only; each record says so in ``weights``).
        plan_config:   the planner's ``PlanConfig``; closed_loop: ``ClosedLoopConfig``.
        presets:       network presets, round-robin (default all three).
        torch_threads: torch intra-op threads per worker (None: leave torch's default).
    Returns:
        ``ClosedLoopBenchmark`` (records in task order: scenario, then row, then delay).
    Raises:
        ConfigError: bad rows / delays / workers / checkpoints.
    """
    import dataclasses
    import json
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from tqdm import tqdm

    from coplan.sim.closed_loop import PRESETS, ClosedLoopConfig, make_scenarios
    from planners.closed_loop_metrics import EpisodeMetrics, summarize

    rows = tuple(rows)
    bad = [r for r in rows if r not in CLOSED_LOOP_ROWS]
    if bad or not rows:
        raise ConfigError(f"rows: expected a non-empty subset of {sorted(CLOSED_LOOP_ROWS)}, got {list(rows)}")
    delays = tuple(float(d) for d in delays)
    if not delays or any(not np.isfinite(d) or d < 0 for d in delays):
        raise ConfigError(f"delays: expected delays >= 0 s, got {list(delays)}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers: expected an int >= 1, got {workers!r}")
    ckpts = {k: v for k, v in (ckpts or {}).items() if v}
    unknown = sorted(set(ckpts) - set(COMTP_ROWS))
    if unknown:
        raise ConfigError(f"ckpts: checkpoints are for rows {COMTP_ROWS}, got rows {unknown}")
    closed_loop = ClosedLoopConfig() if closed_loop is None else closed_loop
    scen = make_scenarios(scenarios, seed, presets=tuple(presets or PRESETS), nets_dir=nets_dir)
    tasks = [(r, d, s, closed_loop, nets_dir) for s in scen for r in rows for d in delays]
    init = (ckpts, fresh_weights, plan_config, torch_threads)
    records, pool = [], None
    if workers == 1:
        _bench_init(*init)
        results = map(_bench_task, tasks)
    else:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"), initializer=_bench_init,
                                   initargs=init)
        results = pool.map(_bench_task, tasks)
    try:
        for rec in tqdm(results, total=len(tasks), disable=not progress, desc="closed loop", unit="episode"):
            records.append(rec)
    finally:
        if pool is not None:
            pool.shutdown()
    summary = {}
    for r in rows:
        for d in delays:
            recs = [x for x in records if x["row"] == r and x["delay"] == d and x["status"] != "error"]
            errors = sum(1 for x in records if x["row"] == r and x["delay"] == d and x["status"] == "error")
            summary[(r, d)] = summarize([EpisodeMetrics.from_dict(x["metrics"]) for x in recs],
                                        [np.asarray(x["plan_s"]) for x in recs],
                                        failed=[x["status"] == "failed" for x in recs],
                                        wall_times=[x["wall_s"] for x in recs], errors=errors)
    config = {"scenarios": scenarios, "seed": seed, "rows": list(rows), "delays": list(delays), "workers": workers,
              "ckpts": ckpts, "fresh_weights": fresh_weights, "closed_loop": dataclasses.asdict(closed_loop),
              "plan_config": dataclasses.asdict(plan_config), "rows_legend": {r: CLOSED_LOOP_ROWS[r] for r in rows},
              "scenario_list": [s.as_dict() for s in scen]}
    return ClosedLoopBenchmark(records=records, summary=summary, config=json.loads(json.dumps(config, default=str)))


__all__ += ["CLOSED_LOOP_ROWS", "Unconditioned", "ClosedLoopPlanFn", "closed_loop_planner", "closed_loop_metrics",
            "ClosedLoopBenchmark", "run_closed_loop_benchmark"]
