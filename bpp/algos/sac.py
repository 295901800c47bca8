"""Soft Actor-Critic, faithful to Stable-Baselines3's ``SAC``, with a pluggable policy head.

The learner-side object :class:`SAC` owns the replay buffer, the actor
(:class:`SACPolicy`, the module actors run), ``n_critics`` Q-networks with
their Polyak-averaged targets (:class:`EnsembleCritic`), and the entropy
temperature ``alpha``, all on one ``device``.

One gradient step on a batch ``(s, a, r, s', d)`` (``d`` = terminated), in
SB3's order (:meth:`SAC.update`):

1. ``a~, log pi(a~|s)`` from the current actor (reparameterised).
2. Temperature (``ent_coef='auto'``): ``alpha = exp(log_alpha)`` is read
   *before* its update; ``L(log_alpha) = -mean(log_alpha * (log pi + H_target))``,
   one Adam step.
3. Target, without gradient:
   ``y = r + gamma (1 - d) [min_i Q'_i(s', a') - alpha log pi(a'|s')]``, ``a' ~ pi(.|s')``.
4. Critic: ``L_Q = 1/2 sum_i mean_B (Q_i(s, a) - y)^2``, one Adam step.
5. Actor, with the *updated* critics held fixed:
   ``L_pi = mean(alpha log pi(a~|s) - min_i Q_i(s, a~))``, one Adam step.
6. Polyak: ``theta' <- (1 - tau) theta' + tau theta`` every ``target_update_interval`` steps.

Step 5 computes gradients for the actor only (SB3 also fills the critics'
``.grad`` there, which its next critic step discards), so the maths and the
parameters after each step are SB3's.

**Schedule.** :meth:`SAC.target_updates` is the number of gradient steps
due after ``T`` received transitions. SB3's (``replay_ratio=None``):
``gradient_steps`` at every ``train_freq``-th vector step of each actor,
that is every ``P = train_freq * n_envs`` transitions once beyond
``learning_starts``. With ``replay_ratio = r`` it is ``floor(r (T -
learning_starts))``: SB3's schedule on average is ``r = gradient_steps /
(train_freq * n_envs)``. Either is a :class:`~bpp.algos.rate_limiter.RateLimiter`
(:func:`sac_rate_limiter`), which :attr:`SAC.rate_limiter` holds with the counts.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from fractions import Fraction
from typing import Any

import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from torch import Tensor, nn

from bpp.algos.buffers import ReplayBuffer
from bpp.algos.optim import subnormals_flushed
from bpp.algos.rate_limiter import RateLimiter
from bpp.distributions.base import ActionDistribution, PolicyHead, score_corrected_mean
from bpp.distributions.diagnostics import diagnostic_names, policy_diagnostics
from bpp.networks import MLP, NetworkConfig, make_encoder


class SACConfig(BaseModel):
    """SAC hyperparameters; defaults are Stable-Baselines3's."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    learning_rate: float = Field(
        3e-4, gt=0, description="Adam learning rate (actor, critics, and alpha unless set)."
    )
    alpha_learning_rate: float | None = Field(
        None,
        gt=0,
        description="Adam learning rate of log alpha (ent_coef 'auto'); None: learning_rate, "
        "as SB3. Adam moves log alpha by about this much per update whatever the entropy "
        "gap, so it sets how fast alpha can follow: 1e-3 is a factor e in 1000 updates.",
    )
    buffer_size: int = Field(1_000_000, ge=1, description="Replay capacity in transitions.")
    max_buffer_bytes: int = Field(
        8 * 2**30, ge=1, description="Refuse a replay buffer larger than this many bytes."
    )
    batch_size: int = Field(256, ge=1, description="Minibatch size per gradient step.")
    tau: float = Field(0.005, gt=0, le=1, description="Polyak coefficient of the target critics.")
    gamma: float = Field(0.99, ge=0, le=1, description="Discount factor.")
    learning_starts: int = Field(
        100,
        ge=0,
        description="Transitions (over all envs) before training starts; actors should act "
        "uniformly at random until then (SB3).",
    )
    train_freq: int = Field(
        1, ge=1, description="Train every this many vector steps of each actor (SB3's meaning)."
    )
    gradient_steps: int = Field(1, ge=1, description="Gradient steps per training round.")
    replay_ratio: float | None = Field(
        None,
        gt=0,
        description="Gradient steps per received transition; when set it replaces train_freq "
        "and gradient_steps (leave them at 1). SB3's schedule is on average "
        "gradient_steps / (train_freq * n_envs).",
    )
    target_update_interval: int = Field(
        1, ge=1, description="Polyak-update the targets every this many gradient steps."
    )
    n_critics: int = Field(2, ge=1, description="Number of Q-networks (the min is taken).")
    ent_coef: str | float = Field(
        "auto",
        description="Entropy temperature: a float > 0 (fixed), 'auto' (learned, initial 1.0) "
        "or 'auto_<init>' such as 'auto_0.1' (learned, initial alpha <init>).",
    )
    target_entropy: float | None = Field(
        None, description="Entropy target for 'auto'; None takes the head's default."
    )
    net: NetworkConfig = Field(
        default_factory=NetworkConfig,
        description="Actor and critic architecture (SB3: 256x256 ReLU).",
    )

    @field_validator("ent_coef")
    @classmethod
    def _check_ent_coef(cls, v: str | float) -> str | float:
        init_ent_coef(v)
        return v

    @model_validator(mode="after")
    def _one_schedule(self) -> SACConfig:
        # Defaults pass, so that a dumped config (every field written out) loads again.
        changed = [f"{k}={getattr(self, k)}" for k in ("train_freq", "gradient_steps")
                   if getattr(self, k) != 1]  # fmt: skip
        if self.replay_ratio is not None and changed:
            raise ValueError(
                f"replay_ratio replaces train_freq and gradient_steps, which must stay 1 when it "
                f"is set; got replay_ratio={self.replay_ratio} with {', '.join(changed)}"
            )
        return self


