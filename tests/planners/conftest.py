"""Synthetic roads for the safety-layer and planner tests: a straight two-lane road along +x with an
optional crossing road, agents with scripted histories, and a scene builder (``roads`` fixture).

Geometry (metres): the ego's lane runs along y = 0 in +x from x = -60 to x = 240 in 20 m segments
(successor edges between them), the oncoming lane along y = 3.5 in -x. With ``crossing=True`` a
road crosses at x = ``CROSS_X``: a northbound lane at x = CROSS_X + 1.75 (from y = -100), a
southbound lane at x = CROSS_X - 1.75, and a 14 m x 14 m junction polygon around (CROSS_X, 1.75).
"""
from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from coplan.types import (AgentTracks, AgentType, LaneRelation, MapData, PolygonType, Provenance, Scene, Tag,
                          TrafficLights)

T, F, DT, W = 16, 25, 0.2, 21
CROSS_X = 60.0
T0 = 1000.0


def _chain(start, direction, count, length=20.0):
    """``count`` consecutive straight [W,2] segments of ``length`` m from ``start`` along ``direction``."""
    u = np.asarray(direction, float) / np.linalg.norm(direction)
    s = np.linspace(0.0, length, W)
    return [np.asarray(start, float) + (k * length + s)[:, None] * u for k in range(count)]


def road_map(crossing: bool = False) -> MapData:
    lanes, chains = [], []
    for start, direction, count in [((-60.0, 0.0), (1.0, 0.0), 15), ((240.0, 3.5), (-1.0, 0.0), 15)] + \
            ([((CROSS_X + 1.75, -100.0), (0.0, 1.0), 10), ((CROSS_X - 1.75, 100.0), (0.0, -1.0), 10)]
             if crossing else []):
        first = len(lanes)
        lanes += _chain(start, direction, count)
        chains.append(range(first, len(lanes)))
    lanes = np.asarray(lanes)
    tangent = np.gradient(lanes, axis=1)
    normal = np.stack([-tangent[..., 1], tangent[..., 0]], -1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    edges, types = [], []
    for chain in chains:
        for a, b in zip(chain[:-1], chain[1:]):
            edges += [(a, b), (b, a)]
            types += [LaneRelation.SUCCESSOR, LaneRelation.PREDECESSOR]
    polys, ptypes = [], []
    if crossing:
        c = np.array([CROSS_X, 1.75])
        box = np.array([[-7.0, -7.0], [7.0, -7.0], [7.0, 7.0], [-7.0, 7.0]])
        outline = np.concatenate([np.linspace(box[i], box[(i + 1) % 4], 6)[:-1] for i in range(4)] + [box[:1]])
        polys.append(c + outline)
        ptypes.append(PolygonType.JUNCTION)
    n = lanes.shape[0]
    return MapData(lane_segments=lanes, lane_left=lanes + 1.75 * normal, lane_right=lanes - 1.75 * normal,
                   lane_ids=np.array([f"l{i}" for i in range(n)]), lane_piece=np.zeros(n, np.int32),
                   lane_type=np.zeros(n, np.int8), turn_direction=np.zeros(n, np.int8),
                   is_intersection=np.zeros(n, bool), has_traffic_control=np.zeros(n, bool),
                   lane_edges=np.asarray(edges, np.int32).reshape(-1, 2),
                   lane_edge_type=np.asarray(types, np.int8),
                   polygons=np.asarray(polys, float).reshape(-1, W, 2), polygon_type=np.asarray(ptypes, np.int8),
                   polygon_ids=np.array([f"p{i}" for i in range(len(polys))], dtype="<U4"))


@dataclasses.dataclass
class Agent:
    """One road user's history on the scene's grid: ``xy`` [T,2], ``heading`` [T], ``speed`` [T]."""

    id: str
    xy: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    size: tuple = (4.6, 1.85, 1.5)
    type: int = AgentType.VEHICLE

    @classmethod
    def constant(cls, id, xy, heading, speed, size=(4.6, 1.85, 1.5), accel=0.0):
        """An agent at ``xy`` now, driving along ``heading`` at ``speed`` now, with ``accel`` [m/s^2] over
        its history (speeds before now are ``speed - accel * dt * k``, never below 0)."""
        back = (np.arange(T) - (T - 1)) * DT  # [T] <= 0
        v = np.maximum(speed + accel * back, 0.0)
        u = np.array([np.cos(heading), np.sin(heading)])
        dist = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT)])
        pos = np.asarray(xy, float) + (dist - dist[-1])[:, None] * u
        return cls(id, pos, np.full(T, float(heading)), v, size)


