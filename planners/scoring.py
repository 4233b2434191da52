"""Candidate scoring: multiplicative gates times a weighted average (PDM-Closed factoring).

``score_candidates(candidates, scene, route, prediction, config) -> ScoreTable``

Rows of ``ScoreTable.table`` are candidates, columns are ``Metric`` (an IntEnum):

    gates (multiply)      NO_AT_FAULT_COLLISION  1 - P(at-fault collision), 0 at or above
                                                 ``max_collision_probability`` (leads: the following
                                                 rule below)
                          DRIVABLE_AREA          1 if every corner stays within 0.3 m of the route corridor
                                                 (measured from the ego's own violation when it is out already)
                          RED_LIGHT              1 unless the front bumper crosses ``route.stop_s``
                          FEASIBLE               1 if within the lattice's kinematic limits
                          ENVELOPE               1 unless the kinematic envelope shows an at-fault
                                                 collision the ego cannot brake out of (``planners.safety``)
                          OCCLUSION              1 unless phantoms of an occluded conflict zone do
    weighted (average)    PROGRESS               arc-length gain / the best among the gate-passing ones
                          TTC                    P(TTC >= 0.95 s at every step)
                          COMFORT                1 if nuPlan's comfort bounds hold, else 0
                          LANE_CENTRING          max(0, 1 - mean|d| / lane_centring_scale), d from the nearer
                                                 lane centre (on a lane change: the target's or the ego's)

    total = prod(gates) * sum_i w_i m_i / sum_i w_i

**Following a lead** (``ScoringConfig.following``, ``planners.safety``: on by default, with the
safety layer on or off; ``following=None`` restores the plain probability gate). An at-fault
rear-end collision of a candidate with a mode of a lead (an agent ahead in the route's lane, heading
its way) does not count in P(at-fault collision) when the ego's braking response to the candidate
(followed for ``reaction_time``, then ``ego_decel``) stops behind that mode: following is not a
collision risk in itself, the gap is. Those modes gate the candidate only when they are together at
least ``lead_stop_probability`` likely (the lead most probably stops in the candidate's way); the
TTC metric prices them (a collided mode has TTC 0). ``ScoreTable.following`` keeps the breakdown.

``best_index`` is the highest total among the candidates that pass every gate (gate
product > 0), the emergency stop excluded. When none does but some pass every gate except the
drivable area (an ego already off its lane, in a pose from which no candidate gets back within
the gate), the one that keeps closest to the corridor wins: holding still off the lane is no
safer than getting back. Only when no other candidate passes does the emergency stop win
(``ScoreTable.fallback_reason`` says so). Infeasible candidates score 0 through the FEASIBLE gate.

Documented choices:
* On YELLOW the stop line only gates when the ego can still stop before it with at most
  ``yellow_max_decel`` (the dilemma zone: a yellow the ego cannot stop for is driven through);
  on RED likewise with ``red_max_decel`` (6 m/s^2, the emergency deceleration): an ego that
  can no longer stop before the line is committed, and gating every candidate would make
  the emergency stop halt it on the crosswalk or in the junction.
* The ego is "in its lane" (nuPlan's condition for a lateral collision not to be its
  fault) while all four corners are inside the route lane's boundaries.
* TTC uses projections up to its 0.95 s threshold (``horizon=threshold``), which gives the
  same within-bound answer as nuPlan's 3 s projection; see ``planners.metrics.time_to_collision``.
* Agents of the prediction are matched to ``scene.fused`` by id for their box size and
  current pose; unknown ids get ``default_agent_size`` and, until they move, the heading of
  the lane nearest their first predicted position; the ego's own id is ignored.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from coplan.candidates import MIN_SPEED, CandidateKind, CandidateSet
from coplan.errors import ConfigError, ShapeError
from coplan.geometry import relative_heading
from coplan.route import Route
from coplan.types import AgentState, LightColor, PlanState, Prediction, Scene
from planners.metrics import (
    AgentForecast, CollisionResult, ComfortBounds, ComfortResult, DrivableAreaResult, TTCResult, check_prediction,
    collision_probability, comfort, drivable_area_compliance, interaction_metrics, lane_centring, normalized_progress,
    prepare_agents, progress, red_light_violation,
)
from planners.safety import (FollowingConfig, SafetyConfig, SafetyGates, Sight, braking_response, lead_mask,
                             rear_end, response_size, safety_gates)

log = logging.getLogger(__name__)

__all__ = ["Metric", "GATE_METRICS", "WEIGHTED_METRICS", "ScoringConfig", "ScoreTable", "FollowingResult",
           "score_candidates", "candidate_safety"]


class Metric(IntEnum):
    """Columns of ``ScoreTable.table``."""

    NO_AT_FAULT_COLLISION = 0  # gate
    DRIVABLE_AREA = 1  # gate
    RED_LIGHT = 2  # gate
    FEASIBLE = 3  # gate
    PROGRESS = 4  # weighted
    TTC = 5  # weighted
    COMFORT = 6  # weighted
    LANE_CENTRING = 7  # weighted
    ENVELOPE = 8  # gate (planners.safety; 1 when the layer is off)
    OCCLUSION = 9  # gate (planners.safety; 1 when the layer is off)


GATE_METRICS = (Metric.NO_AT_FAULT_COLLISION, Metric.DRIVABLE_AREA, Metric.RED_LIGHT, Metric.FEASIBLE,
                Metric.ENVELOPE, Metric.OCCLUSION)
#: the gates that say "unsafe" (the drivable area is about where, not about whom)
SAFETY_GATES = (Metric.NO_AT_FAULT_COLLISION, Metric.RED_LIGHT, Metric.FEASIBLE, Metric.ENVELOPE, Metric.OCCLUSION)
WEIGHTED_METRICS = (Metric.PROGRESS, Metric.TTC, Metric.COMFORT, Metric.LANE_CENTRING)


@dataclass(frozen=True)
class ScoringConfig:
    """Weights and gate thresholds (PDM-Closed-like defaults); ``following``: how a lead's modes gate
    (``planners.safety.FollowingConfig``; None: like any other agent's)."""

    progress_weight: float = 5.0  # [-]
    ttc_weight: float = 5.0  # [-]
    comfort_weight: float = 2.0  # [-]
    lane_centring_weight: float = 1.0  # [-]
    max_collision_probability: float = 0.2  # [-] at-fault collision probability at which the gate closes
    drivable_tolerance: float = 0.3  # [m] nuPlan drivable_area_compliance max_violation_threshold
    red_light_tolerance: float = 0.0  # [m] the front bumper may pass the stop line by this much
    yellow_max_decel: float = 3.0  # [m/s^2] on YELLOW, stop only when this deceleration suffices
    red_max_decel: float = 6.0  # [m/s^2] on RED, likewise (beyond it the ego is committed to the junction)
    ttc_threshold: float = 0.95  # [s] nuPlan least_min_ttc
    ttc_step: float = 0.1  # [s] nuPlan time_step_size
    min_progress: float = 0.1  # [m] PDM progress_distance_threshold
    lane_centring_scale: float = 1.75  # [m] mean |d| at which lane centring scores 0
    default_agent_size: tuple[float, float] = (4.5, 1.9)  # [m] length, width of agents not in the scene
    comfort_bounds: ComfortBounds = field(default_factory=ComfortBounds)
    following: FollowingConfig | None = field(default_factory=FollowingConfig)

    def __post_init__(self):
        if self.following is not None and not isinstance(self.following, FollowingConfig):
            raise ConfigError(f"ScoringConfig.following must be a FollowingConfig or None, "
                              f"got {type(self.following).__name__}")
        for name in ("progress_weight", "ttc_weight", "comfort_weight", "lane_centring_weight"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ConfigError(f"ScoringConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.weights.sum() <= 0:
            raise ConfigError("ScoringConfig: at least one weight must be > 0")
        if not 0.0 < self.max_collision_probability <= 1.0:
            raise ConfigError(f"ScoringConfig.max_collision_probability must be in (0, 1], "
                              f"got {self.max_collision_probability}")
        for name in ("drivable_tolerance", "red_light_tolerance", "ttc_threshold", "min_progress"):
            if getattr(self, name) < 0:
                raise ConfigError(f"ScoringConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("yellow_max_decel", "red_max_decel", "ttc_step", "lane_centring_scale"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"ScoringConfig.{name} must be > 0, got {getattr(self, name)!r}")

    @property
    def weights(self) -> np.ndarray:
        """[4] weights of ``WEIGHTED_METRICS``, in that order."""
        return np.array([self.progress_weight, self.ttc_weight, self.comfort_weight, self.lane_centring_weight])


@dataclass(frozen=True)
class FollowingResult:
    """How the following rule treated the leads (``planners.safety``, module docstring above).

    Fields:
        lead              [A] bool, the predicted agents that are leads
        avoidable         [C,A,K] bool, at-fault rear-end modes of a lead the braking response stops behind
                          (not counted in the collision gate)
        gate_probability  [C] P(at-fault collision) without the avoidable modes: what the gate reads
        lead_probability  [C] P(an avoidable rear-end mode), gated at ``lead_stop_probability``
    """

    lead: np.ndarray
    avoidable: np.ndarray
    gate_probability: np.ndarray
    lead_probability: np.ndarray


@dataclass(frozen=True)
class ScoreTable:
    """The per-metric breakdown of a candidate set.

    Fields:
        table          [C,M] float64, columns ``Metric`` (gates in {0..1}, weighted in [0, 1])
        metric_names   M str, ``Metric`` names in lower case
        gates          [C] product of the gate columns
        weighted       [C] weighted average of the weighted columns
        total          [C] gates * weighted
        best_index     int, the chosen candidate
        fallback_reason str | None, set when no candidate but the emergency stop passes the gates
        collisions     ``CollisionResult`` (per candidate, agent and mode)
        ttc            ``TTCResult``
        drivable       ``DrivableAreaResult``
        comfort        ``ComfortResult``
        progress_m     [C] raw arc-length progress [m]
        following      ``FollowingResult`` (None: ``ScoringConfig.following`` off)
        safety         ``planners.safety.SafetyGates`` multiplied in (None: the layer was not given)
        timings        dict stage -> seconds
    """

    table: np.ndarray
    metric_names: tuple[str, ...]
    gates: np.ndarray
    weighted: np.ndarray
    total: np.ndarray
    best_index: int
    fallback_reason: str | None
    collisions: CollisionResult
    ttc: TTCResult
    drivable: DrivableAreaResult
    comfort: ComfortResult
    progress_m: np.ndarray
    following: "FollowingResult | None" = None
    safety: SafetyGates | None = None
    timings: dict[str, float] = field(default_factory=dict)

    def column(self, metric: Metric) -> np.ndarray:
        """[C] one metric column."""
        if not isinstance(metric, Metric):
            raise ShapeError(f"ScoreTable columns are Metric, got {metric!r}")
        return self.table[:, int(metric)]


def _agent_context(scene: Scene, prediction: Prediction, config: ScoringConfig):
    """Sizes [A,2], current xy [A,2] (NaN when unknown), headings [A], the mask of non-ego agents, and
    their types [A] (``AgentType``; -1 when unknown)."""
    ids = np.asarray(prediction.agent_ids).astype(str)
    fused = scene.fused
    lookup = {str(i): n for n, i in enumerate(fused.ids.tolist())}
    a = ids.shape[0]
    sizes = np.tile(np.asarray(config.default_agent_size, dtype=np.float64), (a, 1))
    xy0 = np.full((a, 2), np.nan)
    h0 = np.zeros(a)
    others = np.ones(a, dtype=bool)
    types = np.full(a, -1, dtype=np.int64)
    ego_id = str(fused.ids[scene.ego_index])
    missing = 0
    for j, agent_id in enumerate(ids.tolist()):
        if agent_id == ego_id:
            others[j] = False
            continue
        row = lookup.get(agent_id)
        if row is None:
            missing += 1
            continue
        types[j] = int(fused.types[row])
        sizes[j] = np.where(fused.sizes[row, :2] > 0, fused.sizes[row, :2], sizes[j])
        if fused.valid[row, -1]:
            xy0[j] = fused.states[row, -1, AgentState.X:AgentState.Y + 1]
            h0[j] = fused.states[row, -1, AgentState.HEADING]
    if missing:
        unknown = np.array([j for j, i in enumerate(ids.tolist()) if i != ego_id and i not in lookup])
        first = np.asarray(prediction.trajectories, dtype=np.float64).reshape(-1, *prediction.trajectories.shape[-4:])
        h0[unknown] = _lane_heading(scene, first[0, unknown, 0, 0])
        log.debug("scene %s: %d predicted agent id(s) not among the fused tracks; default size, heading of "
                  "the nearest lane", scene.scene_id, missing)
    return sizes, xy0, h0, others, types


def _lane_heading(scene: Scene, xy: np.ndarray, max_distance: float = 5.0) -> np.ndarray:
    """[N] tangent heading [rad] of the lane segment nearest each point [N,2] (0 farther than max_distance)."""
    lanes = scene.map.lane_segments
    out = np.zeros(xy.shape[0])
    if lanes.shape[0] == 0 or xy.shape[0] == 0:
        return out
    lo, hi = lanes.min(axis=1) - max_distance, lanes.max(axis=1) + max_distance  # [L,2] padded boxes
    n, l_idx = np.nonzero(np.all((xy[:, None] >= lo) & (xy[:, None] <= hi), axis=-1))
    if n.size == 0:
        return out
    a = lanes[l_idx, :-1] - xy[n, None]  # [M,S,2]
    ab = np.diff(lanes[l_idx], axis=1)
    ab2 = np.maximum((ab * ab).sum(-1), 1e-12)
    t = np.clip(-(a * ab).sum(-1) / ab2, 0.0, 1.0)
    foot = a + t[..., None] * ab
    dist = np.hypot(foot[..., 0], foot[..., 1])  # [M,S]
    seg = np.argmin(dist, axis=1)
    rows = np.arange(n.size)
    best_d = dist[rows, seg]
    heading = np.arctan2(ab[rows, seg, 1], ab[rows, seg, 0])
    order = np.lexsort((best_d, n))  # per point, nearest first
    first = order[np.concatenate([[True], np.diff(n[order]) > 0])]
    ok = best_d[first] <= max_distance
    out[n[first][ok]] = heading[first][ok]
    return out


def _current_plan_state(scene: Scene, start) -> np.ndarray:
    """[6] ``PlanState`` row of the ego now; curvature from its last heading change (0 when unknown)."""
    row = np.zeros(len(PlanState))
    row[[PlanState.X, PlanState.Y]] = scene.ego_state[:2]
    row[PlanState.HEADING] = start.heading
    row[PlanState.SPEED] = start.speed
    row[PlanState.ACCEL] = start.accel
    tracks, e = scene.fused, scene.ego_index
    if tracks.num_steps >= 2 and tracks.valid[e, -1] and tracks.valid[e, -2] and start.speed >= MIN_SPEED:
        dh = float(relative_heading(tracks.heading[e, -1], tracks.heading[e, -2]))
        step = float(tracks.timestamps[-1] - tracks.timestamps[-2])
        if step > 0:
            row[PlanState.CURVATURE] = dh / step / start.speed
    return row


def _drivable_gate(drivable: DrivableAreaResult, candidates: CandidateSet, scene: Scene, route: Route,
                   ego_size: np.ndarray, config: ScoringConfig) -> np.ndarray:
    """[C] bool: the drivable-area gate, relative to where the ego already is.

    An ego inside nuPlan's tolerance gets nuPlan's rule: every corner within ``drivable_tolerance``
    of the route corridor at every step. An ego already farther out (pushed there, or after a
    swerve) is measured from where it is: a candidate passes when no corner gets more than the
    tolerance farther out than the ego's worst corner is now, and it ends no farther out than
    that (it rejoins, or at least holds). nuPlan's absolute rule would fail every candidate
    there, and the emergency stop would then hold the ego off its lane for good.
    """
    tol = config.drivable_tolerance
    start = candidates.start
    now = drivable_area_compliance(_current_plan_state(scene, start)[None, None], ego_size, route, tolerance=tol,
                                   frenet=(np.array([[start.s]]), np.array([[start.d]])))
    v0 = float(now.max_violation[0])
    if v0 <= tol:
        return drivable.compliant
    end = drivable.corner_violation[:, -1].max(axis=-1)
    return (drivable.max_violation <= v0 + tol) & (end <= v0 + 1e-6)


def _lane_masks(candidates: CandidateSet, scene: Scene, route: Route, config: ScoringConfig):
    """(``DrivableAreaResult`` on the route corridor, in_lane [C,F] every corner inside the lane,
    in_junction [C,F] the centre inside a junction polygon)."""
    ego_size = np.asarray(scene.fused.sizes[scene.ego_index, :2], dtype=np.float64)
    drivable = drivable_area_compliance(candidates.states, ego_size, route, tolerance=config.drivable_tolerance,
                                        frenet=(candidates.s, candidates.d))
    return drivable, drivable.corner_violation.max(axis=-1) <= 0.0, route.in_junction(candidates.s)


def _lane_offset(candidates: CandidateSet, route: Route) -> np.ndarray:
    """[C,F] lateral offsets [m] of the candidates from the nearer lane centre: the route's reference
    lane, or, on a route that changes lanes (``Route.lane_change``), the ego's own lane while it runs
    beside (``s <= end_s``), so that a candidate staying in its lane is centred too."""
    d, change = candidates.d, route.lane_change
    if change is None:
        return d
    own = np.where(np.abs(d - change.offset) < np.abs(d), d - change.offset, d)
    return np.where(candidates.s <= change.end_s, own, d)


def candidate_safety(candidates: CandidateSet, scene: Scene, route: Route, config: ScoringConfig,
                     safety: SafetyConfig, sight: Sight | None = None) -> SafetyGates:
    """The safety layer's gates of ``candidates`` (``planners.safety.safety_gates``), for ``score_candidates(...,
    safety=...)``: computed once per candidate set (they do not depend on the prediction). The gates
    carry the candidates' lane masks, so that every scoring pass with them reuses those. ``sight``:
    what the ego's sensor sees (``planners.safety.Sight``), needed when ``safety.occlusion`` is on."""
    lanes = _lane_masks(candidates, scene, route, config)
    if not safety.enabled:
        return dataclasses.replace(SafetyGates.passing(candidates.num_candidates), lanes=lanes)
    gates = safety_gates(candidates.states, scene, route, safety, config.following or FollowingConfig(),
                         current=_current_plan_state(scene, candidates.start), dt=candidates.trajectory.dt,
                         in_lane=lanes[1], in_junction=lanes[2], sight=sight)
    return dataclasses.replace(gates, lanes=lanes)


def _follow_leads(states: np.ndarray, current: np.ndarray, dt: float, route: Route, forecast: AgentForecast,
                  types: np.ndarray, collisions: CollisionResult, in_lane: np.ndarray, ego_size: np.ndarray,
                  following: FollowingConfig) -> FollowingResult:
    """The following rule (module docstring): which at-fault rear-end modes of leads the ego can stop for."""
    prob = np.broadcast_to(forecast.prob, collisions.at_fault.shape)
    lead = lead_mask(route, forecast.initial_xy, forecast.initial_heading, np.where(types >= 0, types, 0), following)
    avoidable = np.zeros(collisions.at_fault.shape, dtype=bool)
    rear = rear_end(collisions.collision_type, collisions.at_fault) & lead[None, :, None]
    rows = np.flatnonzero(rear.any(axis=(1, 2)))
    if rows.size:
        la = np.flatnonzero(lead)
        shared = forecast.xy.shape[0] == 1
        sub_xy = forecast.xy[0][la] if shared else forecast.xy[rows][:, la]
        sub_p = forecast.prob[0][la] if shared else forecast.prob[rows][:, la]
        sub = prepare_agents(Prediction(trajectories=sub_xy, probabilities=sub_p, agent_ids=np.asarray(la).astype(str),
                                        dt=forecast.dt), 2.0 * forecast.half[la], num_candidates=rows.size,
                             initial_xy=forecast.initial_xy[la], initial_headings=forecast.initial_heading[la],
                             checked=True)
        resp = braking_response(states[rows], current, dt, following)
        stuck = collision_probability(resp, response_size(ego_size, following), sub, ego_in_lane=in_lane[rows]).at_fault
        block = rear[rows][:, la] & ~stuck  # [R,A_lead,K]
        sel = avoidable[rows]
        sel[:, la] = block
        avoidable[rows] = sel
    counted = collisions.at_fault & ~avoidable

    def any_agent(event):
        return 1.0 - np.prod(1.0 - np.clip((prob * event).sum(axis=-1), 0.0, 1.0), axis=-1)

    return FollowingResult(lead=lead, avoidable=avoidable, gate_probability=any_agent(counted),
                           lead_probability=any_agent(avoidable))


def _stop_line_applies(route: Route, start_s: float, speed: float, config: ScoringConfig) -> bool:
    """Whether the stop line at ``route.stop_s`` gates: the ego can still stop before it."""
    if route.stop_s is None:
        return False
    gap = route.stop_s - (start_s + 0.5 * route.ego_length)  # [m] front bumper to the line
    if gap <= 0:
        return False
    needed = speed ** 2 / (2.0 * gap)  # [m/s^2] constant deceleration that stops the front at the line
    limit = config.yellow_max_decel if route.stop_color == LightColor.YELLOW else config.red_max_decel
    return needed <= limit


def score_candidates(candidates: CandidateSet, scene: Scene, route: Route, prediction: Prediction,
                     config: ScoringConfig = ScoringConfig(), *, validated: bool = False,
                     eligible: np.ndarray | None = None, safety: SafetyGates | None = None) -> ScoreTable:
    """Score every candidate against the (candidate-conditioned) prediction of the others.

    Args:
        candidates: ``coplan.candidates.generate_candidates(scene, route, ...)`` [C].
        scene:      the scene (ego box; the others' sizes and current poses by id).
        route:      the ego's route (corridor, stop line, junctions).
        prediction: ``Prediction`` [C,A,K,F,2] conditioned on each candidate, or [A,K,F,2]
                    shared by all; same dt and F as the candidates. NaN -> ``ShapeError``.
        config:     ``ScoringConfig``.
        validated:  the prediction already passed ``Prediction.validate`` (finite values):
                    skip the NaN scan (shapes and dt are still checked).
        eligible:   [C] bool, the candidates that may be chosen (default all); the others are
                    scored but never best (the emergency stop stays the last resort).
        safety:     the safety layer's gates of these candidates (``planners.safety.safety_gates``),
                    the ENVELOPE and OCCLUSION columns; None: both 1 (the plain predicted-mode gate).
    Returns:
        ``ScoreTable``.

    Example:
        >>> table = score_candidates(cands, scene, route, prediction)
        >>> cands.labels.describe(table.best_index), table.column(Metric.PROGRESS)
    """
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    states = candidates.states
    c_n, f_n = states.shape[:2]
    dt = candidates.trajectory.dt
    ego_size = np.asarray(scene.fused.sizes[scene.ego_index, :2], dtype=np.float64)
    check_prediction(prediction, c_n, f_n, dt, scan_finite=not validated)  # shapes, dt, NaN: fail before any work
    if eligible is not None and np.shape(eligible) != (c_n,):
        raise ShapeError(f"eligible must be [C] = ({c_n},) bools, got shape {np.shape(eligible)}")
    if safety is not None and (not isinstance(safety, SafetyGates) or safety.num_candidates != c_n):
        got = f"gates of {safety.num_candidates}" if isinstance(safety, SafetyGates) else type(safety).__name__
        raise ShapeError(f"safety must be the SafetyGates of these {c_n} candidates, got {got}")
    sizes, xy0, h0, others, types = _agent_context(scene, prediction, config)
    if not others.all():
        keep = np.flatnonzero(others)
        prediction = Prediction(trajectories=np.asarray(prediction.trajectories)[..., keep, :, :, :],
                                probabilities=np.asarray(prediction.probabilities)[..., keep, :],
                                agent_ids=np.asarray(prediction.agent_ids)[keep], dt=prediction.dt,
                                t0=prediction.t0)
        sizes, xy0, h0, types = sizes[keep], xy0[keep], h0[keep], types[keep]
    forecast = prepare_agents(prediction, sizes, num_candidates=c_n, num_steps=f_n, initial_xy=xy0,
                              initial_headings=h0, checked=True)
    timings["inputs"] = time.perf_counter() - t_start

    t0 = time.perf_counter()
    lanes = safety.lanes if safety is not None and safety.lanes is not None else None
    if lanes is not None and lanes[1].shape != (c_n, f_n):
        raise ShapeError(f"safety.lanes are of {lanes[1].shape} candidate steps, the candidates {(c_n, f_n)}")
    drivable, in_lane, in_junction = lanes if lanes is not None else _lane_masks(candidates, scene, route, config)
    drivable_ok = _drivable_gate(drivable, candidates, scene, route, ego_size, config)
    timings["drivable_area"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    collisions, ttc = interaction_metrics(states, ego_size, forecast, ego_in_lane=in_lane,
                                          ego_in_intersection=in_junction, ttc_horizon=config.ttc_threshold,
                                          ttc_step=config.ttc_step, ttc_threshold=config.ttc_threshold)
    timings["collision_ttc"] = time.perf_counter() - t0

    start = candidates.start
    current = _current_plan_state(scene, start)
    following = None
    p_fault = collisions.at_fault_probability
    lead_gate = np.zeros(c_n, dtype=bool)
    if config.following is not None and forecast.num_agents:
        t0 = time.perf_counter()
        following = _follow_leads(states, current, dt, route, forecast, types, collisions, in_lane, ego_size,
                                  config.following)
        p_fault = following.gate_probability
        lead_gate = following.lead_probability >= config.following.lead_stop_probability
        timings["following"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    comf = comfort(states, dt, config.comfort_bounds, initial_state=current)
    stop_applies = _stop_line_applies(route, start.s, start.speed, config)
    red = red_light_violation(candidates.s, route.stop_s if stop_applies else None, route.ego_length,
                              tolerance=config.red_light_tolerance, s_start=start.s)
    timings["comfort_red_light"] = time.perf_counter() - t0

    table = np.zeros((c_n, len(Metric)))
    table[:, Metric.NO_AT_FAULT_COLLISION] = np.where((p_fault >= config.max_collision_probability) | lead_gate, 0.0,
                                                      1.0 - p_fault)
    table[:, Metric.DRIVABLE_AREA] = drivable_ok
    table[:, Metric.RED_LIGHT] = ~red
    table[:, Metric.FEASIBLE] = candidates.feasible
    table[:, Metric.ENVELOPE] = 1.0 if safety is None else safety.envelope
    table[:, Metric.OCCLUSION] = 1.0 if safety is None else safety.occlusion
    gates = table[:, list(GATE_METRICS)].prod(axis=1)
    raw_progress = progress(candidates.s, start.s)
    table[:, Metric.PROGRESS] = normalized_progress(raw_progress, gates, min_progress=config.min_progress)
    table[:, Metric.TTC] = ttc.within_bound
    table[:, Metric.COMFORT] = comf.comfortable
    table[:, Metric.LANE_CENTRING] = np.clip(1.0 - lane_centring(_lane_offset(candidates, route))
                                             / config.lane_centring_scale, 0, 1)
    w = config.weights
    weighted = table[:, list(WEIGHTED_METRICS)] @ w / w.sum()
    total = gates * weighted

    emergency = candidates.labels.kind == CandidateKind.EMERGENCY
    choosable = ~emergency if eligible is None else ~emergency & np.asarray(eligible, dtype=bool)
    pool = (gates > 0) & choosable
    safe = (table[:, list(SAFETY_GATES)] > 0).all(axis=1) & choosable
    if pool.any():
        best = int(np.flatnonzero(pool)[np.argmax(total[pool])])
        reason = None
    elif safe.any():
        # only the drivable area fails them all (the ego is off its lane in a pose it cannot leave
        # within the gate): standing there is no safer than getting back, so the candidate that
        # keeps closest to the corridor wins (ties within 5 cm: the best weighted score)
        viol = drivable.max_violation
        near = safe & (viol <= viol[safe].min() + 0.05)
        best = int(np.flatnonzero(near)[np.argmax(weighted[near])])
        reason = None
        log.info("scene %s: no candidate in the drivable area; the one closest to it (%.2f m out) instead of the "
                 "emergency stop", scene.scene_id, float(viol[best]))
    else:
        best = candidates.emergency_index
        reason = (f"no candidate passes the gates ({int(candidates.feasible.sum())} of {c_n} feasible, "
                  f"{int((table[:, Metric.NO_AT_FAULT_COLLISION] > 0).sum())} collision-free, "
                  f"{int(drivable.compliant.sum())} in the drivable area, {int((~red).sum())} obey the light"
                  + ("" if safety is None else f", {int(safety.envelope.sum())} pass the envelope, "
                                               f"{int(safety.occlusion.sum())} the occluded zones")
                  + "): emergency stop")
        log.info("scene %s: %s", scene.scene_id, reason)
    timings["total"] = time.perf_counter() - t_start
    return ScoreTable(table=table, metric_names=tuple(m.name.lower() for m in Metric), gates=gates,
                      weighted=weighted, total=total, best_index=best, fallback_reason=reason,
                      collisions=collisions, ttc=ttc, drivable=drivable, comfort=comf, progress_m=raw_progress,
                      following=following, safety=safety, timings=timings)
