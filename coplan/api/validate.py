"""Stage 0 of ``coplan.plan``: its arguments checked before any work, with errors that name them.

    predictor = check_plan_arguments(scene, predictor, config, goal_xy, differentiable)

Every rejection names the argument (``scene``, ``Scene.dt``, ``predictor``, ``config``,
``PlanConfig.deadline_ms``, ``goal_xy``, ``differentiable``) and the value received; ``plan``
never goes on with an argument it would ignore or misread.
"""
from __future__ import annotations

import dataclasses
import math
from functools import lru_cache

import numpy as np

from coplan.errors import ConfigError, ShapeError
from coplan.api.config import PlanConfig
from coplan.types import AgentState, Scene
from predictors.base import Predictor
from predictors.named import PREDICTOR_NAMES, load_predictor

DT_TOLERANCE = 1e-6  # [s] a Scene.dt this close to the lattice's step is the same step
GRID_TOLERANCE = 1e-3  # [s] the same for time-grid steps (epoch timestamps ~1.6e9 s carry ~2e-7 s of rounding)
MAX_SPEED = 150.0  # [m/s] (540 km/h) beyond any road user: a faster track is a data error, not traffic
MIN_LOOKAHEAD, MAX_LOOKAHEAD = 1.0, 5000.0  # [m] the route lengths PlanConfig.route_lookahead may ask for
MAX_COORDINATE = 1e8  # [m] |x|, |y| beyond any map frame (UTM northings are < 1e7 m)


@lru_cache(maxsize=None)
def predictor_by_name(name: str) -> Predictor:
    """The built-in predictor ``name`` (``predictors.named.PREDICTOR_NAMES``), built once per process.

    Raises:
        ConfigError: an unknown name (the message lists the names), or "comtp" without its checkpoint.
    """
    return load_predictor(name)


def resolve_predictor(predictor) -> Predictor | None:
    """``predictor`` as ``plan`` uses it: None (the default), a Predictor, or a built-in's name.

    Raises:
        ConfigError: a name that is not built in, or an object without a ``predict`` method.
    """
    if predictor is None:
        return None
    if isinstance(predictor, str):
        if predictor not in PREDICTOR_NAMES:
            raise ConfigError(f"predictor must be a Predictor or one of the built-in names {list(PREDICTOR_NAMES)}, "
                              f"got {predictor!r}")
        return predictor_by_name(predictor)
    if not callable(getattr(predictor, "predict", None)):
        raise ConfigError(f"predictor must be a Predictor (an object with predict(scene, ego_plans)) or one of the "
                          f"built-in names {list(PREDICTOR_NAMES)}, got {type(predictor).__name__}")
    return predictor


def check_scene_step(scene: Scene, config: PlanConfig) -> None:
    """``Scene.dt`` and the scene's time grid must be the lattice's step ``config.lattice.dt`` [s].

    The candidates, the predictors and the scoring all step at ``config.lattice.dt``; a scene
    sampled at another step would be read at the wrong times, so it is refused (resample the
    scene, or set ``LatticeConfig.dt``).
    """
    dt = scene.dt
    if isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating, np.integer)) or not math.isfinite(dt) \
            or dt <= 0:
        raise ShapeError(f"Scene.dt must be a finite number of seconds > 0, got {dt!r}")
    step = config.lattice.dt
    if abs(float(dt) - step) > DT_TOLERANCE:
        raise ShapeError(f"Scene.dt is {float(dt):g} s but the plan steps at LatticeConfig.dt = {step:g} s: resample "
                         f"the scene to {step:g} s steps (or configure the lattice's dt)")
    stamps = np.asarray(scene.fused.timestamps, dtype=np.float64)
    if stamps.size > 1:
        steps = np.diff(stamps)
        bad = np.flatnonzero(~(np.abs(steps - step) <= GRID_TOLERANCE))
        if bad.size:
            i = int(bad[0])
            raise ShapeError(f"Scene.fused.timestamps must step by Scene.dt = {float(dt):g} s, but history steps "
                             f"{i} -> {i + 1} are {steps[i]:.3f} s apart ({bad.size} such steps)")


