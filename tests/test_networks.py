"""Shapes, equivalences and initialisation of bpp.networks."""

import pytest
import torch
from torch import nn

from bpp.networks import (
    MLP,
    FlattenEncoder,
    NetworkConfig,
    PointNetConfig,
    PointNetEncoder,
    make_activation,
    make_encoder,
)


def test_mlp_shapes_and_layers():
    torch.manual_seed(0)
    net = MLP(5, 3, hidden=(7, 11), activation="tanh")
    assert net(torch.randn(4, 5)).shape == (4, 3)
    linears = [m for m in net if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(5, 7), (7, 11), (11, 3)]
    assert sum(isinstance(m, nn.Tanh) for m in net) == 2
    assert isinstance(net[-1], nn.Linear)  # no activation after the output layer
    assert len(MLP(5, 3, hidden=())) == 1


def test_mlp_and_activation_errors():
    with pytest.raises(ValueError, match="sizes"):
        MLP(0, 3)
    with pytest.raises(ValueError, match="unknown activation"):
        make_activation("swish")  # type: ignore[arg-type]


def test_pointnet_full_widths_are_the_papers():
    enc = PointNetEncoder(PointNetConfig.full(features_dim=19))
    convs = [(m.in_features, m.out_features) for m in enc.point_net if isinstance(m, nn.Linear)]
    head = [(m.in_features, m.out_features) for m in enc.head if isinstance(m, nn.Linear)]
    assert convs == [(6, 64), (64, 128), (128, 1024)]
    assert head == [(1024, 256), (256, 128), (128, 19)]
    assert sum(isinstance(m, nn.PReLU) for m in enc.modules()) == 6


def test_pointnet_shapes_flat_input_and_permutation_invariance():
    torch.manual_seed(0)
    enc = PointNetEncoder(PointNetConfig.small())
    pts = torch.randn(3, 10, 6)
    out = enc(pts)
    assert out.shape == (3, enc.features_dim)
    torch.testing.assert_close(enc(pts.reshape(3, 60)), out)
    torch.testing.assert_close(enc(pts[:, torch.randperm(10)]), out)
    assert sum(p.numel() for p in enc.parameters()) == 11_093


def test_pointnet_rejects_bad_shapes():
    enc = PointNetEncoder(PointNetConfig.small())
    with pytest.raises(ValueError, match="multiple of"):
        enc(torch.randn(2, 61))
    with pytest.raises(ValueError, match="expects"):
        enc(torch.randn(2, 10, 5))


def test_make_encoder():
    flat = make_encoder(NetworkConfig(), (2, 3))
    assert isinstance(flat, FlattenEncoder) and flat.features_dim == 6
    assert flat(torch.zeros(4, 2, 3)).shape == (4, 6)
    pn = make_encoder(NetworkConfig(encoder="pointnet", pointnet=PointNetConfig.small()), (10, 6))
    assert isinstance(pn, PointNetEncoder)
