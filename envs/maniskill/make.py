"""Build a ManiSkill3 pose task, headless on the CPU, behind the pose action adapter."""

from __future__ import annotations

import inspect
from typing import Any

import gymnasium as gym

from envs.maniskill.config import MANISKILL_TASKS, ManiSkillConfig
from envs.maniskill.pose_action import CONTROL_MODES, ActionMode, PoseActionEnv
from envs.maniskill.vulkan import VulkanUnavailableError, require_vulkan_device

__all__ = ["DEFAULT_TARGETS_PER_EPISODE", "episode_steps", "make_pose_env", "maniskill_kwargs"]

#: Episode length of next_best_pose mode (targets) when the config leaves it unset: a few
#: more than the scripted policy needs (ReachPose-v1 1, PickCube-v1 4), 10 elsewhere.
DEFAULT_TARGETS_PER_EPISODE = {"ReachPose-v1": 5, "PickCube-v1": 8}


def _accepts(task: str, argument: str) -> bool:
    """Whether the ManiSkill task class takes ``argument`` in its constructor."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    return argument in inspect.signature(REGISTERED_ENVS[task].cls.__init__).parameters


def episode_steps(task: str, action_mode: ActionMode, config: ManiSkillConfig) -> tuple[int, int]:
    """``(agent steps, control steps)`` per episode for ``task`` in ``action_mode``."""
    import mani_skill.envs  # noqa: F401  (registers the stock tasks' limits)

    import envs.maniskill.reach_pose  # noqa: F401

    if action_mode == "delta":
        steps = config.max_episode_steps or gym.spec(task).max_episode_steps
        return steps, steps
    steps = config.max_episode_steps or DEFAULT_TARGETS_PER_EPISODE.get(task, 10)
    return steps, steps * config.pose_action.hold_steps


def maniskill_kwargs(task: str, action_mode: ActionMode, config: ManiSkillConfig) -> dict[str, Any]:
    """The ``gym.make(task, **kwargs)`` arguments of the ManiSkill env behind the adapter.

    State observations, CPU sim, CPU render, one env, the controller of
    ``action_mode``; the benchmark builds its raw baseline from the same.
    """
    _, control_steps = episode_steps(task, action_mode, config)
    kwargs: dict[str, Any] = {
        "obs_mode": "state",
        "sim_backend": "cpu",
        "render_backend": "cpu",
        "control_mode": CONTROL_MODES[action_mode],
        "reward_mode": config.reward_mode,
        "num_envs": 1,
        # Re-seed every reset from the first seed, so a seed fixes all episodes.
        "enhanced_determinism": True,
        "max_episode_steps": control_steps,
    }
    if _accepts(task, "robot_init_qpos_noise"):  # PegInsertionSide-v1 has its own
        kwargs["robot_init_qpos_noise"] = config.robot_init_qpos_noise
    if task == "ReachPose-v1":
        kwargs["task_config"] = config.reach_pose
    return kwargs


def make_pose_env(
    task: str, action_mode: ActionMode, config: ManiSkillConfig, seed: int | None = None
) -> PoseActionEnv:
    """``task`` with state observations, CPU sim and CPU render, driven by 8-D pose actions.

    Raises ``ValueError`` for an unknown task or mode,
    :class:`~envs.maniskill.vulkan.VulkanUnavailableError` (saying what to
    install) when SAPIEN finds no Vulkan device, and ``RuntimeError`` naming the
    task when building or resetting it fails.
    """
    if task not in MANISKILL_TASKS:
        raise ValueError(f"unknown ManiSkill task {task!r}; allowed: {', '.join(MANISKILL_TASKS)}")
    if action_mode not in CONTROL_MODES:
        raise ValueError(
            f"{task}: action_mode must be one of {sorted(CONTROL_MODES)}, got {action_mode!r}"
        )
    require_vulkan_device()
    steps, _ = episode_steps(task, action_mode, config)
    kwargs = maniskill_kwargs(task, action_mode, config)
    try:
        env = gym.make(task, **kwargs)
    except Exception as err:
        if "vk::" in str(err):
            raise VulkanUnavailableError(f"{task}: {err}") from err
        raise RuntimeError(f"creating ManiSkill task {task!r} failed: {err}") from err
    return PoseActionEnv(env, task, action_mode, config, steps, seed)
