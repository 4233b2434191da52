"""coplan.sim.closed_loop: the replanning loop with held plans, SUMO-driven egos, look-aheads, failures."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("libsumo")
pytest.importorskip("sumolib")

from coplan.errors import ConfigError  # noqa: E402
from coplan.sim.closed_loop import (ClosedLoopConfig, EgoDriver, Scenario, network_files,  # noqa: E402
                                    route_lane_chain, run_episode)
from coplan.sim.traffic import DemandConfig, EgoSpec  # noqa: E402
from coplan.data.v2x import V2XLinkConfig  # noqa: E402
from coplan.types import AgentState, PlanState, Trajectory  # noqa: E402

#: the dataset's traffic without pedestrians, a 6 s pre-roll and a patient ego: the closed loop before the
#: scenario categories, whose settings these tests were written against
_PLAIN = DemandConfig(pedestrian_rate=0.0)
_LEGACY = ClosedLoopConfig(pre_roll=6.0, ego=EgoSpec())


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
    return tmp_path_factory.mktemp("nets")


def _straight(nets, preset="t_junction"):
    """A straight-through scenario of ``preset`` (its major road: no light, no turn)."""
    route = {"t_junction": ("E_approach", "E_in", "W_out"), "priority_4way": ("N_in", "S_out")}[preset]
    return Scenario(index=0, seed=16833399, category="custom", net=preset, route=route, turn="s", duration=15.0,
                    demand=_PLAIN)


def test_route_lane_chain_takes_the_turn_bay_for_a_left_turn(nets):
    files = network_files("signalised_4way", nets)
    xy, lanes = route_lane_chain(files.net_path, ("W_approach", "W_in", "N_out"), "W_approach_3")
    assert lanes[0] == "W_approach_3" and "W_in_4" in lanes and lanes[-1] == "N_out_3"
    assert np.all(np.hypot(*np.diff(xy, axis=0).T) > 0)
    with pytest.raises(ConfigError, match="no connections"):
        route_lane_chain(files.net_path, ("W_approach", "W_in", "N_out"), "W_approach_2")
    with pytest.raises(ConfigError, match="not on the route"):
        route_lane_chain(files.net_path, ("W_approach", "W_in", "N_out"), "S_in_2")


def test_sumo_driven_ego_reaches_the_goal(nets):
    trace = run_episode(EgoDriver("idm"), _straight(nets), V2XLinkConfig(), _LEGACY,
                        nets_dir=nets)
    assert trace.reached_goal and not trace.failed and trace.reason == "goal reached"
    assert trace.plan_times.size == 0 and trace.duration < 15.0
    truth = trace.truth
    i = truth.ego_index
    assert truth.present[i].all() and truth.num_frames == trace.tls_distance.shape[0]
    assert np.isnan(trace.tls_distance).all()  # an unsignalised junction
    assert np.isfinite(trace.lane_width).all() and (trace.lane_width > 2.5).all()
    speed = np.hypot(*truth.states[i, :, AgentState.VX:AgentState.VY + 1].T)
    assert speed.max() > 5.0  # SUMO drove it


def test_planner_is_called_every_replan_period_and_its_plan_is_held(nets):
    """Each plan drives straight on at its own speed (5, 6, 7, 8 m/s); between replans the ego
    runs exactly at the speed of the last plan, along the plan's rows (the first 0.1 s step of a
    5 Hz plan lies half way between the state it was made from and its first row)."""
    calls = []

    def planner(scene, goal_xy):
        k = len(calls)
        calls.append((scene.timestamp, scene.ego_state.copy(), np.asarray(goal_xy)))
        x, y, h = scene.ego_state[:3]
        v = 5.0 + k
        t = scene.dt * np.arange(1, 26)
        states = np.zeros((25, len(PlanState)))
        states[:, 0], states[:, 1] = x + v * t * np.cos(h), y + v * t * np.sin(h)
        states[:, 2], states[:, 3] = h, v
        return Trajectory(states=states, dt=scene.dt, t0=scene.timestamp)

    config = ClosedLoopConfig(duration=2.0, pre_roll=6.0, ego=EgoSpec())
    trace = run_episode(EgoDriver("const", planner), _straight(nets), V2XLinkConfig(delay=0.5), config,
                        nets_dir=nets)
    assert not trace.failed and trace.reason == "" and len(calls) == 4 and trace.plan_times.size == 4
    t0 = trace.truth.timestamps[0]
    np.testing.assert_allclose([c[0] - t0 for c in calls], [0.0, 0.5, 1.0, 1.5], atol=1e-6)
    i = trace.truth.ego_index
    speed = np.hypot(*trace.truth.states[i, :, AgentState.VX:AgentState.VY + 1].T)  # [21]
    expect = np.repeat([5.0, 6.0, 7.0, 8.0], 5)
    expect[::5] = 0.5 * (np.concatenate([[speed[0]], expect[4::5][:-1]]) + expect[::5])
    np.testing.assert_allclose(speed[1:], expect, atol=1e-3)
    for ts, state, goal in calls:  # each scene's ego is the true ego of that time
        f = int(round((ts - t0) / 0.1))
        np.testing.assert_allclose(state[:2], trace.truth.xy[i, f], atol=1e-6)
        np.testing.assert_allclose(goal, trace.goal_xy)
    assert trace.truth.num_frames == 21


def test_intentions_come_from_a_look_ahead_that_leaves_the_run_untouched(nets):
    seen = []

    def planner(scene, goal_xy):
        seen.append(scene)
        x, y, h = scene.ego_state[:3]
        t = scene.dt * np.arange(1, 26)
        states = np.zeros((25, len(PlanState)))
        states[:, 0], states[:, 1], states[:, 2], states[:, 3] = x + 8 * t * np.cos(h), y + 8 * t * np.sin(h), h, 8
        return Trajectory(states=states, dt=scene.dt, t0=scene.timestamp)

    scenario = _straight(nets, "priority_4way")
    trace = run_episode(EgoDriver("full", planner, intentions=True), scenario, V2XLinkConfig(delay=0.5),
                        ClosedLoopConfig(duration=1.0, pre_roll=6.0, ego=EgoSpec()), nets_dir=nets)
    assert not trace.failed and len(seen) == 2
    with_pred = [s for s in seen if s.infra_prediction is not None]
    assert with_pred
    for scene in with_pred:
        ids = set(scene.infra_prediction.agent_ids.tolist())
        assert ids <= set(scene.fused.ids.tolist()) and scene.fused.ids[scene.ego_index] not in ids
    i = trace.truth.ego_index
    assert trace.truth.num_frames == 11 and np.allclose(np.diff(trace.truth.timestamps), 0.1)
    speed = np.hypot(*trace.truth.states[i, 2:, AgentState.VX:AgentState.VY + 1].T)
    np.testing.assert_allclose(speed, 8.0, atol=1e-3)  # the look-ahead's states were loaded back
    # the same scenario without intentions: the ego's own motion is the same
    other = run_episode(EgoDriver("plain", planner), scenario, V2XLinkConfig(delay=0.5),
                        ClosedLoopConfig(duration=1.0, pre_roll=6.0, ego=EgoSpec()), nets_dir=nets)
    j = other.truth.ego_index
    np.testing.assert_allclose(other.truth.xy[j], trace.truth.xy[i], atol=1e-6)


def test_failures_end_the_episode_as_failed(nets):
    def raising(scene, goal_xy):
        raise RuntimeError("no route today")

    trace = run_episode(EgoDriver("raise", raising), _straight(nets), V2XLinkConfig(), ClosedLoopConfig(duration=1.0),
                        nets_dir=nets)
    assert trace.failed and trace.error_type == "RuntimeError" and "no route today" in trace.reason

    def jumping(scene, goal_xy):
        x, y, h = scene.ego_state[:3]
        return np.tile([x + 50.0, y, h, 10.0], (25, 1))

    trace = run_episode(EgoDriver("jump", jumping), _straight(nets), V2XLinkConfig(), ClosedLoopConfig(duration=1.0),
                        nets_dir=nets)
    assert trace.failed and trace.error_type == "PlanJumpError" and not trace.reached_goal
    with pytest.raises(ConfigError, match="intentions"):
        EgoDriver("bad", None, intentions=True)
    with pytest.raises(ConfigError, match="replan_period"):
        ClosedLoopConfig(replan_period=0.25)


def test_planner_through_a_turn_bay_taper_and_a_left_turn_keeps_feasible_candidates(nets):
    # signalised_4way, left turn: the route runs through the turn bay's taper (a 3.5 m lane shift over
    # 8 m) and SUMO's junction lanes (straight pieces meeting at corners). Their polyline corners used to
    # give curvature spikes (0.3-0.9 1/m) that 226 of 241 candidates broke; the ego then took the
    # emergency stop, braked straight off the bay and SUMO could not place it on its lanes.
    import coplan
    from coplan.route import ego_route
    from planners.scoring import Metric

    cfg = coplan.PlanConfig()
    kappa, feasible, fallback = [], [], []

    def planner(scene, goal):
        route = ego_route(scene, goal_xy=goal, lookahead=cfg.route_lookahead)
        kappa.append(float(np.abs(route.frenet.curvature_at(route.s)).max()))
        result = coplan.plan(scene, config=cfg, goal_xy=goal)
        feasible.append(float(result.scores[:, Metric.FEASIBLE].mean()))
        fallback.append(result.solver.fallback_reason is not None and "no candidate" in result.solver.fallback_reason)
        return result.trajectory

    scenario = Scenario(index=0, seed=821348062, category="custom", net="signalised_4way",
                        route=("W_approach", "W_in", "N_out"), turn="l", duration=15.0, demand=_PLAIN)
    trace = run_episode(EgoDriver("a", planner=planner), scenario, V2XLinkConfig(), _LEGACY,
                        nets_dir=nets)
    assert not trace.failed, trace.reason
    assert max(kappa) <= cfg.lattice.max_curvature  # the smoothed reference is drivable everywhere
    # the first replans meet the taper at 12 m/s: nothing but braking is drivable there (v^2 k > 4 m/s^2)
    later = slice(4, None)
    assert np.median(feasible[later]) > 0.5 and np.mean(fallback[later]) < 0.25
    assert np.nanmax(np.abs(trace.lane_lateral) - 0.5 * trace.lane_width) < 0.5  # it stays on its lanes


def test_oracle_scenes_hold_the_true_future_of_the_others(nets):
    """With ``ground_truth_future`` each scene's ``future`` is the look-ahead's truth at the scene's
    5 Hz future steps, matched to the fused tracks by their sensor ids; the vehicles' futures are
    what then happens (the ego cruises as the look-ahead assumes), the ego's own row is not valid."""
    seen = []

    def planner(scene, goal_xy):
        seen.append(scene)
        x, y, h = scene.ego_state[:3]
        v = float(np.hypot(*scene.ego_state[3:5]))
        t = scene.dt * np.arange(1, 26)
        states = np.zeros((25, len(PlanState)))
        states[:, 0], states[:, 1], states[:, 2], states[:, 3] = x + v * t * np.cos(h), y + v * t * np.sin(h), h, v
        return Trajectory(states=states, dt=scene.dt, t0=scene.timestamp)

    trace = run_episode(EgoDriver("o", planner, ground_truth_future=True), _straight(nets, "priority_4way"),
                        V2XLinkConfig(delay=0.5), ClosedLoopConfig(duration=2.0, pre_roll=6.0, ego=EgoSpec()), nets_dir=nets)
    assert not trace.failed and trace.lookahead_times.size == len(seen) == 4
    truth, t0 = trace.truth, trace.truth.timestamps[0]
    checked = 0
    for scene in seen[:2]:  # their 5 s futures lie within the recorded episode only in part
        assert scene.future.shape == (scene.fused.num_agents, 25, 2) and not scene.future_valid[scene.ego_index].any()
        assert scene.infra_prediction is None  # the oracle's scenes carry no intentions
        now = int(round((scene.timestamp - t0) / 0.1))
        for i in np.flatnonzero(scene.future_valid.any(axis=1) & scene.fused.valid[:, -1]):
            d = np.where(truth.present[:, now], np.hypot(*(truth.xy[:, now] - scene.fused.states[i, -1, :2]).T), np.inf)
            a = int(np.argmin(d))
            if d[a] > 1.5 or truth.types[a] != 0:  # vehicles seen now only: pedestrians do not reload exactly
                continue
            for k in np.flatnonzero(scene.future_valid[i]):
                f = int(round((scene.timestamp + 0.2 * (k + 1) - t0) / 0.1))
                if f < truth.num_frames and truth.present[a, f]:
                    assert np.hypot(*(scene.future[i, k] - truth.xy[a, f])) < 0.5
                    checked += 1
    assert checked > 20
