"""The safety layer of the planner: what a candidate must respect whatever the learned predictor says.

Three parts, each with its own switch:

* **Following a lead** (``FollowingConfig``, ``ScoringConfig.following``; part of how the planner
  drives, so it is on with ``SafetyConfig.off()`` too; ``ScoringConfig(following=None)`` turns it
  off). A *lead* is an agent ahead of the ego on its route, inside the route's lane corridor and
  heading the route's way (``lead_mask``). Following one is not a collision risk in itself: the
  ego must be able to stop behind it. ``braking_response`` is that ability: the candidate followed
  for ``reaction_time`` (what the ego is committed to before its next plan), then braking at
  ``ego_decel`` along the candidate's path, with its front bumper kept ``standstill_gap`` behind
  whatever it stops for. In the predicted-mode gate of ``planners.scoring`` an at-fault rear-end
  collision of a candidate with a lead's mode (the ego's front into the lead: nuPlan's
  ``ACTIVE_FRONT`` / ``STOPPED_TRACK``) counts only when the response to the candidate collides with
  that mode too (the ego could not stop behind it). The rear-end modes the ego can still stop for
  are priced by the TTC metric, and gate the candidate only when they are likely: probability
  ``>= lead_stop_probability`` (the lead most probably stops in the candidate's way: following is
  fine, planning to drive into where the lead will most probably be is not).
  RSS (Shalev-Shwartz et al. 2017) in the planner's terms: its longitudinal safe distance is the
  condition that this response stops behind a lead braking at the lead's ``b_max``; here the
  lead's future is each predicted mode (and, in the envelope below, a hard brake).

* **Kinematic envelope** (``SafetyConfig.envelope``). Every agent seen now (``scene.fused``, valid
  at the current step, the ego excluded) also gets futures that do not depend on the learned
  predictor: constant velocity along its heading and, for a lead, a brake at ``lead_decel`` to a
  stop (``envelope_forecast``), over ``envelope_horizon``. A candidate is gated (column
  ``Metric.ENVELOPE`` 0) when it collides with one of them in a way the ego is at fault for
  (nuPlan's rules, with a lateral contact inside a junction counted against the ego) AND its
  braking response does too: a candidate whose response can still stop short is the ego keeping
  its options for the next plan (every ``reaction_time`` at most), which is what the envelope
  asks of a planner that replans (against a lead that brakes hard this is RSS's safe distance).
  Constant velocity is the worst case of a crossing car that will in fact stop at its line; gating
  on contact alone would slow the ego for every such car.

* **Occluded conflict zones** (``SafetyConfig.occlusion``, column ``Metric.OCCLUSION``). Where the
  route crosses another lane, or another lane merges into it, within ``occlusion_range`` ahead
  (``conflict_lanes``), the approach of that lane is sighted from the ego's sensor through the
  boxes of what the vehicle sees now (``scene.vehicle``: a parked truck hides what is behind it;
  a ``Sight``: ``coplan.api.VehicleSight``, the 2.5-D test of ``coplan.sim.sensors.visible_fraction``
  with ``PlanConfig.sensor``'s range, mount height and visible fraction; it is passed in, as
  ``planners`` does not import ``coplan.sim``). From the first point the ego cannot see, a train of
  phantom cars drives towards the conflict at ``phantom_speed``, ``phantom_spacing`` metres apart
  (about a car length: a stream without a gap to slip through; anything hidden there could come),
  along the lane's centreline. A candidate that meets one of them (at fault, as above) over the
  whole plan is gated, whether or not its braking response could still stop: a phantom never goes
  away while the view stays blocked, so a plan that keeps its options against it would end in a
  hard brake at the zone; instead the ego slows early, stops short of the zone and creeps to where
  it sees (``coplan.api.creep``). **Coverage
  assumption**: when the scene holds fresh infrastructure data (an infrastructure track valid
  within ``infrastructure_max_age`` of now, and a V2X delay no larger), the roadside unit (pole-
  mounted at the junction, coplan.sim's: 6 m up, 120 m range) is taken to see every conflict zone
  of the route and its approaches without occlusion: what it does not report is not there, and no
  phantom is placed. Without infrastructure tracks the planner cannot tell an empty junction from
  a dead link, so it treats the zones as unseen.

``SafetyConfig.off()`` turns the envelope and the occlusion off: the predicted modes alone gate
(the benchmark's "does the predictor matter" rows); the following rule stays.

``safety_gates`` computes the two gate columns once per ``plan`` call (they depend on the
candidates, not on the prediction); ``planners.scoring.score_candidates(..., safety=gates)``
multiplies them in. Cost: two collision passes (the candidates, then the responses of the
candidates that collide) against 2 envelope futures per agent over ``envelope_horizon``, and one
pass against the phantoms when there are any.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from coplan.errors import ConfigError, ShapeError
from coplan.geometry import box_corners, polyline_lengths, relative_heading
from coplan.route import Route, polyline_crossings
from coplan.types import AgentState, AgentType, LaneRelation, PlanState, Prediction, Scene, Tag
from planners.metrics import CollisionType, collision_probability

log = logging.getLogger(__name__)

__all__ = ["FollowingConfig", "SafetyConfig", "Sight", "ConflictZone", "SafetyGates", "braking_response", "lead_mask",
           "rear_end", "envelope_forecast", "conflict_lanes", "occluded_zones", "infrastructure_fresh",
           "safety_gates", "PHANTOM_SIZE"]

PHANTOM_SIZE = (4.6, 1.85, 1.5)  # [m] length, width, height of a phantom car

# What the ego's sensor sees: (observer_xy [2], target_corners [N,4,2], target_heights [N] [m],
# occluder_corners [M,4,2], occluder_heights [M] [m]) -> [N] bool, True where the target is seen
# (in range and not hidden by the occluders). ``coplan.api.VehicleSight`` is the planner's.
Sight = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
_REAR_END = (CollisionType.ACTIVE_FRONT, CollisionType.STOPPED_TRACK)


def _positive(cls: str, name: str, value, allow_zero: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) \
        and (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise ConfigError(f"{cls}.{name} must be a finite number {'>=' if allow_zero else '>'} 0, got {value!r}")


@dataclass(frozen=True)
class FollowingConfig:
    """How the ego follows a lead, and its braking response (module docstring, "Following a lead").

    reaction_time:         [s] the ego follows a candidate this long before it can respond (at least
                           the replanning period: 0.5 s in the closed loop)
    ego_decel:             [m/s^2] the response's braking (RSS a_min,brake; the lattice's emergency
                           stop brakes harder, 6 m/s^2, so the response is always available)
    standstill_gap:        [m] front bumper to the lead's rear when stopped behind it
    lead_stop_probability: [-] rear-end modes of a lead the ego can stop for gate a candidate when
                           they are at least this likely together
    lead_heading_tolerance: [rad] a lead heads within this of the route's direction
    lead_range:            [m] leads are at most this far ahead of the ego (centre to centre, along the route)
    """

    reaction_time: float = 0.5  # [s]
    ego_decel: float = 4.0  # [m/s^2]
    standstill_gap: float = 1.0  # [m]
    lead_stop_probability: float = 0.5  # [-]
    lead_heading_tolerance: float = math.radians(45.0)  # [rad]
    lead_range: float = 100.0  # [m]

    def __post_init__(self):
        for name in ("ego_decel", "lead_heading_tolerance", "lead_range"):
            _positive("FollowingConfig", name, getattr(self, name))
        for name in ("reaction_time", "standstill_gap"):
            _positive("FollowingConfig", name, getattr(self, name), allow_zero=True)
        if not (isinstance(self.lead_stop_probability, (int, float)) and 0.0 < self.lead_stop_probability <= 1.0):
            raise ConfigError(f"FollowingConfig.lead_stop_probability must be in (0, 1], "
                              f"got {self.lead_stop_probability!r}")


@dataclass(frozen=True)
class SafetyConfig:
    """The safety layer's parts (module docstring); every field has a unit.

    envelope:              kinematic envelope gate on (constant velocity + a lead's hard brake)
    lead_decel:            [m/s^2] the lead's hard brake in the envelope (RSS a_max,brake)
    envelope_horizon:      [s] envelope futures are checked this far ahead (phantoms over the whole plan): constant
                           velocity ignores the road's bends and the others' own reactions beyond a
                           few seconds; 4 s covers the ego's response from 50 km/h (0.5 + 13.9 / 4 s)
    occlusion:             occluded conflict zones gate on
    occlusion_range:       [m] conflict zones this far ahead of the front bumper are checked
    phantom_speed:         [m/s] speed of a phantom car on a conflicting lane (the urban limit, 50 km/h)
    phantom_spacing:       [m] between the phantoms of one train (about a car length: no gap between them)
    approach_step:         [m] spacing of the sight checks along a conflicting lane's approach
    min_crossing_angle:    [rad] a lane crossing the route at a smaller angle (a neighbour touching
                           it) is not a conflict
    infrastructure_max_age: [s] infrastructure data this fresh clears the zones (coverage assumption)

    What the ego's sensor sees is not a field here: the occlusion check is given a ``Sight``
    (``coplan.api`` passes ``VehicleSight(PlanConfig.sensor)``).
    """

    envelope: bool = True
    lead_decel: float = 7.0  # [m/s^2]
    envelope_horizon: float = 4.0  # [s]
    occlusion: bool = True
    occlusion_range: float = 50.0  # [m]
    phantom_speed: float = 13.89  # [m/s]
    phantom_spacing: float = 4.0  # [m]
    approach_step: float = 2.0  # [m]
    min_crossing_angle: float = math.radians(20.0)  # [rad]
    infrastructure_max_age: float = 1.0  # [s]

    def __post_init__(self):
        for name in ("envelope", "occlusion"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"SafetyConfig.{name} must be a bool, got {getattr(self, name)!r}")
        for name in ("lead_decel", "envelope_horizon", "occlusion_range", "phantom_speed", "phantom_spacing",
                     "approach_step"):
            _positive("SafetyConfig", name, getattr(self, name))
        _positive("SafetyConfig", "infrastructure_max_age", self.infrastructure_max_age, allow_zero=True)
        if not 0.0 <= self.min_crossing_angle < math.pi / 2:
            raise ConfigError(f"SafetyConfig.min_crossing_angle must be in [0, pi/2) rad, "
                              f"got {self.min_crossing_angle!r}")

    @classmethod
    def off(cls) -> "SafetyConfig":
        """Envelope and occlusion off: only the predicted modes gate (the following rule stays on)."""
        return cls(envelope=False, occlusion=False)

    @property
    def enabled(self) -> bool:
        return self.envelope or self.occlusion


# ------------------------------------------------------------------------------ response
def braking_response(states: np.ndarray, current: np.ndarray, dt: float, following: FollowingConfig) -> np.ndarray:
    """The ego's braking response to each candidate: [C,F,6] ``PlanState`` rows.

    The candidate is followed for ``following.reaction_time``; from there the ego brakes at
    ``following.ego_decel`` along the candidate's own path (or follows the candidate where it
    brakes harder) and holds once stopped. The box centre is moved ``standstill_gap / 2`` forward
    (the caller lengthens the box by ``standstill_gap``), so the front bumper keeps that gap.

    Args:
        states:  [C,F,6] candidates, step i at (i+1) dt.
        current: [6] the ego's current ``PlanState`` row.
        dt:      [s] step.
    """
    e = np.asarray(states, dtype=np.float64)
    if e.ndim != 3 or e.shape[-1] != len(PlanState):
        raise ShapeError(f"states must be [C,F,{len(PlanState)}], got shape {e.shape}")
    c_n, f_n = e.shape[:2]
    cur = np.broadcast_to(np.asarray(current, dtype=np.float64), (c_n, len(PlanState)))
    pts = np.concatenate([cur[:, None, :2], e[..., :2]], axis=1)  # [C,F+1,2]
    sigma = np.concatenate([np.zeros((c_n, 1)), np.cumsum(np.linalg.norm(np.diff(pts, axis=1), axis=-1), axis=1)],
                           axis=1)
    speed = np.concatenate([cur[:, None, PlanState.SPEED], e[..., PlanState.SPEED]], axis=1).clip(min=0.0)
    t = dt * np.arange(f_n + 1)
    tr = float(following.reaction_time)
    k = min(int(tr / dt), f_n - 1)
    w = min(max(tr / dt - k, 0.0), 1.0)
    sig_r = (1 - w) * sigma[:, k] + w * sigma[:, k + 1]
    v_r = (1 - w) * speed[:, k] + w * speed[:, k + 1]
    tau = np.clip(t[None, :] - tr, 0.0, None)  # [1,F+1]
    b = float(following.ego_decel)
    tau_c = np.minimum(tau, (v_r / b)[:, None])
    sig_b = sig_r[:, None] + v_r[:, None] * tau_c - 0.5 * b * tau_c ** 2
    v_b = np.maximum(v_r[:, None] - b * tau, 0.0)
    after = t[None, :] > tr
    brake = after & (sig_b < sigma)
    sig = np.where(brake, sig_b, sigma)
    vel = np.where(brake, v_b, speed)
    # positions along each candidate's own path (per-row np.interp, vectorised with row offsets)
    span = float(sigma[:, -1].max()) + 1.0
    offset = span * np.arange(c_n)[:, None]
    seg = np.searchsorted((sigma + offset).ravel(), (sig + offset).ravel(), side="right").reshape(sig.shape)
    seg -= (f_n + 1) * np.arange(c_n)[:, None] + 1
    seg = np.clip(seg, 0, f_n - 1)
    rows = np.arange(c_n)[:, None]
    s0, s1 = sigma[rows, seg], sigma[rows, seg + 1]
    frac = np.where(s1 - s0 > 1e-9, (sig - s0) / np.maximum(s1 - s0, 1e-9), 0.0).clip(0.0, 1.0)
    xy = pts[rows, seg] + frac[..., None] * (pts[rows, seg + 1] - pts[rows, seg])
    full = np.concatenate([cur[:, None], e], axis=1)
    heading = full[rows, seg + 1, PlanState.HEADING]
    out = np.empty_like(e)
    out[..., :2] = xy[:, 1:] + 0.5 * following.standstill_gap * np.stack([np.cos(heading[:, 1:]),
                                                                          np.sin(heading[:, 1:])], axis=-1)
    out[..., PlanState.HEADING] = heading[:, 1:]
    out[..., PlanState.SPEED] = vel[:, 1:]
    out[..., PlanState.ACCEL] = np.where(brake[:, 1:], np.where(v_b[:, 1:] > 0, -b, 0.0), e[..., PlanState.ACCEL])
    out[..., PlanState.CURVATURE] = full[rows, seg + 1, PlanState.CURVATURE][:, 1:]
    return out


def response_size(ego_size: np.ndarray, following: FollowingConfig) -> np.ndarray:
    """[2] the box of the braking response: the ego's, ``standstill_gap`` longer (in front)."""
    return np.asarray(ego_size, dtype=np.float64) + np.array([following.standstill_gap, 0.0])


