"""Scenes -> the heterogeneous Co-MTP graph (batched torch tensors), and training targets.

Everything here is numpy until the final collate; there is no Python loop over edges or
agents, only over scenes (each scene's distance matrices are small: <= ~100 agents,
<= ~1000 map elements).

Node types (every node lives in its own local frame; ``pose_<type>`` holds that frame):

    ======== ============================================ ===================================
    type     what                                          features per node
    ======== ============================================ ===================================
    agent    every fused track (ego included), in the     [T, 14] ``AgentFeature`` per history
             order of ``scene.fused``; history as the     step, frame = last valid pose in the
             variant's ``AgentView`` sees it              view (fused pose when the view never
                                                           saw it)
    infra    every raw infrastructure track ("full        [T, 14] same columns (provenance
             infrastructure", paper III-B)                 one-hot = infrastructure)
    lane     21-point lane segments                       [W, 6] ``LaneFeature`` + [4] attributes
    polygon  crosswalk / stop-line / junction outlines    [W, 2] points + type
    light    one traffic-light row (``TrafficLights``)    [T, 6] ``LightFeature``; folded into
                                                           the lanes it controls (``light2lane``)
    future   the infrastructure's prediction of another   [F, 7] ``FutureFeature``, frame = that
             agent (one node per predicted agent)         agent's node frame
    plan     the ego's candidate plan (one per candidate) [F, 7] ``FutureFeature``, ego frame
    ======== ============================================ ===================================

Local frames: an agent's frame is its last valid pose. A lane's frame is its middle point
(index W//2, the arc-length midpoint of the uniformly resampled segment) and a polygon's
the mean of its points; both take the direction of their longest segment, ties (within
1 cm; every segment of a uniformly resampled lane ties) going to the segment nearest the
middle, so a lane's heading is its tangent at the centre.

Edge types (``EdgeSet``; at most ``GraphConfig.max_in_edges`` per destination and type,
the nearest first):

    agent2agent    from other observed agents, distance between last observed positions
    infra2agent    "view" edges from raw infrastructure tracks, same distance
    lane2agent     shortest distance from the agent to the lane centreline
    polygon2agent  shortest distance to the outline (0 inside a closed polygon)
    future2agent   shortest distance from the agent to the other's predicted path (its
                   current position followed by its predicted points)
    plan2agent     the candidate's plan, same path distance (ego position + plan points);
                   one edge at most, a separate set per candidate (``PlanInputs``)
    lane2lane      the lane graph (``MapData.lane_edges``), ``kind`` = ``LaneRelation``
    agent2lane     (``use_agent2lane``) agents within *their* gate of the lane

A source is admitted when its distance is within the destination agent's gate,
``min(speed * gate_horizon + gate_radius[type], gate_max)`` (reference code; agent2lane
uses the source agent's gate). Each edge carries Γ = ``RelPose`` (dx, dy of the source
frame's origin in the destination frame, sin and cos of the relative heading).

Candidates: ``build_graph`` builds every history/map/future node and edge once per scene;
the C candidate plans only add ``PlanInputs`` (C plan nodes per scene and their edges,
``attach_plans``), so the model computes everything else once for all C.

Others' future and leaks: ``OthersFuture`` tags a ``Prediction`` with its source. When the
source is the ground truth (or the simulator, whose intentions are the truth), future
nodes of the scene's *target* agents are dropped, so a target's own future can never be
an input. Model predictions (``FutureSource.INFRA_MODEL``) keep them: the
infrastructure's prediction of an agent is a legitimate input when predicting it. The ego
never gets a future node (its plan is the plan node). The node takes the highest-
probability mode (``GraphConfig.future_mode="top"``; a probability-weighted mean can cut
corners between modes) and is resampled onto the scene's future time grid, so a delayed
message (earlier ``t0``) is shifted and its uncovered steps marked invalid.

Bad input: non-finite values in any field used raise ``ShapeError`` naming the scene, the
field and the agent id; a target (predicted) agent with no valid step in the fused history
raises ``ShapeError`` naming its id. Other agents with no valid step stay as isolated nodes
(no edges, masked in attention). Single-step histories and scenes without neighbours or
map are fine (edge sets of width 0).
"""
from __future__ import annotations

import dataclasses
import hashlib
import logging
import threading
from collections import OrderedDict
from dataclasses import dataclass
from enum import Enum, IntEnum
from typing import Sequence

import numpy as np
import torch

from coplan.errors import ShapeError
from coplan.geometry import hold_last_valid, to_local
from coplan.types import (AgentState, AgentType, LightColor, MapData, PlanState, PolygonType, Prediction, Provenance,
                          Scene, Trajectory)
from predictors.comtp.config import AgentView, CoMTPConfig, GraphConfig

log = logging.getLogger(__name__)

__all__ = [
    "AgentFeature", "FutureFeature", "LaneFeature", "LaneAttribute", "LightFeature", "RelPose",
    "FutureSource", "OthersFuture", "ground_truth_future", "EdgeSet", "PlanInputs", "GraphBatch",
    "TargetBatch", "build_graph", "attach_plans", "build_targets", "AGENT_RELATIONS",
]


# ------------------------------------------------------------------------ column names
class AgentFeature(IntEnum):
    """Columns of ``x_agent`` / ``x_infra`` [N,T,14]; everything in the node's own frame, 0 when invalid."""

    X = 0  # [m]
    Y = 1  # [m]
    Z = 2  # [m] relative to the height at the frame's step
    VX = 3  # [m/s]
    VY = 4  # [m/s]
    COS = 5  # cos of the heading relative to the frame
    SIN = 6
    LENGTH = 7  # [m]
    WIDTH = 8  # [m]
    HEIGHT = 9  # [m]
    VALID = 10  # 1 where observed
    FROM_VEHICLE = 11  # provenance one-hot: vehicle only
    FROM_INFRA = 12  # infrastructure (filled gap, or a raw infrastructure node)
    FROM_BOTH = 13  # both saw it (the vehicle row is kept)


class FutureFeature(IntEnum):
    """Columns of ``x_future`` / ``x_plan`` [...,F,7], in the node's own frame."""

    X = 0
    Y = 1
    VX = 2
    VY = 3
    COS = 4
    SIN = 5
    VALID = 6


class LaneFeature(IntEnum):
    """Columns of ``x_lane`` [L,W,6] in the lane frame: centreline points and boundary offsets from them."""

    X = 0
    Y = 1
    LEFT_DX = 2
    LEFT_DY = 3
    RIGHT_DX = 4
    RIGHT_DY = 5


class LaneAttribute(IntEnum):
    """Columns of ``attr_lane`` [L,4] (integer codes)."""

    LANE_TYPE = 0  # LaneType
    TURN = 1  # TurnDirection
    IS_INTERSECTION = 2  # 0/1
    TRAFFIC_CONTROL = 3  # 0/1


class LightFeature(IntEnum):
    """Columns of ``x_light`` [S,T,6]."""

    UNKNOWN = 0  # colour one-hot (LightColor order)
    RED = 1
    YELLOW = 2
    GREEN = 3
    REMAINING = 4  # remaining time / GraphConfig.remaining_scale, 0 when unknown
    REMAINING_KNOWN = 5


class RelPose(IntEnum):
    """Columns of an edge's Γ (``EdgeSet.r``)."""

    DX = 0  # [m] source origin in the destination frame
    DY = 1
    SIN = 2  # of heading(source) - heading(destination)
    COS = 3


AGENT_FEATURES = len(AgentFeature)
FUTURE_FEATURES = len(FutureFeature)
LANE_FEATURES = len(LaneFeature)
LIGHT_FEATURES = len(LightFeature)
REL_FEATURES = len(RelPose)

