"""Tests of planners.metrics: nuPlan-style metrics vectorised over candidates, agents and modes."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from coplan.data import TFDDataset, build_samples, segment_map
from coplan.errors import ShapeError
from coplan.geometry import box_corners, points_in_polygon
from coplan.route import ego_route
from coplan.types import PlanState, Prediction
from planners.metrics import (
    ComfortBounds, ComfortCheck, CollisionType, at_fault_collision, collision_probability, comfort,
    drivable_area_compliance, interaction_metrics, lane_centring, normalized_progress, prepare_agents, progress,
    red_light_violation, time_to_collision,
)
from planners.metrics import _overlap

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "tfd_mini"
DT, F = 0.2, 25
T = DT * np.arange(1, F + 1)
EGO = np.array([4.6, 1.9])
CAR = np.array([[4.6, 1.9]])


def plan(v=10.0, y=0.0, heading=0.0, x0=0.0, accel=0.0):
    """[F,6] straight plan along +x (or along ``heading``) from x0 at speed v with constant acceleration."""
    dist = np.maximum(v * T + 0.5 * accel * T ** 2, 0.0) if accel else v * T
    speed = np.maximum(v + accel * T, 0.0)
    out = np.zeros((F, len(PlanState)))
    out[:, PlanState.X] = x0 + dist * np.cos(heading)
    out[:, PlanState.Y] = y + dist * np.sin(heading)
    out[:, PlanState.HEADING] = heading
    out[:, PlanState.SPEED] = speed
    out[:, PlanState.ACCEL] = np.where(speed > 0, accel, 0.0)
    return out


def agent(x0, y0, vx=0.0, vy=0.0):
    """[F,2] constant-velocity agent positions."""
    return np.stack([x0 + vx * T, y0 + vy * T], axis=-1)


def pred(*modes_per_agent, probs=None):
    """Prediction [A,K,F,2] from lists of [F,2] mode trajectories per agent."""
    tr = np.stack([np.stack(m) for m in modes_per_agent])
    k = tr.shape[1]
    pr = np.full(tr.shape[:2], 1.0 / k) if probs is None else np.asarray(probs, dtype=np.float64)
    return Prediction(tr, pr, np.array([f"a{i}" for i in range(tr.shape[0])]), dt=DT)


# ------------------------------------------------------------------------ SAT
def _brute_overlap(c1, h1, s1, c2, h2, s2):
    p1 = box_corners(c1, h1, s1[0], s1[1])
    p2 = box_corners(c2, h2, s2[0], s2[1])
    if points_in_polygon(p1, p2).any() or points_in_polygon(p2, p1).any():
        return True
    for i in range(4):
        a, b = p1[i], p1[(i + 1) % 4]
        for j in range(4):
            c, d = p2[j], p2[(j + 1) % 4]
            cross = lambda o, p, q: (p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0])  # noqa: E731
            if cross(a, b, c) * cross(a, b, d) < 0 and cross(c, d, a) * cross(c, d, b) < 0:
                return True
    return False


def test_separating_axis_test_matches_a_brute_force_polygon_test():
    rng = np.random.default_rng(0)
    n = 400
    c1, c2 = rng.uniform(-3, 3, (n, 2)), rng.uniform(-3, 3, (n, 2))
    h1, h2 = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    s1, s2 = rng.uniform(0.5, 5, (n, 2)), rng.uniform(0.5, 5, (n, 2))
    got = _overlap(c2[:, 0] - c1[:, 0], c2[:, 1] - c1[:, 1], np.cos(h1), np.sin(h1), s1[:, 0] / 2, s1[:, 1] / 2,
                   np.cos(h2), np.sin(h2), s2[:, 0] / 2, s2[:, 1] / 2)
    want = np.array([_brute_overlap(c1[i], h1[i], s1[i], c2[i], h2[i], s2[i]) for i in range(n)])
    assert 0.2 < want.mean() < 0.8  # both outcomes are exercised
    np.testing.assert_array_equal(got, want)


# ---------------------------------------------------------------- collisions
def test_collision_probability_weights_the_colliding_mode():
    ahead = agent(40.0, 0.0)  # parked 40 m ahead in the ego's lane
    aside = agent(40.0, 10.0)  # parked in another lane
    p = pred([ahead, aside, aside], probs=[[0.5, 0.3, 0.2]])
    res = collision_probability(plan(10.0), EGO, p, CAR)
    assert res.probability == pytest.approx(0.5)
    np.testing.assert_array_equal(res.collides, [[True, False, False]])
    # the ego front reaches the agent's rear (40 - 2.3 - 2.3 = 35.4 m) during step 18 (t = 3.6 s)
    assert res.first_time == pytest.approx(3.6)
    assert res.first_step[0, 0] == 17


def test_independent_agents_combine_as_one_minus_the_product():
    a = agent(40.0, 0.0)
    b = agent(30.0, 0.0)
    miss = agent(30.0, 20.0)
    p = pred([a, miss], [b, miss], probs=[[0.5, 0.5], [0.4, 0.6]])
    res = collision_probability(plan(10.0), EGO, p, np.tile(CAR, (2, 1)))
    assert res.probability == pytest.approx(1 - (1 - 0.5) * (1 - 0.4))


@pytest.mark.parametrize("batch", [(), (3,)])
def test_collision_batch_shapes(batch):
    p = pred([agent(40.0, 0.0)])
    ego = plan(10.0) if not batch else np.stack([plan(10.0), plan(0.0), plan(10.0, y=6.0)])
    res = collision_probability(ego, EGO, p, CAR)
    assert res.probability.shape == batch and res.collides.shape == batch + (1, 1)
    if batch:
        np.testing.assert_allclose(res.probability, [1.0, 0.0, 0.0])


def test_conditioned_prediction_is_used_per_candidate():
    tr = np.stack([np.stack([agent(40.0, 0.0)])[None], np.stack([agent(40.0, 30.0)])[None]])  # [C=2,A=1,K=1,F,2]
    p = Prediction(tr, np.ones((2, 1, 1)), np.array(["a0"]), dt=DT)
    res = collision_probability(np.stack([plan(10.0), plan(10.0)]), EGO, p, CAR)
    np.testing.assert_allclose(res.probability, [1.0, 0.0])


def test_moving_ego_into_a_parked_car_is_at_fault():
    res = collision_probability(plan(10.0), EGO, pred([agent(40.0, 0.0)]), CAR)
    assert res.collision_type[0, 0] == CollisionType.STOPPED_TRACK and res.at_fault[0, 0]
    assert res.at_fault_probability == pytest.approx(1.0)


def test_stopped_ego_rear_ended_is_not_at_fault():
    res = collision_probability(plan(0.0), EGO, pred([agent(-30.0, 0.0, vx=10.0)]), CAR)
    assert res.collides[0, 0] and res.collision_type[0, 0] == CollisionType.STOPPED_EGO
    assert not res.at_fault[0, 0] and res.at_fault_probability == 0.0 and res.probability == 1.0


def test_faster_agent_from_behind_is_an_active_rear_collision_not_at_fault():
    res = collision_probability(plan(5.0), EGO, pred([agent(-20.0, 0.0, vx=15.0)]), CAR)
    assert res.collision_type[0, 0] == CollisionType.ACTIVE_REAR and not res.at_fault[0, 0]


def test_front_bumper_into_a_crossing_car_is_at_fault():
    # a car crossing from the right reaches the ego's path just as the ego arrives
    crossing = agent(30.0, -12.0, vx=0.0, vy=4.0)
    res = collision_probability(plan(10.0), EGO, pred([crossing]), CAR)
    assert res.collides[0, 0]
    assert res.collision_type[0, 0] == CollisionType.ACTIVE_FRONT and res.at_fault[0, 0]


def test_side_swipe_is_at_fault_only_outside_the_lane():
    # a car overtaking on the left drifts into the ego's side (alongside it, not ahead or behind)
    swipe = np.stack([-3.0 + 12.0 * T, np.clip(3.5 - 1.5 * T, 1.0, None)], axis=-1)
    p = pred([swipe])
    ego = plan(10.0)
    inside = collision_probability(ego, EGO, p, CAR, ego_in_lane=np.ones(F, bool))
    outside = collision_probability(ego, EGO, p, CAR, ego_in_lane=np.zeros(F, bool))
    assert inside.collision_type[0, 0] == CollisionType.ACTIVE_LATERAL
    assert not inside.at_fault[0, 0] and outside.at_fault[0, 0]
    assert at_fault_collision(ego, EGO, p, CAR, ego_in_lane=np.zeros(F, bool)) == pytest.approx(1.0)


def test_agent_headings_follow_the_predicted_displacement():
    # a long truck moving along y next to the ego: with its heading along y it misses, along x it would hit
    truck = agent(20.0, -30.0, vy=6.0)
    p = pred([truck])
    size = np.array([[12.0, 2.5]])
    ego = plan(0.0, x0=14.0)  # parked ego, its front 2.3 m from the truck's side
    res = collision_probability(ego, EGO, p, size, initial_headings=np.array([np.pi / 2]))
    assert not res.collides[0, 0]
    wrong = collision_probability(ego, EGO, p, size, agent_headings=np.zeros((1, 1, F)))
    assert wrong.collides[0, 0]


# ----------------------------------------------------------------------- TTC
def test_ttc_against_a_parked_car_ahead():
    p = pred([agent(60.0, 0.0)])
    res = time_to_collision(plan(10.0), EGO, p, CAR)
    # at the step where the gap first falls below 9.5 m (0.95 s at 10 m/s) TTC drops below the bound
    assert res.within_bound == 0.0 and res.violates[0, 0]
    near = pred([agent(30.0, 0.0)])
    far = time_to_collision(plan(10.0)[:5], EGO, Prediction(near.trajectories[..., :5, :], near.probabilities,
                                                             near.agent_ids, dt=DT), CAR)
    gap = 30.0 - 4.6 - 10.0 * T[4]  # [m] between the boxes at the last of the 5 steps: 15.4 m
    assert far.min_ttc[0, 0] == pytest.approx(np.ceil(gap / 10.0 / 0.1) * 0.1)  # first 0.1 s projection that hits
    assert far.within_bound == 1.0


def test_ttc_ignores_agents_behind_and_a_stopped_ego():
    chaser = pred([agent(-15.0, 0.0, vx=14.0)])
    ego = plan(10.0)
    assert time_to_collision(ego[:8], EGO, Prediction(chaser.trajectories[..., :8, :], chaser.probabilities,
                                                      chaser.agent_ids, dt=DT), CAR).within_bound == 1.0
    stopped = time_to_collision(plan(0.0), EGO, pred([agent(3.0, 5.0, vy=-10.0)]), CAR)
    assert np.isinf(stopped.min_ttc[0, 0]) or stopped.min_ttc[0, 0] == 0.0
    assert stopped.within_bound == 1.0  # the ego at rest is never at fault


def test_ttc_within_bound_is_the_same_with_the_short_projection():
    rng = np.random.default_rng(3)
    modes = [[agent(*rng.uniform(-10, 60, 2), *rng.normal(0, 6, 2)) for _ in range(3)] for _ in range(6)]
    p = pred(*modes)
    ego = np.stack([plan(v) for v in (4.0, 8.0, 12.0)])
    sizes = np.tile(CAR, (6, 1))
    inter = np.ones((3, F), bool)
    long = time_to_collision(ego, EGO, p, sizes, ego_in_intersection=inter)
    short = time_to_collision(ego, EGO, p, sizes, horizon=0.95, ego_in_intersection=inter)
    np.testing.assert_allclose(long.within_bound, short.within_bound)
    assert (long.min_ttc <= 3.0).any() or np.isinf(long.min_ttc).all()


def test_interaction_metrics_equal_the_separate_functions():
    rng = np.random.default_rng(4)
    modes = [[agent(*rng.uniform(0, 50, 2), *rng.normal(0, 5, 2)) for _ in range(2)] for _ in range(5)]
    p = pred(*modes)
    ego = np.stack([plan(v) for v in (3.0, 9.0)])
    sizes = np.tile(CAR, (5, 1))
    col, ttc = interaction_metrics(ego, EGO, p, sizes)
    np.testing.assert_allclose(col.probability, collision_probability(ego, EGO, p, sizes).probability)
    np.testing.assert_allclose(ttc.min_ttc, time_to_collision(ego, EGO, p, sizes).min_ttc)
    forecast = prepare_agents(p, sizes)
    np.testing.assert_allclose(collision_probability(ego, EGO, forecast).probability, col.probability)


def test_nan_prediction_is_rejected():
    p = pred([agent(10.0, 0.0)])
    tr = p.trajectories.copy()
    tr[0, 0, 7, 1] = np.nan
    bad = Prediction(tr, p.probabilities, p.agent_ids, dt=DT)
    with pytest.raises(ShapeError, match=r"NaN/inf values, first at \(candidate, agent, mode, step, xy\) = "
                                         r"\(0, 0, 0, 7, 1\)"):
        collision_probability(plan(10.0), EGO, bad, CAR)


def test_prediction_with_a_different_horizon_is_rejected():
    p = pred([agent(10.0, 0.0)])
    short = Prediction(p.trajectories[..., :10, :], p.probabilities, p.agent_ids, dt=DT)
    with pytest.raises(ShapeError, match="has 10 future steps, expected 25"):
        time_to_collision(plan(10.0), EGO, short, CAR)


# ---------------------------------------------------------------- comfort
def test_comfort_bounds_are_nuplans():
    b = ComfortBounds()
    assert (b.min_lon_accel, b.max_lon_accel, b.max_abs_lat_accel, b.max_abs_yaw_rate, b.max_abs_yaw_accel,
            b.max_abs_lon_jerk, b.max_abs_mag_jerk) == (-4.05, 2.40, 4.89, 0.95, 1.93, 4.13, 8.37)


@pytest.mark.parametrize("batch", [(), (2,)])
def test_constant_speed_is_comfortable_and_hard_braking_is_not(batch):
    calm, harsh = plan(10.0), plan(15.0, accel=-5.0)
    ego = calm if not batch else np.stack([calm, harsh])
    res = comfort(ego, DT)
    assert res.comfortable.shape == batch and res.within.shape == batch + (len(ComfortCheck),)
    if batch:
        np.testing.assert_array_equal(res.comfortable, [True, False])
        assert not res.within[1, ComfortCheck.LON_ACCEL] and res.worst[1, ComfortCheck.LON_ACCEL] == -5.0


def test_tight_turn_at_speed_breaks_lateral_accel_and_yaw_rate():
    radius, v = 10.0, 10.0
    ang = v * T / radius
    ego = np.zeros((F, len(PlanState)))
    ego[:, 0], ego[:, 1] = radius * np.sin(ang), radius * (1 - np.cos(ang))
    ego[:, PlanState.HEADING] = np.arctan2(np.sin(ang), np.cos(ang))
    ego[:, PlanState.SPEED] = v
    ego[:, PlanState.CURVATURE] = 1 / radius
    res = comfort(ego, DT)
    assert not res.comfortable
    assert not res.within[ComfortCheck.LAT_ACCEL]
    assert res.worst[ComfortCheck.LAT_ACCEL] == pytest.approx(v ** 2 / radius)
    assert not res.within[ComfortCheck.YAW_RATE] and res.worst[ComfortCheck.YAW_RATE] == pytest.approx(v / radius)


def test_a_jump_from_the_current_state_counts_as_jerk():
    ego = plan(10.0)
    now = ego[0].copy()
    now[PlanState.ACCEL] = 3.0  # the plan drops the current 3 m/s^2 at once
    assert comfort(ego, DT).comfortable and not comfort(ego, DT, initial_state=now).comfortable


# ------------------------------------------------------------ drivable area
@pytest.fixture(scope="module")
def straight_route():
    ds = TFDDataset(FIXTURE)
    scene = build_samples(ds.load("10001", "train"), segment_map(ds.hdmap("yizhuang#1-1"))).samples[0].scene
    return scene, ego_route(scene)


@pytest.mark.parametrize("offset, ok", [(0.0, True), (1.0, True), (-1.0, True), (1.3, False), (-1.6, False)])
def test_drivable_area_corridor_with_nuplans_tolerance(straight_route, offset, ok):
    scene, route = straight_route
    s = route.ego_s + 8.0 * T
    xy, heading = route.frenet.to_cartesian(s, np.full(F, offset))
    ego = np.zeros((F, len(PlanState)))
    ego[:, :2], ego[:, PlanState.HEADING], ego[:, PlanState.SPEED] = xy, heading, 8.0
    exact = drivable_area_compliance(ego, EGO, route)
    fast = drivable_area_compliance(ego, EGO, route, frenet=(s, np.full(F, offset)))
    assert bool(exact.compliant) == ok and bool(fast.compliant) == ok
    expected = max(abs(offset) + 0.95 - 1.75, 0.0)  # corners 0.95 m off the centre line, lane half-width 1.75 m
    assert exact.max_violation == pytest.approx(expected, abs=0.02)
    assert fast.max_violation == pytest.approx(exact.max_violation, abs=1e-6)


def test_drivable_area_on_the_map_allows_the_neighbour_lane(straight_route):
    scene, route = straight_route
    s = route.ego_s + 8.0 * T
    xy, heading = route.frenet.to_cartesian(s, np.full(F, 3.5))  # the opposing lane, still on the road
    ego = np.zeros((F, len(PlanState)))
    ego[:, :2], ego[:, PlanState.HEADING] = xy, heading
    assert not drivable_area_compliance(ego, EGO, route).compliant
    assert drivable_area_compliance(ego, EGO, scene.map).compliant
    off = ego.copy()
    off[:, 0] += 30.0  # far into the verge
    res = drivable_area_compliance(off, EGO, scene.map)
    assert not res.compliant and res.max_violation > 10.0


# ---------------------------------------------------------- progress and the rest
def test_progress_is_normalised_by_the_best_passing_candidate():
    raw = np.array([10.0, 20.0, 40.0, 5.0])
    np.testing.assert_allclose(normalized_progress(raw), [0.25, 0.5, 1.0, 0.125])
    np.testing.assert_allclose(normalized_progress(raw, np.array([1, 1, 0, 1])), [0.5, 1.0, 1.0, 0.25])
    np.testing.assert_allclose(normalized_progress(np.array([0.05, 0.0]), np.array([1, 0])), [1.0, 0.0])
    np.testing.assert_allclose(progress(np.array([[1.0, 3.0], [1.0, 9.0]]), 1.0), [2.0, 8.0])


def test_lane_centring_and_red_light():
    assert lane_centring(np.array([[0.5, -0.5], [0.0, 0.0]])).tolist() == [0.5, 0.0]
    s = np.array([[10.0, 15.0, 20.0], [10.0, 12.0, 13.0]])
    np.testing.assert_array_equal(red_light_violation(s, 16.0, 4.0), [True, False])
    np.testing.assert_array_equal(red_light_violation(s, None, 4.0), [False, False])
    np.testing.assert_array_equal(red_light_violation(s, 11.0, 4.0, s_start=10.0), [False, False])  # already over
