"""coplan.sim.cosim: the ego in dataset mode, the closed loop, and the reactivity measurement."""
from __future__ import annotations

import numpy as np
import pytest

libsumo = pytest.importorskip("libsumo")
pytest.importorskip("sumolib")

from coplan.errors import ConfigError, CoplanError  # noqa: E402
from coplan.sim.cosim import (CoSimulation, NonFinitePlanError, PlanError, PlanJumpError,  # noqa: E402
                              PlanPlacementError, PlanShapeError, ReactivityConfig, measure_reactivity)
from coplan.sim.networks import NETWORKS, build_network  # noqa: E402
from coplan.sim.traffic import DemandConfig, EgoSpec, run_traffic  # noqa: E402
from coplan.types import AgentState  # noqa: E402

STRAIGHT = ("W_approach", "W_in", "E_out")  # west to east through the signalised junction


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
    out = tmp_path_factory.mktemp("nets")
    return {name: build_network(NETWORKS[name], out) for name in ("signalised_4way", "t_junction")}


def straight_plan(speed: float, rows: int = 30, dt: float = 0.1):
    """A callback keeping the ego's heading at constant ``speed`` (x, y, heading, speed rows)."""
    def callback(obs):
        x, y, h = obs.ego_state[:3]
        t = dt * np.arange(1, rows + 1)[:, None]
        return np.hstack([x + speed * t * np.cos(h), y + speed * t * np.sin(h),
                          np.full_like(t, h), np.full_like(t, speed)])
    return callback


def test_dataset_mode_ego_is_an_ordinary_vehicle(nets):
    truth = run_traffic(nets["signalised_4way"], 15.0, seed=2, warmup=5.0,
                        ego=EgoSpec(route=STRAIGHT, depart=5.0))
    assert truth.ego_id == "ego" and truth.routes["ego"] == STRAIGHT
    i = truth.ego_index
    assert truth.present[i].sum() > 100
    np.testing.assert_allclose(truth.sizes[i], [4.6, 1.85, 1.5])
    xy = truth.xy[i][truth.present[i]]
    assert np.linalg.norm(xy[-1] - xy[0]) > 30.0  # SUMO drives it


def test_closed_loop_callback_drives_ego(nets):
    with CoSimulation(nets["signalised_4way"]) as sim:
        obs = sim.reset(seed=2, ego=EgoSpec(route=STRAIGHT, depart=10.0), warmup=10.0)
        assert obs.history.ego_id == "ego" and obs.history.num_frames >= 1
        start = obs.ego_state.copy()
        result = sim.run(straight_plan(8.0), duration=6.0)
    assert not result.failed and result.reason == "" and result.steps == 60
    truth = result.truth
    i = truth.ego_index
    xy = truth.xy[i][truth.present[i]]
    assert xy.shape[0] == 61  # the reset frame and one frame per step
    expect = start[:2] + 8.0 * 0.1 * np.arange(61)[:, None] * np.array([np.cos(start[2]), np.sin(start[2])])
    np.testing.assert_allclose(xy, expect, atol=0.01)  # [m] exactly where the plan put it
    np.testing.assert_allclose(truth.states[i, 1:, AgentState.HEADING], start[2], atol=1e-6)
    speed = np.hypot(truth.states[i, 1:, AgentState.VX], truth.states[i, 1:, AgentState.VY])
    np.testing.assert_allclose(speed, 8.0, atol=0.05)
    assert result.max_tracking_error < 0.01