# relations into agents, in the order the model concatenates them (plan2agent lives in PlanInputs)
AGENT_RELATIONS = ("agent2agent", "infra2agent", "lane2agent", "polygon2agent", "future2agent")
LANE_RELATIONS = ("lane2lane", "agent2lane")


# ------------------------------------------------------------------------ others' future
class FutureSource(str, Enum):
    """Where the "others' future" input came from."""

    GROUND_TRUTH = "ground_truth"  # the scene's ground-truth future (+ noise): training
    SIMULATOR = "simulator"  # intentions written by the simulator (the truth, in effect)
    INFRA_MODEL = "infra_model"  # the infrastructure's prediction model

    @property
    def leaks_targets(self) -> bool:
        """True when a target's own future from this source would give the answer away."""
        return self is not FutureSource.INFRA_MODEL


@dataclass(frozen=True)
class OthersFuture:
    """A ``Prediction`` of (some of) a scene's fused agents, tagged with its source.

    prediction: Prediction [A',K,F',2] global frame, ``agent_ids`` = fused track ids
    source:     FutureSource; decides whether targets' own futures are dropped
    valid:      [A',F'] bool per-step validity, or None (all valid)
    """

    prediction: Prediction
    source: FutureSource = FutureSource.INFRA_MODEL
    valid: np.ndarray | None = None

    def __post_init__(self):
        object.__setattr__(self, "source", FutureSource(self.source))
        tr = self.prediction.trajectories
        if tr.ndim != 4:
            raise ShapeError(f"OthersFuture.prediction.trajectories must be [A,K,F,2] (unconditioned), got {tr.shape}")
        if self.valid is not None and self.valid.shape != tr.shape[:1] + tr.shape[2:3]:
            raise ShapeError(f"OthersFuture.valid must be [{tr.shape[0]},{tr.shape[2]}], got {self.valid.shape}")


def ground_truth_future(scene: Scene, noise_std: float = 0.0, rng: np.random.Generator | None = None,
                        source: FutureSource = FutureSource.GROUND_TRUTH) -> OthersFuture | None:
    """The scene's ground-truth future as an ``OthersFuture`` (one mode), optionally with noise.

    Every fused agent except the ego with at least one valid future step is included; the
    graph builder then drops the targets (``source.leaks_targets``). ``noise_std`` [m] adds
    i.i.d. Gaussian noise to every position. Returns None when the scene has no future.
    """
    if scene.future is None:
        return None
    keep = scene.future_valid.any(axis=1)
    keep[scene.ego_index] = False
    rows = np.flatnonzero(keep)
    xy = scene.future[rows].astype(np.float64)
    valid = scene.future_valid[rows]
    if noise_std > 0:
        rng = rng if rng is not None else np.random.default_rng()
        xy = xy + rng.normal(0.0, noise_std, size=xy.shape)
    xy = np.stack([hold_last_valid(xy[..., i], valid) for i in range(2)], axis=-1)
    pred = Prediction(trajectories=xy[:, None], probabilities=np.ones((rows.size, 1)),
                      agent_ids=scene.fused.ids[rows], dt=scene.dt, t0=scene.timestamp)
    return OthersFuture(pred, source, valid)


# ------------------------------------------------------------------------ batch types
@dataclass(frozen=True)
class EdgeSet:
    """In-edges of one relation ``src2dst``, stored per destination (padded to width M).

    Fields:
        src   [N_dst,M] int64  index of the source node (flat over the batch); 0 where padded
        mask  [G,N_dst,M] bool real edge (G = 1, or C for candidate-dependent relations)
        r     [G,N_dst,M,4] float32 Γ (``RelPose``), 0 where padded
        kind  [N_dst,M] int64 sub-type (``LaneRelation`` for lane2lane), or None
    """

    src: torch.Tensor
    mask: torch.Tensor
    r: torch.Tensor
    kind: torch.Tensor | None = None

    @property
    def num_dst(self) -> int:
        return int(self.src.shape[0])

    @property
    def width(self) -> int:
        """M, the padded number of in-edges per destination."""
        return int(self.src.shape[1])

    @property
    def num_edges(self) -> int:
        return int(self.mask.sum())

    @property
    def edge_index(self) -> torch.Tensor:
        """[2,E] (source, destination) pairs of candidate 0 (PyG convention), for inspection."""
        dst, slot = torch.nonzero(self.mask[0], as_tuple=True)
        return torch.stack([self.src[dst, slot], dst])

    def to(self, device) -> "EdgeSet":
        return EdgeSet(*(None if t is None else t.to(device) for t in (self.src, self.mask, self.r, self.kind)))


@dataclass(frozen=True)
class PlanInputs:
    """The candidate-dependent part of a graph: C ego plans per scene and their edges.

    Fields:
        x_plan     [C,B,F,7] float32 ``FutureFeature`` of each candidate in its scene's ego frame
        present    [C,B] bool  candidate c exists for scene b (scenes with fewer candidates, or
                   None, are padded with absent plans: their agents get no plan edge)
        plan2agent EdgeSet with src [N_a,1] = the agent's scene (plan node index within a
                   candidate), mask [C,N_a,1], r [C,N_a,1,4]
    """

    x_plan: torch.Tensor
    present: torch.Tensor
    plan2agent: EdgeSet

    @property
    def num_candidates(self) -> int:
        return int(self.x_plan.shape[0])

    def to(self, device) -> "PlanInputs":
        return PlanInputs(self.x_plan.to(device), self.present.to(device), self.plan2agent.to(device))


