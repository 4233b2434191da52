"""Routes that change lanes, goals off the lane graph and goals beside a crossing lane, on constructed maps.

The maps are built as HD maps (``coplan.data.hdmap.Lane``) and cut by ``segment_map``, so the
lane graph, its LEFT / RIGHT neighbour edges and the lane boundaries are the ones a real map
gives. Lanes are 3.5 m wide (boundaries 1.75 m each side of the centreline).
"""
from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from coplan.candidates import CandidateKind, LatticeConfig, generate_candidates
from coplan.data import segment_map
from coplan.data.hdmap import HDMap, Lane
from coplan.errors import RouteError, RouteWarning
from coplan.route import RouteConfig, ego_route
from coplan.types import AgentTracks, LaneType, Provenance, Scene, Tag, TrafficLights, TurnDirection

T, DT = 16, 0.2
HALF = 1.75  # [m] half the lane width


def lane(lane_id, centre, *, left=None, right=None, successors=(), predecessors=()) -> Lane:
    """A lane with boundaries HALF to each side of its centreline [N,2] (straight pieces)."""
    c = np.asarray(centre, dtype=np.float64)
    tangent = np.gradient(c, axis=0)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], -1) / np.linalg.norm(tangent, axis=1, keepdims=True)
    return Lane(id=lane_id, has_traffic_control=False, lane_type=LaneType.CITY_DRIVING,
                turn_direction=TurnDirection.NONE, is_intersection=False, l_neighbor_id=left, r_neighbor_id=right,
                predecessors=tuple(predecessors), successors=tuple(successors), centerline=c,
                left_boundary=c + HALF * normal, right_boundary=c - HALF * normal)


def line(x0, x1, y, n=None):
    """[N,2] a straight centreline along +x at height y (1 m spacing)."""
    x = np.linspace(x0, x1, n or int(abs(x1 - x0)) + 1)
    return np.stack([x, np.full_like(x, y)], -1)


def map_of(*lanes):
    return segment_map(HDMap(lanes={ln.id: ln for ln in lanes}, stop_lines={}, crosswalks={}, junctions={}))


def scene_on(map_data, xy, heading=0.0, speed=8.0, t0=0.0) -> Scene:
    """A validated scene with the ego alone on ``map_data``: a constant-velocity history ending at ``xy``."""
    d = np.array([np.cos(heading), np.sin(heading)])
    back = (np.arange(T) - (T - 1)) * DT
    pos = np.asarray(xy, float) + back[:, None] * speed * d
    states = np.concatenate([pos, np.full((T, 1), heading), np.tile(speed * d, (T, 1))], -1)[None]
    tracks = AgentTracks(ids=np.array(["ego"]), types=np.zeros(1, np.int8), sub_types=np.zeros(1, np.int8),
                         tags=np.array([Tag.AV], np.int8), sizes=np.array([[4.5, 1.9, 1.5]]), states=states,
                         z=np.zeros((1, T)), valid=np.ones((1, T), bool), timestamps=t0 + DT * np.arange(T))
    return Scene(scene_id="lanes@0", city="test", vehicle=tracks, infrastructure=AgentTracks.empty(tracks.timestamps),
                 fused=tracks, provenance=np.full((1, T), Provenance.VEHICLE, np.int8),
                 infra_partner=np.full(1, -1, np.int32), ego_index=0, map=map_data,
                 traffic_lights=TrafficLights.empty(T), target_indices=np.zeros(0, np.int32), dt=DT).validate()


@pytest.fixture(scope="module")
def two_lanes():
    """A right lane R (y = 0) that ends at x = 100 and a left lane L (y = 3.5) to x = 250, neighbours."""
    return map_of(lane("R", line(0.0, 100.0, 0.0), left="L"), lane("L", line(0.0, 250.0, 2 * HALF), right="R"))


GOAL_LEFT = np.array([130.0, 2 * HALF])  # on L, 30 m past the end of R


