"""Environment throughput: our adapters against the raw environments, same run.

ManiSkill: PickCube-v1 on the CPU sim, stepped (1) raw through ManiSkill with
its ``pd_ee_delta_pose`` commands and (2) through our 8-D pose adapter in
``delta`` mode on the same controller. The raw run replays, from the same
seeds, exactly the commands the adapter sent in an untimed recording pass,
so both runs simulate the same trajectories (checked) and the ratio is the
adapter's own cost. Target: an adapter step within 1.2x of the raw step
(ratio >= 0.83). ``next_best_pose`` actions, which run the physics of a whole
hold and skip ManiSkill's observation on all but its last step, have no raw
counterpart step for step: ``benchmarks/action_cost.py`` measures them.

Actors: ``Actor.collect`` with a freshly initialised SAC policy (GPP and BPP
pose heads) on PickCube-v1 ``delta``, with ``env.num_envs`` 1 and 4 envs per
actor. The time its envs' ``step`` calls take inside ``collect`` is measured
too, so the actor's efficiency is ``env time / collect time`` on the very
trajectories it produced (random actions would drive the arm elsewhere, and
physics costs differ with the motion). Target: >= 0.9 for both heads.

Wahba: episodes per second of ``WahbaEnv`` (one reset + step each) against
``WahbaBatch`` (B problems per reset + step).

Raw and adapter steps alternate. Steps/s are the best of ``--repeats`` runs
(the machine is shared; the best run is the least disturbed one); the ratio
is the median over runs of adapter/raw speed within a run, by wall clock and
by process CPU time (which other processes disturb less). Only ``step``
calls are timed for ManiSkill; resets, identical on both sides, are not.

Usage: ``.venv/bin/python benchmarks/envs.py [--steps 500] [--repeats 3]``
"""

from __future__ import annotations

import pathlib
import sys

# This script is named like the package it measures: drop its own folder
# from the import path so that ``import envs`` finds the package.
_HERE = pathlib.Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if pathlib.Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))

import argparse  # noqa: E402
import functools  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import envs  # noqa: E402
from benchmarks.timing import cpu_us_per_call  # noqa: E402
from envs.maniskill.config import ManiSkillConfig  # noqa: E402

TASK = "PickCube-v1"


