"""Planning metrics with nuPlan's definitions, vectorised over candidates, agents, modes and time.

The same functions score the planner's candidates (``planners.scoring``, batch ``C``) and
evaluate one driven trajectory in a closed-loop benchmark (batch ``()``). Shapes:

    ego_states   [C,F,6] or [F,6]   ``PlanState`` rows (x, y, heading, speed, accel, curvature)
    prediction   ``Prediction`` [C,A,K,F,2] (conditioned on each candidate) or [A,K,F,2]
                 (shared by all candidates); step i at t0 + (i+1) dt, as the ego's
    agent_sizes  [A,2] length, width [m]

Where the numbers come from (motional/nuplan-devkit; file paths in that repository):

* comfort bounds: ``nuplan/planning/script/config/common/simulation_metric/low_level/``
  ``ego_lon_acceleration_statistics.yaml`` (min/max lon accel -4.05 / 2.40 m/s^2),
  ``ego_lat_acceleration_statistics.yaml`` (4.89 m/s^2), ``ego_yaw_rate_statistics.yaml``
  (0.95 rad/s), ``ego_yaw_acceleration_statistics.yaml`` (1.93 rad/s^2),
  ``ego_lon_jerk_statistics.yaml`` (4.13 m/s^3), ``ego_jerk_statistics.yaml`` (8.37 m/s^3);
* TTC: ``.../high_level/time_to_collision_within_bound_statistics.yaml`` (time_step_size
  0.1 s, time_horizon 3.0 s, least_min_ttc 0.95 s) and
  ``nuplan/planning/metrics/evaluation_metrics/common/time_to_collision_within_bound.py``;
* drivable area: ``.../high_level/drivable_area_compliance_statistics.yaml``
  (max_violation_threshold 0.3 m);
* at-fault collisions: ``nuplan/planning/metrics/evaluation_metrics/common/``
  ``no_ego_at_fault_collisions.py`` and ``nuplan/planning/simulation/observation/idm/utils.py``
  (ego stopped <= 5e-2 m/s, track stopped <= 5e-3 m/s, "behind" = more than 150 deg from
  the ego heading seen from the rear axle, "ahead" = within 20 deg);
* progress normalisation: tuplan_garage's PDM scorer (PROGRESS_DISTANCE_THRESHOLD 0.1 m).

Differences from nuPlan, on purpose:

* the others are predictions: every quantity is computed per mode and weighted by the
  mode's probability; agents are assumed independent, so the probability that any agent
  collides is ``1 - prod_a (1 - P_a)`` with ``P_a = sum_k p_ak 1[mode k collides]``;
* the others' headings and velocities come from the predicted displacement (backward
  differences; a step shorter than ``min_step`` keeps the previous heading, starting
  from the agent's current heading);
* nuPlan Savitzky-Golay-filters the ego's states before the comfort checks; these
  checks use plain finite differences of the plan (stricter for noisy plans);
* "ego in multiple lanes or off the drivable area" (which makes a lateral collision the
  ego's fault) is the caller's ``ego_in_lane`` mask; the scorer derives it from the
  route corridor.

Speed (``_interactions``): candidates are grouped by path length and, per group, a
conservative bounding-box prefilter keeps only the (agent, mode, step) elements some
candidate of the group can reach within the TTC horizon (typically 5-15% of the dense
[C,A,K,F] pairs at a 30-agent intersection); a prediction repeated for every candidate
(constant velocity) is stored once. Ego-to-agent offsets and agent velocities are float64
differences stored as float32 (sub-millimetre within a kilometre); only pairs whose bounding
circles meet (collisions) or whose centres come within reach under their relative velocity
(TTC) reach the oriented-box test. Every number is computed element by element as a dense
pass would, so the results do not depend on the grouping (``tests/planners/
test_interaction_reference.py`` compares against the dense implementation's stored
outputs). Use :func:`prepare_agents` once and pass the ``AgentForecast`` to several
metrics, or :func:`interaction_metrics` for collisions and TTC in one pass.
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from coplan.errors import ShapeError
from coplan.geometry import box_corners, hold_last_valid, point_segment_distance
from coplan.route import Route
from coplan.types import MapData, PlanState, PolygonType, Prediction

__all__ = [
    "ComfortBounds", "ComfortCheck", "ComfortResult", "comfort",
    "AgentForecast", "prepare_agents", "check_prediction",
    "CollisionType", "CollisionResult", "collision_probability", "at_fault_collision",
    "TTCResult", "time_to_collision", "interaction_metrics",
    "DrivableAreaResult", "drivable_area_compliance", "ego_corners",
    "progress", "normalized_progress", "lane_centring", "red_light_violation",
]

EGO_STOPPED_SPEED = 5e-2  # [m/s] nuPlan _get_collision_type stopped_speed_threshold
TRACK_STOPPED_SPEED = 5e-3  # [m/s] nuPlan is_track_stopped / TTC stopped_speed_threshold
BEHIND_ANGLE = math.radians(150.0)  # nuPlan is_agent_behind angle_tolerance
AHEAD_ANGLE = math.radians(20.0)  # nuPlan is_agent_ahead angle_tolerance
REAR_AXLE_FRACTION = 1.461 / 5.176  # rear axle behind the box centre, as a fraction of the length (nuPlan Pacifica)
_CHUNK = 400_000  # pair tests per chunk (bounds temporaries)


# ----------------------------------------------------------------------------- inputs
def _ego(states) -> tuple[np.ndarray, bool]:
    e = np.asarray(states, dtype=np.float64)
    if e.ndim == 2:
        e, batched = e[None], False
    elif e.ndim == 3:
        batched = True
    else:
        raise ShapeError(f"ego_states must be [C,F,{len(PlanState)}] or [F,{len(PlanState)}], got shape {e.shape}")
    if e.shape[-1] != len(PlanState):
        raise ShapeError(f"ego_states last dim must be {len(PlanState)} (PlanState), got shape {e.shape}")
    if not np.all(np.isfinite(e)):
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(e))[0])
        raise ShapeError(f"ego_states has non-finite values, first at index {idx}")
    return e, batched


def _size(name: str, size, shape: tuple) -> np.ndarray:
    a = np.asarray(size, dtype=np.float64)
    if a.shape != shape or not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ShapeError(f"{name} must be {shape} positive finite lengths [m], got shape {a.shape}: "
                         f"{np.ravel(a)[:6].tolist()}")
    return a


def check_prediction(prediction: Prediction, num_candidates: int, num_steps: int, dt: float | None = None,
                     where: str = "prediction", *, scan_finite: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Trajectories [C',A,K,F,2] and probabilities [C',A,K] (C' = C or 1) of a checked prediction.

    Raises ``ShapeError`` on a wrong batch or horizon, a different dt, or any NaN / inf
    (naming the first offending candidate, agent, mode and step). ``scan_finite=False`` skips
    the NaN / inf scan for a prediction that already passed ``Prediction.validate``.
    """
    tr = np.asarray(prediction.trajectories, dtype=np.float64)
    pr = np.asarray(prediction.probabilities, dtype=np.float64)
    if tr.ndim == 4:
        tr, pr = tr[None], pr[None]
    if tr.ndim != 5 or tr.shape[-1] != 2:
        raise ShapeError(f"{where}.trajectories must be [C,A,K,F,2] or [A,K,F,2], got shape "
                         f"{np.shape(prediction.trajectories)}")
    if pr.shape != tr.shape[:3]:
        raise ShapeError(f"{where}.probabilities must be {tr.shape[:3]} to match the trajectories, got {pr.shape}")
    if tr.shape[0] not in (1, num_candidates):
        raise ShapeError(f"{where} is conditioned on {tr.shape[0]} candidates, expected {num_candidates} (or none)")
    if tr.shape[3] != num_steps:
        raise ShapeError(f"{where} has {tr.shape[3]} future steps, expected {num_steps} like the ego's plan")
    if dt is not None and abs(float(prediction.dt) - dt) > 1e-9:
        raise ShapeError(f"{where}.dt is {prediction.dt} s, expected {dt} s like the ego's plan")
    for name, arr, axes in (("trajectories", tr, "candidate, agent, mode, step, xy"),
                            ("probabilities", pr, "candidate, agent, mode")) if scan_finite else ():
        bad = ~np.isfinite(arr)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ShapeError(f"{where}.{name} has {int(bad.sum())} NaN/inf values, first at ({axes}) = {idx}; "
                             f"NaN predictions are rejected")
    if np.any(pr < -1e-9):
        raise ShapeError(f"{where}.probabilities must be >= 0")
    return tr, pr