# ------------------------------------------------------------------ route level
def test_goal_one_lane_to_the_left_is_reached_with_a_lane_change(two_lanes):
    scene = scene_on(two_lanes, (10.0, 0.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RouteWarning)  # reached, not projected
        route = ego_route(scene, goal_xy=GOAL_LEFT)
    change = route.lane_change
    assert change is not None and change.lanes == 1 and change.lane_ids == ("R",)
    assert set(route.lane_ids) == {"L"}  # the reference is the target lane ...
    assert route.ego_d == pytest.approx(-2 * HALF, abs=1e-6)  # ... and the ego starts one lane to its right
    assert change.offset == pytest.approx(-2 * HALF, abs=1e-6)
    np.testing.assert_allclose(route.polyline[:, 1], 2 * HALF, atol=1e-6)
    s_goal, d_goal = route.frenet.project(GOAL_LEFT)
    assert abs(float(d_goal)) < 1e-6 and float(s_goal) > route.ego_s
    # the corridor covers both lanes while R lasts (to x = 100), then L alone
    assert change.end_s == pytest.approx(route.ego_s + 90.0, abs=0.6)
    left, right = route.width_at(np.array([route.ego_s, route.ego_s + 80.0, route.ego_s + 100.0]))
    np.testing.assert_allclose(left, HALF, atol=1e-6)
    np.testing.assert_allclose(right, [3 * HALF, 3 * HALF, HALF], atol=1e-6)
    # without lane changes the goal is not on any lane the ego can follow: projected onto R's end
    with pytest.warns(RouteWarning, match="lies on lane\\(s\\) L, which cannot be reached"):
        stay = ego_route(scene, goal_xy=GOAL_LEFT, config=RouteConfig(lane_changes=False))
    assert stay.lane_change is None and set(stay.lane_ids) == {"R"}


def test_route_without_a_goal_keeps_its_lane(two_lanes):
    route = ego_route(scene_on(two_lanes, (10.0, 0.0)))
    assert route.lane_change is None and set(route.lane_ids) == {"R"} and abs(route.ego_d) < 1e-6


def test_lane_change_toward_a_lane_that_begins_ahead_follows_the_ego_lane_sideways():
    # L begins at x = 40 (a lane added on the left); the reference reaches back from there as R shifted
    m = map_of(lane("R", line(0.0, 200.0, 0.0), left="L"), lane("L", line(40.0, 200.0, 2 * HALF), right="R"))
    route = ego_route(scene_on(m, (20.0, 0.0)), goal_xy=np.array([150.0, 2 * HALF]))
    assert route.lane_change is not None and route.lane_change.lanes == 1
    assert route.polyline[0, 0] == pytest.approx(10.0, abs=1e-6)  # behind = 10 m behind the ego
    np.testing.assert_allclose(route.polyline[:, 1], 2 * HALF, atol=1e-6)
    # before L begins the corridor is R alone: the reference lies outside it (left width < 0)
    left, right = route.width_at(route.frenet.project(np.array([[30.0, 2 * HALF], [60.0, 2 * HALF]]))[0])
    np.testing.assert_allclose(left, [-HALF, HALF], atol=1e-6)
    np.testing.assert_allclose(right, [3 * HALF, 3 * HALF], atol=1e-6)


def test_a_map_that_names_no_neighbour_allows_no_lane_change():
    m = map_of(lane("R", line(0.0, 100.0, 0.0)), lane("L", line(0.0, 250.0, 2 * HALF)))
    with pytest.warns(RouteWarning, match="cannot be reached"):
        route = ego_route(scene_on(m, (10.0, 0.0)), goal_xy=GOAL_LEFT)
    assert route.lane_change is None and set(route.lane_ids) == {"R"}


# --------------------------------------------------------------- the lattice on it
def test_lattice_offers_change_and_stay_candidates_on_a_lane_change_route(two_lanes):
    scene = scene_on(two_lanes, (10.0, 0.0))
    route = ego_route(scene, goal_xy=GOAL_LEFT)
    for cfg in (LatticeConfig(), LatticeConfig.standard(), LatticeConfig.compact()):
        cands = generate_candidates(scene, route, cfg)
        lab = cands.labels
        moving = lab.kind != CandidateKind.EMERGENCY
        change, stay = moving & lab.lane_change, moving & ~lab.lane_change
        keep_change = set(np.round(lab.terminal_offset[change & (lab.kind == CandidateKind.KEEP)], 6))
        assert keep_change == set(cfg.keep_change_offsets)
        np.testing.assert_allclose(lab.terminal_offset[stay], -2 * HALF, atol=1e-6)
        n_speeds = cfg.speed_grid(8.0).size
        assert (stay & (lab.kind == CandidateKind.KEEP)).sum() == n_speeds * len(cfg.horizons)
        assert cands.num_candidates <= (cfg.max_candidates or np.inf)
        # both kinds are drivable: every corner of the feasible ones stays in the corridor
        assert (cands.feasible & change).any() and (cands.feasible & stay).any()
        left, right = route.width_at(cands.s)
        inside = (cands.d <= left - 0.5 * route.ego_width + 1e-6) & (-cands.d <= right - 0.5 * route.ego_width + 1e-6)
        assert inside[cands.feasible & change].all() and inside[cands.feasible & stay].all()
        names = lab.names
        assert any(n.endswith("+ lane change") for n in names) and "keep+lane_change" in lab.kinds
    # on a route without a change nothing is labelled a lane change
    plain = generate_candidates(scene, ego_route(scene), LatticeConfig())
    assert not plain.labels.lane_change.any() and plain.select(np.arange(5)).labels.lane_change.shape == (5,)


# ---------------------------------------------------------------- goals off the graph
def test_goal_off_the_lane_graph_is_projected_onto_the_nearest_reachable_lane_point(two_lanes):
    scene = scene_on(two_lanes, (10.0, 0.0))
    goal = np.array([60.0, -9.0])  # 9 m right of R, beyond RouteConfig.goal_radius (5 m)
    with pytest.warns(RouteWarning, match=r"goal \(60.00, -9.00\) is 9.0 m from the nearest lane \(off the lane "
                                          r"graph.*\(60.00, 0.00\) on lane R, 9.0 m from the goal"):
        route = ego_route(scene, goal_xy=goal)
    assert route.lane_change is None and set(route.lane_ids) == {"R"}
    s, d = route.frenet.project(np.array([60.0, 0.0]))
    assert abs(float(d)) < 1e-6 and float(s) > route.ego_s


def test_goal_that_no_reachable_lane_comes_near_still_raises(two_lanes):
    scene = scene_on(two_lanes, (10.0, 0.0))
    with pytest.raises(RouteError, match=r"no route: goal \(500.00, 500.00\) is .* no lane point the ego can reach "
                                         r"is within RouteConfig.goal_projection_radius = 50 m"):
        ego_route(scene, goal_xy=np.array([500.0, 500.0]))
    # behind the ego: R behind it cannot be reached, and the nearest point ahead is 70 m away
    scene_far = scene_on(two_lanes, (80.0, 0.0))
    with pytest.raises(RouteError, match="which cannot be reached .*the nearest is 70.0 m away"):
        ego_route(scene_far, goal_xy=np.array([10.0, 0.0]), config=RouteConfig(lane_changes=False))
    # a radius that admits it projects instead
    with pytest.warns(RouteWarning):
        ego_route(scene_far, goal_xy=np.array([10.0, 0.0]),
                  config=RouteConfig(lane_changes=False, goal_projection_radius=80.0))


def test_a_goal_set_routes_to_the_point_it_can_reach():
    m = map_of(lane("E", line(0.0, 120.0, 0.0)), lane("N", np.stack([np.full(61, 60.0), np.linspace(-30, 30, 61)], -1)))
    scene = scene_on(m, (10.0, 0.0))
    goals = np.array([[60.0, 25.0], [100.0, 0.0]])  # on the crossing lane (not connected), on the ego's lane
    with warnings.catch_warnings():
        warnings.simplefilter("error", RouteWarning)
        route = ego_route(scene, goal_xy=goals)
    assert set(route.lane_ids) == {"E"}
    with pytest.raises(Exception, match="goal_xy must be 2 finite numbers"):
        ego_route(scene, goal_xy=np.zeros((2, 3)))


# ------------------------------------------------------- a goal next to a crossing lane
def test_goal_overlapping_the_ego_lane_next_to_a_crossing_lane_is_matched_to_the_ego_lane():
    # E runs east along y = 0; C crosses it northwards at x = 50, not connected to E
    crossing = np.stack([np.full(101, 50.0), np.linspace(-50.0, 50.0, 101)], -1)
    m = map_of(lane("E", line(0.0, 150.0, 0.0)), lane("C", crossing))
    scene = scene_on(m, (10.0, 0.0))
    goal = np.array([50.21, 1.3])  # inside E (1.3 m < 1.75 m), 0.21 m from C's centreline
    with warnings.catch_warnings():
        warnings.simplefilter("error", RouteWarning)  # matched to E: no projection
        route = ego_route(scene, goal_xy=goal)
    assert set(route.lane_ids) == {"E"}
    s, d = route.frenet.project(goal)
    assert float(d) == pytest.approx(1.3, abs=1e-6) and float(s) > route.ego_s
    # a goal just outside E (2.0 m off its centre) is C's alone: that lane cannot be reached
    with pytest.warns(RouteWarning, match="lies on lane\\(s\\) C, which cannot be reached"):
        ego_route(scene, goal_xy=np.array([50.21, 2.0]))


def test_config_validates_the_new_fields():
    with pytest.raises(Exception, match="RouteConfig.goal_projection_radius must be > 0"):
        RouteConfig(goal_projection_radius=0.0)
    with pytest.raises(Exception, match="RouteConfig.lane_change_cost must be >= 0"):
        RouteConfig(lane_change_cost=-1.0)
    with pytest.raises(Exception, match="LatticeConfig.change_offsets must be None or non-empty"):
        LatticeConfig(change_offsets=())
    assert dataclasses.replace(LatticeConfig.compact(), stay_offsets=()).max_candidates == 31


# ------------------------------------------------------------------- driving it
def _rolled(scene: Scene, plan, t: float = 0.5) -> Scene:
    """The scene ``t`` seconds on, the ego moved along ``plan`` (linear between its samples), open loop."""
    st = plan.states
    times = plan.dt * np.arange(1, st.shape[0] + 1)
    x, y, speed = (float(np.interp(t, times, st[:, k])) for k in (0, 1, 3))
    i = int(np.searchsorted(times, t))
    h0, h1 = st[i - 1, 2], st[i, 2]
    heading = float(h0 + (t - times[i - 1]) / plan.dt * np.angle(np.exp(1j * (h1 - h0))))
    return scene_on(scene.map, (x, y), heading=heading, speed=speed, t0=scene.fused.timestamps[0] + t)


def test_repeated_plans_bring_the_ego_into_the_left_lane_at_the_goal(two_lanes):
    """Replanning every 0.5 s (constant-velocity prediction, the default lattice and OSQP) from the right
    lane, which ends at x = 100, to a goal on the left lane: the ego changes lanes and is on the left
    lane's centre when it passes the goal."""
    import coplan

    scene = scene_on(two_lanes, (10.0, 0.0), speed=8.0)
    xs, ys, changed = [], [], []
    for _ in range(40):
        result = coplan.plan(scene, goal_xy=GOAL_LEFT)
        assert result.solver.fallback_reason is None
        changed.append(bool(result.candidates.states.shape[0] and
                            ego_route(scene, goal_xy=GOAL_LEFT).lane_change is not None))
        scene = _rolled(scene, result.trajectory)
        xs.append(scene.ego_state[0])
        ys.append(scene.ego_state[1])
        if xs[-1] > GOAL_LEFT[0]:
            break
    xs, ys = np.array(xs), np.array(ys)
    assert xs[-1] > GOAL_LEFT[0], f"the ego did not reach the goal in 20 s (x = {xs[-1]:.1f} m)"
    assert changed[0] and not changed[-1]  # it started with a lane change to make and ended without one
    assert abs(ys[-1] - 2 * HALF) < 0.3  # on the left lane's centre at the goal
    assert np.all(ys[xs > 100.0 - 2.0] > HALF + 0.5)  # over the lane line before the right lane ends
    assert np.all(np.diff(xs) > 0)  # it drove on throughout