@pytest.mark.parametrize("mode", ["speed", "xy"])
def test_closed_loop_the_others_react_to_the_ego(nets, mode):
    """The ego runs at the commanded speed; when the plan stops it, the vehicles behind it
    queue up instead of driving through it (speed mode: SUMO keeps it on its lane)."""
    with CoSimulation(nets["signalised_4way"], mode=mode) as sim:
        sim.reset(seed=5, ego=EgoSpec(route=STRAIGHT, depart=30.0), warmup=30.0)
        go = sim.run(straight_plan(6.0), duration=3.0)
        assert not go.failed
        i = go.truth.ego_index
        assert np.hypot(*go.truth.states[i, -1, 3:5]) == pytest.approx(6.0, abs=0.05)
        stop = sim.run(lambda obs: np.tile([*obs.ego_state[:3], 0.0], (10, 1)), duration=12.0)
        assert not stop.failed and stop.ego_collisions == []
    truth = stop.truth
    i = truth.ego_index
    assert np.hypot(*truth.states[i, -1, 3:5]) < 0.1
    ego_x = truth.xy[i, -1, 0]
    behind = [a for a in range(truth.num_agents) if a != i and truth.present[a, -1]
              and truth.routes.get(truth.ids[a], ("",))[0].startswith("W_")
              and abs(truth.xy[a, -1, 1] - truth.xy[i, -1, 1]) < 2.0 and truth.xy[a, -1, 0] < ego_x]
    assert behind  # (seed 5 has a follower)
    a = max(behind, key=lambda k: truth.xy[k, -1, 0])  # the nearest follower stopped behind the ego
    assert np.hypot(*truth.states[a, -1, 3:5]) < 0.5
    assert ego_x - truth.xy[a, -1, 0] > (truth.sizes[i, 0] + truth.sizes[a, 0]) / 2


def test_closed_loop_rejects_nan_plan_and_records_failure(nets):
    calls = []

    def callback(obs):
        calls.append(obs.step)
        plan = straight_plan(8.0)(obs)
        if obs.step == 3:
            plan[0, 1] = np.nan
        return plan

    with CoSimulation(nets["signalised_4way"]) as sim:
        obs = sim.reset(seed=2, ego=EgoSpec(route=STRAIGHT, depart=10.0), warmup=10.0)
        bad = straight_plan(8.0)(obs)
        bad[2, 2] = np.inf
        with pytest.raises(NonFinitePlanError, match=r"non-finite.*row 2, column HEADING"):
            sim.step(bad)
        with pytest.raises(PlanShapeError, match=r"shape \[F, >=4\].*got shape \(5, 2\)"):
            sim.step(np.zeros((5, 2)))
        with pytest.raises(PlanShapeError, match="numeric"):
            sim.step([["a", "b", "c", "d"]])
        result = sim.run(callback, duration=5.0)
        assert result.failed and result.error_type == "NonFinitePlanError"
        assert "non-finite" in result.reason and result.steps == 3
        # the batch goes on: a new episode in the same co-simulation
        sim.reset(seed=3, ego=EgoSpec(route=STRAIGHT, depart=10.0), warmup=10.0)
        again = sim.run(straight_plan(8.0), duration=1.0)
        assert not again.failed and again.steps == 10
        crash = sim.run(lambda obs: 1 / 0, duration=1.0)
        assert crash.failed and crash.error_type == "ZeroDivisionError"
    assert issubclass(NonFinitePlanError, PlanError) and issubclass(PlanError, CoplanError)


def test_closed_loop_rejects_jump(nets):
    with CoSimulation(nets["signalised_4way"], max_step_displacement=3.0) as sim:
        obs = sim.reset(seed=2, ego=EgoSpec(route=STRAIGHT, depart=10.0), warmup=10.0)
        jump = straight_plan(8.0)(obs)
        jump[:, 0] += 50.0
        with pytest.raises(PlanJumpError, match=r"would move 5\d\.\d\d m .*max_step_displacement=3.0"):
            sim.step(jump)
        result = sim.run(lambda o: straight_plan(8.0)(o) + np.array([40.0, 0.0, 0.0, 0.0]), duration=2.0)
        assert result.failed and result.error_type == "PlanJumpError" and result.steps == 0
        assert "max_step_displacement" in result.reason
    with CoSimulation(nets["signalised_4way"], max_step_displacement=1e4) as sim:
        obs = sim.reset(seed=2, ego=EgoSpec(route=STRAIGHT, depart=10.0), warmup=10.0)
        far = straight_plan(8.0)(obs)
        far[:, 1] += 2.5e3  # far off the road: SUMO cannot place the ego among the traffic
        with pytest.raises(PlanPlacementError, match="off the road network"):
            sim.step(far)
        with pytest.raises(CoplanError, match="episode is over"):
            sim.step(straight_plan(8.0)(obs))


