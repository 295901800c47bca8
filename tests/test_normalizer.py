"""The exact log-normaliser against independent references, and its derivatives."""

from __future__ import annotations

import math

import pytest
import torch
from reference import log_normalizer_mpmath, log_normalizer_series, log_normalizer_tplquad

from bpp import kernels, log_normalizer, second_moments
from bpp.normalizers import chebyshev_table

LOG_AREA = math.log(2 * math.pi**2)

# A spread of points: moderate, ties, the uniform limit, extremes and mixed scales.
REFERENCE_POINTS = [
    (-1.0, -2.0, -3.0),
    (-7.3, -0.2, -31.0),
    (-5.0, -5.0, -5.0),
    (-40.0, -40.0, -40.0),
    (-1000.0, -1000.0, -1000.0),
    (-1000.0, -1e-3, -1e-4),
    (-1000.0, -1000.0, 0.0),
    (-1000.0, 0.0, 0.0),
    (-1000.0, -30.0, -20.0),
    (-60.0, -40.0, -38.0),
    (-250.0, -251.0, -0.5),
    (-1e-6, 0.0, 0.0),
    (-123.4, -5.6, -0.07),
    (-1e5, -1.0, -0.1),  # beyond the paper's range: still accurate
    (-5e4, -200.0, -30.0),
]


@pytest.fixture(scope="module")
def reference_values() -> list[float]:
    return [log_normalizer_mpmath(z) for z in REFERENCE_POINTS]


def test_uniform_limit_is_log_surface_area():
    z = torch.zeros(3, dtype=torch.float64)
    assert float(log_normalizer(z)) == pytest.approx(LOG_AREA, abs=1e-14)
    # Second-order cumulant expansion under the uniform: E[x_i^2] = 1/4,
    # Var(x_i^2) = 1/16, Cov(x_i^2, x_j^2) = -1/48.
    small = torch.tensor([-1e-3, -2e-3, -3e-3], dtype=torch.float64)
    s1, s2 = float(small.sum()), float((small**2).sum())
    expansion = LOG_AREA + s1 / 4 + 0.5 * (s2 / 16 - (s1**2 - s2) / 48)
    assert float(log_normalizer(small)) == pytest.approx(expansion, abs=1e-9)
    assert torch.allclose(second_moments(z), torch.full((3,), 0.25, dtype=torch.float64))


def test_against_power_series_small_z():
    gen = torch.Generator().manual_seed(0)
    z = -3.0 * torch.rand(4, 3, generator=gen, dtype=torch.float64)
    ours = log_normalizer(z)
    for row, value in zip(z.tolist(), ours.tolist(), strict=True):
        assert value == pytest.approx(log_normalizer_series(tuple(row), terms=45), abs=1e-12)


def test_against_tplquad():
    for z in [(-1.0, -2.0, -3.0), (-8.0, -0.5, -0.5)]:
        ours = float(log_normalizer(torch.tensor(z, dtype=torch.float64)))
        assert ours == pytest.approx(log_normalizer_tplquad(z), abs=1e-9)


def test_float64_against_mpmath(reference_values):
    z = torch.tensor(REFERENCE_POINTS, dtype=torch.float64)
    err = (log_normalizer(z) - torch.tensor(reference_values, dtype=torch.float64)).abs()
    assert float(err.max()) <= 1e-9, err


def test_float32_against_mpmath(reference_values):
    z = torch.tensor(REFERENCE_POINTS, dtype=torch.float32)
    out = log_normalizer(z)
    assert out.dtype == torch.float32
    err = (out.double() - torch.tensor(reference_values, dtype=torch.float64)).abs()
    assert float(err.max()) <= 2e-6, err


def test_float32_torch_path_against_mpmath(reference_values):
    """The pure-torch table evaluation (the fallback without the C++ kernel) is as accurate."""
    table = chebyshev_table.chebyshev_table()
    z = torch.tensor(REFERENCE_POINTS, dtype=torch.float32)
    inside = table.covers(z)
    ref = torch.tensor(reference_values, dtype=torch.float64)[inside]
    value, _ = table.evaluate_torch(z[inside])
    assert float((value.float().double() - ref).abs().max()) <= 2e-6