def make_scene(ego: Agent, others=(), *, map_data: MapData | None = None, crossing: bool = False,
               infrastructure=(), t0: float = T0) -> Scene:
    """A validated scene: the ego (last fused row) and ``others`` seen by the vehicle; ``infrastructure``
    (agents) seen by the roadside unit as well (their fused rows come from both)."""
    agents = list(others) + [ego]
    a = len(agents)
    states = np.zeros((a, T, 5))
    for i, ag in enumerate(agents):
        states[i, :, :2] = ag.xy
        states[i, :, 2] = ag.heading
        states[i, :, 3] = ag.speed * np.cos(ag.heading)
        states[i, :, 4] = ag.speed * np.sin(ag.heading)
    tags = np.full(a, Tag.OTHERS, np.int8)
    tags[-1] = Tag.AV
    if a > 1:
        tags[0] = Tag.TARGET_AGENT
    stamps = t0 + DT * np.arange(T)
    fused = AgentTracks(ids=np.array([ag.id for ag in agents]), types=np.array([ag.type for ag in agents], np.int8),
                        sub_types=np.zeros(a, np.int8), tags=tags, sizes=np.array([ag.size for ag in agents], float),
                        states=states, z=np.tile(np.array([ag.size[2] for ag in agents])[:, None] / 2, (1, T)),
                        valid=np.ones((a, T), bool), timestamps=stamps)
    infra_ids = {ag.id for ag in infrastructure}
    infra_rows = [i for i, ag in enumerate(agents) if ag.id in infra_ids]
    infra = AgentTracks.empty(stamps) if not infra_rows else dataclasses.replace(
        fused.select(np.array(infra_rows)), ids=np.array([f"2{i:05d}" for i in range(len(infra_rows))]),
        tags=np.full(len(infra_rows), Tag.OTHERS, np.int8))
    partner = np.full(a, -1, np.int32)
    prov = np.full((a, T), Provenance.VEHICLE, np.int8)
    for k, i in enumerate(infra_rows):
        partner[i] = k
        prov[i] = Provenance.BOTH
    scene = Scene(scene_id="road@0", city="test", vehicle=fused, infrastructure=infra, fused=fused,
                  provenance=prov, infra_partner=partner, ego_index=a - 1,
                  map=map_data if map_data is not None else road_map(crossing),
                  traffic_lights=TrafficLights.empty(T), target_indices=np.array([0] if a > 1 else [], np.int32),
                  dt=DT)
    return scene.validate()


@pytest.fixture(scope="session")
def roads():
    """Builders: ``roads.road_map(crossing)``, ``roads.Agent``, ``roads.make_scene``; constants T, F, DT, CROSS_X."""
    return SimpleNamespace(road_map=road_map, Agent=Agent, make_scene=make_scene, rollout=rollout, T=T, F=F, DT=DT,
                           CROSS_X=CROSS_X, T0=T0)


def rollout(plan_fn, ego: Agent, others: list, motion, seconds: float, *, every: int = 2, **scene_kw):
    """Drive the ego with its own plans: every ``every`` steps (0.4 s) ``plan_fn(scene, previous)`` returns
    a ``PlanResult`` whose trajectory the ego follows exactly until the next plan; ``motion(agent_index,
    t) -> (xy [2], heading, speed)`` scripts the others at time t [s] after the start.

    Returns (ego states [N,3] x, y, speed on the 0.2 s grid after the start, the others' xy [A,N,2],
    the results)."""
    hist = {"ego": [ego.xy.copy(), ego.heading.copy(), ego.speed.copy()]}
    for i, ag in enumerate(others):
        hist[i] = [ag.xy.copy(), ag.heading.copy(), ag.speed.copy()]
    steps = int(round(seconds / DT))
    ego_out, other_out, results, previous = [], [[] for _ in others], [], None
    for k in range(0, steps, every):
        def agent(key, base):
            xy, h, v = (np.asarray(x)[-T:] for x in hist[key])
            return dataclasses.replace(base, xy=xy, heading=h, speed=v)

        scene = make_scene(agent("ego", ego), [agent(i, ag) for i, ag in enumerate(others)],
                           t0=T0 + k * DT, **scene_kw)
        result = plan_fn(scene, previous)
        results.append(result)
        previous = result
        traj = result.trajectory.states
        for j in range(every):
            row = traj[j]
            hist["ego"] = [np.concatenate([hist["ego"][0], row[None, :2]]),
                           np.append(hist["ego"][1], row[2]), np.append(hist["ego"][2], max(row[3], 0.0))]
            ego_out.append([row[0], row[1], row[3]])
            t = (k + j + 1) * DT
            for i in range(len(others)):
                xy, h, v = motion(i, t)
                hist[i] = [np.concatenate([hist[i][0], np.asarray(xy, float)[None]]), np.append(hist[i][1], h),
                           np.append(hist[i][2], v)]
                other_out[i].append(np.asarray(xy, float))
    return np.asarray(ego_out), np.asarray(other_out), results
