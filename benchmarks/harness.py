"""The benchmarks' one timing rule: the best of several runs (after a warm one, by default).

The best, not the mean: on this shared 2-core machine the other tenants only ever add time.
"""

from __future__ import annotations

import time
from collections.abc import Callable


def best(fn: Callable[[], object], repeat: int = 5, warm: bool = True) -> float:
    """Seconds of the fastest of ``repeat`` calls of ``fn`` (one call first when ``warm``)."""
    if warm:
        fn()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)
