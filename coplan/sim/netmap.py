"""SUMO network -> V2X-Seq HD map (``coplan.data.hdmap.HDMap``).

``net_to_hdmap`` reads any SUMO ``.net.xml`` (the presets of ``coplan.sim.networks`` or an
OpenStreetMap import) with sumolib and builds the lane graph the V2X-Seq map JSON holds::

    from coplan.sim.netmap import net_to_hdmap, write_net_hdmap
    hdmap = net_to_hdmap("net.net.xml")
    write_net_hdmap("net.net.xml", "maps/yizhuang_sim.json")

What becomes what:

* **Lanes.** Every lane a road vehicle may use: sidewalks and other pedestrian-only lanes,
  rail-only lanes, crossings and walking areas are left out; a lane that admits bicycles
  but no motor vehicle is ``LaneType.BIKING``, any other kept lane ``CITY_DRIVING``. The
  lane id is the SUMO lane id itself (``{edge}_{index}``, internal lanes start with
  ``:``), so ids are stable for a given net file and can be handed to libsumo.
  The centreline is SUMO's lane shape; the left/right boundaries are the shape offset by
  +-width/2 (left = left of the driving direction).
* **Junction lanes.** SUMO's internal lanes (the paths through a junction, ids ``:...``)
  are lanes too. ``turn_direction`` comes from the connection's ``dir`` (``s`` -> NONE,
  ``l``/``L`` -> LEFT, ``r``/``R`` -> RIGHT, ``t`` -> UTURN). ``is_intersection`` is True
  for the internal lanes of an *intersection*: a junction, not a dead end, whose road
  edges reach at least three other nodes. Internal lanes of a mere lane-count change (a
  turn bay opening, an OSM geometry node) are kept in the graph with
  ``is_intersection=False``.
* **Graph.** Successors follow SUMO's connections: lane -> internal (via) lane -> ...
  -> lane, or lane -> lane where a net has no internal links; predecessors are the
  inverse. Left/right neighbours are the adjacent lanes of the same edge (SUMO lane index
  0 is the rightmost) of the same lane type; internal lanes have no neighbours (SUMO does
  not change lanes inside a junction). A lane with a degenerate shape (all points equal,
  which netconvert makes for some 0.1 m internal lanes) is dropped and its predecessors
  are linked to its successors.
* **Traffic control.** ``has_traffic_control`` is True for lanes whose connections a
  traffic light controls, and for the internal lanes those connections lead through.
* **Stop lines** (id ``stop_{lane id}``): a segment across the end of every kept lane
  that enters an intersection of a controlled type (traffic light, priority, stop,
  right-before-left, all-way stop), from its left to its right edge.
* **Crosswalks** (id = the SUMO crossing edge id, e.g. ``:C_c0``): the crossing's shape
  widened by its width: a closed polygon, 4 points for the usual straight crossing.
* **Junctions** (id = the SUMO junction id): the shape of every intersection.

Frame: SUMO nets store coordinates with the ``location netOffset`` already added
(``net = projected + netOffset``). The map is in the net's coordinates exactly as sumolib
returns them; subtract ``netOffset`` (``sumolib.net.Net.getLocationOffset()``) to get back
to the projected (e.g. UTM) frame. The presets of ``coplan.sim.networks`` have
``netOffset = 0,0`` and UTM-like coordinates, so both frames coincide there.
"""
from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from coplan.data.hdmap import HDMap, Lane, write_hdmap
from coplan.errors import ConfigError, CoplanError, MapError
from coplan.geometry import points_in_polygon, resample_polyline
from coplan.types import LaneType, TurnDirection

log = logging.getLogger(__name__)

# SUMO vehicle classes that make a lane a road lane for cars (CITY_DRIVING) ...
_CAR_CLASSES = frozenset({
    "passenger", "private", "taxi", "bus", "coach", "delivery", "truck", "trailer",
    "motorcycle", "evehicle", "emergency", "authority", "army", "vip", "hov",
})
# ... and the light classes that alone make it a BIKING lane.
_LIGHT_CLASSES = frozenset({"bicycle", "moped", "scooter"})
_ROAD_CLASSES = _CAR_CLASSES | _LIGHT_CLASSES

# SUMO connection ``dir`` -> TurnDirection ("invalid" and anything unknown -> NONE).
_TURN = {"s": TurnDirection.NONE, "l": TurnDirection.LEFT, "L": TurnDirection.LEFT,
         "r": TurnDirection.RIGHT, "R": TurnDirection.RIGHT, "t": TurnDirection.UTURN}

