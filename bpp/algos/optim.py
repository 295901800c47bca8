"""Optimizer plumbing shared by SAC and PPO: Adam, called cheaply, and subnormal flushing.

Subnormals: Adam's first moment ``m <- 0.9 m + 0.1 g`` of a parameter whose
gradient stays zero (a dead ReLU unit, common in SAC's critics) decays by
10x every 22 steps and enters float32's subnormal range (below about
1.2e-38) a few hundred steps into training. x86 cores handle subnormal
operands in microcode, many times slower than normal ones. Measured with
``benchmarks/subnormals.py`` (SAC 256x256, batch 256, one thread, random
Pendulum-shaped replay, shared development VM): by update 800 about 15,000
of the critics' 134,000 first moments were subnormal, and from then on (to
update 2,400) an unflushed update took 1.2-1.5x a flushed one's time; timed
by hand in the same setting, the critics' fused Adam step alone went from
0.115 ms to 1.23 ms. :func:`subnormals_flushed` (x86 FTZ/DAZ) avoids that.
Flushing only changes numbers below 1.2e-38 (2.2e-308 in float64) to zero;
the resulting change of a parameter is below 1e-30, far under float32's
resolution.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import Tensor
from torch.optim.adam import adam as functional_adam

#: A float32 subnormal (about 7e-43): it reads as zero while flushing is on.
_SUBNORMAL = 2.0**-140


def flushing_subnormals() -> bool:
    """Whether this thread currently flushes subnormals to zero."""
    return float(torch.full((), _SUBNORMAL, dtype=torch.float32) * 1.0) == 0.0


@contextlib.contextmanager
def subnormals_flushed() -> Iterator[None]:
    """Flush subnormal floats to zero on the calling thread inside the block, then restore.

    Uses ``torch.set_flush_denormal`` (x86 with SSE3: FTZ and DAZ). Where the
    CPU does not support it, or flushing is already on, the block runs
    unchanged and the setting is left as it was. The setting is per thread:
    with ``torch.set_num_threads(k > 1)``, ATen's worker threads keep theirs.
    """
    if flushing_subnormals() or not torch.set_flush_denormal(True):
        yield
        return
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


def make_adam(params: list[Tensor], lr: float, eps: float = 1e-8) -> torch.optim.Adam:
    """Adam with PyTorch's defaults (SB3's), fused into one kernel where supported."""
    try:
        return torch.optim.Adam(params, lr=lr, eps=eps, fused=True)
    except (RuntimeError, ValueError):
        return torch.optim.Adam(params, lr=lr, eps=eps, foreach=True)


def adam_step(opt: torch.optim.Adam) -> None:
    """``opt.step()`` through the functional ``torch.optim.adam.adam``, on ``opt``'s own state.

    Same update and same state (so ``opt.state_dict()`` is unchanged in
    meaning), without ``Optimizer.step``'s per-call hooks, profiler records
    and group re-initialisation, which cost about as much as the fused kernel
    for networks this small. The first call initialises the state the
    standard way.
    """
    if not opt.state:
        opt.step()
        return
    for group in opt.param_groups:
        params = [p for p in group["params"] if p.grad is not None]
        states = [opt.state[p] for p in params]
        functional_adam(
            params,
            [p.grad for p in params],
            [s["exp_avg"] for s in states],
            [s["exp_avg_sq"] for s in states],
            [],
            [s["step"] for s in states],
            foreach=group["foreach"],
            fused=group["fused"],
            amsgrad=group["amsgrad"],
            beta1=group["betas"][0],
            beta2=group["betas"][1],
            lr=group["lr"],
            weight_decay=group["weight_decay"],
            eps=group["eps"],
            maximize=group["maximize"],
        )
