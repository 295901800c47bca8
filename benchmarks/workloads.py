"""Transition batches of real shapes, for the service benchmarks (``service.py``, ``scale.py``).

A :class:`Workload` is one shape of batch (a :class:`~services.wire.TransitionSpec`,
``T`` steps of ``E`` envs) and makes random batches of that shape that pass the
learner's checks: finite values in range, unit quaternions in a Bingham head's
action slot, PPO's ``log_prob`` and ``value`` when the spec asks for them.
"""

from __future__ import annotations

import pathlib
import subprocess
import sys
from dataclasses import dataclass

import numpy as np

from services.messages import TransitionBatch
from services.wire import TransitionSpec

__all__ = ["ACTOR", "Workload", "pickcube_obs_shape", "workloads"]

#: The sender id of a :meth:`Workload.batch` unless told otherwise.
ACTOR = "bench-actor0"


@dataclass(frozen=True)
class Workload:
    """One shape of transition batch: ``T x E`` transitions, ``episodes`` finished in it."""

    name: str
    spec: TransitionSpec
    T: int
    E: int
    episodes: int
    capacity: int  # replay buffer rows

    def batch(self, seed: int, actor_id: str = ACTOR) -> TransitionBatch:
        """Random transitions of this shape: unit quaternions in the slot, values in range;
        with ``log_prob`` and ``value`` when ``spec.ppo``. ``seq = seed``."""
        rng = np.random.default_rng(seed)
        shape = (self.T, self.E)
        action = rng.uniform(-1, 1, (*shape, self.spec.action_dim)).astype(np.float32)
        if self.spec.quaternion_slot is not None:
            a, b = self.spec.quaternion_slot
            q = rng.standard_normal((*shape, 4))
            action[..., a:b] = q / np.linalg.norm(q, axis=-1, keepdims=True)
        obs = rng.standard_normal((*shape, *self.spec.obs_shape)).astype(np.float32)
        done = rng.random(shape) < self.episodes / (self.T * self.E)
        log_prob = value = None
        if self.spec.ppo:
            log_prob = rng.uniform(-5, 0, shape).astype(np.float32)
            value = rng.standard_normal(shape).astype(np.float32)
        return TransitionBatch(
            actor_id=actor_id,
            policy_version=3,
            seq=seed,
            obs=obs,
            action=action,
            reward=rng.standard_normal(shape).astype(np.float32),
            next_obs=np.roll(obs, -1, axis=0),
            terminated=done,
            truncated=np.zeros(shape, bool),
            episode_return=rng.standard_normal(self.episodes),
            episode_length=np.full(self.episodes, max(1, self.T * self.E // max(self.episodes, 1))),
            episode_success=(rng.random(self.episodes) < 0.5).astype(np.float32),
            log_prob=log_prob,
            value=value,
        )


def pickcube_obs_shape() -> tuple[int, ...]:
    """The state observation shape of PickCube-v1, read from the env (CPU sim).

    In a subprocess from the repository root: there ``envs`` is the package,
    not ``benchmarks/envs.py``, and SAPIEN stays out of the timed process.
    """
    code = (
        "import envs; e = envs.make('PickCube-v1', action_mode='delta', seed=0); "
        "print('obs_shape', *e.observation_space.shape); e.close()"
    )
    root = pathlib.Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True
    )
    line = next(x for x in out.stdout.splitlines() if x.startswith("obs_shape "))
    return tuple(int(s) for s in line.split()[1:])


def workloads(pickcube_obs: tuple[int, ...]) -> dict[str, Workload]:
    """The batches ``service.py`` times: PickCube-v1 state (256 and 1024 per batch) and Wahba."""
    return {
        "pickcube": Workload(
            f"PickCube-v1 state (obs {pickcube_obs}, action 8)",
            TransitionSpec(pickcube_obs, 8, ppo=False, quaternion_slot=(3, 7)),
            T=256,
            E=1,
            episodes=5,
            capacity=200_000,
        ),
        "pickcube-1024": Workload(
            f"PickCube-v1 state, 1024 per batch (obs {pickcube_obs}, action 8)",
            TransitionSpec(pickcube_obs, 8, ppo=False, quaternion_slot=(3, 7)),
            T=1024,
            E=1,
            episodes=20,
            capacity=200_000,
        ),
        "wahba": Workload(
            "Wahba (obs (32, 6), action 4)",
            TransitionSpec((32, 6), 4, ppo=False, quaternion_slot=(0, 4)),
            T=32,
            E=8,
            episodes=256,
            capacity=20_000,
        ),
    }
