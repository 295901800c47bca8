"""Gaussian heads: densities against torch.distributions, the tanh log-det, entropies."""

from __future__ import annotations

import math

import pytest
import torch
from torch.distributions import AffineTransform, Normal, TanhTransform, TransformedDistribution

from bpp.distributions.gaussian import (
    LOG_STD_MAX,
    DiagGaussianHead,
    GPPRotationHead,
    TanhGaussianHead,
    TanhGPPRotationHead,
    log_one_minus_tanh_sq,
)

LOW = [-2.0, 0.5, -1.0]
HIGH = [2.0, 3.0, 5.0]


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _params(batch: int, dim: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    mean = torch.randn(batch, dim, generator=g, dtype=torch.float64)
    log_std = torch.empty(batch, dim, dtype=torch.float64).uniform_(-1.5, 0.5, generator=g)
    return torch.cat([mean, log_std], dim=-1)


def _bounds() -> tuple[torch.Tensor, torch.Tensor]:
    low = torch.tensor(LOW, dtype=torch.float64)
    high = torch.tensor(HIGH, dtype=torch.float64)
    return (high + low) / 2, (high - low) / 2


def test_diag_gaussian_log_prob_and_entropy_match_normal() -> None:
    params = _params(6, 3)
    mean, std = params[:, :3], params[:, 3:].exp()
    dist = DiagGaussianHead(3).distribution(params)
    ref = Normal(mean, std)
    x = ref.sample()
    torch.testing.assert_close(dist.log_prob(x), ref.log_prob(x).sum(-1))
    torch.testing.assert_close(dist.entropy(), ref.entropy().sum(-1))
    torch.testing.assert_close(dist.mode, mean)


def test_diag_gaussian_bounds_are_an_affine_map() -> None:
    params = _params(6, 3, seed=1)
    mean, std = params[:, :3], params[:, 3:].exp()
    centre, half = _bounds()
    dist = DiagGaussianHead(3, LOW, HIGH).distribution(params)
    ref = Normal(centre + half * mean, half * std)  # the image of N(mean, std) under c + h u
    a = ref.sample()
    torch.testing.assert_close(dist.log_prob(a), ref.log_prob(a).sum(-1))
    torch.testing.assert_close(dist.entropy(), ref.entropy().sum(-1))
    torch.testing.assert_close(dist.mode, centre + half * mean)
    torch.manual_seed(0)
    samples = torch.stack([dist.sample() for _ in range(4000)])
    z = (samples.mean(0) - ref.mean) / (ref.stddev / math.sqrt(4000))
    assert z.abs().max() < 4.5


def test_tanh_log_prob_matches_transformed_distribution() -> None:
    params = _params(8, 3, seed=2)
    mean, std = params[:, :3], params[:, 3:].exp()
    centre, half = _bounds()
    dist = TanhGaussianHead(3, LOW, HIGH).distribution(params)
    ref = TransformedDistribution(
        Normal(mean, std), [TanhTransform(), AffineTransform(centre, half)]
    )
    a = ref.sample()
    torch.testing.assert_close(dist.log_prob(a), ref.log_prob(a).sum(-1), rtol=1e-9, atol=1e-9)


def test_tanh_log_det_against_numerical_jacobian() -> None:
    """log p(a) = log N(u) - log|det da/du|, the Jacobian by central differences."""
    params = _params(4, 3, seed=3)
    mean, std = params[:, :3], params[:, 3:].exp()
    centre, half = _bounds()
    dist = TanhGaussianHead(3, LOW, HIGH).distribution(params)
    u = mean + std * torch.randn(
        4, 3, generator=torch.Generator().manual_seed(9), dtype=torch.float64
    )

    def squash(v: torch.Tensor) -> torch.Tensor:
        return centre + half * torch.tanh(v)

    h = 1e-6
    got = dist.log_prob(squash(u))
    for row in range(4):
        jac = torch.stack(
            [
                (squash(u[row] + h * e) - squash(u[row] - h * e)) / (2 * h)
                for e in torch.eye(3, dtype=torch.float64)
            ],
            dim=-1,
        )
        expected = Normal(mean[row], std[row]).log_prob(u[row]).sum() - torch.logdet(jac)
        torch.testing.assert_close(got[row], expected, rtol=1e-7, atol=1e-7)


def test_fused_rsample_log_prob_agrees_and_has_gradients() -> None:
    params = _params(5, 3, seed=4).requires_grad_(True)
    dist = TanhGaussianHead(3, LOW, HIGH).distribution(params)
    torch.manual_seed(1)
    action, log_prob = dist.rsample_with_log_prob()
    torch.testing.assert_close(log_prob, dist.log_prob(action), rtol=1e-8, atol=1e-8)
    low, high = torch.tensor(LOW, dtype=torch.float64), torch.tensor(HIGH, dtype=torch.float64)
    assert bool(((action > low) & (action < high)).all())
    (action.sum() + log_prob.sum()).backward()
    assert params.grad is not None
    assert bool((params.grad != 0).all())


def test_log_one_minus_tanh_sq_is_exact_and_finite() -> None:
    u = torch.linspace(-5, 5, 41, dtype=torch.float64)
    torch.testing.assert_close(log_one_minus_tanh_sq(u), torch.log1p(-(torch.tanh(u) ** 2)))
    far = log_one_minus_tanh_sq(torch.tensor([-60.0, 60.0]))
    torch.testing.assert_close(far, torch.full((2,), 2 * math.log(2) - 120.0))


def test_tanh_entropy_matches_monte_carlo() -> None:
    mean = torch.tensor([[0.0, 1.2, -0.4], [2.0, -0.3, 0.1]], dtype=torch.float64)
    log_std = torch.tensor([[-1.0, 0.0, 0.7], [-0.2, 1.5, -2.5]], dtype=torch.float64)
    dist = TanhGaussianHead(3, LOW, HIGH).distribution(torch.cat([mean, log_std], -1))
    n = 200_000
    torch.manual_seed(2)
    many = TanhGaussianHead(3, LOW, HIGH).distribution(torch.cat([mean, log_std], -1).repeat(n, 1))
    lps = many.rsample_with_log_prob()[1].reshape(n, 2)
    mc = -lps.mean(0)
    sem = lps.std(0) / math.sqrt(n)
    assert bool(((dist.entropy() - mc).abs() < 4 * sem + 0.005).all())


def test_tanh_clamps_log_std_and_handles_boundary_actions() -> None:
    mean = torch.zeros(1, 2)
    clamped = TanhGaussianHead(2, -1.0, 1.0).distribution(
        torch.cat([mean, torch.full((1, 2), 7.0)], -1)
    )
    at_max = TanhGaussianHead(2, -1.0, 1.0).distribution(
        torch.cat([mean, torch.full((1, 2), LOG_STD_MAX)], -1)
    )
    a = torch.tensor([[0.3, -0.8]])
    torch.testing.assert_close(clamped.log_prob(a), at_max.log_prob(a))
    edge = clamped.log_prob(torch.tensor([[1.0, -1.0]]))
    assert bool(torch.isfinite(edge).all())


def test_shapes_and_leading_batch_dims() -> None:
    for head in (DiagGaussianHead(3), TanhGaussianHead(3, -1.0, 1.0)):
        dist = head.distribution(torch.randn(7, 5, 6))
        a = dist.sample()
        assert a.shape == (7, 5, 3)
        assert dist.log_prob(a).shape == (7, 5)
        assert dist.entropy().shape == (7, 5)
        assert dist.mode.shape == (7, 5, 3)
        assert not a.requires_grad


def test_gpp_rotation_heads() -> None:
    for head in (GPPRotationHead(), TanhGPPRotationHead()):
        assert (head.n_params, head.action_dim) == (8, 4)
        assert head.default_target_entropy() == -4.0
        dist = head.distribution(torch.randn(3, 8))
        assert dist.sample().shape == (3, 4)
    tanh_mode = TanhGPPRotationHead().distribution(torch.full((1, 8), 0.5)).mode
    torch.testing.assert_close(tanh_mode, torch.full((1, 4), math.tanh(0.5)))


def test_target_entropy_is_sb3s_minus_action_dim_in_the_unit_box() -> None:
    assert DiagGaussianHead(5).default_target_entropy() == -5.0
    assert TanhGaussianHead(2, -1.0, 1.0).default_target_entropy() == -2.0
    # SB3 rescales [-2, 2] to [-1, 1] and targets -1 there; in action units
    # every entropy is log(2) higher, and so is the target.
    assert TanhGaussianHead(1, -2.0, 2.0).default_target_entropy() == pytest.approx(
        -1.0 + math.log(2.0)
    )
    box = TanhGaussianHead(3, [0.2, -0.5, 0.0], [0.6, 0.5, 0.1])
    assert box.default_target_entropy() == pytest.approx(-3.0 + math.log(0.2 * 0.5 * 0.05))
    assert DiagGaussianHead(1, -2.0, 2.0).default_target_entropy() == pytest.approx(
        -1.0 + math.log(2.0)
    )
    # The same policy (in unit scale) on a wider box has its entropy raised by the
    # same amount as the target: the entropy term asks for the same concentration.
    params = torch.tensor([[0.3, -1.0]])
    narrow = TanhGaussianHead(1, -1.0, 1.0).distribution(params).entropy()
    wide = TanhGaussianHead(1, -2.0, 2.0).distribution(params).entropy()
    torch.testing.assert_close(wide - narrow, torch.tensor([math.log(2.0)]))


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: DiagGaussianHead(0), "action_dim"),
        (lambda: DiagGaussianHead(2, low=[-1.0, -1.0]), "both low and high"),
        (lambda: DiagGaussianHead(2, [-1.0, 1.0], [1.0, 1.0]), "low < high"),
        (lambda: TanhGaussianHead(2, [-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]), "2 entries"),
        (lambda: TanhGaussianHead(2, None, None), "needs finite low and high"),  # type: ignore[arg-type]
        (lambda: TanhGaussianHead(1, -math.inf, 1.0), "finite"),
    ],
)
def test_bad_construction_raises(build, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        build()


def test_bad_sizes_raise() -> None:
    with pytest.raises(ValueError, match="last dimension 6"):
        DiagGaussianHead(3).distribution(torch.zeros(2, 5))
    with pytest.raises(ValueError, match="last dimension 8"):
        GPPRotationHead().distribution(torch.zeros(2, 19))
    dist = TanhGaussianHead(3, -1.0, 1.0).distribution(torch.zeros(2, 6))
    with pytest.raises(ValueError, match="last dimension 3"):
        dist.log_prob(torch.zeros(2, 4))
