"""The CommonRoad adapter on a real (trimmed) NGSIM scenario: scenes, resampling, map, lights, plans out."""
from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("commonroad")

from commonroad.common.file_writer import CommonRoadFileWriter, OverwriteExistingFile  # noqa: E402
from commonroad.common.solution import CommonRoadSolutionReader  # noqa: E402
from commonroad.common.util import FileFormat  # noqa: E402
from commonroad.planning.planning_problem import PlanningProblemSet  # noqa: E402

import coplan  # noqa: E402
from coplan.candidates import fit_quintic_plans  # noqa: E402
from coplan.data.commonroad import (EGO_ID, commonroad_to_plan, ego_size, plan_result_to_commonroad,  # noqa: E402
                                    plan_result_to_prediction, read_scenario, scenario_map, write_solution)
from coplan.sim.commonroad import load_recording, scenario_scenes, scenario_to_scene  # noqa: E402
from coplan.errors import DataFormatError, RouteError  # noqa: E402
from coplan.types import (LaneRelation, LightColor, PlanState, Provenance, Tag, Trajectory,  # noqa: E402
                          TurnDirection)

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "commonroad" / "USA_Peach-4_1_T-1_trimmed.xml"
PP_ID = 1500
CR_COLORS = {"red": LightColor.RED, "yellow": LightColor.YELLOW, "redYellow": LightColor.RED,
             "green": LightColor.GREEN, "inactive": LightColor.UNKNOWN}


@pytest.fixture(scope="module")
def rec():
    return load_recording(FIXTURE)


@pytest.fixture(scope="module")
def scenario():
    return read_scenario(FIXTURE)


def _recorded(obstacle, step: int) -> np.ndarray | None:
    """[5] AgentState row of a recorded obstacle at a time step, as the file gives it."""
    st = obstacle.state_at_time(step)
    if st is None:
        return None
    h, v = float(st.orientation), float(st.velocity)
    return np.array([st.position[0], st.position[1], h, v * math.cos(h), v * math.sin(h)])


# ------------------------------------------------------------------------------ scenes
def test_scene_shapes_views_and_ego(rec, scenario):
    sc, problems = scenario
    scene = rec.scene()
    a = scene.fused.num_agents
    assert scene.fused.states.shape == (a, 16, 5) and scene.future.shape == (a, 25, 2)
    assert scene.future_valid.shape == (a, 25) and scene.dt == pytest.approx(0.2)
    np.testing.assert_allclose(np.diff(scene.fused.timestamps), 0.2, atol=1e-12)
    assert scene.timestamp == 0.0 and scene.scene_id == "USA_Peach-4_1_T-1@0"
    # The ego: last, tagged AV, its current row is the planning problem's initial state.
    init = problems.planning_problem_dict[PP_ID].initial_state
    assert scene.ego_index == a - 1 and scene.fused.tags[-1] == Tag.AV
    h, v = float(init.orientation), float(init.velocity)
    np.testing.assert_array_equal(scene.ego_state, [init.position[0], init.position[1], h, v * math.cos(h),
                                                    v * math.sin(h)])
    length, width, _ = ego_size()
    np.testing.assert_allclose(scene.fused.sizes[-1, :2], [length, width])
    # Its history is a constant-velocity extrapolation (standing here), marked synthetic.
    assert np.all(scene.fused.valid[-1])
    np.testing.assert_array_equal(rec.ego_synthetic_history(), [True] * 15 + [False])
    # Infrastructure view: every recorded vehicle, by obstacle id, exact; the ego is not in it.
    assert sorted(scene.infrastructure.ids.tolist()) == sorted(str(o.obstacle_id) for o in sc.dynamic_obstacles)
    assert EGO_ID not in scene.infrastructure.ids
    # Nothing was recorded before time step 0: only the current step is valid at step 0.
    assert not scene.infrastructure.valid[:, :-1].any() and scene.infrastructure.valid[:, -1].all()
    # Vehicle view: the ego's own track plus what its sensor saw; one vehicle is hidden from it
    # the whole time (filled in by the infrastructure) and 2 fused tracks in all are infrastructure-only.
    assert (scene.vehicle.tags == Tag.AV).sum() == 1
    assert scene.vehicle.num_agents < scene.fused.num_agents
    ids = rec.recorded_ids(scene)
    assert ids[-1] == EGO_ID and sorted(ids[:-1].tolist()) == sorted(scene.infrastructure.ids.tolist())
    prov_now = scene.provenance[:, -1]
    assert prov_now[-1] == Provenance.VEHICLE
    assert (prov_now == Provenance.INFRASTRUCTURE).sum() >= 1 and (prov_now == Provenance.BOTH).sum() >= 1
    hidden = scene.infra_partner[prov_now == Provenance.INFRASTRUCTURE]
    assert np.all(hidden >= 0)


