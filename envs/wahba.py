"""The Wahba problem as a one-step MDP: the paper's rotation-only task.

Each episode draws a rotation ``R(q*)`` and ``N`` matched unit vectors::

    axis ~ uniform on S^2,  angle ~ U[0, max_angle],  q* = (cos(angle/2), sin(angle/2) axis)
    u_i  = g_i / |g_i|,     g_i ~ N(0, I_3)                        i = 1..N
    v_i  = R(q*) u_i + sigma * eps_i,   eps_i ~ N(0, I_3)

(axis and angle drawn independently, as in the original set-up; with
``max_angle_deg = 180`` this covers all of SO(3), though not with the Haar
density). The observation is the pairs ``obs[0] = u``, ``obs[1] = v``,
shape ``(2, 3, N)``, float32. The action is a quaternion ``(w, x, y, z)`` of
any non-zero norm, normalised here; ``q`` and ``-q`` score the same. The
reward is minus the chordal distance::

    r = -||R(q) - R(q*)||_F^2 = -8 (1 - (q . q*)^2)  in [-8, 0],

and every episode ends after its one step (``terminated=True``).

:class:`WahbaEnv` is the gymnasium env ``bpp/Wahba-v0``. :class:`WahbaBatch`
draws and scores ``B`` problems per call for actors that need thousands of
episodes per second. Both draw from the same two random streams (see
:func:`wahba_streams`): a batch of ``B`` from seed ``s`` is exactly episodes
``0..B-1`` of a :class:`WahbaEnv` seeded with ``s``, bit for bit. That holds
because a numpy ``Generator`` fills a ``(B, k)`` draw in the same order as
``B`` draws of ``k``, and because every step below is element-wise: sums of
three or four terms are written out rather than left to a reduction whose
summation order could depend on the batch size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "ROTATION_ACTION_DIM",
    "WahbaBatch",
    "WahbaConfig",
    "WahbaEnv",
    "WahbaProblems",
    "sample_problems",
    "score_quaternions",
    "wahba_action_space",
    "wahba_observation_space",
    "wahba_streams",
]

#: Size of a rotation action: a quaternion (w, x, y, z).
ROTATION_ACTION_DIM = 4

# Below this norm an action quaternion has no direction to normalise.
_MIN_ACTION_NORM = 1e-8


class WahbaConfig(BaseModel):
    """Problem generator settings for ``bpp/Wahba-v0`` (defaults follow the paper)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    n_matches: int = Field(100, ge=2, description="Number N of vector pairs (u_i, v_i).")
    noise_sigma: float = Field(
        0.01, ge=0.0, description="Standard deviation of the Gaussian noise added to v_i = R u_i."
    )
    max_angle_deg: float = Field(
        180.0,
        gt=0.0,
        le=180.0,
        description="Largest rotation angle of R, degrees; angles are uniform in [0, max].",
    )


@dataclass(frozen=True)
class WahbaProblems:
    """A batch of ``B`` problems.

    Attributes:
        obs: ``(B, 2, 3, N)`` float32, ``obs[:, 0] = u``, ``obs[:, 1] = v``.
        q_true: ``(B, 4)`` float64 unit quaternions of R, with ``w >= 0``.
    """

    obs: np.ndarray
    q_true: np.ndarray


def wahba_streams(seed: int | None) -> tuple[np.random.Generator, np.random.Generator]:
    """The two random streams of a Wahba generator: (normals, uniforms).

    Each episode takes ``3 + 6N`` standard normals (axis, the ``g_i``, the
    noise) from the first and one uniform (the angle) from the second. Keeping
    them apart is what lets a batch draw both at once in the same order as
    episode-by-episode draws.
    """
    normal_seq, uniform_seq = np.random.SeedSequence(seed).spawn(2)
    return np.random.Generator(np.random.PCG64(normal_seq)), np.random.Generator(
        np.random.PCG64(uniform_seq)
    )


