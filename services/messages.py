"""The messages of a run: :class:`TransitionBatch`, :class:`Weights`, :class:`EpisodeReport`,
:class:`MetricsReport` and :class:`PolicyProbe`.

Each is defined once, in the shape it has on the wire: a small header of JSON
scalars (``header()``) plus named numpy arrays of fixed dtypes (``arrays()``),
which :mod:`services.wire` writes as raw little-endian bytes after the header.
Nothing here pickles; :meth:`validate` checks every dtype and shape, and every
constructor calls it, so a malformed message fails where it is built or
decoded, not inside the learner.

**Versions.** A learner numbers its weights ``version = 0, 1, 2, ...`` within
one *incarnation* (its run epoch: a restarted learner starts a new one, and
may start again at version 0). Weights supersede others when their
``(incarnation, version)`` is greater, compared lexicographically
(:attr:`Weights.stamp`). Batches and episode reports carry the stamp of the
weights that produced them; ``policy_version = -1`` marks uniform warm-up
actions. Each actor process numbers its batches ``seq = first_seq, first_seq + 1,
...`` (one per batch sent; ``first_seq`` is 0 for ``bpp actor``) and stamps them
with its ``actor_start``, a random number drawn once per process: a stream is
``(actor_id, actor_start)``. So the learner counts a gap in a stream as lost
batches, counts the batches lost before the first it received (from
``first_seq``), tells a restarted actor (a new ``actor_start``) from a replayed
old frame (a ``seq`` its stream has passed), and refuses the latter.

Array layout of a transition batch: time-major ``T`` steps by ``E`` envs::

    obs, next_obs   (T, E, *obs_shape)  float32   next_obs[t] is the real
                                                  observation after step t, also
                                                  where the episode ended
    action          (T, E, action_dim)  float32
    reward          (T, E)              float32
    terminated      (T, E)              bool
    truncated       (T, E)              bool
    log_prob, value (T, E)              float32   PPO only (else absent)

Finished episodes travel with the batch as ``episode_return`` (float64),
``episode_length`` (int64) and ``episode_success`` (float32: 1, 0, or NaN
where the task reports no success), each ``(K,)``.

Array layout of an episode report, ``K`` finished episodes::

    returns       (K,)   float64
    lengths       (K,)   int64
    successes     (K,)   float32   1, 0, or NaN (not reported)
    angle_errors  (K,)   float32   radians, NaN where not reported

Array layout of a policy probe, ``S`` samples of the rotation part of the
policy at one fixed observation::

    samples     (S, 4)   float32   unit quaternions (w, x, y, z)
    mode        (4,)     float32   unit quaternion
    target      (K, 4)   float32   K = 1: the task's target rotation; K = 0: none
    dispersion  (D,)     float32   Bingham: z (D = 3, z1 <= z2 <= z3 <= 0);
                                   Gaussian: the 4 standard deviations (D = 4, > 0);
                                   tangent: the rotation vector's 3 (D = 3, > 0)
    ee_achieved (T, 7)   float32   ManiSkill: the TCP pose (x, y, z, qw, qx, qy, qz, base
                                   frame) before each control step of the evaluation's
                                   first episode; T = 0 elsewhere
    ee_target   (T', 7)  float32   the pose each of those steps commanded (T' = T,
                                   next_best_pose mode) or none (T' = 0)
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from numbers import Integral, Real
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "SCHEMA_VERSION",
    "EpisodeReport",
    "MetricsReport",
    "PolicyProbe",
    "TensorSpec",
    "TransitionBatch",
    "Weights",
    "from_flat",
    "to_flat",
]

#: Version of the message layouts; bump on any change of fields or meaning.
SCHEMA_VERSION = 3

_TRANSITION_FLOATS = ("obs", "next_obs", "action", "reward")
_TRANSITION_FLAGS = ("terminated", "truncated")
_PPO_FIELDS = ("log_prob", "value")
_EPISODE_DTYPES = {
    "episode_return": np.float64,
    "episode_length": np.int64,
    "episode_success": np.float32,
}
_REPORT_DTYPES = {
    "returns": np.float64,
    "lengths": np.int64,
    "successes": np.float32,
    "angle_errors": np.float32,
}


def _check_int(owner: str, name: str, value: Any, minimum: int) -> None:
    """ValueError unless ``value`` is an integer (not a bool) of at least ``minimum``."""
    if not isinstance(value, Integral) or isinstance(value, bool):
        raise ValueError(f"{owner}.{name} must be an int, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{owner}.{name} must be >= {minimum}, got {value}")


def _check_str(owner: str, name: str, value: Any) -> None:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{owner}.{name} must be a non-empty str, got {value!r}")


def _check_arrays(owner: str, obj: Any, expect: Mapping[str, tuple[tuple[int, ...], Any]]) -> None:
    """ValueError naming the first of ``expect``'s fields that is not such an array."""
    for name, (shape, dtype) in expect.items():
        a = getattr(obj, name)
        if not isinstance(a, np.ndarray):
            raise ValueError(f"{owner}.{name} must be a numpy array, got {type(a).__name__}")
        if a.dtype != dtype or a.shape != shape:
            raise ValueError(
                f"{owner}.{name} must be {np.dtype(dtype).name} of shape {shape}, "
                f"got {a.dtype.name} of shape {a.shape}"
            )


