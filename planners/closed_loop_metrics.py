"""Closed-loop episode metrics on arrays, with the scorer's own metric code (``planners.metrics``).

``episode_metrics`` evaluates ONE driven ego trajectory against what the others really did
(their recorded tracks, as one-mode ``Prediction`` s with probability 1), with the same
functions that score the planner's candidates:

    ==================  ======================================================================
    success             the ego's centre passed the goal's arc length on the route
    collision           any oriented-box overlap with another road user
                        (``planners.metrics.interaction_metrics``)
    at_fault_collision  nuPlan's classification at the first overlap of each agent (ego stopped:
                        not at fault; other stopped / ego's front bumper / lateral while the ego
                        is not within its lane: at fault; hit from behind: not at fault)
    off_road            nuPlan drivable-area compliance against the map's lanes and junction
                        polygons (``drivable_area_compliance(..., MapData, tolerance=0.3)``)
    red_light           stop lines crossed while their signal was red
                        (``planners.metrics.red_light_violation`` per 0.1 s step, see below)
    progress            arc length gained along the route [m] (``planners.metrics.progress``),
                        and as a fraction of the distance to the goal
    jerk                longitudinal jerk ``d(accel)/dt`` as ``planners.metrics.comfort`` takes it
                        (``np.gradient`` of the ``PlanState.ACCEL`` column): mean |j| and max |j|
    min_ttc             nuPlan TTC (3 s constant-velocity projection every 0.1 s, ahead of the ego /
                        not behind it in a junction or outside its lane), smallest over the episode
                        (inf: no projected collision within 3 s)
    freeze_time         [s] time the ego stood with a clear path ahead (``FreezeConfig``, below)
    froze               ``freeze_time`` above ``FreezeConfig.threshold`` (3 s)
    ==================  ======================================================================

**At-fault collisions** are nuPlan's (``no_ego_at_fault_collisions``), classified at the first
overlap with each road user: the ego is *not* at fault when it is stopped (speed <= 0.05 m/s)
or when it is hit from behind (the other lies more than 150 deg off the ego's heading seen from
its rear axle), whatever the other's speed: a road user that runs into a stopped or slower ego
from behind is at fault itself. The ego *is* at fault when it hits a stopped road user (<= 5e-3
m/s), when its front bumper hits the other, and in a side contact while the ego is not within
its lane (multiple lanes, or off the drivable area). ``collision`` counts every overlap.

**Freezing** (``FreezeConfig``). At a frame the ego is *stopped* when its speed is at most
``stop_speed`` (0.3 m/s); its path is *clear* when, from that frame for ``horizon`` seconds
(4 s), no other road user's outline (corners, edge midpoints, centre) lies in the corridor
ahead of it (along the route from its front bumper ``distance`` metres on, 15 m, and within
``margin`` (0.5 m) beside the ego's half width) and its next traffic signal within that distance
is not red or yellow. A stopped frame with a clear path adds ``dt`` to ``freeze_time``; the
episode *froze* when ``freeze_time`` exceeds ``threshold`` (3 s). Waiting behind a stopped lead,
for a pedestrian on the crossing, for a car that will be on the path within 4 s or at a red
light is not freezing; standing at an empty junction is.

Conventions:

* The others' tracks are split into their present runs (a road user that is in the
  simulation for frames 12..80 is evaluated on those frames only); runs whose boxes can
  not come within reach of the ego within the TTC horizon (centre distance above
  ``3 s x (max ego speed + max agent speed)`` plus both bounding radii) are skipped, which
  changes no result. Their headings are the recorded ones (``agent_headings``), their
  velocities the metric code's backward differences of the 10 Hz positions.
* "Ego in its lane" (the at-fault rule for lateral contacts, and TTC's relevance filter) is
  taken from SUMO: every corner of the ego within its current lane
  (``|lateral offset| + width/2 <= lane width / 2``); off every lane it is False.
  "Ego in an intersection" is its centre inside a junction polygon of the map.
* Red light: at each step ``t-1 -> t`` whose next signal (SUMO ``getNextTLS``) is red at
  ``t-1``, the stop line is placed at ``s_front(t-1) + distance(t-1)`` on the route and the
  step is a violation when the front bumper crosses it (``red_light_violation`` with the
  step's start as ``s_start``); yellow is not a violation.
* Ego states: ``ego_plan_states`` turns a recorded track into ``PlanState`` rows (speed from
  the recorded velocity, acceleration ``np.gradient(speed, dt)``, curvature = yaw rate /
  speed, 0 below 0.5 m/s). Unlike nuPlan no Savitzky-Golay filter is applied: replanning
  jumps in the acceleration show up in the jerk.

``summarize`` reduces a list of episodes to one benchmark row.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from coplan.errors import ConfigError, ShapeError
from coplan.geometry import FrenetFrame, box_corners, points_in_polygon
from coplan.types import MapData, PlanState, PolygonType, Prediction
from planners.metrics import (ComfortCheck, comfort, drivable_area_compliance, interaction_metrics, progress,
                              red_light_violation)

__all__ = ["EpisodeMetrics", "FreezeConfig", "ego_plan_states", "episode_metrics", "freeze_time", "bootstrap_ci",
           "summarize", "SUMMARY_COLUMNS", "CI_COLUMNS"]

_RED = frozenset("rR")  # SUMO signal letters that forbid entering the junction
_STOP_SIGNAL = frozenset("rRyYsu")  # SUMO signal letters a driver stops for (red, yellow, red-yellow, stop)
_MIN_CURVATURE_SPEED = 0.5  # [m/s] below this the curvature is taken as 0


@dataclass(frozen=True)
class FreezeConfig:
    """When standing still counts as freezing (module docstring; units in brackets)."""

    stop_speed: float = 0.3  # [m/s] at most this fast is stopped
    distance: float = 15.0  # [m] of corridor ahead of the front bumper that must be clear
    margin: float = 0.5  # [m] beside the ego's half width
    horizon: float = 4.0  # [s] the corridor stays clear this long
    threshold: float = 3.0  # [s] of freezing above which the episode froze

    def __post_init__(self):
        for name in ("stop_speed", "distance", "horizon"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"FreezeConfig.{name}: expected a number > 0, got {v!r}")
        for name in ("margin", "threshold"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"FreezeConfig.{name}: expected a number >= 0, got {v!r}")


@dataclass(frozen=True)
class EpisodeMetrics:
    """One episode's figures (units in brackets; see the module docstring)."""

    success: bool
    collision: bool
    at_fault_collision: bool
    collided_with: tuple[str, ...]
    first_collision_time: float  # [s] after the first frame (inf: none)
    off_road: bool
    max_off_road: float  # [m] largest distance of an ego corner outside the drivable area
    red_light_violations: int
    progress: float  # [m] along the route
    progress_ratio: float  # [0..1] of the distance from the start to the goal
    mean_abs_jerk: float  # [m/s^3]
    max_abs_jerk: float  # [m/s^3]
    min_ttc: float  # [s] (inf: none within the 3 s projection)
    comfortable: bool  # nuPlan ego_is_comfortable over the whole episode
    duration: float  # [s] evaluated
    freeze_time: float = 0.0  # [s] stopped with a clear path ahead
    froze: bool = False  # freeze_time > FreezeConfig.threshold

    def as_dict(self) -> dict:
        """JSON-ready: tuples as lists, inf / NaN as None."""
        d = asdict(self)
        d["collided_with"] = list(self.collided_with)
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict) -> "EpisodeMetrics":
        """Inverse of ``as_dict`` (None times are inf, a None distance NaN)."""
        missing = sorted(set(cls.__dataclass_fields__) - set(d))
        if missing:
            raise ShapeError(f"EpisodeMetrics.from_dict: fields {missing} are missing")
        vals = {k: d[k] for k in cls.__dataclass_fields__}
        for k in ("first_collision_time", "min_ttc"):
            vals[k] = math.inf if vals[k] is None else float(vals[k])
        for k in ("max_off_road", "progress", "progress_ratio", "mean_abs_jerk", "max_abs_jerk", "duration",
                  "freeze_time"):
            vals[k] = math.nan if vals[k] is None else float(vals[k])
        vals["collided_with"] = tuple(vals["collided_with"])
        return cls(**vals)


