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
``PlanResult.timings`` [s]) are in ``coplan.planning.stages``; the differentiable option in
``coplan.planning.differentiable`` (it imports torch on first use).
"""
from __future__ import annotations

from coplan.planning import PlanConfig, default_predictor, plan, predict_conditioned


def __getattr__(name):
    if name in ("plan_differentiable", "DifferentiablePlan", "TorchPrediction"):
        from coplan.planning import differentiable

        return getattr(differentiable, name)
    raise AttributeError(f"module 'coplan.api' has no attribute {name!r}")


__all__ = ["DifferentiablePlan", "PlanConfig", "TorchPrediction", "default_predictor", "plan", "plan_differentiable",
           "predict_conditioned"]
