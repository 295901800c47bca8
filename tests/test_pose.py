"""Pose heads: joint densities are sums of parts, layouts, counts, the registry."""

from __future__ import annotations

import math

import pytest
import torch
from torch.distributions import Normal

from bpp.distributions.bingham import Bingham
from bpp.distributions.gaussian import DiagGaussianHead, GPPRotationHead
from bpp.distributions.heads import HEAD_KINDS, make_head
from bpp.distributions.pose import (
    GRIPPER,
    QUATERNION,
    TRANSLATION,
    BinghamRotationHead,
    BPPPoseHead,
    GPPPoseHead,
    PoseHead,
    bingham_target_entropy,
)


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _raw(batch: int, n: int, seed: int) -> torch.Tensor:
    return torch.randn(batch, n, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def _normal_log_prob(mean_log_std: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    d = x.shape[-1]
    return Normal(mean_log_std[..., :d], mean_log_std[..., d:].exp()).log_prob(x).sum(-1)


def _normal_entropy(mean_log_std: torch.Tensor) -> torch.Tensor:
    d = mean_log_std.shape[-1] // 2
    return Normal(mean_log_std[..., :d], mean_log_std[..., d:].exp()).entropy().sum(-1)


def test_action_layout_constants() -> None:
    assert [slice(0, 3), slice(3, 7), slice(7, 8)] == [TRANSLATION, QUATERNION, GRIPPER]


def test_parameter_counts() -> None:
    assert (BPPPoseHead().n_params, BPPPoseHead().action_dim) == (27, 8)
    assert (GPPPoseHead().n_params, GPPPoseHead().action_dim) == (16, 8)
    assert (BPPPoseHead(gripper=False).n_params, BPPPoseHead(gripper=False).action_dim) == (25, 7)
    assert (GPPPoseHead(gripper=False).n_params, GPPPoseHead(gripper=False).action_dim) == (14, 7)


def test_gpp_pose_joint_log_prob_and_entropy_are_sums_of_parts() -> None:
    params = _raw(5, 16, seed=0)
    dist = GPPPoseHead().distribution(params)
    torch.manual_seed(0)
    a = dist.sample()
    assert a.shape == (5, 8)
    rot, trans, grip = params[:, 0:8], params[:, 8:14], params[:, 14:16]
    expected = (
        _normal_log_prob(rot, a[:, 3:7])
        + _normal_log_prob(trans, a[:, 0:3])
        + _normal_log_prob(grip, a[:, 7:8])
    )
    torch.testing.assert_close(dist.log_prob(a), expected)
    expected_h = _normal_entropy(rot) + _normal_entropy(trans) + _normal_entropy(grip)
    torch.testing.assert_close(dist.entropy(), expected_h)
    torch.testing.assert_close(
        dist.mode, torch.cat([trans[:, :3], rot[:, :4], grip[:, :1]], dim=-1)
    )


def test_bpp_pose_joint_log_prob_and_entropy_are_sums_of_parts() -> None:
    params = _raw(6, 27, seed=1)
    dist = BPPPoseHead().distribution(params)
    torch.manual_seed(1)
    a = dist.sample()
    assert a.shape == (6, 8)
    torch.testing.assert_close(a[:, 3:7].norm(dim=-1), torch.ones(6, dtype=torch.float64))
    # The head's defaults, not the paper's map that from_vector defaults to.
    bingham = Bingham.from_vector(params[:, :19], 500.0, z_bound="restoring", frame_offset=1.0)
    trans, grip = params[:, 19:25], params[:, 25:27]
    expected = (
        bingham.log_prob(a[:, 3:7])
        + _normal_log_prob(trans, a[:, 0:3])
        + _normal_log_prob(grip, a[:, 7:8])
    )
    torch.testing.assert_close(dist.log_prob(a), expected)
    expected_h = bingham.entropy() + _normal_entropy(trans) + _normal_entropy(grip)
    torch.testing.assert_close(dist.entropy(), expected_h)
    torch.testing.assert_close(dist.mode[:, 3:7].abs(), bingham.mode.abs())
    flipped = a.clone()
    flipped[:, 3:7] *= -1
    torch.testing.assert_close(dist.log_prob(flipped), dist.log_prob(a))


def test_bpp_pose_rsample_reaches_every_parameter() -> None:
    params = _raw(4, 27, seed=2).requires_grad_(True)
    dist = BPPPoseHead(squash=True).distribution(params)
    torch.manual_seed(2)
    action, log_prob = dist.rsample_with_log_prob()
    torch.testing.assert_close(log_prob, dist.log_prob(action), rtol=1e-6, atol=1e-6)
    assert bool((action[:, 0:3].abs() < 1).all() and (action[:, 7].abs() < 1).all())
    (action.sum() + log_prob.sum()).backward()
    assert params.grad is not None
    # Translation and gripper means and log-stds, and the Bingham's M part, all get gradient.
    assert bool((params.grad[:, 19:].abs() > 0).all())
    assert bool((params.grad[:, 3:19].abs().sum(-1) > 0).all())


def test_rsample_grad_selects_the_score() -> None:
    params = _raw(4, 27, seed=6).requires_grad_(True)
    actions = {}
    for rsample_grad in ("unbiased", "pathwise"):
        dist = BPPPoseHead(squash=True, rsample_grad=rsample_grad).distribution(params)
        torch.manual_seed(6)
        action, log_prob, score = dist.rsample_with_log_prob_and_score()
        actions[rsample_grad] = action.detach()
        torch.testing.assert_close(log_prob, dist.log_prob(action), rtol=1e-6, atol=1e-6)
        assert score.shape == (4,) and float(score.detach().abs().max()) == 0.0
        if rsample_grad == "pathwise":
            assert not score.requires_grad
            continue
        # The score corrects the dispersions (params 0:3) only: the Bingham and
        # its proposal do not depend on M, nor on the Gaussian parts.
        (g,) = torch.autograd.grad(score.sum(), params)
        assert bool((g[:, :3].abs().sum(-1) > 0).all())
        assert float(g[:, 3:].abs().max()) == 0.0
    torch.testing.assert_close(actions["unbiased"], actions["pathwise"], rtol=0, atol=0)
    # Gaussian heads have an exact reparameterisation: a constant zero score.
    dist = GPPPoseHead(squash=True).distribution(_raw(4, 16, seed=7).requires_grad_(True))
    _, _, score = dist.rsample_with_log_prob_and_score()
    assert not score.requires_grad and float(score.abs().max()) == 0.0


def test_heads_skip_validation_but_direct_construction_validates() -> None:
    dist = BinghamRotationHead().distribution(_raw(2, 19, seed=8))
    assert dist.bingham._validate_args is False
    # The head's distribution samples and evaluates without any check of the value.
    assert dist.log_prob(torch.ones(2, 4, dtype=torch.float64)).shape == (2,)
    with pytest.raises(ValueError, match="orthogonal"):
        Bingham(2 * torch.eye(4), torch.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        Bingham.from_vector(torch.full((19,), float("nan")))


def test_bingham_target_entropy_value_and_reference_concentration() -> None:
    """H* = log(2 pi^2) - 3 (1 + log 2); the isotropic Bingham at c = 55.89 has it."""
    target = bingham_target_entropy()
    assert target == pytest.approx(math.log(math.pi**2 / 4) - 3.0, abs=1e-12)
    assert target == pytest.approx(-2.0968, abs=1e-4)
    z = torch.full((1, 3), -55.89, dtype=torch.float64)
    entropy = Bingham(torch.eye(4, dtype=torch.float64).unsqueeze(0), z).entropy()
    assert float(entropy) == pytest.approx(target, abs=2e-3)
    assert BinghamRotationHead().default_target_entropy() == target
    assert BPPPoseHead().default_target_entropy() == pytest.approx(target - 4.0)
    assert GPPPoseHead().default_target_entropy() == -8.0


def test_bingham_rotation_head_shapes_and_sign_invariance() -> None:
    dist = BinghamRotationHead().distribution(_raw(3, 19, seed=3))
    q = dist.sample()
    assert q.shape == (3, 4)
    assert dist.log_prob(q).shape == dist.entropy().shape == (3,)
    torch.testing.assert_close(dist.log_prob(-q), dist.log_prob(q))


@pytest.mark.parametrize(
    ("kind", "n_params", "action_dim"),
    [
        ("bpp_rotation", 19, 4),
        ("gpp_rotation", 8, 4),
        ("gpp_rotation_tanh", 8, 4),
        ("bpp_pose", 27, 8),
        ("bpp_pose_tanh", 27, 8),
        ("gpp_pose", 16, 8),
        ("gpp_pose_tanh", 16, 8),
    ],
)
def test_make_head_sizes(kind: str, n_params: int, action_dim: int) -> None:
    head = make_head(kind)
    assert (head.n_params, head.action_dim) == (n_params, action_dim)
    dist = head.distribution(_raw(2, n_params, seed=4))
    assert dist.sample().shape == (2, action_dim)
    assert make_head(kind, action_dim=action_dim).n_params == n_params


def test_make_head_box_kinds() -> None:
    head = make_head("tanh_gaussian", action_dim=1, low=-2.0, high=2.0)
    assert (head.n_params, head.action_dim) == (2, 1)
    mode = head.distribution(torch.tensor([[10.0, 0.0]])).mode
    assert float(mode) == pytest.approx(2.0 * math.tanh(10.0))
    assert isinstance(make_head("gaussian", action_dim=3), DiagGaussianHead)
    assert set(HEAD_KINDS) >= {"bpp_rotation", "gpp_rotation", "gaussian", "tanh_gaussian"}


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: make_head("bingham"), "allowed kinds: bpp_rotation"),
        (lambda: make_head("gaussian"), "needs action_dim"),
        (lambda: make_head("tanh_gaussian", action_dim=2), "needs low and high"),
        (lambda: make_head("bpp_pose", low=-1.0, high=1.0), "takes no action bounds"),
        (lambda: make_head("gpp_pose", action_dim=7), "8-D actions"),
        (lambda: make_head("gaussian", action_dim=2, gripper=False), "pose kinds"),
        (lambda: make_head("gpp_rotation", z_max=100.0), "Bingham kinds"),
        (lambda: make_head("gpp_pose", rsample_grad="pathwise"), "Bingham kinds"),
        (lambda: BinghamRotationHead(rsample_grad="exact"), "rsample_grad must be one of"),
        (lambda: BinghamRotationHead(z_max=-1.0), "z_max"),
        (lambda: PoseHead(GPPRotationHead(), DiagGaussianHead(2), None), "translation head"),
    ],
)
def test_bad_configuration_raises(call, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        call()


def test_bad_sizes_raise() -> None:
    with pytest.raises(ValueError, match="last dimension 27"):
        BPPPoseHead().distribution(torch.zeros(2, 26))
    with pytest.raises(ValueError, match="last dimension 16"):
        GPPPoseHead().distribution(torch.zeros(2, 14))
    with pytest.raises(ValueError, match="last dimension 19"):
        BinghamRotationHead().distribution(torch.zeros(2, 18))
    dist = GPPPoseHead(gripper=False).distribution(torch.zeros(2, 14))
    with pytest.raises(ValueError, match="last dimension 7"):
        dist.log_prob(torch.zeros(2, 8))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\) quaternion"):
        BinghamRotationHead().distribution(_raw(2, 19, seed=5)).log_prob(torch.zeros(2, 3))