@dataclass(frozen=True)
class TransitionBatch:
    """``T x E`` transitions from one actor, acting with weights ``(incarnation, policy_version)``.

    ``policy_version`` is ``-1`` for steps taken with uniform random
    warm-up actions (no policy involved). ``seq`` is the actor's batch counter
    (``first_seq, first_seq + 1, ...`` per ``(actor_id, actor_start)``, with
    ``0 <= first_seq <= seq``; ``0 <= actor_start < 2**53``). See the module
    docstring for the arrays.
    """

    actor_id: str
    policy_version: int
    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    log_prob: np.ndarray | None = None
    value: np.ndarray | None = None
    episode_return: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float64))
    episode_length: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    episode_success: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    seq: int = 0
    incarnation: int = 0
    actor_start: int = 0
    first_seq: int = 0

    def __post_init__(self) -> None:
        self.validate()

    @property
    def n_steps(self) -> int:
        """``T``, steps per env."""
        return int(self.reward.shape[0])

    @property
    def n_envs(self) -> int:
        """``E``, envs stepped together."""
        return int(self.reward.shape[1])

    @property
    def size(self) -> int:
        """``T * E`` transitions."""
        return int(self.reward.size)

    def validate(self) -> None:
        """ValueError naming the first field whose type, dtype, shape or value is wrong."""
        owner = "TransitionBatch"
        _check_str(owner, "actor_id", self.actor_id)
        _check_int(owner, "policy_version", self.policy_version, -1)
        _check_int(owner, "first_seq", self.first_seq, 0)
        _check_int(owner, "seq", self.seq, self.first_seq)
        _check_int(owner, "incarnation", self.incarnation, 0)
        _check_int(owner, "actor_start", self.actor_start, 0)
        if self.actor_start >= 2**53:
            raise ValueError(f"{owner}.actor_start must be < 2**53, got {self.actor_start}")
        for name in ("reward", "obs", "action", "episode_return"):
            a = getattr(self, name)
            if not isinstance(a, np.ndarray):
                raise ValueError(f"{owner}.{name} must be a numpy array, got {type(a).__name__}")
        if self.reward.ndim != 2:
            raise ValueError(f"reward must be (T, E), got shape {self.reward.shape}")
        T, E = self.reward.shape
        obs_shape = self.obs.shape[2:]
        expect: dict[str, tuple[tuple[int, ...], Any]] = {
            "obs": ((T, E, *obs_shape), np.float32),
            "next_obs": ((T, E, *obs_shape), np.float32),
            "reward": ((T, E), np.float32),
            "terminated": ((T, E), np.bool_),
            "truncated": ((T, E), np.bool_),
        }
        if self.action.ndim != 3:
            raise ValueError(f"action must be (T, E, action_dim), got shape {self.action.shape}")
        expect["action"] = ((T, E, self.action.shape[2]), np.float32)
        if (self.log_prob is None) != (self.value is None):
            raise ValueError("log_prob and value come together (PPO) or not at all")
        if self.log_prob is not None:
            expect["log_prob"] = ((T, E), np.float32)
            expect["value"] = ((T, E), np.float32)
        k = self.episode_return.shape[0] if self.episode_return.ndim == 1 else -1
        for name, dtype in _EPISODE_DTYPES.items():
            expect[name] = ((k,), dtype)
        _check_arrays(owner, self, expect)

    def header(self) -> dict[str, Any]:
        """The JSON part: schema version, who sent it (its stream and batch number), which
        weights."""
        return {
            "schema_version": SCHEMA_VERSION,
            "actor_id": self.actor_id,
            "actor_start": int(self.actor_start),
            "first_seq": int(self.first_seq),
            "seq": int(self.seq),
            "policy_version": int(self.policy_version),
            "incarnation": int(self.incarnation),
        }

    def arrays(self) -> dict[str, np.ndarray]:
        """The array part, in a fixed order (absent PPO fields left out)."""
        names = [*_TRANSITION_FLOATS, *_TRANSITION_FLAGS]
        if self.log_prob is not None:
            names += list(_PPO_FIELDS)
        names += list(_EPISODE_DTYPES)
        return {name: getattr(self, name) for name in names}

    def as_time_major(self) -> dict[str, Any]:
        """The arrays plus ``policy_version``: the segment :meth:`bpp.algos.PPO.add` takes."""
        out: dict[str, Any] = {
            k: v for k, v in self.arrays().items() if not k.startswith("episode_")
        }
        out["policy_version"] = self.policy_version
        return out

    def as_flat(self) -> dict[str, np.ndarray]:
        """``T * E`` rows (time-major order): what :meth:`bpp.algos.SAC.add` takes."""
        n = self.size
        return {
            "obs": self.obs.reshape(n, *self.obs.shape[2:]),
            "action": self.action.reshape(n, -1),
            "reward": self.reward.reshape(n),
            "next_obs": self.next_obs.reshape(n, *self.next_obs.shape[2:]),
            "terminated": self.terminated.reshape(n),
            "truncated": self.truncated.reshape(n),
        }


