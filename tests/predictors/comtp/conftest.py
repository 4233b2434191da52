"""Fixtures of the Co-MTP tests: fixture samples (tests/fixtures/tfd_mini), synthetic scenes, plans."""
from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from coplan.types import AgentTracks, AgentType, MapData, Provenance, Scene, Tag, TrafficLights
from predictors.comtp import CoMTPConfig

T, F, DT, W = 16, 25, 0.2, 21


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    np.random.seed(0)


@pytest.fixture(scope="session")
def samples(fixture_samples):
    """The 80 fixture samples (tests/conftest.py), under this package's name."""
    return fixture_samples


@pytest.fixture
def tiny_config():
    """The small preset, narrowed further so shape/gradient tests stay fast."""
    return CoMTPConfig.small(hidden=32, num_heads=4, refine_channels=16)


def straight_lane(start, heading, length=20.0):
    """A [W,2] straight centreline of ``length`` m from ``start`` along ``heading``."""
    s = np.linspace(0.0, length, W)
    return np.asarray(start, float) + s[:, None] * np.array([np.cos(heading), np.sin(heading)])


def make_tracks(xy, heading, speed, types=None, valid=None, ids=None, t0=1000.0) -> AgentTracks:
    """Constant-velocity tracks whose current (last) step is at ``xy`` [A,2] with ``heading`` [A], ``speed`` [A]."""
    xy, heading, speed = np.asarray(xy, float).reshape(-1, 2), np.asarray(heading, float), np.asarray(speed, float)
    a = xy.shape[0]
    back = (np.arange(T) - (T - 1)) * DT  # [T] <= 0
    d = np.stack([np.cos(heading), np.sin(heading)], -1)  # [A,2]
    pos = xy[:, None] + back[None, :, None] * (speed[:, None, None] * d[:, None])
    states = np.concatenate([pos, np.broadcast_to(heading[:, None, None], (a, T, 1)),
                             np.broadcast_to((speed[:, None] * d)[:, None], (a, T, 2))], -1)
    valid = np.ones((a, T), bool) if valid is None else np.asarray(valid, bool)
    states = np.where(valid[..., None], states, 0.0)
    types = np.zeros(a, np.int8) if types is None else np.asarray(types, np.int8)
    return AgentTracks(ids=np.array(ids if ids is not None else [f"a{i}" for i in range(a)]), types=types,
                       sub_types=np.where(types == AgentType.PEDESTRIAN, 4, 0).astype(np.int8),
                       tags=np.full(a, Tag.OTHERS, np.int8), sizes=np.tile([4.5, 1.9, 1.5], (a, 1)), states=states,
                       z=np.zeros((a, T)), valid=valid, timestamps=t0 + DT * np.arange(T))


def make_map(lanes=(), polygons=(), polygon_types=(), lane_edges=(), lane_edge_types=()) -> MapData:
    """MapData from straight lanes [W,2] (boundaries +-1.75 m) and polygons [W,2]."""
    if not len(lanes) and not len(polygons):
        return MapData.empty(W)
    lanes = np.asarray(lanes, float).reshape(-1, W, 2)
    n = lanes.shape[0]
    tangent = np.gradient(lanes, axis=1)
    normal = np.stack([-tangent[..., 1], tangent[..., 0]], -1)
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-9)
    polys = np.asarray(polygons, float).reshape(-1, W, 2)
    return MapData(lane_segments=lanes, lane_left=lanes + 1.75 * normal, lane_right=lanes - 1.75 * normal,
                   lane_ids=np.array([f"l{i}" for i in range(n)], dtype="<U8"), lane_piece=np.zeros(n, np.int32),
                   lane_type=np.zeros(n, np.int8), turn_direction=np.zeros(n, np.int8),
                   is_intersection=np.zeros(n, bool), has_traffic_control=np.zeros(n, bool),
                   lane_edges=np.asarray(lane_edges, np.int32).reshape(-1, 2),
                   lane_edge_type=np.asarray(lane_edge_types, np.int8).reshape(-1),
                   polygons=polys, polygon_type=np.asarray(polygon_types, np.int8).reshape(-1),
                   polygon_ids=np.array([f"p{i}" for i in range(polys.shape[0])], dtype="<U8"))


