"""The Co-MTP model: a plain ``nn.Module`` over a ``GraphBatch`` (no trainer dependency).

    model = CoMTPModel(CoMTPConfig.small())
    out = model(graph)                                   # CoMTPOutput
    # or, sharing everything candidate-independent between C candidates:
    shared = model.encode_shared(graph)                  # encoders + shared CTCA parts, once
    out = model.decode_conditioned(shared, graph.plan)   # plan nodes, agent fusion, decoder (batched over C)

Wiring (each step a few lines in ``encode_shared`` / ``decode_conditioned``):

1. encoders -> n^0 per node type (history tracks, future tracks, PointNet lanes / polygons,
   GRU lights folded into their lanes), Γ embeddings and e^0 for every relation;
2. ``CTCAFusion.fuse_shared``: the layers for candidate-independent nodes and edges;
3. plan nodes and plan2agent edges for the C candidates;
4. ``CTCAFusion.fuse_conditioned``: the layers for the agents (candidate axis C);
5. ``MultimodalDecoder`` on the target agents.

With ``plan_fusion="decoder"`` steps 3-4 go: ``encode_shared`` runs every CTCA layer, the agents
included, once; ``decode_conditioned`` turns each candidate's states into tokens in each target's
frame (``plan_patch`` consecutive states per token) and decodes, C times, only the targets the
plan passes near.

Outputs are in each target's agent frame; ``predictors.comtp.predictor`` converts them.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from coplan.types import LaneRelation, LaneType, PolygonType, TurnDirection
from predictors.comtp.config import AgentView, CoMTPConfig
from predictors.comtp.decoder import MultimodalDecoder
from predictors.comtp.encoders import (EdgeEncoder, GammaEncoder, LightEncoder, PolylineEncoder, PositionEncoder,
                                       TrackEncoder)
from predictors.comtp.fusion import ALL_RELATIONS, CTCAFusion, EdgeState, Relation
from predictors.comtp.graph import (AGENT_FEATURES, FUTURE_FEATURES, LANE_FEATURES, LIGHT_FEATURES, AgentFeature,
                                    EdgeSet, FutureFeature, GraphBatch, PlanInputs, RelPose)
from predictors.comtp.layers import MLP


def model_relations(config: CoMTPConfig) -> list[Relation]:
    """The relations a config's model uses, in a fixed order (agent relations first)."""
    names = ["agent2agent"]
    if config.use_infra_nodes:
        names.append("infra2agent")
    names += ["lane2agent", "polygon2agent"]
    if config.use_others_future:
        names.append("future2agent")
    if config.use_ego_plan and not config.plan_in_decoder:
        names.append("plan2agent")
    names.append("lane2lane")
    if config.use_agent2lane:
        names.append("agent2lane")
    return [ALL_RELATIONS[n] for n in names]


def conditioned_types(config: CoMTPConfig) -> set[str]:
    """Node types whose features may depend on the ego candidate (none when the decoder reads the plan)."""
    if config.plan_in_decoder:
        return set()
    return {"agent", "plan"} | ({"lane"} if config.use_agent2lane else set())


@dataclass(frozen=True)
class CoMTPOutput:
    """Predictions of the graph's targets, each candidate's copy stacked (candidate-major).

    Fields (B_t = C * N_t rows; row ``c * N_t + i`` is target i under candidate c):
        trajectories     [B_t,K,F,2] positions [m] in each target's agent frame, after the last stage
        stages           list of [B_t,K,F,2]: the initial regression, then each refinement stage
                         (``stages[-1] is trajectories``)
        logits           [B_t,K] mode scores (softmax -> probabilities)
        target_agent     [B_t] int64 flat agent index in the graph
        target_slot      [B_t] int64 row of ``GraphBatch.target_agent`` / ``TargetBatch``
        candidate        [B_t] int64 candidate index
        num_candidates   C (1 without plans)
    """

    trajectories: torch.Tensor
    stages: list[torch.Tensor]
    logits: torch.Tensor
    target_agent: torch.Tensor
    target_slot: torch.Tensor
    candidate: torch.Tensor
    num_candidates: int

    @property
    def probabilities(self) -> torch.Tensor:
        """[B_t,K] softmax of the logits."""
        return self.logits.softmax(dim=-1)

    def per_candidate(self, x: torch.Tensor) -> torch.Tensor:
        """[B_t,...] -> [C,N_t,...]."""
        return x.unflatten(0, (self.num_candidates, -1))


