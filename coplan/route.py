"""The ego's route through the lane graph: a reference polyline, its Frenet frame and its events.

``ego_route(scene)`` is the first step of the planner: the candidate lattice
(:mod:`coplan.candidates`) lives in the Frenet frame of this route, and the scorer
(:mod:`planners.scoring`) reads the route's corridor, stop line and conflict points.

Construction (all choices documented here, once):

1. **Start segment.** Every lane segment within ``RouteConfig.max_lane_distance`` (5 m) of
   the ego's position is a candidate. Its cost is the distance [m] plus
   ``heading_weight`` [m/rad] times the heading disagreement between the ego and the lane
   tangent at the nearest point, plus ``turn_penalty`` [m] for turn lanes (overlapping
   junction lanes share their first metres) and ``bike_penalty`` [m] for bike lanes.
   Segments pointing more than ``max_heading_error`` away are not candidates.
   No segment within 5 m -> ``RouteError`` ("off the map"); segments near but all
   pointing the wrong way -> ``RouteError`` ("no route").
2. **Successors and lane changes.** From the start segment the route follows SUCCESSOR edges.
   * With ``goal_xy`` (one point [2], or a set of points [G,2]: any of them will do): a
     shortest path (Dijkstra on the lengths of the segments entered) from the start segment
     to one of the segments matched to a goal point: those within ``goal_radius`` of it that
     it lies inside (its lane polygon, from the lane boundaries: a goal on the ego's lane is
     matched to that lane even where a crossing lane's centreline passes nearer), or that
     are within ``goal_tie`` of the nearest segment (so that a goal on a lane is not "reached"
     on the opposing lane next to it). With ``lane_changes`` (default) the path may also
     step from a segment to a neighbour that the map names its LEFT / RIGHT lane
     (``MapData.lane_edges``: V2X-Seq's neighbour ids, CommonRoad's same-direction
     adjacency), at ``lane_change_cost`` metres on top of the length driven, where both are
     of one lane type and neither is an intersection lane. Beyond the goal the route
     continues as without one. Among nearly tied start segments (within ``start_tie`` of the
     best cost) the one with the least (length still to drive from the ego's foot on it +
     its start cost + path cost) wins.
   * **A goal the lane graph does not reach.** When no segment is matched (the goal is more
     than ``goal_radius`` from every lane: off the graph) or none of the matched ones can be
     reached, the goal is replaced by the lane point nearest to it that the ego can reach
     (of the start segments only the part ahead of the ego), with a
     ``coplan.errors.RouteWarning`` naming both points; when that point is farther than
     ``goal_projection_radius`` from the goal -> ``RouteError`` ("no route").
   * Without a goal, at a fork: the branch with ``TurnDirection.NONE`` first, then the
     smallest heading change across the branch (heading continuity); no lane change. The
     ego's ground-truth future is never consulted (it does not exist at run time); a turn
     or a lane change therefore needs ``goal_xy``.
3. **Polyline.** The segments' 21-point centrelines are concatenated (the shared joint
   point is kept once), ``RouteConfig.behind`` metres of predecessors are prepended
   (so that the rear of the ego and the agents just behind it project inside the frame),
   smoothed (below), and cut ``lookahead`` metres ahead of the ego. Where the lane graph
   ends earlier it is extended straight along its last direction, in 1 m steps;
   ``map_end_s`` says where.
   **Smoothing** (``smooth_reference``). Lane centrelines are polylines: SUMO's junction
   lanes (and turn-bay tapers) are a few straight pieces meeting at corners of 10-40 deg,
   and segment joints add kinks of their own. The curvature of such a polyline is zero on
   the pieces and a spike at every corner (0.3-0.9 1/m at a 6 m spaced 15 deg corner, in
   the Frenet frame's vertex curvature), which every candidate on the lane inherits: the
   lattice's curvature and lateral-acceleration checks then reject nearly all of them at a
   junction turn. So the concatenated centreline is resampled every
   ``RouteConfig.resample_step`` metres and each point is moved along the centreline's
   normal by an offset delta that minimises ``sum |delta|^2 + (ell/h)^4 sum |second
   difference of the points|^2`` (a discrete cubic smoothing spline, "Whittaker" form; ell
   = ``smoothing_length``, h the step), subject to ``|delta| <= max_smoothing_offset`` and
   to the ego's box staying inside the lane (``delta <= left - width/2``, ``-delta <=
   right - width/2``; an active-set solve of the box-constrained QP). Straight lines and
   constant-curvature arcs are kept exactly; a corner is rounded over about ell metres, so
   the curvature becomes continuous and is bounded by the geometry a car can drive (a
   SUMO left turn ~0.05-0.1 1/m, a 3.5 m turn-bay shift over 8 m ~0.17 1/m, instead of
   0.7). ``smoothing_length=0`` keeps the raw centreline.
4. **Corridor.** ``left_width`` / ``right_width`` [N] are the distances from each vertex to
   the lane's left / right boundary (the boundaries are resampled at the centreline's
   arc fractions by ``segment_map``), measured from the smoothed reference (the raw
   half-widths minus / plus the smoothing offset ``centre_offset``); extension vertices
   copy the last width.
   **Lane changes** (``Route.lane_change``, a ``LaneChange``). A path that changes lanes is
   cut into lanes at each change; the reference is the LAST one (the target lane), reaching
   back along predecessors beside the lane before it to ``behind`` metres behind the ego,
   so the ego starts ``LaneChange.offset`` (about one lane width) to its side. Where the
   target lane begins ahead of that (a lane added beside the ego's, or a change after a
   turn), the reference before it is the ego's lane shifted sideways to the target lane's
   first point (a parallel of the ego's lane: a "stay" candidate at constant d follows the
   ego's lane exactly; straight back along the target lane's first direction instead where
   the parallel would fold, on the inside of a bend tighter than twice the shift).
   The lanes changed from continue along successors as long as those run beside the next
   lane (a LEFT / RIGHT edge either way), and the corridor is the union of all of them
   (their boundaries projected onto the reference): it covers the ego's lane and the
   target lane up to ``LaneChange.end_s``, the target lane alone beyond. So the lattice can
   offer both "change" candidates (ending on the reference) and "stay" candidates (ending
   at ``LaneChange.offset``), and the drivable-area gate and the refiner's bounds accept
   both while the ego's lane lasts. Where the reference has no lane of its own (the part
   before the target lane begins), the corridor is the other lanes' alone (its left or
   right width is negative there: the reference lies outside it).
5. **Events.** Arc lengths are those of :attr:`Route.frenet` (0 at the first vertex).
   * ``stop_s``: the first stop line crossing the route ahead of the ego's front bumper
     (``ego_s + length/2``) whose signal is RED or YELLOW at the current step. The signal
     of a stop line is the ``TrafficLights`` row of the route lane just before the
     crossing (the approach lane, where V2X-Seq keys its signals); when that lane has no
     row, the lane just after it. A stop line with no signal row does not stop the ego.
   * ``conflict_s``: where the route enters a junction polygon or a crosswalk ahead of the
     ego's front bumper (sorted); ``junction_intervals`` / ``crosswalk_intervals`` hold
     every [enter, exit] arc-length interval along the route (a route starting inside a
     polygon starts its interval at the first vertex).

Errors are ``coplan.errors.RouteError`` (ego off the map, no lane fits, no reachable lane point
near the goal); a projected goal warns ``coplan.errors.RouteWarning``.
"""
from __future__ import annotations

import logging
import warnings
import weakref
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import dijkstra

