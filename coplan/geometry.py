"""Vectorised planar geometry: angles, frames, polylines, polygons, Frenet projection.

Conventions (all functions):
    * points are ``[..., 2]`` arrays in metres, angles are radians, headings are measured
      counter-clockwise from the global +x axis and returned wrapped to (-pi, pi];
    * leading batch dimensions broadcast with numpy rules wherever a signature shows ``...``;
    * inputs are converted to float64; nothing is modified in place;
    * a malformed argument raises ``coplan.errors.ShapeError`` (a ``ValueError``) that says
      what was expected and what was received.

Coordinates in V2X-Seq are UTM-like (x ~ 4e5, y ~ 4.7e6). Functions that subtract nearby
points (distances, projections, polygon tests) work relative to a local reference point so
that float64 keeps sub-micrometre precision there.
"""
from __future__ import annotations

import math

import numpy as np

from coplan.errors import ShapeError

__all__ = [
    "wrap_angle", "rotation_matrix", "to_local", "to_global", "transform_headings", "relative_heading",
    "hold_last_valid", "polyline_lengths", "resample_at", "resample_polyline", "split_polyline",
    "resample_polygon", "point_segment_distance", "points_in_polygon", "polyline_heading",
    "box_corners", "FrenetFrame", "EPS_LENGTH",
]

EPS_LENGTH = 1e-9  # [m] segments shorter than this count as zero-length
MAX_COORDINATE = 1.0e8  # [m] largest |x|, |y| the readers accept (UTM northings are < 1e7; farther is not on Earth)
_MAX_PIECES = 1_000_000  # split_polyline: more pieces means a corrupt polyline, not a road
_CHUNK_ELEMENTS = 2_000_000  # bound on P x L x (W-1) temporaries in the distance kernels


# ----------------------------------------------------------------------------- helpers
def _points(name: str, arr, min_dims: int = 1) -> np.ndarray:
    a = np.asarray(arr, dtype=np.float64)
    if a.ndim < min_dims or a.shape[-1] != 2:
        raise ShapeError(f"{name} must be [...,2] points with at least {min_dims} dims, got shape {a.shape}")
    return a


def _polyline(name: str, arr) -> np.ndarray:
    a = np.asarray(arr, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 1:
        raise ShapeError(f"{name} must be [N,2] with N >= 1, got shape {a.shape}")
    return a


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z-component of the 2-D cross product, [...,2] x [...,2] -> [...]."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


# ----------------------------------------------------------------------------- angles
def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap angles [rad] to (-pi, pi]."""
    a = np.asarray(a, dtype=np.float64)
    w = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w)


def relative_heading(heading: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``wrap(heading - reference)`` [rad], broadcasting; the signed turn from reference to heading."""
    return wrap_angle(np.asarray(heading, dtype=np.float64) - np.asarray(reference, dtype=np.float64))


def transform_headings(heading: np.ndarray, frame_heading: np.ndarray, inverse: bool = False) -> np.ndarray:
    """Express global headings [...] in a frame rotated by ``frame_heading`` [...] (broadcasting).

    ``inverse=False`` gives local = wrap(heading - frame_heading) (the heading part of
    ``to_local``); ``inverse=True`` gives global = wrap(heading + frame_heading) (``to_global``).
    """
    h = np.asarray(heading, dtype=np.float64)
    f = np.asarray(frame_heading, dtype=np.float64)
    return wrap_angle(h + f if inverse else h - f)


def rotation_matrix(theta: np.ndarray) -> np.ndarray:
    """Counter-clockwise rotation matrices ``[[cos, -sin], [sin, cos]]``: theta [...] -> [...,2,2]."""
    theta = np.asarray(theta, dtype=np.float64)
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)