def ego_plan_states(xy, heading, velocity, dt: float) -> np.ndarray:
    """[T,6] ``PlanState`` rows of a recorded track: xy [T,2] [m], heading [T] [rad], velocity [T,2] [m/s]."""
    xy, h, v = (np.asarray(a, dtype=np.float64) for a in (xy, heading, velocity))
    t = xy.shape[0] if xy.ndim == 2 else -1
    if xy.shape != (t, 2) or h.shape != (t,) or v.shape != (t, 2) or t < 1:
        raise ShapeError(f"ego track: expected xy [T,2], heading [T], velocity [T,2] with T >= 1, got "
                         f"{xy.shape}, {h.shape}, {v.shape}")
    if not (dt > 0):
        raise ShapeError(f"dt must be > 0 s, got {dt!r}")
    speed = np.hypot(v[:, 0], v[:, 1])
    out = np.zeros((t, len(PlanState)))
    out[:, PlanState.X], out[:, PlanState.Y], out[:, PlanState.HEADING] = xy[:, 0], xy[:, 1], h
    out[:, PlanState.SPEED] = speed
    if t >= 2:
        out[:, PlanState.ACCEL] = np.gradient(speed, dt)
        yaw_rate = np.gradient(np.unwrap(h), dt)
        out[:, PlanState.CURVATURE] = np.where(speed > _MIN_CURVATURE_SPEED,
                                               yaw_rate / np.maximum(speed, _MIN_CURVATURE_SPEED), 0.0)
    return out


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[(first, last)] of the True runs of a 1-D bool mask."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(m))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2])]