from coplan.errors import ConfigError, RouteError, RouteWarning, ShapeError
from coplan.geometry import EPS_LENGTH, FrenetFrame, points_in_polygon, polyline_lengths, relative_heading
from coplan.types import AgentState, LaneRelation, LaneType, LightColor, MapData, PolygonType, Scene, TurnDirection

log = logging.getLogger(__name__)

__all__ = ["RouteError", "RouteWarning", "RouteConfig", "LaneChange", "Route", "ego_route", "polyline_crossings",
           "smooth_reference"]

_JOINT_TOL = 0.05  # [m] consecutive segments whose end/start points are closer than this share the joint
_EPS = 1e-9


@dataclass(frozen=True)
class RouteConfig:
    """How the ego's route is found (see the module docstring)."""

    max_lane_distance: float = 5.0  # [m] ego farther than this from every lane -> "off the map"
    heading_weight: float = 4.0  # [m/rad] cost of heading disagreement at the start segment
    max_heading_error: float = np.pi / 2  # [rad] start segments pointing farther away are not candidates
    turn_penalty: float = 0.5  # [m] start-cost penalty of turn lanes (prefer TurnDirection.NONE)
    bike_penalty: float = 5.0  # [m] start-cost penalty of bike lanes
    start_tie: float = 1.0  # [m] start segments within this cost of the best are tried against the goal
    goal_radius: float = 5.0  # [m] a segment this close to goal_xy can reach the goal (none: off the graph) ...
    goal_tie: float = 1.0  # [m] ... if the goal is inside its lane, or it is within this of the nearest segment
    # [m] a goal off the graph (or unreachable) goes to the nearest reachable lane point within this (else RouteError)
    goal_projection_radius: float = 50.0
    lane_changes: bool = True  # a route to a goal may change to the left / right neighbour lanes the map allows
    lane_change_cost: float = 20.0  # [m] path cost of one lane change, on top of the length driven
    behind: float = 10.0  # [m] of predecessor lane prepended behind the start segment
    extension_step: float = 1.0  # [m] vertex spacing of the straight extension past the map's end
    # smoothing of the reference (module docstring, step 3)
    resample_step: float = 0.5  # [m] vertex spacing of the smoothed reference
    smoothing_length: float = 3.0  # [m] ell: corners are rounded over about this length; 0 keeps the raw centreline
    max_smoothing_offset: float = 0.5  # [m] the smoothed reference stays this close to the lane centreline

    def __post_init__(self):
        for name in ("max_lane_distance", "heading_weight", "goal_radius", "extension_step", "resample_step",
                     "goal_projection_radius"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"RouteConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("turn_penalty", "bike_penalty", "start_tie", "behind", "goal_tie", "smoothing_length",
                     "max_smoothing_offset", "lane_change_cost"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"RouteConfig.{name} must be >= 0, got {getattr(self, name)!r}")


@dataclass(frozen=True, eq=False)
class LaneChange:
    """How a route changes lanes (``Route.lane_change``; module docstring, step 4).

    The route's reference follows the lane it changes TO (the target lane) from beside the ego
    on; the ego is still in its own lane, ``offset`` metres to the side, and the corridor covers
    both lanes as far as the ego's lane runs beside the target lane (``end_s``).

    Fields:
        lanes            signed number of lanes from the ego's lane to the reference lane: +1 one
                         lane to the left, -2 two lanes to the right
        offset           [m] d of the ego's lane centre on the route at the ego (about -3.5 for a
                         change one 3.5 m lane to the left): where "stay" candidates end
        end_s            [m] route arc length where the ego's lane stops running beside the
                         route (the change must be over by then: beyond it the corridor is the
                         target lane's)
        lane_ids         HD-map lane ids of the ego's lane, in order
        segment_indices  [K] int64 its map lane segments
    """

    lanes: int
    offset: float
    end_s: float
    lane_ids: tuple[str, ...]
    segment_indices: np.ndarray


@dataclass(frozen=True, eq=False)
class Route:
    """The ego's route (global frame); arc lengths s [m] are those of ``frenet``.

    Fields:
        polyline              [N,2] float64 reference polyline [m] (lane centrelines)
        frenet                FrenetFrame of ``polyline``
        lane_segment_indices  [M] int64 map lane segments along the route, in order
        lane_segment_s        [M,2] float64 [s_start, s_end] of each of them on the route
        left_width            [N] float64 [m] distance from each vertex to the lane's left boundary
        right_width           [N] float64 [m] distance to the right boundary
        stop_s                float | None  [m] first stop line ahead whose signal is RED/YELLOW now
        stop_color            LightColor | None  colour of that signal
        conflict_s            [K] float64 [m] junction / crosswalk entries ahead of the ego's front
        junction_intervals    [J,2] float64 [m] [enter, exit] of each junction polygon along the route
        crosswalk_intervals   [Q,2] float64 [m] [enter, exit] of each crosswalk along the route
        ego_s, ego_d          [m] the ego's Frenet coordinates at the current step
        ego_length, ego_width [m] the ego's box
        map_end_s             [m] arc length where the lane graph ends (the rest is a straight extension)
        lane_ids              M str, HD-map lane id of each of ``lane_segment_indices``
        centre_offset         [N] float64 [m] signed offset (left > 0) of each vertex from the lane
                              centreline it smooths (0 on the straight extension; None: not recorded)
        lane_change           LaneChange, or None when the route stays in the ego's lane
                              (``lane_segment_indices`` / ``lane_ids`` are then the target lane's)
    """

    polyline: np.ndarray
    frenet: FrenetFrame
    lane_segment_indices: np.ndarray
    lane_segment_s: np.ndarray
    left_width: np.ndarray
    right_width: np.ndarray
    stop_s: float | None
    stop_color: LightColor | None
    conflict_s: np.ndarray
    junction_intervals: np.ndarray
    crosswalk_intervals: np.ndarray
    ego_s: float
    ego_d: float
    ego_length: float
    ego_width: float
    map_end_s: float
    lane_ids: tuple[str, ...] = field(default=())
    centre_offset: np.ndarray | None = None
    lane_change: LaneChange | None = None

    @property
    def length(self) -> float:
        """[m] arc length of the polyline."""
        return self.frenet.length

    @property
    def s(self) -> np.ndarray:
        """[N] arc length [m] at the polyline vertices (the FrenetFrame's; consecutive duplicates never occur)."""
        return self.frenet.s

    def width_at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Left and right half-widths [m] at arc lengths s [...] (linear; constant beyond the ends)."""
        s = np.asarray(s, dtype=np.float64)
        return np.interp(s, self.s, self.left_width), np.interp(s, self.s, self.right_width)

    def in_junction(self, s: np.ndarray) -> np.ndarray:
        """[...] bool: arc length s lies inside a junction polygon along the route."""
        return _in_intervals(np.asarray(s, dtype=np.float64), self.junction_intervals)


# ----------------------------------------------------------------------------- helpers
def _in_intervals(s: np.ndarray, intervals: np.ndarray) -> np.ndarray:
    if intervals.shape[0] == 0:
        return np.zeros(s.shape, dtype=bool)
    return ((s[..., None] >= intervals[:, 0]) & (s[..., None] <= intervals[:, 1])).any(axis=-1)


def _nearest_on_segments(point: np.ndarray, lanes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance [L] from one point to each lane polyline [L,W,2] and the tangent heading there [L]."""
    a = lanes[:, :-1] - point  # [L,S,2] (relative to the point: keeps UTM magnitudes out)
    ab = lanes[:, 1:] - lanes[:, :-1]
    ab2 = np.einsum("lsk,lsk->ls", ab, ab)
    t = np.clip(np.where(ab2 > _EPS, -np.einsum("lsk,lsk->ls", a, ab) / np.where(ab2 > _EPS, ab2, 1.0), 0.0), 0.0, 1.0)
    foot = a + t[..., None] * ab
    dist = np.hypot(foot[..., 0], foot[..., 1])
    dist = np.where(ab2 > _EPS, dist, np.inf)
    best = np.argmin(dist, axis=1)
    rows = np.arange(lanes.shape[0])
    heading = np.arctan2(ab[rows, best, 1], ab[rows, best, 0])
    return dist[rows, best], heading


