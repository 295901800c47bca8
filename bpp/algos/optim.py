"""Subnormal flushing for the training loops of SAC and PPO.

Adam's first moment ``m <- 0.9 m + 0.1 g`` of a parameter whose gradient
stays zero (a dead ReLU unit, common in SAC's critics) decays by 10x every
22 steps and enters float32's subnormal range (below about 1.2e-38) a few
hundred steps into training. x86 cores handle subnormal operands in
microcode, many times slower than normal ones, so the updates slow down
(``benchmarks/subnormals.py`` measures by how much). Flushing only changes
numbers below 1.2e-38 (2.2e-308 in float64) to zero; the resulting change of
a parameter is below 1e-30, far under float32's resolution.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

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
    It affects CPU arithmetic only.
    """
    if flushing_subnormals() or not torch.set_flush_denormal(True):
        yield
        return
    try:
        yield
    finally:
        torch.set_flush_denormal(False)
