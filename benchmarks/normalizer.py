"""Accuracy and speed of the exact Bingham log-normaliser, beside the paper's MLP.

Accuracy: |error in log N| against a 30-digit mpmath evaluation of docs/design.md's
1-D identity (tests/reference.py), over z drawn from [-1000, 0]^3 (half
log-uniform in |z_i| from 1e-4, half uniform), plus ties and extremes. The
reference itself is first checked against two independent methods: scipy
``tplquad`` over S^3 and the triple power series, on points where those are
accurate.

Speed: forward plus backward (gradient with respect to z), batch 256, float32,
one thread, against the paper-style MLP normaliser (3->64->64->1, tanh), timed
side by side in interleaved blocks (best block per candidate). Target: ratio
<= 1.0. Also the float32 table evaluation alone (value and gradient, no
autograd), by the C++ kernel and by the pure-torch fallback.

Also the two learned normalisers over the paper's range: the shipped
``MLPNormalizer`` (fits log N) and ``PaperMLPNormalizer`` (the paper's net,
regressing N itself), |error in log N| against the exact float64 value (itself
accurate to about 1e-11) over ``--paper-points`` points uniform on ``[-500, 0]^3``.

Run: python benchmarks/normalizer.py [--points 300] [--paper-points 100000] [--learned-only]
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import torch
from timing import best_block_times

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
from reference import (
    log_normalizer_mpmath,
    log_normalizer_series,
    log_normalizer_tplquad,
)

from bpp import log_normalizer
from bpp.normalizers import load_paper_normalizer, load_shipped_normalizer, paper_mlp
from bpp.normalizers.chebyshev_table import chebyshev_table


def sample_points(n: int, gen: torch.Generator) -> torch.Tensor:
    half = n // 2
    log_uniform = -(10 ** (7.0 * torch.rand(half, 3, generator=gen, dtype=torch.float64) - 4.0))
    uniform = -1000.0 * torch.rand(n - half, 3, generator=gen, dtype=torch.float64)
    special = torch.tensor(
        [
            [0.0, 0.0, 0.0],
            [-1000.0, -1000.0, -1000.0],
            [-1000.0, -1e-3, -1e-4],
            [-1000.0, -1000.0, 0.0],
            [-1000.0, 0.0, 0.0],
            [-5.0, -5.0, -5.0],
            [-40.0, -40.0, -40.0],
            [-1e-3, -1e-3, -1e-3],
        ],
        dtype=torch.float64,
    )
    return torch.cat([special, log_uniform, uniform]).clamp(min=-1000.0)


def check_reference() -> None:
    print("Reference check (mpmath 1-D identity vs independent methods):")
    for z in [(-1.0, -2.0, -3.0), (-8.0, -0.5, -0.5), (-20.0, -10.0, -2.0)]:
        ref = log_normalizer_mpmath(z)
        print(f"  z={z}: |mpmath - tplquad| = {abs(ref - log_normalizer_tplquad(z)):.1e}")
    for z in [(-0.5, -1.0, -2.0), (-3.0, -3.0, 0.0)]:
        ref = log_normalizer_mpmath(z)
        print(f"  z={z}: |mpmath - series|  = {abs(ref - log_normalizer_series(z, 45)):.1e}")


def error_row(name: str, err: torch.Tensor) -> str:
    q = torch.quantile(err, torch.tensor([0.5, 0.99], dtype=err.dtype))
    return f"  {name:<28} {float(q[0]):>10.1e} {float(q[1]):>10.1e} {float(err.max()):>10.1e}"


def paper_range_errors(n: int, mlp_normalizer: torch.nn.Module) -> None:
    """|error in log N| of the learned normalisers, z uniform on the paper's [-500, 0]^3."""
    z = -500.0 * torch.rand(n, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    exact = log_normalizer(z)
    print(f"\nLearned normalisers, |error in log N| over {n} points uniform on [-500, 0]^3:")
    print(f"  {'':<28} {'median':>10} {'p99':>10} {'max':>10}")
    with torch.no_grad():
        for name, model in (
            ("MLPNormalizer (log N)", mlp_normalizer),
            ("PaperMLPNormalizer (N)", load_paper_normalizer()),
        ):
            err = (model.log_normalizer(z.float()).double() - exact).abs()
            print(error_row(name, err))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--points", type=int, default=300)
    parser.add_argument("--paper-points", type=int, default=100_000)
    parser.add_argument("--skip-accuracy", action="store_true")
    parser.add_argument(
        "--learned-only", action="store_true", help="only the learned normalisers' errors"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    mlp_normalizer = load_shipped_normalizer()
    if args.learned_only:
        paper_range_errors(args.paper_points, mlp_normalizer)
        return

    if not args.skip_accuracy:
        check_reference()
        z = sample_points(args.points, torch.Generator().manual_seed(0))
        ref = torch.tensor(
            [log_normalizer_mpmath(tuple(row)) for row in z.tolist()], dtype=torch.float64
        )
        print(f"\nAccuracy, |error in log N| over {len(z)} points in [-1000, 0]^3:")
        print(f"  {'':<28} {'median':>10} {'p99':>10} {'max':>10}")
        print(error_row("exact, float64", (log_normalizer(z) - ref).abs()))
        print(error_row("exact, float32", (log_normalizer(z.float()).double() - ref).abs()))
        # The MLP is trained on (and refuses inputs outside) the paper's range.
        paper = (z >= -500.0).all(-1)
        print(
            error_row(
                f"exact, float32, [-500,0]^3 ({int(paper.sum())})",
                (log_normalizer(z[paper].float()).double() - ref[paper]).abs(),
            )
        )
        with torch.no_grad():
            mlp = mlp_normalizer.log_normalizer(z[paper].float()).double()
        print(error_row("paper-style MLP, [-500,0]^3", (mlp - ref[paper]).abs()))
        paper_range_errors(args.paper_points, mlp_normalizer)

    batch = 256
    z = -500.0 * torch.rand(batch, 3, generator=torch.Generator().manual_seed(1))
    net = paper_mlp()

    def ours() -> None:
        zz = z.clone().requires_grad_(True)
        log_normalizer(zz).sum().backward()

    def ours_float64() -> None:
        zz = z.double().requires_grad_(True)
        log_normalizer(zz).sum().backward()

    def mlp() -> None:
        zz = z.clone().requires_grad_(True)
        net(zz).sum().backward()

    paper_normalizer = load_paper_normalizer()

    def paper_net() -> None:
        zz = z.clone().requires_grad_(True)
        paper_normalizer.log_normalizer(zz).sum().backward()

    def shipped_mlp() -> None:
        zz = z.clone().requires_grad_(True)
        mlp_normalizer.log_normalizer(zz).sum().backward()

    table = chebyshev_table()
    candidates = {"ours": ours, "mlp": mlp, "shipped": shipped_mlp, "ours64": ours_float64}
    candidates["paper"] = paper_net
    candidates["table_torch"] = lambda: table.evaluate_torch(z)
    if table.native:
        candidates["table_native"] = lambda: table(z)
    t = best_block_times(
        candidates,
        calls_per_block=40,
        blocks=30,
    )
    print(f"\nSpeed, forward + backward, batch {batch}, one thread (best of interleaved blocks):")
    print(f"  {'':<36} {'us/call':>9} {'vs MLP':>8}")
    rows = [
        ("paper-style MLP 3-64-64-1 (baseline)", t["mlp"]),
        ("exact log_normalizer, float32", t["ours"]),
        ("exact log_normalizer, float64", t["ours64"]),
        ("shipped MLPNormalizer, float32", t["shipped"]),
        ("PaperMLPNormalizer, float32", t["paper"]),
        ("  table value+grad, torch ops", t["table_torch"]),
    ]
    if table.native:
        rows.append(("  table value+grad, C++ kernel", t["table_native"]))
    for name, seconds in rows:
        print(f"  {name:<36} {seconds * 1e6:>9.1f} {seconds / t['mlp']:>8.2f}")
    path = "C++ kernel" if table.native else "pure-torch fallback (no C++ kernel)"
    print(f"\nfloat32 table path: {path}")
    print(f"ratio exact float32 / MLP = {t['ours'] / t['mlp']:.2f} (target <= 1.0)")


if __name__ == "__main__":
    main()
