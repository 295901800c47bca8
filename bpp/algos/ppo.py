"""Proximal Policy Optimisation, faithful to Stable-Baselines3's ``PPO``, with a pluggable head.

The learner-side object :class:`PPO` owns the policy (:class:`PPOPolicy`:
actor and critic, the module actors run), its Adam optimizer and the rollout
buffer. Actors collect ``n_steps`` steps per env with policy version ``v``
and send them as one time-major segment; the learner keeps only segments of
its current version (PPO is on-policy), computes GAE, and trains when
``n_steps * n_envs`` samples are in.

For each of ``n_epochs`` epochs, over random minibatches of the rollout:

- advantages normalised per minibatch: ``A <- (A - mean A) / (std A + 1e-8)``;
- ``r = exp(log pi(a|s) - log pi_old(a|s))``;
- ``L_clip = -mean(min(A r, A clip(r, 1 - eps, 1 + eps)))``;
- ``L_V = mean((R - V(s))^2)`` (optionally with SB3's value clipping);
- ``L_H = -mean(H[pi(.|s)])``;
- ``L = L_clip + ent_coef L_H + vf_coef L_V``; one Adam step after clipping
  the global gradient norm to ``max_grad_norm``.

With ``ent_coef = 0`` the entropy term is left out of ``L`` (its gradient
would be multiplied by zero) and the logged entropy is computed without
gradient.

Metrics are accumulated as tensors and read once per :meth:`PPO.train`, not
per minibatch as SB3 does.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor, nn

from bpp.algos.buffers import RolloutBuffer, as_float_tensor, compute_gae, require_keys
from bpp.algos.optim import subnormals_flushed
from bpp.distributions.base import ActionDistribution, PolicyHead
from bpp.distributions.diagnostics import update_drift
from bpp.networks import MLP, NetworkConfig, make_encoder


def _default_ppo_net() -> NetworkConfig:
    return NetworkConfig(hidden=(64, 64), activation="tanh")


class PPOConfig(BaseModel):
    """PPO hyperparameters; defaults are Stable-Baselines3's."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    learning_rate: float = Field(3e-4, gt=0, description="Adam learning rate.")
    adam_eps: float = Field(1e-5, gt=0, description="Adam epsilon (SB3's policies use 1e-5).")
    n_steps: int = Field(2048, ge=1, description="Steps per env per rollout.")
    batch_size: int = Field(64, ge=1, description="Minibatch size.")
    rollout_samples: int | None = Field(
        None,
        ge=1,
        description="Samples per rollout over all actors; None: n_steps * n_envs (SB3). bpp "
        "launch sets actors * n_steps * num_envs.",
    )
    max_policy_lag: int = Field(
        0,
        ge=0,
        description="Distributed PPO: train on segments up to this many versions old, with "
        "V-trace's truncated importance weights (0: synchronous; older data is dropped).",
    )
    n_epochs: int = Field(10, ge=1, description="Passes over each rollout.")
    gamma: float = Field(0.99, ge=0, le=1, description="Discount factor.")
    gae_lambda: float = Field(0.95, ge=0, le=1, description="GAE lambda.")
    clip_range: float = Field(0.2, gt=0, description="Policy ratio clip epsilon.")
    clip_range_vf: float | None = Field(
        None, gt=0, description="Clip value predictions to old +- this; None: no clipping."
    )
    normalize_advantage: bool = Field(True, description="Normalise advantages per minibatch.")
    ent_coef: float = Field(0.0, ge=0, description="Weight of the entropy bonus.")
    vf_coef: float = Field(0.5, ge=0, description="Weight of the value loss.")
    max_grad_norm: float = Field(0.5, gt=0, description="Global gradient-norm clip.")
    target_kl: float | None = Field(
        None, gt=0, description="Stop the epochs early once approx KL > 1.5 target_kl."
    )
    ortho_init: bool = Field(True, description="Orthogonal initialisation with SB3's gains.")
    log_std_init: float = Field(
        0.0, description="Initial value of the state-independent parameters (SB3's log_std)."
    )
    state_independent_z: bool = Field(
        False,
        description="Bingham heads: learn the three numbers that give z as state-independent "
        "constants (initial value log_std_init; 0 gives z = (-3, -2, -1)), as SB3 learns a "
        "Gaussian's log-std, instead of outputs of the policy network (the paper's).",
    )
    drift_samples: int = Field(
        512,
        ge=0,
        description="Rollout states (evenly spaced) on which each train() measures how far the "
        "update moved the policy: exact KL, a Bingham's frame part of it, the mode's turn "
        "(logged as update_*; no random numbers drawn). 0: not measured.",
    )
    net: NetworkConfig = Field(
        default_factory=_default_ppo_net,
        description="Architecture of the policy and value MLPs (SB3: 64x64 tanh, separate).",
    )


