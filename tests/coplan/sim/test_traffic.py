"""coplan.sim.traffic: demand, per-driver vTypes, the libsumo run, ground truth, scene cutting."""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

libsumo = pytest.importorskip("libsumo")
pytest.importorskip("sumolib")

from coplan.errors import ConfigError, CoplanError  # noqa: E402
from coplan.sim.networks import NETWORKS, build_network  # noqa: E402
from coplan.sim.traffic import (AGENT_CLASSES, DemandConfig, DriverConfig, SumoConfig, SumoSession,  # noqa: E402
                                TruncNormal, cut_scenes, import_libsumo, net_info, prepare_run,
                                record_traffic, run_traffic)
from coplan.types import AgentType, SubType, Tag  # noqa: E402


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
    out = tmp_path_factory.mktemp("nets")
    return {name: build_network(NETWORKS[name], out) for name in ("signalised_4way", "priority_4way")}


@pytest.fixture(scope="module")
def long_run(nets):
    """A 4-minute seeded run of the signalised junction (shared by several tests)."""
    return record_traffic(nets["signalised_4way"], 240.0, seed=11, warmup=40.0)


def _session(net, folder: Path, seed: int, duration: float, demand: DemandConfig | None = None,
             drivers: DriverConfig | None = None):
    routes, kinds, sizes, _ = prepare_run(net, duration, demand=demand or DemandConfig(),
                                          drivers=drivers or DriverConfig(), seed=seed, warmup=0.0, ego=None,
                                          folder=folder)
    return SumoSession(net, routes, seed=seed, kinds=kinds, sizes=sizes)


def test_run_traffic_is_deterministic_per_seed(nets):
    net = nets["priority_4way"]
    a = run_traffic(net, 20.0, seed=4, warmup=30.0)
    b = run_traffic(net, 20.0, seed=4, warmup=30.0)
    c = run_traffic(net, 20.0, seed=5, warmup=30.0)
    assert a.num_frames == 200 and a.num_agents > 5
    assert a.ids.tolist() == b.ids.tolist()
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.present, b.present)
    assert a.routes == b.routes and a.collisions == b.collisions
    assert a.ids.tolist() != c.ids.tolist() or not np.array_equal(a.states, c.states)
    np.testing.assert_allclose(np.diff(a.timestamps), 0.1)
    assert a.timestamps[0] == pytest.approx(30.1)


def test_ground_truth_positions_are_box_centres(nets, tmp_path):
    """Centre = SUMO's front bumper moved back by half the length along the heading, which on
    a straight lane is SUMO's own lane point at ``lanePos - length / 2``."""
    checked = 0
    with _session(nets["signalised_4way"], tmp_path, seed=3, duration=120.0) as sim:
        ls = sim.libsumo
        for _ in range(12):
            sim.run_for(5.0)
            truth = sim.recorder.truth(last=1)
            for i, aid in enumerate(truth.ids.tolist()):
                if truth.types[i] == AgentType.PEDESTRIAN:
                    continue
                lane, pos = ls.vehicle.getLaneID(aid), ls.vehicle.getLanePosition(aid)
                length = truth.sizes[i, 0]
                lane_angle = ls.lane.getAngle(lane, pos)
                if lane.startswith(":") or pos < length + 0.5 or abs(
                        (ls.vehicle.getAngle(aid) - lane_angle + 180) % 360 - 180) > 0.01:
                    continue  # internal (curved) lane, or mid lane change
                front = np.array(ls.vehicle.getPosition(aid))
                x, y = truth.states[i, -1, :2]
                h = truth.states[i, -1, 2]
                np.testing.assert_allclose([x, y], front - length / 2 * np.array([np.cos(h), np.sin(h)]),
                                           atol=1e-6)
                expect = ls.simulation.convert2D(ls.vehicle.getRoadID(aid), pos - length / 2,
                                                 ls.vehicle.getLaneIndex(aid))
                assert np.hypot(x - expect[0], y - expect[1]) < 0.02, aid
                checked += 1
    assert checked > 50