def _arc_position(point: np.ndarray, seg: np.ndarray) -> float:
    """Arc length [m] along one lane polyline [W,2] of the point's foot on it (clamped to the polyline)."""
    a = seg[:-1] - point
    ab = np.diff(seg, axis=0)
    ab2 = np.einsum("sk,sk->s", ab, ab)
    t = np.clip(-np.einsum("sk,sk->s", a, ab) / np.where(ab2 > _EPS, ab2, 1.0), 0.0, 1.0)
    foot = a + t[:, None] * ab
    best = int(np.argmin(np.where(ab2 > _EPS, np.hypot(foot[:, 0], foot[:, 1]), np.inf)))
    return float(polyline_lengths(seg)[best] + t[best] * np.sqrt(ab2[best]))


def _segment_heading(seg: np.ndarray, end: bool) -> float:
    d = seg[-1] - seg[-2] if end else seg[1] - seg[0]
    return float(np.arctan2(d[1], d[0]))


def _segment_lengths(lanes: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(lanes, axis=1), axis=-1).sum(axis=1)


def polyline_crossings(route: np.ndarray, route_s: np.ndarray, others: np.ndarray) -> list[np.ndarray]:
    """Arc lengths [m] where each polyline of ``others`` [P,M,2] crosses ``route`` [N,2].

    One vectorised segment-segment intersection over all [N-1] x [P*(M-1)] pairs; returns
    P sorted arrays (a crossing exactly at a route vertex is reported once). Zero-length
    edges (padding) never cross.
    """
    n_p, n_m = others.shape[:2]
    if n_p == 0:
        return []
    ref = route[0]
    # only route segments whose bounding box meets some polyline's can cross it (1 mm slack)
    seg_lo, seg_hi = np.minimum(route[:-1], route[1:]), np.maximum(route[:-1], route[1:])  # [S,2]
    lo, hi = others.min(axis=1) - 1e-3, others.max(axis=1) + 1e-3  # [P,2]
    rows = np.flatnonzero(((seg_lo[:, None] <= hi[None]) & (seg_hi[:, None] >= lo[None])).all(-1).any(-1))
    p = route[rows] - ref
    r = route[rows + 1] - route[rows]  # [S',2]
    q = (others[:, :-1] - ref).reshape(-1, 2)  # [P*E,2]
    e = np.diff(others, axis=1).reshape(-1, 2)
    denom = r[:, None, 0] * e[None, :, 1] - r[:, None, 1] * e[None, :, 0]  # [S,PE]
    qp = q[None] - p[:, None]
    ok = np.abs(denom) > 1e-12
    safe = np.where(ok, denom, 1.0)
    t = (qp[..., 0] * e[None, :, 1] - qp[..., 1] * e[None, :, 0]) / safe  # along the route segment
    u = (qp[..., 0] * r[:, None, 1] - qp[..., 1] * r[:, None, 0]) / safe  # along the other edge
    tol = 1e-9
    hit = ok & (t >= -tol) & (t <= 1 + tol) & (u >= -tol) & (u <= 1 + tol)
    ri, ei = np.nonzero(hit)
    si = rows[ri]
    s_all = route_s[si] + np.clip(t[ri, ei], 0.0, 1.0) * (route_s[si + 1] - route_s[si])
    owner = ei // (n_m - 1)
    out = []
    for k in range(n_p):
        s = np.sort(s_all[owner == k])
        if s.size > 1:
            s = s[np.concatenate([[True], np.diff(s) > 1e-6])]
        out.append(s)
    return out


