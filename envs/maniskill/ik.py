"""Best-effort inverse kinematics for next-best-pose actions, inside the joint limits.

ManiSkill's ``pd_ee_pose`` runs SAPIEN's damped least-squares IK (pinocchio's
CLIK) from the current joints and, when it does not converge, keeps the current
joints: an unreachable command then holds the arm still. RLBench's planner
action and most real arm drivers do better: they go to the nearest pose they
can reach. :class:`BestEffortIK` does that.

**Within the limits** (:meth:`BestEffortIK.reach`):

1. Run the CLIK from the current joints (``ik_iterations`` steps of size
   :data:`CLIK_STEP`). It returns
   the iterate with the smallest pose error it saw, converged or not.
2. Clamp that solution to the joint limits (the CLIK ignores them: 3-10 % of
   ReachPose-v1's reachable-looking targets came back outside them).
3. If a joint had to be clamped, freeze it at its limit and run the CLIK again
   from the clamped solution with the other joints; repeat up to
   ``MAX_ROUNDS`` times.

The result always lies within the limits; ``converged`` says whether it puts
the TCP within the tolerances of the command.

**As near as it can** (:meth:`BestEffortIK.solve`): when the command itself
is out of reach, the CLIK's own best iterate is a poor answer, because its
metric (the norm of the SE(3) log) trades metres for radians freely: asked for
an impossible orientation it can swing the TCP a metre away. Instead the
solver walks the straight path from the current TCP pose to the command
(positions interpolated linearly, rotations by slerp) and finds, by
``BISECTION_STEPS`` halvings, the furthest point on it that it can reach
within the limits; ``fraction`` says how far along the path that is (1: the
command itself, 0: the arm stays). So every command moves the arm towards
it, by as much as the arm allows.

Frames: poses are of the TCP link in the articulation's root frame (the
base frame of ``pose_action.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import sapien

__all__ = ["BISECTION_STEPS", "CLIK_STEP", "MAX_ROUNDS", "BestEffortIK", "IKSolution"]

#: Most CLIK runs per reach: the first, then one per set of newly clamped joints.
MAX_ROUNDS = 3
#: Halvings of the path to an unreachable command: the fraction is found to 1/64.
BISECTION_STEPS = 6
#: The CLIK's step (its ``dt``): ManiSkill's pd_ee_pose uses 0.1 with 100 iterations.
#: 0.5 with 30 iterations converged on the same share of 300 random commands
#: (0.89) in a third of the time (0.08 against 0.24 ms).
CLIK_STEP = 0.5


@dataclass(frozen=True)
class IKSolution:
    """A joint solution within the limits and how close it gets to the command."""

    qpos: np.ndarray
    """All active joints ``(n,)`` (the arm's solved, the rest as given), float64."""
    position_error: float
    """Distance (m) from the solution's TCP position to the commanded one."""
    rotation_error: float
    """Angle (rad) from the solution's TCP rotation to the commanded one."""
    converged: bool
    """Both errors within the tolerances the solver was built with."""
    fraction: float = 1.0
    """How far along the path from the start pose to the command the solution
    goes (1 when the command itself is reached or only :meth:`reach` ran)."""


class BestEffortIK:
    """The nearest reachable solution to a TCP pose command within the joint limits.

    Args:
        articulation: the robot (a SAPIEN ``PhysxArticulation``).
        link_index: index of the TCP link in the articulation's link order.
        arm_joints: the first ``arm_joints`` active joints are solved for; the
            rest (the fingers) keep their values.
        iterations: CLIK iterations per round.
        position_tolerance: m, for :attr:`IKSolution.converged`.
        rotation_tolerance: rad, for :attr:`IKSolution.converged`.
    """

    def __init__(
        self,
        articulation: Any,
        link_index: int,
        arm_joints: int,
        iterations: int,
        position_tolerance: float,
        rotation_tolerance: float,
    ) -> None:
        self.model = articulation.create_pinocchio_model()
        limits = np.concatenate([j.get_limits() for j in articulation.get_active_joints()])
        self.low = limits[:, 0].astype(np.float64)
        self.high = limits[:, 1].astype(np.float64)
        self.arm = np.arange(len(limits)) < arm_joints
        self.link_index = link_index
        self.iterations = iterations
        self.position_tolerance = position_tolerance
        self.rotation_tolerance = rotation_tolerance

    def within_limits(self, qpos: np.ndarray) -> bool:
        """Whether every arm joint of ``qpos`` lies within its limits."""
        arm = qpos[self.arm]
        return bool(np.all(arm >= self.low[self.arm]) and np.all(arm <= self.high[self.arm]))

    def tcp_pose(self, qpos: np.ndarray) -> sapien.Pose:
        """The TCP pose (root frame) at joints ``qpos``, by forward kinematics."""
        self.model.compute_forward_kinematics(qpos)
        return self.model.get_link_pose(self.link_index)

    def _errors(self, qpos: np.ndarray, target: sapien.Pose) -> tuple[float, float, bool]:
        reached = self.tcp_pose(qpos)
        position_error = float(np.linalg.norm(reached.p - target.p))
        dot = abs(float(np.dot(reached.q, target.q)))
        rotation_error = 2.0 * math.acos(min(1.0, dot))
        converged = (
            position_error <= self.position_tolerance and rotation_error <= self.rotation_tolerance
        )
        return position_error, rotation_error, converged

    def solve(self, target: sapien.Pose, qpos0: np.ndarray) -> IKSolution:
        """The nearest reachable solution towards TCP pose ``target`` (root frame) from
        joints ``qpos0``: ``target`` itself when :meth:`reach` gets there, else the
        furthest point of the path to it that it reaches (module docstring)."""
        exact = self.reach(target, qpos0)
        if exact.converged:
            return exact
        q0 = np.asarray(qpos0, dtype=np.float64)
        start = self.tcp_pose(q0)
        best, lo, hi = q0, 0.0, 1.0
        for _ in range(BISECTION_STEPS):
            mid = 0.5 * (lo + hi)
            attempt = self.reach(_interpolate(start, target, mid), best)
            if attempt.converged:
                best, lo = attempt.qpos, mid
            else:
                hi = mid
        position_error, rotation_error, _ = self._errors(best, target)
        return IKSolution(best, position_error, rotation_error, False, lo)

    def reach(self, target: sapien.Pose, qpos0: np.ndarray) -> IKSolution:
        """The CLIK's solution for ``target`` from ``qpos0``, kept within the joint limits."""
        q = np.asarray(qpos0, dtype=np.float64)
        active = self.arm.copy()
        for _ in range(MAX_ROUNDS):
            solved, _, _ = self.model.compute_inverse_kinematics(
                self.link_index,
                target,
                initial_qpos=q,
                active_qmask=active.astype(np.int32),
                max_iterations=self.iterations,
                dt=CLIK_STEP,
            )
            solved = np.asarray(solved, dtype=np.float64)
            clamped = np.clip(solved, self.low, self.high)
            newly = active & (clamped != solved)
            q = np.where(self.arm, clamped, q)
            if not newly.any():
                break
            active &= ~newly
            if not active.any():
                break
        return IKSolution(q, *self._errors(q, target))


def _interpolate(start: sapien.Pose, end: sapien.Pose, t: float) -> sapien.Pose:
    """The pose ``t`` of the way from ``start`` to ``end``: positions linearly, rotations
    by slerp along the shorter arc."""
    q0, q1 = np.asarray(start.q, dtype=np.float64), np.asarray(end.q, dtype=np.float64)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    angle = math.acos(min(1.0, dot))
    if angle < 1e-9:
        q = q0
    else:
        q = (math.sin((1.0 - t) * angle) * q0 + math.sin(t * angle) * q1) / math.sin(angle)
    p = (1.0 - t) * np.asarray(start.p, dtype=np.float64) + t * np.asarray(end.p)
    return sapien.Pose(p=p, q=q / np.linalg.norm(q))