@pytest.mark.skipif(
    not kernels.load("chebyshev"),
    reason="the C++ kernel is unavailable (BPP_NATIVE=0, or no compiler)",
)
def test_native_kernel_matches_torch_evaluation():
    table = chebyshev_table.chebyshev_table()
    assert table.native
    gen = torch.Generator().manual_seed(3)
    # Log-uniform |z| from 1e-4 to 1e3, ties, both ends, and a batch that is
    # not a multiple of the kernel's block size.
    z = -(10 ** (7 * torch.rand(1001, 3, generator=gen) - 4)).clamp(max=1000.0)
    z = torch.cat([z, torch.tensor([[0.0, 0.0, 0.0], [-1000.0] * 3, [-7.0, -7.0, -7.0]])])
    value, grad = table(z)
    ref_value, ref_grad = table.evaluate_torch(z)
    assert value.dtype == grad.dtype == torch.float32
    assert value.shape == (1004,) and grad.shape == (1004, 3)
    assert float((value.double() - ref_value).abs().max()) < 1e-6
    assert torch.allclose(grad, ref_grad, rtol=2e-6, atol=1e-9)
    # Non-contiguous input is handled.
    value_t, _ = table(z.T.contiguous().T)
    assert torch.equal(value_t, value)


def test_float32_beyond_table_uses_quadrature():
    z = torch.tensor([[-5000.0, -20.0, -1.0], [-1e5, -1e5, -1e5]])
    assert not bool(chebyshev_table.ChebyshevTable.covers(z).any())
    expected = log_normalizer(z.double())
    assert torch.allclose(log_normalizer(z).double(), expected, atol=2e-6, rtol=0)


def test_very_concentrated_matches_laplace_asymptote():
    # N ~ 2 pi^{3/2} / sqrt(|z1 z2 z3|) (1 + O(1/|z|)): two antipodal Gaussian caps.
    z = torch.tensor([-1e5, -2e5, -4e5], dtype=torch.float64)
    asymptote = math.log(2 * math.pi**1.5) - 0.5 * math.log(1e5 * 2e5 * 4e5)
    value = float(log_normalizer(z))
    assert math.isfinite(value)
    assert value == pytest.approx(asymptote, abs=1e-4)


def test_order_does_not_matter_and_gradient_follows_the_entries():
    z = torch.tensor([[-3.0, -70.0, -0.4]], dtype=torch.float64, requires_grad=True)
    perm = [2, 0, 1]
    zp = z[:, perm].detach().requires_grad_(True)
    assert torch.allclose(log_normalizer(z), log_normalizer(zp), atol=0, rtol=1e-15)
    (g,) = torch.autograd.grad(log_normalizer(z).sum(), z)
    (gp,) = torch.autograd.grad(log_normalizer(zp).sum(), zp)
    assert torch.allclose(g[:, perm], gp)
    # The most concentrated axis has the smallest second moment.
    assert g[0, 1] < g[0, 0] < g[0, 2]


@pytest.mark.parametrize(
    "z",
    [
        (-3.0, -3.0, -3.0),  # triple tie
        (-10.0, -10.0, -1.0),  # z1 = z2
        (-10.0, -5.0, 0.0),  # z3 = 0
        (0.0, 0.0, 0.0),  # uniform
        (-200.0, -0.3, -0.3),
        (-0.7, -12.0, -2.5),
    ],
)
def test_gradcheck_and_gradgradcheck(z):
    zt = torch.tensor([z], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(log_normalizer, (zt,))
    assert torch.autograd.gradgradcheck(log_normalizer, (zt,))


def test_tied_gradient_is_split_evenly():
    z = torch.tensor([-6.0, -6.0, -0.5], dtype=torch.float64, requires_grad=True)
    (g,) = torch.autograd.grad(log_normalizer(z), z)
    assert float(g[0]) == pytest.approx(float(g[1]), abs=1e-14)
    # Against a central difference of the sum direction (which is smooth).
    h = 1e-5
    e = torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64)
    fd = (log_normalizer(z.detach() + h * e) - log_normalizer(z.detach() - h * e)) / (2 * h)
    assert float(g[0] + g[1]) == pytest.approx(float(fd), abs=1e-8)


