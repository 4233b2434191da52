"""Tests of coplan.candidates: polynomials, plan states, the training-time quintic plan fit."""
from __future__ import annotations

import numpy as np
import pytest

from coplan.candidates import (
    fit_quintic_plan, fit_quintic_plans, plan_from_xy_derivatives, polyder, polyval, quartic_coefficients,
    quintic_coefficients, quintic_plan_coefficients,
)
from coplan.errors import ShapeError
from coplan.types import AgentState, PlanState, Trajectory

UTM = np.array([426000.0, 4736000.0])
DT = 0.2
F = 25


def _random_boundary(rng, shape):
    return [rng.normal(0, s, shape) for s in (5.0, 3.0, 1.0, 20.0, 3.0, 1.0)] + [rng.uniform(1.0, 6.0, shape)]


# ------------------------------------------------------------------------ polynomials
@pytest.mark.parametrize("shape", [(), (4,)])
def test_quintic_coefficients_meet_boundary_conditions(shape):
    p0, v0, a0, p1, v1, a1, horizon = _random_boundary(np.random.default_rng(0), shape)
    c = quintic_coefficients(p0, v0, a0, p1, v1, a1, horizon)
    assert c.shape == shape + (6,)
    at = lambda t, k: polyval(c, np.asarray(t)[..., None], k)[..., 0]  # noqa: E731
    for k, (start, end) in enumerate([(p0, p1), (v0, v1), (a0, a1)]):
        np.testing.assert_allclose(at(np.zeros(shape), k), start, atol=1e-9)
        np.testing.assert_allclose(at(horizon, k), end, atol=1e-8)


def test_quintic_coefficients_broadcast_a_lattice_of_end_offsets():
    ends = np.linspace(-3.0, 3.0, 7)
    horizons = np.array([3.0, 5.0])[:, None]
    c = quintic_coefficients(0.5, 0.0, 0.0, ends, 0.0, 0.0, horizons)
    assert c.shape == (2, 7, 6)
    np.testing.assert_allclose(polyval(c, horizons[..., None], 0)[..., 0], np.broadcast_to(ends, (2, 7)), atol=1e-12)


def test_quintic_coefficients_reject_non_positive_horizon():
    with pytest.raises(ShapeError, match="horizon T must be finite and > 0"):
        quintic_coefficients(0, 0, 0, 1, 0, 0, np.array([1.0, 0.0]))


@pytest.mark.parametrize("shape", [(), (5,)])
def test_quartic_coefficients_reach_terminal_speed_and_acceleration(shape):
    rng = np.random.default_rng(1)
    p0, v0, a0 = rng.normal(0, 5, shape), rng.uniform(0, 15, shape), rng.normal(0, 1, shape)
    v1, a1, horizon = rng.uniform(0, 15, shape), rng.normal(0, 0.5, shape), rng.uniform(2, 6, shape)
    c = quartic_coefficients(p0, v0, a0, v1, a1, horizon)
    assert c.shape == shape + (5,)
    t0, t1 = np.zeros(shape)[..., None], np.asarray(horizon)[..., None]
    np.testing.assert_allclose(polyval(c, t0, 0)[..., 0], p0, atol=1e-12)
    np.testing.assert_allclose(polyval(c, t0, 1)[..., 0], v0, atol=1e-12)
    np.testing.assert_allclose(polyval(c, t0, 2)[..., 0], a0, atol=1e-12)
    np.testing.assert_allclose(polyval(c, t1, 1)[..., 0], v1, atol=1e-9)
    np.testing.assert_allclose(polyval(c, t1, 2)[..., 0], a1, atol=1e-9)


@pytest.mark.parametrize("derivative", [0, 1, 2, 3])
def test_polyval_matches_numpy_for_each_derivative(derivative):
    rng = np.random.default_rng(2)
    c = rng.normal(size=(3, 6))
    t = np.linspace(-1.0, 5.0, 11)
    got = polyval(c, t, derivative)
    assert got.shape == (3, 11)
    for row, coeffs in zip(got, c):
        want = np.polynomial.polynomial.polyval(t, np.polynomial.polynomial.polyder(coeffs, derivative))
        np.testing.assert_allclose(row, want, rtol=1e-12, atol=1e-12)


