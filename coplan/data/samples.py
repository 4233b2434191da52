"""Fragment -> model-ready samples: fusion, 5 Hz windows, map crop, lights, targets, the ego plan.

A 10 s TFD fragment gives one sample per current frame in ``TimeConfig.current_frames``
(frames 30..49: 20 samples). Each sample is a ``Scene`` (3 s + current of history, 5 s
of ground-truth future, both at 5 Hz) plus the ego's training-time plan: a quintic fitted
to its ground-truth future, the same kind of trajectory the candidate generator makes.

The 20 samples of a fragment overlap almost entirely, so ``build_samples`` stores the
fragment once, as dense raw-rate arrays (``FragmentArrays``), plus for each sample the
rows it takes (``SampleSpec``: its agents in order, its map elements, its ego plan).
``FragmentSamples.sample(i)`` slices a ``Scene`` out of them; this is what the cache
holds, 20 times smaller than 20 separate scenes.

Samples that cannot be used are never dropped silently: each is returned in
``FragmentSamples.skipped`` with its reason, and the CLI reports the counts.

Jumps. Real tracks sometimes jump farther in 0.1 s than their agent type can move (V2X-Seq
train/10002: cyclists 7-14 m in one frame). Before fusion, ``plausible_rows`` keeps the
plausible part of each track (``SampleConfig.jumps``); the rows left out take no part in
fusion or history, and are masked out of the ground truth (``future_valid``) while
``FragmentArrays.future_jump`` remembers them, so that a benchmark that scores the file as
it is can still do so (``FragmentSamples.raw_future(i, include_jumps=True)``). Missing
traffic-light frames are carried forward per lane. ``FragmentSamples.checks`` counts both.
"""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from coplan.candidates import fit_quintic_plans
from coplan.config import JumpConfig, SampleConfig
from coplan.data import schema
from coplan.errors import DataFormatError, ShapeError
from coplan.data.fusion import FusionResult, frame_index, fuse
from coplan.data.mapfeatures import element_distances, map_subset
from coplan.data.tfd import MAX_FRAGMENT_SPAN_S, Fragment
from coplan.geometry import wrap_angle
from coplan.types import (AgentState, AgentTracks, AgentType, LightColor, MapData, Provenance, Scene, Tag, TrafficLights,
                          Trajectory, V2XMeta)

log = logging.getLogger(__name__)


class SkipReason:
    """Why a sample (or a whole fragment) gave no usable sample."""

    AV_FAR_FROM_AGENTS = "av_far_from_every_agent"
    TARGET_NOT_AT_CURRENT = "target_not_observed_at_current_step"
    AV_NOT_AT_CURRENT = "av_not_observed_at_current_step"
    NO_AV = "no_av"
    NO_TARGET = "no_target_agent"


@dataclass(frozen=True)
class Sample:
    """One training/evaluation sample.

    scene:     the ``Scene`` (global frame) at the current step
    ego_plan:  Trajectory [F,6] (``PlanState``) quintic fit of the ego's ground-truth future;
               None when the ego has no valid future step (test_obs)
    fragment:  id of the source fragment; ``frame`` the current raw frame
    """

    scene: Scene
    ego_plan: Trajectory | None
    fragment: str
    frame: int


@dataclass(frozen=True)
class Skipped:
    fragment: str
    frame: int | None  # None when the whole fragment is unusable
    reason: str


