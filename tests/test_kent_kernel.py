"""The C++ Kent sampler (bpp/kernels/kent.cpp) against the torch reference in kent.py."""

from __future__ import annotations

import math

import pytest
import torch

from bpp import Bingham, kernels
from bpp.distributions import kent

native = pytest.mark.skipif(
    not kernels.load("kent"),
    reason="the C++ kernel 'kent' is unavailable (BPP_NATIVE=0, or no compiler/ninja)",
)


def rows(z, n, dtype, seed=0):
    """``n`` rows of dispersions ``z`` with random orthogonal M, flat as the sampler takes them."""
    gen = torch.Generator().manual_seed(seed)
    M, _ = torch.linalg.qr(torch.randn(n, 4, 4, generator=gen, dtype=torch.float64))
    zt = torch.tensor(z, dtype=torch.float64).expand(n, 3)
    d = Bingham(M.to(dtype), zt.to(dtype))
    return d, d.z.reshape(-1, 3), d.envelope_b.reshape(-1), d.M.reshape(-1, 4, 4)


def torch_envelope_b(z):
    """The pure-torch solve, whatever the kernel's availability."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(kent, "native_available", lambda *t: False)
        return kent.optimal_envelope_b(z)


@native
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_envelope_b_matches_torch(dtype):
    gen = torch.Generator().manual_seed(1)
    z, _ = torch.sort(-torch.exp(6 * torch.rand(257, 3, generator=gen, dtype=torch.float64)), -1)
    z = torch.cat([z, torch.zeros(1, 3, dtype=torch.float64)]).to(dtype)
    b = torch.ops.bpp.kent_envelope_b(z)
    assert b.dtype == dtype and b.shape == (258,)
    tol = 1e-6 if dtype == torch.float32 else 1e-14
    assert torch.allclose(b, torch_envelope_b(z), rtol=tol, atol=0)
    assert float(b[-1]) == 4.0


@native
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("layout", ["contiguous", "column-major z", "shared z", "shared z and M"])
def test_native_x_is_m_times_the_proposal_of_eps(dtype, layout):
    # 1000 rows: full SIMD blocks and a short last one. z's and M's layouts
    # take different load paths (deinterleaved, broadcast, general).
    _, z, b, M = rows((-40.0, -6.0, -0.5), 1000, dtype)
    if layout in ("contiguous", "column-major z"):
        z = z.contiguous() * torch.linspace(0.5, 2.0, 1000, dtype=dtype)[:, None]
        if layout == "column-major z":
            z = z.T.contiguous().T
        b = kent.optimal_envelope_b(z)
    if layout == "shared z and M":
        M = M[:1].expand(1000, 4, 4)
    torch.manual_seed(2)
    x, eps, proposals = torch.ops.bpp.kent_sample(z, b, M)
    assert x.shape == (1000, 4) and eps.shape == (4, 1000) and proposals.shape == (1000,)
    assert x.dtype == eps.dtype == dtype and proposals.dtype == torch.int64
    assert bool((proposals >= 1).all())
    expected = kent.rotate(M, kent.propose_directions(eps, z, b))
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert torch.allclose(x, expected, atol=tol, rtol=0)
    assert torch.allclose(x.norm(dim=-1), torch.ones(1000, dtype=dtype), atol=tol)


@native
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_proposal_counts_match_the_exact_acceptance_rate(dtype):
    d, z, b, M = rows((-50.0, -10.0, -1.0), 20_000, dtype, seed=3)
    torch.manual_seed(4)
    _, _, proposals = torch.ops.bpp.kent_sample(z, b, M)
    rate = float(d.acceptance_rate[0])
    empirical = 1.0 / float(proposals.double().mean())
    # Count per row is geometric: sd of the mean count is sqrt(1 - p) / p / sqrt(n).
    sem = math.sqrt(1.0 - rate) / rate / math.sqrt(20_000) * rate**2
    assert abs(empirical - rate) < 4 * sem + 1e-3, (empirical, rate)


@native
@pytest.mark.parametrize("n", [0, 1, 17])
def test_native_sampler_small_batches(n):
    _, z, b, M = rows((-3.0, -2.0, -1.0), max(n, 1), torch.float32)
    z, b, M = z[:n].contiguous(), b[:n], M[:n].contiguous()
    x, eps, proposals = torch.ops.bpp.kent_sample(z, b, M)
    assert x.shape == (n, 4) and eps.shape == (4, n) and proposals.shape == (n,)
    assert torch.allclose(x, kent.rotate(M, kent.propose_directions(eps, z, b)), atol=1e-5)
    assert bool((proposals >= 1).all())


@native
def test_native_sampler_rejects_bad_shapes():
    z = torch.zeros(3, 3)
    with pytest.raises(RuntimeError, match="b must be"):
        torch.ops.bpp.kent_sample(z, torch.ones(2), torch.eye(4).expand(3, 4, 4))
    with pytest.raises(RuntimeError, match="M must be"):
        torch.ops.bpp.kent_sample(
            z, torch.ones(3), torch.eye(4, dtype=torch.float64).expand(3, 4, 4)
        )


@native
def test_native_sampler_is_reproducible_and_honours_a_generator():
    _, z, b, M = rows((-8.0, -3.0, -1.0), 500, torch.float32, seed=5)
    torch.manual_seed(6)
    first = torch.ops.bpp.kent_sample(z, b, M)
    torch.manual_seed(6)
    second = torch.ops.bpp.kent_sample(z, b, M)
    for a, c in zip(first, second, strict=True):
        assert torch.equal(a, c)
    g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    torch.manual_seed(8)
    x1, _, _ = kent.sample(z, b, M, generator=g1)
    torch.manual_seed(9)  # the global seed must not matter when a generator is given
    x2, _, _ = kent.sample(z, b, M, generator=g2)
    assert torch.equal(x1, x2)
    assert not torch.equal(x1, first[0])


@native
@pytest.mark.parametrize("z", [(-400.0, -100.0, -2.0), (-1e-3, -1e-3, 0.0)])
def test_native_and_torch_samplers_agree_on_second_moments(z, monkeypatch):
    n = 40_000
    d, zr, b, M = rows(z, 1, torch.float64, seed=10)
    # One distribution for all n rows: the row stride of M and z is 0.
    zr, b, M = zr.expand(n, 3), b.expand(n), M.expand(n, 4, 4)
    torch.manual_seed(11)
    x_native, _, _ = kent.sample(zr, b, M)
    monkeypatch.setattr(kent, "native_available", lambda *t: False)
    x_torch, _, _ = kent.sample(zr, b, M)
    p_native = (x_native @ M[0]) ** 2
    p_torch = (x_torch @ M[0]) ** 2
    diff = p_native.mean(0) - p_torch.mean(0)
    sem = torch.sqrt((p_native.var(0) + p_torch.var(0)) / n)
    assert bool((diff.abs() < 4 * sem + 1e-12).all()), (diff, sem)
    # And both agree with the exact moments (the native one checked here).
    exact = torch.cat([d.second_moments[0], 1 - d.second_moments[0].sum(-1, keepdim=True)])
    assert bool(((p_native.mean(0) - exact).abs() < 4 * p_native.std(0) / math.sqrt(n)).all())


@native
def test_native_sampler_reports_pathological_rows():
    z = torch.tensor([[-1.0, -1.0, 0.0], [float("nan"), -1.0, 0.0]], dtype=torch.float64)
    M = torch.eye(4, dtype=torch.float64).expand(2, 4, 4)
    with pytest.raises(RuntimeError, match=r"no accepted proposal.*row 1: z = \(nan"):
        torch.ops.bpp.kent_sample(z, torch.ones(2, dtype=torch.float64), M)


def test_rsample_rebuilds_the_samples_that_sample_draws():
    """rsample's differentiable x = M w(eps) is the sampler's own x for the same noise."""
    gen = torch.Generator().manual_seed(12)
    M0 = torch.linalg.qr(torch.randn(3, 4, 4, generator=gen, dtype=torch.float64))[0]
    M = M0.clone().requires_grad_(True)
    z = torch.tensor([-8.0, -3.0, -1.0], dtype=torch.float64, requires_grad=True)
    d = Bingham(M, z)
    torch.manual_seed(13)
    x_grad = d.rsample((1000,))
    torch.manual_seed(13)
    x_plain = d.sample((1000,))
    assert x_grad.requires_grad and not x_plain.requires_grad
    assert x_grad.shape == x_plain.shape == (1000, 3, 4)
    assert torch.allclose(x_grad.detach(), x_plain, atol=1e-12, rtol=0)


# ------------------------------------------------------------ the torch sampler
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


@pytest.mark.parametrize("first_round", [1, kent.FIRST_ROUND])
def test_torch_sampler_is_exact_in_both_phases(first_round):
    """Counts follow the exact acceptance rate and moments the exact ones.

    With a first round of one proposal (the CPU's default) about half the rows
    go on to the compacted later rounds; with the masked round of other
    devices almost none do.
    """
    n = 20_000
    d, z, b, _ = rows((-50.0, -10.0, -1.0), 1, torch.float64, seed=3)
    z, b = z.expand(n, 3), b.expand(n)
    gen = torch.Generator().manual_seed(4)
    eps, proposals = kent.sample_standard_normals(z, b, gen, first_round=first_round)
    assert eps.shape == (4, n) and proposals.shape == (n,) and bool((proposals >= 1).all())
    rate = float(d.acceptance_rate[0])
    empirical = 1.0 / float(proposals.double().mean())
    sem = math.sqrt(1.0 - rate) / rate / math.sqrt(n) * rate**2
    assert abs(empirical - rate) < 4 * sem, (empirical, rate)
    w2 = kent.propose_directions(eps, z, b)[:3] ** 2
    exact = d.second_moments[0]
    assert bool(((w2.mean(1) - exact).abs() < 4 * w2.std(1) / math.sqrt(n)).all())


@pytest.mark.parametrize("first_round", [1, kent.FIRST_ROUND])
def test_torch_sampler_empty_batch(first_round):
    z, b = torch.zeros(0, 3), torch.ones(0)
    eps, proposals = kent.sample_standard_normals(z, b, first_round=first_round)
    assert eps.shape == (4, 0) and proposals.shape == (0,)
    with pytest.raises(ValueError, match="first_round"):
        kent.sample_standard_normals(z, b, first_round=0)


@cuda
def test_sampler_on_cuda_matches_exact_moments():
    n = 40_000
    gen = torch.Generator().manual_seed(20)
    M, _ = torch.linalg.qr(torch.randn(4, 4, generator=gen, dtype=torch.float64))
    z = torch.tensor([-400.0, -30.0, -0.5])
    d = Bingham(M.float().cuda(), z.cuda())
    torch.manual_seed(21)
    x, proposals = d.sample_with_proposal_counts((n,))
    assert x.is_cuda and x.shape == (n, 4) and bool((proposals >= 1).all())
    proj2 = ((x.double() @ M.cuda())[:, :3] ** 2).cpu()
    exact = Bingham(M, z.double()).second_moments
    assert bool(((proj2.mean(0) - exact).abs() < 4 * proj2.std(0) / math.sqrt(n)).all())
    # rsample and its score work there too.
    zg = z.cuda().requires_grad_(True)
    x, score = Bingham(M.float().cuda(), zg).rsample_with_score((8,))
    (g,) = torch.autograd.grad((x.sum() + score.sum()), zg)
    assert g.is_cuda and bool(torch.isfinite(g).all())