def test_heading_convention_matches_motion(long_run):
    truth = long_run.truth
    xy = truth.xy
    both = truth.present[:, 1:] & truth.present[:, :-1]
    step = xy[:, 1:] - xy[:, :-1]
    speed = np.linalg.norm(step, axis=-1) / truth.dt
    vehicles = (truth.types != AgentType.PEDESTRIAN)[:, None]
    moving = both & (speed > 3.0) & vehicles
    assert moving.sum() > 2000
    motion = np.arctan2(step[..., 1], step[..., 0])
    h = truth.states[..., 2]
    mid = np.angle(np.exp(1j * h[:, 1:]) + np.exp(1j * h[:, :-1]))  # heading half-way between frames
    diff = np.angle(np.exp(1j * (motion - mid)))[moving]
    # SUMO's angle is the back-to-front chord; on the polyline lanes of a junction the
    # centre's motion and the chord differ by a few degrees, and lane changes tilt the box
    assert np.median(np.abs(diff)) < 1e-3  # [rad]
    assert np.percentile(np.abs(diff), 90) < 0.05
    assert np.percentile(np.abs(diff), 99) < 0.3
    # headings are wrapped to (-pi, pi] and the velocity points along the heading
    h = truth.states[..., 2][truth.present]
    assert h.min() > -np.pi and h.max() <= np.pi
    v = truth.states[:, 1:, 3:5][moving]
    np.testing.assert_allclose(np.arctan2(v[:, 1], v[:, 0]), truth.states[:, 1:, 2][moving], atol=1e-9)
    # an agent driving east has heading 0, north pi/2 (SUMO angle 90 / 0 deg)
    east = moving & (np.abs(step[..., 1]) < 1e-6) & (step[..., 0] > 0)
    assert east.any() and np.allclose(truth.states[:, 1:, 2][east], 0.0, atol=1e-9)


def test_classes_present(long_run):
    truth = long_run.truth
    subs = set(truth.sub_types.tolist())
    assert {int(SubType.CAR), int(SubType.CYCLIST), int(SubType.PEDESTRIAN)} <= subs
    assert subs & {int(SubType.TRUCK), int(SubType.VAN), int(SubType.BUS)}
    for aid, t, st, size in zip(truth.ids, truth.types, truth.sub_types, truth.sizes):
        kind = {"car": "car", "van": "van", "truck": "truck", "bus": "bus", "bike": "bicycle",
                "ped": "pedestrian"}[aid.split("_")[0]]
        cls = AGENT_CLASSES[kind]
        assert (t, st) == (cls.agent_type, cls.sub_type), aid
        np.testing.assert_allclose(size, [cls.length, cls.width, cls.height])
    # routes: vehicles hold their SUMO edge list, pedestrians their walk
    car = next(a for a in truth.ids if a.startswith("car_"))
    assert len(truth.routes[car]) >= 2 and all(isinstance(e, str) for e in truth.routes[car])
    assert truth.present.sum(axis=0).max() >= 20  # a busy junction
    lights = long_run.lights
    assert lights.colors.shape == (truth.num_frames, lights.lanes.size) and lights.lanes.size > 10
    assert {1, 3} <= set(np.unique(lights.colors).tolist())  # red and green both occur


def test_driver_parameters_vary_per_driver(nets, tmp_path):
    with _session(nets["signalised_4way"], tmp_path, seed=2, duration=60.0) as sim:
        ls = sim.libsumo
        sim.run_for(40.0)
        cars = [v for v in ls.vehicle.getIDList() if v.startswith("car_")]
        assert len(cars) >= 8
        values = {
            "accel": [ls.vehicle.getAccel(v) for v in cars],
            "tau": [ls.vehicle.getTau(v) for v in cars],
            "minGap": [ls.vehicle.getMinGap(v) for v in cars],
            "speedFactor": [ls.vehicle.getSpeedFactor(v) for v in cars],
            "jmTimegapMinor": [float(ls.vehicletype.getParameter(ls.vehicle.getTypeID(v),
                                                                 "junctionModel.jmTimegapMinor")) for v in cars],
        }
        for name, vals in values.items():
            assert len(set(np.round(vals, 4))) >= len(cars) - 1, name  # one draw per driver
        assert all(ls.vehicle.getTypeID(v) == f"t_{v}" for v in cars)
        d = DriverConfig()
        assert all(d.accel.low <= a <= d.accel.high for a in values["accel"])
        assert all(d.tau.low <= t <= d.tau.high for t in values["tau"])
        trucks = [v for v in ls.vehicle.getIDList() if v.startswith(("truck_", "bus_"))]
        if trucks:  # heavy vehicles accelerate less
            assert max(ls.vehicle.getAccel(v) for v in trucks) < np.median(values["accel"])