# Junction types that are intersections (stop lines, junction polygons, is_intersection).
_INTERSECTION_TYPES = frozenset({
    "traffic_light", "traffic_light_unregulated", "traffic_light_right_on_red", "priority",
    "priority_stop", "right_before_left", "left_before_right", "allway_stop",
})

_EPS = 1e-6  # [m] points closer than this are duplicates
_MITER_LIMIT = 2.0  # longest vertex offset, in units of |offset|, at sharp joints


# ---------------------------------------------------------------------- geometry
def offset_polyline(points: np.ndarray, offset: float) -> np.ndarray:
    """Polyline shifted ``offset`` metres to its left (negative: right), vectorised.

    points [N,2] (N >= 2, no repeated consecutive points) -> [N,2]. End vertices move
    along their segment's normal; an inner vertex moves along the average of its two
    segments' normals, lengthened by 1/cos(half the turn angle) so that it stays exactly
    ``|offset|`` from both segments (capped at ``_MITER_LIMIT`` times at sharp joints).
    """
    p = np.asarray(points, dtype=np.float64)
    d = np.diff(p, axis=0)
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    seg_normal = np.stack([-u[:, 1], u[:, 0]], axis=1)  # [N-1,2] left normals
    normal = np.empty_like(p)
    normal[0] = seg_normal[0]
    normal[-1] = seg_normal[-1]
    if p.shape[0] > 2:
        mid = seg_normal[:-1] + seg_normal[1:]
        mid_len = np.linalg.norm(mid, axis=1, keepdims=True)
        # a full reversal has no average normal: keep the incoming segment's one
        mid = np.where(mid_len > 1e-9, mid / np.where(mid_len > 1e-9, mid_len, 1.0), seg_normal[:-1])
        cos_half = np.einsum("ij,ij->i", mid, seg_normal[1:])[:, None]
        normal[1:-1] = mid / np.clip(cos_half, 1.0 / _MITER_LIMIT, 1.0)
    return p + offset * normal


def _clean_shape(shape) -> np.ndarray:
    """[N,2] float64 with consecutive duplicate points removed (may leave a single point)."""
    p = np.asarray(shape, dtype=np.float64)[:, :2]
    if p.shape[0] < 2:
        return p
    keep = np.ones(p.shape[0], dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(p, axis=0), axis=1) > _EPS
    return p[keep]


def _cross_segment(centerline: np.ndarray, width: float) -> np.ndarray:
    """[2,2] segment across the end of a lane, from its left to its right edge."""
    end = centerline[-1]
    u = centerline[-1] - centerline[-2]
    u = u / np.linalg.norm(u)
    left = np.array([-u[1], u[0]])
    return np.stack([end + 0.5 * width * left, end - 0.5 * width * left])


# ---------------------------------------------------------------------- reading
def _read_net(net_path: Path):
    try:
        import sumolib
    except ImportError as exc:
        raise CoplanError("sumolib is needed to read SUMO networks; pip install sumolib "
                          "eclipse-sumo") from exc
    if not net_path.is_file():
        raise ConfigError(f"SUMO network {str(net_path)!r} does not exist")
    try:
        return sumolib.net.readNet(str(net_path), withInternal=True, withPedestrianConnections=True)
    except Exception as exc:  # sumolib raises assorted parser errors
        raise ConfigError(f"{str(net_path)!r} is not a readable SUMO network: "
                          f"{type(exc).__name__}: {exc}") from exc


def _lane_type(lane) -> LaneType | None:
    perms = set(lane.getPermissions())
    if not perms & _ROAD_CLASSES:
        return None
    return LaneType.CITY_DRIVING if perms & _CAR_CLASSES else LaneType.BIKING


def _is_intersection(node) -> bool:
    """A junction of an intersection type whose road edges reach >= 3 other nodes."""
    if node is None or node.getType() not in _INTERSECTION_TYPES:
        return False
    others = set()
    for edge in list(node.getIncoming()) + list(node.getOutgoing()):
        if edge.getFunction() != "" or not any(_lane_type(l) is not None for l in edge.getLanes()):
            continue
        for end in (edge.getFromNode(), edge.getToNode()):
            if end is not None and end.getID() != node.getID():
                others.add(end.getID())
    return len(others) >= 3


def _internal_node(lane, net):
    """Junction an internal lane lies in (from its outgoing connection, else from its id)."""
    for conn in lane.getOutgoing():
        node = conn.getToLane().getEdge().getFromNode()
        if node is not None:
            return node
    jid = lane.getID()[1:].rsplit("_", 2)[0]
    return net.getNode(jid) if net.hasNode(jid) else None