class AgentForecast:
    """The others' predicted boxes, prepared once and shared by the collision and TTC metrics.

    Build it with :func:`prepare_agents`. Attributes: ``xy`` [C',A,K,F,2] (C' = C or 1),
    ``prob`` [C',A,K], ``half`` [A,2] half length / width [m], ``dt`` [s], ``initial_xy``
    [A,2] current positions (NaN where unknown), ``initial_heading`` [A] [rad]. Velocities
    are backward differences of the positions (the first step from ``initial_xy`` when
    known, else the forward difference); headings follow the displacement and hold while a
    step is shorter than ``min_step`` (starting from ``initial_heading``), unless explicit
    ``agent_headings`` were given.
    """

    def __init__(self, xy, prob, sizes, dt, initial_xy, initial_heading, agent_headings, min_step):
        self.xy = xy
        self.prob = prob
        self.half = 0.5 * sizes
        self.dt = float(dt)
        self.initial_xy = initial_xy
        self.initial_heading = initial_heading
        self.explicit_heading = agent_headings
        self.min_step = float(min_step)
        self._velocity: tuple[np.ndarray, np.ndarray] | None = None
        self._speed_max: np.ndarray | None = None

    @property
    def num_agents(self) -> int:
        return int(self.xy.shape[1])

    def _cp(self, c: np.ndarray) -> np.ndarray:
        return np.minimum(c, self.xy.shape[0] - 1)

    def block(self, sl: slice) -> "AgentForecast":
        """The forecast for a block of candidates (shared when it is not conditioned on them)."""
        if self.xy.shape[0] == 1:
            return self
        out = AgentForecast(self.xy[sl], self.prob[sl], 2.0 * self.half, self.dt, self.initial_xy,
                            self.initial_heading, None if self.explicit_heading is None else self.explicit_heading[sl],
                            self.min_step)
        if self._velocity is not None:
            out._velocity = (self._velocity[0][sl], self._velocity[1][sl])
        return out

    def velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """vx, vy [C',A,K,F] [m/s] float32: backward differences (cached)."""
        if self._velocity is None:
            tr = self.xy  # [C',A,K,F,2]
            known = np.isfinite(self.initial_xy).all(axis=-1)[None, :, None, None]  # [1,A,1,1]
            v = np.empty(tr.shape, dtype=np.float32)  # both axes in one pass (contiguous, not strided per axis)
            np.subtract(tr[..., 1:, :], tr[..., :-1, :], out=v[..., 1:, :], casting="same_kind")
            first = tr[..., 0, :] - np.nan_to_num(self.initial_xy)[None, :, None, :]
            fwd = tr[..., 1, :] - tr[..., 0, :] if tr.shape[-2] > 1 else np.zeros_like(first)
            v[..., 0, :] = np.where(known, first, fwd)
            v *= np.float32(1.0 / self.dt)
            self._velocity = (v[..., 0], v[..., 1])
        return self._velocity

    def speed_bound(self, rows: np.ndarray | None = None) -> np.ndarray:
        """[A,K,F] float64 largest speed [m/s] of each mode step over the candidates ``rows`` (all: None)."""
        if rows is None and self._speed_max is not None:
            return self._speed_max
        vx, vy = self.velocity()
        if rows is not None:
            vx, vy = vx[rows], vy[rows]
        v2 = vx * vx
        v2 += vy * vy  # float32: the prefilter's margin covers the rounding
        out = np.sqrt(v2.max(axis=0).astype(np.float64))
        if rows is None:
            self._speed_max = out
        return out

    def velocity_at(self, c, a, k, f) -> np.ndarray:
        """[M,2] velocity [m/s] at step f of each (candidate, agent, mode, step)."""
        vx, vy = self.velocity()
        cp = self._cp(c)
        return np.stack([vx[cp, a, k, f], vy[cp, a, k, f]], axis=-1)

    def directions(self, c, a, k) -> np.ndarray:
        """[M,F,2] unit heading vectors of the (candidate, agent, mode) triples."""
        if self.explicit_heading is not None:
            h = self.explicit_heading[self._cp(c), a, k]
            return np.stack([np.cos(h), np.sin(h)], axis=-1)
        vx, vy = self.velocity()
        cp = self._cp(c)
        sx, sy = vx[cp, a, k] * self.dt, vy[cp, a, k] * self.dt  # [M,F] step [m]
        length = np.sqrt(sx * sx + sy * sy)
        moving = length >= self.min_step
        out = np.empty(sx.shape + (2,))
        safe = np.where(moving, length, 1.0)
        out[..., 0], out[..., 1] = sx / safe, sy / safe
        held = np.flatnonzero(~moving.all(axis=1))  # only rows with a short step need the hold
        if held.size:
            h0 = self.initial_heading[np.asarray(a)[held] if np.ndim(a) else a]
            mv = moving[held]
            ux = hold_last_valid(out[held, :, 0], mv, initial=np.cos(h0))
            uy = hold_last_valid(out[held, :, 1], mv, initial=np.sin(h0))
            n = np.sqrt(ux * ux + uy * uy)
            out[held, :, 0], out[held, :, 1] = ux / n, uy / n
        return out


def prepare_agents(prediction: Prediction, agent_sizes, *, num_candidates: int | None = None,
                   num_steps: int | None = None, dt: float | None = None, agent_headings: np.ndarray | None = None,
                   initial_xy: np.ndarray | None = None, initial_headings: np.ndarray | None = None,
                   min_step: float = 0.05, checked: bool = False) -> AgentForecast:
    """Check a prediction and prepare it for :func:`collision_probability` / :func:`time_to_collision`.

    Args:
        prediction:       ``Prediction`` [C,A,K,F,2] or [A,K,F,2] (NaN -> ``ShapeError``).
        agent_sizes:      [A,2] length, width [m].
        num_candidates:   C of the plans it will be compared with (None: not checked).
        num_steps:        F of those plans (None: not checked).
        dt:               [s] step of those plans (None: not checked).
        agent_headings:   [C,A,K,F] / [A,K,F] explicit headings [rad]; None: from the displacement.
        initial_xy:       [A,2] current positions [m] (NaN rows unknown); None: unknown.
        initial_headings: [A] current headings [rad], held until an agent first moves.
        min_step:         [m] shorter displacements keep the previous heading.
        checked:          the caller already ran :func:`check_prediction` on it (skip the NaN scan).
    """
    tr = np.asarray(prediction.trajectories, dtype=np.float64)
    c_n = num_candidates if num_candidates is not None else (tr.shape[0] if tr.ndim == 5 else 1)
    f_n = num_steps if num_steps is not None else tr.shape[-2]
    if checked:
        tr, pr = np.asarray(prediction.trajectories, dtype=np.float64), np.asarray(prediction.probabilities,
                                                                                   dtype=np.float64)
        tr, pr = (tr[None], pr[None]) if tr.ndim == 4 else (tr, pr)
    else:
        tr, pr = check_prediction(prediction, c_n, f_n, dt)
    a = tr.shape[1]
    sizes = _size("agent_sizes", agent_sizes, (a, 2))
    h0 = np.zeros(a) if initial_headings is None else np.asarray(initial_headings, dtype=np.float64)
    if h0.shape != (a,):
        raise ShapeError(f"initial_headings must be [{a}], got shape {h0.shape}")
    h0 = np.where(np.isfinite(h0), h0, 0.0)
    p0 = np.full((a, 2), np.nan) if initial_xy is None else np.asarray(initial_xy, dtype=np.float64)
    if p0.shape != (a, 2):
        raise ShapeError(f"initial_xy must be [{a},2], got shape {p0.shape}")
    explicit = None
    if agent_headings is not None:
        explicit = np.asarray(agent_headings, dtype=np.float64)
        if explicit.ndim == 3:
            explicit = explicit[None]
        if explicit.shape[1:] != tr.shape[1:4] or explicit.shape[0] not in (1, tr.shape[0]):
            raise ShapeError(f"agent_headings must be {tr.shape[:4]} (or without the candidate dim), "
                             f"got shape {np.shape(agent_headings)}")
        if not np.all(np.isfinite(explicit)):
            raise ShapeError("agent_headings has non-finite values")
        explicit = np.broadcast_to(explicit, tr.shape[:4])
    elif tr.shape[0] > 1 and _same_for_every_candidate(tr, pr):
        tr, pr = tr[:1], pr[:1]  # e.g. constant velocity repeated C times: the metrics broadcast one copy
    return AgentForecast(tr, pr, sizes, prediction.dt, p0, h0, explicit, min_step)


