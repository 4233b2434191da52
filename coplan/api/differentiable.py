"""``plan_differentiable``: ``coplan.plan`` with the QP refinement as a differentiable layer.

    diff = coplan.plan_differentiable(scene)          # == coplan.plan(scene, differentiable=True)
    diff.xy                    # torch [25,2] refined positions; backward() reaches diff.weights,
    diff.trajectories          # ... the chosen candidate's predicted trajectories [A,K,25,2]
    diff.probabilities         # ... and their mode probabilities [A,K]

Gradients from a differentiable predictor: pass ``torch_predictor=``, a callable
``(scene, ego_plans [C,F,6] ndarray) -> TorchPrediction`` whose tensors carry the autograd graph
of your model (e.g. a Co-MTP forward run without ``torch.inference_mode``, mapped to global
coordinates in torch). Its detached values drive scoring and the choice of the candidate; the
chosen candidate's slices ``trajectories[chosen]`` / ``probabilities[chosen]`` become the QP's
obstacle centres and slack prices, so ``diff.xy.sum().backward()`` reaches the model's
parameters. Without it the ``predictor``'s numpy prediction is wrapped into leaf tensors
(``diff.trajectories.grad``). The differentiable solve is timed as ``differentiable`` in
``result.timings``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from coplan.errors import ConfigError, ShapeError
from coplan.api.config import PlanConfig
from coplan.api.stages import assemble_result, refine_problem, refiner_for, run_stages, skip_reason
from coplan.types import PlanResult, Prediction, Scene, SolverInfo, Trajectory
from planners.differentiable import frenet_to_cartesian, refine_differentiable
from planners.refine.osqp import QPRefiner
from planners.refine.problem import CostWeight, RefineProblem, frenet_to_trajectory, select_obstacle_modes
from predictors.base import Predictor


@dataclass(frozen=True)
class TorchPrediction:
    """A prediction as torch tensors (the output of a differentiable predictor), global frame.

    trajectories  [C,A,K,F,2] positions [m] at t0 + (i+1) dt, conditioned on each of C plans
    probabilities [C,A,K] mode probabilities (sum to 1 over K)
    agent_ids     [A] str ids of the scene's fused tracks
    dt            [s]; t0 [s] the current time
    """

    trajectories: torch.Tensor
    probabilities: torch.Tensor
    agent_ids: np.ndarray
    dt: float
    t0: float = 0.0

    def to_prediction(self) -> Prediction:
        """The detached numpy ``Prediction`` (validated)."""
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
        weights        [W] the QP cost weights (``planners.refine.problem.CostWeight`` order)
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
    xy: torch.Tensor
    sd: torch.Tensor
    weights: torch.Tensor
    trajectories: torch.Tensor
    probabilities: torch.Tensor
    obstacle_agent: np.ndarray
    obstacle_mode: np.ndarray
    problem: RefineProblem | None
    solver: SolverInfo
    _refiner: QPRefiner | None = field(default=None, repr=False)

    def refine(self, weights: torch.Tensor | None = None, trajectories: torch.Tensor | None = None,
               probabilities: torch.Tensor | None = None, *, output: str = "xy") -> torch.Tensor:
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


def _to_xy(problem: RefineProblem, sd: torch.Tensor) -> torch.Tensor:
    return frenet_to_cartesian(problem.frame, sd[:, 0], sd[:, 1])


def _differentiable_refine(problem: RefineProblem, weights, trajectories, probabilities, agent, mode,
                           refiner: QPRefiner):
    """(sd [F,2], SolverInfo) of ``problem`` with its obstacles gathered from torch predictions [A,K,F,2]."""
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
                        weights: torch.Tensor | None = None,
                        torch_predictor: Callable[[Scene, np.ndarray], TorchPrediction] | None = None,
                        goal_xy: np.ndarray | None = None) -> DifferentiablePlan:
    """``plan`` with the QP refinement as a differentiable layer: torch gradients of the refined plan.

    Stages 1-4 run as in :func:`plan` (the safety layer and the creep included); the chosen candidate
    is refined with the OSQP QP of ``planners.refine.osqp`` (``config.refine`` must be "osqp") through
    ``planners.differentiable.refine_differentiable`` (implicit KKT gradients). Two parts of
    :func:`plan` do not apply here: the hysteresis (there is no ``previous``), and the rejection of a
    refined plan that leaves the map's drivable area (the gradients are those of the QP solution,
    which is returned as it is).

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

    stages = run_stages(scene, predictor, config, goal_xy, predict if torch_predictor is not None else None)
    if weights is None:
        weights = torch.tensor(config.refine_config.weight_vector(), dtype=torch.float64, requires_grad=True)
    elif not isinstance(weights, torch.Tensor) or tuple(weights.shape) != (len(CostWeight),):
        raise ShapeError(f"weights must be a torch.Tensor [{len(CostWeight)}] (CostWeight order: "
                         f"{', '.join(c.name for c in CostWeight)}), received "
                         f"{type(weights).__name__} {list(getattr(weights, 'shape', []))}")
    dtype, best = weights.dtype, stages.best
    if torch_pred:
        # a creep (appended after the lattice) carries the emergency stop's prediction (coplan.api.creep)
        row = best if best < torch_pred[0].trajectories.shape[0] else stages.candidates.emergency_index
        trajectories = torch_pred[0].trajectories[row]
        probabilities = torch_pred[0].probabilities[row]
    else:
        trajectories = torch.tensor(stages.prediction.trajectories[best], dtype=dtype, requires_grad=True)
        probabilities = torch.tensor(stages.prediction.probabilities[best], dtype=dtype, requires_grad=True)
    agent, mode = select_obstacle_modes(stages.prediction.probabilities[best], top_k=config.obstacle_top_k,
                                        min_probability=config.obstacle_min_probability)
    t = time.perf_counter()
    skipped = skip_reason(stages, config)
    problem, refiner = None, None
    if skipped is None:
        problem = refine_problem(scene, stages, config)
        refiner = refiner_for(config, "osqp-differentiable")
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
        trajectory = frenet_to_trajectory(problem.frame, sd[:, 0].detach().cpu().double().numpy(),
                                          sd[:, 1].detach().cpu().double().numpy(), problem.current, problem.dt,
                                          problem.reference.t0)
    result = assemble_result(stages, trajectory, solver)
    return DifferentiablePlan(result=result, xy=xy, sd=sd, weights=weights, trajectories=trajectories,
                              probabilities=probabilities, obstacle_agent=agent, obstacle_mode=mode, problem=problem,
                              solver=solver, _refiner=refiner)
