"""The benchmarks' one timing rule: the best of several runs (after a warm one, by default).

The best, not the mean: on this shared 2-core machine the other tenants only ever add time.
"""

from __future__ import annotations

import time
from collections.abc import Callable

#: the camera-model ops that stand for all 18 models in a shorter run (they share their loops)
CAMERA_REPRESENTATIVES = ("project_opencv", "unproject_opencv")


def is_camera_model_op(name: str) -> bool:
    """One of the COLMAP camera models' projections or unprojections (``project_opencv``, ...)."""
    return name.startswith(("project_", "unproject_")) and name not in (
        "project_points",
        "project_points_normalized",
        "project_points_bal",
    )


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