def test_five_hz_resampling_is_exact(rec, scenario):
    sc, _ = scenario
    by_id = {str(o.obstacle_id): o for o in sc.dynamic_obstacles}
    step = 20
    scene = rec.scene(step)
    hist_steps = step + 2 * np.arange(-15, 1)  # 0.2 s = 2 CommonRoad steps of 0.1 s
    np.testing.assert_allclose(scene.fused.timestamps, hist_steps * 0.1, atol=1e-12)
    inf = scene.infrastructure
    checked = 0
    for i, oid in enumerate(inf.ids):
        for j, k in enumerate(hist_steps):
            want = _recorded(by_id[oid], int(k)) if k >= 0 else None
            assert inf.valid[i, j] == (want is not None)
            if want is not None:
                # Positions and velocities bit-exact; the heading goes through wrap_angle (one ulp).
                np.testing.assert_array_equal(inf.states[i, j, [0, 1, 3, 4]], want[[0, 1, 3, 4]])
                assert inf.states[i, j, 2] == pytest.approx(want[2], abs=1e-12)
                checked += 1
    assert checked == inf.num_agents * 11  # steps 0, 2, ..., 20
    # The ground-truth future of every target: the recorded positions at steps 22, 24, ..., 70.
    ids = rec.recorded_ids(scene)
    assert scene.target_indices.size == len(by_id)  # all 6 are recorded to the end (step 70)
    for t in scene.target_indices:
        want = np.array([by_id[ids[t]].state_at_time(step + 2 * (i + 1)).position for i in range(25)])
        assert scene.future_valid[t].all()
        np.testing.assert_array_equal(scene.future[t], want)
    # The ego's future is unknown (its track is synthetic after the initial state).
    assert not scene.future_valid[scene.ego_index].any()


def test_other_scenario_time_steps_are_interpolated(scenario):
    sc, problems = copy.deepcopy(scenario)
    sc.dt = 0.04  # pretend 25 Hz: 0.1 s grid points fall on every 2.5 steps
    rec = load_recording((sc, problems))
    obstacle = next(o for o in sc.dynamic_obstacles if o.obstacle_id == 154)
    row = int(np.flatnonzero(rec.truth.ids == "154")[0])
    # t = 0.2 s is step 5 exactly; t = 0.1 s is step 2.5: half way between steps 2 and 3.
    np.testing.assert_array_equal(rec.truth.states[row, rec.pad + 2], _recorded(obstacle, 5))
    a, b = _recorded(obstacle, 2), _recorded(obstacle, 3)
    np.testing.assert_allclose(rec.truth.states[row, rec.pad + 1, :2], 0.5 * (a[:2] + b[:2]), atol=1e-12)
    scene = rec.scene(5)  # 0.2 s; step 4 (0.16 s) is off the 0.1 s grid
    np.testing.assert_allclose(scene.timestamp, 0.2)
    with pytest.raises(coplan.errors.ConfigError, match="not on the 0.1 s grid"):
        rec.scene(4)


def test_targets_options(rec):
    full = rec.scene(10, targets="full_future")
    observed = rec.scene(10, targets="observed")
    none = rec.scene(10, targets="none")
    assert none.target_indices.size == 0
    assert set(rec.recorded_ids(full)[full.target_indices]) <= set(rec.recorded_ids(observed)[observed.target_indices])
    assert np.all(full.future_valid[full.target_indices])
    # Targets come first, one per recorded vehicle.
    np.testing.assert_array_equal(full.target_indices, np.arange(full.target_indices.size))
    assert len(set(rec.recorded_ids(full)[full.target_indices])) == full.target_indices.size
    # Late in the recording nobody has 5 s of future left; "observed" still scores what is left.
    late = rec.scene(40, targets="full_future")
    assert late.target_indices.size == 0
    late_obs = rec.scene(40, targets="observed")
    assert late_obs.target_indices.size == 6 and not late_obs.future_valid[late_obs.target_indices].all()
    # Scenes over the recording: full 5 s futures exist up to step 20 (70 steps recorded).
    scenes = rec.scenes(targets="full_future")
    assert [int(s.scene_id.split("@")[1]) for s in scenes] == list(range(0, 21, 2))
    with pytest.raises(coplan.errors.ConfigError, match="targets"):
        rec.scene(0, targets="everyone")