def _same_for_every_candidate(tr: np.ndarray, pr: np.ndarray) -> bool:
    """Whether a conditioned prediction [C,A,K,F,2] / [C,A,K] is one prediction repeated (exact equality)."""
    if tr.strides[0] == 0 and pr.strides[0] == 0:  # a broadcast view
        return True
    if not (np.array_equal(tr[-1], tr[0]) and np.array_equal(pr[-1], pr[0])):  # cheap rejection first
        return False
    return bool((tr == tr[:1]).all() and (pr == pr[:1]).all())


def _overlap(dx, dy, u1x, u1y, l1, w1, u2x, u2y, l2, w2) -> np.ndarray:
    """Separating-axis test of oriented boxes (half extents l, w; unit headings u); touching overlaps."""
    cos = np.abs(u1x * u2x + u1y * u2y)
    sin = np.abs(u1x * u2y - u1y * u2x)
    sep = np.abs(dx * u1x + dy * u1y) > l1 + l2 * cos + w2 * sin
    sep |= np.abs(-dx * u1y + dy * u1x) > w1 + l2 * sin + w2 * cos
    sep |= np.abs(dx * u2x + dy * u2y) > l2 + l1 * cos + w1 * sin
    sep |= np.abs(-dx * u2y + dy * u2x) > w2 + l1 * sin + w1 * cos
    return ~sep


def _relative_angle(ego_xy, ego_u, rear_offset, agent_xy) -> np.ndarray:
    """Angle [rad] between the ego heading and the ray from its rear axle to the agent centre."""
    rx = agent_xy[..., 0] - (ego_xy[..., 0] - rear_offset * ego_u[..., 0])
    ry = agent_xy[..., 1] - (ego_xy[..., 1] - rear_offset * ego_u[..., 1])
    n = np.hypot(rx, ry)
    cosang = np.where(n > 0, (rx * ego_u[..., 0] + ry * ego_u[..., 1]) / np.where(n > 0, n, 1.0), 1.0)
    return np.arccos(np.clip(cosang, -1.0, 1.0))


def _any_agent(prob_event: np.ndarray) -> np.ndarray:
    """[C,A] per-agent event probabilities -> [C] probability that any agent has the event (independence)."""
    return 1.0 - np.prod(1.0 - np.clip(prob_event, 0.0, 1.0), axis=-1)


# ----------------------------------------------------------------------------- comfort
@dataclass(frozen=True)
class ComfortBounds:
    """nuPlan ``ego_is_comfortable`` thresholds (see the module docstring for the source files)."""

    min_lon_accel: float = -4.05  # [m/s^2]
    max_lon_accel: float = 2.40  # [m/s^2]
    max_abs_lat_accel: float = 4.89  # [m/s^2]
    max_abs_yaw_rate: float = 0.95  # [rad/s]
    max_abs_yaw_accel: float = 1.93  # [rad/s^2]
    max_abs_lon_jerk: float = 4.13  # [m/s^3]
    max_abs_mag_jerk: float = 8.37  # [m/s^3]


class ComfortCheck(IntEnum):
    """Columns of ``ComfortResult.within`` / ``.worst``."""

    LON_ACCEL = 0
    LAT_ACCEL = 1
    YAW_RATE = 2
    YAW_ACCEL = 3
    LON_JERK = 4
    JERK_MAGNITUDE = 5


@dataclass(frozen=True)
class ComfortResult:
    """comfortable [...] bool (every check within bounds); within [...,6] bool; worst [...,6]
    the worst value of each quantity (signed min or max for the longitudinal acceleration,
    whichever bound is closer to being broken; absolute maxima otherwise)."""

    comfortable: np.ndarray
    within: np.ndarray
    worst: np.ndarray


def comfort(ego_states, dt: float, bounds: ComfortBounds = ComfortBounds(), *,
            initial_state: np.ndarray | None = None) -> ComfortResult:
    """nuPlan's ``ego_is_comfortable`` on plans [C,F,6] or [F,6] sampled every ``dt`` seconds.

    Longitudinal acceleration is ``PlanState.ACCEL``; lateral acceleration ``speed^2 * curvature``;
    yaw rate / yaw acceleration / longitudinal jerk / jerk magnitude (the time derivative of
    |(a_lon, a_lat)|) are second-order finite differences (``np.gradient``) along the plan.
    ``initial_state`` [6] (or [C,6]): the current state, prepended so that the differences
    see the jump from now into the plan.
    """
    e, batched = _ego(ego_states)
    if not dt > 0:
        raise ShapeError(f"dt must be > 0 s, got {dt!r}")
    if initial_state is not None:
        s0 = np.broadcast_to(np.asarray(initial_state, dtype=np.float64), (e.shape[0], e.shape[2]))
        e = np.concatenate([s0[:, None], e], axis=1)
    heading = np.unwrap(e[..., PlanState.HEADING], axis=-1)
    speed, lon = e[..., PlanState.SPEED], e[..., PlanState.ACCEL]
    lat = speed ** 2 * e[..., PlanState.CURVATURE]
    if e.shape[1] >= 2:
        yaw_rate = np.gradient(heading, dt, axis=-1)
        yaw_acc = np.gradient(yaw_rate, dt, axis=-1)
        lon_jerk = np.gradient(lon, dt, axis=-1)
        mag_jerk = np.gradient(np.hypot(lon, lat), dt, axis=-1)
    else:
        yaw_rate = speed * e[..., PlanState.CURVATURE]
        yaw_acc = lon_jerk = mag_jerk = np.zeros_like(speed)
    lo, hi = lon.min(axis=-1), lon.max(axis=-1)
    worst = np.stack([np.where(lo / bounds.min_lon_accel >= hi / bounds.max_lon_accel, lo, hi),
                      np.abs(lat).max(-1), np.abs(yaw_rate).max(-1), np.abs(yaw_acc).max(-1),
                      np.abs(lon_jerk).max(-1), np.abs(mag_jerk).max(-1)], axis=-1)
    within = np.stack([(lo >= bounds.min_lon_accel) & (hi <= bounds.max_lon_accel),
                       worst[..., 1] <= bounds.max_abs_lat_accel, worst[..., 2] <= bounds.max_abs_yaw_rate,
                       worst[..., 3] <= bounds.max_abs_yaw_accel, worst[..., 4] <= bounds.max_abs_lon_jerk,
                       worst[..., 5] <= bounds.max_abs_mag_jerk], axis=-1)
    ok = within.all(axis=-1)
    if not batched:
        ok, within, worst = ok[0], within[0], worst[0]
    return ComfortResult(comfortable=ok, within=within, worst=worst)


# --------------------------------------------------------------------------- collisions
class CollisionType(IntEnum):
    """nuPlan's collision categories (``collision_utils.CollisionType``)."""

    STOPPED_EGO = 0  # ego (nearly) at rest: not at fault
    STOPPED_TRACK = 1  # the other is at rest: at fault
    ACTIVE_FRONT = 2  # ego's front bumper hits the other: at fault
    ACTIVE_REAR = 3  # the other is behind the ego (hits it from behind): not at fault
    ACTIVE_LATERAL = 4  # side contact: at fault only when the ego is outside its lane


NO_COLLISION = -1


