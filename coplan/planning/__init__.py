"""The predict-then-plan pipeline behind ``coplan.plan`` (``coplan.api`` is its public face).

    config.py          PlanConfig
    stages.py          the stages, numbered as they run: validate, route, candidates, prediction,
                       scoring, refinement
    prediction.py      stage 3: every candidate, drafted then the best in full, two-stage, or the
                       prior alone, within the deadline
    plan.py            plan()
    differentiable.py  plan_differentiable(), DifferentiablePlan, TorchPrediction (imports torch)
    report.py          the score table as text, a plan against the ground truth, prediction shifts
"""
from coplan.planning.config import REFINERS, PlanConfig
from coplan.planning.plan import plan
from coplan.planning.prediction import default_predictor, predict_conditioned
from coplan.planning.stages import reset_refiners

__all__ = ["PlanConfig", "REFINERS", "default_predictor", "plan", "predict_conditioned", "reset_refiners"]