def _in_junction(xy: np.ndarray, map_data: MapData | None) -> np.ndarray:
    out = np.zeros(xy.shape[0], dtype=bool)
    if map_data is None:
        return out
    for poly in map_data.polygons[map_data.polygon_type == PolygonType.JUNCTION]:
        out |= points_in_polygon(xy, poly)
    return out


def freeze_time(ego_states, ego_size, dt: float, others_xy, others_heading, others_size, others_present, *,
                route_xy, tls_distance=None, tls_state=None, config: FreezeConfig = FreezeConfig()) -> float:
    """[s] the time the ego stood with a clear path ahead (module docstring, "Freezing").

    Args:
        ego_states:   [T,6] ``PlanState`` rows every ``dt`` seconds; ego_size [2] length, width [m].
        others_xy:    [A,T,2] box centres [m]; others_heading [A,T] [rad]; others_size [A,2] [m];
                      others_present [A,T] bool.
        route_xy:     [N,2] the ego's route [m] (the corridor runs along it).
        tls_distance: [T] front bumper to the next signal's stop line [m] (NaN: none); tls_state [T]
                      its SUMO letter; None: no signals.
        config:       ``FreezeConfig``.
    """
    e = np.asarray(ego_states, dtype=np.float64)
    t_n = e.shape[0]
    stopped = np.flatnonzero(e[:, PlanState.SPEED] <= config.stop_speed)
    if stopped.size == 0:
        return 0.0
    length, width = (float(v) for v in np.asarray(ego_size, dtype=np.float64))
    frame = FrenetFrame(np.asarray(route_xy, dtype=np.float64))
    s_front = frame.project(e[:, :2])[0] + 0.5 * length
    half = 0.5 * width + config.margin
    horizon = int(round(config.horizon / dt))
    oxy = np.asarray(others_xy, dtype=np.float64).reshape(-1, t_n, 2)
    a_n = oxy.shape[0]
    tls_d = np.full(t_n, np.nan) if tls_distance is None else np.asarray(tls_distance, dtype=np.float64)
    tls_s = np.full(t_n, "", dtype="<U1") if tls_state is None else np.asarray(tls_state, dtype="<U1")
    if a_n:
        osz = np.asarray(others_size, dtype=np.float64).reshape(a_n, 2)
        corners = box_corners(oxy, np.asarray(others_heading, dtype=np.float64).reshape(a_n, t_n),
                              osz[:, 0, None], osz[:, 1, None])  # [A,T,4,2]
        mids = 0.5 * (corners + np.roll(corners, -1, axis=2))
        pts = np.concatenate([corners, mids, oxy[:, :, None]], axis=2)  # [A,T,9,2]
        ps, pd = frame.project(pts)
        present = np.asarray(others_present, dtype=bool).reshape(a_n, t_n)
        lateral_in = (np.abs(pd) <= half) & present[:, :, None]  # [A,T,9]
    frozen = 0
    for t in stopped.tolist():
        if tls_s[t] in _STOP_SIGNAL and np.isfinite(tls_d[t]) and tls_d[t] <= config.distance:
            continue
        if a_n:
            sl = slice(t, min(t_n, t + horizon + 1))
            ahead = (ps[:, sl] >= s_front[t]) & (ps[:, sl] <= s_front[t] + config.distance)
            if bool((ahead & lateral_in[:, sl]).any()):
                continue
        frozen += 1
    return frozen * dt