def test_align_samples_puts_each_sample_in_its_modes_hemisphere() -> None:
    params = _raw(512, 19, seed=8)
    params[:, :3] += 3.0  # a few tens in |z|: concentrated, so the hemispheres are clear
    plain = BinghamRotationHead(align_samples=False).distribution(params)
    aligned = BinghamRotationHead().distribution(params)
    torch.manual_seed(8)
    x = plain.sample()
    torch.manual_seed(8)
    y = aligned.sample()
    side = (x * plain.mode).sum(-1)
    # The sampler draws both signs; alignment flips exactly the far ones, nothing else.
    assert 0.3 < float((side < 0).float().mean()) < 0.7
    torch.testing.assert_close(y, torch.where(side[:, None] < 0, -x, x))
    assert bool(((y * aligned.mode).sum(-1) >= 0).all())
    torch.testing.assert_close(aligned.log_prob(y), plain.log_prob(x))
    # The SAC path (rsample with its score) is aligned too and keeps its gradient.
    params.requires_grad_(True)
    dist = BPPPoseHead(squash=True).distribution(torch.cat([params, torch.zeros(512, 8)], dim=-1))
    action, log_prob, _ = dist.rsample_with_log_prob_and_score()
    q = action[:, QUATERNION]
    assert bool(((q * dist.mode[:, QUATERNION]).sum(-1) >= 0).all())
    (g,) = torch.autograd.grad((q.sum() + log_prob.sum()), params)
    assert bool(torch.isfinite(g).all()) and bool((g[:, 3:19].abs().sum(-1) > 0).all())