def _intervals_inside(route: np.ndarray, route_s: np.ndarray, polygon: np.ndarray, cuts: np.ndarray) -> np.ndarray:
    """[J,2] arc-length intervals [m] of the route inside a closed polygon [W,2], given its crossings."""
    bounds = np.concatenate([[route_s[0]], cuts, [route_s[-1]]])
    mids = 0.5 * (bounds[:-1] + bounds[1:])
    mid_xy = np.stack([np.interp(mids, route_s, route[:, 0]), np.interp(mids, route_s, route[:, 1])], axis=-1)
    inside = points_in_polygon(mid_xy, polygon)
    out: list[list[float]] = []
    for k in np.flatnonzero(inside):
        if out and abs(out[-1][1] - bounds[k]) < 1e-9:
            out[-1][1] = bounds[k + 1]
        else:
            out.append([bounds[k], bounds[k + 1]])
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def smooth_reference(points: np.ndarray, left: np.ndarray, right: np.ndarray, *, half_width: float = 0.0,
                     step: float = 0.5, length: float = 3.0, max_offset: float = 0.5,
                     max_iterations: int = 40) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A smoothed, evenly resampled copy of a centreline polyline and its corridor (module docstring, step 3).

    Args:
        points:     [N,2] centreline [m] (consecutive duplicates allowed).
        left, right: [N] half-widths [m] from each vertex to the lane's left / right boundary.
        half_width: [m] half the ego's width: the ego centred on the smoothed reference keeps
                    its box inside the lane (where the lane is wide enough).
        step:       [m] spacing of the output vertices (the last piece may be shorter).
        length:     [m] smoothing length ell (> 0; corners are rounded over about ell).
        max_offset: [m] largest move of a point along the centreline's normal.
        max_iterations: active-set iterations of the bound-constrained solve.
    Returns:
        (points [M,2], left [M], right [M], raw_s [M], offset [M]): the smoothed vertices, the
        half-widths measured from them, each vertex's arc length on the INPUT polyline [m]
        (increasing; maps input arc lengths onto the output) and its signed normal offset
        (left > 0) from the input polyline [m], |offset| <= max_offset.

    The offsets delta [M] minimise ``|delta|^2 + (length/h)^4 |D2 (r + delta n)|^2`` (r the
    resampled centreline, n its normals, D2 second differences, h the step) subject to
    ``lo <= delta <= hi`` with ``hi = clip(left - half_width, max_offset / 4, max_offset)`` and
    ``-lo = clip(right - half_width, max_offset / 4, max_offset)``: one sparse SPD solve when no bound is
    active, a few more (primal active set: violators fixed at their bound, bound points whose
    gradient points inwards released) when one is; the result is clipped to the bounds.
    """
    pts = np.asarray(points, dtype=np.float64)
    raw = polyline_lengths(pts)
    total = float(raw[-1])
    n = int(np.ceil(total / step - 1e-9)) + 1
    if n < 5 or not length > 0:
        keep = np.concatenate([[True], np.diff(raw) > 1e-9])
        return pts[keep].copy(), np.asarray(left, np.float64)[keep], np.asarray(right, np.float64)[keep], \
            raw[keep], np.zeros(int(keep.sum()))
    u = np.linspace(0.0, total, n)
    h = total / (n - 1)
    frame = FrenetFrame(pts)
    origin = pts[0]
    ref, theta = frame.to_cartesian(u, np.zeros(n))
    ref = ref - origin  # keeps UTM magnitudes out of the normal equations
    normal = np.stack([-np.sin(theta), np.cos(theta)], axis=-1)
    left_u = np.interp(u, raw, np.asarray(left, np.float64))
    right_u = np.interp(u, raw, np.asarray(right, np.float64))
    # a lane narrower than the ego (or without boundaries) still gets a quarter of the freedom
    hi = np.clip(left_u - half_width, 0.25 * max_offset, max_offset)
    lo = -np.clip(right_u - half_width, 0.25 * max_offset, max_offset)
    # second differences of p = ref + delta * normal: D2 p = c + (Dx delta, Dy delta)
    m = n - 2
    rows = np.repeat(np.arange(m), 3)
    cols = (np.arange(m)[:, None] + np.arange(3)[None, :]).ravel()
    coef = np.tile([1.0, -2.0, 1.0], m)
    dx = sp.csr_matrix((coef * normal[cols, 0], (rows, cols)), shape=(m, n))
    dy = sp.csr_matrix((coef * normal[cols, 1], (rows, cols)), shape=(m, n))
    c = ref[:-2] - 2.0 * ref[1:-1] + ref[2:]
    lam = (length / h) ** 4
    hess = (lam * (dx.T @ dx + dy.T @ dy) + sp.identity(n)).tocsc()
    rhs = -lam * (dx.T @ c[:, 0] + dy.T @ c[:, 1])
    fixed = np.zeros(n, dtype=bool)
    value = np.zeros(n)
    delta = np.zeros(n)
    tol = 1e-9
    for _ in range(max(int(max_iterations), 1)):
        free = ~fixed
        delta = value.copy()
        if free.any():
            sub = hess[free][:, free]
            b = rhs[free] - (hess[free][:, fixed] @ value[fixed] if fixed.any() else 0.0)
            delta[free] = spla.spsolve(sub.tocsc(), b)
        out = free & ((delta > hi + tol) | (delta < lo - tol))
        if out.any():
            fixed |= out
            value[out] = np.clip(delta[out], lo[out], hi[out])
            continue
        grad = hess @ delta - rhs
        release = fixed & (((value >= hi - tol) & (grad > tol)) | ((value <= lo + tol) & (grad < -tol)))
        if not release.any():
            break
        fixed &= ~release
    delta = np.clip(delta, lo, hi)
    out_pts = ref + delta[:, None] * normal + origin
    keep = np.concatenate([[True], np.hypot(*np.diff(out_pts, axis=0).T) > 1e-9])
    return (out_pts[keep], np.maximum(left_u - delta, 0.0)[keep], np.maximum(right_u + delta, 0.0)[keep], u[keep],
            delta[keep])


class _LaneGraph:
    """Successor / predecessor lists of a MapData's lane segments, its lane changes, and the
    successor edges as a sparse graph for ``scipy.sparse.csgraph`` (an edge a -> b weighs the
    length of b [m]).

    ``left[a]`` / ``right[a]``: the segments the map names as a's left / right neighbour
    (``LaneRelation.LEFT`` / ``RIGHT`` edges, as given: a map that names b the left neighbour of a
    but not a the right neighbour of b permits the change from a to b only), where a change
    is allowed: both segments are of one lane type and neither is an intersection lane.
    ``lateral[a]``: every segment beside a in either direction (for "runs alongside").
    """

    def __init__(self, map_data: MapData, lengths: np.ndarray):
        n = map_data.num_lanes
        self.lengths = lengths
        # [L,W] half-widths [m] from each centreline point to the left / right boundary (goal matching)
        self.half_left = np.linalg.norm(map_data.lane_left - map_data.lane_segments, axis=-1)
        self.half_right = np.linalg.norm(map_data.lane_right - map_data.lane_segments, axis=-1)
        self.succ: list[list[int]] = [[] for _ in range(n)]
        self.pred: list[list[int]] = [[] for _ in range(n)]
        self.left: list[list[int]] = [[] for _ in range(n)]
        self.right: list[list[int]] = [[] for _ in range(n)]
        self.lateral: list[set[int]] = [set() for _ in range(n)]
        changeable = ~np.asarray(map_data.is_intersection, dtype=bool)
        for (a, b), rel in zip(map_data.lane_edges.tolist(), map_data.lane_edge_type.tolist()):
            if rel == LaneRelation.SUCCESSOR:
                if b not in self.succ[a]:
                    self.succ[a].append(b)
                if a not in self.pred[b]:
                    self.pred[b].append(a)
            elif rel == LaneRelation.PREDECESSOR:
                if b not in self.pred[a]:
                    self.pred[a].append(b)
                if a not in self.succ[b]:
                    self.succ[b].append(a)
            elif rel in (LaneRelation.LEFT, LaneRelation.RIGHT) and a != b:
                self.lateral[a].add(b)
                self.lateral[b].add(a)
                side = self.left if rel == LaneRelation.LEFT else self.right
                if changeable[a] and changeable[b] and map_data.lane_type[a] == map_data.lane_type[b] \
                        and b not in side[a]:
                    side[a].append(b)
        rows = np.array([a for a in range(n) for _ in self.succ[a]], dtype=np.int64)
        cols = np.array([b for a in range(n) for b in self.succ[a]], dtype=np.int64)
        # csgraph reads a stored zero as "no edge": a degenerate segment still costs a hair
        self.successor_graph = sp.csr_matrix((np.maximum(lengths[cols], 1e-9), (rows, cols)), shape=(n, n))
        self._with_changes: dict[float, sp.csr_matrix] = {}

    def route_graph(self, change_cost: float | None) -> sp.csr_matrix:
        """The successor graph, plus (``change_cost`` not None) an edge a -> b for every allowed lane
        change, weighing the length of b plus ``change_cost`` [m] (cached per cost)."""
        if change_cost is None:
            return self.successor_graph
        hit = self._with_changes.get(change_cost)
        if hit is None:
            n = len(self.succ)
            weight: dict[tuple[int, int], float] = {}
            for a in range(n):
                for b in self.succ[a]:
                    weight[(a, b)] = max(float(self.lengths[b]), 1e-9)
                for b in self.left[a] + self.right[a]:
                    # a pair that is both successor and neighbour keeps the cheaper (successor) edge
                    weight.setdefault((a, b), max(float(self.lengths[b]) + change_cost, 1e-9))
            keys = np.array(list(weight), dtype=np.int64).reshape(-1, 2)
            hit = sp.csr_matrix((np.fromiter(weight.values(), float, len(weight)), (keys[:, 0], keys[:, 1])),
                                shape=(n, n))
            self._with_changes[change_cost] = hit
        return hit

    def side(self, a: int, b: int) -> int:
        """How the route steps from a to b: 0 successor, +1 a change to the left, -1 to the right."""
        if b in self.succ[a]:
            return 0
        if b in self.left[a]:
            return 1
        if b in self.right[a]:
            return -1
        raise RouteError(f"internal: lane segments {a} and {b} are not linked")  # pragma: no cover


# The lane graph and segment lengths of the last few maps: a planner calls ego_route on the same
# (cropped) map at every step. Keyed by id() and checked with a weak reference (a reused id of a
# dead map never hits).
_GRAPH_CACHE: dict[int, tuple["weakref.ref[MapData]", _LaneGraph, np.ndarray]] = {}
_GRAPH_CACHE_SIZE = 8


def _lane_graph(map_data: MapData) -> tuple[_LaneGraph, np.ndarray]:
    """(successor / predecessor / neighbour lists, segment lengths [L] [m]) of ``map_data``, cached per map object."""
    hit = _GRAPH_CACHE.get(id(map_data))
    if hit is not None and hit[0]() is map_data:
        return hit[1], hit[2]
    lengths = _segment_lengths(map_data.lane_segments)
    entry = (weakref.ref(map_data), _LaneGraph(map_data, lengths), lengths)
    if len(_GRAPH_CACHE) >= _GRAPH_CACHE_SIZE:
        _GRAPH_CACHE.pop(next(iter(_GRAPH_CACHE)))
    _GRAPH_CACHE[id(map_data)] = entry
    return entry[1], entry[2]


def _branch_key(map_data: MapData, current: int, nxt: int, forward: bool) -> tuple[int, float]:
    """Fork preference: TurnDirection.NONE first, then the smallest heading change (continuity)."""
    lanes = map_data.lane_segments
    if forward:
        turn = relative_heading(_segment_heading(lanes[nxt], end=True), _segment_heading(lanes[current], end=True))
    else:
        turn = relative_heading(_segment_heading(lanes[current], end=False), _segment_heading(lanes[nxt], end=False))
    return (int(map_data.turn_direction[nxt] != TurnDirection.NONE), abs(float(turn)))


def _signal_color(scene: Scene, lane_id: str) -> LightColor | None:
    lights = scene.traffic_lights
    rows = np.flatnonzero(lights.lane_ids == lane_id)
    if rows.size == 0 or lights.colors.shape[1] == 0:
        return None
    colors = lights.colors[rows, -1]
    known = colors[colors != LightColor.UNKNOWN]
    if known.size == 0:
        return LightColor.UNKNOWN
    # Several rows for one lane: the most restrictive colour wins (RED < YELLOW < GREEN in the enum).
    return LightColor(int(known.min()))


# ------------------------------------------------------------------------------ goals
def _goal_points(goal_xy) -> np.ndarray:
    """[G,2] goal points [m] from ``goal_xy`` [2] or [G,2] (ShapeError otherwise)."""
    goal = np.asarray(goal_xy, dtype=np.float64)
    if goal.shape == (2,):
        goal = goal[None]
    if goal.ndim != 2 or goal.shape[1] != 2 or goal.shape[0] < 1 or not np.all(np.isfinite(goal)):
        raise ShapeError(f"goal_xy must be 2 finite numbers [m] (or [G,2] for a set of goals), got shape "
                         f"{goal.shape}: {np.ravel(goal)[:6].tolist()}")
    return goal


def _goal_fit(point: np.ndarray, map_data: MapData, graph: _LaneGraph) -> tuple[np.ndarray, np.ndarray]:
    """Distance [L] [m] from a point to each lane centreline, and [L] bool: the point lies inside the lane
    (its foot is on the centreline, not past an end, and it is no farther than the lane's half-width on
    that side, from ``lane_left`` / ``lane_right``)."""
    lanes = map_data.lane_segments
    a = lanes[:, :-1] - point  # [L,S,2] (relative to the point: keeps UTM magnitudes out)
    ab = np.diff(lanes, axis=1)
    ab2 = np.einsum("lsk,lsk->ls", ab, ab)
    raw = np.where(ab2 > _EPS, -np.einsum("lsk,lsk->ls", a, ab) / np.where(ab2 > _EPS, ab2, 1.0), 0.0)
    t = np.clip(raw, 0.0, 1.0)
    foot = a + t[..., None] * ab  # foot - point
    dist = np.where(ab2 > _EPS, np.hypot(foot[..., 0], foot[..., 1]), np.inf)
    best = np.argmin(dist, axis=1)
    rows = np.arange(lanes.shape[0])
    tb, fb, abb = t[rows, best], foot[rows, best], ab[rows, best]
    left_side = abb[:, 0] * -fb[:, 1] - abb[:, 1] * -fb[:, 0] > 0.0
    side = np.where(left_side[:, None], graph.half_left, graph.half_right)  # [L,W]
    half = side[rows, best] * (1.0 - tb) + side[rows, best + 1] * tb
    past_end = ((best == 0) & (raw[rows, best] < 0.0)) | ((best == ab.shape[1] - 1) & (raw[rows, best] > 1.0))
    d = dist[rows, best]
    return d, (d <= half + 1e-9) & ~past_end


def _nearest_ahead(point: np.ndarray, seg: np.ndarray, s_from: float) -> tuple[float, np.ndarray]:
    """(distance [m], point [2]) of the point of polyline ``seg`` [W,2], at arc length s_from or beyond,
    nearest to ``point`` (its Frenet foot, clamped to [s_from, the end])."""
    frame = FrenetFrame(seg)
    s = float(np.clip(frame.project(point)[0], min(s_from, frame.length), frame.length))
    foot = frame.point_at(np.array(s))
    return float(np.linalg.norm(point - foot)), foot


def _goal_path(scene: Scene, graph: _LaneGraph, seg_len: np.ndarray, xy: np.ndarray, order: np.ndarray,
               cost: np.ndarray, goals: np.ndarray, config: RouteConfig) -> tuple[list[int], list[int]]:
    """The segment path to the goal(s) and how it steps (0 successor, +1 / -1 a change left / right).

    Module docstring, step 2. Warns ``RouteWarning`` and routes to the nearest reachable lane point
    when no lane matched to a goal can be reached; RouteError when none comes within
    ``config.goal_projection_radius``.
    """
    m = scene.map
    starts = order[: int(np.sum(cost <= cost[order[0]] + config.start_tie))]
    weights = graph.route_graph(config.lane_change_cost if config.lane_changes else None)
    dist, pred = dijkstra(weights, directed=True, indices=starts, return_predecessors=True)  # [S,L]
    dist = dist.reshape(starts.size, -1)
    pred = pred.reshape(starts.size, -1)
    # the length still to drive: from the ego's foot on the start segment (not the whole start
    # segment: overlapping junction lanes of other movements end where the ego's does, and a
    # short turn lane the ego is merely near the end of must not win for being short), plus
    # the start cost, so that a tie goes to the lane that fits the ego's pose best
    foot = np.array([_arc_position(xy, m.lane_segments[s]) for s in starts])
    start_key = seg_len[starts] - foot + cost[starts]
    fits = [_goal_fit(g, m, graph) for g in goals]
    matched: set[int] = set()
    for gd, inside in fits:
        # a goal inside a lane matches it (the ego's own lane next to a crossing one); otherwise the
        # lanes within goal_tie of the nearest (not the opposing lane 3.5 m away)
        matched |= set(np.flatnonzero((gd <= config.goal_radius)
                                      & (inside | (gd <= gd.min() + config.goal_tie))).tolist())
    targets = np.array(sorted(matched), dtype=np.int64)
    if targets.size == 0 or not np.isfinite(dist[:, targets]).any():
        targets = np.array([_project_goal(scene, goals, fits, targets, dist, starts, foot, config)], dtype=np.int64)
    total = start_key[:, None] + dist[:, targets]
    i, k = np.unravel_index(int(np.argmin(total)), total.shape)
    start, path = int(starts[i]), [int(targets[k])]
    while path[-1] != start:
        path.append(int(pred[i, path[-1]]))
    path.reverse()
    return path, [0] + [graph.side(a, b) for a, b in zip(path[:-1], path[1:])]


def _project_goal(scene: Scene, goals: np.ndarray, fits, matched: np.ndarray, dist: np.ndarray, starts: np.ndarray,
                  foot: np.ndarray, config: RouteConfig) -> int:
    """The segment holding the lane point nearest the goal(s) that the ego can reach (warns RouteWarning)."""
    m = scene.map
    reachable = np.isfinite(dist).any(axis=0)
    best_d, best_seg, best_goal, best_pt = np.inf, -1, 0, None
    for g, (gd, _) in enumerate(fits):
        d = np.where(reachable, gd, np.inf)
        ahead = {}
        for s, f in zip(starts.tolist(), foot.tolist()):  # of a start segment, only the part ahead of the ego
            ahead[s] = _nearest_ahead(goals[g], m.lane_segments[s], f)
            d[s] = ahead[s][0]
        j = int(np.argmin(d))
        if d[j] < best_d:
            if j in ahead:
                pt = ahead[j][1]
            else:
                pt = _nearest_ahead(goals[g], m.lane_segments[j], 0.0)[1]
            best_d, best_seg, best_goal, best_pt = float(d[j]), j, g, pt
    goal = goals[best_goal]
    nearest = float(min(f[0].min() for f in fits))
    what = f"goal ({goal[0]:.2f}, {goal[1]:.2f})" if len(goals) == 1 else \
        f"none of the {len(goals)} goals (nearest ({goal[0]:.2f}, {goal[1]:.2f}))"
    if matched.size == 0:
        reason = (f"{what} is {nearest:.1f} m from the nearest lane (off the lane graph: more than "
                  f"RouteConfig.goal_radius = {config.goal_radius:g} m)")
    else:
        lanes = sorted({str(m.lane_ids[t]) for t in matched.tolist()})
        reason = (f"{what} lies on lane(s) {', '.join(lanes)}, which cannot be reached along the lane graph "
                  f"from lane segment {int(starts[0])} ({m.lane_ids[starts[0]]})")
    if not best_d <= config.goal_projection_radius:
        raise RouteError(f"scene {scene.scene_id}: no route: {reason}, and no lane point the ego can reach is "
                         f"within RouteConfig.goal_projection_radius = {config.goal_projection_radius:g} m of it "
                         f"(the nearest is {best_d:.1f} m away)")
    warnings.warn(RouteWarning(
        f"scene {scene.scene_id}: {reason}; routing to the nearest lane point the ego can reach instead: "
        f"({best_pt[0]:.2f}, {best_pt[1]:.2f}) on lane {m.lane_ids[best_seg]}, {best_d:.1f} m from the goal"),
        stacklevel=4)
    return best_seg


# ---------------------------------------------------------------------- lane chains
def _prepend(graph: _LaneGraph, m: MapData, chain: list[int], visited: set[int], need: float,
             beside: set[int] | None = None) -> tuple[list[int], float]:
    """``chain`` with predecessors prepended until ``need`` metres are covered or none is left, and the
    metres covered. Without ``beside``: the predecessor by ``_branch_key``; with it, only predecessors
    that run beside a segment of ``beside`` (a LEFT / RIGHT edge either way)."""
    out: list[int] = []
    covered = 0.0
    first = chain[0]
    while covered < need:
        pred = [p for p in graph.pred[first] if p not in visited and (beside is None or graph.lateral[p] & beside)]
        if not pred:
            break
        first = min(pred, key=lambda p: _branch_key(m, first, p, forward=False))
        out.append(first)
        visited.add(first)
        covered += float(graph.lengths[first])
    return out[::-1] + chain, covered


def _extend_beside(graph: _LaneGraph, m: MapData, chain: list[int], visited: set[int], beside: set[int]) -> list[int]:
    """``chain`` continued along successors as long as one runs beside a segment of ``beside``."""
    chain = list(chain)
    while True:
        nxt = [s for s in graph.succ[chain[-1]] if s not in visited and graph.lateral[s] & beside]
        if not nxt:
            return chain
        pick = min(nxt, key=lambda s: _branch_key(m, chain[-1], s, forward=True))
        chain.append(pick)
        visited.add(pick)


def _reference_before(m: MapData, graph: _LaneGraph, ego_lane: list[int], first: int, xy: np.ndarray,
                      config: RouteConfig) -> np.ndarray | None:
    """[P,2] the reference before its lane begins (a lane change whose target lane begins ahead of
    ``behind`` metres behind the ego), or None when it reaches back far enough.

    The ego's lane offset sideways to the target lane's first point (a parallel of the ego's lane,
    so that a "stay" candidate at constant d follows it exactly, through a turn as well), every
    ``extension_step`` metres from ``behind`` metres behind the ego; where that parallel would fold
    (the inner side of a bend tighter than twice the offset) the target lane's first direction,
    straight back, instead.
    """
    centre = _chain_polylines(m, graph, ego_lane)[0]
    own = FrenetFrame(centre)
    start_xy = m.lane_segments[first, 0]
    (s_first, d_first), s_ego = (float(v) for v in own.project(start_xy)), float(own.project(xy)[0])
    s0 = s_ego - config.behind
    if s_first - s0 <= config.extension_step:
        return None
    s = np.arange(s0, s_first - 0.5 * config.extension_step, config.extension_step)
    if np.all(d_first * own.curvature_at(s) < 0.5):
        return own.to_cartesian(s, np.full(s.size, d_first))[0]
    c0 = m.lane_segments[first]
    direction = (c0[1] - c0[0]) / max(float(np.linalg.norm(c0[1] - c0[0])), _EPS)
    return start_xy - (s_first - s)[:, None] * direction


def _chain_polylines(m: MapData, graph: _LaneGraph, chain: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centreline [P,2] of a chain of segments (a shared joint point kept once) and the half-widths [P] [m]
    to its left and right boundary at each of its points."""
    pts, left, right = [], [], []
    for seg in chain:
        c = m.lane_segments[seg]
        first = 1 if pts and np.linalg.norm(pts[-1][-1] - c[0]) < _JOINT_TOL else 0
        pts.append(c[first:])
        left.append(graph.half_left[seg, first:])
        right.append(graph.half_right[seg, first:])
    return np.concatenate(pts), np.concatenate(left), np.concatenate(right)