@dataclass(frozen=True)
class GraphBatch:
    """B scenes as one heterogeneous graph (flat node arrays, scene index per node).

    Shapes: T history steps, F future steps, W points per map element, N_<type> nodes of
    that type over the whole batch, N_t target agents, C candidates.

    Agent nodes:
        x_agent        [N_a,T,14] float32 ``AgentFeature``
        pose_agent     [N_a,3] float64 frame (x, y [m], heading [rad]) in the global frame
        batch_agent    [N_a] int64 scene index
        type_agent     [N_a] int64 ``AgentType``
        observed_agent [N_a] bool  at least one valid step in the view (a source only then)
        present_agent  [N_a] bool  at least one valid fused step (has a frame; a destination only then)
        gate_agent     [N_a] float32 [m] distance gate of the agent as a destination
        row_agent      [N_a] int64 row in its scene's ``fused`` tracks
        ego_agent      [B] int64   flat index of each scene's ego
    Other nodes:
        x_infra [N_i,T,14], pose_infra [N_i,3], batch_infra [N_i]
        x_lane [N_l,W,6] ``LaneFeature``, attr_lane [N_l,4] int64 ``LaneAttribute``,
            pose_lane [N_l,3], batch_lane [N_l]
        x_polygon [N_p,W,2], type_polygon [N_p] int64 ``PolygonType``, pose_polygon, batch_polygon
        x_light [N_s,T,6] ``LightFeature``; light2lane [2,E_s] int64 (light, lane) pairs
        x_future [N_f,F,7] ``FutureFeature``, pose_future [N_f,3], batch_future [N_f],
            agent_future [N_f] int64 flat agent index of the predicted agent
    Edges: agent2agent, infra2agent, lane2agent, polygon2agent, future2agent (into agents),
        lane2lane (with kind), agent2lane (or None) — see ``EdgeSet``.
    Targets:
        target_agent [N_t] int64 flat agent index; target_scene [N_t] int64
    Candidates:
        plan           PlanInputs or None (variant without plans, or not attached yet)
    Meta:
        scene_ids tuple[str]; t0 [B] float64 current time [s]
    """

    x_agent: torch.Tensor
    pose_agent: torch.Tensor
    batch_agent: torch.Tensor
    type_agent: torch.Tensor
    observed_agent: torch.Tensor
    present_agent: torch.Tensor
    gate_agent: torch.Tensor
    row_agent: torch.Tensor
    ego_agent: torch.Tensor
    x_infra: torch.Tensor
    pose_infra: torch.Tensor
    batch_infra: torch.Tensor
    x_lane: torch.Tensor
    attr_lane: torch.Tensor
    pose_lane: torch.Tensor
    batch_lane: torch.Tensor
    x_polygon: torch.Tensor
    type_polygon: torch.Tensor
    pose_polygon: torch.Tensor
    batch_polygon: torch.Tensor
    x_light: torch.Tensor
    light2lane: torch.Tensor
    x_future: torch.Tensor
    pose_future: torch.Tensor
    batch_future: torch.Tensor
    agent_future: torch.Tensor
    agent2agent: EdgeSet
    infra2agent: EdgeSet
    lane2agent: EdgeSet
    polygon2agent: EdgeSet
    future2agent: EdgeSet
    lane2lane: EdgeSet
    agent2lane: EdgeSet | None
    target_agent: torch.Tensor
    target_scene: torch.Tensor
    scene_ids: tuple[str, ...]
    t0: torch.Tensor
    plan: PlanInputs | None = None

    @property
    def num_scenes(self) -> int:
        return len(self.scene_ids)

    @property
    def num_agents(self) -> int:
        return int(self.x_agent.shape[0])

    @property
    def num_targets(self) -> int:
        return int(self.target_agent.shape[0])

    @property
    def num_candidates(self) -> int:
        """C (1 without plans)."""
        return 1 if self.plan is None else self.plan.num_candidates

    def agent_relations(self) -> dict[str, EdgeSet]:
        """The edge sets into agents that do not depend on the candidate, by name."""
        return {name: getattr(self, name) for name in AGENT_RELATIONS}

    def to(self, device) -> "GraphBatch":
        """A copy on ``device`` (poses and t0 stay float64)."""
        changes = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, (torch.Tensor, EdgeSet, PlanInputs)):
                changes[f.name] = v.to(device)
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class TargetBatch:
    """Training targets: the targets' ground-truth futures in each target's agent frame.

    future [N_t,F,2] float32 [m]; valid [N_t,F] bool (rows as ``GraphBatch.target_agent``).
    """

    future: torch.Tensor
    valid: torch.Tensor

    def to(self, device) -> "TargetBatch":
        return TargetBatch(self.future.to(device), self.valid.to(device))


# ------------------------------------------------------------------------ numpy helpers
def _check_finite(scene: Scene, field_name: str, arr: np.ndarray, ids: np.ndarray | None = None) -> None:
    """ShapeError naming the scene, the field and (for per-agent arrays) the agent id at the first NaN/inf."""
    arr = np.asarray(arr)
    if arr.dtype.kind != "f":
        return
    bad = ~np.isfinite(arr)
    if not bad.any():
        return
    first = tuple(int(i) for i in np.argwhere(bad)[0])
    who = f" of agent id {str(ids[first[0]])!r}" if ids is not None and len(ids) > first[0] else ""
    raise ShapeError(f"scene {scene.scene_id}: {field_name}{who} has {int(bad.sum())} non-finite values "
                     f"(first at index {first}); expected finite numbers")


def _last_valid(valid: np.ndarray) -> np.ndarray:
    """[N,T] bool -> [N] index of the last valid step (0 where none)."""
    t = valid.shape[1]
    if t == 0:
        return np.zeros(valid.shape[0], np.int64)
    return np.where(valid.any(1), t - 1 - np.argmax(valid[:, ::-1], axis=1), 0)


def _track_features(states: np.ndarray, z: np.ndarray, sizes: np.ndarray, valid: np.ndarray,
                    prov_onehot: np.ndarray, pose: np.ndarray, z_ref: np.ndarray) -> np.ndarray:
    """[N,T,5] states, [N,T] z, [N,3] sizes, [N,T] valid, [N,T,3] provenance, [N,3] pose, [N] z_ref -> [N,T,14]."""
    n, t = valid.shape
    out = np.zeros((n, t, AGENT_FEATURES), np.float32)
    if n == 0:
        return out
    xy = to_local(states[..., :2], pose[:, None, :2], pose[:, None, 2])
    c, s = np.cos(pose[:, None, 2]), np.sin(pose[:, None, 2])
    vx, vy = states[..., AgentState.VX], states[..., AgentState.VY]
    rel = states[..., AgentState.HEADING] - pose[:, None, 2]
    out[..., AgentFeature.X] = xy[..., 0]
    out[..., AgentFeature.Y] = xy[..., 1]
    out[..., AgentFeature.Z] = z - z_ref[:, None]
    out[..., AgentFeature.VX] = c * vx + s * vy
    out[..., AgentFeature.VY] = -s * vx + c * vy
    out[..., AgentFeature.COS] = np.cos(rel)
    out[..., AgentFeature.SIN] = np.sin(rel)
    out[..., AgentFeature.LENGTH:AgentFeature.HEIGHT + 1] = sizes[:, None, :]
    out[..., AgentFeature.VALID] = 1.0
    out[..., AgentFeature.FROM_VEHICLE:] = prov_onehot
    out *= valid[..., None]
    return out