def episode_metrics(ego_states, ego_size, dt: float, others_xy, others_heading, others_size, others_present, *,
                    route_xy, goal_s: float, map_data: MapData | None = None, tls_distance=None, tls_state=None,
                    lane_lateral=None, lane_width=None, others_ids=None, ttc_horizon: float = 3.0,
                    ttc_step: float = 0.1, ttc_threshold: float = 0.95,
                    freeze: FreezeConfig = FreezeConfig()) -> EpisodeMetrics:
    """The metrics of one driven episode (module docstring).

    Args:
        ego_states:     [T,6] ``PlanState`` rows every ``dt`` seconds (``ego_plan_states``).
        ego_size:       [2] length, width [m].
        dt:             [s] frame period.
        others_xy:      [A,T,2] the other road users' box centres [m] (anything where absent).
        others_heading: [A,T] [rad]; others_size [A,2] length, width [m]; others_present [A,T] bool.
        route_xy:       [N,2] the ego's route polyline [m]; goal_s: the goal's arc length on it [m].
        map_data:       the drivable area (lanes + junction polygons) and the junctions; None:
                        off-road is not evaluated (False) and the ego is never in a junction.
        tls_distance:   [T] front bumper to the next stop line with a signal [m] (NaN: none).
        tls_state:      [T] its SUMO signal letter ('' none); None: no signals.
        lane_lateral, lane_width: [T] the ego centre's offset in its lane and the lane's
                        width [m] (NaN off lanes); None: always in its lane.
        others_ids:     [A] names for ``collided_with`` (default the row numbers).
        ttc_horizon, ttc_step, ttc_threshold: nuPlan's TTC settings [s].
        freeze:         ``FreezeConfig`` of the freezing count.
    Returns:
        ``EpisodeMetrics``.
    Raises:
        ShapeError: inconsistent shapes or non-finite ego states.
    """
    e = np.asarray(ego_states, dtype=np.float64)
    if e.ndim != 2 or e.shape[1] != len(PlanState) or e.shape[0] < 1:
        raise ShapeError(f"ego_states: expected [T,{len(PlanState)}] PlanState rows, got shape {e.shape}")
    if not np.isfinite(e).all():
        raise ShapeError("ego_states: non-finite values")
    t_n = e.shape[0]
    size = np.asarray(ego_size, dtype=np.float64)
    if size.shape != (2,) or not (size > 0).all():
        raise ShapeError(f"ego_size: expected [2] positive length, width [m], got {size!r}")
    oxy = np.asarray(others_xy, dtype=np.float64).reshape(-1, t_n, 2) if np.size(others_xy) else np.zeros((0, t_n, 2))
    a_n = oxy.shape[0]
    oh = np.asarray(others_heading, dtype=np.float64).reshape(a_n, t_n) if a_n else np.zeros((0, t_n))
    osz = np.asarray(others_size, dtype=np.float64).reshape(a_n, 2) if a_n else np.zeros((0, 2))
    opr = np.asarray(others_present, dtype=bool).reshape(a_n, t_n) if a_n else np.zeros((0, t_n), bool)
    ids = [str(i) for i in range(a_n)] if others_ids is None else [str(i) for i in np.asarray(others_ids)]
    if len(ids) != a_n:
        raise ShapeError(f"others_ids: expected {a_n} ids, got {len(ids)}")

    def per_frame(name, arr, fill, dtype=np.float64):
        if arr is None:
            return np.full(t_n, fill, dtype=dtype)
        a = np.asarray(arr, dtype=dtype)
        if a.shape != (t_n,):
            raise ShapeError(f"{name}: expected [{t_n}] (one value per frame), got shape {a.shape}")
        return a

    tls_d = per_frame("tls_distance", tls_distance, np.nan)
    tls_s = per_frame("tls_state", tls_state, "", dtype="<U1")
    lat = per_frame("lane_lateral", lane_lateral, 0.0)
    width = per_frame("lane_width", lane_width, np.inf)

    # route arc length, progress, success
    frame = FrenetFrame(np.asarray(route_xy, dtype=np.float64))
    s = frame.project(e[:, :2])[0]
    gain = float(progress(s, s[0]))
    to_goal = float(goal_s) - float(s[0])
    ratio = float(np.clip(gain / to_goal, 0.0, 1.0)) if to_goal > 1e-6 else 1.0
    success = bool((s >= goal_s).any())

    # lane / junction masks
    if lane_lateral is None:
        in_lane = np.ones(t_n, dtype=bool)
    else:
        with np.errstate(invalid="ignore"):
            in_lane = np.isfinite(lat) & np.isfinite(width) & ((np.abs(lat) + 0.5 * size[1]) <= 0.5 * width)
    in_junction = _in_junction(e[:, :2], map_data)

    # collisions and TTC with the others' present runs
    collided, at_fault, first_t, min_ttc = [], False, math.inf, math.inf
    r_e = 0.5 * float(np.hypot(*size))
    v_e = float(e[:, PlanState.SPEED].max())
    for a in range(a_n):
        for f0, f1 in _runs(opr[a]):
            sl = slice(f0, f1 + 1)
            xy = oxy[a, sl]
            step = np.hypot(*np.diff(xy, axis=0).T) / dt if f1 > f0 else np.zeros(1)
            reach = ttc_horizon * (v_e + float(step.max())) + r_e + 0.5 * float(np.hypot(*osz[a])) + 1.0
            if np.hypot(*(xy - e[sl, :2]).T).min() > reach:
                continue
            pred = Prediction(trajectories=xy[None, None], probabilities=np.ones((1, 1)),
                              agent_ids=np.array([ids[a]]), dt=dt, t0=0.0)
            col, ttc = interaction_metrics(e[sl], size, pred, osz[a][None], ego_in_lane=in_lane[sl],
                                           ego_in_intersection=in_junction[sl], ttc_horizon=ttc_horizon,
                                           ttc_step=ttc_step, ttc_threshold=ttc_threshold,
                                           agent_headings=oh[a, sl][None, None], initial_headings=oh[a, f0:f0 + 1])
            if bool(col.collides.any()):
                collided.append(ids[a])
                first_t = min(first_t, (f0 + int(np.asarray(col.first_step).max())) * dt)
                at_fault |= bool(col.at_fault.any())
            min_ttc = min(min_ttc, float(ttc.min_ttc_any))

    # drivable area
    if map_data is not None:
        area = drivable_area_compliance(e, size, map_data, tolerance=0.3)
        off_road, max_off = (not bool(area.compliant)), float(area.max_violation)
    else:
        off_road, max_off = False, 0.0

    # red lights: each step t-1 -> t whose next signal is red at t-1
    half = 0.5 * float(size[0])
    violations = 0
    for t in range(1, t_n):
        if tls_s[t - 1] in _RED and np.isfinite(tls_d[t - 1]):
            stop_s = float(s[t - 1]) + half + float(tls_d[t - 1])
            violations += int(red_light_violation(s[t:t + 1], stop_s, float(size[0]), s_start=float(s[t - 1])))

    # freezing
    frozen = freeze_time(e, size, dt, oxy, oh, osz, opr, route_xy=route_xy, tls_distance=tls_d, tls_state=tls_s,
                         config=freeze)

    # comfort / jerk
    cr = comfort(e, dt)
    jerk = np.gradient(e[:, PlanState.ACCEL], dt) if t_n >= 2 else np.zeros(1)
    return EpisodeMetrics(
        success=success, collision=bool(collided), at_fault_collision=at_fault, collided_with=tuple(collided),
        first_collision_time=first_t, off_road=off_road, max_off_road=max_off, red_light_violations=violations,
        progress=gain, progress_ratio=ratio, mean_abs_jerk=float(np.abs(jerk).mean()),
        max_abs_jerk=float(cr.worst[ComfortCheck.LON_JERK]), min_ttc=min_ttc, comfortable=bool(cr.comfortable),
        duration=(t_n - 1) * dt, freeze_time=frozen, froze=frozen > freeze.threshold)


