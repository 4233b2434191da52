"""Cooperative fusion of the vehicle and infrastructure views ("PP-VIC" stitching).

This follows the V2X-Seq devkit (``tools/trajectory_fusion`` of AIR-THU/DAIR-V2X-Seq; the
facts are listed in ``shared/docs/v2x-seq-tfd.md``) on the *observed* part of a fragment,
raw frames ``0 .. TimeConfig.observed_frames - 1``:

1. Both views are binned onto the 0.1 s grid (``frame_index``).
2. Per frame, every (vehicle row, infrastructure row) pair of the same ``type`` is scored
   by axis-aligned bird's-eye-view IoU (``bev_iou``); pairs under
   ``FusionConfig.iou_threshold`` never match; the matching is Hungarian.
3. Sequence-level checks build the "cannot fuse" set: mutual exclusion and weak
   association (``REJECT_*`` reasons).
4. Accepted associations are unified into fused tracks (union-find); the older id wins.
5. A matched frame keeps the vehicle row; infrastructure rows fill frames the vehicle
   missed; unmatched infrastructure tracks are added as tracks of their own.
6. The infrastructure track that is the AV itself is dropped before any of this.

Choices, and where they differ from the devkit code (each was checked against it):

* **Binning.** ``frame = round((t - t0) / raw_dt)`` with ``t0`` the first vehicle
  timestamp, so vehicle rows sit on bin centres and asynchronous infrastructure rows snap
  to the nearest vehicle frame. A row exactly half way (within 1e-4 frame, 10 us at 10 Hz,
  to absorb float error on Unix times) goes to the *earlier* bin, which is where the
  devkit's half-open ``[sec, sec + 0.1)`` bins put it. The devkit starts its bins at the
  earliest timestamp of either view; starting at the vehicle's keeps frame ``k`` the
  vehicle's ``k``-th frame.
* **Two rows of one id in one bin.** Only the row nearest the bin centre takes part
  (ties: the first in input order). Extra infrastructure rows are not fused (they stay in
  ``FusionResult.infrastructure``); extra *vehicle* rows still appear in ``table`` (no
  vehicle row is ever lost) but only the nearest one is matched. Both are counted.
* **IoU.** Boxes are ``(cx, cy, length, width)`` with the length along x and the width
  along y whatever the heading, as the devkit computes it. A pair matches when
  ``IoU >= iou_threshold`` (the config's "minimum IoU of a matched pair"; the devkit's
  test is strict, which only differs at exact equality).
* **Hungarian on the gated matrix.** Sub-threshold and cross-class entries are set to 0
  before ``linear_sum_assignment(maximize=True)``. The devkit runs the assignment on the
  raw IoU and drops sub-threshold pairs afterwards, which can lose a valid match to a
  sub-threshold one; on the gated matrix the result is the maximum-IoU matching among
  admissible pairs (it agrees with the devkit whenever every row and column has at most
  one admissible partner, where the devkit also skips the assignment). No dense matrix
  is built: admissible pairs are found on a spatial hash of (frame, cell) keys and the
  assignment runs, per frame, only on rows that compete for a partner.
* **Mutual exclusion.** Two vehicle tracks present together in at least one observed
  frame and both matched (on any frames) to one infrastructure track: the pair with
  fewer matched frames is rejected; on a tie both are rejected, as in the devkit. The
  symmetric rule applies to two infrastructure tracks and one vehicle track.
* **Weak association.** A pair is rejected when it matched on fewer than
  ``min_matched_frames`` frames, or on fewer than ``min_matched_fraction`` of the
  *shorter* track's observed length (frames with a row). This is what the devkit does for
  a mutually unique pair (it rejects only when the ratio fails on both sides, i.e. on the
  shorter track). For a track matched to several partners the devkit instead divides by
  the length of the side that has a single partner, and it never checks a pair whose
  two tracks both have several partners; here every pair is checked the same way.
  Both checks run on the same raw counts and their rejections are joined, as in the
  devkit; a pair gets the first applicable reason in the order of ``REJECT_REASONS``.
  Counts and lengths cover the observed part only (the devkit counts over whatever its
  input files hold).
* **Unification.** Accepted pairs are joined strongest first (most matched frames). A
  join that would put two tracks of one view that are present in the same frame into
  one fused track is refused and reported as ``mutual_exclusion``: this extends the
  devkit's pairwise rule to chains (v1 - r1 - v2 with v1 and v2 seen together) and
  guarantees at most one vehicle track and one infrastructure row per fused track and
  frame. The unified id is the id of the track whose first observed frame is earliest,
  the vehicle id on a tie (the devkit keeps the older id too). An infrastructure id
  that would equal the id of a vehicle track of another fused track is prefixed with
  ``"infra-"`` (counted in ``stats['renamed_infra_ids']``), since the two views number
  their tracks independently.
* **Provenance.** A vehicle row is ``BOTH`` when an infrastructure track of the same fused
  track has a row in that frame (its id goes in ``infra_id``), whether or not the
  per-frame assignment paired them that frame; otherwise ``VEHICLE``. Infrastructure rows
  in frames no vehicle track of the fused track has are ``INFRASTRUCTURE``.
* **Track attributes.** In a fused track made of several source tracks, every row takes
  ``type``, ``sub_type`` and ``tag`` of its *primary* vehicle track: the one with the
  most specific tag (lowest ``Tag`` code, so TARGET_AGENT and AGENT_k survive), then the
  most observed frames, then the earliest. Fill rows carry that track's id in
  ``vehicle_id``. Single-track fused tracks keep their rows as they are, except that
  infrastructure-only tracks get tag OTHERS.
* **The ego.** For each infrastructure track, over its rows of type VEHICLE, the median
  distance to the AV's position in the common observed frames is taken; the track with
  the smallest median is the AV itself when that median is within ``ego_radius``
  (inclusive, like the devkit's ``<=``). The devkit instead marks, frame by frame, the
  nearest infrastructure row within 6 m as the ego; the per-track median drops the whole
  track and is robust to a frame where another vehicle passes close. ``id_map`` maps the
  dropped id to the AV's id.
* **Outputs.** ``infrastructure`` holds *all* raw infrastructure rows (every frame, input
  order) except the ego's, with their ``frame``. ``id_map`` merges the per-view maps
  ``vehicle_id_map`` and ``infra_id_map``; when an id string occurs in both views the
  vehicle entry is the one in ``id_map``. Every source id is in its view's map, including
  tracks that have rows only outside the observed part (mapped to themselves).

Example::

    >>> from coplan.data.fusion import fuse
    >>> result = fuse(vehicle_table, infrastructure_table)          # doctest: +SKIP
    >>> result.table[["frame", "id", "provenance", "infra_id"]]     # doctest: +SKIP
    >>> result.stats["filled_rows"], result.rejected                # doctest: +SKIP
"""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

from coplan.config import FusionConfig, TimeConfig
from coplan.data.schema import LINE_COLUMN, TRAJECTORY_COLUMNS
from coplan.errors import ConfigError, DataFormatError, ShapeError
from coplan.types import AgentType, Provenance, Tag

