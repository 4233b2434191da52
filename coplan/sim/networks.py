"""Parametrised SUMO intersection networks, with sidewalks, crossings and corner buildings.

Three layouts are built from plain XML (nodes, edges, connections) by ``netconvert``:

* ``signalised_4way``: a 4-way junction under a traffic light, with a dedicated left-turn
  lane (a turn bay) on every approach;
* ``t_junction``: a T-junction, major road east-west and a minor stem to the south
  (unsignalised by default, ``signalised=True`` puts it under a traffic light);
* ``priority_4way``: an unsignalised 4-way with priority rules, major road east-west,
  minor road north-south.

Every layout has sidewalks on both sides of each road, a pedestrian crossing over every arm
(signal-controlled under a traffic light; elsewhere pedestrians wait for a gap) and
building footprints at the corners (occluders for the sensor models), written as a SUMO
polygon file. ``NETWORKS`` holds one preset per layout; ``build_network`` builds any
``IntersectionSpec``::

    from coplan.sim.networks import NETWORKS, build_network, load_buildings
    files = build_network(NETWORKS["signalised_4way"], "out/nets")
    buildings = load_buildings(files.buildings_path)   # list of [N,2] footprints [m]

Naming (stable, used by the HD-map conversion as lane ids): the junction is node ``C``;
its arms are ``E``, ``N``, ``W``, ``S``. Each arm has an outgoing edge ``{arm}_out``
(``C`` -> ``{arm}_end``) and an incoming edge ``{arm}_in`` (into ``C``). An arm with a
turn bay has an extra upstream edge ``{arm}_approach`` (``{arm}_end`` -> ``{arm}_bay``);
``{arm}_in`` then runs from ``{arm}_bay`` to ``C`` with one lane more. SUMO lane ``k`` of
an edge is ``{edge}_{k}``; index 0 is the rightmost lane, which is the sidewalk here
(then the bicycle lane, when there is one, then the road lanes; the turn bay is the
leftmost lane).

Coordinates: node coordinates are written already shifted by ``(x0, y0)`` (UTM-like
values, as in V2X-Seq: about 4e5 / 4.7e6) and netconvert runs with
``--offset.disable-normalization``, so the net's ``location netOffset`` is ``0,0`` and the
coordinates sumolib returns are exactly the map frame.

Built nets are cached in ``out_dir/{kind}-{hash}/`` where the hash covers the spec, the
generator version and the SUMO version; a build happens only when that folder is missing
or incomplete. The date/path comment netconvert writes at the top of the file is removed,
so the same spec always gives byte-identical files.

Any other SUMO network works too: ``resolve_network`` accepts a path to a ``.net.xml``.
To import OpenStreetMap data (exported from openstreetmap.org, "Export", as ``map.osm``)::

    netconvert --osm-files map.osm -o map.net.xml \\
        --sidewalks.guess --crossings.guess --tls.guess \\
        --geometry.remove --junctions.join --no-turnarounds

(add ``--offset.disable-normalization`` to keep the projected UTM coordinates, as the
presets and V2X-Seq have; by default netconvert shifts the net to start near 0,0 and
stores the shift as ``netOffset``), and, for building footprints from the same file
(occluders)::

    polyconvert --osm-files map.osm --net-file map.net.xml -o map.poly.xml \\
        --type-file $SUMO_HOME/data/typemap/osmPolyconvert.typ.xml

(``import sumo; sumo.SUMO_HOME`` gives ``$SUMO_HOME`` for the pip-installed
``eclipse-sumo``). Then ``resolve_network("map.net.xml", out_dir)`` uses the net, and
``load_buildings("map.poly.xml")`` reads the polygons (``polyconvert`` writes them in the
net's coordinates, so they line up).
"""
from __future__ import annotations

import dataclasses
import gzip
import hashlib
import json
import logging
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

from coplan.errors import ConfigError, CoplanError

log = logging.getLogger(__name__)

KINDS = ("signalised_4way", "t_junction", "priority_4way")

# Bump when the generated XML changes, so that cached nets are rebuilt.
GENERATOR_VERSION = 2

_INSTALL_HINT = "pip install eclipse-sumo (it ships netconvert and netgenerate)"

