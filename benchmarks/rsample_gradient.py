"""Bias, variance and cost of the two estimators of the Bingham rsample gradient in z.

The test function is ``f_j(x) = (m_j . x)^2``, whose exact gradient is known:
``d E[f_j] / dz_i = d^2 log N / dz_j dz_i`` (the Hessian of the exact
normaliser). For each dispersion vector, ``n`` samples each give a
per-sample estimate of the 3 x 3 matrix ``d E[f_j] / dz_i``:

- ``pathwise``: the ACG proposal's pathwise gradient alone (``rsample``);
- ``unbiased``: plus the score-function correction of reparameterised
  acceptance-rejection (``rsample_with_score`` through
  ``score_corrected_mean``, leave-one-out baseline).

Columns: ``diag ratio``, the mean estimate over the exact value for ``j = i``
(1 is unbiased); ``max |bias|/se``, the largest deviation from the exact
matrix in standard errors over all nine entries; ``var ratio``, the mean over
the nine entries of the per-sample variance relative to the pathwise one;
``rmse@B``, the root-mean-square error of a batch-``B`` mean estimate
(``sqrt(bias^2 + var / B)``, averaged over entries) relative to the RMS of the
exact matrix. Last, the time of one actor-like step (sample, log-density,
surrogate loss, backward to the 19-vectors) at batch ``B`` with each
estimator.

Run: python benchmarks/rsample_gradient.py [--samples 200000] [--batch 64] [--threads 1]
"""

from __future__ import annotations

import argparse

import torch
from timing import best_block_times

from bpp import Bingham
from bpp.distributions.base import score_corrected_mean
from bpp.distributions.pose import BinghamRotationHead
from bpp.normalizers import second_moments

POINTS = [
    (-0.02, -0.01, 0.0),
    (-2.0, -1.0, -0.5),
    (-8.0, -3.0, -1.0),
    (-50.0, -10.0, -1.0),
    (-56.0, -56.0, -56.0),
    (-400.0, -30.0, -0.5),
]


def exact_hessian(z: tuple[float, float, float]) -> torch.Tensor:
    zz = torch.tensor(z, dtype=torch.float64, requires_grad=True)
    m = second_moments(zz)
    return torch.stack([torch.autograd.grad(m[j], zz, retain_graph=True)[0] for j in range(3)])


def per_sample(z: tuple[float, float, float], n: int, estimator: str, seed: int) -> torch.Tensor:
    """``(n, 3, 3)`` per-sample estimates of ``d E[(m_j . x)^2] / dz_i``."""
    M = torch.linalg.qr(
        torch.randn(4, 4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    )[0]
    zr = torch.tensor(z, dtype=torch.float64).expand(n, 3).clone().requires_grad_(True)
    torch.manual_seed(seed)
    x, score = Bingham(M, zr, validate_args=False).rsample_with_score()
    if estimator == "pathwise":
        score = score.detach()
    proj2 = (x @ M)[:, :3] ** 2
    rows = []
    for j in range(3):
        loss = score_corrected_mean(proj2[:, j], score)
        rows.append(torch.autograd.grad(loss, zr, retain_graph=True)[0] * n)
    return torch.stack(rows, dim=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--samples", type=int, default=200_000)
    parser.add_argument("--batch", type=int, default=64, help="batch size B (the Wahba config's)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    n, batch = args.samples, args.batch
    print(f"{n} samples per point, float64, batch B = {batch}")
    header = (
        f"{'z':>22} {'estimator':>9} {'diag ratio':>20} {'max |bias|/se':>14} "
        f"{'var ratio':>10} {f'rmse@{batch}':>10}"
    )
    print(header)
    print("-" * len(header))
    for k, z in enumerate(POINTS):
        exact = exact_hessian(z)
        scale = float(exact.pow(2).mean().sqrt())
        var_pathwise = None
        for estimator in ("pathwise", "unbiased"):
            g = per_sample(z, n, estimator, seed=100 + k)
            mean, var = g.mean(0), g.var(0)
            se = (var / n).sqrt()
            if var_pathwise is None:
                var_pathwise = var
            ratio = (mean.diagonal() / exact.diagonal()).tolist()
            bias_se = float(((mean - exact).abs() / se).max())
            var_ratio = float((var / var_pathwise).mean())
            rmse = float(((mean - exact).pow(2) + var / batch).mean().sqrt()) / scale
            print(
                f"{z!s:>22} {estimator:>9} {' '.join(f'{r:.3f}' for r in ratio):>20} "
                f"{bias_se:>14.1f} {var_ratio:>10.2f} {rmse:>10.3f}"
            )

    # Cost of one actor-like step at batch B, float32 (the training dtype).
    gen = torch.Generator().manual_seed(0)
    params = torch.randn(batch, 19, generator=gen)
    params[:, :3] += 3.0  # |z| ~ 20-60, about where SAC's target entropy sits
    params.requires_grad_(True)
    target = torch.randn(batch, 4, generator=gen)

    def step(estimator: str) -> None:
        dist = BinghamRotationHead(rsample_grad=estimator).distribution(params)
        action, log_prob, score = dist.rsample_with_log_prob_and_score()
        loss = 0.1 * log_prob - (action * target).sum(-1) ** 2
        score_corrected_mean(loss, score).backward()
        params.grad = None

    times = best_block_times(
        {e: (lambda e=e: step(e)) for e in ("pathwise", "unbiased")}, calls_per_block=20, blocks=15
    )
    print(
        f"\nactor-like step at B = {batch}, float32, one thread: "
        + ", ".join(f"{e} {1e6 * t:.0f} us" for e, t in times.items())
        + f" (unbiased / pathwise = {times['unbiased'] / times['pathwise']:.2f})"
    )


if __name__ == "__main__":
    main()
