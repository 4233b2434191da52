"""``coplan demo``: the bundled intersection scene planned with a named predictor."""
from __future__ import annotations

import time

from coplan.planning import PlanConfig, plan
from coplan.resources import demo_scene
from predictors.named import load_predictor


def run_demo(predictor: str = "comtp", *, fresh_weights: bool = False, config: PlanConfig = PlanConfig()):
    """Plan the bundled demo scene (``coplan.resources.demo_scene``) with the named predictor.

    Returns ``(scene, result, predictor, seconds)``: the scene (intentions attached), the
    ``PlanResult``, the predictor used and the wall time [s] of loading + planning.
    """
    t = time.perf_counter()
    model = load_predictor(predictor, fresh_weights=fresh_weights)
    scene = demo_scene()
    result = plan(scene, model, config)
    return scene, result, model, time.perf_counter() - t