def test_same_seed_same_scene_other_seed_other_noise(rec):
    mine = rec.scene(10)
    again = scenario_to_scene(FIXTURE, time_step=10)
    np.testing.assert_array_equal(again.fused.states, mine.fused.states)
    np.testing.assert_array_equal(again.vehicle.states, mine.vehicle.states)
    other = scenario_to_scene(FIXTURE, time_step=10, seed=1)
    assert not (other.vehicle.states.shape == mine.vehicle.states.shape
                and np.array_equal(other.vehicle.states, mine.vehicle.states))
    np.testing.assert_array_equal(other.infrastructure.states, mine.infrastructure.states)  # recorded, exact


# --------------------------------------------------------------------------------- map
def test_lanes_from_lanelets(scenario):
    sc, _ = scenario
    m = scenario_map(sc)
    net = sc.lanelet_network
    assert m.lane_segments.shape[1:] == (21, 2) and m.lane_left.shape == m.lane_segments.shape
    assert set(m.lane_ids.tolist()) == {str(l.lanelet_id) for l in net.lanelets}
    first = {}
    last = {}
    for i, (lid, piece) in enumerate(zip(m.lane_ids, m.lane_piece)):
        if piece == 0:
            first[lid] = i
        last[lid] = i if piece >= m.lane_piece[last.get(lid, i)] else last[lid]
    edges = {(int(s), int(d), int(r)) for (s, d), r in zip(m.lane_edges, m.lane_edge_type)}
    for lanelet in net.lanelets:
        lid = str(lanelet.lanelet_id)
        centre = np.asarray(lanelet.center_vertices)
        np.testing.assert_allclose(m.lane_segments[first[lid], 0], centre[0], atol=1e-9)
        np.testing.assert_allclose(m.lane_segments[last[lid], -1], centre[-1], atol=1e-9)
        np.testing.assert_allclose(m.lane_left[first[lid], 0], np.asarray(lanelet.left_vertices)[0], atol=1e-9)
        for s in lanelet.successor:
            assert (last[lid], first[str(s)], LaneRelation.SUCCESSOR) in edges
        left_edges = {d for (src, d, r) in edges if src == first[lid] and r == LaneRelation.LEFT}
        if lanelet.adj_left is not None and lanelet.adj_left_same_direction:
            assert left_edges and all(m.lane_ids[d] == str(lanelet.adj_left) for d in left_edges)
        else:
            assert not left_edges  # opposite-direction adjacency is not a lane neighbour
    # Intersection lanes and their turns (the file lists them per incoming group).
    inter = net.intersections[0]
    turn_of = dict(zip(m.lane_ids.tolist(), m.turn_direction.tolist()))
    inter_of = dict(zip(m.lane_ids.tolist(), m.is_intersection.tolist()))
    for inc in inter.incomings:
        for lid in inc.outgoing_left:
            assert turn_of[str(lid)] == TurnDirection.LEFT and inter_of[str(lid)]
        for lid in inc.outgoing_right:
            assert turn_of[str(lid)] == TurnDirection.RIGHT and inter_of[str(lid)]
        for lid in inc.outgoing_straight:
            assert turn_of[str(lid)] == TurnDirection.NONE and inter_of[str(lid)]
    ctrl = dict(zip(m.lane_ids.tolist(), m.has_traffic_control.tolist()))
    assert all(ctrl[str(l.lanelet_id)] for l in net.lanelets if l.traffic_lights)
    n_stop = sum(l.stop_line is not None for l in net.lanelets)
    assert (m.polygon_type == 1).sum() == n_stop and (m.polygon_type == 2).sum() == 1  # stop lines, junction


def test_traffic_lights_follow_the_cycles(rec, scenario):
    sc, _ = scenario
    net = sc.lanelet_network
    scene = rec.scene(20)
    lights = scene.traffic_lights
    assert lights.num_signals > 0 and lights.colors.shape == (lights.num_signals, 16)
    approach = {str(s): l for l in net.lanelets if l.traffic_lights for s in l.successor}
    hist_steps = 20 + 2 * np.arange(-15, 1)
    for i, lane in enumerate(lights.lane_ids):
        src = approach[str(lane)]  # every signal row sits on a successor of a lanelet with lights
        cands = [net.find_traffic_light_by_id(t) for t in src.traffic_lights]
        got = lights.colors[i]
        assert any(np.array_equal(got, [CR_COLORS[tl.get_state_at_time_step(int(k)).value] for k in hist_steps])
                   for tl in cands)
        known = got != LightColor.UNKNOWN
        assert np.all(lights.remaining[i, known] > 0)


