"""Who predicts: the Predictor protocol, Co-MTP, the constant-velocity baselines, metrics.

    from predictors import ConstantVelocity, ConstantVelocityLane, PredictionMetrics
    from predictors.comtp import CoMTPConfig, CoMTPPredictor

``predictors`` imports only the core of ``coplan``, never ``planners``.
"""
from predictors.base import Predictor, plan_states, predicted_agents
from predictors.baselines import ConstantVelocity, ConstantVelocityLane
from predictors.metrics import PredictionMetrics, evaluate_predictor, min_ade_fde_mr

__all__ = ["ConstantVelocity", "ConstantVelocityLane", "PredictionMetrics", "Predictor", "evaluate_predictor",
           "min_ade_fde_mr", "plan_states", "predicted_agents"]