@dataclass(frozen=True)
class TensorSpec:
    """Where one state-dict tensor lives in a flat buffer: ``data[offset : offset + numel]``."""

    name: str
    shape: tuple[int, ...]
    offset: int

    @property
    def numel(self) -> int:
        """Number of elements (exact: Python integers, no int64 overflow)."""
        return math.prod(self.shape)


@dataclass(frozen=True)
class Weights:
    """A policy's parameters as one flat float32 buffer plus a manifest.

    ``data`` is ``(total,)`` float32; tensor ``spec.name`` is
    ``data[spec.offset : spec.offset + spec.numel].reshape(spec.shape)``. The
    manifest covers the buffer exactly, in order, without gaps.

    ``version`` grows within one learner ``incarnation``; an actor takes
    weights whose :attr:`stamp` ``(incarnation, version)`` is greater than the
    one it holds, so a restarted learner's version 0 supersedes the old
    learner's last version.
    """

    version: int
    manifest: tuple[TensorSpec, ...]
    data: np.ndarray
    incarnation: int = 0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """ValueError if the buffer is not float32 1-D or the manifest does not tile it."""
        if not isinstance(self.data, np.ndarray) or self.data.dtype != np.float32:
            raise ValueError("Weights.data must be a float32 numpy array")
        if self.data.ndim != 1:
            raise ValueError(f"Weights.data must be 1-D, got shape {self.data.shape}")
        _check_int("Weights", "version", self.version, 0)
        _check_int("Weights", "incarnation", self.incarnation, 0)
        offset = 0
        names = set()
        for spec in self.manifest:
            if spec.name in names:
                raise ValueError(f"Weights manifest names {spec.name!r} twice")
            names.add(spec.name)
            if spec.offset != offset or any(s < 0 for s in spec.shape):
                raise ValueError(
                    f"Weights manifest entry {spec.name!r} at offset {spec.offset} with shape "
                    f"{spec.shape}; expected offset {offset} and non-negative sizes"
                )
            offset += spec.numel
        if offset != self.data.size:
            raise ValueError(
                f"Weights manifest covers {offset} floats but the buffer has {self.data.size}"
            )

    @property
    def stamp(self) -> tuple[int, int]:
        """``(incarnation, version)``: weights with a greater stamp supersede (lexicographic)."""
        return (int(self.incarnation), int(self.version))

    def header(self) -> dict[str, Any]:
        """The JSON part: schema version, incarnation, version, manifest."""
        return {
            "schema_version": SCHEMA_VERSION,
            "version": int(self.version),
            "incarnation": int(self.incarnation),
            "manifest": [
                {"name": s.name, "shape": list(s.shape), "offset": s.offset} for s in self.manifest
            ],
        }

    def arrays(self) -> dict[str, np.ndarray]:
        return {"data": self.data}

    @property
    def nbytes(self) -> int:
        return int(self.data.nbytes)


