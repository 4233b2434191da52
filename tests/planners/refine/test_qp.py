"""Tests of planners.refine.problem / .osqp / .cvxpy: the refinement contract, the OSQP QP, its cvxpy statement."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from coplan.errors import ConfigError, ShapeError
from coplan.geometry import FrenetFrame
from coplan.types import PlanState, Trajectory
from planners.refine.cvxpy import build_cvxpy_problem, refine_cvxpy
from planners.refine.osqp import QPRefiner
from planners.refine.problem import (
    Block, RefineConfig, RefineProblem, covering_radius, frenet_jacobian, frenet_to_trajectory,
    obstacles_from_prediction, path_frame,
)

F, DT = 25, 0.2
UTM = np.array([426000.0, 4736000.0])
TIGHT = RefineConfig(eps_abs=1e-9, eps_rel=1e-9, max_iter=100000, polish=True)


def straight_frame(origin=np.zeros(2)) -> FrenetFrame:
    x = np.linspace(-20.0, 200.0, 45)
    return FrenetFrame(np.stack([x, np.zeros_like(x)], axis=-1) + origin)


def curved_frame(origin=np.zeros(2), radius=60.0) -> FrenetFrame:
    phi = np.linspace(-0.3, 2.0, 60)
    pts = np.stack([radius * np.sin(phi), radius * (1.0 - np.cos(phi))], axis=-1)
    return FrenetFrame(pts + origin)


def reference_on(frame: FrenetFrame, speed=10.0, d_of_t=None, s0=0.0, accel=0.0) -> tuple[Trajectory, np.ndarray]:
    """A constant-speed (or constant-accel) reference along ``frame`` at offset d(t), and its current state."""
    t = DT * np.arange(0, F + 1)
    s = s0 + speed * t + 0.5 * accel * t ** 2
    d = np.zeros_like(t) if d_of_t is None else d_of_t(t)
    xy, heading = frame.to_cartesian(s, d)
    states = np.zeros((F + 1, len(PlanState)))
    states[:, :2] = xy
    states[:, PlanState.HEADING] = heading
    states[:, PlanState.SPEED] = speed + accel * t
    states[:, PlanState.ACCEL] = accel
    return Trajectory(states[1:], DT), states[0]


def make_problem(frame=None, speed=10.0, **kwargs) -> RefineProblem:
    frame = straight_frame() if frame is None else frame
    reference, current = reference_on(frame, speed=speed, d_of_t=kwargs.pop("d_of_t", None))
    return RefineProblem.create(reference, current, frame=frame, **kwargs)


def static_obstacle(frame, s, d, steps=F) -> np.ndarray:
    xy, _ = frame.to_cartesian(np.array([s]), np.array([d]))
    return np.repeat(xy[None], steps, axis=1)  # [1,F,2]


# ---------------------------------------------------------------------- contract
def test_refine_problem_create_fills_defaults_and_validates():
    p = make_problem(left=1.5, right=2.0)
    assert p.left.shape == (F,) and np.all(p.left == 1.5) and np.all(p.right == 2.0)
    assert p.obstacles.shape == (0, F, 2) and p.obstacle_radii.shape == (0,)
    assert p.num_steps == F and p.dt == pytest.approx(DT)


@pytest.mark.parametrize("field, value, match", [
    ("left", np.ones(F - 1), r"left must have shape \(25,\), got \(24,\)"),
    ("current", np.ones(5), r"current must have shape \(6,\), got \(5,\)"),
    ("obstacles", np.full((2, F, 2), np.nan), r"obstacles has 100 non-finite values, first at index \(0, 0, 0\)"),
    ("obstacle_weights", np.ones(3), r"obstacle_weights must have shape \(0,\), got \(3,\)"),
    ("right", -np.ones(F), r"right half-widths must be >= 0"),
])
def test_refine_problem_validate_names_the_bad_field(field, value, match):
    p = make_problem()
    with pytest.raises(ShapeError, match=match):
        dataclasses.replace(p, **{field: value}).validate()


def test_refine_problem_rejects_inconsistent_bounds():
    with pytest.raises(ConfigError, match="accel_min <= 0 <= accel_max"):
        make_problem(accel_min=1.0)
    with pytest.raises(ConfigError, match="speed_limit must be finite and > 0"):
        make_problem(speed_limit=0.0)


def test_refine_config_rejects_a_non_convex_setting():
    with pytest.raises(ConfigError, match="track_s must be > 0"):
        RefineConfig(track_s=0.0)
    with pytest.raises(ConfigError, match="rho must be finite and > 0"):
        RefineConfig(rho=0.0)
    with pytest.raises(ConfigError, match="obstacles_per_step must be an integer >= 0"):
        RefineConfig(obstacles_per_step=-1)


def test_covering_radius_covers_the_box_corners():
    assert covering_radius(4.0, 2.0) == pytest.approx(np.hypot(2.0, 1.0))
    r3 = covering_radius(4.8, 1.9, n_circles=3)
    # the corner of the end piece is exactly on the end circle
    assert r3 == pytest.approx(0.5 * np.hypot(1.6, 1.9))


def test_obstacles_from_prediction_keeps_probable_modes_with_their_weights():
    rng = np.random.default_rng(0)
    traj = np.cumsum(rng.normal(1.0, 0.1, (2, 3, F, 2)), axis=2)
    prob = np.array([[0.7, 0.25, 0.05], [0.5, 0.49, 0.01]])
    sizes = np.array([[4.8, 1.9, 1.5], [2.0, 0.8, 1.5]])
    centres, radii, weights = obstacles_from_prediction(traj, prob, sizes, top_k=2, min_probability=0.1, n_circles=2)
    assert centres.shape == (8, F, 2) and radii.shape == (8,) and weights.shape == (8,)
    np.testing.assert_allclose(weights, [0.7, 0.7, 0.25, 0.25, 0.5, 0.5, 0.49, 0.49])
    np.testing.assert_allclose(radii[:4], covering_radius(4.8, 1.9, 2))
    # the two circles of a box straddle the predicted centre
    np.testing.assert_allclose(0.5 * (centres[0] + centres[1]), traj[0, 0], atol=1e-12)
    with pytest.raises(ShapeError, match="NaN predictions are rejected"):
        obstacles_from_prediction(np.full_like(traj, np.nan), prob, sizes)


def test_path_frame_handles_a_reference_at_standstill():
    current = np.array([3.0, 4.0, 0.5, 0.0, 0.0, 0.0])
    states = np.tile(current, (F, 1))
    frame = path_frame(current, Trajectory(states, DT))
    assert frame.length >= 5.0
    np.testing.assert_allclose(frame.heading_at(np.array([1.0])), [0.5])


@pytest.mark.parametrize("origin", [np.zeros(2), UTM])
def test_frenet_jacobian_matches_central_differences(origin):
    frame = curved_frame(origin)
    rng = np.random.default_rng(1)
    s = rng.uniform(1.0, frame.length - 1.0, 50)
    d = rng.uniform(-3.0, 3.0, 50)
    j_s, j_d = frenet_jacobian(frame, s, d)
    h = 1e-5
    fd_s = (frame.to_cartesian(s + h, d)[0] - frame.to_cartesian(s - h, d)[0]) / (2 * h)
    fd_d = (frame.to_cartesian(s, d + h)[0] - frame.to_cartesian(s, d - h)[0]) / (2 * h)
    vertex = np.min(np.abs(s[:, None] - frame.s[None]), axis=1) < 2 * h  # FD straddles a kink there
    tol = 1e-6 if origin is not UTM else 1e-4
    np.testing.assert_allclose(j_s[~vertex], fd_s[~vertex], atol=tol)
    np.testing.assert_allclose(j_d[~vertex], fd_d[~vertex], atol=tol)


# --------------------------------------------------------------------- QP basics
@pytest.mark.parametrize("origin", [np.zeros(2), UTM])
@pytest.mark.parametrize("shape", ["straight", "curved"])
def test_qp_reproduces_a_smooth_feasible_reference(origin, shape):
    frame = straight_frame(origin) if shape == "straight" else curved_frame(origin)
    p = make_problem(frame, speed=8.0)
    traj, info = QPRefiner(TIGHT).refine(p)
    assert info.fallback_reason is None and info.converged and info.solver == "osqp"
    np.testing.assert_allclose(traj.xy, p.reference.xy, atol=1e-6)
    np.testing.assert_allclose(traj.column(PlanState.SPEED), 8.0, rtol=1e-3)  # chords of the polyline
    # the output heading is that of the polyline chords, the reference's that of the blended frame normal
    np.testing.assert_allclose(traj.column(PlanState.HEADING), p.reference.column(PlanState.HEADING),
                               atol=1e-4 if shape == "straight" else 1e-2)
    if shape == "curved":
        kappa = traj.column(PlanState.CURVATURE)[1:-1]  # finite differences of points on polyline chords
        assert np.mean(kappa) == pytest.approx(1.0 / 60.0, rel=0.03)
        np.testing.assert_allclose(kappa, 1.0 / 60.0, rtol=0.25)


def test_qp_keeps_the_corridor():
    p = make_problem(d_of_t=lambda t: 0.9 * np.ones_like(t), left=1.0, right=1.0)
    p = dataclasses.replace(p, reference=reference_on(p.frame, d_of_t=lambda t: 2.5 * np.ones_like(t))[0])
    sol = QPRefiner(TIGHT).solve(p)
    assert sol.ok
    assert sol.d.max() <= 1.0 + 1e-7
    assert sol.d[-1] == pytest.approx(1.0, abs=1e-6)  # pressed against the boundary it cannot cross
    traj, _ = QPRefiner(TIGHT).refine(p)
    _, d_out = p.frame.project(traj.xy)
    assert d_out.max() <= 1.0 + 1e-6


def test_a_start_outside_the_corridor_returns_at_the_heading_limit_instead_of_jumping():
    # the ego already 2.5 m left with a 1 m corridor: the old QP jumped 1.5 m sideways in one 0.2 s step
    # (a 37 deg heading jump); the corridor now follows the fastest return the heading band allows
    p = make_problem(d_of_t=lambda t: 2.5 * np.ones_like(t), left=1.0, right=1.0)
    sol = QPRefiner(TIGHT).solve(p)
    assert sol.ok
    band = np.tan(TIGHT.max_heading_deviation)
    path = 2.0 * np.arange(1, F + 1)  # the reference's 10 m/s
    np.testing.assert_array_less(sol.d, np.maximum(1.0, 2.5 - band * path) + 1e-6)
    assert sol.d[0] > 1.5 and sol.d[-1] == pytest.approx(1.0, abs=1e-6)
    traj, _ = QPRefiner(TIGHT).refine(p)
    assert np.abs(traj.states[:, PlanState.HEADING]).max() <= TIGHT.max_heading_deviation + 0.02


def _rates(p: RefineProblem, s: np.ndarray):
    """Backward differences of s with the current state prepended (independent of the QP's variables)."""
    s0 = p.frame.project(p.current[None, :2])[0][0]
    v = np.diff(s, prepend=s0) / DT
    a = np.diff(v, prepend=p.current[PlanState.SPEED]) / DT
    j = np.diff(a, prepend=p.current[PlanState.ACCEL]) / DT
    return v, a, j


def test_qp_respects_speed_accel_and_jerk_bounds():
    frame = straight_frame()
    reference, current = reference_on(frame, speed=8.0)
    fast, _ = reference_on(frame, speed=8.0)
    t = DT * np.arange(1, F + 1)
    states = fast.states.copy()
    states[:, 0] = 8.0 * t + 1.5 * t ** 2  # the reference speeds up to 23 m/s at 1.5 m/s^2 ... and beyond
    p = RefineProblem.create(Trajectory(states, DT), current, frame=frame, speed_limit=12.0, accel_min=-4.0,
                             accel_max=1.0, jerk_max=2.0)
    sol = QPRefiner(TIGHT).solve(p)
    assert sol.ok
    v, a, j = _rates(p, sol.s)
    np.testing.assert_allclose(v, sol.speed, atol=1e-6)
    np.testing.assert_allclose(a, sol.accel, atol=1e-6)
    assert v.min() >= -1e-6 and v.max() <= 12.0 + 1e-6
    assert v.max() == pytest.approx(12.0, abs=1e-3)  # it does reach the limit the reference exceeds
    assert a.min() >= -4.0 - 1e-6 and a.max() <= 1.0 + 1e-6
    assert np.abs(j).max() <= 2.0 + 1e-6


def test_speed_above_the_limit_is_brought_down_as_fast_as_the_bounds_allow():
    p = make_problem(speed=20.0, speed_limit=12.0, accel_min=-4.0, jerk_max=5.0)
    sol = QPRefiner(TIGHT).solve(p)
    assert sol.ok  # not infeasible although v0 > speed_limit
    v, a, j = _rates(p, sol.s)
    assert a.min() >= -4.0 - 1e-6 and np.abs(j).max() <= 5.0 + 1e-6
    assert v[-1] <= 12.0 + 1e-6 and np.all(np.diff(v[:10]) < 0.0)


def test_qp_stops_before_the_stop_line():
    p = make_problem(speed=8.0, stop_s=25.0, accel_min=-6.0, jerk_max=20.0)
    sol = QPRefiner(TIGHT).solve(p)
    assert sol.ok
    assert sol.s.max() <= 25.0 + 1e-7
    assert sol.s[-1] == pytest.approx(25.0, abs=1e-4)  # the tracking term pulls it up to the line
    assert sol.speed[-2:].max() < 0.5 and sol.speed.min() >= -1e-7


def test_obstacle_beside_the_path_pushes_the_plan_away():
    frame = straight_frame()
    obstacle = static_obstacle(frame, 30.0, 1.0)  # 1 m left of the centre line at s = 30
    free = QPRefiner(TIGHT).solve(make_problem(frame, left=3.0, right=3.0))
    p = make_problem(frame, left=3.0, right=3.0, obstacles=obstacle, obstacle_radii=1.0)
    sol = QPRefiner(TIGHT).solve(p)
    assert sol.ok
    near = np.abs(sol.s - 30.0) < 3.0
    assert sol.d[near].max() < free.d[near].max() - 1.0  # moved right
    clearance = 1.0 + TIGHT.ego_radius + TIGHT.safety_margin
    xy, _ = frame.to_cartesian(sol.s, sol.d)
    dist = np.linalg.norm(xy - obstacle[0], axis=-1)
    assert dist.min() >= clearance - 1e-6  # straight frame: the half-plane is exact in the Frenet plane
    assert sol.slack.max() <= 1e-8


def test_obstacle_on_a_narrow_path_slows_the_plan():
    frame = straight_frame()
    p = make_problem(frame, speed=10.0, left=0.3, right=0.3, obstacles=static_obstacle(frame, 30.0, 0.2),
                     obstacle_radii=1.0)
    sol = QPRefiner(TIGHT).solve(p)
    assert sol.ok
    clearance = 1.0 + TIGHT.ego_radius + TIGHT.safety_margin
    assert sol.s.max() <= 30.0 - clearance + 1e-3  # no room to side-step in the corridor: it yields
    assert sol.speed[-1] < 0.5
    assert sol.slack.max() <= 1e-6


def test_crossing_obstacle_is_yielded_to_and_the_plan_goes_on_after_it_clears():
    frame = straight_frame()
    t = DT * np.arange(1, F + 1)
    d_obs = -6.0 + 4.0 * (t - 1.5)  # crosses the lane from right to left at s = 30, on the lane around t = 3 s
    crossing = frame.to_cartesian(np.full(F, 30.0), d_obs)[0][None]
    p = make_problem(frame, speed=10.0, left=0.5, right=0.5, obstacles=crossing, obstacle_radii=1.0)
    sol = QPRefiner(TIGHT).solve(p)
    assert sol.ok and sol.slack.max() <= 1e-6
    clearance = 1.0 + TIGHT.ego_radius + TIGHT.safety_margin
    on_lane = np.abs(d_obs) < clearance
    assert sol.s[on_lane].max() <= 30.0 - clearance + 1e-3  # behind it while it blocks the lane
    assert sol.s[-1] > 36.0  # and on its way once the lane is clear
    xy, _ = frame.to_cartesian(sol.s, sol.d)
    assert np.linalg.norm(xy - crossing[0], axis=-1).min() >= clearance - 1e-3


def test_unreachable_clearance_degrades_through_the_slack_not_infeasibility():
    frame = straight_frame()
    # a wall of obstacles right on the path at every step: no way to keep the clearance
    wall = frame.to_cartesian(np.linspace(2.0, 50.0, F), np.zeros(F))[0][None]
    p = make_problem(frame, left=0.2, right=0.2, obstacles=wall, obstacle_radii=1.0, jerk_max=2.0)
    sol = QPRefiner(TIGHT).solve(p)
    assert sol.ok and sol.slack.max() > 0.5


def test_infeasible_problem_falls_back_to_the_reference_with_a_reason():
    p = make_problem(speed=15.0, stop_s=3.0, accel_min=-3.0)
    refiner = QPRefiner()
    traj, info = refiner.refine(p)
    assert traj is p.reference
    assert not info.converged and info.fallback_reason is not None
    assert "infeasible" in info.fallback_reason
    # the workspace recovers: the next (feasible) call solves
    traj2, info2 = refiner.refine(make_problem(speed=8.0))
    assert info2.fallback_reason is None


def test_iteration_limit_falls_back_with_a_reason():
    p = make_problem(obstacles=static_obstacle(straight_frame(), 30.0, 1.0), obstacle_radii=1.0)
    traj, info = QPRefiner(RefineConfig(max_iter=5, check_termination=1)).refine(p)
    assert traj is p.reference
    assert "maximum iterations" in info.fallback_reason


def test_time_limit_falls_back_with_a_reason():
    p = make_problem(obstacles=static_obstacle(straight_frame(), 30.0, 1.0), obstacle_radii=1.0)
    traj, info = QPRefiner(RefineConfig(time_limit=1e-7, warm_start=False)).refine(p)
    assert traj is p.reference
    assert "time limit" in info.fallback_reason


def test_non_finite_qp_data_falls_back_instead_of_raising():
    p = make_problem()
    refiner = QPRefiner()
    data = refiner.assemble(p, weights=np.full(8, np.nan))
    z, y, info, _ = refiner.solve_data(data)
    assert info.fallback_reason == "non-finite QP data in p_values"


@pytest.mark.parametrize("rows, bound, value", [("slack", "l", np.inf), ("slack", "l", 5e30),
                                                ("s", "u", -np.inf), ("s", "u", -2e30)])
def test_bounds_beyond_osqp_infinity_fall_back_instead_of_a_stale_solution(rows, bound, value):
    # rows without the other bound (slack: u = +inf, s: l = -inf), so l <= u as given; but osqp 1.1.3 clips l to
    # >= -1e30 and u to <= 1e30 only, the row then fails its validation, OSQP.update keeps the old data and the
    # next solve reports "solved" with the previous problem's solution
    refiner = QPRefiner()
    assert refiner.solve(make_problem()).ok  # a workspace exists: the next data is an update
    data = refiner.assemble(make_problem(speed=8.0, obstacles=static_obstacle(straight_frame(), 30.0, 1.0)))
    row = (data.layout.r_slack if rows == "slack" else data.layout.r_box[Block.S])[3]
    assert np.isinf(data.u[row] if bound == "l" else data.l[row])
    getattr(data, bound)[row] = value
    z, y, info, _ = refiner.solve_data(data)
    assert info.fallback_reason is not None and not info.converged and np.isnan(z).all()
    assert "QP bounds" in info.fallback_reason and "first row" in info.fallback_reason
    assert refiner.solve(make_problem(speed=8.0)).ok  # the workspace is still usable


def _fresh(config, data):
    """The solution of ``data`` by a solver that never saw another problem."""
    return QPRefiner(config).solve_data(data)


def test_warm_workspace_matches_a_fresh_solver_through_changing_data():
    # a sequence of updates that change the bounds (infinite on the open side, and beyond OSQP's infinity
    # there, which OSQP clips), the obstacles (A values) and the weights (P values): each warm solution must be
    # the fresh solver's, never a previous problem's
    frame = straight_frame()
    refiner = QPRefiner(TIGHT)
    problems = [make_problem(frame), make_problem(frame, speed=8.0, obstacles=static_obstacle(frame, 30.0, 1.0),
                                                  obstacle_radii=1.0),
                make_problem(frame, speed=12.0, left=0.8, right=2.5),
                make_problem(frame, speed=9.0, obstacles=static_obstacle(frame, 25.0, -0.5), obstacle_radii=1.5)]
    for i, problem in enumerate(problems * 2):
        weights = TIGHT.weight_vector() * (1.0 + 0.5 * (i % 3))
        data = refiner.assemble(problem, weights=weights)
        open_upper = np.flatnonzero(np.isposinf(data.u))
        data.u[open_upper[::2]] = 5e30  # "no bound" written as a huge number: OSQP clips it to its infinity
        warm = refiner.solve_data(data, frame=problem.frame)
        fresh = _fresh(TIGHT, data)
        assert warm[2].converged and fresh[2].converged, (i, warm[2], fresh[2])
        np.testing.assert_allclose(warm[0], fresh[0], atol=1e-4, err_msg=f"update {i}")  # a stale solution is metres off
    assert len(refiner._workspaces) == 1  # one workspace served them all


def test_data_of_another_layout_gets_its_own_workspace_not_a_refused_update():
    # one refiner, data assembled for another obstacle-slot count on the same (F, dt): OSQP refused the matrix
    # update ("new number of elements out of bounds"), kept the old matrices and solved a mix of two problems
    refiner = QPRefiner(dataclasses.replace(TIGHT, obstacles_per_step=1))
    assert refiner.solve(make_problem()).ok
    other = dataclasses.replace(TIGHT, obstacles_per_step=3)
    data = QPRefiner(other).assemble(make_problem(speed=8.0, obstacles=static_obstacle(straight_frame(), 30.0, 1.0),
                                                  obstacle_radii=1.0))
    z, y, info, _ = refiner.solve_data(data)
    fresh = _fresh(other, data)
    assert info.converged and z.shape == fresh[0].shape == (data.layout.n,)
    np.testing.assert_allclose(z, fresh[0], atol=1e-4)


def test_qp_data_of_the_wrong_size_falls_back_with_the_field():
    refiner = QPRefiner()
    assert refiner.solve(make_problem()).ok
    data = refiner.assemble(make_problem(speed=8.0))
    short = dataclasses.replace(data, a_values=data.a_values[:-3])
    z, y, info, _ = refiner.solve_data(short)
    assert not info.converged and np.isnan(z).all()
    assert info.fallback_reason == f"QP data a_values has shape ({data.a_values.size - 3},), the layout needs " \
                                   f"({data.a_values.size},)"


def test_an_update_osqp_refuses_sets_the_workspace_up_afresh():
    # the workspace reads OSQP's return code: data that OSQP refuses (here l > u, which solve_data would have
    # caught before) is not kept silently; the workspace is set up afresh, and OSQP's setup refuses it loudly
    from osqp.interface import OSQPException

    from planners.refine.osqp import _Workspace

    refiner = QPRefiner(TIGHT)
    good = refiner.assemble(make_problem())
    ws = _Workspace(good.layout, good, refiner._settings)
    bad = refiner.assemble(make_problem(speed=8.0))
    bad.l[0], bad.u[0] = 1.0, 0.0
    with pytest.raises(OSQPException):  # the update was refused (return code 1), the fresh setup raised
        ws.update(bad)
    ws2 = _Workspace(good.layout, good, refiner._settings)
    nxt = refiner.assemble(make_problem(speed=8.0))
    assert ws2.update(nxt) is False and ws2.setups == 1  # an accepted update keeps the workspace


def test_given_frenet_coordinates_skip_the_projection_and_give_the_same_plan():
    frame = curved_frame()
    p = make_problem(frame, d_of_t=lambda t: 0.5 * np.sin(t), obstacles=static_obstacle(frame, 30.0, 1.5),
                     obstacle_radii=1.0)
    s_all, d_all = frame.project(np.vstack([p.current[None, :2], p.reference.xy]))
    given = dataclasses.replace(p, frenet=np.stack([s_all, d_all], axis=-1)).validate()
    a, b = QPRefiner(TIGHT).solve(p), QPRefiner(TIGHT).solve(given)
    np.testing.assert_allclose(a.z, b.z, atol=1e-9)
    with pytest.raises(ShapeError, match=r"frenet must have shape \(26, 2\), got \(25, 2\)"):
        dataclasses.replace(p, frenet=np.zeros((F, 2))).validate()


def test_structure_is_fixed_and_the_workspace_reused():
    refiner = QPRefiner()
    frame = straight_frame()
    empty = refiner.assemble(make_problem(frame))
    busy = refiner.assemble(make_problem(frame, obstacles=static_obstacle(frame, 30.0, 1.0), obstacle_radii=1.0))
    assert empty.layout is busy.layout
    assert empty.a_values.shape == busy.a_values.shape and empty.p_values.shape == busy.p_values.shape
    assert np.isneginf(empty.l[empty.layout.r_obs]).all()  # unused slots are disabled rows
    assert np.isfinite(busy.l[busy.layout.r_obs]).any()
    refiner.refine(make_problem(frame))
    solver = next(iter(refiner._workspaces.values())).solver
    refiner.refine(make_problem(frame, obstacles=static_obstacle(frame, 30.0, 1.0), obstacle_radii=1.0))
    assert next(iter(refiner._workspaces.values())).solver is solver


def test_warm_start_reduces_iterations_on_a_similar_second_call():
    frame = straight_frame()
    obstacle = static_obstacle(frame, 30.0, 1.0)
    p1 = make_problem(frame, left=3.0, right=3.0, obstacles=obstacle, obstacle_radii=1.0)
    p2 = dataclasses.replace(p1, obstacles=obstacle + np.array([0.3, -0.1]))
    cold = QPRefiner(RefineConfig(warm_start=False)).solve(p2)
    warm_refiner = QPRefiner()
    warm_refiner.solve(p1)
    warm = warm_refiner.solve(p2)
    assert cold.ok and warm.ok
    assert warm.info.iterations < cold.info.iterations
    np.testing.assert_allclose(warm.s, cold.s, atol=1e-5)


def test_refined_trajectory_columns_are_consistent():
    frame = curved_frame()
    p = make_problem(frame, speed=9.0, d_of_t=lambda t: 0.5 * np.sin(t), left=2.0, right=2.0)
    traj, info = QPRefiner().refine(p)
    assert info.fallback_reason is None
    traj.validate()
    step = np.diff(np.vstack([p.current[:2], traj.xy]), axis=0)
    heading_fd = np.arctan2(step[:, 1], step[:, 0])
    np.testing.assert_allclose(traj.column(PlanState.HEADING)[1:], heading_fd[1:], atol=0.02)
    np.testing.assert_allclose(traj.column(PlanState.SPEED)[1:-1], np.hypot(*step.T)[1:-1] / DT, rtol=0.02)


def test_frenet_to_trajectory_round_trips_positions():
    frame = curved_frame()
    s, d = np.linspace(1, 40, F), np.linspace(0, 1, F)
    traj = frenet_to_trajectory(frame, s, d, np.array([0.0, 0.0, 0.0, 5.0, 0.0, 0.0]), DT, t0=3.0)
    s2, d2 = frame.project(traj.xy)
    np.testing.assert_allclose(s2, s, atol=1e-9)
    np.testing.assert_allclose(d2, d, atol=1e-9)
    assert traj.t0 == 3.0


# ------------------------------------------------------------------------ cvxpy
@pytest.mark.parametrize("case", ["free", "obstacle", "stop_and_bounds", "curved_obstacle"])
def test_direct_osqp_and_cvxpy_statement_agree(case):
    frame = curved_frame() if case == "curved_obstacle" else straight_frame()
    kwargs = dict(left=3.0, right=3.0)
    if case in ("obstacle", "curved_obstacle"):
        s_obs = 30.0
        obstacles = np.concatenate([static_obstacle(frame, s_obs, 1.0), static_obstacle(frame, s_obs + 8.0, -2.0)])
        kwargs.update(obstacles=obstacles, obstacle_radii=np.array([1.0, 0.8]), obstacle_weights=np.array([1.0, 0.6]))
    if case == "stop_and_bounds":
        kwargs.update(stop_s=35.0, speed_limit=9.0, accel_min=-3.0, jerk_max=4.0)
    p = make_problem(frame, speed=10.0, d_of_t=lambda t: 0.8 * np.sin(0.7 * t), **kwargs)
    direct = QPRefiner(TIGHT).solve(p)
    assert direct.ok
    import cvxpy as cp
    prob, v = build_cvxpy_problem(p, TIGHT)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, max_iter=500)
    assert prob.status == cp.OPTIMAL
    np.testing.assert_allclose(direct.s, v.s.value, atol=1e-6)
    np.testing.assert_allclose(direct.d, v.d.value, atol=1e-6)
    np.testing.assert_allclose(direct.accel, v.accel.value, atol=1e-6)