def lead_mask(route: Route, xy: np.ndarray, heading: np.ndarray, types: np.ndarray | None,
              following: FollowingConfig) -> np.ndarray:
    """[A] bool: the agents (current position xy [A,2], NaN unknown; heading [A] [rad]) that are leads.

    A lead's centre is ahead of the ego's along the route (by at most ``lead_range``), inside the
    route's lane corridor there, and it heads within ``lead_heading_tolerance`` of the route; it is
    not a pedestrian (``types`` [A] ``AgentType``, None: any type).
    """
    xy = np.asarray(xy, dtype=np.float64)
    out = np.zeros(xy.shape[0], dtype=bool)
    known = np.isfinite(xy).all(axis=-1)
    if not known.any():
        return out
    s, d = route.frenet.project(xy[known])
    left, right = route.width_at(s)
    aligned = np.abs(relative_heading(np.asarray(heading, dtype=np.float64)[known],
                                      route.frenet.heading_at(s))) <= following.lead_heading_tolerance
    ahead = (s > route.ego_s) & (s - route.ego_s <= following.lead_range) & (s <= route.length)
    lead = ahead & (d <= left) & (d >= -right) & aligned
    if types is not None:
        lead &= np.asarray(types)[known] != AgentType.PEDESTRIAN
    out[known] = lead
    return out


