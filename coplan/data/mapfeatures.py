"""HD map -> model-ready ``MapData``: 21-point lane segments, polygons, the segment lane graph.

``segment_map`` cuts a whole ``HDMap`` once (it is the costly part); ``crop_map`` then
keeps the elements within a radius of a point for each sample, which is a vectorised
distance test and an index remap.
"""
from __future__ import annotations

import dataclasses
import logging

import numpy as np

from coplan.config import MapConfig
from coplan.data.hdmap import HDMap, Lane
from coplan.geometry import (point_segment_distance, polyline_heading, resample_at, resample_polygon,
                             resample_polyline, split_polyline)
from coplan.types import LaneRelation, MapData, PolygonType

log = logging.getLogger(__name__)

DEFAULT_HALF_WIDTH = 1.75  # [m] used only for lanes whose file gives no boundary


def _offset_polyline(points: np.ndarray, offset: float) -> np.ndarray:
    """[N,2] -> [N,2] shifted ``offset`` metres to the left of the driving direction."""
    heading = polyline_heading(points)
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    return points + offset * normal


def _lane_pieces(lane: Lane, cfg: MapConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre/left/right pieces of one lane, each [S,W,2]; boundaries cut at the same arc fractions."""
    centre, fractions = split_polyline(lane.centerline, cfg.segment_length, cfg.segment_points)
    w = cfg.segment_points
    grid = np.linspace(fractions[:, :1], fractions[:, 1:], w, axis=1)[..., 0]  # [S,W] arc fractions
    sides = []
    for boundary, sign in ((lane.left_boundary, 1.0), (lane.right_boundary, -1.0)):
        if boundary.shape[0] < 2:
            # The file has no boundary: derive one at a nominal half width (documented fallback).
            boundary = _offset_polyline(lane.centerline, sign * DEFAULT_HALF_WIDTH)
        sides.append(resample_at(boundary, grid))
    return centre, sides[0], sides[1]


def segment_map(hdmap: HDMap, cfg: MapConfig = MapConfig()) -> MapData:
    """Cut every lane of ``hdmap`` into pieces of <= ``cfg.segment_length`` m of W points.

    Lane graph on pieces: consecutive pieces of one lane are successor/predecessor; the
    last piece of a lane links to the first piece of each successor lane; the left/right
    neighbour of a piece is the neighbour lane's piece whose midpoint is nearest.
    References to lanes absent from the map (maps are cut at their borders) are dropped.
    """
    lane_list = list(hdmap.lanes.values())
    centres, lefts, rights, owner, piece = [], [], [], [], []
    for li, lane in enumerate(lane_list):
        c, lft, rgt = _lane_pieces(lane, cfg)
        centres.append(c)
        lefts.append(lft)
        rights.append(rgt)
        owner.append(np.full(len(c), li))
        piece.append(np.arange(len(c)))
    w = cfg.segment_points
    if not lane_list:
        base = MapData.empty(w)
        segments = np.zeros((0, w, 2))
        return _with_polygons(base, hdmap, cfg, segments)
    segments = np.concatenate(centres)
    owner_idx = np.concatenate(owner)
    piece_idx = np.concatenate(piece)
    first_piece = np.zeros(len(lane_list), dtype=np.int64)
    counts = np.array([len(c) for c in centres])
    first_piece[1:] = np.cumsum(counts)[:-1]
    last_piece = first_piece + counts - 1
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
        for li, lane in enumerate(lane_list):
            nid = getattr(lane, attr)
            if nid is None or nid not in lane_index:
                continue
            mine = np.arange(first_piece[li], last_piece[li] + 1)
            theirs = np.arange(first_piece[lane_index[nid]], last_piece[lane_index[nid]] + 1)
            d = np.linalg.norm(mids[mine, None] - mids[None, theirs], axis=-1)
            src.append(mine)
            dst.append(theirs[d.argmin(axis=1)])
            rel.append(np.full(len(mine), relation))
    edges = np.stack([np.concatenate(src), np.concatenate(dst)], axis=1).astype(np.int32)
    edge_type = np.concatenate(rel).astype(np.int8)

    lane_attr = lambda name, dtype: np.array([getattr(lane_list[i], name) for i in owner_idx], dtype=dtype)  # noqa: E731
    base = MapData(
        lane_segments=segments,
        lane_left=np.concatenate(lefts),
        lane_right=np.concatenate(rights),
        lane_ids=np.array([lane_list[i].id for i in owner_idx], dtype=str),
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
    return _with_polygons(base, hdmap, cfg, segments)


def _with_polygons(base: MapData, hdmap: HDMap, cfg: MapConfig, segments: np.ndarray) -> MapData:
    w = cfg.segment_points
    polys, types, ids = [], [], []
    for kind, items, closed in ((PolygonType.CROSSWALK, hdmap.crosswalks, True),
                                (PolygonType.STOP_LINE, hdmap.stop_lines, False),
                                (PolygonType.JUNCTION, hdmap.junctions, True)):
        for pid, pts in items.items():
            polys.append(resample_polygon(pts, w) if closed else resample_polyline(pts, w))
            types.append(kind)
            ids.append(pid)
    return dataclasses.replace(
        base,
        polygons=np.stack(polys) if polys else np.zeros((0, w, 2)),
        polygon_type=np.asarray(types, dtype=np.int8),
        polygon_ids=np.asarray(ids, dtype=str) if ids else np.zeros(0, dtype=str),
    ).validate("segment_map")


def element_distances(map_data: MapData, centers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shortest distance [m] from each of ``centers`` [P,2] to every lane segment [P,L] and polygon [P,Q]."""
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    lanes = point_segment_distance(centers, map_data.lane_segments) if map_data.num_lanes \
        else np.zeros((len(centers), 0))
    polys = point_segment_distance(centers, map_data.polygons) if map_data.num_polygons \
        else np.zeros((len(centers), 0))
    return lanes, polys


def crop_map(map_data: MapData, center: np.ndarray, radius: float) -> MapData:
    """Keep the lane segments and polygons whose polyline passes within ``radius`` [m] of ``center`` [2]."""
    lanes, polys = element_distances(map_data, center)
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
