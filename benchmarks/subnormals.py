"""What flushing subnormals (``bpp.algos.optim.subnormals_flushed``) is worth in a long SAC run.

Two learners with the same seed, network (256x256, batch 256, one thread)
and replay (Pendulum-shaped random transitions) train side by side, in
alternating rounds, one as shipped and one with the flush turned off. Per
round it prints both update times, their ratio, and how many of the
critics' Adam first moments are subnormal in the unflushed learner.

Run: ``.venv/bin/python benchmarks/subnormals.py [--rounds 6] [--steps 400]``
"""

from __future__ import annotations

import argparse
import contextlib
import time

import numpy as np
import torch

import bpp.algos.sac as sac_module
from bpp.algos.sac import SAC, SACConfig
from bpp.distributions.gaussian import TanhGaussianHead

SMALLEST_NORMAL = torch.finfo(torch.float32).tiny


def make_learner() -> SAC:
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    n = 10_000
    learner = SAC((3,), TanhGaussianHead(1, -2.0, 2.0), SACConfig())
    learner.add(
        {
            "obs": rng.normal(size=(n, 3)),
            "action": rng.uniform(-2.0, 2.0, size=(n, 1)),
            "reward": rng.normal(size=n),
            "next_obs": rng.normal(size=(n, 3)),
            "terminated": (rng.random(n) < 0.01).astype(np.float32),
        }
    )
    return learner


def subnormal_moments(learner: SAC) -> int:
    moments = [s["exp_avg"] for s in learner.critic_opt.state.values()]
    return sum(int(((m != 0) & (m.abs() < SMALLEST_NORMAL)).sum()) for m in moments)


def ms_per_update(learner: SAC, steps: int, flush: bool) -> float:
    shipped = sac_module.subnormals_flushed
    if not flush:
        sac_module.subnormals_flushed = contextlib.nullcontext
    try:
        t0 = time.perf_counter()
        learner.train(steps)
        return (time.perf_counter() - t0) / steps * 1e3
    finally:
        sac_module.subnormals_flushed = shipped


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=6, help="alternating rounds")
    parser.add_argument("--steps", type=int, default=400, help="updates per learner per round")
    args = parser.parse_args()
    torch.set_num_threads(1)
    flushed, unflushed = make_learner(), make_learner()
    print("updates  flushed ms  unflushed ms  ratio  subnormal moments (unflushed)")
    for r in range(1, args.rounds + 1):
        on = ms_per_update(flushed, args.steps, flush=True)
        off = ms_per_update(unflushed, args.steps, flush=False)
        print(
            f"{r * args.steps:7d}  {on:10.2f}  {off:12.2f}  {off / on:5.2f}  "
            f"{subnormal_moments(unflushed):,}"
        )


if __name__ == "__main__":
    main()
