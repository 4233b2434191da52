"""Sensor models of the simulator: what the vehicle and the infrastructure see of the ground truth.

Pure numpy, independent of SUMO: the input is a ``coplan.sim.truth.GroundTruth`` (what
really happened) and a list of building footprints; the output is ``Detections``, one row
per detected object per frame, which ``Detections.to_table`` turns into a V2X-Seq TFD
trajectory table (``coplan.data.schema``). What the infrastructure shares goes through the
V2X link as ``Detections`` (``coplan.data.v2x.apply_link``, which calls
``Detections.through_link``) or as a table.

Two sensors::

    from coplan.sim.sensors import (InfrastructureSensorConfig, VehicleSensorConfig,
                                    infrastructure_view, vehicle_view)
    rng = np.random.default_rng(7)
    veh = vehicle_view(truth, truth.ego_id, VehicleSensorConfig(), rng, buildings)
    inf = infrastructure_view(truth, InfrastructureSensorConfig(), rng, buildings,
                              position=junction_centre)
    table = veh.to_table(truth, {target_id: Tag.TARGET_AGENT}, "sim", "C")

Modelling choices (each one is a field of the configs below):

* **Field of view.** A target is in view when its box centre lies within ``max_range`` of
  the sensor and within ``fov/2`` of the sensor's heading (the ego's heading for the
  vehicle; ``fov_heading`` for the infrastructure). Both default to 360 degrees.
* **Occlusion (2.5-D).** Sample points on each target's outline (its corners,
  ``samples_per_edge - 1`` more points per edge, and its centre) are sighted from the
  sensor, mounted ``mount_height`` above the ground, at ``target_height_fraction`` of the
  target's height. Occluders are vertical prisms: the boxes of the other road users
  (height = top of the box, ``z + height/2``) and the building footprints
  (``building_height``, infinite by default). A sight line is blocked where it passes over
  an occluder's footprint lower than the occluder's top; since a sight line is straight,
  its lowest point over a footprint is where it enters or leaves it, so the test is exact
  for prisms. The target counts as seen when the visible fraction of its sample points is
  at least ``min_visible_fraction``. This one rule gives the vehicle's low roof sensor
  (1.9 m) heavy occlusion by trucks and buses and by cars close in front of the target,
  and gives the pole-mounted infrastructure sensor (6 m) "fewer occlusions": it sees over
  cars except right behind them, and only buildings and large vehicles hide things from
  it. A target never occludes itself, and an occluder that contains the sensor (its own
  vehicle, a pole inside a footprint) is ignored.
* **Misses, dropped frames.** A target in view and not occluded is missed with
  ``miss_probability`` (independently per agent and frame). A whole frame is lost with
  ``frame_drop_probability`` (all its rows are missing).
* **Noise.** White Gaussian noise on each row, independent per axis and per frame:
  ``position_noise`` [m] on x and y, ``heading_noise`` [rad] (wrapped), ``velocity_noise``
  [m/s] on vx and vy, ``size_noise`` [m] on length, width and height (kept >= 0.1 m). The
  box-centre height ``z`` is copied from the truth.
* **Tracker.** Sensor track ids are numbers ``id_base + k`` written as strings (vehicle
  ``1xxxxx``, infrastructure ``2xxxxx``: prefix-free, so the two views never collide). An
  agent keeps its id while it stays tracked; it gets a new id when it has been unseen for
  more than ``max_gap_frames`` frames (shorter gaps keep the id), or when its track breaks,
  which happens with ``track_break_probability`` per detection. ``Detections.truth_of``
  maps every sensor id to the true agent.
* **The ego.** The vehicle sensor rides on the ego; the ego's own rows are recorded every
  frame it is present, noise-free (it knows its own state), with the reserved id
  ``id_base`` (``"100000"``); they get tag AV in ``to_table``. The infrastructure sees the
  ego like any other road user.
* **Determinism.** Everything random is drawn from the ``np.random.Generator`` given, in a
  fixed order: the same truth, config and seed give the same detections.
"""
from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from enum import IntEnum
from typing import ClassVar, Sequence

import numpy as np
import pandas as pd

from coplan.data.checks import check_number, check_rng, wrap_exact
from coplan.data.v2x import V2XLinkConfig
from coplan.errors import ConfigError, ShapeError
from coplan.geometry import box_corners, wrap_angle
from coplan.sim.truth import GroundTruth
from coplan.types import AgentState, Tag

logger = logging.getLogger(__name__)

__all__ = [
    "DetectionStatus", "SensorConfig", "VehicleSensorConfig", "InfrastructureSensorConfig", "Observer",
    "Detections", "visible_fraction", "pack_polygons", "observe", "vehicle_view", "infrastructure_view",
]

_MIN_SIZE = 0.1  # [m] noisy box dimensions are kept at least this large
_T_EPS = 1e-9  # sight-line parameter margin: an edge touching the observer or the sample point does not block


class DetectionStatus(IntEnum):
    """Why an agent has (or has no) row in a frame: ``Detections.status`` [A,T]."""

    ABSENT = 0  # not in the simulation, or no sensor this frame (the ego is absent)
    OUT_OF_VIEW = 1  # beyond the range or outside the field of view
    OCCLUDED = 2  # visible fraction below min_visible_fraction
    MISSED = 3  # visible but missed (miss_probability)
    DROPPED = 4  # the whole frame (or V2X message) was lost, or had not arrived yet
    DETECTED = 5  # a row was recorded
    SELF = 6  # the sensor's own vehicle (exact row)


# ------------------------------------------------------------------------------ configs
@dataclass(frozen=True)
class SensorConfig:
    """Fields shared by both sensors (see the module docstring for the model)."""

    view: ClassVar[str] = "sensor"

    max_range: float = 70.0  # [m] from the sensor to the target's box centre
    fov: float = 2.0 * math.pi  # [rad] full opening angle, centred on the sensor heading
    mount_height: float = 1.9  # [m] above the ground
    position_noise: float = 0.15  # [m] std of x and y (each)
    heading_noise: float = 0.03  # [rad] std
    velocity_noise: float = 0.2  # [m/s] std of vx and vy (each)
    size_noise: float = 0.05  # [m] std of length, width, height (each)
    miss_probability: float = 0.02  # [0..1] per agent and frame, for a visible target
    frame_drop_probability: float = 0.0  # [0..1] per frame: the whole frame is missing
    track_break_probability: float = 0.005  # [0..1] per detection: the track restarts with a new id
    max_gap_frames: int = 5  # [frames] unseen for more than this -> new id; shorter gaps keep it
    min_visible_fraction: float = 0.3  # [0..1] of the outline sample points, to count as seen
    samples_per_edge: int = 2  # outline sample points per box edge (1 = corners only), plus the centre
    target_height_fraction: float = 0.5  # [0..1] height of the sample points, as a fraction of the target's height
    building_height: float = math.inf  # [m] buildings are prisms this tall
    road_users_occlude: bool = True  # False: only buildings occlude
    id_base: int = 100000  # first sensor id; one non-zero digit then zeros (ids stay below the next digit)

    def __post_init__(self):
        c = type(self).__name__
        check_number(c, "max_range", self.max_range, 0.0, math.inf, lo_open=True, hi_open=True)
        check_number(c, "fov", self.fov, 0.0, 2.0 * math.pi, lo_open=True)
        check_number(c, "mount_height", self.mount_height, 0.0, math.inf, hi_open=True)
        for name in ("position_noise", "heading_noise", "velocity_noise", "size_noise"):
            check_number(c, name, getattr(self, name), 0.0, math.inf, hi_open=True)
        for name in ("miss_probability", "frame_drop_probability", "track_break_probability",
                     "min_visible_fraction", "target_height_fraction"):
            check_number(c, name, getattr(self, name), 0.0, 1.0)
        check_number(c, "max_gap_frames", self.max_gap_frames, 0, math.inf, integer=True)
        check_number(c, "samples_per_edge", self.samples_per_edge, 1, 64, integer=True)
        check_number(c, "building_height", self.building_height, 0.0, math.inf, lo_open=True)
        if not isinstance(self.road_users_occlude, bool):
            raise ConfigError(f"{c}.road_users_occlude must be a bool, got {self.road_users_occlude!r}")
        check_number(c, "id_base", self.id_base, 1, math.inf, integer=True, hi_open=True)
        digits = str(int(self.id_base))
        if len(digits) < 2 or digits[0] == "0" or set(digits[1:]) != {"0"}:
            raise ConfigError(f"{c}.id_base must be one non-zero digit followed by zeros (e.g. 100000), "
                              f"got {self.id_base!r}")

    @property
    def id_capacity(self) -> int:
        """How many sensor ids fit in this sensor's range (``id_base`` .. next leading digit)."""
        return 10 ** (len(str(int(self.id_base))) - 1)


