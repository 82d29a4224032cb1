"""Timing helper shared by the benchmarks."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

__all__ = ["median_ms"]


def median_ms(fn: Callable[[], object], repeats: int) -> tuple[float, object]:
    """Median wall time of ``repeats`` calls, after one warm-up call (compiled kernels,
    caches, FFT plans).

    Parameters
    ----------
    fn : callable
        Called with no arguments.
    repeats : int
        Timed calls.

    Returns
    -------
    ms : float
        The median, ms.
    result : object
        The last call's result.
    """
    out = fn()
    times = []
    for _ in range(int(repeats)):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times)), out
