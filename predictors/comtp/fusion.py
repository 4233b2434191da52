"""CTCA fusion (paper III-D): L transformer layers over the heterogeneous graph, nodes and edges.

Layer k (paper eqs. 2-5):

    e_r^k  = e_r^{k-1} + MLP_r(concat[s^{k-1}, MLP(Γ), e_r^{k-1}])       edges first (see below)
    n'_r   = MHA_r(LN(n^{k-1}), LN(e_r^k))                                query: the node, keys/values: its in-edges
    n''    = n^{k-1} + MLP_n(concat_r n'_r)                               one MLP over the per-type outputs
    n^k    = n'' + FFN_n(n'')                                             type-specific SwiGLU FFN

Deviations, on purpose:

* order: the paper's eq. 2 attends over e^{k-1}, which was built from s^{k-2}, so a source's
  layer-k update would reach its destinations two layers later and a 2-layer model could
  never pass a layer-1 update (e.g. the plan an agent just received) along an edge. Here the
  edges are updated first in each layer (standard message passing: messages from the current
  source states, then aggregation), so keys/values carry s^{k-1} plus the edge history;
* the updated edge features ``e^k`` are carried to layer k+1 (the reference code's typo dropped
  them, so every layer there attended over the initial edge features);
* residual connections and pre-LayerNorm (the paper writes the bare maps);
* each relation's attention has a learnable null key/value, so a node can attend to
  "nothing" (and a node without edges of a type gets a learned constant, never a NaN);
* updates nobody reads are pruned (``CTCAFusion._schedule``): after the last layer only the
  agents and their in-edges are read (by the decoder), so e.g. lanes stop being updated one
  layer before the end. Nodes without in-edges (infra, polygon, future, plan) keep their
  encoder features (s^{k-1} = s^0).

Candidate sharing. A node type is *conditioned* when its features can depend on the ego
candidate: ``plan``, ``agent`` (plan2agent), and ``lane`` only with ``use_agent2lane``.
Everything else is shared. ``fuse_shared`` runs all L layers for the shared node types and
precomputes, for every layer, the edge features of relations with a shared source (lane2agent,
infra2agent, polygon2agent, future2agent: their updates never see a candidate), once.
``fuse_conditioned`` then runs the layers for the conditioned types with the candidate axis
G = C, reading those precomputed edges (G = 1, broadcast, never copied).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from predictors.comtp.layers import MLP, EdgeMLP, FeedForward, MultiHeadEdgeAttention


@dataclass(frozen=True)
class Relation:
    """An edge type ``src2dst`` (greppable name, e.g. ``lane2agent``)."""

    name: str
    src: str
    dst: str


ALL_RELATIONS = {
    "agent2agent": Relation("agent2agent", "agent", "agent"),
    "infra2agent": Relation("infra2agent", "infra", "agent"),
    "lane2agent": Relation("lane2agent", "lane", "agent"),
    "polygon2agent": Relation("polygon2agent", "polygon", "agent"),
    "future2agent": Relation("future2agent", "future", "agent"),
    "plan2agent": Relation("plan2agent", "plan", "agent"),
    "lane2lane": Relation("lane2lane", "lane", "lane"),
    "agent2lane": Relation("agent2lane", "agent", "lane"),
}


@dataclass
class EdgeState:
    """Padded in-edges of one relation during fusion.

    index [N_dst,M] int64 source nodes; mask [G,N_dst,M] bool; gamma [G,N_dst,M,D] the Γ
    embedding; feats: e^0 .. e^k so far, each [G,N_dst,M,D] (G = 1 or C).
    """

    index: torch.Tensor
    mask: torch.Tensor
    gamma: torch.Tensor
    feats: list[torch.Tensor]


class CTCALayer(nn.Module):
    """One CTCA layer (see the module docstring).

    Only the node types in ``node_types`` and the relations in ``edge_names`` are updated (and
    own parameters): ``CTCAFusion`` prunes what no later layer and no decoder reads.
    """

    def __init__(self, relations: list[Relation], node_types: set[str], edge_names: set[str], hidden: int,
                 heads: int, dropout: float = 0.0):
        super().__init__()
        self.relations = relations
        dst_types = sorted(t for t in node_types if any(r.dst == t for r in relations))
        self.into = {t: [r.name for r in relations if r.dst == t] for t in dst_types}
        attn_rel = [n for t in dst_types for n in self.into[t]]
        edge_rel = [r.name for r in relations if r.name in edge_names]
        self.norm_q = nn.ModuleDict({t: nn.LayerNorm(hidden) for t in dst_types})
        self.norm_kv = nn.ModuleDict({n: nn.LayerNorm(hidden) for n in attn_rel})
        self.attn = nn.ModuleDict({n: MultiHeadEdgeAttention(hidden, heads, dropout, null_kv=True) for n in attn_rel})
        self.combine = nn.ModuleDict({t: MLP(len(self.into[t]) * hidden, hidden, hidden) for t in dst_types})
        self.ffn = nn.ModuleDict({t: FeedForward(hidden, dropout=dropout) for t in dst_types})
        self.edge = nn.ModuleDict({n: EdgeMLP(hidden, (hidden, hidden), hidden, hidden) for n in edge_rel})
        self.drop = nn.Dropout(dropout)

    def update_node(self, dst: str, x: torch.Tensor, edges: dict[str, tuple[torch.Tensor, torch.Tensor]]
                    ) -> torch.Tensor:
        """x [G,N,D], edges {relation: (e [G',N,M,D], mask [G',N,M])} -> [G*,N,D]."""
        q = self.norm_q[dst](x)[..., None, :]  # [G,N,1,D]
        outs = []
        for name in self.into[dst]:
            e, mask = edges[name]
            outs.append(self.attn[name](q, [(self.norm_kv[name](e), mask)])[..., 0, :])
        shape = torch.broadcast_shapes(x.shape, *(o.shape for o in outs))
        h = self.combine[dst](torch.cat([o.expand(shape) for o in outs], dim=-1))
        x = x + self.drop(h)
        return x + self.ffn[dst](x)

    def update_edge(self, name: str, src: torch.Tensor, state: EdgeState) -> torch.Tensor:
        """e^k = e^{k-1} + MLP_r([s^{k-1}, Γ, e^{k-1}]): src [G,N_src,D] -> [G*,N_dst,M,D] (``state.feats[-1]`` is e^{k-1})."""
        prev = state.feats[-1]
        if prev.shape[-2] == 0:
            return prev
        return prev + self.edge[name](src, state.index, state.gamma, prev)


class CTCAFusion(nn.Module):
    """L CTCA layers with the shared / conditioned split (module docstring)."""

    def __init__(self, relations: list[Relation], conditioned_types: set[str], hidden: int, heads: int,
                 layers: int, dropout: float = 0.0):
        super().__init__()
        self.relations = {r.name: r for r in relations}
        self.conditioned = set(conditioned_types)
        for r in relations:
            if r.src in self.conditioned and r.dst not in self.conditioned:
                raise ValueError(f"relation {r.name}: a conditioned source makes {r.dst!r} conditioned too")
        self.schedule = self._schedule(relations, layers)
        self.layers = nn.ModuleList(CTCALayer(relations, nodes, edges, hidden, heads, dropout)
                                    for nodes, edges in self.schedule)

    @staticmethod
    def _schedule(relations: list[Relation], layers: int) -> list[tuple[set[str], set[str]]]:
        """(node types, relations) to update in each layer, working back from what the decoder reads.

        After layer L only the agents and the edges into agents are read. Layer k's node
        update of type t reads e^k of t's in-relations (updated earlier in the same layer) and
        n_t^{k-1}; its edge update of r reads s^{k-1} and e_r^{k-1}; so layer k-1 must update
        those sources and keep those edge chains (e.g. with 2 layers the lanes and lane2lane
        edges are updated in layer 1 only).
        """
        updatable = {r.dst for r in relations}
        nodes = {"agent"}
        edges = {r.name for r in relations if r.dst in nodes}
        plan = [(nodes, edges)]
        for _ in range(layers - 1):
            nodes = nodes | {r.src for r in relations if r.name in edges and r.src in updatable}
            edges = edges | {r.name for r in relations if r.dst in nodes}
            plan.append((nodes, edges))
        return plan[::-1]

    @property
    def num_layers(self) -> int:
        return len(self.layers)

    def _shared_src(self, name: str) -> bool:
        return self.relations[name].src not in self.conditioned

    def _step(self, layer: CTCALayer, k: int, nodes: dict[str, torch.Tensor], edges: dict[str, EdgeState],
              node_types: set[str], edge_names: list[str]) -> dict[str, torch.Tensor]:
        """One layer: the edges ``edge_names`` from s^{k-1}, then ``node_types`` from the fresh e^k."""
        for name in edge_names:
            if name in layer.edge:  # pruned relations are not read after this layer
                edges[name].feats.append(layer.update_edge(name, nodes[self.relations[name].src], edges[name]))
        new_nodes = dict(nodes)
        for t in node_types:
            if t in layer.into:  # pruned types keep n^{k-1}: no later layer reads their n^k
                inputs = {n: (edges[n].feats[k], edges[n].mask) for n in layer.into[t]}
                new_nodes[t] = layer.update_node(t, nodes[t], inputs)
        return new_nodes

    def fuse_shared(self, nodes: dict[str, torch.Tensor], edges: dict[str, EdgeState]) -> dict[str, torch.Tensor]:
        """Run every layer for the shared node types; appends e^1..e^L to each shared-source EdgeState.

        nodes: {type: [1,N,D]} encoder features of every shared type; edges: every relation
        with a shared source, with ``feats == [e^0]``. Returns the shared nodes after layer L.
        """
        shared_types = {r.dst for r in self.relations.values() if r.dst not in self.conditioned}
        names = [n for n in edges if self._shared_src(n)]
        for k, layer in enumerate(self.layers, start=1):
            nodes = self._step(layer, k, nodes, edges, shared_types, names)
        return nodes

    def fuse_conditioned(self, nodes: dict[str, torch.Tensor], edges: dict[str, EdgeState]
                         ) -> dict[str, torch.Tensor]:
        """Run every layer for the conditioned node types (candidate axis G = C).

        nodes: {type: [G,N,D]} the conditioned types' encoder features (plan [C,B,D]; agent
        [1,N_a,D] is broadcast to C by the first plan edge); edges: every relation, those with
        a shared source already holding e^0..e^L from ``fuse_shared``, the others e^0 only.
        Returns the conditioned nodes after layer L.
        """
        names = [n for n in edges if not self._shared_src(n)]
        types = {r.dst for r in self.relations.values() if r.dst in self.conditioned}
        for k, layer in enumerate(self.layers, start=1):
            nodes = self._step(layer, k, nodes, edges, types, names)
        return nodes
