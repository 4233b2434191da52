"""Multimodal decoder and refinement stages: shapes over (candidates, targets), stages, gradients."""
import pytest
import torch

from predictors.comtp.decoder import MultimodalDecoder, RefinementStage

D, K, F, T = 16, 6, 25, 16


def decoder(stages=2):
    return MultimodalDecoder(D, 4, K, F, num_relations=3, refine_stages=stages, refine_channels=8,
                             refine_dilations=(1, 2))


def edges(g, n_t):
    return [(torch.randn(1, n_t, 5, D), torch.rand(1, n_t, 5) > 0.3, 0),
            (torch.randn(g, n_t, 1, D), torch.rand(g, n_t, 1) > 0.5, 2),
            (torch.zeros(1, n_t, 0, D), torch.zeros(1, n_t, 0, dtype=torch.bool), 1)]


@pytest.mark.parametrize("g", [1, 3])
@pytest.mark.parametrize("n_t", [1, 4])
@pytest.mark.parametrize("stages", [0, 2])
def test_decoder_shapes(g, n_t, stages):
    dec = decoder(stages)
    out, logits = dec(torch.randn(g, n_t, D), torch.randn(n_t, D), edges(g, n_t), torch.randn(n_t, T, 2),
                      torch.rand(n_t, T) > 0.2)
    assert len(out) == stages + 1
    assert all(s.shape == (g, n_t, K, F, 2) for s in out) and logits.shape == (g, n_t, K)


def test_decoder_without_edges_and_modes_differ():
    dec = decoder(1)
    out, logits = dec(torch.randn(1, 2, D), torch.randn(2, D), [], torch.randn(2, T, 2), torch.ones(2, T).bool())
    assert torch.isfinite(out[-1]).all()
    assert (out[-1][0, 0, 0] - out[-1][0, 0, 1]).abs().max() > 0  # the mode embeddings separate the modes


def test_decoder_gradients_reach_every_parameter():
    dec = decoder(2)
    out, logits = dec(torch.randn(2, 3, D), torch.randn(3, D), edges(2, 3), torch.randn(3, T, 2),
                      torch.rand(3, T) > 0.2)
    (sum(s.square().mean() for s in out) + logits.log_softmax(-1)[..., 0].sum()).backward()
    missing = [n for n, p in dec.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not missing


def test_refinement_is_a_residual_on_the_future_steps():
    stage = RefinementStage(2 * D, 8, (1, 2, 5, 1))
    traj = torch.randn(2, 3, K, F, 2)
    out = stage(traj, torch.randn(3, T, 2), torch.ones(3, T, dtype=torch.bool), torch.randn(2, 3, K, 2 * D))
    assert out.shape == traj.shape
    torch.nn.init.zeros_(stage.out.weight)
    torch.nn.init.zeros_(stage.out.bias)
    same = stage(traj, torch.randn(3, T, 2), torch.ones(3, T, dtype=torch.bool), torch.randn(2, 3, K, 2 * D))
    assert torch.allclose(same, traj)
