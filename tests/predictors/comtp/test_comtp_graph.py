"""Graph builder: node features, edge selection (cap, gate, distances), Γ, leaks, plans, bad input."""
import dataclasses

import numpy as np
import pytest
import torch

from coplan.errors import ShapeError
from coplan.geometry import point_segment_distance, points_in_polygon, to_local
from coplan.types import PolygonType, Prediction, Provenance
from predictors.comtp import (AgentFeature, CoMTPConfig, FutureFeature, FutureSource, OthersFuture, RelPose,
                              attach_plans, build_graph, build_targets, ground_truth_future)
from predictors.comtp.graph import AGENT_RELATIONS, _inside_polygons, _segment_distance


def full_config(**kw):
    return CoMTPConfig.variant("full", use_agent2lane=True, **kw)


# ------------------------------------------------------------------ shapes and batching
@pytest.mark.parametrize("batch", [1, 3])
def test_graph_shapes_and_batching(samples, batch):
    picked = samples[::17][:batch]
    scenes = [s.scene for s in picked]
    cfg = full_config()
    g = build_graph(scenes, [s.ego_plan for s in picked], cfg, [ground_truth_future(s) for s in scenes])
    t, f, w = cfg.history_steps, cfg.future_steps, scenes[0].map.lane_segments.shape[1]
    n_a = sum(s.fused.num_agents for s in scenes)
    assert g.num_scenes == batch and g.x_agent.shape == (n_a, t, len(AgentFeature))
    assert g.x_infra.shape == (sum(s.infrastructure.num_agents for s in scenes), t, len(AgentFeature))
    assert g.x_lane.shape == (sum(s.map.num_lanes for s in scenes), w, 6)
    assert g.x_polygon.shape == (sum(s.map.num_polygons for s in scenes), w, 2)
    assert g.x_light.shape == (sum(s.traffic_lights.num_signals for s in scenes), t, 6)
    assert g.x_future.shape[1:] == (f, len(FutureFeature)) and g.x_future.shape[0] > 0
    assert g.plan.x_plan.shape == (1, batch, f, len(FutureFeature))
    assert g.target_agent.shape == (sum(len(s.target_indices) for s in scenes),)
    assert torch.equal(g.batch_agent[g.ego_agent], torch.arange(batch))
    sources = {"agent2agent": g.batch_agent, "infra2agent": g.batch_infra, "lane2agent": g.batch_lane,
               "polygon2agent": g.batch_polygon, "future2agent": g.batch_future}
    for name in AGENT_RELATIONS:
        e = getattr(g, name)
        assert e.src.shape == (n_a, e.width) and e.mask.shape == (1, n_a, e.width) and e.r.shape[-1] == 4
        assert e.width <= cfg.graph.max_in_edges
        dst, slot = torch.nonzero(e.mask[0], as_tuple=True)
        assert torch.equal(sources[name][e.src[dst, slot]], g.batch_agent[dst]), f"{name} crosses scenes"
        assert (e.r[0][~e.mask[0]] == 0).all()
    for name, batch_idx in (("lane2lane", g.batch_lane), ("agent2lane", g.batch_lane)):
        e = getattr(g, name)
        dst, slot = torch.nonzero(e.mask[0], as_tuple=True)
        src_batch = g.batch_lane if name == "lane2lane" else g.batch_agent
        assert torch.equal(src_batch[e.src[dst, slot]], batch_idx[dst])
    assert g.lane2lane.kind is not None and g.lane2lane.num_edges > 0 and g.agent2lane.num_edges > 0


def test_graph_batch_equals_single_scene_graphs(samples):
    scenes = [samples[0].scene, samples[40].scene]
    cfg = full_config()
    both = build_graph(scenes, None, cfg)
    one = build_graph(scenes[1:], None, cfg)
    rows = both.batch_agent == 1
    assert torch.equal(both.x_agent[rows], one.x_agent)
    e_both, e_one = both.lane2agent, one.lane2agent
    m = e_one.width
    assert torch.equal(e_both.mask[0, rows, :m], e_one.mask[0]) and not e_both.mask[0, rows, m:].any()
    offset = int((both.batch_lane == 0).sum())
    assert torch.equal((e_both.src[rows, :m] - offset) * e_one.mask[0], e_one.src * e_one.mask[0])


