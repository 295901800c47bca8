"""``envs.make``: the one way actors, tests and benchmarks build an environment.

Config-driven: :class:`EnvConfig` is the ``env:`` section of a training
config, and ``make(name, ...)`` is ``make_from_config(EnvConfig(name=name, ...))``.

What comes back (gymnasium API throughout, numpy, no batch dimension unless
``num_envs > 1``):

========================  ============  ===========================  ==================
name                      action_mode   returns                      action
========================  ============  ===========================  ==================
``bpp/Wahba-v0``          ``rotation``  ``WahbaEnv`` (num_envs 1)    ``(4,)`` quaternion
                                        ``WahbaBatch`` (num_envs B)  ``(B, 4)``
ManiSkill tasks           ``delta``,    ``PoseActionEnv``            ``(8,)`` pose,
(``MANISKILL_TASKS``)     ``next_best_                               ``POSE_ACTION_LAYOUT``
                          pose``
========================  ============  ===========================  ==================

An actor's environments come from :func:`make_envs`: one Wahba env or batch, or
``num_envs`` ManiSkill envs (each its own single-env CPU simulator, all in the
actor's process), which the actor steps in turn, with one batched policy call
for all of them.

Every env has ``observation_space`` and ``action_space`` (``Box``);
``WahbaBatch`` also has ``single_observation_space`` and
``single_action_space``. ``reset()`` gives ``(obs, info)`` and ``step(a)``
gives ``(obs, reward, terminated, truncated, info)``: float32 observations,
float rewards, bool flags (arrays of them for a batch). ``seed`` fixes the
first ``reset()`` and, through it, every later episode (for ManiSkill, bit for
bit from a freshly built env; see ``envs/maniskill/pose_action.py``).
"""

from __future__ import annotations

from typing import Literal

import gymnasium as gym
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from envs.faults import FaultyEnv
from envs.maniskill.config import MANISKILL_TASKS, ManiSkillConfig
from envs.wahba import WahbaBatch, WahbaConfig, WahbaEnv

__all__ = ["ENV_NAMES", "WAHBA", "EnvConfig", "make", "make_envs", "make_from_config"]

#: The Wahba task's id (also registered with gymnasium).
WAHBA = "bpp/Wahba-v0"
#: Every name ``make`` accepts.
ENV_NAMES = (WAHBA, *MANISKILL_TASKS)

ActionModeName = Literal["rotation", "delta", "next_best_pose"]
_MODES = {WAHBA: ("rotation",), **{task: ("delta", "next_best_pose") for task in MANISKILL_TASKS}}


class EnvConfig(BaseModel):
    """Which environment to build and how (the ``env:`` section of a training config)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(WAHBA, description=f"Environment id, one of: {', '.join(ENV_NAMES)}.")
    action_mode: ActionModeName | None = Field(
        None,
        description=(
            "'rotation' (Wahba: a quaternion), or for ManiSkill tasks 'delta' "
            "(per-step pose change) or 'next_best_pose' (absolute target pose). "
            "None: the task's first mode (rotation for Wahba, delta otherwise)."
        ),
    )
    seed: int | None = Field(
        None, description="Seed of the first reset; with it every episode is reproducible."
    )
    num_envs: int = Field(
        1,
        ge=1,
        description=(
            "Envs per actor. Wahba: > 1 gives a WahbaBatch. ManiSkill: that many "
            "single-env CPU simulators in the actor's process, stepped in turn, the "
            "policy acting on all of them in one batch."
        ),
    )
    wahba: WahbaConfig = Field(default_factory=WahbaConfig, description="Wahba problem settings.")
    maniskill: ManiSkillConfig = Field(
        default_factory=ManiSkillConfig, description="ManiSkill task settings."
    )
    fault_at_step: int | None = Field(
        None,
        ge=1,
        description="Fault injection (tests of recovery): every built env raises "
        "InjectedFaultError from its N-th step call (envs/faults.py). None: never.",
    )

    @field_validator("name")
    @classmethod
    def _known_name(cls, name: str) -> str:
        if name not in ENV_NAMES:
            raise ValueError(f"unknown environment {name!r}; allowed: {', '.join(ENV_NAMES)}")
        return name

    @model_validator(mode="after")
    def _consistent(self) -> EnvConfig:
        allowed = _MODES[self.name]
        if self.action_mode is not None and self.action_mode not in allowed:
            raise ValueError(
                f"{self.name} has action modes {', '.join(allowed)}; got {self.action_mode!r}"
            )
        return self

    @property
    def resolved_action_mode(self) -> str:
        """``action_mode``, or the task's default when it is None."""
        return self.action_mode if self.action_mode is not None else _MODES[self.name][0]


def make_from_config(config: EnvConfig) -> gym.Env | WahbaBatch:
    """Build the environment ``config`` describes (see the module docstring); with
    ``fault_at_step`` set, wrapped in a :class:`envs.faults.FaultyEnv`. For a
    ManiSkill task that is one env whatever ``num_envs`` says (see :func:`make_envs`)."""
    env: gym.Env | WahbaBatch
    if config.name == WAHBA:
        if config.num_envs > 1:
            env = WahbaBatch(config.num_envs, config.wahba, seed=config.seed)
        else:
            env = WahbaEnv(config.wahba, seed=config.seed)
    else:
        # Imported here: it pulls in mani_skill and sapien, which Wahba users never need.
        from envs.maniskill.make import make_pose_env

        env = make_pose_env(config.name, config.resolved_action_mode, config.maniskill, config.seed)
    if config.fault_at_step is not None:
        return FaultyEnv(env, config.fault_at_step)  # type: ignore[return-value]
    return env


def make_envs(config: EnvConfig) -> WahbaBatch | list[gym.Env]:
    """An actor's environments: Wahba's one env or batch, or ``num_envs`` ManiSkill envs.

    Returns a :class:`WahbaBatch` for Wahba with ``num_envs > 1``, else a list
    (one ``WahbaEnv``, or ``num_envs`` ManiSkill envs built from ``config``; each
    actor reseeds every episode, so their shared constructor seed does not matter).
    """
    if config.name == WAHBA:
        env = make_from_config(config)
        return env if config.num_envs > 1 else [env]  # type: ignore[return-value]
    return [make_from_config(config) for _ in range(config.num_envs)]


def make(
    name: str,
    action_mode: ActionModeName | None = None,
    seed: int | None = None,
    num_envs: int = 1,
    **kwargs: object,
) -> gym.Env | WahbaBatch:
    """Build environment ``name``; ``kwargs`` are the other :class:`EnvConfig` fields.

    Example: ``make("PickCube-v1", action_mode="next_best_pose", seed=0,
    maniskill={"pose_action": {"hold_steps": 30}})``. Raises ``ValueError``
    (pydantic's ``ValidationError``) naming the allowed values for an unknown
    name, mode or field.
    """
    config = EnvConfig(name=name, action_mode=action_mode, seed=seed, num_envs=num_envs, **kwargs)
    return make_from_config(config)
