"""The small config overfits a handful of fixture samples on CPU: proof that the model trains end to end.

The run stops as soon as both criteria hold (typically after 20-40 steps, a few seconds), and
fails if they do not within 200 steps (the "few hundred steps" bound).
"""
import numpy as np
import torch

from predictors.comtp import CoMTPConfig, CoMTPModel, build_graph, build_targets, comtp_loss, ground_truth_future


def min_ade(model, graph, targets) -> float:
    with torch.no_grad():
        out = model(graph)
    err = torch.linalg.vector_norm(out.trajectories - targets.future[:, None], dim=-1)  # [N_t,K,F]
    valid = targets.valid[:, None].float()
    ade = (err * valid).sum(-1) / valid.sum(-1).clamp(min=1)
    return float(ade.min(-1).values[targets.valid.any(-1)].mean())


def test_small_config_overfits_a_few_samples(samples):
    torch.manual_seed(0)
    cfg = CoMTPConfig.small()
    picked = [samples[i] for i in (0, 33, 66)]
    scenes = [s.scene for s in picked]
    graph = build_graph(scenes, [s.ego_plan for s in picked], cfg, [ground_truth_future(s) for s in scenes])
    targets = build_targets(scenes, graph)
    model = CoMTPModel(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=2.5e-3, betas=(0.9, 0.95), weight_decay=1e-6)
    ade0 = min_ade(model, graph, targets)
    losses, ade = [], ade0
    for step in range(200):
        loss = comtp_loss(model(graph), targets, cfg)
        opt.zero_grad()
        loss.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        losses.append(float(loss.total.detach()))
        if step >= 10 and step % 5 == 0 and np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5]):
            ade = min_ade(model, graph, targets)
            if ade < 0.5 * ade0:
                break
    first, last = np.mean(losses[:5]), np.mean(losses[-5:])
    assert last < 0.5 * first, f"loss {first:.2f} -> {last:.2f} after {len(losses)} steps"
    assert ade < 0.5 * ade0, f"minADE {ade0:.2f} m -> {ade:.2f} m after {len(losses)} steps"
