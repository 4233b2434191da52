"""coplan.sim.scenarios: the closed-loop categories, their scripted road users and commands, occlusion."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("libsumo")
pytest.importorskip("sumolib")

from coplan.data.v2x import V2XLinkConfig  # noqa: E402
from coplan.errors import ConfigError, CoplanError  # noqa: E402
from coplan.geometry import FrenetFrame  # noqa: E402
from coplan.sim.closed_loop import ClosedLoopConfig, EgoDriver, online_context, run_episode  # noqa: E402
from coplan.sim.scenarios import (CATEGORIES, RESERVED_SEEDS, BrakeEvent, ScenarioScript, make_scenarios,  # noqa: E402
                                  network_files)
from coplan.sim.sensors import (DetectionStatus, InfrastructureSensorConfig, VehicleSensorConfig,  # noqa: E402
                                infrastructure_view, vehicle_view)
from coplan.sim.traffic import SumoSession  # noqa: E402
from coplan.types import AgentState, PlanState, Trajectory  # noqa: E402


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
    return tmp_path_factory.mktemp("nets")


def _speed(truth, aid):
    i = int(np.flatnonzero(truth.ids == aid)[0])
    return np.hypot(*truth.states[i, :, AgentState.VX:AgentState.VY + 1].T), truth.present[i]


def test_categories_take_turns_with_held_out_seeds_and_say_what_makes_them_hard(nets):
    a = make_scenarios(12, 0, nets_dir=nets)
    assert a == make_scenarios(12, 0, nets_dir=nets)
    assert [s.category for s in a] == list(CATEGORIES) * 2
    assert all(s.seed >= 10_000 and s.seed not in RESERVED_SEEDS for s in a)
    assert len({s.seed for s in a}) == 12 and a != make_scenarios(12, 1, nets_dir=nets)
    assert all(len(c.describe()) > 100 for c in CATEGORIES.values())
    counts = {c: 0 for c in CATEGORIES}
    for s in make_scenarios(200, 3, nets_dir=nets):
        counts[s.category] += 1
    assert min(counts.values()) >= 30
    only = make_scenarios(3, 0, categories=("free_run",), nets_dir=nets)
    assert {s.category for s in only} == {"free_run"}
    with pytest.raises(ConfigError, match="categories"):
        make_scenarios(1, 0, categories=("nowhere",), nets_dir=nets)
    with pytest.raises(ConfigError, match="scenarios"):
        make_scenarios(0, 0, nets_dir=nets)
    with pytest.raises(ConfigError, match="net"):
        network_files("nowhere", nets)


@pytest.mark.parametrize("category", list(CATEGORIES))
def test_each_category_builds_and_steps_deterministically(nets, category):
    """Two runs of a category's scenario give the same ground truth to the bit; its scripted road
    users are in it; a different seed gives another run."""
    first, second = make_scenarios(12, 4, nets_dir=nets)[list(CATEGORIES).index(category)::6][:2]
    config = ClosedLoopConfig(duration=4.0)
    runs = [run_episode(EgoDriver("e"), first, V2XLinkConfig(), config, nets_dir=nets) for _ in range(2)]
    a, b = runs[0].truth, runs[1].truth
    assert a.num_frames == b.num_frames > 10 and (a.ids == b.ids).all()
    assert np.array_equal(a.states, b.states) and np.array_equal(a.present, b.present)
    ids = set(a.ids.tolist())
    for actor in first.actors:
        if actor.depart < 4.0 + ClosedLoopConfig().pre_roll:
            assert actor.id in ids, actor.id
    other = run_episode(EgoDriver("e"), second, V2XLinkConfig(), config, nets_dir=nets)
    assert other.truth.num_agents != a.num_agents or not np.array_equal(other.truth.states, a.states)


def _hidden_by(truth, ego_id: str, actor: str, occluder: str, buildings, rsu):
    """Frames where ``actor`` is occluded from the vehicle, and among them those where it is seen
    once ``occluder`` is taken out of the truth, and where the infrastructure detects it."""
    quiet = dict(miss_probability=0.0, frame_drop_probability=0.0)
    veh = vehicle_view(truth, ego_id, VehicleSensorConfig(**quiet), np.random.default_rng(0), buildings)
    a = int(np.flatnonzero(truth.ids == actor)[0])
    hidden = np.flatnonzero(veh.status[a] == DetectionStatus.OCCLUDED)
    present = truth.present.copy()
    present[int(np.flatnonzero(truth.ids == occluder)[0])] = False
    without = dataclasses.replace(truth, present=present)
    veh2 = vehicle_view(without, ego_id, VehicleSensorConfig(**quiet), np.random.default_rng(0), buildings)
    inf = infrastructure_view(truth, InfrastructureSensorConfig(**quiet), np.random.default_rng(0), buildings,
                              position=rsu)
    seen_without = hidden[veh2.status[a, hidden] == DetectionStatus.DETECTED]
    infra_sees = hidden[inf.status[a, hidden] == DetectionStatus.DETECTED]
    return hidden, seen_without, infra_sees


@pytest.mark.parametrize("category, actor", [("occluded_left_turn", "oncoming_1"),
                                             ("occluded_pedestrian", "crossing_ped")])
def test_the_parked_truck_hides_the_conflict_from_the_vehicle_not_from_the_infrastructure(nets, category, actor):
    scenario = next(s for s in make_scenarios(12, 2, nets_dir=nets) if s.category == category)
    trace = run_episode(EgoDriver("e"), scenario, V2XLinkConfig(), ClosedLoopConfig(duration=12.0), nets_dir=nets)
    buildings = online_context(network_files(scenario.net, nets)).buildings
    hidden, seen_without, infra_sees = _hidden_by(trace.truth, trace.truth.ego_id, actor, "parked_truck", buildings,
                                                  scenario.rsu_position)
    assert hidden.size >= 5  # the vehicle's sensor loses it for half a second or more
    assert seen_without.size >= 0.5 * hidden.size  # ... mostly because of the truck
    assert infra_sees.size >= 0.8 * hidden.size  # the roadside unit sees it then


def test_the_lead_brakes_hard_to_a_stop_then_drives_on(nets):
    scenario = next(s for s in make_scenarios(12, 2, nets_dir=nets) if s.category == "hard_braking_lead")
    (event,) = scenario.events
    trace = run_episode(EgoDriver("e"), scenario, V2XLinkConfig(), ClosedLoopConfig(duration=12.0), nets_dir=nets)
    v, present = _speed(trace.truth, "lead")
    t = ClosedLoopConfig().pre_roll  # the trace starts at the hand-over: the scenario's t = pre_roll
    k0, k1 = int(round((event.start - t) / 0.1)), int(round((event.release - t) / 0.1))
    assert present[k0:k1 + 20].all()
    decel = -np.diff(v[k0:k1]) / 0.1
    assert decel.max() == pytest.approx(event.decel, abs=0.3)  # harder than any SUMO driver's 4-5 m/s^2
    assert v[k1 - 5:k1].max() < 0.05  # stands before the release
    assert v[k1 + 20] > v[k1] + 1.0  # and drives on after it


def test_the_impolite_driver_crosses_the_egos_route_when_the_ego_gets_there(nets):
    """The minor-road driver, who ignores the ego's right of way, is on the ego's route within 3 s of
    the ego reaching that point: a real conflict (who goes first is up to the ego)."""
    scenario = next(s for s in make_scenarios(12, 2, nets_dir=nets) if s.category == "impolite_driver")
    trace = run_episode(EgoDriver("e"), scenario, V2XLinkConfig(), ClosedLoopConfig(duration=10.0), nets_dir=nets)
    truth = trace.truth
    i, e = int(np.flatnonzero(truth.ids == "impolite")[0]), truth.ego_index
    frame = FrenetFrame(trace.route_xy)
    s_rude, d_rude = frame.project(truth.xy[i])
    s_ego = frame.project(truth.xy[e])[0]
    on_route = np.flatnonzero(truth.present[i] & truth.present[e] & (np.abs(d_rude) < 1.0))
    assert on_route.size, "the impolite driver never crosses the ego's route"
    f = int(on_route[0])
    ego_there = int(np.flatnonzero(s_ego >= s_rude[f])[0])
    assert abs(ego_there - f) * truth.dt < 3.0


def test_script_brakes_only_inside_its_window_and_checks_its_arguments(nets):
    with pytest.raises(ConfigError, match="decel"):
        BrakeEvent("lead", start=1.0, decel=0.0, release=2.0)
    with pytest.raises(ConfigError, match="start < release"):
        BrakeEvent("lead", start=2.0, decel=5.0, release=2.0)
    assert not ScenarioScript((), origin=0.0, dt=0.1)


def _cruise(scene, goal_xy):
    """Straight on at the current speed (at least 6 m/s): a plan that never reacts."""
    x, y, h = scene.ego_state[:3]
    v = max(6.0, float(np.hypot(*scene.ego_state[3:5])))
    t = scene.dt * np.arange(1, 26)
    states = np.zeros((25, len(PlanState)))
    states[:, 0], states[:, 1], states[:, 2], states[:, 3] = x + v * t * np.cos(h), y + v * t * np.sin(h), h, v
    return Trajectory(states=states, dt=scene.dt, t0=scene.timestamp)


def test_pedestrians_walk_through_look_aheads_and_the_episode_replays_bit_for_bit(nets):
    """With pedestrians walking (striping model), the intentions' look-ahead runs at every replan
    (in a forked copy of the simulation); the whole episode is a pure function of its scenario and
    plans, and a driver with a look-ahead meets exactly the traffic of one without (nothing is
    saved or loaded: SUMO's loadState re-seeded its generators and moved striping pedestrians)."""
    scenario = next(s for s in make_scenarios(12, 2, nets_dir=nets) if s.category == "occluded_pedestrian")
    config = ClosedLoopConfig(duration=3.0)
    seen = []

    def planner(scene, goal_xy):
        seen.append(scene)
        return _cruise(scene, goal_xy)

    runs = [run_episode(EgoDriver("full", planner, intentions=True), scenario, V2XLinkConfig(), config,
                        nets_dir=nets) for _ in range(2)]
    a, b = runs[0].truth, runs[1].truth
    assert not runs[0].failed and runs[0].lookahead_times.size == 6
    assert np.array_equal(a.states, b.states) and np.array_equal(a.present, b.present)
    peds = a.types == 2  # AgentType.PEDESTRIAN
    assert "crossing_ped" in a.ids[peds].tolist() and a.present[peds].all(axis=1).any()
    assert any(s.infra_prediction is not None for s in seen)
    plain = run_episode(EgoDriver("plain", _cruise), scenario, V2XLinkConfig(), config, nets_dir=nets).truth
    assert plain.ids.tolist() == a.ids.tolist() and runs[0].lookahead_times.size > 0
    np.testing.assert_array_equal(plain.states, a.states)
    np.testing.assert_array_equal(plain.present, a.present)


def test_loading_a_state_with_walking_pedestrians_needs_the_inexact_flag(nets, tmp_path):
    scenario = next(s for s in make_scenarios(12, 2, nets_dir=nets) if s.category == "occluded_pedestrian")
    from coplan.sim.traffic import prepare_run

    files = network_files(scenario.net, nets)
    actors = [dataclasses.replace(x, depart=max(0.0, 10.0 + x.depart)) for x in scenario.actors]
    routes, kinds, sizes, _ = prepare_run(files, 60.0, demand=scenario.demand, drivers=ClosedLoopConfig().drivers,
                                          seed=scenario.seed, warmup=0.0, ego=None, folder=tmp_path, extra=actors)
    with SumoSession(files, routes, seed=scenario.seed, kinds=kinds, sizes=sizes) as sim:
        sim.run_until(15.0)
        assert sim.libsumo.person.getIDCount() > 0
        token = sim.save_state(tmp_path / "state.xml")
        sim.run_for(2.0)
        with pytest.raises(CoplanError, match="striping"):
            sim.load_state(tmp_path / "state.xml", token)
        sim.load_state(tmp_path / "state.xml", token, inexact_pedestrians=True)
        assert sim.time == pytest.approx(15.0) and sim.libsumo.person.getIDCount() > 0
        sim.run_for(2.0)


def test_scripted_road_users_leave_the_generated_demand_as_it_is(nets, tmp_path):
    from coplan.sim.traffic import prepare_run

    scenario = next(s for s in make_scenarios(12, 2, nets_dir=nets) if s.category == "occluded_left_turn")
    files = network_files(scenario.net, nets)
    kw = dict(demand=scenario.demand, drivers=ClosedLoopConfig().drivers, seed=scenario.seed, warmup=0.0, ego=None)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    actors = [dataclasses.replace(x, depart=max(0.0, 26.0 + x.depart)) for x in scenario.actors]
    plain = prepare_run(files, 60.0, folder=tmp_path / "a", **kw)[0].read_text().splitlines()
    scripted = prepare_run(files, 60.0, folder=tmp_path / "b", extra=actors, **kw)[0].read_text().splitlines()
    assert [x for x in scripted if not any(f'"{a.id}"' in x or f'"t_{a.id}"' in x for a in actors)] == plain
    vehicles = [x for x in plain if x.lstrip().startswith("<vehicle")]
    assert vehicles and all('departPos="base"' in x for x in vehicles)  # generated traffic enters at the edge start
    truck = next(x for x in scripted if 'id="parked_truck"' in x)
    assert 'departLane="3"' in truck and '<stop lane="E_in_3"' in truck and 'departSpeed="0"' in truck
    with pytest.raises(ConfigError, match="collides"):
        prepare_run(files, 60.0, folder=tmp_path / "b", extra=actors + actors[:1], **kw)
