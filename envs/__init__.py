"""Environments: the paper's Wahba task and ManiSkill3 pose tasks, headless on CPU.

Build everything through :func:`make` (or :func:`make_from_config` with an
:class:`EnvConfig`); see ``envs/factory.py`` for what each name returns.
Importing ``envs`` registers ``bpp/Wahba-v0`` with gymnasium; ManiSkill and
our ``ReachPose-v1`` are imported and registered only when a ManiSkill task is
built (or by :func:`register_maniskill_envs`), because they load SAPIEN.
"""

import gymnasium as gym

from envs.factory import ENV_NAMES, WAHBA, EnvConfig, make, make_envs, make_from_config
from envs.maniskill.config import MANISKILL_TASKS, ManiSkillConfig
from envs.maniskill.layout import POSE_ACTION_DIM, POSE_ACTION_LAYOUT, PoseActionLayout
from envs.wahba import ROTATION_ACTION_DIM, WahbaBatch, WahbaConfig, WahbaEnv

__all__ = [
    "ENV_NAMES",
    "MANISKILL_TASKS",
    "POSE_ACTION_DIM",
    "POSE_ACTION_LAYOUT",
    "ROTATION_ACTION_DIM",
    "WAHBA",
    "EnvConfig",
    "ManiSkillConfig",
    "PoseActionLayout",
    "WahbaBatch",
    "WahbaConfig",
    "WahbaEnv",
    "make",
    "make_envs",
    "make_from_config",
    "register_envs",
    "register_maniskill_envs",
]


def register_envs() -> None:
    """Register ``bpp/Wahba-v0`` with gymnasium (idempotent; done on import)."""
    if WAHBA not in gym.registry:
        gym.register(id=WAHBA, entry_point="envs.wahba:WahbaEnv")


def register_maniskill_envs() -> None:
    """Register ManiSkill's stock tasks and ``ReachPose-v1`` (imports mani_skill)."""
    import mani_skill.envs  # noqa: F401

    import envs.maniskill.reach_pose  # noqa: F401


register_envs()
