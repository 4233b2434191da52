"""HD map -> model-ready ``MapData``: 21-point lane segments, polygons, the segment lane graph.

``segment_map`` cuts a whole ``HDMap`` once (it is the costly part: a real V2X-Seq map has
about 25k lanes); ``crop_map`` then keeps the elements within a radius of a point for each
sample. ``element_distances(..., max_distance=r)`` finds the candidates near the query
points with a spatial index over the elements (built once per ``MapData`` object and kept
while that object lives) and computes exact distances only for them.
"""
from __future__ import annotations

import dataclasses
import logging
import weakref
from collections import defaultdict
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from coplan.config import MapConfig
from coplan.data.hdmap import HDMap
from coplan.errors import ConfigError, MapError
from coplan.geometry import (EPS_LENGTH, point_segment_distance, polyline_heading, polyline_lengths, resample_at,
                             resample_polygon, resample_polyline, split_polyline)
from coplan.types import LaneRelation, MapData, PolygonType

log = logging.getLogger(__name__)

DEFAULT_HALF_WIDTH = 1.75  # [m] used only for lanes whose file gives no boundary
_MAX_LANE_LENGTH = 1.0e6  # [m] a longer centre line is a corrupt map (a point at 1e300 m), not a lane
_BATCH_ELEMENTS = 4_000_000  # bound on G x M x N in one batched resample (the [G,M,N] comparison)


def _offset_polyline(points: np.ndarray, offset: float) -> np.ndarray:
    """[...,N,2] -> [...,N,2] shifted ``offset`` metres to the left of the driving direction."""
    heading = polyline_heading(points)
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    return points + offset * normal


def _by_vertex_count(polylines: Sequence[np.ndarray]) -> dict[int, np.ndarray]:
    """Vertex count N -> indices (ascending) of the polylines with N vertices."""
    groups: dict[int, list[int]] = defaultdict(list)
    for i, p in enumerate(polylines):
        groups[p.shape[0]].append(i)
    return {n: np.asarray(idx) for n, idx in groups.items()}


def _resample_many(polylines: Sequence[np.ndarray], fractions: Sequence[np.ndarray]) -> np.ndarray:
    """``resample_at(polylines[i], fractions[i])`` for every i, concatenated: [sum_i M_i, 2].

    polylines[i] is [N_i,2] (N_i >= 1), fractions[i] is [M_i]. Polylines with the same vertex
    count go through ``resample_at`` together, as a batch padded to the longest fraction
    list; ``resample_at`` does the same elementwise float operations row by row, so the result
    is bit-identical to one call per polyline, at a fraction of the Python overhead.
    """
    sizes = np.array([len(f) for f in fractions], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    out = np.empty((int(offsets[-1]), 2))
    for n, idx in _by_vertex_count(polylines).items():
        idx = idx[np.argsort(sizes[idx], kind="stable")]  # similar lengths together: little padding
        start = 0
        while start < len(idx):
            # Grow the chunk while the padded [G,M,N] comparison in resample_at stays within budget.
            stop = start + 1
            while stop < len(idx) and (stop + 1 - start) * max(1, int(sizes[idx[stop]])) * n <= _BATCH_ELEMENTS:
                stop += 1
            chunk = idx[start:stop]
            m_max = max(1, int(sizes[chunk[-1]]))
            valid = np.arange(m_max)[None, :] < sizes[chunk][:, None]  # [G,M]
            grid = np.zeros(valid.shape)
            grid[valid] = np.concatenate([fractions[i] for i in chunk])
            res = resample_at(np.stack([polylines[i] for i in chunk]), grid)  # [G,M,2]
            rows = offsets[chunk][:, None] + np.arange(m_max)[None, :]
            out[rows[valid]] = res[valid]
            start = stop
    return out


def _total_lengths(polylines: Sequence[np.ndarray]) -> np.ndarray:
    """Arc length [m] of each polyline [N_i,2] -> [n] (batched by vertex count)."""
    out = np.empty(len(polylines))
    for _, idx in _by_vertex_count(polylines).items():
        out[idx] = polyline_lengths(np.stack([polylines[i] for i in idx]))[:, -1]
    return out


def _piece_fractions(lengths: np.ndarray, cfg: MapConfig) -> tuple[np.ndarray, np.ndarray]:
    """Pieces per lane [n] (``split_polyline``'s count) and each piece's (start, end) arc fraction [S,2]."""
    counts = np.maximum(1, np.ceil(lengths / cfg.segment_length - 1e-9)).astype(np.int64)
    owner = np.repeat(np.arange(len(counts)), counts)
    k = (np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)).astype(np.float64)
    per = counts[owner].astype(np.float64)
    return counts, np.stack([k / per, (k + 1.0) / per], axis=-1)


