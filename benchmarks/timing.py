"""Side-by-side timing for noisy shared machines.

Each candidate runs in short blocks, interleaved with the others, and the
best block time per call is kept: the least-disturbed estimate of each cost,
taken under the same conditions, so that their ratio is meaningful.
"""

from __future__ import annotations

import time
from collections.abc import Callable


def best_block_times(
    candidates: dict[str, Callable[[], object]],
    calls_per_block: int = 50,
    blocks: int = 30,
    warmup: int = 20,
) -> dict[str, float]:
    """Seconds per call for each candidate: the minimum over interleaved blocks."""
    for fn in candidates.values():
        for _ in range(warmup):
            fn()
    best = {name: float("inf") for name in candidates}
    for _ in range(blocks):
        for name, fn in candidates.items():
            start = time.perf_counter()
            for _ in range(calls_per_block):
                fn()
            best[name] = min(best[name], (time.perf_counter() - start) / calls_per_block)
    return best


def cpu_us_per_call(fn: Callable[[], object], n: int = 2000, warmup: int = 20) -> float:
    """Process CPU microseconds per call of ``fn`` over ``n`` calls, after ``warmup``."""
    for _ in range(warmup):
        fn()
    start = time.process_time()
    for _ in range(n):
        fn()
    return (time.process_time() - start) / n * 1e6
