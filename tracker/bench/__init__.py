"""Benchmarks (speed belongs here, not in timed tests).

Each module ``tracker/bench/<part>.py`` defines ``NAME``, ``DESCRIPTION`` and
``run(quick: bool = False) -> dict[str, float | int | str]``: named figures, units in the names
(``decode_MBps``). ``tracker bench`` discovers them, so a new part is just a new module.
"""

from __future__ import annotations

import importlib
import math
import os
import pkgutil
import platform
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


def machine() -> dict[str, str | int]:
    """What the figures were measured on."""
    import numpy as np

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "machine_cpu": cpu,
        "machine_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "machine_python": platform.python_version(),
        "machine_numpy": np.__version__,
    }


def _reference_workload() -> float:
    """A fixed mix of what the pipeline spends its time on: arithmetic on Python floats and tuples
    (the filter's nominal state), a dict, and a 15 x 15 triple product in numpy (its covariance step).
    Never change it: its time is what makes figures of different days comparable."""
    import numpy as np

    a = np.eye(15) * 0.5 + 0.01
    x, acc = 0.1, 0.0
    recent: dict[int, tuple[float, float, float]] = {}
    for i in range(3000):
        c, s = math.cos(x), math.sin(x)
        t = (c * 1.0001 - s * 0.0002, s * 1.0001 + c * 0.0002, x)
        acc += t[0] * t[1] - t[2]
        recent[i & 63] = t
        x = (x + 0.001) % 3.0
        if i % 3 == 0:
            acc += float(np.dot(np.dot(a, a), a.T)[0, 0])
    return acc


def reference_ms(repeats: int = 15) -> float:
    """Median time of :func:`_reference_workload` (ms): how fast this machine is right now. The
    machines here vary by up to 1.8x within an hour (the same code, the same inputs), so a figure is
    read against the reference measured with it: at reference R and R', compare t / R with t' / R'."""
    _reference_workload()  # warm: imports, allocator
    return round(1e3 * median_time(_reference_workload, repeats), 2)
