"""Soft Actor-Critic, faithful to Stable-Baselines3's ``SAC``, with a pluggable policy head.

The learner-side object :class:`SAC` owns the replay buffer, the actor
(:class:`SACPolicy`, the module actors run), ``n_critics`` Q-networks with
their Polyak-averaged targets, and the entropy temperature ``alpha``.

One gradient step on a batch ``(s, a, r, s', d)`` (``d`` = terminated), in
SB3's order:

1. ``a~, log pi(a~|s)`` from the current actor (reparameterised).
2. Temperature (``ent_coef='auto'``): ``alpha = exp(log_alpha)`` is read
   *before* its update; ``L(log_alpha) = -mean(log_alpha * (log pi + H_target))``.
3. Target, without gradient:
   ``y = r + gamma (1 - d) [min_i Q'_i(s', a') - alpha log pi(a'|s')]``, ``a' ~ pi(.|s')``.
4. Critic: ``L_Q = 1/2 sum_i mean_B (Q_i(s, a) - y)^2``, one Adam step.
5. Actor, with the *updated* critics: ``L_pi = mean(alpha log pi(a~|s) - min_i Q_i(s, a~))``.
6. Polyak: ``theta' <- (1 - tau) theta' + tau theta`` every ``target_update_interval`` steps.

The maths is SB3's; the speed comes from evaluating the critics as one
batched ensemble, whose squared-error loss with its gradients and whose
minimum with its action gradient run on a C++ kernel that keeps a block of
rows in cache from the forward to the backward pass
(:meth:`EnsembleCritic.mse_backward`, :meth:`EnsembleCritic.min_q`),
gradients of the actor loss taken only with respect to the actor (SB3 also
computes unused critic gradients there), fused Adam, the temperature's Adam
step fused into the actor's (it is the same Adam; step 2 only needs the
pre-update value), Adam called through its functional form
(:func:`adam_step`), an in-place ``_foreach_lerp_`` for the Polyak update,
and subnormals flushed to zero while training (:mod:`bpp.algos.optim`:
Adam's moments of dead units otherwise slow a long run down).

Measured with ``benchmarks/learner_speed.py`` (one thread, 256x256, batch
256, each trial in a fresh process, shared 2-core development VM):
1.48-1.65x SB3's updates/s timed from update 20, 1.71-1.72x from update 1000.
The 15 products of 256x256 matrices an update needs (SB3: 18) alone would
run at 3.0-3.5x SB3's rate. The rest is elementwise work and per-operation
overhead, spread over the whole update: with the actor's sampling, head and
backward cut to their products (the benchmark's products-only actor), the
update still ran at only 1.88-1.94x. ``torch.compile`` of the losses, or of the
actor's sampling, measured no gain over this path here.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator
from torch import Tensor, nn

from bpp.algos.buffers import ReplayBuffer
from bpp.algos.optim import adam_step, make_adam, subnormals_flushed
from bpp.distributions.base import ActionDistribution, PolicyHead, score_corrected_mean
from bpp.networks import MLP, EnsembleMLP, NetworkConfig, make_encoder, set_grads


class SACConfig(BaseModel):
    """SAC hyperparameters; defaults are Stable-Baselines3's."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    learning_rate: float = Field(
        3e-4, gt=0, description="Adam learning rate (actor, critics, alpha)."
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
        description="Env steps before training starts; actors should act uniformly at random "
        "until then (SB3).",
    )
    train_freq: int = Field(1, ge=1, description="Train every this many env steps.")
    gradient_steps: int = Field(1, ge=1, description="Gradient steps per training round.")
    target_update_interval: int = Field(
        1, ge=1, description="Polyak-update the targets every this many gradient steps."
    )
    n_critics: int = Field(2, ge=1, description="Number of Q-networks (the min is taken).")
    ent_coef: str | float = Field(
        "auto",
        description="Entropy temperature: a float > 0 (fixed), 'auto' (learned, initial 1.0) "
        "or 'auto_<init>' such as 'auto_0.1' (learned, initial <init>).",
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

    With the flatten encoder all critics share one batched :class:`EnsembleMLP`
    over ``[s, a]``; with a learned encoder each critic has its own encoder
    (SB3's ``share_features_extractor=False``) and the MLPs stay batched.
    """

    def __init__(
        self, obs_shape: Sequence[int], action_dim: int, n_critics: int, net: NetworkConfig
    ) -> None:
        super().__init__()
        self.n_critics = n_critics
        self.encoders = nn.ModuleList(make_encoder(net, obs_shape) for _ in range(n_critics))
        self.shared_input = net.encoder == "flatten"
        features = self.encoders[0].features_dim
        self.q = EnsembleMLP(n_critics, features + action_dim, 1, net.hidden, net.activation)

    def features(self, obs: Tensor) -> Tensor:
        """Encoded observations: ``(B, f)`` shared by the critics, or ``(n, B, f)``."""
        if self.shared_input:
            return self.encoders[0](obs)
        return torch.stack([enc(obs) for enc in self.encoders])

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        feats = self.features(obs)
        if not self.shared_input:
            action = action.expand(self.n_critics, -1, -1)
        return self.q(torch.cat([feats, action], dim=-1)).squeeze(-1)

    def mse_backward(
        self, obs: Tensor, action: Tensor, target: Tensor, scale: float
    ) -> tuple[Tensor, Tensor]:
        """``L = scale * sum_{i,b} (Q_i(s_b, a_b) - y_b)^2``, with ``dL/dtheta`` into ``.grad``.

        Returns ``(L, Q)`` detached, shapes ``()`` and ``(n, B)``. With shared
        inputs this is :meth:`EnsembleMLP.mse_backward` (the fused kernel);
        learned encoders take autograd through them.
        """
        if self.shared_input:
            x = torch.cat([self.encoders[0](obs), action], dim=-1)
            return self.q.mse_backward(x, target, scale)
        with torch.enable_grad():
            q = self(obs, action)
            loss = scale * (q - target).square().sum()
        set_grads(loss, list(self.parameters()))
        return loss.detach(), q.detach()

    def min_q(self, obs: Tensor, action: Tensor) -> Tensor:
        """``min_i Q_i(s, a)``, shape ``(B,)``, differentiable in ``action`` only."""
        with torch.no_grad():
            feats = self.features(obs)
        return self.q.min_output(feats, action)


class SAC:
    """The SAC learner.

    Args:
        obs_shape: shape of one observation.
        head: the policy head (Gaussian, Bingham, pose...).
        config: hyperparameters.
        seed: seed of the replay sampler. Parameter initialisation and the
            heads' sampling noise use torch's global generator, which the
            caller seeds.

    Usage: :meth:`add` transition batches, then :meth:`train` whenever
    :attr:`updates_due` > 0 (SB3's schedule), or at any rate you choose.
    """

    METRICS = ("critic_loss", "actor_loss", "ent_coef", "ent_coef_loss", "entropy", "q_mean")

    def __init__(
        self,
        obs_shape: Sequence[int],
        head: PolicyHead,
        config: SACConfig | None = None,
        seed: int = 0,
    ) -> None:
        cfg = config or SACConfig()
        self.config = cfg
        self.obs_shape = tuple(obs_shape)
        self.head = head
        self.policy = SACPolicy(self.obs_shape, head, cfg.net)
        self.critic = EnsembleCritic(self.obs_shape, head.action_dim, cfg.n_critics, cfg.net)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.replay = ReplayBuffer(
            cfg.buffer_size, self.obs_shape, head.action_dim, cfg.max_buffer_bytes, seed
        )

        alpha0, self.learn_alpha = init_ent_coef(cfg.ent_coef)
        self.log_alpha = torch.tensor([math.log(alpha0)], requires_grad=self.learn_alpha)
        self.target_entropy = (
            float(cfg.target_entropy)
            if cfg.target_entropy is not None
            else float(head.default_target_entropy())
        )

        self.actor_params = list(self.policy.parameters())
        self.critic_params = list(self.critic.parameters())
        self.target_params = list(self.critic_target.parameters())
        self.critic_opt = make_adam(self.critic_params, cfg.learning_rate)
        # log_alpha's Adam shares the actor's optimizer: same hyperparameters,
        # and the update order of SB3 only needs alpha's pre-update value.
        extra = [self.log_alpha] if self.learn_alpha else []
        self.actor_opt = make_adam(self.actor_params + extra, cfg.learning_rate)

        self.num_timesteps = 0  # transitions added
        self.n_updates = 0  # gradient steps taken

    # ---- data ---------------------------------------------------------------
    def add(self, batch: Mapping[str, Any]) -> int:
        """Store a transition batch (see :meth:`ReplayBuffer.add`); returns its size."""
        n = self.replay.add(batch)
        self.num_timesteps += n
        return n

    @property
    def updates_due(self) -> int:
        """Gradient steps SB3 would have taken by now, minus those taken.

        SB3 trains ``gradient_steps`` times at every multiple of ``train_freq``
        env steps beyond ``learning_starts``.
        """
        cfg = self.config
        rounds = max(
            0, self.num_timesteps // cfg.train_freq - cfg.learning_starts // cfg.train_freq
        )
        return max(0, rounds * cfg.gradient_steps - self.n_updates)

    # ---- learning -----------------------------------------------------------
    def train(self, gradient_steps: int | None = None) -> dict[str, float]:
        """Take ``gradient_steps`` (default: the config's) steps on replay samples.

        Returns the metrics of :attr:`METRICS`, averaged over the steps.
        """
        steps = self.config.gradient_steps if gradient_steps is None else gradient_steps
        if steps < 1:
            raise ValueError(f"gradient_steps must be >= 1, got {steps}")
        with subnormals_flushed():  # see bpp.algos.optim: Adam's moments go subnormal
            rows = [self.update(self.replay.sample(self.config.batch_size)) for _ in range(steps)]
        means = torch.stack(rows).mean(0).tolist()
        return dict(zip(self.METRICS, means, strict=True))

    @property
    def alpha(self) -> Tensor:
        """The current temperature ``exp(log_alpha)``, detached, shape ``(1,)``."""
        return self.log_alpha.detach().exp()

    def update(self, batch: Mapping[str, Tensor]) -> Tensor:
        """One SAC gradient step on ``batch``; returns the :attr:`METRICS` as a ``(6,)`` tensor."""
        cfg = self.config
        obs, action = batch["obs"], batch["action"]
        reward, next_obs, terminated = batch["reward"], batch["next_obs"], batch["terminated"]

        # 1. Reparameterised action of the current actor, with its score (zero
        # for Gaussians; a Bingham's acceptance-rejection correction).
        dist_pi = self.policy.distribution(obs)
        action_pi, log_prob_pi, score_pi = dist_pi.rsample_with_log_prob_and_score()

        # 2. Temperature, read before its own update.
        alpha = self.alpha
        log_prob_detached = log_prob_pi.detach()
        ent_coef_loss = -(self.log_alpha.detach() * (log_prob_detached + self.target_entropy))
        ent_coef_loss = ent_coef_loss.mean()

        # 3. Soft TD target.
        with torch.no_grad():
            next_action, next_log_prob = self.policy.distribution(next_obs).rsample_with_log_prob()
            next_q = self.critic_target(next_obs, next_action).amin(0)
            soft_next = next_q - alpha * next_log_prob
            target_q = torch.addcmul(reward, 1.0 - terminated, soft_next, value=cfg.gamma)

        # 4. Critic step: 0.5 * sum_i mse(Q_i, y) = (0.5 / B) * sum over (i, b).
        critic_loss, q = self.critic.mse_backward(obs, action, target_q, 0.5 / obs.shape[0])
        adam_step(self.critic_opt)

        # 5. Actor step against the updated critics; gradients for the actor only.
        q_pi = self.critic.min_q(obs, action_pi)
        actor_loss = score_corrected_mean(alpha * log_prob_pi - q_pi, score_pi)
        set_grads(actor_loss, self.actor_params)
        if self.learn_alpha:
            # d/dlog_alpha of -mean(log_alpha * (log pi + H_target)).
            self.log_alpha.grad = -(log_prob_detached + self.target_entropy).mean().reshape(1)
        adam_step(self.actor_opt)

        # 6. Polyak update of the targets (at global steps 0, k, 2k, ...).
        if self.n_updates % cfg.target_update_interval == 0:
            torch._foreach_lerp_(self.target_params, self.critic_params, cfg.tau)
        self.n_updates += 1

        return torch.stack(
            [
                critic_loss,
                actor_loss.detach(),
                alpha[0],
                ent_coef_loss,
                -log_prob_detached.mean(),
                q.mean(),
            ]
        )

    # ---- checkpoints ----------------------------------------------------------
    def state_dict(self, include_replay: bool = True) -> dict[str, Any]:
        """Everything needed to resume: networks, optimizers, temperature, counters, replay."""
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
        if include_replay:
            state["replay"] = self.replay.state_dict()
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        # Optimizer.load_state_dict keeps the given tensors; copy them so that
        # the source of the state is never mutated by this learner's steps.
        self.critic_opt.load_state_dict(copy.deepcopy(state["critic_opt"]))
        self.actor_opt.load_state_dict(copy.deepcopy(state["actor_opt"]))
        self.num_timesteps = int(state["num_timesteps"])
        self.n_updates = int(state["n_updates"])
        if "replay" in state:
            self.replay.load_state_dict(state["replay"])
