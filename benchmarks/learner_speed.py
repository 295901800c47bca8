"""Learner throughput, ours against Stable-Baselines3, on the same network, batch and threads.

- ``sac``: gradient steps per second (batch 256, 256x256 ReLU actor and twin
  critics, squashed Gaussian head), on a replay buffer of Pendulum-shaped
  random transitions (obs 3, action 1). Beside them, the rate of an update
  that did nothing but its :data:`SAC_GEMMS` products of 256x256 matrices:
  a bound for this maths on this machine.
- ``ppo``: samples per second through ``train()`` (10 epochs over a
  2048-sample rollout, minibatch 64, diagonal Gaussian with a
  state-independent log-std), for SB3's default 64x64 tanh network and for 256x256.
- ``heads``: our SAC update with the GPP rotation head (squashed 4-D
  Gaussian, 8 params) beside the BPP head (Bingham, 19 params), same network.
- ``ppo-bpp``: our PPO's time per minibatch with the BPP rotation head, at
  ``ent_coef = 0`` (the entropy stays out of the loss) and at
  ``ent_coef = 0.01`` (the entropy's backward runs, as it did at every
  ``ent_coef`` before it was skipped at 0).
- ``pointnet``: forward+backward of the PointNet encoder presets at batch
  256, 100 points per cloud.

Trials alternate between the candidates so that all see the same machine
load (for SAC, each trial in a fresh process); the printed rates are
medians over trials (for SAC also the best trial), and a SAC trial's rate is
that of its fastest block of 10 updates.

Run: ``.venv/bin/python benchmarks/learner_speed.py [--only sac,heads] [--trials 5] [--threads 1]
[--sac-warmup 20]``; ``--sac-warmup 1000`` times the steady state of a long run (see
``bpp.algos.optim``).
"""

from __future__ import annotations

import argparse
import copy
import math
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch

from bpp.algos.ppo import PPO, PPOConfig
from bpp.algos.sac import SAC, SACConfig
from bpp.distributions.gaussian import DiagGaussianHead, TanhGaussianHead
from bpp.networks import NetworkConfig

OBS_DIM, ACT_DIM, N_DATA = 3, 1, 10_000