# ------------------------------------------------------------------------ plans out
def _check_round_trip(plan, s0):
    """plan [F,6] -> CommonRoad (0.1 s, from the initial state s0) -> back: the same states."""
    traj = plan_result_to_commonroad(plan, dt=0.1, initial_state=s0)
    states = traj.state_list
    k0 = int(round(plan.t0 / 0.1))
    assert traj.initial_time_step == k0 and len(states) == 51  # the initial state + 5 s at 0.1 s
    assert [s.time_step for s in states] == list(range(k0, k0 + 51))
    np.testing.assert_array_equal(states[0].position, s0[:2])
    wheelbase = ego_size()[2]
    for i in range(25):  # every second CommonRoad state is a plan step, exactly
        s, p = states[2 * (i + 1)], plan.states[i]
        np.testing.assert_array_equal([*s.position, s.orientation, s.velocity, s.acceleration],
                                      [p[PlanState.X], p[PlanState.Y], p[PlanState.HEADING], p[PlanState.SPEED],
                                       p[PlanState.ACCEL]])
        assert math.tan(s.steering_angle) / wheelbase == pytest.approx(p[PlanState.CURVATURE], abs=1e-12)
    mid = np.array([states[2 * i + 1].position for i in range(25)])
    ends = np.concatenate([s0[None, :2], plan.states[:, :2]])
    assert np.linalg.norm(mid - 0.5 * (ends[:-1] + ends[1:]), axis=1).max() < 0.05  # in-between states on the path
    speeds = np.concatenate([[s0[PlanState.SPEED]], plan.states[:, PlanState.SPEED]])
    np.testing.assert_allclose([states[2 * i + 1].velocity for i in range(25)], 0.5 * (speeds[:-1] + speeds[1:]),
                               atol=1e-9)  # the other fields: linear between the plan steps
    back = commonroad_to_plan(traj, dt=0.1, t0=plan.t0)
    np.testing.assert_allclose(back.states, plan.states, atol=1e-12)
    assert back.dt == pytest.approx(0.2) and back.t0 == pytest.approx(plan.t0)
    return traj


def test_round_trip_of_a_fitted_plan(rec):
    # A moving plan: the quintic fit (the training-time ego plan) of a recorded vehicle's future.
    scene = rec.scene(10)
    row = int(np.flatnonzero(rec.recorded_ids(scene) == "198")[0])
    cur = scene.fused.states[row, -1]
    states = fit_quintic_plans(cur[None], np.zeros((1, 2)), scene.future[row][None], scene.future_valid[row][None],
                               0.2)[0]
    plan = Trajectory(states=states, dt=0.2, t0=scene.timestamp)
    s0 = np.array([cur[0], cur[1], cur[2], math.hypot(cur[3], cur[4]), 0.0, 0.0])
    traj = _check_round_trip(plan, s0)
    assert traj.initial_time_step == 10
    assert np.linalg.norm(states[-1, :2] - states[0, :2]) > 10.0  # it really moves


def test_plan_to_solution_file(rec, tmp_path):
    result = coplan.plan(rec.scene())  # lane following (no goal)
    s0 = rec.ego_plan_state()
    traj = _check_round_trip(result.trajectory, s0)
    path = write_solution(tmp_path / "out", rec.scenario, rec.planning_problem_id, traj, computation_time=0.5)
    assert path.exists() and path.name.startswith("solution_KS2:SM1:USA_Peach-4_1_T-1")
    solution = CommonRoadSolutionReader.open(str(path))
    pps = solution.planning_problem_solutions[0]
    assert pps.planning_problem_id == PP_ID and pps.vehicle_model.name == "KS"
    read = pps.trajectory.state_list
    assert len(read) == 51
    for a, b in zip(read, traj.state_list):
        np.testing.assert_array_equal(a.position, b.position)
        assert (a.velocity, a.orientation, a.steering_angle, a.time_step) == \
            (b.velocity, b.orientation, b.steering_angle, b.time_step)
    prediction = plan_result_to_prediction(result, initial_state=s0)
    assert prediction.shape.length == pytest.approx(ego_size()[0])
    assert prediction.trajectory.final_state.time_step == 50


