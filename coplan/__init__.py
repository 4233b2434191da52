"""coplan: cooperative (V2X) trajectory prediction coupled with motion planning at intersections.

    import coplan
    result = coplan.plan(scene)                          # -> coplan.types.PlanResult
    prediction = coplan.predict_conditioned(scene, plans)
    diff = coplan.plan_differentiable(scene)             # torch tensors with gradients (DifferentiablePlan)

``plan``, ``predict_conditioned`` and ``PlanConfig`` load the planner and predictor stack
on first use, so ``import coplan`` stays light.
"""
__version__ = "0.1.0"

_API = ("plan", "predict_conditioned", "plan_differentiable", "PlanConfig")


def __getattr__(name):
    if name in _API:
        from coplan import api

        return getattr(api, name)
    raise AttributeError(f"module 'coplan' has no attribute {name!r}")


__all__ = list(_API)
