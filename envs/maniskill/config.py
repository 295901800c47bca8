"""Settings of the ManiSkill3 pose tasks (pydantic; embedded in ``envs.EnvConfig``).

Frames and units: positions are metres in the **robot base frame** (the
Panda's root link ``panda_link0``; its origin sits on the table surface, x
forward, z up), angles are degrees in configs and radians in code.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = [
    "DEFAULT_WORKSPACE",
    "MANISKILL_TASKS",
    "TASK_WORKSPACES",
    "ManiSkillConfig",
    "PoseActionConfig",
    "ReachPoseConfig",
    "resolve_workspace",
]

Vec3 = tuple[float, float, float]

#: The box (m, base frame) that TCP targets are clipped to where a task names none.
DEFAULT_WORKSPACE: tuple[Vec3, Vec3] = ((0.2, -0.5, 0.005), (0.85, 0.5, 0.7))

#: Each stock task's workspace: where its objects and goals can be, plus a 5 cm margin.
#: PickCube-v1 spawns the cube and the goal within 0.1 m of the world origin, which is
#: x = 0.615 in the base frame, and goals up to 0.32 m above the table; the TCP must be
#: able to reach down to the table to grasp. ReachPose-v1's box comes from its target
#: box and ``reach_pose.workspace_margin`` instead (:func:`resolve_workspace`).
TASK_WORKSPACES: dict[str, tuple[Vec3, Vec3]] = {
    "PickCube-v1": ((0.465, -0.15, 0.005), (0.765, 0.15, 0.37)),
}


def _check_box(low: Vec3, high: Vec3, what: str) -> None:
    if any(lo >= hi for lo, hi in zip(low, high, strict=True)):
        raise ValueError(f"{what}: every low must be below its high, got low={low}, high={high}")


class PoseActionConfig(BaseModel):
    """How the 8-D pose action is turned into controller commands (see ``pose_action.py``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    workspace_low: Vec3 | None = Field(
        None,
        description=(
            "Lower corner (m, base frame) of the box that TCP targets are clipped to. "
            "None: the task's own box (see resolve_workspace)."
        ),
    )
    workspace_high: Vec3 | None = Field(
        None,
        description="Upper corner of the workspace box (m, base frame); None: the task's own.",
    )
    hold_steps: int = Field(
        15,
        ge=1,
        description=(
            "next_best_pose: most control steps (50 ms each) one target is held for; "
            "the hold ends sooner once the joints settle. Reachable targets settled "
            "within 12 steps (docs/maniskill.md)."
        ),
    )
    settle_speed: float = Field(
        0.1,
        gt=0.0,
        description=(
            "next_best_pose: the hold ends once every joint is slower than this "
            "(rad/s, m/s for the fingers): the arm has reached its joint targets or "
            "is blocked (a grasped object, the table)."
        ),
    )
    ik_iterations: int = Field(
        30,
        ge=1,
        description=(
            "next_best_pose: iterations of each run of the damped least-squares IK "
            "(envs/maniskill/ik.py)."
        ),
    )
    position_tolerance: float = Field(
        0.01,
        gt=0.0,
        description=(
            "next_best_pose: TCP position error (m) within which the IK counts as "
            "converged (info['ik_converged']) and the target as reached."
        ),
    )
    rotation_tolerance_deg: float = Field(
        5.0,
        gt=0.0,
        description="next_best_pose: the same for the TCP rotation error (deg).",
    )

    @model_validator(mode="after")
    def _valid_box(self) -> PoseActionConfig:
        if (self.workspace_low is None) != (self.workspace_high is None):
            raise ValueError("workspace: give both workspace_low and workspace_high, or neither")
        if self.workspace_low is not None and self.workspace_high is not None:
            _check_box(self.workspace_low, self.workspace_high, "workspace")
        return self


class ReachPoseConfig(BaseModel):
    """``ReachPose-v1``: reach a random 6-D TCP pose."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    target_low: Vec3 = Field(
        (0.35, -0.2, 0.15), description="Lower corner (m, base frame) of target positions."
    )
    target_high: Vec3 = Field(
        (0.65, 0.2, 0.45), description="Upper corner (m, base frame) of target positions."
    )
    max_orientation_angle_deg: float = Field(
        90.0,
        gt=0.0,
        le=180.0,
        description=(
            "Targets are uniform (Haar) within this angle of the gripper-down "
            "orientation; 180 means uniform over all of SO(3)."
        ),
    )
    position_threshold: float = Field(
        0.025, gt=0.0, description="Success: TCP within this distance (m) of the target."
    )
    rotation_threshold_deg: float = Field(
        10.0, gt=0.0, description="Success: TCP rotation within this angle (deg) of the target."
    )
    rotation_weight: float = Field(
        0.1,
        ge=0.0,
        description=(
            "Weight of the rotation in the pose error e = distance_m + weight * chordal, "
            "chordal = 8(1-(q.q*)^2); dense reward -e, normalized dense 1 - tanh(k e)."
        ),
    )
    reward_steepness: float = Field(
        2.0,
        gt=0.0,
        description=(
            "k of the normalized dense reward 1 - tanh(k e). A random pose has e of "
            "about 0.6, where k = 5 (PickCube-v1's reaching term, on distance alone) "
            "flattens the reward to within 0.01 of its floor and leaves no gradient."
        ),
    )
    max_sampling_attempts: int = Field(
        100,
        ge=1,
        description=(
            "Targets the IK cannot reach within the joint limits are redrawn up to this many times."
        ),
    )
    workspace_margin: float = Field(
        0.05,
        ge=0.0,
        description=(
            "The default workspace (pose_action.workspace_*) is the target box grown by "
            "this (m) on every side."
        ),
    )
    relative_observation: bool = Field(
        True,
        description=(
            "Append target - TCP to the observation: the position difference (3) and "
            "the rotation q* (x) q_tcp^-1 (4, w >= 0), both in the base frame."
        ),
    )

    @model_validator(mode="after")
    def _valid_box(self) -> ReachPoseConfig:
        _check_box(self.target_low, self.target_high, "target box")
        return self


class ManiSkillConfig(BaseModel):
    """Settings shared by every ManiSkill task (always state obs, CPU sim, CPU render)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    reward_mode: Literal["normalized_dense", "dense", "sparse"] = Field(
        "normalized_dense",
        description=(
            "ManiSkill's reward: the task's dense reward scaled to [0, 1] (1 on success), "
            "its raw dense reward, or success (0/1)."
        ),
    )
    episode_end: Literal["success", "time_limit"] = Field(
        "success",
        description=(
            "'success': an episode ends on the task's success (or failure) and every "
            "reward is shifted by -1, so that each step before success costs and "
            "lingering never pays (needs reward_mode normalized_dense or sparse). "
            "'time_limit': episodes run to max_episode_steps whatever happens, with the "
            "reward unshifted (ManiSkill's own baselines' convention)."
        ),
    )
    max_episode_steps: int | None = Field(
        None,
        ge=1,
        description=(
            "Episode length in agent steps: control steps in delta mode, targets "
            "in next_best_pose mode. None: the task's registered limit (delta); in "
            "next_best_pose 5 targets for ReachPose-v1, 8 for PickCube-v1, 10 for the "
            "others."
        ),
    )
    robot_init_qpos_noise: float = Field(
        0.02,
        ge=0.0,
        description=(
            "Std (rad) of the noise on the Panda's rest joint angles (tasks that "
            "take it; PegInsertionSide-v1 keeps its own)."
        ),
    )
    pose_action: PoseActionConfig = Field(
        default_factory=PoseActionConfig, description="The pose action adapter."
    )
    reach_pose: ReachPoseConfig = Field(
        default_factory=ReachPoseConfig, description="Used by ReachPose-v1 only."
    )

    @model_validator(mode="after")
    def _success_must_pay(self) -> ManiSkillConfig:
        if self.episode_end == "success" and self.reward_mode == "dense":
            raise ValueError(
                "reward_mode 'dense' with episode_end 'success': a task's dense reward is "
                "positive, so ending the episode on success pays less than lingering "
                "beside it (PickCube-v1: hovering over the goal out-earns placing the "
                "cube). Use reward_mode 'normalized_dense' (shifted to [-1, 0]) or "
                "'sparse', or episode_end 'time_limit'."
            )
        return self

    @property
    def reward_offset(self) -> float:
        """Added to every reward: -1 when success ends the episode (the reward's maximum,
        reached on success), so that each step before success costs; else 0."""
        return -1.0 if self.episode_end == "success" else 0.0


#: ManiSkill tasks that ``envs.make`` builds; all ship their assets inside mani_skill.
MANISKILL_TASKS = ("ReachPose-v1", "PickCube-v1", "LiftPegUpright-v1", "PegInsertionSide-v1")


def resolve_workspace(task: str, config: ManiSkillConfig) -> tuple[Vec3, Vec3]:
    """``(low, high)`` of the box (m, base frame) that ``task``'s TCP targets are clipped to.

    ``config.pose_action.workspace_*`` when set; otherwise ReachPose-v1's target box
    grown by ``reach_pose.workspace_margin``, a stock task's :data:`TASK_WORKSPACES`
    entry, or :data:`DEFAULT_WORKSPACE`.
    """
    pose = config.pose_action
    if pose.workspace_low is not None and pose.workspace_high is not None:
        return pose.workspace_low, pose.workspace_high
    if task == "ReachPose-v1":
        reach = config.reach_pose
        m = reach.workspace_margin
        low = tuple(v - m for v in reach.target_low)
        high = tuple(v + m for v in reach.target_high)
        return low, high  # type: ignore[return-value]
    return TASK_WORKSPACES.get(task, DEFAULT_WORKSPACE)