def test_float32_gradient_matches_float64():
    gen = torch.Generator().manual_seed(1)
    z = -(10 ** (3 * torch.rand(64, 3, generator=gen) - 1))
    z32 = z.float().requires_grad_(True)
    z64 = z.double().requires_grad_(True)
    (g32,) = torch.autograd.grad(log_normalizer(z32).sum(), z32)
    (g64,) = torch.autograd.grad(log_normalizer(z64).sum(), z64)
    assert torch.allclose(g32.double(), g64, rtol=1e-4, atol=1e-7)


def test_a_known_bound_gives_the_same_values_unchecked():
    gen = torch.Generator().manual_seed(5)
    z = -500 * torch.rand(64, 3, generator=gen)
    for bound, dtype in [(500.0, torch.float32), (2000.0, torch.float32), (500.0, torch.float64)]:
        zt = z.to(dtype).requires_grad_(True)
        value = log_normalizer(zt, bound=bound)
        (grad,) = torch.autograd.grad(value.sum(), zt)
        zr = z.to(dtype).requires_grad_(True)
        ref = log_normalizer(zr)
        (ref_grad,) = torch.autograd.grad(ref.sum(), zr)
        assert torch.equal(value, ref) and torch.equal(grad, ref_grad)
    # The caller vouches for z: NaN is not caught (it propagates).
    assert bool(torch.isnan(log_normalizer(torch.tensor([float("nan"), -1.0, 0.0]), bound=10.0)))
    with pytest.raises(ValueError, match="bound"):
        log_normalizer(z, bound=-1.0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_float32_on_cuda_uses_the_table(reference_values):
    table = chebyshev_table.chebyshev_table()
    z = torch.tensor(REFERENCE_POINTS, dtype=torch.float32)
    inside = table.covers(z)
    for bound in (None, 1000.0):
        zc = z[inside].cuda().requires_grad_(True)
        value = log_normalizer(zc, bound=bound)
        (grad,) = torch.autograd.grad(value.sum(), zc)
        assert value.is_cuda and value.dtype == torch.float32
        ref = torch.tensor(reference_values, dtype=torch.float64)[inside]
        assert float((value.cpu().double() - ref).abs().max()) <= 2e-6
        assert torch.allclose(grad.cpu(), second_moments(z[inside].double()).float(), rtol=1e-4)
    # Rows beyond the table go to the quadrature on the device as well.
    far = torch.tensor([[-5000.0, -20.0, -1.0]])
    assert torch.allclose(
        log_normalizer(far.cuda()).cpu().double(), log_normalizer(far.double()), atol=2e-6
    )


def test_second_moments_are_probabilities():
    gen = torch.Generator().manual_seed(2)
    z = -500 * torch.rand(32, 3, generator=gen, dtype=torch.float64)
    m = second_moments(z)
    assert bool((m > 0).all()) and bool((m.sum(-1) < 1).all())


def test_batch_shapes():
    z = -torch.rand(2, 5, 3, dtype=torch.float64)
    assert log_normalizer(z).shape == (2, 5)
    assert second_moments(z).shape == (2, 5, 3)
    assert log_normalizer(torch.zeros(3)).shape == ()


@pytest.mark.parametrize(
    ("z", "message"),
    [
        (torch.zeros(4), "shape"),
        (torch.zeros(3, dtype=torch.long), "floating"),
        (torch.tensor([-1.0, float("nan"), 0.0]), "NaN"),
        (torch.tensor([-1.0, -float("inf"), 0.0]), "NaN or infinite"),
    ],
)
def test_bad_input_raises(z, message):
    with pytest.raises(ValueError, match=message):
        log_normalizer(z)