def test_polyval_shapes_scalar_time_and_high_derivative():
    c = np.arange(6.0)
    assert polyval(c, 2.0).shape == ()
    assert polyval(c, np.zeros(4)).shape == (4,)
    assert polyval(np.zeros((2, 3, 6)), np.zeros(4)).shape == (2, 3, 4)
    np.testing.assert_allclose(polyval(c, np.ones(3), derivative=6), 0.0)
    np.testing.assert_allclose(polyder(c, 5), [120.0 * 5])
    with pytest.raises(ShapeError, match="derivative"):
        polyval(c, 1.0, derivative=-1)


# ---------------------------------------------------------------------- plan states
@pytest.mark.parametrize("shape", [(), (3,)])
def test_plan_states_of_uniform_circular_motion(shape):
    radius, omega = 20.0, 0.4
    t = np.linspace(0.0, 5.0, 26)
    phase = np.zeros(shape)[..., None] + t * omega
    x, y = radius * np.cos(phase) + UTM[0], radius * np.sin(phase) + UTM[1]
    dx, dy = -radius * omega * np.sin(phase), radius * omega * np.cos(phase)
    ddx, ddy = -radius * omega ** 2 * np.cos(phase), -radius * omega ** 2 * np.sin(phase)
    states = plan_from_xy_derivatives(x, dx, ddx, y, dy, ddy)
    assert states.shape == shape + (26, len(PlanState))
    np.testing.assert_allclose(states[..., PlanState.CURVATURE], 1.0 / radius, rtol=1e-12)
    np.testing.assert_allclose(states[..., PlanState.SPEED], radius * omega, rtol=1e-12)
    np.testing.assert_allclose(states[..., PlanState.ACCEL], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cos(states[..., PlanState.HEADING] - (phase + np.pi / 2)), 1.0, atol=1e-12)
    heading = states[..., PlanState.HEADING]
    assert np.all((heading > -np.pi) & (heading <= np.pi))


def test_plan_states_hold_heading_and_zero_curvature_when_stopped():
    t = np.linspace(0.0, 4.0, 21)
    v = np.clip(4.0 - 2.0 * t, 0.0, None)  # brakes to a stop at t = 2 s, heading 30 deg
    a = np.where(t < 2.0, -2.0, 0.0)
    h = np.deg2rad(30.0)
    states = plan_from_xy_derivatives(t * 0, v * np.cos(h), a * np.cos(h), t * 0, v * np.sin(h), a * np.sin(h))
    stopped = v < 0.1
    np.testing.assert_allclose(states[:, PlanState.HEADING], h, atol=1e-12)
    np.testing.assert_allclose(states[stopped, PlanState.CURVATURE], 0.0)
    np.testing.assert_allclose(states[stopped & (t > 2.0), PlanState.ACCEL], 0.0)
    np.testing.assert_allclose(states[~stopped, PlanState.ACCEL], -2.0, atol=1e-12)


def test_plan_states_use_initial_heading_when_starting_from_rest():
    t = np.linspace(0.0, 2.0, 11)
    v, a = 1.0 * t, np.ones_like(t)  # pulls away along -y from rest
    states = plan_from_xy_derivatives(t * 0, t * 0, t * 0, -0.5 * t ** 2, -v, -a, initial_heading=1.0)
    assert states[0, PlanState.HEADING] == pytest.approx(1.0)  # speed 0 at t = 0
    np.testing.assert_allclose(states[1:, PlanState.HEADING], -np.pi / 2)
    never = plan_from_xy_derivatives(*(np.zeros((2, 5)),) * 6)
    np.testing.assert_allclose(never[..., PlanState.HEADING], 0.0)


# -------------------------------------------------------------- the quintic plan fit
def _ego_current(xy=UTM, heading=0.3, v=(8.0, 2.5)):
    cur = np.zeros(len(AgentState))
    cur[[AgentState.X, AgentState.Y]] = xy
    cur[AgentState.HEADING] = heading
    cur[[AgentState.VX, AgentState.VY]] = v
    return cur