def orthogonal_init(module: nn.Module, gain: float) -> None:
    """SB3's ``init_weights``: orthogonal weights with ``gain``, zero biases, on every Linear."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight, gain=gain)
            nn.init.zeros_(m.bias)


class PPOPolicy(nn.Module):
    """Actor-critic: a shared encoder, then separate policy and value MLPs.

    The policy MLP outputs the head's state-dependent parameters; the indices
    ``state_independent`` of the head's parameter vector are instead one
    learnable vector shared by all states (SB3's ``log_std`` parameter: for a
    ``DiagGaussianHead(d)`` pass ``range(d, 2 d)``).

    Args:
        obs_shape: shape of one observation.
        head: the policy head.
        net: architecture of the encoder and both MLPs.
        state_independent: head-parameter indices that are learnable constants.
        ortho_init: SB3's init: gain sqrt(2) for the encoder and hidden layers,
            0.01 for the policy output, 1 for the value output.
        log_std_init: initial value of the state-independent parameters.
    """

    order: Tensor

    def __init__(
        self,
        obs_shape: Sequence[int],
        head: PolicyHead,
        net: NetworkConfig,
        state_independent: Sequence[int] = (),
        ortho_init: bool = True,
        log_std_init: float = 0.0,
    ) -> None:
        super().__init__()
        self.head = head
        indep = sorted(int(i) for i in state_independent)
        if len(set(indep)) != len(indep) or any(not 0 <= i < head.n_params for i in indep):
            raise ValueError(
                f"state_independent must be distinct indices in [0, {head.n_params}), got {indep}"
            )
        dep = [i for i in range(head.n_params) if i not in set(indep)]
        if not dep:
            raise ValueError("at least one head parameter must depend on the state")
        # params = cat([net outputs, constants])[:, order] puts each where the head wants it.
        order = torch.argsort(torch.tensor(dep + indep))
        self.register_buffer("order", order, persistent=False)
        self.permute = bool((order != torch.arange(head.n_params)).any())
        self.encoder = make_encoder(net, obs_shape)
        features = self.encoder.features_dim
        self.pi = MLP(features, len(dep), net.hidden, net.activation)
        self.vf = MLP(features, 1, net.hidden, net.activation)
        self.constants = (
            nn.Parameter(torch.full((len(indep),), float(log_std_init))) if indep else None
        )
        if ortho_init:
            orthogonal_init(self.encoder, math.sqrt(2))
            orthogonal_init(self.pi, math.sqrt(2))
            orthogonal_init(self.vf, math.sqrt(2))
            orthogonal_init(self.pi[-1], 0.01)
            orthogonal_init(self.vf[-1], 1.0)

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """``(head params (B, n_params), value (B,))``."""
        features = self.encoder(obs)
        out = self.pi(features)
        if self.constants is not None:
            out = torch.cat([out, self.constants.expand(out.shape[0], -1)], dim=-1)
            if self.permute:
                out = out.index_select(-1, self.order)
        return out, self.vf(features).squeeze(-1)

    def distribution(self, obs: Tensor) -> ActionDistribution:
        return self.head.distribution(self(obs)[0])

    @torch.no_grad()
    def value(self, obs: Tensor) -> Tensor:
        """``V(s)``, shape ``(B,)``."""
        return self.vf(self.encoder(obs)).squeeze(-1)

    @torch.no_grad()
    def act(self, obs: Tensor, deterministic: bool = False) -> Tensor:
        """Actions ``(B, action_dim)``: the mode if ``deterministic``, else a sample."""
        dist = self.distribution(obs)
        return dist.mode if deterministic else dist.sample()

    @torch.no_grad()
    def act_with_info(self, obs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """What an actor stores: ``(action (B, a), log_prob (B,), value (B,))``.

        The action is unclipped; the environment side clips it to its bounds.
        """
        params, value = self(obs)
        dist = self.head.distribution(params)
        action = dist.sample()
        return action, dist.log_prob(action), value


def _drift_summary(drift: Mapping[str, Tensor]) -> dict[str, float]:
    """The logged numbers of an update's :func:`update_drift` rows."""
    out: dict[str, float] = {}
    if "kl" in drift:
        out["update_kl_mean"] = float(drift["kl"].mean())
        out["update_kl_max"] = float(drift["kl"].max())
    if "kl_frame" in drift:
        out["update_kl_frame_mean"] = float(drift["kl_frame"].mean())
    if "mode_turn_deg" in drift:
        turn = drift["mode_turn_deg"].float()
        out["update_mode_turn_deg_median"] = float(turn.median())
        out["update_mode_turn_deg_p90"] = float(torch.quantile(turn, 0.9))
    return out