# ---------------------------------------------------------------------- conversion
def net_to_hdmap(net_path: str | Path, *,
                 buildings: str | Path | Sequence[np.ndarray] | None = None) -> HDMap:
    """Convert a SUMO network into an ``HDMap`` (see the module docstring for the rules).

    Args:
        net_path:  a SUMO ``.net.xml`` (or ``.net.xml.gz``).
        buildings: optional building footprints (a SUMO polygon file, or [N,2] arrays) of
            the same net. The HD map has no building layer; they are only checked: a
            ConfigError if none lies within the net's bounding box (a file for another
            net or another frame), a logged warning for footprints that cover a lane.
    Returns:
        HDMap with ``source`` = ``net_path``.
    Raises:
        ConfigError: the file is missing or is not a SUMO network; buildings off the net.
        MapError: the net yields no vehicle lane at all.
    """
    path = Path(net_path)
    net = _read_net(path)

    # 1. kept lanes, their shapes and types
    shapes: dict[str, np.ndarray] = {}
    widths: dict[str, float] = {}
    types: dict[str, LaneType] = {}
    lanes_by_id: dict[str, object] = {}
    normal_edges = []
    for edge in net.getEdges(withInternal=True):
        func = edge.getFunction()
        if func not in ("", "internal"):
            continue
        if func == "":
            normal_edges.append(edge)
        for lane in edge.getLanes():
            lt = _lane_type(lane)
            if lt is None:
                continue
            lid = lane.getID()
            lanes_by_id[lid] = lane
            shapes[lid] = _clean_shape(lane.getShape())
            widths[lid] = float(lane.getWidth())
            types[lid] = lt
    if not lanes_by_id:
        raise MapError("the SUMO network holds no lane a road vehicle may use", path=path)

    # 2. successors through connections (lane -> via lane -> ... -> lane), directions, TLS
    succ: dict[str, list[str]] = {lid: [] for lid in lanes_by_id}
    turn: dict[str, TurnDirection] = {}
    controlled: set[str] = set()
    for lid, lane in lanes_by_id.items():
        for conn in lane.getOutgoing():
            nxt = conn.getViaLaneID() or conn.getToLane().getID()
            if lid.startswith(":") and lid not in turn:
                turn[lid] = _TURN.get(conn.getDirection(), TurnDirection.NONE)
            if conn.getTLSID():
                controlled.add(lid)
                if conn.getViaLaneID():
                    controlled.add(conn.getViaLaneID())
            if nxt in lanes_by_id and nxt not in succ[lid]:
                succ[lid].append(nxt)
    # internal lanes reached through a controlled link are controlled too
    stack = [lid for lid in controlled if lid.startswith(":")]
    while stack:
        for nxt in succ[stack.pop()]:
            if nxt.startswith(":") and nxt not in controlled:
                controlled.add(nxt)
                stack.append(nxt)

    # 3. predecessors; drop degenerate lanes, linking their predecessors to their successors
    pred: dict[str, list[str]] = {lid: [] for lid in lanes_by_id}
    for lid, ss in succ.items():
        for s in ss:
            pred[s].append(lid)
    degenerate = [lid for lid, s in shapes.items() if s.shape[0] < 2]
    for lid in degenerate:
        for p in pred[lid]:
            i = succ[p].index(lid)
            succ[p][i:i + 1] = [s for s in succ[lid] if s not in succ[p] and s != p]
        for s in succ[lid]:
            i = pred[s].index(lid)
            pred[s][i:i + 1] = [p for p in pred[lid] if p not in pred[s] and p != s]
        for table in (succ, pred, shapes, widths, types, lanes_by_id):
            del table[lid]
    if degenerate:
        log.debug("dropped %d degenerate lanes: %s", len(degenerate), degenerate[:5])

    # 4. neighbours within normal edges (same lane type only)
    left_of: dict[str, str] = {}
    right_of: dict[str, str] = {}
    for edge in normal_edges:
        ordered = sorted(edge.getLanes(), key=lambda l: l.getIndex())
        for a, b in zip(ordered[:-1], ordered[1:]):  # b is directly left of a
            ia, ib = a.getID(), b.getID()
            if ia in lanes_by_id and ib in lanes_by_id and types[ia] == types[ib]:
                left_of[ia] = ib
                right_of[ib] = ia

    # 5. intersections
    intersection_cache: dict[str, bool] = {}

    def intersection(node) -> bool:
        if node is None:
            return False
        key = node.getID()
        if key not in intersection_cache:
            intersection_cache[key] = _is_intersection(node)
        return intersection_cache[key]

    # 6. lanes
    lanes: dict[str, Lane] = {}
    stop_lines: dict[str, np.ndarray] = {}
    for lid, lane in lanes_by_id.items():
        centre = shapes[lid]
        half = 0.5 * widths[lid]
        internal = lid.startswith(":")
        in_junction = internal and intersection(_internal_node(lane, net))
        lanes[lid] = Lane(
            id=lid,
            has_traffic_control=lid in controlled,
            lane_type=types[lid],
            turn_direction=turn.get(lid, TurnDirection.NONE) if internal else TurnDirection.NONE,
            is_intersection=bool(in_junction),
            l_neighbor_id=left_of.get(lid),
            r_neighbor_id=right_of.get(lid),
            predecessors=tuple(pred[lid]),
            successors=tuple(succ[lid]),
            centerline=centre,
            left_boundary=offset_polyline(centre, half),
            right_boundary=offset_polyline(centre, -half),
        )
        if not internal and succ[lid] and intersection(lane.getEdge().getToNode()):
            stop_lines[f"stop_{lid}"] = _cross_segment(centre, widths[lid])

    # 7. crosswalks and junction polygons
    crosswalks: dict[str, np.ndarray] = {}
    for edge in net.getEdges(withInternal=True):
        if edge.getFunction() != "crossing":
            continue
        lane = edge.getLanes()[0]
        centre = _clean_shape(lane.getShape())
        if centre.shape[0] < 2:
            continue
        half = 0.5 * float(lane.getWidth())
        crosswalks[edge.getID()] = np.concatenate(
            [offset_polyline(centre, half), offset_polyline(centre, -half)[::-1]], axis=0)
    junctions: dict[str, np.ndarray] = {}
    for node in net.getNodes():
        if not intersection(node):
            continue
        shape = _clean_shape(node.getShape()) if node.getShape() else np.zeros((0, 2))
        if shape.shape[0] > 3 and np.linalg.norm(shape[0] - shape[-1]) <= _EPS:
            shape = shape[:-1]
        if shape.shape[0] >= 3:
            junctions[node.getID()] = shape

    hdmap = HDMap(lanes=lanes, stop_lines=stop_lines, crosswalks=crosswalks,
                  junctions=junctions, source=path)
    if buildings is not None:
        _check_buildings(hdmap, buildings, net)
    log.info("%s: %d lanes (%d in intersections), %d stop lines, %d crosswalks, %d junctions",
             path.name, len(lanes), sum(l.is_intersection for l in lanes.values()),
             len(stop_lines), len(crosswalks), len(junctions))
    return hdmap


