"""PPO: the loss on a tiny batch against hand-worked values, init, versions, checkpoints."""

import copy
import math

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from bpp.algos.ppo import PPO, PPOConfig
from bpp.distributions.gaussian import DiagGaussianHead
from bpp.networks import NetworkConfig


def linear_ppo(**cfg) -> PPO:
    """obs 1, action 1: mean = 0.5 s, log_std = 0 (state-independent), V = s + 0.5."""
    config = PPOConfig(net=NetworkConfig(hidden=()), ortho_init=False, **cfg)
    ppo = PPO((1,), DiagGaussianHead(1), config, state_independent=[1])
    with torch.no_grad():
        ppo.policy.pi[0].weight.fill_(0.5)
        ppo.policy.pi[0].bias.zero_()
        ppo.policy.vf[0].weight.fill_(1.0)
        ppo.policy.vf[0].bias.fill_(0.5)
    return ppo


@pytest.mark.parametrize("ent_coef", [0.0, 0.01])
def test_loss_matches_hand_computation(ent_coef):
    ppo = linear_ppo(ent_coef=ent_coef, vf_coef=0.5, clip_range=0.2)
    obs = torch.tensor([[1.0], [2.0], [-1.0]])
    action = torch.tensor([[0.5], [2.0], [0.5]])
    # mean = (0.5, 1, -0.5), std 1: log pi = -0.5 (a - mean)^2 - 0.5 log 2 pi
    c = 0.5 * math.log(2 * math.pi)
    new_log_prob = torch.tensor([0.0, -0.5, -0.5]) - c
    log_ratio = torch.tensor([0.0, 0.3, -0.4])
    mb = {
        "obs": obs,
        "action": action,
        "log_prob": new_log_prob - log_ratio,
        "value": torch.zeros(3),
        "advantage": torch.tensor([1.0, 2.0, -3.0]),
        "return": torch.tensor([1.0, 3.0, 0.5]),
    }
    loss, m = ppo._loss(mb)
    m = dict(zip(PPO.METRICS, m.tolist(), strict=True))
    # Advantages normalised: mean 0, unbiased std sqrt(14 / 2) = sqrt(7).
    adv = [1 / math.sqrt(7), 2 / math.sqrt(7), -3 / math.sqrt(7)]
    ratio = [1.0, math.exp(0.3), math.exp(-0.4)]  # clip to (1, 1.2, 0.8)
    surrogate = [adv[0], adv[1] * 1.2, adv[2] * 0.8]  # the min in each case
    assert adv[1] * ratio[1] > surrogate[1] and adv[2] * ratio[2] > surrogate[2]
    policy_loss = -sum(surrogate) / 3
    assert m["policy_loss"] == pytest.approx(policy_loss, rel=1e-5)
    # V = (1.5, 2.5, -0.5), returns (1, 3, 0.5): errors (0.5, -0.5, -1) -> mse 0.5
    assert m["value_loss"] == pytest.approx(0.5, rel=1e-6)
    entropy = 0.5 * math.log(2 * math.pi * math.e)
    assert m["entropy"] == pytest.approx(entropy, rel=1e-6)
    expected = policy_loss - ent_coef * entropy + 0.5 * 0.5
    assert float(loss.detach()) == pytest.approx(expected, rel=1e-5)
    kl = sum((r - 1) - math.log(r) for r in ratio) / 3
    assert m["approx_kl"] == pytest.approx(kl, rel=1e-5)
    assert m["clip_fraction"] == pytest.approx(2 / 3)


class _NoBackward(torch.autograd.Function):
    """The identity, whose backward fails: marks a tensor that must stay out of backward."""

    @staticmethod
    def forward(ctx, x):
        return x.clone()

    @staticmethod
    def backward(ctx, grad):
        raise AssertionError("the entropy took part in backward")


class EntropyOutOfBackwardHead(DiagGaussianHead):
    """A diagonal Gaussian whose entropy fails if it takes part in a backward pass."""

    def distribution(self, params):
        dist = super().distribution(params)
        entropy = dist.entropy
        dist.entropy = lambda: _NoBackward.apply(entropy())
        return dist


