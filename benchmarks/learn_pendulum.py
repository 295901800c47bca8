"""Our SAC and PPO (Gaussian heads) against Stable-Baselines3's on gymnasium ``Pendulum-v1``.

Both sides use SB3's default hyperparameters and the same budget: SAC 20k
env steps, PPO 100k env steps (49 rollouts of 2048, as SB3's ``learn``
rounds up), 3 seeds each. After training, each policy is evaluated for 10
episodes with its deterministic action (the mode), on an env seeded
``1000 + seed``. Prints the per-seed returns, the means, and SB3's seed
spread (min, max, std).

Matching SB3's maths:

- SAC: SB3 keeps actions in ``[-1, 1]`` and rescales them for the env; our
  ``TanhGaussianHead(1, -2, 2)`` acts in env units, so its log-density is
  lower by ``log 2`` per dimension. SB3's target entropy ``-1`` therefore
  becomes ``-1 + log 2`` here, the same constraint on the same policy, which
  is the head's default target.
  For the first ``learning_starts`` steps both act uniformly at random.
- PPO: ``DiagGaussianHead(1)`` without bounds and a state-independent
  ``log_std`` (init 0), unclipped actions stored, clipped to ``[-2, 2]`` for
  the env, as SB3 does.

Run: ``.venv/bin/python benchmarks/learn_pendulum.py`` (full budget: tens of
minutes on one core) or ``--quick`` (SAC 3k, PPO 20k steps, 2 seeds).
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np
import torch

from bpp.algos.ppo import PPO, PPOConfig
from bpp.algos.sac import SAC, SACConfig
from bpp.distributions.gaussian import DiagGaussianHead, TanhGaussianHead

ENV_ID = "Pendulum-v1"
EVAL_EPISODES = 10


def evaluate(act, seed: int) -> float:
    """Mean return of ``act(obs (1, 3)) -> action (1,)`` over EVAL_EPISODES episodes."""
    env = gym.make(ENV_ID)
    returns = []
    for ep in range(EVAL_EPISODES):
        obs, _ = env.reset(seed=1000 + seed + ep)
        done, total = False, 0.0
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act(obs))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def ours_sac(seed: int, steps: int) -> float:
    torch.manual_seed(seed)
    env = gym.make(ENV_ID)
    env.action_space.seed(seed)
    low, high = env.action_space.low, env.action_space.high
    head = TanhGaussianHead(1, low, high)
    sac = SAC((3,), head, SACConfig(), seed=seed)
    obs, _ = env.reset(seed=seed)
    for t in range(steps):
        if t < sac.config.learning_starts:
            action = env.action_space.sample()
        else:
            action = sac.policy.act(torch.as_tensor(obs).unsqueeze(0))[0].numpy()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        sac.add(
            {
                "obs": obs[None],
                "action": action[None],
                "reward": [reward],
                "next_obs": next_obs[None],
                "terminated": [terminated],
                "truncated": [truncated],
            }
        )
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
        if sac.updates_due:
            sac.train(sac.updates_due)

    def act(o: np.ndarray) -> np.ndarray:
        return sac.policy.act(torch.as_tensor(o).unsqueeze(0), deterministic=True)[0].numpy()

    return evaluate(act, seed)


def ours_ppo(seed: int, steps: int) -> float:
    torch.manual_seed(seed)
    env = gym.make(ENV_ID)
    low, high = env.action_space.low, env.action_space.high
    cfg = PPOConfig()
    ppo = PPO((3,), DiagGaussianHead(1), cfg, n_envs=1, state_independent=[1], seed=seed)
    obs, _ = env.reset(seed=seed)
    n = cfg.n_steps
    collected = 0
    while collected < steps:
        seg = {
            k: np.zeros((n, 1, *shape), np.float32)
            for k, shape in (
                ("obs", (3,)),
                ("next_obs", (3,)),
                ("action", (1,)),
                ("reward", ()),
                ("terminated", ()),
                ("truncated", ()),
                ("log_prob", ()),
                ("value", ()),
            )
        }
        for t in range(n):
            a, lp, v = ppo.policy.act_with_info(torch.as_tensor(obs).unsqueeze(0))
            action = a[0].numpy()
            next_obs, reward, terminated, truncated, _ = env.step(np.clip(action, low, high))
            for k, x in (
                ("obs", obs),
                ("next_obs", next_obs),
                ("action", action),
                ("reward", reward),
                ("terminated", terminated),
                ("truncated", truncated),
                ("log_prob", lp[0]),
                ("value", v[0]),
            ):
                seg[k][t, 0] = x
            obs = next_obs
            if terminated or truncated:
                obs, _ = env.reset()
        ppo.add({**seg, "policy_version": ppo.version})
        ppo.train()
        collected += n

    def act(o: np.ndarray) -> np.ndarray:
        a = ppo.policy.act(torch.as_tensor(o).unsqueeze(0), deterministic=True)[0].numpy()
        return np.clip(a, low, high)

    return evaluate(act, seed)


def sb3_run(algo: str, seed: int, steps: int) -> float:
    from stable_baselines3 import PPO as SB3PPO
    from stable_baselines3 import SAC as SB3SAC

    cls = SB3SAC if algo == "sac" else SB3PPO
    model = cls("MlpPolicy", gym.make(ENV_ID), seed=seed, device="cpu")
    model.learn(steps)

    def act(o: np.ndarray) -> np.ndarray:
        return model.predict(o, deterministic=True)[0]

    return evaluate(act, seed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="SAC 3k, PPO 20k steps, 2 seeds")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    budgets = {"sac": 3_000, "ppo": 20_000} if args.quick else {"sac": 20_000, "ppo": 100_000}
    seeds = [0, 1] if args.quick else [0, 1, 2]
    ours = {"sac": ours_sac, "ppo": ours_ppo}

    for algo in ("sac", "ppo"):
        steps = budgets[algo]
        mine, theirs = [], []
        for seed in seeds:
            t0 = time.perf_counter()
            mine.append(ours[algo](seed, steps))
            t1 = time.perf_counter()
            theirs.append(sb3_run(algo, seed, steps))
            t2 = time.perf_counter()
            print(
                f"{algo.upper()} seed {seed}: ours {mine[-1]:8.1f} ({t1 - t0:5.0f} s)"
                f"   SB3 {theirs[-1]:8.1f} ({t2 - t1:5.0f} s)",
                flush=True,
            )
        spread = statistics.stdev(theirs) if len(theirs) > 1 else 0.0
        print(
            f"{algo.upper()} {steps} steps, {len(seeds)} seeds, mean eval return over"
            f" {EVAL_EPISODES} episodes: ours {np.mean(mine):8.1f}   SB3 {np.mean(theirs):8.1f}"
            f"   SB3 seed spread [{min(theirs):.1f}, {max(theirs):.1f}] std {spread:.1f}"
            f"   ours within/above SB3 spread: {np.mean(mine) >= min(theirs)}",
            flush=True,
        )


if __name__ == "__main__":
    main()