def make_scene(xy, heading, speed, *, ego_index=-1, targets=(0,), types=None, valid=None, map_data=None,
               infrastructure: AgentTracks | None = None, infra_partner=None, future=True) -> Scene:
    """A validated synthetic scene: constant-velocity agents, optional map and infrastructure tracks."""
    fused = make_tracks(xy, heading, speed, types, valid)
    a = fused.num_agents
    ego = ego_index % a
    tags = np.full(a, Tag.OTHERS, np.int8)
    tags[ego] = Tag.AV
    tags[list(targets)] = Tag.TARGET_AGENT
    fused = dataclasses.replace(fused, tags=tags)
    infra = infrastructure if infrastructure is not None else AgentTracks.empty(fused.timestamps)
    partner = np.full(a, -1, np.int32) if infra_partner is None else np.asarray(infra_partner, np.int32)
    prov = np.where(fused.valid, Provenance.VEHICLE, Provenance.NONE).astype(np.int8)
    fut = fut_valid = None
    if future:
        h = np.asarray(heading, float)
        v = np.asarray(speed, float)[:, None] * np.stack([np.cos(h), np.sin(h)], -1)
        fut = np.asarray(xy, float)[:, None] + (np.arange(1, F + 1) * DT)[None, :, None] * v[:, None]
        fut_valid = np.ones((a, F), bool)
    scene = Scene(scene_id="synthetic@0", city="test", vehicle=fused, infrastructure=infra, fused=fused,
                  provenance=prov, infra_partner=partner, ego_index=ego, map=map_data or MapData.empty(W),
                  traffic_lights=TrafficLights.empty(T), target_indices=np.asarray(targets, np.int32),
                  future=fut, future_valid=fut_valid, dt=DT)
    return scene.validate()


def crowd(samples, count: int = 30) -> Scene:
    """A ~``count``-agent scene: the first fixture sample plus agents of the other fragments (same map)."""
    base = samples[0].scene
    extra = [s.scene for s in samples[20::20]]
    parts = []
    need = count - base.fused.num_agents
    for k, sc in enumerate(extra):
        rows = np.array([i for i in range(sc.fused.num_agents) if i != sc.ego_index])[:max(need, 0)]
        need -= len(rows)
        if len(rows):
            parts.append((k, sc, rows))
    fused = base.fused
    ego_row = base.ego_index
    others = np.array([i for i in range(fused.num_agents) if i != ego_row])

    def cat(field, tracks_list):
        return np.concatenate([getattr(t, field) for t in tracks_list])

    pieces = [fused.select(others)] + [dataclasses.replace(
        sc.fused.select(rows), ids=np.array([f"x{k}_{i}" for i in sc.fused.ids[rows]]),
        tags=np.full(len(rows), Tag.OTHERS, np.int8), timestamps=fused.timestamps) for k, sc, rows in parts]
    pieces.append(fused.select(np.array([ego_row])))
    merged = AgentTracks(ids=cat("ids", pieces), types=cat("types", pieces), sub_types=cat("sub_types", pieces),
                         tags=cat("tags", pieces), sizes=cat("sizes", pieces), states=cat("states", pieces),
                         z=cat("z", pieces), valid=cat("valid", pieces), timestamps=fused.timestamps)
    prov = np.concatenate([base.provenance[others]] + [sc.provenance[rows] for _, sc, rows in parts]
                          + [base.provenance[[ego_row]]])
    partner = np.concatenate([base.infra_partner[others]] + [np.full(len(rows), -1, np.int32) for _, _, rows in parts]
                             + [base.infra_partner[[ego_row]]]).astype(np.int32)
    fut = np.concatenate([base.future[others]] + [sc.future[rows] for _, sc, rows in parts] + [base.future[[ego_row]]])
    fv = np.concatenate([base.future_valid[others]] + [sc.future_valid[rows] for _, sc, rows in parts]
                        + [base.future_valid[[ego_row]]])
    # base targets keep their rows (the ego was last and others keep their order)
    return dataclasses.replace(base, vehicle=merged, fused=merged, provenance=prov, infra_partner=partner,
                               ego_index=merged.num_agents - 1, future=fut, future_valid=fv).validate()


def plans_for(sample, count: int) -> np.ndarray:
    """``count`` candidate plans [C,F,6]: the sample's quintic plan with its progress scaled 0.2x .. 1.2x."""
    p = sample.ego_plan.states
    ego = sample.scene.ego_state[:2]
    scale = np.linspace(0.2, 1.2, count)
    out = np.repeat(p[None], count, 0).copy()
    out[:, :, :2] = ego + scale[:, None, None] * (p[None, :, :2] - ego)
    out[:, :, 3] *= scale[:, None]
    return out


@pytest.fixture(scope="session")
def crowded_scene(samples):
    return crowd(samples, 30)


@pytest.fixture
def grid_scene():
    """49 vehicles on a 7 x 7 grid 4 m apart, all within each other's gate: tests the 32-edge cap."""
    g = np.stack(np.meshgrid(np.arange(7) * 4.0, np.arange(7) * 4.0), -1).reshape(-1, 2)
    lanes = [straight_lane((-5.0, y), 0.0, 40.0) for y in np.arange(7) * 4.0]
    return make_scene(g, np.zeros(49), np.full(49, 2.0), targets=(0, 24), map_data=make_map(lanes))


@pytest.fixture(scope="session")
def synth():
    """Scene builders for tests: ``synth.make_scene``, ``make_tracks``, ``make_map``, ``straight_lane``,
    ``plans_for``, ``crowd``."""
    return SimpleNamespace(make_scene=make_scene, make_tracks=make_tracks, make_map=make_map,
                           straight_lane=straight_lane, plans_for=plans_for, crowd=crowd, T=T, F=F, W=W, DT=DT)