def rear_end(collision_type: np.ndarray, at_fault: np.ndarray) -> np.ndarray:
    """[...] bool: at-fault collisions of the ego's front into the other (``ACTIVE_FRONT``, ``STOPPED_TRACK``)."""
    return at_fault & np.isin(collision_type, _REAR_END)


# ------------------------------------------------------------------------------ envelope
def _shared_prediction(xy: np.ndarray, ids: np.ndarray, dt: float) -> Prediction:
    """A prediction [A,K,F,2] whose modes all count (the gates read the collisions, not the probabilities)."""
    k = xy.shape[1]
    return Prediction(trajectories=xy, probabilities=np.full(xy.shape[:2], 1.0 / max(k, 1)), agent_ids=ids, dt=dt)


def envelope_forecast(scene: Scene, route: Route, config: SafetyConfig, following: FollowingConfig, steps: int,
                      dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The predictor-independent futures of every agent seen now (module docstring, "Kinematic envelope").

    Returns (xy [A,2,steps,2] mode 0 constant velocity along the heading, mode 1 a brake at
    ``lead_decel`` to a stop for leads (constant velocity again for the others); ids [A]; sizes
    [A,2] length, width [m]; xy0 [A,2] and heading0 [A] now; lead [A] bool).
    """
    fused = scene.fused
    rows = np.flatnonzero(fused.valid[:, -1] & (np.arange(fused.num_agents) != scene.ego_index))
    st = fused.states[rows, -1]
    xy0, h0 = st[:, :2], st[:, AgentState.HEADING]
    speed = np.hypot(st[:, AgentState.VX], st[:, AgentState.VY])
    u = np.stack([np.cos(h0), np.sin(h0)], axis=-1)  # [A,2]
    t = dt * np.arange(1, steps + 1)
    lead = lead_mask(route, xy0, h0, fused.types[rows], following)
    t_stop = speed / config.lead_decel
    tc = np.minimum(t[None, :], t_stop[:, None])
    brake = speed[:, None] * tc - 0.5 * config.lead_decel * tc ** 2  # [A,F]
    cv = speed[:, None] * t[None, :]
    dist = np.stack([cv, np.where(lead[:, None], brake, cv)], axis=1)  # [A,2,F]
    xy = xy0[:, None, None, :] + dist[..., None] * u[:, None, None, :]
    sizes = fused.sizes[rows, :2]
    sizes = np.where(sizes > 0, sizes, np.array(PHANTOM_SIZE[:2]))
    return xy, fused.ids[rows].astype(str), sizes, xy0, h0, lead


def infrastructure_fresh(scene: Scene, max_age: float) -> bool:
    """Whether the scene holds fresh infrastructure data: a track valid within ``max_age`` [s] of now,
    delivered with a V2X delay of at most ``max_age``."""
    infra = scene.infrastructure
    if infra.num_agents == 0 or scene.v2x.delay > max_age + 1e-9:
        return False
    recent = infra.timestamps >= scene.timestamp - max_age - 1e-9
    return bool(infra.valid[:, recent].any())


# ------------------------------------------------------------------------------ occlusion
@dataclass(frozen=True)
class ConflictZone:
    """Where another lane meets the route, and what the ego sees of its approach.

    lane:          map lane segment of the conflicting lane at the meeting point
    kind:          "crossing" or "merge"
    route_s:       [m] arc length of the meeting point on the route
    unseen_from:   [m] along the conflicting lane, upstream of the meeting point, where the ego's
                   view of the approach ends (inf: seen up to the approach length)
    path:          [N,2] the conflicting lane's centreline around the meeting point, in its direction
    path_s:        [N] arc length along ``path``; ``meet_s`` [m] that of the meeting point
    """

    lane: int
    kind: str
    route_s: float
    unseen_from: float
    path: np.ndarray
    path_s: np.ndarray
    meet_s: float

    @property
    def occluded(self) -> bool:
        return bool(np.isfinite(self.unseen_from))


class _LaneLinks:
    """The lane graph's links of a map, looked up per segment (``pred(i)`` / ``succ(i)``: lists of
    segment indices, from ``MapData.lane_edges``, both directions of a link counted), and the
    segments' lengths [L] [m]. Built per call: the safety layer walks a few lanes only."""

    def __init__(self, m):
        edges, rel = np.asarray(m.lane_edges, dtype=np.int64).reshape(-1, 2), np.asarray(m.lane_edge_type)
        succ, pred = rel == LaneRelation.SUCCESSOR, rel == LaneRelation.PREDECESSOR
        # (from, to) along the driving direction
        self._src = np.concatenate([edges[succ, 0], edges[pred, 1]])
        self._dst = np.concatenate([edges[succ, 1], edges[pred, 0]])
        self.lengths = np.linalg.norm(np.diff(np.asarray(m.lane_segments, dtype=np.float64), axis=1), axis=-1).sum(-1)

    def pred(self, i: int) -> list[int]:
        return sorted(set(self._src[self._dst == i].tolist()))

    def succ(self, i: int) -> list[int]:
        return sorted(set(self._dst[self._src == i].tolist()))


