"""Experience storage for the learner: SAC's replay buffer and PPO's rollout buffer.

Both are preallocated float32 tensors, so their memory is fixed at
construction and reported by ``nbytes``. They live on the learner's
``device``: incoming batches (numpy or torch, usually on the CPU) are
copied there once when added, and minibatches are gathered there, so a GPU
learner moves no data between host and device per gradient step. Samplers
draw their indices from a CPU generator, so a seed gives the same
minibatches on every device. Transition batches are mappings of arrays with
the keys of :data:`TRANSITION_KEYS`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

#: Keys every transition batch carries (PPO batches add ``log_prob``, ``value``
#: and ``policy_version``).
TRANSITION_KEYS = ("obs", "action", "reward", "next_obs", "terminated", "truncated")


def _as_array(x: Any, name: str) -> np.ndarray | Tensor:
    """``x`` as a numpy array (a tensor stays a float32 tensor); ValueError if non-finite."""
    if isinstance(x, Tensor):
        return as_float_tensor(x, name)
    a = np.asarray(x)
    if a.dtype.kind not in "biuf":
        raise ValueError(f"transition field {name!r} must be numeric, got dtype {a.dtype}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ValueError(f"transition field {name!r} contains NaN or inf")
    return a


def as_float_tensor(x: Any, name: str) -> Tensor:
    """``x`` (numpy, torch, list, bools) as a float32 tensor; ValueError if non-finite.

    A torch tensor keeps its device; anything else lands on the CPU. A
    read-only array (a zero-copy view of a received message) is copied, since
    torch cannot view read-only memory; a writable one is viewed.
    """
    if isinstance(x, Tensor):
        t = x
    else:
        a = np.asarray(x)
        t = torch.as_tensor(a) if a.flags.writeable else torch.tensor(a)
    t = t.to(torch.float32)
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"transition field {name!r} contains NaN or inf")
    return t


def require_keys(batch: Mapping[str, Any], keys: Sequence[str]) -> None:
    """ValueError naming the missing keys of a transition batch."""
    missing = [k for k in keys if k not in batch]
    if missing:
        raise ValueError(f"transition batch lacks keys {missing}; it has {sorted(batch)}")


class ReplayBuffer:
    """A ring buffer of ``capacity`` transitions in one preallocated float32 tensor.

    Each row packs ``[obs | action | reward | next_obs | terminated]``; a
    sample is one ``index_select`` over rows, then views of the columns.
    ``truncated`` is not stored: SAC bootstraps through truncations (the
    actor's ``next_obs`` is the real last observation), so only ``terminated``
    enters the target, as in SB3's ``handle_timeout_termination``.

    Args:
        capacity: number of transitions kept; the oldest are overwritten.
        obs_shape: shape of one observation.
        action_dim: size of one action.
        max_bytes: refuse (ValueError) a buffer larger than this.
        seed: seed of the sampler's own generator.
        device: where the storage lives and samples are returned.

    Memory is ``capacity * (2 * prod(obs_shape) + action_dim + 2) * 4`` bytes,
    exactly ``nbytes``.
    """

    def __init__(
        self,
        capacity: int,
        obs_shape: Sequence[int],
        action_dim: int,
        max_bytes: int = 8 * 2**30,
        seed: int = 0,
        device: torch.device | str = "cpu",
    ) -> None:
        if capacity < 1:
            raise ValueError(f"replay capacity must be >= 1, got {capacity}")
        self.obs_shape = tuple(int(s) for s in obs_shape)
        self.obs_dim = math.prod(self.obs_shape)
        self.action_dim = int(action_dim)
        if self.obs_dim < 1 or self.action_dim < 1:
            raise ValueError(f"need obs size and action_dim >= 1, got {obs_shape}, {action_dim}")
        width = 2 * self.obs_dim + self.action_dim + 2
        need = capacity * width * 4
        if need > max_bytes:
            raise ValueError(
                f"replay buffer of {capacity} transitions x {width} floats needs {need} bytes,"
                f" over max_bytes={max_bytes}; lower buffer_size or raise max_bytes"
            )
        self.capacity = capacity
        self.device = torch.device(device)
        self.storage = torch.zeros(capacity, width, dtype=torch.float32, device=self.device)
        o, a = self.obs_dim, self.action_dim
        # Column slices of one row.
        self._obs = slice(0, o)
        self._action = slice(o, o + a)
        self._reward = o + a
        self._next_obs = slice(o + a + 1, 2 * o + a + 1)
        self._terminated = 2 * o + a + 1
        # Where add() writes each field, and the shape of one row of it.
        self._columns = {
            "obs": self._obs,
            "action": self._action,
            "reward": slice(o + a, o + a + 1),
            "next_obs": self._next_obs,
            "terminated": slice(2 * o + a + 1, 2 * o + a + 2),
        }
        self._shapes = {
            "obs": self.obs_shape,
            "action": (a,),
            "reward": (),
            "next_obs": self.obs_shape,
            "terminated": (),
        }
        # A numpy view of CPU storage: numpy inputs are written without a torch round trip.
        self._host = self.storage.numpy() if self.device.type == "cpu" else None
        self.pos = 0  # next row to write
        self.size = 0  # rows filled
        self.generator = torch.Generator().manual_seed(seed)

    @property
    def nbytes(self) -> int:
        """Bytes held by the storage tensor."""
        return self.storage.numel() * self.storage.element_size()

    def __len__(self) -> int:
        return self.size

    def add(self, batch: Mapping[str, Any]) -> int:
        """Append a batch of ``n`` transitions (leading dim ``n``); returns ``n``.

        Fields: ``obs (n, *obs_shape)``, ``action (n, action_dim)``, ``reward (n,)``,
        ``next_obs (n, *obs_shape)``, ``terminated (n,)``. Wraps around; a batch
        larger than the capacity keeps its last ``capacity`` rows.
        """
        require_keys(batch, ("obs", "action", "reward", "next_obs", "terminated"))
        fields = {name: _as_array(batch[name], name) for name in self._columns}
        n = fields["obs"].shape[0] if fields["obs"].ndim > 0 else 0
        for name, a in fields.items():
            shape = (n, *self._shapes[name])
            if tuple(a.shape) != shape:
                raise ValueError(f"field {name!r} has shape {tuple(a.shape)}, expected {shape}")
        start = max(n - self.capacity, 0)  # more rows than the capacity: keep the last ones
        m = n - start
        first = min(m, self.capacity - self.pos)
        # Each field goes straight into its columns, wrapping around the end.
        for name, a in fields.items():
            cols = self._columns[name]
            rows = a[start:].reshape(m, -1)
            self._put(slice(self.pos, self.pos + first), cols, rows[:first])
            if m > first:
                self._put(slice(0, m - first), cols, rows[first:])
        self.pos = (self.pos + m) % self.capacity
        self.size = min(self.size + m, self.capacity)
        return n

    def _put(self, rows: slice, cols: slice, values: np.ndarray | Tensor) -> None:
        if isinstance(values, Tensor) or self._host is None:
            self.storage[rows, cols] = torch.as_tensor(values, device=self.device)
        else:
            self._host[rows, cols] = values  # numpy casts bools and float64 to float32

    def sample(self, batch_size: int) -> dict[str, Tensor]:
        """``batch_size`` transitions drawn uniformly with replacement (as SB3).

        Returns views ``obs (B, *obs_shape)``, ``action (B, a)``, ``reward (B,)``,
        ``next_obs (B, *obs_shape)``, ``terminated (B,)``, on :attr:`device`.
        """
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = torch.randint(0, self.size, (batch_size,), generator=self.generator)
        idx = idx.to(self.device)
        rows = self.storage.index_select(0, idx)
        return {
            "obs": rows[:, self._obs].reshape(batch_size, *self.obs_shape),
            "action": rows[:, self._action],
            "reward": rows[:, self._reward],
            "next_obs": rows[:, self._next_obs].reshape(batch_size, *self.obs_shape),
            "terminated": rows[:, self._terminated],
        }

    def state_dict(self) -> dict[str, Any]:
        """The filled rows (a CPU copy), the write position and the sampler state.

        Restores exactly, onto a buffer on any device.
        """
        return {
            "storage": self.storage[: self.size].to("cpu", copy=True),
            "pos": self.pos,
            "size": self.size,
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        storage = state["storage"]
        size = int(state["size"])
        if storage.shape != (size, self.storage.shape[1]) or size > self.capacity:
            raise ValueError(
                f"replay state of shape {tuple(storage.shape)} does not fit a buffer of"
                f" {self.capacity} x {self.storage.shape[1]}"
            )
        self.storage[:size] = storage.to(self.device)
        self.size = size
        self.pos = int(state["pos"])
        self.generator.set_state(state["generator"])


def compute_gae(
    rewards: Tensor,
    values: Tensor,
    next_values: Tensor,
    terminated: Tensor,
    truncated: Tensor,
    gamma: float,
    gae_lambda: float,
    rho: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Generalised advantage estimation over a time-major segment.

    All inputs are ``(T, E)``: ``values[t] = V(s_t)``, ``next_values[t] =
    V(s'_t)`` where ``s'_t`` is the observation after step ``t`` (the real last
    observation when the episode ended). With ``d_t = terminated_t or truncated_t``:

    ``delta_t = r_t + gamma * (1 - terminated_t) * V(s'_t) - V(s_t)``
    ``A_t = delta_t + gamma * lambda * (1 - d_t) * A_{t+1}``, ``A_T = 0``

    so a truncation bootstraps from ``V(s'_t)`` but stops the recursion. This
    equals SB3's GAE with its timeout bootstrap (it adds ``gamma V(s'_t)`` to
    the reward of truncated steps). Returns ``(advantages, returns)`` with
    ``returns = advantages + values`` (SB3's TD(lambda) target).

    ``rho`` ``(T, E)``, for data of an older policy ``mu``, holds the truncated
    importance weights ``min(1, pi(a_t|s_t) / mu(a_t|s_t))``. They weight each
    TD error and cut the traces, as V-trace does with ``rho_bar = c_bar = 1``:
    ``delta_t <- rho_t delta_t`` and ``A_t = delta_t + gamma lambda rho_t
    (1 - d_t) A_{t+1}``, so ``returns`` are V-trace's targets ``v_t`` and
    ``A_t = v_t - V(s_t)``. With ``rho = 1`` (on-policy data) this is GAE.
    """
    shapes = {t.shape for t in (rewards, values, next_values, terminated, truncated)}
    if len(shapes) != 1 or rewards.dim() != 2:
        raise ValueError(f"GAE inputs must all be (T, E); got shapes {sorted(map(tuple, shapes))}")
    not_terminated = 1.0 - terminated
    not_done = 1.0 - torch.maximum(terminated, truncated)
    deltas = rewards + gamma * not_terminated * next_values - values
    trace = gamma * gae_lambda * not_done
    if rho is not None:
        if rho.shape != rewards.shape:
            raise ValueError(f"rho must be (T, E) like the rewards, got {tuple(rho.shape)}")
        deltas = rho * deltas
        trace = trace * rho
    advantages = torch.zeros_like(deltas)
    running = torch.zeros_like(deltas[0])
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = deltas[t] + trace[t] * running
        advantages[t] = running
    return advantages, advantages + values


class RolloutBuffer:
    """PPO's on-policy storage: ``capacity`` samples, flattened over time and envs.

    Segments are added with their advantages already computed (see
    :func:`compute_gae`); :meth:`minibatches` then yields random minibatches
    of the whole rollout, the last one possibly smaller (as SB3's ``get``).

    Args:
        capacity: samples per rollout (SB3: ``n_steps * n_envs``).
        obs_shape: shape of one observation.
        action_dim: size of one action.
        device: where the samples live and minibatches are returned.
    """

    def __init__(
        self,
        capacity: int,
        obs_shape: Sequence[int],
        action_dim: int,
        device: torch.device | str = "cpu",
    ) -> None:
        if capacity < 1:
            raise ValueError(f"rollout capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.obs_shape = tuple(int(s) for s in obs_shape)
        self.action_dim = int(action_dim)
        self.device = torch.device(device)
        zeros = functools.partial(torch.zeros, device=self.device)
        self.obs = zeros(capacity, *self.obs_shape)
        self.action = zeros(capacity, self.action_dim)
        self.log_prob = zeros(capacity)
        self.value = zeros(capacity)
        self.advantage = zeros(capacity)
        self.ret = zeros(capacity)
        self.size = 0

    @property
    def nbytes(self) -> int:
        """Bytes held by the preallocated tensors."""
        tensors = (self.obs, self.action, self.log_prob, self.value, self.advantage, self.ret)
        return sum(t.numel() * t.element_size() for t in tensors)

    @property
    def full(self) -> bool:
        return self.size == self.capacity

    def __len__(self) -> int:
        return self.size

    def add(
        self,
        obs: Tensor,
        action: Tensor,
        log_prob: Tensor,
        value: Tensor,
        advantage: Tensor,
        ret: Tensor,
    ) -> int:
        """Append ``n`` flat samples (leading dim ``n``, any device); keeps what fits.

        Returns the number kept.
        """
        n = min(obs.shape[0], self.capacity - self.size)
        s = slice(self.size, self.size + n)
        self.obs[s] = obs[:n].to(self.device)
        self.action[s] = action[:n].to(self.device)
        self.log_prob[s] = log_prob[:n].to(self.device)
        self.value[s] = value[:n].to(self.device)
        self.advantage[s] = advantage[:n].to(self.device)
        self.ret[s] = ret[:n].to(self.device)
        self.size += n
        return n

    def reset(self) -> None:
        self.size = 0

    def minibatches(
        self, batch_size: int, generator: torch.Generator
    ) -> Iterator[dict[str, Tensor]]:
        """One epoch: a random permutation of the stored samples, in chunks of ``batch_size``.

        ``generator`` is a CPU generator; the minibatches are on :attr:`device`.
        """
        perm = torch.randperm(self.size, generator=generator).to(self.device)
        for start in range(0, self.size, batch_size):
            idx = perm[start : start + batch_size]
            yield {
                "obs": self.obs.index_select(0, idx),
                "action": self.action.index_select(0, idx),
                "log_prob": self.log_prob.index_select(0, idx),
                "value": self.value.index_select(0, idx),
                "advantage": self.advantage.index_select(0, idx),
                "return": self.ret.index_select(0, idx),
            }
