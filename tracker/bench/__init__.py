"""Benchmarks (speed belongs here, not in timed tests).

Each module ``tracker/bench/<part>.py`` defines ``NAME``, ``DESCRIPTION`` and
``run(quick: bool = False) -> dict[str, float | int | str]``: named figures, units in the names
(``decode_MBps``). ``tracker bench`` discovers them, so a new part is just a new module.
"""

from __future__ import annotations

import importlib
import pkgutil
import statistics
import time
from collections.abc import Callable


def parts() -> dict[str, object]:
    """The benchmark modules, by NAME."""
    out = {}
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        if hasattr(module, "NAME") and hasattr(module, "run"):
            out[module.NAME] = module
    return out


def median_time(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``repeats`` calls (seconds); the median shrugs off a noisy neighbour."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)
