"""Generic blocks: shapes over candidate batch shapes (), (C,), masking, broadcasting, gradients."""
import pytest
import torch

from predictors.comtp.layers import MLP, AttentionBlock, EdgeMLP, FeedForward, MultiHeadEdgeAttention, gather_nodes

D, H = 16, 4


@pytest.mark.parametrize("lead", [(), (3,)])
def test_mlp_and_ffn_shapes_and_grads(lead):
    x = torch.randn(*lead, 5, D, requires_grad=True)
    for mod, out in ((MLP(D, 8, 7), 7), (FeedForward(D), D)):
        y = mod(x)
        assert y.shape == (*lead, 5, out)
        y.square().sum().backward()
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in mod.parameters())


def test_gather_nodes_and_empty_index():
    x = torch.arange(12.0).reshape(1, 4, 3)
    idx = torch.tensor([[3, 0], [1, 1]])
    out = gather_nodes(x, idx)
    assert out.shape == (1, 2, 2, 3) and torch.equal(out[0, 0, 0], x[0, 3]) and torch.equal(out[0, 1, 1], x[0, 1])
    assert gather_nodes(x, torch.zeros((2, 0), dtype=torch.long)).shape == (1, 2, 0, 3)
    assert gather_nodes(x.expand(5, 4, 3), idx).shape == (5, 2, 2, 3)


def test_edge_mlp_equals_mlp_over_the_concatenation():
    mlp = EdgeMLP(D, (4, 6), 12, 5)
    src, idx = torch.randn(7, D), torch.randint(0, 7, (3, 2))
    a, b = torch.randn(3, 2, 4), torch.randn(3, 2, 6)
    w = torch.cat([mlp.src.weight, mlp.parts[0].weight, mlp.parts[1].weight], 1)
    h = torch.cat([src[idx], a, b], -1) @ w.T + mlp.src.bias
    assert torch.allclose(mlp(src, idx, a, b), mlp.out(h), atol=1e-5)


def reference_attention(att: MultiHeadEdgeAttention, q, kv, mask):
    """Plain per-head softmax attention (loops over heads), the behaviour the fast paths must match."""
    qh = att.q(q).unflatten(-1, (att.heads, -1))
    k, v = att.kv(kv).chunk(2, -1)
    kh, vh = k.unflatten(-1, (att.heads, -1)), v.unflatten(-1, (att.heads, -1))
    if att.null is not None:
        nk = att.null[0].unflatten(-1, (att.heads, -1)).expand(*kh.shape[:-3], 1, att.heads, att.head_dim)
        nv = att.null[1].unflatten(-1, (att.heads, -1)).expand(*vh.shape[:-3], 1, att.heads, att.head_dim)
        kh, vh = torch.cat([nk, kh], -3), torch.cat([nv, vh], -3)
        mask = torch.cat([torch.ones(mask.shape[:-1] + (1,), dtype=torch.bool), mask], -1)
    s = torch.einsum("...qhd,...mhd->...hqm", qh, kh) * att.scale
    s = s.masked_fill(~mask[..., None, None, :], float("-inf"))
    w = torch.nan_to_num(s.softmax(-1), nan=0.0)
    o = torch.einsum("...hqm,...mhd->...qhd", w, vh).flatten(-2)
    return att.o(o)


@pytest.mark.parametrize("null_kv", [False, True])
@pytest.mark.parametrize("lead", [(), (3,)])
def test_edge_attention_matches_reference_with_masks(lead, null_kv):
    att = MultiHeadEdgeAttention(D, H, null_kv=null_kv)
    q, kv = torch.randn(*lead, 6, 2, D), torch.randn(*lead, 6, 5, D)
    mask = torch.rand(*lead, 6, 5) > 0.4
    mask[..., 0, :] = False  # a destination without any edge
    out = att(q, [(kv, mask)])
    assert out.shape == (*lead, 6, 2, D)
    assert torch.allclose(out, reference_attention(att, q, kv, mask), atol=1e-5)
    if not null_kv:
        assert torch.equal(out[..., 0, :, :], torch.zeros_like(out[..., 0, :, :]) + att.o.bias)


def test_edge_attention_groups_share_one_softmax_and_broadcast():
    att = MultiHeadEdgeAttention(D, H, null_kv=True)
    c = 4
    q = torch.randn(c, 6, 3, D)
    shared, own = torch.randn(1, 6, 5, D), torch.randn(c, 6, 2, D)
    m_shared, m_own = torch.rand(1, 6, 5) > 0.3, torch.rand(c, 6, 2) > 0.3
    joint = att(q, [(shared, m_shared), (own, m_own)])  # candidate-shared group passed once
    explicit = att(q, [(torch.cat([shared.expand(c, -1, -1, -1), own], 2),
                        torch.cat([m_shared.expand(c, -1, -1), m_own], 2))])
    assert joint.shape == (c, 6, 3, D) and torch.allclose(joint, explicit, atol=1e-5)


def test_attention_gradients_finite_for_empty_rows():
    att = MultiHeadEdgeAttention(D, H)
    q = torch.randn(4, 1, D, requires_grad=True)
    kv = torch.randn(4, 3, D, requires_grad=True)
    mask = torch.zeros(4, 3, dtype=torch.bool)
    mask[1, :2] = True
    att(q, [(kv, mask)]).sum().backward()
    assert torch.isfinite(q.grad).all() and torch.isfinite(kv.grad).all()
    assert att(q, []).abs().sum() == 0  # no group at all


@pytest.mark.parametrize("lead", [(), (2,)])
def test_attention_block_self_and_cross(lead):
    x = torch.randn(*lead, 5, 4, D)
    mask = torch.rand(*lead, 5, 4) > 0.3
    blk = AttentionBlock(D, H, cross=False)
    assert blk(x, None, self_mask=mask).shape == x.shape
    cross = AttentionBlock(D, H)
    y = cross(x, [(torch.randn(*lead, 5, 7, D), torch.rand(*lead, 5, 7) > 0.5)])
    assert y.shape == x.shape
    y.sum().backward()
    assert all(p.grad is not None for p in cross.parameters())