def random_transitions(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    return {
        "obs": rng.normal(size=(n, OBS_DIM)).astype(np.float32),
        "action": rng.uniform(-1.0, 1.0, size=(n, ACT_DIM)).astype(np.float32),
        "reward": rng.normal(size=n).astype(np.float32),
        "next_obs": rng.normal(size=(n, OBS_DIM)).astype(np.float32),
        "terminated": (rng.random(n) < 0.01).astype(np.float32),
        "truncated": np.zeros(n, np.float32),
    }


def timed(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def sb3_quiet(model) -> None:
    from stable_baselines3.common.logger import configure

    model.set_logger(configure(folder=None, format_strings=[]))


#: Products of 256x256 by 256x256 matrices in one SAC update at hidden 256,
#: batch 256, two critics: 2 actor forwards (s and s'), 6 critic forwards
#: (online at (s, a) and (s, a~), target at (s', a'), per critic), 4 for the
#: critic loss's backward (dW, dX of the middle layer, per critic), 2 for the
#: actor loss's backward through the frozen critics (dX only, per critic) and
#: 2 for the actor's own backward. The other layers are 3 or 1 wide. (SB3's
#: update also takes the critics' dW in the actor loss's backward: 18.)
SAC_GEMMS = 16

SAC_TRIALS = ("ours", "sb3", "gemms")
BENCHMARKS = ("sac", "ppo", "heads", "ppo-bpp", "pointnet")


#: Updates per timed block of a SAC trial.
SAC_BLOCK = 10


def best_block_rate(train: Callable[[int], object], steps: int) -> float:
    """Updates/s of ``train(SAC_BLOCK)`` over its fastest block, of ``steps // SAC_BLOCK``.

    The fastest block is the one least disturbed by other load on the machine.
    """
    best = min(timed(lambda: train(SAC_BLOCK)) for _ in range(max(steps // SAC_BLOCK, 1)))
    return SAC_BLOCK / best


def sac_trial(which: str, steps: int, warmup: int = 20) -> float:
    """Updates/s of one implementation, built, warmed up (``warmup`` updates) and timed here.

    ``which`` is ``"ours"``, ``"sb3"`` or ``"gemms"`` (an update that did
    nothing but its :data:`SAC_GEMMS` products); see :func:`best_block_rate`.
    """
    torch.manual_seed(0)
    if which == "gemms":
        a, b = torch.randn(256, 256), torch.randn(256, 256)

        def gemms_only(updates: int) -> None:
            for _ in range(updates * SAC_GEMMS):
                torch.mm(a, b)

        torch.mm(a, b)
        return best_block_rate(gemms_only, steps)
    data = random_transitions(np.random.default_rng(0), N_DATA)
    if which == "ours":
        # Same actions in env units (Pendulum's box is [-2, 2]).
        ours = SAC((OBS_DIM,), TanhGaussianHead(ACT_DIM, -2.0, 2.0), SACConfig())
        ours.add({**data, "action": 2.0 * data["action"]})
        ours.train(warmup)
        return best_block_rate(ours.train, steps)
    if which != "sb3":
        raise ValueError(
            f"unknown SAC trial {which!r}; allowed: {', '.join(map(repr, SAC_TRIALS))}"
        )
    from stable_baselines3 import SAC as SB3SAC

    theirs = SB3SAC(
        "MlpPolicy",
        gym.make("Pendulum-v1"),
        batch_size=256,
        policy_kwargs={"net_arch": [256, 256]},
        device="cpu",
    )
    sb3_quiet(theirs)
    for i in range(N_DATA):
        theirs.replay_buffer.add(
            data["obs"][i : i + 1],
            data["next_obs"][i : i + 1],
            data["action"][i : i + 1],
            data["reward"][i : i + 1],
            data["terminated"][i : i + 1],
            [{}],
        )
    theirs.train(gradient_steps=warmup, batch_size=256)
    return best_block_rate(lambda n: theirs.train(gradient_steps=n, batch_size=256), steps)


def bench_sac(steps: int, trials: int, threads: int, warmup: int) -> dict[str, list[float]]:
    """Updates/s of each of :data:`SAC_TRIALS`, one per trial.

    Every trial is a fresh process (this script with ``--sac-trial``), run in
    turn: in one shared process each learner slowed the other down, by up to
    20% for ours once SB3 had trained (measured), an effect of the process's
    history rather than of either implementation.
    """
    rates: dict[str, list[float]] = {which: [] for which in SAC_TRIALS}
    for _ in range(trials):
        for which, rate in rates.items():
            command = [sys.executable, __file__, "--sac-trial", which]
            command += ["--sac-steps", str(steps), "--threads", str(threads)]
            command += ["--sac-warmup", str(warmup)]
            done = subprocess.run(command, capture_output=True, text=True, check=False)
            if done.returncode != 0:
                raise RuntimeError(f"SAC trial {which!r} failed:\n{done.stderr.strip()}")
            rate.append(float(done.stdout.split()[-1]))
    return rates


def bench_ppo(
    data: dict[str, np.ndarray], hidden: tuple[int, ...], trials: int
) -> tuple[float, float]:
    from stable_baselines3 import PPO as SB3PPO

    env = gym.make("Pendulum-v1")
    torch.manual_seed(0)
    arch = {"pi": list(hidden), "vf": list(hidden)}
    theirs = SB3PPO("MlpPolicy", env, policy_kwargs={"net_arch": arch}, device="cpu", seed=0)
    theirs.learn(2048)  # one rollout (and one train); train() then reuses the rollout

    cfg = PPOConfig(net=NetworkConfig(hidden=hidden, activation="tanh"))
    ours = PPO((OBS_DIM,), DiagGaussianHead(ACT_DIM), cfg, state_independent=[ACT_DIM])
    n = cfg.n_steps
    obs = torch.as_tensor(data["obs"][:n])
    action, log_prob, value = ours.policy.act_with_info(obs)

    def fill() -> None:
        ours.add(
            {
                "obs": data["obs"][:n, None],
                "action": action.numpy()[:, None],
                "reward": data["reward"][:n, None],
                "next_obs": data["next_obs"][:n, None],
                "terminated": data["terminated"][:n, None],
                "truncated": data["truncated"][:n, None],
                "log_prob": log_prob.numpy()[:, None],
                "value": value.numpy()[:, None],
                "policy_version": ours.version,
            }
        )

    samples = cfg.n_epochs * n
    rates_theirs, rates_ours = [], []
    for _ in range(trials):
        rates_theirs.append(samples / timed(theirs.train))
        fill()
        rates_ours.append(samples / timed(ours.train))
    return statistics.median(rates_ours), statistics.median(rates_theirs)


def bench_heads(steps: int, trials: int) -> tuple[float, float]:
    """Our SAC's updates/s with the GPP and the BPP rotation head (obs 8, action 4)."""
    from bpp.distributions.gaussian import TanhGPPRotationHead
    from bpp.distributions.pose import BinghamRotationHead

    rng = np.random.default_rng(0)
    q = rng.normal(size=(N_DATA, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    data = {
        "obs": rng.normal(size=(N_DATA, 8)),
        "action": q,
        "reward": rng.normal(size=N_DATA),
        "next_obs": rng.normal(size=(N_DATA, 8)),
        "terminated": np.zeros(N_DATA),
    }
    learners = []
    for head in (TanhGPPRotationHead(), BinghamRotationHead()):
        torch.manual_seed(0)
        sac = SAC((8,), head, SACConfig(buffer_size=N_DATA))
        sac.add(data)
        sac.train(5)
        learners.append(sac)
    rates: list[list[float]] = [[], []]
    for _ in range(trials):
        for rate, sac in zip(rates, learners, strict=True):
            rate.append(steps / timed(lambda sac=sac: sac.train(steps)))
    return statistics.median(rates[0]), statistics.median(rates[1])


def bench_ppo_bpp(trials: int) -> tuple[float, float]:
    """Our PPO's ms per minibatch (64) with the BPP rotation head: ``ent_coef`` 0 and 0.01.

    Obs 8, SB3's 64x64 tanh network, a 2048-sample rollout of unit quaternions
    sampled by the policy itself, 10 epochs per ``train()``. Every trial
    starts both learners from the same initial state, so that they time the
    same parameters (the normaliser's cost depends on the dispersions).
    """
    from bpp.distributions.pose import BinghamRotationHead

    rng = np.random.default_rng(0)
    n = PPOConfig().n_steps
    obs = rng.normal(size=(n, 1, 8)).astype(np.float32)
    learners = []
    for ent_coef in (0.0, 0.01):
        torch.manual_seed(0)
        ppo = PPO((8,), BinghamRotationHead(), PPOConfig(ent_coef=ent_coef), seed=0)
        action, log_prob, value = ppo.policy.act_with_info(torch.as_tensor(obs[:, 0]))
        segment = {
            "obs": obs,
            "action": action.numpy()[:, None],
            "reward": rng.normal(size=(n, 1)),
            "next_obs": obs,
            "terminated": np.zeros((n, 1)),
            "truncated": np.zeros((n, 1)),
            "log_prob": log_prob.numpy()[:, None],
            "value": value.numpy()[:, None],
        }
        learners.append((ppo, segment, copy.deepcopy(ppo.state_dict())))
    minibatches = PPOConfig().n_epochs * math.ceil(n / PPOConfig().batch_size)
    times: list[list[float]] = [[], []]
    for _ in range(trials):
        for spent, (ppo, segment, initial) in zip(times, learners, strict=True):
            ppo.load_state_dict(initial)
            ppo.add({**segment, "policy_version": ppo.version})
            spent.append(timed(ppo.train) / minibatches * 1e3)
    return statistics.median(times[0]), statistics.median(times[1])


def bench_pointnet(trials: int) -> dict[str, tuple[int, float]]:
    """Parameters and seconds per forward+backward of each PointNet preset.

    Batch 256, 100 points of 6 numbers per cloud.
    """
    from bpp.networks import PointNetConfig, PointNetEncoder

    torch.manual_seed(0)
    x = torch.randn(256, 100, 6)
    nets = {
        "full": PointNetEncoder(PointNetConfig.full()),
        "small": PointNetEncoder(PointNetConfig.small()),
    }
    seconds: dict[str, list[float]] = {name: [] for name in nets}
    for _ in range(trials):
        for name, net in nets.items():
            seconds[name].append(timed(lambda net=net: net(x).sum().backward()))
    return {
        name: (sum(p.numel() for p in net.parameters()), statistics.median(seconds[name]))
        for name, net in nets.items()
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--only",
        default=",".join(BENCHMARKS),
        help=f"comma-separated benchmarks to run, of {', '.join(BENCHMARKS)} (default: all)",
    )
    parser.add_argument("--trials", type=int, default=5, help="alternating trials per benchmark")
    parser.add_argument("--sac-steps", type=int, default=200, help="SAC gradient steps per trial")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument(
        "--sac-warmup",
        type=int,
        default=20,
        help="SAC updates before timing (>= 1); a few hundred updates in, Adam's moments of "
        "dead units turn subnormal (see bpp.algos.optim), the steady state of a long run",
    )
    parser.add_argument(
        "--sac-trial", choices=SAC_TRIALS, help="internal: one SAC trial, then exit"
    )
    args = parser.parse_args()
    if args.sac_warmup < 1:
        parser.error(f"--sac-warmup must be >= 1, got {args.sac_warmup}")
    only = args.only.split(",")
    unknown = sorted(set(only) - set(BENCHMARKS))
    if unknown:
        parser.error(f"unknown benchmarks {unknown}; allowed: {', '.join(BENCHMARKS)}")
    torch.set_num_threads(args.threads)
    if args.sac_trial:
        print(sac_trial(args.sac_trial, args.sac_steps, args.sac_warmup))
        return
    data = random_transitions(np.random.default_rng(0), N_DATA)

    print(f"threads={args.threads} trials={args.trials} (medians)")
    if "sac" in only:
        sac = bench_sac(args.sac_steps, args.trials, args.threads, args.sac_warmup)
        for name, pick in (("median", statistics.median), ("best", max)):
            ours, theirs, floor = (pick(sac[k]) for k in ("ours", "sb3", "gemms"))
            print(
                f"SAC 256x256 batch 256 ({name:6s})  ours {ours:8.1f} updates/s   SB3"
                f" {theirs:8.1f} updates/s   ratio {ours / theirs:5.2f}x   (timed after"
                f" {args.sac_warmup} updates)"
            )
            print(
                f"  bound: the update's {SAC_GEMMS} 256^3 matrix products alone run at "
                f"{floor:6.1f} updates/s = {floor / theirs:4.2f}x SB3"
            )
    if "ppo" in only:
        for hidden in ((64, 64), (256, 256)):
            ours, theirs = bench_ppo(data, hidden, args.trials)
            name = "x".join(map(str, hidden))
            print(
                f"PPO {name:7s} batch 64    ours {ours:8.0f} samples/s   SB3 {theirs:8.0f}"
                f" samples/s   ratio {ours / theirs:5.2f}x"
            )
    if "heads" in only:
        gpp, bpp = bench_heads(max(args.sac_steps // 4, 10), args.trials)
        print(
            f"SAC head cost (ours)    GPP {gpp:8.1f} updates/s   BPP {bpp:8.1f} updates/s"
            f"   BPP update takes {gpp / bpp:5.2f}x the GPP update's time"
        )
    if "ppo-bpp" in only:
        skipped, included = bench_ppo_bpp(args.trials)
        print(
            f"PPO BPP 64x64 batch 64  ent_coef=0 {skipped:6.2f} ms/minibatch   ent_coef=0.01"
            f" {included:6.2f} ms/minibatch   ratio {included / skipped:5.2f}x"
        )
    if "pointnet" in only:
        for name, (params, seconds) in bench_pointnet(args.trials).items():
            print(
                f"PointNet {name:5s} batch 256, 100 points   {params:9,d} parameters"
                f"   forward+backward {seconds:7.3f} s"
            )


if __name__ == "__main__":
    main()
