"""The built-in predictors by name: what ``coplan demo``, the examples and the benchmarks load.

    predictor = load_predictor("comtp")      # the shipped Co-MTP checkpoint; "cv": constant velocity
    predictor_label(predictor)               # "Co-MTP (CoMTPPredictor, shipped checkpoint)"
"""
from __future__ import annotations

from coplan.errors import ConfigError
from predictors.base import Predictor
from predictors.baselines import ConstantVelocity

PREDICTOR_NAMES = ("comtp", "cv")


def load_predictor(name: str = "comtp", *, fresh_weights: bool = False, refine: bool = True) -> Predictor:
    """The predictor of ``coplan demo`` / the examples by name.

    Args:
        name: "comtp": the shipped small Co-MTP checkpoint (``predictors.load_pretrained()``);
              "cv": constant velocity with 6 modes.
        fresh_weights: with "comtp", an UNTRAINED small Co-MTP (seed 0) instead of the
              checkpoint: for checking the plumbing only, never for results.
        refine: with "comtp", False returns the decoder's initial regression without its
              refinement stage (faster; ``CoMTPPredictor.refine``).
    Raises:
        ConfigError: an unknown name, or "comtp" without the shipped checkpoint (the message
            says to use ``cv`` or ``fresh_weights``).
    """
    if name == "cv":
        return ConstantVelocity(num_modes=6)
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


__all__ = ["PREDICTOR_NAMES", "load_predictor", "predictor_label"]