def _beside_extent(frame: FrenetFrame, m: MapData, graph: _LaneGraph, chain: list[int]):
    """A lane chain beside the reference, at the reference's vertices [N]: (covered bool: the chain is
    there; left, right: d [m] of its left / right boundary; centre: d of its centreline).

    The reference vertices are projected onto the chain's centreline (not the chain onto the
    reference: N points against the chain's ~P segments, instead of 3 P points against N);
    lanes that run beside each other are parallel, so the chain's lateral offsets carry over
    with their sign flipped.
    """
    centre, half_left, half_right = _chain_polylines(m, graph, chain)
    own = FrenetFrame(centre)
    # only the vertices near the chain can be beside it (the rest need no projection)
    reach = float(max(half_left.max(), half_right.max())) + 10.0
    near = np.all((frame.points >= centre.min(axis=0) - reach) & (frame.points <= centre.max(axis=0) + reach), axis=1)
    s, d = np.full(frame.points.shape[0], -np.inf), np.zeros(frame.points.shape[0])
    if near.any():
        s[near], d[near] = own.project(frame.points[near])
    covered = (s >= 0.0) & (s <= own.length)
    cum = polyline_lengths(centre)
    return covered, np.interp(s, cum, half_left) - d, -np.interp(s, cum, half_right) - d, -d


