"""Rollouts: environments behind one batched interface, and episodes run with a policy.

:class:`EnvGroup` steps ``E`` environments (one :class:`envs.WahbaBatch`, or
a list of gymnasium envs) as one batch, resets them when episodes end and
rebuilds an env whose ``step`` raises (:class:`EnvFailureError`).
:func:`run_episodes` / :func:`evaluate` run a policy's mode on a group, and
:func:`summarize` reduces :class:`Episodes`. The actor
(:mod:`services.actor`), the learner's in-process evaluation
(:mod:`services.learner_service`) and the policy probe (:mod:`services.probe`)
all use them; none of them needs the others.

**Determinism.** Episode ``k`` of env ``i`` of actor ``a`` is reset with the
seed ``SeedSequence([seed, a, i, k])`` (:func:`episode_seed`), so the episodes
a group sees are a pure function of the run seed and the episode counters,
whatever happened before (:meth:`EnvGroup.restart` sets the counters).

**Observations.** Wahba's ``(2, 3, N)`` observation (``obs[0] = u``,
``obs[1] = v``) is handed to the policy as ``N`` points ``(u_j, v_j)`` of
shape ``(N, 6)`` (:func:`wahba_points`), the layout the PointNet encoder takes
(``(B, N, 6)``). Other observations pass unchanged.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
import numpy as np
import torch

from envs import WahbaBatch
from envs.wahba import WahbaEnv

if TYPE_CHECKING:  # for annotations; rolling out needs no algorithm module
    from bpp.algos import PPOPolicy, SACPolicy

__all__ = [
    "MAX_CONSECUTIVE_ENV_FAILURES",
    "EnvFailureError",
    "EnvGroup",
    "Episodes",
    "StepObserver",
    "episode_seed",
    "evaluate",
    "run_episodes",
    "sent_obs_shape",
    "summarize",
    "wahba_points",
]

_log = logging.getLogger(__name__)

#: Env failures in a row (no batch completed between them) after which an actor gives up
#: and raises: a broken build, not a rare crash. Under ``bpp launch`` it is then restarted.
MAX_CONSECUTIVE_ENV_FAILURES = 3


class EnvFailureError(RuntimeError):
    """An env's ``step`` raised; :class:`EnvGroup` has rebuilt it (see :meth:`EnvGroup.step`)."""


def _unwrapped(env: Any) -> Any:
    """The innermost env of a wrapper (gymnasium's or :class:`envs.faults.FaultyEnv`)."""
    return getattr(env, "unwrapped", env)


def wahba_points(obs: np.ndarray) -> np.ndarray:
    """``(..., 2, 3, N)`` Wahba pairs as ``(..., N, 6)`` points ``[u_j, v_j]``, float32."""
    moved = np.moveaxis(obs, -1, -3)  # (..., N, 2, 3)
    return np.ascontiguousarray(moved.reshape(*moved.shape[:-2], 6), dtype=np.float32)


def sent_obs_shape(raw_shape: Sequence[int], wahba: bool) -> tuple[int, ...]:
    """The shape of one observation as actors send it: Wahba's ``(2, 3, N)`` as ``(N, 6)``."""
    return (int(raw_shape[-1]), 6) if wahba else tuple(int(s) for s in raw_shape)


def episode_seed(seed: int, actor_index: int, env_index: int, episode: int) -> int:
    """The reset seed of ``episode`` of env ``env_index`` of actor ``actor_index``."""
    entropy = [seed, actor_index, env_index, episode]
    return int(np.random.SeedSequence(entropy).generate_state(1, np.uint32)[0])


@dataclass
class Episodes:
    """Finished episodes: returns, lengths, successes (NaN: not reported), angle errors (rad,
    NaN where the env reports none)."""

    returns: list[float]
    lengths: list[int]
    successes: list[float]
    angle_errors: list[float]

    @classmethod
    def empty(cls) -> Episodes:
        return cls([], [], [], [])

    def add(self, ret: float, length: int, info: dict[str, Any]) -> None:
        self.returns.append(float(ret))
        self.lengths.append(int(length))
        success = info.get("success")
        self.successes.append(float(bool(success)) if success is not None else float("nan"))
        angle = info.get("angle_error")
        self.angle_errors.append(float(angle) if angle is not None else float("nan"))


