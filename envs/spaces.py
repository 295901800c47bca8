"""The spaces of an environment, from its config alone: no simulator is built.

A learner needs the observation shape and the action space of the envs its
actors step, but not the envs: a ManiSkill learner need not load a SAPIEN
scene. :func:`spaces_from_config` gives what ``make_from_config(config)``
would report for one env. The ManiSkill state sizes are those of the pinned
mani-skill release; ``tests/test_maniskill.py`` checks them against the real
envs.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from envs.factory import WAHBA, EnvConfig
from envs.maniskill.config import resolve_workspace
from envs.maniskill.layout import POSE_ACTION_DIM, POSE_ACTION_LAYOUT
from envs.wahba import wahba_action_space, wahba_observation_space

__all__ = ["REACH_RELATIVE_DIM", "STATE_OBS_DIM", "action_quaternion_slot", "spaces_from_config"]

#: Size of the ``obs_mode="state"`` observation of each ManiSkill task (mani-skill 3.0.1);
#: ReachPose-v1's with ``relative_observation`` off (on adds :data:`REACH_RELATIVE_DIM`).
STATE_OBS_DIM = {
    "ReachPose-v1": 32,
    "PickCube-v1": 42,
    "LiftPegUpright-v1": 32,
    "PegInsertionSide-v1": 43,
}
#: ReachPose-v1's ``target_minus_tcp``: a position difference and a quaternion.
REACH_RELATIVE_DIM = 7


def spaces_from_config(config: EnvConfig) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """``(observation_space, action_space)`` of one env of ``config`` (no batch dimension).

    Wahba: the ``(2, 3, N)`` vector pairs and a quaternion. ManiSkill: the
    state vector and the 8-D pose action, whose translation bounds are the
    workspace in ``next_best_pose`` mode and ``[-1, 1]`` in ``delta`` mode.
    """
    if config.name == WAHBA:
        return wahba_observation_space(config.wahba), wahba_action_space()
    obs_dim = STATE_OBS_DIM[config.name]
    if config.name == "ReachPose-v1" and config.maniskill.reach_pose.relative_observation:
        obs_dim += REACH_RELATIVE_DIM
    obs = gym.spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float32)
    low = np.full(POSE_ACTION_DIM, -1.0, dtype=np.float32)
    high = np.full(POSE_ACTION_DIM, 1.0, dtype=np.float32)
    if config.resolved_action_mode == "next_best_pose":
        box_low, box_high = resolve_workspace(config.name, config.maniskill)
        low[POSE_ACTION_LAYOUT.translation] = box_low
        high[POSE_ACTION_LAYOUT.translation] = box_high
    return obs, gym.spaces.Box(low, high, dtype=np.float32)


def action_quaternion_slot(config: EnvConfig) -> slice:
    """Where an env of ``config`` reads the rotation's quaternion in an action: the whole
    4-D action on Wahba, :data:`~envs.maniskill.layout.POSE_ACTION_LAYOUT`'s on the pose tasks.

    A head that writes a quaternion writes it here (``tests/test_config.py`` checks that
    the two agree for every head kind an env accepts);
    a box head over the whole action leaves it to the env to read it from here.
    """
    return slice(0, 4) if config.name == WAHBA else POSE_ACTION_LAYOUT.quaternion
