"""Tests of planners.refine.casadi: the kinematic-bicycle NLP refiner (ipopt) and the QP statement through qpsol."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from coplan.errors import ConfigError
from coplan.geometry import FrenetFrame
from coplan.types import PlanState, Trajectory
from planners.refine.casadi import NLPConfig, NLPRefiner
from planners.refine.problem import RefineProblem

F, DT = 25, 0.2
UTM = np.array([426000.0, 4736000.0])
CFG = NLPConfig()


def bicycle_rollout(current: np.ndarray, accel: np.ndarray, steer: np.ndarray, wheelbase=2.8) -> Trajectory:
    """A dynamically feasible reference: the NLP's own model integrated with fine Euler steps."""
    x, y, h, v = current[0], current[1], current[PlanState.HEADING], current[PlanState.SPEED]
    out = np.zeros((F, len(PlanState)))
    sub = 50
    for k in range(F):
        for _ in range(sub):
            dt = DT / sub
            x, y = x + v * np.cos(h) * dt, y + v * np.sin(h) * dt
            h, v = h + v * np.tan(steer[k]) / wheelbase * dt, v + accel[k] * dt
        out[k] = [x, y, np.arctan2(np.sin(h), np.cos(h)), v, accel[min(k + 1, F - 1)],
                  np.tan(steer[min(k + 1, F - 1)]) / wheelbase]
    return Trajectory(out, DT)


def route_along(traj: Trajectory, current: np.ndarray) -> FrenetFrame:
    heading = current[PlanState.HEADING]
    back = current[:2] - 10.0 * np.array([np.cos(heading), np.sin(heading)])
    end_h = traj.states[-1, PlanState.HEADING]
    ahead = traj.xy[-1] + 30.0 * np.array([np.cos(end_h), np.sin(end_h)])
    return FrenetFrame(np.vstack([back, current[:2], traj.xy, ahead]))


def make_problem(origin=np.zeros(2), speed=9.0, steer=0.04, **kwargs):
    current = np.array([origin[0], origin[1], 0.3, speed, 0.0, np.tan(steer) / 2.8])
    ref = bicycle_rollout(current, np.zeros(F), np.full(F, steer))
    kwargs.setdefault("left", 2.0)
    kwargs.setdefault("right", 2.0)
    return RefineProblem.create(ref, current, frame=route_along(ref, current), **kwargs)


def test_nlp_config_rejects_bad_values():
    with pytest.raises(ConfigError, match="wheelbase must be finite and > 0"):
        NLPConfig(wheelbase=0.0)
    with pytest.raises(ConfigError, match="max_obstacles must be a non-negative integer"):
        NLPConfig(max_obstacles=-2)


@pytest.mark.parametrize("origin", [np.zeros(2), UTM])
def test_nlp_follows_a_feasible_reference_closely(origin):
    p = make_problem(origin)
    traj, info = NLPRefiner().refine(p)
    assert info.fallback_reason is None and info.converged and info.solver == "casadi"
    assert info.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    # the control-effort terms trade a little tracking for smoothness; centimetres, not metres
    assert np.abs(traj.xy - p.reference.xy).max() < 0.15
    np.testing.assert_allclose(traj.column(PlanState.SPEED), 9.0, atol=0.05)
    np.testing.assert_allclose(traj.column(PlanState.CURVATURE), np.tan(0.04) / 2.8, atol=3e-3)
    traj.validate()


def test_nlp_respects_speed_accel_and_steering_bounds():
    current = np.array([0.0, 0.0, 0.0, 10.0, 0.0, 0.0])
    # a reference that speeds up beyond the limit and turns harder than the steering allows
    ref = bicycle_rollout(current, np.full(F, 2.5), np.full(F, 0.9))
    p = RefineProblem.create(ref, current, frame=route_along(ref, current), left=30.0, right=30.0,
                             speed_limit=13.0, accel_min=-3.0, accel_max=1.5, jerk_max=4.0)
    cfg = NLPConfig(steer_max=0.4)
    traj, info = NLPRefiner(cfg).refine(p)
    assert info.fallback_reason is None
    tol = 1e-5
    assert traj.column(PlanState.SPEED).max() <= 13.0 + tol
    assert traj.column(PlanState.ACCEL).max() <= 1.5 + tol and traj.column(PlanState.ACCEL).min() >= -3.0 - tol
    assert np.abs(traj.column(PlanState.CURVATURE)).max() <= np.tan(0.4) / 2.8 + tol
    jerk = np.diff(traj.column(PlanState.ACCEL)) / DT
    assert np.abs(jerk).max() <= 4.0 + 1e-4