def test_bad_config_errors(nets, tmp_path):
    net = nets["signalised_4way"]
    with pytest.raises(ConfigError, match="step_length"):
        from coplan.sim.traffic import SumoConfig
        CoSimulation(net, sumo=SumoConfig(step_length=-0.1))
    with pytest.raises(ConfigError, match="mode"):
        CoSimulation(net, mode="teleport")
    with pytest.raises(ConfigError, match="plan_dt"):
        CoSimulation(net, plan_dt=0.0)
    with pytest.raises(ConfigError, match="missing.net.xml"):
        CoSimulation(tmp_path / "missing.net.xml")
    with pytest.raises(ConfigError, match="EgoSpec.depart"):
        EgoSpec(depart=-1.0)
    with CoSimulation(net) as sim:
        with pytest.raises(ConfigError, match="'X_in'"):
            sim.reset(seed=1, ego=EgoSpec(route=("X_in", "E_out")))
        with pytest.raises(ConfigError, match="warmup"):
            sim.reset(seed=1, ego=EgoSpec(route=STRAIGHT), warmup=-3.0)
    with pytest.raises(ConfigError, match="ReactivityConfig.horizon"):
        ReactivityConfig(horizon=-5.0)


def test_libsumo_closed_after_error(nets):
    with pytest.raises(RuntimeError, match="planner bug"):
        with CoSimulation(nets["signalised_4way"]) as sim:
            sim.reset(seed=2, ego=EgoSpec(route=STRAIGHT, depart=5.0), warmup=5.0)
            raise RuntimeError("planner bug")
    assert not libsumo.simulation.isLoaded()
    with CoSimulation(nets["signalised_4way"]) as sim:
        with pytest.raises(ConfigError):
            sim.reset(seed=2, ego=EgoSpec(route=("W_in", "nowhere")))
        assert not libsumo.simulation.isLoaded()
        sim.reset(seed=2, ego=EgoSpec(route=STRAIGHT, depart=5.0), warmup=5.0)
        assert libsumo.simulation.isLoaded()
    assert not libsumo.simulation.isLoaded()


def test_reactivity_go_vs_yield_changes_some_futures(nets):
    """Branch the same scenes (go / yield / go again) and compare the interacting agents'
    positions 5 s later: some really move by more than 1 m, and repeating a branch changes
    nothing (the change comes from the ego, not from branching)."""
    report = measure_reactivity(nets["t_junction"], range(4))
    branched = [s for s in report.scenes if not s.skipped]
    assert len(branched) >= 3
    assert report.placebo_max_shift == 0.0
    shifts = [v for s in branched for v in s.shifts.values()]
    assert max(shifts) > 1.0
    assert report.num_interacting >= 2 and report.num_changed >= 1
    assert 0.0 < report.fraction_changed <= 1.0
    for s in branched:
        assert s.ego_id is not None and s.ego_speed >= 4.0
        assert s.target is None or s.target in s.interacting
    assert "interacting scenes" in report.summary()


def test_reactivity_state_branching_matches_replay(nets):
    """Without pedestrians the branches come from saveState/loadState; they agree with
    branching by replaying the seed (to decimetres: a loaded state differs from the run it
    was saved from by a few cm, which the yield branch can amplify)."""
    demand = DemandConfig(pedestrian_rate=0.0)
    by_state = measure_reactivity(nets["t_junction"], [0, 2], demand=demand,
                                  config=ReactivityConfig(branching="state"))
    by_replay = measure_reactivity(nets["t_junction"], [0, 2], demand=demand,
                                   config=ReactivityConfig(branching="replay"))
    assert by_state.placebo_max_shift == 0.0
    for a, b in zip(by_state.scenes, by_replay.scenes):
        assert a.target == b.target and a.interacting == b.interacting
        assert set(a.shifts) == set(b.shifts)
        for aid, shift in a.shifts.items():
            assert abs(shift - b.shifts[aid]) <= 0.5 + 0.1 * shift, aid
    with pytest.raises(CoplanError, match="striping"):
        measure_reactivity(nets["t_junction"], [0], config=ReactivityConfig(branching="state"))
    assert not libsumo.simulation.isLoaded()
