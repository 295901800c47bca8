"""``ReachPose-v1``: move the Panda's TCP to a random 6-D pose (our ManiSkill3 task).

The paper's reach_target, except that orientation matters. Importing this
module registers the task with ManiSkill's ``register_env`` (and so with
gymnasium under the same id).

- **Target.** Position uniform in ``target_low..target_high`` (m, robot base
  frame). Orientation ``q* = exp(theta n) (x) q_down``: ``q_down = (0, 1, 0, 0)``
  is the gripper pointing straight down (180 deg about base x), ``n`` is
  uniform on S^2 and ``theta`` has the Haar density restricted to
  ``[0, theta_max]``, ``p(theta) ∝ sin^2(theta / 2)``, drawn by inverting its
  CDF ``(theta - sin theta) / (theta_max - sin theta_max)``. With
  ``theta_max = 180`` deg that is uniform over SO(3). A target is kept only if
  the Panda reaches it within its joint limits (the best-effort IK of
  next_best_pose, :mod:`envs.maniskill.ik`, from the episode's start joints,
  to 1 mm and 0.5 deg); otherwise it is redrawn.
- **Marker.** A visual-only kinematic frame (x red, y green, z blue), hidden
  from observation cameras.
- **Observation** (state): the agent's ``qpos`` (9) and ``qvel`` (9), then
  ``target_pose`` and ``tcp_pose``, each ``(x, y, z, w, qx, qy, qz)`` in the
  base frame with ``w >= 0``: 32 numbers; with ``relative_observation`` (the
  default) also ``target_minus_tcp``: ``p* - p`` (3) and ``q* (x) q^-1``
  (4, ``w >= 0``), 39 numbers in all.
- **Reward.** With the pose error ``e = |p - p*| + rotation_weight * 8 (1 -
  (q . q*)^2)`` (metres plus a weighted chordal distance): dense ``-e``,
  normalized dense ``1 - tanh(reward_steepness * e)`` and 1 on success
  (ManiSkill's shape, as PickCube-v1's reaching term), sparse the success.
- **Success**: ``|p - p*| <= position_threshold`` and rotation angle
  ``<= rotation_threshold_deg``; ManiSkill then sets ``terminated``.

The TCP pose is read from the SAPIEN links directly, once per evaluation and
once per observation: ManiSkill's batched ``Pose`` maths cost more than the
physics of a control step here.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
import sapien
import torch
from mani_skill.agents.robots import Panda
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.pose import Pose

from bpp.rotations import (
    canonicalize,
    chordal_distance,
    geodesic_angle,
    quat_conjugate,
    quat_multiply,
)
from envs.maniskill.config import ReachPoseConfig
from envs.maniskill.ik import BestEffortIK

__all__ = ["ReachPoseEnv", "sample_cone_quaternion"]

#: TCP orientation with the gripper pointing down (-z of the base frame).
GRIPPER_DOWN = (0.0, 1.0, 0.0, 0.0)
_ROBOT_BASE = sapien.Pose(p=[-0.615, 0.0, 0.0])
_TCP_LINK = "panda_hand_tcp"
_ARM_JOINTS = 7
#: How close the IK must come to a target for the sampler to keep it (m, rad).
_REACHABLE_POSITION = 1e-3
_REACHABLE_ROTATION = math.radians(0.5)
_MARKER_LENGTH = 0.06
_MARKER_WIDTH = 0.004


def _cone_angle(u: float, theta_max: float) -> float:
    """Inverse of the CDF ``F(t) = (t - sin t) / (tm - sin tm)`` at ``u``, by bisection.

    ``F`` is increasing on ``[0, pi]``; 60 halvings pin ``t`` to double precision.
    """
    target = u * (theta_max - math.sin(theta_max))
    lo, hi = 0.0, theta_max
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if mid - math.sin(mid) < target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def sample_cone_quaternion(
    rng: np.random.RandomState, center: tuple[float, ...], theta_max: float
) -> np.ndarray:
    """A quaternion Haar-uniform within angle ``theta_max`` (rad) of ``center``.

    Returns ``exp(theta n) (x) center`` (``w >= 0``) as a ``(4,)`` float64 array.
    """
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    theta = _cone_angle(float(rng.uniform()), theta_max)
    delta = torch.tensor([math.cos(0.5 * theta), *(math.sin(0.5 * theta) * axis)])
    q = quat_multiply(delta, torch.tensor(center, dtype=torch.float64))
    return canonicalize(q).numpy()


@register_env("ReachPose-v1", max_episode_steps=100)
class ReachPoseEnv(BaseEnv):
    """Reach a random 6-D TCP pose with the Panda; see the module docstring.

    Args:
        task_config: target distribution, thresholds and reward weight.
        robot_init_qpos_noise: std (rad) of the noise on the rest joint angles.
        *args, **kwargs: passed to ManiSkill's ``BaseEnv``.
    """

    SUPPORTED_ROBOTS: ClassVar[list[str]] = ["panda"]
    SUPPORTED_REWARD_MODES = ("normalized_dense", "dense", "sparse", "none")
    agent: Panda

    def __init__(
        self,
        *args: Any,
        task_config: ReachPoseConfig | None = None,
        robot_uids: str = "panda",
        robot_init_qpos_noise: float = 0.02,
        **kwargs: Any,
    ) -> None:
        self.task_config = task_config if task_config is not None else ReachPoseConfig()
        self.robot_init_qpos_noise = robot_init_qpos_noise
        self._ik: BestEffortIK | None = None
        self._target_p = torch.zeros(1, 3)
        self._target_q = torch.tensor([GRIPPER_DOWN])
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    @property
    def _default_sensor_configs(self) -> list[CameraConfig]:
        pose = sapien_utils.look_at(eye=[0.3, 0, 0.6], target=[-0.1, 0, 0.1])
        return [CameraConfig("base_camera", pose, 128, 128, np.pi / 2, 0.01, 100)]

    @property
    def _default_human_render_camera_configs(self) -> CameraConfig:
        pose = sapien_utils.look_at([0.6, 0.7, 0.6], [0.0, 0.0, 0.35])
        return CameraConfig("render_camera", pose, 512, 512, 1, 0.01, 100)

    def _load_agent(self, options: dict) -> None:
        super()._load_agent(options, _ROBOT_BASE)

    def _load_scene(self, options: dict) -> None:
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        builder = self.scene.create_actor_builder()
        half, width = 0.5 * _MARKER_LENGTH, _MARKER_WIDTH
        for axis, color in enumerate(([1, 0, 0, 1], [0, 1, 0, 1], [0, 0, 1, 1])):
            center = [0.0, 0.0, 0.0]
            center[axis] = half
            half_size = [width, width, width]
            half_size[axis] = half
            builder.add_box_visual(
                pose=sapien.Pose(p=center),
                half_size=half_size,
                material=sapien.render.RenderMaterial(base_color=color),
            )
        builder.set_initial_pose(sapien.Pose())
        self.goal_marker = builder.build_kinematic(name="goal_pose")
        self._hidden_objects.append(self.goal_marker)

    def _after_reconfigure(self, options: dict) -> None:
        # The reachability check uses next_best_pose's own IK, on the
        # articulation's pinocchio model: the same joints, limits and base frame.
        articulation = self.agent.robot._objs[0]
        # ManiSkill's link structs keep sapien's order, without the scene prefix.
        link_names = [link.name for link in self.agent.robot.links]
        self._ik = BestEffortIK(
            articulation,
            link_names.index(_TCP_LINK),
            _ARM_JOINTS,
            iterations=30,
            position_tolerance=_REACHABLE_POSITION,
            rotation_tolerance=_REACHABLE_ROTATION,
        )
        self._tcp_link = self.agent.tcp._objs[0]
        self._root_link = articulation.root

    def _sample_target(self, rng: np.random.RandomState, qpos0: np.ndarray) -> np.ndarray:
        """A reachable target ``(x, y, z, w, qx, qy, qz)`` in the base frame."""
        cfg = self.task_config
        low, high = np.asarray(cfg.target_low), np.asarray(cfg.target_high)
        theta_max = math.radians(cfg.max_orientation_angle_deg)
        assert self._ik is not None
        for _ in range(cfg.max_sampling_attempts):
            p = low + (high - low) * rng.uniform(size=3)
            q = sample_cone_quaternion(rng, GRIPPER_DOWN, theta_max)
            if self._ik.reach(sapien.Pose(p=p, q=q), qpos0).converged:
                return np.concatenate([p, q])
        raise RuntimeError(
            f"ReachPose-v1: no target reachable within the joint limits in "
            f"{cfg.max_sampling_attempts} draws from the box {cfg.target_low}..{cfg.target_high} "
            f"(m, base frame) with orientations within {cfg.max_orientation_angle_deg} deg of "
            "gripper-down"
        )

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        if self.num_envs != 1:
            raise RuntimeError("ReachPose-v1 runs on the CPU sim with num_envs == 1")
        with torch.device(self.device):
            self.table_scene.initialize(env_idx)
            qpos0 = self.agent.robot.get_qpos()[0].cpu().numpy().astype(np.float64)
            target = self._sample_target(self._batched_episode_rng[0], qpos0)
            target_t = torch.as_tensor(target, dtype=torch.float32)[None]
            self._target_p, self._target_q = target_t[:, :3], target_t[:, 3:]
            base = self.agent.robot.pose
            self.goal_marker.set_pose(base * Pose.create_from_pq(self._target_p, self._target_q))

    def _tcp_pose_at_base(self) -> tuple[torch.Tensor, torch.Tensor]:
        """TCP position ``(1, 3)`` and quaternion ``(1, 4)`` in the base frame, float32."""
        pose = self._root_link.entity_pose.inv() * self._tcp_link.entity_pose
        return torch.from_numpy(pose.p)[None], torch.from_numpy(pose.q)[None]

    def evaluate(self) -> dict[str, torch.Tensor]:
        p, q = self._tcp_pose_at_base()
        position_error = torch.linalg.norm(p - self._target_p, dim=-1)
        rotation_error = geodesic_angle(q, self._target_q)
        chordal = chordal_distance(q, self._target_q)
        cfg = self.task_config
        success = (position_error <= cfg.position_threshold) & (
            rotation_error <= math.radians(cfg.rotation_threshold_deg)
        )
        return {
            "success": success,
            "position_error": position_error,
            "rotation_error": rotation_error,
            "chordal_error": chordal,
        }

    def _get_obs_extra(self, info: dict) -> dict[str, torch.Tensor]:
        p, q = self._tcp_pose_at_base()
        extra = {
            "target_pose": torch.cat([self._target_p, canonicalize(self._target_q)], dim=-1),
            "tcp_pose": torch.cat([p, canonicalize(q)], dim=-1),
        }
        if self.task_config.relative_observation:
            turn = canonicalize(quat_multiply(self._target_q, quat_conjugate(q)))
            extra["target_minus_tcp"] = torch.cat([self._target_p - p, turn], dim=-1)
        return extra

    def _pose_error(self, info: dict) -> torch.Tensor:
        weight = self.task_config.rotation_weight
        return info["position_error"] + weight * info["chordal_error"]

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict) -> torch.Tensor:
        return -self._pose_error(info)

    def compute_normalized_dense_reward(
        self, obs: Any, action: torch.Tensor, info: dict
    ) -> torch.Tensor:
        steepness = self.task_config.reward_steepness
        reward = 1.0 - torch.tanh(steepness * self._pose_error(info))
        return torch.where(info["success"], torch.ones_like(reward), reward)
