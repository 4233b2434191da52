"""Tests of planners.safety and its use in planners.scoring: the following rule, the kinematic envelope,
occluded conflict zones, and SafetyConfig.off() (the predicted modes alone gate)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import coplan
from coplan.api import VehicleSight
from coplan.candidates import CandidateKind, generate_candidates
from coplan.errors import ConfigError, ShapeError
from coplan.route import ego_route
from coplan.types import AgentType, PlanState, Prediction, V2XMeta
from planners.safety import (FollowingConfig, SafetyConfig, braking_response, infrastructure_fresh, lead_mask,
                             occluded_zones)
from planners.scoring import Metric, ScoringConfig, candidate_safety, score_candidates
from predictors.baselines import ConstantVelocity


class RunsAway:
    """A predictor that is wrong the way the NGSIM rear-end was: every mode has every agent speed up
    along its heading (to 1.5x, 2x, 2.5x its speed + 2 m/s), whatever it does."""

    num_modes, future_steps = 3, 25

    def predict(self, scene, ego_plans=None):
        rows = np.flatnonzero(np.arange(scene.fused.num_agents) != scene.ego_index)
        st = scene.fused.states[rows, -1]
        u = np.stack([np.cos(st[:, 2]), np.sin(st[:, 2])], -1)
        speed = np.hypot(st[:, 3], st[:, 4])[:, None] * np.array([1.5, 2.0, 2.5]) + 2.0  # [A,K]
        t = 0.2 * np.arange(1, 26)
        xy = st[:, None, None, :2] + (speed[..., None] * t)[..., None] * u[:, None, None, :]
        c = ego_plans.shape[0]
        return Prediction(trajectories=np.broadcast_to(xy, (c,) + xy.shape).copy(),
                          probabilities=np.full((c, rows.size, 3), 1.0 / 3), agent_ids=scene.fused.ids[rows],
                          dt=0.2, t0=scene.timestamp)


def lattice_and_table(scene, predictor, config=coplan.PlanConfig()):
    route = ego_route(scene)
    cands = generate_candidates(scene, route, config.lattice)
    pred = coplan.predict_conditioned(scene, cands.trajectory, predictor)
    gates = candidate_safety(cands, scene, route, config.scoring, config.safety, sight=VehicleSight(config.sensor))
    table = score_candidates(cands, scene, route, pred, config.scoring, validated=True, safety=gates)
    return route, cands, pred, table


# ----------------------------------------------------------------------------- pieces
def test_braking_response_follows_the_candidate_then_brakes_to_a_stop(roads):
    scene = roads.make_scene(roads.Agent.constant("ego", (0.0, 0.0), 0.0, 10.0))
    route = ego_route(scene)
    cands = generate_candidates(scene, route)
    fc = FollowingConfig(reaction_time=0.6, ego_decel=4.0, standstill_gap=0.0)
    current = np.array([0.0, 0.0, 0.0, 10.0, 0.0, 0.0])
    resp = braking_response(cands.states, current, 0.2, fc)
    assert resp.shape == cands.states.shape
    np.testing.assert_allclose(resp[:, :3, :2], cands.states[:, :3, :2], atol=1e-9)  # 0.2, 0.4, 0.6 s: the candidate
    keep = (cands.labels.kind == CandidateKind.KEEP) & (cands.labels.terminal_speed >= 10.0)
    v = resp[keep][:, :, PlanState.SPEED]
    assert np.all(np.diff(v[:, 3:], axis=1) >= -4.0 * 0.2 - 1e-9) and np.all(v[:, -1] == 0.0)
    # it stops v^2 / 2b beyond where the candidate is at the reaction time (step 3, 0.6 s)
    at = cands.states[keep][:, 2]
    # (along the path: the offset candidates drive a little farther than x)
    np.testing.assert_allclose(resp[keep][:, -1, 0], at[:, 0] + at[:, PlanState.SPEED] ** 2 / 8.0, atol=0.05)
    # never ahead of the candidate along its own path
    assert np.all(resp[:, :, 0] <= cands.states[:, :, 0] + 1e-6)


def test_lead_mask_is_the_car_ahead_in_the_lane_heading_its_way(roads):
    scene = roads.make_scene(roads.Agent.constant("ego", (0.0, 0.0), 0.0, 5.0))
    route = ego_route(scene)
    xy = np.array([[20.0, 0.3], [20.0, 3.5], [-15.0, 0.0], [20.0, 0.0], [20.0, 0.0], [np.nan, np.nan]])
    heading = np.array([0.05, np.pi, 0.0, np.pi / 2, 0.0, 0.0])
    types = np.array([AgentType.VEHICLE, AgentType.VEHICLE, AgentType.VEHICLE, AgentType.VEHICLE,
                      AgentType.PEDESTRIAN, AgentType.VEHICLE])
    np.testing.assert_array_equal(lead_mask(route, xy, heading, types, FollowingConfig()),
                                  [True, False, False, False, False, False])


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="SafetyConfig.lead_decel"):
        SafetyConfig(lead_decel=0.0)
    with pytest.raises(ConfigError, match="SafetyConfig.envelope"):
        SafetyConfig(envelope=1)
    with pytest.raises(ConfigError, match="FollowingConfig.lead_stop_probability"):
        FollowingConfig(lead_stop_probability=0.0)
    with pytest.raises(ConfigError, match="ScoringConfig.following"):
        ScoringConfig(following=SafetyConfig())
    with pytest.raises(ConfigError, match="PlanConfig.safety"):
        coplan.PlanConfig(safety=FollowingConfig())
    assert not SafetyConfig.off().enabled and SafetyConfig().enabled


def test_scoring_rejects_gates_of_another_candidate_set(roads):
    scene = roads.make_scene(roads.Agent.constant("ego", (0.0, 0.0), 0.0, 5.0))
    route = ego_route(scene)
    cands = generate_candidates(scene, route)
    gates = candidate_safety(cands.select(np.arange(5)), scene, route, ScoringConfig(), SafetyConfig(),
                             sight=VehicleSight())
    pred = coplan.predict_conditioned(scene, cands.trajectory, ConstantVelocity(num_modes=6)) \
        if scene.fused.num_agents > 1 else Prediction(np.zeros((cands.num_candidates, 0, 1, 25, 2)),
                                                      np.zeros((cands.num_candidates, 0, 1)), np.zeros(0, "<U1"), 0.2)
    with pytest.raises(ShapeError, match="SafetyGates of these"):
        score_candidates(cands, scene, route, pred, safety=gates)


# ----------------------------------------------------------------------- following
def test_following_rule_lets_a_leads_unlikely_stop_modes_through(roads):
    # a lead 9.7 m ahead (bumper to bumper) at 5 m/s: constant velocity's "stop" (1/13) and "half speed"
    # (2/13) modes are rear-ended by every candidate that keeps 5 m/s, together 0.23 >= the 0.2 gate; the
    # ego can stop behind either of them when it brakes after its reaction time: following is not gated
    ego = roads.Agent.constant("ego", (0.0, 0.0), 0.0, 5.0)
    lead = roads.Agent.constant("lead", (14.3, 0.0), 0.0, 5.0)
    scene = roads.make_scene(ego, [lead])
    cv = ConstantVelocity(num_modes=6)
    plain = coplan.PlanConfig(scoring=ScoringConfig(following=None))
    _, cands, _, old = lattice_and_table(scene, cv, plain)
    _, _, _, new = lattice_and_table(scene, cv)
    lab = cands.labels
    keep = (lab.kind == CandidateKind.KEEP) & (np.abs(lab.terminal_speed - 5.0) < 1e-6) & (lab.terminal_offset == 0.0)
    assert np.all(old.collisions.at_fault_probability[keep] >= 0.2)
    assert np.all(old.column(Metric.NO_AT_FAULT_COLLISION)[keep] == 0.0)  # the plain gate: following is gated
    assert np.all(new.column(Metric.NO_AT_FAULT_COLLISION)[keep] == 1.0)  # the rule: it is not
    assert np.all(new.following.lead_probability[keep] >= 0.2) and new.following.lead.tolist() == [True]
    assert new.column(Metric.TTC)[keep].max() < 1.0  # priced by TTC instead
    # a likely stop in the candidate's way still gates it
    strict = coplan.PlanConfig(scoring=ScoringConfig(following=FollowingConfig(lead_stop_probability=0.2)))
    _, _, _, likely = lattice_and_table(scene, cv, strict)
    assert np.all(likely.column(Metric.NO_AT_FAULT_COLLISION)[keep] == 0.0)


# ------------------------------------------------------------------------ envelope
def test_braking_envelope_rejects_a_candidate_every_predicted_mode_lets_through(roads):
    # the NGSIM rear-end: every mode has the lead speeding away; it may brake hard instead
    ego = roads.Agent.constant("ego", (0.0, 0.0), 0.0, 8.0)
    lead = roads.Agent.constant("lead", (12.6, 0.0), 0.0, 8.0)  # 8 m bumper to bumper, both at 8 m/s
    scene = roads.make_scene(ego, [lead])
    _, cands, _, on = lattice_and_table(scene, RunsAway())
    _, _, _, off = lattice_and_table(scene, RunsAway(), coplan.PlanConfig(safety=SafetyConfig.off()))
    lab = cands.labels
    fast = (lab.kind == CandidateKind.KEEP) & (lab.terminal_speed >= 8.0)
    assert fast.any()
    assert np.all(on.collisions.at_fault_probability[fast] == 0.0)  # no predicted mode collides
    assert np.all(on.column(Metric.ENVELOPE)[fast] == 0.0) and np.all(on.total[fast] == 0.0)
    assert np.all(off.column(Metric.ENVELOPE) == 1.0) and off.column(Metric.NO_AT_FAULT_COLLISION)[fast].min() == 1.0
    assert on.safety.lead_ids == ("lead",)
    # the layer's plan brakes, the prediction's alone keeps 8 m/s or more
    assert cands.states[on.best_index, -1, PlanState.SPEED] < 6.0 <= cands.states[off.best_index, -1, PlanState.SPEED]
    # and what it chose can stop behind the lead braking at 7 m/s^2 (bumper gap kept)
    resp = braking_response(cands.states[on.best_index][None], np.array([0, 0, 0, 8.0, 0, 0]), 0.2,
                            FollowingConfig(standstill_gap=0.0))[0]
    t = 0.2 * np.arange(1, 26)
    lead_x = 12.6 + np.where(t < 8 / 7, 8 * t - 3.5 * t ** 2, 8 * 8 / 14)
    assert np.all(lead_x - resp[:, 0] > 4.6)


def test_safety_off_scores_like_the_plain_predicted_mode_gate(roads):
    ego = roads.Agent.constant("ego", (0.0, 0.0), 0.0, 8.0)
    lead = roads.Agent.constant("lead", (12.6, 0.0), 0.0, 8.0)
    scene = roads.make_scene(ego, [lead])
    off = coplan.PlanConfig(safety=SafetyConfig.off())
    route, cands, pred, table = lattice_and_table(scene, RunsAway(), off)
    plain = score_candidates(cands, scene, route, pred, off.scoring)
    np.testing.assert_array_equal(table.table, plain.table)
    assert table.best_index == plain.best_index
    on = lattice_and_table(scene, RunsAway())[3]
    assert (on.column(Metric.ENVELOPE) == 0).any()  # the envelope would gate here
    result = coplan.plan(scene, RunsAway(), dataclasses.replace(off, refine="none"))
    np.testing.assert_array_equal(result.scores, plain.table)
    assert not result.safety.envelope_gated.any() and not result.safety.occlusion_gated.any()
    # an occluded crossing (a parked truck hides the northbound lane): the layer gates, the off config does not
    blind = occluded_crossing(roads, infrastructure=False)
    cv = ConstantVelocity(num_modes=6)
    assert (lattice_and_table(blind, cv)[3].column(Metric.OCCLUSION) == 0).any()
    route, cands, pred, table = lattice_and_table(blind, cv, off)
    np.testing.assert_array_equal(table.table, score_candidates(cands, blind, route, pred, off.scoring).table)
    assert np.all(table.column(Metric.OCCLUSION) == 1.0) and table.safety.phantoms == 0


# ----------------------------------------------------------------------- occlusion
def occluded_crossing(roads, *, infrastructure: bool, truck: bool = True, delay: float = 0.0):
    x = roads.CROSS_X
    ego = roads.Agent.constant("ego", (x - 14.0, 0.0), 0.0, 8.0)
    parked = roads.Agent.constant("truck", (x - 12.0, -4.5), 0.0, 0.0, size=(10.0, 2.5, 3.5))
    others = [parked] if truck else []
    scene = roads.make_scene(ego, others, crossing=True, infrastructure=others if infrastructure else ())
    return dataclasses.replace(scene, v2x=V2XMeta(timestamp=scene.timestamp - delay, delay=delay))


def test_occluded_conflict_zone_gates_a_crossing_candidate_unless_the_infrastructure_sees(roads):
    cv = ConstantVelocity(num_modes=6)
    blind = occluded_crossing(roads, infrastructure=False)
    route, cands, _, table = lattice_and_table(blind, cv)
    zones = occluded_zones(blind, route, SafetyConfig(), 4.0, VehicleSight())
    assert [z.kind for z in zones if z.occluded] == ["crossing"]  # the northbound lane, behind the truck
    lab = cands.labels
    go = (lab.kind == CandidateKind.KEEP) & (lab.terminal_speed >= 8.0)
    assert np.all(table.column(Metric.OCCLUSION)[go] == 0.0) and table.safety.phantoms > 0
    assert np.all(table.column(Metric.NO_AT_FAULT_COLLISION)[go] == 1.0)  # nothing predicted there
    assert table.column(Metric.OCCLUSION)[table.best_index] == 1.0
    # the same view with fresh infrastructure data: it sees the zone clear
    seen = occluded_crossing(roads, infrastructure=True)
    _, _, _, clear = lattice_and_table(seen, cv)
    assert clear.safety.infrastructure_clear and np.all(clear.column(Metric.OCCLUSION) == 1.0)
    assert clear.column(Metric.ENVELOPE)[go].min() == 1.0
    # nothing blocks the view: nothing to fear
    _, _, _, open_view = lattice_and_table(occluded_crossing(roads, infrastructure=False, truck=False), cv)
    assert np.all(open_view.column(Metric.OCCLUSION) == 1.0) and open_view.safety.phantoms == 0


def test_stale_infrastructure_data_does_not_clear_a_zone(roads):
    assert infrastructure_fresh(occluded_crossing(roads, infrastructure=True), 1.0)
    stale = occluded_crossing(roads, infrastructure=True, delay=2.0)
    assert not infrastructure_fresh(stale, 1.0)
    _, _, _, table = lattice_and_table(stale, ConstantVelocity(num_modes=6))
    assert (table.column(Metric.OCCLUSION) == 0.0).any()