# Arms: name -> angle of the arm's outward direction [deg], counter-clockwise from east.
_ARM_ANGLES = {"E": 0, "N": 90, "W": 180, "S": 270}
_ARMS_BY_KIND = {
    "signalised_4way": ("E", "N", "W", "S"),
    "priority_4way": ("E", "N", "W", "S"),
    "t_junction": ("E", "W", "S"),
}
_MAJOR_ARMS = ("E", "W")  # the major road of the unsignalised layouts
_JUNCTION_RADIUS = 4.0  # [m] netconvert's default turning radius at the junction corners


# ------------------------------------------------------------------------------ spec
@dataclass(frozen=True)
class IntersectionSpec:
    """One parametrised intersection (all lengths in metres, right-hand traffic).

    ``kind`` picks the layout (see the module docstring). ``lanes`` counts the through
    lanes per direction; ``left_turn_lane`` adds a turn bay of ``left_turn_length`` on
    every approach that has both a straight and a left exit. ``bike_lane_width > 0`` adds
    a bicycle lane between the sidewalk and the road on every edge. ``sidewalk_width == 0``
    builds no sidewalks (then ``crossings`` must be False). Buildings are squares of side
    ``building_size`` whose inner corner lies ``building_setback`` beyond the outer edge of
    the sidewalks of both roads. ``(x0, y0)`` is the junction centre in the map frame.
    """

    kind: str
    arm_length: float = 150.0  # [m] junction centre to the end of each arm
    lanes: int = 2  # through lanes per direction
    left_turn_lane: bool = True  # a dedicated left-turn lane (turn bay) where a left exit exists
    left_turn_length: float = 40.0  # [m] length of the turn bay
    lane_width: float = 3.5  # [m]
    speed_limit: float = 13.89  # [m/s] (50 km/h)
    sidewalk_width: float = 2.0  # [m]; 0 = no sidewalks
    bike_lane_width: float = 0.0  # [m]; 0 = no bicycle lane
    crossings: bool = True  # a pedestrian crossing over every arm at the junction
    crossing_width: float = 4.0  # [m]
    zebra_arms: tuple[str, ...] = ()  # arms whose unsignalised crossing is a zebra (pedestrians first); the
    #   other crossings make pedestrians wait for a gap
    building_setback: float = 4.0  # [m] from the outer edge of the sidewalk
    building_size: float = 20.0  # [m] side of each square corner building
    signalised: bool | None = None  # None: by kind (only t_junction may choose)
    x0: float = 426000.0  # [m] map-frame x of the junction centre
    y0: float = 4736000.0  # [m] map-frame y of the junction centre

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ConfigError(f"IntersectionSpec.kind: expected one of {', '.join(KINDS)}, "
                              f"got {self.kind!r}")
        _check_int("lanes", self.lanes, 1, 4)
        for name in ("left_turn_lane", "crossings"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"IntersectionSpec.{name}: expected a bool, got "
                                  f"{getattr(self, name)!r}")
        _check_float("arm_length", self.arm_length, 30.0, 2000.0)
        _check_float("left_turn_length", self.left_turn_length, 5.0, 500.0)
        _check_float("lane_width", self.lane_width, 2.0, 6.0)
        _check_float("speed_limit", self.speed_limit, 1.0, 40.0)
        _check_float("sidewalk_width", self.sidewalk_width, 0.0, 10.0, low_open=False)
        _check_float("bike_lane_width", self.bike_lane_width, 0.0, 5.0, low_open=False)
        _check_float("crossing_width", self.crossing_width, 1.0, 10.0)
        _check_float("building_setback", self.building_setback, 0.0, 100.0, low_open=False)
        _check_float("building_size", self.building_size, 1.0, 500.0)
        _check_float("x0", self.x0, -1e7, 1e7)
        _check_float("y0", self.y0, -1e7, 1e7)
        if 0.0 < self.sidewalk_width < 0.5:
            raise ConfigError(f"IntersectionSpec.sidewalk_width: expected 0 (none) or >= 0.5 m, "
                              f"got {self.sidewalk_width}")
        if 0.0 < self.bike_lane_width < 0.8:
            raise ConfigError(f"IntersectionSpec.bike_lane_width: expected 0 (none) or >= 0.8 m, "
                              f"got {self.bike_lane_width}")
        if self.crossings and self.sidewalk_width == 0.0:
            raise ConfigError("IntersectionSpec.crossings: crossings need sidewalks, but "
                              "sidewalk_width is 0")
        zebras = tuple(self.zebra_arms) if isinstance(self.zebra_arms, (tuple, list)) else None
        if zebras is None or any(a not in self.arms for a in zebras) or (zebras and not self.crossings):
            raise ConfigError(f"IntersectionSpec.zebra_arms: expected arms among {self.arms} of a net with "
                              f"crossings, got {self.zebra_arms!r}")
        object.__setattr__(self, "zebra_arms", zebras)
        if self.signalised is not None and not isinstance(self.signalised, bool):
            raise ConfigError(f"IntersectionSpec.signalised: expected None or a bool, got "
                              f"{self.signalised!r}")
        fixed = {"signalised_4way": True, "priority_4way": False}
        if self.signalised is not None and self.kind in fixed and self.signalised != fixed[self.kind]:
            raise ConfigError(f"IntersectionSpec.signalised: kind {self.kind!r} is "
                              f"{'always' if fixed[self.kind] else 'never'} signalised, got "
                              f"signalised={self.signalised}")
        needed = _bay_distance(self) + 20.0 if self.left_turn_lane else _junction_reach(self) + 20.0
        if self.arm_length < needed:
            raise ConfigError(f"IntersectionSpec.arm_length: expected >= {needed:.1f} m for this "
                              f"junction size and turn bay, got {self.arm_length}")

    @property
    def is_signalised(self) -> bool:
        """Whether the junction runs under a traffic light."""
        if self.signalised is None:
            return self.kind == "signalised_4way"
        return self.signalised

    @property
    def arms(self) -> tuple[str, ...]:
        """Arm names, counter-clockwise from east."""
        return _ARMS_BY_KIND[self.kind]

    def fingerprint(self) -> str:
        """Stable 12-hex-digit hash of the spec, the generator version and the SUMO version."""
        payload = {"spec": dataclasses.asdict(self), "generator": GENERATOR_VERSION,
                   "sumo": _sumo_version()}
        blob = json.dumps(payload, sort_keys=True, default=str).encode()
        return hashlib.sha256(blob).hexdigest()[:12]