@dataclass(frozen=True)
class CollisionResult:
    """Oriented-box collisions of the ego's plan(s) with every predicted mode.

    Fields ([C] batch; no C for a single plan):
        probability           [C] P(collision with any agent) = 1 - prod_a (1 - sum_k p_ak c_ak)
        at_fault_probability  [C] the same over at-fault collisions only
        first_time            [C] [s] after t0 of the earliest collision among modes with
                              p > 0 (inf when none)
        collides              [C,A,K] bool, the mode collides at some step
        first_step            [C,A,K] int, step of its first overlap (-1 when none)
        collision_type        [C,A,K] int8 ``CollisionType`` at the first overlap (-1 when none)
        at_fault              [C,A,K] bool
        probabilities         [C,A,K] the mode probabilities used
    """

    probability: np.ndarray
    at_fault_probability: np.ndarray
    first_time: np.ndarray
    collides: np.ndarray
    first_step: np.ndarray
    collision_type: np.ndarray
    at_fault: np.ndarray
    probabilities: np.ndarray


def _ego_units(e: np.ndarray) -> np.ndarray:
    h = e[..., PlanState.HEADING]
    return np.stack([np.cos(h), np.sin(h)], axis=-1)


_PAIR_BUDGET = 600_000  # (candidate, surviving agent step) pairs per chunk: bounds the temporaries
_GROUP_SIZE = 24  # candidates per group of similar progress: each group gets its own prefilter
_PREFILTER_MARGIN = 0.5  # [m] slack of the prefilter over the float32 rounding of the pair tests


def _survivors(e: np.ndarray, half_e: np.ndarray, ag: AgentForecast, rows: np.ndarray,
               reach_time: float) -> np.ndarray:
    """[A,K,F] bool: the (agent, mode, step) elements that can interact with one of the candidates ``rows``.

    Conservative: an element is dropped only when its centre stays farther from every
    candidate's centre than both boxes' circumradii (no overlap, so no collision) plus what
    the two can close in ``reach_time`` [s] at the fastest candidate's speed of that step and
    the mode's own speed (no closest approach within reach under the TTC projection). The test
    runs on bounding boxes -- the candidates' centres at each step against the mode's
    positions over those candidates -- so it costs O(C F + A K F) per group, not O(C A K F).
    """
    xy = e[rows, :, :2]
    lo_e, hi_e = xy.min(axis=0), xy.max(axis=0)  # [F,2]
    if ag.xy.shape[0] == 1:
        lo_a = hi_a = ag.xy[0]  # [A,K,F,2]
    else:
        axy = ag.xy[rows]
        lo_a, hi_a = axy.min(axis=0), axy.max(axis=0)
    gap = np.maximum(np.maximum(lo_a - hi_e, lo_e - hi_a), 0.0)
    dist = np.sqrt(gap[..., 0] ** 2 + gap[..., 1] ** 2)
    reach = (float(np.hypot(*half_e)) + np.hypot(ag.half[:, 0], ag.half[:, 1]) + _PREFILTER_MARGIN)[:, None, None]
    if reach_time > 0.0:
        v_a = ag.speed_bound() if ag.xy.shape[0] == 1 else ag.speed_bound(rows)  # [A,K,F]
        v_e = np.abs(e[rows, :, PlanState.SPEED]).max(axis=0)  # [F]
        reach = reach + (v_e + v_a) * (reach_time * (1.0 + 1e-3))
    return dist <= reach


def _directions_at(ag: AgentForecast, c: np.ndarray, a: np.ndarray, k: np.ndarray, f: np.ndarray) -> np.ndarray:
    """[N,2] unit heading of the agent at (candidate, agent, mode, step): ``directions`` of each distinct row once."""
    a_n, k_n = ag.xy.shape[1:3]
    key = (ag._cp(c) * a_n + a) * k_n + k
    rows, inverse = np.unique(key, return_inverse=True)
    rc, rest = np.divmod(rows, a_n * k_n)
    ra, rk = np.divmod(rest, k_n)
    return ag.directions(rc, ra, rk)[inverse, f]


def _candidate_groups(e: np.ndarray) -> list[np.ndarray]:
    """Candidates in groups of similar path length (sorted): tight per-group bounding boxes for the prefilter."""
    c_n = e.shape[0]
    if c_n <= _GROUP_SIZE:
        return [np.arange(c_n)]
    step = np.diff(e[..., :2], axis=1)
    length = np.sqrt((step ** 2).sum(-1)).sum(-1)  # [C] [m]
    return np.array_split(np.argsort(length, kind="stable"), int(np.ceil(c_n / _GROUP_SIZE)))