logger = logging.getLogger(__name__)

REJECT_MUTUAL_EXCLUSION = "mutual_exclusion"
REJECT_TOO_FEW_FRAMES = "too_few_frames"
REJECT_TOO_SMALL_FRACTION = "too_small_fraction"
REJECT_REASONS: tuple[str, ...] = (REJECT_MUTUAL_EXCLUSION, REJECT_TOO_FEW_FRAMES, REJECT_TOO_SMALL_FRACTION)

FUSED_EXTRA_COLUMNS: tuple[str, ...] = ("frame", "provenance", "vehicle_id", "infra_id")
FUSED_COLUMNS: tuple[str, ...] = TRAJECTORY_COLUMNS + (LINE_COLUMN,) + FUSED_EXTRA_COLUMNS
INFRA_RENAME_PREFIX = "infra-"
NO_FRAME = np.iinfo(np.int64).min  # frame_index of a non-finite timestamp

_HALF_BIN_TOLERANCE = 1e-4  # [frames] float slack of the half-way rounding rule
_NEVER = np.iinfo(np.int64).max  # first frame of a track with no observed row


# ------------------------------------------------------------------------- primitives
def frame_index(timestamps: np.ndarray, t0: float, raw_dt: float) -> np.ndarray:
    """Bin timestamps onto the raw frame grid.

    Args:
        timestamps: [N] float64 [s] Unix times.
        t0: [s] time of frame 0.
        raw_dt: [s] frame period (0.1 s for TFD).

    Returns:
        [N] int64 ``round((t - t0) / raw_dt)``; a time half way between two frames (within
        1e-4 frame) goes to the earlier one. Frames can be negative or beyond the observed
        part; a non-finite time gives ``NO_FRAME`` (outside every frame range).
    """
    if not raw_dt > 0:
        raise ConfigError(f"raw_dt must be positive, got {raw_dt}")
    q = (np.asarray(timestamps, dtype=np.float64) - float(t0)) / raw_dt - 0.5 - _HALF_BIN_TOLERANCE
    finite = np.isfinite(q)
    if finite.all():
        return np.ceil(q).astype(np.int64)
    out = np.full(q.shape, NO_FRAME, dtype=np.int64)
    out[finite] = np.ceil(q[finite])
    return out


def bev_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Axis-aligned bird's-eye-view IoU of two sets of boxes, heading ignored.

    Args:
        a: [N,4] float boxes ``(cx, cy, length, width)`` [m]; the length spans x and the
           width spans y (as the devkit computes it).
        b: [M,4] float boxes, same layout.

    Returns:
        [N,M] float64 IoU in [0, 1]; 0 where the union is empty (degenerate boxes), NaN
        where a box holds NaN.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    for name, arr in (("a", a), ("b", b)):
        if arr.ndim != 2 or arr.shape[1] != 4:
            raise ShapeError(f"bev_iou: {name} must be [N,4] (cx, cy, length, width), got shape {arr.shape}")
    return _pair_iou(*(a[:, None, k] for k in range(4)), *(b[None, :, k] for k in range(4)))


def _pair_iou(ax, ay, al, aw, bx, by, bl, bw) -> np.ndarray:
    """IoU of broadcastable boxes given column-wise: centres, lengths (x) and widths (y) [m]."""
    ix = np.minimum(ax + 0.5 * al, bx + 0.5 * bl) - np.maximum(ax - 0.5 * al, bx - 0.5 * bl)
    iy = np.minimum(ay + 0.5 * aw, by + 0.5 * bw) - np.maximum(ay - 0.5 * aw, by - 0.5 * bw)
    inter = np.clip(ix, 0.0, None) * np.clip(iy, 0.0, None)
    union = al * aw + bl * bw - inter
    out = np.zeros(np.shape(inter))
    np.divide(inter, union, out=out, where=union > 0)
    return np.where(np.isnan(union), np.nan, out)


# ----------------------------------------------------------------------------- result
@dataclass(frozen=True)
class FusionResult:
    """Outcome of ``fuse``.

    Fields:
        table           fused rows over the observed frames: ``FUSED_COLUMNS`` (the trajectory
                        table columns and ``line``, ``id`` the unified id, plus ``frame`` int64,
                        ``provenance`` int8 ``Provenance``, ``vehicle_id`` str ('' for an
                        infrastructure-only track), ``infra_id`` str ('' when no infrastructure
                        row/partner at that frame)), sorted by (frame, id).
        infrastructure  every raw infrastructure row except the AV's own track, input order,
                        plus ``frame`` int64 (any frame, not only the observed part).
        matches         accepted associations: vehicle id -> infrastructure ids (a tuple,
                        most matched frames first; a vehicle track can be associated with
                        several infrastructure tracks over time).
        rejected        (vehicle id, infrastructure id, reason) of every candidate pair that was
                        not accepted, reason in ``REJECT_REASONS``; sorted.
        ego_infra_id    the infrastructure track dropped as the AV itself, or None.
        ego_infra_ids   every infrastructure track dropped as the AV (its track may break).
        id_map          every source id of both views -> unified id (vehicle entry wins when an
                        id string occurs in both views; see the per-view maps).
        vehicle_id_map  vehicle id -> unified id.
        infra_id_map    infrastructure id -> unified id (the ego track maps to the AV's id).
        pair_frames     (vehicle id, infrastructure id) -> frames the per-frame assignment
                        matched them, for every candidate pair (accepted or rejected).
        stats           counters (see ``fuse``).
    """

    table: pd.DataFrame
    infrastructure: pd.DataFrame
    matches: dict[str, tuple[str, ...]]
    rejected: list[tuple[str, str, str]]
    ego_infra_id: str | None
    id_map: dict[str, str]
    vehicle_id_map: dict[str, str] = field(default_factory=dict)
    infra_id_map: dict[str, str] = field(default_factory=dict)
    pair_frames: dict[tuple[str, str], int] = field(default_factory=dict)
    ego_infra_ids: tuple[str, ...] = ()
    stats: dict[str, int] = field(default_factory=dict)


# ------------------------------------------------------------------------ view arrays
@dataclass(frozen=True)
class _View:
    """Column arrays of one view's table; row i is the i-th row of the DataFrame.

    N rows, U distinct track ids. Boxes are column-wise (contiguous arrays are much
    cheaper to reduce and gather than strided columns of an [N,4] array).
    """

    timestamp: np.ndarray  # [N] float64 [s]
    frame: np.ndarray  # [N] int64 raw frame
    offset: np.ndarray  # [N] float64 [s] |t - bin centre|
    track: np.ndarray  # [N] int64 code into ``ids``
    ids: np.ndarray  # [U] object str
    x: np.ndarray  # [N] float64 [m]
    y: np.ndarray  # [N] float64 [m]
    length: np.ndarray  # [N] float64 [m] box extent along x
    width: np.ndarray  # [N] float64 [m] box extent along y
    finite: np.ndarray  # [N] bool box fully finite
    type: np.ndarray  # [N] int8 AgentType
    sub_type: np.ndarray  # [N] int8 SubType
    tag: np.ndarray  # [N] int8 Tag
    observed: np.ndarray  # [N] bool frame in [0, F)

    @property
    def num_tracks(self) -> int:
        return int(self.ids.shape[0])

    def box_columns(self, rows: np.ndarray) -> tuple[np.ndarray, ...]:
        """(x, y, length, width) of ``rows``, each [K]."""
        return self.x[rows], self.y[rows], self.length[rows], self.width[rows]


