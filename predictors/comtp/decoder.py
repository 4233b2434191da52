"""Multimodal decoder (paper III-E) with CNN refinement stages.

For each target (its fused node feature n^L, its encoder feature n^0, its in-edges after the
last CTCA layer):

1. replicate the node K times and add K learnable mode embeddings -> [*G,N_t,K,D];
2. ``decoder_layers`` (2) cross-attention blocks over the target's in-edges (all relations in
   one softmax; a learnable relation embedding tells the edge types apart);
3. mode self-attention over the K modes, the same block applied ``mode_attention_repeats`` (2)
   times (shared weights), so the modes compete;
4. classification MLP -> one logit per mode; regression MLP -> F x 2 displacements,
   cumulatively summed into positions in the agent frame (the initial prediction);
5. ``refine_stages`` refinement stages: the sequence [history (T) + current prediction (F)]
   of positions (with valid / is-future flags) -> Linear + a context vector built from
   [n^0 (re-injected), the mode feature] -> dilated residual 1D-CNN blocks (GroupNorm,
   squeeze-excitation; reference: 4 blocks with dilations 1, 2, 5, 1) -> a residual on the
   F future positions. Every stage's output is kept (the loss averages over all of them).
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from predictors.comtp.layers import MLP, AttentionBlock


def _time_conv(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Apply a (1 x k) Conv2d / GroupNorm to a time-major sequence x [B,L,c] -> [B,L,c].

    The [B,L,c] tensor is viewed as a channels-last [B,c,1,L] image (no copy); oneDNN's
    channels-last convolution is 3-8x faster on CPU than Conv1d on [B,c,L] for these small
    channel counts, and the output comes back channels-last, i.e. [B,L,c] contiguous again.
    """
    return module(x.unsqueeze(1).permute(0, 3, 1, 2)).permute(0, 2, 3, 1).squeeze(1)


