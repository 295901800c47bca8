"""The paper-style MLP normaliser: architecture, shipped weights, error against exact."""

from __future__ import annotations

import math

import pytest
import torch

from bpp.distributions.bingham import Bingham
from bpp.distributions.heads import make_head
from bpp.distributions.kent import optimal_envelope_b
from bpp.normalizers.base import Normalizer
from bpp.normalizers.exact import log_normalizer, second_moments
from bpp.normalizers.mlp import (
    SHIPPED_WEIGHTS,
    MLPNormalizer,
    load_shipped_normalizer,
    paper_mlp,
)

# Bounds on |error| over the fixed test sample below (2000 points uniform on
# [-500, 0]^3), set just above the values measured with the shipped weights:
# log N median 0.0066 and max 0.23, b median 0.0026, d log N / dz median 1.04e-4
# (the moments themselves have median 0.0021). The training script's larger
# held-out evaluation is quoted in bpp.normalizers.mlp.
LOG_N_MEDIAN_BOUND = 0.0075
LOG_N_MAX_BOUND = 0.25
B_MEDIAN_BOUND = 0.003
MOMENT_MEDIAN_BOUND = 1.2e-4


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def z_uniform() -> torch.Tensor:
    g = torch.Generator().manual_seed(123)
    return -500.0 * torch.rand(2000, 3, generator=g, dtype=torch.float64)


def test_paper_mlp_architecture() -> None:
    net = paper_mlp()
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(3, 64), (64, 64), (64, 1)]
    assert sum(isinstance(m, torch.nn.Tanh) for m in net) == 2
    assert sum(p.numel() for p in net.parameters()) == 4481
    assert all(p.dtype == torch.float32 for p in net.parameters())
    x = torch.randn(256, 3, requires_grad=True)
    net(x).sum().backward()
    assert x.grad is not None and x.grad.shape == (256, 3)


def test_shipped_weights_load_and_are_small() -> None:
    assert SHIPPED_WEIGHTS.stat().st_size < 100_000
    model = load_shipped_normalizer()
    assert model is load_shipped_normalizer()
    assert isinstance(model, Normalizer)
    assert isinstance(MLPNormalizer(SHIPPED_WEIGHTS), Normalizer)


def test_log_normalizer_error_against_exact(z_uniform: torch.Tensor) -> None:
    model = load_shipped_normalizer()
    exact = log_normalizer(z_uniform)
    err = (model.log_normalizer(z_uniform.float()).double() - exact).abs()
    assert float(err.median()) < LOG_N_MEDIAN_BOUND
    assert float(err.max()) < LOG_N_MAX_BOUND
    # The uniform limit: log N(0) = log(2 pi^2).
    at_zero = model.log_normalizer(torch.zeros(3, dtype=torch.float64))
    assert float(at_zero) == pytest.approx(math.log(2 * math.pi**2), abs=LOG_N_MAX_BOUND)


def test_envelope_b_error_and_range(z_uniform: torch.Tensor) -> None:
    model = load_shipped_normalizer()
    b = model.envelope_b(z_uniform.float()).double()
    assert bool(((b > 0) & (b < 4)).all())
    err = (b - optimal_envelope_b(z_uniform)).abs()
    assert float(err.median()) < B_MEDIAN_BOUND


def test_gradient_approximates_second_moments(z_uniform: torch.Tensor) -> None:
    z = z_uniform[:500].clone().requires_grad_(True)
    load_shipped_normalizer().log_normalizer(z).sum().backward()
    assert z.grad is not None
    err = (z.grad - second_moments(z_uniform[:500])).abs()
    assert float(err.median()) < MOMENT_MEDIAN_BOUND


def test_order_invariance_and_dtype() -> None:
    model = load_shipped_normalizer()
    z = torch.tensor([[-300.0, -2.0, -40.0]])
    permuted = z[:, [2, 0, 1]]
    torch.testing.assert_close(model.log_normalizer(z), model.log_normalizer(permuted))
    torch.testing.assert_close(model.envelope_b(z), model.envelope_b(permuted))
    assert model.log_normalizer(z.double()).dtype == torch.float64
    assert model.log_normalizer(torch.zeros(5, 7, 3)).shape == (5, 7)


@pytest.mark.parametrize(
    ("z", "message"),
    [
        (torch.tensor([[-600.0, -1.0, -1.0]]), "trained on z in"),
        (torch.tensor([[-1.0, -1.0, 0.5]]), "trained on z in"),
        (torch.tensor([[-1.0, float("nan"), -1.0]]), "NaN"),
        (torch.zeros(2, 4), r"shape \(\.\.\., 3\)"),
    ],
)
def test_bad_input_raises(z: torch.Tensor, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        load_shipped_normalizer().log_normalizer(z)


def test_bingham_with_mlp_normalizer_differs_only_by_log_n() -> None:
    v = torch.randn(8, 19, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    exact = Bingham.from_vector(v, z_bound="restoring", frame_offset=1.0)  # the head's defaults
    learned = make_head("bpp_rotation", normalizer="mlp").distribution(v)
    torch.manual_seed(0)
    q = exact.sample()
    shift = log_normalizer(exact.z) - load_shipped_normalizer().log_normalizer(exact.z)
    torch.testing.assert_close(learned.log_prob(q) - exact.log_prob(q), shift)
    assert learned.sample().shape == (8, 4)