def test_cvxpy_hooks_add_user_constraints_and_costs():
    import cvxpy as cp
    p = make_problem(speed=10.0)
    traj_free, _ = refine_cvxpy(p)
    traj, info = refine_cvxpy(p, extra_constraints=lambda v: [v.s[-1] <= 30.0],
                              extra_cost=lambda v: 10.0 * cp.sum_squares(v.d - 0.5))
    assert info.fallback_reason is None and info.solver == "cvxpy-clarabel"
    s, d = p.frame.project(traj.xy)
    assert s[-1] <= 30.0 + 1e-5 < p.frame.project(traj_free.xy)[0][-1]
    assert d.mean() > 0.2


def test_cvxpy_failure_falls_back():
    p = make_problem(speed=15.0, stop_s=3.0, accel_min=-3.0)
    traj, info = refine_cvxpy(p)
    assert traj is p.reference and "infeasible" in info.fallback_reason


def test_qp_solution_exposes_blocks_in_order():
    refiner = QPRefiner()
    sol = refiner.solve(make_problem())
    layout = refiner.layout(F, DT)
    np.testing.assert_array_equal(sol.jerk, sol.z[layout.ix[Block.JERK]])
    assert sol.z.shape == (layout.n,) and sol.y.shape == (layout.num_rows,)