class SqueezeExcite(nn.Module):
    """[B,L,c] -> [B,L,c] channel re-weighting by a gate from the time-averaged channels."""

    def __init__(self, channels: int, reduction: int = 4):
        super().__init__()
        mid = max(channels // reduction, 4)
        self.net = nn.Sequential(nn.Linear(channels, mid), nn.SiLU(), nn.Linear(mid, channels), nn.Sigmoid())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.net(x.mean(dim=1))[:, None]


class DilatedBlock(nn.Module):
    """Residual block on [B,L,c]: conv(d) -> GN -> GELU -> conv(d) -> GN -> SE, + skip, GELU.

    The convolutions are kernel-3 dilated convolutions along time (stored as (1 x 3) Conv2d,
    run channels-last, see ``_time_conv``).
    """

    def __init__(self, channels: int, dilation: int, groups: int = 4):
        super().__init__()
        groups = groups if channels % groups == 0 else 1
        self.conv1 = nn.Conv2d(channels, channels, (1, 3), padding=(0, dilation), dilation=(1, dilation))
        self.norm1 = nn.GroupNorm(groups, channels)
        self.conv2 = nn.Conv2d(channels, channels, (1, 3), padding=(0, dilation), dilation=(1, dilation))
        self.norm2 = nn.GroupNorm(groups, channels)
        self.se = SqueezeExcite(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.gelu(_time_conv(self.norm1, _time_conv(self.conv1, x)))
        h = self.se(_time_conv(self.norm2, _time_conv(self.conv2, h)))
        return F.gelu(x + h)


class RefinementStage(nn.Module):
    """One refinement stage: (trajectory, history, context) -> residual on the F future steps.

    forward(traj [*G,N_t,K,F,2], history [N_t,T,2], history_valid [N_t,T], context [*G,N_t,K,C_in])
        -> [*G,N_t,K,F,2] the refined trajectory (input + residual)
    """

    def __init__(self, context_dim: int, channels: int, dilations: tuple[int, ...]):
        super().__init__()
        self.inp = nn.Linear(4, channels)  # x, y, valid, is_future
        self.context = nn.Linear(context_dim, channels)
        self.blocks = nn.Sequential(*(DilatedBlock(channels, d) for d in dilations))
        self.out = nn.Linear(channels, 2)
        self.pos_scale = 0.05  # [1/m]

    def forward(self, traj: torch.Tensor, history: torch.Tensor, history_valid: torch.Tensor,
                context: torch.Tensor) -> torch.Tensor:
        f = traj.shape[-2]
        t = history.shape[1]
        shape = torch.broadcast_shapes(traj.shape[:-2], context.shape[:-1])  # [*G,N_t,K]
        hv = history_valid.to(history.dtype)[..., None]
        hist_tok = torch.cat([history * hv * self.pos_scale, hv, torch.zeros_like(hv)], dim=-1)  # [N_t,T,4]
        fut_tok = torch.cat([traj * self.pos_scale, torch.ones_like(traj)], dim=-1)  # [*G,N_t,K,F,4]
        h_hist = self.inp(hist_tok)[:, None]  # [N_t,1,T,c] (shared over modes and candidates)
        h_fut = self.inp(fut_tok)
        h = torch.cat([h_hist.expand(shape + h_hist.shape[-2:]), h_fut.expand(shape + h_fut.shape[-2:])], dim=-2)
        h = h + self.context(context).expand(shape + (h.shape[-1],))[..., None, :]
        h = self.blocks(h.flatten(0, -3))  # [B,T+F,c]
        delta = self.out(h[:, t:]).reshape(shape + (f, 2))
        return traj.expand(shape + (f, 2)) + delta


class MultimodalDecoder(nn.Module):
    """Targets' fused features -> K trajectories per refinement stage and K logits.

    forward(node [*G,N_t,D], node0 [N_t,D], edges [(e [*G,N_t,M,D], mask [*G,N_t,M], relation id)],
            history [N_t,T,2], history_valid [N_t,T], refine=True, plan=(tokens [G,N_t,F,D], mask [G,N_t,F]) | None)
        -> (stages: list of [*G,N_t,K,F,2] (initial first), logits [*G,N_t,K])
    ``plan``: the ego plan's states as extra keys/values of the cross-attention
    (``plan_fusion="decoder"``); G = C candidates broadcast against the shared edges.
    ``refine=False`` stops after the initial regression (which the loss supervises too): a
    cheaper inference option when many candidates are decoded.
    """

    def __init__(self, hidden: int, heads: int, modes: int, future_steps: int, num_relations: int,
                 layers: int = 2, mode_repeats: int = 2, refine_stages: int = 1, refine_channels: int = 32,
                 refine_dilations: tuple[int, ...] = (1, 2), dropout: float = 0.0):
        super().__init__()
        self.modes, self.future_steps, self.mode_repeats = modes, future_steps, mode_repeats
        self.mode_emb = nn.Parameter(torch.randn(modes, hidden) * 0.1)
        self.relation_emb = nn.Embedding(num_relations, hidden)
        self.cross = nn.ModuleList(AttentionBlock(hidden, heads, dropout) for _ in range(layers))
        self.mode_attn = AttentionBlock(hidden, heads, dropout, cross=False)
        self.norm = nn.LayerNorm(hidden)
        self.cls = MLP(hidden, hidden, 1, out_bias=False)  # a bias shared by all K logits is a no-op under softmax
        self.reg = MLP(hidden, hidden, future_steps * 2)
        self.refine = nn.ModuleList(RefinementStage(2 * hidden, refine_channels, refine_dilations)
                                    for _ in range(refine_stages))

    def forward(self, node: torch.Tensor, node0: torch.Tensor,
                edges: list[tuple[torch.Tensor, torch.Tensor, int]], history: torch.Tensor,
                history_valid: torch.Tensor, refine: bool = True,
                plan: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[list[torch.Tensor], torch.Tensor]:
        q = node[..., None, :] + self.mode_emb  # [*G,N_t,K,D]
        groups = [(e + self.relation_emb.weight[rid], m) for e, m, rid in edges if e.shape[-2] > 0]
        if plan is not None:  # plan tokens [G,N_t,F,D] (their own encoder tells them apart), one softmax with the edges
            groups.append(plan)
        for block in self.cross:
            q = block(q, groups)
        for _ in range(self.mode_repeats):
            q = self.mode_attn(q)
        q = self.norm(q)
        logits = self.cls(q)[..., 0]
        disp = self.reg(q).unflatten(-1, (self.future_steps, 2))
        traj = disp.cumsum(dim=-2)
        stages = [traj]
        if self.refine and refine:
            context = torch.cat([node0[:, None, :].expand(q.shape), q], dim=-1)
            for stage in self.refine:
                traj = stage(traj, history, history_valid, context)
                stages.append(traj)
        return stages, logits