def check_scene_magnitudes(scene: Scene) -> None:
    """Every valid fused state must be physically possible: |x|, |y| <= ``MAX_COORDINATE`` [m] and
    speed <= ``MAX_SPEED`` [m/s] (``Scene.validate`` has checked they are finite). A track beyond
    them is a data error that would overflow the geometry, so it is refused with its agent id."""
    fused = scene.fused
    xy = fused.states[..., AgentState.X:AgentState.Y + 1]
    speed = np.hypot(fused.states[..., AgentState.VX], fused.states[..., AgentState.VY])
    for what, bad in ((f"a position beyond +-{MAX_COORDINATE:g} m", np.any(np.abs(xy) > MAX_COORDINATE, axis=-1)),
                      (f"a speed above {MAX_SPEED:g} m/s", speed > MAX_SPEED)):
        bad &= fused.valid
        if bad.any():
            a, t = (int(i) for i in np.argwhere(bad)[0])
            role = "the ego" if a == scene.ego_index else "agent"
            raise ShapeError(f"Scene.fused: {role} id {str(fused.ids[a])!r} has {what} at history step {t} "
                             f"(x, y = {xy[a, t, 0]:.6g}, {xy[a, t, 1]:.6g} m; speed {speed[a, t]:.6g} m/s)")


def check_plan_config(config) -> PlanConfig:
    """``config`` must be a ``PlanConfig`` whose fields pass its own checks (re-run here, so that a
    config changed behind the frozen dataclass's back is refused too)."""
    if not isinstance(config, PlanConfig):
        raise ConfigError(f"config must be a PlanConfig, got {type(config).__name__}")
    deadline = config.deadline_ms
    if isinstance(deadline, bool):
        raise ConfigError(f"PlanConfig.deadline_ms must be a finite number > 0 [ms] or None, got {deadline!r}")
    config.__post_init__()
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"PlanConfig.{f.name} must be finite, got {value!r}")
    lookahead = config.route_lookahead
    if isinstance(lookahead, bool) or not isinstance(lookahead, (int, float)) \
            or not MIN_LOOKAHEAD <= lookahead <= MAX_LOOKAHEAD:
        raise ConfigError(f"PlanConfig.route_lookahead must be a number in [{MIN_LOOKAHEAD:g}, {MAX_LOOKAHEAD:g}] m, "
                          f"got {lookahead!r}")
    return config


def check_goal(goal_xy) -> None:
    """``goal_xy``: None, [2] or [G,2] finite numbers [m] within ``MAX_COORDINATE`` (the route's goal points)."""
    if goal_xy is None:
        return
    try:
        goal = np.asarray(goal_xy, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"goal_xy must be 2 finite numbers [m] (or [G,2] for a set of goals), got "
                         f"{type(goal_xy).__name__} {goal_xy!r:.80}") from exc
    if not (goal.shape == (2,) or (goal.ndim == 2 and goal.shape[0] >= 1 and goal.shape[1] == 2)) \
            or not np.all(np.isfinite(goal)):
        raise ShapeError(f"goal_xy must be 2 finite numbers [m] (or [G,2] for a set of goals), got shape "
                         f"{goal.shape}: {np.ravel(goal)[:6].tolist()}")
    if np.any(np.abs(goal) > MAX_COORDINATE):
        raise ShapeError(f"goal_xy must lie within +-{MAX_COORDINATE:g} m (a map frame), got "
                         f"{np.ravel(goal)[:6].tolist()}")


def check_plan_arguments(scene, predictor, config, goal_xy, differentiable) -> Predictor | None:
    """Check every argument of ``plan`` (see the module doc); returns the predictor to use (None: default).

    Raises:
        ShapeError: ``scene`` is not a Scene, is malformed (``Scene.validate``), its ``dt`` or
            time grid differs from the lattice's step, a track is beyond ``MAX_COORDINATE`` /
            ``MAX_SPEED``, or ``goal_xy`` is not [2] / [G,2] finite.
        ConfigError: ``config`` is not a valid PlanConfig, ``predictor`` is neither a Predictor nor
            a built-in name, ``differentiable`` is not a bool.
    """
    if not isinstance(scene, Scene):
        raise ShapeError(f"scene must be a coplan.types.Scene, got {type(scene).__name__}")
    config = check_plan_config(config)
    if not isinstance(differentiable, (bool, np.bool_)):
        raise ConfigError(f"differentiable must be True or False, got {differentiable!r}")
    check_scene_step(scene, config)
    scene.validate()  # finite, consistent arrays (plan's stage 0 runs it too; the checks below need it)
    check_scene_magnitudes(scene)
    check_goal(goal_xy)
    return resolve_predictor(predictor)


__all__ = ["MAX_COORDINATE", "MAX_SPEED", "MAX_LOOKAHEAD", "MIN_LOOKAHEAD", "check_plan_arguments", "check_plan_config", "check_goal",
           "check_scene_magnitudes", "check_scene_step", "predictor_by_name", "resolve_predictor"]
