"""SAC: losses on a tiny batch against hand-worked values, temperature, schedule, checkpoints."""

import math

import numpy as np
import pytest
import torch
from pydantic import ValidationError
from torch import Tensor

from bpp.algos.sac import SAC, SACConfig, init_ent_coef
from bpp.distributions.base import ActionDistribution, PolicyHead
from bpp.distributions.gaussian import TanhGaussianHead
from bpp.networks import NetworkConfig

LINEAR = NetworkConfig(hidden=())


class PointDist(ActionDistribution):
    """Deterministic test distribution: action = param, log_prob = -param^2 (+ shift)."""

    def __init__(self, p: Tensor, shift: float) -> None:
        self.p, self.shift = p, shift

    def sample(self) -> Tensor:
        return self.p.detach()

    def rsample(self) -> Tensor:
        return self.p

    def log_prob(self, action: Tensor) -> Tensor:
        return -(action**2).sum(-1) + self.shift

    def entropy(self) -> Tensor:
        return (self.p**2).sum(-1) - self.shift

    @property
    def mode(self) -> Tensor:
        return self.p.detach()


class PointHead(PolicyHead):
    n_params = 1
    action_dim = 1

    def __init__(self, shift: float = 0.0) -> None:
        self.shift = shift

    def distribution(self, params: Tensor) -> PointDist:
        return PointDist(params, self.shift)

    def default_target_entropy(self) -> float:
        return -7.0


def linear_sac(device: str = "cpu", **cfg) -> SAC:
    """obs 1, action 1, linear actor a = 0.5 s + 0.1, linear twin critics:
    Q1 = s + 2 a, Q2 = 0.5 s - a + 0.3 (targets equal to them)."""
    sac = SAC((1,), PointHead(), SACConfig(net=LINEAR, **cfg), device=device)
    with torch.no_grad():
        sac.policy.mlp[0].weight.fill_(0.5)
        sac.policy.mlp[0].bias.fill_(0.1)
        q1, q2 = (q[0] for q in sac.critic.q_networks)  # Linear(2, 1) over [s, a]
        q1.weight.copy_(torch.tensor([[1.0, 2.0]]))
        q1.bias.fill_(0.0)
        q2.weight.copy_(torch.tensor([[0.5, -1.0]]))
        q2.bias.fill_(0.3)
    sac.critic_target.load_state_dict(sac.critic.state_dict())
    return sac


BATCH = {
    "obs": torch.tensor([[1.0], [-2.0]]),
    "action": torch.tensor([[0.5], [1.0]]),
    "reward": torch.tensor([1.0, 0.0]),
    "next_obs": torch.tensor([[2.0], [0.0]]),
    "terminated": torch.tensor([0.0, 1.0]),
}


def metrics(sac: SAC) -> dict[str, float]:
    return dict(zip(SAC.METRICS, sac.update(BATCH).tolist(), strict=True))


def test_losses_match_hand_computation():
    # Learning rate ~0, so the actor loss sees the critics as they were.
    sac = linear_sac(ent_coef=0.5, gamma=0.9, learning_rate=1e-12)
    m = metrics(sac)
    # a' = 0.5 s' + 0.1 = (1.1, 0.1); log pi' = -a'^2 = (-1.21, -0.01)
    # Q1' = (4.2, 0.2), Q2' = (0.2, 0.2); min = (0.2, 0.2)
    # soft = min - 0.5 log pi' = (0.805, 0.205); y = r + 0.9 (1 - d) soft = (1.7245, 0)
    # Q1(s, a) = (2, 0), Q2(s, a) = (0.3, -1.7)
    # L_Q = 0.5 [mean(0.2755^2, 0) + mean(1.4245^2, 1.7^2)] = 1.248775125
    assert m["critic_loss"] == pytest.approx(1.248775125, rel=1e-5)
    # a~ = (0.6, -0.9), log pi = (-0.36, -0.81); Q1 = (2.2, -3.8), Q2 = (0.2, 0.2)
    # L_pi = mean(0.5 log pi - min Q) = mean(-0.38, 3.395) = 1.5075
    assert m["actor_loss"] == pytest.approx(1.5075, rel=1e-5)
    assert m["q_mean"] == pytest.approx((2.0 + 0.0 + 0.3 - 1.7) / 4, rel=1e-5)
    assert m["entropy"] == pytest.approx((0.36 + 0.81) / 2, rel=1e-5)
    assert m["ent_coef"] == pytest.approx(0.5)