def bootstrap_ci(values, *, confidence: float = 0.95, resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap confidence interval of the mean of ``values`` [N].

    ``resamples`` resamples of N values with replacement, drawn from ``default_rng(seed)`` (so
    the same values give the same interval); the interval is the ``(1 - confidence) / 2`` and
    ``(1 + confidence) / 2`` quantiles of their means. Degenerate samples: N = 0 gives (NaN,
    NaN); N = 1, or N equal values, give (v, v): the bootstrap cannot show variation the sample
    does not hold. A rate observed 0 times in N episodes thus reads [0, 0]; its one-sided 95 %
    upper bound is about 3 / N (the rule of three), which the caller may state beside it.

    Example:
        >>> lo, hi = bootstrap_ci([1, 0, 1, 1, 0, 1])     # success of 6 episodes
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    if not (isinstance(confidence, float) and 0.0 < confidence < 1.0):
        raise ConfigError(f"bootstrap_ci: confidence expected a float in (0, 1), got {confidence!r}")
    if isinstance(resamples, bool) or not isinstance(resamples, int) or resamples < 1:
        raise ConfigError(f"bootstrap_ci: resamples expected an int >= 1, got {resamples!r}")
    if not np.isfinite(v).all():
        raise ShapeError("bootstrap_ci: values must be finite")
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1 or np.all(v == v[0]):
        return float(v[0]), float(v[0])
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, v.size, size=(resamples, v.size))].mean(axis=1)
    lo, hi = np.quantile(means, [(1.0 - confidence) / 2.0, (1.0 + confidence) / 2.0])
    return float(lo), float(hi)