def _check_columns(table: pd.DataFrame, view: str) -> None:
    if not isinstance(table, pd.DataFrame):
        raise DataFormatError(f"{view} table must be a pandas DataFrame (a trajectory table), "
                              f"got {type(table).__name__}")
    missing = [c for c in TRAJECTORY_COLUMNS if c not in table.columns]
    if missing:
        raise DataFormatError(f"{view} table lacks {len(missing)} trajectory-table column(s) {missing}; "
                              f"expected {list(TRAJECTORY_COLUMNS)}, got {list(table.columns)}")


def _view_arrays(table: pd.DataFrame, t0: float, time: TimeConfig) -> _View:
    stamps = table["timestamp"].to_numpy(dtype=np.float64)
    frame = frame_index(stamps, t0, time.raw_dt)
    codes, uniques = pd.factorize(table["id"], sort=False, use_na_sentinel=False)
    x, y, length, width = (table[c].to_numpy(dtype=np.float64) for c in ("x", "y", "length", "width"))
    return _View(
        timestamp=stamps, frame=frame, offset=np.abs(stamps - (t0 + frame * time.raw_dt)),
        track=codes.astype(np.int64),
        ids=np.array([str(u) for u in uniques], dtype=object), x=x, y=y, length=length, width=width,
        finite=np.isfinite(x) & np.isfinite(y) & np.isfinite(length) & np.isfinite(width),
        type=table["type"].to_numpy().astype(np.int8), sub_type=table["sub_type"].to_numpy().astype(np.int8),
        tag=table["tag"].to_numpy().astype(np.int8), observed=(frame >= 0) & (frame < time.observed_frames))


def _first_per_group(groups: np.ndarray) -> np.ndarray:
    """Positions of the first element of each run of equal values in a sorted [K] array."""
    first = np.ones(groups.shape[0], dtype=bool)
    first[1:] = groups[1:] != groups[:-1]
    return np.flatnonzero(first)


def _nearest_in_bin(view: _View, mask: np.ndarray, num_frames: int) -> np.ndarray:
    """[N] bool: the rows of ``mask`` (observed rows) nearest their bin centre, one per (track, frame).

    Ties go to the first row in input order.
    """
    idx = np.flatnonzero(mask)
    keep = np.zeros(mask.shape[0], dtype=bool)
    key = view.track[idx] * num_frames + view.frame[idx]
    sorted_key = np.sort(key)
    if not (sorted_key[1:] == sorted_key[:-1]).any():
        keep[idx] = True
        return keep
    order = np.lexsort((view.offset[idx], key))  # stable: equal offsets keep input order
    keep[idx[order[_first_per_group(key[order])]]] = True
    return keep


def _presence(view: _View, rows: np.ndarray, num_frames: int) -> np.ndarray:
    """[U,F] bool: the track has one of ``rows`` (observed rows) in the frame."""
    out = np.zeros((view.num_tracks, num_frames), dtype=bool)
    out[view.track[rows], view.frame[rows]] = True
    return out


