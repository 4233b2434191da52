"""coplan.plan's arguments (issue 15): each bad one is refused with its name; a scene with only the ego plans."""
import dataclasses

import numpy as np
import pytest

import coplan
import coplan.route
from coplan.candidates import LatticeConfig
from coplan.errors import ConfigError, ShapeError
from coplan.types import AgentState

COMPACT = coplan.PlanConfig(lattice=LatticeConfig.compact(), refine="none")


def ego_only(scene):
    """``scene`` with every agent but the ego removed (no targets, no infrastructure prediction)."""
    e = np.array([scene.ego_index])
    future = None if scene.future is None else scene.future[e]
    future_valid = None if scene.future_valid is None else scene.future_valid[e]
    return dataclasses.replace(scene, fused=scene.fused.select(e), provenance=scene.provenance[e],
                               infra_partner=np.full(1, -1, np.int32), ego_index=0,
                               target_indices=np.zeros(0, np.int32), future=future, future_valid=future_valid,
                               infra_prediction=None).validate()


# ---------------------------------------------------------------------------------- Scene.dt
def test_scene_dt_other_than_the_lattice_step_is_refused(scene):
    with pytest.raises(ShapeError, match=r"Scene.dt is 0.1 s but the plan steps at LatticeConfig.dt = 0.2 s"):
        coplan.plan(dataclasses.replace(scene, dt=0.1), config=COMPACT)
    for bad in (float("nan"), float("inf"), -0.2):
        with pytest.raises(ShapeError, match="Scene.dt must be a finite number of seconds > 0"):
            coplan.plan(dataclasses.replace(scene, dt=bad), config=COMPACT)


def test_scene_time_grid_other_than_its_dt_is_refused(scene):
    fused = dataclasses.replace(scene.fused, timestamps=scene.fused.timestamps[0] + 0.1 * np.arange(16))
    shifted = dataclasses.replace(scene, fused=fused,
                                  vehicle=dataclasses.replace(scene.vehicle, timestamps=fused.timestamps),
                                  infrastructure=dataclasses.replace(scene.infrastructure, timestamps=fused.timestamps))
    with pytest.raises(ShapeError, match=r"timestamps must step by Scene.dt = 0.2 s.*0.100 s apart \(15 such steps\)"):
        coplan.plan(shifted, config=COMPACT)


def test_scene_at_the_lattice_step_plans(scene):
    # the same scene at another step plans once the lattice steps at it too (the check is not a blanket refusal)
    assert coplan.plan(scene, config=COMPACT).trajectory.dt == pytest.approx(0.2)


# ---------------------------------------------------------------------------------- config / deadline
@pytest.mark.parametrize("deadline", [float("nan"), float("inf"), -5.0, 0.0, True, "100", np.float32(50.0)])
def test_bad_deadline_is_refused(scene, deadline):
    with pytest.raises(ConfigError, match=r"PlanConfig.deadline_ms must be a finite number > 0 \[ms\] or None"):
        coplan.plan(scene, config=dataclasses.replace(COMPACT, deadline_ms=deadline))


def test_deadline_set_behind_the_frozen_config_is_checked(scene):
    config = dataclasses.replace(COMPACT, deadline_ms=100.0)
    object.__setattr__(config, "deadline_ms", float("nan"))  # what a careless caller might do
    with pytest.raises(ConfigError, match="PlanConfig.deadline_ms"):
        coplan.plan(scene, config=config)


def test_config_of_the_wrong_type_is_refused(scene):
    with pytest.raises(ConfigError, match="config must be a PlanConfig, got dict"):
        coplan.plan(scene, config={"refine": "none"})
    with pytest.raises(ConfigError, match="PlanConfig.lattice must be a LatticeConfig"):
        coplan.plan(scene, config=dataclasses.replace(COMPACT, lattice="compact"))
    with pytest.raises(ShapeError, match="scene must be a coplan.types.Scene, got str"):
        coplan.plan("10001@30", config=COMPACT)
    with pytest.raises(ConfigError, match="differentiable must be True or False, got 'yes'"):
        coplan.plan(scene, config=COMPACT, differentiable="yes")


# ---------------------------------------------------------------------------------- impossible tracks, routes
@pytest.mark.parametrize("column, value, match", [
    (AgentState.VX, 1e200, r"the ego id '.*' has a speed above 150 m/s at history step 15"),
    (AgentState.VX, 300.0, r".*has a speed above 150 m/s"),
    (AgentState.X, 1e300, r".*has a position beyond \+-1e\+08 m"),
])
def test_impossible_ego_state_is_refused_with_the_agent(scene, column, value, match):
    # before: v_x = 1e200 raised OverflowError in coplan.candidates.ego_frenet_state
    states = scene.fused.states.copy()
    states[scene.ego_index, -1, column] = value
    bad = dataclasses.replace(scene, fused=dataclasses.replace(scene.fused, states=states))
    with pytest.raises(ShapeError, match=r"Scene.fused: " + match):
        coplan.plan(bad, config=COMPACT)


@pytest.mark.parametrize("lookahead", [0.0, -5.0, 1e30, float("nan"), float("inf")])
def test_route_lookahead_outside_its_range_is_refused(scene, lookahead):
    # before: 1e30 asked numpy for an array beyond its maximum size (ValueError), NaN was not checked at all
    with pytest.raises(ConfigError, match=r"PlanConfig.route_(lookahead must be a number in \[1, 5000\] m|"
                                          r"lookahead must be finite)"):
        coplan.plan(scene, config=dataclasses.replace(COMPACT, route_lookahead=lookahead))