class PPO:
    """The PPO learner.

    Args:
        obs_shape: shape of one observation.
        head: the policy head.
        config: hyperparameters.
        n_envs: environments across all actors; a rollout is ``n_steps * n_envs`` samples.
        state_independent: see :class:`PPOPolicy`.
        seed: seed of the minibatch shuffler. Parameter initialisation and
            sampling use torch's global generator, which the caller seeds.
        device: where the policy, its optimizer state and the rollout live.

    Usage: actors act with ``policy.act_with_info`` and send segments tagged
    with :attr:`version`; :meth:`add` them; when :attr:`ready`, :meth:`train`
    (which bumps :attr:`version`) and publish the new weights.
    """

    #: Array fields of a segment (plus the int ``policy_version``); other keys are ignored.
    SEGMENT_KEYS = (
        "obs",
        "action",
        "reward",
        "next_obs",
        "terminated",
        "truncated",
        "log_prob",
        "value",
    )
    METRICS = (
        "policy_loss",
        "value_loss",
        "entropy_loss",
        "approx_kl",
        "clip_fraction",
        "loss",
        "entropy",
    )

    def __init__(
        self,
        obs_shape: Sequence[int],
        head: PolicyHead,
        config: PPOConfig | None = None,
        n_envs: int = 1,
        state_independent: Sequence[int] = (),
        seed: int = 0,
        device: torch.device | str = "cpu",
    ) -> None:
        cfg = config or PPOConfig()
        if n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs}")
        self.config = cfg
        self.device = torch.device(device)
        self.obs_shape = tuple(obs_shape)
        self.head = head
        self.policy = PPOPolicy(
            self.obs_shape, head, cfg.net, state_independent, cfg.ortho_init, cfg.log_std_init
        ).to(self.device)
        self.params = list(self.policy.parameters())
        self.optimizer = torch.optim.Adam(
            self.params, lr=cfg.learning_rate, eps=cfg.adam_eps, fused=True
        )
        self.rollout = RolloutBuffer(
            cfg.rollout_samples or cfg.n_steps * n_envs,
            self.obs_shape,
            head.action_dim,
            self.device,
        )
        self.generator = torch.Generator().manual_seed(seed)
        self.version = 0  # policy version; bumped by every train()
        self.n_updates = 0  # epochs run (SB3's counter)
        self.num_timesteps = 0  # samples accepted
        self.stale_dropped = 0  # samples refused for an old policy version
        self.lagged_samples = 0  # samples kept from older versions (max_policy_lag > 0)
        self.overflow_dropped = 0  # samples beyond a full rollout

    # ---- data ---------------------------------------------------------------
    @property
    def ready(self) -> bool:
        """True when a full rollout is in and :meth:`train` may run."""
        return self.rollout.full

    def add(self, batch: Mapping[str, Any]) -> int:
        """Add one time-major segment; returns the number of samples kept.

        Fields, ``T`` steps by ``E`` envs: ``obs (T, E, *obs_shape)``, ``action
        (T, E, a)``, ``reward``, ``terminated``, ``truncated``, ``log_prob``,
        ``value`` (all ``(T, E)``), ``next_obs (T, E, *obs_shape)`` (after each
        step: the real last observation where an episode ended) and the int
        ``policy_version``. GAE runs within the segment and bootstraps from
        ``V(s'_{T-1})`` at its end, so a segment of ``n_steps`` steps gives
        exactly SB3's advantages.

        A segment ``lag = version - policy_version`` versions old is dropped
        (0 returned, counted in :attr:`stale_dropped`) unless ``0 <= lag <=
        max_policy_lag``. A kept older segment is corrected V-trace style
        (:func:`compute_gae` with ``rho``): the values are the current
        critic's, the importance weights compare the current policy with the
        one that acted, and the PPO ratio is taken against the acting
        policy's ``log_prob``, as the segment carries it.
        """
        require_keys(batch, (*self.SEGMENT_KEYS, "policy_version"))
        lag = self.version - int(batch["policy_version"])
        if not 0 <= lag <= self.config.max_policy_lag:
            n = int(as_float_tensor(batch["reward"], "reward").numel())
            self.stale_dropped += n
            return 0
        f = {k: as_float_tensor(batch[k], k).to(self.device) for k in self.SEGMENT_KEYS}
        if f["reward"].dim() != 2:
            raise ValueError(f"reward must be (T, E), got shape {tuple(f['reward'].shape)}")
        T, E = f["reward"].shape
        expect = {
            "obs": (T, E, *self.obs_shape),
            "next_obs": (T, E, *self.obs_shape),
            "action": (T, E, self.head.action_dim),
            "terminated": (T, E),
            "truncated": (T, E),
            "log_prob": (T, E),
            "value": (T, E),
        }
        for k, shape in expect.items():
            if tuple(f[k].shape) != shape:
                raise ValueError(f"field {k!r} has shape {tuple(f[k].shape)}, expected {shape}")

        obs = f["obs"].reshape(T * E, *self.obs_shape)
        next_values = self.policy.value(f["next_obs"].reshape(T * E, *self.obs_shape)).view(T, E)
        values, rho = f["value"], None
        if lag > 0:
            with torch.no_grad():
                values = self.policy.value(obs).view(T, E)
                log_prob = self.policy.distribution(obs).log_prob(f["action"].reshape(T * E, -1))
                rho = (log_prob.view(T, E) - f["log_prob"]).exp().clamp(max=1.0)
            self.lagged_samples += T * E
        cfg = self.config
        advantages, returns = compute_gae(
            f["reward"], values, next_values, f["terminated"], f["truncated"],
            cfg.gamma, cfg.gae_lambda, rho,
        )  # fmt: skip
        kept = self.rollout.add(
            obs,
            f["action"].reshape(T * E, -1),
            f["log_prob"].reshape(-1),
            values.reshape(-1),
            advantages.reshape(-1),
            returns.reshape(-1),
        )
        self.num_timesteps += kept
        self.overflow_dropped += T * E - kept
        return kept

    # ---- learning -----------------------------------------------------------
    def train(self) -> dict[str, float]:
        """``n_epochs`` passes over the full rollout; then empties it and bumps :attr:`version`.

        Returns the :attr:`METRICS` averaged over minibatches (``loss`` is the
        last minibatch's, as SB3 logs it) plus ``explained_variance``, and with
        ``drift_samples`` the update's drift on that many of the rollout's states
        (:func:`~bpp.distributions.diagnostics.update_drift`): ``update_kl_mean``
        and ``update_kl_max`` (exact KL from the old policy to the new),
        ``update_kl_frame_mean`` (a Bingham's frame part), ``update_mode_turn_deg_median``
        and ``update_mode_turn_deg_p90``, where the head has them.
        """
        if not self.rollout.full:
            raise ValueError(
                f"rollout holds {len(self.rollout)} of {self.rollout.capacity} samples; "
                "train() needs a full one"
            )
        probe, before = self._drift_probe()
        with subnormals_flushed():  # see bpp.algos.optim: Adam's moments go subnormal
            rows, stop = self._epochs()
        values, returns = self.rollout.value, self.rollout.ret
        explained = 1.0 - float(torch.var(returns - values, correction=0)) / max(
            float(torch.var(returns, correction=0)), 1e-12
        )
        self.rollout.reset()
        self.version += 1
        out = {"explained_variance": explained, "stopped_early": float(stop)}
        if probe is not None and before is not None:
            with torch.no_grad():
                drift = update_drift(self.head, before, self.policy.distribution(probe))
            out.update(_drift_summary(drift))
        if rows:
            table = torch.stack(rows)
            means = table.mean(0).tolist()
            out.update(zip(self.METRICS, means, strict=True))
            out["loss"] = float(table[-1, self.METRICS.index("loss")])
        return out

    def _drift_probe(self) -> tuple[Tensor | None, ActionDistribution | None]:
        """``drift_samples`` evenly spaced rollout observations and the policy there now."""
        n = min(self.config.drift_samples, len(self.rollout))
        if n == 0:
            return None, None
        index = torch.linspace(0, len(self.rollout) - 1, n, device=self.device).long()
        obs = self.rollout.obs[index]
        with torch.no_grad():
            return obs, self.policy.distribution(obs)

    def _epochs(self) -> tuple[list[Tensor], bool]:
        """The epochs of :meth:`train`: per-minibatch metrics, and whether the KL stopped them."""
        cfg = self.config
        rows: list[Tensor] = []
        kl_index = self.METRICS.index("approx_kl")
        for _ in range(cfg.n_epochs):
            for mb in self.rollout.minibatches(cfg.batch_size, self.generator):
                loss, metrics = self._loss(mb)
                # SB3 checks the KL before the step and drops the minibatch.
                if cfg.target_kl is not None and float(metrics[kl_index]) > 1.5 * cfg.target_kl:
                    self.n_updates += 1
                    return rows, True
                self._step(loss)
                rows.append(metrics)
            self.n_updates += 1
        return rows, False

    def _loss(self, mb: Mapping[str, Tensor]) -> tuple[Tensor, Tensor]:
        """``(loss, metrics (len(METRICS),))`` on one minibatch."""
        cfg = self.config
        params, value = self.policy(mb["obs"])
        dist = self.head.distribution(params)
        log_prob = dist.log_prob(mb["action"])
        advantages = mb["advantage"]
        if cfg.normalize_advantage and advantages.numel() > 1:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)

        log_ratio = log_prob - mb["log_prob"]
        ratio = log_ratio.exp()
        clipped = ratio.clamp(1.0 - cfg.clip_range, 1.0 + cfg.clip_range)
        policy_loss = -torch.minimum(advantages * ratio, advantages * clipped).mean()

        if cfg.clip_range_vf is not None:
            old = mb["value"]
            value = old + (value - old).clamp(-cfg.clip_range_vf, cfg.clip_range_vf)
        value_loss = (mb["return"] - value).square().mean()
        if cfg.ent_coef > 0:
            entropy_loss = -dist.entropy().mean()
            loss = policy_loss + cfg.ent_coef * entropy_loss + cfg.vf_coef * value_loss
        else:
            # Logged only: a zero-weighted term would still run the entropy's
            # backward (for the Bingham, second derivatives of log N).
            with torch.no_grad():
                entropy_loss = -dist.entropy().mean()
            loss = policy_loss + cfg.vf_coef * value_loss

        with torch.no_grad():
            approx_kl = ((ratio - 1.0) - log_ratio).mean()
            clip_fraction = ((ratio - 1.0).abs() > cfg.clip_range).float().mean()
            metrics = torch.stack(
                [
                    policy_loss,
                    value_loss,
                    entropy_loss,
                    approx_kl,
                    clip_fraction,
                    loss,
                    -entropy_loss,
                ]
            )
        return loss, metrics

    def _step(self, loss: Tensor) -> None:
        """One Adam step on ``loss`` after clipping the global gradient norm."""
        self.optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.params, self.config.max_grad_norm, foreach=True)
        self.optimizer.step()

    # ---- checkpoints ----------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Policy, optimizer, shuffler state and counters (the rollout is not kept:
        after a restart the actors collect a fresh one for the restored version)."""
        return {
            "policy": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "version": self.version,
            "n_updates": self.n_updates,
            "num_timesteps": self.num_timesteps,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        # Optimizer.load_state_dict keeps the given tensors: copy them (see SAC).
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
        self.generator.set_state(state["generator"])
        self.version = int(state["version"])
        self.n_updates = int(state["n_updates"])
        self.num_timesteps = int(state["num_timesteps"])
        self.rollout.reset()
