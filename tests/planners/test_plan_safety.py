"""coplan.plan with the safety layer: creeping instead of holding, queues that move, the drivable-area
check of the refined plan, the hysteresis, and the emergency stop in every candidate set."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import coplan
from coplan.candidates import CandidateKind
from coplan.api.config import CreepConfig
from coplan.api.stages import check_drivable, run_stages
from coplan.types import PlanState, SolverInfo, Trajectory
from planners.metrics import drivable_area_compliance
from planners.scoring import Metric
from predictors.baselines import ConstantVelocity


# ---------------------------------------------------------------------------- creep
def blocked_corner(roads, speed: float = 0.0):
    """The ego stands with its front 2 m before a crossing lane (its near edge at x = 60) whose approach a van
    at the corner hides."""
    x = roads.CROSS_X
    ego = roads.Agent.constant("ego", (x - 4.3, 0.0), 0.0, speed)
    van = roads.Agent.constant("van", (x - 3.0, -5.5), 0.0, 0.0, size=(6.0, 2.5, 3.0))
    return roads.make_scene(ego, [van], crossing=True)


def test_a_gated_scene_creeps_rather_than_holding(roads):
    scene = blocked_corner(roads)
    held = coplan.plan(scene, config=coplan.PlanConfig(creep=CreepConfig(enabled=False)))
    assert held.safety.occluded_zones == 1 and not held.safety.crept
    assert held.trajectory.states[-1, 0] - scene.ego_state[0] < 0.5  # every moving candidate gated: it holds

    result = coplan.plan(scene)
    assert result.safety.crept and result.solver.fallback_reason.startswith("every moving lattice candidate is gated")
    traj = result.trajectory.states
    # to the crossing lane's near edge less the 1 m stop margin: the front bumper ends at x = 59
    assert traj[-1, 0] - scene.ego_state[0] > 0.9 and traj[-1, 0] + 2.3 == pytest.approx(59.0, abs=1e-6)
    assert traj[:, PlanState.SPEED].max() <= 2.0
    gates = [Metric.NO_AT_FAULT_COLLISION, Metric.DRIVABLE_AREA, Metric.RED_LIGHT, Metric.FEASIBLE, Metric.ENVELOPE,
             Metric.OCCLUSION]
    assert np.all(result.scores[result.chosen_index, gates] > 0)  # the creep itself passes every gate
    assert result.candidates.states.shape[0] > held.candidates.states.shape[0]  # the creeps are listed
    assert result.solver.status == "not_run"  # a creep is not refined


# ---------------------------------------------------------------------------- queue
def pulling_away(x0: float, accel: float, top: float):
    def motion(i, t):
        ta = top / accel
        x = x0 + (0.5 * accel * t * t if t < ta else 0.5 * accel * ta * ta + top * (t - ta))
        return (x, 0.0), 0.0, min(accel * t, top)

    return motion


@pytest.fixture(scope="module")
def comtp():
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    from predictors import load_pretrained

    return load_pretrained()


@pytest.mark.parametrize("which", ["constant_velocity", "comtp"])
def test_a_queue_moves_when_the_car_ahead_pulls_away(roads, which, request):
    predictor = ConstantVelocity(num_modes=6) if which == "constant_velocity" else request.getfixturevalue("comtp")
    ego = roads.Agent.constant("ego", (0.0, 0.0), 0.0, 0.0)
    lead = roads.Agent.constant("lead", (6.6, 0.0), 0.0, 0.0)  # 2 m bumper to bumper, both stopped
    motion = pulling_away(6.6, 2.0, 10.0)  # it pulls away at 2 m/s^2 to 10 m/s
    config = coplan.PlanConfig(refine="none")
    ego_xyv, lead_xy, results = roads.rollout(
        lambda scene, previous: coplan.plan(scene, predictor, config, previous=previous), ego, [lead], motion, 7.0)
    gap = lead_xy[0, :, 0] - ego_xyv[:, 0] - 4.6
    assert gap.min() > 0.5  # never closer than that
    assert all(r.solver.fallback_reason is None or r.safety.crept for r in results)
    # it follows: 7 s later (the lead: 45 m driven, 10 m/s) it has driven more than 20 m and goes 7 m/s or
    # more, about 2 s behind the lead at most. The bound is the same for any Co-MTP checkpoint (not tuned to
    # the shipped one; an untrained Co-MTP that has the lead stand still gets 10 m / 3.9 m/s and fails it).
    assert ego_xyv[-1, 0] > 20.0 and ego_xyv[-1, 2] > 7.0
    if which == "constant_velocity":
        # the deterministic predictor also tells the following rule from the plain predicted-mode gate
        # (ScoringConfig(following=None)), which lags at 21 m / 7.2 m/s; measured with the rule: 31 m / 10.7 m/s
        assert ego_xyv[-1, 0] > 27.0 and ego_xyv[-1, 2] > 9.0


# -------------------------------------------------------------------- drivable area
def test_a_refined_plan_leaving_the_drivable_area_is_rejected(roads):
    scene = roads.make_scene(roads.Agent.constant("ego", (0.0, 0.0), 0.0, 8.0))
    config = coplan.PlanConfig()
    stages = run_stages(scene, None, config, None)
    solved = SolverInfo(solver="osqp", status="solved", converged=True, iterations=10)
    inside = dataclasses.replace(stages.reference, states=stages.reference.states.copy())
    kept, info = check_drivable(scene, stages, inside, solved, config)
    assert kept is inside and info.fallback_reason is None
    # a plan that drifts 3 m to the right, off the only lane (its right edge 1.75 m from the centre)
    states = stages.reference.states.copy()
    states[:, PlanState.Y] -= np.linspace(0.0, 3.0, states.shape[0])
    out, info = check_drivable(scene, stages, Trajectory(states=states, dt=0.2, t0=scene.timestamp), solved, config)
    assert out is stages.reference and "leaves the drivable area" in info.fallback_reason
    assert info.solver == "osqp" and info.converged


def test_a_chosen_candidate_leaving_the_map_is_replaced_before_refinement(roads):
    from coplan.api.stages import confirm_on_map

    scene = roads.make_scene(roads.Agent.constant("ego", (0.0, 0.0), 0.0, 8.0))
    config = coplan.PlanConfig(refine="none")
    stages = run_stages(scene, None, config, None)
    best = stages.best
    assert stages.table.column(Metric.DRIVABLE_AREA)[best] == 1.0

    def drifting(from_x: float):
        """The chosen candidate, drifting 3 m to the right (off every lane) from x = from_x on."""
        states = stages.candidates.states.copy()
        x = states[best, :, PlanState.X]
        states[best, :, PlanState.Y] -= np.clip((x - from_x) / 5.0, 0.0, 1.0) * 3.0
        traj = dataclasses.replace(stages.candidates.trajectory, states=states)
        out = run_stages(scene, None, config, None)
        out.candidates = dataclasses.replace(out.candidates, trajectory=traj)
        out.choose(best)
        return out

    off = drifting(5.0)
    confirm_on_map(scene, off, config)
    assert off.best != best and off.table.column(Metric.DRIVABLE_AREA)[best] == 0.0
    assert off.table.total[best] == 0.0 and off.table.column(Metric.DRIVABLE_AREA)[off.best] == 1.0
    # past the end of the map's lane graph (x = 240 here) the map says nothing: the route's corridor judges
    ahead = roads.make_scene(roads.Agent.constant("ego", (205.0, 0.0), 0.0, 8.0))
    kept = run_stages(ahead, None, config, None)  # runs confirm_on_map
    best = kept.best
    assert best == kept.table.best_index  # the scorer's choice stands
    assert kept.route.map_end_s < kept.candidates.s[best, -1]  # though it runs past the map's end
    past = drivable_area_compliance(kept.candidates.states[best], ahead.fused.sizes[0, :2], ahead.map)
    assert past.max_violation > 10.0


# ---------------------------------------------------------------------- hysteresis
def test_hysteresis_keeps_the_previous_choice_unless_another_is_clearly_better(roads):
    scene = roads.make_scene(roads.Agent.constant("ego", (0.0, 0.0), 0.0, 8.0))
    config = coplan.PlanConfig(refine="none")
    first = coplan.plan(scene, config=config)
    best, total = first.chosen_index, first.total
    kind = run_stages(scene, None, config, None).candidates.labels.kind
    ok = (total > 0) & (kind != CandidateKind.EMERGENCY)
    close = np.flatnonzero(ok & (total < total[best]) & (total > total[best] - 0.5 * config.hysteresis_margin))
    far = np.flatnonzero(ok & (total < total[best] - 2.0 * config.hysteresis_margin))
    assert close.size and far.size

    def previous(i):
        return dataclasses.replace(first, trajectory=Trajectory(states=first.candidates.states[i], dt=0.2,
                                                                t0=scene.timestamp))

    kept = coplan.plan(scene, config=config, previous=previous(close[0]))
    assert kept.chosen_index == close[0] and kept.safety.kept_previous is True
    switched = coplan.plan(scene, config=config, previous=previous(far[0]))
    assert switched.chosen_index == best and switched.safety.kept_previous is False
    assert coplan.plan(scene, config=dataclasses.replace(config, hysteresis_margin=0.0),
                       previous=previous(close[0])).chosen_index == best
    # a previous plan from elsewhere (another episode) is ignored
    far_away = first.candidates.states[close[0]] + [50.0, 0, 0, 0, 0, 0]
    moved = dataclasses.replace(first, trajectory=Trajectory(states=far_away, dt=0.2, t0=scene.timestamp))
    assert coplan.plan(scene, config=config, previous=moved).safety.kept_previous is None
    with pytest.raises(coplan.errors.ConfigError, match="previous must be the PlanResult"):
        coplan.plan(scene, config=config, previous=first.trajectory)


def test_the_closed_loop_planner_holds_the_previous_result_of_its_episode(roads):
    from coplan.api.benchmark import ClosedLoopPlanFn

    scene = roads.make_scene(roads.Agent.constant("ego", (0.0, 0.0), 0.0, 8.0))
    fn = ClosedLoopPlanFn(None, coplan.PlanConfig(refine="none"))
    assert fn.previous is None
    fn(scene, np.array([100.0, 0.0]))
    first = fn.previous
    assert first.safety.kept_previous is None
    fn(scene, np.array([100.0, 0.0]))
    assert fn.previous is not first and fn.previous.safety.kept_previous is not None
    assert ClosedLoopPlanFn(None, coplan.PlanConfig()).previous is None  # a fresh one per episode starts clean


# --------------------------------------------------------------- emergency stop
@pytest.mark.parametrize("conditioned", [None, 5])
def test_the_emergency_stop_is_in_every_candidate_set(roads, conditioned):
    ego = roads.Agent.constant("ego", (0.0, 0.0), 0.0, 8.0)
    lead = roads.Agent.constant("lead", (14.0, 0.0), 0.0, 3.0)
    config = coplan.PlanConfig(conditioned_candidates=conditioned)
    stages = run_stages(roads.make_scene(ego, [lead]), ConstantVelocity(num_modes=3), config, None)
    kind = stages.candidates.labels.kind
    assert (kind == CandidateKind.EMERGENCY).sum() == 1
    assert stages.info.conditioned[stages.candidates.emergency_index]
    crept = run_stages(blocked_corner(roads), None, coplan.PlanConfig(conditioned_candidates=conditioned), None)
    assert crept.crept is not None and (crept.candidates.labels.kind == CandidateKind.EMERGENCY).sum() == 1


def test_plan_differentiable_runs_with_the_safety_layer(roads):
    torch = pytest.importorskip("torch")
    ego = roads.Agent.constant("ego", (0.0, 0.0), 0.0, 8.0)
    lead = roads.Agent.constant("lead", (20.0, 0.0), 0.0, 6.0)
    diff = coplan.plan(roads.make_scene(ego, [lead]), differentiable=True)
    assert diff.result.safety.lead_ids == ("lead",) and diff.result.scores.shape[1] == len(Metric)
    diff.xy.sum().backward()
    assert torch.isfinite(diff.weights.grad).all()


def test_plan_differentiable_creeps_with_a_torch_predictor(roads):
    torch = pytest.importorskip("torch")
    from coplan.api.differentiable import TorchPrediction, plan_differentiable

    cv = ConstantVelocity(num_modes=3)

    def torch_predictor(scene, plans):
        pred = cv.predict(scene, plans)
        return TorchPrediction(trajectories=torch.tensor(pred.trajectories, requires_grad=True),
                               probabilities=torch.tensor(pred.probabilities), agent_ids=pred.agent_ids,
                               dt=pred.dt, t0=pred.t0)

    diff = plan_differentiable(blocked_corner(roads), torch_predictor=torch_predictor)
    assert diff.result.safety.crept and diff.problem is None  # a creep is not refined
    assert diff.result.solver.fallback_reason.startswith("every moving lattice candidate is gated")
    assert diff.trajectories.shape[-2:] == (25, 2)  # the creep's row: the emergency stop's prediction


# ---------------------------------------------------------------- lane changes
def two_lane_scene():
    """The ego at 8 m/s on a right lane R (y = 0, to x = 100) beside a left lane L (y = 3.5, to x = 250),
    3.5 m lanes built as an HD map (LEFT / RIGHT neighbours); the goal lies on L past R's end."""
    from coplan.data import segment_map
    from coplan.data.hdmap import HDMap, Lane
    from coplan.types import (AgentTracks, LaneType, Provenance, Scene, Tag, TrafficLights, TurnDirection)

    def lane(lane_id, y, x1, **side):
        c = np.stack([np.linspace(0.0, x1, int(x1) + 1), np.full(int(x1) + 1, y)], -1)
        return Lane(id=lane_id, has_traffic_control=False, lane_type=LaneType.CITY_DRIVING,
                    turn_direction=TurnDirection.NONE, is_intersection=False, l_neighbor_id=side.get("left"),
                    r_neighbor_id=side.get("right"), predecessors=(), successors=(), centerline=c,
                    left_boundary=c + [0.0, 1.75], right_boundary=c - [0.0, 1.75])

    m = segment_map(HDMap(lanes={"R": lane("R", 0.0, 100.0, left="L"), "L": lane("L", 3.5, 250.0, right="R")},
                          stop_lines={}, crosswalks={}, junctions={}))
    t = 16
    x = 10.0 + 8.0 * 0.2 * (np.arange(t) - (t - 1))
    states = np.stack([x, np.zeros(t), np.zeros(t), np.full(t, 8.0), np.zeros(t)], -1)[None]
    tracks = AgentTracks(ids=np.array(["ego"]), types=np.zeros(1, np.int8), sub_types=np.zeros(1, np.int8),
                         tags=np.array([Tag.AV], np.int8), sizes=np.array([[4.5, 1.9, 1.5]]), states=states,
                         z=np.zeros((1, t)), valid=np.ones((1, t), bool), timestamps=0.2 * np.arange(t))
    scene = Scene(scene_id="two_lanes@0", city="test", vehicle=tracks, infrastructure=AgentTracks.empty(tracks.timestamps),
                  fused=tracks, provenance=np.full((1, t), Provenance.VEHICLE, np.int8),
                  infra_partner=np.full(1, -1, np.int32), ego_index=0, map=m, traffic_lights=TrafficLights.empty(t),
                  target_indices=np.zeros(0, np.int32), dt=0.2).validate()
    return scene, np.array([130.0, 3.5])


@pytest.mark.parametrize("conditioned", [None, 5])
def test_the_emergency_stop_stays_with_the_lane_change_candidates(conditioned):
    scene, goal = two_lane_scene()
    config = coplan.PlanConfig(conditioned_candidates=conditioned, refine="none")
    stages = run_stages(scene, ConstantVelocity(num_modes=3), config, goal)
    lab = stages.candidates.labels
    assert stages.route.lane_change is not None and lab.lane_change.any() and (~lab.lane_change).sum() > 1
    assert (lab.kind == CandidateKind.EMERGENCY).sum() == 1 and stages.info.conditioned[stages.candidates.emergency_index]
    # lane centring from the nearer lane centre: a candidate keeping its own lane is centred, as is one
    # that ends on the target lane (measured from the reference lane alone, "stay" scored 0)
    centring = stages.table.table[:, Metric.LANE_CENTRING]
    moving = lab.kind == CandidateKind.KEEP
    assert centring[moving & ~lab.lane_change].max() > 0.99 and centring[moving & lab.lane_change].max() > 0.5