# -------------------------------------------------------------------------------- main
def ego_route(scene: Scene, *, goal_xy: np.ndarray | None = None, lookahead: float = 100.0,
              config: RouteConfig = RouteConfig()) -> Route:
    """The ego's route through ``scene.map``'s lane graph, ``lookahead`` metres ahead of it.

    Args:
        scene:     the scene; its ego (``scene.ego_state``, ``scene.fused.sizes[ego_index]``),
                   map and traffic lights (current step) are used, never its future.
        goal_xy:   [2] optional global goal position [m], or [G,2] a set of goal points (e.g. one per
                   goal lanelet of a CommonRoad goal region): the route goes to the one it reaches
                   at least cost. Forks, and lane changes, are taken toward it. A goal off the lane
                   graph, or on lanes the ego cannot reach, is replaced by the nearest lane point the
                   ego can reach (``RouteWarning``; module docstring, step 2).
        lookahead: [m] route length ahead of the ego (> 0).
        config:    ``RouteConfig``.
    Returns:
        ``Route``; ``Route.lane_change`` says whether (and how) it changes lanes.
    Raises:
        RouteError: the ego is farther than ``config.max_lane_distance`` from every lane
            ("off the map"), no nearby lane points the ego's way, or no lane point the ego can
            reach is within ``config.goal_projection_radius`` of ``goal_xy`` ("no route").
    Warns:
        RouteWarning: ``goal_xy`` is off the lane graph or unreachable and was projected.

    Example:
        >>> route = ego_route(scene)
        >>> s, d = route.frenet.project(scene.ego_state[:2])   # == route.ego_s, route.ego_d
        >>> route.stop_s                                        # None unless a red light is ahead
        >>> ego_route(scene, goal_xy=goal).lane_change          # LaneChange(lanes=1, ...) if the goal is a lane left
    """
    if not (np.isfinite(lookahead) and lookahead > 0):
        raise ConfigError(f"lookahead must be a positive number of metres, got {lookahead!r}")
    m = scene.map
    ego = np.asarray(scene.ego_state, dtype=np.float64)
    if ego.shape != (len(AgentState),) or not np.all(np.isfinite(ego)):
        raise ShapeError(f"scene {scene.scene_id}: ego state must be 5 finite numbers, got {ego.tolist()}")
    xy, heading = ego[:2], float(ego[AgentState.HEADING])
    length, width = (float(v) for v in scene.fused.sizes[scene.ego_index, :2])
    if m.num_lanes == 0:
        raise RouteError(f"scene {scene.scene_id}: ego off the map: the map has no lane segments")
    goals = None if goal_xy is None else _goal_points(goal_xy)

    # 1. start segment
    dist, tangent = _nearest_on_segments(xy, m.lane_segments)
    nearest = float(dist.min())
    if nearest > config.max_lane_distance:
        raise RouteError(f"scene {scene.scene_id}: ego off the map: nearest lane segment is {nearest:.1f} m away "
                         f"(limit {config.max_lane_distance} m) at ego position ({xy[0]:.2f}, {xy[1]:.2f})")
    dh = np.abs(relative_heading(tangent, heading))
    cost = (dist + config.heading_weight * dh
            + config.turn_penalty * (m.turn_direction != TurnDirection.NONE)
            + config.bike_penalty * (m.lane_type == LaneType.BIKING))
    ok = (dist <= config.max_lane_distance) & (dh <= config.max_heading_error)
    if not ok.any():
        raise RouteError(f"scene {scene.scene_id}: no route: the {int((dist <= config.max_lane_distance).sum())} "
                         f"lane segment(s) within {config.max_lane_distance} m all point more than "
                         f"{np.degrees(config.max_heading_error):.0f} deg away from the ego heading {heading:.2f} rad")
    cost = np.where(ok, cost, np.inf)
    order = np.argsort(cost)
    graph, seg_len = _lane_graph(m)

    # 2. segment sequence, split into lanes at the lane changes: runs[-1] is the reference lane
    if goals is not None:
        path, sides = _goal_path(scene, graph, seg_len, xy, order, cost, goals, config)
    else:
        path, sides = [int(order[0])], [0]
    runs: list[list[int]] = [[path[0]]]
    for seg, side in zip(path[1:], sides[1:]):
        if side:
            runs.append([seg])
        else:
            runs[-1].append(seg)
    ref = runs[-1]
    visited = set(path)
    # continue without a goal until the lookahead is covered (from the ego's position on the first segment)
    ego_offset = float(polyline_lengths(m.lane_segments[ref[0]])[
        int(np.argmin(np.linalg.norm(m.lane_segments[ref[0]] - xy, axis=1)))])
    while float(seg_len[ref].sum()) - ego_offset < lookahead:
        succ = [s for s in graph.succ[ref[-1]] if s not in visited]
        if not succ:
            break
        nxt = min(succ, key=lambda s: _branch_key(m, ref[-1], s, forward=True))
        ref.append(nxt)
        visited.add(nxt)
    # predecessors behind the start (the ego's lane); on a lane change each later lane reaches back
    # along predecessors beside the lane before it, and the lanes left behind run on beside the next
    runs[0], _ = _prepend(graph, m, runs[0], visited, config.behind)
    for k in range(1, len(runs)):
        need = config.behind - float(FrenetFrame(m.lane_segments[runs[k][0]]).project(xy)[0])
        runs[k], _ = _prepend(graph, m, runs[k], visited, need, beside=set(runs[k - 1]))
    for k in range(len(runs) - 2, -1, -1):
        runs[k] = _extend_beside(graph, m, runs[k], visited, set(runs[k + 1]))
    segments = runs[-1]

    # 3. polyline and widths
    pts, lw, rw, seg_ranges = [], [], [], []
    count = 0
    if len(runs) > 1:
        back = _reference_before(m, graph, runs[0], segments[0], xy, config)
        if back is not None:  # its widths are the other lanes' (step 4): these are placeholders
            pts.append(back)
            lw.append(np.full(back.shape[0], graph.half_left[segments[0], 0]))
            rw.append(np.full(back.shape[0], graph.half_right[segments[0], 0]))
            count = back.shape[0]
    prefix = count
    for seg in segments:
        c, left, right = m.lane_segments[seg], graph.half_left[seg], graph.half_right[seg]
        shared = bool(pts) and np.linalg.norm(pts[-1][-1] - c[0]) < _JOINT_TOL
        if shared:
            c, left, right = c[1:], left[1:], right[1:]
        # the segment starts at the shared joint (the previous vertex) or at its own first vertex
        seg_ranges.append((count - 1 if shared else count, count + len(c) - 1))
        count += len(c)
        pts.append(c)
        lw.append(left)
        rw.append(right)
    poly = np.concatenate(pts)
    left_w = np.concatenate(lw)
    right_w = np.concatenate(rw)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(poly, axis=0), axis=1) > 1e-9])
    index_map = np.cumsum(keep) - 1
    poly, left_w, right_w = poly[keep], left_w[keep], right_w[keep]
    cum = polyline_lengths(poly)
    real_s = float(cum[index_map[prefix]])  # where the reference lane itself begins
    seg_s = np.array([[cum[index_map[a]], cum[index_map[b]]] for a, b in seg_ranges])
    offset = np.zeros(poly.shape[0])
    virtual = cum < real_s - 1e-9  # the straight extension back (no lane of the reference there)
    if config.smoothing_length > 0 and poly.shape[0] > 2:
        poly, left_w, right_w, raw_s, offset = smooth_reference(
            poly, left_w, right_w, half_width=0.5 * width, step=config.resample_step,
            length=config.smoothing_length, max_offset=config.max_smoothing_offset)
        cum = polyline_lengths(poly)
        seg_s = np.interp(seg_s, raw_s, cum)  # segment ranges on the smoothed reference
        virtual = raw_s < real_s - 1e-9
    frame = FrenetFrame(poly)
    ego_s, ego_d = (float(v) for v in frame.project(xy))
    map_end = float(cum[-1])
    deficit = ego_s + lookahead - map_end
    if deficit > 0:
        direction = poly[-1] - poly[-2]
        direction = direction / np.linalg.norm(direction)
        steps = np.arange(1, int(np.ceil(deficit / config.extension_step)) + 1) * config.extension_step
        steps[-1] = deficit
        steps = np.unique(steps)
        poly = np.concatenate([poly, poly[-1] + steps[:, None] * direction])
        left_w = np.concatenate([left_w, np.full(steps.size, left_w[-1])])
        right_w = np.concatenate([right_w, np.full(steps.size, right_w[-1])])
        offset = np.concatenate([offset, np.zeros(steps.size)])
        virtual = np.concatenate([virtual, np.zeros(steps.size, dtype=bool)])
        log.debug("scene %s: lane graph ends %.1f m ahead of the ego; route extended %.1f m straight",
                  scene.scene_id, map_end - ego_s, deficit)
    cum = polyline_lengths(poly)
    end_s = ego_s + lookahead
    if cum[-1] > end_s + 1e-9:  # cut at the lookahead
        cut = int(np.searchsorted(cum, end_s, side="left"))
        frac = (end_s - cum[cut - 1]) / (cum[cut] - cum[cut - 1])
        end_pt = poly[cut - 1] + frac * (poly[cut] - poly[cut - 1])
        lw_end = left_w[cut - 1] + frac * (left_w[cut] - left_w[cut - 1])
        rw_end = right_w[cut - 1] + frac * (right_w[cut] - right_w[cut - 1])
        off_end = offset[cut - 1] + frac * (offset[cut] - offset[cut - 1])
        if frac > 1e-9:
            poly = np.concatenate([poly[:cut], end_pt[None]])
            left_w = np.concatenate([left_w[:cut], [lw_end]])
            right_w = np.concatenate([right_w[:cut], [rw_end]])
            offset = np.concatenate([offset[:cut], [off_end]])
            virtual = np.concatenate([virtual[:cut], [bool(virtual[cut])]])
        else:
            poly, left_w, right_w, offset = poly[:cut], left_w[:cut], right_w[:cut], offset[:cut]
            virtual = virtual[:cut]
        cum = polyline_lengths(poly)
        map_end = min(map_end, float(cum[-1]))
    # FrenetFrame drops vertices within EPS_LENGTH of the previous one (a cut or an extension step landing on a
    # vertex): drop them here too, so that the corridor widths stay one per frame vertex
    keep = np.concatenate([[True], np.hypot(*np.diff(poly, axis=0).T) > EPS_LENGTH])
    if not keep.all():
        poly, left_w, right_w, offset, virtual = (a[keep] for a in (poly, left_w, right_w, offset, virtual))
        cum = polyline_lengths(poly)
    if poly.shape[0] < 2:
        raise RouteError(f"scene {scene.scene_id}: no route: the route polyline has fewer than 2 points")
    frame = FrenetFrame(poly)
    keep_segs = seg_s[:, 0] < cum[-1]
    segments_arr = np.asarray(segments, dtype=np.int64)[keep_segs]
    seg_s = np.minimum(seg_s[keep_segs], cum[-1])

    # 4. lane change: the corridor also covers the lanes the route changes from, where they run beside it
    lane_change = None
    if len(runs) > 1:
        ego_s, ego_d = (float(v) for v in frame.project(xy))
        left_acc = np.where(virtual, -np.inf, left_w)
        right_acc = np.where(virtual, -np.inf, right_w)
        for k, chain in enumerate(runs[:-1]):
            covered, d_left, d_right, d_centre = _beside_extent(frame, m, graph, chain)
            left_acc = np.where(covered, np.maximum(left_acc, d_left), left_acc)
            right_acc = np.where(covered, np.maximum(right_acc, -d_right), right_acc)
            if k == 0 and covered.any():
                lane_change = LaneChange(
                    lanes=int(sum(sides)), offset=float(np.interp(ego_s, frame.s[covered], d_centre[covered])),
                    end_s=float(np.clip(frame.s[covered].max(), ego_s, frame.length)),
                    lane_ids=tuple(dict.fromkeys(str(m.lane_ids[i]) for i in chain)),
                    segment_indices=np.asarray(chain, dtype=np.int64))
        left_w = np.where(np.isfinite(left_acc), left_acc, left_w)
        right_w = np.where(np.isfinite(right_acc), right_acc, right_w)

    # 5. events
    front_s = ego_s + 0.5 * length
    s_vertices = frame.s
    pts_frame = frame.points

    def lane_at(s: float) -> int | None:
        hit = np.flatnonzero((seg_s[:, 0] <= s) & (seg_s[:, 1] >= s))
        return int(segments_arr[hit[0]]) if hit.size else None

    # polygons near the route (bounding boxes overlap), all crossings in one vectorised pass
    lo, hi = pts_frame.min(axis=0), pts_frame.max(axis=0)
    near = np.flatnonzero(np.all(m.polygons.min(axis=1) <= hi, axis=1) & np.all(m.polygons.max(axis=1) >= lo, axis=1))
    near = near[np.isin(m.polygon_type[near], [PolygonType.STOP_LINE, PolygonType.JUNCTION, PolygonType.CROSSWALK])]
    closed = m.polygon_type[near] != PolygonType.STOP_LINE
    outlines = np.concatenate([m.polygons[near], m.polygons[near, :1]], axis=1)  # closing edge ...
    outlines[~closed, -1] = m.polygons[near[~closed], -1]  # ... zero length for the open stop lines
    cuts = dict(zip(near.tolist(), polyline_crossings(pts_frame, s_vertices, outlines)))

    stop_s, stop_color = None, None
    stop_lines = sorted(float(x) for pi in near[~closed] for x in cuts[int(pi)])
    for s_cross in stop_lines:
        if s_cross <= front_s:
            continue
        color = None
        for probe in (s_cross - 0.5, s_cross + 0.5):
            lane = lane_at(probe)
            if lane is not None:
                color = _signal_color(scene, str(m.lane_ids[lane]))
                if color is not None:
                    break
        if color in (LightColor.RED, LightColor.YELLOW):
            stop_s, stop_color = s_cross, LightColor(color)
            break

    junctions, crosswalks = [np.zeros((0, 2))], [np.zeros((0, 2))]
    for pi in near[closed].tolist():
        iv = _intervals_inside(pts_frame, s_vertices, m.polygons[pi], cuts[pi])
        (junctions if m.polygon_type[pi] == PolygonType.JUNCTION else crosswalks).append(iv)
    junction_iv = np.concatenate(junctions)
    crosswalk_iv = np.concatenate(crosswalks)
    entries = np.concatenate([junction_iv[:, 0], crosswalk_iv[:, 0]])
    entries = entries[entries > max(front_s, float(s_vertices[0]) + 1e-9)]
    conflict = np.unique(np.round(entries, 9))

    return Route(
        polyline=frame.points.copy(), frenet=frame, lane_segment_indices=segments_arr, lane_segment_s=seg_s,
        left_width=left_w, right_width=right_w, stop_s=stop_s, stop_color=stop_color, conflict_s=conflict,
        junction_intervals=junction_iv[np.argsort(junction_iv[:, 0])],
        crosswalk_intervals=crosswalk_iv[np.argsort(crosswalk_iv[:, 0])],
        ego_s=ego_s, ego_d=ego_d, ego_length=length, ego_width=width, map_end_s=map_end,
        lane_ids=tuple(str(m.lane_ids[i]) for i in segments_arr), centre_offset=offset, lane_change=lane_change,
    )
