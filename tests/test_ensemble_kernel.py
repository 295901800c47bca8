"""EnsembleMLP's fused evaluations (bpp/kernels/ensemble_mlp.cpp) against autograd.

Each case runs the module twice, once with ``native`` on and once off, so
both paths are compared with plain autograd on the same weights; with the
kernel unavailable only the torch path runs.
"""

from __future__ import annotations

import pytest
import torch

from bpp import kernels
from bpp.networks import EnsembleMLP

PATHS = [False, True] if kernels.load("ensemble_mlp") else [False]
# Shapes around the kernel's 128-row blocks: one short block, exactly one, and a ragged tail.
BATCHES = [5, 128, 300]


def make(n, in_dim, hidden, activation, dtype, native, seed=0):
    torch.manual_seed(seed)
    net = EnsembleMLP(n, in_dim, 1, hidden, activation).to(dtype)
    net.native = native and net.native
    return net


def reference_q(net, x):
    """Autograd's ensemble output (n, B), whatever ``net.native`` says."""
    h = x.unsqueeze(0).expand(net.n_members, -1, -1) if x.dim() == 2 else x
    for i, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
        h = torch.baddbmm(b, h, w)
        if i < len(net.weights) - 1:
            h = torch.relu(h) if net.activation == "relu" else torch.tanh(h)
    return h.squeeze(-1)


def tol(dtype):
    return {"rtol": 1e-10, "atol": 1e-12} if dtype == torch.float64 else {}


CASES = [
    # n, in_dim, hidden, activation, shared input
    (2, 4, (256, 256), "relu", True),
    (3, 5, (7,), "tanh", True),
    (2, 5, (6, 5), "relu", False),
    (1, 3, (), "relu", True),
    # wider than the kernel's thin-input loop (16): the first layer is a product
    (2, 20, (6, 5), "relu", True),
    (2, 17, (), "tanh", False),
]


def every_case(test):
    """Run ``test`` on both paths, both dtypes, every batch size and every network."""
    for name, values in (
        ("native", PATHS),
        ("dtype", [torch.float32, torch.float64]),
        ("batch", BATCHES),
        (("n", "in_dim", "hidden", "activation", "shared"), CASES),
    ):
        test = pytest.mark.parametrize(name, values)(test)
    return test


@every_case
def test_forward_and_mse_backward_match_autograd(
    native, dtype, batch, n, in_dim, hidden, activation, shared
):
    net = make(n, in_dim, hidden, activation, dtype, native)
    gen = torch.Generator().manual_seed(1)
    shape = (batch, in_dim) if shared else (n, batch, in_dim)
    x = torch.randn(shape, generator=gen, dtype=dtype)
    y = torch.randn(batch, generator=gen, dtype=dtype)
    with torch.no_grad():
        torch.testing.assert_close(net(x).squeeze(-1), reference_q(net, x), **tol(dtype))

    scale = 0.37
    q_ref = reference_q(net, x)
    loss_ref = scale * (q_ref - y).square().sum()
    params = list(net.parameters())
    grads_ref = torch.autograd.grad(loss_ref, params)
    for p in params:  # stale gradients must be overwritten, not accumulated
        p.grad = torch.full_like(p, float("nan"))
    loss, q = net.mse_backward(x, y, scale)
    assert loss.shape == () and q.shape == (n, batch)
    assert not loss.requires_grad and not q.requires_grad
    torch.testing.assert_close(loss, loss_ref.detach(), **tol(dtype))
    torch.testing.assert_close(q, q_ref.detach(), **tol(dtype))
    for p, g in zip(params, grads_ref, strict=True):
        torch.testing.assert_close(p.grad, g, **tol(dtype))


@every_case
def test_min_output_and_its_action_gradient_match_autograd(
    native, dtype, batch, n, in_dim, hidden, activation, shared
):
    net = make(n, in_dim, hidden, activation, dtype, native)
    gen = torch.Generator().manual_seed(2)
    k = 2 if in_dim > 3 else 1
    f = in_dim - k
    features = torch.randn((batch, f) if shared else (n, batch, f), generator=gen, dtype=dtype)
    action = torch.randn(batch, k, generator=gen, dtype=dtype, requires_grad=True)
    weight = torch.randn(batch, generator=gen, dtype=dtype)  # an arbitrary upstream gradient

    a_in = action if shared else action.expand(n, -1, -1)
    m_ref = reference_q(net, torch.cat([features, a_in], -1)).amin(0)
    (grad_ref,) = torch.autograd.grad((weight * m_ref).sum(), action)

    m = net.min_output(features, action)
    (grad,) = torch.autograd.grad((weight * m).sum(), action)
    torch.testing.assert_close(m, m_ref.detach(), **tol(dtype))
    torch.testing.assert_close(grad, grad_ref, **tol(dtype))
    # The critics are constants in this loss.
    m = net.min_output(features, action)
    m.sum().backward()
    assert all(p.grad is None for p in net.parameters())


@pytest.mark.parametrize("native", PATHS)
def test_min_output_splits_the_gradient_between_tied_members(native):
    net = make(2, 3, (8,), "relu", torch.float64, native)
    with torch.no_grad():  # identical members: every row is a tie
        for p in list(net.weights) + list(net.biases):
            p[1].copy_(p[0])
    features = torch.randn(7, 2, dtype=torch.float64)
    action = torch.randn(7, 1, dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(net.min_output(features, action).sum(), action)
    # d min / d a of two equal members, shared evenly, is one member's gradient.
    single = make(1, 3, (8,), "relu", torch.float64, False)
    with torch.no_grad():
        for dst, src in zip(single.parameters(), net.parameters(), strict=True):
            dst.copy_(src[:1])
    a = action.detach().requires_grad_(True)
    (expected,) = torch.autograd.grad(single(torch.cat([features, a], -1)).sum(), a)
    torch.testing.assert_close(grad, expected)


def test_forward_with_autograd_uses_the_differentiable_path():
    net = make(2, 4, (8,), "relu", torch.float32, True)
    x = torch.randn(6, 4)
    out = net(x)
    assert out.requires_grad  # parameters need gradients, so not the no-grad kernel
    out.sum().backward()
    assert all(p.grad is not None for p in net.parameters())


def test_bad_inputs_name_the_problem():
    net = EnsembleMLP(2, 4, 1, (8,))
    with pytest.raises(ValueError, match=r"target of shape \(6,\)"):
        net.mse_backward(torch.randn(6, 4), torch.randn(5), 1.0)
    with pytest.raises(ValueError, match="f \\+ k = 4"):
        net.min_output(torch.randn(6, 2), torch.randn(6, 1))
    with pytest.raises(ValueError, match="one output"):
        EnsembleMLP(2, 4, 3, (8,)).mse_backward(torch.randn(6, 4), torch.randn(6), 1.0)


@pytest.mark.skipif(len(PATHS) == 1, reason="the C++ kernel 'ensemble_mlp' is unavailable")
def test_kernel_checks_its_arguments():
    net = EnsembleMLP(2, 4, 1, (8,))
    w, b = list(net.weights), list(net.biases)
    with pytest.raises(RuntimeError, match="activation must be 'relu' or 'tanh'"):
        torch.ops.bpp.ensemble_mlp_forward(torch.randn(3, 4), w, b, "gelu")
    with pytest.raises(RuntimeError, match="x has 5 inputs"):
        torch.ops.bpp.ensemble_mlp_forward(torch.randn(3, 5), w, b, "relu")
    with pytest.raises(RuntimeError, match="as many biases as weights"):
        torch.ops.bpp.ensemble_mlp_forward(torch.randn(3, 4), w, b[:1], "relu")
