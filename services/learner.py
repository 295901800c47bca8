"""The Learner: ingests transition batches, trains SAC or PPO, and publishes versioned weights.

The learner owns the algorithm state (:class:`bpp.algos.SAC` or
:class:`bpp.algos.PPO`). It does not know where batches come from.

**Schedules.** SAC: every transition counts towards SB3's schedule
(``learning_starts``, ``train_freq``, ``gradient_steps``), and
:meth:`Learner.train_step` takes all the gradient steps that are due
(:attr:`bpp.algos.SAC.updates_due`). PPO: a rollout is ``n_steps`` steps of
each of ``n_envs`` envs; :meth:`Learner.train_step` trains once it is full.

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
optimizers' state is copied; after it, the round's losses and the new
parameters (policy, critics, SAC's temperature) must be finite. If any is
not, the networks and optimizers are restored from the copy, the round is
counted (:attr:`Learner.non_finite_updates`) and logged, and ``train_step``
returns None: the weights a caller then publishes or checkpoints are those
of before the round. The round's counters stand (SAC's gradient steps, PPO's
version and its spent rollout), so the schedules move on and synchronous PPO
actors get a new version to collect with; its weights equal the last good ones.
"""

from __future__ import annotations

import copy
import logging
import math
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from bpp.algos import PPO, SAC
from services.config import ConfigError, RunConfig
from services.messages import TransitionBatch, Weights, to_flat
from services.policy import build_head, ppo_state_independent

__all__ = ["NON_FINITE_UPDATE", "RECENT_EPISODES", "Learner", "resolve_device"]

_log = logging.getLogger(__name__)

#: Finished episodes averaged in the ``episode_return_mean`` metric (as SB3's ep_rew_mean).
RECENT_EPISODES = 100
#: The rejection reason of a rolled-back update (``rejected/non_finite_update``).
NON_FINITE_UPDATE = "non_finite_update"
#: State entries that are counters, not networks: a rollback keeps their new values.
_COUNTERS = ("num_timesteps", "n_updates", "version", "generator")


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
                device=self.device,
            )  # fmt: skip
        else:
            self.algo = PPO(
                self.obs_shape,
                head,
                config.ppo,
                n_envs=n_envs,
                state_independent=ppo_state_independent(head),
                seed=config.seed,
                device=self.device,
            )
        self.transitions_received = 0
        self.recent_returns: deque[float] = deque(maxlen=RECENT_EPISODES)
        self.episodes = 0
        self.last_train: dict[str, float] = {}
        self.non_finite_updates = 0
        self._weights: Weights | None = None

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
        if isinstance(self.algo, SAC):
            due = self.algo.updates_due
            if max_updates is not None:
                due = min(due, max_updates)
            if due == 0:
                return None
            saved = self._networks()
            metrics = self.algo.train(due)
        else:
            if not self.algo.ready:
                return None
            saved = self._networks()
            metrics = self.algo.train()
        bad = self._non_finite(metrics)
        if bad is not None:
            self._roll_back(saved)
            _log.error(
                "update to version %d rolled back: %s is not finite (%d rolled back so far)",
                self.version, bad, self.non_finite_updates,
            )  # fmt: skip
            return None
        self.last_train = metrics
        return metrics

    def _networks(self) -> dict[str, Any]:
        """A copy of the networks' and optimizers' state (no replay buffer, no rollout)."""
        state = (
            self.algo.state_dict(include_replay=False)
            if isinstance(self.algo, SAC)
            else self.algo.state_dict()
        )
        return copy.deepcopy({k: v for k, v in state.items() if k not in _COUNTERS})

    def _roll_back(self, saved: Mapping[str, Any]) -> None:
        state = (
            self.algo.state_dict(include_replay=False)
            if isinstance(self.algo, SAC)
            else self.algo.state_dict()
        )
        # load_state_dict copies the optimizer states it is given; the counters stay new.
        self.algo.load_state_dict({**state, **saved})
        self.non_finite_updates += 1
        self._weights = None

    def _non_finite(self, metrics: Mapping[str, float]) -> str | None:
        """The first non-finite loss or parameter tensor of the last round, by name."""
        for name, value in metrics.items():
            if not math.isfinite(value):
                return f"the loss {name!r}"
        modules: dict[str, torch.nn.Module] = {"policy": self.algo.policy}
        if isinstance(self.algo, SAC):
            modules["critic"] = self.algo.critic
            modules["critic_target"] = self.algo.critic_target
        tensors = [
            (f"{m}.{n}", p) for m, mod in modules.items() for n, p in mod.state_dict().items()
        ]
        if isinstance(self.algo, SAC):
            tensors.append(("log_alpha", self.algo.log_alpha))
        finite = torch.stack([torch.isfinite(t).all() for _, t in tensors])
        if bool(finite.all()):
            return None
        return f"the parameter {tensors[int((~finite).nonzero()[0])][0]!r}"

    def weights(self, incarnation: int = 0) -> Weights:
        """The policy's weights at the current version (cached until the next update)."""
        cached = self._weights
        if cached is None or (cached.version, cached.incarnation) != (self.version, incarnation):
            self._weights = to_flat(self.algo.policy.state_dict(), self.version, incarnation)
        return self._weights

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