def _foot_arc(lane: np.ndarray, point: np.ndarray) -> float:
    """Arc length [m] along a lane polyline [W,2] of the point's foot on it."""
    a, ab = lane[:-1] - point, np.diff(lane, axis=0)
    ab2 = np.maximum((ab * ab).sum(-1), 1e-12)
    t = np.clip(-(a * ab).sum(-1) / ab2, 0.0, 1.0)
    dist = np.linalg.norm(a + t[:, None] * ab, axis=-1)
    i = int(np.argmin(dist))
    return float(polyline_lengths(lane)[i] + t[i] * np.sqrt(ab2[i]))


def _lane_path(scene: Scene, lane: int, meet_arc: float, reach: float, links: _LaneLinks,
               on_route: set) -> tuple[np.ndarray, np.ndarray, float]:
    """The centreline of ``lane`` with ``reach`` metres of predecessors before and successors after the
    meeting point (arc ``meet_arc`` on the lane), extended straight where the graph ends.

    Returns (path [N,2], path_s [N], meet_s)."""
    pred, succ, seg_len = links.pred, links.succ, links.lengths
    lanes = scene.map.lane_segments
    seen = {lane}

    def walk(step, length: float, blocked=frozenset()) -> tuple[list[int], float]:
        """Lanes from ``lane`` along ``step`` (pred / succ; the first not yet seen nor blocked) until
        ``reach`` metres; returns them and the length reached."""
        out, cur = [], lane
        while length < reach:
            nxt = [x for x in step(cur) if x not in seen and x not in blocked]
            if not nxt:
                break
            cur = nxt[0]
            seen.add(cur)
            out.append(cur)
            length += float(seg_len[cur])
        return out, length

    before, meet_s = walk(pred, meet_arc, on_route)
    after, length = walk(succ, float(seg_len[lane]) - meet_arc)
    pts = np.concatenate(lanes[before[::-1] + [lane] + after])  # joints twice: dropped below
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6])
    start = int(np.cumsum(keep)[lanes.shape[1] * len(before)]) - 1  # where ``lane`` starts in the joined path
    pts = pts[keep]
    # straight extensions where the lane graph ends, so that every phantom position within reach lies on it
    head_len, tail_len = max(reach - meet_s, 0.0) + 1.0, max(reach - length, 0.0) + 1.0
    u0 = (pts[1] - pts[0]) / max(float(np.linalg.norm(pts[1] - pts[0])), 1e-9)
    u1 = (pts[-1] - pts[-2]) / max(float(np.linalg.norm(pts[-1] - pts[-2])), 1e-9)
    pts = np.concatenate([[pts[0] - head_len * u0], pts, [pts[-1] + tail_len * u1]])
    path_s = polyline_lengths(pts)
    return pts, path_s, float(path_s[start + 1]) + meet_arc


