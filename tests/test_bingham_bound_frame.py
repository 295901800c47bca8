"""The z bound's gradient at the cap, the frame maps (Gram-Schmidt, polar), the exact KL."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from bpp import Bingham
from bpp.distributions.bingham import (
    RESTORING_WEIGHT,
    bingham_kl,
    frame_from_vectors,
    polar_factor,
    vector_to_parameters,
)
from bpp.distributions.pose import BinghamRotationHead, bingham_target_entropy
from services.config import HeadConfig
from services.policy import build_head

LOG_Z_MAX = math.log(500.0)


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _beyond_the_cap(excess: float, batch: int = 4, seed: int = 0) -> torch.Tensor:
    """19-vectors whose largest dispersion sum lies ``excess`` (in log) beyond log 500."""
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(batch, 19, generator=g, dtype=torch.float64)
    # e0 : e1 : e2 = 1 : 1 : 2, so log(e0 + e1 + e2) = log 500 + excess, the other two inside.
    base = LOG_Z_MAX + excess - math.log(4.0)
    v[:, 0] = base
    v[:, 1] = base
    v[:, 2] = base + math.log(2.0)
    return v


def _entropy_gradient(head: BinghamRotationHead, v: torch.Tensor) -> torch.Tensor:
    v = v.clone().requires_grad_(True)
    head.distribution(v).entropy().sum().backward()
    return v.grad[:, :3]


def test_the_restoring_bound_has_an_entropy_gradient_at_the_cap():
    """SAC's entropy term must be able to move z back from the cap: a policy whose largest
    dispersion sits there (entropy far below the target) gets a gradient that lowers |z|.
    The paper's clamp gives exactly zero there."""
    vector = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
    head = build_head(HeadConfig(kind="bpp_rotation", z_bound="restoring"), vector)
    v = _beyond_the_cap(1e-9)
    dist = head.distribution(v)
    assert torch.allclose(dist.bingham.z[:, 0], torch.full((4,), -500.0, dtype=torch.float64))
    assert bool((dist.entropy() < bingham_target_entropy()).all())  # below the target
    grad = _entropy_gradient(head, v)
    # Raising v2 (the share of z1 alone) makes the policy more concentrated, so the
    # entropy falls: the gradient that ascends it lowers v2, which lowers |z1|.
    assert bool((grad[:, 2] < -1e-3).all()), grad
    # And it is the gradient just inside the cap: the bound does not change it.
    inside = _entropy_gradient(head, _beyond_the_cap(-1e-9))
    assert torch.allclose(grad, inside, rtol=1e-5, atol=1e-9)
    # The paper's clamp: no gradient in the capped dispersion at all.
    clamp = BinghamRotationHead(z_bound="clamp")
    assert torch.equal(_entropy_gradient(clamp, v)[:, 2], torch.zeros(4, dtype=torch.float64))


def test_restoring_bound_has_the_clamps_values_and_pulls_outputs_back_to_the_cap():
    v = torch.randn(64, 19, generator=torch.Generator().manual_seed(2), dtype=torch.float64) * 4
    M_c, z_c = vector_to_parameters(v, z_bound="clamp")
    M_r, z_r = vector_to_parameters(v, z_bound="restoring")
    assert torch.equal(M_c, M_r)
    assert torch.allclose(z_c, z_r, rtol=1e-12, atol=0)
    assert float(z_r.min()) >= -500.0  # exactly within the cap
    # Far beyond the cap (where exp would overflow) the values stay finite and capped.
    far = _beyond_the_cap(200.0, batch=2)
    _, z_far = vector_to_parameters(far, z_bound="restoring")
    assert torch.equal(z_far, torch.full((2, 3), -500.0, dtype=torch.float64))
    # With no loss gradient at all, only the penalty's acts: 2 w excess / rows per
    # cumulative sum, through the log-sum-exp, so raw outputs beyond the cap move back.
    excess = 0.5
    x = _beyond_the_cap(excess, batch=2).requires_grad_(True)
    _, z = vector_to_parameters(x, z_bound="restoring")
    (0.0 * z.sum()).backward()
    grad = x.grad[:, :3]
    assert bool((grad[:, 2] > 0).all()) and bool((grad[:, 0] >= 0).all())
    log_c = torch.logcumsumexp(x.detach()[:, :3], -1)
    weights = torch.softmax(x.detach()[:, :3], -1)  # d log(e0+e1+e2) / d v
    expected = 2 * RESTORING_WEIGHT / 2 * (log_c[:, 2] - LOG_Z_MAX)[:, None] * weights
    # Only the total sum lies beyond the cap here (the two partial sums are inside).
    assert bool(((log_c[:, :2] - LOG_Z_MAX) < 0).all())
    assert torch.allclose(grad, expected, rtol=1e-9, atol=1e-12)


def test_unknown_bound_and_frame_are_refused():
    v = torch.zeros(2, 19)
    with pytest.raises(ValueError, match="z_bound must be one of clamp, restoring"):
        vector_to_parameters(v, z_bound="soft")
    with pytest.raises(ValueError, match="frame must be one of gram_schmidt, polar"):
        vector_to_parameters(v, frame="qr")
    with pytest.raises(ValueError, match="z_bound"):
        BinghamRotationHead(z_bound="soft")
    with pytest.raises(ValueError, match="frame_offset"):
        BinghamRotationHead(frame_offset=float("nan"))


