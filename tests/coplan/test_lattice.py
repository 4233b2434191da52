"""Tests of the candidate lattice in coplan.candidates (the polynomial helpers are in test_candidates.py)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from coplan.candidates import (
    CandidateKind, CandidateSet, FrenetState, LatticeConfig, Limit, ego_frenet_state, generate_candidates, polyval,
)
from coplan.data import TFDDataset, build_samples, segment_map
from coplan.errors import ConfigError
from coplan.route import ego_route
from coplan.types import AgentState, LightColor, PlanState, Trajectory

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "tfd_mini"
TOL = 1e-6


@pytest.fixture(scope="module")
def samples():
    ds = TFDDataset(FIXTURE)
    m = segment_map(ds.hdmap("yizhuang#1-1"))
    split = {sid: "train" for sid in ds.scene_ids("train")} | {sid: "val" for sid in ds.scene_ids("val")}
    return {sid: build_samples(ds.load(sid, sp), m).samples for sid, sp in split.items()}


@pytest.fixture(scope="module")
def scene(samples):
    return samples["10001"][10].scene


@pytest.fixture(scope="module")
def route(scene):
    return ego_route(scene)


@pytest.fixture(scope="module")
def cands(scene, route) -> CandidateSet:
    return generate_candidates(scene, route)


def red(scene, lane_id="31003_1_-1"):
    lights = scene.traffic_lights
    colors = lights.colors.copy()
    colors[lights.lane_ids == lane_id, -1] = LightColor.RED
    return dataclasses.replace(scene, traffic_lights=dataclasses.replace(lights, colors=colors))


def at(coeffs, t, k=0):
    """Polynomial value / derivative k at per-candidate times t [C]."""
    return polyval(coeffs, np.asarray(t, dtype=np.float64)[:, None], k)[:, 0]


# ------------------------------------------------------------------ start state
def test_start_state_is_the_ego_current_state(scene, route):
    st = ego_frenet_state(scene, route)
    s, d = route.frenet.project(scene.ego_state[:2])
    assert st.s == pytest.approx(float(s), abs=TOL) and st.d == pytest.approx(float(d), abs=TOL)
    v = scene.ego_state[AgentState.VX:AgentState.VY + 1]
    kappa = float(route.frenet.curvature_at(st.s))
    assert np.hypot((1 - kappa * st.d) * st.s_dot, st.d_dot) == pytest.approx(np.hypot(*v), abs=TOL)
    hist = scene.fused.states[scene.ego_index, -2:, AgentState.VX:AgentState.VY + 1]
    accel = (hist[1] - hist[0]) / scene.dt
    assert st.accel == pytest.approx(float(accel @ v / np.hypot(*v)), abs=TOL)


def test_explicit_acceleration_overrides_the_history_estimate(scene, route):
    st = ego_frenet_state(scene, route, accel=np.array([0.0, 1.5]))  # northbound ego: +y is ahead
    assert st.s_ddot == pytest.approx(1.5, abs=1e-3) and st.accel == pytest.approx(1.5, abs=1e-3)


# ------------------------------------------------------------ boundary conditions
def test_every_candidate_starts_at_the_ego_state(cands):
    st, lab = cands.start, cands.labels
    c = cands.num_candidates
    zero = np.zeros(c)
    np.testing.assert_allclose(at(cands.lon_coefficients, zero, 0), st.s, atol=TOL)
    np.testing.assert_allclose(at(cands.lon_coefficients, zero, 1), st.s_dot, atol=TOL)
    # the lateral profile is D(sigma) in the distance driven: d_dot = D' s_dot, d_ddot = D'' s_dot^2 + D' s_ddot
    assert st.s_dot >= LatticeConfig().slow_speed  # (below it the heading, not the velocity, gives D'(0))
    np.testing.assert_allclose(at(cands.lat_coefficients, zero, 0), st.d, atol=TOL)
    np.testing.assert_allclose(at(cands.lat_coefficients, zero, 1) * st.s_dot, st.d_dot, atol=TOL)
    poly = lab.kind != CandidateKind.EMERGENCY  # the emergency stop jumps to max deceleration
    np.testing.assert_allclose(at(cands.lon_coefficients, zero, 2)[poly], st.s_ddot, atol=TOL)
    d_ddot = at(cands.lat_coefficients, zero, 2) * st.s_dot ** 2 + at(cands.lat_coefficients, zero, 1) * st.s_ddot
    np.testing.assert_allclose(d_ddot[poly], st.d_ddot, atol=TOL)


def test_keep_candidates_reach_their_terminal_speed_and_offset(cands):
    lab = cands.labels
    keep = lab.kind == CandidateKind.KEEP
    lon, lat, horizon, lat_l = cands.lon_coefficients[keep], cands.lat_coefficients[keep], lab.horizon[keep], \
        cands.lat_length[keep]
    np.testing.assert_allclose(at(lon, horizon, 1), lab.terminal_speed[keep], atol=TOL)
    np.testing.assert_allclose(at(lon, horizon, 2), 0.0, atol=TOL)
    np.testing.assert_allclose(at(lat, lat_l, 0), lab.terminal_offset[keep], atol=TOL)
    np.testing.assert_allclose(at(lat, lat_l, 1), 0.0, atol=TOL)
    np.testing.assert_allclose(at(lat, lat_l, 2), 0.0, atol=TOL)
    # a candidate that drives at least lat_length within the 5 s ends on its offset
    far = cands.s[keep, -1] - cands.start.s >= lat_l
    assert far.any()
    np.testing.assert_allclose(cands.d[keep][far, -1], lab.terminal_offset[keep][far], atol=TOL)


def test_stop_candidates_come_to_rest_at_their_stop_point(scene):
    scene = red(scene)
    route = ego_route(scene)
    cands = generate_candidates(scene, route)
    lab = cands.labels
    stop = lab.kind == CandidateKind.STOP
    assert stop.any()
    lon, horizon = cands.lon_coefficients[stop], lab.horizon[stop]
    np.testing.assert_allclose(at(lon, horizon, 0), lab.stop_s[stop], atol=TOL)
    np.testing.assert_allclose(at(lon, horizon, 1), 0.0, atol=TOL)
    np.testing.assert_allclose(at(lon, horizon, 2), 0.0, atol=TOL)
    cfg = LatticeConfig()
    red_stop = route.stop_s - cfg.stop_margin - 0.5 * route.ego_length  # the centre; the front is 1 m short
    assert np.isclose(lab.stop_s[stop], red_stop, atol=TOL).sum() == len(cfg.lateral_offsets) * len(
        cfg.stop_time_factors)


def test_samples_follow_the_polynomials_and_hold_after_the_horizon(cands):
    lab = cands.labels
    t = cands.trajectory.dt * np.arange(1, cands.trajectory.num_steps + 1)
    for i in np.flatnonzero(lab.kind != CandidateKind.EMERGENCY)[::17]:
        horizon = lab.horizon[i]
        inside = t <= horizon
        s_in = polyval(cands.lon_coefficients[i], t[inside])
        np.testing.assert_allclose(cands.s[i, inside], s_in, atol=TOL)
        s_end, v_end = polyval(cands.lon_coefficients[i], horizon), polyval(cands.lon_coefficients[i], horizon, 1)
        np.testing.assert_allclose(cands.s[i, ~inside], s_end + v_end * (t[~inside] - horizon), atol=TOL)
        sigma = cands.s[i] - cands.start.s  # the lateral profile runs in the distance driven
        inside = (sigma >= 0) & (sigma <= cands.lat_length[i])
        np.testing.assert_allclose(cands.d[i, inside], polyval(cands.lat_coefficients[i], sigma[inside]), atol=TOL)
        d_end = polyval(cands.lat_coefficients[i], cands.lat_length[i])
        np.testing.assert_allclose(cands.d[i, sigma > cands.lat_length[i]], d_end, atol=TOL)


def test_cartesian_states_sit_on_the_route_frenet_frame(cands, route):
    xy, _ = route.frenet.to_cartesian(cands.s, cands.d)
    np.testing.assert_allclose(cands.trajectory.xy, xy, atol=TOL)
    s, d = route.frenet.project(cands.trajectory.xy[::9].reshape(-1, 2))
    np.testing.assert_allclose(s, cands.s[::9].ravel(), atol=1e-5)
    np.testing.assert_allclose(d, cands.d[::9].ravel(), atol=1e-5)


def test_speed_equals_the_frenet_speed_on_a_straight_route_at_zero_offset(cands):
    # the fixture's northbound route is straight; with d = 0 and d_dot = 0 the speed is s_dot
    lab = cands.labels
    keep0 = (lab.kind == CandidateKind.KEEP) & (lab.terminal_offset == 0.0) & (lab.terminal_speed > 1.0)
    states = cands.states[keep0]
    np.testing.assert_allclose(states[..., PlanState.SPEED], cands.s_dot[keep0], atol=TOL)
    np.testing.assert_allclose(states[..., PlanState.CURVATURE], 0.0, atol=1e-9)
    np.testing.assert_allclose(states[..., PlanState.HEADING], np.pi / 2, atol=1e-6)


def test_heading_and_curvature_of_a_lateral_move(cands):
    lab = cands.labels
    i = int(np.flatnonzero((lab.kind == CandidateKind.KEEP) & (lab.terminal_offset == 1.0)
                           & (lab.terminal_speed > 8))[0])
    states = cands.states[i]
    steps = np.diff(cands.trajectory.xy[i], axis=0)
    mid_heading = np.arctan2(steps[:, 1], steps[:, 0])
    # heading is the tangent of the path: compare with the chord direction between samples
    np.testing.assert_allclose(0.5 * (states[1:, PlanState.HEADING] + states[:-1, PlanState.HEADING]),
                               mid_heading, atol=5e-3)
    assert states[:5, PlanState.HEADING].max() > np.pi / 2  # moving left of a northbound route turns it west
    assert np.abs(states[:, PlanState.CURVATURE]).max() > 0


# --------------------------------------------------------------- the lattice
@pytest.mark.parametrize("sid", ["10001", "10002", "10003", "10004"])
def test_default_lattice_has_at_least_200_candidates_on_fixture_scenes(samples, sid):
    scene = samples[sid][0].scene
    cands = generate_candidates(scene, ego_route(scene))
    assert cands.num_candidates >= 200
    assert cands.states.shape == (cands.num_candidates, 25, len(PlanState))
    assert isinstance(cands.trajectory, Trajectory) and cands.trajectory.dt == pytest.approx(0.2)
    assert cands.trajectory.t0 == pytest.approx(scene.timestamp)
    cands.trajectory.validate()


def test_lattice_is_the_product_of_speeds_offsets_and_horizons(cands):
    cfg = LatticeConfig()
    lab = cands.labels
    keep = lab.kind == CandidateKind.KEEP
    speeds = cfg.speed_grid(cands.start.s_dot)
    assert keep.sum() == len(speeds) * len(cfg.lateral_offsets) * len(cfg.horizons)
    assert set(np.round(lab.terminal_speed[keep], 9)) == set(np.round(speeds, 9))
    assert cands.start.s_dot in set(lab.terminal_speed[keep])  # the current speed is on the grid
    assert set(lab.horizon[keep]) == set(cfg.horizons) and set(lab.terminal_offset[keep]) == set(cfg.lateral_offsets)
    assert lab.terminal_speed[keep].max() == pytest.approx(max(cfg.speed_limit, cands.start.s_dot))


def test_emergency_stop_is_always_present_feasible_and_brakes_at_max_decel(samples):
    cfg = LatticeConfig()
    for sid in ("10001", "10003"):
        scene = samples[sid][0].scene
        cands = generate_candidates(scene, ego_route(scene), cfg)
        i = cands.emergency_index
        assert (cands.labels.kind == CandidateKind.EMERGENCY).sum() == 1
        assert cands.feasible[i] and not cands.violations[i].any()
        v0 = cands.start.s_dot
        t = cands.trajectory.dt * np.arange(1, 26)
        np.testing.assert_allclose(cands.s_dot[i], np.maximum(v0 - cfg.max_decel * t, 0.0), atol=1e-9)
        assert cands.labels.horizon[i] == pytest.approx(v0 / cfg.max_decel)
        assert cands.states[i, -1, PlanState.SPEED] == pytest.approx(0.0, abs=1e-9)


def test_emergency_stop_survives_an_impossible_config(scene, route):
    cfg = LatticeConfig(max_accel=0.01, max_decel=0.01, max_jerk=0.01)
    cands = generate_candidates(scene, route, cfg)
    assert cands.feasible.sum() == 1 and cands.feasible[cands.emergency_index]


def test_kinematic_filter_flags_hard_acceleration_and_short_stops(samples):
    scene = samples["10003"][0].scene  # the AV at 3.3 m/s after its light turned green
    cands = generate_candidates(scene, ego_route(scene))
    lab = cands.labels
    fast = (lab.kind == CandidateKind.KEEP) & (lab.terminal_speed > 13.0) & (lab.horizon == 3.0)
    assert cands.violations[fast, Limit.ACCEL].all() and not cands.feasible[fast].any()
    gentle = (lab.kind == CandidateKind.KEEP) & (np.abs(lab.terminal_speed - 5.0) < 1.0) & (lab.horizon == 5.0)
    assert cands.feasible[gentle].all()
    moving = samples["10001"][19].scene  # 9.6 m/s, 4 m from the crosswalk
    close = generate_candidates(moving, ego_route(moving))
    stops = close.labels.kind == CandidateKind.STOP
    nearest = stops & (close.labels.stop_s == close.labels.stop_s[stops].min())
    assert close.violations[nearest, Limit.DECEL].all()
    assert (close.feasible == ~close.violations.any(axis=1) | (close.labels.kind == CandidateKind.EMERGENCY)).all()


def test_stops_before_red_line_and_conflicts_only_ahead(scene):
    cfg = LatticeConfig()
    route = ego_route(red(scene))
    cands = generate_candidates(red(scene), route, cfg)
    stops = cands.labels.stop_s[cands.labels.kind == CandidateKind.STOP]
    front = cands.start.s + 0.5 * route.ego_length
    expect = {round(route.stop_s - cfg.stop_margin - 0.5 * route.ego_length, 6)}
    expect |= {round(c - cfg.stop_margin - 0.5 * route.ego_length, 6) for c in route.conflict_s
               if c <= front + cfg.stop_lookahead}
    assert set(np.round(stops, 6)) == expect
    no_conflicts = generate_candidates(scene, route, dataclasses.replace(cfg, include_conflict_stops=False))
    assert set(np.round(no_conflicts.labels.stop_s[no_conflicts.labels.kind == CandidateKind.STOP], 6)) == \
        {round(route.stop_s - cfg.stop_margin - 0.5 * route.ego_length, 6)}


def test_lateral_move_lasts_the_distance_driven_by_its_time_or_the_curvature_bound(cands):
    cfg = LatticeConfig()
    lab = cands.labels
    slow = (lab.kind == CandidateKind.STOP) | ((lab.kind == CandidateKind.KEEP) & (lab.terminal_speed < cfg.slow_speed))
    poly = lab.kind != CandidateKind.EMERGENCY
    t_lat = np.where(slow, cfg.slow_lateral_fraction * lab.horizon, lab.horizon)[poly]
    driven = at(cands.lon_coefficients[poly], t_lat, 0) - cands.start.s
    length = cands.lat_length[poly]
    assert np.all(length >= driven - TOL) and np.all(length >= cfg.min_lateral_distance - TOL)
    longer = length > driven + TOL  # the curvature bound decided: the move's own curvature is within its share
    d_pp = np.abs(polyval(cands.lat_coefficients[poly][longer], np.linspace(0, 1, 201)[None] * length[longer, None], 2))
    budget = cfg.lateral_curvature_fraction * cfg.max_curvature
    start_curv = np.abs(at(cands.lat_coefficients[poly][longer], np.zeros(int(longer.sum())), 2))
    assert np.all(d_pp.max(axis=1) <= start_curv + budget + 1e-9)
    np.testing.assert_allclose(length[~longer], driven[~longer], atol=TOL)  # at speed: the time profile's distance


def test_explicit_start_state_is_used(scene, route):
    st = FrenetState(s=route.ego_s, s_dot=5.0, s_ddot=0.0, d=0.3, d_dot=0.0, d_ddot=0.0, speed=5.0, accel=0.0,
                     heading=np.pi / 2)
    cands = generate_candidates(scene, route, start=st)
    np.testing.assert_allclose(at(cands.lon_coefficients, np.zeros(cands.num_candidates), 1), 5.0, atol=TOL)
    np.testing.assert_allclose(at(cands.lat_coefficients, np.zeros(cands.num_candidates), 0), 0.3, atol=TOL)


def test_select_keeps_every_field_aligned(cands):
    sub = cands.select(cands.feasible)
    assert sub.num_candidates == int(cands.feasible.sum())
    assert sub.feasible.all() and sub.s.shape == (sub.num_candidates, 25)
    assert sub.labels.names[0] == cands.labels.names[int(np.flatnonzero(cands.feasible)[0])]


def test_labels_describe_candidates(cands):
    names = cands.labels.names
    assert names[0].startswith("keep v=0.0 d=-1.0 T=3.0") and names[cands.emergency_index].startswith("emergency")
    assert set(cands.labels.kinds) == {"keep", "stop", "emergency"} and len(cands.labels.kinds) == cands.num_candidates


def test_explicit_speed_grid_and_small_lattice(scene, route):
    cfg = LatticeConfig(terminal_speeds=(4.0, 8.0), lateral_offsets=(0.0,), horizons=(4.0,), stop_time_factors=(1.0,))
    cands = generate_candidates(scene, route, cfg)
    keep = cands.labels.kind == CandidateKind.KEEP
    assert keep.sum() == 2 and set(cands.labels.terminal_speed[keep]) == {4.0, 8.0}


# ----------------------------------------------------------------- presets by count
@pytest.mark.parametrize("preset, bound", [(LatticeConfig.compact, 31), (LatticeConfig.standard, 127)])
def test_presets_bound_the_candidate_count_and_keep_the_emergency_stop(samples, preset, bound):
    cfg = preset()
    assert cfg.max_candidates == bound
    counts = []
    for sid in ("10001", "10002", "10003", "10004"):
        for scene in (samples[sid][0].scene, red(samples[sid][10].scene)):
            cands = generate_candidates(scene, ego_route(scene), cfg)
            counts.append(cands.num_candidates)
            assert (cands.labels.kind == CandidateKind.EMERGENCY).sum() == 1 and cands.feasible[cands.emergency_index]
            stops = np.unique(cands.labels.stop_s[cands.labels.kind == CandidateKind.STOP])
            assert stops.size <= cfg.max_stop_points
    assert max(counts) <= bound and min(counts) >= bound - 12  # "about 32 / 128": only missing stop points lower it


def test_stop_point_cap_keeps_the_red_line_then_the_nearest_conflicts(scene):
    scene_r = red(scene)
    route = ego_route(scene_r)
    full = generate_candidates(scene_r, route, LatticeConfig())
    capped = generate_candidates(scene_r, route, LatticeConfig(max_stop_points=1))
    line = round(route.stop_s - LatticeConfig().stop_margin - 0.5 * route.ego_length, 6)
    stops = lambda c: set(np.round(c.labels.stop_s[c.labels.kind == CandidateKind.STOP], 6))  # noqa: E731
    assert len(stops(full)) >= 2 and stops(capped) == {line}
    two = generate_candidates(scene_r, route, LatticeConfig(max_stop_points=2))
    assert stops(two) == {line, min(stops(full) - {line})}
    none = generate_candidates(scene_r, route, LatticeConfig(max_stop_points=0))
    assert not (none.labels.kind == CandidateKind.STOP).any()


def test_preset_overrides_and_unbounded_default():
    assert LatticeConfig.compact(max_decel=5.0).max_decel == 5.0 and LatticeConfig.compact().num_speeds == 7
    assert LatticeConfig().max_candidates is None
    small = dict(terminal_speeds=(4.0, 8.0), lateral_offsets=(0.0,), horizons=(4.0,), stop_time_factors=(1.0,),
                 max_stop_points=1)
    # the bound covers a lane-change route too: change offsets + stay offsets
    assert LatticeConfig(**small, change_offsets=(0.0,), stay_offsets=()).max_candidates == 2 * 1 * 1 + 1 * 1 * 1 + 1
    assert LatticeConfig(**small, change_offsets=(0.0,)).max_candidates == 2 * (1 + 1) * 1 + 1 * (1 + 1) * 1 + 1
    assert LatticeConfig(**small).max_candidates == 2 * (3 + 1) * 1 + 1 * (1 + 1) * 1 + 1


@pytest.mark.parametrize("kwargs, match", [
    ({"max_stop_points": -1}, "max_stop_points must be None or an integer >= 0"),
    ({"max_stop_points": 1.5}, "max_stop_points must be None or an integer >= 0"),
    ({"stop_lateral_offsets": ()}, "stop_lateral_offsets must be None or non-empty"),
    ({"horizons": (3.0, 0.0)}, "horizons and stop_time_factors must be > 0"),
    ({"max_decel": -1.0}, "max_decel must be > 0"),
    ({"terminal_speeds": (-1.0,)}, "terminal_speeds must be non-empty and >= 0"),
    ({"slow_lateral_fraction": 0.0}, "slow_lateral_fraction must be in"),
    ({"lateral_offsets": ()}, "must not be empty"),
])
def test_invalid_lattice_config_raises_config_error(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        LatticeConfig(**kwargs)


# ------------------------------------------------------------- low speed: lateral in distance
def test_ego_at_standstill_off_the_centreline_gets_candidates_that_drive_off(scene, route):
    # standing still 0.45 m left of the centreline, aligned with the lane: a lateral profile over time
    # would move the car sideways with no forward motion (unbounded curvature); over distance it
    # rejoins as the car rolls
    ego = scene.ego_state
    normal = np.array([-np.sin(ego[AgentState.HEADING]), np.cos(ego[AgentState.HEADING])])
    states = scene.fused.states.copy()
    states[scene.ego_index, -2:, :2] += 0.45 * normal
    states[scene.ego_index, -2:, AgentState.VX:AgentState.VY + 1] = 0.0
    still = dataclasses.replace(scene, fused=dataclasses.replace(scene.fused, states=states))
    route = ego_route(still)
    cands = generate_candidates(still, route)
    assert cands.start.speed == 0.0 and cands.start.d == pytest.approx(0.45, abs=0.02)
    assert not cands.violations[:, Limit.CURVATURE].any()
    keep = (cands.labels.kind == CandidateKind.KEEP) & (cands.labels.terminal_speed > 2.0)
    assert cands.feasible[keep].sum() >= 40  # (the others accelerate harder than max_accel)
    # no sideways motion without forward motion, and a bounded path curvature on every candidate
    ds = np.diff(np.concatenate([np.full((cands.num_candidates, 1), cands.start.s), cands.s], axis=1), axis=1)
    dd = np.diff(np.concatenate([np.full((cands.num_candidates, 1), cands.start.d), cands.d], axis=1), axis=1)
    assert np.all(np.abs(dd) <= 0.5 * np.abs(ds) + 1e-9)
    cfg = LatticeConfig()
    assert np.abs(cands.states[..., PlanState.CURVATURE]).max() <= (1 + cfg.lateral_curvature_fraction) * cfg.max_curvature
    # a candidate that rejoins the centre does so within its lateral length, driving
    i = int(np.flatnonzero(keep & (cands.labels.terminal_offset == 0.0) & cands.feasible)[0])
    assert cands.d[i, -1] == pytest.approx(0.0, abs=1e-6) and cands.lat_length[i] >= cfg.min_lateral_distance


def test_recorded_ego_at_standstill_off_the_centreline_leaves_standstill():
    # the CommonRoad fixture (NGSIM Peachtree): the ego waits at 0 m/s, 0.36 m off its lane's centreline;
    # with lateral profiles over time ~60 % of the candidates broke max_curvature and the plan did not move
    pytest.importorskip("commonroad")
    from coplan.sim.commonroad import load_recording

    import coplan

    rec = load_recording(Path(__file__).resolve().parents[1] / "fixtures" / "commonroad" / "USA_Peach-4_1_T-1_trimmed.xml")
    scene = rec.scene(targets="none")
    cands = generate_candidates(scene, ego_route(scene))
    assert cands.start.speed == 0.0 and abs(cands.start.d) > 0.3
    assert not cands.violations[:, Limit.CURVATURE].any()
    moving = (cands.labels.kind == CandidateKind.KEEP) & (cands.labels.terminal_speed > 1.0)
    assert cands.feasible[moving].sum() > 50
    result = coplan.plan(scene)
    assert np.linalg.norm(result.trajectory.xy[-1] - scene.ego_state[:2]) > 2.0  # it drives off
    heading = result.trajectory.states[:, PlanState.HEADING]
    assert np.abs(np.angle(np.exp(1j * (heading - scene.ego_state[AgentState.HEADING])))).max() < 0.5


def test_curvature_limit_lets_the_lane_itself_be_tighter_than_it(samples):
    # a route bending more sharply than max_curvature: following it is no violation (the car must),
    # a lateral move on top of it is
    scene = samples["10002"][0].scene
    route = ego_route(scene, goal_xy=np.array([426000.0, 4736000.0]) + np.array([-60.0, 1.75]))
    kappa = np.abs(route.frenet.curvature_at(route.s)).max()
    cfg = LatticeConfig(max_curvature=0.5 * kappa, max_lateral_accel=100.0)
    st = ego_frenet_state(scene, route)
    on_centre = dataclasses.replace(st, d=0.0, d_dot=0.0, d_ddot=0.0)  # exactly on the centreline
    cands = generate_candidates(scene, route, cfg, start=on_centre)
    lab = cands.labels
    centre = (lab.kind == CandidateKind.KEEP) & (lab.terminal_offset == 0.0)
    bends = np.abs(cands.states[..., PlanState.CURVATURE]).max(axis=1) > cfg.max_curvature
    assert (centre & bends).any()  # they follow the bend past the car's limit ...
    assert not cands.violations[centre, Limit.CURVATURE].any()  # ... which is no violation
    assert cands.violations[(lab.terminal_offset == 1.0) & (lab.kind == CandidateKind.KEEP), Limit.CURVATURE].any()