# ---------------------------------------------------------------------------------- goals
@pytest.mark.parametrize("goal, match", [
    (np.zeros(3), r"got shape \(3,\)"),
    (np.zeros((2, 3)), r"got shape \(2, 3\)"),
    (np.zeros((0, 2)), r"got shape \(0, 2\)"),
    (np.array([np.nan, 0.0]), r"\[nan, 0.0\]"),
    (np.array([1e3, np.inf]), r"inf"),
    (np.array([4.26e5, 1e200]), r"within \+-1e\+08 m"),
    ("north", r"got str 'north'"),
])
def test_bad_goal_is_refused_with_its_shape(scene, goal, match):
    with pytest.raises(ShapeError, match=r"goal_xy must (be 2 finite numbers \[m\]|lie).*" + match):
        coplan.plan(scene, config=COMPACT, goal_xy=goal)


# ---------------------------------------------------------------------------------- predictor names
def test_predictor_by_name_is_the_registry_predictor(scene):
    by_name = coplan.plan(scene, "cv", config=COMPACT)
    from predictors import ConstantVelocity

    by_object = coplan.plan(scene, ConstantVelocity(num_modes=6), config=COMPACT)
    np.testing.assert_array_equal(by_name.trajectory.states, by_object.trajectory.states)
    np.testing.assert_array_equal(by_name.total, by_object.total)


def test_unknown_predictor_name_lists_the_built_in_ones(scene):
    with pytest.raises(ConfigError, match=r"one of the built-in names \['comtp', 'cv'\], got 'kalman'"):
        coplan.plan(scene, "kalman", config=COMPACT)
    with pytest.raises(ConfigError, match="predictor must be a Predictor .* got int"):
        coplan.plan(scene, 3, config=COMPACT)


# ---------------------------------------------------------------------------------- a scene with only the ego
def _predictors():
    from predictors import ConstantVelocity, ConstantVelocityLane
    from predictors.comtp import CoMTPConfig, CoMTPPredictor

    out = {"cv": ConstantVelocity(num_modes=6), "cv_lane": ConstantVelocityLane(num_modes=6)}
    for variant in ("full", "ego_plan", "infra_only", "vehicle_only"):
        config = CoMTPConfig.variant(variant)  # the small size, plan read by the decoder where the variant has one
        out[f"comtp_{variant}"] = CoMTPPredictor.from_config(config, seed=0)
    out["comtp_full_graph"] = CoMTPPredictor.from_config(CoMTPConfig.variant("full", plan_fusion="graph"), seed=0)
    return out


PREDICTORS = _predictors()


@pytest.mark.parametrize("name", sorted(PREDICTORS))
def test_every_predictor_returns_an_empty_prediction_for_an_ego_only_scene(scene, name):
    import torch

    torch.set_num_threads(1)
    predictor, alone = PREDICTORS[name], ego_only(scene)
    k = predictor.num_modes if hasattr(predictor, "num_modes") else predictor.model.config.num_modes
    pred = predictor.predict(alone)
    assert pred.trajectories.shape == (0, k, 25, 2) and pred.agent_ids.shape == (0,)
    plans = np.zeros((3, 25, 6))
    plans[..., 0] = np.linspace(1.0, 25.0, 25)
    conditioned = predictor.predict(alone, plans)
    assert conditioned.trajectories.shape == (3, 0, k, 25, 2) and conditioned.probabilities.shape == (3, 0, k)


@pytest.mark.parametrize("name", ["cv", "comtp_full"])
def test_plan_plans_in_an_ego_only_scene(scene, name):
    result = coplan.plan(ego_only(scene), PREDICTORS[name], coplan.PlanConfig(lattice=LatticeConfig.compact()))
    result.trajectory.validate()
    assert np.isfinite(result.trajectory.states).all()
    assert result.predictions.trajectories.shape[1] == 0
    assert result.solver.fallback_reason is None  # nobody to avoid: no emergency stop, the QP solves


def test_route_cut_a_hair_past_a_vertex_plans(scene):
    # found by tests/fuzz: the lookahead cut left a point 1e-9 m from the previous vertex; FrenetFrame dropped it
    # and the corridor widths had one entry more than the route's s (ValueError in Route.width_at)
    alone = ego_only(scene)
    states = alone.fused.states.copy()
    states[0, -1, AgentState.Y] += 1e-9
    nudged = dataclasses.replace(alone, fused=dataclasses.replace(alone.fused, states=states))
    config = coplan.PlanConfig(lattice=LatticeConfig.compact(), refined_candidates=0, route_lookahead=30.0)
    route = coplan.route.ego_route(nudged, lookahead=30.0)
    assert route.left_width.shape == route.right_width.shape == route.s.shape
    assert np.isfinite(coplan.plan(nudged, config=config).trajectory.states).all()


def test_previous_that_is_not_a_plan_result_is_refused(scene):
    """``previous`` (hysteresis) must be the previous call's PlanResult: a trajectory array is refused by name."""
    result = coplan.plan(scene, config=COMPACT)
    assert coplan.plan(scene, config=COMPACT, previous=result).trajectory is not None
    with pytest.raises(ConfigError, match="previous must be the PlanResult"):
        coplan.plan(scene, config=COMPACT, previous=result.trajectory.xy)