def test_single_critic_and_polyak():
    sac = linear_sac(ent_coef=0.5, gamma=0.9, learning_rate=1e-3, tau=0.25, n_critics=2)
    before = [p.detach().clone() for p in sac.critic_target.parameters()]
    sac.update(BATCH)
    pairs = zip(before, sac.critic_target.parameters(), sac.critic.parameters(), strict=True)
    for old, new, src in pairs:
        torch.testing.assert_close(new, 0.75 * old + 0.25 * src.detach())
        assert not torch.equal(src, old)  # the critic moved, so the check has teeth
    one = SAC((1,), PointHead(), SACConfig(net=LINEAR, n_critics=1))
    assert one.critic(BATCH["obs"], BATCH["action"]).shape == (1, 2)


@pytest.mark.parametrize(("shift", "direction"), [(5.0, +1), (-5.0, -1)])
def test_temperature_moves_toward_the_target(shift, direction):
    # log pi = -a^2 + shift; with target entropy 0 and log pi > 0 the policy is
    # below target entropy, so alpha must rise (and fall in the opposite case).
    sac = SAC((1,), PointHead(shift), SACConfig(net=LINEAR, ent_coef="auto", target_entropy=0.0))
    with torch.no_grad():
        sac.policy.mlp[0].weight.zero_()
        sac.policy.mlp[0].bias.zero_()  # a = 0: log pi = shift exactly
    assert float(sac.log_alpha.detach()) == 0.0
    m = metrics(sac)
    assert m["ent_coef"] == pytest.approx(1.0)  # read before its update, as SB3
    assert m["ent_coef_loss"] == pytest.approx(0.0)  # -(log 1 * ...) = 0
    # Adam's first step moves by lr * sign(grad).
    assert float(sac.log_alpha.detach()) == pytest.approx(direction * 3e-4, rel=1e-3)


def test_ent_coef_init_and_loss_value():
    sac = SAC((1,), PointHead(5.0), SACConfig(net=LINEAR, ent_coef="auto_0.1", target_entropy=-1))
    with torch.no_grad():
        sac.policy.mlp[0].weight.zero_()
        sac.policy.mlp[0].bias.zero_()
    m = metrics(sac)
    assert m["ent_coef"] == pytest.approx(0.1)
    assert m["ent_coef_loss"] == pytest.approx(-math.log(0.1) * (5.0 - 1.0), rel=1e-6)


def test_ent_coef_parsing():
    assert init_ent_coef("auto") == (1.0, True)
    assert init_ent_coef("auto_0.1") == (0.1, True)
    assert init_ent_coef(0.2) == (0.2, False)
    for bad in ("automatic", "auto_x", "auto_-1", -0.5, 0.0):
        with pytest.raises(ValueError, match="ent_coef"):
            init_ent_coef(bad)
    with pytest.raises(ValidationError, match="ent_coef"):
        SACConfig(ent_coef="auto_x")
    with pytest.raises(ValidationError, match="batch_size"):
        SACConfig(batch_size=0)


def test_fixed_ent_coef_is_not_learned_and_target_entropy_defaults_to_head():
    sac = SAC((1,), PointHead(), SACConfig(net=LINEAR, ent_coef=0.3))
    assert sac.target_entropy == -7.0
    metrics(sac)
    assert float(sac.alpha) == pytest.approx(0.3)
    assert not sac.log_alpha.requires_grad