def conflict_lanes(scene: Scene, route: Route, config: SafetyConfig) -> list[tuple[int, str, float, float]]:
    """The lanes that cross the route or merge into it within ``occlusion_range`` ahead of the front bumper.

    Returns (lane segment, "crossing" | "merge", route arc length of the meeting point [m], arc length
    of the meeting point along that lane [m]) per lane, nearest first; lanes of the route itself and
    crossings flatter than ``min_crossing_angle`` are left out.
    """
    m = scene.map
    if m.num_lanes == 0:
        return []
    front = route.ego_s + 0.5 * route.ego_length
    s_lo, s_hi = route.ego_s, front + config.occlusion_range
    s_v = route.s
    inside = np.flatnonzero((s_v >= s_lo) & (s_v <= s_hi))
    lo_i, hi_i = max(int(inside[0]) - 1, 0) if inside.size else 0, min(int(inside[-1]) + 2, s_v.size) \
        if inside.size else s_v.size
    pts, ss = route.polyline[lo_i:hi_i], s_v[lo_i:hi_i]
    if pts.shape[0] < 2:
        return []
    on_route = set(route.lane_segment_indices.tolist())
    route_ids = set(route.lane_ids)
    lo, hi = pts.min(axis=0) - 1.0, pts.max(axis=0) + 1.0
    near = np.flatnonzero(np.all(m.lane_segments.min(axis=1) <= hi, axis=1)
                          & np.all(m.lane_segments.max(axis=1) >= lo, axis=1))
    near = np.array([i for i in near.tolist() if i not in on_route and str(m.lane_ids[i]) not in route_ids],
                    dtype=np.int64)
    found: dict[int, tuple[int, str, float, float]] = {}
    if near.size:
        for lane, cuts in zip(near.tolist(), polyline_crossings(pts, ss, m.lane_segments[near])):
            cuts = cuts[cuts > route.ego_s]
            if not cuts.size:
                continue
            s_x = float(cuts[0])
            xy = route.frenet.point_at(np.array(s_x))
            arc = _foot_arc(m.lane_segments[lane], xy)
            seg = m.lane_segments[lane]
            i = min(int(np.searchsorted(polyline_lengths(seg), arc, side="right")) - 1, seg.shape[0] - 2)
            d = seg[max(i, 0) + 1] - seg[max(i, 0)]
            angle = abs(float(relative_heading(np.arctan2(d[1], d[0]), route.frenet.heading_at(np.array(s_x)))))
            if config.min_crossing_angle <= angle <= math.pi - config.min_crossing_angle:
                found[lane] = (lane, "crossing", s_x, arc)
    # merges: another lane whose successor is a route segment ahead (it ends where that segment starts)
    pred = _LaneLinks(m).pred
    for seg_idx, (start, _) in zip(route.lane_segment_indices.tolist(), route.lane_segment_s.tolist()):
        if not s_lo < start <= s_hi:
            continue
        for p in pred(seg_idx):
            if p in on_route or p in found or str(m.lane_ids[p]) in route_ids:
                continue
            found[p] = (p, "merge", float(start), float(polyline_lengths(m.lane_segments[p])[-1]))
    # a lane cut into pieces meets the route once: keep the upstream piece of two linked ones at one point
    out = []
    for lane, kind, s_x, arc in sorted(found.values(), key=lambda z: z[2]):
        if any(abs(s_x - o[2]) < 1.0 and (o[0] in pred(lane) or lane in pred(o[0])) for o in out):
            continue
        out.append((lane, kind, s_x, arc))
    return out