def test_truncnormal_and_configs_validate():
    draws = TruncNormal(1.0, 0.5, 0.5, 1.2).sample(np.random.default_rng(0), 2000)
    assert draws.min() >= 0.5 and draws.max() <= 1.2 and 0.8 < draws.mean() < 1.0
    with pytest.raises(ConfigError, match="DriverConfig.tau"):
        DriverConfig(tau=TruncNormal(1.0, 0.5, -1.0, 2.0))
    with pytest.raises(ConfigError, match="route_mode"):
        DemandConfig(route_mode="zigzag")
    with pytest.raises(ConfigError, match="turning_ratios"):
        DemandConfig(turning_ratios=(0.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match="vehicle_rate"):
        DemandConfig(vehicle_rate=-5.0)


def test_flow_mode_follows_turning_ratios(nets):
    info = net_info(nets["signalised_4way"])
    from coplan.sim.traffic import build_demand
    entries = build_demand(info, 3600.0, DemandConfig(route_mode="flow", turning_ratios=(0.0, 1.0, 0.0),
                                                      bicycle_rate=0.0, pedestrian_rate=0.0),
                           DriverConfig(), np.random.default_rng(1))
    assert len(entries) > 1000 and {e.turn for e in entries} == {"s"}
    entries = build_demand(info, 3600.0, DemandConfig(bicycle_rate=0.0, pedestrian_rate=0.0),
                           DriverConfig(), np.random.default_rng(1))
    turns = np.array([e.turn for e in entries])
    for t in "lsr":  # random mode: every turn about a third
        assert 0.25 < (turns == t).mean() < 0.42


def test_cut_scenes_pick_distinct_avs_and_conflicting_target(long_run, nets):
    truth = long_run.truth
    cuts = cut_scenes(truth, 10.0, rng=np.random.default_rng(0), min_agents=5, net=nets["signalised_4way"])
    assert len(cuts) >= 15
    avs = [c.ego_id for c in cuts]
    assert len(set(avs)) == len(avs)
    info = net_info(nets["signalised_4way"])
    from coplan.sim.traffic import in_junction, path_conflict
    conflicting = 0
    for c in cuts:
        w = c.truth
        assert w.num_frames == 100 and w.ego_id == c.ego_id
        e = w.ego_index
        assert w.present[e].all() and w.sub_types[e] == SubType.CAR
        assert c.tags[c.ego_id] == Tag.AV and c.tags[c.target_id] == Tag.TARGET_AGENT
        assert set(c.tags) == set(w.ids.tolist())
        assert sum(1 for t in c.tags.values() if t in (Tag.AGENT_2, Tag.AGENT_3, Tag.AGENT_4, Tag.AGENT_5)) <= 4
        if c.info["target_conflicts"]:
            conflicting += 1
            t = int(np.flatnonzero(w.ids == c.target_id)[0])
            m = w.present[t]
            # the target's path really meets the AV's inside the junction, within a few seconds
            assert path_conflict(w.xy[e], w.timestamps, w.xy[t][m], w.timestamps[m], info.junctions) is not None
            d = np.linalg.norm(w.xy[e][:, None] - w.xy[t][m][None], axis=-1)
            dt = np.abs(w.timestamps[:, None] - w.timestamps[m][None])
            inside = in_junction(w.xy[e], info.junctions, 2.0)[:, None]
            assert ((d < 2.0) & (dt <= 4.0) & inside).any()
    assert conflicting >= len(cuts) // 2
    # the same rng seed gives the same cut
    again = cut_scenes(truth, 10.0, rng=np.random.default_rng(0), min_agents=5, net=nets["signalised_4way"])
    assert [(c.ego_id, c.target_id) for c in again] == [(c.ego_id, c.target_id) for c in cuts]


def test_bad_config_errors(nets, tmp_path):
    net = nets["priority_4way"]
    with pytest.raises(ConfigError, match="step_length"):
        SumoConfig(step_length=-0.1)
    with pytest.raises(ConfigError, match="duration"):
        run_traffic(net, -5.0)
    missing = tmp_path / "nowhere.net.xml"
    with pytest.raises(ConfigError, match="nowhere.net.xml"):
        run_traffic(missing, 10.0)
    broken = tmp_path / "broken.net.xml"
    broken.write_text('<net version="1.20"><edge id="a" from="x" to="y"><lane id="a_0"', encoding="utf-8")
    with pytest.raises(ConfigError, match="broken.net.xml"):
        run_traffic(broken, 10.0)
    from coplan.sim.traffic import EgoSpec
    with pytest.raises(ConfigError, match="'no_such_edge'"):
        run_traffic(net, 10.0, ego=EgoSpec(route=("W_in", "no_such_edge")))
    with pytest.raises(ConfigError, match="does not lead to"):
        run_traffic(net, 10.0, ego=EgoSpec(route=("W_in", "W_out")))


def test_libsumo_closed_after_error(nets, tmp_path):
    net = nets["priority_4way"]
    bad_routes = tmp_path / "bad.rou.xml"
    bad_routes.write_text('<routes><vehicle id="v" depart="0" route="missing"/></routes>', encoding="utf-8")
    with pytest.raises(ConfigError, match="SUMO could not load"):
        with SumoSession(net, bad_routes):
            pass
    assert not libsumo.simulation.isLoaded()
    with pytest.raises(RuntimeError, match="boom"):
        with SumoSession(net) as sim:
            sim.run_for(1.0)
            raise RuntimeError("boom")
    assert not libsumo.simulation.isLoaded()
    with SumoSession(net) as sim:  # a new one starts normally
        with pytest.raises(CoplanError, match="already running"):
            SumoSession(net).start()
        sim.run_for(0.5)
        assert sim.time == pytest.approx(0.5)
    assert not libsumo.simulation.isLoaded()
    truth = run_traffic(net, 5.0, seed=1, warmup=5.0)
    assert truth.num_frames == 50 and not libsumo.simulation.isLoaded()


def test_missing_libsumo_names_the_packages(monkeypatch):
    monkeypatch.setitem(sys.modules, "libsumo", None)
    with pytest.raises(CoplanError, match="pip install eclipse-sumo libsumo"):
        import_libsumo()


def test_collisions_are_recorded_once_per_event(long_run):
    col = long_run.truth.collisions
    pairs = [(a, b) for _, a, b in col]
    frames = {}
    for f, a, b in col:
        if (a, b) in frames:
            assert f - frames[(a, b)] > 1  # a new event, not the same overlap again
        frames[(a, b)] = f
    assert len(pairs) < 0.5 * long_run.truth.num_agents


def test_demand_seed_fixes_demand_but_not_drivers(nets, tmp_path):
    import xml.etree.ElementTree as ET
    d = dataclasses.replace(DemandConfig(), seed=9)

    def parse(seed: int):
        folder = tmp_path / f"s{seed}"
        folder.mkdir()
        routes, *_ = prepare_run(nets["priority_4way"], 120.0, demand=d, drivers=DriverConfig(), seed=seed,
                                 warmup=0.0, ego=None, folder=folder)
        root = ET.parse(routes).getroot()
        who = [(e.get("id"), e.get("depart"), ET.tostring(e[0])) for e in root if e.tag in ("vehicle", "person")]
        types = {e.get("id"): e.get("accel") for e in root if e.tag == "vType"}
        return who, types

    who1, types1 = parse(1)
    who2, types2 = parse(2)
    assert who1 == who2 and len(who1) > 20  # same road users, departures and routes
    assert types1 != types2  # other drivers


def test_find_conflicts_equals_path_conflict_agent_by_agent(long_run, nets):
    """find_conflicts computes the ego's part once and a bounding-box test for all agents at
    once; it must give exactly what path_conflict gives for each agent on its own."""
    from coplan.sim.traffic import find_conflicts, path_conflict
    truth = long_run.truth
    junctions = net_info(nets["signalised_4way"]).junctions
    checked = found = 0
    for start in range(0, truth.num_frames - 100, 300):
        w = truth.window(start, start + 100)
        for ego in range(0, w.num_agents, 3):
            got = find_conflicts(w, ego, junctions)
            m = w.present[ego]
            want = {}
            for a in range(w.num_agents):
                if a == ego or not w.present[a].any():
                    continue
                c = path_conflict(w.xy[ego][m], w.timestamps[m], w.xy[a][w.present[a]], w.timestamps[w.present[a]],
                                  junctions)
                if c is not None:
                    want[a] = c
            assert got == want
            checked += 1
            found += bool(want)
    assert checked > 20 and found > 3