def test_entropy_takes_no_part_in_backward_at_zero_ent_coef():
    rng = np.random.default_rng(0)
    for ent_coef in (0.0, 0.01):
        torch.manual_seed(0)
        cfg = PPOConfig(n_steps=8, batch_size=4, n_epochs=1, ent_coef=ent_coef)
        ppo = PPO((3,), EntropyOutOfBackwardHead(1), cfg, state_independent=[1])
        ppo.add(segment(ppo, 8, 1, rng))
        if ent_coef > 0:
            with pytest.raises(AssertionError, match="entropy took part in backward"):
                ppo.train()
            continue
        m = ppo.train()  # log_std starts at 0 and moves by at most lr per step
        assert m["entropy"] == pytest.approx(0.5 * math.log(2 * math.pi * math.e), abs=1e-3)
        assert m["entropy_loss"] == -m["entropy"]


def test_value_clipping():
    ppo = linear_ppo(clip_range_vf=0.1)
    mb = {
        "obs": torch.tensor([[1.0]]),  # V = 1.5, old 1.0 -> clipped to 1.1
        "action": torch.tensor([[0.5]]),
        "log_prob": torch.tensor([-1.0]),
        "value": torch.tensor([1.0]),
        "advantage": torch.tensor([1.0]),
        "return": torch.tensor([2.0]),
    }
    _, m = ppo._loss(mb)
    assert m[PPO.METRICS.index("value_loss")] == pytest.approx(0.9**2, rel=1e-5)


def test_orthogonal_init_gains_and_state_independent_std():
    torch.manual_seed(0)
    ppo = PPO((64,), DiagGaussianHead(2), PPOConfig(), state_independent=[2, 3])
    pi, vf = ppo.policy.pi, ppo.policy.vf
    w = pi[0].weight.detach()  # 64x64 orthogonal with gain sqrt(2)
    torch.testing.assert_close(w @ w.T, 2.0 * torch.eye(64), atol=1e-5, rtol=0)
    torch.testing.assert_close(pi[-1].weight @ pi[-1].weight.T, 1e-4 * torch.eye(2))
    assert float(vf[-1].weight.detach().norm()) == pytest.approx(1.0, rel=1e-5)
    assert all(float(m.bias.detach().abs().max()) == 0.0 for m in (pi[0], pi[-1], vf[-1]))
    params, value = ppo.policy(torch.randn(5, 64))
    assert params.shape == (5, 4) and value.shape == (5,)
    torch.testing.assert_close(params[:, 2:], torch.zeros(5, 2))  # log_std_init = 0


def test_state_independent_indices_are_placed_where_the_head_wants_them():
    torch.manual_seed(0)
    ppo = PPO((3,), DiagGaussianHead(2), PPOConfig(log_std_init=-1.5), state_independent=[0])
    params, _ = ppo.policy(torch.randn(4, 3))
    torch.testing.assert_close(params[:, 0], torch.full((4,), -1.5))
    assert bool((params[:, 1:] != -1.5).all())
    with pytest.raises(ValueError, match="state_independent"):
        PPO((3,), DiagGaussianHead(2), PPOConfig(), state_independent=[4])


def segment(ppo: PPO, T: int, E: int, rng: np.random.Generator, reward_fn=None) -> dict:
    obs = torch.as_tensor(rng.normal(size=(T, E, 3)), dtype=torch.float32)
    a, lp, v = ppo.policy.act_with_info(obs.reshape(T * E, 3))
    reward = reward_fn(a).reshape(T, E) if reward_fn else torch.randn(T, E)
    return {
        "obs": obs,
        "action": a.reshape(T, E, -1),
        "reward": reward,
        "next_obs": obs,
        "terminated": torch.ones(T, E) if reward_fn else torch.zeros(T, E),
        "truncated": torch.zeros(T, E),
        "log_prob": lp.reshape(T, E),
        "value": v.reshape(T, E),
        "policy_version": ppo.version,
    }