def occluded_zones(scene: Scene, route: Route, config: SafetyConfig, horizon: float,
                   sight: Sight) -> list[ConflictZone]:
    """The conflict zones ahead and how far the ego sees along each one's approach (module docstring).

    ``horizon`` [s]: phantoms farther than ``phantom_speed * horizon`` upstream cannot reach the
    meeting point in time, so the approach is sighted that far. Occluders are the vehicle-view boxes
    at the current step (the ego's own row left out); ``sight`` says which phantom-sized boxes on the
    approach the ego's sensor sees through them.
    """
    if not callable(sight):
        raise ConfigError(f"occluded_zones needs a sight function (planners.safety.Sight, e.g. "
                          f"coplan.api.VehicleSight()), got {type(sight).__name__}")
    lanes = conflict_lanes(scene, route, config)
    if not lanes:
        return []
    reach = config.phantom_speed * horizon
    links = _LaneLinks(scene.map)
    on_route = set(route.lane_segment_indices.tolist())
    veh = scene.vehicle
    ego_xy = scene.ego_state[:2]
    ego_id = str(scene.fused.ids[scene.ego_index])
    # the ego's own vehicle-view row is not an occluder of its sensor (by tag, id, or its position)
    own = (veh.tags == Tag.AV) | (veh.ids.astype(str) == ego_id) \
        | (np.hypot(veh.states[:, -1, 0] - ego_xy[0], veh.states[:, -1, 1] - ego_xy[1]) < 0.5)
    now = veh.valid[:, -1] & ~own
    st, sizes, z = veh.states[now, -1], veh.sizes[now], veh.z[now, -1]
    occluders = box_corners(st[:, :2], st[:, AgentState.HEADING], sizes[:, 0], sizes[:, 1]) if st.shape[0] \
        else np.zeros((0, 4, 2))
    heights = z + 0.5 * sizes[:, 2]
    x = np.arange(0.0, reach + 1e-9, config.approach_step)  # sight points upstream of each meeting point [m]
    paths, points, headings = [], [], []
    for lane, _, _, arc in lanes:
        path, path_s, meet_s = _lane_path(scene, lane, arc, reach, links, on_route)
        at = meet_s - x
        points.append(np.stack([np.interp(at, path_s, path[:, 0]), np.interp(at, path_s, path[:, 1])], axis=-1))
        seg = np.clip(np.searchsorted(path_s, at, side="right") - 1, 0, path.shape[0] - 2)
        step = path[seg + 1] - path[seg]
        headings.append(np.arctan2(step[:, 1], step[:, 0]))
        paths.append((path, path_s, meet_s))
    pxy, hdg = np.concatenate(points), np.concatenate(headings)  # [Z*N,2], [Z*N]
    # one sight test for every zone's points
    corners = box_corners(pxy, hdg, PHANTOM_SIZE[0], PHANTOM_SIZE[1])
    seen = np.asarray(sight(ego_xy, corners, np.full(pxy.shape[0], PHANTOM_SIZE[2]), occluders, heights), dtype=bool)
    if seen.shape != (pxy.shape[0],):
        raise ShapeError(f"sight must return [{pxy.shape[0]}] bool (one per target box), got shape {seen.shape}")
    seen = seen.reshape(len(lanes), x.size)
    zones = []
    for (lane, kind, route_s, _), (path, path_s, meet_s), row in zip(lanes, paths, seen):
        unseen = np.flatnonzero(~row)
        zones.append(ConflictZone(lane=int(lane), kind=kind, route_s=float(route_s),
                                  unseen_from=float(x[unseen[0]]) if unseen.size else math.inf,
                                  path=path, path_s=path_s, meet_s=float(meet_s)))
    return zones


