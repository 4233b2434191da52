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

    One softmax runs jointly over all groups, so a group that does not depend on the
    candidate is passed with G = 1 and broadcast (never copied C times). Masked slots get
    zero weight. With ``null_kv`` a learnable key/value pair is always attendable ("attend
    to nothing"): a query without valid keys gets the null value. Without it such a query
    gets exactly 0 (never NaN, finite gradients).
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

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        """[..., L, D] -> [..., H, L, dh]."""
        return x.unflatten(-1, (self.heads, self.head_dim)).transpose(-2, -3)

    def forward(self, query: torch.Tensor,
                groups: Sequence[tuple[torch.Tensor, torch.Tensor | None]]) -> torch.Tensor:
        groups = [(kv, m) for kv, m in groups if kv.shape[-2] > 0]
        if not groups and self.null is None:
            return query.new_zeros(query.shape)
        q = self._split(self.q(query))  # [*G,N,H,Q,dh]
        kvs = []
        for kv, m in groups:
            k, v = self.kv(kv).chunk(2, dim=-1)
            kvs.append((k, v, None if m is None else m.expand(k.shape[:-1])))
        if self.null is not None:  # the null slot: a [1,1,D] group, always valid
            shape = query.shape[:-2] + (1, query.shape[-1])
            kvs.append((self.null[0].expand(shape), self.null[1].expand(shape), None))
        lead = {k.shape[:-2] for k, _, _ in kvs}
        if len(lead) == 1:  # groups of one candidate shape: one fused SDPA call
            k = self._split(torch.cat([k for k, _, _ in kvs], dim=-2))
            v = self._split(torch.cat([v for _, v, _ in kvs], dim=-2))
            if all(m is None for _, _, m in kvs):
                out = F.scaled_dot_product_attention(q, k, v, dropout_p=self._p())
            else:
                mask = torch.cat([torch.ones(k.shape[:-1], dtype=torch.bool, device=k.device) if m is None else m
                                  for k, _, m in kvs], dim=-1)
                out = self._masked_sdpa(q, k, v, mask)
        else:  # candidate-shared and candidate-specific groups: joint softmax without copying to C
            out = self._joint(q, [(self._split(k), self._split(v), m) for k, v, m in kvs])
        return self.o(out.transpose(-2, -3).flatten(-2))

    def _p(self) -> float:
        return self.drop.p if self.training else 0.0

    def _masked_sdpa(self, q, k, v, mask: torch.Tensor) -> torch.Tensor:
        """SDPA with a key mask [*G,N,M]; rows without any valid key give exactly 0 (and finite gradients)."""
        any_valid = mask.any(dim=-1, keepdim=True)  # [*G,N,1]
        empty = not bool(any_valid.all())
        if empty:
            first = torch.zeros_like(mask)
            first[..., 0] = True
            mask = mask | (first & ~any_valid)  # let empty rows attend to slot 0, then zero them below
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask[..., None, None, :], dropout_p=self._p())
        return out * any_valid[..., None, None].to(out.dtype) if empty else out

    def _joint(self, q, groups) -> torch.Tensor:
        """One softmax over groups whose leading (candidate) shapes differ; [*G,N,H,Q,dh]."""
        q = q * self.scale
        scores, masks = [], []
        for k, _, mask in groups:
            s = q @ k.transpose(-1, -2)  # [*G,N,H,Q,M]
            m = None if mask is None else mask[..., None, None, :]
            if m is not None:
                s = s.masked_fill(~m, torch.finfo(s.dtype).min)
            scores.append(s)
            masks.append(m)
        shape = torch.broadcast_shapes(*(s.shape[:-1] for s in scores))
        widths = [s.shape[-1] for s in scores]
        w = torch.cat([s.expand(shape + (s.shape[-1],)) for s in scores], dim=-1).softmax(dim=-1)
        w = self.drop(w)
        out = None
        for wg, (_, v, _), m in zip(w.split(widths, dim=-1), groups, masks):
            if m is not None:
                wg = wg * m  # all-masked rows: uniform weights times 0 -> zero output
            o = wg @ v
            out = o if out is None else out + o
        return out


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