@dataclass
class SharedEncoding:
    """Everything of a graph that does not depend on the ego candidate (``CoMTPModel.encode_shared``).

    Fields:
        graph   the GraphBatch it encodes (its ``plan`` is ignored)
        node0   {type: [N,D]} encoder features n^0 (agent, infra, lane, polygon, future)
        nodes   {type: [1,N,D]} shared node features after the last CTCA layer
        edges   {relation: EdgeState}: relations with a shared source hold e^0..e^L;
                relations with a conditioned source (agent2agent, agent2lane) hold e^0 only
                (a copy is extended per ``decode_conditioned`` call)
    """

    graph: GraphBatch
    node0: dict[str, torch.Tensor]
    nodes: dict[str, torch.Tensor]
    edges: dict[str, EdgeState] = field(default_factory=dict)


POS_SCALE = 0.05  # [1/m] plan-token positions (40 m -> 2)
VEL_SCALE = 0.1  # [s/m] plan-token velocities
PLAN_TOKEN_FEATURES = 7  # x, y, vx, vy, cos, sin of the heading, distance; all in the target's frame


def _output(stages: list[torch.Tensor] | None, logits: torch.Tensor | None, tgt: torch.Tensor, c: int,
            empty: tuple[int, int, int] | None = None) -> CoMTPOutput:
    """Decoder outputs [G,N_t,K,F,2] / [G,N_t,K] (G = 1 or c) -> the candidate-major ``CoMTPOutput``.

    ``stages``/``logits`` None: no target was decoded (a scene with no agent but the ego, N_t = 0);
    ``empty`` = (K, F, number of stages) then gives the shapes of the empty output.
    """
    if stages is None:
        if empty is None or tgt.numel() != 0:
            raise ValueError("_output: decoder outputs missing for a non-empty target set")
        k, f, num_stages = empty
        zeros = tgt.new_zeros((c, 0, k, f, 2), dtype=torch.float32)
        stages, logits = [zeros] * num_stages, tgt.new_zeros((c, 0, k), dtype=torch.float32)
    n_t, k, f = stages[0].shape[1:4]
    stages = [s.expand(c, n_t, k, f, 2).reshape(c * n_t, k, f, 2) for s in stages]
    logits = logits.expand(c, n_t, k).reshape(c * n_t, k)
    slot = torch.arange(n_t, device=tgt.device).repeat(c)
    return CoMTPOutput(trajectories=stages[-1], stages=stages, logits=logits, target_agent=tgt[slot],
                       target_slot=slot, candidate=torch.arange(c, device=tgt.device).repeat_interleave(n_t),
                       num_candidates=c)