# ------------------------------------------------------------------------------ errors
def test_missing_and_unreadable_files(tmp_path):
    missing = tmp_path / "nope.xml"
    with pytest.raises(DataFormatError, match="no such CommonRoad scenario file") as info:
        load_recording(missing)
    assert info.value.path == missing
    bad = tmp_path / "bad.xml"
    bad.write_text("<commonRoad><lanelet id='1'>")
    with pytest.raises(DataFormatError, match="not a readable CommonRoad scenario") as info:
        read_scenario(bad)
    assert str(bad) in str(info.value)


def test_planning_problem_errors(scenario, tmp_path):
    sc, problems = scenario
    with pytest.raises(DataFormatError, match=r"no planning problem with id 7; the file has ids \[1500\]") as info:
        load_recording(FIXTURE, planning_problem_id=7)
    assert info.value.field == "planningProblem" and str(FIXTURE) in str(info.value)
    empty = tmp_path / "no_problem.xml"
    CommonRoadFileWriter(sc, PlanningProblemSet(), author="t", affiliation="t", source="t", tags=sc.tags,
                         file_format=FileFormat.XML).write_to_file(str(empty), OverwriteExistingFile.ALWAYS)
    with pytest.raises(DataFormatError, match="no planning problem") as info:
        load_recording(empty)
    assert info.value.path == empty and info.value.field == "planningProblem"
    # Without a planning problem an explicit ego track is enough (prediction evaluation).
    track = np.array([[k, 0.0, -0.5 * k * 0.1, -math.pi / 2, 0.0, -0.5] for k in range(0, 11)])
    scenes = scenario_scenes(empty, ego_track=track, time_steps=[10], targets="observed")
    assert len(scenes) == 1 and scenes[0].target_indices.size > 0
    np.testing.assert_allclose(scenes[0].ego_state[:2], [0.0, -0.5])


def test_ego_off_every_lanelet(scenario):
    sc, problems = copy.deepcopy(scenario)
    problems.planning_problem_dict[PP_ID].initial_state.position = np.array([500.0, 500.0])
    with pytest.raises(RouteError, match=r"planningProblem 1500/initialState/position \(500.00, 500.00\) is off "
                                         r"every lanelet"):
        load_recording((sc, problems))


def test_parked_vehicles_and_buildings(scenario):
    import shapely
    from commonroad.geometry.obstacle_shapes.rect_obstacle_shape import RectObstacleShape
    from commonroad.geometry.occupancy.polygon_occupancy import PolygonOccupancy
    from commonroad.scenario.obstacle import EnvironmentObstacle, ObstacleType, StaticObstacle
    from commonroad.scenario.state import InitialState

    sc, problems = copy.deepcopy(scenario)
    parked = StaticObstacle(9001, ObstacleType.PARKED_VEHICLE, RectObstacleShape(width=1.8, length=4.5),
                            InitialState(position=np.array([-8.0, -15.0]), orientation=-1.6, velocity=0.0,
                                         time_step=0))
    # A wall across the road 4-5 m south of the ego, which looks south: it hides everything beyond.
    wall = EnvironmentObstacle(9002, ObstacleType.BUILDING, PolygonOccupancy(
        shapely.Polygon([(-30.0, -4.0), (30.0, -4.0), (30.0, -5.0), (-30.0, -5.0)])))
    sc.add_objects([parked, wall])
    rec = load_recording((sc, problems))
    scene = rec.scene(10)
    row = list(scene.infrastructure.ids).index("9001")
    assert scene.infrastructure.valid[row].all()  # present over the whole grid, standing
    np.testing.assert_array_equal(scene.infrastructure.states[row, :, :2], np.tile([-8.0, -15.0], (16, 1)))
    np.testing.assert_array_equal(scene.infrastructure.states[row, :, 3:], 0.0)
    # The vehicle view sees nothing beyond the wall (the ego's own row aside).
    seen = scene.vehicle.valid[:, -1] & (scene.vehicle.tags != Tag.AV)
    assert np.all(scene.vehicle.states[seen, -1, 1] > -5.0)
    beyond = scene.infrastructure.valid[:, -1] & (scene.infrastructure.states[:, -1, 1] < -8.0)
    assert beyond.sum() >= 3
    without = load_recording(scenario).scene(10)
    assert (without.vehicle.states[without.vehicle.valid[:, -1], -1, 1] < -8.0).any()  # the wall did it
