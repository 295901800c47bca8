"""Where a finished Wahba policy points and how widely it samples.

For each run directory given, the final checkpoint's policy sees ``--problems``
fresh Wahba problems (its own config, a fixed seed) and reports, in degrees:

* the mode's rotation error: median, mean, 90th percentile, and the share of
  problems it misses by more than 45 degrees (the tail the mean return hides);
* the sample spread: the median angle between ``--samples`` policy samples and
  the policy's own mode, which is what SAC's entropy target sets;
* the samples' own rotation error (median).

The angle between unit quaternions ``a`` and ``b`` is ``2 acos |a . b|``, so
``q`` and ``-q`` count as the same rotation.

Run: ``python -m benchmarks.reproduce.spread runs/reproduce/cpu/wahba-sac-*-s?``
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from bpp.rotations import geodesic_angle, quat_normalize
from envs.factory import make_from_config
from services.checkpoint import load_checkpoint
from services.config import RunConfig, with_legacy_head
from services.policy import build_head, build_policy
from services.rollout import sent_obs_shape, wahba_points

__all__ = ["Spread", "angle_deg", "policy_spread"]


@dataclass(frozen=True)
class Spread:
    """One run's numbers (degrees; ``miss_45`` is a fraction); ``run`` is
    ``<root>/<run id>`` (the run directory's grandparent and its own name)."""

    run: str
    steps: int
    mode_median: float
    mode_mean: float
    mode_p90: float
    miss_45: float
    sample_to_mode_median: float
    sample_median: float


def angle_deg(a: Tensor, b: Tensor) -> Tensor:
    """Rotation angle between quaternions ``(..., 4)`` (any norm, as GPP's raw mode), in degrees."""
    return torch.rad2deg(geodesic_angle(quat_normalize(a), quat_normalize(b)))


@torch.no_grad()
def policy_spread(
    run_dir: Path, problems: int = 2000, samples: int = 16, seed: int = 12345
) -> Spread:
    """The numbers above for the latest checkpoint of the Wahba run in ``run_dir``.

    ValueError if the run is not a Wahba run or has no checkpoint.
    """
    state, meta = load_checkpoint(run_dir)
    config = RunConfig.model_validate(with_legacy_head(meta["config"]))
    if config.env.name != "bpp/Wahba-v0":
        raise ValueError(f"{run_dir} is a {config.env.name} run; the spread is for Wahba runs")
    env = make_from_config(config.env.model_copy(update={"num_envs": problems, "seed": seed}))
    try:
        obs, _ = env.reset(seed=seed)
        head = build_head(config.head, env.single_action_space)
        policy = build_policy(
            config, sent_obs_shape(env.single_observation_space.shape, True), head
        )
        policy.load_state_dict(state["learner"]["algo"]["policy"])
        torch.manual_seed(seed)
        dist = policy.distribution(torch.as_tensor(wahba_points(obs), dtype=torch.float32))
        mode = dist.mode
        drawn = torch.stack([dist.sample() for _ in range(samples)])
        _, _, _, _, info = env.step(mode.numpy())
    finally:
        env.close()
    errors = np.degrees(np.asarray(info["angle_error"], dtype=np.float64))
    truth = torch.as_tensor(np.asarray(info["q_true"]), dtype=torch.float32)
    return Spread(
        run=f"{run_dir.parent.parent.name}/{run_dir.name}",
        steps=int(meta["steps"]),
        mode_median=float(np.median(errors)),
        mode_mean=float(errors.mean()),
        mode_p90=float(np.percentile(errors, 90)),
        miss_45=float(np.mean(errors > 45.0)),
        sample_to_mode_median=float(angle_deg(drawn, mode.expand_as(drawn)).median()),
        sample_median=float(angle_deg(drawn, truth.expand_as(drawn)).median()),
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.reproduce.spread", description=__doc__)
    p.add_argument("runs", nargs="+", type=Path, help="run directories (Wahba, with checkpoints)")
    p.add_argument("--problems", type=int, default=2000, help="default 2000")
    p.add_argument("--samples", type=int, default=16, help="samples per problem (default 16)")
    args = p.parse_args(argv)
    print(
        "| run | steps | mode error median / mean / p90 (deg) | mode misses > 45 deg "
        "| samples to mode, median (deg) | sample error median (deg) |\n"
        "| --- | --- | --- | --- | --- | --- |"
    )
    for run in args.runs:
        try:
            s = policy_spread(run, args.problems, args.samples)
        except ValueError as err:
            print(f"spread: error: {err}", file=sys.stderr)
            return 2
        print(
            f"| {s.run} | {s.steps} | {s.mode_median:.1f} / {s.mode_mean:.1f} / {s.mode_p90:.1f} "
            f"| {100 * s.miss_45:.1f}% | {s.sample_to_mode_median:.1f} | {s.sample_median:.1f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
