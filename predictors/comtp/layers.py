"""Generic building blocks (no Co-MTP knowledge): MLP, SwiGLU feed-forward, multi-head attention over
padded in-edge sets, gathered edge MLPs, self-attention blocks.

Shape conventions: ``D`` feature width, ``N`` destinations (nodes), ``M`` padded in-edges per
destination, ``Q`` queries per destination (1 for a node, K for the modes of a target). Leading
dimensions ``*G`` (the candidate axis, size 1 or C) broadcast between arguments, so a tensor that
does not depend on the candidate is passed once with G = 1 and never copied C times.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn
from torch.nn import functional as F


class MLP(nn.Module):
    """Linear -> LayerNorm -> ReLU -> Linear: [..., in_dim] -> [..., out_dim] (``out_bias=False``: no last bias)."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int, out_bias: bool = True):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.ReLU(inplace=True),
                                 nn.Linear(hidden, out_dim, bias=out_bias))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class FeedForward(nn.Module):
    """Pre-norm SwiGLU feed-forward returning the residual update: [..., D] -> [..., D].

    ``w2(silu(w1 LN(x)) * w3 LN(x))`` (the reference code's FFN is SwiGLU too).
    """

    def __init__(self, dim: int, mult: float = 2.0, dropout: float = 0.0):
        super().__init__()
        hidden = int(dim * mult)
        self.norm = nn.LayerNorm(dim)
        self.w13 = nn.Linear(dim, 2 * hidden)
        self.w2 = nn.Linear(hidden, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, b = self.w13(self.norm(x)).chunk(2, dim=-1)
        return self.drop(self.w2(F.silu(a) * b))


def gather_nodes(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Features of the sources of padded edge sets.

    x [*G,N_src,D], index [N_dst,M] (int64) -> [*G,N_dst,M,D].
    """
    n_dst, m = index.shape
    if n_dst * m == 0:
        return x.new_zeros(x.shape[:-2] + (n_dst, m, x.shape[-1]))
    out = x.index_select(-2, index.reshape(-1))
    return out.reshape(x.shape[:-2] + (n_dst, m, x.shape[-1]))


class EdgeMLP(nn.Module):
    """Edge MLP over ``concat[source feature, *per-edge parts]``, gathered without materialising the concat.

    The first linear layer is split: ``W_s`` is applied to the N_src source nodes and then
    gathered (cheaper than on the N_dst*M edges), each per-edge part gets its own ``W_i``.

    forward(src [*G,N_src,D_s], index [N_dst,M], parts [*G_i,N_dst,M,D_i] ...) -> [*G,N_dst,M,out]
    """

    def __init__(self, src_dim: int, part_dims: Sequence[int], hidden: int, out_dim: int):
        super().__init__()
        self.src = nn.Linear(src_dim, hidden)
        self.parts = nn.ModuleList(nn.Linear(d, hidden, bias=False) for d in part_dims)
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.ReLU(inplace=True), nn.Linear(hidden, out_dim))

    def forward(self, src: torch.Tensor, index: torch.Tensor, *parts: torch.Tensor) -> torch.Tensor:
        h = gather_nodes(self.src(src), index)
        for lin, p in zip(self.parts, parts):
            h = h + lin(p)
        return self.out(h)


class MultiHeadEdgeAttention(nn.Module):
    """Multi-head attention of destination queries over one or more padded groups of keys/values.

    forward(query [*G,N,Q,D], groups [(kv [*G,N,M_g,D], mask [*G,N,M_g] bool or None), ...])
        -> [*G,N,Q,D]

    One softmax runs jointly over all groups. A group's leading (candidate) shape is either the
    query's or all ones (shared by every candidate): a shared group is never copied C times, its
    keys meet the C candidates' queries folded into one query axis, and the parts of the softmax
    are merged by their log-sum-exp (as flash attention merges blocks). Masked slots get zero
    weight. With ``null_kv`` a learnable key/value pair is always attendable ("attend to
    nothing"): a query without valid keys gets the null value. Without it such a query gets
    exactly 0 (never NaN, finite gradients). Every attention product runs on 4-D tensors
    ([batch, heads, queries, keys]).
    """

    def __init__(self, dim: int, heads: int, dropout: float = 0.0, null_kv: bool = False):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim={dim} must be divisible by heads={heads}")
        self.heads, self.head_dim = heads, dim // heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.o = nn.Linear(dim, dim)
        self.null = nn.Parameter(torch.randn(2, dim) * 0.02) if null_kv else None
        self.drop = nn.Dropout(dropout)
        self.scale = 1.0 / math.sqrt(self.head_dim)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """[B,N,L,D] -> [B,N,H,L,dh]."""
        return x.unflatten(-1, (self.heads, self.head_dim)).transpose(-2, -3)

    def forward(self, query: torch.Tensor,
                groups: Sequence[tuple[torch.Tensor, torch.Tensor | None]]) -> torch.Tensor:
        (n, nq, d) = query.shape[-3:]
        groups = [(kv, m) for kv, m in groups if kv.shape[-2] > 0]
        lead = torch.broadcast_shapes(query.shape[:-3], *(kv.shape[:-3] for kv, _ in groups))
        out_shape = lead + (n, nq, d)
        if not groups and self.null is None:
            return query.new_zeros(out_shape)
        g, gq = math.prod(lead), math.prod(query.shape[:-3])
        q = self._heads(self.q(query).reshape(gq, n, nq, d))  # [Gq,N,H,Q,dh], Gq = 1 or G
        # Keys and values by leading shape: "own" (G candidates) or "shared" (G = 1, broadcast).
        parts: dict[str, list] = {"own": [], "shared": []}
        for kv, m in groups:
            kg = math.prod(kv.shape[:-3])
            if kg not in (1, g) or gq not in (1, g) or kv.shape[-3] != n:
                raise ValueError(f"key/value group of shape {tuple(kv.shape)} does not broadcast against the "
                                 f"queries {tuple(query.shape)}")
            mk = None if m is None else m.expand(kv.shape[:-1]).reshape(kg, n, kv.shape[-2])
            parts["own" if kg == g and g > 1 else "shared"].append((kv.reshape(kg, n, kv.shape[-2], d), mk))
        if self.null is not None:  # the null slot: one always valid shared key/value
            parts["shared"].append((None, None))
        blocks = [self._block(q.expand((g,) + q.shape[1:]) if name == "own" else q, parts[name], name == "own")
                  for name in ("shared", "own") if parts[name]]
        if len(blocks) == 1:
            out, _, valid = blocks[0]
        else:  # one softmax over both: merge the two normalised parts by their log-sum-exp
            (o1, l1, v1), (o2, l2, v2) = blocks
            top = torch.maximum(l1, l2)
            w1, w2 = torch.exp(l1 - top), torch.exp(l2 - top)
            out = (o1 * w1[..., None] + o2 * w2[..., None]) / (w1 + w2)[..., None]
            valid = v1 | v2
        out = out * valid[..., None].to(out.dtype)  # no valid key anywhere: exactly 0
        return self.o(out.transpose(-2, -3).flatten(-2).reshape(out_shape))

    def _block(self, q: torch.Tensor, groups: list, own: bool):
        """Attention of ``q`` [G,N,H,Q,dh] over groups (kv [Gk,N,M_g,D], mask [Gk,N,M_g] | None) of one
        leading shape Gk; (None, None) is the null slot.

        Returns (out [G,N,H,Q,dh] normalised over these keys, log-sum-exp [G,N,H,Q] of the scaled
        scores, any valid key [Gk,N,1,1]). Shared keys (Gk = 1) are read by the G candidates'
        queries folded into the query axis ([N,H,G*Q,dh]); the candidates' own keys (Gk = G) by
        G*N batches.
        """
        g, n, h, nq, dh = q.shape
        real = [kv for kv, _ in groups if kv is not None]
        gk = real[0].shape[0] if real else 1
        parts = []
        if real:
            x = real[0] if len(real) == 1 else torch.cat(real, dim=-2)  # [Gk,N,M,D]
            parts.append(self.kv(x).unflatten(-1, (2, h, dh)).permute(3, 0, 1, 4, 2, 5))  # [2,Gk,N,H,M,dh]
        if groups[-1][0] is None:  # the null key/value, last
            parts.append(self.null.view(2, 1, 1, h, 1, dh).expand(2, gk, n, h, 1, dh))
        kv = (parts[0] if len(parts) == 1 else torch.cat(parts, dim=-2)).contiguous()
        m = kv.shape[-2]
        mask = None
        if any(mk is not None for _, mk in groups):
            mask = torch.cat([torch.ones(kk.shape[:-1] if kk is not None else (gk, n, 1), dtype=torch.bool,
                                         device=q.device) if mk is None else mk for kk, mk in groups], dim=-1)
        if own:  # [G*N,H,Q,dh] x [G*N,H,M,dh]
            qq, kk, vv = q.reshape(g * n, h, nq, dh), kv[0].view(g * n, h, m, dh), kv[1].view(g * n, h, m, dh)
            mm = None if mask is None else mask.reshape(g * n, 1, 1, m)
        else:  # [N,H,G*Q,dh] x [N,H,M,dh]
            qq = q.permute(1, 2, 0, 3, 4).reshape(n, h, g * nq, dh)
            kk, vv = kv[0, 0], kv[1, 0]
            mm = None if mask is None else mask[0].reshape(n, 1, 1, m)
        scores = (qq * self.scale) @ kk.transpose(-1, -2)  # [B,H,Q',M]
        if mm is not None:
            scores = scores.masked_fill(~mm, torch.finfo(scores.dtype).min)
        top = scores.amax(dim=-1, keepdim=True)
        weights = torch.exp(scores - top)
        total = weights.sum(dim=-1, keepdim=True)
        lse = (top + torch.log(total))[..., 0]
        out = self.drop(weights / total) @ vv  # [B,H,Q',dh]
        valid = torch.ones((1, n, 1, 1), dtype=torch.bool, device=q.device) if mask is None else \
            mask.any(dim=-1)[..., None, None]  # [Gk,N,1,1]
        if not own:  # back to [G,N,H,Q,...]
            out = out.reshape(n, h, g, nq, dh).permute(2, 0, 1, 3, 4)
            lse = lse.reshape(n, h, g, nq).permute(2, 0, 1, 3)
        else:
            out, lse = out.reshape(g, n, h, nq, dh), lse.reshape(g, n, h, nq)
        return out, lse, valid


class AttentionBlock(nn.Module):
    """Pre-norm attention + SwiGLU FFN with residuals.

    forward(x [*G,N,Q,D], groups as ``MultiHeadEdgeAttention``; None = self-attention over x
    with ``self_mask`` [*G,N,Q]) -> [*G,N,Q,D]. ``cross=True`` (cross-attention over edges):
    the keys get their own LayerNorm and the attention a null key/value; ``cross=False``: a
    self-attention block (temporal encoders, mode attention).
    """

    def __init__(self, dim: int, heads: int, dropout: float = 0.0, cross: bool = True):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim) if cross else None
        self.attn = MultiHeadEdgeAttention(dim, heads, dropout, null_kv=cross)
        self.ffn = FeedForward(dim, dropout=dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, groups=None, self_mask: torch.Tensor | None = None) -> torch.Tensor:
        h = self.norm_q(x)
        if groups is None:
            groups = [(h, self_mask)]
        else:
            groups = [(self.norm_kv(kv), m) for kv, m in groups]
        x = x + self.drop(self.attn(h, groups))
        return x + self.ffn(x)