@dataclass(frozen=True)
class VehicleSensorConfig(SensorConfig):
    """The ego's sensor suite (roof lidar + cameras): 70 m, 360 degrees, mounted at 1.9 m."""

    view: ClassVar[str] = "vehicle"


@dataclass(frozen=True)
class InfrastructureSensorConfig(SensorConfig):
    """The roadside unit: pole-mounted at the junction, 6 m up, 120 m range, its own noise.

    ``position`` [x, y] of the pole in the map frame; None means "the junction centre given
    to ``infrastructure_view``". ``fov_heading`` [rad] is the centre of the field of view
    (only matters when ``fov`` < 2 pi).
    """

    view: ClassVar[str] = "infrastructure"

    position: tuple[float, float] | None = None  # [m] map frame; None = given at call time
    fov_heading: float = 0.0  # [rad] centre of the field of view
    max_range: float = 120.0  # [m]
    mount_height: float = 6.0  # [m]
    position_noise: float = 0.25  # [m]
    heading_noise: float = 0.05  # [rad]
    velocity_noise: float = 0.3  # [m/s]
    size_noise: float = 0.08  # [m]
    miss_probability: float = 0.05  # [0..1]
    frame_drop_probability: float = 0.02  # [0..1]
    track_break_probability: float = 0.003  # [0..1]
    id_base: int = 200000

    def __post_init__(self):
        super().__post_init__()
        c = type(self).__name__
        if self.position is not None:
            p = np.asarray(self.position, dtype=np.float64) if _is_numeric_seq(self.position) else None
            if p is None or p.shape != (2,) or not np.isfinite(p).all():
                raise ConfigError(f"{c}.position must be None or finite [x, y], got {self.position!r}")
            object.__setattr__(self, "position", (float(p[0]), float(p[1])))
        check_number(c, "fov_heading", self.fov_heading, -math.inf, math.inf, lo_open=True, hi_open=True)


def _is_numeric_seq(value) -> bool:
    try:
        np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return True


# --------------------------------------------------------------------------- visibility
def pack_polygons(polygons, name: str = "polygons") -> np.ndarray:
    """Polygons of different vertex counts as one padded array [M,Kmax,2].

    ``polygons`` is an array [M,K,2] or a sequence of [K_i,2] arrays (K_i >= 3; a repeated
    closing vertex is harmless). Short polygons are padded by repeating their last vertex,
    which adds zero-length edges that never intersect anything.
    """
    if isinstance(polygons, np.ndarray) and polygons.dtype != object:
        arr = np.asarray(polygons, dtype=np.float64)
        if arr.ndim != 3 or arr.shape[-1] != 2 or (arr.shape[0] and arr.shape[1] < 3):
            raise ShapeError(f"{name} must be [M,K,2] with K >= 3, got shape {arr.shape}")
        if not np.isfinite(arr).all():
            raise ShapeError(f"{name} has non-finite coordinates")
        return arr
    polys = [np.asarray(p, dtype=np.float64) for p in polygons]
    if not polys:
        return np.zeros((0, 3, 2))
    for i, p in enumerate(polys):
        if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
            raise ShapeError(f"{name}[{i}] must be [K,2] with K >= 3, got shape {p.shape}")
        if not np.isfinite(p).all():
            raise ShapeError(f"{name}[{i}] has non-finite coordinates")
    k = max(p.shape[0] for p in polys)
    out = np.empty((len(polys), k, 2))
    for i, p in enumerate(polys):
        out[i, :p.shape[0]] = p
        out[i, p.shape[0]:] = p[-1]
    return out


def _outline_samples(corners: np.ndarray, per_edge: int) -> np.ndarray:
    """[A,K,2] outlines -> [A,K*per_edge+1,2]: points along each edge (vertex first), then the centre."""
    nxt = np.roll(corners, -1, axis=-2)
    frac = np.arange(per_edge, dtype=np.float64) / per_edge  # [s]
    pts = corners[:, :, None, :] + frac[None, None, :, None] * (nxt - corners)[:, :, None, :]
    pts = pts.reshape(corners.shape[0], -1, 2)
    return np.concatenate([pts, corners.mean(axis=1, keepdims=True)], axis=1)


def _crossings(rays: np.ndarray, e0: np.ndarray, edge: np.ndarray):
    """Sight segments from the origin to ``rays`` [P,S,2] against polygon edges ``e0 + u*edge`` [P,K,2].

    Returns (hit [K,P,S] bool, t [K,P,S]) where t in (0,1) is the crossing's position along
    the sight segment (edge-major, so that reducing over the edges works on whole [P,S]
    slices). The edge parameter u runs over [0, 1) so that a sight line through a shared
    vertex crosses exactly one of its two edges (parity stays right).
    """
    rx, ry = rays[None, :, :, 0], rays[None, :, :, 1]  # [1,P,S]
    sx, sy = edge[:, :, 0].T[:, :, None], edge[:, :, 1].T[:, :, None]  # [K,P,1]
    ex, ey = e0[:, :, 0].T[:, :, None], e0[:, :, 1].T[:, :, None]
    denom = rx * sy - ry * sx  # cross(r, s)
    t_num = ex * sy - ey * sx  # cross(e0, s)
    u_num = ex * ry - ey * rx  # cross(e0, r)
    nz = denom != 0.0
    inv = 1.0 / np.where(nz, denom, 1.0)
    t = t_num * inv
    u = u_num * inv
    hit = nz & (t > _T_EPS) & (t < 1.0 - _T_EPS) & (u >= 0.0) & (u < 1.0)
    return hit, t


