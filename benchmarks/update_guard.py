"""What the learner's guard against non-finite updates costs: SAC rounds of one gradient step.

:meth:`services.learner.Learner.train_step` copies the networks' and optimizers' state
before each round and checks the losses and parameters after it. This times rounds of one
gradient step (the service's default, ``learner.publish_every = 1``) with the guard and
with it switched off, interleaved block by block so that both see the same machine load,
on a replay buffer of random transitions shaped as the config's env sends them.

Run: ``PYTHONPATH=. .venv/bin/python benchmarks/update_guard.py [--config C] [--blocks 7]
[--rounds 40]``. Prints the median time per round of each, their ratio, and the guard's
two parts timed alone.
"""

from __future__ import annotations

import pathlib
import sys

# benchmarks/envs.py would shadow the envs package: drop this folder from the import path.
_HERE = pathlib.Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if pathlib.Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
import timeit  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from services.config import load_config  # noqa: E402
from services.learner import Learner  # noqa: E402
from services.learner_service import env_spaces  # noqa: E402
from services.messages import TransitionBatch  # noqa: E402


def filled_learner(config_path: str) -> Learner:
    cfg = load_config(config_path)
    if cfg.algo != "sac":
        raise SystemExit(f"{config_path}: a SAC config is needed (rounds of one step)")
    obs_shape, space = env_spaces(cfg)
    learner = Learner(cfg, obs_shape, space, n_envs=cfg.env.num_envs)
    rng = np.random.default_rng(0)
    T, E = 64, cfg.env.num_envs
    for i in range(cfg.sac.learning_starts // (T * E) + 4):
        action = rng.uniform(-1, 1, (T, E, space.shape[0])).astype(np.float32)
        if cfg.head.is_bingham:
            start = 0 if cfg.head.kind == "bpp_rotation" else 3
            q = action[..., start : start + 4]
            action[..., start : start + 4] = q / np.linalg.norm(q, axis=-1, keepdims=True)
        learner.ingest(
            TransitionBatch(
                actor_id="bench",
                policy_version=0,
                seq=i,
                obs=rng.standard_normal((T, E, *obs_shape)).astype(np.float32),
                action=action,
                reward=rng.standard_normal((T, E)).astype(np.float32),
                next_obs=rng.standard_normal((T, E, *obs_shape)).astype(np.float32),
                terminated=np.zeros((T, E), bool),
                truncated=np.zeros((T, E), bool),
            )
        )
    return learner


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/wahba_sac_bpp.yaml")
    parser.add_argument("--blocks", type=int, default=7)
    parser.add_argument("--rounds", type=int, default=40)
    args = parser.parse_args()
    torch.set_num_threads(1)
    learner = filled_learner(args.config)
    guarded = learner._networks, learner._non_finite

    def block(guard: bool) -> float:
        if guard:
            learner._networks, learner._non_finite = guarded
        else:  # no copy, no check: the round as it was before the guard
            learner._networks = lambda: ([], 0)
            learner._non_finite = lambda metrics: None
        start = time.perf_counter()
        for _ in range(args.rounds):
            learner.train_step(max_updates=1)
        return (time.perf_counter() - start) / args.rounds

    block(True)  # warm-up
    on, off = [], []
    for _ in range(args.blocks):
        on.append(block(True))
        off.append(block(False))
    learner._networks, learner._non_finite = guarded
    copy_s = timeit.timeit(learner._networks, number=200) / 200
    check_s = timeit.timeit(lambda: learner._non_finite(learner.last_train), number=200) / 200
    tensors = learner._state_tensors()
    print(
        f"config {args.config}: {len(tensors)} tensors, {sum(t.numel() for t in tensors)} numbers"
    )
    print(
        f"round of 1 step: guard {statistics.median(on) * 1e3:.2f} ms, none "
        f"{statistics.median(off) * 1e3:.2f} ms, ratio "
        f"{statistics.median(on) / statistics.median(off):.3f}"
    )
    print(f"the copy alone {copy_s * 1e3:.3f} ms, the check alone {check_s * 1e3:.3f} ms")


if __name__ == "__main__":
    main()