def sac_rate_limiter(
    config: SACConfig, n_envs: int = 1, error_buffer: int | None = None
) -> RateLimiter:
    """The schedule of ``config`` as a rate limiter: ``replay_ratio`` samples per insert
    after ``learning_starts``, or SB3's ``gradient_steps`` every ``train_freq * n_envs``
    inserts (exactly, as a fraction); ``error_buffer``: the updates the learner may owe
    and still take data (None: no bound)."""
    if config.replay_ratio is not None:
        return RateLimiter(config.replay_ratio, config.learning_starts, error_buffer)
    period = config.train_freq * n_envs
    ratio = Fraction(config.gradient_steps, period)
    return RateLimiter(ratio, config.learning_starts, error_buffer, insert_period=period)


def init_ent_coef(ent_coef: str | float) -> tuple[float, bool]:
    """``(initial alpha, learned?)`` from SB3's ``ent_coef`` spelling; ValueError otherwise."""
    if isinstance(ent_coef, str):
        if ent_coef == "auto":
            return 1.0, True
        if ent_coef.startswith("auto_"):
            try:
                init = float(ent_coef[5:])
            except ValueError:
                init = -1.0
            if init > 0 and math.isfinite(init):
                return init, True
        raise ValueError(
            f"ent_coef must be a float > 0, 'auto' or 'auto_<float > 0>', got {ent_coef!r}"
        )
    if not (ent_coef > 0 and math.isfinite(ent_coef)):
        raise ValueError(f"a fixed ent_coef must be a finite float > 0, got {ent_coef!r}")
    return float(ent_coef), False


