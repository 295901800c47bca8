"""Scripted policies on the ManiSkill tasks: does success pay more than anything else?

Runs the scripts of ``envs/maniskill/oracles.py`` (solve the task), the hover
script (carry the cube to 4 cm above PickCube's goal and stay there) and a
stay-still policy through the pose adapter, and prints one markdown row per
task, mode and policy: the return (mean ± std over episodes), the success rate
and the episode length. ``docs/maniskill.md`` quotes the table.

    python -m benchmarks.tasks                          # default episode end (success)
    python -m benchmarks.tasks --episode-end time_limit

Needs the simulator (a Vulkan device; see the README). Each episode uses its own
seed, the same for every policy, so that rows of one task and mode are paired.
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Callable
from typing import Any

import numpy as np

import envs
from envs.maniskill.oracles import PickCubeHover, oracle_for, run_episode
from envs.maniskill.pose_action import PoseActionEnv

Policy = Callable[[PoseActionEnv], np.ndarray]
_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def stay(env: PoseActionEnv) -> np.ndarray:
    """Command the pose the TCP is at (``next_best_pose``) or no motion (``delta``)."""
    if env.action_mode == "next_best_pose":
        position, q = env.tcp_pose_at_base()
        return np.concatenate([position, q, [1.0]])
    return np.concatenate([np.zeros(3), _IDENTITY, [1.0]])


def policies(task: str) -> dict[str, Callable[[], Policy]]:
    """Fresh policies by name (the scripts keep per-episode state)."""
    out: dict[str, Callable[[], Policy]] = {"solve": lambda: oracle_for(task)}
    if task == "PickCube-v1":
        out["hover 4 cm above the goal"] = lambda: PickCubeHover(0.04)
    out["stay"] = lambda: stay
    return out


def table(episodes: int, first_seed: int, episode_end: str) -> list[dict[str, Any]]:
    rows = []
    for task in ("ReachPose-v1", "PickCube-v1"):
        for mode in ("next_best_pose", "delta"):
            env = envs.make(task, action_mode=mode, maniskill={"episode_end": episode_end})
            try:
                for name, make_policy in policies(task).items():
                    results = [
                        run_episode(env, make_policy(), first_seed + i) for i in range(episodes)
                    ]
                    returns = [r for r, _, _, _ in results]
                    rows.append(
                        {
                            "task": task,
                            "mode": mode,
                            "policy": name,
                            "return": statistics.fmean(returns),
                            "std": statistics.pstdev(returns),
                            "success": statistics.fmean(
                                float(info["success"]) for _, info, _, _ in results
                            ),
                            "length": statistics.fmean(n for _, _, _, n in results),
                        }
                    )
            finally:
                env.close()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--first-seed", type=int, default=1000)
    parser.add_argument("--episode-end", choices=["success", "time_limit"], default="success")
    args = parser.parse_args()
    print(f"episode_end={args.episode_end}, {args.episodes} episodes, seeds from {args.first_seed}")
    print("| task, mode | policy | return | success | length |")
    print("| --- | --- | --- | --- | --- |")
    for r in table(args.episodes, args.first_seed, args.episode_end):
        print(
            f"| {r['task']}, `{r['mode']}` | {r['policy']} | {r['return']:.2f} ± {r['std']:.2f} "
            f"| {r['success']:.2f} | {r['length']:.1f} |"
        )


if __name__ == "__main__":
    main()
