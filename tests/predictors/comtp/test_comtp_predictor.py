"""CoMTPPredictor: the Predictor protocol, one batched pass over C candidates, shared encoders, bad input."""
import dataclasses

import numpy as np
import pytest
import torch

from coplan.errors import ShapeError
from coplan.types import Prediction
from predictors.base import Predictor, predicted_agents
from predictors.comtp import (CoMTPConfig, CoMTPModel, CoMTPPredictor, FutureSource, GroundTruthSource,
                              InfraModelSource, build_graph, scene_future_source)


@pytest.fixture(params=["decoder", "graph"])
def predictor(request, tiny_config):
    """A random-weight predictor for each place the plan can enter (``plan_fusion``)."""
    cfg = dataclasses.replace(tiny_config, plan_fusion=request.param)
    return CoMTPPredictor.from_config(cfg, others_future=GroundTruthSource(0.1, seed=3))


def test_implements_the_protocol(predictor):
    assert isinstance(predictor, Predictor)
    assert predictor.num_modes == 6 and predictor.future_steps == 25


def test_unconditioned_and_conditioned_shapes(predictor, samples, synth):
    sample = samples[7]
    scene = sample.scene
    agents = predicted_agents(scene)
    pred = predictor.predict(scene)
    assert isinstance(pred, Prediction) and pred.trajectories.shape == (len(agents), 6, 25, 2)
    assert np.array_equal(pred.agent_ids, scene.fused.ids[agents]) and pred.t0 == scene.timestamp
    cond = predictor.predict(scene, synth.plans_for(sample, 4))
    assert cond.trajectories.shape == (4, len(agents), 6, 25, 2) and cond.probabilities.shape == (4, len(agents), 6)
    assert np.allclose(cond.probabilities.sum(-1), 1.0) and cond.batch_shape == (4,)


def test_predictions_are_in_the_global_frame(predictor, samples):
    scene = samples[0].scene
    pred = predictor.predict(scene)
    agents = predicted_agents(scene)
    graph = build_graph([scene], None, predictor.config, targets=[agents])
    current = graph.pose_agent[:, :2].numpy()[agents]
    # an untrained model predicts small displacements: every first step lies near the agent's frame origin
    first = pred.trajectories[:, :, 0]
    assert np.all(np.linalg.norm(first - current[:, None], axis=-1) < 20.0)
    assert np.abs(pred.trajectories).max() > 1e5  # UTM-sized global coordinates, not local ones


def test_single_candidate_equals_its_slice_of_the_batch(predictor, samples, synth):
    sample = samples[12]
    plans = synth.plans_for(sample, 8)
    batched = predictor.predict(sample.scene, plans)
    for c in (0, 5, 7):
        single = predictor.predict(sample.scene, plans[c:c + 1])
        assert np.allclose(single.trajectories[0], batched.trajectories[c], atol=1e-4, rtol=0)
        assert np.allclose(single.probabilities[0], batched.probabilities[c], atol=1e-5)


def test_shared_encoders_run_once_for_all_candidates(predictor, samples, synth):
    sample = samples[12]
    scene = sample.scene
    model = predictor.model
    calls = {"history": [], "lane": [], "polygon": [], "light": [], "future": []}
    hooks = [getattr(model, name).register_forward_hook(
        lambda m, args, out, name=name: calls[name].append(args[0].shape[0])) for name in calls]
    edge_updates = []
    hooks.append(model.fusion.layers[0].edge["lane2agent"].register_forward_hook(
        lambda m, args, out: edge_updates.append(out.shape[0])))
    try:
        predictor.predict(scene, synth.plans_for(sample, 8))
    finally:
        for h in hooks:
            h.remove()
    n_agents, n_infra = scene.fused.num_agents, scene.infrastructure.num_agents
    assert calls["history"] == [n_agents, n_infra]  # once per node type, never x8
    assert calls["lane"] == [scene.map.num_lanes] and calls["polygon"] == [scene.map.num_polygons]
    assert calls["light"] == [scene.traffic_lights.num_signals]
    assert edge_updates == [1]  # candidate-independent edges updated once, with candidate axis 1
    if predictor.config.plan_fusion == "graph":
        assert len(calls["future"]) == 2 and calls["future"][1] == 8  # others' future once, then the 8 plans
    else:  # the plans never reach the fusion: others' future once, the 8 plans become decoder tokens
        assert calls["future"] == [calls["future"][0]] and not model.fusion.conditioned


