"""Co-MTP training loss (paper eq. 8-9): ``cls_weight * CE + reg_weight * smooth-L1``, winner takes all.

For every supervised row (a target with at least one valid future step):

* the winner mode k_n is picked on the LAST stage (the most refined prediction, as the
  reference code does), by ``config.wta_metric``: ``"smooth_l1"`` (default; the paper's k_n:
  mean smooth-L1 of x and y over the valid steps), ``"ade"`` (mean displacement over valid
  steps) or ``"fde"`` (displacement at the last valid step);
* regression: smooth-L1 of the winner mode, mean over x, y and the valid steps of all rows
  (the paper's 1/(2NT) sum, masked), averaged over the initial prediction and every
  refinement stage;
* classification: cross-entropy of the logits against k_n.

Only the graph's targets are supervised (``scene.target_indices``: the TARGET_AGENT and the
other tagged agents). Targets are built outside the model (``graph.build_targets``); with C
candidates every candidate's copy is supervised against the same future.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn import functional as F

from coplan.errors import ShapeError
from predictors.comtp.config import CoMTPConfig
from predictors.comtp.graph import TargetBatch
from predictors.comtp.model import CoMTPOutput


@dataclass(frozen=True)
class LossOutput:
    """total = cls_weight * cls + reg_weight * reg (scalars); per-stage regression terms; winners [B_t]."""

    total: torch.Tensor
    cls: torch.Tensor
    reg: torch.Tensor
    reg_stages: list[torch.Tensor]
    winner: torch.Tensor
    supervised: torch.Tensor  # [B_t] bool rows with a valid future step


def mode_errors(traj: torch.Tensor, future: torch.Tensor, valid: torch.Tensor, metric: str) -> torch.Tensor:
    """Per-mode error used to pick the winner: traj [B,K,F,2], future [B,F,2], valid [B,F] -> [B,K]."""
    v = valid.to(traj.dtype)
    count = v.sum(-1).clamp(min=1.0)[:, None]
    if metric == "smooth_l1":
        err = F.smooth_l1_loss(traj, future[:, None].expand_as(traj), reduction="none").mean(-1)
        return (err * v[:, None]).sum(-1) / count
    dist = torch.linalg.vector_norm(traj - future[:, None], dim=-1)  # [B,K,F]
    if metric == "ade":
        return (dist * v[:, None]).sum(-1) / count
    t = valid.shape[1]
    last = torch.where(valid, torch.arange(t, device=valid.device), torch.zeros_like(valid, dtype=torch.long))
    last = last.amax(-1)
    return dist.gather(-1, last[:, None, None].expand(-1, dist.shape[1], 1))[..., 0]


def comtp_loss(output: CoMTPOutput, targets: TargetBatch, config: CoMTPConfig) -> LossOutput:
    """The loss of one batch. Rows without a valid future step contribute nothing (a batch with
    none gives a zero loss that still back-propagates)."""
    if targets.future.shape[0] == 0 and output.target_slot.numel():
        raise ShapeError(f"targets hold 0 rows, the output has {output.target_slot.numel()}")
    future = targets.future[output.target_slot]  # [B_t,F,2]
    valid = targets.valid[output.target_slot]
    if future.shape[1:] != output.trajectories.shape[-2:]:
        raise ShapeError(f"targets must be [N_t,{output.trajectories.shape[-2]},2], got {tuple(targets.future.shape)}")
    supervised = valid.any(-1)
    with torch.no_grad():
        winner = mode_errors(output.stages[-1], future, valid, config.wta_metric).argmin(-1)
    rows = torch.arange(winner.shape[0], device=winner.device)
    v = valid.to(future.dtype)
    denom = (2.0 * v.sum()).clamp(min=1.0)
    reg_stages = []
    for traj in output.stages:
        best = traj[rows, winner]  # [B_t,F,2]
        err = F.smooth_l1_loss(best, future, reduction="none")
        reg_stages.append((err * v[..., None]).sum() / denom)
    reg = torch.stack(reg_stages).mean()
    ce = F.cross_entropy(output.logits, winner, reduction="none")
    cls = (ce * supervised.to(ce.dtype)).sum() / supervised.sum().clamp(min=1).to(ce.dtype)
    total = config.cls_weight * cls + config.reg_weight * reg
    return LossOutput(total, cls, reg, reg_stages, winner, supervised)