def _check_buildings(hdmap: HDMap, buildings, net) -> None:
    if isinstance(buildings, (str, Path)):
        from coplan.sim.networks import load_buildings
        polys = load_buildings(buildings)
    else:
        polys = [np.asarray(b, dtype=np.float64) for b in buildings]
    if not polys:
        return
    (xmin, ymin), (xmax, ymax) = net.getBBoxXY()
    inside = [b for b in polys
              if b[:, 0].max() >= xmin and b[:, 0].min() <= xmax
              and b[:, 1].max() >= ymin and b[:, 1].min() <= ymax]
    if not inside:
        raise ConfigError(f"none of the {len(polys)} buildings lies within the network's bounds "
                          f"x [{xmin:.1f}, {xmax:.1f}], y [{ymin:.1f}, {ymax:.1f}]; they belong to "
                          "another net or another coordinate frame")
    # lane centrelines sampled about every metre
    samples = []
    for lane in hdmap.lanes.values():
        c = lane.centerline
        length = float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum())
        samples.append(resample_polyline(c, max(2, int(length) + 1)))
    pts = np.concatenate(samples, axis=0)
    covering = 0
    for b in inside:
        near = ((pts[:, 0] >= b[:, 0].min()) & (pts[:, 0] <= b[:, 0].max())
                & (pts[:, 1] >= b[:, 1].min()) & (pts[:, 1] <= b[:, 1].max()))
        if near.any() and points_in_polygon(pts[near], b).any():
            covering += 1
    if covering:
        log.warning("%d of %d buildings cover a lane centreline", covering, len(polys))


def write_net_hdmap(net_path: str | Path, json_path: str | Path, *,
                    buildings: str | Path | Sequence[np.ndarray] | None = None) -> HDMap:
    """Convert ``net_path`` (see ``net_to_hdmap``) and write it as V2X-Seq map JSON."""
    hdmap = net_to_hdmap(net_path, buildings=buildings)
    out = Path(json_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_hdmap(hdmap, out)
    return hdmap
