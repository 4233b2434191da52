"""The wired model: typed outputs, shapes over batch sizes and candidates, every variant's gradients."""
import dataclasses

import pytest
import torch

from predictors.comtp import (VARIANTS, CoMTPConfig, CoMTPModel, CoMTPOutput, build_graph, build_targets, comtp_loss,
                              ground_truth_future)
from predictors.comtp.model import model_relations


def graph_of(samples, cfg, idx=(0, 25), plans=True):
    picked = [samples[i] for i in idx]
    scenes = [s.scene for s in picked]
    g = build_graph(scenes, [s.ego_plan for s in picked] if plans else None, cfg,
                    [ground_truth_future(s, noise_std=0.1, rng=None) for s in scenes])
    return g, build_targets(scenes, g)


@pytest.mark.parametrize("batch", [1, 4])
def test_forward_shapes(samples, tiny_config, batch):
    g, _ = graph_of(samples, tiny_config, idx=tuple(range(0, 80, 80 // batch))[:batch])
    out = CoMTPModel(tiny_config)(g)
    n_t, k, f = g.num_targets, tiny_config.num_modes, tiny_config.future_steps
    assert isinstance(out, CoMTPOutput) and out.num_candidates == 1
    assert out.trajectories.shape == (n_t, k, f, 2) and out.logits.shape == (n_t, k)
    assert len(out.stages) == tiny_config.refine_stages + 1 and out.stages[-1] is out.trajectories
    assert torch.equal(out.target_agent, g.target_agent) and torch.equal(out.target_slot, torch.arange(n_t))
    assert torch.allclose(out.probabilities.sum(-1), torch.ones(n_t))
    assert torch.isfinite(out.trajectories).all()


def test_candidates_are_stacked_candidate_major(samples, synth, tiny_config):
    sample = samples[5]
    plans = synth.plans_for(sample, 3)
    model = CoMTPModel(tiny_config).eval()
    g = build_graph([sample.scene], [plans], tiny_config)
    out = model(g)
    n_t = g.num_targets
    assert out.num_candidates == 3 and out.trajectories.shape[0] == 3 * n_t
    assert out.candidate.tolist() == [c for c in range(3) for _ in range(n_t)]
    assert out.per_candidate(out.trajectories).shape == (3, n_t, 6, 25, 2)
    with torch.no_grad():
        single = model(build_graph([sample.scene], [plans[2:3]], tiny_config))
    assert torch.allclose(out.per_candidate(out.trajectories)[2], single.trajectories, atol=1e-4)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_every_variant_trains_every_parameter(samples, variant):
    cfg = CoMTPConfig.variant(variant, hidden=32, num_heads=4, refine_channels=16)
    g, tg = graph_of(samples, cfg)
    model = CoMTPModel(cfg)
    loss = comtp_loss(model(g), tg, cfg)
    assert torch.isfinite(loss.total)
    loss.total.backward()
    bad = [n for n, p in model.named_parameters()
           if p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0]
    assert not bad, f"{variant}: parameters without gradient: {bad}"


def test_paper_preset_with_agent2lane_trains_every_parameter(samples):
    cfg = CoMTPConfig.paper(hidden=32, num_heads=4, refine_channels=32, num_layers=3)
    assert cfg.use_agent2lane and cfg.refine_stages == 5 and cfg.refine_dilations == (1, 2, 5, 1)
    g, tg = graph_of(samples, cfg)
    model = CoMTPModel(cfg)
    comtp_loss(model(g), tg, cfg).total.backward()
    bad = [n for n, p in model.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not bad and "lane" in model.conditioned


def test_variants_use_their_relations():
    names = {v: [r.name for r in model_relations(CoMTPConfig.variant(v, plan_fusion="graph"))] for v in VARIANTS}
    assert "infra2agent" not in names["stitch"] and "infra2agent" in names["stitch_full_infra"]
    assert "plan2agent" in names["ego_plan"] and "future2agent" not in names["ego_plan"]
    assert "future2agent" in names["others_future"] and "plan2agent" not in names["others_future"]
    assert {"plan2agent", "future2agent", "infra2agent"} <= set(names["full"])
    assert {"plan2agent", "future2agent"} <= set(names["co_http"]) and "infra2agent" not in names["co_http"]
    assert names["vehicle_only"] == names["infra_only"] == names["stitch"]
    decoder = {v: [r.name for r in model_relations(CoMTPConfig.variant(v, plan_fusion="decoder"))] for v in VARIANTS}
    assert not any("plan2agent" in r for r in decoder.values())  # the plan goes to the decoder instead
    assert decoder["full"] == [n for n in names["full"] if n != "plan2agent"]


@pytest.mark.parametrize("plan_fusion,patch", [("graph", 1), ("decoder", 1), ("decoder", 5)])
def test_plan_gradients_reach_the_plan_states(samples, synth, tiny_config, plan_fusion, patch):
    """d(prediction)/d(plan) is non-zero for every candidate and every planned step, so a differentiable
    planner can use it (a patch token reads each of its states, not only one)."""
    cfg = dataclasses.replace(tiny_config, plan_fusion=plan_fusion, plan_patch=patch)
    sample = samples[12]
    g = build_graph([sample.scene], [synth.plans_for(sample, 2)], cfg)
    x_plan = g.plan.x_plan.clone().requires_grad_(True)
    g = dataclasses.replace(g, plan=dataclasses.replace(g.plan, x_plan=x_plan))
    CoMTPModel(cfg)(g).trajectories.square().sum().backward()
    assert torch.isfinite(x_plan.grad).all() and (x_plan.grad[:, :, :, :6].abs().sum((1, 2, 3)) > 0).all()
    assert (x_plan.grad[:, :, :, :2].abs().sum((0, 1, 3)) > 0).all()  # every one of the F steps


def test_scene_without_neighbours_or_map(synth, tiny_config):
    scene = synth.make_scene([[0.0, 0.0], [300.0, 0.0]], [0.0, 0.0], [3.0, 1.0])
    g = build_graph([scene], None, tiny_config, [ground_truth_future(scene)])
    model = CoMTPModel(tiny_config)
    out = model(g)
    assert out.trajectories.shape == (1, 6, 25, 2) and torch.isfinite(out.trajectories).all()
    comtp_loss(out, build_targets([scene], g), tiny_config).total.backward()


def test_plan_variant_runs_without_a_plan(samples, tiny_config):
    g, tg = graph_of(samples, tiny_config, plans=False)
    assert g.plan is None
    out = CoMTPModel(tiny_config)(g)
    assert out.num_candidates == 1 and torch.isfinite(out.trajectories).all()


def test_eval_mode_is_deterministic_and_dropout_only_in_training(samples):
    cfg = dataclasses.replace(CoMTPConfig.small(hidden=32, num_heads=4, refine_channels=16), dropout=0.2)
    g, _ = graph_of(samples, cfg)
    model = CoMTPModel(cfg).eval()
    with torch.no_grad():
        a, b = model(g).trajectories, model(g).trajectories
    assert torch.equal(a, b)
    model.train()
    assert not torch.equal(model(g).trajectories, model(g).trajectories)


def test_parameter_counts_of_the_presets():
    small, paper = CoMTPModel(CoMTPConfig.small()), CoMTPModel(CoMTPConfig.paper())
    assert 0.5e6 < small.num_parameters() < 2e6
    assert 10e6 < paper.num_parameters() < 60e6