def test_kkt_solve_handles_dependent_active_rows_without_dense_least_squares(monkeypatch):
    import scipy.linalg
    import scipy.sparse as sp

    from planners.refine.kkt import kkt_solve

    rng = np.random.default_rng(0)
    n = 6
    p = np.diag(rng.uniform(0.5, 2.0, n))
    a = rng.normal(size=(2, n))
    a = np.vstack([a, a[0]])  # the third active row repeats the first: K is singular
    kkt = sp.csc_matrix(np.block([[p, a.T], [a, np.zeros((3, 3))]]))
    rhs = np.concatenate([rng.normal(size=n), np.zeros(3)])  # a backward right-hand side (consistent)
    want = np.linalg.lstsq(kkt.toarray(), rhs, rcond=None)[0]

    def no_dense(*args, **kwargs):
        raise AssertionError("dense least squares should not be needed")

    monkeypatch.setattr(scipy.linalg, "lstsq", no_dense)
    got = kkt_solve(kkt, rhs, num_primal=n)
    np.testing.assert_allclose(got[:n], want[:n], atol=1e-9)  # the primal part is unique
    np.testing.assert_allclose(kkt @ got, rhs, atol=1e-8)
    inconsistent = rhs + np.concatenate([np.zeros(n), [1.0, 0.0, -1.0]])  # rows 0 and 2 ask for different values
    assert kkt_solve(kkt, inconsistent, num_primal=n, dense_fallback=False) is None