# ----------------------------------------------------------------------- dense tracks
def _group_lower_median(codes: np.ndarray, values: np.ndarray, groups: int) -> np.ndarray:
    """Per-group lower median of non-negative ``values`` [N,k] grouped by ``codes`` [N] -> [groups,k]."""
    out = np.zeros((groups, values.shape[1]))
    if values.shape[0] == 0:  # an empty view (e.g. a closed-loop scene without infrastructure)
        return out
    counts = np.bincount(codes, minlength=groups)
    present = counts > 0
    mid = (np.cumsum(counts) - counts + (counts - 1) // 2)[present]
    scale = 2.0 * (np.abs(values).max() + 1.0)
    for j in range(values.shape[1]):
        # One float sort orders by group, then by value within the group.
        key = np.sort(codes * scale + values[:, j])
        out[present, j] = key[mid] - np.flatnonzero(present) * scale
    return out


def index_in(ids: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Position of each of ``values`` [N] in ``ids`` [A] (-1 when absent); object-dtype index, no arrow strings."""
    return pd.Index(np.asarray(ids, dtype=object), dtype=object).get_indexer(np.asarray(values, dtype=object))


def tracks_from_table(table: pd.DataFrame, frames: np.ndarray, timestamps: np.ndarray,
                      ids: np.ndarray | None = None) -> tuple[AgentTracks, np.ndarray, np.ndarray]:
    """Scatter a trajectory table onto ``AgentTracks`` on the raw frame grid ``timestamps`` [NF].

    Args:
        table: trajectory table (``schema``); ``frames`` [N] its rows' raw frames.
        timestamps: [NF] [s] time of each raw frame (frame f at ``timestamps[f]``).
        ids: the track ids, one row each, in order; default: order of first appearance.
    Returns:
        (tracks [A] over NF frames: sizes the per-track lower median, the most specific tag any
        row has; codes [N] row of each table row (-1 when its id is not in ``ids`` or its frame
        is outside the grid); kept [N] bool).
    Rows outside ``0 .. NF-1`` are left out (they belong to another part).
    """
    num_frames = len(timestamps)
    if ids is None:
        codes, uniq = pd.factorize(table["id"].to_numpy(), sort=False)
        ids = np.asarray(uniq, dtype=str)
    else:
        codes = index_in(ids, table["id"].to_numpy())
    kept = (codes >= 0) & (frames >= 0) & (frames < num_frames)
    everything = bool(kept.all())
    c, fr = (codes, frames) if everything else (codes[kept], frames[kept])
    a = len(ids)
    col = lambda name: table[name].to_numpy() if everything else table[name].to_numpy()[kept]  # noqa: E731
    states = np.zeros((a, num_frames, 5))
    states[c, fr] = np.stack([col("x"), col("y"), wrap_angle(col("theta")), col("v_x"), col("v_y")], axis=-1)
    z = np.zeros((a, num_frames))
    z[c, fr] = col("z")
    valid = np.zeros((a, num_frames), bool)
    valid[c, fr] = True
    present = np.bincount(c, minlength=a) > 0
    first = np.zeros(a, dtype=np.int64)
    first[np.unique(c)] = np.unique(c, return_index=True)[1]
    sizes = _group_lower_median(c, np.stack([col("length"), col("width"), col("height")], axis=-1), a)
    tags = np.full(a, int(Tag.OTHERS), dtype=np.int64)
    # Track-level tag: the most specific one any row has (AV < TARGET_AGENT < AGENT_k < OTHERS).
    np.minimum.at(tags, c, col("tag").astype(np.int64))
    types = np.where(present, col("type")[first] if len(c) else 0, 0).astype(np.int8)
    sub_types = np.where(present, col("sub_type")[first] if len(c) else 0, 0).astype(np.int8)
    tracks = AgentTracks(ids=np.asarray(ids, dtype=str), types=types, sub_types=sub_types, tags=tags.astype(np.int8),
                         sizes=sizes, states=states, z=z, valid=valid, timestamps=np.asarray(timestamps, np.float64))
    return tracks, np.where(kept, codes, -1), kept


@dataclass(frozen=True)
class FusedTracks:
    """A fusion result (``coplan.data.fusion.fuse``) on the raw frame grid.

    fused           AgentTracks [A] of the fused tracks
    infrastructure  AgentTracks of the infrastructure's tracks (without the AV's own track)
    provenance      [A,NF] int8 ``Provenance`` of each fused step
    partner         [A,NF] int32 infrastructure row seen with the fused track at that step, -1 if none
    rows            [N] fused row of each row of the fusion table (-1: outside the grid)
    kept            [N] bool, the fusion table's row lies on the grid
    """

    fused: AgentTracks
    infrastructure: AgentTracks
    provenance: np.ndarray
    partner: np.ndarray
    rows: np.ndarray
    kept: np.ndarray


def window_partners(partner: np.ndarray, agents: np.ndarray, steps: np.ndarray, infra_agents: np.ndarray,
                    num_infra: int) -> np.ndarray:
    """A scene's ``infra_partner`` [n] int32 from the raw-grid partners ``partner`` [A,NF] (``FusedTracks``).

    For each fused row of ``agents`` [n], the latest infrastructure row (of ``num_infra``) seen
    with it over the raw frames ``steps`` [T], as an index into the scene's infrastructure
    tracks (the rows ``infra_agents`` [m], in that order); -1 if none.
    """
    rows = partner[np.ix_(agents, steps)]
    latest = np.where(rows >= 0, np.arange(len(steps))[None, :], -1).max(axis=1)
    partner_row = np.where(latest >= 0, rows[np.arange(len(rows)), np.maximum(latest, 0)], -1)
    local = np.full(num_infra + 1, -1, dtype=np.int32)
    local[infra_agents] = np.arange(len(infra_agents))
    return local[partner_row]  # partner_row -1 picks the trailing -1


def fused_tracks(fusion: FusionResult, timestamps: np.ndarray) -> FusedTracks:
    """The fused and infrastructure tracks of ``fusion`` on the raw frame grid ``timestamps`` [NF]."""
    ft = fusion.table
    frames = ft["frame"].to_numpy()
    fused, _, kept = tracks_from_table(ft, frames, timestamps)
    rows = index_in(fused.ids, ft["id"].to_numpy())
    provenance = np.zeros(fused.valid.shape, np.int8)
    provenance[rows[kept], frames[kept]] = ft["provenance"].to_numpy()[kept]
    it = fusion.infrastructure
    infra, _, _ = tracks_from_table(it, it["frame"].to_numpy(), timestamps)
    partner = np.full(fused.valid.shape, -1, np.int32)
    partner[rows[kept], frames[kept]] = index_in(infra.ids, ft["infra_id"].to_numpy())[kept]
    return FusedTracks(fused=fused, infrastructure=infra, provenance=provenance, partner=partner, rows=rows,
                       kept=kept)


# ---------------------------------------------------------------------------- jumps
def plausible_rows(table: pd.DataFrame, frames: np.ndarray, raw_dt: float, config: JumpConfig) -> np.ndarray:
    """Which rows of a trajectory table belong to the plausible part of their track: [N] bool.

    Within one id, in frame order, row b is *reachable* from row a when
    ``|xy_b - xy_a| <= max_speed(type) * (frame_b - frame_a) * raw_dt + jitter``; a step
    between consecutive rows that is not is a *jump*. A track with jumps is cut into the
    pieces between them; its longest piece (the earliest of equals) is kept, then, going
    forward (backward) from it, the rows of each later (earlier) piece are kept from the
    first (up to the last) one reachable from the last (first) kept row. So a one-frame
    spike, a stretch displaced and back, or a tracker's identity switch loses the
    implausible part only, and a small persistent offset costs the rows until the limit
    allows it. All True when ``config.enabled`` is False.
    """
    n = len(table)
    keep = np.ones(n, dtype=bool)
    if not config.enabled or n < 2:
        return keep
    codes, _ = pd.factorize(table["id"].to_numpy())
    order = np.lexsort((frames, codes))
    xy = np.stack([table["x"].to_numpy(), table["y"].to_numpy()], axis=-1)[order]
    fr = frames[order]
    vmax = np.array([config.max_speed(t) for t in range(len(AgentType))])[table["type"].to_numpy()[order]]
    same = codes[order][1:] == codes[order][:-1]
    reach = vmax[1:] * (fr[1:] - fr[:-1]) * raw_dt + config.jitter
    jump = same & (np.linalg.norm(xy[1:] - xy[:-1], axis=-1) > reach)
    if not jump.any():
        return keep
    bounds = np.flatnonzero(np.concatenate([[True], ~same, [True]]))  # track starts in ``order`` (+ end)
    for track in np.unique(np.searchsorted(bounds, np.flatnonzero(jump), side="right") - 1):
        lo, hi = int(bounds[track]), int(bounds[track + 1])
        rows = _plausible_track(xy[lo:hi], fr[lo:hi], vmax[lo], raw_dt, config.jitter, jump[lo:hi - 1])
        keep[order[lo:hi]] = rows
    return keep


def _plausible_track(xy: np.ndarray, frames: np.ndarray, vmax: float, raw_dt: float, jitter: float,
                     jump: np.ndarray) -> np.ndarray:
    """``plausible_rows`` for one track: xy [n,2], frames [n] sorted, jump [n-1] -> keep [n] bool."""
    starts = np.concatenate([[0], np.flatnonzero(jump) + 1])
    ends = np.concatenate([starts[1:], [len(xy)]])  # exclusive
    best = int(np.argmax(ends - starts))
    keep = np.zeros(len(xy), dtype=bool)
    keep[starts[best]:ends[best]] = True

    def reachable(anchor: int, rows: np.ndarray) -> np.ndarray:
        gap = np.abs(frames[rows] - frames[anchor]) * raw_dt
        return np.linalg.norm(xy[rows] - xy[anchor], axis=-1) <= vmax * gap + jitter

    last = ends[best] - 1
    for k in range(best + 1, len(starts)):
        ok = np.flatnonzero(reachable(last, np.arange(starts[k], ends[k])))
        if ok.size:
            keep[starts[k] + ok[0]:ends[k]] = True
            last = ends[k] - 1
    first = starts[best]
    for k in range(best - 1, -1, -1):
        ok = np.flatnonzero(reachable(first, np.arange(starts[k], ends[k])))
        if ok.size:
            keep[starts[k]:starts[k] + ok[-1] + 1] = True
            first = starts[k]
    return keep


# ------------------------------------------------------------------- traffic lights
def _dense_lights(table: pd.DataFrame | None, t0: float, raw_dt: float, num_frames: int):
    """Per-lane colour [S,NF] and remaining time [S,NF], carried forward over missing frames.

    Returns (lane ids [S], positions [S,2], colours, remaining, counts) where counts holds
    ``light_frames_missing`` (frames with no light row at all; 0 without a light file) and
    ``light_states_carried`` (lane-frames whose state was carried forward).
    """
    if table is None or table.empty:
        return (np.zeros(0, dtype=str), np.zeros((0, 2)), np.zeros((0, num_frames), np.int8),
                np.zeros((0, num_frames)), {"light_frames_missing": 0, "light_states_carried": 0})
    fr = frame_index(table["timestamp"].to_numpy(), t0, raw_dt)
    inside = (fr >= 0) & (fr < num_frames)
    table, fr = table[inside], fr[inside]
    codes, lanes = pd.factorize(table["lane_id"], sort=True)
    s = len(lanes)
    _, first = np.unique(codes, return_index=True)
    positions = np.stack([table["x"].to_numpy()[first], table["y"].to_numpy()[first]], axis=-1)
    has = np.zeros((s, num_frames), bool)
    color = np.zeros((s, num_frames), np.int8)
    remain = np.full((s, num_frames), np.nan)
    # A known colour wins over an UNKNOWN cell of another head controlling the same lane.
    order = np.argsort(table["color_1"].to_numpy() != LightColor.UNKNOWN, kind="stable")
    color[codes[order], fr[order]] = table["color_1"].to_numpy()[order]
    remain[codes[order], fr[order]] = table["remain_1"].to_numpy()[order]
    has[codes, fr] = table["color_1"].to_numpy() != LightColor.UNKNOWN
    # Carry the last known state forward; its remaining time counts down, unknown once it runs out.
    idx = np.where(has, np.arange(num_frames)[None, :], -1)
    last = np.maximum.accumulate(idx, axis=1)
    rows = np.arange(s)[:, None]
    known = last >= 0
    safe = np.where(known, last, 0)
    color = np.where(known, color[rows, safe], LightColor.UNKNOWN).astype(np.int8)
    elapsed = (np.arange(num_frames)[None, :] - safe) * raw_dt
    remain = np.where(known, remain[rows, safe] - elapsed, np.nan)
    remain = np.where(remain >= 0, remain, np.nan)
    counts = {"light_frames_missing": int(num_frames - np.unique(fr).size),
              "light_states_carried": int((known & ~has).sum())}
    return np.asarray(lanes, dtype=str), positions, color, remain, counts


# ------------------------------------------------------------------------ the builder
@dataclass(frozen=True)
class FragmentArrays:
    """One fragment as dense raw-rate arrays over the observed frames ``0 .. NF-1``.

    fused, vehicle, infrastructure: ``AgentTracks`` on the raw grid, frame f at ``t0 + f * raw_dt``
                   (the infrastructure without the AV's own track)
    provenance     [A,NF] int8 ``Provenance`` of each fused step
    partner        [A,NF] int32 infrastructure row seen with the fused track at that step, -1 if none
    future_xy      [A,NA,2] ground-truth positions of the fused tracks over all NA frames of the
                   vehicle file (vehicle side, rule 7 of the fusion), or None for test_obs
    future_valid   [A,NA] bool, or None (False at steps ``plausible_rows`` found to jump)
    future_jump    [A,NA] bool: the ground-truth steps left out as jumps, or None
    light_lane_ids [S] str; light_positions [S,2]; light_colors [S,NF] int8; light_remaining [S,NF] [s]
    map            MapData: the union of the samples' crops
    """

    fragment: str
    city: str
    t0: float
    raw_dt: float
    fused: AgentTracks
    provenance: np.ndarray
    partner: np.ndarray
    vehicle: AgentTracks
    infrastructure: AgentTracks
    future_xy: np.ndarray | None
    future_valid: np.ndarray | None
    light_lane_ids: np.ndarray
    light_positions: np.ndarray
    light_colors: np.ndarray
    light_remaining: np.ndarray
    map: MapData
    future_jump: np.ndarray | None = None


@dataclass(frozen=True)
class SampleSpec:
    """The rows one sample takes from its ``FragmentArrays``.

    frame: current raw frame; agents [n] fused rows (tagged agents first, the AV last);
    vehicle_agents / infra_agents: rows with a valid history step; lanes [l] / polygons [p]:
    map elements within the crop radius; ego_plan [F,6] or None.
    """

    frame: int
    agents: np.ndarray
    vehicle_agents: np.ndarray
    infra_agents: np.ndarray
    lanes: np.ndarray
    polygons: np.ndarray
    ego_plan: np.ndarray | None


@dataclass(frozen=True)
class FragmentSamples:
    """Result of ``build_samples``: the usable samples (sliced on demand) and every skipped one.

    ``checks`` counts what the builder repaired in the source: ``jump_rows_vehicle`` /
    ``jump_rows_infrastructure`` (rows left out by ``plausible_rows``), ``jump_tracks``,
    ``light_frames_missing`` / ``light_states_carried`` (``_dense_lights``) and
    ``av_rows_filled`` (AV rows whose empty fields the reader filled).
    """

    fragment: str
    arrays: FragmentArrays | None
    specs: list[SampleSpec]
    skipped: list[Skipped]
    config: SampleConfig = field(default_factory=SampleConfig)
    fusion_stats: dict[str, int] = field(default_factory=dict)
    checks: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.specs)

    @property
    def corrupt(self) -> bool:
        """True when the fragment gave no usable sample."""
        return not self.specs

    @property
    def samples(self) -> list[Sample]:
        return [self.sample(i) for i in range(len(self.specs))]

    def raw_future(self, i: int, *, include_jumps: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth of sample ``i``'s agents at the raw rate (the rows of its ``scene.fused``).

        Returns (xy [n,R,2] [m] global, valid [n,R] bool) for the raw frames t+1 .. t+R after
        the current frame t, R = ``future_s / raw_dt`` (50 at 10 Hz over 5 s); invalid past
        the vehicle file's last frame. ``include_jumps=True`` keeps the steps that
        ``plausible_rows`` left out (the file as it is: what the V2X-Seq benchmark scores).

        Raises:
            ShapeError: the fragment has no future (a ``test_obs`` scene).
        """
        spec, arr, tc = self.specs[i], self.arrays, self.config.time
        if arr.future_xy is None:
            raise ShapeError(f"fragment {self.fragment} has no ground-truth future (test_obs split?)")
        steps = int(round(tc.future_s / arr.raw_dt))
        f = spec.frame + np.arange(1, steps + 1)
        inside = f < arr.future_xy.shape[1]
        fc = np.minimum(f, arr.future_xy.shape[1] - 1)
        valid = arr.future_valid[np.ix_(spec.agents, fc)]
        if include_jumps and arr.future_jump is not None:
            valid = valid | arr.future_jump[np.ix_(spec.agents, fc)]
        valid &= inside[None, :]
        return np.where(valid[..., None], arr.future_xy[np.ix_(spec.agents, fc)], 0.0), valid

    def sample(self, i: int) -> Sample:
        """Slice sample ``i`` out of the fragment arrays."""
        spec, arr, tc = self.specs[i], self.arrays, self.config.time
        t = spec.frame
        hist = t + tc.stride * np.arange(-(tc.history_steps - 1), 1)
        stamps = arr.t0 + hist * arr.raw_dt
        fused = arr.fused.take(spec.agents, hist, stamps)
        infra = arr.infrastructure.take(spec.infra_agents, hist, stamps)
        provenance = np.where(fused.valid, arr.provenance[np.ix_(spec.agents, hist)], Provenance.NONE)
        partner = window_partners(arr.partner, spec.agents, hist, spec.infra_agents, arr.infrastructure.num_agents)
        future = future_valid = None
        if arr.future_xy is not None:
            f = t + tc.stride * np.arange(1, tc.future_steps + 1)
            inside = f < arr.future_xy.shape[1]
            fc = np.minimum(f, arr.future_xy.shape[1] - 1)
            future_valid = arr.future_valid[np.ix_(spec.agents, fc)] & inside[None, :]
            future = np.where(future_valid[..., None], arr.future_xy[np.ix_(spec.agents, fc)], 0.0)
        tagged = (fused.tags >= Tag.TARGET_AGENT) & (fused.tags <= Tag.AGENT_5) & fused.valid[:, -1]
        scene = Scene(
            scene_id=f"{self.fragment}@{t}", city=arr.city,
            vehicle=arr.vehicle.take(spec.vehicle_agents, hist, stamps), infrastructure=infra, fused=fused,
            provenance=provenance.astype(np.int8), infra_partner=partner.astype(np.int32),
            ego_index=len(spec.agents) - 1, map=map_subset(arr.map, spec.lanes, spec.polygons),
            traffic_lights=TrafficLights(lane_ids=arr.light_lane_ids, positions=arr.light_positions,
                                         colors=arr.light_colors[:, hist], remaining=arr.light_remaining[:, hist]),
            target_indices=np.flatnonzero(tagged).astype(np.int32), future=future, future_valid=future_valid,
            v2x=V2XMeta(timestamp=float(stamps[-1]), delay=0.0), dt=tc.dt)
        plan = None if spec.ego_plan is None else Trajectory(states=spec.ego_plan, dt=tc.dt, t0=float(stamps[-1]))
        return Sample(scene=scene, ego_plan=plan, fragment=self.fragment, frame=t)


def _check_span(fragment: Fragment, frames: np.ndarray, t0: float, raw_dt: float) -> None:
    """The vehicle rows' raw frames [N] within the longest fragment (``MAX_FRAGMENT_SPAN_S``), so
    that the ground-truth grid is bounded before it is allocated (a stray timestamp 0 among
    real ones would ask for a 1.6e10-frame grid). ``Fragment.validate`` says the same earlier."""
    limit = int(round(MAX_FRAGMENT_SPAN_S / raw_dt))
    if frames.size and int(frames.max()) > limit:
        i = int(np.argmax(frames))
        line = fragment.vehicle[schema.LINE_COLUMN].iloc[i] if schema.LINE_COLUMN in fragment.vehicle else None
        raise DataFormatError(
            f"scene {fragment.scene_id}: timestamp {float(fragment.vehicle['timestamp'].iloc[i])!r} is "
            f"{int(frames.max()) * raw_dt:.6g} s after the fragment's start {t0!r}; a fragment spans at most "
            f"{MAX_FRAGMENT_SPAN_S:g} s", path=fragment.sources.get("vehicle"),
            row=None if line is None else int(line), field="timestamp")


def build_samples(fragment: Fragment, map_data: MapData, config: SampleConfig = SampleConfig(), *,
                  require_target: bool = True, require_agents: bool = True,
                  t0: float | None = None) -> FragmentSamples:
    """Turn one fragment into up to ``len(config.time.current_frames)`` samples.

    Args:
        fragment: a TFD fragment (vehicle + infrastructure views, lights).
        map_data: the fragment's whole map, already segmented (``segment_map``); each
            sample keeps the elements within ``config.map.crop_radius`` of the AV.
        config: time base, fusion, map crop and corrupt-scene thresholds.
        require_target: skip fragments without a TARGET_AGENT and samples where it is not
            observed at the current step (the dataset's rule). False: a sample needs the
            AV only; its ``target_indices`` hold whichever tagged agents there are (none
            in a closed-loop scene, ``coplan.sim.online``).
        require_agents: skip samples whose AV is farther than ``config.corrupt_av_distance``
            from every other agent (or alone). False: an empty road is a valid scene (a
            planner must drive there too).
        t0: [s] time of raw frame 0; default the first vehicle timestamp (the AV's first
            row). A closed-loop window passes its first frame's time, so that an AV that
            entered the net during the window keeps the window's frame grid.
    Returns:
        ``FragmentSamples``; a sample that cannot be used is in ``skipped`` with its reason:
        the AV not observed at the current step, the AV farther than
        ``config.corrupt_av_distance`` from every other agent, or the TARGET_AGENT not
        observed at the current step; a fragment without AV or TARGET_AGENT gives none.
    """
    tc = config.time
    sid = fragment.scene_id
    vehicle = fragment.vehicle
    if not (vehicle["tag"] == Tag.AV).any():
        return FragmentSamples(sid, None, [], [Skipped(sid, None, SkipReason.NO_AV)], config)
    if require_target and not (vehicle["tag"] == Tag.TARGET_AGENT).any():
        return FragmentSamples(sid, None, [], [Skipped(sid, None, SkipReason.NO_TARGET)], config)
    t0 = float(vehicle["timestamp"].min()) if t0 is None else float(t0)
    # Jumps: rows off the plausible part of their track take no part in fusion or history,
    # and are masked out of the ground truth (kept in ``future_jump``).
    raw_vehicle, veh_frames_all = vehicle, frame_index(vehicle["timestamp"].to_numpy(), t0, tc.raw_dt)
    _check_span(fragment, veh_frames_all, t0, tc.raw_dt)
    keep_v = plausible_rows(vehicle, veh_frames_all, tc.raw_dt, config.jumps)
    infrastructure = fragment.infrastructure
    keep_i = plausible_rows(infrastructure, frame_index(infrastructure["timestamp"].to_numpy(), t0, tc.raw_dt),
                            tc.raw_dt, config.jumps)
    if not keep_v.all():
        vehicle = vehicle[keep_v].reset_index(drop=True)
    if not keep_i.all():
        infrastructure = infrastructure[keep_i].reset_index(drop=True)
    checks = {"jump_rows_vehicle": int((~keep_v).sum()), "jump_rows_infrastructure": int((~keep_i).sum()),
              "jump_tracks": int(raw_vehicle["id"][~keep_v].nunique() + fragment.infrastructure["id"][~keep_i].nunique()),
              "av_rows_filled": int(fragment.vehicle.attrs.get("av_rows_filled", 0))}
    fusion = fuse(vehicle, infrastructure, config=config.fusion, time=tc, t0=t0)
    num_obs = tc.observed_frames

    grid = t0 + np.arange(num_obs) * tc.raw_dt
    views = fused_tracks(fusion, grid)
    fused, infra = views.fused, views.infrastructure
    veh_frames = frame_index(vehicle["timestamp"].to_numpy(), t0, tc.raw_dt)
    veh, _, _ = tracks_from_table(vehicle, veh_frames, grid)

    # Ground truth from the vehicle file over all its frames, on the fused rows; jumps masked.
    num_all = int(veh_frames_all.max()) + 1
    future_xy = future_valid = future_jump = None
    if num_all > num_obs:
        codes_v, uniq_v = pd.factorize(raw_vehicle["id"].to_numpy())
        unified = np.array([fusion.vehicle_id_map.get(u, "") for u in uniq_v], dtype=object)[codes_v]
        gt_table = raw_vehicle.assign(id=pd.Series(unified, index=raw_vehicle.index, dtype=object))
        gt, gt_rows, _ = tracks_from_table(gt_table, veh_frames_all, t0 + np.arange(num_all) * tc.raw_dt,
                                           ids=fused.ids)
        future_jump = np.zeros(gt.valid.shape, dtype=bool)
        bad = ~keep_v & (gt_rows >= 0)
        future_jump[gt_rows[bad], veh_frames_all[bad]] = True
        future_xy, future_valid = gt.states[..., :2].copy(), gt.valid & ~future_jump

    lane_ids, light_pos, light_color, light_remain, light_counts = _dense_lights(
        fragment.traffic_lights, t0, tc.raw_dt, num_obs)
    checks.update(light_counts)
    av = int(np.flatnonzero(fused.tags == Tag.AV)[0])
    target_rows = np.flatnonzero(fused.tags == Tag.TARGET_AGENT)
    lane_d, poly_d = element_distances(map_data, fused.states[av, list(tc.current_frames), :2], max_distance=config.map.crop_radius)
    hist_off = tc.stride * np.arange(-(tc.history_steps - 1), 1)
    fut_off = tc.stride * np.arange(1, tc.future_steps + 1)
    all_rows = np.arange(fused.ids.shape[0])

    specs, skipped, plan_inputs = [], [], []
    for k, t in enumerate(tc.current_frames):
        hist = t + hist_off
        if not fused.valid[av, t]:
            skipped.append(Skipped(sid, t, SkipReason.AV_NOT_AT_CURRENT))
            continue
        others = fused.valid[:, hist].any(axis=1) & (all_rows != av)
        now = others & fused.valid[:, t]
        gaps = np.linalg.norm(fused.states[now, t, :2] - fused.states[av, t, :2], axis=-1)
        if require_agents and (gaps.size == 0 or gaps.min() > config.corrupt_av_distance):
            skipped.append(Skipped(sid, t, SkipReason.AV_FAR_FROM_AGENTS))
            continue
        if require_target and not fused.valid[target_rows, t].any():
            skipped.append(Skipped(sid, t, SkipReason.TARGET_NOT_AT_CURRENT))
            continue
        chosen = np.flatnonzero(others)
        chosen = np.append(chosen[np.lexsort((chosen, fused.tags[chosen]))], av)
        specs.append(SampleSpec(
            frame=t, agents=chosen.astype(np.int32),
            vehicle_agents=np.flatnonzero(veh.valid[:, hist].any(axis=1)).astype(np.int32),
            infra_agents=np.flatnonzero(infra.valid[:, hist].any(axis=1)).astype(np.int32),
            lanes=np.flatnonzero(lane_d[k] <= config.map.crop_radius),
            polygons=np.flatnonzero(poly_d[k] <= config.map.crop_radius), ego_plan=None))
        plan_inputs.append(t)

    # Ego plans of every sample in one batched quintic fit.
    if future_xy is not None and specs:
        cur_f = np.array(plan_inputs)
        fut_f = cur_f[:, None] + fut_off[None, :]
        inside = fut_f < num_all
        fc = np.minimum(fut_f, num_all - 1)
        fxy, fval = future_xy[av][fc], future_valid[av][fc] & inside
        current = fused.states[av, cur_f]
        prev_ok = fused.valid[av, cur_f - tc.stride]
        accel = np.where(prev_ok[:, None], (current[:, AgentState.VX:AgentState.VY + 1]
                                            - fused.states[av, cur_f - tc.stride, AgentState.VX:AgentState.VY + 1])
                         / tc.dt, 0.0)
        has = fval.any(axis=1)
        if has.any():
            plans = fit_quintic_plans(current[has], accel[has], fxy[has], fval[has], tc.dt)
            it_plans = iter(plans)
            specs = [dataclasses.replace(s, ego_plan=next(it_plans)) if h else s for s, h in zip(specs, has)]

    # Keep only the map elements some sample uses, re-indexing the specs.
    lanes_used = np.unique(np.concatenate([s.lanes for s in specs])) if specs else np.zeros(0, np.int64)
    polys_used = np.unique(np.concatenate([s.polygons for s in specs])) if specs else np.zeros(0, np.int64)
    specs = [dataclasses.replace(s, lanes=np.searchsorted(lanes_used, s.lanes).astype(np.int32),
                                 polygons=np.searchsorted(polys_used, s.polygons).astype(np.int32)) for s in specs]
    arrays = FragmentArrays(
        fragment=sid, city=fragment.city, t0=t0, raw_dt=tc.raw_dt, fused=fused, provenance=views.provenance,
        partner=views.partner, vehicle=veh, infrastructure=infra, future_xy=future_xy, future_valid=future_valid,
        light_lane_ids=lane_ids, light_positions=light_pos, light_colors=light_color, light_remaining=light_remain,
        map=map_subset(map_data, lanes_used, polys_used), future_jump=future_jump)
    for s in skipped:
        log.info("fragment %s frame %s skipped: %s", s.fragment, s.frame, s.reason)
    if checks["jump_tracks"]:
        log.info("fragment %s: %d row(s) of %d track(s) jump implausibly and were left out", sid,
                 checks["jump_rows_vehicle"] + checks["jump_rows_infrastructure"], checks["jump_tracks"])
    return FragmentSamples(sid, arrays, specs, skipped, config, dict(fusion.stats), checks)

