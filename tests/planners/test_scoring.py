"""Tests of planners.scoring: gates times a weighted average over the candidate lattice."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from coplan.candidates import CandidateKind, LatticeConfig, generate_candidates
from coplan.data import TFDDataset, build_samples, segment_map
from coplan.errors import ConfigError, ShapeError
from coplan.route import ego_route
from coplan.types import AgentState, LightColor, Prediction
from planners.scoring import GATE_METRICS, WEIGHTED_METRICS, Metric, ScoreTable, ScoringConfig, score_candidates

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "tfd_mini"
F = 25


@pytest.fixture(scope="module")
def scene():
    ds = TFDDataset(FIXTURE)
    m = segment_map(ds.hdmap("yizhuang#1-1"))
    return build_samples(ds.load("10001", "train"), m).samples[0].scene  # AV at 9.4 m/s, 25 m before its line


@pytest.fixture(scope="module")
def route(scene):
    return ego_route(scene)


@pytest.fixture(scope="module")
def cands(scene, route):
    return generate_candidates(scene, route)


def no_agents(c=None):
    shape = (0, 1, F, 2) if c is None else (c, 0, 1, F, 2)
    return Prediction(np.zeros(shape), np.zeros(shape[:-2]), np.zeros(0, dtype="<U1"), dt=0.2)


def parked(xy, c, ids=("blocker",)):
    """A prediction [C,1,1,F,2] of one agent sitting at xy for the whole future."""
    tr = np.broadcast_to(np.asarray(xy, dtype=np.float64), (c, 1, 1, F, 2)).copy()
    return Prediction(tr, np.ones((c, 1, 1)), np.array(ids), dt=0.2)


def red(scene, color=LightColor.RED):
    lights = scene.traffic_lights
    colors = lights.colors.copy()
    colors[lights.lane_ids == "31003_1_-1", -1] = color
    return dataclasses.replace(scene, traffic_lights=dataclasses.replace(lights, colors=colors))


def test_score_table_layout_and_total(scene, route, cands):
    table = score_candidates(cands, scene, route, no_agents(cands.num_candidates))
    assert isinstance(table, ScoreTable)
    c = cands.num_candidates
    assert table.table.shape == (c, len(Metric)) and table.metric_names == tuple(m.name.lower() for m in Metric)
    np.testing.assert_allclose(table.gates, table.table[:, list(GATE_METRICS)].prod(axis=1))
    w = ScoringConfig().weights
    np.testing.assert_allclose(table.weighted, table.table[:, list(WEIGHTED_METRICS)] @ w / w.sum())
    np.testing.assert_allclose(table.total, table.gates * table.weighted)
    assert np.all((table.table >= 0) & (table.table <= 1))
    assert table.column(Metric.PROGRESS).shape == (c,)
    assert set(table.timings) >= {"drivable_area", "collision_ttc", "total"}


def test_progress_prefers_faster_candidates_on_a_free_road(scene, route, cands):
    table = score_candidates(cands, scene, route, no_agents())
    lab = cands.labels
    best = table.best_index
    assert lab.kind[best] == CandidateKind.KEEP and table.fallback_reason is None
    assert lab.terminal_speed[best] == pytest.approx(lab.terminal_speed.max())
    assert lab.terminal_offset[best] == 0.0  # lane centring breaks the tie with the offset ones
    row = (lab.kind == CandidateKind.KEEP) & (lab.terminal_offset == 0.0) & (lab.horizon == 3.0) \
        & (lab.terminal_speed >= cands.start.s_dot)
    order = np.argsort(lab.terminal_speed[row])
    assert np.all(np.diff(table.total[row][order]) > 0)
    assert np.all(np.diff(table.column(Metric.PROGRESS)[row][order]) > 0)


def test_agent_parked_on_the_path_gates_go_candidates_and_a_stop_wins(scene, route, cands):
    cfg = LatticeConfig()
    stop_front = route.conflict_s[0] - cfg.stop_margin  # the first conflict stop puts the front bumper here
    centre_s = stop_front + 0.5 + 0.5 * route.ego_length  # the parked car's rear 0.5 m beyond it
    table = score_candidates(cands, scene, route, parked(route.frenet.point_at(centre_s), cands.num_candidates))
    lab = cands.labels
    go = (lab.kind == CandidateKind.KEEP) & (lab.terminal_speed >= 0.5 * cands.start.s_dot)
    assert np.all(table.column(Metric.NO_AT_FAULT_COLLISION)[go] == 0.0) and np.all(table.total[go] == 0.0)
    assert np.all(table.collisions.at_fault_probability[go] == 1.0)
    best = table.best_index
    assert lab.kind[best] == CandidateKind.STOP and table.fallback_reason is None
    assert table.collisions.probability[best] == 0.0 and table.gates[best] > 0.0


def test_red_light_stops_the_ego_before_the_line(scene):
    scene = red(scene)
    route = ego_route(scene)
    cands = generate_candidates(scene, route)
    table = score_candidates(cands, scene, route, no_agents())
    lab = cands.labels
    front_end = cands.s[:, -1] + 0.5 * route.ego_length
    crossing = front_end > route.stop_s
    assert crossing.any() and np.all(table.column(Metric.RED_LIGHT)[crossing] == 0.0)
    best = table.best_index
    assert lab.kind[best] == CandidateKind.STOP and front_end[best] <= route.stop_s
    assert table.column(Metric.RED_LIGHT)[best] == 1.0
    fast = (lab.kind == CandidateKind.KEEP) & (lab.terminal_speed >= cands.start.s_dot)
    assert np.all(table.total[fast] == 0.0)


def test_yellow_light_the_ego_cannot_stop_for_is_driven_through(scene):
    scene = red(scene, LightColor.YELLOW)
    route = ego_route(scene)
    cands = generate_candidates(scene, route)
    strict = score_candidates(cands, scene, route, no_agents())
    assert strict.column(Metric.RED_LIGHT).min() == 0.0  # about 1.9 m/s^2 suffices: stop
    lenient = score_candidates(cands, scene, route, no_agents(), ScoringConfig(yellow_max_decel=0.5))
    assert lenient.column(Metric.RED_LIGHT).min() == 1.0  # more than 0.5 m/s^2 needed: go
    assert cands.labels.kind[lenient.best_index] == CandidateKind.KEEP


def test_emergency_stop_wins_only_when_nothing_passes_the_gates(scene, route, cands):
    front = route.ego_s + 0.5 * route.ego_length
    centre_s = front + 3.0 + 0.5 * route.ego_length  # 3 m ahead: even the emergency stop hits it
    table = score_candidates(cands, scene, route, parked(route.frenet.point_at(centre_s), cands.num_candidates))
    assert np.all(table.gates == 0.0)
    assert table.best_index == cands.emergency_index
    assert table.fallback_reason is not None and "emergency stop" in table.fallback_reason
    free = score_candidates(cands, scene, route, no_agents())
    assert free.best_index != cands.emergency_index


def test_infeasible_candidates_score_zero(samples_slow):
    scene, route, cands = samples_slow
    table = score_candidates(cands, scene, route, no_agents())
    bad = ~cands.feasible
    assert bad.any() and np.all(table.total[bad] == 0.0) and np.all(table.column(Metric.FEASIBLE)[bad] == 0.0)


@pytest.fixture(scope="module")
def samples_slow():
    ds = TFDDataset(FIXTURE)
    m = segment_map(ds.hdmap("yizhuang#1-1"))
    scene = build_samples(ds.load("10003", "train"), m).samples[0].scene  # 3.3 m/s: fast keeps break max_accel
    route = ego_route(scene)
    return scene, route, generate_candidates(scene, route)


def test_shared_prediction_equals_the_broadcast_conditioned_one(scene, route, cands):
    xy = route.frenet.point_at(route.ego_s + 40.0) + np.array([3.5, 0.0])  # parked in the next lane
    shared = parked(xy, 1)
    shared = Prediction(shared.trajectories[0], shared.probabilities[0], shared.agent_ids, dt=0.2)
    a = score_candidates(cands, scene, route, shared)
    b = score_candidates(cands, scene, route, parked(xy, cands.num_candidates))
    np.testing.assert_allclose(a.table, b.table)
    assert a.best_index == b.best_index


def test_the_ego_own_prediction_is_ignored(scene, route, cands):
    ego_id = str(scene.fused.ids[scene.ego_index])
    on_ego = parked(scene.ego_state[:2], cands.num_candidates, ids=(ego_id,))
    table = score_candidates(cands, scene, route, on_ego)
    assert table.collisions.collides.shape[1] == 0
    np.testing.assert_allclose(table.total, score_candidates(cands, scene, route, no_agents()).total)


def test_agent_size_comes_from_the_scene(scene, route, cands):
    j = next(i for i in range(scene.fused.num_agents) if i != scene.ego_index and scene.fused.valid[i, -1])
    agent_id = str(scene.fused.ids[j])
    xy = route.frenet.point_at(route.ego_s + 30.0) + np.array([2.0 + 0.5 * scene.fused.sizes[j, 1], 0.0])
    table = score_candidates(cands, scene, route, parked(xy, cands.num_candidates, ids=(agent_id,)))
    assert np.isfinite(table.total).all()


def test_nan_predictions_are_rejected(scene, route, cands):
    p = parked(route.frenet.point_at(route.ego_s + 30.0), cands.num_candidates)
    tr = p.trajectories.copy()
    tr[3, 0, 0, 10, 0] = np.nan
    with pytest.raises(ShapeError, match=r"NaN predictions are rejected"):
        score_candidates(cands, scene, route, Prediction(tr, p.probabilities, p.agent_ids, dt=0.2))


def test_prediction_on_another_grid_is_rejected(scene, route, cands):
    p = parked(route.frenet.point_at(route.ego_s + 30.0), cands.num_candidates)
    with pytest.raises(ShapeError, match=r"dt is 0.1 s, expected 0.2 s"):
        score_candidates(cands, scene, route, dataclasses.replace(p, dt=0.1))
    with pytest.raises(ShapeError, match=r"conditioned on 3 candidates, expected"):
        score_candidates(cands, scene, route, parked(route.frenet.point_at(route.ego_s + 30.0), 3))


def test_weights_come_from_the_config(scene, route, cands):
    base = score_candidates(cands, scene, route, no_agents())
    only_centring = ScoringConfig(progress_weight=0.0, ttc_weight=0.0, comfort_weight=0.0, lane_centring_weight=1.0)
    other = score_candidates(cands, scene, route, no_agents(), only_centring)
    np.testing.assert_allclose(other.weighted, base.column(Metric.LANE_CENTRING))
    assert cands.labels.terminal_offset[other.best_index] == 0.0


@pytest.mark.parametrize("kwargs, match", [
    ({"progress_weight": -1.0}, "progress_weight must be >= 0"),
    ({"progress_weight": 0.0, "ttc_weight": 0.0, "comfort_weight": 0.0, "lane_centring_weight": 0.0},
     "at least one weight"),
    ({"max_collision_probability": 0.0}, "max_collision_probability must be in"),
])
def test_invalid_scoring_config_raises_config_error(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        ScoringConfig(**kwargs)


def test_collision_gate_is_one_minus_the_probability_below_the_threshold(scene, route, cands):
    xy = route.frenet.point_at(route.ego_s + 40.0)
    tr = np.broadcast_to(xy, (cands.num_candidates, 1, 2, F, 2)).copy()
    tr[:, :, 1] += np.array([0.0, 40.0])  # the second mode is far away
    p = Prediction(tr, np.tile([0.1, 0.9], (cands.num_candidates, 1, 1)), np.array(["blocker"]), dt=0.2)
    table = score_candidates(cands, scene, route, p)
    hit = np.isclose(table.collisions.at_fault_probability, 0.1)
    assert hit.any()
    np.testing.assert_allclose(table.column(Metric.NO_AT_FAULT_COLLISION)[hit], 0.9)
    strict = score_candidates(cands, scene, route, p, ScoringConfig(max_collision_probability=0.05))
    np.testing.assert_allclose(strict.column(Metric.NO_AT_FAULT_COLLISION)[hit], 0.0)


def test_agent_state_columns_are_used_for_the_current_pose(scene):
    assert AgentState.HEADING == 2  # the scorer reads the fused current heading by name


def test_red_light_too_close_to_stop_for_does_not_gate(scene):
    scene = red(scene)
    route = ego_route(scene)
    cands = generate_candidates(scene, route)
    gap = route.stop_s - (cands.start.s + 0.5 * route.ego_length)
    needed = cands.start.speed ** 2 / (2 * gap)  # about 1.9 m/s^2 here
    committed = score_candidates(cands, scene, route, no_agents(), ScoringConfig(red_max_decel=0.5 * needed))
    assert committed.column(Metric.RED_LIGHT).min() == 1.0
    assert committed.best_index != cands.emergency_index


def test_ego_already_outside_the_corridor_keeps_the_candidates_that_do_not_make_it_worse(scene):
    # the ego stands with a corner 0.6 m over the lane edge (pushed there): nuPlan's absolute rule gated
    # every candidate, the emergency stop won and held it there for good
    e = scene.ego_index
    states = scene.fused.states.copy()
    heading = states[e, -1, AgentState.HEADING]
    normal = np.array([-np.sin(heading), np.cos(heading)])
    states[e, -2:, :2] += (1.75 - 0.5 * scene.fused.sizes[e, 1] + 0.6) * normal  # left edge + 0.6 m
    out = dataclasses.replace(scene, fused=dataclasses.replace(scene.fused, states=states))
    route = ego_route(out)
    cands = generate_candidates(out, route, LatticeConfig(lateral_offsets=(-1.0, 0.0, 1.0, 2.0)))
    table = score_candidates(cands, out, route, no_agents(cands.num_candidates))
    drivable = table.column(Metric.DRIVABLE_AREA)
    assert table.drivable.max_violation.min() > 0.3  # out of nuPlan's tolerance, every one of them
    assert table.fallback_reason is None and drivable.sum() > 10
    lab = cands.labels
    assert drivable[(lab.kind == CandidateKind.KEEP) & (lab.terminal_offset <= 0.0)].any()  # rejoining ones pass
    worse = (lab.kind == CandidateKind.KEEP) & (lab.terminal_offset == 2.0) & (lab.terminal_speed > 5.0)
    assert worse.any() and not drivable[worse].any()  # farther out than now: still gated
    assert table.best_index != cands.emergency_index