# ------------------------------------------------------- heading, stops, followers, box-clear agents
def stopping_reference(frame, v0=5.0, stop_at=10.0, d=0.0):
    """A reference braking from v0 to rest at s = stop_at (quintic stop, then held), at offset d."""
    from coplan.candidates import polyval, quintic_coefficients

    horizon = 2.0 * stop_at / v0
    t = DT * np.arange(0, F + 1)
    c = quintic_coefficients(0.0, v0, 0.0, stop_at, 0.0, 0.0, horizon)
    tc = np.minimum(t, horizon)
    s, v = polyval(c, tc), polyval(c, tc, 1)
    xy, heading = frame.to_cartesian(s, np.full_like(s, d))
    states = np.zeros((F + 1, len(PlanState)))
    states[:, :2], states[:, PlanState.HEADING], states[:, PlanState.SPEED] = xy, heading, v
    states[:, PlanState.ACCEL] = polyval(c, tc, 2)
    return Trajectory(states[1:], DT), states[0]


def follower(frame, s0=-12.0, speed=8.0, d=0.0):
    """[1,F,2] an agent driving up from behind in the ego's lane at constant speed."""
    t = DT * np.arange(1, F + 1)
    return frame.to_cartesian(s0 + speed * t, np.full(F, d))[0][None]


