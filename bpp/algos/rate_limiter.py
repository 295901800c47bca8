"""The replay learner's rate limiter, in the terms of Reverb's ``SampleToInsertRatio``.

Inserts are transitions received, samples are gradient steps. After ``T``
inserts the limiter calls for ``target(T)`` samples in all:

* ``0`` while ``T <= min_size_to_sample`` (SB3's ``learning_starts``);
* else ``floor(samples_per_insert * C)``, where ``C = P (T // P -
  min_size_to_sample // P)`` counts the inserts in whole periods of
  ``P = insert_period`` (SB3's ``train_freq * n_envs``; 1 counts every insert).
  A float ratio is rounded to 9 places first, so that ``1/3`` gives its sample
  at the 3rd insert; a :class:`~fractions.Fraction` (SB3's ``gradient_steps /
  P``) is exact.

``owed = max(0, target(T) - samples)``. A learner samples while
:meth:`RateLimiter.can_sample`, that is while it owes a step, and waits for data
otherwise. It takes data while :meth:`RateLimiter.can_insert`: while it owes
at most ``error_buffer`` samples (``None``: always). Reverb's error buffer is
a band on both sides of the ratio and blocks the insert that would leave it;
here samples can never run ahead of the ratio (nothing is owed then), and a
batch already received is taken whole while the count owed before it is
within the buffer, so ``owed`` can pass ``error_buffer`` by one batch's worth.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

__all__ = ["RateLimiter"]


@dataclass
class RateLimiter:
    """Holds samples per insert at ``samples_per_insert`` (see the module docstring).

    Args:
        samples_per_insert: samples (gradient steps) per insert (transition), > 0.
        min_size_to_sample: inserts before the first sample is due, >= 0.
        error_buffer: samples the learner may owe and still take data; None: no bound.
        insert_period: inserts count in whole periods of this many, >= 1.

    ``inserts`` and ``samples`` are the counts so far; :meth:`state_dict` holds them.
    """

    samples_per_insert: float | Fraction
    min_size_to_sample: int = 0
    error_buffer: int | None = None
    insert_period: int = 1
    inserts: int = field(default=0, compare=False)
    samples: int = field(default=0, compare=False)

    def __post_init__(self) -> None:
        if not (self.samples_per_insert > 0 and math.isfinite(self.samples_per_insert)):
            raise ValueError(
                f"samples_per_insert must be finite and > 0, got {self.samples_per_insert}"
            )
        if self.min_size_to_sample < 0:
            raise ValueError(f"min_size_to_sample must be >= 0, got {self.min_size_to_sample}")
        if self.error_buffer is not None and self.error_buffer < 0:
            raise ValueError(f"error_buffer must be >= 0 or None, got {self.error_buffer}")
        if self.insert_period < 1:
            raise ValueError(f"insert_period must be >= 1, got {self.insert_period}")
        self.load_state_dict({"inserts": self.inserts, "samples": self.samples})

    # ---- the policy -----------------------------------------------------------
    def target(self, inserts: int | None = None) -> int:
        """Samples called for in all after ``inserts`` (default: those so far);
        non-decreasing in ``inserts``."""
        t = self.inserts if inserts is None else inserts
        if t <= self.min_size_to_sample:
            return 0
        period = self.insert_period
        counted = period * (t // period - self.min_size_to_sample // period)
        due = self.samples_per_insert * counted
        if isinstance(due, float):
            due = round(due, 9)
        return math.floor(due)

    @property
    def owed(self) -> int:
        """Samples called for by now and not taken yet (never negative)."""
        return max(0, self.target() - self.samples)

    def can_sample(self, num_samples: int = 1) -> bool:
        """Whether ``num_samples`` more samples keep the learner at or behind the ratio."""
        return self.owed >= num_samples

    def can_insert(self) -> bool:
        """Whether the learner may take more data: it owes at most ``error_buffer``."""
        return self.error_buffer is None or self.owed <= self.error_buffer

    def achieved(self) -> float:
        """Samples per insert beyond ``min_size_to_sample`` so far (0 before any)."""
        beyond = self.inserts - self.min_size_to_sample
        return self.samples / beyond if beyond > 0 else 0.0

    # ---- the counts -----------------------------------------------------------
    def insert(self, n: int = 1) -> None:
        """Count ``n`` inserts."""
        if n < 0:
            raise ValueError(f"cannot insert a negative count, got {n}")
        self.inserts += n

    def sample(self, n: int = 1) -> None:
        """Count ``n`` samples (also those of a round that was rolled back: they are spent)."""
        if n < 0:
            raise ValueError(f"cannot sample a negative count, got {n}")
        self.samples += n

    def state_dict(self) -> dict[str, int]:
        """``{"inserts", "samples"}``: the counts; the policy is the config's."""
        return {"inserts": self.inserts, "samples": self.samples}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`'s counts; ValueError for a missing or negative one."""
        counts = {}
        for key in ("inserts", "samples"):
            value: Any = state.get(key)
            try:
                count = -1 if isinstance(value, bool) else operator.index(value)
            except TypeError:
                count = -1
            if count < 0:
                raise ValueError(
                    f"rate limiter state: {key} must be an integer >= 0, got {value!r}"
                )
            counts[key] = count
        self.inserts, self.samples = counts["inserts"], counts["samples"]