def test_map_part_is_built_once_per_map_content_and_never_shared_wrongly(samples):
    """The map-only arrays are cached by the map's content: a replan on the same map reuses them (read-only),
    the same map in a new object hits the cache, and a changed map gets its own arrays."""
    from predictors.comtp import graph as graph_module

    scene = samples[5].scene
    cfg = full_config()
    graph_module._MAP_PARTS.clear()
    first = build_graph([scene], None, cfg)
    assert len(graph_module._MAP_PARTS) == 1
    part = next(iter(graph_module._MAP_PARTS.values()))
    assert not part.x_lane.flags.writeable
    copied = dataclasses.replace(scene, map=dataclasses.replace(
        scene.map, lane_segments=scene.map.lane_segments.copy()))
    again = build_graph([copied], None, cfg)
    assert len(graph_module._MAP_PARTS) == 1
    assert torch.equal(first.x_lane, again.x_lane) and torch.equal(first.x_polygon, again.x_polygon)
    moved = scene.map.lane_segments.copy()
    moved[0] += 0.5  # one lane shifted by 0.5 m
    changed = build_graph([dataclasses.replace(scene, map=dataclasses.replace(scene.map, lane_segments=moved))],
                          None, cfg)
    assert len(graph_module._MAP_PARTS) == 2
    assert not torch.equal(changed.x_lane, first.x_lane)


def test_history_features_in_agent_frame(synth):
    scene = synth.make_scene([[10.0, 0.0], [10.0, 5.0]], [np.pi / 2, 0.0], [2.0, 1.0], ego_index=1, targets=(0,))
    g = build_graph([scene], None, CoMTPConfig.variant("stitch"))
    x = g.x_agent[0]
    assert torch.allclose(x[-1, [AgentFeature.X, AgentFeature.Y, AgentFeature.COS, AgentFeature.SIN]],
                          torch.tensor([0.0, 0.0, 1.0, 0.0]), atol=1e-6)
    assert torch.allclose(x[-1, [AgentFeature.VX, AgentFeature.VY]], torch.tensor([2.0, 0.0]), atol=1e-5)
    assert torch.allclose(x[0, AgentFeature.X], torch.tensor(-2.0 * 0.2 * 15), atol=1e-4)  # 3 s behind
    assert torch.allclose(x[:, AgentFeature.LENGTH], torch.tensor(4.5))
    assert (x[:, AgentFeature.VALID] == 1).all() and (x[:, AgentFeature.FROM_VEHICLE] == 1).all()
    assert torch.allclose(g.pose_agent[0], torch.tensor([10.0, 0.0, np.pi / 2], dtype=torch.float64))


# ------------------------------------------------------------------ Γ, frames, distances
def test_relative_pose_hand_computed(synth):
    lane = synth.straight_lane((0.0, 0.0), 0.0, 20.0)  # frame: middle point (10, 0), heading 0
    scene = synth.make_scene([[10.0, 0.0], [10.0, 5.0]], [np.pi / 2, 0.0], [1.0, 1.0], ego_index=1, targets=(0,),
                             map_data=synth.make_map([lane]))
    g = build_graph([scene], None, CoMTPConfig.variant("stitch"))
    e = g.agent2agent
    # agent 1 at (10, 5) seen from agent 0 at (10, 0) facing +y: 5 m straight ahead, heading -90 deg
    assert int(e.src[0, 0]) == 1 and bool(e.mask[0, 0, 0])
    assert torch.allclose(e.r[0, 0, 0], torch.tensor([5.0, 0.0, -1.0, 0.0]), atol=1e-5)
    # agent 0 seen from agent 1 (facing +x): 5 m to the right, heading +90 deg
    assert torch.allclose(e.r[0, 1, 0], torch.tensor([0.0, -5.0, 1.0, 0.0]), atol=1e-5)
    assert torch.allclose(g.pose_lane[0], torch.tensor([10.0, 0.0, 0.0], dtype=torch.float64), atol=1e-9)
    assert torch.allclose(g.lane2agent.r[0, 0, 0], torch.tensor([0.0, 0.0, -1.0, 0.0]), atol=1e-5)
    assert torch.allclose(g.lane2agent.r[0, 1, 0], torch.tensor([0.0, -5.0, 0.0, 1.0]), atol=1e-5)
    assert list(RelPose) == [RelPose.DX, RelPose.DY, RelPose.SIN, RelPose.COS]