def test_plan_at_standstill_does_not_slide_sideways_or_jump_heading():
    # an ego creeping to a stop 1 m ahead with an obstacle beside it: the old QP moved d while s' was ~0
    # (d and s are independent there), i.e. slid sideways, and the heading of the output jumped by ~90 deg
    frame = straight_frame()
    reference, current = stopping_reference(frame, v0=0.5, stop_at=1.0)
    p = RefineProblem.create(reference, current, frame=frame, left=1.5, right=1.5,
                             obstacles=static_obstacle(frame, 1.0, 1.6), obstacle_radii=1.0)
    sol = QPRefiner(TIGHT).solve(p)
    assert sol.ok
    band = np.tan(TIGHT.max_heading_deviation)
    ds = np.diff(sol.s, prepend=0.0)
    dd = np.diff(sol.d, prepend=0.0)
    assert np.all(np.abs(dd) <= band * np.maximum(ds, 0.0) + 1e-7)  # no lateral motion without forward motion
    traj, _ = QPRefiner(TIGHT).refine(p)
    assert np.abs(traj.states[:, PlanState.HEADING]).max() <= TIGHT.max_heading_deviation + 0.02


def test_refinement_keeps_the_reference_stop_when_an_agent_closes_in_from_behind():
    # the demo-scene failure: the candidate stops before a conflict point, a constant-velocity follower
    # would run into it, and the refinement drove on through the stop to get away from it
    frame = straight_frame()
    reference, current = stopping_reference(frame, v0=5.0, stop_at=10.0)
    p = RefineProblem.create(reference, current, frame=frame, left=1.5, right=1.5, obstacles=follower(frame),
                             obstacle_radii=1.2)
    for config in (TIGHT, dataclasses.replace(TIGHT, ignore_followers=False)):  # ignored, or outweighed by the hold
        sol = QPRefiner(config).solve(p)
        assert sol.ok
        assert sol.s.max() <= 10.0 + 1e-6 and sol.speed[-3:].max() < 0.05
    pushed = QPRefiner(dataclasses.replace(TIGHT, ignore_followers=False, hold_reference_stop=False)).solve(p)
    assert pushed.s.max() > 11.0  # what the two guard against: a follower's half-plane pushes through the stop


