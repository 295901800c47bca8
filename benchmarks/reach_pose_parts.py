"""ReachPose-v1's parts, each against what it replaced, measured in one run.

1. The TCP pose in the base frame: from the SAPIEN links (ours) against
   ManiSkill's batched ``Pose`` maths (``robot.pose.inv() * tcp.pose``, what
   the task computed twice per control step before), microseconds per read.
2. The target sampler: of the targets ManiSkill's IK call accepts (pinocchio
   CLIK from the episode's start joints, ``pd_ee_pose``'s settings), the share
   whose solution breaks the joint limits. Ours keeps only targets that the
   best-effort IK reaches within the limits (tests/test_maniskill.py checks it).

Usage: ``python benchmarks/reach_pose_parts.py [--episodes 300]``
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# benchmarks/envs.py shadows the envs package: drop this folder from the import path.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != ROOT / "benchmarks"]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import sapien  # noqa: E402
import torch  # noqa: E402

import envs  # noqa: E402
from benchmarks.timing import cpu_us_per_call  # noqa: E402
from envs.maniskill.reach_pose import GRIPPER_DOWN, sample_cone_quaternion  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=300, help="targets drawn (one per reset)")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    env = envs.make("ReachPose-v1", action_mode="next_best_pose", seed=0)
    env.reset(seed=0)
    task = env.env.unwrapped
    batched = cpu_us_per_call(lambda: task.agent.robot.pose.inv() * task.agent.tcp.pose)
    links = cpu_us_per_call(task._tcp_pose_at_base)
    print(
        f"TCP pose in the base frame: SAPIEN links {links:.1f} us, ManiSkill batched Pose "
        f"{batched:.1f} us per read ({batched / links:.0f}x)"
    )
    cfg = task.task_config
    low, high = np.array(cfg.target_low), np.array(cfg.target_high)
    theta_max = math.radians(cfg.max_orientation_angle_deg)
    model, link, mask = task._ik.model, task._ik.link_index, task._ik.arm.astype(np.int32)
    rng = np.random.RandomState(0)
    accepted = outside = 0
    for seed in range(args.episodes):
        env.reset(seed=seed)
        qpos0 = env._articulation.qpos.astype(np.float64)
        for _ in range(cfg.max_sampling_attempts):
            p = low + (high - low) * rng.uniform(size=3)
            q = sample_cone_quaternion(rng, GRIPPER_DOWN, theta_max)
            solution, success, _ = model.compute_inverse_kinematics(
                link, sapien.Pose(p=p, q=q), initial_qpos=qpos0, active_qmask=mask,
                max_iterations=100,
            )  # fmt: skip
            if success:
                accepted += 1
                outside += not task._ik.within_limits(np.asarray(solution))
                break
    print(
        f"ManiSkill's IK check accepted {accepted} targets; {outside} of them "
        f"({100 * outside / max(accepted, 1):.1f} %) have a solution outside the joint limits"
    )
    env.close()


if __name__ == "__main__":
    main()
