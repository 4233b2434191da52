"""CTCA fusion: shapes, edge features reused across layers, pruning schedule, shared/conditioned split."""
import pytest
import torch

from predictors.comtp.fusion import ALL_RELATIONS, CTCAFusion, EdgeState

D = 16
RELS = [ALL_RELATIONS[n] for n in ("agent2agent", "lane2agent", "plan2agent", "lane2lane")]


def edge_state(n_dst, m, n_src, lead=1):
    mask = torch.rand(lead, n_dst, m) > 0.3
    return EdgeState(torch.randint(0, n_src, (n_dst, m)), mask, torch.randn(lead, n_dst, m, D),
                     [torch.randn(lead, n_dst, m, D)])


def inputs(c=3, n_a=5, n_l=7, b=1):
    torch.manual_seed(1)
    nodes = {"agent": torch.randn(1, n_a, D), "lane": torch.randn(1, n_l, D), "plan": torch.randn(c, b, D)}
    edges = {"agent2agent": edge_state(n_a, 4, n_a), "lane2agent": edge_state(n_a, 6, n_l),
             "plan2agent": EdgeState(torch.zeros(n_a, 1, dtype=torch.long), torch.rand(c, n_a, 1) > 0.2,
                                     torch.randn(c, n_a, 1, D), [torch.randn(c, n_a, 1, D)]),
             "lane2lane": edge_state(n_l, 3, n_l)}
    return nodes, edges


def run(fusion, nodes, edges):
    shared = fusion.fuse_shared({"lane": nodes["lane"]}, {n: e for n, e in edges.items() if n in ("lane2agent",
                                                                                                  "lane2lane")})
    out = fusion.fuse_conditioned({"agent": nodes["agent"], "plan": nodes["plan"]}, edges)
    return shared, out


@pytest.mark.parametrize("c", [1, 4])
@pytest.mark.parametrize("layers", [1, 2, 3])
def test_fusion_shapes(c, layers):
    fusion = CTCAFusion(RELS, {"agent", "plan"}, D, 4, layers)
    nodes, edges = inputs(c)
    shared, out = run(fusion, nodes, edges)
    assert out["agent"].shape == (c, 5, D) and shared["lane"].shape == (1, 7, D)
    assert len(edges["lane2agent"].feats) == layers + 1  # e^0 .. e^L of a shared-source relation
    # e^L of agent2agent reads s^{L-1}: candidate-dependent from layer 2 on, shared with one layer
    assert edges["agent2agent"].feats[-1].shape == (c if layers > 1 else 1, 5, 4, D)
    assert edges["plan2agent"].feats[-1].shape == (c, 5, 1, D)


def test_updated_edge_features_feed_the_next_layer():
    """The reference code's typo dropped e^1; here layer 2 updates e^2 from e^1 and attends over e^2."""
    fusion = CTCAFusion(RELS, {"agent", "plan"}, D, 4, 2)
    nodes, edges = inputs(2)
    seen = {}
    fusion.layers[1].edge["lane2agent"].register_forward_hook(lambda m, a, o: seen.setdefault("prev", a[3]))
    fusion.layers[1].norm_kv["lane2agent"].register_forward_hook(lambda m, a, o: seen.setdefault("kv", a[0]))
    fusion.layers[0].norm_kv["lane2agent"].register_forward_hook(lambda m, a, o: seen.setdefault("kv0", a[0]))
    run(fusion, nodes, edges)
    e0, e1, e2 = edges["lane2agent"].feats
    assert seen["prev"] is e1 and torch.equal(seen["kv"], e2) and torch.equal(seen["kv0"], e1)
    assert not torch.allclose(e1, e0) and not torch.allclose(e2, e1)


def test_a_layer_one_update_crosses_an_edge_within_two_layers():
    """Edges are updated before the attention: what agent 0 learns in layer 1 reaches agent 1 in layer 2."""
    fusion = CTCAFusion(RELS, {"agent", "plan"}, D, 4, 2).eval()
    nodes, edges = inputs(2, n_a=2)
    a2a = edges["agent2agent"]
    a2a.index[:] = torch.tensor([[1], [0]]).expand(-1, a2a.index.shape[1])
    a2a.mask[:] = False
    a2a.mask[..., 0] = True  # 0 <-> 1 only
    p2a = edges["plan2agent"]
    p2a.mask[:] = False
    p2a.mask[:, 0] = True  # only agent 0 sees the plan
    base = copy_states(edges)
    out = run(fusion, nodes, base)[1]["agent"]
    nodes2 = dict(nodes, plan=nodes["plan"] + 1.0)
    out2 = run(fusion, nodes2, copy_states(edges))[1]["agent"]
    assert not torch.allclose(out[:, 1], out2[:, 1])


def copy_states(edges):
    return {n: EdgeState(e.index, e.mask, e.gamma, list(e.feats[:1])) for n, e in edges.items()}


def test_schedule_prunes_what_nobody_reads():
    two = CTCAFusion(RELS, {"agent", "plan"}, D, 4, 2)
    (n1, e1), (n2, e2) = two.schedule
    assert n2 == {"agent"} and e2 == {"agent2agent", "lane2agent", "plan2agent"}
    assert n1 == {"agent", "lane"} and "lane2lane" in e1  # lanes last updated in layer 1
    assert "lane2lane" not in two.layers[1].edge and "lane" not in two.layers[1].ffn
    one = CTCAFusion(RELS, {"agent", "plan"}, D, 4, 1)
    assert one.schedule == [({"agent"}, {"agent2agent", "lane2agent", "plan2agent"})]


def test_conditioned_agents_broadcast_equals_explicit_copies():
    fusion = CTCAFusion(RELS, {"agent", "plan"}, D, 4, 2).eval()
    c = 3
    nodes, edges = inputs(c)
    _, out = run(fusion, nodes, {n: EdgeState(e.index, e.mask, e.gamma, list(e.feats)) for n, e in edges.items()})
    copies = {n: (EdgeState(e.index, e.mask.expand(c, -1, -1), e.gamma.expand(c, -1, -1, -1),
                            [f.expand(c, -1, -1, -1) for f in e.feats]) if n == "agent2agent" else
                  EdgeState(e.index, e.mask, e.gamma, list(e.feats))) for n, e in edges.items()}
    fusion.fuse_shared({"lane": nodes["lane"]}, {n: copies[n] for n in ("lane2agent", "lane2lane")})
    explicit = fusion.fuse_conditioned({"agent": nodes["agent"].expand(c, -1, -1), "plan": nodes["plan"]}, copies)
    assert torch.allclose(out["agent"], explicit["agent"], atol=1e-5)


def test_fusion_gradients_reach_every_parameter():
    fusion = CTCAFusion(RELS, {"agent", "plan"}, D, 4, 3)
    nodes, edges = inputs(2)
    shared, out = run(fusion, nodes, edges)
    loss = out["agent"].square().sum() + sum(edges[n].feats[-1].square().sum() for n in
                                             ("agent2agent", "lane2agent", "plan2agent"))
    loss.backward()
    missing = [n for n, p in fusion.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not missing


def test_conditioned_source_into_shared_type_is_rejected():
    with pytest.raises(ValueError, match="agent2lane"):
        CTCAFusion([ALL_RELATIONS["agent2lane"]], {"agent"}, D, 4, 2)