def _check_float(name: str, value, low: float, high: float, low_open: bool = True) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (value > low if low_open else value >= low) and value <= high
    if not ok:
        bracket = "(" if low_open else "["
        raise ConfigError(f"IntersectionSpec.{name}: expected a number in {bracket}{low:g}, "
                          f"{high:g}], got {value!r}")


def _check_int(name: str, value, low: int, high: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise ConfigError(f"IntersectionSpec.{name}: expected an int in [{low}, {high}], got {value!r}")


@dataclass(frozen=True)
class NetworkFiles:
    """The files of one network.

    Fields:
        net_path:       the SUMO ``.net.xml``
        buildings_path: SUMO polygon file with the building footprints, or None when the
                        network came from elsewhere without one
        spec:           the spec it was built from, or None for a network given by path
    """

    net_path: Path
    buildings_path: Path | None
    spec: IntersectionSpec | None


# ----------------------------------------------------------------------- SUMO tools
def _sumo_version() -> str:
    """Version of the installed eclipse-sumo wheel ("unknown" for other installations)."""
    try:
        return version("eclipse-sumo")
    except PackageNotFoundError:
        return "unknown"


def find_sumo_binary(name: str) -> Path:
    """Path of a SUMO command-line tool (``netconvert``, ``netgenerate``, ``sumo``, ...).

    Looked up, in order: the installed ``eclipse-sumo`` package (``sumo.SUMO_HOME/bin``),
    ``$SUMO_HOME/bin``, the running interpreter's ``bin`` folder, then ``PATH``.
    Raises CoplanError naming the package to install when none is found.
    """
    candidates: list[Path] = []
    try:
        import sumo  # the eclipse-sumo wheel
        candidates.append(Path(sumo.SUMO_HOME) / "bin")
    except ImportError:
        pass
    if os.environ.get("SUMO_HOME"):
        candidates.append(Path(os.environ["SUMO_HOME"]) / "bin")
    candidates.append(Path(sys.executable).parent)
    for folder in candidates:
        for exe in (folder / name, folder / f"{name}.exe"):
            if exe.is_file() and os.access(exe, os.X_OK):
                return exe
    found = shutil.which(name)
    if found:
        return Path(found)
    raise CoplanError(f"SUMO tool {name!r} not found (looked in "
                      f"{', '.join(str(c) for c in candidates)} and PATH); {_INSTALL_HINT}")


def _run(cmd: list[str], cwd: Path) -> None:
    log.debug("running %s", " ".join(cmd))
    try:
        proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise CoplanError(f"{Path(cmd[0]).name} failed to run: {exc}") from exc
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip()[-2000:]
        raise CoplanError(f"{Path(cmd[0]).name} exited with status {proc.returncode}:\n{tail}")
    for line in (proc.stderr or "").splitlines():
        if line.strip():
            log.debug("%s: %s", Path(cmd[0]).name, line.strip())


# -------------------------------------------------------------------- geometry plan
def _unit(angle_deg: float) -> np.ndarray:
    a = math.radians(angle_deg)
    # round so that the axis-aligned layouts have exact coordinates
    return np.array([round(math.cos(a), 12), round(math.sin(a), 12)])


def _has_bay(spec: IntersectionSpec, arm: str) -> bool:
    exits = _exits(spec, arm)
    return spec.left_turn_lane and "s" in exits and "l" in exits


def _exits(spec: IntersectionSpec, arm: str) -> dict[str, str]:
    """Direction ('r', 's', 'l') -> exit arm, for traffic entering from ``arm``."""
    angle = _ARM_ANGLES[arm]
    by_angle = {_ARM_ANGLES[a]: a for a in spec.arms}
    out = {}
    for d, delta in (("r", 90), ("s", 180), ("l", 270)):
        target = by_angle.get((angle + delta) % 360)
        if target is not None:
            out[d] = target
    return out


def _side_width(spec: IntersectionSpec, road_lanes: int) -> float:
    """[m] width of one carriageway side: sidewalk + bicycle lane + road lanes."""
    return spec.sidewalk_width + spec.bike_lane_width + road_lanes * spec.lane_width


def _road_half_width(spec: IntersectionSpec, arms: tuple[str, ...]) -> float:
    """[m] widest side of the road formed by ``arms`` (centre line to sidewalk edge)."""
    lanes = spec.lanes + (1 if any(_has_bay(spec, a) for a in arms if a in spec.arms) else 0)
    return _side_width(spec, lanes)


def _junction_reach(spec: IntersectionSpec) -> float:
    """[m] about how far the junction area extends from the centre along an arm."""
    half = max(_road_half_width(spec, ("E", "W")), _road_half_width(spec, ("N", "S")))
    return half + _JUNCTION_RADIUS + (spec.crossing_width if spec.crossings else 0.0)


def _bay_distance(spec: IntersectionSpec) -> float:
    """[m] from the centre to the node where the turn bay opens."""
    return _junction_reach(spec) + spec.left_turn_length


def _fmt(v: float) -> str:
    return f"{v:.2f}"


def _pt(p: np.ndarray) -> str:
    return f"{_fmt(float(p[0]))},{_fmt(float(p[1]))}"


# ------------------------------------------------------------------- plain XML
def _lane_layout(spec: IntersectionSpec, road_lanes: int) -> list[tuple[str, float]]:
    """Per SUMO lane index (0 = rightmost): (role, width), role in sidewalk/bike/road."""
    out: list[tuple[str, float]] = []
    if spec.sidewalk_width > 0:
        out.append(("sidewalk", spec.sidewalk_width))
    if spec.bike_lane_width > 0:
        out.append(("bike", spec.bike_lane_width))
    out.extend(("road", spec.lane_width) for _ in range(road_lanes))
    return out


def _edge_xml(spec: IntersectionSpec, edge_id: str, src: str, dst: str, road_lanes: int,
              priority: int, shape: str | None = None) -> str:
    layout = _lane_layout(spec, road_lanes)
    road_disallow = "pedestrian bicycle" if spec.bike_lane_width > 0 else "pedestrian"
    attrs = (f'id="{edge_id}" from="{src}" to="{dst}" numLanes="{len(layout)}" '
             f'speed="{spec.speed_limit:.2f}" priority="{priority}"')
    if shape:
        attrs += f' shape="{shape}"'
    lines = [f"    <edge {attrs}>"]
    for idx, (role, width) in enumerate(layout):
        perm = {"sidewalk": 'allow="pedestrian"', "bike": 'allow="bicycle"',
                "road": f'disallow="{road_disallow}"'}[role]
        # bicycle lanes get a cycling speed limit (20 km/h), not the road's
        speed = f' speed="{min(spec.speed_limit, 5.56):.2f}"' if role == "bike" else ""
        lines.append(f'        <lane index="{idx}" {perm} width="{_fmt(width)}"{speed}/>')
    lines.append("    </edge>")
    return "\n".join(lines)


def _plain_xml(spec: IntersectionSpec) -> tuple[str, str, str]:
    """The .nod.xml, .edg.xml and .con.xml texts of ``spec``."""
    centre = np.array([spec.x0, spec.y0])
    n_side = (1 if spec.sidewalk_width > 0 else 0) + (1 if spec.bike_lane_width > 0 else 0)
    bike_idx = 1 if spec.sidewalk_width > 0 else 0
    c_type = "traffic_light" if spec.is_signalised else "priority"
    nodes = [f'    <node id="C" x="{_fmt(centre[0])}" y="{_fmt(centre[1])}" type="{c_type}"/>']
    edges: list[str] = []
    cons: list[str] = []
    bay_dist = _bay_distance(spec)

    def prio(arm: str) -> int:
        if spec.is_signalised:
            return 2
        return 3 if arm in _MAJOR_ARMS else 1

    for arm in spec.arms:
        d = _unit(_ARM_ANGLES[arm])
        end = centre + spec.arm_length * d
        nodes.append(f'    <node id="{arm}_end" x="{_fmt(end[0])}" y="{_fmt(end[1])}" type="dead_end"/>')
        n = spec.lanes
        if _has_bay(spec, arm):
            bay = centre + bay_dist * d
            nodes.append(f'    <node id="{arm}_bay" x="{_fmt(bay[0])}" y="{_fmt(bay[1])}" type="priority"/>')
            # Inbound traffic travels along -d; ``right`` is its right-hand normal.
            travel = -d
            right = np.array([travel[1], -travel[0]])
            # The upstream edge is shifted one lane to the right, leaving a painted median
            # where the bay opens, so the through lanes run straight across the bay node.
            shape = f"{_pt(end + spec.lane_width * right)} {_pt(bay + spec.lane_width * right)}"
            edges.append(_edge_xml(spec, f"{arm}_approach", f"{arm}_end", f"{arm}_bay", n,
                                   prio(arm), shape))
            edges.append(_edge_xml(spec, f"{arm}_in", f"{arm}_bay", "C", n + 1, prio(arm)))
            for i in range(n):
                cons.append(_con(f"{arm}_approach", f"{arm}_in", n_side + i, n_side + i))
            cons.append(_con(f"{arm}_approach", f"{arm}_in", n_side + n - 1, n_side + n))
            if spec.bike_lane_width > 0:
                cons.append(_con(f"{arm}_approach", f"{arm}_in", bike_idx, bike_idx))
        else:
            edges.append(_edge_xml(spec, f"{arm}_in", f"{arm}_end", "C", n, prio(arm)))
        edges.append(_edge_xml(spec, f"{arm}_out", "C", f"{arm}_end", n, prio(arm)))
        cons.extend(_junction_connections(spec, arm, n_side, bike_idx))

    crossings = []
    if spec.crossings:
        for arm in spec.arms:
            zebra = ' priority="true"' if arm in spec.zebra_arms and not spec.is_signalised else ""
            crossings.append(f'    <crossing node="C" edges="{arm}_in {arm}_out" '
                             f'width="{_fmt(spec.crossing_width)}"{zebra}/>')
    nod = "<nodes>\n" + "\n".join(nodes) + "\n</nodes>\n"
    edg = "<edges>\n" + "\n".join(edges) + "\n</edges>\n"
    con = "<connections>\n" + "\n".join(cons + crossings) + "\n</connections>\n"
    return nod, edg, con


def _con(src: str, dst: str, from_lane: int, to_lane: int) -> str:
    return f'    <connection from="{src}" to="{dst}" fromLane="{from_lane}" toLane="{to_lane}"/>'


def _junction_connections(spec: IntersectionSpec, arm: str, n_side: int, bike_idx: int) -> list[str]:
    """Lane-to-lane connections at C for traffic entering from ``arm``.

    Road lanes are counted from the right (r0 = rightmost). With a turn bay the bay (the
    leftmost lane) only turns left and the through lanes go straight, r0 also turning
    right. Without a bay the rightmost lane turns right, the leftmost lane turns left and
    every lane goes straight; where there is no straight exit (the T's stem) the right half
    of the lanes turns right and the left half turns left (a single lane does both).
    """
    exits = _exits(spec, arm)
    src = f"{arm}_in"
    n = spec.lanes
    out: list[str] = []

    def road(i: int) -> int:
        return n_side + i

    def to(direction: str, i_from: int, i_to: int) -> None:
        out.append(_con(src, f"{exits[direction]}_out", road(i_from), road(i_to)))

    if _has_bay(spec, arm):
        for i in range(n):
            to("s", i, i)
        if "r" in exits:
            to("r", 0, 0)
        to("l", n, n - 1)
    elif "s" in exits:
        for i in range(n):
            to("s", i, i)
        if "r" in exits:
            to("r", 0, 0)
        if "l" in exits:
            to("l", n - 1, n - 1)
    else:
        for i in range(n):
            right_half = i < n / 2 or n == 1
            left_half = i >= n / 2 or n == 1
            if right_half and "r" in exits:
                to("r", i, i)
            if left_half and "l" in exits:
                to("l", i, i)
    if spec.bike_lane_width > 0:
        for direction in ("r", "s", "l"):
            if direction in exits:
                out.append(_con(src, f"{exits[direction]}_out", bike_idx, bike_idx))
    return out


# ---------------------------------------------------------------------- buildings
def building_footprints(spec: IntersectionSpec) -> dict[str, np.ndarray]:
    """Corner building footprints of ``spec``: id -> [4,2] counter-clockwise rectangle [m].

    A 4-way gets one square per quadrant. The T-junction gets one square in each corner
    beside the stem and one wide block across the major road from the stem.
    """
    centre = np.array([spec.x0, spec.y0])
    hw_ew = _road_half_width(spec, ("E", "W"))  # half width of the east-west road
    hw_ns = _road_half_width(spec, ("N", "S"))
    gap, size = spec.building_setback, spec.building_size

    def box(x_lo: float, x_hi: float, y_lo: float, y_hi: float) -> np.ndarray:
        return centre + np.array([[x_lo, y_lo], [x_hi, y_lo], [x_hi, y_hi], [x_lo, y_hi]])

    out: dict[str, np.ndarray] = {}
    ix, iy = hw_ns + gap, hw_ew + gap  # inner corner offsets
    quadrants = {"NE": (1, 1), "NW": (-1, 1), "SW": (-1, -1), "SE": (1, -1)}
    for name, (sx, sy) in quadrants.items():
        if spec.kind == "t_junction" and sy > 0:
            continue
        xs = sorted((sx * ix, sx * (ix + size)))
        ys = sorted((sy * iy, sy * (iy + size)))
        out[f"building_{name}"] = box(xs[0], xs[1], ys[0], ys[1])
    if spec.kind == "t_junction":
        out["building_N"] = box(-(ix + size), ix + size, iy, iy + size)
    return out


def _write_buildings(path: Path, footprints: dict[str, np.ndarray]) -> None:
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', "<additional>"]
    for pid, poly in footprints.items():
        closed = np.concatenate([poly, poly[:1]], axis=0)
        shape = " ".join(_pt(p) for p in closed)
        lines.append(f'    <poly id="{pid}" type="building" color="180,150,120" fill="1" '
                     f'layer="-1.00" shape="{shape}"/>')
    lines.append("</additional>")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def load_buildings(path: str | Path, *, type_prefix: str | None = "building") -> list[np.ndarray]:
    """Building footprints from a SUMO polygon (additional) file.

    Every ``<poly>`` whose ``type`` starts with ``type_prefix`` (polyconvert's OSM types
    are ``building``, ``building.yes``, ...; an untyped poly counts too; None keeps every
    poly) and that has at least 3 distinct vertices is returned as a float64 [N,2] outline
    [m] in the net's coordinates, without repeating the first vertex at the end, in file
    order. Polygons given in lon/lat (``geo="1"``) are rejected.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"buildings file {str(p)!r} does not exist")
    try:
        root = _parse_xml(p)
    except ET.ParseError as exc:
        raise ConfigError(f"buildings file {str(p)!r} is not valid XML: {exc}") from exc
    out: list[np.ndarray] = []
    for poly in root.iter("poly"):
        pid = poly.get("id", "?")
        ptype = poly.get("type", "")
        if type_prefix is not None and ptype and not ptype.startswith(type_prefix):
            continue
        if poly.get("geo", "0").lower() in ("1", "true"):
            raise ConfigError(f"buildings file {str(p)!r}, poly {pid!r}: lon/lat shapes (geo=1) are "
                              "not supported; convert with polyconvert --net-file")
        try:
            pts = np.array([[float(v) for v in tok.split(",")[:2]]
                            for tok in poly.get("shape", "").split()], dtype=np.float64)
        except ValueError as exc:
            raise ConfigError(f"buildings file {str(p)!r}, poly {pid!r}: bad shape: {exc}") from exc
        if pts.ndim != 2 or pts.shape[0] < 3 or pts.shape[1] != 2:
            continue
        if np.allclose(pts[0], pts[-1]):
            pts = pts[:-1]
        if pts.shape[0] >= 3:
            out.append(pts)
    return out


def _parse_xml(path: Path) -> ET.Element:
    if path.suffix == ".gz":
        with gzip.open(path, "rb") as fh:
            return ET.parse(fh).getroot()
    return ET.parse(path).getroot()


# ------------------------------------------------------------------------ presets
NETWORKS: dict[str, IntersectionSpec] = {
    # Urban arterial crossing: 2 through lanes + left-turn bay, bicycle lanes, signals.
    "signalised_4way": IntersectionSpec(kind="signalised_4way", lanes=2, left_turn_lane=True,
                                        bike_lane_width=1.5, speed_limit=13.89),
    # Major road with a yielding stem; a left-turn bay on the arm that turns into the stem.
    "t_junction": IntersectionSpec(kind="t_junction", lanes=1, left_turn_lane=True,
                                   speed_limit=13.89),
    # Residential crossing, one lane each way, major road east-west, no signals.
    "priority_4way": IntersectionSpec(kind="priority_4way", lanes=1, left_turn_lane=False,
                                      speed_limit=11.11),
}


# --------------------------------------------------------------------------- build
_HEADER_COMMENT = re.compile(r"<!--\s*generated on.*?-->\s*", re.DOTALL)


def _strip_generator_comment(path: Path) -> None:
    text = path.read_text(encoding="utf-8")
    path.write_text(_HEADER_COMMENT.sub("", text, count=1), encoding="utf-8")


_NET_NAME = "net.net.xml"
_BUILDINGS_NAME = "buildings.poly.xml"


def build_network(spec: IntersectionSpec, out_dir: str | Path) -> NetworkFiles:
    """Build (or reuse from the cache) the SUMO network of ``spec`` under ``out_dir``.

    Writes ``out_dir/{kind}-{spec.fingerprint()}/`` holding ``net.net.xml``,
    ``buildings.poly.xml``, the plain-XML inputs and ``spec.json``. An existing complete
    folder is reused as is. The build runs in a temporary folder that is renamed into
    place, so concurrent builders of the same spec do not see half-written files.

    Raises:
        ConfigError: ``spec`` is not an IntersectionSpec.
        CoplanError: SUMO's netconvert is missing or fails, or the built net lacks what
            the spec asked for.
    """
    if not isinstance(spec, IntersectionSpec):
        raise ConfigError(f"build_network: expected an IntersectionSpec, got {type(spec).__name__}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    target = out / f"{spec.kind}-{spec.fingerprint()}"
    files = NetworkFiles(target / _NET_NAME, target / _BUILDINGS_NAME, spec)
    if files.net_path.is_file() and files.buildings_path.is_file():
        log.debug("reusing cached network %s", target)
        return files
    netconvert = find_sumo_binary("netconvert")
    if target.exists():
        log.info("rebuilding incomplete network folder %s", target)
        shutil.rmtree(target, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{spec.kind}-", dir=out))
    try:
        nod, edg, con = _plain_xml(spec)
        (tmp / "plain.nod.xml").write_text(nod, encoding="utf-8")
        (tmp / "plain.edg.xml").write_text(edg, encoding="utf-8")
        (tmp / "plain.con.xml").write_text(con, encoding="utf-8")
        _run([str(netconvert),
              "--node-files", "plain.nod.xml", "--edge-files", "plain.edg.xml",
              "--connection-files", "plain.con.xml", "--output-file", _NET_NAME,
              "--offset.disable-normalization", "--no-turnarounds", "--walkingareas",
              "--junctions.corner-detail", "5", "--tls.default-type", "static",
              # Left-turners wait inside the junction: keep room for buses and trucks, not the
              # default 1.8 m-wide car, or they overlap the opposing lanes (SUMO reports collisions).
              "--internal-junctions.vehicle-width", "2.6",
              ], cwd=tmp)
        _strip_generator_comment(tmp / _NET_NAME)
        _check_built(spec, tmp / _NET_NAME)
        _write_buildings(tmp / _BUILDINGS_NAME, building_footprints(spec))
        (tmp / "spec.json").write_text(json.dumps(dataclasses.asdict(spec), indent=2, sort_keys=True)
                                       + "\n", encoding="utf-8")
        try:
            os.rename(tmp, target)
        except OSError:
            if not (files.net_path.is_file() and files.buildings_path.is_file()):
                raise
            log.debug("another process built %s first", target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    log.info("built network %s (%s)", target.name, spec.kind)
    return files


def _check_built(spec: IntersectionSpec, net_path: Path) -> None:
    """Check the netconvert output against the spec; CoplanError on a mismatch."""
    try:
        import sumolib
    except ImportError as exc:
        raise CoplanError(f"sumolib is needed to check built networks; {_INSTALL_HINT} "
                          "(pip install sumolib)") from exc
    net = sumolib.net.readNet(str(net_path), withInternal=True, withPedestrianConnections=True)
    problems = []
    centre = net.getNode("C")
    want = "traffic_light" if spec.is_signalised else "priority"
    if centre.getType() != want:
        problems.append(f"junction C has type {centre.getType()!r}, expected {want!r}")
    crossings = [e for e in net.getEdges(withInternal=True)
                 if e.getFunction() == "crossing" and e.getToNode().getID() == "C"]
    if spec.crossings and len(crossings) != len(spec.arms):
        problems.append(f"{len(crossings)} crossings at C, expected {len(spec.arms)}")
    for arm in spec.arms:
        edge = net.getEdge(f"{arm}_in")
        for lane in edge.getLanes():
            if lane.getPermissions() == {"pedestrian"}:
                continue
            dirs = {c.getDirection() for c in lane.getOutgoing()}
            if not dirs:
                problems.append(f"lane {lane.getID()} has no connection")
            if "t" in dirs:
                problems.append(f"lane {lane.getID()} has a U-turn")
        if _has_bay(spec, arm):
            bay = edge.getLanes()[-1]
            dirs = {c.getDirection() for c in bay.getOutgoing()}
            if dirs != {"l"}:
                problems.append(f"turn bay {bay.getID()} has directions {sorted(dirs)}, expected ['l']")
    if problems:
        raise CoplanError(f"netconvert built {net_path} differently from the spec: " + "; ".join(problems))


# -------------------------------------------------------------------------- resolve
def resolve_network(name_or_path: str | Path, out_dir: str | Path) -> NetworkFiles:
    """A preset name from ``NETWORKS`` (built under ``out_dir``) or a path to a SUMO net.

    A path must name an existing SUMO network file (root element ``<net>``, plain or
    ``.gz``). A polygon file next to it with the same stem (``map.net.xml`` ->
    ``map.poly.xml``) is picked up as its buildings.

    Raises:
        ConfigError: unknown preset, missing file, or a file that is not a SUMO network;
            the message names what was given and the valid presets.
    """
    presets = ", ".join(NETWORKS)
    if isinstance(name_or_path, str) and name_or_path in NETWORKS:
        return build_network(NETWORKS[name_or_path], out_dir)
    if not isinstance(name_or_path, (str, Path)):
        raise ConfigError(f"network: expected a preset name ({presets}) or a path to a SUMO "
                          f".net.xml, got {type(name_or_path).__name__}")
    path = Path(name_or_path)
    looks_like_path = isinstance(name_or_path, Path) or any(
        s in str(name_or_path) for s in ("/", "\\", ".xml", ".gz"))
    if not path.is_file():
        what = "file" if looks_like_path else "network"
        raise ConfigError(f"unknown {what} {str(name_or_path)!r}: expected one of the presets "
                          f"{presets} or a path to an existing SUMO .net.xml file")
    root_tag = _root_tag(path)
    if root_tag != "net":
        raise ConfigError(f"{str(path)!r} is not a SUMO network (root element {root_tag!r}, "
                          f"expected 'net'); give one of the presets {presets} or a .net.xml "
                          "made by netconvert")
    stem = path.name
    for suffix in (".net.xml.gz", ".net.xml", ".xml.gz", ".xml"):
        if stem.endswith(suffix):
            stem = stem[: -len(suffix)]
            break
    poly = next((c for c in (path.with_name(f"{stem}.poly.xml"), path.with_name(f"{stem}.poly.xml.gz"))
                 if c.is_file()), None)
    return NetworkFiles(path, poly, None)


def _root_tag(path: Path) -> str | None:
    """Tag of the root element, reading only the start of the file; None if not XML."""
    try:
        opener = gzip.open if path.suffix == ".gz" else open
        with opener(path, "rb") as fh:
            for _event, elem in ET.iterparse(fh, events=("start",)):
                return elem.tag
    except (ET.ParseError, OSError, EOFError):
        return None
    return None
