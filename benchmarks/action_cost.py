"""What one pose action costs: milliseconds per ``step`` of ``envs.make(task, mode)``.

The same seeded stream of commands goes to every env measured, so two
checkouts can be compared side by side in one run: ``--baseline DIR``
measures another checkout (an older commit, say) and this one (or ``--root``)
in alternation, run after run, each in a fresh process that imports ``envs``
from its checkout, so that load from other processes falls on both alike.

Commands (``next_best_pose``): translations uniform in this checkout's
workspace box for the task, orientations within 60 degrees of gripper-down
(where a learning policy spends its time), gripper uniform in ``[-1, 1]``;
``--random-orientation`` draws orientations uniformly instead (a fresh
policy). ``delta``: uniform in ``[-1, 1]^8`` with a Gaussian quaternion.
Only ``step`` is timed, by process CPU time and by wall clock; the reported
figure is the median over ``--repeats`` runs, each of ``--actions`` actions.
Resets are not timed.

Usage::

    python benchmarks/action_cost.py                              # this checkout
    python benchmarks/action_cost.py --baseline /path/to/old/checkout
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# benchmarks/envs.py shadows the envs package: drop this folder from the import path.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != ROOT / "benchmarks"]
if "PYTHONPATH" not in os.environ:
    sys.path.insert(0, str(ROOT))
CASES = [
    ("ReachPose-v1", "next_best_pose"),
    ("PickCube-v1", "next_best_pose"),
    ("ReachPose-v1", "delta"),
    ("PickCube-v1", "delta"),
]


def _commands(task: str, mode: str, n: int, seed: int, random_orientation: bool) -> list:
    """The command stream, drawn in the parent from this checkout's workspace boxes."""
    import numpy as np

    from envs.maniskill.config import ManiSkillConfig, resolve_workspace

    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1.0, 1.0, size=(n, 8))
    actions[:, 3:7] = rng.normal(size=(n, 4))
    if mode == "next_best_pose":
        low, high = resolve_workspace(task, ManiSkillConfig())
        actions[:, 0:3] = rng.uniform(low, high, size=(n, 3))
        if not random_orientation:
            for a in actions:
                axis = rng.normal(size=3)
                axis /= np.linalg.norm(axis)
                angle = math.radians(60.0) * rng.uniform() ** (1 / 3)
                s, c = math.sin(angle / 2), math.cos(angle / 2)
                # exp(angle axis) (x) gripper-down (0, 1, 0, 0)
                w, x, y, z = c, *(s * axis)
                a[3:7] = (-x, w, z, -y)
    return actions.tolist()


def measure(task: str, mode: str, commands: list, seed: int) -> dict:
    """One run: ms per action (CPU and wall) and control steps per action."""
    import numpy as np
    import torch

    import envs

    torch.set_num_threads(1)
    env = envs.make(task, action_mode=mode, seed=seed)
    n = len(commands)
    cpu = wall = 0.0
    control_steps = 0
    episode = 0
    env.reset(seed=seed)
    for command in commands:
        w0, c0 = time.perf_counter(), time.process_time()
        _, _, terminated, truncated, info = env.step(np.asarray(command))
        wall += time.perf_counter() - w0
        cpu += time.process_time() - c0
        control_steps += int(info.get("control_steps", 1))
        if terminated or truncated:
            episode += 1
            env.reset(seed=seed + episode)
    env.close()
    return {
        "cpu_ms": 1e3 * cpu / n,
        "wall_ms": 1e3 * wall / n,
        "control_steps": control_steps / n,
    }


def _child(root: Path, args: argparse.Namespace, task: str, mode: str, commands: Path) -> dict:
    """:func:`measure` in a fresh process that imports ``envs`` from ``root``."""
    command = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--child",
        str(commands),
        "--seed",
        str(args.seed),
        "--case",
        f"{task}:{mode}",
    ]
    env = {**os.environ, "PYTHONPATH": str(root)}
    out = subprocess.run(command, env=env, cwd=root, capture_output=True, text=True, timeout=1800)
    if out.returncode != 0:
        raise RuntimeError(f"measuring {task} {mode} in {root} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--actions", type=int, default=120, help="actions per run")
    parser.add_argument("--repeats", type=int, default=3, help="runs per checkout and case")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--root", type=Path, default=ROOT, help="checkout to measure")
    parser.add_argument("--baseline", type=Path, help="another checkout, measured alongside")
    parser.add_argument("--random-orientation", action="store_true")
    parser.add_argument("--case", help="TASK:MODE (default: all four)")
    parser.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    cases = [tuple(args.case.split(":"))] if args.case else CASES
    if args.child:
        task, mode = cases[0]
        commands = json.loads(args.child.read_text())
        print(json.dumps(measure(task, mode, commands, args.seed)))
        return
    roots = [("baseline", args.baseline)] if args.baseline else []
    roots.append(("this", args.root.resolve()))
    print(f"{args.actions} actions per run, {args.repeats} runs, median shown; CPU ms / wall ms")
    for task, mode in cases:
        stream = _commands(task, mode, args.actions, args.seed, args.random_orientation)
        runs: dict[str, list[dict]] = {name: [] for name, _ in roots}
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "commands.json"
            path.write_text(json.dumps(stream))
            for _ in range(args.repeats):
                for name, root in roots:
                    runs[name].append(_child(root, args, task, mode, path))
        parts = []
        for name, _ in roots:
            cpu = statistics.median(r["cpu_ms"] for r in runs[name])
            wall = statistics.median(r["wall_ms"] for r in runs[name])
            steps = statistics.median(r["control_steps"] for r in runs[name])
            parts.append(f"{name} {cpu:6.2f} / {wall:6.2f} ms ({steps:4.1f} control steps)")
        line = f"{task:13s} {mode:15s} " + " | ".join(parts)
        if args.baseline:
            ratios = [
                b["cpu_ms"] / t["cpu_ms"]
                for b, t in zip(runs["baseline"], runs["this"], strict=True)
            ]
            line += f" | baseline/this CPU {statistics.median(ratios):.2f}x"
        print(line, flush=True)


if __name__ == "__main__":
    main()
