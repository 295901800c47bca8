"""The Learner: ingests transition batches, trains SAC or PPO, and publishes versioned weights.

The learner owns the algorithm state (:class:`bpp.algos.SAC` or
:class:`bpp.algos.PPO`). It does not know where batches come from.

**Schedules.** SAC: every transition counts towards SB3's schedule
(``learning_starts``, ``train_freq``, ``gradient_steps``), and
:meth:`Learner.train_step` takes all the gradient steps that are due
(:attr:`bpp.algos.SAC.updates_due`, the ``owed`` of :attr:`Learner.rate_limiter`).
PPO: a rollout is ``n_steps`` steps of each of ``n_envs`` envs;
:meth:`Learner.train_step` trains once it is full.

**Stale PPO data.** PPO is on-policy: a batch more than ``ppo.max_policy_lag``
versions behind the learner (by default, any batch not of its current
version) is *dropped*, counted in the ``stale_dropped`` metric, and never
trained on; the actor that sent it catches up when it next loads weights.
Kept older batches are corrected V-trace style (:meth:`bpp.algos.PPO.add`;
``lagged_samples``). Samples beyond a full rollout are dropped likewise
(``overflow_dropped``).

**Versions.** The weights version is the number of policy updates: SAC's
gradient steps, or PPO's rollouts trained on. Version 0 is the initial policy.

**Non-finite updates.** Before each training round the networks' and
optimizers' state is copied (one fused copy into buffers kept between
rounds); after it, the round's
losses and the new parameters (policy, critics, SAC's temperature) must be
finite. If any is not, or the round raised a RuntimeError or ValueError (a
step that made the networks NaN fails the next step's sampling), the networks
and optimizers are restored from the copy, the round is counted
(:attr:`Learner.non_finite_updates`) and logged, and ``train_step`` returns
None: the weights a caller then publishes or checkpoints are those of before
the round. The round's counters stand (SAC's gradient steps, PPO's version
and its spent rollout), so the schedules move on and synchronous PPO actors
get a new version to collect with; its weights equal the last good ones.
After :data:`MAX_FAILED_ROUNDS_IN_A_ROW` rounds rolled back in a row the
learner raises: then it is not a few bad transitions.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from bpp.algos import PPO, SAC, PPOPolicy, RateLimiter, SACPolicy
from services.config import ConfigError, RunConfig
from services.messages import TransitionBatch, Weights, to_flat
from services.policy import build_head, ppo_state_independent

__all__ = [
    "MAX_FAILED_ROUNDS_IN_A_ROW",
    "NON_FINITE_UPDATE",
    "RECENT_EPISODES",
    "Learner",
    "resolve_device",
]

_log = logging.getLogger(__name__)

#: Finished episodes averaged in the ``episode_return_mean`` metric (as SB3's ep_rew_mean).
RECENT_EPISODES = 100
#: The rejection reason of a rolled-back update (``rejected/non_finite_update``).
NON_FINITE_UPDATE = "non_finite_update"
#: Rounds rolled back in a row after which the learner gives up (something other than a few
#: bad transitions is wrong: a bug, or a buffer full of poison).
MAX_FAILED_ROUNDS_IN_A_ROW = 100


def resolve_device(name: str) -> torch.device:
    """``learner.device``: 'auto' is CUDA where torch sees a GPU, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("learner.device is 'cuda' but torch sees no CUDA GPU")
    return torch.device(name)