def _quintic_consistent_with_fit(rng, origin):
    """Per-axis quintics that meet the fit's own end conditions, sampled at the future steps."""
    horizon = F * DT
    p0, v0, a0 = origin, rng.normal(0, 5, 2), rng.normal(0, 1, 2)
    p_end = origin + rng.normal(0, 30, 2)
    powers = np.arange(6)
    rows = [
        (powers == 0).astype(float),  # p(0)
        (powers == 1).astype(float),  # p'(0)
        2.0 * (powers == 2),  # p''(0)
        horizon ** powers,  # p(T)
        powers * (powers - 1) * np.where(powers >= 2, horizon ** np.maximum(powers - 2, 0), 0.0),  # p''(T) = 0
        # (p(T) - p(T - dt)) / dt - p'(T) = 0  (the fit's end velocity)
        (horizon ** powers - (horizon - DT) ** powers) / DT
        - powers * np.where(powers >= 1, horizon ** np.maximum(powers - 1, 0), 0.0),
    ]
    a_mat = np.stack(rows)
    coeffs = np.stack([np.linalg.solve(a_mat, np.array([0.0, v0[k], a0[k], (p_end - p0)[k], 0.0, 0.0]))
                       for k in range(2)])
    t = DT * np.arange(1, F + 1)
    xy = p0 + np.stack([np.polynomial.polynomial.polyval(t, coeffs[k]) for k in range(2)], axis=-1)
    vel = np.stack([np.polynomial.polynomial.polyval(t, np.polynomial.polynomial.polyder(coeffs[k])) for k in range(2)],
                   axis=-1)
    return v0, a0, xy, vel


def test_fit_passes_through_last_valid_point_and_starts_at_current_state():
    rng = np.random.default_rng(3)
    cur = _ego_current()
    t = DT * np.arange(1, F + 1)
    future = UTM + np.stack([8.0 * t, 2.5 * t + 0.3 * t ** 2], axis=-1) + rng.normal(0, 0.05, (F, 2))
    valid = np.ones(F, bool)
    valid[[4, 5, 11]] = False
    valid[-4:] = False
    accel = np.array([0.2, -0.4])
    plan = fit_quintic_plan(cur, accel, future, valid, DT)
    last = int(np.flatnonzero(valid)[-1])
    np.testing.assert_array_equal(plan.xy[last], future[last])  # exactly
    fit = quintic_plan_coefficients(cur, accel, future, valid, DT)
    np.testing.assert_allclose(fit.origin + polyval(fit.coefficients, 0.0), cur[:2], atol=1e-9)
    np.testing.assert_allclose(polyval(fit.coefficients, 0.0, 1), cur[3:5], atol=1e-12)
    np.testing.assert_allclose(polyval(fit.coefficients, 0.0, 2), accel, atol=1e-12)
    np.testing.assert_allclose(fit.horizon, (last + 1) * DT)
    np.testing.assert_allclose(fit.end_velocity, (future[last] - future[last - 1]) / DT)
    np.testing.assert_allclose(polyval(fit.coefficients, fit.horizon, 2), 0.0, atol=1e-9)


def test_fit_reproduces_a_quintic_ground_truth():
    rng = np.random.default_rng(4)
    v0, a0, future, vel = _quintic_consistent_with_fit(rng, origin=np.array([12.0, -7.0]))
    cur = _ego_current(xy=[12.0, -7.0], heading=float(np.arctan2(v0[1], v0[0])), v=v0)
    plan = fit_quintic_plan(cur, a0, future, np.ones(F, bool), DT)
    np.testing.assert_allclose(plan.xy, future, atol=1e-9)
    np.testing.assert_allclose(plan.column(PlanState.SPEED), np.linalg.norm(vel, axis=-1), atol=1e-9)


def test_fit_at_utm_coordinates_keeps_millimetre_precision():
    rng = np.random.default_rng(5)
    v0, a0, future, _ = _quintic_consistent_with_fit(rng, origin=UTM)
    plan = fit_quintic_plan(_ego_current(xy=UTM, v=v0), a0, future, np.ones(F, bool), DT)
    np.testing.assert_allclose(plan.xy, future, atol=1e-6)


def test_fit_continues_at_constant_velocity_after_last_valid_step():
    cur = _ego_current(v=(10.0, 0.0), heading=0.0)
    t = DT * np.arange(1, F + 1)
    future = UTM + np.stack([10.0 * t, np.zeros(F)], axis=-1)
    valid = np.arange(F) < 15
    plan = fit_quintic_plan(cur, np.zeros(2), future, valid, DT)
    np.testing.assert_allclose(plan.xy, future, atol=1e-6)
    np.testing.assert_allclose(plan.column(PlanState.SPEED)[15:], 10.0, atol=1e-9)
    np.testing.assert_allclose(plan.column(PlanState.ACCEL)[15:], 0.0, atol=1e-12)


def test_fit_with_one_valid_point_ends_at_current_velocity():
    cur = _ego_current(v=(5.0, 1.0))
    future = np.full((F, 2), np.nan)
    future[9] = UTM + [9.0, 3.0]
    valid = np.zeros(F, bool)
    valid[9] = True
    fit = quintic_plan_coefficients(cur, np.zeros(2), future, valid, DT)
    np.testing.assert_allclose(fit.end_velocity, [5.0, 1.0])
    plan = fit_quintic_plan(cur, np.zeros(2), future, valid, DT)
    np.testing.assert_array_equal(plan.xy[9], future[9])
    assert np.all(np.isfinite(plan.states))


