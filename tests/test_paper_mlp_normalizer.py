"""The paper's MLP normaliser (a net regressing N): shipped weights, error, gradients, wiring."""

from __future__ import annotations

import pytest
import torch

from bpp.distributions.heads import make_head
from bpp.distributions.kent import optimal_envelope_b
from bpp.normalizers import MLPNormalizer, Normalizer, PaperMLPNormalizer, load_paper_normalizer
from bpp.normalizers.exact import log_normalizer, second_moments
from bpp.normalizers.paper_mlp import N_FLOOR, PAPER_WEIGHTS
from services.config import ConfigError, HeadConfig, load_config

# The paper's own net measured a median |error in log N| of about 0.12 and a
# max of about 1.1 over [-500, 0]^3. The shipped weights measure 0.14 and 0.91
# on the sample below; the bounds say "the paper's ballpark", not "as good as
# the exact normaliser" (about 1e-7) or our log-N fit (0.0066).
MEDIAN_LOW, MEDIAN_HIGH = 0.05, 0.3
MAX_BOUND = 2.0


@pytest.fixture(scope="module")
def z_uniform() -> torch.Tensor:
    g = torch.Generator().manual_seed(123)
    return -500.0 * torch.rand(2000, 3, generator=g, dtype=torch.float64)


def test_weights_are_the_paper_architecture_and_small() -> None:
    assert PAPER_WEIGHTS.stat().st_size < 50_000
    model = load_paper_normalizer()
    assert model is load_paper_normalizer()
    assert isinstance(model, Normalizer)
    shapes = [tuple(p.shape) for p in model.n_net.parameters()]
    assert shapes == [(64, 3), (64,), (64, 64), (64,), (1, 64), (1,)]
    assert sum(isinstance(m, torch.nn.Tanh) for m in model.n_net) == 2


def test_log_n_error_is_in_the_papers_ballpark(z_uniform: torch.Tensor) -> None:
    exact = log_normalizer(z_uniform)
    with torch.no_grad():
        err = (load_paper_normalizer().log_normalizer(z_uniform.float()).double() - exact).abs()
        ours = (MLPNormalizer().log_normalizer(z_uniform.float()).double() - exact).abs()
    assert MEDIAN_LOW < float(err.median()) < MEDIAN_HIGH
    assert float(err.max()) < MAX_BOUND
    # Regressing N is the weaker design: the log-N fit is far closer.
    assert float(err.median()) > 5 * float(ours.median())


def test_predicts_n_itself(z_uniform: torch.Tensor) -> None:
    model = load_paper_normalizer()
    with torch.no_grad():
        n_hat = model.normalizer(z_uniform.float()).double()
        log_n = model.log_normalizer(z_uniform.float()).double()
    assert bool((n_hat > N_FLOOR).all())
    torch.testing.assert_close(log_n, torch.log(n_hat), rtol=1e-5, atol=1e-5)
    # N, not log N: the output lives on N's scale (2 pi^2 at 0, ~1e-3 at the far corner).
    assert float(n_hat.max()) < 20.0 and float(n_hat.median()) < 0.05


def test_gradients_flow_and_have_the_right_sign(z_uniform: torch.Tensor) -> None:
    model = load_paper_normalizer()
    z = z_uniform[:500].clone().requires_grad_(True)
    model.log_normalizer(z).sum().backward()
    assert z.grad is not None and bool(torch.isfinite(z.grad).all())
    # d log N / dz_i = E[x_i^2] > 0; the net's gradient is rough but tracks it.
    exact = second_moments(z_uniform[:500])
    assert float((z.grad > 0).double().mean()) > 0.7
    corr = torch.corrcoef(torch.stack([z.grad.flatten(), exact.flatten()]))[0, 1]
    assert float(corr) > 0.5


def test_policy_head_with_paper_mlp_trains() -> None:
    head = make_head("bpp_rotation", normalizer="paper_mlp")
    torch.manual_seed(0)
    params = torch.randn(64, head.n_params, requires_grad=True)
    dist = head.distribution(params)
    x = dist.sample()
    loss = -(dist.log_prob(x).mean() + dist.entropy().mean())
    loss.backward()
    assert params.grad is not None and bool(torch.isfinite(params.grad).all())
    assert float(params.grad[:, :3].abs().sum()) > 0  # the dispersions get a gradient


def test_envelope_b_is_exact_and_range_is_checked(z_uniform: torch.Tensor) -> None:
    model = PaperMLPNormalizer()
    torch.testing.assert_close(model.envelope_b(z_uniform), optimal_envelope_b(z_uniform))
    with pytest.raises(ValueError, match="trained on z in"):
        model.log_normalizer(torch.tensor([-600.0, -1.0, 0.0]))


def test_config_accepts_paper_mlp_for_bingham_heads_only() -> None:
    assert HeadConfig(normalizer="paper_mlp").normalizer == "paper_mlp"
    with pytest.raises(ConfigError, match="Bingham kinds only"):
        load_config("configs/wahba_sac_gpp.yaml", ["head.normalizer=paper_mlp"])