@dataclass(frozen=True)
class EpisodeReport:
    """``K`` episodes that one actor finished, for training statistics or an evaluation.

    ``kind`` is ``"train"`` (episodes of the training envs) or ``"eval"``
    (mode-action evaluation episodes); ``step`` is the sender's env-step count
    when it sent the report; ``(incarnation, policy_version)`` names the
    weights that acted (``policy_version = -1``: warm-up actions). Arrays: see
    the module docstring.
    """

    actor_id: str
    kind: Literal["train", "eval"]
    step: int
    policy_version: int
    incarnation: int
    returns: np.ndarray
    lengths: np.ndarray
    successes: np.ndarray
    angle_errors: np.ndarray

    def __post_init__(self) -> None:
        self.validate()

    @property
    def size(self) -> int:
        """``K``, episodes reported."""
        return int(self.returns.shape[0])

    def validate(self) -> None:
        """ValueError naming the first field whose type, dtype, shape or value is wrong."""
        owner = "EpisodeReport"
        _check_str(owner, "actor_id", self.actor_id)
        if self.kind not in ("train", "eval"):
            raise ValueError(f"{owner}.kind must be 'train' or 'eval', got {self.kind!r}")
        _check_int(owner, "step", self.step, 0)
        _check_int(owner, "policy_version", self.policy_version, -1)
        _check_int(owner, "incarnation", self.incarnation, 0)
        if not isinstance(self.returns, np.ndarray):
            raise ValueError(f"{owner}.returns must be a numpy array, got {type(self.returns)}")
        k = self.returns.shape[0] if self.returns.ndim == 1 else -1
        _check_arrays(owner, self, {name: ((k,), dtype) for name, dtype in _REPORT_DTYPES.items()})

    def header(self) -> dict[str, Any]:
        """The JSON part: schema version, sender, kind, step and weights stamp."""
        return {
            "schema_version": SCHEMA_VERSION,
            "actor_id": self.actor_id,
            "kind": self.kind,
            "step": int(self.step),
            "policy_version": int(self.policy_version),
            "incarnation": int(self.incarnation),
        }

    def arrays(self) -> dict[str, np.ndarray]:
        """The array part, in a fixed order."""
        return {name: getattr(self, name) for name in _REPORT_DTYPES}


