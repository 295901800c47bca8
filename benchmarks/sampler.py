"""Bingham sampler throughput against its own envelope's cost.

For each batch size B, ours draws one exact Bingham sample per row (Kent's
rejection sampler with the optimal ACG envelope, b solved per row) from a
given ``Bingham``. Two baselines, measured in the same run:

- ``randn``: ``torch.randn(B, 4)`` normalised, the bare cost of one envelope
  proposal with nothing rejected;
- ``Normal``: ``torch.distributions.Normal(mean, std).rsample()`` normalised,
  which is what a GPP rotation head does per action.

Target: <= 3x the envelope's cost at B = 4096. Acceptance rates are the exact
expectations, checked against the proposal counts.

``ours`` is ``sample()``; ``rsample`` is ``rsample()`` from parameters that
require grad (the sampler plus the differentiable rebuild of ``x = M w`` from
the accepted noise), forward only. The first line says which sampler ran: the
C++ kernel ``bpp/kernels/kent.cpp`` where it builds, else the pure-torch path
(also with ``BPP_NATIVE=0``).

Run: python benchmarks/sampler.py [--threads 1]
"""

from __future__ import annotations

import argparse

import torch
from timing import best_block_times

from bpp import Bingham, kernels


def parameters(batch: int, concentration: str, gen: torch.Generator) -> torch.Tensor:
    """Random 19-vectors: policy-like (|z| ~ 1-10) or concentrated (|z| ~ 100-500)."""
    v = torch.randn(batch, 19, generator=gen)
    if concentration == "concentrated":
        v[:, :3] += 4.5
    return v


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    path = "C++ kernel (bpp/kernels/kent.cpp)" if kernels.load("kent") else "pure torch"
    print(f"threads={args.threads}, float32, one sample per row, sampler: {path}")
    header = (
        f"{'z':>13} {'batch':>6} {'ours /s':>11} {'randn /s':>12} {'Normal /s':>11} "
        f"{'vs randn':>9} {'vs Normal':>10} {'rsample /s':>11} {'rs vs Normal':>13} "
        f"{'acceptance':>11} {'measured':>9}"
    )
    print(header)
    print("-" * len(header))
    for concentration in ("policy-like", "concentrated"):
        for batch in (1, 256, 4096):
            v = parameters(batch, concentration, gen)
            dist = Bingham.from_vector(v, validate_args=False)
            dist_grad = Bingham.from_vector(v.clone().requires_grad_(True), validate_args=False)

            def ours(dist=dist):
                return dist.sample()

            def ours_rsample(dist=dist_grad):
                return dist.rsample()

            def envelope(batch=batch):
                g = torch.randn(batch, 4)
                return g / g.norm(dim=-1, keepdim=True)

            mean, std = torch.zeros(batch, 4), torch.ones(batch, 4)

            def gaussian(mean=mean, std=std):
                g = torch.distributions.Normal(mean, std).rsample()
                return g / g.norm(dim=-1, keepdim=True)

            calls = max(5, 2000 // batch)
            t = best_block_times(
                {"ours": ours, "rsample": ours_rsample, "envelope": envelope, "normal": gaussian},
                calls_per_block=calls,
            )
            _, counts = dist.sample_with_proposal_counts((max(1, 20000 // batch),))
            expected = float(dist.acceptance_rate.mean())
            measured = float(1.0 / counts.double().mean())
            print(
                f"{concentration:>13} {batch:>6} {batch / t['ours']:>11,.0f} "
                f"{batch / t['envelope']:>12,.0f} {batch / t['normal']:>11,.0f} "
                f"{t['ours'] / t['envelope']:>9.2f} {t['ours'] / t['normal']:>10.2f} "
                f"{batch / t['rsample']:>11,.0f} {t['rsample'] / t['normal']:>13.2f} "
                f"{expected:>11.3f} {measured:>9.3f}"
            )


if __name__ == "__main__":
    main()
