"""``plan``: the predict-then-plan pipeline of ``coplan.plan`` (stages in ``coplan.planning.stages``)."""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Literal, overload

import numpy as np

from coplan.planning.config import PlanConfig
from coplan.planning.stages import assemble_result, refine_problem, refiner_for, run_stages, skip_reason
from coplan.planning.validate import check_plan_arguments
from coplan.types import PlanResult, Scene
from predictors.base import Predictor

if TYPE_CHECKING:  # torch is imported by the differentiable path only
    from coplan.planning.differentiable import DifferentiablePlan


@overload
def plan(scene: Scene, predictor: Predictor | None = ..., config: PlanConfig = ..., *,
         goal_xy: np.ndarray | None = ..., differentiable: Literal[False] = ...) -> PlanResult: ...


@overload
def plan(scene: Scene, predictor: Predictor | None = ..., config: PlanConfig = ..., *,
         goal_xy: np.ndarray | None = ..., differentiable: Literal[True]) -> "DifferentiablePlan": ...


def plan(scene: Scene, predictor: Predictor | None = None, config: PlanConfig = PlanConfig(), *,
         goal_xy: np.ndarray | None = None, differentiable: bool = False):
    """Plan the ego's next 5 s in ``scene`` (the stages: ``coplan.planning.stages``).

    Args:
        scene: the current scene (global frame), e.g. a ``Sample.scene`` or a simulator step.
        predictor: any ``predictors.base.Predictor``, or the name of a built-in one
            (``predictors.named.PREDICTOR_NAMES``: "cv", "comtp"); default constant velocity (6 modes).
        config: ``PlanConfig``; ``Scene.dt`` must equal its ``lattice.dt`` [s].
        goal_xy: [2] (or [G,2], a set of goals) a point to route towards (chooses the branch at
            forks); default: keep
            the lane, straight ahead where it can.
        differentiable: True returns :func:`plan_differentiable`'s ``DifferentiablePlan``
            (torch tensors of the QP-refined plan with gradients; its ``.result`` is the
            ``PlanResult``) instead of the ``PlanResult``.
    Returns:
        ``PlanResult``. No feasible candidate: the emergency stop is chosen and
        ``solver.fallback_reason`` says so.
    Raises:
        RouteError: the ego is off the map or has no route.
        ShapeError: a malformed scene (a ``Scene.dt`` or time grid other than the lattice's
            step), a goal that is not [2] / [G,2] finite, or NaN predictions.
        ConfigError: a config that is not a valid ``PlanConfig`` (e.g. ``deadline_ms`` NaN, inf
            or <= 0), an unknown predictor name (the message lists the built-in ones).
    Arguments are checked before any work (``coplan.planning.validate``).
    """
    predictor = check_plan_arguments(scene, predictor, config, goal_xy, differentiable)
    if differentiable:
        from coplan.planning.differentiable import plan_differentiable

        return plan_differentiable(scene, predictor, config, goal_xy=goal_xy)
    stages = run_stages(scene, predictor, config, goal_xy)
    # 5. refinement
    t = time.perf_counter()
    solver = skip_reason(stages, config)
    if solver is None:
        # RefineProblem.create validated the problem: the refiner does not check it again
        trajectory, solver = refiner_for(config).refine(refine_problem(scene, stages, config), validate=False)
    else:
        trajectory = stages.reference
    stages.timings["refinement"] = time.perf_counter() - t
    return assemble_result(stages, trajectory, solver)
