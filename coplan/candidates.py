"""Polynomial trajectory pieces and the training-time quintic "plan" fit.

This module holds the polynomial machinery that both users of quintic plans share:

* the candidate lattice (planner, run time) builds quintic / quartic profiles in the
  Frenet frame of the ego route and turns their derivatives into ``PlanState`` rows;
* the sample builder (training time) fits a quintic in time, per global axis, to the
  ego's ground-truth future (the "plan" of the PiP setting; see shared/docs/v2x-seq-tfd.md),
  so that training sees the same kind of plan the lattice makes at run time.

Polynomials are stored as coefficient arrays ``[..., n]`` in increasing power,
``p(t) = sum_i c[..., i] * t**i`` with t in seconds measured from the current step. All
functions broadcast over leading batch dimensions. Units: metres, seconds, radians.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coplan.errors import ShapeError
from coplan.geometry import hold_last_valid, wrap_angle
from coplan.types import AgentState, PlanState, Trajectory

__all__ = [
    "MIN_SPEED", "quintic_coefficients", "quartic_coefficients", "polyder", "polyval",
    "plan_from_xy_derivatives", "QuinticPlanFit", "quintic_plan_coefficients",
    "fit_quintic_plans", "fit_quintic_plan",
]

MIN_SPEED = 0.1  # [m/s] below this, heading is held and curvature is reported as 0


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
