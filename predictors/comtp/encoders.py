"""Co-MTP node and edge encoders (paper III-C, "Relative spatial-temporal encoding").

* ``PositionEncoder``: the one shared coordinate MLP (x, y -> D) used by every track step,
  future step and map point.
* ``TrackEncoder``: per-step tokens = view-specific MLP over [position embedding, other
  features] (one MLP per view: vehicle side / infrastructure, or plan / infrastructure
  prediction), plus a learnable time embedding, then masked temporal self-attention
  (``temporal_layers``, paper: 2) shared by the views of one time domain, then pooling:
  ``"last"`` = the last valid token (history: the token at the frame's step, which has
  attended to the whole valid history), ``"max"`` = masked max over tokens (future nodes,
  which have no distinguished step).
* ``PolylineEncoder``: PointNet (point MLP, max-pool, concat the pooled vector back to every
  point, MLP, max-pool) on top of the shared position MLP, plus attribute embeddings.
* ``LightEncoder``: Linear + GRU over a signal's colour sequence (last hidden state).
* ``EdgeEncoder``: e^0 = MLP_r(concat[s^0, MLP(Γ)]) with the Γ MLP shared by all relations
  and MLP_r specific to the relation (paper eq. 1).
"""
from __future__ import annotations

import torch
from torch import nn

from predictors.comtp.layers import MLP, AttentionBlock, EdgeMLP


class PositionEncoder(nn.Module):
    """[..., 2] positions [m] -> [..., D] (shared by all node types)."""

    def __init__(self, hidden: int, scale: float = 0.05):
        super().__init__()
        self.scale = scale  # [1/m]: positions of +-100 m enter as +-5
        self.mlp = MLP(2, hidden, hidden)

    def forward(self, xy: torch.Tensor) -> torch.Tensor:
        return self.mlp(xy * self.scale)


class TrackEncoder(nn.Module):
    """Temporal encoder of track-like nodes of several views sharing the self-attention layers.

    forward(x [N,T,F], valid [N,T] bool, view: str) -> [N,D]
    ``x[..., :2]`` are the positions (through the shared ``PositionEncoder``), the rest are
    the other per-step features (the view's MLP sees [pos embedding, rest]).
    """

    def __init__(self, position: PositionEncoder, features: int, hidden: int, steps: int, heads: int,
                 layers: int, views: list[str], pool: str, dropout: float = 0.0):
        super().__init__()
        if pool not in ("last", "max"):
            raise ValueError(f"pool must be 'last' or 'max', got {pool!r}")
        self.position, self.pool = position, pool
        self.views = nn.ModuleDict({v: MLP(hidden + features - 2, hidden, hidden) for v in views})
        self.time = nn.Parameter(torch.randn(steps, hidden) * 0.02)
        self.blocks = nn.ModuleList(AttentionBlock(hidden, heads, dropout, cross=False) for _ in range(layers))
        self.norm = nn.LayerNorm(hidden)

    def forward(self, x: torch.Tensor, valid: torch.Tensor, view: str) -> torch.Tensor:
        n, t, _ = x.shape
        if n == 0:
            return x.new_zeros((0, self.time.shape[1]))
        h = self.views[view](torch.cat([self.position(x[..., :2]), x[..., 2:]], dim=-1)) + self.time[:t]
        for block in self.blocks:
            h = block(h, None, self_mask=valid)
        h = self.norm(h)
        if self.pool == "last":
            t_idx = torch.arange(t, device=x.device)
            last = torch.where(valid, t_idx, torch.zeros_like(t_idx)).amax(dim=1)  # 0 when none valid
            return h[torch.arange(n, device=x.device), last]
        h = h.masked_fill(~valid[..., None], torch.finfo(h.dtype).min).amax(dim=1)
        return torch.where(valid.any(1, keepdim=True), h, torch.zeros_like(h))


class PolylineEncoder(nn.Module):
    """PointNet over map elements with categorical attributes.

    forward(points [N,W,F] (x, y first), attributes [N,n_attr] int64) -> [N,D]
    ``vocab`` gives the number of codes of each attribute column. Per point: shared position
    MLP (+ a linear map of the extra point features) -> ReLU -> Linear; max-pool; the pooled
    vector is added back to every point (``W_a h + W_b g``, i.e. a linear map of the concat)
    -> ReLU -> max-pool -> + attribute embeddings -> LayerNorm. Kept lean on purpose: the
    per-point work dominates the cost of the whole model on CPU.
    """

    def __init__(self, position: PositionEncoder, features: int, hidden: int, vocab: tuple[int, ...]):
        super().__init__()
        self.position = position
        self.extra = nn.Linear(features - 2, hidden) if features > 2 else None
        self.point = nn.Linear(hidden, hidden)
        self.local = nn.Linear(hidden, hidden)
        self.pooled = nn.Linear(hidden, hidden, bias=False)
        self.attrs = nn.ModuleList(nn.Embedding(v, hidden) for v in vocab)
        self.norm = nn.LayerNorm(hidden)

    def forward(self, points: torch.Tensor, attributes: torch.Tensor) -> torch.Tensor:
        if points.shape[0] == 0:
            return points.new_zeros((0, self.norm.normalized_shape[0]))
        h = self.position(points[..., :2])
        if self.extra is not None:
            h = h + self.extra(points[..., 2:])
        h = self.point(torch.relu(h))
        g = h.max(dim=1).values
        h = torch.relu(self.local(h) + self.pooled(g)[:, None]).max(dim=1).values
        for i, emb in enumerate(self.attrs):
            h = h + emb(attributes[:, i])
        return self.norm(h)


class LightEncoder(nn.Module):
    """Traffic-light sequences [S,T,F] -> [S,D] (Linear + GRU, last hidden state)."""

    def __init__(self, features: int, hidden: int):
        super().__init__()
        self.inp = nn.Sequential(nn.Linear(features, hidden), nn.ReLU(inplace=True))
        self.gru = nn.GRU(hidden, hidden, batch_first=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[0] == 0:
            return x.new_zeros((0, self.gru.hidden_size))
        _, h = self.gru(self.inp(x))
        return h[-1]


class EdgeEncoder(nn.Module):
    """Initial edge features of one relation: e^0 = MLP_r(concat[s^0, gamma]).

    forward(src [*G,N_src,D], index [N_dst,M], gamma [*G,N_dst,M,D]) -> [*G,N_dst,M,D];
    ``gamma`` is the shared Γ embedding (``GammaEncoder``).
    """

    def __init__(self, hidden: int):
        super().__init__()
        self.mlp = EdgeMLP(hidden, (hidden,), hidden, hidden)

    def forward(self, src: torch.Tensor, index: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
        return self.mlp(src, index, gamma)


class GammaEncoder(nn.Module):
    """The shared MLP over Γ = (dx, dy, sin, cos) [...,4] -> [...,D] (dx, dy scaled like positions)."""

    def __init__(self, hidden: int, scale: float = 0.05):
        super().__init__()
        self.register_buffer("scale", torch.tensor([scale, scale, 1.0, 1.0]), persistent=False)
        self.mlp = MLP(4, hidden, hidden)

    def forward(self, r: torch.Tensor) -> torch.Tensor:
        return self.mlp(r * self.scale)
