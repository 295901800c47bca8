"""Train the paper's MLP normaliser and write ``bpp/normalizers/paper_mlp_normalizer.safetensors``.

The paper's design (:mod:`bpp.normalizers.paper_mlp`): one 3 -> 64 -> 64 -> 1
tanh net (:func:`bpp.normalizers.mlp.paper_mlp`) regressing ``N(Z)`` itself
with a squared error, on ``Z`` uniform over ``[-500, 0]^3``. Targets are
``exp(log_normalizer(z))`` from the exact library in float64 (the paper used
``scipy.integrate.tplquad``; the two agree to about 1e-11). The input is the
paper's linear scaling ``x = 2 sort(z) / 500 + 1``.

Evaluation uses fresh points: uniform on the range (the paper's figure of
merit) and log-uniform in ``|z_i|`` over ``[1e-3, 500]`` (the near-uniform
corner that policies pass through early), and prints the median, p99 and max
of ``|error in log N|``; the figures go into the file's metadata.

Usage (one thread, about a minute)::

    .venv/bin/python scripts/train_paper_mlp_normalizer.py
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
from pydantic import BaseModel, Field
from safetensors.torch import save_file
from torch import Tensor

from bpp.normalizers.exact import log_normalizer
from bpp.normalizers.mlp import Z_RANGE, mlp_features, paper_mlp
from bpp.normalizers.paper_mlp import PAPER_WEIGHTS, PaperMLPNormalizer


class TrainConfig(BaseModel):
    """Settings of one training run."""

    seed: int = Field(0, description="seed for data and initialisation")
    n_train: int = Field(1 << 17, description="training points, uniform on [-500, 0]^3")
    n_eval: int = Field(100_000, description="held-out points per evaluation distribution")
    steps: int = Field(30_000, description="Adam steps")
    batch: int = Field(2048, description="minibatch size")
    lr: float = Field(3e-3, description="initial Adam learning rate (cosine decay to lr/300)")
    out: Path = Field(PAPER_WEIGHTS, description="where to write the safetensors file")


def log_uniform_z(n: int, generator: torch.Generator) -> Tensor:
    """``(n, 3)`` float64 points with ``|z_i|`` log-uniform on ``[1e-3, 500]``."""
    log_lo, log_hi = math.log(1e-3), math.log(Z_RANGE)
    u = torch.rand(n, 3, generator=generator, dtype=torch.float64)
    return -torch.exp(log_lo + (log_hi - log_lo) * u)


def error_stats(err: Tensor) -> dict[str, float]:
    """Median, p99 and max of ``|err|``."""
    a = err.abs().double()
    return {
        "median": float(a.median()),
        "p99": float(torch.quantile(a, 0.99)),
        "max": float(a.max()),
    }


def evaluate(model: PaperMLPNormalizer, z: Tensor) -> dict[str, float]:
    """``|error in log N|`` statistics of ``model`` (float32 input) against the exact values."""
    with torch.no_grad():
        pred = model.log_normalizer(z.float()).double()
    return error_stats(pred - log_normalizer(z))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=TrainConfig().steps)
    parser.add_argument("--seed", type=int, default=TrainConfig().seed)
    parser.add_argument("--out", type=Path, default=TrainConfig().out)
    args = parser.parse_args()
    cfg = TrainConfig(steps=args.steps, seed=args.seed, out=args.out)
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)

    t0 = time.perf_counter()
    z = -Z_RANGE * torch.rand(cfg.n_train, 3, generator=g, dtype=torch.float64)
    z = torch.cat([z, torch.zeros(1, 3, dtype=torch.float64)])
    x = mlp_features(z).float()
    target = torch.exp(log_normalizer(z)).float()
    print(f"data: {z.shape[0]} points in {time.perf_counter() - t0:.1f} s")

    net = paper_mlp()
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps, eta_min=cfg.lr / 300)
    t0 = time.perf_counter()
    for _ in range(cfg.steps):
        idx = torch.randint(0, x.shape[0], (cfg.batch,), generator=g)
        loss = (net(x[idx]).squeeze(-1) - target[idx]).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        mse = float((net(x).squeeze(-1) - target).pow(2).mean())
    print(f"training: {time.perf_counter() - t0:.1f} s; final MSE in N {mse:.3g}")

    state = {f"n_net.{k}": v.detach().contiguous() for k, v in net.state_dict().items()}
    tmp = cfg.out.with_suffix(".tmp")
    save_file(state, str(tmp))
    model = PaperMLPNormalizer(tmp)

    eval_g = torch.Generator().manual_seed(cfg.seed + 1)
    uniform = -Z_RANGE * torch.rand(cfg.n_eval, 3, generator=eval_g, dtype=torch.float64)
    report = {
        "uniform": evaluate(model, uniform),
        "log_uniform": evaluate(model, log_uniform_z(cfg.n_eval, eval_g)),
        "at_zero": evaluate(model, torch.zeros(1, 3, dtype=torch.float64)),
    }
    for split, s in report.items():
        print(f"|error in log N| {split:12s} " + "  ".join(f"{k} {v:.4g}" for k, v in s.items()))

    metadata = {"config": cfg.model_dump_json(exclude={"out"}), "eval": json.dumps(report)}
    save_file(state, str(cfg.out), metadata=metadata)
    tmp.unlink()
    print(f"wrote {cfg.out} ({cfg.out.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