@dataclass(frozen=True)
class MetricsReport:
    """Named scalar metrics of one ``source`` (``"learner"``, ``"actor3"``) at ``step``.

    ``wall_time`` is unix seconds. ``values`` maps names to floats; NaN and
    inf are allowed here (the wire carries both as ``null``, which decodes to
    NaN). The constructor stores ``values`` as a fresh ``dict[str, float]``.
    """

    source: str
    step: int
    wall_time: float
    values: dict[str, float]

    def __post_init__(self) -> None:
        if isinstance(self.values, Mapping):
            object.__setattr__(self, "values", dict(self.values))
        self.validate()
        object.__setattr__(self, "values", {k: float(v) for k, v in self.values.items()})

    def validate(self) -> None:
        """ValueError naming the first field whose type or value is wrong."""
        owner = "MetricsReport"
        _check_str(owner, "source", self.source)
        _check_int(owner, "step", self.step, 0)
        if not isinstance(self.wall_time, Real) or not math.isfinite(self.wall_time):
            raise ValueError(f"{owner}.wall_time must be a finite float, got {self.wall_time!r}")
        if not isinstance(self.values, dict):
            raise ValueError(f"{owner}.values must be a dict, got {type(self.values).__name__}")
        for name, value in self.values.items():
            if not isinstance(name, str) or not name:
                raise ValueError(f"{owner}.values keys must be non-empty str, got {name!r}")
            if not isinstance(value, Real) or isinstance(value, bool):
                raise ValueError(
                    f"{owner}.values[{name!r}] must be a real number, got {type(value).__name__}"
                )

    def header(self) -> dict[str, Any]:
        """The JSON part (non-finite values as ``None``)."""
        return {
            "schema_version": SCHEMA_VERSION,
            "source": self.source,
            "step": int(self.step),
            "wall_time": float(self.wall_time),
            "values": {k: (float(v) if math.isfinite(v) else None) for k, v in self.values.items()},
        }


#: Largest ``| 1 - ||q|| |`` of a probe's quaternions (float32 rounding of normalised ones).
PROBE_UNIT_TOLERANCE = 1e-4
#: Dispersion sizes by head family.
PROBE_DISPERSIONS = {"bingham": 3, "gaussian": 4, "tangent": 3}
#: A probe's arrays, in their order on the wire.
PROBE_ARRAYS = ("samples", "mode", "target", "dispersion", "ee_achieved", "ee_target")