def test_agent_closing_in_from_behind_does_not_speed_the_plan_up():
    frame = straight_frame()
    p = make_problem(frame, speed=8.0, left=1.5, right=1.5, obstacles=follower(frame, s0=-10.0, speed=12.0),
                     obstacle_radii=1.2)
    free = QPRefiner(TIGHT).solve(make_problem(frame, speed=8.0, left=1.5, right=1.5))
    sol = QPRefiner(TIGHT).solve(p)
    assert sol.ok
    np.testing.assert_allclose(sol.s, free.s, atol=1e-4)
    np.testing.assert_allclose(sol.d, free.d, atol=1e-4)


def test_an_agent_the_reference_clears_by_the_exact_check_does_not_push_the_plan():
    # a car in the next lane, 3.3 m to the left: inside its one-circle clearance (2.5 + 1.5 m), clear of
    # its box; flagged obstacle_clear by the caller, it keeps the plan no closer than the reference only
    frame = straight_frame()
    t = DT * np.arange(1, F + 1)
    oncoming = frame.to_cartesian(60.0 - 10.0 * t, np.full(F, 3.3))[0][None]
    kwargs = dict(left=1.5, right=1.5, obstacles=oncoming, obstacle_radii=2.5)
    base = QPRefiner(TIGHT).solve(make_problem(frame, left=1.5, right=1.5))
    pushed = QPRefiner(TIGHT).solve(make_problem(frame, **kwargs))
    kept = QPRefiner(TIGHT).solve(make_problem(frame, obstacle_clear=np.array([True]), **kwargs))
    assert pushed.ok and kept.ok
    assert pushed.d.min() < base.d.min() - 0.3  # the circle pushes the plan towards the kerb
    np.testing.assert_allclose(kept.d, base.d, atol=1e-4)
    np.testing.assert_allclose(kept.s, base.s, atol=1e-4)
    xy, _ = frame.to_cartesian(kept.s, kept.d)
    ref_xy, _ = frame.to_cartesian(base.s, base.d)
    assert np.all(np.linalg.norm(xy - oncoming[0], axis=-1) >= np.linalg.norm(ref_xy - oncoming[0], axis=-1) - 1e-6)


