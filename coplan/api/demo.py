"""``coplan demo``: the bundled intersection scene planned with a named predictor."""
from __future__ import annotations

import time
from typing import Callable

from coplan.api import PlanConfig, plan
from coplan.resources import demo_scene
from predictors.named import load_predictor


def run_demo(predictor: str = "comtp", *, fresh_weights: bool = False, config: PlanConfig = PlanConfig(),
             on_stage: Callable[[str], None] | None = None):
    """Plan the bundled demo scene (``coplan.resources.demo_scene``) with the named predictor.

    ``on_stage`` (the CLI's progress bar) is called with the name of each stage as it
    starts: "load predictor", "read scene", "plan".

    Returns ``(scene, result, predictor, seconds)``: the scene (intentions attached), the
    ``PlanResult``, the predictor used and the wall time [s] of loading + planning.
    """
    stage = on_stage or (lambda name: None)
    t = time.perf_counter()
    stage("load predictor")
    model = load_predictor(predictor, fresh_weights=fresh_weights)
    stage("read scene")
    scene = demo_scene()
    stage("plan")
    result = plan(scene, model, config)
    return scene, result, model, time.perf_counter() - t