@pytest.mark.parametrize("patch", [1, 5])
def test_plan_in_the_decoder_conditions_only_the_targets_it_passes(samples, synth, tiny_config, patch):
    """plan_fusion="decoder": targets outside every candidate's plan gate equal the unconditioned
    prediction; the fusion's agents never see a candidate axis."""
    predictor = CoMTPPredictor.from_config(dataclasses.replace(tiny_config, plan_fusion="decoder", plan_patch=patch),
                                           seed=2)
    sample = samples[12]
    plans = synth.plans_for(sample, 4)
    agents = predicted_agents(sample.scene)
    graph = build_graph([sample.scene], [plans], predictor.config, targets=[agents])
    linked = graph.plan.plan2agent.mask[:, :, 0].any(0).numpy()[agents]
    assert linked.any() and not linked.all()  # the fixture scene has both kinds
    widths = []
    hook = predictor.model.fusion.layers[-1].ffn["agent"].register_forward_hook(
        lambda m, args, out: widths.append(out.shape[0]))
    try:
        cond = predictor.predict(sample.scene, plans)
    finally:
        hook.remove()
    assert widths == [1]
    free = predictor.predict(sample.scene)
    assert np.allclose(cond.trajectories[:, ~linked], free.trajectories[~linked], atol=1e-5, rtol=0)
    assert np.allclose(cond.probabilities[:, ~linked], free.probabilities[~linked], atol=1e-6, rtol=0)
    assert np.abs(cond.trajectories[:, linked] - free.trajectories[linked]).max() > 1e-3


def test_encode_once_decode_many(predictor, samples, synth):
    sample = samples[12]
    shared = predictor.encode_shared(sample.scene)
    plans = synth.plans_for(sample, 6)
    a = predictor.decode_conditioned(shared, plans[:3])
    b = predictor.decode_conditioned(shared, plans[3:])
    both = predictor.predict(sample.scene, plans)
    assert np.allclose(np.concatenate([a.trajectories, b.trajectories]), both.trajectories, atol=1e-4, rtol=0)
    again = predictor.decode_conditioned(shared, plans[:3])  # the shared encoding is not consumed
    assert np.array_equal(again.trajectories, a.trajectories)


def test_predictions_change_with_the_plan(predictor, samples, synth):
    """Random weights: two plans (0.2x / 1.2x of the true progress) give different predictions for the agents
    their plan edges reach; a robust check that the plan is wired in (no training needed)."""
    sample = samples[12]
    plans = synth.plans_for(sample, 2)
    pred = predictor.predict(sample.scene, plans)
    agents = predicted_agents(sample.scene)
    graph = build_graph([sample.scene], [plans], predictor.config, targets=[agents])
    reached = graph.plan.plan2agent.mask[:, :, 0].all(0).numpy()[agents]
    assert reached.any()
    change = np.abs(pred.trajectories[0] - pred.trajectories[1]).max(axis=(1, 2, 3))  # [A]
    assert (change[reached] > 1e-3).all()


def test_plans_are_ignored_by_variants_without_them(samples, synth):
    pred = CoMTPPredictor.from_config(CoMTPConfig.variant("stitch", hidden=32, num_heads=4, refine_channels=16))
    sample = samples[3]
    out = pred.predict(sample.scene, synth.plans_for(sample, 3))
    assert out.trajectories.shape[0] == 3 and np.array_equal(out.trajectories[0], out.trajectories[2])
    assert np.allclose(out.trajectories[0], pred.predict(sample.scene).trajectories, atol=1e-6, rtol=0)


def test_every_variant_predicts(samples, synth):
    sample = samples[21]
    for variant in ("vehicle_only", "infra_only", "co_http", "full"):
        p = CoMTPPredictor.from_config(CoMTPConfig.variant(variant, hidden=32, num_heads=4, refine_channels=16),
                                       others_future=GroundTruthSource())
        out = p.predict(sample.scene, synth.plans_for(sample, 2))
        assert out.trajectories.shape == (2, sample.scene.fused.num_agents - 1, 6, 25, 2)


