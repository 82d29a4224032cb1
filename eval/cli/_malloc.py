"""glibc's malloc thresholds for the ``starbench`` process.

A frame's work allocates and frees many frame-sized arrays (4-8 MiB each at 1024^2): the
background maps, the detector's fields, the fit's variances, the recovery's models. glibc
serves such a request with a fresh ``mmap`` and gives it back on ``free`` (its threshold
adapts only up to a point, and the top of the heap is trimmed back to the system), so in a
loop of ``process``, identification and recovery each 10 deg/s star1000 frame touched
~10,000 new pages (``resource.getrusage``'s minor faults), each a fault that zero-fills
4 KiB: ~40 MB and 20-25 ms of its ~140 ms on the project's machine. With the mmap
threshold at :data:`MMAP_THRESHOLD_BYTES` (glibc's ceiling for it) and the trim threshold at
:data:`TRIM_THRESHOLD_BYTES`, freed frame arrays stay in the heap and the next frame reuses
them: no faults after the first frame. The cost: up to :data:`TRIM_THRESHOLD_BYTES` of freed
memory the process keeps rather than returns.

The command line sets them once at start (``mallopt``), and in its environment
(``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_``, unless already set) for the worker
processes it starts. ``STARBENCH_MALLOC_TUNING=0`` leaves glibc's defaults; a library user
gets the same effect by exporting the two variables before starting Python. Elsewhere than
glibc (macOS, musl) nothing changes.
"""

from __future__ import annotations

import os
import sys

#: glibc's ``mallopt`` parameters (``malloc.h``)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: requests at least this large are mmapped (glibc's ceiling for the threshold, 64-bit)
MMAP_THRESHOLD_BYTES = 32 * 2**20
#: freed memory at the heap's top kept up to this much before it is returned
TRIM_THRESHOLD_BYTES = 256 * 2**20
#: ``STARBENCH_MALLOC_TUNING=0`` keeps glibc's defaults
ENV_SWITCH = "STARBENCH_MALLOC_TUNING"


def tune_malloc(environ=None) -> bool:
    """Set the thresholds of the module notes in this process (``mallopt``) and in
    ``environ`` (default ``os.environ``: inherited by the processes started from it).

    Returns
    -------
    bool
        Whether glibc took both (False: switched off, not glibc, or refused).
    """
    env = os.environ if environ is None else environ
    if env.get(ENV_SWITCH, "1").strip() == "0" or not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        mallopt = ctypes.CDLL(None).mallopt  # the C library this process runs on
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = (mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
          and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1)
    if ok:
        env.setdefault("MALLOC_MMAP_THRESHOLD_", str(MMAP_THRESHOLD_BYTES))
        env.setdefault("MALLOC_TRIM_THRESHOLD_", str(TRIM_THRESHOLD_BYTES))
    return ok