def test_nlp_avoids_an_obstacle_placed_on_the_reference_path():
    p0 = make_problem(speed=9.0, steer=0.0, left=4.0, right=4.0)
    centre = p0.reference.xy[12] + np.array([-0.3, 0.25])  # (almost) on the path, half-way
    obstacles = np.repeat(centre[None, None], F, axis=1)
    p = dataclasses.replace(p0, obstacles=obstacles, obstacle_radii=np.array([1.0]), obstacle_weights=np.array([1.0]))
    traj, info = NLPRefiner(NLPConfig(collision=2000.0)).refine(p)
    assert info.fallback_reason is None
    clearance = 1.0 + CFG.ego_radius + CFG.safety_margin
    dist = np.linalg.norm(traj.xy - centre, axis=-1)
    assert np.linalg.norm(p.reference.xy - centre, axis=-1).min() < 0.5
    assert dist.min() >= clearance - 0.1  # a soft penalty: a few centimetres inside at most


def test_nlp_stops_before_the_stop_line():
    p = make_problem(speed=8.0, steer=0.0, stop_s=30.0, accel_min=-6.0, jerk_max=20.0)
    traj, info = NLPRefiner().refine(p)
    assert info.fallback_reason is None
    s, _ = p.frame.project(traj.xy)
    assert s.max() <= 30.0 + 1e-4


def test_nlp_falls_back_cleanly_on_an_infeasible_problem():
    p = make_problem(speed=20.0, speed_limit=5.0, accel_min=-2.0)  # cannot be below 5 m/s in time
    traj, info = NLPRefiner(NLPConfig(max_iter=100)).refine(p)
    assert traj is p.reference
    assert not info.converged and info.fallback_reason.startswith("ipopt status")


def test_nlp_falls_back_when_iterations_run_out():
    p = make_problem(obstacles=np.zeros((1, F, 2)), obstacle_radii=2.0)
    traj, info = NLPRefiner(NLPConfig(max_iter=1)).refine(p)
    assert traj is p.reference
    assert "Maximum_Iterations_Exceeded" in info.fallback_reason


def test_nlp_falls_back_when_the_time_limit_is_hit():
    p = make_problem(obstacles=np.zeros((1, F, 2)), obstacle_radii=2.0)
    traj, info = NLPRefiner(NLPConfig(time_limit=1e-6)).refine(p)
    assert traj is p.reference
    assert "WallTime" in info.fallback_reason or "CpuTime" in info.fallback_reason


def test_nlp_falls_back_when_the_solver_raises(monkeypatch):
    refiner = NLPRefiner()
    p = make_problem()
    nlp = refiner.nlp(F, DT)

    def broken(**_):
        raise RuntimeError("simulated ipopt crash")

    monkeypatch.setattr(nlp, "solver", broken)
    traj, info = refiner.refine(p)
    assert traj is p.reference
    assert info.fallback_reason == "casadi/ipopt raised RuntimeError: simulated ipopt crash"


def test_nlp_is_built_once_and_only_solved_afterwards():
    refiner = NLPRefiner()
    p = make_problem()
    refiner.refine(p)
    solver = refiner.nlp(F, DT).solver
    refiner.refine(dataclasses.replace(p, left=np.full(F, 1.5)))
    assert refiner.nlp(F, DT).solver is solver and len(refiner._nlps) == 1


def test_nlp_keeps_the_closest_obstacles_when_there_are_more_than_slots():
    p = make_problem()
    far = np.full((5, F, 2), 500.0)
    near = np.repeat(p.reference.xy[None, 10:11] + np.array([0.0, 3.0]), F, axis=1)
    obstacles = np.concatenate([far, near])
    p = dataclasses.replace(p, obstacles=obstacles, obstacle_radii=np.ones(6), obstacle_weights=np.ones(6))
    refiner = NLPRefiner(NLPConfig(max_obstacles=2))
    chosen = refiner._select_obstacles(p)
    assert 5 in chosen.tolist() and len(chosen) == 2
    assert refiner.refine(p)[1].fallback_reason is None