@pytest.mark.parametrize("base, cap", [("paper", 32), ("small", 16)])
def test_in_edges_capped_and_nearest_first(grid_scene, base, cap):
    cfg = CoMTPConfig.variant("stitch", base=base)
    assert cfg.graph.max_in_edges == cap
    g = build_graph([grid_scene], None, cfg)
    e = g.agent2agent
    assert e.width == cap and (e.mask[0].sum(1) == cap).all()  # 48 candidates each, all inside the gate
    xy = g.pose_agent[:, :2]
    d = torch.cdist(xy, xy)
    d.fill_diagonal_(float("inf"))
    chosen = torch.gather(d, 1, e.src)
    assert (chosen.max(1).values <= torch.sort(d, 1).values[:, cap - 1] + 1e-9).all()
    assert (torch.diff(chosen, dim=1) >= -1e-9).all()  # sorted by distance
    assert (e.src != torch.arange(49)[:, None]).all()  # no self edges
    assert g.lane2agent.width <= cap


def test_cap_follows_config(grid_scene):
    cfg = dataclasses.replace(CoMTPConfig.variant("stitch"), graph=dataclasses.replace(
        CoMTPConfig().graph, max_in_edges=5))
    g = build_graph([grid_scene], None, cfg)
    assert g.agent2agent.width == 5 and g.lane2agent.width <= 5


def test_distance_gate_depends_on_type_and_speed(synth):
    # a parked vehicle 35 m from a pedestrian and a moving vehicle
    scene = synth.make_scene([[0.0, 0.0], [35.0, 0.0], [0.0, 35.0]], [0.0, 0.0, 0.0], [0.0, 0.0, 3.0],
                             types=[0, 2, 0], targets=(0, 1), ego_index=2)
    g = build_graph([scene], None, CoMTPConfig.variant("stitch"))
    m = g.agent2agent.mask[0]
    src = g.agent2agent.src
    # agent 0 (vehicle, speed 0): gate 30 m -> nobody; agent 1 (pedestrian): 10 m -> nobody
    assert not m[0].any() and not m[1].any()
    # agent 2 (vehicle at 3 m/s): 30 + 15 = 45 m -> agent 0 (35 m); agent 1 is 49.5 m away
    assert set(src[2][m[2]].tolist()) == {0}
    assert torch.allclose(g.gate_agent, torch.tensor([30.0, 10.0, 45.0]))


def test_polygon_distance_is_zero_inside_and_outline_outside(synth):
    square = np.array([[-50, -50], [50, -50], [50, 50], [-50, 50]], float)
    ring = np.concatenate([square, square[:1]])
    pts = np.concatenate([np.linspace(ring[i], ring[i + 1], 6)[:-1] for i in range(4)])
    poly = np.concatenate([pts, pts[:1]])  # 21 points, closed outline
    scene = synth.make_scene([[0.0, 0.0], [200.0, 0.0]], [0.0, 0.0], [0.0, 0.0], ego_index=1,
                             map_data=synth.make_map([], [poly], [PolygonType.JUNCTION]))
    g = build_graph([scene], None, CoMTPConfig.variant("stitch"))
    assert bool(g.polygon2agent.mask[0, 0, 0])  # inside: distance 0 although the outline is 50 m away
    assert not g.polygon2agent.mask[0, 1].any()  # 150 m outside