class _Recorder(gym.Wrapper):
    """Keeps every action passed to the wrapped env's ``step``."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.actions: list[Any] = []

    def step(self, action: Any) -> Any:
        self.actions.append(None if action is None else np.array(action, copy=True))
        return self.env.step(action)


def _actions(n: int, seed: int) -> np.ndarray:
    """Random 8-D pose actions: uniform translation and gripper, Gaussian quaternion."""
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1.0, 1.0, size=(n, 8)).astype(np.float32)
    actions[:, 3:7] = rng.normal(size=(n, 4))
    return actions


class _Clock:
    """Accumulates wall-clock and process CPU seconds over timed sections."""

    def __init__(self) -> None:
        self.wall = 0.0
        self.cpu = 0.0
        self.steps = 0

    def time(self, fn: Any, *args: Any) -> Any:
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn(*args)
        self.wall += time.perf_counter() - w0
        self.cpu += time.process_time() - c0
        return out


def _interleaved_episode(
    adapter: Any,
    raw: gym.Env,
    start: int,
    actions: np.ndarray,
    commands: list[Any],
    ours: _Clock,
    base: _Clock,
) -> None:
    """One episode on both envs in lockstep: an adapter step, then its raw commands.

    Alternating step by step makes load from other processes fall on both
    sides alike. Raises if the two trajectories differ.
    """
    adapter.reset(seed=start)
    raw.reset(seed=start)
    k = 0
    for action in actions:
        obs_ours, _, terminated, truncated, info = ours.time(adapter.step, action)
        n = info.get("control_steps", 1)
        ours.steps += n
        for command in commands[k : k + n]:
            obs_raw = base.time(raw.step, command)[0]
        base.steps += n
        k += n
        if not np.array_equal(obs_raw[0].numpy(), obs_ours):
            raise RuntimeError(f"raw replay and adapter diverged in episode {start}")
        if terminated or truncated:
            break
    if k != len(commands):
        raise RuntimeError(f"episode {start}: adapter took {k} control steps, raw {len(commands)}")


def _record(
    mode: str, actions: np.ndarray, episode_len: int, config: ManiSkillConfig
) -> list[tuple[int, list[Any]]]:
    """The controller commands the adapter sends for ``actions``, split by episode."""
    from envs.maniskill.make import episode_steps, maniskill_kwargs
    from envs.maniskill.pose_action import PoseActionEnv

    raw = gym.make(TASK, **maniskill_kwargs(TASK, mode, config))
    recorder = _Recorder(raw)
    steps, _ = episode_steps(TASK, mode, config)
    adapter = PoseActionEnv(recorder, TASK, mode, config, steps)
    episodes = []
    for start in range(0, len(actions), episode_len):
        adapter.reset(seed=start)
        recorder.actions = []
        for action in actions[start : start + episode_len]:
            _, _, terminated, truncated, _ = adapter.step(action)
            if terminated or truncated:
                break
        episodes.append((start, recorder.actions))
    adapter.close()
    return episodes


def bench_maniskill(mode: str, n_actions: int, repeats: int) -> None:
    from envs.maniskill.make import maniskill_kwargs

    config = ManiSkillConfig()
    episode_len = 50  # PickCube-v1's limit, in control steps
    actions = _actions(n_actions, seed=0)
    episodes = _record(mode, actions, episode_len, config)
    best_raw = best_ours = 0.0
    wall_ratios, cpu_ratios = [], []
    for _ in range(repeats):
        # Fresh envs each repeat: PhysX keeps some state across resets, so only
        # envs with the same history replay bit for bit.
        adapter = envs.make(TASK, action_mode=mode)
        raw = gym.make(TASK, **maniskill_kwargs(TASK, mode, config))
        ours, base = _Clock(), _Clock()
        for start, commands in episodes:
            episode_actions = actions[start : start + episode_len]
            _interleaved_episode(adapter, raw, start, episode_actions, commands, ours, base)
        best_raw = max(best_raw, base.steps / base.wall)
        best_ours = max(best_ours, ours.steps / ours.wall)
        # Per-repeat ratios pair runs made at the same time; their median is shown.
        wall_ratios.append(base.wall / ours.wall)
        cpu_ratios.append(base.cpu / ours.cpu)
        control_mode = raw.unwrapped.control_mode
        adapter.close()
        raw.close()
    print(
        f"ManiSkill {TASK} {mode} ({control_mode}, {base.steps} control steps, identical "
        f"trajectories): raw {best_raw:.1f} steps/s | adapter {best_ours:.1f} steps/s | "
        f"ratio {np.median(wall_ratios):.3f} wall, {np.median(cpu_ratios):.3f} CPU time "
        "(target >= 0.83: an adapter step within 1.2x of the raw one)"
    )


def bench_actor(n_steps: int, repeats: int) -> None:
    from services.actor import Actor
    from services.config import RunConfig

    for n_envs in (1, 4):
        for kind in ("gpp_pose_tanh", "bpp_pose_tanh"):
            config = RunConfig(
                env={"name": TASK, "action_mode": "delta", "num_envs": n_envs},
                algo="sac",
                head={"kind": kind},
            )
            actor = Actor(config, actor_index=0)
            actor.version = 0  # act with the initial weights
            inner = actor.group.step
            env_cpu = [0.0]

            def timed(
                action: np.ndarray, episodes: Any, inner: Any = inner, env_cpu: list = env_cpu
            ) -> Any:
                start = time.process_time()
                out = inner(action, episodes)
                env_cpu[0] += time.process_time() - start
                return out

            actor.group.step = timed  # type: ignore[method-assign]
            actor.collect(4, warmup=False)
            shares, policy_ms = [], []
            vector_steps = max(1, n_steps // n_envs)
            for _ in range(repeats):
                env_cpu[0] = 0.0
                start = time.process_time()
                actor.collect(vector_steps, warmup=False)
                total = time.process_time() - start
                shares.append(env_cpu[0] / total)
                policy_ms.append(1e3 * (total - env_cpu[0]) / vector_steps)
            actor.close()
            print(
                f"Actor {TASK} delta, {kind}, {n_envs} env(s) per actor: env share of collect "
                f"{np.median(shares):.3f} (target >= 0.9), policy and bookkeeping "
                f"{np.median(policy_ms):.2f} ms per vector step"
            )


@torch.no_grad()
def bench_policy_call(n: int) -> None:
    """What an actor's policy call costs, and where a Bingham head's goes."""
    from bpp.algos import SACPolicy
    from bpp.distributions.bingham import Bingham, gram_schmidt
    from bpp.networks import NetworkConfig
    from envs import EnvConfig
    from envs.spaces import spaces_from_config
    from services.config import HeadConfig
    from services.policy import build_head

    obs_space, space = spaces_from_config(EnvConfig(name=TASK, action_mode="delta"))
    torch.manual_seed(0)
    for kind in ("gpp_pose_tanh", "bpp_pose_tanh"):
        head = build_head(HeadConfig(kind=kind), space)
        policy = SACPolicy(obs_space.shape, head, NetworkConfig())
        for batch in (1, 4):
            obs = torch.randn(batch, *obs_space.shape)
            act = cpu_us_per_call(functools.partial(policy.act, obs), n)
            network = cpu_us_per_call(functools.partial(policy, obs), n)
            print(
                f"Policy call {kind}, batch {batch}: act {act:.0f} us, "
                f"network alone {network:.0f} us"
            )
    v = torch.randn(1, 19)
    vectors = v[:, 3:].reshape(1, 4, 4)
    dist = Bingham.from_vector(v, validate_args=False)
    from_vector = cpu_us_per_call(lambda: Bingham.from_vector(v, validate_args=False), n)
    print(
        f"Bingham parts, batch 1: from_vector {from_vector:.0f} us (of which "
        f"gram_schmidt {cpu_us_per_call(lambda: gram_schmidt(vectors), n):.0f} us), sample "
        f"{cpu_us_per_call(dist.sample, n):.0f} us"
    )


def bench_wahba(episodes: int, batch_size: int, repeats: int) -> None:
    rng = np.random.default_rng(0)
    actions = rng.normal(size=(episodes, 4))
    single = envs.make("bpp/Wahba-v0", seed=0)
    batch = envs.make("bpp/Wahba-v0", seed=0, num_envs=batch_size)
    n_batches = max(1, episodes // batch_size)
    batch_actions = rng.normal(size=(n_batches, batch_size, 4))
    best_single, best_batch = 0.0, 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        for action in actions:
            single.reset()
            single.step(action)
        best_single = max(best_single, episodes / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        for action in batch_actions:
            batch.reset()
            batch.step(action)
        best_batch = max(best_batch, n_batches * batch_size / (time.perf_counter() - t0))
    print(
        f"Wahba (N=100): single env {best_single:9.0f} episodes/s | batched (B={batch_size}) "
        f"{best_batch:9.0f} episodes/s | ratio {best_batch / best_single:.1f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=500, help="delta-mode actions per run")
    parser.add_argument("--repeats", type=int, default=5, help="runs of each benchmark")
    parser.add_argument("--wahba-episodes", type=int, default=20000)
    parser.add_argument("--batch-size", type=int, default=1024)
    args = parser.parse_args()
    torch.set_num_threads(1)
    # ManiSkill 3.0.1 calls np.isnan on torch tensors, which numpy 2 warns about every step.
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    print(f"torch threads: {torch.get_num_threads()}")
    bench_maniskill("delta", args.steps, args.repeats)
    bench_policy_call(2000)
    bench_actor(args.steps // 2, args.repeats)
    bench_wahba(args.wahba_episodes, args.batch_size, args.repeats)


if __name__ == "__main__":
    main()
