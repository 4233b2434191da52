"""One refinement QP through the three solvers of planners.refine: OSQP, CasADi (HiGHS) and cvxpy (Clarabel).

All three are built from the one statement (``planners.refine.problem.assemble``), so they must
agree within their tolerances: OSQP at eps 1e-9 with polishing, HiGHS' active-set QP solver
(exact), Clarabel at gaps and feasibility 1e-12. Positions s, d must agree to 1e-6 m; every
variable of z to 1e-4 (the jerk block is the positions' third difference, 1/dt^3 = 125 times
their error). The problems include ones where the heading band and the stop hold are active.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from coplan.candidates import polyval, quintic_coefficients
from coplan.geometry import FrenetFrame
from coplan.types import PlanState, Trajectory
from planners.refine.casadi import CasadiQPRefiner
from planners.refine.cvxpy import solve_cvxpy
from planners.refine.osqp import QPRefiner
from planners.refine.problem import Block, RefineConfig, RefineProblem

F, DT = 25, 0.2
TIGHT = RefineConfig(eps_abs=1e-9, eps_rel=1e-9, max_iter=100000, polish=True)
CLARABEL = dict(tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, tol_ktratio=1e-12, max_iter=1000)


def straight_frame() -> FrenetFrame:
    x = np.linspace(-20.0, 200.0, 45)
    return FrenetFrame(np.stack([x, np.zeros_like(x)], axis=-1))


def curved_frame(radius=60.0) -> FrenetFrame:
    phi = np.linspace(-0.3, 2.0, 60)
    return FrenetFrame(np.stack([radius * np.sin(phi), radius * (1.0 - np.cos(phi))], axis=-1))


def along(frame: FrenetFrame, s: np.ndarray, d: np.ndarray, speed: np.ndarray, accel=None):
    """(reference [F,6], current [6]) of Frenet samples s, d [F+1] (row 0 the current state)."""
    xy, heading = frame.to_cartesian(s, d)
    states = np.zeros((F + 1, len(PlanState)))
    states[:, :2], states[:, PlanState.HEADING], states[:, PlanState.SPEED] = xy, heading, speed
    states[:, PlanState.ACCEL] = 0.0 if accel is None else accel
    return Trajectory(states[1:], DT), states[0]


def cruising(frame, speed=10.0, d=lambda t: np.zeros_like(t), **kwargs) -> RefineProblem:
    t = DT * np.arange(F + 1)
    reference, current = along(frame, speed * t, d(t), np.full(F + 1, speed))
    return RefineProblem.create(reference, current, frame=frame, **kwargs)


def stopping(frame, v0, stop_at, **kwargs) -> RefineProblem:
    """A reference braking from v0 to rest at s = stop_at (quintic stop, then held)."""
    horizon = 2.0 * stop_at / v0
    tc = np.minimum(DT * np.arange(F + 1), horizon)
    c = quintic_coefficients(0.0, v0, 0.0, stop_at, 0.0, 0.0, horizon)
    reference, current = along(frame, polyval(c, tc), np.zeros(F + 1), polyval(c, tc, 1), polyval(c, tc, 2))
    return RefineProblem.create(reference, current, frame=frame, left=1.5, right=1.5, **kwargs)


def parked(frame, s, d) -> np.ndarray:
    """[1,F,2] a static obstacle at (s, d)."""
    return np.repeat(frame.to_cartesian(np.array([s]), np.array([d]))[0][None], F, axis=1)


def problems() -> dict:
    straight, curved = straight_frame(), curved_frame()
    t = DT * np.arange(1, F + 1)
    follower = straight.to_cartesian(-12.0 + 8.0 * t, np.zeros(F))[0][None]  # closing in from behind at 8 m/s
    return {
        "free_curved": cruising(curved, 9.0, lambda t: 0.5 * np.sin(t), left=2.0, right=2.0),
        "obstacles_curved": cruising(curved, 10.0, lambda t: 0.8 * np.sin(0.7 * t), left=3.0, right=3.0,
                                     obstacles=np.concatenate([parked(curved, 30.0, 1.0), parked(curved, 38.0, -2.0)]),
                                     obstacle_radii=np.array([1.0, 0.8]), obstacle_weights=np.array([1.0, 0.6])),
        "stop_line_and_bounds": cruising(straight, 10.0, lambda t: 0.8 * np.sin(0.7 * t), left=3.0, right=3.0,
                                         stop_s=35.0, speed_limit=9.0, accel_min=-3.0, jerk_max=4.0),
        "stop_hold_beside_obstacle": stopping(straight, 3.0, 4.0, obstacles=parked(straight, 5.0, 2.2),
                                              obstacle_radii=1.0),
        "standstill_beside_obstacle": stopping(straight, 0.5, 1.0, obstacles=parked(straight, 1.0, 1.6),
                                               obstacle_radii=1.0),
        "start_outside_the_corridor": cruising(straight, 10.0, lambda t: np.full_like(t, 2.5), left=1.0, right=1.0),
        "stop_hold_with_a_follower": stopping(straight, 5.0, 10.0, obstacles=follower, obstacle_radii=1.2),
    }


# where the heading band / the stop hold binds (the plan moves without it; asserted, so the cases keep testing it)
BINDING = {"obstacles_curved": ("heading",), "stop_hold_beside_obstacle": ("hold",),
           "standstill_beside_obstacle": ("heading", "hold"), "stop_hold_with_a_follower": ("hold",)}


def solve_all(p: RefineProblem):
    osqp = QPRefiner(TIGHT).solve(p)
    casadi = CasadiQPRefiner(TIGHT).solve(p)
    cvxpy = solve_cvxpy(p, TIGHT, **CLARABEL)
    for sol in (osqp, casadi, cvxpy):
        assert sol.ok, sol.info
    return osqp, casadi, cvxpy


@pytest.mark.parametrize("case", list(problems()))
def test_osqp_casadi_and_cvxpy_give_one_solution_of_the_one_statement(case):
    p = problems()[case]
    osqp, casadi, cvxpy = solve_all(p)
    assert casadi.info.solver == "casadi-highs" and cvxpy.info.solver == "cvxpy-clarabel"
    for a, b in ((osqp, casadi), (osqp, cvxpy), (casadi, cvxpy)):
        np.testing.assert_allclose(a.s, b.s, atol=1e-6)
        np.testing.assert_allclose(a.d, b.d, atol=1e-6)
        np.testing.assert_allclose(a.z, b.z, atol=1e-4)
    # the duals have OSQP's sign convention in all three (where they are unique: not at degenerate vertices)
    if case in ("free_curved", "obstacles_curved", "start_outside_the_corridor"):
        scale = max(1.0, float(np.abs(osqp.y).max()))
        np.testing.assert_allclose(casadi.y / scale, osqp.y / scale, atol=1e-6)
        np.testing.assert_allclose(cvxpy.y / scale, osqp.y / scale, atol=1e-3)


@pytest.mark.parametrize("case", list(BINDING))
def test_the_heading_band_and_the_stop_hold_bind_in_the_cross_checked_problems(case):
    p = problems()[case]
    refiner = QPRefiner(TIGHT)
    data = refiner.assemble(p)
    z, y, info, _ = refiner.solve_data(data)
    assert info.fallback_reason is None
    layout = data.layout
    without = {"heading": dataclasses.replace(TIGHT, max_heading_deviation=None),
               "hold": dataclasses.replace(TIGHT, hold_reference_stop=False)}
    for what in BINDING[case]:
        if what == "heading":
            assert np.abs(y[np.concatenate([layout.r_head_hi, layout.r_head_lo])]).max() > 1e-6
        else:
            assert p.stop_s is None and data.lin.s_rest is not None  # only the hold bounds s
            assert y[layout.r_box[Block.S]].max() > 1e-6
        # it binds: without it each solver moves the plan, and all three the same way
        moved = [QPRefiner(without[what]).solve(p), CasadiQPRefiner(without[what]).solve(p),
                 solve_cvxpy(p, without[what], **CLARABEL)]
        for sol in moved:
            assert sol.ok
            assert np.abs(np.concatenate([sol.s - z[layout.ix_s], sol.d - z[layout.ix_d]])).max() > 1e-3
            np.testing.assert_allclose(sol.s, moved[0].s, atol=1e-6)
            np.testing.assert_allclose(sol.d, moved[0].d, atol=1e-6)


def test_all_three_fall_back_to_the_reference_on_an_infeasible_problem():
    p = cruising(straight_frame(), 15.0, stop_s=3.0, accel_min=-3.0)
    for sol in (QPRefiner().solve(p), CasadiQPRefiner().solve(p), solve_cvxpy(p)):
        assert not sol.ok and "nfeasible" in sol.info.fallback_reason
        np.testing.assert_array_equal(sol.s, p.frame.project(p.reference.xy)[0])