def test_fast_distance_kernels_match_geometry():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(13, 2)) * 30 + [4e5, 4.7e6]
    lines = rng.normal(size=(9, 21, 2)).cumsum(1) * 3 + [4e5, 4.7e6]
    assert np.allclose(_segment_distance(pts, lines), point_segment_distance(pts, lines), atol=1e-6)
    polys = rng.normal(size=(5, 21, 2)) * 10
    inside = _inside_polygons(pts[:, :] - [4e5, 4.7e6], polys)
    for j in range(5):
        assert np.array_equal(inside[:, j], points_in_polygon(pts - [4e5, 4.7e6], polys[j]))


def test_lane_graph_edges_and_kinds(synth):
    lanes = [synth.straight_lane((0, 0), 0.0), synth.straight_lane((20, 0), 0.0), synth.straight_lane((0, 3.5), 0.0)]
    edges = [(0, 1), (1, 0), (0, 2), (2, 0)]
    kinds = [0, 1, 2, 3]  # 1 is the successor of 0, 0 the predecessor of 1, 2 left of 0, 0 right of 2
    scene = synth.make_scene([[5.0, 0.0], [10.0, 1.0]], [0.0, 0.0], [1.0, 1.0], ego_index=1,
                             map_data=synth.make_map(lanes, lane_edges=edges, lane_edge_types=kinds))
    g = build_graph([scene], None, CoMTPConfig.variant("stitch"))
    e = g.lane2lane
    got = {(int(e.src[d, s]), int(d), int(e.kind[d, s])) for d, s in zip(*torch.nonzero(e.mask[0], as_tuple=True))}
    assert got == {(0, 1, 0), (1, 0, 1), (0, 2, 2), (2, 0, 3)}
    assert torch.allclose(e.r[0][1][e.mask[0][1]][0], torch.tensor([-20.0, 0.0, 0.0, 1.0]), atol=1e-5)


# ------------------------------------------------------------------ views and lights
def test_vehicle_view_hides_infrastructure_filled_steps(samples):
    scene = samples[0].scene  # fragment 10001: the target is occluded for the vehicle, filled by the infra
    ti = int(scene.target_indices[0])
    g = build_graph([scene], None, CoMTPConfig.variant("vehicle_only"))
    valid = g.x_agent[ti, :, AgentFeature.VALID].bool().numpy()
    expected = scene.fused.valid[ti] & (scene.provenance[ti] != Provenance.INFRASTRUCTURE)
    assert np.array_equal(valid, expected) and not expected.all()
    assert (g.x_agent[..., AgentFeature.FROM_INFRA] == 0).all() and g.x_infra.shape[0] == 0
    fused = build_graph([scene], None, CoMTPConfig.variant("stitch"))
    assert fused.x_agent[ti, :, AgentFeature.VALID].bool().all()
    assert (fused.x_agent[ti, ~expected, AgentFeature.FROM_INFRA] == 1).all()


def test_infrastructure_view_uses_the_stitched_partner(samples):
    scene = samples[0].scene
    g = build_graph([scene], None, CoMTPConfig.variant("infra_only"))
    partner = scene.infra_partner
    valid = g.x_agent[..., AgentFeature.VALID].bool().numpy()
    for row in range(scene.fused.num_agents):
        want = scene.infrastructure.valid[partner[row]] if partner[row] >= 0 else np.zeros(16, bool)
        assert np.array_equal(valid[row], want)
    seen = partner >= 0
    p = partner[seen]
    last = scene.infrastructure.states[p, -1, :2]
    has_last = scene.infrastructure.valid[p, -1]
    assert np.allclose(g.pose_agent.numpy()[seen][has_last, :2], last[has_last], rtol=0, atol=1e-9)


def test_full_infrastructure_nodes_are_every_raw_track(samples):
    scene = samples[3].scene
    g = build_graph([scene], None, CoMTPConfig.variant("stitch_full_infra"))
    assert g.x_infra.shape[0] == scene.infrastructure.num_agents
    assert (g.x_infra[..., AgentFeature.FROM_INFRA] == g.x_infra[..., AgentFeature.VALID]).all()
    assert g.infra2agent.num_edges > 0