def test_replanning_the_same_instant_starts_from_the_previous_solution():
    # a reference the NLP must change (too fast, turning too hard), so the solve takes some iterations
    current = np.array([0.0, 0.0, 0.0, 10.0, 0.0, 0.0])
    ref = bicycle_rollout(current, np.full(F, 2.5), np.full(F, 0.9))
    p = RefineProblem.create(ref, current, frame=route_along(ref, current), left=30.0, right=30.0,
                             speed_limit=11.0)
    refiner = NLPRefiner()
    first, info1 = refiner.refine(p)
    again, info2 = refiner.refine(dataclasses.replace(p, frame=FrenetFrame(p.frame.points.copy())))  # same by value
    assert info1.fallback_reason is None and info2.fallback_reason is None
    assert info2.iterations < info1.iterations
    np.testing.assert_allclose(again.xy, first.xy, atol=0.05)
    moved = dataclasses.replace(p, current=p.current + np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0]))
    _, info3 = refiner.refine(moved)  # another instant: from the reference again
    assert info3.iterations > info2.iterations


def test_nlp_keeps_the_reference_stop_when_an_agent_closes_in_from_behind():
    # the reference brakes from 5 m/s to rest after 10 m (the bicycle model, straight); a follower drives
    # up from behind at 8 m/s: its collision penalty used to push the plan through the stop
    current = np.array([0.0, 0.0, 0.0, 5.0, 0.0, 0.0])
    accel = np.where(DT * np.arange(F) < 4.0, -1.25, 0.0)  # 5 m/s -> 0 in 4 s: 10 m
    ref = bicycle_rollout(current, accel, np.zeros(F))
    frame = FrenetFrame(np.array([[-40.0, 0.0], [200.0, 0.0]]))
    t = DT * np.arange(1, F + 1)
    behind = np.stack([-12.0 + 8.0 * t, np.zeros(F)], axis=-1)[None]
    p = RefineProblem.create(ref, current, frame=frame, left=2.0, right=2.0, obstacles=behind, obstacle_radii=1.2)
    s_rest = float(ref.states[:, 0].max())
    traj, info = NLPRefiner(CFG).refine(p)
    assert info.fallback_reason is None
    assert traj.states[:, 0].max() <= s_rest + 1e-3 and traj.states[-1, PlanState.SPEED] < 0.2
    # without ignoring it, the stop bound holds the plan against its penalty (or ipopt gives up on the
    # contest and the reference comes back): either way the stop is kept
    traj, _ = NLPRefiner(dataclasses.replace(CFG, ignore_followers=False)).refine(p)
    assert traj.states[:, 0].max() <= s_rest + 1e-3


# ------------------------------------------------------------ the QP statement through qpsol
def test_casadi_qp_refiner_gives_the_osqp_plan_as_a_validated_trajectory():
    from planners.refine.casadi import CasadiQPRefiner
    from planners.refine.osqp import QPRefiner
    from planners.refine.problem import RefineConfig

    tight = RefineConfig(eps_abs=1e-9, eps_rel=1e-9, max_iter=100000)
    p = make_problem(left=3.0, obstacles=np.tile(np.array([[[20.0, 4.5]]]), (1, F, 1)), obstacle_radii=1.0)
    want, _ = QPRefiner(tight).refine(p)
    for plugin in ("highs", "qpoases"):  # exact active-set solvers both
        traj, info = CasadiQPRefiner(tight, plugin=plugin).refine(p)
        assert info.fallback_reason is None and info.converged and info.solver == f"casadi-{plugin}"
        traj.validate()
        np.testing.assert_allclose(traj.xy, want.xy, atol=1e-6)


def test_casadi_qp_refiner_checks_its_arguments():
    from planners.refine.casadi import CasadiQPRefiner

    with pytest.raises(ConfigError, match="no conic plugin 'nosuchsolver'"):
        CasadiQPRefiner(plugin="nosuchsolver")
    with pytest.raises(ConfigError, match="expects a RefineConfig, got NLPConfig"):
        CasadiQPRefiner(CFG)


def test_casadi_qp_refiner_falls_back_on_an_infeasible_problem():
    from planners.refine.casadi import CasadiQPRefiner

    p = make_problem(speed=20.0, speed_limit=25.0, stop_s=3.0, accel_min=-2.0)
    traj, info = CasadiQPRefiner().refine(p)
    assert traj is p.reference and not info.converged and "Infeasible" in info.fallback_reason
