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
2. **Successors.** From the start segment the route follows SUCCESSOR edges.
   * With ``goal_xy``: a shortest path (Dijkstra on segment lengths) from the start
     segment to one of the segments nearest the goal (within ``goal_radius``, and within
     ``goal_tie`` of the nearest one, so that a goal on a lane is not "reached" on the
     opposing lane next to it); beyond the goal the route
     continues as without one. A goal that no reachable segment comes near ->
     ``RouteError``. Among nearly tied start segments (within ``start_tie`` of the best cost) the
     one with the least (length still to drive from the ego's foot on it + its start cost) wins.
   * Without a goal, at a fork: the branch with ``TurnDirection.NONE`` first, then the
     smallest heading change across the branch (heading continuity). The ego's
     ground-truth future is never consulted (it does not exist at run time); a turn
     therefore needs ``goal_xy``.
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

Errors are ``coplan.errors.RouteError`` (ego off the map, no lane fits, goal unreachable).
"""
from __future__ import annotations

import logging
import weakref
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import dijkstra

from coplan.errors import ConfigError, RouteError, ShapeError
from coplan.geometry import FrenetFrame, points_in_polygon, polyline_lengths, relative_heading
from coplan.types import AgentState, LaneRelation, LaneType, LightColor, MapData, PolygonType, Scene, TurnDirection

log = logging.getLogger(__name__)

__all__ = ["RouteError", "RouteConfig", "Route", "ego_route", "smooth_reference"]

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
    goal_radius: float = 5.0  # [m] a segment this close to goal_xy can reach the goal ...
    goal_tie: float = 1.0  # [m] ... if it is also within this of the segment nearest the goal
    behind: float = 10.0  # [m] of predecessor lane prepended behind the start segment
    extension_step: float = 1.0  # [m] vertex spacing of the straight extension past the map's end
    # smoothing of the reference (module docstring, step 3)
    resample_step: float = 0.5  # [m] vertex spacing of the smoothed reference
    smoothing_length: float = 3.0  # [m] ell: corners are rounded over about this length; 0 keeps the raw centreline
    max_smoothing_offset: float = 0.5  # [m] the smoothed reference stays this close to the lane centreline

    def __post_init__(self):
        for name in ("max_lane_distance", "heading_weight", "goal_radius", "extension_step", "resample_step"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"RouteConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("turn_penalty", "bike_penalty", "start_tie", "behind", "goal_tie", "smoothing_length",
                     "max_smoothing_offset"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"RouteConfig.{name} must be >= 0, got {getattr(self, name)!r}")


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


def _crossings(route: np.ndarray, route_s: np.ndarray, others: np.ndarray) -> list[np.ndarray]:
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
    """Successor / predecessor lists of a MapData's lane segments, and the successor edges as a
    sparse graph for ``scipy.sparse.csgraph`` (an edge a -> b weighs the length of b [m])."""

    def __init__(self, map_data: MapData, lengths: np.ndarray):
        n = map_data.num_lanes
        self.succ: list[list[int]] = [[] for _ in range(n)]
        self.pred: list[list[int]] = [[] for _ in range(n)]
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
        rows = np.array([a for a in range(n) for _ in self.succ[a]], dtype=np.int64)
        cols = np.array([b for a in range(n) for b in self.succ[a]], dtype=np.int64)
        # csgraph reads a stored zero as "no edge": a degenerate segment still costs a hair
        self.successor_graph = sp.csr_matrix((np.maximum(lengths[cols], 1e-9), (rows, cols)), shape=(n, n))


# The lane graph and segment lengths of the last few maps: a planner calls ego_route on the same
# (cropped) map at every step. Keyed by id() and checked with a weak reference (a reused id of a
# dead map never hits).
_GRAPH_CACHE: dict[int, tuple["weakref.ref[MapData]", _LaneGraph, np.ndarray]] = {}
_GRAPH_CACHE_SIZE = 8


def _lane_graph(map_data: MapData) -> tuple[_LaneGraph, np.ndarray]:
    """(successor / predecessor lists, segment lengths [L] [m]) of ``map_data``, cached per map object."""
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


def _shortest_paths(graph: _LaneGraph, starts: np.ndarray, targets: set[int]) -> list[list[int] | None]:
    """For each of ``starts``, the shortest successor path (cost: the lengths of the segments
    entered) to the nearest of ``targets`` (ties: the lowest index), or None when none is reachable."""
    dist, pred = dijkstra(graph.successor_graph, directed=True, indices=np.asarray(starts, dtype=np.int64),
                          return_predecessors=True)
    goal = np.array(sorted(targets), dtype=np.int64)
    paths: list[list[int] | None] = []
    for i, start in enumerate(np.asarray(starts).tolist()):
        k = int(np.argmin(dist[i, goal]))
        if not np.isfinite(dist[i, goal[k]]):
            paths.append(None)
            continue
        path = [int(goal[k])]
        while path[-1] != start:
            path.append(int(pred[i, path[-1]]))
        paths.append(path[::-1])
    return paths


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


# -------------------------------------------------------------------------------- main
def ego_route(scene: Scene, *, goal_xy: np.ndarray | None = None, lookahead: float = 100.0,
              config: RouteConfig = RouteConfig()) -> Route:
    """The ego's route through ``scene.map``'s lane graph, ``lookahead`` metres ahead of it.

    Args:
        scene:     the scene; its ego (``scene.ego_state``, ``scene.fused.sizes[ego_index]``),
                   map and traffic lights (current step) are used, never its future.
        goal_xy:   [2] optional global goal position [m]; forks are taken toward it.
        lookahead: [m] route length ahead of the ego (> 0).
        config:    ``RouteConfig``.
    Returns:
        ``Route``.
    Raises:
        RouteError: the ego is farther than ``config.max_lane_distance`` from every lane
            ("off the map"), no nearby lane points the ego's way, or ``goal_xy`` cannot be
            reached along the lane graph ("no route").

    Example:
        >>> route = ego_route(scene)
        >>> s, d = route.frenet.project(scene.ego_state[:2])   # == route.ego_s, route.ego_d
        >>> route.stop_s                                        # None unless a red light is ahead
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

    # 2. segment sequence
    if goal_xy is not None:
        goal = np.asarray(goal_xy, dtype=np.float64)
        if goal.shape != (2,) or not np.all(np.isfinite(goal)):
            raise ShapeError(f"goal_xy must be 2 finite numbers [m], got {np.ravel(goal).tolist()}")
        goal_dist, _ = _nearest_on_segments(goal, m.lane_segments)
        # the segments nearest the goal (within goal_tie of the nearest): a goal on one lane's
        # centre must not be "reached" on the opposing lane 3.5 m away
        targets = set(np.flatnonzero((goal_dist <= config.goal_radius)
                                     & (goal_dist <= goal_dist.min() + config.goal_tie)).tolist())
        if not targets:
            raise RouteError(f"scene {scene.scene_id}: no route: goal ({goal[0]:.2f}, {goal[1]:.2f}) is "
                             f"{float(goal_dist.min()):.1f} m from the nearest lane (limit {config.goal_radius} m)")
        best_path, best_key = None, np.inf
        starts = order[: int(np.sum(cost <= cost[order[0]] + config.start_tie))]
        for start, path in zip(starts.tolist(), _shortest_paths(graph, starts, targets)):
            if path is None:
                continue
            # the length still to drive: from the ego's foot on the start segment (not the whole start
            # segment: overlapping junction lanes of other movements end where the ego's does, and a
            # short turn lane the ego is merely near the end of must not win for being short), plus
            # the start cost, so that a tie goes to the lane that fits the ego's pose best
            ahead = float(seg_len[start]) - _arc_position(xy, m.lane_segments[start]) + float(seg_len[path[1:]].sum())
            key = ahead + float(cost[start])
            if key < best_key:
                best_path, best_key = path, key
        if best_path is None:
            raise RouteError(f"scene {scene.scene_id}: no route: goal ({goal[0]:.2f}, {goal[1]:.2f}) cannot be "
                             f"reached along the lane graph from lane segment {int(order[0])} "
                             f"({m.lane_ids[order[0]]})")
        segments = best_path
    else:
        segments = [int(order[0])]

    # continue without a goal until the lookahead is covered (from the ego's position on the start segment)
    def ahead_length(segs):
        return float(seg_len[segs].sum())

    start_seg = segments[0]
    ego_offset_in_start = float(polyline_lengths(m.lane_segments[start_seg])[
        int(np.argmin(np.linalg.norm(m.lane_segments[start_seg] - xy, axis=1)))])
    visited = set(segments)
    while ahead_length(segments) - ego_offset_in_start < lookahead:
        succ = [s for s in graph.succ[segments[-1]] if s not in visited]
        if not succ:
            break
        nxt = min(succ, key=lambda s: _branch_key(m, segments[-1], s, forward=True))
        segments.append(nxt)
        visited.add(nxt)
    # predecessors behind the start
    behind: list[int] = []
    covered = 0.0
    first = segments[0]
    while covered < config.behind:
        pred = [p for p in graph.pred[first] if p not in visited]
        if not pred:
            break
        first = min(pred, key=lambda p: _branch_key(m, first, p, forward=False))
        behind.append(first)
        visited.add(first)
        covered += float(seg_len[first])
    segments = behind[::-1] + segments

    # 3. polyline and widths
    pts, lw, rw, seg_ranges = [], [], [], []
    count = 0
    for seg in segments:
        c = m.lane_segments[seg]
        left = np.linalg.norm(m.lane_left[seg] - c, axis=1)
        right = np.linalg.norm(m.lane_right[seg] - c, axis=1)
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
    seg_s = np.array([[cum[index_map[a]], cum[index_map[b]]] for a, b in seg_ranges])
    offset = np.zeros(poly.shape[0])
    if config.smoothing_length > 0 and poly.shape[0] > 2:
        poly, left_w, right_w, raw_s, offset = smooth_reference(
            poly, left_w, right_w, half_width=0.5 * width, step=config.resample_step,
            length=config.smoothing_length, max_offset=config.max_smoothing_offset)
        cum = polyline_lengths(poly)
        seg_s = np.interp(seg_s, raw_s, cum)  # segment ranges on the smoothed reference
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
        else:
            poly, left_w, right_w, offset = poly[:cut], left_w[:cut], right_w[:cut], offset[:cut]
        cum = polyline_lengths(poly)
        map_end = min(map_end, float(cum[-1]))
    if poly.shape[0] < 2:
        raise RouteError(f"scene {scene.scene_id}: no route: the route polyline has fewer than 2 points")
    frame = FrenetFrame(poly)
    keep_segs = seg_s[:, 0] < cum[-1]
    segments_arr = np.asarray(segments, dtype=np.int64)[keep_segs]
    seg_s = np.minimum(seg_s[keep_segs], cum[-1])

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
    cuts = dict(zip(near.tolist(), _crossings(pts_frame, s_vertices, outlines)))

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
        lane_ids=tuple(str(m.lane_ids[i]) for i in segments_arr), centre_offset=offset,
    )
