"""The Actor: environments plus a CPU copy of the policy, producing transition batches.

An :class:`Actor` steps ``E`` environments (an :class:`services.rollout.EnvGroup`
of one :class:`envs.WahbaBatch`, or of a list of gymnasium envs) with the newest
weights it has been given, and returns :class:`~services.messages.TransitionBatch`
es tagged with that weights version. It never waits for the learner:
:meth:`Actor.load_weights` is called whenever newer weights are at hand, and
older or equal versions are ignored.

**Determinism.** The episodes are the group's (:mod:`services.rollout`: a pure
function of the run seed and the episode counters), and a resumed actor
continues with the same episodes (see :meth:`Actor.state_dict`). Warm-up
actions come from the actor's own numpy generator; policy samples from torch's
global generator, which the process seeds.

**Observations.** As :mod:`services.rollout` hands them to the policy: Wahba's
``(2, 3, N)`` as ``N`` points of shape ``(N, 6)``; other observations unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from bpp.algos import PPOPolicy
from envs import WahbaBatch, make_envs, make_from_config
from services.config import RunConfig
from services.messages import TransitionBatch, Weights, from_flat
from services.policy import build_head, build_policy
from services.rollout import MAX_CONSECUTIVE_ENV_FAILURES, EnvFailureError, EnvGroup, Episodes

__all__ = ["Actor"]


class Actor:
    """Environments plus a CPU policy copy; see the module docstring.

    Args:
        config: the run config (environment, head, algorithm, seed).
        actor_index: this actor's number; it decorrelates its episodes from others'.
        random_steps: env steps (transitions) to act uniformly at random before
            using the policy (SAC's warm-up, SB3's ``learning_starts``).
        envs: environments to own instead of building ``config.env``.
    """

    def __init__(
        self,
        config: RunConfig,
        actor_index: int = 0,
        random_steps: int = 0,
        envs: WahbaBatch | Sequence[gym.Env] | None = None,
        actor_id: str | None = None,
    ) -> None:
        rebuild = None
        if envs is None:
            envs = make_envs(config.env)
            rebuild = lambda: make_from_config(config.env)  # noqa: E731
        self.config = config
        self.actor_id = actor_id or f"{config.run_id}-actor{actor_index}"
        self.group = EnvGroup(envs, config.seed, actor_index, rebuild=rebuild)
        self.obs_shape = self.group.obs_shape
        self.action_space = self.group.single_action_space
        self.head = build_head(config.head, self.action_space)
        # The copy's initial parameters are overwritten by the first weights, so
        # building it must not move the process's global torch generator.
        with torch.random.fork_rng(devices=[]):
            self.policy = build_policy(config, self.obs_shape, self.head)
        self.policy.requires_grad_(False)
        self.with_info = config.algo == "ppo"
        self.random_steps = int(random_steps)
        self.steps = 0  # transitions produced
        self.steps_dropped = 0  # transitions of batches an env failure cut short
        self.version = -1  # no weights yet
        self.incarnation = -1  # of the learner that made them
        self.rng = np.random.Generator(
            np.random.PCG64(np.random.SeedSequence([config.seed, actor_index, 2**31]))
        )

    @property
    def n_envs(self) -> int:
        return self.group.n_envs

    def load_weights(self, weights: Weights) -> bool:
        """Swap in ``weights`` if newer than the current ones; returns whether it did.

        Newer means a larger ``(incarnation, version)``: a restarted learner
        (a larger incarnation) is followed even where its version is lower.
        """
        if (weights.incarnation, weights.version) <= (self.incarnation, self.version):
            return False
        self.policy.load_state_dict(from_flat(weights), strict=True)
        self.version = weights.version
        self.incarnation = weights.incarnation
        return True

    def random_actions(self) -> np.ndarray:
        """``(E, a)`` uniform actions: uniform on the action box, and for a head that acts
        with unit quaternions a uniform one (a normalised Gaussian 4-vector) in the rotation
        slot; the tangent head's have ``w >= 0``, as its own actions do."""
        space = self.action_space
        low, high = space.low.astype(np.float64), space.high.astype(np.float64)
        if not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ValueError("uniform warm-up actions need a bounded action space")
        a = self.rng.uniform(low, high, size=(self.n_envs, low.shape[0]))
        head = self.config.head
        if head.unit_quaternion_actions and head.rotation_slot is not None:
            q = self.rng.standard_normal((self.n_envs, 4))
            q /= np.linalg.norm(q, axis=1, keepdims=True)
            if not head.is_bingham:
                q *= np.where(q[:, :1] < 0, -1.0, 1.0)
            a[:, head.rotation_slot] = q
        return a.astype(np.float32)

    def _policy_actions(
        self, obs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        if self.version < 0:
            raise RuntimeError(
                f"{self.actor_id} has no weights yet; call load_weights() before acting "
                "past the warm-up"
            )
        x: Tensor = torch.from_numpy(obs)
        if isinstance(self.policy, PPOPolicy):  # exactly when self.with_info (algo "ppo")
            action, log_prob, value = self.policy.act_with_info(x)
            return action.numpy(), log_prob.numpy(), value.numpy()
        return self.policy.act(x).numpy(), None, None

    def collect(self, n_steps: int, warmup: bool | None = None) -> TransitionBatch:
        """Step all envs ``n_steps`` times; returns the ``(n_steps, E)`` batch.

        ``warmup`` True acts uniformly at random throughout, False with the
        policy; None (default) takes random actions for the first
        ``random_steps`` transitions. The batch's ``policy_version`` is the
        weights version used, or ``-1`` if every step was a warm-up step.
        Finished episodes ride along.

        An env failure (:class:`EnvFailureError`: the env was rebuilt) discards the
        batch in progress, counted in :attr:`steps_dropped`, and collects it
        again; after :data:`MAX_CONSECUTIVE_ENV_FAILURES` failures in a row the
        last one is raised.
        """
        if n_steps < 1:
            raise ValueError(f"n_steps must be >= 1, got {n_steps}")
        failures = 0
        while True:
            try:
                return self._collect(n_steps, warmup)
            except EnvFailureError:
                failures += 1
                if failures >= MAX_CONSECUTIVE_ENV_FAILURES:
                    raise

    def _collect(self, n_steps: int, warmup: bool | None) -> TransitionBatch:
        E = self.n_envs
        start_steps = self.steps
        obs = np.empty((n_steps, E, *self.obs_shape), dtype=np.float32)
        next_obs = np.empty_like(obs)
        actions = np.empty((n_steps, E, self.action_space.shape[0]), dtype=np.float32)
        reward = np.empty((n_steps, E), dtype=np.float32)
        terminated = np.empty((n_steps, E), dtype=bool)
        truncated = np.empty((n_steps, E), dtype=bool)
        log_prob = np.empty((n_steps, E), dtype=np.float32) if self.with_info else None
        value = np.empty((n_steps, E), dtype=np.float32) if self.with_info else None
        episodes = Episodes.empty()
        used_policy = False
        for t in range(n_steps):
            current = self.group.obs
            obs[t] = current
            if warmup or (warmup is None and self.steps < self.random_steps):
                a = self.random_actions()
                if self.with_info:
                    raise RuntimeError("PPO takes no uniform warm-up steps (random_steps=0)")
            else:
                a, lp, v = self._policy_actions(current)
                used_policy = True
                if log_prob is not None and value is not None:
                    log_prob[t], value[t] = lp, v
            actions[t] = a
            try:
                next_obs[t], reward[t], terminated[t], truncated[t] = self.group.step(a, episodes)
            except EnvFailureError:
                self.steps_dropped += self.steps - start_steps
                self.steps = start_steps
                raise
            self.steps += E
        return TransitionBatch(
            actor_id=self.actor_id,
            policy_version=self.version if used_policy else -1,
            obs=obs,
            action=actions,
            reward=reward,
            next_obs=next_obs,
            terminated=terminated,
            truncated=truncated,
            log_prob=log_prob,
            value=value,
            episode_return=np.asarray(episodes.returns, dtype=np.float64),
            episode_length=np.asarray(episodes.lengths, dtype=np.int64),
            episode_success=np.asarray(episodes.successes, dtype=np.float32),
        )

    def step(self) -> TransitionBatch:
        """One step of every env: ``collect(1)``."""
        return self.collect(1)

    def state_dict(self) -> dict[str, Any]:
        """JSON-able state to resume with: step count, episode counters, warm-up generator.

        The weights version is not kept: a resumed actor acts only after it is
        given weights again. Episodes in flight are not kept either: they
        start over (with their own seeds) after a restore.
        """
        return {
            "steps": self.steps,
            "episode": list(self.group.episode),
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.steps = int(state["steps"])
        self.group.restart(state["episode"])
        self.rng.bit_generator.state = state["rng"]

    def close(self) -> None:
        self.group.close()