def _pose_at(states: np.ndarray, z: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose (x, y, heading) [N,3] and z [N] at step ``idx`` [N] of each track."""
    rows = np.arange(states.shape[0])
    st = states[rows, idx]
    return np.stack([st[:, AgentState.X], st[:, AgentState.Y], st[:, AgentState.HEADING]], -1), z[rows, idx]


def _relative(src_pose: np.ndarray, dst_pose: np.ndarray) -> np.ndarray:
    """Γ of edges: src_pose [...,M,3], dst_pose [...,3] -> [...,M,4] (``RelPose``)."""
    d = to_local(src_pose[..., :2], dst_pose[..., None, :2], dst_pose[..., None, 2])
    dpsi = src_pose[..., 2] - dst_pose[..., None, 2]
    return np.stack([d[..., 0], d[..., 1], np.sin(dpsi), np.cos(dpsi)], -1).astype(np.float32)


def _topk(dist: np.ndarray, allowed: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest ``k`` allowed sources per destination.

    dist, allowed: [N_dst,N_src]. Returns (idx [N_dst,m], mask [N_dst,m]) sorted by distance,
    m = the largest number of admitted sources of any destination (<= k).
    """
    n_dst, n_src = dist.shape
    if n_dst == 0 or n_src == 0 or not allowed.any():
        return np.zeros((n_dst, 0), np.int64), np.zeros((n_dst, 0), bool)
    d = np.where(allowed, dist, np.inf)
    kk = min(k, n_src)
    if kk < n_src:
        idx = np.argpartition(d, kk - 1, axis=1)[:, :kk]
        dsel = np.take_along_axis(d, idx, 1)
    else:
        idx = np.broadcast_to(np.arange(n_src), (n_dst, n_src)).copy()
        dsel = d
    order = np.argsort(dsel, axis=1, kind="stable")
    idx = np.take_along_axis(idx, order, 1)
    mask = np.isfinite(np.take_along_axis(dsel, order, 1))
    m = int(mask.sum(1).max())
    return idx[:, :m].astype(np.int64), mask[:, :m]


def _element_frames(points: np.ndarray, centre: str) -> np.ndarray:
    """Frames [E,3] of map elements [E,W,2]: centre = "middle" point or "mean"; heading of the longest segment."""
    e, w = points.shape[:2]
    if e == 0:
        return np.zeros((0, 3))
    origin = points[:, w // 2] if centre == "middle" else points.mean(axis=1)
    seg = np.diff(points, axis=1)  # [E,W-1,2]
    length = np.round(np.hypot(seg[..., 0], seg[..., 1]), 2)  # ties within 1 cm
    mid = (w - 2) / 2.0
    score = length - 1e-6 * np.abs(np.arange(w - 1) - mid)  # ties -> the segment nearest the middle
    best = np.argmax(score, axis=1)
    d = seg[np.arange(e), best]
    return np.concatenate([origin, np.arctan2(d[:, 1], d[:, 0])[:, None]], axis=1)


def _segment_distance(points: np.ndarray, polylines: np.ndarray) -> np.ndarray:
    """Shortest distance from points [P,2] to polylines [L,W,2] -> [P,L] (W >= 2).

    Same result as ``coplan.geometry.point_segment_distance`` (tested against it), written
    without einsum: on the small per-scene arrays here it is ~3x faster. Coordinates are
    taken relative to the first point, so UTM-sized inputs keep their precision.
    """
    n_p, n_l = points.shape[0], polylines.shape[0]
    if n_p == 0 or n_l == 0:
        return np.zeros((n_p, n_l))
    ref = polylines[0, 0]
    a = polylines[:, :-1] - ref
    ab = polylines[:, 1:] - polylines[:, :-1]
    ab2 = ab[..., 0] ** 2 + ab[..., 1] ** 2
    inv = np.where(ab2 > 0.0, 1.0 / np.where(ab2 > 0.0, ab2, 1.0), 0.0)
    q = points - ref
    ax = q[:, 0, None, None] - a[None, ..., 0]
    ay = q[:, 1, None, None] - a[None, ..., 1]
    t = np.clip((ax * ab[..., 0] + ay * ab[..., 1]) * inv, 0.0, 1.0)
    dx = ax - t * ab[..., 0]
    dy = ay - t * ab[..., 1]
    return np.sqrt((dx * dx + dy * dy).min(-1))


def _inside_polygons(points: np.ndarray, polygons: np.ndarray) -> np.ndarray:
    """Even-odd test of points [A,2] in closed polygons [P,W,2] -> [A,P] bool (vectorised)."""
    if points.shape[0] == 0 or polygons.shape[0] == 0:
        return np.zeros((points.shape[0], polygons.shape[0]), bool)
    ref = polygons[:, :1]  # [P,1,2]
    a = polygons - ref  # [P,W,2]
    b = np.roll(a, -1, axis=1)
    q = points[:, None, None, :] - ref[None]  # [A,P,1,2]
    ya, yb = a[None, ..., 1], b[None, ..., 1]
    qy, qx = q[..., 1], q[..., 0]
    crosses = (ya > qy) != (yb > qy)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = a[None, ..., 0] + (qy - ya) * (b[None, ..., 0] - a[None, ..., 0]) / (yb - ya)
    hit = crosses & (qx < x_at)
    return (hit.sum(-1) % 2) == 1


def _path_distance(points: np.ndarray, start: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance from points [A,2] to paths start [N,2] + path [N,F,2] -> [A,N]."""
    if points.shape[0] == 0 or path.shape[0] == 0:
        return np.zeros((points.shape[0], path.shape[0]))
    return _segment_distance(points, np.concatenate([start[:, None], path], axis=1))


def _future_features(xy: np.ndarray, valid: np.ndarray, start: np.ndarray, start_heading: np.ndarray,
                     pose: np.ndarray, dt: float) -> np.ndarray:
    """Predicted positions [N,F,2] (global) -> [N,F,7] ``FutureFeature`` in frames ``pose`` [N,3].

    Velocity is the finite difference from the previous point (the current position before
    step 0); the heading is that velocity's direction, held (from ``start_heading``) where
    the agent moves less than 0.05 m per step.
    """
    n, f = valid.shape
    out = np.zeros((n, f, FUTURE_FEATURES), np.float32)
    if n == 0:
        return out
    prev = np.concatenate([start[:, None], xy[:, :-1]], axis=1)
    vel = (xy - prev) / dt
    moving = np.hypot(vel[..., 0], vel[..., 1]) * dt > 0.05
    heading = hold_last_valid(np.arctan2(vel[..., 1], vel[..., 0]), moving, initial=start_heading)
    loc = to_local(xy, pose[:, None, :2], pose[:, None, 2])
    c, s = np.cos(pose[:, None, 2]), np.sin(pose[:, None, 2])
    rel = heading - pose[:, None, 2]
    out[..., FutureFeature.X] = loc[..., 0]
    out[..., FutureFeature.Y] = loc[..., 1]
    out[..., FutureFeature.VX] = c * vel[..., 0] + s * vel[..., 1]
    out[..., FutureFeature.VY] = -s * vel[..., 0] + c * vel[..., 1]
    out[..., FutureFeature.COS] = np.cos(rel)
    out[..., FutureFeature.SIN] = np.sin(rel)
    out[..., FutureFeature.VALID] = 1.0
    return out * valid[..., None]


def _resample_times(traj: np.ndarray, valid: np.ndarray, t_src: np.ndarray, t_dst: np.ndarray):
    """Linear resampling of traj [N,F',2] (valid [N,F']) from times t_src [F'] to t_dst [F] -> ([N,F,2], [N,F])."""
    if traj.shape[1] == t_dst.shape[0] and np.allclose(t_src, t_dst, atol=1e-6):
        return traj, valid
    j = np.clip(np.searchsorted(t_src, t_dst), 1, max(len(t_src) - 1, 1))
    if len(t_src) == 1:
        inside = np.abs(t_dst - t_src[0]) < 1e-6
        return np.repeat(traj, len(t_dst), axis=1), valid[:, [0] * len(t_dst)] & inside[None]
    t0, t1 = t_src[j - 1], t_src[j]
    w = np.clip((t_dst - t0) / (t1 - t0), 0.0, 1.0)
    out = traj[:, j - 1] * (1 - w)[None, :, None] + traj[:, j] * w[None, :, None]
    inside = (t_dst >= t_src[0] - 1e-6) & (t_dst <= t_src[-1] + 1e-6)
    ok = valid[:, j - 1] & valid[:, j] & inside[None]
    return out, ok


# ------------------------------------------------------------------------ one scene
@dataclass
class _ScenePart:
    """numpy arrays of one scene (indices local to the scene)."""

    scene_id: str
    t0: float
    x_agent: np.ndarray
    pose_agent: np.ndarray
    type_agent: np.ndarray
    observed_agent: np.ndarray
    present_agent: np.ndarray
    gate_agent: np.ndarray
    ego: int
    x_infra: np.ndarray
    pose_infra: np.ndarray
    x_lane: np.ndarray
    attr_lane: np.ndarray
    pose_lane: np.ndarray
    x_polygon: np.ndarray
    type_polygon: np.ndarray
    pose_polygon: np.ndarray
    x_light: np.ndarray
    light2lane: np.ndarray  # [2,E]
    x_future: np.ndarray
    pose_future: np.ndarray
    agent_future: np.ndarray
    edges: dict  # name -> (src [N_dst,m], mask [N_dst,m], r [N_dst,m,4], kind or None)
    targets: np.ndarray


_PROV_ONEHOT = np.zeros((len(Provenance), 3), np.float32)
_PROV_ONEHOT[Provenance.VEHICLE, 0] = 1.0
_PROV_ONEHOT[Provenance.INFRASTRUCTURE, 1] = 1.0
_PROV_ONEHOT[Provenance.BOTH, 2] = 1.0


def _gate_radius(types: np.ndarray, speed: np.ndarray, g: GraphConfig) -> np.ndarray:
    base = np.full(types.shape, g.gate_vehicle)
    base[types == AgentType.BICYCLE] = g.gate_bicycle
    base[types == AgentType.PEDESTRIAN] = g.gate_pedestrian
    return np.minimum(speed * g.gate_horizon + base, g.gate_max)


def _agent_view(scene: Scene, view: AgentView):
    """The fused rows as ``view`` sees them.

    Returns (states [A,T,5], z [A,T], sizes [A,3], valid [A,T], provenance one-hot [A,T,3]).
    """
    fused = scene.fused
    prov = np.asarray(scene.provenance, np.int64)
    if view is AgentView.FUSED:
        return fused.states, fused.z, fused.sizes, fused.valid, _PROV_ONEHOT[prov]
    if view is AgentView.VEHICLE:
        valid = fused.valid & (prov != Provenance.INFRASTRUCTURE)
        onehot = np.zeros(valid.shape + (3,), np.float32)
        onehot[..., 0] = valid
        return fused.states, fused.z, fused.sizes, valid, onehot
    infra, partner = scene.infrastructure, np.asarray(scene.infra_partner, np.int64)
    has = partner >= 0
    a, t = fused.valid.shape
    if infra.num_agents == 0 or not has.any():
        z = np.zeros((a, t))
        return np.zeros((a, t, 5)), z, fused.sizes, np.zeros((a, t), bool), np.zeros((a, t, 3), np.float32)
    p = np.where(has, partner, 0)
    valid = infra.valid[p] & has[:, None]
    states = np.where(valid[..., None], infra.states[p], 0.0)
    onehot = np.zeros((a, t, 3), np.float32)
    onehot[..., 1] = valid
    sizes = np.where(has[:, None], infra.sizes[p], fused.sizes)
    return states, np.where(valid, infra.z[p], 0.0), sizes, valid, onehot


def _others_future_nodes(scene: Scene, others: OthersFuture | Prediction | None, targets: np.ndarray,
                         pose_agent: np.ndarray, has_frame: np.ndarray, cfg: CoMTPConfig):
    """(x_future [N_f,F,7], pose [N_f,3], agent row [N_f], start [N_f,2], path [N_f,F,2] global)."""
    f = cfg.future_steps
    empty = (np.zeros((0, f, FUTURE_FEATURES), np.float32), np.zeros((0, 3)), np.zeros(0, np.int64),
             np.zeros((0, 2)), np.zeros((0, f, 2)))
    if others is None:
        return empty
    if isinstance(others, Prediction):  # untagged: assume the strict (ground-truth) rule
        others = OthersFuture(others, FutureSource.GROUND_TRUTH)
    pred = others.prediction
    _check_finite(scene, "others_future.trajectories", pred.trajectories, pred.agent_ids)
    _check_finite(scene, "others_future.probabilities", pred.probabilities, pred.agent_ids)
    row_of = {str(i): r for r, i in enumerate(scene.fused.ids.tolist())}
    rows = np.array([row_of.get(str(i), -1) for i in pred.agent_ids.tolist()], np.int64)
    found = rows >= 0
    if (~found).any():
        log.debug("scene %s: %d others' future agents not among the fused tracks, ignored",
                  scene.scene_id, int((~found).sum()))
    keep = found & (rows != scene.ego_index)
    keep &= has_frame[np.maximum(rows, 0)]
    if others.source.leaks_targets:
        keep &= ~np.isin(rows, targets)
    if not keep.any():
        return empty
    sel = np.flatnonzero(keep)
    rows = rows[sel]
    trajs, probs = pred.trajectories[sel], pred.probabilities[sel]
    if cfg.graph.future_mode == "top":
        xy = trajs[np.arange(sel.size), np.argmax(probs, axis=1)]
    else:
        w = probs / np.maximum(probs.sum(1, keepdims=True), 1e-12)
        xy = np.einsum("ak,akfd->afd", w, trajs)
    valid = np.ones(xy.shape[:2], bool) if others.valid is None else others.valid[sel]
    t_src = pred.t0 + pred.dt * np.arange(1, xy.shape[1] + 1)
    t_dst = scene.timestamp + cfg.dt * np.arange(1, f + 1)
    xy, valid = _resample_times(xy, valid, t_src, t_dst)
    if not valid.any():
        return empty
    nonempty = valid.any(1)
    rows, xy, valid = rows[nonempty], xy[nonempty], valid[nonempty]
    xy = np.stack([hold_last_valid(xy[..., i], valid) for i in range(2)], axis=-1)
    pose = pose_agent[rows]
    start = scene.fused.states[rows, _last_valid(scene.fused.valid[rows]), :2]
    x = _future_features(xy, valid, start, pose[:, 2], pose, cfg.dt)
    return x, pose, rows.astype(np.int64), start, xy


@dataclass(frozen=True)
class _MapPart:
    """The map-only arrays of a scene part (a function of the map and ``max_in_edges`` only)."""

    x_lane: np.ndarray  # [L,W,6] centre, left - centre, right - centre in each lane's frame
    attr_lane: np.ndarray  # [L,4] int64
    pose_lane: np.ndarray  # [L,3]
    x_polygon: np.ndarray  # [P,W,2] in each polygon's frame
    pose_polygon: np.ndarray  # [P,3]
    closed: np.ndarray  # [P] bool: a crosswalk or junction (not a stop line)
    ring: np.ndarray  # [P,W+1,2] the outline, closed for closed polygons
    lane2lane: tuple  # (src [L,m], mask [L,m], r [L,m,4], kind [L,m])


_MAP_PARTS: "OrderedDict[bytes, _MapPart]" = OrderedDict()
_MAP_PARTS_KEPT = 16  # a planner replans on the same map crop: its map part is built once
_MAP_PARTS_LOCK = threading.Lock()


def _map_key(m: MapData, k: int) -> bytes:
    """Digest of every map array a map part reads, and the edge cap."""
    h = hashlib.blake2b(digest_size=16)
    for arr in (m.lane_segments, m.lane_left, m.lane_right, m.lane_type, m.turn_direction, m.is_intersection,
                m.has_traffic_control, m.lane_edges, m.lane_edge_type, m.polygons, m.polygon_type):
        a = np.ascontiguousarray(arr)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.data)
    h.update(str(k).encode())
    return h.digest()


def _map_part(m: MapData, k: int) -> _MapPart:
    """Lanes and polygons in their own frames and the lane graph's edges (at most ``k`` per lane),
    computed once per map content (``_MAP_PARTS``)."""
    key = _map_key(m, k)
    with _MAP_PARTS_LOCK:
        hit = _MAP_PARTS.get(key)
        if hit is not None:
            _MAP_PARTS.move_to_end(key)
            return hit
    w = m.lane_segments.shape[1]
    l_pose = _element_frames(m.lane_segments, "middle")
    if m.num_lanes:
        centre, left, right = to_local(np.stack([m.lane_segments, m.lane_left, m.lane_right]),
                                       l_pose[None, :, None, :2], l_pose[None, :, None, 2])
        x_lane = np.concatenate([centre, left - centre, right - centre], axis=-1).astype(np.float32)
    else:
        x_lane = np.zeros((0, w, LANE_FEATURES), np.float32)
    attr_lane = np.stack([m.lane_type, m.turn_direction, m.is_intersection, m.has_traffic_control], -1).astype(np.int64)
    p_pose = _element_frames(m.polygons, "mean")
    x_poly = (to_local(m.polygons, p_pose[:, None, :2], p_pose[:, None, 2]) if m.num_polygons
              else np.zeros((0, m.polygons.shape[1], 2))).astype(np.float32)
    closed = m.polygon_type != PolygonType.STOP_LINE
    ring = np.concatenate([m.polygons, np.where(closed[:, None, None], m.polygons[:, :1], m.polygons[:, -1:])], 1) \
        if m.num_polygons else np.zeros((0, m.polygons.shape[1] + 1, 2))
    # lane graph: dst lane receives from src lane; kind = LaneRelation ("dst is r of src")
    nl = m.num_lanes
    if nl and m.lane_edges.shape[0]:
        allowed = np.zeros((nl, nl), bool)
        kind = np.zeros((nl, nl), np.int64)
        src_l, dst_l = m.lane_edges[:, 0].astype(np.int64), m.lane_edges[:, 1].astype(np.int64)
        allowed[dst_l, src_l] = True
        kind[dst_l, src_l] = m.lane_edge_type
        np.fill_diagonal(allowed, False)
        d_ll = np.hypot(l_pose[:, None, 0] - l_pose[None, :, 0], l_pose[:, None, 1] - l_pose[None, :, 1])
        idx, mask = _topk(d_ll, allowed, k)
        r = _relative(l_pose[idx], l_pose) if idx.shape[1] else np.zeros(idx.shape + (REL_FEATURES,), np.float32)
        lane2lane = (idx, mask, r * mask[..., None], np.take_along_axis(kind, idx, 1) * mask)
    else:
        lane2lane = (np.zeros((nl, 0), np.int64), np.zeros((nl, 0), bool),
                     np.zeros((nl, 0, REL_FEATURES), np.float32), np.zeros((nl, 0), np.int64))
    part = _MapPart(x_lane, attr_lane, l_pose, x_poly, p_pose, closed, ring, lane2lane)
    for a in (x_lane, attr_lane, l_pose, x_poly, p_pose, closed, ring, *lane2lane):
        a.flags.writeable = False  # shared between graphs: never written
    with _MAP_PARTS_LOCK:
        _MAP_PARTS[key] = part
        while len(_MAP_PARTS) > _MAP_PARTS_KEPT:
            _MAP_PARTS.popitem(last=False)
    return part


def _scene_part(scene: Scene, cfg: CoMTPConfig, others: OthersFuture | Prediction | None,
                targets: np.ndarray | None) -> _ScenePart:
    g, t_steps = cfg.graph, cfg.history_steps
    fused = scene.fused
    if fused.num_steps != t_steps:
        raise ShapeError(f"scene {scene.scene_id}: fused tracks have {fused.num_steps} history steps, "
                         f"the model expects {t_steps} (TimeConfig.history_steps)")
    if abs(scene.dt - cfg.dt) > 1e-6:
        raise ShapeError(f"scene {scene.scene_id}: dt={scene.dt} s, the model expects {cfg.dt} s")
    ids = fused.ids
    for name, arr in (("fused.states", fused.states), ("fused.z", fused.z), ("fused.sizes", fused.sizes)):
        _check_finite(scene, name, arr, ids)
    m = scene.map
    for name in ("lane_segments", "lane_left", "lane_right", "polygons"):
        _check_finite(scene, f"map.{name}", getattr(m, name))
    use_infra = cfg.use_infra_nodes or cfg.agent_view is AgentView.INFRASTRUCTURE
    if use_infra:
        inf = scene.infrastructure
        for name, arr in (("states", inf.states), ("z", inf.z), ("sizes", inf.sizes)):
            _check_finite(scene, f"infrastructure.{name}", arr, inf.ids)

    targets = np.asarray(scene.target_indices if targets is None else targets, np.int64)
    a = fused.num_agents
    if targets.size and (targets.min() < 0 or targets.max() >= a):
        raise ShapeError(f"scene {scene.scene_id}: target indices {targets.tolist()} outside [0, {a})")
    present = fused.valid.any(1)
    if targets.size and not present[targets].all():
        bad = targets[~present[targets]]
        raise ShapeError(f"scene {scene.scene_id}: agent id {str(ids[bad[0]])!r} is to be predicted but its "
                         f"fused history has no valid step (fused.valid all False); expected >= 1 valid step")

    # --- agents: the view's history, frame at its last valid pose (fused pose as a fallback)
    states, z, sizes, valid, onehot = _agent_view(scene, cfg.agent_view)
    observed = valid.any(1)
    v_pose, v_z = _pose_at(states, z, _last_valid(valid))
    f_pose, f_z = _pose_at(fused.states, fused.z, _last_valid(fused.valid))
    ego_xy = fused.states[scene.ego_index, _last_valid(fused.valid[[scene.ego_index]])[0], :2]
    pose = np.where(observed[:, None], v_pose, np.where(present[:, None], f_pose, np.r_[ego_xy, 0.0]))
    z_ref = np.where(observed, v_z, f_z)
    has_frame = observed | present
    x_agent = _track_features(states, z, sizes, valid, onehot, pose, z_ref)
    lv = _last_valid(np.where(observed[:, None], valid, fused.valid))
    src_states = np.where(observed[:, None, None], states, fused.states)
    speed = np.hypot(src_states[np.arange(a), lv, AgentState.VX], src_states[np.arange(a), lv, AgentState.VY])
    gate = _gate_radius(fused.types, speed, g)
    xy_a = pose[:, :2]

    # --- raw infrastructure nodes
    if cfg.use_infra_nodes:
        inf = scene.infrastructure
        i_valid = inf.valid
        i_obs = i_valid.any(1)
        i_pose, i_z = _pose_at(inf.states, inf.z, _last_valid(i_valid))
        i_onehot = np.zeros(i_valid.shape + (3,), np.float32)
        i_onehot[..., 1] = i_valid
        x_infra = _track_features(inf.states, inf.z, inf.sizes, i_valid, i_onehot, i_pose, i_z)
    else:
        x_infra, i_pose, i_obs = np.zeros((0, t_steps, AGENT_FEATURES), np.float32), np.zeros((0, 3)), np.zeros(0, bool)

    # --- lanes and polygons in their own frames, the lane graph (map-only: once per map content)
    mp = _map_part(m, g.max_in_edges)
    x_lane, attr_lane, l_pose, x_poly, p_pose = mp.x_lane, mp.attr_lane, mp.pose_lane, mp.x_polygon, mp.pose_polygon

    # --- traffic lights, attached to every segment of the lane they control
    tl = scene.traffic_lights
    s = tl.num_signals
    x_light = np.zeros((s, t_steps, LIGHT_FEATURES), np.float32)
    if s:
        colors = np.asarray(tl.colors, np.int64)
        x_light[..., :len(LightColor)] = np.eye(len(LightColor), dtype=np.float32)[colors]
        known = np.isfinite(tl.remaining)
        x_light[..., LightFeature.REMAINING] = np.where(known, tl.remaining, 0.0) / g.remaining_scale
        x_light[..., LightFeature.REMAINING_KNOWN] = known
    pairs = np.nonzero(tl.lane_ids[:, None] == m.lane_ids[None, :]) if s and m.num_lanes else (np.zeros(0, int),) * 2
    light2lane = np.stack(pairs).astype(np.int64) if s and m.num_lanes else np.zeros((2, 0), np.int64)

    # --- others' future nodes
    x_fut, f_pose, f_rows, f_start, f_path = (_others_future_nodes(scene, others, targets, pose, has_frame, cfg)
                                               if cfg.use_others_future else
                                               _others_future_nodes(scene, None, targets, pose, has_frame, cfg))

    # --- edges
    k = g.max_in_edges
    edges = {}
    dst_ok = has_frame[:, None]

    def agent_edges(dist, src_ok, src_pose, extra=0.0):
        allowed = dst_ok & src_ok[None, :] & (dist <= gate[:, None] + extra)
        idx, mask = _topk(dist, allowed, k)
        r = _relative(src_pose[idx], pose) if idx.shape[1] else np.zeros(idx.shape + (REL_FEATURES,), np.float32)
        return idx, mask, r * mask[..., None], None

    d_aa = np.hypot(xy_a[:, None, 0] - xy_a[None, :, 0], xy_a[:, None, 1] - xy_a[None, :, 1])
    np.fill_diagonal(d_aa, np.inf)  # no self edges: the residual path carries the node's own state
    edges["agent2agent"] = agent_edges(d_aa, observed, pose)
    d_ia = np.hypot(xy_a[:, None, 0] - i_pose[None, :, 0], xy_a[:, None, 1] - i_pose[None, :, 1])
    edges["infra2agent"] = agent_edges(d_ia, i_obs, i_pose)
    d_la = _segment_distance(xy_a, m.lane_segments)
    edges["lane2agent"] = agent_edges(d_la, np.ones(m.num_lanes, bool), l_pose, g.lane_gate)
    if m.num_polygons:
        d_pa = _segment_distance(xy_a, mp.ring)
        inside = _inside_polygons(xy_a, m.polygons) & mp.closed[None, :]
        d_pa = np.where(inside, 0.0, d_pa)
    else:
        d_pa = np.zeros((a, 0))
    edges["polygon2agent"] = agent_edges(d_pa, np.ones(m.num_polygons, bool), p_pose, g.lane_gate)
    d_fa = _path_distance(xy_a, f_start, f_path)
    edges["future2agent"] = agent_edges(d_fa, np.ones(len(f_rows), bool), f_pose)

    edges["lane2lane"] = mp.lane2lane
    if cfg.use_agent2lane:
        allowed = observed[None, :] & (d_la.T <= gate[None, :] + g.lane_gate)
        idx, mask = _topk(d_la.T, allowed, k)
        r = _relative(pose[idx], l_pose) if idx.shape[1] else np.zeros(idx.shape + (REL_FEATURES,), np.float32)
        edges["agent2lane"] = (idx, mask, r * mask[..., None], None)

    return _ScenePart(
        scene_id=scene.scene_id, t0=scene.timestamp, x_agent=x_agent, pose_agent=pose, type_agent=fused.types,
        observed_agent=observed, present_agent=has_frame, gate_agent=gate, ego=int(scene.ego_index),
        x_infra=x_infra, pose_infra=i_pose,
        x_lane=x_lane, attr_lane=attr_lane, pose_lane=l_pose, x_polygon=x_poly, type_polygon=m.polygon_type,
        pose_polygon=p_pose, x_light=x_light, light2lane=light2lane, x_future=x_fut, pose_future=f_pose,
        agent_future=f_rows, edges=edges, targets=targets)


# ------------------------------------------------------------------------ collate
_EDGE_SOURCES = {"agent2agent": "agent", "infra2agent": "infra", "lane2agent": "lane", "polygon2agent": "polygon",
                 "future2agent": "future", "lane2lane": "lane", "agent2lane": "agent"}


def _collate_edges(parts: list[_ScenePart], name: str, offsets: dict[str, np.ndarray]) -> EdgeSet:
    src_type = _EDGE_SOURCES[name]
    width = max(p.edges[name][0].shape[1] for p in parts)
    n_dst = sum(p.edges[name][0].shape[0] for p in parts)
    has_kind = parts[0].edges[name][3] is not None
    src = np.zeros((n_dst, width), np.int64)
    mask = np.zeros((n_dst, width), bool)
    r = np.zeros((n_dst, width, REL_FEATURES), np.float32)
    kind = np.zeros((n_dst, width), np.int64) if has_kind else None
    row = 0
    for b, p in enumerate(parts):
        idx, msk, rel, knd = p.edges[name]
        n, m = idx.shape
        src[row:row + n, :m] = np.where(msk, idx + offsets[src_type][b], 0)
        mask[row:row + n, :m] = msk
        r[row:row + n, :m] = rel
        if has_kind:
            kind[row:row + n, :m] = knd
        row += n
    return EdgeSet(torch.from_numpy(src), torch.from_numpy(mask)[None], torch.from_numpy(r)[None],
                   None if kind is None else torch.from_numpy(kind))


def _cat(parts, name, dtype=None) -> torch.Tensor:
    arr = np.concatenate([getattr(p, name) for p in parts])
    return torch.from_numpy(arr if dtype is None else arr.astype(dtype))


def _batch_index(parts, name) -> torch.Tensor:
    return torch.from_numpy(np.concatenate([np.full(len(getattr(p, name)), b, np.int64) for b, p in enumerate(parts)]))


def _collate(parts: list[_ScenePart], cfg: CoMTPConfig) -> GraphBatch:
    counts = {t: np.array([len(getattr(p, f"x_{t}")) for p in parts]) for t in
              ("agent", "infra", "lane", "polygon", "future")}
    offsets = {t: np.concatenate([[0], np.cumsum(c)[:-1]]).astype(np.int64) for t, c in counts.items()}
    a_off, l_off = offsets["agent"], offsets["lane"]
    light_off = np.concatenate([[0], np.cumsum([len(p.x_light) for p in parts])[:-1]]).astype(np.int64)
    light2lane = np.concatenate([p.light2lane + np.array([[light_off[b]], [l_off[b]]]) for b, p in enumerate(parts)],
                                axis=1)
    edges = {name: _collate_edges(parts, name, offsets) for name in AGENT_RELATIONS + ("lane2lane",)}
    edges["agent2lane"] = _collate_edges(parts, "agent2lane", offsets) if cfg.use_agent2lane else None
    f64 = torch.float64
    return GraphBatch(
        x_agent=_cat(parts, "x_agent"), pose_agent=_cat(parts, "pose_agent").to(f64),
        batch_agent=_batch_index(parts, "x_agent"), type_agent=_cat(parts, "type_agent", np.int64),
        observed_agent=_cat(parts, "observed_agent"), present_agent=_cat(parts, "present_agent"),
        gate_agent=_cat(parts, "gate_agent", np.float32),
        row_agent=torch.from_numpy(np.concatenate([np.arange(len(p.x_agent)) for p in parts]).astype(np.int64)),
        ego_agent=torch.from_numpy(np.array([p.ego for p in parts], np.int64) + a_off),
        x_infra=_cat(parts, "x_infra"), pose_infra=_cat(parts, "pose_infra").to(f64),
        batch_infra=_batch_index(parts, "x_infra"),
        x_lane=_cat(parts, "x_lane"), attr_lane=_cat(parts, "attr_lane", np.int64),
        pose_lane=_cat(parts, "pose_lane").to(f64), batch_lane=_batch_index(parts, "x_lane"),
        x_polygon=_cat(parts, "x_polygon"), type_polygon=_cat(parts, "type_polygon", np.int64),
        pose_polygon=_cat(parts, "pose_polygon").to(f64), batch_polygon=_batch_index(parts, "x_polygon"),
        x_light=_cat(parts, "x_light"), light2lane=torch.from_numpy(light2lane.astype(np.int64)),
        x_future=_cat(parts, "x_future"), pose_future=_cat(parts, "pose_future").to(f64),
        batch_future=_batch_index(parts, "x_future"),
        agent_future=torch.from_numpy(np.concatenate([p.agent_future + a_off[b] for b, p in enumerate(parts)])
                                      .astype(np.int64)),
        **edges,
        target_agent=torch.from_numpy(np.concatenate([p.targets + a_off[b] for b, p in enumerate(parts)])
                                      .astype(np.int64)),
        target_scene=torch.from_numpy(np.concatenate([np.full(len(p.targets), b) for b, p in enumerate(parts)])
                                      .astype(np.int64)),
        scene_ids=tuple(p.scene_id for p in parts),
        t0=torch.tensor([p.t0 for p in parts], dtype=f64),
    )


# ------------------------------------------------------------------------ public API
def _plan_array(plan, future_steps: int, where: str) -> np.ndarray | None:
    if plan is None:
        return None
    states = plan.states if isinstance(plan, Trajectory) else np.asarray(plan, np.float64)
    if states.ndim == 2:
        states = states[None]
    if states.ndim != 3 or states.shape[1] != future_steps or states.shape[2] < PlanState.SPEED + 1:
        raise ShapeError(f"{where} must be [C,{future_steps},k>={PlanState.SPEED + 1}] (PlanState columns), "
                         f"got shape {states.shape}")
    if not np.isfinite(states).all():
        first = tuple(int(i) for i in np.argwhere(~np.isfinite(states))[0])
        raise ShapeError(f"{where} has non-finite values (first at index {first}); expected finite numbers")
    return states


def attach_plans(graph: GraphBatch, ego_plans: Sequence[np.ndarray | Trajectory | None] | None,
                 config: CoMTPConfig) -> GraphBatch:
    """Add the candidate part (``PlanInputs``) to a graph; the rest of ``graph`` is reused as is.

    Args:
        graph:     a ``GraphBatch`` of B scenes (from ``build_graph``).
        ego_plans: per scene a plan array [C_b,F,k] (``PlanState`` columns, global frame), a
                   [F,k] single plan, a ``Trajectory``, or None. C = max C_b; missing candidates
                   are absent (no plan edge).
    Returns:
        ``dataclasses.replace(graph, plan=PlanInputs(...))``; ``plan`` is None when no scene
        has a plan.
    """
    b_count, f = graph.num_scenes, config.future_steps
    if ego_plans is None:
        return dataclasses.replace(graph, plan=None)
    if len(ego_plans) != b_count:
        raise ShapeError(f"expected {b_count} ego_plans entries (one per scene), received {len(ego_plans)}")
    plans = [_plan_array(p, f, f"ego_plans[{b}] (scene {graph.scene_ids[b]})") for b, p in enumerate(ego_plans)]
    c = max((0 if p is None else p.shape[0]) for p in plans)
    if c == 0:
        return dataclasses.replace(graph, plan=None)
    pose_agent = graph.pose_agent.numpy()
    batch = graph.batch_agent.numpy()
    gate = graph.gate_agent.numpy().astype(np.float64)
    has_frame = graph.present_agent.numpy()
    ego = graph.ego_agent.numpy()
    x_plan = np.zeros((c, b_count, f, FUTURE_FEATURES), np.float32)
    present = np.zeros((c, b_count), bool)
    n_a = pose_agent.shape[0]
    mask = np.zeros((c, n_a), bool)
    rel = np.zeros((c, n_a, REL_FEATURES), np.float32)
    for b, p in enumerate(plans):
        if p is None:
            continue
        cb = p.shape[0]
        ep = pose_agent[ego[b]]
        loc = to_local(p[..., :2], ep[:2], ep[2])  # [cb,F,2]
        rel_h = p[..., PlanState.HEADING] - ep[2]
        speed = p[..., PlanState.SPEED]
        feat = np.stack([loc[..., 0], loc[..., 1], speed * np.cos(rel_h), speed * np.sin(rel_h),
                         np.cos(rel_h), np.sin(rel_h), np.ones_like(speed)], -1)
        x_plan[:cb, b] = feat
        present[:cb, b] = True
        rows = np.flatnonzero(batch == b)
        d = _segment_distance(pose_agent[rows, :2] - ep[:2],
                                   np.concatenate([np.zeros((cb, 1, 2)), p[..., :2] - ep[:2]], 1))  # [A,cb]
        mask[:cb, rows] = (d <= gate[rows, None]).T & has_frame[rows][None]
        rel[:cb, rows] = _relative(np.broadcast_to(ep, (len(rows), 1, 3)), pose_agent[rows])[None, :, 0]
    edge = EdgeSet(src=graph.batch_agent[:, None].clone(), mask=torch.from_numpy(mask)[..., None],
                   r=torch.from_numpy(rel)[:, :, None] * torch.from_numpy(mask)[..., None, None])
    return dataclasses.replace(graph, plan=PlanInputs(torch.from_numpy(x_plan), torch.from_numpy(present), edge))


def build_graph(scenes: Sequence[Scene], ego_plans: Sequence[np.ndarray | Trajectory | None] | None = None,
                config: CoMTPConfig = CoMTPConfig(), others_future: Sequence[OthersFuture | Prediction | None] | None
                = None, targets: Sequence[np.ndarray | None] | None = None) -> GraphBatch:
    """B scenes (and their candidate plans) -> one ``GraphBatch``.

    Args:
        scenes:        B scenes (global frame, ``TimeConfig`` history grid).
        ego_plans:     per scene [C_b,F,k] candidate plans (``PlanState``), or None; ignored
                       unless ``config.use_ego_plan``.
        config:        decides the node/edge types present (variant) and the gate.
        others_future: per scene an ``OthersFuture`` (or a bare ``Prediction``, treated as
                       ground truth: targets dropped), or None; ignored unless
                       ``config.use_others_future``.
        targets:       per scene the fused rows to predict; default ``scene.target_indices``
                       (the predictor passes ``predicted_agents(scene)``).
    Returns:
        ``GraphBatch`` (CPU tensors). Node order within a scene follows its fused tracks.

    Example::

        graph = build_graph([s.scene for s in samples], [s.ego_plan for s in samples], cfg,
                            [ground_truth_future(s.scene, 0.2) for s in samples])
        out = model(graph); loss = comtp_loss(out, build_targets([s.scene for s in samples], graph), cfg)
    """
    scenes = list(scenes)
    if not scenes:
        raise ShapeError("build_graph needs at least one scene, received 0")
    b = len(scenes)
    for name, seq in (("ego_plans", ego_plans), ("others_future", others_future), ("targets", targets)):
        if seq is not None and len(seq) != b:
            raise ShapeError(f"expected {b} {name} entries (one per scene), received {len(seq)}")
    parts = [_scene_part(s, config, None if others_future is None else others_future[i],
                         None if targets is None else targets[i]) for i, s in enumerate(scenes)]
    graph = _collate(parts, config)
    if config.use_ego_plan and ego_plans is not None:
        graph = attach_plans(graph, ego_plans, config)
    return graph


def build_targets(scenes: Sequence[Scene], graph: GraphBatch) -> TargetBatch:
    """Ground-truth futures of ``graph``'s targets in each target's agent frame.

    Raises ShapeError when a scene has no ``future`` (e.g. the test_obs split).
    """
    rows_per_scene = graph.row_agent[graph.target_agent].numpy()
    scene_of = graph.target_scene.numpy()
    pose = graph.pose_agent[graph.target_agent].numpy()
    futures, valids = [], []
    for b, scene in enumerate(scenes):
        if scene.future is None:
            raise ShapeError(f"scene {scene.scene_id}: no ground-truth future (future is None); cannot build targets")
        rows = rows_per_scene[scene_of == b]
        futures.append(scene.future[rows])
        valids.append(scene.future_valid[rows])
    xy = np.concatenate(futures) if futures else np.zeros((0, 0, 2))
    valid = np.concatenate(valids) if valids else np.zeros((0, 0), bool)
    if xy.size and not np.isfinite(xy[valid]).all():
        raise ShapeError("scene future has non-finite values at valid steps")
    local = to_local(xy, pose[:, None, :2], pose[:, None, 2]) if xy.size else xy
    local = np.where(valid[..., None], local, 0.0)
    return TargetBatch(torch.from_numpy(local.astype(np.float32)), torch.from_numpy(valid.astype(bool)))