class SACPolicy(nn.Module):
    """The actor: ``obs -> encoder -> MLP -> head params -> ActionDistribution``.

    This is the module actors run; its ``state_dict`` is the published weights.
    """

    def __init__(self, obs_shape: Sequence[int], head: PolicyHead, net: NetworkConfig) -> None:
        super().__init__()
        self.head = head
        self.encoder = make_encoder(net, obs_shape)
        self.mlp = MLP(self.encoder.features_dim, head.n_params, net.hidden, net.activation)

    def forward(self, obs: Tensor) -> Tensor:
        """Raw head parameters ``(B, n_params)``."""
        return self.mlp(self.encoder(obs))

    def distribution(self, obs: Tensor) -> ActionDistribution:
        return self.head.distribution(self(obs))

    @torch.no_grad()
    def act(self, obs: Tensor, deterministic: bool = False) -> Tensor:
        """Actions ``(B, action_dim)``: the mode if ``deterministic``, else a sample."""
        dist = self.distribution(obs)
        return dist.mode if deterministic else dist.sample()


class EnsembleCritic(nn.Module):
    """``n`` Q-networks ``Q_i(s, a)``, evaluated together: ``(B, ...), (B, a) -> (n, B)``.

    Each critic is its own encoder followed by an :class:`MLP` over
    ``[features, a]`` with one output (SB3's ``q_networks``); the flatten
    encoder has no parameters, a learned one is trained per critic.
    """

    def __init__(
        self, obs_shape: Sequence[int], action_dim: int, n_critics: int, net: NetworkConfig
    ) -> None:
        super().__init__()
        self.n_critics = n_critics
        encoders = [make_encoder(net, obs_shape) for _ in range(n_critics)]
        self.encoders = nn.ModuleList(encoders)
        features = encoders[0].features_dim
        self.q_networks = nn.ModuleList(
            MLP(features + action_dim, 1, net.hidden, net.activation) for _ in range(n_critics)
        )

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        return torch.stack(
            [
                q(torch.cat([encoder(obs), action], dim=-1)).squeeze(-1)
                for encoder, q in zip(self.encoders, self.q_networks, strict=True)
            ]
        )