def _interactions(e: np.ndarray, half_e: np.ndarray, ag: AgentForecast, lane: np.ndarray, inter: np.ndarray,
                  taus: np.ndarray, *, with_collisions: bool = True, with_ttc: bool = True,
                  ego_stopped: float = EGO_STOPPED_SPEED, track_stopped: float = TRACK_STOPPED_SPEED,
                  ttc_stopped: float = TRACK_STOPPED_SPEED, collisions: tuple | None = None):
    """Collisions and TTC of plans e [C,F,6] against a forecast, on the element pairs that can interact.

    1. candidates are grouped by path length; per group, :func:`_survivors` keeps the
       (agent, mode, step) elements some candidate of the group can reach;
    2. the ego-to-agent offsets of every (candidate, survivor) pair of the group (float64
       differences stored as float32: sub-millimetre within a kilometre);
    3. collisions: pairs whose bounding circles meet get the oriented-box test; the first
       overlapping step of each (candidate, agent, mode) is classified (nuPlan's rules);
    4. TTC: pairs whose centres come within reach under their relative velocity within the
       projection horizon, not yet collided and relevant (ahead, or not behind in a junction /
       outside the lane) get the oriented-box test at each projection time.

    Every number is computed element by element with the same operations as a dense pass over
    [C,A,K,F] would use, so the results do not depend on the grouping or the prefilter (which
    only drops elements that provably fail both tests).

    Returns (collides, first_step, collision_type, at_fault) [C,A,K] (None without
    ``with_collisions``) and ttc [C,A,K] (None without ``with_ttc``). ``collisions``: the
    (first_step, at_fault) of a previous collision pass, used by TTC instead of computing them.
    """
    c_n, f_n = e.shape[:2]
    a_n, k_n = ag.xy.shape[1:3]
    own = collisions is None and with_collisions
    if collisions is None:
        first_step = np.full((c_n, a_n, k_n), -1, dtype=np.int64)
        ctype = np.full((c_n, a_n, k_n), NO_COLLISION, dtype=np.int8)
    else:
        first_step, at_fault = collisions
    do_ttc = with_ttc and taus.size > 0
    ttc = np.full((c_n, a_n, k_n), np.inf) if with_ttc else None
    t_max = float(taus[-1]) if do_ttc else 0.0
    if c_n and a_n and k_n and f_n and (own or do_ttc):
        eu = _ego_units(e)
        r_e = float(np.hypot(*half_e))
        reach2_all = (r_e + np.hypot(ag.half[:, 0], ag.half[:, 1])) ** 2  # [A] bounding circles touch
        shared = ag.xy.shape[0] == 1
        for group in _candidate_groups(e):
            sa, sk, sf = np.nonzero(_survivors(e, half_e, ag, group, t_max))
            if not sa.size:
                continue
            reach2 = reach2_all[sa]
            per = max(1, _PAIR_BUDGET // sa.size)
            for g0 in range(0, group.size, per):
                rows = group[g0:g0 + per]
                axy = ag.xy[0, sa, sk, sf] if shared else ag.xy[rows[:, None], sa, sk, sf]  # [M,2] / [Cb,M,2]
                eb = e[rows]
                dx = np.empty((rows.size, sa.size), dtype=np.float32)
                dy = np.empty((rows.size, sa.size), dtype=np.float32)
                np.subtract(axy[..., 0], eb[:, sf, PlanState.X], out=dx, casting="same_kind")
                np.subtract(axy[..., 1], eb[:, sf, PlanState.Y], out=dy, casting="same_kind")
                d2 = dx * dx
                d2 += dy * dy
                if own:
                    _pairs_collisions(e, half_e, eu, ag, rows, d2 <= reach2, dx, dy, sa, sk, sf, first_step, ctype,
                                      ego_stopped, track_stopped)
                if do_ttc:
                    _pairs_ttc(e, half_e, eu, ag, rows, shared, dx, dy, d2, reach2, sa, sk, sf, lane, inter,
                               first_step, taus, ttc_stopped, ttc)
    parts = None
    if own:
        collides = first_step >= 0
        step_idx = np.maximum(first_step, 0)
        in_lane = np.take_along_axis(lane, step_idx.reshape(c_n, -1), axis=1).reshape(step_idx.shape)
        at_fault = collides & ((ctype == CollisionType.STOPPED_TRACK) | (ctype == CollisionType.ACTIVE_FRONT)
                               | ((ctype == CollisionType.ACTIVE_LATERAL) & ~in_lane))
        parts = (collides, first_step, ctype, at_fault)
    if with_ttc and (own or collisions is not None):
        ttc = np.where(at_fault, 0.0, ttc)
    return parts, ttc


def _pairs_collisions(e, half_e, eu, ag: AgentForecast, rows: np.ndarray, near, dx, dy, sa, sk, sf, first_step,
                      ctype, ego_stopped: float, track_stopped: float) -> None:
    """Oriented-box collisions of the near pairs of the candidates ``rows``; fills first_step / ctype in place."""
    ci, mi = np.nonzero(near)
    if not ci.size:
        return
    c, a, k, f = rows[ci], sa[mi], sk[mi], sf[mi]
    u = _directions_at(ag, c, a, k, f)  # [N,2]
    hit = _overlap(dx[ci, mi], dy[ci, mi], eu[c, f, 0], eu[c, f, 1], half_e[0], half_e[1], u[:, 0], u[:, 1],
                   ag.half[a, 0], ag.half[a, 1])
    h = np.flatnonzero(hit)
    if not h.size:
        return
    # pairs come ordered by candidate row, then agent, mode, step: a triple's first hit is its first step
    _, first = np.unique((c[h] * ag.xy.shape[1] + a[h]) * ag.xy.shape[2] + k[h], return_index=True)
    sel = h[first]
    cc, aa, kk, ff, uu = c[sel], a[sel], k[sel], f[sel], u[sel]
    first_step[cc, aa, kk] = ff
    exy = e[cc, ff, :2]
    eu_h = eu[cc, ff]
    agent_xy = ag.xy[ag._cp(cc), aa, kk, ff]
    ego_speed = e[cc, ff, PlanState.SPEED]
    track_speed = np.hypot(*ag.velocity_at(cc, aa, kk, ff).T)
    angle = _relative_angle(exy, eu_h, REAR_AXLE_FRACTION * 2.0 * half_e[0], agent_xy)
    # the front bumper as a zero-length box on the front edge: segment-vs-box by the same SAT
    front = exy + half_e[0] * eu_h
    bumper = _overlap(agent_xy[:, 0] - front[:, 0], agent_xy[:, 1] - front[:, 1], eu_h[:, 0], eu_h[:, 1], 0.0,
                      half_e[1], uu[:, 0], uu[:, 1], ag.half[aa, 0], ag.half[aa, 1])
    ctype[cc, aa, kk] = np.select(
        [ego_speed <= ego_stopped, track_speed <= track_stopped, angle > BEHIND_ANGLE, bumper],
        [CollisionType.STOPPED_EGO, CollisionType.STOPPED_TRACK, CollisionType.ACTIVE_REAR, CollisionType.ACTIVE_FRONT],
        CollisionType.ACTIVE_LATERAL)


def _pairs_ttc(e, half_e, eu, ag: AgentForecast, rows: np.ndarray, shared: bool, dx, dy, d2, reach2, sa, sk, sf,
               lane, inter, first_step, taus, stopped: float, ttc) -> None:
    """nuPlan TTC of the pairs of the candidates ``rows``; lowers ttc [C,A,K] in place."""
    t_max = float(taus[-1])
    ego_speed = e[rows, :, PlanState.SPEED]  # [Cb,F]
    # 0. a cheap bound first: the centres cannot close faster than the sum of the two speeds
    v_a = (ag.speed_bound() if shared else ag.speed_bound(rows))[sa, sk, sf]  # [M]
    reach = np.sqrt(reach2) + _PREFILTER_MARGIN + (np.abs(ego_speed)[:, sf] + v_a) * (t_max * (1.0 + 1e-3))
    ci, mi = np.nonzero(d2 <= reach * reach)
    if not ci.size:
        return
    c, f = rows[ci], sf[mi]
    vx, vy = ag.velocity()
    cv = 0 if shared else c
    speed = e[c, f, PlanState.SPEED]
    # 1. closest approach of the centres under their relative velocity within the horizon
    rvx = vx[cv, sa[mi], sk[mi], f] - (eu[c, f, 0] * speed).astype(np.float32)
    rvy = vy[cv, sa[mi], sk[mi], f] - (eu[c, f, 1] * speed).astype(np.float32)
    pdx, pdy = dx[ci, mi], dy[ci, mi]
    vv = rvx * rvx
    vv += rvy * rvy
    np.maximum(vv, 1e-12, out=vv)
    t_star = pdx * rvx
    t_star += pdy * rvy
    t_star /= vv
    np.negative(t_star, out=t_star)
    np.minimum(np.maximum(t_star, 0.0, out=t_star), t_max, out=t_star)  # time of closest approach
    cx = rvx * t_star
    cx += pdx
    cy = rvy * t_star
    cy += pdy
    cx *= cx
    cy *= cy
    cx += cy
    close = cx <= reach2[mi]
    close &= speed > stopped  # the ego moves
    keep = np.flatnonzero(close)
    ci, mi, rvx, rvy = ci[keep], mi[keep], rvx[keep], rvy[keep]
    c, a, k, f = rows[ci], sa[mi], sk[mi], sf[mi]
    # 2. the mode has not collided yet (it is dropped from its collision step on)
    fs = first_step[c, a, k]
    keep = (fs < 0) | (f < fs)
    ci, mi, c, a, k, f = ci[keep], mi[keep], c[keep], a[keep], k[keep], f[keep]
    if not ci.size:
        return
    rel_v = np.stack([rvx[keep], rvy[keep]], axis=-1)
    # 3. nuPlan's relevance: ahead, or not behind while in an intersection / outside the lane
    agent_xy = ag.xy[ag._cp(c), a, k, f]
    angle = _relative_angle(e[c, f, :2], eu[c, f], REAR_AXLE_FRACTION * 2.0 * half_e[0], agent_xy)
    keep = (angle < AHEAD_ANGLE) | ((inter[c, f] | ~lane[c, f]) & (angle <= BEHIND_ANGLE))
    ci, mi, c, a, k, f, rel_v = ci[keep], mi[keep], c[keep], a[keep], k[keep], f[keep], rel_v[keep]
    if not ci.size:
        return
    # 4. oriented boxes at each projection time
    u = _directions_at(ag, c, a, k, f)  # [N,2]
    pdx, pdy = dx[ci, mi], dy[ci, mi]
    first_hit = np.full(ci.size, np.inf)
    step = max(1, _CHUNK // taus.size)
    for s0 in range(0, ci.size, step):
        sl = slice(s0, s0 + step)
        ddx = pdx[sl, None] + rel_v[sl, 0, None] * taus
        ddy = pdy[sl, None] + rel_v[sl, 1, None] * taus
        hit = _overlap(ddx, ddy, eu[c[sl], f[sl], 0, None], eu[c[sl], f[sl], 1, None], half_e[0], half_e[1],
                       u[sl, 0, None], u[sl, 1, None], ag.half[a[sl], 0, None], ag.half[a[sl], 1, None])
        first_hit[sl] = np.where(hit.any(axis=1), taus[np.argmax(hit, axis=1)], np.inf)
    np.minimum.at(ttc, (c, a, k), first_hit)


def _collision_result(ag: AgentForecast, collides, first_step, ctype, at_fault) -> CollisionResult:
    prob = np.broadcast_to(ag.prob, collides.shape)
    times = np.where(collides & (prob > 0), (first_step + 1) * ag.dt, np.inf).reshape(collides.shape[0], -1)
    first_time = times.min(axis=1) if times.shape[1] else np.full(collides.shape[0], np.inf)
    return CollisionResult(probability=_any_agent((prob * collides).sum(axis=-1)),
                           at_fault_probability=_any_agent((prob * at_fault).sum(axis=-1)),
                           first_time=first_time, collides=collides, first_step=first_step, collision_type=ctype,
                           at_fault=at_fault, probabilities=np.array(prob))


def _unbatch(result, batched: bool):
    return result if batched else type(result)(*(getattr(result, f)[0] for f in result.__dataclass_fields__))


def _mask(arr, shape: tuple[int, int], batched: bool, default: bool, name: str) -> np.ndarray:
    if arr is None:
        return np.full(shape, default, dtype=bool)
    m = np.asarray(arr, dtype=bool)
    m = m if batched else m[None]
    if m.shape != shape:
        raise ShapeError(f"{name} must be {shape if batched else shape[1:]}, got shape {np.shape(arr)}")
    return m


def _inputs(ego_states, ego_size, prediction, agent_sizes, agent_headings, initial_xy, initial_headings,
            min_step):
    e, batched = _ego(ego_states)
    half_e = 0.5 * _size("ego_size", ego_size, (2,))
    if isinstance(prediction, AgentForecast):
        ag = prediction
        if ag.xy.shape[0] not in (1, e.shape[0]) or ag.xy.shape[3] != e.shape[1]:
            raise ShapeError(f"the AgentForecast covers {ag.xy.shape[0]} candidate(s) x {ag.xy.shape[3]} steps, "
                             f"the plans are {e.shape[0]} x {e.shape[1]}")
    else:
        if agent_sizes is None:
            raise ShapeError("agent_sizes [A,2] is required with a Prediction (an AgentForecast carries them)")
        ag = prepare_agents(prediction, agent_sizes, num_candidates=e.shape[0], num_steps=e.shape[1],
                            agent_headings=agent_headings, initial_xy=initial_xy,
                            initial_headings=initial_headings, min_step=min_step)
    return e, batched, half_e, ag


def collision_probability(ego_states, ego_size, prediction: Prediction | AgentForecast, agent_sizes=None, *,
                          agent_headings: np.ndarray | None = None, initial_xy: np.ndarray | None = None,
                          initial_headings: np.ndarray | None = None, ego_in_lane: np.ndarray | None = None,
                          min_step: float = 0.05, ego_stopped_speed: float = EGO_STOPPED_SPEED,
                          track_stopped_speed: float = TRACK_STOPPED_SPEED) -> CollisionResult:
    """Probability-weighted oriented-box collisions of ego plans with predicted modes, and nuPlan fault.

    Args:
        ego_states:   [C,F,6] or [F,6] ``PlanState`` plans.
        ego_size:     [2] ego length, width [m].
        prediction:   ``Prediction`` [C,A,K,F,2] or [A,K,F,2] on the plans' time grid, or an
                      ``AgentForecast`` from :func:`prepare_agents` (then the agent arguments
                      below are taken from it).
        agent_sizes:  [A,2] length, width [m].
        agent_headings, initial_xy, initial_headings, min_step: see :func:`prepare_agents`.
        ego_in_lane:  [C,F] / [F] bool, ego inside its lane (a lateral collision outside it is
                      the ego's fault); None: always in its lane.
    Returns:
        ``CollisionResult``. Each mode is classified once, at its first overlapping step, as
        nuPlan does: ego stopped -> not at fault; other stopped -> at fault; other behind
        (seen from the ego's rear axle) -> not at fault; ego's front bumper on it -> at
        fault; otherwise lateral -> at fault only outside the lane.
    """
    e, batched, half_e, ag = _inputs(ego_states, ego_size, prediction, agent_sizes, agent_headings, initial_xy,
                                     initial_headings, min_step)
    lane = _mask(ego_in_lane, e.shape[:2], batched, True, "ego_in_lane")
    parts, _ = _interactions(e, half_e, ag, lane, lane, np.zeros(0), with_ttc=False, ego_stopped=ego_stopped_speed,
                             track_stopped=track_stopped_speed)
    return _unbatch(_collision_result(ag, *parts), batched)


def at_fault_collision(ego_states, ego_size, prediction: Prediction | AgentForecast, agent_sizes=None,
                       **kwargs) -> np.ndarray:
    """[C] (or scalar) probability of an at-fault collision; see :func:`collision_probability`."""
    return collision_probability(ego_states, ego_size, prediction, agent_sizes, **kwargs).at_fault_probability


# --------------------------------------------------------------------------------- TTC
@dataclass(frozen=True)
class TTCResult:
    """Time to collision per nuPlan (constant-velocity projection of both boxes at each step).

    Fields ([C] batch):
        within_bound   [C] probability that the plan keeps TTC >= threshold at every step
                       (1 - prod-over-agents of the probability-weighted violations)
        min_ttc        [C,A,K] [s] smallest TTC over the plan's steps; inf when no projected
                       collision within the projection horizon; 0 with an at-fault collision
        violates       [C,A,K] bool, min_ttc < threshold
        min_ttc_any    [C] [s] smallest TTC over agents and modes with p > 0
    """

    within_bound: np.ndarray
    min_ttc: np.ndarray
    violates: np.ndarray
    min_ttc_any: np.ndarray


def _ttc_result(ag: AgentForecast, ttc: np.ndarray, threshold: float) -> TTCResult:
    violates = ttc < threshold
    prob = np.broadcast_to(ag.prob, violates.shape)
    masked = np.where(prob > 0, ttc, np.inf).reshape(ttc.shape[0], -1)
    return TTCResult(within_bound=1.0 - _any_agent((prob * violates).sum(axis=-1)), min_ttc=ttc, violates=violates,
                     min_ttc_any=masked.min(axis=1) if masked.shape[1] else np.full(ttc.shape[0], np.inf))


def _taus(horizon: float, step: float, threshold: float) -> np.ndarray:
    if not (step > 0 and horizon > 0 and threshold >= 0):
        raise ShapeError(f"step and horizon must be > 0 s and threshold >= 0 s, got {step}, {horizon}, {threshold}")
    n = int(np.ceil(horizon / step - 1e-9))
    return step * np.arange(1, n)  # nuPlan: np.arange(time_step_size, time_horizon, time_step_size)


def time_to_collision(ego_states, ego_size, prediction: Prediction | AgentForecast, agent_sizes=None, *,
                      horizon: float = 3.0, step: float = 0.1, threshold: float = 0.95,
                      agent_headings: np.ndarray | None = None, initial_xy: np.ndarray | None = None,
                      initial_headings: np.ndarray | None = None, ego_in_lane: np.ndarray | None = None,
                      ego_in_intersection: np.ndarray | None = None, collisions: CollisionResult | None = None,
                      min_step: float = 0.05, stopped_speed: float = TRACK_STOPPED_SPEED) -> TTCResult:
    """nuPlan's ``time_to_collision_within_bound`` for plans against predicted modes.

    At every plan step the ego box moves on at its speed along its heading and each agent's
    box at its (predicted) velocity; the TTC is the first projection time in
    ``arange(step, horizon, step)`` [s] at which they overlap. As in nuPlan: the ego at rest
    (speed <= ``stopped_speed``) has no TTC; only agents ahead of the ego (within 20 deg
    seen from its rear axle) count, plus, while the ego is in an intersection or outside its
    lane, those not behind it (> 150 deg); a mode is dropped from its collision step on; a
    mode with an at-fault collision has TTC 0.

    ``within_bound`` depends only on projections shorter than ``threshold``: pass
    ``horizon=threshold`` for the same answer at a fraction of the cost (the scorer does);
    keep the default 3 s when the TTC values themselves are wanted.

    Args: as :func:`collision_probability`, plus ``ego_in_intersection`` [C,F] / [F] bool
    (None: never) and ``collisions`` (the ``CollisionResult`` of the same inputs; computed
    when None).
    """
    e, batched, half_e, ag = _inputs(ego_states, ego_size, prediction, agent_sizes, agent_headings, initial_xy,
                                     initial_headings, min_step)
    lane = _mask(ego_in_lane, e.shape[:2], batched, True, "ego_in_lane")
    inter = _mask(ego_in_intersection, e.shape[:2], batched, False, "ego_in_intersection")
    taus = _taus(horizon, step, threshold)
    given = None
    if collisions is not None:
        first_step = np.asarray(collisions.first_step).reshape(e.shape[0], ag.num_agents, -1)
        given = (first_step, np.asarray(collisions.at_fault).reshape(first_step.shape))
    _, ttc = _interactions(e, half_e, ag, lane, inter, taus, ttc_stopped=stopped_speed, collisions=given)
    return _unbatch(_ttc_result(ag, ttc, threshold), batched)


def interaction_metrics(ego_states, ego_size, prediction: Prediction | AgentForecast, agent_sizes=None, *,
                        ego_in_lane: np.ndarray | None = None, ego_in_intersection: np.ndarray | None = None,
                        ttc_horizon: float = 3.0, ttc_step: float = 0.1, ttc_threshold: float = 0.95,
                        agent_headings: np.ndarray | None = None, initial_xy: np.ndarray | None = None,
                        initial_headings: np.ndarray | None = None,
                        min_step: float = 0.05) -> tuple[CollisionResult, TTCResult]:
    """:func:`collision_probability` and :func:`time_to_collision` in one pass (shared pair offsets)."""
    e, batched, half_e, ag = _inputs(ego_states, ego_size, prediction, agent_sizes, agent_headings, initial_xy,
                                     initial_headings, min_step)
    lane = _mask(ego_in_lane, e.shape[:2], batched, True, "ego_in_lane")
    inter = _mask(ego_in_intersection, e.shape[:2], batched, False, "ego_in_intersection")
    taus = _taus(ttc_horizon, ttc_step, ttc_threshold)
    parts, ttc = _interactions(e, half_e, ag, lane, inter, taus)
    return _unbatch(_collision_result(ag, *parts), batched), _unbatch(_ttc_result(ag, ttc, ttc_threshold), batched)


# ---------------------------------------------------------------------- drivable area
@dataclass(frozen=True)
class DrivableAreaResult:
    """compliant [C] bool (every corner within ``tolerance`` of the drivable area at every step);
    max_violation [C] [m] largest distance of a corner outside it; corner_violation [C,F,4] [m]."""

    compliant: np.ndarray
    max_violation: np.ndarray
    corner_violation: np.ndarray


def ego_corners(ego_states, ego_size) -> np.ndarray:
    """[...,F,4,2] box corners [m] (front-left, rear-left, rear-right, front-right) of plans [...,F,6]."""
    e = np.asarray(ego_states, dtype=np.float64)
    size = _size("ego_size", ego_size, (2,))
    return box_corners(e[..., :2], e[..., PlanState.HEADING], size[0], size[1])


def _corridor_violation(route: Route, s: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Distance [m] of points at Frenet (s, d) outside the route corridor (0 inside)."""
    left, right = route.width_at(s)
    return np.maximum(np.maximum(d - left, -right - d), 0.0)


def _route_corner_frenet(route: Route, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact (s, d) of corners [...,2]: signed distance to the nearest point of the route polyline.

    The polyline continues straight beyond its ends. Vectorised over points; loops over the
    route's segments only in chunks of points (for benchmark-sized inputs).
    """
    pts = route.polyline
    s_v = route.s
    shape = corners.shape[:-1]
    q = corners.reshape(-1, 2) - pts[0]
    p = pts - pts[0]
    a, ab = p[:-1], np.diff(p, axis=0)
    seg_len = np.hypot(ab[:, 0], ab[:, 1])
    u = ab / seg_len[:, None]
    lo_lim = np.zeros(a.shape[0])
    lo_lim[0] = -np.inf  # the straight continuation before the first vertex ...
    hi_lim = seg_len.copy()
    hi_lim[-1] = np.inf  # ... and after the last
    s_out = np.empty(q.shape[0])
    d_out = np.empty(q.shape[0])
    chunk = max(1, _CHUNK // max(1, a.shape[0]))
    for c0 in range(0, q.shape[0], chunk):
        r = q[c0:c0 + chunk, None, :] - a  # [Q,S,2]
        along = r[..., 0] * u[:, 0] + r[..., 1] * u[:, 1]
        lat = u[:, 0] * r[..., 1] - u[:, 1] * r[..., 0]
        t = np.minimum(np.maximum(along, lo_lim), hi_lim)
        dist2 = (along - t) ** 2 + lat ** 2
        best = np.argmin(dist2, axis=1)
        rows = np.arange(best.shape[0])
        s_out[c0:c0 + chunk] = s_v[best] + t[rows, best]
        d_out[c0:c0 + chunk] = np.copysign(np.sqrt(dist2[rows, best]), lat[rows, best])
    return s_out.reshape(shape), d_out.reshape(shape)


def _arc_corner_frenet(route: Route, s_c: np.ndarray, d_c: np.ndarray, heading: np.ndarray,
                       half_l: float, half_w: float) -> tuple[np.ndarray, np.ndarray]:
    """(s, d) [...,4] of the box corners from the centre's Frenet (s_c, d_c) [...] and heading [...].

    The route near s_c is taken as the circular arc of its curvature there: exact on straight
    and constant-curvature pieces, error O(dk/ds * L^3) elsewhere; about 10x cheaper than
    searching the polyline, which is what scoring hundreds of candidates needs.
    """
    theta = route.frenet.heading_at(s_c)
    kappa = route.frenet.curvature_at(s_c)
    rel = heading - theta
    cos, sin = np.cos(rel)[..., None], np.sin(rel)[..., None]
    lx = half_l * np.array([1.0, -1.0, -1.0, 1.0])  # front-left, rear-left, rear-right, front-right
    ly = half_w * np.array([1.0, 1.0, -1.0, -1.0])
    x = lx * cos - ly * sin  # along the tangent at s_c
    y = d_c[..., None] + lx * sin + ly * cos  # along the normal
    k = kappa[..., None]
    straight = np.abs(k) < 1e-6
    safe_k = np.where(straight, 1.0, k)
    # centre of curvature at (0, 1/k) in the tangent frame
    rho = np.hypot(x * safe_k, 1.0 - y * safe_k)  # |k| * distance to the centre of curvature
    d_arc = (1.0 - rho) / safe_k
    s_arc = np.arctan2(x * np.abs(safe_k), np.sign(safe_k) * (1.0 - y * safe_k)) / np.abs(safe_k)
    s = s_c[..., None] + np.where(straight, x, s_arc)
    d = np.where(straight, y, d_arc)
    return s, d


def _pad_polygons(polys: np.ndarray, width: int) -> np.ndarray:
    """[P,V,2] polygons padded to [P,width,2] by repeating the last vertex (zero-length edges: the
    even-odd test and the edge distances are unchanged)."""
    if polys.shape[1] >= width:
        return polys
    return np.concatenate([polys, np.repeat(polys[:, -1:], width - polys.shape[1], axis=1)], axis=1)


def _inside_any(q: np.ndarray, polys: np.ndarray) -> np.ndarray:
    """[N] bool: points q [N,2] inside any of the polygons [P,V,2] (even-odd test of
    ``coplan.geometry.points_in_polygon``, vectorised over the polygons, in chunks of points)."""
    ref = polys[0, 0]
    xi, yi = polys[..., 0] - ref[0], polys[..., 1] - ref[1]  # [P,V]
    xj, yj = np.roll(xi, -1, axis=1), np.roll(yi, -1, axis=1)
    dy = np.where(yj != yi, yj - yi, 1.0)
    slope = (xj - xi) / dy
    out = np.zeros(q.shape[0], dtype=bool)
    chunk = max(1, 2_000_000 // max(polys.shape[0] * polys.shape[1], 1))
    for start in range(0, q.shape[0], chunk):
        x = q[start:start + chunk, 0, None, None] - ref[0]  # [n,1,1]
        y = q[start:start + chunk, 1, None, None] - ref[1]
        crossings = ((yi > y) != (yj > y)) & (x < xi + (y - yi) * slope)  # [n,P,V]
        out[start:start + chunk] = (np.count_nonzero(crossings, axis=-1) & 1).any(axis=-1)
    return out


# Bounding boxes of the last few maps' lane and junction polygons: a planner checks plans against the same
# map at every step. Keyed by id() and checked with a weak reference (a reused id of a dead map never hits).
_BOX_CACHE: dict[int, tuple] = {}
_BOX_CACHE_SIZE = 8


def _map_boxes(map_data: MapData, junction: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(lane lo [L,2], lane hi [L,2], junction lo [J,2], junction hi [J,2]) bounding boxes [m], cached per map."""
    hit = _BOX_CACHE.get(id(map_data))
    if hit is not None and hit[0]() is map_data:
        return hit[1]
    lane_lo = np.minimum(map_data.lane_left.min(axis=1), map_data.lane_right.min(axis=1))
    lane_hi = np.maximum(map_data.lane_left.max(axis=1), map_data.lane_right.max(axis=1))
    j_polys = map_data.polygons[junction]
    boxes = (lane_lo, lane_hi, j_polys.min(axis=1), j_polys.max(axis=1))
    if len(_BOX_CACHE) >= _BOX_CACHE_SIZE:
        _BOX_CACHE.pop(next(iter(_BOX_CACHE)))
    _BOX_CACHE[id(map_data)] = (weakref.ref(map_data), boxes)
    return boxes


def _map_corner_violation(map_data: MapData, corners: np.ndarray) -> np.ndarray:
    """Distance [m] of each corner [...,2] outside every lane segment polygon and junction polygon."""
    shape = corners.shape[:-1]
    q = corners.reshape(-1, 2)
    out = np.full(q.shape[0], np.inf)
    junction = np.flatnonzero(map_data.polygon_type == PolygonType.JUNCTION)
    if (map_data.num_lanes == 0 and junction.size == 0) or q.shape[0] == 0:
        return out.reshape(shape)
    lo, hi = q.min(axis=0) - 1.0, q.max(axis=0) + 1.0
    # only the polygons whose bounding box meets the points' (one vectorised test, not one per polygon)
    lane_lo, lane_hi, j_lo, j_hi = _map_boxes(map_data, junction)
    lane_near = np.flatnonzero(np.all(lane_hi >= lo, axis=1) & np.all(lane_lo <= hi, axis=1))
    j_polys = map_data.polygons[junction]
    junction_near = np.flatnonzero(np.all(j_hi >= lo, axis=1) & np.all(j_lo <= hi, axis=1))
    if lane_near.size + junction_near.size == 0:  # far from everything: the distance to every polygon
        lane_near, junction_near = np.arange(map_data.num_lanes), np.arange(junction.size)
    lanes = np.concatenate([map_data.lane_left[lane_near], map_data.lane_right[lane_near, ::-1]], axis=1)  # [L,2W,2]
    near = j_polys[junction_near]
    width = max(lanes.shape[1], near.shape[1])
    polys = np.concatenate([_pad_polygons(lanes, width), _pad_polygons(near, width)])  # [P,V,2]
    inside = _inside_any(q, polys)
    out[inside] = 0.0
    rest = ~inside
    if rest.any():
        outlines = np.concatenate([polys, polys[:, :1]], axis=1)  # closed
        out[rest] = point_segment_distance(q[rest], outlines).min(axis=1)
    return out.reshape(shape)


def drivable_area_compliance(ego_states, ego_size, area: Route | MapData, *, tolerance: float = 0.3,
                             frenet: tuple[np.ndarray, np.ndarray] | None = None) -> DrivableAreaResult:
    """nuPlan's drivable-area compliance: every ego corner within ``tolerance`` [m] of the drivable area.

    Args:
        ego_states: [C,F,6] or [F,6] plans.
        ego_size:   [2] length, width [m].
        area:       a ``Route`` (its lane corridor, ``left_width``/``right_width`` around the
                    polyline: what the scorer uses) or a ``MapData`` (the union of the lane
                    segments and junction polygons: nuPlan's map-based definition, for
                    benchmarks).
        tolerance:  [m] 0.3 in nuPlan.
        frenet:     route mode only: the box centres' (s, d) [C,F] / [F] on ``area`` (e.g.
                    ``CandidateSet.s, CandidateSet.d``). Given, the corners are placed with
                    the route's local curvature (fast); None, each corner is projected onto the
                    route polyline exactly.
    """
    e, batched = _ego(ego_states)
    size = _size("ego_size", ego_size, (2,))
    if isinstance(area, Route):
        if frenet is None:
            cs, cd = _route_corner_frenet(area, ego_corners(e, size))
        else:
            s_c, d_c = (np.asarray(x, dtype=np.float64) for x in frenet)
            s_c, d_c = (s_c, d_c) if batched else (s_c[None], d_c[None])
            if s_c.shape != e.shape[:2] or d_c.shape != e.shape[:2]:
                raise ShapeError(f"frenet (s, d) must each be {e.shape[:2] if batched else e.shape[1:2]}, "
                                 f"got {np.shape(frenet[0])} and {np.shape(frenet[1])}")
            cs, cd = _arc_corner_frenet(area, s_c, d_c, e[..., PlanState.HEADING], 0.5 * size[0], 0.5 * size[1])
        viol = _corridor_violation(area, cs, cd)
    elif isinstance(area, MapData):
        viol = _map_corner_violation(area, ego_corners(e, size))
    else:
        raise ShapeError(f"area must be a Route or a MapData, got {type(area).__name__}")
    worst = viol.reshape(viol.shape[0], -1).max(axis=1)
    out = DrivableAreaResult(compliant=worst <= tolerance, max_violation=worst, corner_violation=viol)
    return out if batched else DrivableAreaResult(out.compliant[0], out.max_violation[0], out.corner_violation[0])


# ------------------------------------------------------------------ progress and the rest
def progress(s, s_start: float | np.ndarray) -> np.ndarray:
    """Arc-length gain [m] along the route: ``s[..., -1] - s_start`` for route coordinates s [...,F]."""
    s = np.asarray(s, dtype=np.float64)
    if s.ndim < 1:
        raise ShapeError(f"s must be [...,F] route arc lengths, got shape {s.shape}")
    return s[..., -1] - np.asarray(s_start, dtype=np.float64)


def normalized_progress(raw, passing: np.ndarray | None = None, *, min_progress: float = 0.1) -> np.ndarray:
    """nuPlan ego_progress as PDM normalises it: raw progress / the best progress among ``passing``.

    Args:
        raw:          [C] progress [m].
        passing:      [C] bool (or the gate product, > 0 passes), the candidates that count
                      for the best; None: all.
        min_progress: [m] when the best passing progress is not above this, every passing
                      candidate scores 1 and the others 0 (tuplan_garage PDM scorer, 0.1 m).
    Returns:
        [C] in [0, 1].
    """
    raw = np.asarray(raw, dtype=np.float64)
    ok = np.ones(raw.shape, dtype=bool) if passing is None else np.asarray(passing) > 0
    best = float(np.max(np.where(ok, raw, -np.inf))) if raw.size and ok.any() else -np.inf
    if best > min_progress:
        return np.clip(raw / best, 0.0, 1.0)
    return ok.astype(np.float64)


def lane_centring(d) -> np.ndarray:
    """Mean |d| [m] over the plan: lateral offsets d [...,F] -> [...]."""
    return np.abs(np.asarray(d, dtype=np.float64)).mean(axis=-1)


def red_light_violation(s, stop_s: float | None, ego_length: float, *, tolerance: float = 0.0,
                        s_start: float | np.ndarray | None = None) -> np.ndarray:
    """[...] bool: the ego's front bumper crosses the stop line at ``stop_s`` (route arc length).

    Args:
        s:          [...,F] route arc lengths [m] of the box centre over the plan.
        stop_s:     [m] ``Route.stop_s`` (the first stop line whose signal is red / yellow now);
                    None: nothing to violate.
        ego_length: [m].
        tolerance:  [m] the front may pass the line by this much.
        s_start:    [m] the centre's current arc length; a front already past the line at the
                    start is not a violation (the ego cannot undo it). None: not checked.
    """
    s = np.asarray(s, dtype=np.float64)
    if stop_s is None:
        return np.zeros(s.shape[:-1], dtype=bool)
    front = s + 0.5 * ego_length
    crossed = (front > stop_s + tolerance).any(axis=-1)
    if s_start is not None:
        crossed &= (np.asarray(s_start, dtype=np.float64) + 0.5 * ego_length) <= stop_s + tolerance
    return crossed