@dataclass(frozen=True)
class PolicyProbe:
    """The policy's rotation distribution at a fixed probe observation, at one evaluation.

    ``head`` is ``"bingham"``, ``"gaussian"`` or ``"tangent"`` (the family of the
    rotation part); ``step``, ``policy_version`` and ``incarnation`` say when and which
    weights. Arrays: see the module docstring. Every quaternion has unit norm
    within :data:`PROBE_UNIT_TOLERANCE`.
    """

    source: str
    step: int
    policy_version: int
    incarnation: int
    head: Literal["bingham", "gaussian", "tangent"]
    samples: np.ndarray
    mode: np.ndarray
    target: np.ndarray
    dispersion: np.ndarray
    ee_achieved: np.ndarray = field(default_factory=lambda: np.zeros((0, 7), np.float32))
    ee_target: np.ndarray = field(default_factory=lambda: np.zeros((0, 7), np.float32))

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """ValueError naming the first field whose type, dtype, shape or value is wrong."""
        owner = "PolicyProbe"
        _check_str(owner, "source", self.source)
        _check_int(owner, "step", self.step, 0)
        _check_int(owner, "policy_version", self.policy_version, 0)
        _check_int(owner, "incarnation", self.incarnation, 0)
        if self.head not in PROBE_DISPERSIONS:
            raise ValueError(
                f"{owner}.head must be one of {', '.join(PROBE_DISPERSIONS)}, got {self.head!r}"
            )
        for name in ("samples", "target", "ee_achieved", "ee_target"):
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.ndim != 2:
                raise ValueError(f"{owner}.{name} must be a 2-D numpy array")
        s, k = self.samples.shape[0], self.target.shape[0]
        if s < 1 or k > 1:
            raise ValueError(f"{owner} needs >= 1 sample and at most 1 target, got {s} and {k}")
        t, t_target = self.ee_achieved.shape[0], self.ee_target.shape[0]
        if t_target not in (0, t):
            raise ValueError(f"{owner}.ee_target has {t_target} poses, ee_achieved {t}")
        d = PROBE_DISPERSIONS[self.head]
        _check_arrays(
            owner,
            self,
            {
                "samples": ((s, 4), np.float32),
                "mode": ((4,), np.float32),
                "target": ((k, 4), np.float32),
                "dispersion": ((d,), np.float32),
                "ee_achieved": ((t, 7), np.float32),
                "ee_target": ((t_target, 7), np.float32),
            },
        )
        for name in PROBE_ARRAYS:
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"{owner}.{name} holds NaN or inf")
        for name, q in self.quaternions().items():
            norm = np.linalg.norm(q.astype(np.float64), axis=-1)
            if norm.size and np.abs(norm - 1).max() > PROBE_UNIT_TOLERANCE:
                raise ValueError(f"{owner}.{name} holds quaternions that are not unit")
        z = self.dispersion
        if self.head == "bingham" and not (z[0] <= z[1] <= z[2] <= 0):
            raise ValueError(f"{owner}.dispersion (Bingham z) must be ascending and <= 0, got {z}")
        if self.head in ("gaussian", "tangent") and not (z > 0).all():
            raise ValueError(f"{owner}.dispersion (Gaussian stds) must be > 0, got {z}")

    def header(self) -> dict[str, Any]:
        """The JSON part: schema version, sender, step, weights stamp, head family."""
        return {
            "schema_version": SCHEMA_VERSION,
            "source": self.source,
            "step": int(self.step),
            "policy_version": int(self.policy_version),
            "incarnation": int(self.incarnation),
            "head": self.head,
        }

    def arrays(self) -> dict[str, np.ndarray]:
        """The array part, in a fixed order."""
        return {name: getattr(self, name) for name in PROBE_ARRAYS}

    def quaternions(self) -> dict[str, np.ndarray]:
        """Every array of quaternions, which must be unit, by name."""
        return {
            "samples": self.samples,
            "mode": self.mode,
            "target": self.target,
            "ee_achieved": self.ee_achieved[:, 3:],
            "ee_target": self.ee_target[:, 3:],
        }


def to_flat(state_dict: Mapping[str, Tensor], version: int, incarnation: int = 0) -> Weights:
    """Pack a module's ``state_dict`` (all float32 tensors) into :class:`Weights`.

    The buffer is a copy: later updates of the module do not change it.
    """
    manifest = []
    offset = 0
    for name, t in state_dict.items():
        if not isinstance(t, Tensor) or t.dtype != torch.float32:
            raise ValueError(f"state_dict entry {name!r} is not a float32 tensor; cannot flatten")
        manifest.append(TensorSpec(name, tuple(int(s) for s in t.shape), offset))
        offset += t.numel()
    data = np.empty(offset, dtype=np.float32)
    for spec, t in zip(manifest, state_dict.values(), strict=True):
        data[spec.offset : spec.offset + spec.numel] = t.detach().reshape(-1).cpu().numpy()
    return Weights(version=version, manifest=tuple(manifest), data=data, incarnation=incarnation)


def from_flat(weights: Weights) -> dict[str, Tensor]:
    """The state dict packed in ``weights``: fresh float32 tensors (not views of the buffer)."""
    out = {}
    for spec in weights.manifest:
        chunk = weights.data[spec.offset : spec.offset + spec.numel]
        out[spec.name] = torch.from_numpy(chunk.copy()).reshape(spec.shape)
    return out
