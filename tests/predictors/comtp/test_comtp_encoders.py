"""Encoders: shapes over batch sizes, masking/pooling behaviour, PointNet invariance, gradients."""
import pytest
import torch

from predictors.comtp.encoders import (EdgeEncoder, GammaEncoder, LightEncoder, PolylineEncoder, PositionEncoder,
                                       TrackEncoder)

D = 16


def track_encoder(pool="last", views=("vehicle", "infra"), steps=16, features=14):
    return TrackEncoder(PositionEncoder(D), features, D, steps, 4, 2, list(views), pool)


@pytest.mark.parametrize("n", [0, 1, 7])
@pytest.mark.parametrize("pool", ["last", "max"])
def test_track_encoder_shapes(n, pool):
    enc = track_encoder(pool)
    x, valid = torch.randn(n, 16, 14), torch.rand(n, 16) > 0.3
    assert enc(x, valid, "vehicle").shape == (n, D)
    assert enc(x, valid, "infra").shape == (n, D)


def test_track_encoder_ignores_invalid_steps_and_uses_views():
    enc = track_encoder("last")
    x = torch.randn(3, 16, 14)
    valid = torch.ones(3, 16, dtype=torch.bool)
    valid[:, 10:] = False  # last valid step: 9
    valid[1, :5] = False
    y = enc(x, valid, "vehicle")
    x2 = x.clone()
    x2[:, 10:] = torch.randn(3, 6, 14) * 100  # garbage after the last valid step
    x2[1, :5] = 1e3
    assert torch.allclose(enc(x2, valid, "vehicle"), y, atol=1e-5)
    x3 = x.clone()
    x3[:, 3] += 1.0  # a valid step changes the node vector
    assert not torch.allclose(enc(x3, valid, "vehicle"), y)
    assert not torch.allclose(enc(x, valid, "infra"), y)  # the views have their own MLPs


def test_track_encoder_single_step_and_empty_history_are_finite():
    enc = track_encoder("last")
    valid = torch.zeros(2, 16, dtype=torch.bool)
    valid[0, -1] = True  # one valid step; row 1 has none
    x = torch.randn(2, 16, 14, requires_grad=True)
    y = enc(x, valid, "vehicle")
    assert torch.isfinite(y).all()
    y.sum().backward()
    assert torch.isfinite(x.grad).all()
    fut = track_encoder("max", views=("plan",), steps=25, features=7)
    assert torch.equal(fut(torch.randn(1, 25, 7), torch.zeros(1, 25, dtype=torch.bool), "plan"), torch.zeros(1, D))


@pytest.mark.parametrize("n", [0, 1, 5])
def test_polyline_encoder_shapes_and_point_order_invariance(n):
    enc = PolylineEncoder(PositionEncoder(D), 6, D, (3, 4, 2, 2))
    pts, attrs = torch.randn(n, 21, 6) * 10, torch.zeros(n, 4, dtype=torch.long)
    y = enc(pts, attrs)
    assert y.shape == (n, D)
    if n:
        perm = torch.randperm(21)
        assert torch.allclose(enc(pts[:, perm], attrs), y, atol=1e-5)
        attrs2 = attrs.clone()
        attrs2[:, 1] = 2  # another turn direction
        assert not torch.allclose(enc(pts, attrs2), y)


def test_polyline_encoder_gradients():
    enc = PolylineEncoder(PositionEncoder(D), 2, D, (3,))
    enc(torch.randn(4, 21, 2), torch.tensor([[0], [1], [2], [0]])).square().sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in enc.parameters())


@pytest.mark.parametrize("s", [0, 3])
def test_light_encoder(s):
    enc = LightEncoder(6, D)
    assert enc(torch.randn(s, 16, 6)).shape == (s, D)


@pytest.mark.parametrize("lead", [1, 3])
def test_edge_and_gamma_encoders(lead):
    gamma = GammaEncoder(D)
    edge = EdgeEncoder(D)
    r = torch.randn(lead, 5, 4, 4)
    g = gamma(r)
    assert g.shape == (lead, 5, 4, D)
    src = torch.randn(lead, 9, D, requires_grad=True)
    e = edge(src, torch.randint(0, 9, (5, 4)), g)
    assert e.shape == (lead, 5, 4, D)
    e.sum().backward()
    assert src.grad.abs().sum() > 0