def _quat_to_matrix_rows(q: np.ndarray) -> list[list[np.ndarray]]:
    """Rows of R(q) for ``q`` of shape (B, 4), each entry of shape (B,)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]


def sample_problems(
    config: WahbaConfig, streams: tuple[np.random.Generator, np.random.Generator], batch_size: int
) -> WahbaProblems:
    """Draw ``batch_size`` problems from ``streams`` (advancing them). See the module doc.

    The vectors are computed in float32, the precision of the observation
    (float32 normals are also twice as fast to draw); the rotation in float64.
    """
    n = config.n_matches
    normal_rng, uniform_rng = streams
    normals = normal_rng.standard_normal((batch_size, 3 + 6 * n), dtype=np.float32)
    angle = uniform_rng.random(batch_size) * math.radians(config.max_angle_deg)

    axis = normals[:, 0:3].astype(np.float64)
    axis_norm = np.sqrt(axis[:, 0] ** 2 + axis[:, 1] ** 2 + axis[:, 2] ** 2)
    half = 0.5 * angle
    q_true = np.empty((batch_size, 4))
    q_true[:, 0] = np.cos(half)
    q_true[:, 1:] = axis * (np.sin(half) / axis_norm)[:, None]

    g = normals[:, 3 : 3 + 3 * n].reshape(batch_size, 3, n)
    noise = normals[:, 3 + 3 * n :].reshape(batch_size, 3, n)
    obs = np.empty((batch_size, 2, 3, n), dtype=np.float32)
    u, v = obs[:, 0], obs[:, 1]
    np.multiply(g, (1.0 / np.sqrt(g[:, 0] ** 2 + g[:, 1] ** 2 + g[:, 2] ** 2))[:, None, :], out=u)
    rows = _quat_to_matrix_rows(q_true)
    for i in range(3):
        r0, r1, r2 = (entry.astype(np.float32)[:, None] for entry in rows[i])
        # v_i = R_i0 u_0 + R_i1 u_1 + R_i2 u_2 + sigma eps_i, summed left to right in place.
        out = v[:, i]
        np.multiply(r0, u[:, 0], out=out)
        out += r1 * u[:, 1]
        out += r2 * u[:, 2]
        out += np.float32(config.noise_sigma) * noise[:, i]
    return WahbaProblems(obs=obs, q_true=q_true)


def _as_quaternion_batch(action: Any, batch_size: int) -> np.ndarray:
    """Validate actions as a ``(batch_size, 4)`` float64 array of unit quaternions."""
    if isinstance(action, torch.Tensor):
        action = action.detach().cpu().numpy()
    a = np.asarray(action, dtype=np.float64)
    if a.size != batch_size * ROTATION_ACTION_DIM:
        raise ValueError(
            f"Wahba action must be {batch_size} quaternion(s) (w, x, y, z), i.e. "
            f"{batch_size * ROTATION_ACTION_DIM} numbers; got shape {a.shape}"
        )
    a = a.reshape(batch_size, ROTATION_ACTION_DIM)
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise ValueError(f"Wahba action has NaN or inf entries (rows {np.flatnonzero(bad)[:8]})")
    norm = np.sqrt(a[:, 0] ** 2 + a[:, 1] ** 2 + a[:, 2] ** 2 + a[:, 3] ** 2)
    small = norm < _MIN_ACTION_NORM
    if small.any():
        raise ValueError(
            f"Wahba action quaternion has zero norm (< {_MIN_ACTION_NORM}); "
            f"rows {np.flatnonzero(small)[:8]}"
        )
    return a / norm[:, None]


def score_quaternions(action: Any, q_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rewards and angle errors of actions against ``q_true`` (``(B, 4)``).

    Returns ``(reward, angle)``, each ``(B,)`` float64: ``reward = -8 (1 - (q . q*)^2)``
    (clipped to ``<= 0`` against rounding) and the geodesic angle
    ``2 acos|q . q*|`` in radians. Raises ``ValueError`` for a NaN, inf or
    zero-norm action, or for the wrong number of entries.
    """
    q = _as_quaternion_batch(action, q_true.shape[0])
    t = q_true
    dot = q[:, 0] * t[:, 0] + q[:, 1] * t[:, 1] + q[:, 2] * t[:, 2] + q[:, 3] * t[:, 3]
    reward = np.minimum(-8.0 * (1.0 - dot * dot), 0.0)
    angle = 2.0 * np.arccos(np.minimum(np.abs(dot), 1.0))
    return reward, angle


def wahba_observation_space(config: WahbaConfig) -> gym.spaces.Box:
    """One problem's observation space: ``(2, 3, n_matches)`` float32."""
    # |u_i| = 1 exactly; |v_i| exceeds 1 only through the unbounded noise.
    return gym.spaces.Box(-np.inf, np.inf, shape=(2, 3, config.n_matches), dtype=np.float32)