# ---------------------------------------------------------------------------- frames
def _random_orthogonal(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(n, 4, 4, generator=g, dtype=torch.float64))
    return q


@pytest.mark.parametrize("frame", ["gram_schmidt", "polar"])
@pytest.mark.parametrize("offset", [0.0, 1.0])
def test_frames_are_orthogonal(frame, offset):
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 2e-6)):
        raw = torch.randn(2000, 4, 4, generator=torch.Generator().manual_seed(1), dtype=dtype)
        M = frame_from_vectors(raw * 0.01, frame, offset)  # PPO's output scale
        err = (M.transpose(-1, -2) @ M - torch.eye(4, dtype=dtype)).abs().amax()
        assert float(err) < tol, (frame, offset, dtype, float(err))


def test_frame_variants_give_the_same_distribution_for_the_same_M():
    M = _random_orthogonal(16, seed=3)
    z = torch.tensor([-40.0, -9.0, -2.0], dtype=torch.float64)
    x = Bingham(M, z).sample((8,))
    reference = Bingham(M, z).log_prob(x)
    for frame in ("gram_schmidt", "polar"):
        for offset in (0.0, 1.0):
            # The rows of the input are M's columns; the offset is taken back out.
            vectors = M.transpose(-1, -2) - offset * torch.eye(4, dtype=torch.float64)
            got = frame_from_vectors(vectors, frame, offset)
            assert torch.allclose(got, M, atol=1e-12), (frame, offset)
            v = torch.cat([torch.log(torch.tensor([2.0, 7.0, 31.0], dtype=torch.float64))
                           .expand(16, 3), vectors.reshape(16, 16)], -1)  # fmt: skip
            head = BinghamRotationHead(frame=frame, frame_offset=offset)
            dist = head.distribution(v)
            assert torch.allclose(dist.bingham.z, z.expand(16, 3))
            assert torch.allclose(dist.log_prob(x), reference, atol=1e-10)


def test_polar_factor_is_the_nearest_orthogonal_matrix_and_its_gradient_is_right_at_ties():
    x = torch.randn(6, 4, 4, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    u = polar_factor(x)
    # Nearest: no random orthogonal matrix is closer to x than u.
    others = _random_orthogonal(2000, seed=5)
    dist_u = (u - x).square().sum((-1, -2))
    dist_o = (others[:, None] - x[None]).square().sum((-1, -2))
    assert bool((dist_u[None] <= dist_o + 1e-12).all())
    assert torch.autograd.gradcheck(polar_factor, (x.clone().requires_grad_(True),))
    # Tied singular values (an orthogonal input ties all four): autograd through
    # torch.linalg.svd is infinite there; this backward is finite and right.
    tied = _random_orthogonal(2, seed=6).requires_grad_(True)
    assert torch.autograd.gradcheck(polar_factor, (tied,))
    near = (torch.eye(4, dtype=torch.float64) * 0.01).expand(2, 4, 4).clone().requires_grad_(True)
    assert torch.autograd.gradcheck(polar_factor, (near,))


def test_frame_offset_makes_the_frame_insensitive_to_a_small_output():
    """Both maps are scale-free: at PPO's 0.01 output scale the same change of the raw output
    turns the frame about 100 times further than at unit scale."""
    raw = torch.randn(500, 4, 4, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    step = 1e-3 * torch.randn(500, 4, 4, generator=torch.Generator().manual_seed(8),
                              dtype=torch.float64)  # fmt: skip
    for frame in ("gram_schmidt", "polar"):
        turns = []
        for offset in (0.0, 1.0):
            before = frame_from_vectors(0.01 * raw, frame, offset)[..., 3]
            after = frame_from_vectors(0.01 * raw + step, frame, offset)[..., 3]
            turns.append(float((before * after).sum(-1).abs().clamp(max=1).acos().median()))
        assert turns[0] > 20 * turns[1], (frame, turns)


# ----------------------------------------------------------------------------- KL
def test_exact_kl_matches_monte_carlo_and_its_frame_part():
    g = torch.Generator().manual_seed(9)
    p = Bingham.from_vector(torch.randn(3, 19, generator=g, dtype=torch.float64) * 1.5)
    q = Bingham.from_vector(torch.randn(3, 19, generator=g, dtype=torch.float64) * 1.5)
    torch.manual_seed(10)
    x = p.sample((100_000,))
    terms = p.log_prob(x) - q.log_prob(x)
    sem = terms.std(0) / math.sqrt(x.shape[0])
    kl = bingham_kl(p, q)
    assert bool(((kl - terms.mean(0)).abs() < 4 * sem).all()), (kl, terms.mean(0))
    assert torch.allclose(bingham_kl(p, p), torch.zeros(3, dtype=torch.float64), atol=1e-12)
    # The frame part: q's frame with p's dispersions.
    frame_only = Bingham(q.M, p.z)
    x_terms = p.log_prob(x) - frame_only.log_prob(x)
    assert bool(
        ((bingham_kl(p, q, frame_only=True) - x_terms.mean(0)).abs() < 4 * sem + 1e-3).all()
    )
    # Same frame up to the columns' signs: no frame part.
    flipped = Bingham(-p.M, q.z)
    assert torch.allclose(bingham_kl(p, flipped, frame_only=True), torch.zeros(3,
                          dtype=torch.float64), atol=1e-12)  # fmt: skip
