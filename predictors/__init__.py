"""Who predicts: the Predictor protocol, Co-MTP, the constant-velocity baselines, metrics.

    from predictors import ConstantVelocity, ConstantVelocityLane, PredictionMetrics
    from predictors.comtp import CoMTPConfig, CoMTPPredictor
    from predictors import load_pretrained          # the shipped Co-MTP small (simulated data)

``predictors`` imports only the core of ``coplan``, never ``planners``.
"""
from predictors.base import DraftPredictor, Predictor, plan_states, predicted_agents
from predictors.baselines import ConstantVelocity, ConstantVelocityLane
from predictors.metrics import PredictionMetrics, evaluate_predictor, min_ade_fde_mr



def load_pretrained(name: str = "small", **kwargs):
    """The shipped Co-MTP checkpoint as a ``CoMTPPredictor`` (``predictors.comtp.checkpoint.load_pretrained``).

    Imported lazily, so that ``import predictors`` does not load torch.
    """
    from predictors.comtp.checkpoint import load_pretrained as _load

    return _load(name, **kwargs)


__all__ = ["load_pretrained", "ConstantVelocity", "ConstantVelocityLane", "DraftPredictor", "PredictionMetrics", "Predictor",
           "evaluate_predictor",
           "min_ade_fde_mr", "plan_states", "predicted_agents"]