def wahba_action_space() -> gym.spaces.Box:
    """The action space: a quaternion in ``[-1, 1]^4`` (normalised when applied)."""
    return gym.spaces.Box(-1.0, 1.0, shape=(ROTATION_ACTION_DIM,), dtype=np.float32)


class WahbaEnv(gym.Env):
    """``bpp/Wahba-v0``: one Wahba problem per episode, one step per episode.

    ``reset()`` returns ``(obs, {})`` with ``obs`` of shape ``(2, 3, N)``.
    ``step(q)`` returns ``(obs, reward, True, False, info)``, where ``obs`` is
    a copy of the same pairs, ``reward = -8 (1 - (q . q*)^2)`` as a float and ``info``
    holds ``q_true`` (``(4,)``, ``w >= 0``) and ``angle_error`` (radians).

    Args:
        config: problem settings; defaults are the paper's.
        seed: seed for the first ``reset()`` that is not given one.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, config: WahbaConfig | None = None, seed: int | None = None) -> None:
        self.config = config if config is not None else WahbaConfig()
        self.observation_space = wahba_observation_space(self.config)
        self.action_space = wahba_action_space()
        self._pending_seed = seed
        self._streams: tuple[np.random.Generator, np.random.Generator] | None = None
        self._problem: WahbaProblems | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is None and self._streams is None:
            seed = self._pending_seed
        super().reset(seed=seed)
        if seed is not None or self._streams is None:
            self._streams = wahba_streams(seed)
            self.action_space.seed(seed)
        self._problem = sample_problems(self.config, self._streams, 1)
        return self._problem.obs[0], {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._problem is None:
            raise RuntimeError("WahbaEnv.step() called before reset() (each episode is one step)")
        problem, self._problem = self._problem, None
        reward, angle = score_quaternions(action, problem.q_true)
        info = {"q_true": problem.q_true[0], "angle_error": float(angle[0])}
        # A copy: gymnasium callers may keep and modify what reset() returned.
        return problem.obs[0].copy(), float(reward[0]), True, False, info


class WahbaBatch:
    """``B`` Wahba problems at a time, with the single env's numbers.

    The API mirrors :class:`WahbaEnv` with a leading batch dimension:
    ``reset()`` gives ``(obs (B, 2, 3, N) float32, {})``; ``step(actions)``
    takes ``(B, 4)`` quaternions (numpy or torch) and gives
    ``(obs, reward (B,) float64, terminated (B,) all True, truncated (B,) all
    False, info)`` with ``info["q_true"]`` ``(B, 4)`` and ``info["angle_error"]``
    ``(B,)``. Call ``reset()`` again for the next ``B`` problems. Spaces follow
    gymnasium's vector-env naming: ``single_observation_space`` and
    ``single_action_space`` for one problem, ``observation_space`` and
    ``action_space`` batched.

    Args:
        batch_size: problems per ``reset()``.
        config: problem settings.
        seed: seed for the first ``reset()`` that is not given one.
    """

    def __init__(
        self, batch_size: int, config: WahbaConfig | None = None, seed: int | None = None
    ) -> None:
        if batch_size < 1:
            raise ValueError(f"WahbaBatch batch_size must be >= 1, got {batch_size}")
        self.batch_size = batch_size
        self.config = config if config is not None else WahbaConfig()
        self.single_observation_space = wahba_observation_space(self.config)
        self.single_action_space = wahba_action_space()
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, batch_size
        )
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, batch_size)
        self._pending_seed = seed
        self._streams: tuple[np.random.Generator, np.random.Generator] | None = None
        self._problems: WahbaProblems | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is None and self._streams is None:
            seed = self._pending_seed
        if seed is not None or self._streams is None:
            self._streams = wahba_streams(seed)
            self.action_space.seed(seed)
        self._problems = sample_problems(self.config, self._streams, self.batch_size)
        return self._problems.obs, {}

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._problems is None:
            raise RuntimeError("WahbaBatch.step() called before reset() (each episode is one step)")
        problems, self._problems = self._problems, None
        reward, angle = score_quaternions(actions, problems.q_true)
        terminated = np.ones(self.batch_size, dtype=bool)
        truncated = np.zeros(self.batch_size, dtype=bool)
        info = {"q_true": problems.q_true, "angle_error": angle}
        return problems.obs.copy(), reward, terminated, truncated, info

    def close(self) -> None:
        """Nothing to release; present for symmetry with gymnasium envs."""
