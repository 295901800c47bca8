"""The tangent-space Gaussian rotation head (gpp_tangent) and its pose variant."""

from __future__ import annotations

import math

import pytest
import torch

from bpp.distributions.heads import make_head
from bpp.distributions.pose import GRIPPER, QUATERNION, TRANSLATION, GPPTangentPoseHead
from bpp.distributions.tangent import (
    TangentGaussianRotation,
    TangentGaussianRotationHead,
    exp_map,
    log_map,
    squash_radius,
    tangent_target_entropy,
    unsquash_radius,
)
from bpp.distributions.tangent import _log_abs_det_squash as log_abs_det_squash
from bpp.rotations import quat_multiply, quat_to_matrix

F64 = torch.float64


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _dist(seed: int = 0, batch: int = 3, scale: float = 1.0) -> TangentGaussianRotation:
    g = torch.Generator().manual_seed(seed)
    mean = torch.randn(batch, 3, generator=g, dtype=F64) * scale
    log_std = torch.randn(batch, 3, generator=g, dtype=F64) * 0.5 - 0.5
    return TangentGaussianRotation(mean, log_std)


def test_log_prob_integrates_to_one_over_the_rotation_vectors():
    """The density is against Lebesgue measure on the ball |r| < pi: its Monte-Carlo integral
    over uniform points of the cube [-pi, pi]^3 (zero outside the ball) is 1."""
    dist = _dist(seed=1, batch=2)
    n = 1_000_000
    r = torch.rand(n, 1, 3, generator=torch.Generator().manual_seed(2), dtype=F64) * 2 - 1
    r = r * math.pi
    inside = r.norm(dim=-1) < math.pi  # (n, 1)
    p = torch.where(inside, dist.log_prob(exp_map(r)).exp(), torch.zeros(()))
    values = p * (2 * math.pi) ** 3
    sem = values.std(0) / math.sqrt(n)
    assert bool(((values.mean(0) - 1.0).abs() < 4 * sem).all()), (values.mean(0), sem)


def test_mode_is_the_exponential_of_the_squashed_mean():
    dist = _dist(seed=3, batch=5, scale=2.0)
    expected = exp_map(squash_radius(dist.mean))
    assert torch.allclose(dist.mode, expected)
    # Small means are not squashed noticeably: the mode is exp(mean) itself.
    small = TangentGaussianRotation(torch.tensor([[0.01, -0.02, 0.005]], dtype=F64),
                                    torch.zeros(1, 3, dtype=F64))  # fmt: skip
    assert torch.allclose(small.mode, exp_map(small.mean), atol=1e-7)


def test_sign_the_rotation_turns_by_the_right_hand_rule_about_the_vector():
    # r = (pi/2) e_x takes e_y to e_z, and e_z to -e_y.
    q = exp_map(torch.tensor([math.pi / 2, 0.0, 0.0], dtype=F64))
    R = quat_to_matrix(q)
    assert torch.allclose(R @ torch.tensor([0.0, 1.0, 0.0], dtype=F64),
                          torch.tensor([0.0, 0.0, 1.0], dtype=F64), atol=1e-12)  # fmt: skip
    assert torch.allclose(R @ torch.tensor([0.0, 0.0, 1.0], dtype=F64),
                          torch.tensor([0.0, -1.0, 0.0], dtype=F64), atol=1e-12)  # fmt: skip
    # Negating the vector inverts the rotation.
    inverse = exp_map(torch.tensor([-math.pi / 2, 0.0, 0.0], dtype=F64))
    assert torch.allclose(quat_multiply(q, inverse), torch.tensor([1.0, 0, 0, 0], dtype=F64))
    # The policy's mode follows the sign of its mean.
    head = TangentGaussianRotationHead()
    params = torch.tensor([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0]], dtype=F64)
    mode = head.distribution(params).mode[0]
    rz = quat_to_matrix(mode) @ torch.tensor([1.0, 0.0, 0.0], dtype=F64)
    assert rz[1] > 0.5  # a positive turn about z takes e_x toward +e_y


def test_maps_invert_each_other_and_quaternions_have_w_at_least_zero():
    u = torch.randn(1000, 3, generator=torch.Generator().manual_seed(4), dtype=F64) * 3
    r = squash_radius(u)
    assert float(r.norm(dim=-1).max()) < math.pi
    assert torch.allclose(unsquash_radius(r), u, atol=1e-9)
    q = exp_map(r)
    assert torch.allclose(q.norm(dim=-1), torch.ones(1000, dtype=F64))
    assert bool((q[:, 0] >= 0).all())
    assert torch.allclose(log_map(q), r, atol=1e-9)
    assert torch.allclose(log_map(-q), r, atol=1e-9)  # q and -q: the same rotation
    zero = torch.zeros(1, 3, dtype=F64)
    assert torch.equal(exp_map(zero), torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=F64))
    assert torch.equal(log_map(exp_map(zero)), zero)