def transitions(n: int) -> dict[str, Tensor]:
    """``n`` transitions (copies of BATCH's rows)."""
    return {k: v.repeat_interleave(n // 2 + 1, 0)[:n] for k, v in BATCH.items()}


def test_updates_due_follows_sb3_schedule():
    sac = SAC((1,), PointHead(), SACConfig(net=LINEAR, learning_starts=100))
    sac.add(transitions(100))  # 100 transitions: nothing due yet
    assert sac.updates_due == 0
    sac.add(transitions(1))  # step 101 trains once
    assert sac.updates_due == 1
    sac.train(1)
    assert sac.updates_due == 0
    cfg = SACConfig(net=LINEAR, learning_starts=0, train_freq=4, gradient_steps=3)
    every4 = SAC((1,), PointHead(), cfg)
    every4.add(transitions(10))
    assert every4.updates_due == 2 * 3  # 10 steps -> rounds at 4 and 8


def test_sb3_schedule_counts_vector_steps_of_each_actor():
    # SB3 with a VecEnv of 8: num_timesteps grows by 8 per vector step, and it
    # trains gradient_steps times every train_freq vector steps, once
    # num_timesteps > learning_starts.
    cfg = SACConfig(net=LINEAR, learning_starts=20, train_freq=2, gradient_steps=3)
    sac = SAC((1,), PointHead(), cfg, n_envs=8)
    sb3_updates, num_timesteps = [], 0
    for vector_step in range(1, 11):
        num_timesteps += 8
        if vector_step % cfg.train_freq == 0 and num_timesteps > cfg.learning_starts:
            sb3_updates.append(cfg.gradient_steps)
        assert sac.target_updates(num_timesteps) == sum(sb3_updates)
    assert sum(sb3_updates) == 4 * 3  # rounds at vector steps 4, 6, 8, 10
    # Transitions arriving from several actors count alike: 10 vector steps of
    # 8 envs each, in any split, are due the same updates.
    sac.add(transitions(80))
    assert sac.updates_due == 12
    assert SAC((1,), PointHead(), cfg, n_envs=1).target_updates(80) == 3 * (40 - 10)
    with pytest.raises(ValueError, match="n_envs"):
        SAC((1,), PointHead(), cfg, n_envs=0)


@pytest.mark.parametrize(
    ("ratio", "received", "due"),
    [(1.0, 10, 0), (1.0, 11, 1), (1.0, 42, 32), (0.25, 42, 8), (1 / 3, 13, 1), (1 / 3, 40, 10),
     (4.0, 12, 8)],
)  # fmt: skip
def test_replay_ratio_schedule(ratio, received, due):
    sac = SAC((1,), PointHead(), SACConfig(net=LINEAR, learning_starts=10, replay_ratio=ratio),
              n_envs=8)  # fmt: skip
    assert sac.target_updates(received) == due  # n_envs plays no part
    sac.add(transitions(received))
    assert sac.updates_due == due
    if due:
        sac.train(min(due, 2))
        assert sac.updates_due == due - min(due, 2)


def test_replay_ratio_matches_sb3_schedule_on_average():
    # r = gradient_steps / (train_freq * n_envs): equal counts at every round's end.
    sb3 = SAC((1,), PointHead(), SACConfig(net=LINEAR, learning_starts=16, train_freq=2,
                                           gradient_steps=4), n_envs=4)  # fmt: skip
    ratio = SAC((1,), PointHead(), SACConfig(net=LINEAR, learning_starts=16, replay_ratio=0.5))
    for t in range(16, 200, 8):
        assert ratio.target_updates(t) == sb3.target_updates(t)


def test_replay_ratio_excludes_the_sb3_schedule_fields():
    with pytest.raises(ValidationError, match=r"replay_ratio replaces.*gradient_steps=8"):
        SACConfig(replay_ratio=1.0, gradient_steps=8)
    with pytest.raises(ValidationError, match="train_freq=2"):
        SACConfig(replay_ratio=1.0, train_freq=2)
    dumped = SACConfig(replay_ratio=0.25).model_dump()  # every field written out
    assert SACConfig.model_validate(dumped).replay_ratio == 0.25
    with pytest.raises(ValidationError, match="replay_ratio"):
        SACConfig(replay_ratio=0.0)
    assert SACConfig(replay_ratio=0.5).replay_ratio == 0.5


def test_state_dict_resume_is_exact():
    def make() -> SAC:
        torch.manual_seed(0)
        return SAC((3,), TanhGaussianHead(1, -2.0, 2.0), SACConfig(net=NetworkConfig(hidden=(16,))))

    rng = np.random.default_rng(0)
    data = {
        "obs": rng.normal(size=(300, 3)),
        "action": rng.uniform(-2, 2, size=(300, 1)),
        "reward": rng.normal(size=300),
        "next_obs": rng.normal(size=(300, 3)),
        "terminated": np.zeros(300),
    }
    a = make()
    a.add(data)
    a.train(5)
    b = make()
    b.load_state_dict(a.state_dict())
    torch.manual_seed(7)
    ma = a.train(5)
    torch.manual_seed(7)
    mb = b.train(5)
    assert ma == mb
    for p, q in zip(a.policy.parameters(), b.policy.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


def test_learns_a_one_step_bandit():
    # Reward -(a - 1)^2 and every step terminal: Q(a) = r, the policy's mode must move to ~1.
    torch.manual_seed(0)
    cfg = SACConfig(
        net=NetworkConfig(hidden=(32, 32)), ent_coef=0.01, learning_rate=3e-3, buffer_size=4096
    )
    sac = SAC((1,), TanhGaussianHead(1, -2.0, 2.0), cfg, seed=0)
    gen = torch.Generator().manual_seed(0)
    for _ in range(300):
        obs = torch.zeros(8, 1)
        action = sac.policy.act(obs)
        reward = -((action[:, 0] - 1.0) ** 2) + 0.01 * torch.randn(8, generator=gen)
        sac.add({"obs": obs, "action": action, "reward": reward, "next_obs": obs,
                 "terminated": torch.ones(8)})  # fmt: skip
        sac.train(1)
    mode = float(sac.policy.act(torch.zeros(1, 1), deterministic=True))
    assert abs(mode - 1.0) < 0.2


def test_same_updates_as_stable_baselines3():
    """Three updates from the same weights, batches and noise give SB3's parameters.

    Actions live in [-1, 1] so that both critics see the same inputs; the only
    difference left is SB3's ``+1e-6`` inside ``log(1 - tanh^2)``.
    """
    gym = pytest.importorskip("gymnasium")
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.type_aliases import ReplayBufferSamples

    class Box1(gym.Env):
        observation_space = gym.spaces.Box(-10.0, 10.0, (3,))
        action_space = gym.spaces.Box(-1.0, 1.0, (1,))

    torch.manual_seed(0)
    theirs = sb3.SAC("MlpPolicy", Box1(), policy_kwargs={"net_arch": [16, 16]}, device="cpu")
    theirs.set_logger(configure(folder=None, format_strings=[]))
    ours = SAC((3,), TanhGaussianHead(1, -1.0, 1.0), SACConfig(net=NetworkConfig(hidden=(16, 16))))
    actor = theirs.actor

    def linears(net: torch.nn.Module) -> list[torch.nn.Linear]:
        return [m for m in net.modules() if isinstance(m, torch.nn.Linear)]

    with torch.no_grad():
        mine, sb3_lin = linears(ours.policy.mlp), linears(actor.latent_pi)
        for a, b in zip(mine[:2], sb3_lin, strict=True):
            a.weight.copy_(b.weight)
            a.bias.copy_(b.bias)
        mine[2].weight.copy_(torch.cat([actor.mu.weight, actor.log_std.weight]))
        mine[2].bias.copy_(torch.cat([actor.mu.bias, actor.log_std.bias]))
        for our_q, their_q in zip(ours.critic.q_networks, theirs.critic.q_networks, strict=True):
            our_q.load_state_dict(dict(zip(our_q.state_dict(), their_q.state_dict().values(),
                                           strict=True)))  # fmt: skip
    ours.critic_target.load_state_dict(ours.critic.state_dict())

    gen = torch.Generator().manual_seed(1)
    batches = [
        {
            "obs": torch.randn(32, 3, generator=gen),
            "action": torch.rand(32, 1, generator=gen) * 2 - 1,
            "reward": torch.randn(32, generator=gen),
            "next_obs": torch.randn(32, 3, generator=gen),
            "terminated": (torch.rand(32, generator=gen) < 0.2).float(),
        }
        for _ in range(3)
    ]
    for k, b in enumerate(batches):
        theirs.replay_buffer.sample = lambda *_, b=b, **__: ReplayBufferSamples(
            b["obs"], b["action"], b["next_obs"], b["terminated"][:, None], b["reward"][:, None]
        )
        torch.manual_seed(100 + k)
        theirs.train(gradient_steps=1, batch_size=32)
        torch.manual_seed(100 + k)
        ours.update(b)

    torch.testing.assert_close(ours.log_alpha.detach(), theirs.log_ent_coef.detach())
    pairs = [(ours.critic, theirs.critic), (ours.critic_target, theirs.critic_target)]
    for our_critic, their_critic in pairs:
        for our_q, their_q in zip(our_critic.q_networks, their_critic.q_networks, strict=True):
            for a, b in zip(linears(our_q), linears(their_q), strict=True):
                torch.testing.assert_close(a.weight, b.weight, rtol=1e-4, atol=1e-6)
                torch.testing.assert_close(a.bias, b.bias, rtol=1e-4, atol=1e-6)
    for a, b in zip(mine[:2], sb3_lin, strict=True):
        torch.testing.assert_close(a.weight, b.weight, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(mine[2].weight[:1], actor.mu.weight, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(mine[2].weight[1:], actor.log_std.weight, rtol=1e-4, atol=1e-6)


def test_pointnet_critics_have_their_own_encoders():
    from bpp.networks import PointNetConfig

    torch.manual_seed(0)
    net = NetworkConfig(encoder="pointnet", pointnet=PointNetConfig.small(), hidden=())
    sac = SAC((10, 6), TanhGaussianHead(2, -1.0, 1.0), SACConfig(net=net, buffer_size=64))
    assert len(sac.critic.encoders) == 2
    assert sac.critic.encoders[0] is not sac.critic.encoders[1]
    obs = torch.randn(16, 10, 6)
    sac.add({"obs": obs, "action": torch.rand(16, 2) * 2 - 1, "reward": torch.randn(16),
             "next_obs": obs, "terminated": torch.zeros(16)})  # fmt: skip
    before = [p.detach().clone() for p in sac.critic.encoders[1].parameters()]
    m = sac.train(2)
    assert all(math.isfinite(v) for v in m.values())
    after = sac.critic.encoders[1].parameters()
    assert any(not torch.equal(b, p) for b, p in zip(before, after, strict=True))
    assert sac.policy.act(obs[:3]).shape == (3, 2)


needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=needs_cuda)])
def test_a_learner_on_a_device_keeps_its_state_there_and_learns_like_on_the_cpu(device):
    # PointHead has no sampling noise, so the devices must agree to rounding.
    cfg = {"ent_coef": "auto", "gamma": 0.9, "learning_rate": 1e-2, "learning_starts": 0}
    reference, sac = linear_sac(**cfg), linear_sac(device, **cfg)
    for learner in (reference, sac):
        learner.add(transitions(64))
    expected, got = reference.train(3), sac.train(3)
    assert got == pytest.approx(expected, rel=1e-5, abs=1e-6)
    assert all(p.device.type == device for p in sac.policy.parameters())
    assert all(p.device.type == device for p in sac.critic_target.parameters())
    assert sac.log_alpha.device.type == device and sac.replay.storage.device.type == device
    assert all(v.device.type == device for v in sac.replay.sample(2).values())
    for opt in (sac.actor_opt, sac.critic_opt, sac.alpha_opt):
        assert all(st["exp_avg"].device.type == device for st in opt.state.values())
    for p, q in zip(reference.critic.parameters(), sac.critic.parameters(), strict=True):
        torch.testing.assert_close(q.cpu(), p, rtol=1e-5, atol=1e-6)
    # A checkpoint taken on the device resumes on the CPU.
    resumed = linear_sac(**cfg)
    resumed.load_state_dict(sac.state_dict())
    assert resumed.train(2) == pytest.approx(sac.train(2), rel=1e-5, abs=1e-6)


def test_the_actor_loss_applies_the_bingham_score_correction():
    """Same seed, same batch: the critics' step is the same, the actor's differs only
    through the score term of the unbiased Bingham gradient."""
    from bpp.distributions.pose import BinghamRotationHead

    cfg = SACConfig(batch_size=16, learning_starts=0, net=NetworkConfig(hidden=(16,)))
    rng = np.random.default_rng(0)
    q = rng.standard_normal((16, 4)).astype(np.float32)
    batch = {
        "obs": torch.from_numpy(rng.standard_normal((16, 3)).astype(np.float32)),
        "action": torch.from_numpy(q / np.linalg.norm(q, axis=1, keepdims=True)),
        "reward": torch.from_numpy(rng.standard_normal(16).astype(np.float32)),
        "next_obs": torch.from_numpy(rng.standard_normal((16, 3)).astype(np.float32)),
        "terminated": torch.zeros(16),
    }
    learners = {}
    for grad in ("unbiased", "pathwise"):
        torch.manual_seed(0)
        sac = SAC((3,), BinghamRotationHead(rsample_grad=grad), cfg)
        torch.manual_seed(1)
        sac.update(batch)
        learners[grad] = sac
    a, b = learners["unbiased"], learners["pathwise"]
    for x, y in zip(a.critic.parameters(), b.critic.parameters(), strict=True):
        assert torch.equal(x, y)
    assert any(
        not torch.equal(x, y)
        for x, y in zip(a.policy.parameters(), b.policy.parameters(), strict=True)
    )