# ------------------------------------------------------------------------------ steps
def _av_positions(veh: _View, rows: np.ndarray, num_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The AV per frame from its rows (one per frame, nearest the bin centre).

    Returns (rows [K] used, xy [F,2] [m], valid [F] bool).
    """
    rows = rows[np.lexsort((veh.offset[rows], veh.frame[rows]))]
    rows = rows[_first_per_group(veh.frame[rows])]
    xy = np.zeros((num_frames, 2))
    valid = np.zeros(num_frames, dtype=bool)
    xy[veh.frame[rows], 0] = veh.x[rows]
    xy[veh.frame[rows], 1] = veh.y[rows]
    valid[veh.frame[rows]] = True
    return rows, xy, valid


def _find_ego(inf: _View, rows: np.ndarray, av_xy: np.ndarray, av_valid: np.ndarray,
              radius: float, num_frames: int) -> tuple[list[int], float]:
    """Step 6: the infrastructure track(s) that are the AV.

    Over the rows of type VEHICLE in frames where the AV is known, the median distance [m]
    of each track to the AV; the smallest median, if ``<= radius``, names the ego. The
    roadside tracker may break the AV's own track too: further tracks with a median
    ``<= radius`` that never share a frame with an ego track already found are the same
    AV under a new id and are dropped as well (the devkit drops the nearest row per frame,
    which has the same effect).

    Returns (track codes, nearest first; the first one's median distance [m]).
    """
    rows = rows[(inf.type[rows] == AgentType.VEHICLE) & av_valid[inf.frame[rows]]]
    dist = np.hypot(inf.x[rows] - av_xy[inf.frame[rows], 0], inf.y[rows] - av_xy[inf.frame[rows], 1])
    finite = np.isfinite(dist)
    rows, dist = rows[finite], dist[finite]
    if rows.size == 0:
        return [], float("inf")
    track = inf.track[rows]
    order = np.lexsort((dist, track))
    track, dist, rows = track[order], dist[order], rows[order]
    start = _first_per_group(track)
    count = np.diff(np.append(start, track.size))
    median = 0.5 * (dist[start + (count - 1) // 2] + dist[start + count // 2])
    chosen: list[int] = []
    taken = np.zeros(num_frames, dtype=bool)
    for g in np.argsort(median, kind="stable"):
        if median[g] > radius:
            break
        frames = inf.frame[rows[start[g]:start[g] + count[g]]]
        if taken[frames].any():
            continue  # seen together with the AV's own track: another vehicle close to the AV
        chosen.append(int(track[start[g]]))
        taken[frames] = True
    return chosen, float(median.min())


def _candidate_pairs(veh: _View, v_rows: np.ndarray, inf: _View, r_rows: np.ndarray,
                     threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Admissible (same frame, same class, IoU >= threshold) row pairs, without dense matrices.

    Rows are hashed on a (frame, x cell, y cell) grid whose cells are as large as the
    largest box (length along x, width along y), so two overlapping boxes of one frame are
    at most one cell apart; each vehicle row only meets the infrastructure rows of its
    3 x 3 neighbourhood (three contiguous runs of the sorted keys).

    Returns [K] vehicle rows, [K] infrastructure rows, [K] IoU.
    """
    empty = np.zeros(0, np.int64)
    v_rows = v_rows[veh.finite[v_rows]]
    r_rows = r_rows[inf.finite[r_rows]]
    if v_rows.size == 0 or r_rows.size == 0:
        return empty, empty, np.zeros(0)
    vx, vy, vl, vw = veh.box_columns(v_rows)
    rx, ry, rl, rw = inf.box_columns(r_rows)
    cell_x = max(np.abs(vl).max(), np.abs(rl).max())  # [m]
    cell_y = max(np.abs(vw).max(), np.abs(rw).max())
    if not (cell_x > 0 and cell_y > 0):
        return empty, empty, np.zeros(0)  # degenerate boxes overlap nothing
    x0, y0 = min(vx.min(), rx.min()), min(vy.min(), ry.min())
    cvx = np.floor((vx - x0) / cell_x).astype(np.int64) + 1  # >= 1: room for the -1 neighbour
    cvy = np.floor((vy - y0) / cell_y).astype(np.int64) + 1
    crx = np.floor((rx - x0) / cell_x).astype(np.int64) + 1
    cry = np.floor((ry - y0) / cell_y).astype(np.int64) + 1
    nx = int(max(cvx.max(), crx.max())) + 2
    ny = int(max(cvy.max(), cry.max())) + 2
    key_r = (inf.frame[r_rows] * nx + crx) * ny + cry
    order = np.argsort(key_r, kind="stable")
    r_rows, key_r = r_rows[order], key_r[order]
    base = (veh.frame[v_rows] * nx + cvx) * ny + cvy
    order = np.argsort(base, kind="stable")  # sorted queries make the searches cheap
    v_rows, base = v_rows[order], base[order]
    column = (base[None, :] + (np.arange(-1, 2) * ny)[:, None]).ravel()  # [3*Nv] x neighbours
    lo = np.searchsorted(key_r, column - 1, side="left")
    n = np.searchsorted(key_r, column + 1, side="right") - lo
    total = int(n.sum())
    if total == 0:
        return empty, empty, np.zeros(0)
    pv = np.repeat(np.tile(v_rows, 3), n)
    pr = r_rows[np.repeat(lo - (np.cumsum(n) - n), n) + np.arange(total)]
    same = veh.type[pv] == inf.type[pr]
    pv, pr = pv[same], pr[same]
    iou = _pair_iou(*veh.box_columns(pv), *inf.box_columns(pr))
    ok = iou >= threshold
    return pv[ok], pr[ok], iou[ok]


def _match_frames(veh: _View, v_rows: np.ndarray, inf: _View, r_rows: np.ndarray,
                  threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Step 2: per-frame Hungarian matching on the gated IoU.

    An admissible pair whose two rows have no other admissible partner is matched directly
    (the devkit's shortcut); ``linear_sum_assignment`` only runs, per frame, on the rows
    that compete.

    Returns matched rows ([K] vehicle, [K] infrastructure).
    """
    pv, pr, iou = _candidate_pairs(veh, v_rows, inf, r_rows, threshold)
    if pv.size == 0:
        return pv, pr
    _, v_code, v_deg = np.unique(pv, return_inverse=True, return_counts=True)
    _, r_code, r_deg = np.unique(pr, return_inverse=True, return_counts=True)
    alone = (v_deg[v_code] == 1) & (r_deg[r_code] == 1)
    out_v, out_r = [pv[alone]], [pr[alone]]
    cv, cr, ciou = pv[~alone], pr[~alone], iou[~alone]
    frames = veh.frame[cv]
    for f in np.unique(frames).tolist():
        sel = frames == f
        rows, i = np.unique(cv[sel], return_inverse=True)
        cols, j = np.unique(cr[sel], return_inverse=True)
        weight = np.zeros((rows.size, cols.size))
        weight[i, j] = ciou[sel]
        a, b = linear_sum_assignment(weight, maximize=True)
        ok = weight[a, b] > 0
        out_v.append(rows[a[ok]])
        out_r.append(cols[b[ok]])
    return np.concatenate(out_v), np.concatenate(out_r)


def _mutual_exclusion(counts: np.ndarray, presence_v: np.ndarray, presence_r: np.ndarray) -> np.ndarray:
    """Step 3a: [V,R] bool, pairs rejected because two co-present tracks share one partner.

    ``counts`` [V,R] matched frames; ``presence_*`` [U,F] bool. The pair with fewer matched
    frames loses; on a tie both lose.
    """
    rejected = np.zeros(counts.shape, dtype=bool)
    for competing_infra in (False, True):
        c = counts.T if competing_infra else counts  # rows compete for a shared partner (column)
        presence = presence_r if competing_infra else presence_v
        out = rejected.T if competing_infra else rejected  # a view: writes land in ``rejected``
        matched = c > 0
        for partner in np.flatnonzero(matched.sum(axis=0) >= 2).tolist():
            rivals = np.flatnonzero(matched[:, partner])
            p = presence[rivals].astype(np.int32)
            together = (p @ p.T) > 0
            np.fill_diagonal(together, False)
            n = c[rivals, partner]
            loses = (together & (n[:, None] <= n[None, :])).any(axis=1)
            out[rivals[loses], partner] = True
    return rejected


class _UnionFind:
    """Union-find over V vehicle + R infrastructure track nodes (infrastructure node = V + r).

    A join is refused when it would put two tracks of one view that share a frame into one
    component; each root keeps the [F] frames its vehicle and infrastructure tracks cover.
    """

    def __init__(self, presence_v: np.ndarray, presence_r: np.ndarray):
        v, f = presence_v.shape
        r = presence_r.shape[0]
        self.parent = list(range(v + r))
        self.veh = np.concatenate([presence_v, np.zeros((r, f), bool)])
        self.inf = np.concatenate([np.zeros((v, f), bool), presence_r])

    def find(self, node: int) -> int:
        root = node
        while self.parent[root] != root:
            root = self.parent[root]
        while self.parent[node] != root:
            self.parent[node], node = root, self.parent[node]
        return root

    def union(self, a: int, b: int) -> bool:
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return True
        if (self.veh[ra] & self.veh[rb]).any() or (self.inf[ra] & self.inf[rb]).any():
            return False
        self.parent[rb] = ra
        self.veh[ra] |= self.veh[rb]
        self.inf[ra] |= self.inf[rb]
        return True

    def roots(self) -> np.ndarray:
        return np.array([self.find(i) for i in range(len(self.parent))], dtype=np.int64)


def _name_tracks(root: np.ndarray, first: np.ndarray, names: np.ndarray, n_veh: int) -> tuple[np.ndarray, int]:
    """Step 4: unified id of each component.

    Args:
        root: [V+R] component root of each node; first: [V+R] first observed frame;
        names: [V+R] source ids (vehicle ids first); n_veh: V.

    Returns ([V+R] unified id of each node (object str), number of renamed infrastructure ids).
    """
    side = (np.arange(root.size) >= n_veh).astype(np.int64)  # vehicle first on a tie
    by_root = np.lexsort((side, first, root))
    reps = by_root[_first_per_group(root[by_root])]
    uid = np.empty(root.size, dtype=object)  # indexed by root
    vehicle_ids, infra_ids = set(names[:n_veh].tolist()), set(names[n_veh:].tolist())
    renamed = 0
    for rep in reps.tolist():
        name = names[rep]
        if rep >= n_veh and name in vehicle_ids:
            own = set(names[:n_veh][root[:n_veh] == root[rep]].tolist())
            taken = (vehicle_ids - own) | (infra_ids - {names[rep]})
            while name in taken:
                name = INFRA_RENAME_PREFIX + name
            if name != names[rep]:
                renamed += 1
                logger.debug("infrastructure id %s is also a vehicle id: its fused track is named %s",
                             names[rep], name)
        uid[root[rep]] = name
    return uid[root], renamed


def _primary_tracks(veh: _View, rows: np.ndarray, root_v: np.ndarray, len_v: np.ndarray, first_v: np.ndarray,
                    num_nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """The primary vehicle track of each component: most specific tag, most frames, earliest.

    Args:
        rows: observed vehicle rows (one per track and frame); root_v: [V] root of each
        vehicle track; len_v, first_v: [V] observed frames and first one; num_nodes: V+R.

    Returns ([V+R] primary vehicle track per root, -1 if none; [V] row of each vehicle
    track holding its most specific tag, -1 if unobserved).
    """
    by_tag = rows[np.lexsort((veh.frame[rows], veh.tag[rows], veh.track[rows]))]
    head = by_tag[_first_per_group(veh.track[by_tag])]
    track_row = np.full(veh.num_tracks, -1, dtype=np.int64)
    track_row[veh.track[head]] = head
    present = np.flatnonzero(len_v > 0)
    order = np.lexsort((first_v[present], -len_v[present], veh.tag[track_row[present]], root_v[present]))
    present = present[order]
    primary = present[_first_per_group(root_v[present])]
    primary_of_root = np.full(num_nodes, -1, dtype=np.int64)
    primary_of_root[root_v[primary]] = primary
    return primary_of_root, track_row


def _string_codes(series: pd.Series) -> tuple[np.ndarray, list]:
    """[N] codes into a list of distinct values (-1 for a missing value); constant columns are cheap."""
    distinct = series.unique()
    if len(distinct) == 1 and isinstance(distinct[0], str):
        return np.zeros(len(series), np.int64), [distinct[0]]
    codes, uniques = pd.factorize(series, sort=False)
    return codes.astype(np.int64), list(uniques)


def _string_array(values: list, codes: np.ndarray, like: pd.Series):
    """Strings ``values[codes]`` (-1: missing) with the dtype of ``like`` (str or object)."""
    dtype = like.dtype if (like.dtype == object or pd.api.types.is_string_dtype(like.dtype)) else object
    return pd.array(values, dtype=dtype).take(codes, allow_fill=True)


# ------------------------------------------------------------------------------- fuse
def fuse(vehicle: pd.DataFrame, infrastructure: pd.DataFrame, *, config: FusionConfig = FusionConfig(),
         time: TimeConfig = TimeConfig(), t0: float | None = None) -> FusionResult:
    """Stitch the vehicle and infrastructure views of one fragment (devkit PP-VIC rule).

    Args:
        vehicle: trajectory table of the vehicle view (``coplan.data.schema``); must hold
            the AV's row(s) (tag AV).
        infrastructure: trajectory table of the infrastructure view (may be empty).
        config: IoU threshold, weak-association limits, ego radius.
        time: ``raw_dt`` [s] and ``observed_frames``: only frames ``0 .. observed_frames-1``
            are fused; rows outside are left out of ``table``.
        t0: [s] time of frame 0; the earliest vehicle timestamp by default.

    Returns:
        ``FusionResult``. Its ``stats`` count: ``vehicle_rows``, ``both_rows``, ``filled_rows``
        (infrastructure rows filling frames of tracks that have a vehicle track),
        ``added_infra_tracks`` / ``added_infra_rows`` (infrastructure-only tracks),
        ``replaced_infra_rows`` (infrastructure rows of frames the vehicle row was kept for),
        ``candidate_pairs``, ``matched_pairs``, ``matched_frames`` (per-frame matches of accepted
        pairs), ``rejected_pairs`` and ``rejected_<reason>``, ``fused_tracks``,
        ``vehicle_duplicate_rows`` / ``infra_duplicate_rows`` (extra rows of one id in one bin),
        ``ego_rows_dropped``, ``vehicle_rows_outside`` / ``infra_rows_outside`` (outside the
        observed part), ``renamed_infra_ids``.

    Raises:
        DataFormatError: a table lacks trajectory-table columns, or the vehicle table has no
            AV row ("no AV row").
    """
    _check_columns(vehicle, "vehicle")
    _check_columns(infrastructure, "infrastructure")
    is_av = vehicle["tag"].to_numpy() == int(Tag.AV)
    if not is_av.any():
        found = sorted({int(t) for t in np.unique(vehicle["tag"].to_numpy())})
        raise DataFormatError(f"no AV row: the vehicle table has no row with tag AV (code {int(Tag.AV)}); "
                              f"got {len(vehicle)} rows with tag codes {found}", field="tag")
    t0 = float(vehicle["timestamp"].min()) if t0 is None else float(t0)
    num_frames = time.observed_frames
    veh = _view_arrays(vehicle, t0, time)
    inf = _view_arrays(infrastructure, t0, time)
    n_veh, n_inf = veh.num_tracks, inf.num_tracks

    # 1. Observed rows, one per (track, frame) (the one nearest the bin centre).
    veh_keep = _nearest_in_bin(veh, veh.observed, num_frames)
    inf_keep = _nearest_in_bin(inf, inf.observed, num_frames)

    # 6. (before matching) The infrastructure track that is the AV itself is dropped.
    av_rows, av_xy, av_valid = _av_positions(veh, np.flatnonzero(veh_keep & is_av), num_frames)
    ego_tracks, ego_median = _find_ego(inf, np.flatnonzero(inf_keep), av_xy, av_valid, config.ego_radius,
                                       num_frames)
    ego_rows = np.isin(inf.track, ego_tracks)
    ego_infra_ids = tuple(str(inf.ids[t]) for t in ego_tracks)
    ego_infra_id = ego_infra_ids[0] if ego_infra_ids else None
    if ego_infra_ids:
        logger.debug("infrastructure track(s) %s are the AV itself (median distance %.2f m): dropped",
                     ", ".join(ego_infra_ids), ego_median)
    inf_use = inf_keep & ~ego_rows

    # 2. Per-frame matching (the AV never takes part): matched frames of each track pair.
    r_rows = np.flatnonzero(inf_use)
    mv, mr = _match_frames(veh, np.flatnonzero(veh_keep & ~is_av), inf, r_rows, config.iou_threshold)
    counts = np.zeros((n_veh, n_inf), dtype=np.int64)
    np.add.at(counts, (veh.track[mv], inf.track[mr]), 1)

    # 3. Sequence-level "cannot fuse" set: the first applicable reason of each candidate pair.
    obs_v = np.flatnonzero(veh_keep)
    presence_v = _presence(veh, obs_v, num_frames)
    presence_r = _presence(inf, r_rows, num_frames)
    len_v, len_r = presence_v.sum(axis=1), presence_r.sum(axis=1)
    candidate = counts > 0
    shorter = np.minimum(len_v[:, None], len_r[None, :])
    reason = np.full(counts.shape, "", dtype=object)
    for mask, name in ((counts < config.min_matched_fraction * shorter, REJECT_TOO_SMALL_FRACTION),
                       (counts < config.min_matched_frames, REJECT_TOO_FEW_FRAMES),
                       (_mutual_exclusion(counts, presence_v, presence_r), REJECT_MUTUAL_EXCLUSION)):
        reason[candidate & mask] = name  # later writes win: mutual exclusion is reported first

    # 4. Identity unification, strongest association first; the older id names the track.
    pv, pr = np.nonzero(candidate)
    order = np.lexsort((pr, pv, -counts[pv, pr]))
    union_find = _UnionFind(presence_v, presence_r)
    accepted = np.zeros(counts.shape, dtype=bool)
    for v, r in zip(pv[order].tolist(), pr[order].tolist()):
        if reason[v, r]:
            continue
        if union_find.union(v, n_veh + r):
            accepted[v, r] = True
        else:
            reason[v, r] = REJECT_MUTUAL_EXCLUSION  # would join two tracks seen together
    root = union_find.roots()
    first_v = np.where(len_v > 0, presence_v.argmax(axis=1), _NEVER)
    first_r = np.where(len_r > 0, presence_r.argmax(axis=1), _NEVER)
    node_uid, renamed = _name_tracks(root, np.concatenate([first_v, first_r]),
                                     np.concatenate([veh.ids, inf.ids]).astype(object), n_veh)
    primary_of_root, track_row = _primary_tracks(veh, obs_v, root[:n_veh], len_v, first_v, n_veh + n_inf)
    sources = np.bincount(root[np.concatenate([len_v, len_r]) > 0], minlength=n_veh + n_inf)

    # 5. Assemble: every observed vehicle row; infrastructure rows where no vehicle row is.
    vo = np.flatnonzero(veh.observed)
    ro = np.flatnonzero(inf_use)
    comp_v, comp_r = root[veh.track[vo]], root[n_veh + inf.track[ro]]
    key_v = comp_v * num_frames + veh.frame[vo]
    key_r = comp_r * num_frames + inf.frame[ro]
    # A fused track has at most one infrastructure row per frame (one per bin, joins refused otherwise).
    partner_track = np.full(vo.size, -1, dtype=np.int64)
    if ro.size:
        r_sort = np.argsort(key_r, kind="stable")
        pos = np.minimum(np.searchsorted(key_r[r_sort], key_v), ro.size - 1)
        hit = key_r[r_sort][pos] == key_v
        partner_track[hit] = inf.track[ro[r_sort[pos[hit]]]]
    has_partner = partner_track >= 0
    replaced = np.isin(key_r, key_v)
    rf, comp_f = ro[~replaced], comp_r[~replaced]
    fill_primary = primary_of_root[comp_f]
    table = _assemble(vehicle, infrastructure, veh, inf, vo, rf, np.concatenate([comp_v, comp_f]),
                      node_uid, primary_of_root, track_row, sources, partner_track, fill_primary)
    keep_raw = ~ego_rows
    raw = infrastructure if keep_raw.all() else infrastructure.iloc[np.flatnonzero(keep_raw)]
    raw_infra = raw.reset_index(drop=True).assign(frame=inf.frame[keep_raw])

    # Id maps, matches, rejections, counters.
    vehicle_id_map = dict(zip(veh.ids.tolist(), node_uid[:n_veh].tolist()))
    infra_id_map = dict(zip(inf.ids.tolist(), node_uid[n_veh:].tolist()))
    if ego_infra_ids:
        av_tracks, av_n = np.unique(veh.track[av_rows], return_counts=True)
        for ego_id in ego_infra_ids:
            infra_id_map[ego_id] = vehicle_id_map[veh.ids[av_tracks[np.argmax(av_n)]]]
    clashes = vehicle_id_map.keys() & infra_id_map.keys()
    if clashes:
        logger.debug("%d id(s) occur in both views (%s); id_map keeps the vehicle entries",
                     len(clashes), sorted(clashes)[:5])
    id_map = {**infra_id_map, **vehicle_id_map}
    cand_v, cand_r = np.nonzero(candidate)
    pair_frames = dict(zip(zip(veh.ids[cand_v].tolist(), inf.ids[cand_r].tolist()), counts[cand_v, cand_r].tolist()))
    matches: dict[str, tuple[str, ...]] = {}
    acc_v, acc_r = np.nonzero(accepted)
    for v in np.unique(acc_v).tolist():
        partners = acc_r[acc_v == v]
        partners = partners[np.argsort(-counts[v, partners], kind="stable")]
        matches[veh.ids[v]] = tuple(inf.ids[partners].tolist())
    rej_v, rej_r = np.nonzero(candidate & ~accepted)
    rejected = sorted(zip(veh.ids[rej_v].tolist(), inf.ids[rej_r].tolist(), reason[rej_v, rej_r].tolist()))

    fill_has_vehicle = fill_primary >= 0
    stats = {
        "vehicle_rows": int(vo.size),
        "both_rows": int(has_partner.sum()),
        "filled_rows": int(fill_has_vehicle.sum()),
        "added_infra_tracks": int(np.unique(comp_f[~fill_has_vehicle]).size),
        "added_infra_rows": int((~fill_has_vehicle).sum()),
        "replaced_infra_rows": int(replaced.sum()),
        "candidate_pairs": int(candidate.sum()),
        "matched_pairs": int(accepted.sum()),
        "matched_frames": int(counts[accepted].sum()),
        "rejected_pairs": len(rejected),
        **{f"rejected_{name}": sum(1 for *_, why in rejected if why == name) for name in REJECT_REASONS},
        "fused_tracks": int(np.unique(np.concatenate([comp_v, comp_f])).size),
        "vehicle_duplicate_rows": int(veh.observed.sum() - veh_keep.sum()),
        "infra_duplicate_rows": int(inf.observed.sum() - inf_keep.sum()),
        "ego_rows_dropped": int(ego_rows.sum()),
        "vehicle_rows_outside": int((~veh.observed).sum()),
        "infra_rows_outside": int((~inf.observed).sum()),
        "renamed_infra_ids": renamed,
    }
    if stats["vehicle_duplicate_rows"]:
        logger.warning("%d vehicle row(s) share a frame bin with another row of their id; all are kept in the "
                       "fused table, only the one nearest the bin centre was matched", stats["vehicle_duplicate_rows"])
    if logger.isEnabledFor(logging.DEBUG):
        _log_details(veh.ids[veh.track[vo[has_partner]]], inf.ids[partner_track[has_partner]], rejected)
        logger.debug("fusion: %s", stats)
    return FusionResult(table=table, infrastructure=raw_infra, matches=matches, rejected=rejected,
                        ego_infra_id=ego_infra_id, ego_infra_ids=ego_infra_ids, id_map=id_map, vehicle_id_map=vehicle_id_map,
                        infra_id_map=infra_id_map, pair_frames=pair_frames, stats=stats)


def _assemble(vehicle: pd.DataFrame, infrastructure: pd.DataFrame, veh: _View, inf: _View, vo: np.ndarray,
              rf: np.ndarray, comp: np.ndarray, node_uid: np.ndarray, primary_of_root: np.ndarray,
              track_row: np.ndarray, sources: np.ndarray, partner_track: np.ndarray,
              fill_primary: np.ndarray) -> pd.DataFrame:
    """Step 5: the fused table, sorted by (frame, id).

    Rows are ``vo`` (observed vehicle rows, [Nv]) then ``rf`` (infrastructure fill rows,
    [Nf]); ``comp`` [Nv+Nf] is the component root of each; ``partner_track`` [Nv] the
    infrastructure track of the same component in the row's frame (-1 none);
    ``fill_primary`` [Nf] the primary vehicle track of each fill row's component (-1 none).
    """
    n_v = vo.size
    frame = np.concatenate([veh.frame[vo], inf.frame[rf]])
    stamps = np.concatenate([veh.timestamp[vo], inf.timestamp[rf]])
    # Unified ids, ranked so that (frame, id) sorts like the strings.
    comp_roots, comp_code = np.unique(comp, return_inverse=True)
    comp_names = node_uid[comp_roots]
    name_rank = np.argsort(np.argsort(comp_names.astype(str), kind="stable"))
    order = np.lexsort((stamps, name_rank[comp_code], frame))

    columns: dict[str, object] = {"timestamp": stamps[order]}
    for c in ("x", "y", "length", "width", "type", "sub_type", "tag"):
        columns[c] = np.concatenate([getattr(veh, c)[vo], getattr(inf, c)[rf]])[order]
    for c in TRAJECTORY_COLUMNS + (LINE_COLUMN,):
        if c in columns:
            continue
        if c == "id":
            columns[c] = _string_array(comp_names.tolist(), comp_code[order], vehicle["id"])
        elif c in ("city", "intersect_id"):
            codes_v, values_v = _string_codes(vehicle[c])
            codes_r, values_r = _string_codes(infrastructure[c])
            codes = np.concatenate([codes_v[vo], np.where(codes_r[rf] >= 0, codes_r[rf] + len(values_v), -1)])
            columns[c] = _string_array(values_v + values_r, codes[order], vehicle[c])
        elif c == LINE_COLUMN:  # optional in the input: -1 (not from a file) when absent
            line_v = vehicle[c].to_numpy(dtype=np.int64)[vo] if c in vehicle else np.full(n_v, -1, np.int64)
            line_r = (infrastructure[c].to_numpy(dtype=np.int64)[rf] if c in infrastructure
                      else np.full(rf.size, -1, np.int64))
            columns[c] = np.concatenate([line_v, line_r])[order]
        else:
            columns[c] = np.concatenate([vehicle[c].to_numpy()[vo], infrastructure[c].to_numpy()[rf]])[order]

    # Track-level attributes: fused tracks of several source tracks take their primary's.
    primary = primary_of_root[comp[order]]
    harmonise = (primary >= 0) & (sources[comp[order]] >= 2)
    head = track_row[np.maximum(primary, 0)]
    for c, values in (("type", veh.type), ("sub_type", veh.sub_type), ("tag", veh.tag)):
        columns[c] = np.where(harmonise, values[head], np.asarray(columns[c])).astype(np.int8)
    columns["tag"] = np.where(primary < 0, np.int8(Tag.OTHERS), columns["tag"]).astype(np.int8)

    columns["frame"] = frame[order]
    columns["provenance"] = np.concatenate([
        np.where(partner_track >= 0, np.int8(Provenance.BOTH), np.int8(Provenance.VEHICLE)),
        np.full(rf.size, np.int8(Provenance.INFRASTRUCTURE))]).astype(np.int8)[order]
    # vehicle_id: codes into veh.ids, V = ''; infra_id: codes into inf.ids, R = ''.
    vehicle_code = np.concatenate([veh.track[vo], np.where(fill_primary >= 0, fill_primary, veh.num_tracks)])
    infra_code = np.concatenate([np.where(partner_track >= 0, partner_track, inf.num_tracks), inf.track[rf]])
    columns["vehicle_id"] = _string_array(veh.ids.tolist() + [""], vehicle_code[order], vehicle["id"])
    columns["infra_id"] = _string_array(inf.ids.tolist() + [""], infra_code[order], vehicle["id"])
    return pd.DataFrame({c: columns[c] for c in FUSED_COLUMNS})


def _log_details(kept_vehicle: np.ndarray, replaced_infra: np.ndarray, rejected: list[tuple[str, str, str]]) -> None:
    """DEBUG: which infrastructure rows the kept vehicle rows replaced ([K] ids each), and each rejection."""
    if kept_vehicle.size:
        pairs = pd.DataFrame({"v": kept_vehicle, "r": replaced_infra})
        for (v, r), n in pairs.value_counts().sort_index().items():
            logger.debug("vehicle track %s kept over infrastructure track %s on %d frame(s)", v, r, n)
    for v, r, why in rejected:
        logger.debug("cannot fuse vehicle %s with infrastructure %s: %s", v, r, why)


# ------------------------------------------------------------------------ evaluation
def identity_precision_recall(result: FusionResult, truth_of: dict[str, str]) -> tuple[float, float]:
    """Pairwise precision and recall of the stitched identities against ground truth.

    Every source track id in ``truth_of`` that ``result`` knows (in either view's id map) is
    one item; its predicted cluster is its unified id and its true cluster ``truth_of[id]``.
    Over all unordered pairs of items: precision = pairs stitched together that are the
    same true agent / pairs stitched together; recall = that same count / pairs that are
    the same true agent. An empty denominator gives 1.0.

    Args:
        result: a ``FusionResult``.
        truth_of: source track id (vehicle or infrastructure) -> true agent id. The ids must
            be unique across the two views; ids ``result`` does not know are ignored.

    Returns:
        (precision, recall), floats in [0, 1].
    """
    both = set(result.vehicle_id_map) & set(result.infra_id_map) & set(truth_of)
    if both:
        raise ValueError(f"identity_precision_recall needs ids unique across views; {len(both)} id(s) occur in "
                         f"both: {sorted(both)[:5]}")
    known = {**result.vehicle_id_map, **result.infra_id_map}
    items = [i for i in truth_of if i in known]
    if not items:
        return 1.0, 1.0
    pred = pd.factorize(np.array([known[i] for i in items], dtype=object))[0].astype(np.int64)
    true = pd.factorize(np.array([truth_of[i] for i in items], dtype=object))[0].astype(np.int64)
    joint = pred * (true.max() + 1) + true

    def same_pairs(labels: np.ndarray) -> int:
        n = np.unique(labels, return_counts=True)[1].astype(np.int64)
        return int((n * (n - 1) // 2).sum())

    same_both, same_pred, same_true = same_pairs(joint), same_pairs(pred), same_pairs(true)
    precision = same_both / same_pred if same_pred else 1.0
    recall = same_both / same_true if same_true else 1.0
    return float(precision), float(recall)


# ------------------------------------------------------------- the official fusion
@dataclass(frozen=True)
class CooperativeComparison:
    """coplan's fusion of one scene against the dataset's own cooperative file.

    The cooperative file (``cooperative-trajectories``) holds the AV and the tagged agents
    (TARGET_AGENT, AGENT_k) under renumbered ids; each row names its vehicle-side track
    (``car_side_id``) and, at frames where the infrastructure matched it, its
    infrastructure-side track (``road_side_id``, -1 otherwise). An *official association*
    is a (car_side_id, road_side_id) pair of a tagged agent (the AV excluded).

    Fields:
        official       official associations, sorted
        coplan         coplan's associations (``FusionResult.matches``) of the tagged agents' vehicle tracks
        frames         official (vehicle id, frame) rows of the tagged agents that name a road_side_id
        frames_agree   of those, the rows where coplan's fused track has that infrastructure row too
        frames_extra   rows the file gives no road_side_id where coplan's fused track has an
                       infrastructure row (coplan marks every frame its partner track was seen)
        points         cooperative rows of the tagged agents with a vehicle-side track
        points_fused   of those, the rows coplan's fused track of that vehicle track has at that frame
        offset_mean / offset_max  [m] distance between those rows' positions (NaN when none)
        target_frames / target_frames_fused  frames the cooperative file / coplan's fused track give
                       the TARGET_AGENT; ``target_frames_equal`` when they are the same set
        num_frames     frames fused (the whole scene, as the cooperative file covers it)
    """

    official: tuple[tuple[str, str], ...]
    coplan: tuple[tuple[str, str], ...]
    frames: int
    frames_agree: int
    frames_extra: int
    points: int
    points_fused: int
    offset_mean: float
    offset_max: float
    target_frames: tuple[int, ...]
    target_frames_fused: tuple[int, ...]
    num_frames: int

    @property
    def matched(self) -> int:
        """Associations both coplan and the file make."""
        return len(set(self.official) & set(self.coplan))

    @property
    def recall(self) -> float:
        """Share of the official associations coplan makes too (1.0 when the file has none)."""
        return self.matched / len(self.official) if self.official else 1.0

    @property
    def precision(self) -> float:
        """Share of coplan's associations of the tagged agents that the file has (1.0 when none)."""
        return self.matched / len(self.coplan) if self.coplan else 1.0

    @property
    def target_frames_equal(self) -> bool:
        return self.target_frames == self.target_frames_fused

    def as_dict(self) -> dict:
        return {"official": [list(p) for p in self.official], "coplan": [list(p) for p in self.coplan],
                "matched": self.matched, "recall": self.recall, "precision": self.precision,
                "frames": self.frames, "frames_agree": self.frames_agree, "frames_extra": self.frames_extra,
                "points": self.points,
                "points_fused": self.points_fused, "offset_mean_m": self.offset_mean, "offset_max_m": self.offset_max,
                "target_frames": len(self.target_frames), "target_frames_fused": len(self.target_frames_fused),
                "target_frames_equal": self.target_frames_equal, "num_frames": self.num_frames}


def compare_with_cooperative(vehicle: pd.DataFrame, infrastructure: pd.DataFrame, cooperative: pd.DataFrame, *,
                             config: FusionConfig = FusionConfig(), time: TimeConfig = TimeConfig(),
                             t0: float | None = None) -> CooperativeComparison:
    """Fuse one scene over all its frames and compare it with the dataset's cooperative file.

    The cooperative file covers the whole scene (observed part and future), so coplan's
    fusion runs here on every frame of the vehicle file (``observed_frames`` widened to the
    scene's length); everything else is ``fuse`` as the sample builder runs it.

    Args:
        vehicle, infrastructure: trajectory tables of the scene's two views.
        cooperative: its cooperative trajectory table (``read_trajectory_csv(cooperative=True)``).
        config, time: the fusion rule and time base; t0 [s] frame 0 (default the first vehicle time).
    Returns:
        ``CooperativeComparison`` (recall and precision of the associations, per-frame
        agreement, position offsets, the TARGET_AGENT's frames).
    Raises:
        DataFormatError: the cooperative table lacks its extra columns.
    """
    missing = [c for c in ("car_side_id", "road_side_id") if c not in cooperative.columns]
    if missing:
        raise DataFormatError(f"cooperative table lacks column(s) {missing}", field=missing[0])
    t0 = float(vehicle["timestamp"].min()) if t0 is None else float(t0)
    num_frames = int(frame_index(np.asarray([vehicle["timestamp"].max()]), t0, time.raw_dt)[0]) + 1
    whole = dataclasses.replace(time, observed_frames=max(num_frames, time.observed_frames))
    result = fuse(vehicle, infrastructure, config=config, time=whole, t0=t0)

    coop = cooperative[cooperative["tag"].to_numpy() != int(Tag.AV)]
    car = coop["car_side_id"].astype(str).str.strip().to_numpy()
    road = coop["road_side_id"].astype(str).str.strip().to_numpy()
    frame = frame_index(coop["timestamp"].to_numpy(), t0, time.raw_dt)
    has_car, has_road = car != "-1", road != "-1"
    official = tuple(sorted({(c, r) for c, r in zip(car[has_car & has_road], road[has_car & has_road])}))
    tagged_vehicle = sorted(set(car[has_car]))
    ours = tuple(sorted((v, r) for v in tagged_vehicle for r in result.matches.get(v, ())))

    # Per-row agreement: the row of the vehicle track's fused track at the same frame (the first
    # one where a bin holds two rows of one id).
    fused = result.table
    first = ~pd.MultiIndex.from_arrays([fused["id"].to_numpy(), fused["frame"].to_numpy()]).duplicated()
    fused = fused[first].reset_index(drop=True)
    fused_key = pd.MultiIndex.from_arrays([fused["id"].to_numpy(), fused["frame"].to_numpy()])
    unified = np.array([result.vehicle_id_map.get(c, "") for c in car], dtype=object)
    pos = fused_key.get_indexer(pd.MultiIndex.from_arrays([unified, frame]))
    found = has_car & (pos >= 0)
    infra_at = np.where(found, fused["infra_id"].to_numpy()[np.maximum(pos, 0)], "")
    frames = int((has_car & has_road).sum())
    frames_agree = int((has_car & has_road & found & (infra_at == road)).sum())
    frames_extra = int((has_car & ~has_road & found & (infra_at != "")).sum())
    dx = coop["x"].to_numpy()[found] - fused["x"].to_numpy()[pos[found]]
    dy = coop["y"].to_numpy()[found] - fused["y"].to_numpy()[pos[found]]
    offsets = np.hypot(dx, dy)

    is_target = coop["tag"].to_numpy() == int(Tag.TARGET_AGENT)
    target_frames = tuple(sorted(set(frame[is_target].tolist())))
    target_ids = set(unified[is_target & has_car].tolist()) - {""}
    fused_target = fused["frame"].to_numpy()[np.isin(fused["id"].to_numpy(), list(target_ids))]
    return CooperativeComparison(
        official=official, coplan=ours, frames=frames, frames_agree=frames_agree, frames_extra=frames_extra,
        points=int(has_car.sum()),
        points_fused=int(found.sum()), offset_mean=float(offsets.mean()) if offsets.size else float("nan"),
        offset_max=float(offsets.max()) if offsets.size else float("nan"), target_frames=target_frames,
        target_frames_fused=tuple(sorted(set(fused_target.tolist()))), num_frames=num_frames)