def test_versions_rollout_capacity_and_errors():
    torch.manual_seed(0)
    ppo = PPO((3,), DiagGaussianHead(1), PPOConfig(n_steps=8, batch_size=4), n_envs=2,
              state_independent=[1])  # fmt: skip
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="full one"):
        ppo.train()
    assert ppo.add(segment(ppo, 5, 2, rng)) == 10
    assert ppo.add(segment(ppo, 5, 2, rng)) == 6 and ppo.overflow_dropped == 4
    assert ppo.ready
    stale = segment(ppo, 2, 2, rng)
    m = ppo.train()
    assert ppo.version == 1 and not ppo.ready and ppo.n_updates == 10
    assert set(PPO.METRICS) <= set(m) and "explained_variance" in m
    assert ppo.add(stale) == 0 and ppo.stale_dropped == 4
    bad = segment(ppo, 2, 2, rng)
    bad["action"] = bad["action"][..., :0]
    with pytest.raises(ValueError, match="'action' has shape"):
        ppo.add(bad)
    with pytest.raises(ValidationError, match="clip_range"):
        PPOConfig(clip_range=0)


def test_target_kl_stops_early():
    torch.manual_seed(0)
    cfg = PPOConfig(n_steps=64, batch_size=16, target_kl=1e-6, learning_rate=1e-2)
    ppo = PPO((3,), DiagGaussianHead(1), cfg, state_independent=[1])
    ppo.add(segment(ppo, 64, 1, np.random.default_rng(0)))
    m = ppo.train()
    assert m["stopped_early"] == 1.0 and ppo.n_updates < cfg.n_epochs