def _contains_origin(polys: np.ndarray, group: np.ndarray | None = None) -> np.ndarray:
    """[M,K,2] (local frame) -> [M] bool: the origin lies inside the polygon (even-odd rule).

    ``group`` [M] (non-decreasing ints, e.g. frames) gives each polygon the probing ray of its
    own group, as if every group were tested on its own; None: one group.
    """
    if polys.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    if group is None:
        far = np.full(polys.shape[0], np.abs(polys).max() * 4.0 + 10.0)
    else:
        starts = np.flatnonzero(np.r_[True, group[1:] != group[:-1]])
        peak = np.maximum.reduceat(np.abs(polys).max(axis=(1, 2)), starts)
        far = np.repeat(peak * 4.0 + 10.0, np.diff(np.r_[starts, group.size]))
    ray = np.stack([far, far * 0.7548776662466927], axis=-1)[:, None, :]  # irrational slope
    e1 = np.roll(polys, -1, axis=1)
    hit, _ = _crossings(ray, polys, e1 - polys)
    return (hit.sum(axis=(0, 2)) % 2) == 1


def _angular_extent(polys: np.ndarray):
    """[M,K,2] (local frame) -> centre bearing [M], half-width [M] (pi when it may surround the origin),
    distance of the centre [M], bounding radius [M]."""
    centre = polys.mean(axis=1)
    ang = np.arctan2(centre[:, 1], centre[:, 0])
    v_ang = np.arctan2(polys[..., 1], polys[..., 0])
    half = np.abs(wrap_angle(v_ang - ang[:, None])).max(axis=1)
    half = np.where(half >= 0.5 * np.pi, np.pi, half)  # the hull may contain the origin: no bound
    dist = np.hypot(centre[:, 0], centre[:, 1])
    radius = np.hypot(*(polys - centre[:, None]).transpose(2, 0, 1)).max(axis=1)
    return ang, half, dist, radius


_PAIR_CHUNK = 4096  # (target, occluder) pairs per sight-line batch: bounds the [K,P,S] temporaries
_WIDE_HALF = 0.3  # [rad] occluders at least this wide (half-angle) are paired with every target of their frame