def phantom_forecast(zones: list[ConflictZone], config: SafetyConfig, steps: int, dt: float):
    """Trains of phantom cars from where each occluded zone's approach is unseen: (xy [P,1,steps,2],
    headings now [P], xy now [P,2], zone index [P])."""
    t = dt * np.arange(0, steps + 1)  # now, then the plan's steps
    reach = config.phantom_speed * steps * dt  # a phantom farther upstream does not arrive within the horizon
    xy, h0, owner = [], [], []
    for z_i, zone in enumerate(zones):
        if not zone.occluded:
            continue
        start = np.arange(zone.unseen_from, reach + config.phantom_spacing, config.phantom_spacing)  # [P]
        at = zone.meet_s - start[:, None] + config.phantom_speed * t[None, :]  # [P,steps+1] arc on the path
        xy.append(np.stack([np.interp(at, zone.path_s, zone.path[:, 0]),
                            np.interp(at, zone.path_s, zone.path[:, 1])], axis=-1))
        seg = np.clip(np.searchsorted(zone.path_s, at[:, 0], side="right") - 1, 0, zone.path.shape[0] - 2)
        d = zone.path[seg + 1] - zone.path[seg]
        h0.append(np.arctan2(d[:, 1], d[:, 0]))
        owner.append(np.full(start.size, z_i))
    if not xy:
        return np.zeros((0, 1, steps, 2)), np.zeros(0), np.zeros((0, 2)), np.zeros(0, np.int64)
    xy = np.concatenate(xy)
    return xy[:, None, 1:], np.concatenate(h0), xy[:, 0], np.concatenate(owner).astype(np.int64)


# ------------------------------------------------------------------------------ the gates
@dataclass(frozen=True)
class SafetyGates:
    """The safety layer's gates of one candidate set (``safety_gates``).

    envelope        [C] bool, the candidate passes the kinematic envelope (True when it is off)
    occlusion       [C] bool, it passes the occluded conflict zones (True when off)
    lead_ids        ids of the agents treated as leads by the envelope
    zones           ``ConflictZone`` list (empty when the occlusion is off or the infrastructure sees)
    infrastructure_clear  the zones were not checked because fresh infrastructure data covers them
    phantoms        number of phantom cars placed
    lanes           (``DrivableAreaResult`` on the route corridor, in_lane [C,F], in_junction [C,F]) of the
                    candidates, computed once with the gates and reused by every scoring pass; None: not kept
    timings         dict part -> seconds
    """

    envelope: np.ndarray
    occlusion: np.ndarray
    lead_ids: tuple[str, ...] = ()
    zones: tuple[ConflictZone, ...] = ()
    infrastructure_clear: bool = False
    phantoms: int = 0
    lanes: tuple | None = field(default=None, repr=False)
    timings: dict = field(default_factory=dict)

    @classmethod
    def passing(cls, num_candidates: int) -> "SafetyGates":
        """Every candidate passes (the layer off)."""
        return cls(envelope=np.ones(num_candidates, bool), occlusion=np.ones(num_candidates, bool))

    @property
    def num_candidates(self) -> int:
        return int(self.envelope.shape[0])

    def concat(self, other: "SafetyGates") -> "SafetyGates":
        """The gates of two candidate sets of one scene, one after the other (the scene facts of ``self``)."""
        lanes = None
        if self.lanes is not None and other.lanes is not None:
            (da, la, ja), (db, lb, jb) = self.lanes, other.lanes
            lanes = (type(da)(*(np.concatenate([getattr(da, f.name), getattr(db, f.name)])
                                for f in dataclasses.fields(da))), np.concatenate([la, lb]), np.concatenate([ja, jb]))
        return dataclasses.replace(self, envelope=np.concatenate([self.envelope, other.envelope]),
                                   occlusion=np.concatenate([self.occlusion, other.occlusion]), lanes=lanes)


