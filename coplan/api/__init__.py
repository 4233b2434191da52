"""The public face of the predict-then-plan API: ``coplan.plan``, ``coplan.plan_differentiable``,
``coplan.predict_conditioned`` and ``coplan.PlanConfig``.

    import coplan
    result = coplan.plan(scene)                       # constant-velocity predictor, OSQP refinement
    result = coplan.plan(scene, predictor=my_predictor, config=coplan.PlanConfig(refine="casadi"))
    result = coplan.plan(scene, predictor="comtp")     # a built-in predictor by name ("cv", "comtp")
    result = coplan.plan(scene, config=coplan.PlanConfig(lattice=LatticeConfig.compact()))   # ~32 candidates
    result.trajectory          # Trajectory [25,6] the refined plan (PlanState columns)
    result.predictions         # Prediction [C,A,K,25,2]: the others' futures under each candidate
    result.scores, result.metric_names, result.total, result.solver, result.timings

    diff = coplan.plan(scene, differentiable=True)    # == plan_differentiable(scene): a DifferentiablePlan
    diff.xy                    # torch [25,2] refined positions; backward() reaches diff.weights,
    diff.trajectories          # ... the chosen candidate's predicted trajectories [A,K,25,2]
    diff.probabilities         # ... and their mode probabilities [A,K]

The stages (validate, route, candidates, prediction, scoring, refinement; each timed in
``PlanResult.timings`` [s]) are in ``coplan.api.stages``; the differentiable option in
``coplan.api.differentiable`` (it imports torch on first use).

The package is the only place in ``coplan`` where the core, ``predictors`` and ``planners`` meet
(shared/DESIGN.md):

    config.py          PlanConfig, CreepConfig (and planners.safety's SafetyConfig, FollowingConfig)
    stages.py          the stages, numbered as they run: validate, route, candidates, safety,
                       prediction, scoring, creep, hysteresis, refinement (+ the drivable-area check)
    sight.py           VehicleSight: what the ego's sensor sees, for the occluded conflict zones
    creep.py           creeping instead of holding when every moving candidate is gated
    prediction.py      stage 3: every candidate, drafted then the best in full, two-stage, or the
                       prior alone, within the deadline
    validate.py        plan()'s argument checks
    pipeline.py        plan()
    differentiable.py  plan_differentiable(), DifferentiablePlan, TorchPrediction (imports torch)
    report.py          the score table as text, a plan against the ground truth, prediction shifts
    demo.py            what ``coplan demo`` runs
    benchmark.py       the closed-loop benchmark ``coplan benchmark closed-loop`` runs
"""
from __future__ import annotations

from coplan.api.config import REFINERS, CreepConfig, PlanConfig
from coplan.api.pipeline import plan
from coplan.api.prediction import default_predictor, predict_conditioned
from coplan.api.sight import VehicleSight
from coplan.api.stages import reset_refiners
from planners.safety import FollowingConfig, SafetyConfig


def __getattr__(name):
    if name in ("plan_differentiable", "DifferentiablePlan", "TorchPrediction"):
        from coplan.api import differentiable

        return getattr(differentiable, name)
    raise AttributeError(f"module 'coplan.api' has no attribute {name!r}")


__all__ = ["CreepConfig", "DifferentiablePlan", "FollowingConfig", "PlanConfig", "REFINERS", "SafetyConfig",
           "TorchPrediction", "VehicleSight", "default_predictor", "plan", "plan_differentiable",
           "predict_conditioned", "reset_refiners"]