def test_log_det_of_the_squash_is_the_autograd_jacobians():
    u = torch.randn(20, 3, generator=torch.Generator().manual_seed(5), dtype=F64) * 2
    u[0] = 1e-5  # near the origin, where the series are used
    jac = torch.stack([torch.autograd.functional.jacobian(squash_radius, x) for x in u])
    assert torch.allclose(log_abs_det_squash(u), torch.logdet(jac), atol=1e-9)


def test_sampled_log_prob_equals_log_prob_of_the_sample_and_gradients_are_finite():
    dist = _dist(seed=6, batch=4)
    torch.manual_seed(7)
    action, log_prob = dist.rsample_with_log_prob()
    assert action.shape == (4, 4) and log_prob.shape == (4,)
    assert torch.allclose(dist.log_prob(action), log_prob, atol=1e-9)
    assert torch.allclose(dist.log_prob(-action), log_prob, atol=1e-9)
    params = torch.zeros(8, 6, requires_grad=True)  # a mean of exactly zero
    d = TangentGaussianRotationHead().distribution(params)
    a, lp = d.rsample_with_log_prob()
    (a.sum() + lp.sum() + d.entropy().sum() + d.mode.sum()).backward()
    assert bool(torch.isfinite(params.grad).all())


def test_entropy_matches_monte_carlo():
    torch.manual_seed(8)
    for scale, shift in ((0.5, -1.5), (2.0, 0.0), (1.0, 1.0)):
        mean = torch.tensor([[0.3 * scale, -0.2 * scale, 0.1 * scale]], dtype=F64)
        log_std = torch.full((1, 3), shift, dtype=F64)
        dist = TangentGaussianRotation(mean, log_std)
        many = TangentGaussianRotation(mean.expand(100_000, 3), log_std.expand(100_000, 3))
        lp = many.rsample_with_log_prob()[1]
        sem = float(lp.std()) / math.sqrt(lp.numel())
        assert abs(float(dist.entropy()) + float(lp.mean())) < 4 * sem + 2e-3, (scale, shift)


def test_head_sizes_target_entropy_and_errors():
    head = make_head("gpp_tangent")
    assert isinstance(head, TangentGaussianRotationHead)
    assert (head.n_params, head.action_dim) == (6, 4)
    assert head.default_target_entropy() == pytest.approx(
        math.log(4 * math.pi**4 / 3) - 3 * (1 + math.log(2))
    )
    assert tangent_target_entropy() == pytest.approx(-0.2128, abs=1e-4)
    with pytest.raises(ValueError, match="last dimension 6"):
        head.distribution(torch.zeros(2, 8))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\) quaternion"):
        head.distribution(torch.zeros(2, 6)).log_prob(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="z_max"):
        make_head("gpp_tangent", z_max=100.0)


@pytest.mark.parametrize("squash", [False, True])
def test_pose_variant_is_the_tangent_rotation_with_gpps_other_parts(squash):
    kind = "gpp_tangent_pose_tanh" if squash else "gpp_tangent_pose"
    head = make_head(kind)
    assert isinstance(head, GPPTangentPoseHead)
    assert (head.n_params, head.action_dim) == (14, 8)
    assert (make_head(kind, gripper=False).n_params, make_head(kind, gripper=False).action_dim) \
        == (12, 7)  # fmt: skip
    params = torch.randn(5, 14, generator=torch.Generator().manual_seed(9), dtype=F64)
    dist = head.distribution(params)
    torch.manual_seed(10)
    action = dist.sample()
    rotation = head.rotation.distribution(params[:, :6])
    translation = head.translation.distribution(params[:, 6:12])
    gripper = head.gripper.distribution(params[:, 12:])
    joint = (rotation.log_prob(action[:, QUATERNION]) + translation.log_prob(action[:, TRANSLATION])
             + gripper.log_prob(action[:, GRIPPER]))  # fmt: skip
    assert torch.allclose(dist.log_prob(action), joint)
    assert torch.allclose(action[:, QUATERNION].norm(dim=-1), torch.ones(5, dtype=F64))
    assert head.default_target_entropy() == pytest.approx(tangent_target_entropy() - 4.0)
