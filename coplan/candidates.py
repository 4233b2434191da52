"""Polynomial trajectory pieces, the training-time quintic "plan" fit, and the candidate lattice.

This module holds the polynomial machinery that both users of quintic plans share:

* the candidate lattice (planner, run time; ``generate_candidates``, second half of the
  module) builds quintic / quartic profiles in the Frenet frame of the ego's route
  (``coplan.route.ego_route``) and turns their derivatives into ``PlanState`` rows;
* the sample builder (training time) fits a quintic in time, per global axis, to the
  ego's ground-truth future (the "plan" of the PiP setting; see shared/docs/v2x-seq-tfd.md),
  so that training sees the same kind of plan the lattice makes at run time.

Polynomials are stored as coefficient arrays ``[..., n]`` in increasing power,
``p(t) = sum_i c[..., i] * t**i`` with t in seconds measured from the current step. All
functions broadcast over leading batch dimensions. Units: metres, seconds, radians.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from coplan.errors import ConfigError, ShapeError
from coplan.geometry import hold_last_valid, wrap_angle
from coplan.route import Route
from coplan.types import AgentState, PlanState, Scene, Trajectory

__all__ = [
    "MIN_SPEED", "quintic_coefficients", "quartic_coefficients", "polyder", "polyval",
    "plan_from_xy_derivatives", "QuinticPlanFit", "quintic_plan_coefficients",
    "fit_quintic_plans", "fit_quintic_plan",
    "CandidateKind", "Limit", "LatticeConfig", "FrenetState", "CandidateLabels", "CandidateSet",
    "ego_frenet_state", "generate_candidates",
]

MIN_SPEED = 0.1  # [m/s] below this, heading is held and curvature is reported as 0
MAX_EGO_SPEED = 150.0  # [m/s] ego_frenet_state refuses faster (a unit or file error; it would overflow)
MAX_EGO_ACCEL = 1.0e4  # [m/s^2] likewise for the ego's acceleration (a velocity jump between two steps)


# ------------------------------------------------------------------------ polynomials
def _horizon(T) -> np.ndarray:
    t = np.asarray(T, dtype=np.float64)
    if not np.all(np.isfinite(t)) or np.any(t <= 0.0):
        bad = t[~(np.isfinite(t) & (t > 0.0))] if t.ndim else t
        raise ShapeError(f"horizon T must be finite and > 0 s, got {np.ravel(bad)[:5].tolist()}")
    return t


def quintic_coefficients(p0, v0, a0, p1, v1, a1, T) -> np.ndarray:
    """Quintic with given position, velocity, acceleration at t = 0 and at t = T.

    Args (all broadcast together, [...] each):
        p0, v0, a0: start position [m], velocity [m/s], acceleration [m/s^2].
        p1, v1, a1: end position, velocity, acceleration at t = T.
        T:          horizon [s], > 0.
    Returns:
        [...,6] coefficients c0..c5 of p(t) = sum c_i t^i.

    Example: a lattice of terminal lateral offsets d1 [K] from one start state,
    ``quintic_coefficients(d0, dd0, ddd0, d1, 0.0, 0.0, T)`` -> [K,6].
    """
    T = _horizon(T)
    p0, v0, a0, p1, v1, a1, T = np.broadcast_arrays(
        *(np.asarray(x, dtype=np.float64) for x in (p0, v0, a0, p1, v1, a1)), T)
    dp = p1 - (p0 + v0 * T + 0.5 * a0 * T ** 2)
    dv = v1 - (v0 + a0 * T)
    da = a1 - a0
    c3 = (10.0 * dp - 4.0 * dv * T + 0.5 * da * T ** 2) / T ** 3
    c4 = (-15.0 * dp + 7.0 * dv * T - da * T ** 2) / T ** 4
    c5 = (6.0 * dp - 3.0 * dv * T + 0.5 * da * T ** 2) / T ** 5
    return np.stack([p0, v0, 0.5 * a0, c3, c4, c5], axis=-1)


def quartic_coefficients(p0, v0, a0, v1, a1, T) -> np.ndarray:
    """Quartic for speed keeping: start state, terminal velocity and acceleration, free end position.

    Args (broadcast together, [...] each): p0 [m], v0 [m/s], a0 [m/s^2] at t = 0;
    v1 [m/s], a1 [m/s^2] at t = T; T [s] > 0.
    Returns:
        [...,5] coefficients c0..c4.
    """
    T = _horizon(T)
    p0, v0, a0, v1, a1, T = np.broadcast_arrays(
        *(np.asarray(x, dtype=np.float64) for x in (p0, v0, a0, v1, a1)), T)
    dv = v1 - (v0 + a0 * T)
    da = a1 - a0
    c3 = (3.0 * dv - da * T) / (3.0 * T ** 2)
    c4 = (da * T - 2.0 * dv) / (4.0 * T ** 3)
    return np.stack([p0, v0, 0.5 * a0, c3, c4], axis=-1)


def polyder(coeffs: np.ndarray, derivative: int = 1) -> np.ndarray:
    """Coefficients of the ``derivative``-th time derivative: [...,n] -> [...,max(n-k, 1)]."""
    c = np.asarray(coeffs, dtype=np.float64)
    if c.ndim == 0 or c.shape[-1] < 1:
        raise ShapeError(f"coeffs must be [...,n] with n >= 1, got shape {c.shape}")
    k = int(derivative)
    if k != derivative or k < 0:
        raise ShapeError(f"derivative must be a non-negative integer, got {derivative!r}")
    n = c.shape[-1]
    if k == 0:
        return c.copy()
    if k >= n:
        return np.zeros(c.shape[:-1] + (1,))
    powers = np.arange(k, n, dtype=np.float64)
    factor = np.ones_like(powers)
    for j in range(k):
        factor *= powers - j
    return c[..., k:] * factor


def polyval(coeffs: np.ndarray, t: np.ndarray, derivative: int = 0) -> np.ndarray:
    """Evaluate polynomials (or a derivative of them) at times t, vectorised (Horner).

    Args:
        coeffs:     [...,n] coefficients in increasing power.
        t:          [...,M] times [s]; its leading dims broadcast against ``coeffs[..., 0]``
                    (e.g. coeffs [B,6] with t [M] gives [B,M]). A scalar t gives [...].
        derivative: 0 position, 1 velocity, 2 acceleration, 3 jerk (any k >= 0 works).
    Returns:
        [...,M] values.
    """
    dc = polyder(coeffs, derivative)
    tt = np.asarray(t, dtype=np.float64)
    scalar = tt.ndim == 0
    if scalar:
        tt = tt[None]
    out = np.broadcast_to(dc[..., -1:], np.broadcast_shapes(dc.shape[:-1] + (1,), tt.shape)).copy()
    for j in range(dc.shape[-1] - 2, -1, -1):
        out = out * tt + dc[..., j:j + 1]
    return out[..., 0] if scalar else out


# -------------------------------------------------------------------- plan states
def plan_from_xy_derivatives(x, dx, ddx, y, dy, ddy, *, initial_heading=None,
                             min_speed: float = MIN_SPEED) -> np.ndarray:
    """``PlanState`` rows from global position, velocity and acceleration per axis.

    Args:
        x, dx, ddx, y, dy, ddy: [...,T] position [m], velocity [m/s] and acceleration
            [m/s^2] along global x and y (broadcast together).
        initial_heading: [...] [rad] heading to use before the first step with speed
            >= ``min_speed`` (a plan that starts at rest); when None the first well-defined
            heading is used there, and a plan that never moves gets heading 0.
        min_speed: [m/s] speed below which the heading is undefined.
    Returns:
        [...,T,6] columns ``PlanState``:
            heading   = atan2(dy, dx), wrapped; held at the last well-defined value while
                        speed < min_speed;
            speed     = |v|;
            accel     = longitudinal acceleration v.a/|v|; below min_speed, the
                        acceleration along the held heading (0 for a vehicle at rest, and
                        the pull-away acceleration for one starting from rest);
            curvature = (dx*ddy - dy*ddx) / |v|^3, 0 below min_speed.
    """
    x, dx, ddx, y, dy, ddy = np.broadcast_arrays(
        *(np.asarray(a, dtype=np.float64) for a in (x, dx, ddx, y, dy, ddy)))
    if x.ndim == 0:
        raise ShapeError("plan_from_xy_derivatives expects arrays with a time axis [...,T], got scalars")
    speed = np.hypot(dx, dy)
    moving = speed >= min_speed
    heading = hold_last_valid(np.arctan2(dy, dx), moving, initial=initial_heading)
    if initial_heading is None:
        heading = np.where(moving.any(axis=-1, keepdims=True), heading, 0.0)
    safe = np.where(moving, speed, 1.0)
    accel = np.where(moving, (dx * ddx + dy * ddy) / safe,
                     ddx * np.cos(heading) + ddy * np.sin(heading))
    curvature = np.where(moving, (dx * ddy - dy * ddx) / safe ** 3, 0.0)
    out = np.empty(x.shape + (len(PlanState),))
    out[..., PlanState.X] = x
    out[..., PlanState.Y] = y
    out[..., PlanState.HEADING] = wrap_angle(heading)
    out[..., PlanState.SPEED] = speed
    out[..., PlanState.ACCEL] = accel
    out[..., PlanState.CURVATURE] = curvature
    return out


# ------------------------------------------------------------- the quintic plan fit
@dataclass(frozen=True)
class QuinticPlanFit:
    """Per-axis quintics fitted to a ground-truth future (batch shape ``[...]``).

    Fields:
        origin        [...,2] current position [m]; the polynomials are relative to it:
                      xy(t) = origin + polyval(coefficients, t) (this keeps UTM-sized
                      coordinates out of the powers of t)
        coefficients  [...,2,6] quintic coefficients for x and y
        horizon       [...] [s] time of the last valid future step (end of the quintic)
        end_xy        [...,2] [m] global position at ``horizon`` (the last valid point)
        end_velocity  [...,2] [m/s] velocity at ``horizon``
        last_index    [...] int, index of the last valid future step, -1 where none was
                      valid (only with ``on_empty="constant_velocity"``)
    """

    origin: np.ndarray
    coefficients: np.ndarray
    horizon: np.ndarray
    end_xy: np.ndarray
    end_velocity: np.ndarray
    last_index: np.ndarray


def _check_fit_inputs(current, current_accel, future_xy, future_valid, dt):
    cur = np.asarray(current, dtype=np.float64)
    acc = np.asarray(current_accel, dtype=np.float64)
    fxy = np.asarray(future_xy, dtype=np.float64)
    fv = np.asarray(future_valid)
    n_state = len(AgentState)
    if cur.ndim < 1 or cur.shape[-1] != n_state:
        raise ShapeError(f"current must be [...,{n_state}] (AgentState x, y, heading, vx, vy), got shape {cur.shape}")
    batch = cur.shape[:-1]
    if acc.shape != batch + (2,):
        raise ShapeError(f"current_accel must be {batch + (2,)} (global ax, ay), got shape {acc.shape}")
    if fxy.ndim != len(batch) + 2 or fxy.shape[:len(batch)] != batch or fxy.shape[-1] != 2 or fxy.shape[-2] < 1:
        raise ShapeError(f"future_xy must be {batch + ('F', 2)} with F >= 1, got shape {fxy.shape}")
    f = fxy.shape[-2]
    if fv.shape != batch + (f,) or fv.dtype.kind != "b":
        raise ShapeError(f"future_valid must be a bool array of shape {batch + (f,)}, "
                         f"got {fv.dtype} of shape {fv.shape}")
    if not (np.isfinite(dt) and dt > 0):
        raise ShapeError(f"dt must be a positive number of seconds, got {dt!r}")
    for name, arr, mask in (("current", cur, None), ("current_accel", acc, None), ("future_xy", fxy, fv)):
        bad = ~np.isfinite(arr)
        if mask is not None:
            bad &= mask[..., None]
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ShapeError(f"{name} has {int(bad.sum())} non-finite values where used, first at index {idx}")
    return cur, acc, fxy, fv


def quintic_plan_coefficients(current, current_accel, future_xy, future_valid, dt: float, *,
                              on_empty: str = "raise") -> QuinticPlanFit:
    """Boundary conditions and per-axis quintics of the training-time plan (batched).

    Per sample and axis, a quintic in time runs from the current position, velocity
    (``current[..., VX:VY+1]``) and acceleration (``current_accel``) to the LAST VALID
    future step k, reached at t = (k+1)*dt, with
        * position: that point exactly;
        * velocity: the finite difference of the last two valid future points
          (``(xy[k] - xy[j]) / ((k-j)*dt)``, j the previous valid step, which need not be
          adjacent), or the current velocity when only one future step is valid;
        * acceleration: zero.
    Invalid steps before k (gaps) are ignored.

    Args:
        current:       [...,5] ``AgentState`` columns at the current step (global frame).
        current_accel: [...,2] global acceleration [m/s^2] (zeros when unknown).
        future_xy:     [...,F,2] ground-truth future positions [m] at t = (i+1)*dt;
                       entries where ``future_valid`` is False are ignored (may be NaN).
        future_valid:  [...,F] bool.
        dt:            [s] future step.
        on_empty:      what to do for a sample with no valid future step: ``"raise"``
                       (``ShapeError`` naming the samples) or ``"constant_velocity"``
                       (a straight line at the current velocity over F*dt, acceleration 0).
    """
    if on_empty not in ("raise", "constant_velocity"):
        raise ShapeError(f"on_empty must be 'raise' or 'constant_velocity', got {on_empty!r}")
    cur, acc, fxy, fv = _check_fit_inputs(current, current_accel, future_xy, future_valid, dt)
    f = fxy.shape[-2]
    steps = np.arange(f)
    any_valid = fv.any(axis=-1)
    if not np.all(any_valid) and on_empty == "raise":
        empty = [tuple(int(i) for i in ix) for ix in np.argwhere(~any_valid)] if any_valid.ndim else [()]
        raise ShapeError(f"fit_quintic_plan: no valid future step to fit in {len(empty)} sample(s) "
                         f"(batch indices {empty[:5]}{' ...' if len(empty) > 5 else ''}); "
                         f"pass on_empty='constant_velocity' to extrapolate instead")
    last = np.where(any_valid, f - 1 - np.argmax(fv[..., ::-1], axis=-1), -1)
    before_last = fv & (steps < last[..., None])
    has_prev = before_last.any(axis=-1)
    prev = np.where(has_prev, f - 1 - np.argmax(before_last[..., ::-1], axis=-1), -1)

    origin = cur[..., AgentState.X:AgentState.Y + 1]
    v0 = cur[..., AgentState.VX:AgentState.VY + 1]
    rel = np.where(fv[..., None], fxy - origin[..., None, :], 0.0)
    p_end = np.take_along_axis(rel, np.maximum(last, 0)[..., None, None], axis=-2)[..., 0, :]
    p_prev = np.take_along_axis(rel, np.maximum(prev, 0)[..., None, None], axis=-2)[..., 0, :]
    gap = np.maximum(last - prev, 1) * dt
    v_end = np.where(has_prev[..., None], (p_end - p_prev) / gap[..., None], v0)
    horizon = (last + 1) * dt
    a0 = acc
    if not np.all(any_valid):
        horizon = np.where(any_valid, horizon, f * dt)
        v_end = np.where(any_valid[..., None], v_end, v0)
        p_end = np.where(any_valid[..., None], p_end, v0 * horizon[..., None])
        a0 = np.where(any_valid[..., None], acc, 0.0)
    coeffs = quintic_coefficients(0.0, v0, a0, p_end, v_end, 0.0, horizon[..., None])
    end_xy = np.where(any_valid[..., None],
                      np.take_along_axis(fxy, np.maximum(last, 0)[..., None, None], axis=-2)[..., 0, :],
                      origin + p_end)
    return QuinticPlanFit(origin=origin.copy(), coefficients=coeffs, horizon=np.asarray(horizon, dtype=np.float64),
                          end_xy=end_xy, end_velocity=v_end, last_index=last)


def fit_quintic_plans(current, current_accel, future_xy, future_valid, dt: float, *,
                      on_empty: str = "raise", min_speed: float = MIN_SPEED) -> np.ndarray:
    """Training-time ego plans for a batch: states [...,F,6] (``PlanState`` columns).

    Args: as :func:`quintic_plan_coefficients` (current [...,5], current_accel [...,2],
    future_xy [...,F,2], future_valid [...,F], dt [s]); the batch ``...`` is typically [B].

    Step i is at t = (i+1)*dt. Up to the last valid future step the plan follows the
    quintic (and hits that point exactly). Steps after it continue at the end velocity
    with zero acceleration (constant velocity), which is C2-continuous with the quintic's
    end conditions; holding the end point instead would contradict the end velocity.
    Headings before the plan first moves use the current heading.
    """
    fit = quintic_plan_coefficients(current, current_accel, future_xy, future_valid, dt, on_empty=on_empty)
    cur = np.asarray(current, dtype=np.float64)
    f = np.asarray(future_xy).shape[-2]
    t = dt * np.arange(1, f + 1, dtype=np.float64)  # [F]
    c = fit.coefficients  # [...,2,6]
    pos = polyval(c, t, 0)  # [...,2,F]
    vel = polyval(c, t, 1)
    acc = polyval(c, t, 2)
    last = fit.last_index[..., None]
    after = ((np.arange(f) > last) & (last >= 0))[..., None, :]  # [...,1,F]; none for an empty future
    tau = (t - fit.horizon[..., None])[..., None, :]
    end_rel = (fit.end_xy - fit.origin)[..., :, None]
    pos = np.where(after, end_rel + fit.end_velocity[..., :, None] * tau, pos)
    vel = np.where(after, fit.end_velocity[..., :, None], vel)
    acc = np.where(after, 0.0, acc)
    xy = pos + fit.origin[..., :, None]
    at_end = (np.arange(f) == fit.last_index[..., None])[..., None, :]
    xy = np.where(at_end, fit.end_xy[..., :, None], xy)  # exact end point despite UTM rounding
    return plan_from_xy_derivatives(xy[..., 0, :], vel[..., 0, :], acc[..., 0, :],
                                    xy[..., 1, :], vel[..., 1, :], acc[..., 1, :],
                                    initial_heading=cur[..., AgentState.HEADING], min_speed=min_speed)


def fit_quintic_plan(current: np.ndarray, current_accel: np.ndarray, future_xy: np.ndarray,
                     future_valid: np.ndarray, dt: float, *, t0: float = 0.0,
                     on_empty: str = "raise") -> Trajectory:
    """The training-time "plan" of one ego future as a ``Trajectory`` [F,6].

    Args:
        current:       [5] ``AgentState`` at the current step.
        current_accel: [2] global acceleration [m/s^2] (zeros when unknown).
        future_xy:     [F,2] ground-truth future [m] at t0 + (i+1)*dt.
        future_valid:  [F] bool.
        dt:            [s] step; t0: [s] time of the current step.
        on_empty:      "raise" (``ShapeError`` when no future step is valid) or
                       "constant_velocity".
    See :func:`fit_quintic_plans` for the construction.

    Example:
        >>> plan = fit_quintic_plan(ego_state, np.zeros(2), ego_future_xy, ego_future_valid, dt=0.2)
        >>> plan.column(PlanState.SPEED)   # [F]
    """
    cur = np.asarray(current, dtype=np.float64)
    if cur.shape != (len(AgentState),):
        raise ShapeError(f"current must be [{len(AgentState)}] for a single plan (use fit_quintic_plans "
                         f"for batches), got shape {cur.shape}")
    states = fit_quintic_plans(cur, current_accel, future_xy, future_valid, dt, on_empty=on_empty)
    return Trajectory(states=states, dt=float(dt), t0=float(t0), columns=PlanState).validate("fit_quintic_plan")


# ================================================================== the candidate lattice
#
# The planner's candidates live in the Frenet frame (s, d) of the ego's route
# (``coplan.route.ego_route``). Each candidate is a longitudinal polynomial in time s(t),
# defined on [0, T] (T its horizon) and continued after T at its terminal state, and a
# lateral polynomial in DISTANCE, d = D(sigma) with sigma = s - s0 the arc length driven
# (the low-speed mode of Werling et al.'s Frenet planner, used at every speed):
#
#   kind       longitudinal s(t)                               lateral D(sigma)
#   KEEP       quartic to (s_dot = v1, s_ddot = 0) at T         quintic to (d1, 0, 0) at L
#   STOP       quintic to (s_stop, 0, 0) at T                   quintic to (d1, 0, 0) at L
#   EMERGENCY  s0 + s_dot0 t - a_max/2 t^2 until rest (T = s_dot0 / max_decel)
#              lateral: d0 + rho0 sigma (brakes straight along its direction of motion)
#
# Why distance: a lateral profile over TIME moves the car sideways whatever its speed, so at
# low speed (and from standstill, where it moves sideways with no forward motion at all) the
# path curvature d''/s_dot^2 is unbounded; an ego standing 0.5 m off the centreline then has no
# feasible candidate but the stops. D(sigma) bounds the path curvature by the geometry alone
# (|D''| <= 5.77 |d1 - d0| / L^2 for a move from rest), and a car at standstill does not move
# sideways. D's start state is the ego's: D(0) = d0, D'(0) = rho0 = (1 - k d0) tan(heading of
# motion relative to the route) (the velocity's direction from ``slow_speed`` on, the heading
# below it), D''(0) = (d_ddot0 - rho0 s_ddot0) / max(s_dot0, slow_speed)^2 (clipped to
# +-max_curvature: below slow_speed the ego's lateral acceleration says little about its path).
# From slow_speed on the candidates therefore start exactly at (d0, d_dot0, d_ddot0) in time.
#
# Length of the lateral move: L = max(s(T_lat) - s0, L_min) with T_lat = T, except for slow
# candidates (terminal speed < slow_speed, and every stop): T_lat = slow_lateral_fraction x T, so
# the move is over while the car still rolls; L_min is the shortest length whose curvature
# stays within ``lateral_curvature_fraction`` x max_curvature given d1 - d0 and the start slope
# (``_lateral_length``; at least ``min_lateral_distance``). At speed, s(T_lat) - s0
# is the longer one and the move ends at T_lat as a time profile would; at low speed L_min
# decides and the car rejoins its offset d1 over L_min metres of driving. A candidate that stops
# (or never moves) before sigma = L stays where D has brought it.
#
# After T: s continues at s_dot(T) (the terminal speed; 0 for stops: the stop is held),
# s_ddot = 0; beyond L, d holds D(L). Where s(t) would roll back (s_dot < 0, e.g. started with
# the deceleration of an ego that is just stopping) the car holds instead: s never decreases
# (beyond ``reverse_tolerance`` the candidate is also flagged REVERSE); an ego at rest starts
# with s_ddot >= 0. The trajectory is always sampled at t = dt, 2 dt, ..., F dt (5 s, 25 steps
# by default), whatever the horizon. In time, d_dot = D' s_dot and d_ddot = D'' s_dot^2 + D' s_ddot.
#
# Frenet -> Cartesian: positions from ``route.frenet.to_cartesian(s, d)``; velocity and
# acceleration from the frame's tangent T(s), normal N(s) and curvature k(s):
#   p_dot  = (1 - k d) s_dot T + d_dot N
#   p_ddot = [(1 - k d) s_ddot - 2 k d_dot s_dot] T + [k (1 - k d) s_dot^2 + d_ddot] N
# (dk/ds neglected), turned into heading / speed / acceleration / curvature by
# ``plan_from_xy_derivatives``. Everything is vectorised over the C candidates and F steps.


class CandidateKind(IntEnum):
    """What a candidate does (``CandidateLabels.kind``)."""

    KEEP = 0  # speed keeping: reach a terminal speed and lateral offset
    STOP = 1  # stop before the red-light stop line or a conflict point
    EMERGENCY = 2  # brake at max_decel now; always included, never filtered


class Limit(IntEnum):
    """Columns of ``CandidateSet.violations``: the kinematic limit a candidate breaks."""

    ACCEL = 0  # longitudinal acceleration above max_accel
    DECEL = 1  # deceleration beyond max_decel
    JERK = 2  # |longitudinal jerk| above max_jerk
    CURVATURE = 3  # |curvature| above max_curvature
    LATERAL_ACCEL = 4  # speed^2 |curvature| above max_lateral_accel
    REVERSE = 5  # drives backwards along the route


@dataclass(frozen=True)
class LatticeConfig:
    """The candidate lattice: grid, horizons, stop candidates and kinematic limits.

    With the defaults a moving ego gets 14 terminal speeds x 5 offsets x 3 horizons = 210
    keep candidates, 15 stops per stop point and the emergency stop.

    **Lane changes.** On a route that changes lanes (``Route.lane_change``: the reference is
    the target lane, the ego's own lane lies ``LaneChange.offset`` to its side) the keep
    candidates end at ``change_offsets`` around the target lane ("change" candidates,
    ``CandidateLabels.lane_change`` True, as are the stops on the target lane) and "stay"
    candidates are added that end at ``LaneChange.offset + stay_offsets`` (in the ego's
    lane): speeds x stay offsets x horizons keep candidates and stop points x stay offsets x
    stop times stops. There are fewer change offsets than lateral offsets (default
    (-0.5, 0, 0.5), compact (0,)), so that the stay row does not raise the presets' bounds.

    Presets by candidate count (the count C drives the cost of conditioned prediction and
    scoring; :attr:`max_candidates` is the exact upper bound over both kinds of route, reached
    when the current speed is off the speed grid and there are ``max_stop_points`` stop points
    ahead):

    ============================  ==========================================  ========================================
    preset                        one lane: keep + stops + emergency          lane change: (change + stay) offsets
    ============================  ==========================================  ========================================
    ``LatticeConfig.compact()``   8 x 3 x 1 + 2 x 1 x 3 + 1 = 31              8 x (1+1) x 1 + 2 x (1+1) x 3 + 1 = 29
    ``LatticeConfig.standard()``  12 x 5 x 2 + 2 x 1 x 3 + 1 = 127            12 x (3+1) x 2 + 2 x (1+1) x 3 + 1 = 109
    ``LatticeConfig()``           14 x 5 x 3 + P x 5 x 3 + 1                  14 x (3+1) x 3 + P x (5+1) x 3 + 1
    ============================  ==========================================  ========================================

    (keep: speeds x offsets x horizons; stops: P stop points x offsets x stop times; so C <= 31 for
    compact, <= 127 for standard; the default is unbounded in P: 226 with one stop point, 241 with
    two, on a lane-change route 187 / 205).
    e.g. ``coplan.PlanConfig(lattice=LatticeConfig.compact())`` plans with about 32 candidates.
    The emergency stop is in every lattice.
    """

    lateral_offsets: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)  # [m] terminal d (left > 0)
    terminal_speeds: tuple[float, ...] | None = None  # [m/s]; None: the automatic grid below
    num_speeds: int = 13  # automatic grid: linspace(0, max(speed_limit, v0), num_speeds), plus v0
    speed_limit: float = 13.89  # [m/s] (50 km/h) top of the automatic speed grid
    horizons: tuple[float, ...] = (3.0, 4.0, 5.0)  # [s] time to reach the terminal state
    dt: float = 0.2  # [s] output step
    num_steps: int = 25  # output steps (5 s)
    # kinematic limits (feasibility, not comfort: comfort is scored by planners.metrics)
    max_accel: float = 3.0  # [m/s^2]
    max_decel: float = 6.0  # [m/s^2] (positive number); also the emergency stop's deceleration
    max_jerk: float = 10.0  # [m/s^3] longitudinal
    max_curvature: float = 0.2  # [1/m]
    max_lateral_accel: float = 4.0  # [m/s^2]
    reverse_tolerance: float = 0.1  # [m/s] s_dot below -this counts as reversing
    # stop candidates
    stop_margin: float = 1.0  # [m] the front bumper stops this far before the stop line / conflict point
    stop_lookahead: float = 60.0  # [m] conflict points farther than this ahead of the front bumper get no stop
    stop_time_factors: tuple[float, ...] = (0.8, 1.0, 1.25)  # x the constant-deceleration time 2 ds / v0
    min_stop_horizon: float = 1.0  # [s] bounds of the nominal stop time
    max_stop_horizon: float = 10.0  # [s]
    stop_lateral_offsets: tuple[float, ...] | None = None  # [m]; None: ``lateral_offsets``
    include_conflict_stops: bool = True  # stops before junction / crosswalk entries (route.conflict_s)
    max_stop_points: int | None = None  # keep the nearest this many stop points (the red-light line first); None: all
    # slow candidates (terminal speed below slow_speed, all stops) finish their lateral move
    # by slow_lateral_fraction x horizon, while still rolling (the car comes to rest aligned).
    # Below slow_speed the ego's lateral acceleration is not read as a path curvature and its
    # heading, not its velocity, gives the direction of motion (see the lattice notes).
    slow_speed: float = 2.0  # [m/s]
    slow_lateral_fraction: float = 0.6
    # the lateral move is a quintic in driven distance d = D(s - s0): it is at least as long as
    # keeps its own curvature within lateral_curvature_fraction x max_curvature (the rest of
    # the curvature budget is left to the route's bends), and at least min_lateral_distance
    lateral_curvature_fraction: float = 0.5  # [-]
    min_lateral_distance: float = 2.0  # [m]
    # lane changes (a route with a ``Route.lane_change``; see the class docstring)
    change_offsets: tuple[float, ...] | None = (-0.5, 0.0, 0.5)  # [m] around the target lane; None: lateral_offsets
    stay_offsets: tuple[float, ...] = (0.0,)  # [m] offsets around the ego's own lane; (): no stay candidate

    def __post_init__(self):
        def positive(name):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ConfigError(f"LatticeConfig.{name} must be > 0, got {getattr(self, name)!r}")

        for name in ("speed_limit", "dt", "max_accel", "max_decel", "max_jerk", "max_curvature",
                     "max_lateral_accel", "min_stop_horizon", "max_stop_horizon"):
            positive(name)
        if self.num_steps < 1 or self.num_speeds < 1:
            raise ConfigError(f"LatticeConfig.num_steps and num_speeds must be >= 1, got "
                              f"{self.num_steps}, {self.num_speeds}")
        if not self.lateral_offsets or not self.horizons:
            raise ConfigError("LatticeConfig.lateral_offsets and horizons must not be empty")
        if any(not (np.isfinite(h) and h > 0) for h in self.horizons + self.stop_time_factors):
            raise ConfigError(f"LatticeConfig.horizons and stop_time_factors must be > 0, got "
                              f"{self.horizons}, {self.stop_time_factors}")
        if self.terminal_speeds is not None and (not self.terminal_speeds or min(self.terminal_speeds) < 0):
            raise ConfigError(f"LatticeConfig.terminal_speeds must be non-empty and >= 0, got {self.terminal_speeds}")
        if self.min_stop_horizon > self.max_stop_horizon:
            raise ConfigError("LatticeConfig.min_stop_horizon must be <= max_stop_horizon")
        if self.stop_margin < 0 or self.stop_lookahead < 0 or self.reverse_tolerance < 0 or self.slow_speed < 0:
            raise ConfigError("LatticeConfig.stop_margin, stop_lookahead, reverse_tolerance and slow_speed "
                              "must be >= 0")
        if not (np.isfinite(self.lateral_curvature_fraction) and 0.0 < self.lateral_curvature_fraction <= 1.0):
            raise ConfigError(f"LatticeConfig.lateral_curvature_fraction must be in (0, 1], "
                              f"got {self.lateral_curvature_fraction}")
        if not (np.isfinite(self.min_lateral_distance) and self.min_lateral_distance > 0):
            raise ConfigError(f"LatticeConfig.min_lateral_distance must be > 0, got {self.min_lateral_distance}")
        if not 0.0 < self.slow_lateral_fraction <= 1.0:
            raise ConfigError(f"LatticeConfig.slow_lateral_fraction must be in (0, 1], "
                              f"got {self.slow_lateral_fraction}")
        if self.max_stop_points is not None and (int(self.max_stop_points) != self.max_stop_points
                                                 or self.max_stop_points < 0):
            raise ConfigError(f"LatticeConfig.max_stop_points must be None or an integer >= 0, "
                              f"got {self.max_stop_points!r}")
        if self.stop_lateral_offsets is not None and not self.stop_lateral_offsets:
            raise ConfigError("LatticeConfig.stop_lateral_offsets must be None or non-empty")
        if self.change_offsets is not None and not self.change_offsets:
            raise ConfigError("LatticeConfig.change_offsets must be None or non-empty")
        for name in ("lateral_offsets", "stop_lateral_offsets", "change_offsets", "stay_offsets"):
            values = getattr(self, name)
            if values is not None and not all(np.isfinite(v) for v in values):
                raise ConfigError(f"LatticeConfig.{name} must be finite, got {values}")

    # ---------------------------------------------------------------- presets
    @classmethod
    def compact(cls, **overrides) -> "LatticeConfig":
        """At most 31 candidates (about 32): 7 grid speeds + the current one, 3 offsets, one 4 s horizon;
        stops before the 2 nearest stop points on the lane centre at 3 stop times; the emergency stop.
        On a lane-change route (29): the offsets become one on the target lane and one on the ego's lane.

        For a predictor whose cost grows with C (Co-MTP decodes every candidate). ``overrides``
        replace fields, e.g. ``LatticeConfig.compact(max_decel=5.0)``.
        """
        base = dict(lateral_offsets=(-0.5, 0.0, 0.5), num_speeds=7, horizons=(4.0,), stop_lateral_offsets=(0.0,),
                    max_stop_points=2, change_offsets=(0.0,))
        return cls(**{**base, **overrides})

    @classmethod
    def standard(cls, **overrides) -> "LatticeConfig":
        """At most 127 candidates (about 128): 11 grid speeds + the current one, 5 offsets, 3 s and 5 s
        horizons; stops before the 2 nearest stop points on the lane centre at 3 stop times; the emergency stop.
        On a lane-change route (109): 3 offsets around the target lane and one on the ego's lane."""
        base = dict(num_speeds=11, horizons=(3.0, 5.0), stop_lateral_offsets=(0.0,), max_stop_points=2)
        return cls(**{**base, **overrides})

    @property
    def max_candidates(self) -> int | None:
        """Upper bound of the candidate count C, on routes with and without a lane change (None when the
        stop points are not capped)."""
        if self.max_stop_points is None:
            return None
        speeds = len(self.terminal_speeds) if self.terminal_speeds is not None else self.num_speeds + 1
        stops = int(self.max_stop_points) * len(self.stop_time_factors)
        one_lane = speeds * len(self.lateral_offsets) * len(self.horizons) + stops * len(self.stop_offsets) + 1
        stay = len(self.stay_offsets)
        changing = (speeds * (len(self.keep_change_offsets) + stay) * len(self.horizons)
                    + stops * (len(self.stop_offsets) + stay) + 1)
        return max(one_lane, changing)

    @property
    def stop_offsets(self) -> tuple[float, ...]:
        """[m] terminal offsets of the stop candidates (``stop_lateral_offsets``, else ``lateral_offsets``)."""
        return self.lateral_offsets if self.stop_lateral_offsets is None else self.stop_lateral_offsets

    @property
    def keep_change_offsets(self) -> tuple[float, ...]:
        """[m] terminal offsets of the keep candidates around the target lane of a lane change."""
        return self.lateral_offsets if self.change_offsets is None else self.change_offsets

    @property
    def times(self) -> np.ndarray:
        """[F] sample times [s] after the current step: dt, 2 dt, ..., F dt."""
        return self.dt * np.arange(1, self.num_steps + 1, dtype=np.float64)

    def speed_grid(self, v0: float) -> np.ndarray:
        """[V] terminal speeds [m/s] for a current speed v0 [m/s]."""
        if self.terminal_speeds is not None:
            return np.asarray(self.terminal_speeds, dtype=np.float64)
        grid = np.linspace(0.0, max(self.speed_limit, v0), self.num_speeds)
        if np.min(np.abs(grid - v0)) > 1e-6:
            grid = np.sort(np.append(grid, v0))
        return grid


@dataclass(frozen=True)
class FrenetState:
    """The ego's state at the current step in the route's Frenet frame.

    s [m], s_dot [m/s], s_ddot [m/s^2] along the route; d [m] (left > 0), d_dot [m/s],
    d_ddot [m/s^2] across it; plus the Cartesian speed [m/s], longitudinal acceleration
    [m/s^2] and heading [rad] they were computed from.
    """

    s: float
    s_dot: float
    s_ddot: float
    d: float
    d_dot: float
    d_ddot: float
    speed: float
    accel: float
    heading: float


def _ego_acceleration(scene: Scene) -> np.ndarray:
    """[2] global acceleration [m/s^2] of the ego: backward difference of its last two valid velocities."""
    tracks = scene.fused
    e = scene.ego_index
    if tracks.num_steps < 2 or not (tracks.valid[e, -1] and tracks.valid[e, -2]):
        return np.zeros(2)
    v = tracks.states[e, -2:, AgentState.VX:AgentState.VY + 1]
    dt = float(tracks.timestamps[-1] - tracks.timestamps[-2])
    return (v[1] - v[0]) / dt if dt > 0 else np.zeros(2)


def ego_frenet_state(scene: Scene, route: Route, *, accel: np.ndarray | None = None) -> FrenetState:
    """The ego's current state in the Frenet frame of ``route`` (exact inverse of the lattice's mapping).

    Args:
        scene: its ``ego_state`` gives position, heading and velocity.
        route: the ego's route.
        accel: [2] global acceleration [m/s^2]; None: the backward difference of the ego's
            last two valid fused velocities (zero when either is missing).
    Raises:
        ShapeError: the ego faster than ``MAX_EGO_SPEED`` (150 m/s) or accelerating at more than
            ``MAX_EGO_ACCEL``, or a lateral offset where the Frenet frame is singular.
    """
    ego = np.asarray(scene.ego_state, dtype=np.float64)
    xy, heading, vel = ego[:2], float(ego[AgentState.HEADING]), ego[AgentState.VX:AgentState.VY + 1]
    if not float(np.hypot(*vel)) <= MAX_EGO_SPEED:
        raise ShapeError(f"scene {scene.scene_id}: ego velocity (v_x, v_y) = {vel.tolist()} m/s (fused track "
                         f"{scene.fused.ids[scene.ego_index]!r}, field 'v_x'/'v_y'); expected a speed of at "
                         f"most {MAX_EGO_SPEED:g} m/s")
    acc = _ego_acceleration(scene) if accel is None else np.asarray(accel, dtype=np.float64)
    if acc.shape != (2,) or not np.all(np.isfinite(acc)) or not float(np.hypot(*acc)) <= MAX_EGO_ACCEL:
        raise ShapeError(f"accel must be 2 finite numbers [m/s^2] of norm at most {MAX_EGO_ACCEL:g}, got "
                         f"{np.ravel(acc).tolist()} (from the ego's last two fused velocities unless given)")
    s0, d0 = (float(v) for v in route.frenet.project(xy))
    theta = float(route.frenet.heading_at(s0))
    kappa = float(route.frenet.curvature_at(s0))
    t_vec = np.array([np.cos(theta), np.sin(theta)])
    n_vec = np.array([-np.sin(theta), np.cos(theta)])
    scale = 1.0 - kappa * d0
    if scale <= 1e-3:
        raise ShapeError(f"ego lateral offset {d0:.2f} m is beyond the route's radius of curvature "
                         f"{1 / abs(kappa):.2f} m; the Frenet frame is singular there")
    s_dot = float(vel @ t_vec) / scale
    d_dot = float(vel @ n_vec)
    s_ddot = (float(acc @ t_vec) + 2.0 * kappa * d_dot * s_dot) / scale
    d_ddot = float(acc @ n_vec) - kappa * scale * s_dot ** 2
    speed = float(np.hypot(*vel))
    along = vel / speed if speed >= MIN_SPEED else np.array([np.cos(heading), np.sin(heading)])
    return FrenetState(s=s0, s_dot=s_dot, s_ddot=s_ddot, d=d0, d_dot=d_dot, d_ddot=d_ddot,
                       speed=speed, accel=float(acc @ along), heading=heading)


@dataclass(frozen=True)
class CandidateLabels:
    """What each candidate is. All fields [C].

    kind            int8 ``CandidateKind``
    terminal_speed  [m/s] s_dot at the horizon (0 for stops and the emergency stop)
    terminal_offset [m] the lateral target d1 (reached after ``CandidateSet.lat_length`` metres of
                    driving; a candidate that stops or ends earlier stays short of it)
    horizon         [s] time the terminal state is reached
    stop_s          [m] route arc length where a STOP candidate's centre comes to rest
                    (its front bumper ``stop_margin`` before the line); NaN otherwise
    lane_change     bool: the candidate ends in the route's target lane, not the ego's own
                    (only on a route with a ``Route.lane_change``; None given: all False)
    """

    kind: np.ndarray
    terminal_speed: np.ndarray
    terminal_offset: np.ndarray
    horizon: np.ndarray
    stop_s: np.ndarray
    lane_change: np.ndarray | None = None

    def __post_init__(self):
        if self.lane_change is None:
            object.__setattr__(self, "lane_change", np.zeros(np.shape(self.kind), dtype=bool))

    def describe(self, i: int) -> str:
        """A short readable name of candidate i, e.g. ``"keep v=8.0 d=+0.5 T=4.0"`` (``+ lane change`` for one)."""
        kind = CandidateKind(int(self.kind[i]))
        change = " + lane change" if self.lane_change[i] else ""
        if kind == CandidateKind.EMERGENCY:
            return f"emergency T={self.horizon[i]:.2f}"
        if kind == CandidateKind.STOP:
            return f"stop s={self.stop_s[i]:.1f} d={self.terminal_offset[i]:+.1f} T={self.horizon[i]:.2f}{change}"
        return f"keep v={self.terminal_speed[i]:.1f} d={self.terminal_offset[i]:+.1f} T={self.horizon[i]:.1f}{change}"

    @property
    def names(self) -> tuple[str, ...]:
        """[C] readable names (:meth:`describe`)."""
        return tuple(self.describe(i) for i in range(self.kind.shape[0]))

    @property
    def kinds(self) -> tuple[str, ...]:
        """[C] ``"keep"``, ``"stop"`` or ``"emergency"``; ``"keep+lane_change"`` / ``"stop+lane_change"``
        for the candidates that change lanes."""
        return tuple(CandidateKind(int(k)).name.lower() + ("+lane_change" if c else "")
                     for k, c in zip(self.kind, self.lane_change))


@dataclass(frozen=True)
class CandidateSet:
    """The candidate lattice of one planning step (C candidates, F steps).

    Fields:
        trajectory        Trajectory [C,F,6] (``PlanState`` columns), step i at t0 + (i+1) dt
        labels            CandidateLabels (kind, terminal speed / offset, horizon, stop point)
        feasible          [C] bool: within every kinematic limit (the emergency stop always is)
        violations        [C,V] bool, columns ``Limit``
        start             FrenetState the lattice starts from
        lon_coefficients  [C,6] s(t) polynomial on [0, labels.horizon] (increasing powers; quartics padded)
        lat_coefficients  [C,6] D(sigma) polynomial of the lateral offset in the distance driven,
                          sigma = s - start.s [m], on [0, lat_length] (held at D(lat_length) beyond)
        lat_length        [C] [m] distance over which the lateral move happens
        s, d              [C,F] Frenet coordinates [m] of the samples on ``route``
        s_dot             [C,F] [m/s] route-tangential speed
        lon_jerk          [C,F] [m/s^3] d^3 s / dt^3 at the samples
    """

    trajectory: Trajectory
    labels: CandidateLabels
    feasible: np.ndarray
    violations: np.ndarray
    start: FrenetState
    lon_coefficients: np.ndarray
    lat_coefficients: np.ndarray
    lat_length: np.ndarray
    s: np.ndarray
    d: np.ndarray
    s_dot: np.ndarray
    lon_jerk: np.ndarray = field(repr=False)

    @property
    def num_candidates(self) -> int:
        return int(self.trajectory.states.shape[0])

    @property
    def states(self) -> np.ndarray:
        """[C,F,6] ``PlanState`` rows."""
        return self.trajectory.states

    @property
    def emergency_index(self) -> int:
        """Index of the emergency stop (always present)."""
        return int(np.flatnonzero(self.labels.kind == CandidateKind.EMERGENCY)[0])

    def select(self, index: np.ndarray) -> "CandidateSet":
        """Subset of candidates by integer index or boolean mask [C] (e.g. the feasible ones)."""
        index = np.asarray(index)
        lab = self.labels
        return CandidateSet(
            trajectory=Trajectory(self.trajectory.states[index], dt=self.trajectory.dt, t0=self.trajectory.t0,
                                  columns=self.trajectory.columns),
            labels=CandidateLabels(lab.kind[index], lab.terminal_speed[index], lab.terminal_offset[index],
                                   lab.horizon[index], lab.stop_s[index], lab.lane_change[index]),
            feasible=self.feasible[index], violations=self.violations[index], start=self.start,
            lon_coefficients=self.lon_coefficients[index], lat_coefficients=self.lat_coefficients[index],
            lat_length=self.lat_length[index], s=self.s[index], d=self.d[index], s_dot=self.s_dot[index],
            lon_jerk=self.lon_jerk[index])


def _pad6(c: np.ndarray) -> np.ndarray:
    return np.concatenate([c, np.zeros(c.shape[:-1] + (6 - c.shape[-1],))], axis=-1) if c.shape[-1] < 6 else c


def _evaluate(coeffs: np.ndarray, horizon: np.ndarray, t: np.ndarray):
    """Value, 1st, 2nd, 3rd time derivative [C,F] of quintics ``coeffs`` [C,6] at times t [F].

    Each polynomial holds its end state after its horizon [C]: the value continues at the end
    velocity, acceleration and jerk are 0 (the lattice's terminal accelerations are 0). One
    Horner pass for all four (same values as :func:`polyval` with derivative 0..3).
    """
    tc = np.minimum(t[None, :], horizon[:, None])  # [C,F]
    c = [coeffs[:, k:k + 1] for k in range(6)]
    p = ((((c[5] * tc + c[4]) * tc + c[3]) * tc + c[2]) * tc + c[1]) * tc + c[0]
    v = (((5.0 * c[5] * tc + 4.0 * c[4]) * tc + 3.0 * c[3]) * tc + 2.0 * c[2]) * tc + c[1]
    a = ((20.0 * c[5] * tc + 12.0 * c[4]) * tc + 6.0 * c[3]) * tc + 2.0 * c[2]
    j = (60.0 * c[5] * tc + 24.0 * c[4]) * tc + 6.0 * c[3]
    after = t[None, :] > horizon[:, None]
    return p + v * (t[None, :] - tc), v, np.where(after, 0.0, a), np.where(after, 0.0, j)


# max |P''(tau)| on [0, 1] of the quintic basis functions with zero end state: the unit move
# 10 tau^3 - 15 tau^4 + 6 tau^5 (10/sqrt(3)) and the unit start slope tau - 6 tau^3 + 8 tau^4 - 3 tau^5
# (the unit start curvature's is 1, at tau = 0)
_C_MOVE, _C_SLOPE = 10.0 / np.sqrt(3.0), 3.9402
_MAX_START_SLOPE = 2.0  # [-] |dd/ds| of the start direction (63 deg off the route) is clipped to this


def _lateral_start(st: FrenetState, route: Route, cfg: LatticeConfig) -> tuple[float, float]:
    """(D'(0), D''(0)) of the lateral profile d = D(s - s0): the ego's direction and curvature of motion."""
    kappa = float(route.frenet.curvature_at(st.s))
    scale = max(1.0 - kappa * st.d, 1e-3)
    if st.s_dot >= max(cfg.slow_speed, MIN_SPEED):
        slope = st.d_dot / st.s_dot  # == (1 - k d) tan(direction of the velocity relative to the route)
    else:
        rel = float(wrap_angle(st.heading - route.frenet.heading_at(st.s)))
        slope = scale * np.tan(np.clip(rel, -1.4, 1.4))
    slope = float(np.clip(slope, -_MAX_START_SLOPE, _MAX_START_SLOPE))
    v = max(st.s_dot, cfg.slow_speed, MIN_SPEED)
    curv = (st.d_ddot - slope * st.s_ddot) / v ** 2
    return slope, float(np.clip(curv, -cfg.max_curvature, cfg.max_curvature))


def _lateral_length(move: np.ndarray, slope: float, cfg: LatticeConfig) -> np.ndarray:
    """[C] shortest length [m] of a quintic D from (d0, slope, curv0) to (d0 + move, 0, 0) within the budget.

    |D''| <= |curv0| + _C_MOVE |move| / L^2 + _C_SLOPE |slope| / L (the basis maxima, a bound). The
    start curvature curv0 is the ego's own (no length changes it); the move's share, the other
    two terms, is kept within lateral_curvature_fraction x max_curvature by the smallest such L
    (at least min_lateral_distance). A longer move than needed is no better: an initial slope
    away from d1 carries the car further out the longer the move is.
    """
    room = cfg.lateral_curvature_fraction * cfg.max_curvature
    a, b = _C_MOVE * np.abs(move), _C_SLOPE * abs(slope)
    length = (b + np.sqrt(b * b + 4.0 * a * room)) / (2.0 * room)  # the positive root of room L^2 - b L - a
    return np.maximum(length, cfg.min_lateral_distance)


def _evaluate_along(coeffs: np.ndarray, length: np.ndarray, x: np.ndarray):
    """Value, 1st and 2nd derivative [C,F] of quintics ``coeffs`` [C,6] at per-sample arguments x [C,F].

    Outside [0, length] the polynomial continues linearly (value and slope at the nearer end,
    second derivative 0): before 0 along its start slope (a candidate rolling back a little),
    beyond ``length`` along its end slope (0 for a lateral move to rest: d holds).
    """
    xc = np.clip(x, 0.0, length[:, None])
    c = [coeffs[:, k:k + 1] for k in range(6)]
    p = ((((c[5] * xc + c[4]) * xc + c[3]) * xc + c[2]) * xc + c[1]) * xc + c[0]
    v = (((5.0 * c[5] * xc + 4.0 * c[4]) * xc + 3.0 * c[3]) * xc + 2.0 * c[2]) * xc + c[1]
    a = ((20.0 * c[5] * xc + 12.0 * c[4]) * xc + 6.0 * c[3]) * xc + 2.0 * c[2]
    outside = xc != x
    return p + v * (x - xc), v, np.where(outside, 0.0, a)


def generate_candidates(scene: Scene, route: Route, config: LatticeConfig = LatticeConfig(), *,
                        start: FrenetState | None = None) -> CandidateSet:
    """The candidate lattice for the ego of ``scene`` along ``route`` (vectorised, no per-candidate loop).

    Args:
        scene:  the scene (its ego state and box; the current time becomes ``t0``).
        route:  ``coplan.route.ego_route(scene)``; its ``stop_s`` and ``conflict_s`` give
                the stop candidates.
        config: ``LatticeConfig``.
        start:  the Frenet start state; None: :func:`ego_frenet_state` (closed-loop callers
                pass the previous plan's state here).
    Returns:
        ``CandidateSet``: keep candidates (terminal speed x offset x horizon), stop
        candidates (stop point x offset x stop time) and, last, the emergency stop. On a
        route with a ``lane_change`` the offsets are the change offsets then the stay offsets
        (class docstring of ``LatticeConfig``), ``labels.lane_change`` says which.

    Example:
        >>> route = ego_route(scene)
        >>> cands = generate_candidates(scene, route)
        >>> cands.trajectory.states.shape            # (C, 25, 6)
        >>> cands.select(cands.feasible).labels.names[:3]
    """
    st = ego_frenet_state(scene, route) if start is None else start
    if st.s_dot < MIN_SPEED and st.s_ddot < 0.0:
        # a car (nearly) at rest does not brake on into reverse: the backward difference of its last
        # two velocities still says "decelerating" as it stops, and polynomials started with that
        # acceleration would roll backwards first (and turn the plan's heading around)
        st = dataclasses.replace(st, s_ddot=0.0)
    cfg = config
    t = cfg.times
    half_length = 0.5 * route.ego_length

    # ---- lateral targets: around the reference; on a lane change, around the target lane (the
    # reference) and around the ego's own lane ("stay"), flagged by whether they change lanes
    offsets = np.asarray(cfg.lateral_offsets, dtype=np.float64)
    stop_offsets = np.asarray(cfg.stop_offsets, dtype=np.float64)
    keep_changes = stop_changes = 0  # the first this many offsets change lanes
    change = route.lane_change
    if change is not None:
        stay = change.offset + np.asarray(cfg.stay_offsets, dtype=np.float64)
        offsets = np.concatenate([np.asarray(cfg.keep_change_offsets, dtype=np.float64), stay])
        stop_offsets = np.concatenate([stop_offsets, stay])
        keep_changes, stop_changes = offsets.size - stay.size, stop_offsets.size - stay.size
    # ---- keep: terminal speed x offset x horizon
    speeds = cfg.speed_grid(max(st.s_dot, 0.0))
    horizons = np.asarray(cfg.horizons, dtype=np.float64)
    kv, ki, kt = (g.ravel() for g in np.meshgrid(speeds, np.arange(offsets.size), horizons, indexing="ij"))
    kd, k_change = offsets[ki], ki < keep_changes
    keep_lon = _pad6(quartic_coefficients(st.s, st.s_dot, st.s_ddot, kv, 0.0, kt))
    keep_lat_t = np.where(kv < cfg.slow_speed, cfg.slow_lateral_fraction * kt, kt)

    # ---- stop: stop point x offset x stop-time factor
    targets = []
    if route.stop_s is not None:
        targets.append(route.stop_s)
    if cfg.include_conflict_stops:
        front = st.s + half_length
        targets.extend(float(c) for c in route.conflict_s if front < c <= front + cfg.stop_lookahead)
    centre = np.asarray(targets, dtype=np.float64) - cfg.stop_margin - half_length  # where the centre rests
    centre = centre[centre > st.s + 1e-3]
    if cfg.max_stop_points is not None:
        # ``targets`` lists the red-light line first and the conflict points in route order, so the
        # cap keeps the line and then the nearest conflicts (what a plan must be able to stop for next)
        centre = centre[:int(cfg.max_stop_points)]
    centre = np.unique(centre)
    factors = np.asarray(cfg.stop_time_factors, dtype=np.float64)
    sc, si, sf = (g.ravel() for g in np.meshgrid(centre, np.arange(stop_offsets.size), factors, indexing="ij"))
    sd, s_change = stop_offsets[si], si < stop_changes
    nominal = np.clip(2.0 * (sc - st.s) / max(st.s_dot, 1e-3), cfg.min_stop_horizon, cfg.max_stop_horizon)
    st_t = sf * nominal
    stop_lat_t = cfg.slow_lateral_fraction * st_t
    stop_lon = quintic_coefficients(st.s, st.s_dot, st.s_ddot, sc, 0.0, 0.0, st_t) if sc.size else np.zeros((0, 6))

    # ---- emergency: constant max deceleration to rest, straight along the current direction of motion
    v_e = max(st.s_dot, 0.0)
    t_e = max(v_e / cfg.max_decel, 1e-3)
    em_lon = np.array([[st.s, v_e, -0.5 * cfg.max_decel, 0.0, 0.0, 0.0]])

    lon = np.concatenate([keep_lon, stop_lon, em_lon])
    horizon = np.concatenate([kt, st_t, [t_e]])
    n_keep, n_stop = kv.size, sc.size
    kind = np.concatenate([np.full(n_keep, CandidateKind.KEEP), np.full(n_stop, CandidateKind.STOP),
                           [CandidateKind.EMERGENCY]]).astype(np.int8)

    # ---- lateral: d = D(s - s0), a quintic in the distance driven (see the lattice notes)
    slope0, curv0 = _lateral_start(st, route, cfg)
    lat_t = np.concatenate([keep_lat_t, stop_lat_t])
    c = [lon[:-1, k] for k in range(6)]  # s(T_lat) of each candidate (T_lat <= its horizon)
    driven = (((((c[5] * lat_t + c[4]) * lat_t + c[3]) * lat_t + c[2]) * lat_t + c[1]) * lat_t + c[0]) - st.s
    d1 = np.concatenate([kd, sd])
    lat_length = np.maximum(driven, _lateral_length(d1 - st.d, slope0, cfg))
    lat = quintic_coefficients(st.d, slope0, curv0, d1, 0.0, 0.0, lat_length) if d1.size else np.zeros((0, 6))
    e_len = max(0.5 * v_e * t_e, 1e-3)  # braking distance
    lat = np.concatenate([lat, [[st.d, slope0, 0.0, 0.0, 0.0, 0.0]]])
    lat_length = np.concatenate([lat_length, [e_len]])

    # ---- sample
    s, s_d, s_dd, s_ddd = _evaluate(lon, horizon, t)
    reversing = (s_d < -cfg.reverse_tolerance).any(axis=1)  # the REVERSE limit, on the polynomials
    # a forward-driving car that a polynomial would roll back (within the tolerance) stops and holds
    # instead: s never decreases (a plan rolling back a few cm would turn its heading around)
    back = s_d < 0.0
    if back.any():
        s = np.maximum.accumulate(np.maximum(s, st.s), axis=1)
        s_d = np.maximum(s_d, 0.0)
        s_dd = np.where(back, 0.0, s_dd)
    dist, slope, bend = _evaluate_along(lat, lat_length, s - st.s)
    d = dist
    d_d = slope * s_d
    d_dd = bend * s_d ** 2 + slope * s_dd
    xy, theta = route.frenet.to_cartesian(s, d)
    kappa = route.frenet.curvature_at(s)
    cos_t, sin_t = np.cos(theta), np.sin(theta)
    scale = 1.0 - kappa * d
    v_t = scale * s_d
    a_t = scale * s_dd - 2.0 * kappa * d_d * s_d
    a_n = kappa * scale * s_d ** 2 + d_dd
    dx, dy = v_t * cos_t - d_d * sin_t, v_t * sin_t + d_d * cos_t
    ddx, ddy = a_t * cos_t - a_n * sin_t, a_t * sin_t + a_n * cos_t
    states = plan_from_xy_derivatives(xy[..., 0], dx, ddx, xy[..., 1], dy, ddy,
                                      initial_heading=np.full(lon.shape[0], st.heading))

    # ---- kinematic checks (on the samples; jerk also at t = 0 where quintic jerk peaks)
    acc = states[..., PlanState.ACCEL]
    speed = states[..., PlanState.SPEED]
    curv = states[..., PlanState.CURVATURE]
    jerk0 = 6.0 * lon[:, 3]  # d^3 s / dt^3 at t = 0
    violations = np.zeros((lon.shape[0], len(Limit)), dtype=bool)
    violations[:, Limit.ACCEL] = (acc > cfg.max_accel + 1e-9).any(axis=1)
    violations[:, Limit.DECEL] = (acc < -cfg.max_decel - 1e-9).any(axis=1)
    violations[:, Limit.JERK] = (np.abs(s_ddd) > cfg.max_jerk).any(axis=1) | (np.abs(jerk0) > cfg.max_jerk)
    # the car's turning limit, or the route's own bend where that is tighter: a car following its
    # lane must drive the lane's curvature (at its offset: k / (1 - k d)) whatever the limit says
    lane_curv = np.abs(kappa) / np.maximum(scale, 1e-3)
    violations[:, Limit.CURVATURE] = (np.abs(curv) > np.maximum(cfg.max_curvature, lane_curv) + 1e-9).any(axis=1)
    violations[:, Limit.LATERAL_ACCEL] = (speed ** 2 * np.abs(curv) > cfg.max_lateral_accel).any(axis=1)
    violations[:, Limit.REVERSE] = reversing
    emergency = kind == CandidateKind.EMERGENCY
    violations[emergency] = False  # never filtered
    feasible = ~violations.any(axis=1)

    labels = CandidateLabels(
        kind=kind,
        terminal_speed=np.concatenate([kv, np.zeros(n_stop), [0.0]]),
        terminal_offset=np.concatenate([kd, sd, [st.d + slope0 * e_len]]),
        horizon=horizon,
        stop_s=np.concatenate([np.full(n_keep, np.nan), sc, [np.nan]]),
        lane_change=np.concatenate([k_change, s_change, [False]]),
    )
    traj = Trajectory(states=states, dt=cfg.dt, t0=scene.timestamp, columns=PlanState)
    return CandidateSet(trajectory=traj, labels=labels, feasible=feasible, violations=violations, start=st,
                        lon_coefficients=lon, lat_coefficients=lat, lat_length=lat_length, s=s, d=d, s_dot=s_d,
                        lon_jerk=s_ddd)