def _boundaries(lanes: Sequence, name: str, sign: float) -> list[np.ndarray]:
    """Each lane's ``name`` boundary, or, where the file gives none (< 2 points), the centre line
    offset by ``sign`` x DEFAULT_HALF_WIDTH (the documented fallback)."""
    out = [np.asarray(getattr(lane, name), dtype=np.float64) for lane in lanes]
    missing = [i for i, b in enumerate(out) if b.shape[0] < 2]
    centres = [np.asarray(lanes[i].centerline, dtype=np.float64) for i in missing]
    for _, idx in _by_vertex_count(centres).items():
        shifted = _offset_polyline(np.stack([centres[i] for i in idx]), sign * DEFAULT_HALF_WIDTH)
        for row, i in zip(shifted, idx):
            out[missing[i]] = row
    return out


def _neighbour_edges(first: np.ndarray, counts: np.ndarray, mids: np.ndarray, mine_lanes: np.ndarray,
                     their_lanes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For every piece of each lane ``mine_lanes[i]``, the piece of lane ``their_lanes[i]`` whose
    midpoint is nearest (the first on a tie): (src pieces, dst pieces), in lane then piece order."""
    if len(mine_lanes) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    s_mine, s_theirs = counts[mine_lanes], counts[their_lanes]
    pairs_per_lane = s_mine * s_theirs
    lane_of_pair = np.repeat(np.arange(len(mine_lanes)), pairs_per_lane)
    r = np.arange(int(pairs_per_lane.sum())) - np.repeat(np.cumsum(pairs_per_lane) - pairs_per_lane, pairs_per_lane)
    m, t = r // s_theirs[lane_of_pair], r % s_theirs[lane_of_pair]
    src_all = first[mine_lanes][lane_of_pair] + m
    dst_all = first[their_lanes][lane_of_pair] + t
    d = np.linalg.norm(mids[src_all] - mids[dst_all], axis=-1)
    d[np.isnan(d)] = -np.inf  # as argmin does, a NaN distance wins (only a non-finite map has one)
    # Pairs are grouped by (lane, my piece), their pieces ascending within a group.
    is_start = np.concatenate([[True], (lane_of_pair[1:] != lane_of_pair[:-1]) | (m[1:] != m[:-1])])
    starts = np.flatnonzero(is_start)
    best = np.minimum.reduceat(d, starts)
    group = np.cumsum(is_start) - 1
    first_best = np.minimum.reduceat(np.where(d == best[group], t, np.iinfo(np.int64).max), starts)
    src = src_all[starts]
    return src, first[their_lanes][lane_of_pair[starts]] + first_best


def segment_map(hdmap: HDMap, cfg: MapConfig = MapConfig()) -> MapData:
    """Cut every lane of ``hdmap`` into pieces of <= ``cfg.segment_length`` m of W points.

    Each lane gives ``split_polyline(centerline, segment_length, segment_points)`` pieces; its
    boundaries are cut at the same arc fractions (``resample_at``). Lanes are processed in
    batches of equal vertex count, with results bit-identical to one lane at a time.

    Lane graph on pieces: consecutive pieces of one lane are successor/predecessor; the
    last piece of a lane links to the first piece of each successor lane; the left/right
    neighbour of a piece is the neighbour lane's piece whose midpoint is nearest.
    References to lanes absent from the map (maps are cut at their borders) are dropped.
    """
    lane_list = list(hdmap.lanes.values())
    w = cfg.segment_points
    if not lane_list:
        base = MapData.empty(w)
        return _with_polygons(base, hdmap, cfg)
    centres = [np.asarray(lane.centerline, dtype=np.float64) for lane in lane_list]
    for c in centres:
        if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 1:
            split_polyline(c, cfg.segment_length, w)  # raises its ShapeError, naming the shape
    with np.errstate(over="ignore", invalid="ignore"):  # a point at 1e300 m: refused just below
        lengths = _total_lengths(centres)
    too_long = ~(lengths <= _MAX_LANE_LENGTH)
    if too_long.any():
        i = int(np.flatnonzero(too_long)[0])
        raise MapError(f"lane {lane_list[i].id!r}: centre line {lengths[i]:.6g} m long (a point at "
                       f"{centres[i][np.argmax(np.abs(centres[i]).max(axis=1))].tolist()}); expected at most "
                       f"{_MAX_LANE_LENGTH:g} m", path=hdmap.source, field=f"LANE/{lane_list[i].id}/centerline")
    counts, fractions = _piece_fractions(lengths, cfg)
    owner_idx = np.repeat(np.arange(len(lane_list)), counts)
    first_piece = np.cumsum(counts) - counts
    last_piece = first_piece + counts - 1
    piece_idx = np.arange(len(owner_idx)) - first_piece[owner_idx]

    # Centre pieces: uniform in arc length over each piece (as split_polyline does).
    u = np.linspace(0.0, 1.0, w)
    centre_grid = fractions[:, :1] + (fractions[:, 1:] - fractions[:, :1]) * u  # [S,W]
    # Boundaries: cut at the same arc fractions, on linspace's grid (as before batching).
    side_grid = np.linspace(fractions[:, :1], fractions[:, 1:], w, axis=1)[..., 0]  # [S,W]
    bounds = np.concatenate([[0], np.cumsum(counts)])

    def per_lane(grid: np.ndarray) -> list[np.ndarray]:
        return [grid[bounds[i]:bounds[i + 1]].reshape(-1) for i in range(len(lane_list))]

    segments = _resample_many(centres, per_lane(centre_grid)).reshape(-1, w, 2)
    side_fractions = per_lane(side_grid)
    lefts = _resample_many(_boundaries(lane_list, "left_boundary", 1.0), side_fractions).reshape(-1, w, 2)
    rights = _resample_many(_boundaries(lane_list, "right_boundary", -1.0), side_fractions).reshape(-1, w, 2)

    lane_index = {lane.id: i for i, lane in enumerate(lane_list)}
    mids = segments[:, w // 2]

    src, dst, rel = [], [], []
    # Within a lane.
    inner = np.flatnonzero(piece_idx[1:] > 0) + 1
    src += [inner - 1, inner]
    dst += [inner, inner - 1]
    rel += [np.full(len(inner), LaneRelation.SUCCESSOR), np.full(len(inner), LaneRelation.PREDECESSOR)]
    # Between lanes.
    pairs = [(lane_index[lane.id], lane_index[s]) for lane in lane_list for s in lane.successors if s in lane_index]
    pairs += [(lane_index[p], lane_index[lane.id]) for lane in lane_list for p in lane.predecessors
              if p in lane_index]
    if pairs:
        pairs_arr = np.unique(np.asarray(pairs), axis=0)
        a, b = last_piece[pairs_arr[:, 0]], first_piece[pairs_arr[:, 1]]
        src += [a, b]
        dst += [b, a]
        rel += [np.full(len(a), LaneRelation.SUCCESSOR), np.full(len(a), LaneRelation.PREDECESSOR)]
    for attr, relation in (("l_neighbor_id", LaneRelation.LEFT), ("r_neighbor_id", LaneRelation.RIGHT)):
        linked = np.array([(li, lane_index[getattr(lane, attr)]) for li, lane in enumerate(lane_list)
                           if getattr(lane, attr) is not None and getattr(lane, attr) in lane_index],
                          dtype=np.int64).reshape(-1, 2)
        a, b = _neighbour_edges(first_piece, counts, mids, linked[:, 0], linked[:, 1])
        src.append(a)
        dst.append(b)
        rel.append(np.full(len(a), relation))
    edges = np.stack([np.concatenate(src), np.concatenate(dst)], axis=1).astype(np.int32)
    edge_type = np.concatenate(rel).astype(np.int8)

    def lane_attr(name: str, dtype) -> np.ndarray:
        return np.array([getattr(lane, name) for lane in lane_list], dtype=dtype)[owner_idx]

    base = MapData(
        lane_segments=segments,
        lane_left=lefts,
        lane_right=rights,
        lane_ids=np.array([lane.id for lane in lane_list], dtype=str)[owner_idx],
        lane_piece=piece_idx.astype(np.int32),
        lane_type=lane_attr("lane_type", np.int8),
        turn_direction=lane_attr("turn_direction", np.int8),
        is_intersection=lane_attr("is_intersection", bool),
        has_traffic_control=lane_attr("has_traffic_control", bool),
        lane_edges=edges,
        lane_edge_type=edge_type,
        polygons=np.zeros((0, w, 2)),
        polygon_type=np.zeros(0, np.int8),
        polygon_ids=np.zeros(0, dtype=str),
    )
    return _with_polygons(base, hdmap, cfg)


def _with_polygons(base: MapData, hdmap: HDMap, cfg: MapConfig) -> MapData:
    """``base`` with the crosswalks, stop lines and junctions of ``hdmap``, each resampled to W points:
    outlines closed and spaced uniformly along the perimeter (``resample_polygon``), stop lines as
    open polylines (``resample_polyline``)."""
    w = cfg.segment_points
    outlines, grids, types, ids = [], [], [], []
    closed_grid = np.arange(w, dtype=np.float64) / w
    open_grid = np.linspace(0.0, 1.0, w)
    for kind, items, closed in ((PolygonType.CROSSWALK, hdmap.crosswalks, True),
                                (PolygonType.STOP_LINE, hdmap.stop_lines, False),
                                (PolygonType.JUNCTION, hdmap.junctions, True)):
        pts = [np.asarray(p, dtype=np.float64) for p in items.values()]
        for p in pts:
            if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 1:
                (resample_polygon if closed else resample_polyline)(p, w)  # raises its ShapeError
        if closed and pts:
            # resample_polygon: close an outline that does not already repeat its first vertex
            multi = np.array([p.shape[0] > 1 for p in pts])
            ends_meet = np.zeros(len(pts), dtype=bool)
            if multi.any():
                heads = np.stack([p[0] for p, m in zip(pts, multi) if m])
                tails = np.stack([p[-1] for p, m in zip(pts, multi) if m])
                ends_meet[multi] = np.isclose(heads, tails, rtol=0.0, atol=EPS_LENGTH).all(axis=1)
            pts = [np.concatenate([p, p[:1]], axis=0) if m and not e else p
                   for p, m, e in zip(pts, multi, ends_meet)]
        outlines += pts
        grids += [closed_grid if closed else open_grid] * len(pts)
        types += [kind] * len(pts)
        ids += list(items)
    polygons = _resample_many(outlines, grids).reshape(-1, w, 2) if outlines else np.zeros((0, w, 2))
    bad = ~np.isfinite(polygons).all(axis=(1, 2))
    if bad.any():  # an HDMap built in memory (e.g. from CommonRoad lanelets) skipped read_hdmap's checks
        i = int(np.flatnonzero(bad)[0])
        raise MapError(f"{PolygonType(types[i]).name.lower()} {ids[i]!r} has non-finite or overflowing points "
                       f"({outlines[i].tolist()[:4]}...)", path=hdmap.source,
                       field=f"{PolygonType(types[i]).name}/{ids[i]}")
    return dataclasses.replace(
        base, polygons=polygons, polygon_type=np.asarray(types, dtype=np.int8),
        polygon_ids=np.asarray(ids, dtype=str) if ids else np.zeros(0, dtype=str),
    ).validate("segment_map")


# --------------------------------------------------------------------------- distances
_BRUTE_FORCE_ELEMENTS = 2048  # up to this many elements, exact distances to all beat the index
_LARGE_ELEMENT_RADIUS = 200.0  # [m] elements larger than this are always candidates (not in the tree)
_SLACK = 1e-3  # [m] margin on the candidate bound against rounding (the bound is only a prefilter)


@dataclasses.dataclass(frozen=True, eq=False)
class _ElementIndex:
    """Spatial index over polylines [L,W,2]: each one's bounding circle (bbox centre, radius)."""

    tree: cKDTree | None  # over the centres of the finite elements with radius <= _LARGE_ELEMENT_RADIUS
    in_tree: np.ndarray  # [l] element index of each tree point
    centres: np.ndarray  # [L,2] [m]
    radii: np.ndarray  # [L] [m] max distance from the centre to the element's points
    max_tree_radius: float
    large: np.ndarray  # element indices always taken as candidates

    @classmethod
    def build(cls, polylines: np.ndarray) -> "_ElementIndex":
        lo, hi = polylines.min(axis=1), polylines.max(axis=1)
        centres = 0.5 * (lo + hi)
        radii = np.sqrt(((polylines - centres[:, None]) ** 2).sum(axis=-1)).max(axis=1)
        # Large or non-finite elements stay out of the tree and are always candidates.
        small = (radii <= _LARGE_ELEMENT_RADIUS) & np.isfinite(centres).all(axis=1)
        in_tree = np.flatnonzero(small)
        tree = cKDTree(centres[in_tree]) if len(in_tree) else None
        return cls(tree=tree, in_tree=in_tree, centres=centres, radii=radii,
                   max_tree_radius=float(radii[in_tree].max()) if len(in_tree) else 0.0,
                   large=np.flatnonzero(~small))

    def candidates(self, points: np.ndarray, max_distance: float) -> np.ndarray:
        """Sorted indices of the elements that may lie within ``max_distance`` of any of ``points`` [P,2]:
        a superset of those that do (distance >= |point - centre| - radius)."""
        points = points[np.isfinite(points).all(axis=1)]  # a NaN centre is near nothing
        found = [self.large]
        if self.tree is not None and len(points):
            hits = self.tree.query_ball_point(points, max_distance + self.max_tree_radius + _SLACK)
            found += [self.in_tree[np.asarray(h, dtype=np.int64)] for h in hits]
        cand = np.unique(np.concatenate(found))
        if not len(points):
            return cand[:0]
        gap = np.linalg.norm(points[:, None, :] - self.centres[cand][None], axis=-1).min(axis=0) - self.radii[cand]
        return cand[gap <= max_distance + _SLACK]


# MapData id -> (weak reference to it, lane index, polygon index); an entry goes with its MapData.
_INDEXES: dict[int, tuple[weakref.ref, _ElementIndex | None, _ElementIndex | None]] = {}


def _indexes(map_data: MapData) -> tuple[_ElementIndex | None, _ElementIndex | None]:
    key = id(map_data)
    hit = _INDEXES.get(key)
    if hit is not None and hit[0]() is map_data:
        return hit[1], hit[2]

    def forget(ref: weakref.ref, key: int = key) -> None:
        if _INDEXES.get(key, (None,))[0] is ref:
            del _INDEXES[key]

    lanes = _ElementIndex.build(map_data.lane_segments) if map_data.num_lanes else None
    polys = _ElementIndex.build(map_data.polygons) if map_data.num_polygons else None
    _INDEXES[key] = (weakref.ref(map_data, forget), lanes, polys)
    log.debug("built the spatial index of a map with %d lane segments and %d polygons",
              map_data.num_lanes, map_data.num_polygons)
    return lanes, polys


def _distances_within(points: np.ndarray, polylines: np.ndarray, index: _ElementIndex | None,
                      max_distance: float) -> np.ndarray:
    """[P,L]: exact distances where <= max_distance, inf elsewhere; exact only on the candidates."""
    out = np.full((len(points), polylines.shape[0]), np.inf)
    if polylines.shape[0] == 0 or len(points) == 0:
        return out
    if index is None or polylines.shape[0] <= _BRUTE_FORCE_ELEMENTS:
        cand = np.arange(polylines.shape[0])
    else:
        cand = index.candidates(points, max_distance)
    # The origin of the whole set, so that the values equal those of the exact computation.
    d = point_segment_distance(points, polylines[cand], origin=polylines[0, 0])
    out[:, cand] = np.where(d <= max_distance, d, np.inf)
    return out


def element_distances(map_data: MapData, centers: np.ndarray,
                      max_distance: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Shortest distance [m] from each of ``centers`` [P,2] to every lane segment [P,L] and polygon [P,Q].

    With ``max_distance`` [m], the distances of the elements within it are exact (bit-identical
    to ``max_distance=None``) and every element beyond it gets ``np.inf`` (so does every
    element for a non-finite centre, whose exact distances would be NaN); only the candidates
    of a spatial index (built on the first call for this ``map_data`` object and reused while
    it lives) are computed, so a crop of a whole real-size map costs milliseconds. Arrays of
    a ``MapData`` must not be modified in place after the first call.
    """
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    if max_distance is None:
        lanes = point_segment_distance(centers, map_data.lane_segments) if map_data.num_lanes \
            else np.zeros((len(centers), 0))
        polys = point_segment_distance(centers, map_data.polygons) if map_data.num_polygons \
            else np.zeros((len(centers), 0))
        return lanes, polys
    if not max_distance >= 0:
        raise ConfigError(f"max_distance must be >= 0 m or None, got {max_distance!r}")
    lane_index, poly_index = _indexes(map_data) if (map_data.num_lanes > _BRUTE_FORCE_ELEMENTS
                                                    or map_data.num_polygons > _BRUTE_FORCE_ELEMENTS) else (None, None)
    return (_distances_within(centers, map_data.lane_segments, lane_index, max_distance),
            _distances_within(centers, map_data.polygons, poly_index, max_distance))


def crop_map(map_data: MapData, center: np.ndarray, radius: float) -> MapData:
    """Keep the lane segments and polygons whose polyline passes within ``radius`` [m] of ``center`` [2]."""
    lanes, polys = element_distances(map_data, center, max_distance=radius)
    return map_subset(map_data, np.flatnonzero(lanes[0] <= radius), np.flatnonzero(polys[0] <= radius))


def map_subset(map_data: MapData, lanes: np.ndarray, polygons: np.ndarray) -> MapData:
    """The lane segments ``lanes`` [l] and polygons ``polygons`` [p] (sorted indices) of ``map_data``.

    Lane-graph edges between kept segments are re-indexed; the others are dropped.
    """
    new_index = np.full(map_data.num_lanes, -1, dtype=np.int64)
    new_index[lanes] = np.arange(len(lanes))
    e = map_data.lane_edges
    edge_keep = (new_index[e[:, 0]] >= 0) & (new_index[e[:, 1]] >= 0) if len(e) else np.zeros(0, bool)
    return MapData(
        lane_segments=map_data.lane_segments[lanes],
        lane_left=map_data.lane_left[lanes],
        lane_right=map_data.lane_right[lanes],
        lane_ids=map_data.lane_ids[lanes],
        lane_piece=map_data.lane_piece[lanes],
        lane_type=map_data.lane_type[lanes],
        turn_direction=map_data.turn_direction[lanes],
        is_intersection=map_data.is_intersection[lanes],
        has_traffic_control=map_data.has_traffic_control[lanes],
        lane_edges=new_index[e[edge_keep]].astype(np.int32).reshape(-1, 2),
        lane_edge_type=map_data.lane_edge_type[edge_keep],
        polygons=map_data.polygons[polygons],
        polygon_type=map_data.polygon_type[polygons],
        polygon_ids=map_data.polygon_ids[polygons],
    )
