"""The predict-then-plan pipeline behind ``coplan.plan`` (``coplan.api`` is its public face).

    config.py          PlanConfig, CreepConfig (and planners.safety's SafetyConfig, FollowingConfig)
    stages.py          the stages, numbered as they run: validate, route, candidates, safety,
                       prediction, scoring, creep, hysteresis, refinement (+ the drivable-area check)
    sight.py           VehicleSight: what the ego's sensor sees, for the occluded conflict zones
    creep.py           creeping instead of holding when every moving candidate is gated
    prediction.py      stage 3: every candidate, drafted then the best in full, two-stage, or the
                       prior alone, within the deadline
    plan.py            plan()
    differentiable.py  plan_differentiable(), DifferentiablePlan, TorchPrediction (imports torch)
    report.py          the score table as text, a plan against the ground truth, prediction shifts
"""
from coplan.planning.config import REFINERS, CreepConfig, PlanConfig
from coplan.planning.plan import plan
from coplan.planning.prediction import default_predictor, predict_conditioned
from coplan.planning.sight import VehicleSight
from coplan.planning.stages import reset_refiners
from planners.safety import FollowingConfig, SafetyConfig

__all__ = ["CreepConfig", "FollowingConfig", "PlanConfig", "REFINERS", "SafetyConfig", "default_predictor", "plan",
           "predict_conditioned", "reset_refiners", "VehicleSight"]