class EnvGroup:
    """``E`` environments behind one batched, auto-resetting interface.

    ``envs`` is one :class:`WahbaBatch` (``E = batch_size``; every step ends
    all ``E`` episodes, and the next ``E`` problems are drawn) or a list of
    gymnasium envs (each reset when its episode ends). :meth:`step` returns
    ``next_obs`` as the real observation after the step, also where an
    episode ended; :attr:`obs` is then the first observation of the next one.

    ``rebuild`` (optional) builds one env like those given (a WahbaBatch for a
    batched group); with it, an env whose ``step`` raises is replaced (see
    :meth:`step`), and :attr:`failures` counts the replacements.
    """

    def __init__(
        self,
        envs: WahbaBatch | Sequence[gym.Env],
        seed: int,
        actor_index: int = 0,
        rebuild: Callable[[], Any] | None = None,
    ) -> None:
        self.batched = isinstance(_unwrapped(envs), WahbaBatch)
        self.envs: list[Any] = [envs] if self.batched else list(cast(Sequence[gym.Env], envs))
        if not self.envs:
            raise ValueError("an EnvGroup needs at least one environment")
        first = self.envs[0]
        self.n_envs = first.batch_size if self.batched else len(self.envs)
        self.single_observation_space = (
            first.single_observation_space if self.batched else first.observation_space
        )
        self.single_action_space = first.single_action_space if self.batched else first.action_space
        self.wahba = self.batched or isinstance(_unwrapped(first), WahbaEnv)
        self.rebuild = rebuild
        self.failures = 0
        self.obs_shape = sent_obs_shape(self.single_observation_space.shape, self.wahba)
        self.seed = seed
        self.actor_index = actor_index
        # Index of the current (or next) episode of each env; a WahbaBatch counts batches.
        self.episode = [0] * len(self.envs)
        self._obs: np.ndarray | None = None
        self._returns = np.zeros(self.n_envs)
        self._lengths = np.zeros(self.n_envs, dtype=np.int64)

    def _convert(self, obs: np.ndarray) -> np.ndarray:
        return wahba_points(obs) if self.wahba else np.asarray(obs, dtype=np.float32)

    def _reset_one(self, i: int) -> np.ndarray:
        seed = episode_seed(self.seed, self.actor_index, i, self.episode[i])
        obs, _ = self.envs[i].reset(seed=seed)
        return self._convert(obs)

    @property
    def obs(self) -> np.ndarray:
        """Current observations ``(E, *obs_shape)``, resetting envs on first use."""
        if self._obs is None:
            if self.batched:
                self._obs = self._reset_one(0)
            else:
                self._obs = np.stack([self._reset_one(i) for i in range(len(self.envs))])
            self._returns[:] = 0.0
            self._lengths[:] = 0
        return self._obs

    def step(
        self, actions: np.ndarray, episodes: Episodes
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Step every env; returns ``(next_obs, reward, terminated, truncated)`` as arrays.

        Finished episodes are appended to ``episodes``; their envs are reset.

        If env ``i``'s ``step`` raises and the group has ``rebuild``, env ``i``
        is closed and replaced by a new one, its episode in flight is dropped
        (not reported; the next episode has the next seed), and
        :class:`EnvFailureError` is raised: this step has no transition for env
        ``i``. The other envs keep their state (those stepped before ``i``
        have moved on). Without ``rebuild`` the env's exception propagates.
        """
        current = self.obs  # resets the envs on first use
        if self.batched:
            try:
                raw, reward, terminated, truncated, info = self.envs[0].step(actions)
            except Exception as err:
                self._replace(0, err)
                self._obs = None  # the new batch starts its next episodes at the next use
                raise EnvFailureError(f"env 0 failed: {err!r}") from err
            next_obs = self._convert(raw)
            reward = np.asarray(reward, dtype=np.float64)
            for j in range(self.n_envs):
                episodes.add(reward[j], 1, {"angle_error": info["angle_error"][j]})
            self.episode[0] += 1
            self._obs = self._reset_one(0)
            return next_obs, reward, np.asarray(terminated), np.asarray(truncated)

        next_obs = np.empty((self.n_envs, *self.obs_shape), dtype=np.float32)
        reward = np.empty(self.n_envs)
        terminated = np.empty(self.n_envs, dtype=bool)
        truncated = np.empty(self.n_envs, dtype=bool)
        new_obs = current.copy()
        for i, env in enumerate(self.envs):
            try:
                raw, r, te, tr, info = env.step(actions[i])
            except Exception as err:
                self._replace(i, err)
                new_obs[i] = self._reset_one(i)
                self._returns[i] = 0.0
                self._lengths[i] = 0
                self._obs = new_obs
                raise EnvFailureError(f"env {i} failed: {err!r}") from err
            next_obs[i] = self._convert(raw)
            reward[i], terminated[i], truncated[i] = r, te, tr
            self._returns[i] += r
            self._lengths[i] += 1
            if te or tr:
                episodes.add(self._returns[i], int(self._lengths[i]), info)
                self._returns[i] = 0.0
                self._lengths[i] = 0
                self.episode[i] += 1
                new_obs[i] = self._reset_one(i)
            else:
                new_obs[i] = next_obs[i]
        self._obs = new_obs
        return next_obs, reward, terminated, truncated

    def _replace(self, i: int, err: Exception) -> None:
        """Env ``i`` raised ``err``: close it (whatever that raises), build a new one."""
        if self.rebuild is None:
            raise err
        self.failures += 1
        _log.error(
            "env %d of actor %d failed in step (%r); rebuilding it and dropping its episode "
            "in flight (env failure %d)", i, self.actor_index, err, self.failures,
        )  # fmt: skip
        try:
            self.envs[i].close()
        except Exception as close_err:  # a crashed simulator may not close cleanly
            _log.warning("closing the failed env %d raised %r", i, close_err)
        self.envs[i] = self.rebuild()
        self.episode[i] += 1

    def restart(self, episode: Sequence[int]) -> None:
        """Continue from the given episode counters; unfinished episodes start over."""
        if len(episode) != len(self.envs):
            raise ValueError(f"need {len(self.envs)} episode counters, got {len(episode)}")
        self.episode = [int(k) for k in episode]
        self._obs = None

    def close(self) -> None:
        for env in self.envs:
            env.close()


#: ``on_step(group, action)``: called before each step of an evaluation (it may only read).
StepObserver = Callable[["EnvGroup", np.ndarray], None]


@torch.no_grad()
def run_episodes(
    policy: SACPolicy | PPOPolicy,
    group: EnvGroup,
    n_episodes: int,
    on_step: StepObserver | None = None,
) -> Episodes:
    """At least ``n_episodes`` episodes acting with the mode (``deterministic=True``).

    The group is restarted at episode 0 first, so every evaluation sees the
    same episodes. ``on_step(group, action)`` sees each step before it is taken.
    """
    group.restart([0] * len(group.envs))
    episodes = Episodes.empty()
    while len(episodes.returns) < n_episodes:
        action = policy.act(torch.from_numpy(group.obs), deterministic=True).numpy()
        if on_step is not None:
            on_step(group, action)
        group.step(action, episodes)
    return episodes


def summarize(episodes: Episodes, n_episodes: int) -> dict[str, float]:
    """``return_mean``, ``return_std``, ``length_mean``, ``success_rate`` (NaN if the env
    reports none) and ``angle_error_deg`` (NaN if the env reports none) of the first
    ``n_episodes`` episodes."""
    returns = np.asarray(episodes.returns[:n_episodes])
    successes = np.asarray(episodes.successes[:n_episodes])
    angles = np.asarray(episodes.angle_errors[:n_episodes])
    return {
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "length_mean": float(np.mean(episodes.lengths[:n_episodes])),
        "success_rate": float(successes.mean()) if np.isfinite(successes).all() else float("nan"),
        "angle_error_deg": float(np.degrees(angles.mean()))
        if np.isfinite(angles).all()
        else float("nan"),
    }


def evaluate(
    policy: SACPolicy | PPOPolicy,
    group: EnvGroup,
    n_episodes: int,
    on_step: StepObserver | None = None,
) -> dict[str, float]:
    """:func:`summarize` of :func:`run_episodes`: the mode action's mean return etc."""
    return summarize(run_episodes(policy, group, n_episodes, on_step), n_episodes)