def test_lights_attach_to_every_segment_of_their_lane(samples):
    scene = samples[0].scene
    g = build_graph([scene], None, CoMTPConfig.small())
    light, lane = g.light2lane.numpy()
    assert light.size > 0
    assert np.array_equal(scene.traffic_lights.lane_ids[light], scene.map.lane_ids[lane])
    want = int((scene.traffic_lights.lane_ids[:, None] == scene.map.lane_ids[None]).sum())
    assert light.size == want
    colors = scene.traffic_lights.colors
    assert torch.equal(g.x_light[..., :4].argmax(-1), torch.from_numpy(colors.astype(np.int64)))


# ------------------------------------------------------------------ others' future
def test_ground_truth_future_never_includes_a_target(samples):
    for sample in samples[::10]:
        scene = sample.scene
        g = build_graph([scene], None, CoMTPConfig.small(), [ground_truth_future(scene, noise_std=0.0)])
        rows = g.row_agent[g.agent_future].numpy()
        assert not set(rows) & set(scene.target_indices.tolist())
        assert scene.ego_index not in rows
        # no future node carries a target's future: compare every node with every target's future
        for ti in scene.target_indices:
            target_future = to_local(scene.future[ti], g.pose_agent[ti, :2].numpy(), g.pose_agent[ti, 2].item())
            assert not np.any(np.all(np.isclose(g.x_future[..., :2].numpy(), target_future[None], atol=1e-3),
                                     axis=(1, 2)))


def test_model_predictions_of_targets_are_kept(samples):
    scene = samples[0].scene
    gt = ground_truth_future(scene)
    as_model = OthersFuture(gt.prediction, FutureSource.INFRA_MODEL, gt.valid)
    g = build_graph([scene], None, CoMTPConfig.small(), [as_model])
    assert set(scene.target_indices.tolist()) <= set(g.row_agent[g.agent_future].tolist())
    bare = build_graph([scene], None, CoMTPConfig.small(), [gt.prediction])  # untagged: strict rule
    assert not set(scene.target_indices.tolist()) & set(bare.row_agent[bare.agent_future].tolist())


def test_future_nodes_follow_the_source_time_grid(synth):
    scene = synth.make_scene([[0.0, 0.0], [10.0, 0.0], [0.0, 20.0]], [0.0, 0.0, 0.0], [5.0, 5.0, 0.0], ego_index=2)
    times = np.arange(1, 26) * 0.2
    traj = np.stack([10.0 + 5.0 * (times - 0.4), np.zeros(25)], -1)  # its clock starts 0.4 s earlier
    pred = Prediction(traj[None, None], np.ones((1, 1)), np.array(["a1"]), dt=0.2, t0=scene.timestamp - 0.4)
    g = build_graph([scene], None, CoMTPConfig.small(), [OthersFuture(pred, FutureSource.INFRA_MODEL)])
    x = g.x_future[0]
    valid = x[:, FutureFeature.VALID].bool()
    assert valid[:23].all() and not valid[23:].any()  # the last 0.4 s are not covered
    expected = 5.0 * (times[:23] - 0.4) + 5.0 * 0.4  # the agent-frame x at the scene's future times
    assert torch.allclose(x[:23, FutureFeature.X], torch.tensor(expected, dtype=torch.float32), atol=1e-4)
    assert torch.allclose(x[:23, FutureFeature.VX], torch.tensor(5.0), atol=1e-3)
    assert int(g.row_agent[g.agent_future[0]]) == 1
    assert bool(g.future2agent.mask[0, 0].any())  # agent 0 is 10 m behind its path


def test_others_future_ignored_when_variant_has_none(samples):
    scene = samples[0].scene
    g = build_graph([scene], None, CoMTPConfig.variant("stitch"), [ground_truth_future(scene)])
    assert g.x_future.shape[0] == 0 and g.future2agent.width == 0