def test_fit_returns_a_valid_plan_trajectory():
    cur = _ego_current()
    t = DT * np.arange(1, F + 1)
    future = UTM + np.stack([8.0 * t, 2.5 * t], axis=-1)
    plan = fit_quintic_plan(cur, np.zeros(2), future, np.ones(F, bool), DT, t0=1634009004.9)
    assert isinstance(plan, Trajectory) and plan.columns is PlanState
    assert plan.states.shape == (F, len(PlanState)) and plan.dt == DT
    np.testing.assert_allclose(plan.times[0], 1634009004.9 + DT)
    np.testing.assert_allclose(plan.column(PlanState.HEADING), np.arctan2(2.5, 8.0), atol=1e-9)
    np.testing.assert_allclose(plan.column(PlanState.CURVATURE), 0.0, atol=1e-9)


def test_fit_raises_when_no_future_step_is_valid():
    cur = _ego_current()
    with pytest.raises(ShapeError, match="no valid future step"):
        fit_quintic_plan(cur, np.zeros(2), np.zeros((F, 2)), np.zeros(F, bool), DT)
    with pytest.raises(ShapeError, match=r"batch indices \[\(1,\)\]"):
        fit_quintic_plans(np.stack([cur, cur]), np.zeros((2, 2)), np.zeros((2, F, 2)),
                          np.array([[True] * F, [False] * F]), DT)


def test_fit_constant_velocity_when_asked_for_empty_futures():
    cur = _ego_current(v=(4.0, -3.0))
    states = fit_quintic_plans(cur[None], np.ones((1, 2)), np.zeros((1, F, 2)), np.zeros((1, F), bool), DT,
                               on_empty="constant_velocity")
    t = DT * np.arange(1, F + 1)
    np.testing.assert_allclose(states[0, :, :2], UTM + t[:, None] * [4.0, -3.0], atol=1e-6)
    np.testing.assert_allclose(states[0, :, PlanState.SPEED], 5.0)


@pytest.mark.parametrize("batch", [(), (6,)])
def test_fit_quintic_plans_batch_matches_single_fits(batch):
    rng = np.random.default_rng(6)
    n = int(np.prod(batch)) if batch else 1
    cur = np.stack([_ego_current(xy=UTM + rng.normal(0, 30, 2), v=rng.normal(0, 6, 2)) for _ in range(n)])
    accel = rng.normal(0, 1, (n, 2))
    future = cur[:, None, :2] + np.cumsum(rng.normal(1.0, 0.5, (n, F, 2)), axis=1)
    valid = rng.random((n, F)) > 0.2
    valid[:, 0] = True
    if not batch:
        cur, accel, future, valid = cur[0], accel[0], future[0], valid[0]
    states = fit_quintic_plans(cur, accel, future, valid, DT)
    assert states.shape == batch + (F, len(PlanState))
    singles = [fit_quintic_plan(c, a, f, v, DT).states
               for c, a, f, v in zip(np.reshape(cur, (n, -1)), np.reshape(accel, (n, 2)),
                                     np.reshape(future, (n, F, 2)), np.reshape(valid, (n, F)))]
    np.testing.assert_allclose(np.reshape(states, (n, F, -1)), np.stack(singles), atol=1e-9)


def test_fit_rejects_mismatched_shapes_with_clear_messages():
    cur = _ego_current()
    with pytest.raises(ShapeError, match=r"current must be \[\.\.\.,5\]"):
        fit_quintic_plans(np.zeros(4), np.zeros(2), np.zeros((F, 2)), np.ones(F, bool), DT)
    with pytest.raises(ShapeError, match="future_valid must be a bool array"):
        fit_quintic_plan(cur, np.zeros(2), np.zeros((F, 2)), np.ones(F), DT)
    with pytest.raises(ShapeError, match="dt must be a positive"):
        fit_quintic_plan(cur, np.zeros(2), np.zeros((F, 2)), np.ones(F, bool), 0.0)
    bad = np.zeros((F, 2))
    bad[3] = np.nan
    with pytest.raises(ShapeError, match=r"future_xy has 2 non-finite values where used, first at index \(3, 0\)"):
        fit_quintic_plan(cur, np.zeros(2), bad, np.ones(F, bool), DT)