def _bearing_candidates(t_group: np.ndarray, t_ang: np.ndarray, t_half: np.ndarray, o_group: np.ndarray,
                        o_ang: np.ndarray, o_half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(target, occluder) pairs of the same group whose bearings may overlap, sorted by target.

    A superset of the pairs with ``|wrap(t_ang - o_ang)| <= t_half + o_half``: occluders with
    ``o_half >= _WIDE_HALF`` go with every target of their group, the others with the targets
    they lie within ``t_half + _WIDE_HALF`` (plus a margin) of, found by binary search over
    the occluders sorted by (group, bearing). Groups are non-decreasing ints. Returns
    (target index, occluder index), the occluders of a target in no particular order.
    """
    nt = t_group.size
    groups = int(max(t_group.max(initial=0), o_group.max(initial=0))) + 1
    wide = o_half >= _WIDE_HALF
    w_idx = np.flatnonzero(wide)  # grouped, as o_group is
    n_idx = np.flatnonzero(~wide)
    key = o_group[n_idx] * 8.0 + o_ang[n_idx]  # bearings lie in [-pi, pi]: groups stay apart
    order = np.argsort(key, kind="stable")
    n_sorted, key = n_idx[order], key[order]
    source = np.concatenate([w_idx, n_sorted])
    # up to four ranges of ``source`` per target: its group's wide occluders, then the narrow
    # ones within the bearing window (wrapped at +-pi: up to three pieces)
    per_group = np.bincount(o_group[w_idx], minlength=groups)
    starts = np.zeros((nt, 4), dtype=np.int64)
    stops = np.zeros((nt, 4), dtype=np.int64)
    stops[:, 0] = np.cumsum(per_group)[t_group]
    starts[:, 0] = stops[:, 0] - per_group[t_group]
    base = t_group * 8.0
    win = t_half + _WIDE_HALF + 1e-6
    lo, hi = t_ang - win, t_ang + win
    whole = win >= np.pi
    pieces = (
        (np.where(whole, -4.0, np.maximum(lo, -np.pi)), np.where(whole, 4.0, np.minimum(hi, np.pi)),
         np.ones(nt, dtype=bool)),
        (lo + 2.0 * np.pi, np.full(nt, np.pi), ~whole & (lo < -np.pi)),
        (np.full(nt, -np.pi), hi - 2.0 * np.pi, ~whole & (hi > np.pi)),
    )
    for c, (a0, a1, use) in enumerate(pieces, start=1):
        s0 = np.searchsorted(key, base + a0, side="left")
        s1 = np.searchsorted(key, base + a1, side="right")
        starts[:, c] = np.where(use, s0, 0) + w_idx.size
        stops[:, c] = np.where(use, np.maximum(s1, s0), 0) + w_idx.size
    lengths = (stops - starts).ravel()
    total = int(lengths.sum())
    ai = np.repeat(np.repeat(np.arange(nt), 4), lengths)
    pos = np.arange(total) - np.repeat(np.cumsum(lengths) - lengths, lengths) + np.repeat(starts.ravel(), lengths)
    return ai, source[pos]


def _visibility_local(targets: np.ndarray, occ: np.ndarray, owner: np.ndarray, per_edge: int,
                      observer_height: float | None, target_heights: np.ndarray | None,
                      occluder_heights: np.ndarray | None, t_ext=None, o_ext=None,
                      t_group: np.ndarray | None = None, o_group: np.ndarray | None = None) -> np.ndarray:
    """Core of ``visible_fraction`` in the observer's frame (observer at the origin). Shapes checked.

    ``t_ext`` / ``o_ext`` are the ``_angular_extent`` of targets / occluders when already known.
    ``t_group`` / ``o_group`` (non-decreasing ints, both or neither) batch independent scenes,
    e.g. the frames of a run, each in its own observer frame: a target is only tested against
    the occluders of its own group, and ``owner`` holds target indices over all groups. The
    result equals one call per group.
    """
    a = targets.shape[0]
    if a == 0:
        return np.zeros(0)
    if occ.shape[0] == 0:
        return np.ones(a)
    t_ang, t_half, t_dist, t_rad = _angular_extent(targets) if t_ext is None else t_ext
    o_ang, o_half, o_dist, o_rad = _angular_extent(occ) if o_ext is None else o_ext
    usable = np.ones(occ.shape[0], dtype=bool)
    maybe = np.flatnonzero(o_dist <= o_rad)  # only these can contain the observer
    if maybe.size:
        usable[maybe] = ~_contains_origin(occ[maybe], None if o_group is None else o_group[maybe])
    # Candidate (target, occluder) pairs of a group: those whose bearings may overlap
    # (``_bearing_candidates``), then filtered from the cheapest test on: some part of the
    # occluder is nearer than the farthest part of the target; it is not the target itself;
    # their bearings overlap; and (2.5-D) a sight line can dip below the occluder's top.
    usable_idx = np.flatnonzero(usable)
    if t_group is None:
        t_group = np.zeros(a, dtype=np.int64)
        o_group = np.zeros(occ.shape[0], dtype=np.int64)
    ai, mj = _bearing_candidates(t_group, t_ang, t_half, o_group[usable_idx], o_ang[usable_idx],
                                 o_half[usable_idx])
    near = (o_dist - o_rad)[usable_idx][mj] < (t_dist + t_rad)[ai]
    ai, mj = ai[near], mj[near]
    mi = usable_idx[mj]
    keep = owner[mi] != ai
    d = t_ang[ai] - o_ang[mi]
    keep &= np.abs(np.mod(d + np.pi, 2.0 * np.pi) - np.pi) <= t_half[ai] + o_half[mi] + 1e-9
    if observer_height is not None:
        # A sight line from above both the occluder's top and the sample point descends; it can
        # pass below the top only if the occluder reaches far enough towards the target:
        # (farthest occluder distance) / (nearest target distance) > (H - h_occ) / (H - h_target).
        h0 = float(observer_height)
        h_occ, h_tgt = occluder_heights[mi], target_heights[ai]
        above = (h0 > h_occ) & (h0 > h_tgt)
        needed = (h0 - h_occ) / np.maximum(h0 - h_tgt, 1e-9)
        keep &= ~(above & ((o_dist + o_rad)[mi] <= needed * np.maximum(t_dist - t_rad, 1e-9)[ai]))
    ai, mi = ai[keep], mi[keep]
    if ai.size == 0:
        return np.ones(a)
    new_target = np.r_[True, ai[1:] != ai[:-1]]  # pairs come sorted by target index
    starts = np.flatnonzero(new_target)
    samples = _outline_samples(targets[ai[starts]], per_edge)  # [U,S,2], only targets with candidates
    which = np.cumsum(new_target) - 1  # pair -> row of samples
    edges = np.roll(occ, -1, axis=1) - occ  # [M,K,2]
    blocked = np.empty((ai.size, samples.shape[1]), dtype=bool)  # [P,S]
    for lo in range(0, ai.size, _PAIR_CHUNK):
        sl = slice(lo, lo + _PAIR_CHUNK)
        m = mi[sl]
        hit, t = _crossings(samples[which[sl]], occ[m], edges[m])  # [K,p,S]
        crossed = hit[0].copy()  # any edge crossed [p,S]
        for h in hit[1:]:
            crossed |= h
        if observer_height is None:
            blocked[sl] = crossed
        else:
            inside = hit[0].copy()  # an odd number of edges crossed: the sample point lies within the footprint
            t_in = np.where(hit[0], t[0], np.inf)  # first and last crossing along the sight line
            t_out = np.where(hit[0], t[0], -np.inf)
            for h, tk in zip(hit[1:], t[1:]):
                inside ^= h
                np.minimum(t_in, np.where(h, tk, np.inf), out=t_in)
                np.maximum(t_out, np.where(h, tk, -np.inf), out=t_out)
            t_out = np.where(inside, 1.0, t_out)
            h0 = float(observer_height)
            slope = (target_heights[ai[sl]] - h0)[:, None]  # [p,1]
            lowest = np.minimum(h0 + slope * np.minimum(t_in, 1.0), h0 + slope * np.maximum(t_out, 0.0))
            blocked[sl] = crossed & (lowest < occluder_heights[m][:, None])
    # OR over the occluders of each target
    any_blocked = np.logical_or.reduceat(blocked, starts, axis=0)  # [U,S]
    frac = np.ones(a)
    frac[ai[starts]] = 1.0 - any_blocked.mean(axis=1)
    return frac


def visible_fraction(observer_xy, target_corners, occluders=(), *, occluder_owner=None,
                     observer_height: float | None = None, target_heights=None, occluder_heights=None,
                     samples_per_edge: int = 2) -> np.ndarray:
    """Fraction of each target's outline sample points that the observer can see.

    Args:
        observer_xy:      [2] sensor position [m].
        target_corners:   [A,K,2] target outlines [m] (``box_corners`` gives [A,4,2]).
        occluders:        [M,K',2] array or a sequence of [K_i,2] polygons [m]: the other road
                          users' boxes of this frame and the building footprints.
        occluder_owner:   [M] int, the target index each occluder is the box of (-1: not a
                          target). A target never occludes itself. None: occluders whose
                          outline equals a target's outline are matched to that target.
        observer_height:  [m] sensor height. None gives the 2-D test: any occluder crossing
                          a sight line blocks it. Otherwise a sight line is blocked only where
                          it passes over an occluder lower than the occluder's height.
        target_heights:   [A] [m] height of the target's sample points (with observer_height).
        occluder_heights: [M] [m] height of each occluder, ``inf`` allowed (with observer_height).
        samples_per_edge: sample points per outline edge (1: the vertices only), plus the centre.
    Returns:
        [A] float64 in [0, 1].

    Occluders that contain the observer are ignored. Vectorised over targets x sample points
    x occluder edges, after a bearing/distance prefilter of the (target, occluder) pairs.

    Example (a wall between the observer and a box):
        >>> wall = np.array([[10., -5.], [11., -5.], [11., 5.], [10., 5.]])
        >>> box = box_corners(np.array([[20., 0.]]), 0.0, 4.0, 2.0)
        >>> visible_fraction(np.zeros(2), box, [wall])
        array([0.])
    """
    obs = np.asarray(observer_xy, dtype=np.float64)
    if obs.shape != (2,) or not np.isfinite(obs).all():
        raise ShapeError(f"observer_xy must be a finite [2] point, got shape {obs.shape}")
    tgt = np.asarray(target_corners, dtype=np.float64)
    if tgt.ndim != 3 or tgt.shape[-1] != 2 or (tgt.shape[0] and tgt.shape[1] < 3):
        raise ShapeError(f"target_corners must be [A,K,2] with K >= 3, got shape {tgt.shape}")
    if not np.isfinite(tgt).all():
        raise ShapeError("target_corners has non-finite coordinates")
    occ = pack_polygons(occluders, "occluders")
    if int(samples_per_edge) != samples_per_edge or samples_per_edge < 1:
        raise ShapeError(f"samples_per_edge must be an integer >= 1, got {samples_per_edge!r}")
    a, m = tgt.shape[0], occ.shape[0]
    if occluder_owner is None:
        owner = np.full(m, -1, dtype=np.int64)
        if a and m and occ.shape[1] == tgt.shape[1]:
            same = np.all(np.abs(occ[None] - tgt[:, None]) <= 1e-9, axis=(2, 3))  # [A,M]
            has = same.any(axis=0)
            owner[has] = np.argmax(same, axis=0)[has]
    else:
        owner = np.asarray(occluder_owner)
        if owner.shape != (m,) or owner.dtype.kind not in "iu":
            raise ShapeError(f"occluder_owner must be [M]=[{m}] integers, got shape {owner.shape}, "
                             f"dtype {owner.dtype}")
        owner = owner.astype(np.int64)
    th = oh = None
    if observer_height is not None:
        if target_heights is None or occluder_heights is None:
            raise ShapeError("observer_height needs target_heights [A] and occluder_heights [M]")
        th = np.broadcast_to(np.asarray(target_heights, dtype=np.float64), (a,))
        oh = np.broadcast_to(np.asarray(occluder_heights, dtype=np.float64), (m,))
        if not np.isfinite(float(observer_height)) or not np.isfinite(th).all() or np.isnan(oh).any():
            raise ShapeError("observer_height and target_heights must be finite, occluder_heights not NaN")
    return _visibility_local(tgt - obs, occ - obs, owner, int(samples_per_edge),
                             None if observer_height is None else float(observer_height), th, oh)


# ----------------------------------------------------------------------------- observer
@dataclass(frozen=True)
class Observer:
    """Where a sensor is at each frame of a ``GroundTruth``.

    Fields:
        xy           [T,2] sensor position [m] (NaN where ``active`` is False)
        heading      [T] [rad] centre of the field of view
        active       [T] bool, the sensor exists this frame (a vehicle sensor needs its vehicle)
        agent_index  index of the agent carrying the sensor, or None for a fixed sensor. That
                     agent is neither a target nor an occluder; its own rows are recorded exact.
    """

    xy: np.ndarray
    heading: np.ndarray
    active: np.ndarray
    agent_index: int | None = None

    @classmethod
    def riding(cls, truth: GroundTruth, agent_index: int) -> "Observer":
        """A sensor on agent ``agent_index`` (its box centre, looking along its heading)."""
        if not 0 <= int(agent_index) < truth.num_agents:
            raise ConfigError(f"agent_index {agent_index} outside [0, {truth.num_agents})")
        i = int(agent_index)
        active = truth.present[i].copy()
        xy = np.where(active[:, None], truth.states[i, :, :2], np.nan)
        return cls(xy=xy, heading=truth.states[i, :, AgentState.HEADING].copy(), active=active, agent_index=i)

    @classmethod
    def fixed(cls, truth: GroundTruth, position, heading: float = 0.0) -> "Observer":
        """A sensor standing at ``position`` [2] for the whole run."""
        p = np.asarray(position, dtype=np.float64)
        if p.shape != (2,) or not np.isfinite(p).all():
            raise ConfigError(f"position must be finite [x, y], got {position!r}")
        t = truth.num_frames
        return cls(xy=np.broadcast_to(p, (t, 2)).copy(), heading=np.full(t, float(heading)),
                   active=np.ones(t, dtype=bool), agent_index=None)


# ---------------------------------------------------------------------------- detections
@dataclass(frozen=True)
class Detections:
    """What one sensor recorded over a ``GroundTruth`` of A agents and T frames.

    Per-row fields (N rows, sorted by frame then true agent index):
        frame         [N] int64 frame index into the truth's time grid (arrival frame after a V2X delay)
        agent         [N] int64 index of the true agent in the ``GroundTruth``
        sensor_id     [N] str   sensor-side track id
        states        [N,5] float64 ``AgentState`` columns, noisy
        z             [N] float64 box-centre height [m]
        sizes         [N,3] float64 length, width, height [m], noisy
        capture_frame [N] int64 frame the row's content was captured (== frame unless delayed)
    Per-agent fields:
        status        [A,T] int8 ``DetectionStatus`` (after a V2X delay: of the content that
                      arrived at that frame)
        visible       [A,T] float64 visible fraction of agents in view; NaN elsewhere
    Other:
        truth_of      dict sensor id -> true agent id
        view          "vehicle" or "infrastructure"
        observer_xy   [T,2] sensor position [m] (NaN where it had no sensor)
        observer_index index of the agent carrying the sensor, or None
        dt            [s] frame period
    """

    frame: np.ndarray
    agent: np.ndarray
    sensor_id: np.ndarray
    states: np.ndarray
    z: np.ndarray
    sizes: np.ndarray
    capture_frame: np.ndarray
    status: np.ndarray
    visible: np.ndarray
    truth_of: dict[str, str] = field(default_factory=dict)
    view: str = "vehicle"
    observer_xy: np.ndarray | None = None
    observer_index: int | None = None
    dt: float = 0.1

    @property
    def num_rows(self) -> int:
        return int(self.frame.shape[0])

    @property
    def num_frames(self) -> int:
        return int(self.status.shape[1])

    @property
    def num_agents(self) -> int:
        return int(self.status.shape[0])

    @property
    def is_self(self) -> np.ndarray:
        """[N] bool, rows of the sensor's own vehicle."""
        if self.observer_index is None:
            return np.zeros(self.num_rows, dtype=bool)
        return self.agent == self.observer_index

    @property
    def detected(self) -> np.ndarray:
        """[A,T] bool, the agent has a row in that frame."""
        out = np.zeros(self.status.shape, dtype=bool)
        out[self.agent, self.frame] = True
        return out

    def ids_of(self, true_id: str) -> list[str]:
        """Every sensor id the agent ``true_id`` had, in order of first appearance."""
        return [s for s in dict.fromkeys(self.sensor_id.tolist()) if self.truth_of.get(s) == true_id]

    def validate(self, where: str = "Detections") -> "Detections":
        n = self.frame.shape[0]
        expect = {"agent": (n,), "sensor_id": (n,), "states": (n, 5), "z": (n,), "sizes": (n, 3),
                  "capture_frame": (n,)}
        for name, shape in expect.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ShapeError(f"{where}: {name} must have shape {shape}, got {got}")
        if self.visible.shape != self.status.shape:
            raise ShapeError(f"{where}: visible must have shape {self.status.shape}, got {self.visible.shape}")
        if n:
            if self.frame.min() < 0 or self.frame.max() >= self.num_frames:
                raise ShapeError(f"{where}: frame must lie in [0, {self.num_frames})")
            if self.agent.min() < 0 or self.agent.max() >= self.num_agents:
                raise ShapeError(f"{where}: agent must lie in [0, {self.num_agents})")
        for name in ("states", "z", "sizes"):
            if not np.isfinite(getattr(self, name)).all():
                raise ShapeError(f"{where}: {name} must be finite")
        missing = set(self.sensor_id.tolist()) - set(self.truth_of)
        if missing:
            raise ShapeError(f"{where}: sensor ids {sorted(missing)[:5]} missing from truth_of")
        return self

    def window(self, truth: GroundTruth, start: int, stop: int) -> "Detections":
        """The detections of frames ``start .. stop-1``, indexed like ``truth.window(start, stop)``.

        Agent indices are remapped to the window's agents (those present in it); rows of agents
        absent from the window (possible only for delayed rows) are dropped.
        """
        if not 0 <= start < stop <= self.num_frames:
            raise ShapeError(f"window [{start}, {stop}) must lie within [0, {self.num_frames}]")
        keep_agents = truth.present[:, start:stop].any(axis=1)
        remap = np.full(truth.num_agents, -1, dtype=np.int64)
        remap[keep_agents] = np.arange(int(keep_agents.sum()))
        rows = (self.frame >= start) & (self.frame < stop) & (remap[self.agent] >= 0)
        ids = self.sensor_id[rows]
        obs_index = None if self.observer_index is None else int(remap[self.observer_index])
        return dataclasses.replace(
            self, frame=self.frame[rows] - start, agent=remap[self.agent[rows]], sensor_id=ids,
            states=self.states[rows], z=self.z[rows], sizes=self.sizes[rows],
            capture_frame=self.capture_frame[rows] - start, status=self.status[keep_agents, start:stop],
            visible=self.visible[keep_agents, start:stop],
            truth_of={s: self.truth_of[s] for s in dict.fromkeys(ids.tolist())},
            observer_xy=None if self.observer_xy is None else self.observer_xy[start:stop],
            observer_index=obs_index if obs_index is None or obs_index >= 0 else None)

    def through_link(self, config: V2XLinkConfig, rng: np.random.Generator, dt: float | None = None) -> "Detections":
        """These detections (an infrastructure view) as the vehicle receives them over the V2X link.

        The model is ``coplan.data.v2x``'s (call it through ``apply_link``): the delay shifts rows
        by whole frames of ``dt`` (default ``self.dt``; ConfigError otherwise), ``capture_frame``
        keeps when each row was captured, ``status`` and ``visible`` move with the content
        (frames before the first arrival read ``DROPPED``, lost messages too). ``rng`` draws one
        loss draw per captured frame, then the noise of the kept rows.
        """
        self.validate("apply_link: detections")
        shift = config.delay_steps(self.dt if dt is None else dt)
        t = self.num_frames
        lost = rng.random(t) < config.packet_loss  # [T] one draw per captured frame
        keep = ~lost[self.capture_frame]
        states = self.states[keep].copy()
        n = states.shape[0]
        noise = rng.standard_normal((n, 5))
        states[:, AgentState.X] += config.position_noise * noise[:, 0]
        states[:, AgentState.Y] += config.position_noise * noise[:, 1]
        states[:, AgentState.HEADING] = wrap_exact(states[:, AgentState.HEADING] + config.heading_noise * noise[:, 2])
        states[:, AgentState.VX] += config.velocity_noise * noise[:, 3]
        states[:, AgentState.VY] += config.velocity_noise * noise[:, 4]
        frame = self.frame[keep] + shift
        arrived = frame < t
        status = self.status.copy()
        lost_rows = np.zeros(status.shape, dtype=bool)
        lost_rows[self.agent[~keep], self.frame[~keep]] = True
        status[lost_rows] = DetectionStatus.DROPPED
        visible = self.visible
        if shift:
            shift = min(shift, t)
            head = np.where(self.status[:, :shift] == DetectionStatus.ABSENT, DetectionStatus.ABSENT,
                            DetectionStatus.DROPPED).astype(np.int8)
            status = np.concatenate([head, status[:, :t - shift]], axis=1)
            visible = np.concatenate([np.full((self.num_agents, shift), np.nan), visible[:, :t - shift]], axis=1)
        ids = self.sensor_id[keep][arrived]
        logger.debug("V2X link: %d of %d rows lost, %d not arrived, delay %d frames", int((~keep).sum()),
                     self.num_rows, int((~arrived).sum()), shift)
        return dataclasses.replace(
            self, frame=frame[arrived], agent=self.agent[keep][arrived], sensor_id=ids, states=states[arrived],
            z=self.z[keep][arrived], sizes=self.sizes[keep][arrived], capture_frame=self.capture_frame[keep][arrived],
            status=status, visible=visible.copy(), truth_of={s: self.truth_of[s] for s in dict.fromkeys(ids.tolist())})

    def to_table(self, truth: GroundTruth, tags: dict[str, Tag] | None, city: str, intersect_id: str,
                 t_offset: float = 0.0) -> pd.DataFrame:
        """A V2X-Seq trajectory table (``coplan.data.schema``) of these detections.

        Args:
            truth:        the ``GroundTruth`` the detections were made from (types, timestamps).
            tags:         true agent id -> ``Tag`` for every sensor id of that agent; others get
                          OTHERS, and the vehicle's own rows AV unless ``tags`` says otherwise.
                          (V2X-Seq infrastructure files hold only OTHERS: pass None there.)
            city, intersect_id: the strings written in those columns.
            t_offset:     [s] added to every timestamp (sensors are not synchronised).
        """
        if truth.num_agents != self.num_agents or truth.num_frames != self.num_frames:
            raise ShapeError(f"to_table: detections cover {self.num_agents} agents x {self.num_frames} frames, "
                             f"the truth {truth.num_agents} x {truth.num_frames}")
        if not math.isfinite(float(t_offset)):
            raise ShapeError(f"to_table: t_offset must be finite, got {t_offset!r}")
        from coplan.data.tfd import as_trajectory_table

        n = self.num_rows
        tag = np.full(n, int(Tag.OTHERS), dtype=np.int8)
        tag[self.is_self] = int(Tag.AV)
        for true_id, t in (tags or {}).items():
            hits = np.flatnonzero(truth.ids == true_id)
            if hits.size == 0:
                raise KeyError(f"to_table: tagged agent {true_id!r} is not in the ground truth")
            tag[self.agent == hits[0]] = int(Tag(t))
        s = self.states
        frame = pd.DataFrame({
            "city": np.full(n, city, dtype=object),
            "timestamp": truth.timestamps[self.frame] + float(t_offset),
            "id": self.sensor_id.astype(object),
            "type": truth.types[self.agent].astype(np.int8),
            "sub_type": truth.sub_types[self.agent].astype(np.int8),
            "tag": tag,
            "x": s[:, AgentState.X], "y": s[:, AgentState.Y], "z": self.z,
            "length": self.sizes[:, 0], "width": self.sizes[:, 1], "height": self.sizes[:, 2],
            "theta": s[:, AgentState.HEADING], "v_x": s[:, AgentState.VX], "v_y": s[:, AgentState.VY],
            "intersect_id": np.full(n, intersect_id, dtype=object),
        })
        return as_trajectory_table(frame, cooperative=False)


# ------------------------------------------------------------------------------ observe
def observe(truth: GroundTruth, observer: Observer, config: SensorConfig, rng: np.random.Generator,
            buildings: Sequence[np.ndarray] | np.ndarray = ()) -> Detections:
    """Run one sensor over a whole ``GroundTruth`` (see the module docstring for the model).

    Args:
        truth:     the run (validated here).
        observer:  where the sensor is each frame (``Observer.riding`` / ``Observer.fixed``).
        config:    ``VehicleSensorConfig`` or ``InfrastructureSensorConfig``.
        rng:       the only source of randomness.
        buildings: building footprints, a sequence of [K,2] polygons [m] (or [M,K,2]).
    Returns:
        ``Detections`` of this view.
    """
    truth.validate("observe: truth")
    rng = check_rng(rng)
    if not isinstance(config, SensorConfig):
        raise TypeError(f"config must be a SensorConfig, got {type(config).__name__}")
    a, t = truth.num_agents, truth.num_frames
    if observer.xy.shape != (t, 2) or observer.heading.shape != (t,) or observer.active.shape != (t,):
        raise ShapeError(f"observer arrays must be xy [{t},2], heading [{t}], active [{t}]; got "
                         f"{observer.xy.shape}, {observer.heading.shape}, {observer.active.shape}")
    obs_idx = observer.agent_index
    bld = pack_polygons(buildings, "buildings")
    k_occ = max(4, bld.shape[1])  # one vertex count for boxes and buildings
    bld = _pad_vertices(bld, k_occ)
    bld_centre = bld.mean(axis=1) if bld.shape[0] else np.zeros((0, 2))
    bld_radius = (np.hypot(*(bld - bld_centre[:, None]).transpose(2, 0, 1)).max(axis=1)
                  if bld.shape[0] else np.zeros(0))

    status = np.full((a, t), int(DetectionStatus.ABSENT), dtype=np.int8)
    visible = np.full((a, t), np.nan)
    not_self = np.ones(a, dtype=bool)
    if obs_idx is not None:
        not_self[obs_idx] = False
    dropped = rng.random(t) < config.frame_drop_probability  # [T] one draw per frame, always
    # Every frame is an independent scene (no randomness until the misses below), so all
    # frames are processed at once: one entry per (frame, road user), frame-major.
    users = truth.present & not_self[:, None] & np.asarray(observer.active, dtype=bool)[None, :]  # [A,T]
    status[users & dropped[None, :]] = DetectionStatus.DROPPED
    e_f, e_a = np.nonzero((users & ~dropped[None, :]).T)  # [E] frame-major, agents ascending
    if e_f.size:
        _visibility_over_frames(truth, observer, config, e_f, e_a, bld, bld_centre, bld_radius, k_occ,
                                status, visible)

    # misses: one draw per (agent, frame) that was visible, frame-major order
    cand_f, cand_a = np.nonzero((status == DetectionStatus.DETECTED).T)
    missed = rng.random(cand_f.size) < config.miss_probability
    status[cand_a[missed], cand_f[missed]] = DetectionStatus.MISSED
    det = status == DetectionStatus.DETECTED
    if obs_idx is not None:
        status[obs_idx, observer.active & truth.present[obs_idx]] = DetectionStatus.SELF

    sensor_num = _track_ids(det, config, rng)  # [A,T] int, -1 where no row
    rows_a, rows_f = np.nonzero((status == DetectionStatus.DETECTED) | (status == DetectionStatus.SELF))
    order = np.lexsort((rows_a, rows_f))  # nonzero of [A,T] is agent-major; sort by frame, then agent
    rows_a, rows_f = rows_a[order], rows_f[order]
    is_self = (rows_a == obs_idx) if obs_idx is not None else np.zeros(rows_a.size, dtype=bool)
    n = rows_a.size
    states = truth.states[rows_a, rows_f].copy()
    sizes = truth.sizes[rows_a].copy()
    noisy = ~is_self
    k = int(noisy.sum())
    noise = rng.standard_normal((k, 8))
    states[noisy, AgentState.X] += config.position_noise * noise[:, 0]
    states[noisy, AgentState.Y] += config.position_noise * noise[:, 1]
    states[noisy, AgentState.HEADING] = wrap_exact(states[noisy, AgentState.HEADING]
                                                   + config.heading_noise * noise[:, 2])
    states[noisy, AgentState.VX] += config.velocity_noise * noise[:, 3]
    states[noisy, AgentState.VY] += config.velocity_noise * noise[:, 4]
    sizes[noisy] = np.maximum(sizes[noisy] + config.size_noise * noise[:, 5:8], _MIN_SIZE)
    states[is_self, AgentState.HEADING] = wrap_exact(states[is_self, AgentState.HEADING])

    nums = sensor_num[rows_a, rows_f]
    nums[is_self] = 0
    if nums.size and nums.max() >= config.id_capacity:
        raise ConfigError(f"{type(config).__name__}.id_base={config.id_base} leaves room for {config.id_capacity} "
                          f"sensor ids; this run needs {int(nums.max()) + 1} (observe shorter windows, or "
                          f"use a larger id_base such as {config.id_base * 10})")
    # ids have the digit count of id_base (checked above): numeric order is their string order
    uniq, first_row, inverse = np.unique(nums, return_index=True, return_inverse=True)
    uniq_id = (uniq + int(config.id_base)).astype(str)
    sensor_id = uniq_id[inverse.reshape(-1)]
    truth_of = dict(zip(uniq_id.tolist(), truth.ids[rows_a[first_row]].astype(str).tolist()))
    logger.debug("%s view: %d rows, %d sensor ids over %d agents x %d frames", config.view, n,
                 len(truth_of), a, t)
    return Detections(frame=rows_f.astype(np.int64), agent=rows_a.astype(np.int64), sensor_id=sensor_id,
                      states=states, z=truth.z[rows_a, rows_f].copy(), sizes=sizes,
                      capture_frame=rows_f.astype(np.int64), status=status, visible=visible,
                      truth_of=truth_of, view=config.view, observer_xy=observer.xy.copy(),
                      observer_index=obs_idx, dt=float(truth.dt))


_PAIRS_PER_BATCH = 1 << 17  # candidate (target, occluder) pairs generated per batch of frames


def _visibility_over_frames(truth: GroundTruth, observer: Observer, config: SensorConfig, e_f: np.ndarray,
                            e_a: np.ndarray, bld: np.ndarray, bld_centre: np.ndarray, bld_radius: np.ndarray,
                            k_occ: int, status: np.ndarray, visible: np.ndarray) -> None:
    """Field of view and occlusion of every entry (frame ``e_f``, agent ``e_a``), frame-major.

    Fills ``status`` (OUT_OF_VIEW, DETECTED, OCCLUDED) and ``visible`` in place. Each frame is
    its own scene in the observer's frame, exactly as if the frames were processed one by one:
    the occluders of a frame are the boxes of all its road users (in view or not; with
    ``road_users_occlude``) followed by the buildings within range, frames with no target in
    view are skipped. The frames are batched to keep the numpy calls few and the temporaries
    bounded.
    """
    states = truth.states
    ox, oy = observer.xy[e_f, 0], observer.xy[e_f, 1]
    dx, dy = states[e_a, e_f, AgentState.X] - ox, states[e_a, e_f, AgentState.Y] - oy
    in_view = np.hypot(dx, dy) <= config.max_range
    half_fov = 0.5 * config.fov
    if half_fov < math.pi:
        in_view &= np.abs(wrap_angle(np.arctan2(dy, dx) - observer.heading[e_f])) <= half_fov
    status[e_a[~in_view], e_f[~in_view]] = DetectionStatus.OUT_OF_VIEW
    # frames with at least one target in view; ``rank`` numbers them 0..G-1
    frames = np.unique(e_f[in_view])
    if frames.size == 0:
        return
    rank = np.full(truth.num_frames, -1, dtype=np.int64)
    rank[frames] = np.arange(frames.size)
    take = rank[e_f] >= 0
    e_f, e_a, dx, dy, in_view = e_f[take], e_a[take], dx[take], dy[take], in_view[take]
    e_g = rank[e_f]  # [E] group (frame) of each entry
    heights = truth.sizes[:, 2]
    boxes = _pad_vertices(box_corners(np.stack([dx, dy], axis=-1), states[e_a, e_f, AgentState.HEADING],
                                      truth.sizes[e_a, 0], truth.sizes[e_a, 1]), k_occ)  # [E,K,2]
    box_ext = _angular_extent(boxes)
    top = truth.z[e_a, e_f] + 0.5 * heights[e_a]
    sample_h = truth.z[e_a, e_f] + (config.target_height_fraction - 0.5) * heights[e_a]
    if bld.shape[0]:  # buildings within range of the observer, per frame [G,B]
        fx, fy = observer.xy[frames, 0], observer.xy[frames, 1]
        near = np.hypot(bld_centre[None, :, 0] - fx[:, None], bld_centre[None, :, 1] - fy[:, None]) \
            - bld_radius[None, :] <= config.max_range
        b_g, b_i = np.nonzero(near)  # frame-major
        b_poly = bld[b_i] - observer.xy[frames[b_g]][:, None, :]
        b_ext = _angular_extent(b_poly)
    else:
        b_g = b_i = np.zeros(0, dtype=np.int64)
        b_poly, b_ext = np.zeros((0, k_occ, 2)), tuple(np.zeros(0) for _ in range(4))
    tgt = np.flatnonzero(in_view)  # [N] entries that are targets, frame-major
    t_index = np.full(e_f.size, -1, dtype=np.int64)
    t_index[tgt] = np.arange(tgt.size)
    # the occluders, grouped by frame: the frame's road users (when they occlude), then its buildings
    if config.road_users_occlude:
        o_g = np.concatenate([e_g, b_g])
        o_order = np.argsort(o_g, kind="stable")
        o_poly = np.concatenate([boxes, b_poly])[o_order]
        o_ext = tuple(np.concatenate([u, b])[o_order] for u, b in zip(box_ext, b_ext))
        o_owner = np.concatenate([t_index, np.full(b_g.size, -1, dtype=np.int64)])[o_order]
        o_h = np.concatenate([top, np.full(b_g.size, config.building_height)])[o_order]
        o_g = o_g[o_order]
    else:
        o_g, o_poly, o_ext = b_g, b_poly, b_ext
        o_owner, o_h = np.full(b_g.size, -1, dtype=np.int64), np.full(b_g.size, config.building_height)
    # batches of whole frames with a bounded number of candidate pairs
    n_t = np.bincount(e_g[tgt], minlength=frames.size)
    n_o = np.bincount(o_g, minlength=frames.size)
    cost = np.cumsum(n_t * n_o)
    t_end, o_end = np.cumsum(n_t), np.cumsum(n_o)
    frac = np.ones(tgt.size)
    g0 = 0
    while g0 < frames.size:
        base = cost[g0 - 1] if g0 else 0
        g1 = max(g0 + 1, int(np.searchsorted(cost, base + _PAIRS_PER_BATCH, side="right")))
        ts, te = (t_end[g0 - 1] if g0 else 0), t_end[g1 - 1]
        os_, oe = (o_end[g0 - 1] if g0 else 0), o_end[g1 - 1]
        if te > ts and oe > os_:
            sel = tgt[ts:te]
            frac[ts:te] = _visibility_local(
                boxes[sel], o_poly[os_:oe], o_owner[os_:oe] - np.where(o_owner[os_:oe] >= 0, ts, 0),
                config.samples_per_edge, config.mount_height, sample_h[sel], o_h[os_:oe],
                t_ext=tuple(e[sel] for e in box_ext), o_ext=tuple(e[os_:oe] for e in o_ext),
                t_group=e_g[sel] - g0, o_group=o_g[os_:oe] - g0)
        g0 = g1
    ta, tf = e_a[tgt], e_f[tgt]
    visible[ta, tf] = frac
    seen = frac >= config.min_visible_fraction - 1e-12
    status[ta[seen], tf[seen]] = DetectionStatus.DETECTED
    status[ta[~seen], tf[~seen]] = DetectionStatus.OCCLUDED


def _pad_vertices(polys: np.ndarray, k: int) -> np.ndarray:
    """[M,K0,2] -> [M,k,2] by repeating the last vertex (k >= K0)."""
    if polys.shape[1] == k:
        return polys
    pad = np.repeat(polys[:, -1:], k - polys.shape[1], axis=1)
    return np.concatenate([polys, pad], axis=1)


def _track_ids(det: np.ndarray, config: SensorConfig, rng: np.random.Generator) -> np.ndarray:
    """The tracker: [A,T] detections -> [A,T] track numbers (1, 2, ...; -1 where no row).

    A detection starts a new track when the agent had no earlier detection, when it was unseen
    for more than ``max_gap_frames`` frames, or when the track breaks (one draw per detection
    with an earlier one, frame-major order). Numbers are given in frame-major order.
    """
    a, t = det.shape
    frames = np.arange(t)
    last = np.maximum.accumulate(np.where(det, frames, -1), axis=1)  # last detection at or before f
    prev = np.concatenate([np.full((a, 1), -1), last[:, :-1]], axis=1)  # strictly before f
    first = det & (prev < 0)
    gap = frames[None, :] - prev - 1
    cont_f, cont_a = np.nonzero((det & ~first).T)
    brk = np.zeros_like(det)
    brk[cont_a, cont_f] = rng.random(cont_f.size) < config.track_break_probability
    new = first | (det & ~first & ((gap > config.max_gap_frames) | brk))
    new_f, new_a = np.nonzero(new.T)  # frame-major
    number = np.full((a, t), -1, dtype=np.int64)
    number[new_a, new_f] = np.arange(1, new_f.size + 1)
    number = np.maximum.accumulate(number, axis=1)
    return np.where(det, number, -1)


def vehicle_view(truth: GroundTruth, ego: int | str | None, config: VehicleSensorConfig | None = None,
                 rng: np.random.Generator | None = None,
                 buildings: Sequence[np.ndarray] | np.ndarray = ()) -> Detections:
    """The ego vehicle's detections: the sensor rides on ``ego`` (index, id, or None for ``truth.ego_id``).

    The ego's own rows are exact, with id ``config.id_base``, every frame it is present; frames
    without the ego have no rows at all. ``rng`` defaults to ``np.random.default_rng(0)``.
    """
    config = VehicleSensorConfig() if config is None else config
    if isinstance(ego, (int, np.integer)) and not isinstance(ego, bool):
        index = int(ego)
    else:
        ego_id = truth.ego_id if ego is None else ego
        if ego_id is None:
            raise ConfigError("vehicle_view: no ego given and truth.ego_id is None")
        hits = np.flatnonzero(truth.ids == ego_id)
        if hits.size == 0:
            raise ConfigError(f"vehicle_view: ego {ego_id!r} is not among the {truth.num_agents} agents of the truth")
        index = int(hits[0])
    observer = Observer.riding(truth, index)
    return observe(truth, observer, config, np.random.default_rng(0) if rng is None else rng, buildings)


def infrastructure_view(truth: GroundTruth, config: InfrastructureSensorConfig | None = None,
                        rng: np.random.Generator | None = None,
                        buildings: Sequence[np.ndarray] | np.ndarray = (), position=None) -> Detections:
    """The roadside unit's detections, from ``config.position`` or else ``position`` (the junction centre).

    ``config.position`` wins when both are given. ``rng`` defaults to ``np.random.default_rng(0)``.
    """
    config = InfrastructureSensorConfig() if config is None else config
    where = config.position if config.position is not None else position
    if where is None:
        raise ConfigError("InfrastructureSensorConfig.position is None and no position was given: pass the "
                          "junction centre as position=[x, y]")
    observer = Observer.fixed(truth, where, config.fov_heading)
    return observe(truth, observer, config, np.random.default_rng(0) if rng is None else rng, buildings)
