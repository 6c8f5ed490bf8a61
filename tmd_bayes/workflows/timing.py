"""Timing helpers of the benchmarks (:mod:`tmd_bayes.workflows.bench`, :mod:`tmd_bayes.workflows.gradient_bench`)."""

from __future__ import annotations

import statistics
import time

__all__ = ["format_time", "interleaved_cpu"]


def format_time(seconds: float) -> str:
    """A time with its unit: ns, µs, ms or s, 3 significant digits."""
    for unit, scale in (("s", 1.0), ("ms", 1e-3), ("µs", 1e-6), ("ns", 1e-9)):
        if seconds >= scale or unit == "ns":
            return f"{seconds / scale:.3g} {unit}"
    return f"{seconds:.3g} s"  # pragma: no cover


def interleaved_cpu(fns, min_seconds: float = 0.1, repeats: int = 5, wall: list | None = None) -> list[float]:
    """Median CPU seconds per call of each of ``fns``, their blocks interleaved and in alternating order
    (a b, b a, a b, ...) so that all see the same machine load and none is always first after a pause. With a
    list ``wall``, the median wall-clock seconds per call of each (the same blocks) are appended to it."""
    number = []
    for fn in fns:
        c0 = time.process_time()
        fn()
        number.append(max(1, int(min_seconds / max(time.process_time() - c0, 1e-6))))
    cpus = [[] for _ in fns]
    walls = [[] for _ in fns]
    for rep in range(repeats):
        order = list(enumerate(fns)) if rep % 2 == 0 else list(enumerate(fns))[::-1]
        for k, fn in order:
            w0 = time.perf_counter()
            c0 = time.process_time()
            for _ in range(number[k]):
                fn()
            cpus[k].append((time.process_time() - c0) / number[k])
            walls[k].append((time.perf_counter() - w0) / number[k])
    if wall is not None:
        wall.extend(statistics.median(w) for w in walls)
    return [statistics.median(c) for c in cpus]
