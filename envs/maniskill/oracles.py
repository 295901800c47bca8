"""Scripted policies that solve ReachPose-v1 and PickCube-v1 through the pose adapter.

They read the task's state (privileged: target, cube and goal poses) from the
env, and act only through :meth:`PoseActionEnv.step` with 8-D pose actions, so
they show that a task is solvable through our interfaces and give reference
returns (tests, ``python -m benchmarks.tasks``). One class per task; each is called
once per step with the env and returns the next action.

- **ReachPose** ``next_best_pose``: the target pose itself. ``delta``: move
  straight at the target, at most 0.1 m and 0.099 rad a step.
- **PickCube** (both modes) follows its waypoints: above the cube (5 cm)
  with the gripper open, down to the cube, close the gripper, carry the cube to
  the goal. In ``next_best_pose`` that is three actions, because an action
  moves the arm first and then the gripper: above the cube, down to it and
  close, carry. In ``delta`` the TCP is driven to each waypoint in turn and the
  script moves on within 5 mm.
  :class:`PickCubeHover` does the same but stops ``hover_height`` above the
  goal, the policy that out-earned success under PickCube's raw dense reward.

Grasp orientation: gripper down (TCP z along base -z), turned about z by the
cube's yaw folded into ``[-45, 45)`` degrees (the cube is square).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from envs.maniskill.layout import POSE_ACTION_LAYOUT
from envs.maniskill.pose_action import PoseActionEnv

__all__ = ["PickCubeHover", "PickCubeOracle", "ReachPoseOracle", "oracle_for", "run_episode"]

_L = POSE_ACTION_LAYOUT
_OPEN, _CLOSED = 1.0, -1.0
#: A delta waypoint counts as reached within this distance (m).
_WAYPOINT_TOLERANCE = 0.005
#: Control steps the delta script waits with the gripper closing.
_CLOSE_STEPS = 8


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def _conjugate(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _action(position: np.ndarray, q: np.ndarray, gripper: float) -> np.ndarray:
    a = np.zeros(_L.dim, dtype=np.float64)
    a[_L.translation], a[_L.quaternion], a[_L.gripper] = position, q, gripper
    return a


def _delta_towards(
    env: PoseActionEnv, position: np.ndarray, q: np.ndarray, gripper: float
) -> np.ndarray:
    """A delta action that moves the TCP straight at ``(position, q)``."""
    p_tcp, q_tcp = env.tcp_pose_at_base()
    step = np.clip((position - p_tcp) / 0.1, -1.0, 1.0)
    turn = _quat_mul(q, _conjugate(np.asarray(q_tcp)))  # base frame: R* = turn R_tcp
    return _action(step, turn, gripper)


def _base_pose(env: PoseActionEnv, world_p: np.ndarray, world_q: np.ndarray | None = None) -> Any:
    """A world-frame position (and quaternion) in the robot's base frame."""
    import sapien

    base = env._root_link.entity_pose
    pose = base.inv() * sapien.Pose(p=world_p, q=world_q if world_q is not None else [1, 0, 0, 0])
    return pose


class ReachPoseOracle:
    """ReachPose-v1: send the target (next_best_pose) or move straight at it (delta)."""

    def __call__(self, env: PoseActionEnv) -> np.ndarray:
        task = env.env.unwrapped
        position = task._target_p[0].double().numpy()
        q = task._target_q[0].double().numpy()
        if env.action_mode == "next_best_pose":
            return _action(position, q, _OPEN)
        return _delta_towards(env, position, q, _OPEN)


class PickCubeOracle:
    """PickCube-v1: above the cube, down, close, to the goal (module docstring).

    Args:
        hover_height: stop this far (m) above the goal instead of at it.
    """

    def __init__(self, hover_height: float = 0.0) -> None:
        self.hover_height = hover_height
        self._stage = 0
        self._closing = 0
        self._plan: list[tuple[np.ndarray, np.ndarray, float]] = []

    def _waypoints(self, env: PoseActionEnv) -> list[tuple[np.ndarray, np.ndarray, float]]:
        task = env.env.unwrapped
        cube = _base_pose(env, task.cube.pose.p[0].numpy(), task.cube.pose.q[0].numpy())
        goal = _base_pose(env, task.goal_site.pose.p[0].numpy())
        w, x, y, z = cube.q
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        yaw = (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4
        down = np.array([0.0, 1.0, 0.0, 0.0])
        q = _quat_mul(np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]), down)
        above = cube.p + np.array([0.0, 0.0, 0.05])
        carry = goal.p + np.array([0.0, 0.0, self.hover_height])
        return [(above, q, _OPEN), (cube.p, q, _OPEN), (cube.p, q, _CLOSED), (carry, q, _CLOSED)]

    def __call__(self, env: PoseActionEnv) -> np.ndarray:
        if env._steps == 0:  # a new episode: plan from its cube and goal
            self._stage, self._closing = 0, 0
            self._plan = self._waypoints(env)
        if env.action_mode == "next_best_pose":
            # Down-and-close is one action there: skip the open-gripper descent.
            plan = [self._plan[0], *self._plan[2:]]
            position, q, gripper = plan[min(self._stage, len(plan) - 1)]
            self._stage += 1
            return _action(position, q, gripper)
        position, q, gripper = self._plan[min(self._stage, len(self._plan) - 1)]
        if self._stage == 2:  # closing: wait for the fingers
            self._closing += 1
            if self._closing >= _CLOSE_STEPS:
                self._stage += 1
        else:
            p_tcp, _ = env.tcp_pose_at_base()
            if np.linalg.norm(position - p_tcp) < _WAYPOINT_TOLERANCE and self._stage < 3:
                self._stage += 1
        return _delta_towards(env, position, q, gripper)


class PickCubeHover(PickCubeOracle):
    """PickCube-v1 script that carries the cube to ``hover_height`` (m) above the goal."""

    def __init__(self, hover_height: float = 0.04) -> None:
        super().__init__(hover_height)


def oracle_for(task: str) -> ReachPoseOracle | PickCubeOracle:
    """The scripted policy of ``task`` (ReachPose-v1 or PickCube-v1)."""
    if task == "ReachPose-v1":
        return ReachPoseOracle()
    if task == "PickCube-v1":
        return PickCubeOracle()
    raise ValueError(f"no scripted policy for {task!r}; there are ReachPose-v1 and PickCube-v1")


def run_episode(
    env: PoseActionEnv, policy: Callable[[PoseActionEnv], np.ndarray], seed: int
) -> tuple[float, dict[str, Any], bool, int]:
    """One episode of ``policy`` from ``env.reset(seed=seed)``: (return, the last step's
    info, whether it terminated, its length)."""
    env.reset(seed=seed)
    total, steps = 0.0, 0
    while True:
        _, reward, terminated, truncated, info = env.step(policy(env))
        total += reward
        steps += 1
        if terminated or truncated:
            return total, info, terminated, steps