# ------------------------------------------------------------------ plans
def test_attach_plans_pads_candidates_per_scene(samples, synth):
    picked = [samples[0], samples[30]]
    plans = [synth.plans_for(picked[0], 3), None]
    cfg = CoMTPConfig.small()
    g = build_graph([s.scene for s in picked], plans, cfg)
    p = g.plan
    assert p.num_candidates == 3 and p.x_plan.shape == (3, 2, 25, 7)
    assert p.present[:, 0].all() and not p.present[:, 1].any()
    second = g.batch_agent == 1
    assert not p.plan2agent.mask[:, second].any() and p.plan2agent.mask[:, ~second].any()
    assert torch.equal(p.plan2agent.src[:, 0], g.batch_agent)
    # the plan is expressed in the ego frame: its first point is just ahead of the ego
    assert float(p.x_plan[2, 0, 0, FutureFeature.X]) > 0.0 and abs(float(p.x_plan[2, 0, 0, FutureFeature.Y])) < 1.0
    # the shared part of the graph does not change with the plans
    bare = build_graph([s.scene for s in picked], None, cfg)
    assert bare.plan is None and torch.equal(bare.x_agent, g.x_agent)
    assert attach_plans(bare, plans, cfg).plan.num_candidates == 3


def test_plan_edges_gated_by_path_distance(synth):
    scene = synth.make_scene([[0.0, 0.0], [0.0, 100.0]], [0.0, 0.0], [0.0, 5.0], ego_index=1, targets=(0,))
    plan = np.zeros((2, 25, 6))
    plan[0, :, 0] = 0.0
    plan[0, :, 1] = 100.0 - 4.0 * np.arange(1, 26)  # drives down to (0, 0): passes the target
    plan[0, :, 2] = -np.pi / 2
    plan[1, :, 1] = 100.0 + 4.0 * np.arange(1, 26)  # drives away
    plan[1, :, 2] = np.pi / 2
    g = build_graph([scene], [plan], CoMTPConfig.small())
    m = g.plan.plan2agent.mask[:, 0, 0]
    assert m.tolist() == [True, False]
    assert torch.allclose(g.plan.plan2agent.r[0, 0, 0], torch.tensor([0.0, 100.0, 0.0, 1.0]), atol=1e-4)


def test_plans_with_wrong_shape_are_rejected(samples):
    with pytest.raises(ShapeError, match=r"ego_plans\[0\].*\[C,25,k>=4\]"):
        build_graph([samples[0].scene], [np.zeros((2, 10, 6))], CoMTPConfig.small())
    bad = np.zeros((1, 25, 6))
    bad[0, 3, 1] = np.nan
    with pytest.raises(ShapeError, match="non-finite"):
        build_graph([samples[0].scene], [bad], CoMTPConfig.small())
    with pytest.raises(ShapeError, match="expected 1 ego_plans entries"):
        build_graph([samples[0].scene], [None, None], CoMTPConfig.small())


# ------------------------------------------------------------------ targets
def test_targets_in_agent_frame(synth):
    scene = synth.make_scene([[10.0, 0.0], [0.0, 0.0]], [np.pi / 2, 0.0], [2.0, 0.0], ego_index=1)
    g = build_graph([scene], None, CoMTPConfig.small())
    tg = build_targets([scene], g)
    expected = torch.stack([2.0 * 0.2 * torch.arange(1, 26), torch.zeros(25)], -1)
    assert tg.future.shape == (1, 25, 2) and tg.valid.all()
    assert torch.allclose(tg.future[0], expected, atol=1e-4)


def test_targets_need_a_future(samples):
    scene = dataclasses.replace(samples[0].scene, future=None, future_valid=None)
    g = build_graph([scene], None, CoMTPConfig.small())
    with pytest.raises(ShapeError, match="no ground-truth future"):
        build_targets([scene], g)


