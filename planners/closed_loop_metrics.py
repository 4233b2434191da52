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
    ==================  ======================================================================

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

from coplan.errors import ShapeError
from coplan.geometry import FrenetFrame, points_in_polygon
from coplan.types import MapData, PlanState, PolygonType, Prediction
from planners.metrics import (ComfortCheck, comfort, drivable_area_compliance, interaction_metrics, progress,
                              red_light_violation)

__all__ = ["EpisodeMetrics", "ego_plan_states", "episode_metrics", "summarize", "SUMMARY_COLUMNS"]

_RED = frozenset("rR")  # SUMO signal letters that forbid entering the junction
_MIN_CURVATURE_SPEED = 0.5  # [m/s] below this the curvature is taken as 0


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
        for k in ("max_off_road", "progress", "progress_ratio", "mean_abs_jerk", "max_abs_jerk", "duration"):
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


def episode_metrics(ego_states, ego_size, dt: float, others_xy, others_heading, others_size, others_present, *,
                    route_xy, goal_s: float, map_data: MapData | None = None, tls_distance=None, tls_state=None,
                    lane_lateral=None, lane_width=None, others_ids=None, ttc_horizon: float = 3.0,
                    ttc_step: float = 0.1, ttc_threshold: float = 0.95) -> EpisodeMetrics:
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

    # comfort / jerk
    cr = comfort(e, dt)
    jerk = np.gradient(e[:, PlanState.ACCEL], dt) if t_n >= 2 else np.zeros(1)
    return EpisodeMetrics(
        success=success, collision=bool(collided), at_fault_collision=at_fault, collided_with=tuple(collided),
        first_collision_time=first_t, off_road=off_road, max_off_road=max_off, red_light_violations=violations,
        progress=gain, progress_ratio=ratio, mean_abs_jerk=float(np.abs(jerk).mean()),
        max_abs_jerk=float(cr.worst[ComfortCheck.LON_JERK]), min_ttc=min_ttc, comfortable=bool(cr.comfortable),
        duration=(t_n - 1) * dt)


#: the benchmark table's columns, in order
SUMMARY_COLUMNS = ("episodes", "success", "at_fault_collision", "collision", "off_road", "red_light",
                   "progress", "mean_jerk", "max_jerk", "min_ttc", "plan_ms_p50", "plan_ms_p95", "failed",
                   "errors", "wall_s_per_episode")


def summarize(metrics: list[EpisodeMetrics], plan_times: list[np.ndarray] | None = None, *,
              failed: list[bool] | None = None, wall_times: list[float] | None = None,
              errors: int = 0, ttc_cap: float = 3.0) -> dict[str, float]:
    """One benchmark row over episodes.

    Rates are shares of the evaluated episodes (success, at-fault / any collision, off-road,
    failed = ended by a rejected plan or a raising planner); ``red_light`` is violations per
    episode; ``progress`` the mean progress ratio; jerk the means over episodes of each
    episode's mean and max |jerk| [m/s^3]; ``min_ttc`` the mean over episodes of each
    episode's min TTC capped at ``ttc_cap`` [s] (inf -> cap); planning time percentiles [ms]
    over every planner call of the row (NaN without any). ``errors`` counts episodes that
    could not be evaluated at all (the harness raised; they are not in ``episodes``).
    """
    n = len(metrics)
    if n == 0 and not errors:
        raise ShapeError("summarize: no episodes")
    if n == 0:
        return {c: (0 if c == "episodes" else errors if c == "errors" else math.nan) for c in SUMMARY_COLUMNS}
    mean = lambda xs: float(np.mean(xs))  # noqa: E731
    calls = np.concatenate([np.asarray(p, dtype=np.float64).ravel() for p in plan_times]) \
        if plan_times else np.zeros(0)
    return {
        "episodes": n,
        "success": mean([m.success for m in metrics]),
        "at_fault_collision": mean([m.at_fault_collision for m in metrics]),
        "collision": mean([m.collision for m in metrics]),
        "off_road": mean([m.off_road for m in metrics]),
        "red_light": mean([m.red_light_violations for m in metrics]),
        "progress": mean([m.progress_ratio for m in metrics]),
        "mean_jerk": mean([m.mean_abs_jerk for m in metrics]),
        "max_jerk": mean([m.max_abs_jerk for m in metrics]),
        "min_ttc": mean([min(m.min_ttc, ttc_cap) for m in metrics]),
        "plan_ms_p50": float(np.percentile(calls, 50) * 1e3) if calls.size else math.nan,
        "plan_ms_p95": float(np.percentile(calls, 95) * 1e3) if calls.size else math.nan,
        "failed": mean(failed) if failed else 0.0,
        "errors": int(errors),
        "wall_s_per_episode": mean(wall_times) if wall_times else math.nan,
    }
