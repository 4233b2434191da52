#!/usr/bin/env python
"""Synthetic V2X-Seq HD maps at the size and structure of the released ones.

    python bench/synthetic_map.py OUT.json [--lanes 24827] [--crosswalks 955] [--junctions 969]
        [--points-per-lane 11] [--seed 0] [--center 417800 4731100]

The released ``maps/yizhuang_hdmap1.json`` is 40.9 MB, with 24,827 lanes, 955 crosswalks and
969 junctions (docs/v2x-seq-tfd.md). The defaults here give a file of that size and those
counts: with ``--points-per-lane 11`` (11 points in each of a lane's centreline and two
boundaries) the file is about 41 MB; ``--points-per-lane 200`` is the stress case (about
0.6 GB). The JSON layout is the one ``coplan.data.hdmap.read_hdmap`` reads (LANE,
STOPLINE, CROSSWALK, JUNCTION; points as strings "(x, y)" with 15 significant digits, like
"(417895.771893686, 4731622.87330196)"; a missing neighbour is "None").

What the map holds (every length in metres):
  * junctions on a square grid of pitch ``block`` (250 m): the first ``junctions`` cells of a
    C x R grid (C = ceil(sqrt(junctions))) in row-major order, the grid centred on
    ``center``; each JUNCTION polygon is a 12-point outline of a 40 m square with rounded
    corners;
  * a two-way road between every two neighbouring junctions, ``lanes_per_direction`` lanes of
    3.5 m per direction, with a gentle lateral wobble (up to 1 m), each lane cut along the
    road into 1..m consecutive HD-map lanes so that the lane count comes out exactly;
  * connector lanes inside every junction (``is_intersection``): straight (lane l -> lane l
    of the opposite road), left (innermost lane -> innermost), right (outermost ->
    outermost) as cubic Bezier curves, and U-turns (innermost -> innermost of the same road)
    where the lane count asks for a few more lanes;
  * topology that references itself: predecessors / successors between consecutive lanes of
    a road and through the connectors, left / right neighbours between the lanes of one
    direction and between side-by-side straight connectors;
  * a STOPLINE across the incoming lanes of every approach; CROSSWALKs across the roads at
    randomly chosen approaches (then mid-block, if more are asked for than approaches);
  * 80 % of the junctions are signalised: their connectors and the road lanes that end at
    them have ``has_traffic_control``.
Point coordinates carry a 2 mm Gaussian jitter so that they have many decimals. The output
is deterministic for a seed (same arguments, same bytes).
"""
from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REAL_LANES, REAL_CROSSWALKS, REAL_JUNCTIONS = 24_827, 955, 969  # yizhuang_hdmap1.json
DEFAULT_POINTS_PER_LANE = 11  # gives a file of about 40.9 MB at the real counts
DEFAULT_CENTER = (417_800.0, 4_731_100.0)  # [m] near the V2X-Seq example scenes (yizhuang#4, #12)
LANE_WIDTH = 3.5  # [m]
JUNCTION_HALF = 20.0  # [m] half side of a junction's square
JITTER = 0.002  # [m] standard deviation of the per-point jitter


@dataclass
class _Lane:
    id: str
    centre: np.ndarray  # [N,2] local [m]
    left: np.ndarray
    right: np.ndarray
    turn: str = "NONE"
    is_intersection: bool = False
    traffic_control: bool = False
    l_neighbor: str | None = None
    r_neighbor: str | None = None
    predecessors: list[str] = field(default_factory=list)
    successors: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class SyntheticMapInfo:
    """What ``write_synthetic_map`` wrote: counts, the bounds of the points and the file size."""

    path: Path
    lanes: int
    stop_lines: int
    crosswalks: int
    junctions: int
    points_per_lane: int
    bytes: int
    bounds: tuple[float, float, float, float]  # (xmin, ymin, xmax, ymax) [m]