class CoMTPModel(nn.Module):
    """Co-MTP: encoders -> CTCA fusion -> multimodal decoder (paper III); config selects the variant."""

    def __init__(self, config: CoMTPConfig = CoMTPConfig()):
        super().__init__()
        self.config = config
        d, h = config.hidden, config.num_heads
        self.relations = model_relations(config)
        self.relation_ids = {r.name: i for i, r in enumerate(self.relations)}
        self.conditioned = conditioned_types(config)
        self.agent_view = "infra" if config.agent_view is AgentView.INFRASTRUCTURE else "vehicle"
        history_views = [self.agent_view] + (["infra"] if config.use_infra_nodes and self.agent_view != "infra"
                                             else [])
        future_views = ((["plan"] if config.use_ego_plan and not config.plan_in_decoder else [])
                        + (["infra"] if config.use_others_future else []))

        self.position = PositionEncoder(d)
        self.history = TrackEncoder(self.position, AGENT_FEATURES, d, config.history_steps, h,
                                    config.temporal_layers, history_views, "last", config.dropout)
        self.future = (TrackEncoder(self.position, FUTURE_FEATURES, d, config.future_steps, h,
                                    config.temporal_layers, future_views, "max", config.dropout)
                       if future_views else None)
        self.lane = PolylineEncoder(self.position, LANE_FEATURES, d,
                                    (len(LaneType), len(TurnDirection), 2, 2))
        self.polygon = PolylineEncoder(self.position, 2, d, (len(PolygonType),))
        if config.use_lights:
            self.light = LightEncoder(LIGHT_FEATURES, d)
            self.light_proj = nn.Linear(d, d)
            self.no_light = nn.Parameter(torch.zeros(d))
        self.gamma = GammaEncoder(d)
        self.lane_kind = nn.Embedding(len(LaneRelation), d)
        self.edge_init = nn.ModuleDict({r.name: EdgeEncoder(d) for r in self.relations})
        self.fusion = CTCAFusion(self.relations, self.conditioned, d, h, config.num_layers, config.dropout)
        self.decoder = MultimodalDecoder(d, h, config.num_modes, config.future_steps, len(self.relations),
                                         config.decoder_layers, config.mode_attention_repeats,
                                         config.refine_stages, config.refine_channels, config.refine_dilations,
                                         config.dropout)
        if self.config.plan_in_decoder:
            self.plan_token = MLP(PLAN_TOKEN_FEATURES * config.plan_patch, d, d)
            self.plan_time = nn.Parameter(torch.randn(config.plan_tokens, d) * 0.1)

    # ------------------------------------------------------------------ helpers
    def _edge_state(self, name: str, edges: EdgeSet, src: torch.Tensor) -> EdgeState:
        gamma = self.gamma(edges.r)
        if edges.kind is not None:
            gamma = gamma + self.lane_kind(edges.kind)
        e0 = self.edge_init[name](src, edges.src, gamma)
        return EdgeState(edges.src, edges.mask, gamma, [e0])

    # ------------------------------------------------------------------ the two phases
    def encode_shared(self, graph: GraphBatch) -> SharedEncoding:
        """Encoders and the candidate-independent CTCA parts of ``graph`` (its ``plan`` is not read)."""
        cfg = self.config
        valid = graph.x_agent[..., AgentFeature.VALID] > 0.5
        node0 = {"agent": self.history(graph.x_agent, valid, self.agent_view)}
        if cfg.use_infra_nodes:
            node0["infra"] = self.history(graph.x_infra, graph.x_infra[..., AgentFeature.VALID] > 0.5, "infra")
        stride = cfg.map_point_stride
        lane = self.lane(graph.x_lane[:, ::stride], graph.attr_lane)
        if cfg.use_lights:
            lane = lane + self._lights(graph, lane)
        node0["lane"] = lane
        node0["polygon"] = self.polygon(graph.x_polygon[:, ::stride], graph.type_polygon[:, None])
        if cfg.use_others_future:
            node0["future"] = self.future(graph.x_future, graph.x_future[..., FutureFeature.VALID] > 0.5, "infra")
        x0 = {t: v[None] for t, v in node0.items()}
        edges = {r.name: self._edge_state(r.name, getattr(graph, r.name), x0[r.src])
                 for r in self.relations if r.name != "plan2agent"}
        shared_in = {t: v for t, v in x0.items() if t not in self.conditioned}
        shared_edges = {n: e for n, e in edges.items() if ALL_RELATIONS[n].src not in self.conditioned}
        nodes = self.fusion.fuse_shared(shared_in, shared_edges)
        return SharedEncoding(graph, node0, nodes, edges)

    def _lights(self, graph: GraphBatch, lane: torch.Tensor) -> torch.Tensor:
        """[N_l,D] light contribution: mean of the GRU codes of a lane's signals, or the no-light vector."""
        n_l = lane.shape[0]
        light = self.light(graph.x_light)
        src, dst = graph.light2lane
        light = light.to(lane.dtype)
        total = lane.new_zeros((n_l, lane.shape[1])).index_add_(0, dst, light[src])
        count = torch.bincount(dst, minlength=n_l).to(lane.dtype)[:, None]
        has = count > 0
        return torch.where(has, self.light_proj(total / count.clamp(min=1.0)), self.no_light.expand_as(lane))

    def decode_conditioned(self, shared: SharedEncoding, plan: PlanInputs | None, refine: bool = True
                           ) -> CoMTPOutput:
        """Plan nodes, the conditioned CTCA layers and the decoder, batched over the C candidates.

        ``refine=False`` skips the refinement stages (output = the initial regression, which is
        trained too): ~2.5x faster for many candidates, slightly less accurate.
        """
        if self.config.plan_in_decoder:
            return self._decode_plan_tokens(shared, plan, refine)
        cfg, graph, d = self.config, shared.graph, self.config.hidden
        edges = {n: (EdgeState(e.index, e.mask, e.gamma, list(e.feats)) if ALL_RELATIONS[n].src in self.conditioned
                     else e) for n, e in shared.edges.items()}
        nodes = {"agent": shared.node0["agent"][None]}
        if "lane" in self.conditioned:
            nodes["lane"] = shared.node0["lane"][None]
        c = 1
        if cfg.use_ego_plan:
            n_a, b = graph.num_agents, graph.num_scenes
            if plan is not None:
                c = plan.num_candidates
                xp = plan.x_plan.flatten(0, 1)
                feat = self.future(xp, xp[..., FutureFeature.VALID] > 0.5, "plan").unflatten(0, (c, b))
                nodes["plan"] = feat
                edges["plan2agent"] = self._edge_state("plan2agent", plan.plan2agent, feat)
            else:  # no plan: an empty relation (attention over nothing gives 0)
                x = graph.x_agent
                empty = EdgeSet(torch.zeros((n_a, 0), dtype=torch.long, device=x.device),
                                torch.zeros((1, n_a, 0), dtype=torch.bool, device=x.device),
                                x.new_zeros((1, n_a, 0, 4)))
                nodes["plan"] = x.new_zeros((1, b, d))
                edges["plan2agent"] = EdgeState(empty.src, empty.mask, x.new_zeros((1, n_a, 0, d)),
                                                [x.new_zeros((1, n_a, 0, d))])
        fused = self.fusion.fuse_conditioned(nodes, edges)

        tgt = graph.target_agent
        node = fused["agent"][:, tgt]  # [G,N_t,D]
        into = [(edges[r.name].feats[-1][:, tgt], edges[r.name].mask[:, tgt], self.relation_ids[r.name])
                for r in self.relations if r.dst == "agent"]
        hist = graph.x_agent[tgt]
        stages, logits = self.decoder(node, shared.node0["agent"][tgt], into, hist[..., :2],
                                      hist[..., AgentFeature.VALID] > 0.5, refine)
        return _output(stages, logits, tgt, c)

    def _decode_plan_tokens(self, shared: SharedEncoding, plan: PlanInputs | None, refine: bool) -> CoMTPOutput:
        """``plan_fusion="decoder"``: the fused agents are candidate-independent; the decoder of each
        target the plan passes near also cross-attends to the plan's tokens in its frame.

        With C > 1 candidates only those targets (the plan2agent gate under some candidate) are
        decoded C times; the others once (their plan tokens would all be masked: same result).
        """
        graph, tgt = shared.graph, shared.graph.target_agent
        node = shared.nodes["agent"][:, tgt]  # [1,N_t,D]
        node0 = shared.node0["agent"][tgt]
        into = [(shared.edges[r.name].feats[-1][:, tgt], shared.edges[r.name].mask[:, tgt], self.relation_ids[r.name])
                for r in self.relations if r.dst == "agent"]
        hist = graph.x_agent[tgt]
        hist_xy, hist_valid = hist[..., :2], hist[..., AgentFeature.VALID] > 0.5
        if plan is None:
            stages, logits = self.decoder(node, node0, into, hist_xy, hist_valid, refine)
            return _output(stages, logits, tgt, 1)
        c = plan.num_candidates
        tokens, mask = self._plan_tokens(plan, graph, tgt)  # [C,N_t,P,D], [C,N_t,P]
        if c == 1:
            stages, logits = self.decoder(node, node0, into, hist_xy, hist_valid, refine, plan=(tokens, mask))
            return _output(stages, logits, tgt, 1)
        linked = mask.any(dim=-1).any(dim=0)  # [N_t]
        rows = {True: linked.nonzero()[:, 0], False: (~linked).nonzero()[:, 0]}
        stages = logits = None
        for is_linked, idx in rows.items():
            if idx.numel() == 0:
                continue
            sub = [(e[:, idx], m[:, idx], rid) for e, m, rid in into]
            s_stages, s_logits = self.decoder(node[:, idx], node0[idx], sub, hist_xy[idx], hist_valid[idx], refine,
                                              plan=(tokens[:, idx], mask[:, idx]) if is_linked else None)
            if stages is None:  # [C,N_t,...] outputs, filled part by part
                stages = [s.new_zeros((c, tgt.shape[0]) + s.shape[2:]) for s in s_stages]
                logits = s_logits.new_zeros((c, tgt.shape[0]) + s_logits.shape[2:])
            for full, part in zip(stages, s_stages):
                full[:, idx] = part
            logits[:, idx] = s_logits
        return _output(stages, logits, tgt, c, (self.config.num_modes, self.config.future_steps,
                                                1 + (self.config.refine_stages if refine else 0)))

    def _plan_tokens(self, plan: PlanInputs, graph: GraphBatch, tgt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The C plans' states in each target's frame as decoder tokens, p = ``plan_patch`` states each.

        Returns tokens [C,N_t,P,D] and mask [C,N_t,P], P = F/p (a patch with a valid step of a
        present plan whose path passes within the target's gate, i.e. the plan2agent edge exists).
        Invalid steps inside a patch enter as zeros.
        """
        xp = plan.x_plan[:, graph.batch_agent[tgt]]  # [C,N_t,F,7] in the ego frame
        r = plan.plan2agent.r[:, tgt, 0]  # [C,N_t,4] ego frame in the target frame
        gate = plan.plan2agent.mask[:, tgt, 0]  # [C,N_t]
        sin, cos = r[..., RelPose.SIN, None], r[..., RelPose.COS, None]

        def rotate(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            return cos * x - sin * y, sin * x + cos * y

        px, py = rotate(xp[..., FutureFeature.X], xp[..., FutureFeature.Y])
        px, py = px + r[..., RelPose.DX, None], py + r[..., RelPose.DY, None]
        vx, vy = rotate(xp[..., FutureFeature.VX], xp[..., FutureFeature.VY])
        hc, hs = rotate(xp[..., FutureFeature.COS], xp[..., FutureFeature.SIN])
        dist = torch.sqrt(px * px + py * py + 1e-6)  # not hypot: its gradient at 0 (masked rows) is NaN
        feat = torch.stack([px * POS_SCALE, py * POS_SCALE, vx * VEL_SCALE, vy * VEL_SCALE, hc, hs,
                            dist * POS_SCALE], dim=-1)
        valid = (xp[..., FutureFeature.VALID] > 0.5) & gate[..., None]  # [C,N_t,F]
        feat = feat * valid[..., None]
        p = self.config.plan_patch
        tokens = self.config.plan_tokens
        feat = feat.reshape(*feat.shape[:2], tokens, p * PLAN_TOKEN_FEATURES)  # [C,N_t,P,p*7]
        mask = valid.reshape(*valid.shape[:2], tokens, p).any(dim=-1)
        return self.plan_token(feat) + self.plan_time, mask

    def forward(self, graph: GraphBatch) -> CoMTPOutput:
        """``decode_conditioned(encode_shared(graph), graph.plan)``."""
        return self.decode_conditioned(self.encode_shared(graph), graph.plan)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
