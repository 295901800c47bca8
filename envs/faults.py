"""Fault injection: an environment whose ``step`` raises, to exercise recovery.

Physics engines crash in long runs. ``env.fault_at_step: N`` in a run config
makes every environment :func:`envs.make_from_config` builds raise
:class:`InjectedFaultError` from its ``N``-th ``step`` call (counted per built
env, from 1), so an actor's recovery (rebuild the env, drop the episode in
flight, count it, go on) can be tested on a real process. An env built
afresh counts from 1 again, so a run with ``fault_at_step: N`` fails every
``N`` steps of each env. Leave it unset (the default) in real runs.
"""

from __future__ import annotations

from typing import Any

__all__ = ["FaultyEnv", "InjectedFaultError"]


class InjectedFaultError(RuntimeError):
    """The failure ``env.fault_at_step`` asked for."""


class FaultyEnv:
    """``env`` (a gymnasium env or a :class:`~envs.WahbaBatch`) whose ``fail_at``-th
    ``step`` raises :class:`InjectedFaultError`; every other attribute is ``env``'s.

    ``unwrapped`` is the innermost env, as for a ``gymnasium.Wrapper``.
    """

    def __init__(self, env: Any, fail_at: int) -> None:
        if fail_at < 1:
            raise ValueError(f"fail_at counts step calls from 1, got {fail_at}")
        self.env = env
        self.fail_at = fail_at
        self.calls = 0

    @property
    def unwrapped(self) -> Any:
        return getattr(self.env, "unwrapped", self.env)

    def step(self, action: Any) -> Any:
        self.calls += 1
        if self.calls == self.fail_at:
            raise InjectedFaultError(f"injected failure at step {self.calls} (env.fault_at_step)")
        return self.env.step(action)

    def reset(self, **kwargs: Any) -> Any:
        return self.env.reset(**kwargs)

    def close(self) -> None:
        self.env.close()

    def __getattr__(self, name: str) -> Any:
        if name == "env":  # not set yet (during unpickling or a failed __init__)
            raise AttributeError(name)
        return getattr(self.env, name)