def test_state_dict_resume_is_exact():
    def make() -> PPO:
        torch.manual_seed(0)
        return PPO((3,), DiagGaussianHead(1), PPOConfig(n_steps=32, batch_size=8),
                   state_independent=[1])  # fmt: skip

    a = make()
    rng = np.random.default_rng(0)
    a.add(segment(a, 32, 1, rng))
    a.train()
    b = make()
    b.load_state_dict(copy.deepcopy(a.state_dict()))
    seg = segment(a, 32, 1, rng)
    a.add(seg)
    b.add(seg)
    assert a.train() == b.train()
    for p, q in zip(a.policy.parameters(), b.policy.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


def test_learns_a_one_step_bandit():
    # Reward -(a - 1)^2, every step terminal: the mean action must move from 0 to ~1.
    torch.manual_seed(0)
    cfg = PPOConfig(n_steps=256, batch_size=64, learning_rate=3e-3)
    ppo = PPO((3,), DiagGaussianHead(1), cfg, state_independent=[1])
    rng = np.random.default_rng(0)
    for _ in range(15):
        ppo.add(segment(ppo, 256, 1, rng, reward_fn=lambda a: -((a[:, 0] - 1.0) ** 2)))
        ppo.train()
    mode = ppo.policy.act(torch.as_tensor(rng.normal(size=(64, 3)), dtype=torch.float32), True)
    assert abs(float(mode.mean()) - 1.0) < 0.2


def test_same_update_as_stable_baselines3():
    """One full-batch PPO step from the same weights and rollout gives SB3's parameters.

    The rollout has a termination inside it, so GAE, the losses, advantage
    normalisation, gradient clipping and Adam (eps 1e-5) are all compared.
    """
    gym = pytest.importorskip("gymnasium")
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.logger import configure

    class Box1(gym.Env):
        observation_space = gym.spaces.Box(-10.0, 10.0, (3,))
        action_space = gym.spaces.Box(-1.0, 1.0, (1,))

    T = 16
    torch.manual_seed(0)
    arch = {"net_arch": {"pi": [8, 8], "vf": [8, 8]}}
    theirs = sb3.PPO("MlpPolicy", Box1(), n_steps=T, batch_size=T, n_epochs=1, device="cpu",
                     policy_kwargs=arch)  # fmt: skip
    theirs.set_logger(configure(folder=None, format_strings=[]))
    cfg = PPOConfig(
        n_steps=T, batch_size=T, n_epochs=1, net=NetworkConfig(hidden=(8, 8), activation="tanh")
    )
    ours = PPO((3,), DiagGaussianHead(1), cfg, state_independent=[1])
    sp = theirs.policy
    pairs = [
        (ours.policy.pi[0], sp.mlp_extractor.policy_net[0]),
        (ours.policy.pi[2], sp.mlp_extractor.policy_net[2]),
        (ours.policy.pi[4], sp.action_net),
        (ours.policy.vf[0], sp.mlp_extractor.value_net[0]),
        (ours.policy.vf[2], sp.mlp_extractor.value_net[2]),
        (ours.policy.vf[4], sp.value_net),
    ]
    with torch.no_grad():
        for mine, sb3_layer in pairs:
            mine.weight.copy_(sb3_layer.weight)
            mine.bias.copy_(sb3_layer.bias)
        ours.policy.constants.copy_(sp.log_std)

    gen = torch.Generator().manual_seed(2)
    obs = torch.randn(T + 1, 3, generator=gen)  # obs[T] is the observation after the rollout
    action, log_prob, value = ours.policy.act_with_info(obs[:T])
    reward = torch.randn(T, generator=gen)
    terminated = torch.zeros(T)
    terminated[7] = 1.0  # obs[8] is then a reset observation
    next_obs = obs[1:].clone()
    next_obs[7] = torch.randn(3, generator=gen)  # the terminal observation (value unused)

    buf = theirs.rollout_buffer
    for t in range(T):
        start = np.array([t == 0 or bool(terminated[t - 1])])
        buf.add(obs[t : t + 1].numpy(), action[t : t + 1].numpy(), reward[t : t + 1].numpy(),
                start, value[t : t + 1], log_prob[t : t + 1])  # fmt: skip
    last_value = ours.policy.value(obs[T:])
    buf.compute_returns_and_advantage(last_values=last_value, dones=np.array([False]))
    theirs.train()

    ours.add(
        {
            "obs": obs[:T, None],
            "action": action[:, None],
            "reward": reward[:, None],
            "next_obs": next_obs[:, None],
            "terminated": terminated[:, None],
            "truncated": torch.zeros(T, 1),
            "log_prob": log_prob[:, None],
            "value": value[:, None],
            "policy_version": 0,
        }
    )
    torch.testing.assert_close(ours.rollout.advantage, torch.as_tensor(buf.advantages[:, 0]))
    ours.train()
    for mine, sb3_layer in pairs:
        torch.testing.assert_close(mine.weight, sb3_layer.weight, rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(mine.bias, sb3_layer.bias, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(ours.policy.constants, sp.log_std, rtol=1e-4, atol=1e-6)


needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=needs_cuda)])
def test_a_learner_on_a_device_keeps_its_state_there_and_learns_like_on_the_cpu(device):
    def make(on: str) -> PPO:
        torch.manual_seed(0)  # the same initial weights on every device
        cfg = PPOConfig(n_steps=32, batch_size=8, n_epochs=2)
        return PPO((3,), DiagGaussianHead(1), cfg, state_independent=[1], device=on)

    reference, ppo = make("cpu"), make(device)
    seg = segment(reference, 32, 1, np.random.default_rng(0))
    for learner in (reference, ppo):
        learner.add(seg)
    assert ppo.rollout.obs.device.type == device
    expected, got = reference.train(), ppo.train()
    assert got == pytest.approx(expected, rel=1e-4, abs=1e-6)
    assert all(p.device.type == device for p in ppo.policy.parameters())
    assert all(st["exp_avg"].device.type == device for st in ppo.optimizer.state.values())
    for p, q in zip(reference.policy.parameters(), ppo.policy.parameters(), strict=True):
        torch.testing.assert_close(q.cpu(), p, rtol=1e-4, atol=1e-6)
    resumed = make("cpu")
    resumed.load_state_dict(ppo.state_dict())
    for p, q in zip(resumed.policy.parameters(), ppo.policy.parameters(), strict=True):
        torch.testing.assert_close(q.cpu(), p, rtol=0, atol=0)


