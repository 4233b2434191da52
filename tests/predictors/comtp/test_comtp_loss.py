"""The loss on hand-made outputs: winner-takes-all on the last stage, masks, weights, hand-computed values."""
import pytest
import torch
from torch.nn import functional as F

from predictors.comtp import CoMTPConfig, CoMTPOutput, TargetBatch, comtp_loss
from predictors.comtp.loss import mode_errors

K, FS = 3, 25


def output(stages, logits):
    n = logits.shape[0]
    return CoMTPOutput(trajectories=stages[-1], stages=stages, logits=logits, target_agent=torch.arange(n),
                       target_slot=torch.arange(n), candidate=torch.zeros(n, dtype=torch.long), num_candidates=1)


def straight(v, n=1):
    t = torch.arange(1, FS + 1, dtype=torch.float32) * 0.2
    return torch.stack([v * t, torch.zeros(FS)], -1).expand(n, FS, 2)


def modes(*speeds):
    return torch.stack([straight(v)[0] for v in speeds])[None]  # [1,K,F,2]


def test_exact_mode_wins_and_has_zero_regression():
    cfg = CoMTPConfig.small()
    traj = modes(1.0, 5.0, 9.0)
    logits = torch.tensor([[0.3, -0.2, 1.0]])
    loss = comtp_loss(output([traj, traj], logits), TargetBatch(straight(5.0), torch.ones(1, FS, dtype=torch.bool)),
                      cfg)
    assert loss.winner.tolist() == [1] and loss.reg == 0
    ce = F.cross_entropy(logits, torch.tensor([1]))
    assert torch.allclose(loss.cls, ce) and torch.allclose(loss.total, 0.1 * ce)


def test_winner_is_chosen_on_the_last_stage():
    cfg = CoMTPConfig.small()
    first, last = modes(5.0, 0.0, 9.0), modes(0.0, 5.0, 9.0)
    loss = comtp_loss(output([first, last], torch.zeros(1, K)),
                      TargetBatch(straight(5.0), torch.ones(1, FS, dtype=torch.bool)), cfg)
    assert loss.winner.tolist() == [1]
    # the initial prediction is still penalised on that winner (regression averaged over stages)
    assert loss.reg_stages[1] == 0 and loss.reg_stages[0] > 0
    assert torch.allclose(loss.reg, torch.stack(loss.reg_stages).mean())


def test_hand_computed_regression_value_and_weights():
    cfg = CoMTPConfig.small()
    target = straight(2.0)
    pred = target + torch.tensor([0.5, -2.0])  # smooth-L1: 0.5*0.5^2 = 0.125 in x, 2-0.5 = 1.5 in y
    traj = torch.stack([pred[0], pred[0] + 10.0, pred[0] - 10.0])[None]
    loss = comtp_loss(output([traj], torch.zeros(1, K)), TargetBatch(target, torch.ones(1, FS, dtype=torch.bool)), cfg)
    assert torch.allclose(loss.reg, torch.tensor((0.125 + 1.5) / 2))
    assert torch.allclose(loss.cls, torch.log(torch.tensor(3.0)))
    assert torch.allclose(loss.total, 0.1 * loss.cls + 10.0 * loss.reg)


def test_invalid_steps_and_rows_do_not_count():
    cfg = CoMTPConfig.small()
    target = straight(3.0, 2).clone()
    valid = torch.ones(2, FS, dtype=torch.bool)
    valid[0, 10:] = False
    valid[1] = False  # a target without any valid future step
    traj = modes(3.0, 1.0, 8.0).expand(2, K, FS, 2).clone()
    base = comtp_loss(output([traj], torch.zeros(2, K)), TargetBatch(target, valid), cfg)
    target[0, 10:] += 100.0
    target[1] += 100.0
    moved = comtp_loss(output([traj], torch.zeros(2, K)), TargetBatch(target, valid), cfg)
    assert torch.allclose(base.total, moved.total) and base.supervised.tolist() == [True, False]
    assert torch.allclose(base.cls, torch.log(torch.tensor(3.0)))  # mean over the one supervised row


def test_no_supervised_row_gives_a_zero_loss_that_backpropagates():
    cfg = CoMTPConfig.small()
    traj = modes(1.0, 2.0, 3.0).requires_grad_(True)
    logits = torch.zeros(1, K, requires_grad=True)
    loss = comtp_loss(output([traj], logits), TargetBatch(straight(1.0), torch.zeros(1, FS, dtype=torch.bool)), cfg)
    assert loss.total == 0
    loss.total.backward()
    assert traj.grad is not None


@pytest.mark.parametrize("metric,winner", [("ade", 0), ("fde", 1), ("smooth_l1", 0)])
def test_winner_metrics(metric, winner):
    target = straight(5.0)
    close_early = target.clone()
    close_early[0, -1] += torch.tensor([3.0, 0.0])  # exact until the last step, 3 m off at the end
    close_end = target + torch.tensor([0.0, 0.8])  # 0.8 m off everywhere (including the end)
    traj = torch.stack([close_early[0], close_end[0], target[0] + 20.0])[None]
    err = mode_errors(traj, target, torch.ones(1, FS, dtype=torch.bool), metric)
    assert int(err.argmin()) == winner
