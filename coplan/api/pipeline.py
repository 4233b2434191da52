"""``plan``: the predict-then-plan pipeline of ``coplan.plan`` (stages in ``coplan.api.stages``)."""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Literal, overload

import numpy as np

from coplan.errors import ConfigError
from coplan.api.config import PlanConfig
from coplan.api.stages import (assemble_result, check_drivable, refine_problem, refiner_for, run_stages,
                                    skip_reason)
from coplan.api.validate import check_plan_arguments
from coplan.types import PlanResult, Scene
from predictors.base import Predictor

if TYPE_CHECKING:  # torch is imported by the differentiable path only
    from coplan.api.differentiable import DifferentiablePlan


@overload
def plan(scene: Scene, predictor: Predictor | None = ..., config: PlanConfig = ..., *,
         goal_xy: np.ndarray | None = ..., previous: PlanResult | None = ...,
         differentiable: Literal[False] = ...) -> PlanResult: ...


@overload
def plan(scene: Scene, predictor: Predictor | None = ..., config: PlanConfig = ..., *,
         goal_xy: np.ndarray | None = ..., previous: PlanResult | None = ...,
         differentiable: Literal[True]) -> "DifferentiablePlan": ...


def plan(scene: Scene, predictor: Predictor | None = None, config: PlanConfig = PlanConfig(), *,
         goal_xy: np.ndarray | None = None, previous: PlanResult | None = None, differentiable: bool = False):
    """Plan the ego's next 5 s in ``scene`` (the stages: ``coplan.api.stages``).

    Args:
        scene: the current scene (global frame), e.g. a ``Sample.scene`` or a simulator step.
        predictor: any ``predictors.base.Predictor``, or the name of a built-in one
            (``predictors.named.PREDICTOR_NAMES``: "cv", "comtp"); default constant velocity (6 modes).
        config: ``PlanConfig``; ``Scene.dt`` must equal its ``lattice.dt`` [s].
        goal_xy: [2] a point [m] to route towards, or [G,2] a set of goal points (the route
            takes the one it reaches at least cost; ``coplan.route.ego_route``): it chooses the
            branch at forks and the lane changes; a goal off the lane graph is projected to the
            nearest reachable lane point with a ``RouteWarning``. Default: keep the lane,
            straight ahead where it can.
        previous: the ``PlanResult`` of the previous call (replanning): the candidate closest to
            its continuation is kept unless another is better by more than
            ``config.hysteresis_margin`` (``coplan.api.stages.keep_previous``;
            ``result.safety.kept_previous``). None: the best is taken.
        differentiable: True returns :func:`plan_differentiable`'s ``DifferentiablePlan``
            (torch tensors of the QP-refined plan with gradients; its ``.result`` is the
            ``PlanResult``) instead of the ``PlanResult``; it ignores ``previous``.
    Returns:
        ``PlanResult``. Every candidate gated: a slow creep when one is safe
        (``coplan.api.creep``), else the emergency stop; ``solver.fallback_reason`` says which.
        A refined plan that leaves the map's drivable area is replaced by its candidate
        (``solver.fallback_reason`` says so). ``result.safety`` holds what the safety layer did.
    Raises:
        RouteError: the ego is off the map or has no route.
        ShapeError: a malformed scene (a ``Scene.dt`` or time grid other than the lattice's
            step), a goal that is not [2] / [G,2] finite, or NaN predictions.
        ConfigError: a config that is not a valid ``PlanConfig`` (e.g. ``deadline_ms`` NaN, inf
            or <= 0), an unknown predictor name (the message lists the built-in ones).
    Arguments are checked before any work (``coplan.api.validate``).
    """
    predictor = check_plan_arguments(scene, predictor, config, goal_xy, differentiable)
    if previous is not None and not isinstance(previous, PlanResult):
        raise ConfigError(f"plan: previous must be the PlanResult of the previous call or None, got "
                          f"{type(previous).__name__}")
    if differentiable:
        from coplan.api.differentiable import plan_differentiable

        return plan_differentiable(scene, predictor, config, goal_xy=goal_xy)
    stages = run_stages(scene, predictor, config, goal_xy, previous=previous)
    # 5. refinement
    t = time.perf_counter()
    solver = skip_reason(stages, config)
    if solver is None:
        # RefineProblem.create validated the problem: the refiner does not check it again
        trajectory, solver = refiner_for(config).refine(refine_problem(scene, stages, config), validate=False)
        trajectory, solver = check_drivable(scene, stages, trajectory, solver, config)
    else:
        trajectory = stages.reference
    stages.timings["refinement"] = time.perf_counter() - t
    return assemble_result(stages, trajectory, solver)