def test_oncoming_agent_that_has_driven_past_is_no_longer_yielded_to():
    # no room to side-step an oncoming agent whose clearance the reference enters: the plan yields;
    # once the agent has driven past the point where the reference entered, "stay behind it" would push
    # the plan backwards without end (the old QP stopped dead with metres of slack)
    frame = straight_frame()
    t = DT * np.arange(1, F + 1)
    oncoming = frame.to_cartesian(40.0 - 10.0 * t, np.full(F, 2.0))[0][None]
    p = make_problem(frame, speed=10.0, left=0.3, right=0.3, obstacles=oncoming, obstacle_radii=1.0)
    sol = QPRefiner(TIGHT).solve(p)
    assert sol.ok
    passed = t > 3.0  # it is well behind the ego's start by then
    # only "keep to my side" is left of it: 2.5 m of clearance where the 0.3 m corridor allows 2.3 m
    assert sol.slack.reshape(F, -1)[passed].max() <= 0.2 + 1e-6
    assert sol.s[-1] > 25.0 and sol.speed[-1] > 5.0  # on its way again


def test_qp_config_rejects_bad_heading_and_rest_settings():
    with pytest.raises(ConfigError, match="max_heading_deviation"):
        RefineConfig(max_heading_deviation=2.0)
    with pytest.raises(ConfigError, match="rest_speed"):
        RefineConfig(rest_speed=-1.0)
    assert RefineConfig(max_heading_deviation=None).max_heading_deviation is None


def test_obstacle_clear_is_validated():
    frame = straight_frame()
    with pytest.raises(ShapeError, match="obstacle_clear"):
        make_problem(frame, obstacles=static_obstacle(frame, 30.0, 1.0), obstacle_clear=np.array([1.0]))