class SAC:
    """The SAC learner.

    Args:
        obs_shape: shape of one observation.
        head: the policy head (Gaussian, Bingham, pose...).
        config: hyperparameters.
        n_envs: envs per actor, that is transitions per vector step of one
            actor; SB3's ``train_freq`` counts such steps (see :meth:`target_updates`).
        seed: seed of the replay sampler. Parameter initialisation and the
            heads' sampling noise use torch's global generator, which the
            caller seeds.
        device: where the networks, optimizer states and replay buffer live.
        error_buffer: the rate limiter's (:func:`sac_rate_limiter`): gradient steps the
            learner may owe and still take data; None: no bound.

    Usage: :meth:`add` transition batches, then :meth:`train` whenever
    :attr:`updates_due` > 0 (the config's schedule), or at any rate you choose.
    ``policy.state_dict()`` holds the weights, on ``device``.
    """

    METRICS = ("critic_loss", "actor_loss", "ent_coef", "ent_coef_loss", "entropy", "q_mean")

    def __init__(
        self,
        obs_shape: Sequence[int],
        head: PolicyHead,
        config: SACConfig | None = None,
        n_envs: int = 1,
        seed: int = 0,
        device: torch.device | str = "cpu",
        error_buffer: int | None = None,
    ) -> None:
        cfg = config or SACConfig()
        if n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs}")
        self.rate_limiter = sac_rate_limiter(cfg, n_envs, error_buffer)
        self.config = cfg
        self.n_envs = n_envs
        self.device = torch.device(device)
        self.obs_shape = tuple(obs_shape)
        self.head = head
        self.policy = SACPolicy(self.obs_shape, head, cfg.net).to(self.device)
        self.critic = EnsembleCritic(self.obs_shape, head.action_dim, cfg.n_critics, cfg.net)
        self.critic.to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.replay = ReplayBuffer(
            cfg.buffer_size,
            self.obs_shape,
            head.action_dim,
            cfg.max_buffer_bytes,
            seed,
            self.device,
        )

        alpha0, learn_alpha = init_ent_coef(cfg.ent_coef)
        self.log_alpha = torch.full(
            (1,), math.log(alpha0), device=self.device, requires_grad=learn_alpha
        )
        self.target_entropy = (
            float(cfg.target_entropy)
            if cfg.target_entropy is not None
            else float(head.default_target_entropy())
        )

        # PyTorch's Adam defaults are SB3's; fused: one kernel per step for all parameters.
        lr = cfg.learning_rate
        self.actor_opt = torch.optim.Adam(self.policy.parameters(), lr=lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=lr, fused=True)
        alpha_lr = cfg.alpha_learning_rate if cfg.alpha_learning_rate is not None else lr
        self.alpha_opt = (
            torch.optim.Adam([self.log_alpha], lr=alpha_lr, fused=True) if learn_alpha else None
        )
        #: Head-specific numbers logged with :attr:`METRICS` (a Bingham's z at the cap).
        self.diagnostics = diagnostic_names(head)

    @property
    def num_timesteps(self) -> int:
        """Transitions added: the rate limiter's inserts."""
        return self.rate_limiter.inserts

    @num_timesteps.setter
    def num_timesteps(self, value: int) -> None:
        self.rate_limiter.inserts = value

    @property
    def n_updates(self) -> int:
        """Gradient steps taken: the rate limiter's samples."""
        return self.rate_limiter.samples

    @n_updates.setter
    def n_updates(self, value: int) -> None:
        self.rate_limiter.samples = value

    # ---- data ---------------------------------------------------------------
    def add(self, batch: Mapping[str, Any]) -> int:
        """Store a transition batch (see :meth:`ReplayBuffer.add`); returns its size."""
        n = self.replay.add(batch)
        self.rate_limiter.insert(n)
        return n

    def target_updates(self, transitions: int) -> int:
        """Gradient steps the schedule calls for in all, once ``transitions`` have been received.

        Zero up to ``learning_starts``. With ``replay_ratio = r``:
        ``floor(r (T - learning_starts))``. Otherwise SB3's: ``gradient_steps``
        at every multiple of ``P = train_freq * n_envs`` transitions beyond
        ``learning_starts``, ``gradient_steps * (T // P - learning_starts // P)``.
        Non-decreasing in ``transitions``. The rate limiter's :meth:`RateLimiter.target`.
        """
        return self.rate_limiter.target(transitions)

    @property
    def updates_due(self) -> int:
        """Gradient steps the schedule calls for by now, minus those taken (never negative):
        the rate limiter's :attr:`RateLimiter.owed`."""
        return self.rate_limiter.owed

    # ---- learning -----------------------------------------------------------
    def train(self, gradient_steps: int) -> dict[str, float]:
        """Take ``gradient_steps`` steps on replay samples.

        Returns the metrics of :attr:`METRICS` and :attr:`diagnostics`, averaged over the steps.
        """
        if gradient_steps < 1:
            raise ValueError(f"gradient_steps must be >= 1, got {gradient_steps}")
        with subnormals_flushed():  # see bpp.algos.optim: Adam's moments go subnormal
            rows = [
                self.update(self.replay.sample(self.config.batch_size))
                for _ in range(gradient_steps)
            ]
        means = torch.stack(rows).mean(0).tolist()
        return dict(zip((*self.METRICS, *self.diagnostics), means, strict=True))

    @property
    def alpha(self) -> Tensor:
        """The current temperature ``exp(log_alpha)``, detached, shape ``(1,)``."""
        return self.log_alpha.detach().exp()

    def update(self, batch: Mapping[str, Tensor]) -> Tensor:
        """One SAC gradient step on ``batch``; returns :attr:`METRICS` and :attr:`diagnostics`.

        ``batch`` holds ``obs (B, *obs_shape)``, ``action (B, a)``, ``reward
        (B,)``, ``next_obs (B, *obs_shape)`` and ``terminated (B,)`` on :attr:`device`.
        """
        cfg = self.config
        obs, action = batch["obs"], batch["action"]
        reward, next_obs, terminated = batch["reward"], batch["next_obs"], batch["terminated"]

        # 1. Reparameterised action of the current actor, with its score (zero
        # for Gaussians; a Bingham's acceptance-rejection correction).
        dist_pi = self.policy.distribution(obs)
        action_pi, log_prob_pi, score_pi = dist_pi.rsample_with_log_prob_and_score()

        # 2. Temperature, read before its own update.
        alpha = self.alpha
        ent_coef_loss = -(self.log_alpha * (log_prob_pi.detach() + self.target_entropy)).mean()
        if self.alpha_opt is not None:
            self.alpha_opt.zero_grad()
            ent_coef_loss.backward()
            self.alpha_opt.step()

        # 3. Soft TD target.
        with torch.no_grad():
            next_action, next_log_prob = self.policy.distribution(next_obs).rsample_with_log_prob()
            next_q = self.critic_target(next_obs, next_action).amin(0)
            target_q = reward + (1.0 - terminated) * cfg.gamma * (next_q - alpha * next_log_prob)

        # 4. Critic step.
        q = self.critic(obs, action)
        critic_loss = 0.5 * (q - target_q).square().mean(1).sum()
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()

        # 5. Actor step against the updated critics, which are held fixed here. The
        # score term makes a Bingham's gradient unbiased (bpp.distributions.base).
        self.critic.requires_grad_(False)
        min_q_pi = self.critic(obs, action_pi).amin(0)
        self.critic.requires_grad_(True)
        actor_loss = score_corrected_mean(alpha * log_prob_pi - min_q_pi, score_pi)
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()

        # 6. Polyak update of the targets (at global steps 0, k, 2k, ...), as SB3's polyak_update.
        if self.n_updates % cfg.target_update_interval == 0:
            with torch.no_grad():
                for target, online in zip(
                    self.critic_target.parameters(), self.critic.parameters(), strict=True
                ):
                    target.mul_(1.0 - cfg.tau).add_(online, alpha=cfg.tau)
        self.n_updates += 1

        extra = policy_diagnostics(self.head, dist_pi)
        return torch.stack(
            [
                critic_loss.detach(),
                actor_loss.detach(),
                alpha[0],
                ent_coef_loss.detach(),
                -log_prob_pi.detach().mean(),
                q.detach().mean(),
                *(extra[k] for k in self.diagnostics),
            ]
        )

    # ---- checkpoints ----------------------------------------------------------
    def state_dict(self, include_replay: bool = True) -> dict[str, Any]:
        """Everything needed to resume: networks, optimizers, temperature, counters, replay.

        Network and optimizer tensors are on :attr:`device`; the replay rows are on the CPU.
        """
        state: dict[str, Any] = {
            "policy": self.policy.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "critic_opt": self.critic_opt.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "num_timesteps": self.num_timesteps,
            "n_updates": self.n_updates,
        }
        if self.alpha_opt is not None:
            state["alpha_opt"] = self.alpha_opt.state_dict()
        if include_replay:
            state["replay"] = self.replay.state_dict()
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output, saved on any device."""
        self.policy.load_state_dict(state["policy"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        # Optimizer.load_state_dict keeps the given tensors; copy them so that
        # the source of the state is never mutated by this learner's steps.
        self.critic_opt.load_state_dict(copy.deepcopy(state["critic_opt"]))
        self.actor_opt.load_state_dict(copy.deepcopy(state["actor_opt"]))
        if self.alpha_opt is not None:
            self.alpha_opt.load_state_dict(copy.deepcopy(state["alpha_opt"]))
        self.rate_limiter.load_state_dict(
            {"inserts": int(state["num_timesteps"]), "samples": int(state["n_updates"])}
        )
        if "replay" in state:
            self.replay.load_state_dict(state["replay"])