# ------------------------------------------------------------------ bad input
def test_nan_in_tracks_names_field_and_agent(synth):
    scene = synth.make_scene([[0.0, 0.0], [5.0, 0.0]], [0.0, 0.0], [1.0, 1.0])
    states = scene.fused.states.copy()
    states[1, 4, 0] = np.nan
    bad = dataclasses.replace(scene, fused=dataclasses.replace(scene.fused, states=states))
    with pytest.raises(ShapeError, match=r"fused\.states of agent id 'a1'"):
        build_graph([bad], None, CoMTPConfig.small())


def test_nan_in_map_names_field(synth):
    lane = synth.straight_lane((0, 0), 0.0)
    scene = synth.make_scene([[0.0, 0.0], [5.0, 0.0]], [0.0, 0.0], [1.0, 1.0], map_data=synth.make_map([lane]))
    left = scene.map.lane_left.copy()
    left[0, 3] = np.inf
    bad = dataclasses.replace(scene, map=dataclasses.replace(scene.map, lane_left=left))
    with pytest.raises(ShapeError, match=r"map\.lane_left"):
        build_graph([bad], None, CoMTPConfig.small())


def test_nan_in_others_future_names_field(samples):
    scene = samples[0].scene
    gt = ground_truth_future(scene)
    tr = gt.prediction.trajectories.copy()
    tr[0, 0, 5, 1] = np.nan
    bad = OthersFuture(dataclasses.replace(gt.prediction, trajectories=tr), gt.source, gt.valid)
    with pytest.raises(ShapeError, match=r"others_future\.trajectories of agent id"):
        build_graph([scene], None, CoMTPConfig.small(), [bad])


def test_target_with_all_invalid_history_is_rejected_by_id(synth):
    valid = np.ones((2, 16), bool)
    valid[0] = False
    with pytest.raises(ShapeError, match=r"agent id 'a0' is to be predicted"):
        build_graph([synth.make_scene([[0.0, 0.0], [5.0, 0.0]], [0.0, 0.0], [1.0, 1.0], valid=valid)], None,
                    CoMTPConfig.small())


def test_other_agent_with_all_invalid_history_is_isolated(synth):
    valid = np.ones((3, 16), bool)
    valid[1] = False
    scene = synth.make_scene([[0.0, 0.0], [3.0, 0.0], [6.0, 0.0]], [0.0] * 3, [1.0] * 3, valid=valid)
    g = build_graph([scene], None, CoMTPConfig.small())
    e = g.agent2agent
    assert not g.observed_agent[1] and not g.present_agent[1]
    assert not e.mask[0, 1].any()
    assert not (e.src[e.mask[0]] == 1).any()
    assert (g.x_agent[1] == 0).all()


def test_single_valid_step_agent(synth):
    valid = np.ones((2, 16), bool)
    valid[0, :-1] = False
    scene = synth.make_scene([[0.0, 0.0], [5.0, 0.0]], [0.3, 0.0], [4.0, 1.0], valid=valid)
    g = build_graph([scene], None, CoMTPConfig.small())
    x = g.x_agent[0]
    assert x[:-1].abs().sum() == 0 and x[-1, AgentFeature.VALID] == 1
    assert torch.allclose(x[-1, [AgentFeature.VX, AgentFeature.VY]], torch.tensor([4.0, 0.0]), atol=1e-5)
    assert bool(g.agent2agent.mask[0, 0].any())


def test_scene_without_neighbours_or_map(synth):
    scene = synth.make_scene([[0.0, 0.0], [500.0, 0.0]], [0.0, 0.0], [1.0, 1.0])
    g = build_graph([scene], None, CoMTPConfig.small(), [ground_truth_future(scene)])
    assert g.x_lane.shape[0] == 0 and g.x_polygon.shape[0] == 0 and g.x_light.shape[0] == 0
    for name in AGENT_RELATIONS:
        assert getattr(g, name).num_edges == 0
    assert g.lane2lane.width == 0


def test_history_length_must_match_config(samples):
    cfg = dataclasses.replace(CoMTPConfig.small(), time=dataclasses.replace(CoMTPConfig().time, history_steps=11))
    with pytest.raises(ShapeError, match="16 history steps, the model expects 11"):
        build_graph([samples[0].scene], None, cfg)