class Learner:
    """SAC or PPO behind ``ingest`` / ``train_step`` / ``weights``.

    Args:
        config: the run config (``algo`` picks SAC or PPO).
        obs_shape: shape of one observation, as actors send it.
        action_space: the env's action space (sizes and bounds of the head).
        n_envs: envs per actor: SAC's ``train_freq`` counts vector steps of one actor;
            PPO's rollout is ``n_steps * n_envs`` samples.

    Network parameters are drawn from torch's global generator, which the
    caller seeds; the replay sampler and PPO's shuffler are seeded with
    ``config.seed``.
    """

    def __init__(
        self,
        config: RunConfig,
        obs_shape: Sequence[int],
        action_space: gym.spaces.Box,
        n_envs: int = 1,
    ) -> None:
        self.config = config
        self.obs_shape = tuple(int(s) for s in obs_shape)
        head = build_head(config.head, action_space)
        self.algo: SAC | PPO
        self.device = resolve_device(config.learner.device)
        if config.algo == "sac":
            self.algo = SAC(
                self.obs_shape, head, config.sac, n_envs=n_envs, seed=config.seed,
                device=self.device, error_buffer=config.learner.max_backlog,
            )  # fmt: skip
        else:
            self.algo = PPO(
                self.obs_shape,
                head,
                config.ppo,
                n_envs=n_envs,
                state_independent=ppo_state_independent(head, config.ppo.state_independent_z),
                seed=config.seed,
                device=self.device,
            )
        self.transitions_received = 0
        self.recent_returns: deque[float] = deque(maxlen=RECENT_EPISODES)
        self.episodes = 0
        self.last_train: dict[str, float] = {}
        self.non_finite_updates = 0
        self._failed_in_a_row = 0
        self._saved: list[torch.Tensor] = []  # the state before a round (see train_step)
        # (optimizer states, the tensors a round changes, the parameters by name)
        self._tensors: tuple[int, list[torch.Tensor], list[tuple[str, torch.Tensor]]] | None
        self._tensors = None
        self._weights: Weights | None = None

    # ---- what a learner service asks (it never looks at the algorithm) --------------
    @property
    def policy(self) -> SACPolicy | PPOPolicy:
        """The policy module (on :attr:`device`) whose weights :meth:`weights` holds."""
        return self.algo.policy

    @property
    def steps(self) -> int:
        """Env steps consumed: transitions kept for training (PPO's stale and overflow
        samples, received but dropped, do not count; :attr:`transitions_received` has all)."""
        return self.algo.num_timesteps

    @property
    def n_updates(self) -> int:
        """Gradient steps taken so far (SAC's updates, PPO's minibatch steps)."""
        return self.algo.n_updates

    @property
    def on_policy(self) -> bool:
        """Whether batches must carry the behaviour policy's ``log_prob`` and ``value``."""
        return isinstance(self.algo, PPO)

    def accepts_data(self) -> bool:
        """Whether to take another batch now: SAC while its rate limiter lets it
        (``can_insert``), PPO until its rollout is full."""
        if isinstance(self.algo, SAC):
            return self.algo.rate_limiter.can_insert()
        return not self.algo.ready

    def owed_updates(self) -> int:
        """SAC: gradient steps the rate limiter calls for and not taken yet (``owed``);
        PPO: 0 (it trains on full rollouts)."""
        return self.algo.updates_due if isinstance(self.algo, SAC) else 0

    @property
    def rate_limiter(self) -> RateLimiter | None:
        """SAC's rate limiter (its error buffer is ``learner.max_backlog``); None for PPO,
        which trains on full rollouts instead."""
        return self.algo.rate_limiter if isinstance(self.algo, SAC) else None

    @property
    def version(self) -> int:
        """Current weights version (see the module docstring)."""
        return self.algo.n_updates if isinstance(self.algo, SAC) else self.algo.version

    # ---- data ---------------------------------------------------------------
    def ingest(self, batch: TransitionBatch) -> int:
        """Take one batch; returns how many transitions were kept.

        Raises ValueError if its observations are not of ``obs_shape``. Episode
        stats are counted even when PPO drops the transitions as stale.
        """
        if tuple(batch.obs.shape[2:]) != self.obs_shape:
            raise ValueError(
                f"batch from {batch.actor_id} has observations of shape {batch.obs.shape[2:]},"
                f" the learner expects {self.obs_shape}"
            )
        if isinstance(self.algo, PPO) and batch.log_prob is None:
            raise ValueError(
                f"PPO needs log_prob and value; batch from {batch.actor_id} lacks them"
            )
        # Checked first: a refused batch changes no state at all.
        if isinstance(self.algo, SAC):
            kept = self.algo.add(batch.as_flat())
        else:
            kept = self.algo.add(batch.as_time_major())
        self.transitions_received += batch.size
        self.recent_returns.extend(batch.episode_return.tolist())
        self.episodes += int(batch.episode_return.shape[0])
        return kept

    # ---- learning -----------------------------------------------------------
    def train_step(self, max_updates: int | None = None) -> dict[str, float] | None:
        """Train if anything is due; returns that round's metrics, or None if nothing ran
        or the round was rolled back as non-finite (see the module docstring).

        SAC takes every due gradient step (at most ``max_updates``); PPO trains
        on its rollout once it is full.
        """
        algo = self.algo
        if isinstance(algo, SAC):
            due = algo.updates_due
            if max_updates is not None:
                due = min(due, max_updates)
            if due == 0:
                return None
        elif not algo.ready:
            return None
        saved = self._networks()
        start = algo.n_updates
        try:
            metrics = algo.train(due) if isinstance(algo, SAC) else algo.train()
        except (RuntimeError, ValueError) as err:
            # A step that made the networks NaN fails the next one's sampling (the Bingham
            # sampler finds no acceptable proposal): a non-finite round as well.
            self._failed_round(saved, f"the round raised {type(err).__name__}: {err}", err)
            if isinstance(algo, SAC):  # the round's updates are spent, as on success
                algo.n_updates = start + due
            else:  # as PPO.train ends: the rollout is spent, a new version follows
                algo.rollout.reset()
                algo.version += 1
            return None
        bad = self._non_finite(metrics)
        if bad is not None:
            self._failed_round(saved, f"{bad} is not finite", None)
            return None
        self._failed_in_a_row = 0
        self.last_train = metrics
        return metrics

    def _failed_round(
        self, saved: tuple[list[torch.Tensor], int], why: str, err: BaseException | None
    ) -> None:
        self._roll_back(saved)
        self._failed_in_a_row += 1
        _log.error(
            "update to version %d rolled back: %s (%d rolled back so far, %d in a row)",
            self.version, why, self.non_finite_updates, self._failed_in_a_row,
        )  # fmt: skip
        if self._failed_in_a_row >= MAX_FAILED_ROUNDS_IN_A_ROW:
            raise RuntimeError(
                f"{self._failed_in_a_row} training rounds in a row were rolled back as "
                f"non-finite; the last: {why}"
            ) from err

    def _modules(self) -> list[torch.nn.Module]:
        if isinstance(self.algo, SAC):
            return [self.algo.policy, self.algo.critic, self.algo.critic_target]
        return [self.algo.policy]

    def _optimizers(self) -> list[torch.optim.Optimizer]:
        if isinstance(self.algo, SAC):
            opts = [self.algo.critic_opt, self.algo.actor_opt, self.algo.alpha_opt]
            return [o for o in opts if o is not None]
        return [self.algo.optimizer]

    def _state_tensors(self) -> list[torch.Tensor]:
        """Every tensor a round of training changes, detached: parameters, buffers, SAC's
        temperature and the optimizers' states, in a fixed order. Kept between rounds (a
        round changes them in place); made again when the optimizers made their first
        states, and after :meth:`load_state_dict`."""
        n_states = sum(len(o.state) for o in self._optimizers())
        if self._tensors is None or self._tensors[0] != n_states:
            out = [t for m in self._modules() for t in (*m.parameters(), *m.buffers())]
            if isinstance(self.algo, SAC):
                out.append(self.algo.log_alpha)
            for opt in self._optimizers():
                for state in opt.state.values():
                    out.extend(v for v in state.values() if isinstance(v, torch.Tensor))
            named = [
                (f"{name}.{n}", p.detach())
                for name, m in zip(
                    ("policy", "critic", "critic_target"), self._modules(), strict=False
                )
                for n, p in m.named_parameters()
            ]
            if isinstance(self.algo, SAC):
                named.append(("log_alpha", self.algo.log_alpha.detach()))
            self._tensors = (n_states, [t.detach() for t in out], named)
            self._saved = [torch.empty_like(t) for t in self._tensors[1]]
        return self._tensors[1]

    def _networks(self) -> tuple[list[torch.Tensor], int]:
        """Copy the state a round changes into buffers kept between rounds (one fused copy,
        no allocation); returns them and how many optimizer states there were."""
        tensors = self._state_tensors()
        torch._foreach_copy_(self._saved, tensors)
        return self._saved, len(tensors)

    def _roll_back(self, saved: tuple[list[torch.Tensor], int]) -> None:
        copies, n_tensors = saved
        if len(self._state_tensors()) != n_tensors:
            # The round made the optimizers' first states (and they hold its NaN): start
            # them afresh, as before the round.
            for opt in self._optimizers():
                opt.state.clear()
        with torch.no_grad():
            torch._foreach_copy_(self._state_tensors(), copies[:n_tensors])
        self.non_finite_updates += 1
        self._weights = None

    def _non_finite(self, metrics: Mapping[str, float]) -> str | None:
        """What of the last round is not finite (a loss or a parameter tensor), or None."""
        for name, value in metrics.items():
            if not math.isfinite(value):
                return f"the loss {name!r}"
        self._state_tensors()
        assert self._tensors is not None
        named = self._tensors[2]
        # One reduction per tensor, one synchronisation: an inf or NaN anywhere makes its
        # norm non-finite (so would a finite value near 3e38, itself a broken net).
        finite = torch.isfinite(torch.stack(torch._foreach_norm([t for _, t in named])))
        if bool(finite.all()):
            return None
        return f"the parameter {named[int((~finite).nonzero()[0])][0]!r}"

    def weights(self, incarnation: int = 0) -> Weights:
        """The policy's weights at the current version (cached until the next update)."""
        cached = self._weights
        if cached is None or (cached.version, cached.incarnation) != (self.version, incarnation):
            cached = to_flat(self.algo.policy.state_dict(), self.version, incarnation)
            self._weights = cached
        return cached

    def metrics(self) -> dict[str, float]:
        """Counters, buffer size and the last training round's losses."""
        algo = self.algo
        out: dict[str, float] = {
            "version": float(self.version),
            "transitions_received": float(self.transitions_received),
            "num_timesteps": float(algo.num_timesteps),
            "n_updates": float(algo.n_updates),
            "episodes": float(self.episodes),
            "episode_return_mean": float(np.mean(self.recent_returns))
            if self.recent_returns
            else float("nan"),
        }
        if isinstance(algo, SAC):
            out["replay_size"] = float(len(algo.replay))
            out["replay_bytes"] = float(algo.replay.nbytes)
        else:
            out["rollout_bytes"] = float(algo.rollout.nbytes)
            out["stale_dropped"] = float(algo.stale_dropped)
            out["lagged_samples"] = float(algo.lagged_samples)
            out["overflow_dropped"] = float(algo.overflow_dropped)
        out.update({f"train/{k}": float(v) for k, v in self.last_train.items()})
        return out

    # ---- checkpoints ----------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """The algorithm's state (SAC's includes the replay buffer) plus the learner's counters."""
        return {
            "algo": self.algo.state_dict(),
            "non_finite_updates": self.non_finite_updates,
            "transitions_received": self.transitions_received,
            "episodes": self.episodes,
            "recent_returns": list(self.recent_returns),
            "last_train": dict(self.last_train),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.algo.load_state_dict(state["algo"])
        self.non_finite_updates = int(state.get("non_finite_updates", 0))
        self.transitions_received = int(state["transitions_received"])
        self.episodes = int(state["episodes"])
        self.recent_returns = deque(
            (float(r) for r in state["recent_returns"]), maxlen=RECENT_EPISODES
        )
        self.last_train = {k: float(v) for k, v in state["last_train"].items()}
        self._weights = None
        self._tensors = None  # the optimizers hold new state tensors