def safety_gates(states: np.ndarray, scene: Scene, route: Route, config: SafetyConfig, following: FollowingConfig,
                 *, current: np.ndarray, dt: float, in_lane: np.ndarray, in_junction: np.ndarray,
                 sight: Sight | None = None) -> SafetyGates:
    """The envelope and occlusion gates of candidates [C,F,6] (module docstring).

    Args:
        states:      [C,F,6] candidate plans.
        scene, route: the scene (agents, vehicle view, infrastructure, map) and the ego's route.
        config, following: ``SafetyConfig``; ``FollowingConfig`` (the braking response).
        current:     [6] the ego's current ``PlanState`` row.
        dt:          [s] plan step.
        in_lane:     [C,F] bool, the ego's corners inside the route's lane (nuPlan's lateral rule).
        in_junction: [C,F] bool, its centre inside a junction (there a lateral contact is its fault).
        sight:       what the ego's sensor sees (``Sight``); needed when ``config.occlusion`` is on.
    """
    e = np.asarray(states, dtype=np.float64)
    c_n, f_n = e.shape[:2]
    gates = SafetyGates.passing(c_n)
    if not config.enabled or c_n == 0:
        return gates
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    steps = max(1, min(f_n, int(round(config.envelope_horizon / dt))))
    ego_size = np.asarray(scene.fused.sizes[scene.ego_index, :2], dtype=np.float64)
    # a lateral contact inside a junction is the ego's fault here (it entered the conflict)
    lane_rule = np.asarray(in_lane, bool) & ~np.asarray(in_junction, bool)
    envelope_ok, occlusion_ok = np.ones(c_n, bool), np.ones(c_n, bool)
    lead_ids: tuple[str, ...] = ()
    if config.envelope:
        xy, ids, sizes, xy0, h0, lead = envelope_forecast(scene, route, config, following, steps, dt)
        lead_ids = tuple(ids[lead].tolist())
        timings["envelope_forecast"] = time.perf_counter() - t0
        if ids.size:
            t1 = time.perf_counter()
            pred = _shared_prediction(xy, ids, dt)
            hit = collision_probability(e[:, :steps], ego_size, pred, sizes, initial_xy=xy0, initial_headings=h0,
                                        ego_in_lane=lane_rule[:, :steps]).at_fault.any(axis=(1, 2))
            rows = np.flatnonzero(hit)
            if rows.size:  # gated only when the braking response cannot avoid the envelope either
                resp = braking_response(e[rows], current, dt, following)[:, :steps]
                again = collision_probability(resp, response_size(ego_size, following), pred, sizes, initial_xy=xy0,
                                              initial_headings=h0, ego_in_lane=lane_rule[rows, :steps])
                envelope_ok[rows] = ~again.at_fault.any(axis=(1, 2))
            timings["envelope"] = time.perf_counter() - t1
    zones: list[ConflictZone] = []
    infra_clear, phantoms = False, 0
    if config.occlusion:
        t1 = time.perf_counter()
        if infrastructure_fresh(scene, config.infrastructure_max_age):
            infra_clear = True
        else:
            # phantoms follow their lane: they are checked over the whole plan, on contact (module docstring)
            zones = occluded_zones(scene, route, config, f_n * dt, sight)
            pxy, ph0, pxy0, _ = phantom_forecast(zones, config, f_n, dt)
            phantoms = pxy.shape[0]
            if phantoms:
                pred = _shared_prediction(pxy, np.array([f"phantom{i}" for i in range(phantoms)]), dt)
                hit = collision_probability(e, ego_size, pred, np.tile(np.array(PHANTOM_SIZE[:2]), (phantoms, 1)),
                                            initial_xy=pxy0, initial_headings=ph0, ego_in_lane=lane_rule)
                occlusion_ok = ~hit.at_fault.any(axis=(1, 2))
        timings["occlusion"] = time.perf_counter() - t1
    timings["total"] = time.perf_counter() - t0
    return dataclasses.replace(gates, envelope=envelope_ok, occlusion=occlusion_ok, lead_ids=lead_ids,
                               zones=tuple(zones), infrastructure_clear=infra_clear, phantoms=phantoms,
                               timings=timings)