def _bezier(p0, t0, p3, t3, num: int) -> tuple[np.ndarray, np.ndarray]:
    """Cubic Bezier from p0 leaving along unit t0 to p3 arriving along unit t3 [m].

    Returns points [num,2] and unit left normals [num,2].
    """
    chord = float(np.linalg.norm(p3 - p0))
    handle = max(0.4 * chord, 8.0)
    p1, p2 = p0 + handle * t0, p3 - handle * t3
    u = np.linspace(0.0, 1.0, num)[:, None]
    pts = (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * p1 + 3 * (1 - u) * u ** 2 * p2 + u ** 3 * p3
    der = 3 * (1 - u) ** 2 * (p1 - p0) + 6 * (1 - u) * u * (p2 - p1) + 3 * u ** 2 * (p3 - p2)
    der /= np.linalg.norm(der, axis=1, keepdims=True)
    return pts, np.stack([-der[:, 1], der[:, 0]], axis=1)


def build_synthetic_map(*, lanes: int = REAL_LANES, crosswalks: int = REAL_CROSSWALKS,
                        junctions: int = REAL_JUNCTIONS, points_per_lane: int = DEFAULT_POINTS_PER_LANE,
                        lanes_per_direction: int = 2, block: float = 250.0, seed: int = 0,
                        center: tuple[float, float] = DEFAULT_CENTER) -> dict:
    """The map as a JSON-ready dict (see the module docstring); global coordinates [m].

    Raises:
        ValueError: when ``lanes`` is too small for the roads and connectors of
            ``junctions`` junctions, or more crosswalks are asked for than there are sites.
    """
    if junctions < 1 or points_per_lane < 2 or lanes_per_direction < 1:
        raise ValueError("need junctions >= 1, points_per_lane >= 2 and lanes_per_direction >= 1")
    rng = np.random.default_rng(seed)
    k, n = lanes_per_direction, points_per_lane
    cols = math.ceil(math.sqrt(junctions))
    rows = math.ceil(junctions / cols)
    cells = [(i // cols, i % cols) for i in range(junctions)]  # (row, col)
    cell_index = {c: i for i, c in enumerate(cells)}
    origin = -0.5 * block * np.array([cols - 1, rows - 1])
    jpos = np.array([origin + block * np.array([c, r]) for r, c in cells])  # [J,2] local
    signalised = rng.random(junctions) < 0.8
    roads = [(cell_index[(r, c)], cell_index[(r, c + 1)]) for r, c in cells if (r, c + 1) in cell_index]
    roads += [(cell_index[(r, c)], cell_index[(r + 1, c)]) for r, c in cells if (r + 1, c) in cell_index]

    # Approaches: per junction, the roads that touch it; "in" lanes end there, "out" lanes start there.
    approaches: list[list[tuple[int, int]]] = [[] for _ in range(junctions)]  # (road, direction sign)
    for ri, (a, b) in enumerate(roads):
        approaches[b].append((ri, +1))  # forward lanes (a -> b) end at b
        approaches[a].append((ri, -1))  # backward lanes (b -> a) end at a

    def turn_of(e_in: np.ndarray, e_out: np.ndarray) -> str:
        dot, cross = float(e_in @ e_out), float(e_in[0] * e_out[1] - e_in[1] * e_out[0])
        return "NONE" if dot > 0.5 else "LEFT" if cross > 0 else "RIGHT" if cross < 0 else "UTURN"

    def road_dir(ri: int, sign: int) -> np.ndarray:
        a, b = roads[ri]
        e = (jpos[b] - jpos[a]) / np.linalg.norm(jpos[b] - jpos[a])
        return e * sign

    pairs = []  # (junction, in road, in sign, out road, out sign, turn): every way through a junction
    for j, app in enumerate(approaches):
        for ri, si in app:
            for ro, _ in app:
                if ro != ri:
                    so = +1 if roads[ro][0] == j else -1  # the out lanes start at j
                    pairs.append((j, ri, si, ro, so, turn_of(road_dir(ri, si), road_dir(ro, so))))
    # A straight way carries k connectors (lane l -> lane l), a turn one.
    base_connectors = sum(k if p[5] == "NONE" else 1 for p in pairs)
    base = base_connectors + 2 * k * len(roads)
    if lanes < base:
        raise ValueError(f"{lanes} lanes are too few for {junctions} junctions: their roads and connectors "
                         f"need {base} (use fewer junctions or lanes_per_direction)")
    extra = lanes - base
    all_app = [(j, ri, si) for j, app in enumerate(approaches) for ri, si in app]
    extra_pieces, uturns = (divmod(extra, 2 * k) if roads else (0, extra))
    if uturns > len(all_app):
        raise ValueError(f"cannot place {lanes} lanes on {junctions} junction(s): only {base + len(all_app)} fit")
    pieces = np.ones(len(roads), dtype=np.int64)
    if roads:
        order = rng.permutation(len(roads))
        pieces += extra_pieces // len(roads)
        pieces[order[: extra_pieces % len(roads)]] += 1
    uturn_sites = sorted(rng.choice(len(all_app), size=uturns, replace=False).tolist()) if uturns else []

    out: list[_Lane] = []

    def new_lane(**kw) -> _Lane:
        lane = _Lane(id=str(100_000 + len(out)), **kw)
        out.append(lane)
        return lane

    # Road lanes: lane_ids[ri][sign][l] = list of piece lanes in driving order.
    half = JUNCTION_HALF
    road_lanes: list[dict[int, list[list[_Lane]]]] = []
    for ri, (a, b) in enumerate(roads):
        e = (jpos[b] - jpos[a]) / np.linalg.norm(jpos[b] - jpos[a])
        nrm = np.array([-e[1], e[0]])
        length = float(np.linalg.norm(jpos[b] - jpos[a])) - 2 * half
        amp = rng.uniform(-1.0, 1.0)
        m = int(pieces[ri])
        per_dir: dict[int, list[list[_Lane]]] = {}
        for sign in (+1, -1):
            lanes_of_dir = []
            for lane_no in range(k):
                chain = []
                for q in range(m):
                    s = np.linspace(q / m, (q + 1) / m, n) * length  # along the driving direction
                    u = s if sign > 0 else length - s  # along the road axis from a
                    axis = jpos[a] + (half + u)[:, None] * e
                    wobble = amp * np.sin(np.pi * u / length)  # 0 at both ends: meets the connectors
                    # Lateral offsets from the axis, to the right of the driving direction.
                    centre, left, right = (axis + (wobble - sign * off)[:, None] * nrm
                                           for off in ((lane_no + 0.5) * LANE_WIDTH, lane_no * LANE_WIDTH,
                                                       (lane_no + 1) * LANE_WIDTH))
                    chain.append(new_lane(centre=centre, left=left, right=right,
                                          traffic_control=bool(q == m - 1 and signalised[b if sign > 0 else a])))
                for prev, nxt in zip(chain[:-1], chain[1:]):
                    prev.successors.append(nxt.id)
                    nxt.predecessors.append(prev.id)
                lanes_of_dir.append(chain)
            for lane_no in range(k):
                for q in range(m):
                    if lane_no > 0:
                        lanes_of_dir[lane_no][q].l_neighbor = lanes_of_dir[lane_no - 1][q].id
                    if lane_no < k - 1:
                        lanes_of_dir[lane_no][q].r_neighbor = lanes_of_dir[lane_no + 1][q].id
            per_dir[sign] = lanes_of_dir
        road_lanes.append(per_dir)

    def connect(j: int, src: _Lane, dst: _Lane, turn: str) -> _Lane:
        p0, p3 = src.centre[-1], dst.centre[0]
        t0 = src.centre[-1] - src.centre[-2]
        t3 = dst.centre[1] - dst.centre[0]
        pts, nrm = _bezier(p0, t0 / np.linalg.norm(t0), p3, t3 / np.linalg.norm(t3), n)
        lane = new_lane(centre=pts, left=pts + 0.5 * LANE_WIDTH * nrm, right=pts - 0.5 * LANE_WIDTH * nrm,
                        turn=turn, is_intersection=True, traffic_control=bool(signalised[j]),
                        predecessors=[src.id], successors=[dst.id])
        src.successors.append(lane.id)
        dst.predecessors.append(lane.id)
        return lane

    for j, ri, si, ro, so, turn in pairs:
        incoming = [chain[-1] for chain in road_lanes[ri][si]]
        outgoing = [chain[0] for chain in road_lanes[ro][so]]
        if turn == "NONE":
            straight = [connect(j, incoming[lane_no], outgoing[lane_no], turn) for lane_no in range(k)]
            for left, right in zip(straight[:-1], straight[1:]):
                left.r_neighbor, right.l_neighbor = right.id, left.id
        elif turn == "LEFT":
            connect(j, incoming[0], outgoing[0], turn)
        else:
            connect(j, incoming[-1], outgoing[-1], turn)
    for site in uturn_sites:
        j, ri, si = all_app[site]
        connect(j, road_lanes[ri][si][0][-1], road_lanes[ri][-si][0][0], "UTURN")
    assert len(out) == lanes, (len(out), lanes)

    # Stop lines across the incoming lanes of every approach, at the junction's edge.
    stop_lines = [np.stack([road_lanes[ri][si][0][-1].left[-1], road_lanes[ri][si][-1][-1].right[-1]])
                  for _, ri, si in all_app]
    # Crosswalk sites: next to each junction across each road, then mid-block.
    sites = []
    for j, ri, si in all_app:
        e_out = road_dir(ri, -si)  # from the junction along the road
        sites.append((jpos[j] + (half + 3.0) * e_out, e_out))
    for a, b in roads:
        e = (jpos[b] - jpos[a]) / np.linalg.norm(jpos[b] - jpos[a])
        sites.append((0.5 * (jpos[a] + jpos[b]), e))
    if crosswalks > len(sites):
        raise ValueError(f"{crosswalks} crosswalks asked for, but the map has only {len(sites)} sites")
    chosen = sorted(rng.choice(len(sites), size=crosswalks, replace=False).tolist()) if crosswalks else []
    crosswalk_polys = []
    for site in chosen:
        c, e = sites[site]
        nrm = np.array([-e[1], e[0]])
        w, d = k * LANE_WIDTH + 1.0, 2.0
        crosswalk_polys.append(np.stack([c - d * e - w * nrm, c + d * e - w * nrm, c + d * e + w * nrm,
                                         c - d * e + w * nrm]))
    # Junction outlines: a square with corners rounded at 5 m radius, 3 points per corner.
    corner_angles = np.deg2rad(np.array([[-90, -45, 0], [0, 45, 90], [90, 135, 180], [180, 225, 270]]))
    corner_centres = (half - 5.0) * np.array([[1, -1], [1, 1], [-1, 1], [-1, -1]])
    outline = np.concatenate([cc + 5.0 * np.stack([np.cos(ang), np.sin(ang)], axis=1)
                              for cc, ang in zip(corner_centres, corner_angles)])
    junction_polys = [jpos[j] + outline for j in range(junctions)]

    offset = np.asarray(center, dtype=np.float64)

    def fmt(points: np.ndarray) -> list[str]:
        pts = points + offset + rng.normal(0.0, JITTER, points.shape)
        return [f"({x:.15g}, {y:.15g})" for x, y in pts.tolist()]

    doc: dict[str, dict] = {"LANE": {}, "STOPLINE": {}, "CROSSWALK": {}, "JUNCTION": {}}
    for lane in out:
        doc["LANE"][lane.id] = {
            "has_traffic_control": lane.traffic_control, "lane_type": "CITY_DRIVING",
            "turn_direction": lane.turn, "is_intersection": lane.is_intersection,
            "l_neighbor_id": lane.l_neighbor or "None", "r_neighbor_id": lane.r_neighbor or "None",
            "predecessors": lane.predecessors, "successors": lane.successors,
            "centerline": fmt(lane.centre), "left_boundary": fmt(lane.left), "right_boundary": fmt(lane.right)}
    for i, pts in enumerate(stop_lines):
        doc["STOPLINE"][str(300_000 + i)] = {"centerline": fmt(pts)}
    for i, pts in enumerate(crosswalk_polys):
        doc["CROSSWALK"][str(400_000 + i)] = {"polygon": fmt(pts)}
    for i, pts in enumerate(junction_polys):
        doc["JUNCTION"][str(500_000 + i)] = {"polygon": fmt(pts)}
    return doc


def write_synthetic_map(path: str | Path, **kwargs) -> SyntheticMapInfo:
    """Build a map (``build_synthetic_map(**kwargs)``) and write it to ``path``, one section after another."""
    path = Path(path)
    doc = build_synthetic_map(**kwargs)
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for lane in doc["LANE"].values():  # bounds from the centre lines' ends (cheap, close enough)
        for s in (lane["centerline"][0], lane["centerline"][-1]):
            xy = np.array([float(v) for v in s.strip("()").split(",")])
            lo, hi = np.minimum(lo, xy), np.maximum(hi, xy)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("{")
        for si, (section, items) in enumerate(doc.items()):
            fh.write(("" if si == 0 else ", ") + json.dumps(section) + ": {")
            for i, (key, item) in enumerate(items.items()):
                fh.write(("" if i == 0 else ", ") + json.dumps(key) + ": " + json.dumps(item))
            fh.write("}")
        fh.write("}\n")
    return SyntheticMapInfo(path=path, lanes=len(doc["LANE"]), stop_lines=len(doc["STOPLINE"]),
                            crosswalks=len(doc["CROSSWALK"]), junctions=len(doc["JUNCTION"]),
                            points_per_lane=kwargs.get("points_per_lane", DEFAULT_POINTS_PER_LANE),
                            bytes=path.stat().st_size, bounds=(lo[0], lo[1], hi[0], hi[1]))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--lanes", type=int, default=REAL_LANES)
    ap.add_argument("--crosswalks", type=int, default=REAL_CROSSWALKS)
    ap.add_argument("--junctions", type=int, default=REAL_JUNCTIONS)
    ap.add_argument("--points-per-lane", type=int, default=DEFAULT_POINTS_PER_LANE)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--center", type=float, nargs=2, default=DEFAULT_CENTER, metavar=("X", "Y"))
    args = ap.parse_args(argv)
    info = write_synthetic_map(args.out, lanes=args.lanes, crosswalks=args.crosswalks, junctions=args.junctions,
                               points_per_lane=args.points_per_lane, seed=args.seed, center=tuple(args.center))
    print(f"{info.path}: {info.bytes / 1e6:.1f} MB, {info.lanes} lanes, {info.stop_lines} stop lines, "
          f"{info.crosswalks} crosswalks, {info.junctions} junctions, {info.points_per_lane} points per polyline, "
          f"x {info.bounds[0]:.0f}..{info.bounds[2]:.0f}, y {info.bounds[1]:.0f}..{info.bounds[3]:.0f}")


if __name__ == "__main__":
    main()