# ------------------------------------------------------- translation in the action's units


def _next_best_pose_space(task: str = "ReachPose-v1"):
    from envs import EnvConfig
    from envs.spaces import spaces_from_config

    return spaces_from_config(EnvConfig(name=task, action_mode="next_best_pose"))


@pytest.mark.parametrize("kind", ["bpp_pose_tanh", "gpp_pose_tanh", "gpp_tangent_pose_tanh"])
def test_fresh_sac_pose_policy_acts_inside_the_workspace(kind: str) -> None:
    """next_best_pose translations are metres in the workspace box; a head on (-1, 1)^3
    put 64-72 % of a fresh policy's translations outside it, where the env's clip
    gives one outcome to many actions."""
    from bpp.algos import SACPolicy
    from bpp.networks import NetworkConfig
    from services.config import HeadConfig
    from services.policy import build_head

    obs_space, space = _next_best_pose_space()
    low, high = space.low[TRANSLATION], space.high[TRANSLATION]
    assert (high - low).max() < 1.0  # the box is small against (-1, 1)
    torch.manual_seed(0)
    head = build_head(HeadConfig(kind=kind), space)
    policy = SACPolicy(obs_space.shape, head, NetworkConfig(hidden=[64, 64]))
    obs = torch.randn(512, *obs_space.shape)
    with torch.no_grad():
        dist = policy.distribution(obs)
        samples, mode = dist.sample(), dist.mode
    for actions in (samples, mode):
        t = actions[:, TRANSLATION].numpy()
        assert (t >= low).all() and (t <= high).all()
        g = actions[:, GRIPPER].numpy()
        assert (g >= -1.0).all() and (g <= 1.0).all()
    # Spread over the box, not piled on one wall: the mean sample is near its centre.
    centre, half = (high + low) / 2, (high - low) / 2
    assert (abs(samples[:, TRANSLATION].mean(0).numpy() - centre) < 0.25 * half).all()


