"""The 8-D pose action adapter for the Panda on ManiSkill3 (CPU sim, one env).

Action layout (:data:`envs.maniskill.layout.POSE_ACTION_LAYOUT`)::

    a[0:3] translation   a[3:7] quaternion (w, x, y, z)   a[7] gripper

Frames and units. The **base frame** is the Panda's root link
(``panda_link0``): origin on the table top, x forward, z up; ManiSkill's world
frame is the base frame shifted by the robot's mount pose. The **TCP** is the
link ``panda_hand_tcp``, between the fingertips, z along the approach
direction. Positions are metres, angles radians, a control step is 50 ms
(20 Hz, five 100 Hz physics steps).

Common to both modes:

- The quaternion may have any non-zero norm: it is normalised and its sign
  fixed (``w >= 0``, ties broken on the next component), so ``q`` and ``-q``
  send identical commands.
- The gripper is clipped to ``[-1, 1]``: -1 drives the fingers closed
  (target -0.01 m, which squeezes), +1 open (0.04 m per finger).
- NaN, inf, a zero-norm quaternion or a wrong shape raise ``ValueError``
  before anything reaches the controller or the physics.
- **Reward and episode end** (``ManiSkillConfig.episode_end``). With
  ``"success"`` (the default) an episode ends on the task's success (or
  failure) and every reward is shifted by ``reward_offset = -1``: ManiSkill's
  normalized dense reward lies in ``[0, 1]`` and is 1 on success, so the
  shifted one lies in ``[-1, 0]`` and each step before success costs; lingering
  near the goal never pays more than reaching it. With ``"time_limit"``
  episodes run to ``max_episode_steps`` and ``terminated`` is always False
  (ManiSkill's baselines' convention); ``info["success"]`` still says how the
  last step stands.

``delta`` (on ManiSkill's ``pd_ee_delta_pose``, one control step per call):

- translation in ``[-1, 1]^3`` (clipped) moves the TCP target by
  ``t * 0.1`` m along the base axes; the resulting position is then clipped
  to the workspace box, so the TCP is never sent outside it.
- the quaternion, a rotation by ``theta`` in ``[0, pi]`` about unit ``n``
  (base axes), turns the TCP target by ``min(theta, 0.099)`` rad about ``n``
  through the TCP, i.e. ``R_target = exp(theta' [n]) R_tcp``: small rotations
  are sent exactly, so sending the remaining error rotation converges in
  ``ceil(theta / 0.099)`` steps. The identity quaternion means no rotation.
  The 0.099 is 0.99 of the controller's 0.1 rad: the controller clips the
  norm of an XYZ Euler-angle vector, which for a rotation of 0.1 rad is up to
  1.0 % longer than the angle, and the margin keeps every command exact.

  ManiSkill 3.0.1's controller reads rotation commands as XYZ Euler angles and
  scales them by its (negative) lower bound, which reverses their sign
  (ManiSkill issue #1469). The adapter converts the rotation to the exact
  Euler angles and divides by the gain it measures from the controller's own
  scaling function, so the realised rotation is the one described here with
  either sign convention.

``next_best_pose`` (on ManiSkill's ``pd_joint_pos``, the analogue of RLBench's
EndEffectorPoseViaPlanning):

- translation is the absolute TCP target position in the base frame (m),
  clipped to the workspace box; the quaternion is the absolute TCP target
  orientation in the base frame.
- the command is solved once by best-effort IK (:mod:`envs.maniskill.ik`):
  the nearest solution within the joint limits, converged or not, so an
  unreachable command still moves the arm towards it, as far along the
  straight path to it as the arm can go, instead of holding it still.
  ``info["ik_converged"]`` says whether the solution reaches the command
  within ``position_tolerance`` and ``rotation_tolerance_deg``,
  ``info["ik_fraction"]`` how far along that path it gets (1 when converged).
- the arm moves first, with the fingers as they were, then the gripper acts
  (RLBench's ``MoveArmThenGripper``): so one action can go down to an object
  and close on it. Each motion's joint targets are held until the joints
  settle (every joint slower than ``settle_speed``: the arm or the fingers
  have arrived, or something blocks them), for at most ``hold_steps``
  control steps; an unchanged gripper command adds no motion. The action's
  very last control step goes through ManiSkill's ``step``. Only that last step
  computes the observation, the reward and the task's success: the held
  steps before it run the physics alone (ManiSkill's ``_step_action``), which
  is most of what makes an action cheap.
- ``step`` returns that last step's observation, reward and flags: the reward
  of an action is the reward of the state it leaves, not a sum over the hold,
  so holding still earns nothing extra. ``info["control_steps"]`` counts the
  control steps, ``info["target_reached"]`` whether the TCP ended within the
  tolerances of the command.

Returned values follow gymnasium, unbatched: ``obs`` is ``(obs_dim,)``
float32 (ManiSkill's flat state vector), ``reward`` a float, ``terminated``
and ``truncated`` bools, and ``info`` a dict of Python scalars and numpy
arrays. Episodes are truncated after ``max_episode_steps`` calls of ``step``.

Determinism: the constructor's ``seed`` (or ``reset(seed=...)``) fixes every
later episode, and a freshly built env replays the same seed and actions bit
for bit. PhysX keeps contact caches across ``reset`` that ManiSkill's state
does not include, so the same seeded episode replayed on an env that has run
other episodes in between can drift slightly (seen: 6e-4 rad in a joint after
11 control steps of PickCube-v1, after 12 other episodes with contacts).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, Literal

import gymnasium as gym
import numpy as np
import sapien
import torch

from envs.maniskill.config import ManiSkillConfig, PoseActionConfig, resolve_workspace
from envs.maniskill.ik import BestEffortIK
from envs.maniskill.layout import POSE_ACTION_DIM, POSE_ACTION_LAYOUT

__all__ = [
    "ARM_JOINTS",
    "CONTROL_MODES",
    "MAX_STEP_ROTATION_FRACTION",
    "ActionMode",
    "PoseActionEnv",
    "clip_rotation",
    "quat_to_euler_xyz",
    "unit_quaternion",
    "validate_pose_action",
]

ActionMode = Literal["delta", "next_best_pose"]

#: The ManiSkill controller behind each action mode.
CONTROL_MODES: dict[str, str] = {"delta": "pd_ee_delta_pose", "next_best_pose": "pd_joint_pos"}

#: Share of the controller's per-step rotation limit used (see the module doc).
MAX_STEP_ROTATION_FRACTION = 0.99

#: The Panda's arm joints, ahead of its two fingers in the active joint order.
ARM_JOINTS = 7

_MIN_QUATERNION_NORM = 1e-8
_L = POSE_ACTION_LAYOUT
#: The gripper command of open fingers.
_OPEN = 1.0


def validate_pose_action(action: Any) -> np.ndarray:
    """The action as a ``(8,)`` float64 array; ``ValueError`` if unusable.

    Accepts numpy, torch or sequences of shape ``(8,)`` or ``(1, 8)``.
    """
    if isinstance(action, torch.Tensor):
        action = action.detach().cpu().numpy()
    a = np.asarray(action, dtype=np.float64)
    if a.shape not in ((POSE_ACTION_DIM,), (1, POSE_ACTION_DIM)):
        raise ValueError(
            f"pose action must have shape ({POSE_ACTION_DIM},) (translation 3, quaternion wxyz 4, "
            f"gripper 1); got {a.shape}"
        )
    a = a.reshape(POSE_ACTION_DIM)
    if not np.isfinite(a).all():
        parts = [
            name
            for name in ("translation", "quaternion", "gripper")
            if not np.isfinite(a[getattr(_L, name)]).all()
        ]
        raise ValueError(f"pose action has NaN or inf in its {', '.join(parts)}: {a.tolist()}")
    w, x, y, z = a[_L.quaternion].tolist()
    if math.sqrt(w * w + x * x + y * y + z * z) < _MIN_QUATERNION_NORM:
        raise ValueError(
            f"pose action quaternion has zero norm (< {_MIN_QUATERNION_NORM}): {[w, x, y, z]}"
        )
    return a


def unit_quaternion(q: Any) -> tuple[float, float, float, float]:
    """``q / |q|`` with the sign fixed, so that ``q`` and ``-q`` give the same tuple.

    The first non-zero component among ``(w, x, y, z)`` is made positive, which
    is ``w >= 0`` (docs/design.md) except on the measure-zero set ``w == 0``.
    """
    w, x, y, z = (float(v) for v in q)  # numpy, list or tuple of 4
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    lead = next(v for v in (w, x, y, z) if v != 0.0)
    s = (1.0 if lead > 0.0 else -1.0) / norm
    return (w * s, x * s, y * s, z * s)


def quat_to_euler_xyz(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """ManiSkill's ``"XYZ"`` Euler angles ``(a, b, c)`` of unit ``q``: ``R = Rx(a) Ry(b) Rz(c)``.

    This is the inverse of the ``euler_angles_to_matrix(..., "XYZ")`` that the
    ``pd_ee_*`` controllers apply, written on scalars because it runs every
    step (a test checks it against ManiSkill's tensor version)::

        b = asin(R02),  a = atan2(-R12, R22),  c = atan2(-R01, R00).
    """
    w, x, y, z = q
    r00 = 1.0 - 2.0 * (y * y + z * z)
    r01 = 2.0 * (x * y - w * z)
    r02 = 2.0 * (x * z + w * y)
    r12 = 2.0 * (y * z - w * x)
    r22 = 1.0 - 2.0 * (x * x + y * y)
    b = math.asin(min(1.0, max(-1.0, r02)))
    return (math.atan2(-r12, r22), b, math.atan2(-r01, r00))


def clip_rotation(
    q: tuple[float, float, float, float], max_angle: float
) -> tuple[float, float, float, float]:
    """The rotation about the same axis as unit ``q`` (``w >= 0``) by ``min(angle(q), max_angle)``.

    ``angle(q) = 2 atan2(|v|, w)`` lies in ``[0, pi]`` for ``w >= 0``; a rotation
    within ``max_angle`` comes back unchanged.
    """
    w, x, y, z = q
    s = math.sqrt(x * x + y * y + z * z)
    if s == 0.0:
        return (1.0, 0.0, 0.0, 0.0)
    half = math.atan2(s, w)
    if 2.0 * half <= max_angle:
        return q
    half = 0.5 * max_angle
    k = math.sin(half) / s
    return (math.cos(half), x * k, y * k, z * k)


def _scalar_info(info: dict[str, Any]) -> dict[str, Any]:
    """ManiSkill's batched tensors (batch 1) as Python scalars or numpy arrays."""
    out: dict[str, Any] = {}
    for key, value in info.items():
        if isinstance(value, torch.Tensor):
            out[key] = value.item() if value.numel() == 1 else value.cpu().numpy()[0]
        else:
            out[key] = value
    return out


class PoseActionEnv(gym.Env):
    """A ManiSkill Panda task driven by 8-D pose actions; see the module docstring.

    Args:
        env: the ManiSkill env from ``gym.make`` (CPU sim, ``num_envs == 1``,
            control mode ``CONTROL_MODES[action_mode]``, the reward mode of
            ``config``).
        task: the task id, for error messages and the task's workspace.
        action_mode: ``"delta"`` or ``"next_best_pose"``.
        config: the task settings; :attr:`config` keeps their ``pose_action``
            part with the workspace resolved (:func:`resolve_workspace`).
        max_episode_steps: ``step`` calls per episode before ``truncated``.
        seed: seed of the first ``reset()`` that is not given one.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(
        self,
        env: gym.Env,
        task: str,
        action_mode: ActionMode,
        config: ManiSkillConfig,
        max_episode_steps: int,
        seed: int | None = None,
    ) -> None:
        if action_mode not in CONTROL_MODES:
            raise ValueError(
                f"action_mode must be one of {sorted(CONTROL_MODES)}, got {action_mode!r}"
            )
        base = env.unwrapped
        if base.num_envs != 1 or base.gpu_sim_enabled:
            raise ValueError(f"{task}: PoseActionEnv needs the CPU sim with num_envs == 1")
        if base.control_mode != CONTROL_MODES[action_mode]:
            raise ValueError(
                f"{task}: action_mode {action_mode!r} needs control mode "
                f"{CONTROL_MODES[action_mode]!r}, the env has {base.control_mode!r}"
            )
        low, high = resolve_workspace(task, config)
        self.env = env
        self.task = task
        self.action_mode = action_mode
        self.config: PoseActionConfig = config.pose_action.model_copy(
            update={"workspace_low": low, "workspace_high": high}
        )
        self.reward_offset = config.reward_offset
        self.ends_on_success = config.episode_end == "success"
        self.max_episode_steps = max_episode_steps
        self._pending_seed = seed
        self._steps = 0
        self._gripper = _OPEN

        # Direct sapien handles: on the CPU sim these read poses and joint
        # velocities in microseconds, where ManiSkill's batched structs cost
        # tens of microseconds per query.
        self._articulation = base.agent.robot._objs[0]
        self._tcp_link = base.agent.tcp._objs[0]
        self._root_link = self._articulation.root
        self._ws_low, self._ws_high = tuple(low), tuple(high)
        if action_mode == "delta":
            self._init_delta_gains(base.agent.controller.controllers["arm"])
        else:
            links = [link.name for link in self._articulation.get_links()]
            self._ik = BestEffortIK(
                self._articulation,
                links.index(self._tcp_link.name),
                ARM_JOINTS,
                self.config.ik_iterations,
                self.config.position_tolerance,
                math.radians(self.config.rotation_tolerance_deg),
            )

        self.observation_space = gym.spaces.Box(
            -np.inf, np.inf, shape=base.single_observation_space.shape, dtype=np.float32
        )
        low_a = np.full(POSE_ACTION_DIM, -1.0, dtype=np.float32)
        high_a = np.full(POSE_ACTION_DIM, 1.0, dtype=np.float32)
        if action_mode == "next_best_pose":
            low_a[_L.translation], high_a[_L.translation] = low, high
        self.action_space = gym.spaces.Box(low_a, high_a, dtype=np.float32)

    def _init_delta_gains(self, arm: Any) -> None:
        """Read pd_ee_delta_pose's action scaling: translation affine, rotation linear."""
        pos_low = arm.action_space_low[:3].double().numpy()
        pos_high = arm.action_space_high[:3].double().numpy()
        self._pos_mid = (0.5 * (pos_high + pos_low)).tolist()
        self._pos_half = (0.5 * (pos_high - pos_low)).tolist()
        # The controller's own scaling function, probed with a vector of norm < 1
        # (no clipping), gives the signed gain from command to Euler angles.
        probe = torch.tensor([[0.0, 0.0, 0.0, 0.5, 0.25, 0.125]])
        scaled = arm._clip_and_scale_action(probe)[0, 3:].double().numpy()
        gains = scaled / probe[0, 3:].double().numpy()
        if not np.allclose(gains, gains[0]) or gains[0] == 0.0:
            raise ValueError(f"{self.task}: unexpected pd_ee_delta_pose rotation gains {gains}")
        self._rot_gain = float(gains[0])
        self.max_step_rotation = MAX_STEP_ROTATION_FRACTION * abs(self._rot_gain)

    # ------------------------------------------------------------------ helpers

    def tcp_pose_at_base(self) -> tuple[np.ndarray, tuple[float, float, float, float]]:
        """Current TCP position (m) and unit quaternion (``w >= 0``) in the base frame."""
        pose = self._root_link.entity_pose.inv() * self._tcp_link.entity_pose
        return pose.p.astype(np.float64), unit_quaternion(pose.q)

    def _delta_command(self, a: np.ndarray) -> np.ndarray:
        # Scalar maths on Python floats: numpy's per-call overhead on 3-vectors
        # would be most of the adapter's cost.
        values = a.tolist()
        p_tcp = (self._root_link.entity_pose.inv() * self._tcp_link.entity_pose).p.tolist()
        command = []
        for i, p in enumerate(p_tcp):
            mid, half = self._pos_mid[i], self._pos_half[i]
            step = min(1.0, max(-1.0, values[i])) * half + mid
            target = min(self._ws_high[i], max(self._ws_low[i], p + step))
            command.append(min(1.0, max(-1.0, (target - p - mid) / half)))
        rotation = clip_rotation(unit_quaternion(values[3:7]), self.max_step_rotation)
        command.extend(e / self._rot_gain for e in quat_to_euler_xyz(rotation))
        command.append(min(1.0, max(-1.0, values[7])))
        return np.array(command, dtype=np.float32)

    def _pose_target(self, a: np.ndarray) -> tuple[np.ndarray, tuple, float]:
        position = np.clip(a[_L.translation], self._ws_low, self._ws_high)
        q = unit_quaternion(a[_L.quaternion])
        gripper = min(1.0, max(-1.0, float(a[_L.gripper][0])))
        return position, q, gripper

    def _settled(self) -> bool:
        # Runs every held control step, so it reads sapien's array directly.
        return float(np.abs(self._articulation.qvel).max()) <= self.config.settle_speed

    def _reached(self, position: np.ndarray, q: tuple[float, float, float, float]) -> bool:
        cfg = self.config
        p_tcp, q_tcp = self.tcp_pose_at_base()
        if float(np.linalg.norm(p_tcp - position)) > cfg.position_tolerance:
            return False
        dot = abs(sum(a * b for a, b in zip(q, q_tcp, strict=True)))
        return 2.0 * math.acos(min(1.0, dot)) <= math.radians(cfg.rotation_tolerance_deg)

    def _step_to_pose(self, a: np.ndarray) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        position, q, gripper = self._pose_target(a)
        solution = self._ik.solve(sapien.Pose(p=position, q=q), self._articulation.qpos)
        arm = solution.qpos[:ARM_JOINTS]
        # The arm moves first with the gripper as it was, then the gripper acts.
        motions = [np.array([*arm, self._gripper], dtype=np.float32)]
        if gripper != self._gripper:
            motions.append(np.array([*arm, gripper], dtype=np.float32))
            self._gripper = gripper
        base = self.env.unwrapped
        control_steps = 0
        last: np.ndarray | None = None
        for i, command in enumerate(motions):
            # Each motion holds for at most hold_steps control steps; every one but the
            # action's very last runs the physics only (see the module doc).
            budget = self.config.hold_steps - (1 if i == len(motions) - 1 else 0)
            last = command
            for _ in range(budget):
                base._step_action(last)
                base._elapsed_steps += 1
                last = None
                control_steps += 1
                if self._settled():
                    break
        obs, reward, terminated, truncated, info = self.env.step(last)
        info = _scalar_info(info)
        info["control_steps"] = control_steps + 1
        info["ik_converged"] = solution.converged
        info["ik_fraction"] = solution.fraction
        info["target_reached"] = self._reached(position, q)
        return obs, reward, terminated, truncated, info

    # ------------------------------------------------------------- gymnasium API

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is None:
            seed = self._pending_seed
        self._pending_seed = None  # the constructor's seed counts for the first reset only
        super().reset(seed=seed)
        if seed is not None:
            self.action_space.seed(seed)
        try:
            obs, info = self.env.reset(seed=seed, options=options)
        except Exception as err:
            raise RuntimeError(f"reset of ManiSkill task {self.task!r} failed: {err}") from err
        self._steps = 0
        self._gripper = _OPEN  # every task starts with the fingers open
        return obs[0].numpy(), _scalar_info(info)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = validate_pose_action(action)
        if self.action_mode == "delta":
            obs, reward, terminated, truncated, info = self.env.step(self._delta_command(a))
            info = _scalar_info(info)
        else:
            obs, reward, terminated, truncated, info = self._step_to_pose(a)
        self._steps += 1
        terminated = bool(terminated) and self.ends_on_success
        truncated = bool(truncated) or self._steps >= self.max_episode_steps
        return obs[0].numpy(), float(reward[0]) + self.reward_offset, terminated, truncated, info

    def close(self) -> None:
        self.env.close()