def test_gae_with_unit_importance_weights_is_gae_and_weights_cut_the_traces():
    from bpp.algos.buffers import compute_gae

    g = torch.Generator().manual_seed(0)
    r, v, nv = (torch.randn(5, 3, generator=g) for _ in range(3))
    term = torch.zeros(5, 3)
    trunc = torch.zeros(5, 3)
    term[2, 1] = 1.0
    plain = compute_gae(r, v, nv, term, trunc, 0.9, 0.8)
    ones = compute_gae(r, v, nv, term, trunc, 0.9, 0.8, torch.ones(5, 3))
    for a, b in zip(plain, ones, strict=True):
        torch.testing.assert_close(a, b)
    # Hand-computed V-trace for one env, two steps: delta_t = rho_t (r + g V' - V),
    # A_0 = delta_0 + g lam rho_0 A_1.
    rho = torch.tensor([[0.5], [0.25]])
    r2, v2, nv2 = (
        torch.tensor([[1.0], [2.0]]),
        torch.tensor([[0.5], [1.0]]),
        torch.tensor([[1.0], [3.0]]),
    )
    z = torch.zeros(2, 1)
    adv, ret = compute_gae(r2, v2, nv2, z, z, 0.9, 0.8, rho)
    d1 = 0.25 * (2.0 + 0.9 * 3.0 - 1.0)
    d0 = 0.5 * (1.0 + 0.9 * 1.0 - 0.5)
    torch.testing.assert_close(adv, torch.tensor([[d0 + 0.9 * 0.8 * 0.5 * d1], [d1]]))
    torch.testing.assert_close(ret, adv + v2)
    with pytest.raises(ValueError, match="rho"):
        compute_gae(r, v, nv, term, trunc, 0.9, 0.8, torch.ones(5, 2))


def test_max_policy_lag_keeps_recent_segments_with_current_values_and_drops_older():
    torch.manual_seed(0)
    obs_shape = (3,)
    head = DiagGaussianHead(2)

    def segment(version, T=4, E=2):
        return {
            "obs": torch.randn(T, E, 3),
            "next_obs": torch.randn(T, E, 3),
            "action": torch.randn(T, E, 2),
            "reward": torch.randn(T, E),
            "terminated": torch.zeros(T, E),
            "truncated": torch.zeros(T, E),
            "log_prob": torch.full((T, E), -2.0),
            "value": torch.full((T, E), 100.0),  # the acting critic's: not used when lagged
            "policy_version": version,
        }

    cfg = PPOConfig(n_steps=4, batch_size=8, n_epochs=1, max_policy_lag=1)
    ppo = PPO(obs_shape, head, cfg, n_envs=2, state_independent=[2, 3])
    ppo.version = 3
    assert ppo.add(segment(1)) == 0 and ppo.stale_dropped == 8  # two versions old
    assert ppo.add(segment(4)) == 0 and ppo.stale_dropped == 16  # from the future
    seg = segment(2)
    assert ppo.add(seg) == 8 and ppo.lagged_samples == 8
    values = ppo.policy.value(seg["obs"].reshape(8, 3))
    torch.testing.assert_close(ppo.rollout.value[:8], values)  # the current critic's
    assert ppo.ready
    strict = PPO(obs_shape, head, PPOConfig(n_steps=4, batch_size=8, n_epochs=1), n_envs=2)
    strict.version = 3
    assert strict.add(segment(2)) == 0  # synchronous: only the current version


def test_rollout_samples_sets_the_rollout_size_over_all_actors():
    cfg = PPOConfig(n_steps=4, batch_size=8, rollout_samples=24)
    ppo = PPO((3,), DiagGaussianHead(2), cfg, n_envs=2, state_independent=[2, 3])
    assert ppo.rollout.capacity == 24