@pytest.mark.parametrize("kind", ["bpp_pose", "gpp_pose", "gpp_tangent_pose"])
def test_ppo_pose_head_maps_its_gaussian_onto_the_workspace(kind: str) -> None:
    from services.config import HeadConfig
    from services.policy import build_head

    _, space = _next_best_pose_space("PickCube-v1")
    low = torch.as_tensor(space.low[TRANSLATION], dtype=torch.float64)
    high = torch.as_tensor(space.high[TRANSLATION], dtype=torch.float64)
    head = build_head(HeadConfig(kind=kind), space)
    params = torch.zeros(2, head.n_params, dtype=torch.float64)
    params[0, head.rotation.n_params : head.rotation.n_params + 3] = 1.0  # mean u = 1
    dist = head.distribution(params)
    mode = dist.mode[:, TRANSLATION]
    torch.testing.assert_close(mode[1], (high + low) / 2)  # u = 0: the centre
    torch.testing.assert_close(mode[0], high)  # u = 1: the upper corner
    # The density is of the action in metres: log N(u) - sum log h.
    a = dist.sample()
    u = (a[:, TRANSLATION] - (high + low) / 2) / ((high - low) / 2)
    expected = Normal(params[:, head.rotation.n_params : head.rotation.n_params + 3], 1.0)
    log_t = expected.log_prob(u).sum(-1) - ((high - low) / 2).log().sum()
    torch.testing.assert_close(dist.translation.log_prob(a[:, TRANSLATION]), log_t)


def test_pose_head_target_entropy_follows_the_translation_box() -> None:
    import math as _math

    bounded = BPPPoseHead(
        squash=True, translation_low=[0.3, -0.25, 0.1], translation_high=[0.7, 0.25, 0.5]
    )
    shift = _math.log(0.2) + _math.log(0.25) + _math.log(0.2)
    unit = BPPPoseHead(squash=True).default_target_entropy()
    assert bounded.default_target_entropy() == pytest.approx(unit + shift)
    box = {"translation_low": [0.3, -0.25, 0.1], "translation_high": [0.7, 0.25, 0.5]}
    tangent = make_head("gpp_tangent_pose_tanh").default_target_entropy()
    assert make_head("gpp_tangent_pose_tanh", **box).default_target_entropy() == pytest.approx(
        tangent + shift
    )
    with pytest.raises(ValueError, match="both translation_low and translation_high"):
        make_head("bpp_pose", translation_low=[0, 0, 0])
    with pytest.raises(ValueError, match="only apply to pose kinds"):
        make_head("bpp_rotation", translation_low=0.0, translation_high=1.0)