#: the benchmark table's columns, in order
SUMMARY_COLUMNS = ("episodes", "success", "at_fault_collision", "collision", "off_road", "froze", "red_light",
                   "progress", "mean_jerk", "max_jerk", "min_ttc", "plan_ms_p50", "plan_ms_p95", "failed",
                   "errors", "wall_s_per_episode")
#: the columns that are means over episodes (the rates, red lights per episode, progress): each has a
#: bootstrap 95 % confidence interval ``{column}_ci`` = [low, high] in the summary
CI_COLUMNS = ("success", "at_fault_collision", "collision", "off_road", "froze", "red_light", "progress", "failed")


def summarize(metrics: list[EpisodeMetrics], plan_times: list[np.ndarray] | None = None, *,
              failed: list[bool] | None = None, wall_times: list[float] | None = None,
              errors: int = 0, ttc_cap: float = 3.0, confidence: float = 0.95, resamples: int = 2000) -> dict:
    """One benchmark row over episodes.

    Rates are shares of the evaluated episodes (success, at-fault / any collision, off-road,
    froze, failed = ended by a rejected plan or a raising planner); ``red_light`` is violations per
    episode; ``progress`` the mean progress ratio; jerk the means over episodes of each
    episode's mean and max |jerk| [m/s^3]; ``min_ttc`` the mean over episodes of each
    episode's min TTC capped at ``ttc_cap`` [s] (inf -> cap); planning time percentiles [ms]
    over every planner call of the row (NaN without any). ``errors`` counts episodes that
    could not be evaluated at all (the harness raised; they are not in ``episodes``). Every
    column of ``CI_COLUMNS`` has ``{column}_ci`` = [low, high], its ``bootstrap_ci`` at
    ``confidence`` (seed 0, ``resamples``).
    """
    n = len(metrics)
    if n == 0 and not errors:
        raise ShapeError("summarize: no episodes")
    if n == 0:
        out = {c: (0 if c == "episodes" else errors if c == "errors" else math.nan) for c in SUMMARY_COLUMNS}
        out.update({f"{c}_ci": [math.nan, math.nan] for c in CI_COLUMNS})
        return out
    if failed is not None and len(failed) != n:
        raise ShapeError(f"summarize: failed expected {n} flags (one per episode), got {len(failed)}")
    per_episode = {
        "success": [m.success for m in metrics],
        "at_fault_collision": [m.at_fault_collision for m in metrics],
        "collision": [m.collision for m in metrics],
        "off_road": [m.off_road for m in metrics],
        "froze": [m.froze for m in metrics],
        "red_light": [m.red_light_violations for m in metrics],
        "progress": [m.progress_ratio for m in metrics],
        "failed": list(failed) if failed else [False] * n,
    }
    mean = lambda xs: float(np.mean(xs))  # noqa: E731
    calls = np.concatenate([np.asarray(p, dtype=np.float64).ravel() for p in plan_times]) \
        if plan_times else np.zeros(0)
    out = {
        "episodes": n,
        "success": mean(per_episode["success"]),
        "at_fault_collision": mean(per_episode["at_fault_collision"]),
        "collision": mean(per_episode["collision"]),
        "off_road": mean(per_episode["off_road"]),
        "froze": mean(per_episode["froze"]),
        "red_light": mean(per_episode["red_light"]),
        "progress": mean(per_episode["progress"]),
        "mean_jerk": mean([m.mean_abs_jerk for m in metrics]),
        "max_jerk": mean([m.max_abs_jerk for m in metrics]),
        "min_ttc": mean([min(m.min_ttc, ttc_cap) for m in metrics]),
        "plan_ms_p50": float(np.percentile(calls, 50) * 1e3) if calls.size else math.nan,
        "plan_ms_p95": float(np.percentile(calls, 95) * 1e3) if calls.size else math.nan,
        "failed": mean(per_episode["failed"]),
        "errors": int(errors),
        "wall_s_per_episode": mean(wall_times) if wall_times else math.nan,
    }
    for c in CI_COLUMNS:
        out[f"{c}_ci"] = list(bootstrap_ci(per_episode[c], confidence=confidence, resamples=resamples))
    return out