def test_others_future_sources(samples, tiny_config):
    scene = samples[0].scene
    infra_model = CoMTPPredictor.from_config(CoMTPConfig.variant("infra_only", hidden=32, num_heads=4,
                                                                 refine_channels=16))
    source = InfraModelSource(infra_model)
    fut = source(scene)
    assert fut.source is FutureSource.INFRA_MODEL
    rows = predicted_agents(scene)
    assert np.array_equal(fut.prediction.agent_ids, scene.fused.ids[rows][scene.infra_partner[rows] >= 0])
    pred = CoMTPPredictor.from_config(tiny_config, others_future=source)
    assert pred.predict(scene).trajectories.shape[0] == len(rows)
    assert scene_future_source()(scene) is None  # the fixture carries no infrastructure prediction
    with_pred = dataclasses.replace(scene, infra_prediction=fut.prediction)
    assert scene_future_source(FutureSource.SIMULATOR)(with_pred).source is FutureSource.SIMULATOR
    shared = pred.encode_shared(with_pred)
    assert shared.graph.x_future.shape[0] > 0


def test_bad_input_is_rejected_naming_the_field(predictor, samples, synth):
    scene = samples[0].scene
    states = scene.fused.states.copy()
    states[2, 5, 1] = np.nan
    bad = dataclasses.replace(scene, fused=dataclasses.replace(scene.fused, states=states))
    with pytest.raises(ShapeError, match=rf"fused\.states of agent id '{scene.fused.ids[2]}'"):
        predictor.predict(bad)
    plans = synth.plans_for(samples[0], 2)
    plans[1, 3, 0] = np.nan
    with pytest.raises(ShapeError, match="ego_plans hold non-finite values"):
        predictor.predict(scene, plans)
    with pytest.raises(ShapeError, match=r"\[C,F,k\]"):
        predictor.predict(scene, plans[0])
    valid = scene.fused.valid.copy()
    valid[4] = False
    prov = np.where(valid, scene.provenance, 0).astype(np.int8)
    hidden = dataclasses.replace(scene, fused=dataclasses.replace(scene.fused, valid=valid), provenance=prov)
    with pytest.raises(ShapeError, match=rf"agent id '{scene.fused.ids[4]}' is to be predicted"):
        predictor.predict(hidden)


def test_scene_with_only_ego_and_target(predictor, synth):
    scene = synth.make_scene([[0.0, 0.0], [1000.0, 0.0]], [0.0, 0.0], [5.0, 0.0])
    plan = np.zeros((2, 25, 6))
    plan[:, :, 0] = 1000.0 + np.arange(1, 26)[None] * np.array([[0.2], [1.0]])
    pred = predictor.predict(scene, plan)
    assert pred.trajectories.shape == (2, 1, 6, 25, 2) and np.isfinite(pred.trajectories).all()


def test_single_valid_step_agent_is_predicted(predictor, synth):
    valid = np.ones((3, 16), bool)
    valid[1, :-1] = False
    scene = synth.make_scene([[0.0, 0.0], [8.0, 2.0], [20.0, 0.0]], [0.0, 1.0, 0.0], [3.0, 3.0, 2.0], valid=valid)
    pred = predictor.predict(scene)
    assert pred.trajectories.shape == (2, 6, 25, 2) and np.isfinite(pred.trajectories).all()


def test_runs_under_inference_mode(predictor, samples):
    shared = predictor.encode_shared(samples[0].scene)
    assert shared.encoding.node0["agent"].is_inference()
    assert not any(p.grad is not None for p in predictor.model.parameters())
    assert not predictor.model.training


def test_predictor_accepts_a_trained_model_object(samples):
    model = CoMTPModel(CoMTPConfig.small(hidden=32, num_heads=4, refine_channels=16))
    model.train()
    pred = CoMTPPredictor(model)
    assert not model.training  # the predictor switches the model to eval
    assert isinstance(pred.predict(samples[1].scene), Prediction)
    assert torch.is_grad_enabled()


def test_refine_false_returns_the_initial_regression(samples, synth, tiny_config):
    sample = samples[12]
    plans = synth.plans_for(sample, 3)
    full = CoMTPPredictor.from_config(tiny_config, seed=4)
    fast = CoMTPPredictor(full.model, refine=False)
    graph = build_graph([sample.scene], [plans], tiny_config, targets=[predicted_agents(sample.scene)])
    with torch.no_grad():
        out = full.model(graph)
    from predictors.comtp import output_to_global
    initial = dataclasses.replace(out, trajectories=out.stages[0])
    expected, _ = output_to_global(initial, graph)
    got = fast.predict(sample.scene, plans)
    assert np.allclose(got.trajectories, expected, atol=1e-4, rtol=0)
    assert not np.allclose(got.trajectories, full.predict(sample.scene, plans).trajectories, atol=1e-3, rtol=0)