def to_local(points: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Global points into the frame at ``origin`` whose +x axis points along ``heading``.

    Args:
        points:  [...,2] global points [m].
        origin:  [...,2] frame origins [m], broadcastable against ``points``.
        heading: [...] frame headings [rad], broadcastable against ``points[..., 0]``.
    Returns:
        [...,2] local points [m]: ``R(-heading) @ (points - origin)``.

    Example: a track ``xy [A,T,2]`` into each agent's current frame with
    ``to_local(xy, xy[:, -1:], heading[:, -1:])``.
    """
    d = _points("points", points) - _points("origin", origin)
    h = np.asarray(heading, dtype=np.float64)
    c, s = np.cos(h), np.sin(h)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def to_global(points: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_local`: ``R(heading) @ points + origin``; same shapes and broadcasting."""
    p = _points("points", points)
    o = _points("origin", origin)
    h = np.asarray(heading, dtype=np.float64)
    c, s = np.cos(h), np.sin(h)
    return np.stack([c * p[..., 0] - s * p[..., 1] + o[..., 0], s * p[..., 0] + c * p[..., 1] + o[..., 1]], axis=-1)


def hold_last_valid(values: np.ndarray, valid: np.ndarray, initial: np.ndarray | float | None = None) -> np.ndarray:
    """Replace invalid entries along the last axis by the last valid entry before them.

    Args:
        values:  [...,T] any numeric array.
        valid:   [...,T] bool, broadcastable against ``values``.
        initial: [...] (or scalar) used for entries with no valid entry at or before them;
                 when None those entries take the first valid entry after them instead.
    Returns:
        [...,T] float64. A row with no valid entry becomes ``initial`` when given and is
        returned unchanged otherwise.
    """
    values, valid = np.broadcast_arrays(np.asarray(values, dtype=np.float64), np.asarray(valid, dtype=bool))
    if values.ndim == 0:
        raise ShapeError(f"values must have a time axis [...,T], got shape {values.shape}")
    t = values.shape[-1]
    idx = np.where(valid, np.arange(t), -1)
    idx = np.maximum.accumulate(idx, axis=-1)
    any_valid = valid.any(axis=-1, keepdims=True)
    first = np.argmax(valid, axis=-1)[..., None]
    before_first = idx < 0
    src = np.where(before_first, first, idx)
    out = np.take_along_axis(values, src, axis=-1)
    out = np.where(any_valid, out, values)
    if initial is not None:
        init = np.broadcast_to(np.asarray(initial, dtype=np.float64)[..., None], out.shape)
        out = np.where(before_first, init, out)
    return out


# --------------------------------------------------------------------------- polylines
def polyline_lengths(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length [m] at each vertex: points [...,N,2] -> [...,N], starting at 0."""
    p = _points("points", points, min_dims=2)
    seg = np.linalg.norm(np.diff(p, axis=-2), axis=-1)
    zeros = np.zeros(seg.shape[:-1] + (1,))
    return np.concatenate([zeros, np.cumsum(seg, axis=-1)], axis=-1)


def resample_at(points: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    """Points at given fractions of a polyline's arc length (linear interpolation).

    Args:
        points:    [...,N,2] polyline vertices [m], N >= 1. Repeated points (zero-length
                   segments) are fine.
        fractions: [...,M] arc-length fractions, broadcastable against the polyline batch;
                   values outside [0, 1] are clipped to the ends.
    Returns:
        [...,M,2]. A polyline of total length 0 (or N == 1) gives its first point repeated.
    """
    p = _points("points", points, min_dims=2)
    n = p.shape[-2]
    if n < 1:
        raise ShapeError(f"points must hold at least one vertex, got shape {p.shape}")
    f = np.clip(np.asarray(fractions, dtype=np.float64), 0.0, 1.0)
    if f.ndim == 0:
        raise ShapeError(f"fractions must be [...,M], got a scalar {float(f)}")
    if n == 1:
        shape = np.broadcast_shapes(p.shape[:-2], f.shape[:-1]) + (f.shape[-1], 2)
        return np.broadcast_to(p[..., :1, :], shape).copy()
    cum = polyline_lengths(p)  # [...,N]
    total = cum[..., -1:]  # [...,1]
    s = f * total  # [...,M]
    # index of the segment holding each target: the last vertex with cum <= s (repeated
    # vertices resolve to the last of them, so zero-length segments are never interpolated in)
    seg_idx = (cum[..., None, :] <= s[..., :, None]).sum(axis=-1) - 1  # [...,M]
    seg_idx = np.clip(seg_idx, 0, n - 2)
    batch = np.broadcast_shapes(p.shape[:-2], seg_idx.shape[:-1])
    p_b = np.broadcast_to(p, batch + p.shape[-2:])
    cum_b = np.broadcast_to(cum, batch + cum.shape[-1:])
    seg_b = np.broadcast_to(seg_idx, batch + seg_idx.shape[-1:])
    s_b = np.broadcast_to(s, batch + s.shape[-1:])
    c0 = np.take_along_axis(cum_b, seg_b, axis=-1)
    c1 = np.take_along_axis(cum_b, seg_b + 1, axis=-1)
    a = np.take_along_axis(p_b, seg_b[..., None], axis=-2)
    b = np.take_along_axis(p_b, seg_b[..., None] + 1, axis=-2)
    span = c1 - c0
    t = np.where(span > 0.0, (s_b - c0) / np.where(span > 0.0, span, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)[..., None]
    return a + t * (b - a)


def resample_polyline(points: np.ndarray, num: int) -> np.ndarray:
    """``num`` points uniformly spaced in arc length, first and last vertex included.

    points [...,N,2] -> [...,num,2]. Robust to repeated points; a polyline of total length 0
    returns its point repeated ``num`` times.
    """
    if int(num) != num or num < 1:
        raise ShapeError(f"num must be a positive integer, got {num!r}")
    return resample_at(points, np.linspace(0.0, 1.0, int(num)))


def split_polyline(points: np.ndarray, max_length: float, num_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Cut a polyline into S = ceil(length / max_length) pieces of equal arc length.

    Args:
        points:     [N,2] polyline [m].
        max_length: [m] longest piece allowed (> 0).
        num_points: points per piece (>= 2); each piece is resampled uniformly.
    Returns:
        pieces    [S,num_points,2]; piece k runs from arc fraction k/S to (k+1)/S, so the
                  last point of piece k equals the first point of piece k+1.
        fractions [S,2] float64 start and end arc fraction of each piece. Pass them to
                  :func:`resample_at` to cut a matching boundary (left/right lane border)
                  at the same places: ``resample_at(border, np.linspace(f0, f1, num_points))``.
    A polyline of length 0 gives one piece (its point repeated) with fractions [0, 1].
    Raises ``ShapeError`` for non-finite points or a polyline that would cut into more than
    ``_MAX_PIECES`` (1e6) pieces (a point at 1e300 m, not a road).
    """
    p = _polyline("points", points)
    if not max_length > 0:
        raise ShapeError(f"max_length must be > 0 m, got {max_length!r}")
    if int(num_points) != num_points or num_points < 2:
        raise ShapeError(f"num_points must be an integer >= 2, got {num_points!r}")
    with np.errstate(over="ignore", invalid="ignore"):  # a point at 1e300 m: refused just below
        length = float(polyline_lengths(p)[-1])
    pieces = length / max_length
    if not (math.isfinite(pieces) and pieces <= _MAX_PIECES):
        far = int(np.argmax(np.abs(p).max(axis=1))) if np.isfinite(p).all() else int(np.argmax(~np.isfinite(p).all(axis=1)))
        raise ShapeError(f"polyline of length {length:.6g} m cuts into more than {_MAX_PIECES} pieces of "
                         f"{max_length:g} m; its point {far} is {p[far].tolist()} (coordinates beyond "
                         f"+-{MAX_COORDINATE:g} m are not on a map)")
    pieces_count = max(1, math.ceil(pieces - 1e-9))
    bounds = np.arange(pieces_count + 1, dtype=np.float64) / pieces_count
    fractions = np.stack([bounds[:-1], bounds[1:]], axis=-1)
    u = np.linspace(0.0, 1.0, int(num_points))
    frac_grid = fractions[:, :1] + (fractions[:, 1:] - fractions[:, :1]) * u  # [S,W]
    pieces = resample_at(p, frac_grid.reshape(-1)).reshape(pieces_count, int(num_points), 2)
    return pieces, fractions


def resample_polygon(points: np.ndarray, num: int) -> np.ndarray:
    """Closed outline resampled to ``num`` points uniformly spaced along its perimeter.

    points [N,2] -> [num,2]. The closing edge (last vertex back to the first) is part of the
    perimeter; an input that already repeats its first vertex at the end is accepted as is.
    The output starts at the first vertex and does not repeat it at the end. A polygon of
    perimeter 0 returns its point repeated.
    """
    p = _polyline("points", points)
    if int(num) != num or num < 1:
        raise ShapeError(f"num must be a positive integer, got {num!r}")
    if p.shape[0] > 1 and not np.allclose(p[0], p[-1], rtol=0.0, atol=EPS_LENGTH):
        p = np.concatenate([p, p[:1]], axis=0)
    return resample_at(p, np.arange(int(num), dtype=np.float64) / int(num))


def polyline_heading(points: np.ndarray) -> np.ndarray:
    """Tangent heading [rad] at each vertex: points [...,N,2] -> [...,N].

    Central differences inside, one-sided differences at the ends. Where the difference is
    zero (repeated points) the previous well-defined heading is held (the first one is used
    before it); a polyline with no extent, or N == 1, gives 0.
    """
    p = _points("points", points, min_dims=2)
    n = p.shape[-2]
    if n < 2:
        return np.zeros(p.shape[:-1])
    d = np.empty_like(p)
    d[..., 0, :] = p[..., 1, :] - p[..., 0, :]
    d[..., -1, :] = p[..., -1, :] - p[..., -2, :]
    if n > 2:
        d[..., 1:-1, :] = p[..., 2:, :] - p[..., :-2, :]
    ok = np.hypot(d[..., 0], d[..., 1]) > EPS_LENGTH
    heading = np.arctan2(d[..., 1], d[..., 0])
    heading = hold_last_valid(heading, ok)
    heading = np.where(ok.any(axis=-1, keepdims=True), heading, 0.0)
    return wrap_angle(heading)


# ------------------------------------------------------------------ distances, polygons
def point_segment_distance(points: np.ndarray, polylines: np.ndarray, *,
                           origin: np.ndarray | None = None) -> np.ndarray:
    """Shortest Euclidean distance [m] from each point to each polyline.

    Args:
        points:    [P,2] query points [m].
        polylines: [L,W,2] polylines [m] (W >= 1; a polyline with W == 1 is a point).
        origin:    [2] the local reference point [m] that coordinates are taken relative to
                   (for precision with UTM-like coordinates); default the first point of the
                   first polyline. Each entry depends only on its point, its polyline and
                   ``origin``: the distances to a subset of polylines, computed with the
                   origin of the whole set, are bit-identical to those columns of the whole.
    Returns:
        [P,L] min over the W-1 segments of each polyline. Vectorised over P, L and the
        segments; P is processed in chunks so temporaries stay below a few hundred MB.
    """
    q = np.asarray(points, dtype=np.float64)
    lines = np.asarray(polylines, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 2:
        raise ShapeError(f"points must be [P,2], got shape {q.shape}")
    if lines.ndim != 3 or lines.shape[2] != 2 or lines.shape[1] < 1:
        raise ShapeError(f"polylines must be [L,W,2] with W >= 1, got shape {lines.shape}")
    if origin is not None and np.shape(origin) != (2,):
        raise ShapeError(f"origin must be one point [2], got shape {np.shape(origin)}")
    n_p, n_l = q.shape[0], lines.shape[0]
    if n_p == 0 or n_l == 0:
        return np.zeros((n_p, n_l))
    if lines.shape[1] == 1:
        lines = np.concatenate([lines, lines], axis=1)
    ref = lines[0, 0] if origin is None else np.asarray(origin, dtype=np.float64)
    lines = lines - ref
    q = q - ref
    a = lines[:, :-1]  # [L,S,2]
    ab = lines[:, 1:] - a
    ab2 = np.einsum("lsk,lsk->ls", ab, ab)
    inv = np.where(ab2 > 0.0, 1.0 / np.where(ab2 > 0.0, ab2, 1.0), 0.0)
    per_point = n_l * a.shape[1]
    chunk = max(1, _CHUNK_ELEMENTS // per_point)
    out = np.empty((n_p, n_l))
    for start in range(0, n_p, chunk):
        ap = q[start:start + chunk, None, None, :] - a  # [p,L,S,2]
        t = np.clip(np.einsum("plsk,lsk->pls", ap, ab) * inv, 0.0, 1.0)
        diff = ap - t[..., None] * ab
        out[start:start + chunk] = np.sqrt(np.einsum("plsk,plsk->pls", diff, diff).min(axis=-1))
    return out


def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd (ray casting) inside test: points [P,2], polygon [N,2] -> [P] bool.

    The polygon is closed implicitly (a repeated last vertex is harmless); it may be
    concave. Points exactly on an edge may land on either side.
    """
    q = np.asarray(points, dtype=np.float64)
    poly = np.asarray(polygon, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 2:
        raise ShapeError(f"points must be [P,2], got shape {q.shape}")
    if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3:
        raise ShapeError(f"polygon must be [N,2] with N >= 3, got shape {poly.shape}")
    ref = poly[0]
    poly = poly - ref
    x, y = q[:, 0:1] - ref[0], q[:, 1:2] - ref[1]  # [P,1]
    xi, yi = poly[:, 0], poly[:, 1]
    xj, yj = np.roll(xi, -1), np.roll(yi, -1)
    straddles = (yi > y) != (yj > y)  # [P,N]
    dy = np.where(yj != yi, yj - yi, 1.0)
    x_cross = xi + (y - yi) * (xj - xi) / dy
    crossings = straddles & (x < x_cross)
    return (crossings.sum(axis=1) % 2) == 1


def box_corners(center: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Corners of oriented boxes [m]: center [...,2], heading/length/width [...] -> [...,4,2].

    Order (counter-clockwise): front-left, rear-left, rear-right, front-right, where
    "front" is along ``heading``. All arguments broadcast against each other.
    """
    c = _points("center", center)
    h = np.asarray(heading, dtype=np.float64)
    half_l = 0.5 * np.asarray(length, dtype=np.float64)
    half_w = 0.5 * np.asarray(width, dtype=np.float64)
    h, half_l, half_w = np.broadcast_arrays(h, half_l, half_w)
    sign_l = np.array([1.0, -1.0, -1.0, 1.0])
    sign_w = np.array([1.0, 1.0, -1.0, -1.0])
    local = np.stack([half_l[..., None] * sign_l, half_w[..., None] * sign_w], axis=-1)  # [...,4,2]
    return to_global(local, c[..., None, :], h[..., None])


# ------------------------------------------------------------------------------- Frenet
class FrenetFrame:
    """Frenet (s, d) coordinates along a reference polyline, built once and queried vectorised.

    The reference curve ``c(s)`` is the polyline itself, parametrised by its arc length s
    [m] (0 at the first vertex). Its normal is smooth: each vertex gets the unit normal of
    the bisector of its two segments (the end vertices get their segment's normal) and,
    along a segment, the normal is the normalised linear blend of its two vertex normals.
    Hence ``to_cartesian(s, d) = c(s) + d * n(s)`` is continuous in s at the vertices even
    for d != 0 (a lattice of laterally offset candidates has no kinks there), and
    :meth:`project` is its exact inverse inside the tube where offset curves do not fold
    (|d| below the local radius of curvature).

    Signs and ends:
        * d > 0 is left of the direction of travel along the polyline;
        * beyond the ends the frame continues along the straight extension of the first /
          last segment: s < 0 or s > length, constant heading, curvature 0.

    Attributes:
        points  [N,2] vertices [m] (consecutive duplicates removed)
        s       [N] cumulative arc length at the vertices [m]
        length  total arc length [m]

    Example:
        >>> frame = FrenetFrame(route_xy)                 # route_xy [N,2]
        >>> s, d = frame.project(agent_xy)                # agent_xy [A,T,2] -> [A,T], [A,T]
        >>> xy, heading = frame.to_cartesian(s, d + 1.0)  # 1 m further left
    """

    def __init__(self, polyline: np.ndarray):
        p = _polyline("polyline", polyline)
        if not np.all(np.isfinite(p)):
            raise ShapeError("polyline has non-finite coordinates")
        keep = np.concatenate([[True], np.hypot(*np.diff(p, axis=0).T) > EPS_LENGTH])
        p = p[keep]
        if p.shape[0] < 2:
            raise ShapeError(f"FrenetFrame needs a polyline with at least 2 distinct points, "
                             f"got {int(keep.size)} point(s) of total length 0")
        self._origin = p[0].copy()
        q = p - self._origin
        seg = np.diff(q, axis=0)  # [S,2]
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        u = seg / seg_len[:, None]
        phi = np.arctan2(u[:, 1], u[:, 0])
        turn = wrap_angle(np.diff(phi))  # [S-1]
        phi_unwrapped = phi[0] + np.concatenate([[0.0], np.cumsum(turn)])
        theta_v = np.empty(p.shape[0])
        theta_v[0], theta_v[-1] = phi_unwrapped[0], phi_unwrapped[-1]
        theta_v[1:-1] = 0.5 * (phi_unwrapped[:-1] + phi_unwrapped[1:])
        normals_v = np.stack([-np.sin(theta_v), np.cos(theta_v)], axis=-1)  # [N,2] unit
        # vertex curvature: Menger curvature of (p[i-1], p[i], p[i+1]) = 2 sin(turn) / chord,
        # exact for points on a circle; the ends copy their neighbour.
        kappa_v = np.zeros(p.shape[0])
        if p.shape[0] > 2:
            chord = np.hypot(*(q[2:] - q[:-2]).T)
            kappa_v[1:-1] = 2.0 * np.sin(turn) / np.maximum(chord, EPS_LENGTH)
            kappa_v[0], kappa_v[-1] = kappa_v[1], kappa_v[-2]
        self._q = q  # vertices relative to the origin
        self._u = u
        self._seg_len = seg_len
        self._normals = normals_v
        self._dnormal = (normals_v[1:] - normals_v[:-1]) / seg_len[:, None]  # [S,2] per metre
        self._theta_v = theta_v
        self._kappa_v = kappa_v
        self._s = np.concatenate([[0.0], np.cumsum(seg_len)])
        self.points = p
        self.s = self._s.copy()
        self.length = float(self._s[-1])

    @property
    def num_segments(self) -> int:
        return int(self._u.shape[0])

    # -------------------------------------------------------------- internals
    def _segment_of(self, s: np.ndarray) -> np.ndarray:
        idx = np.searchsorted(self._s, s, side="right") - 1
        return np.clip(idx, 0, self.num_segments - 1)

    def _frame_at(self, s: np.ndarray):
        """Segment index, offset within it (unclamped), blended normal (unnormalised) at s."""
        i = self._segment_of(s)
        tau = s - self._s[i]
        tau_c = np.clip(tau, 0.0, self._seg_len[i])
        normal = self._normals[i] + tau_c[..., None] * self._dnormal[i]
        return i, tau, normal

    # ------------------------------------------------------------------ queries
    def to_cartesian(self, s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frenet to global: s, d [...] (broadcasting) -> xy [...,2] [m], heading [...] [rad].

        ``heading`` is the frame's heading at s (see :meth:`heading_at`).
        """
        s, d = np.broadcast_arrays(np.asarray(s, dtype=np.float64), np.asarray(d, dtype=np.float64))
        i, tau, normal = self._frame_at(s)
        unit = normal / np.linalg.norm(normal, axis=-1, keepdims=True)
        xy = self._q[i] + tau[..., None] * self._u[i] + d[..., None] * unit + self._origin
        heading = np.arctan2(-normal[..., 0], normal[..., 1])
        return xy, wrap_angle(heading)

    def heading_at(self, s: np.ndarray) -> np.ndarray:
        """Frame heading [rad] at arc length s [...] -> [...]; constant beyond the ends."""
        _, _, normal = self._frame_at(np.asarray(s, dtype=np.float64))
        return wrap_angle(np.arctan2(-normal[..., 0], normal[..., 1]))

    def curvature_at(self, s: np.ndarray) -> np.ndarray:
        """Signed curvature [1/m] (> 0 turning left) at s [...] -> [...].

        Linear interpolation of the vertex (Menger) curvatures, which are exact for
        vertices on a circle; 0 beyond the ends.
        """
        s = np.asarray(s, dtype=np.float64)
        k = np.interp(s, self._s, self._kappa_v)
        return np.where((s < 0.0) | (s > self.length), 0.0, k)

    def point_at(self, s: np.ndarray) -> np.ndarray:
        """Reference point c(s) [...,2] [m]."""
        return self.to_cartesian(s, np.zeros_like(np.asarray(s, dtype=np.float64)))[0]

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Global points [...,2] -> (s [...], d [...]) [m], the exact inverse of :meth:`to_cartesian`.

        For each point and segment, the foot parameter solves ``cross(n(tau), p - c(tau)) = 0``
        (a quadratic, since the blended normal is linear in tau); among the segments whose
        foot lies on them, and the straight extensions beyond both ends, the one with the
        smallest |d| wins. Points outside the tube where the offset curves are one-to-one
        (farther from a bend than its radius) fall back to the nearest point on the
        polyline, with d its signed distance.
        """
        p = _points("points", points)
        shape = p.shape[:-1]
        flat = p.reshape(-1, 2) - self._origin
        s_out = np.empty(flat.shape[0])
        d_out = np.empty(flat.shape[0])
        chunk = max(1, _CHUNK_ELEMENTS // max(1, 4 * self.num_segments))
        for start in range(0, flat.shape[0], chunk):
            s_c, d_c = self._project_flat(flat[start:start + chunk])
            s_out[start:start + chunk] = s_c
            d_out[start:start + chunk] = d_c
        return s_out.reshape(shape), d_out.reshape(shape)

    def _project_flat(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a, u, n0, m, seg_len = self._q[:-1], self._u, self._normals[:-1], self._dnormal, self._seg_len
        r = q[:, None, :] - a  # [Q,S,2]
        coef_a = -_cross(m, u)  # [S]
        coef_b = _cross(m[None], r) - _cross(n0, u)  # [Q,S]
        coef_c = _cross(n0[None], r)
        disc = coef_b ** 2 - 4.0 * coef_a * coef_c
        ok = disc >= 0.0
        sign_b = np.where(coef_b >= 0.0, 1.0, -1.0)
        qq = -0.5 * (coef_b + sign_b * np.sqrt(np.where(ok, disc, 0.0)))
        ok &= np.abs(qq) > 1e-300
        tau = coef_c / np.where(ok, qq, 1.0)
        tol = 1e-9 * np.maximum(seg_len, 1.0)
        ok &= (tau >= -tol) & (tau <= seg_len + tol)
        tau = np.clip(tau, 0.0, seg_len)
        normal = n0 + tau[..., None] * m  # [Q,S,2]
        foot_off = r - tau[..., None] * u
        d = np.einsum("qsk,qsk->qs", foot_off, normal) / np.linalg.norm(normal, axis=-1)
        s = self._s[:-1] + tau
        abs_d = np.where(ok, np.abs(d), np.inf)
        # straight extensions before the first and after the last vertex
        r0 = q - self._q[0]
        t0 = r0 @ u[0]
        r1 = q - self._q[-1]
        t1 = r1 @ u[-1]
        ext_s = np.stack([t0, self.length + t1], axis=-1)  # [Q,2]
        ext_d = np.stack([_cross(u[0], r0), _cross(u[-1], r1)], axis=-1)
        ext_ok = np.stack([t0 < 0.0, t1 > 0.0], axis=-1)
        all_s = np.concatenate([s, ext_s], axis=1)
        all_d = np.concatenate([d, ext_d], axis=1)
        all_abs = np.concatenate([abs_d, np.where(ext_ok, np.abs(ext_d), np.inf)], axis=1)
        best = np.argmin(all_abs, axis=1)
        rows = np.arange(q.shape[0])
        s_best = all_s[rows, best]
        d_best = all_d[rows, best]
        lost = ~np.isfinite(all_abs[rows, best])
        if lost.any():
            s_best[lost], d_best[lost] = self._nearest_point(q[lost])
        return s_best, d_best

    def _nearest_point(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Clamped nearest point on the polyline: s and signed distance (fallback)."""
        a, u, seg_len = self._q[:-1], self._u, self._seg_len
        r = q[:, None, :] - a
        tau = np.clip(np.einsum("qsk,sk->qs", r, u), 0.0, seg_len)
        off = r - tau[..., None] * u
        dist = np.hypot(off[..., 0], off[..., 1])
        best = np.argmin(dist, axis=1)
        rows = np.arange(q.shape[0])
        side = np.sign(_cross(u[best], off[rows, best]))
        side = np.where(side == 0.0, 1.0, side)
        return self._s[best] + tau[rows, best], side * dist[rows, best]
