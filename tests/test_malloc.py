"""The command line's malloc thresholds (eval/cli/_malloc.py)."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from starbench.eval.cli._malloc import (
    ENV_SWITCH,
    MMAP_THRESHOLD_BYTES,
    TRIM_THRESHOLD_BYTES,
    tune_malloc,
)


def _glibc() -> bool:
    try:
        return sys.platform.startswith("linux") and bool(os.confstr("CS_GNU_LIBC_VERSION"))
    except (ValueError, OSError, AttributeError):
        return False


#: minor page faults allowed over the tuned loop's last frames (none expected: a few for
#: whatever else the interpreter touches)
MAX_TUNED_FAULTS = 200


def test_switched_off_leaves_the_defaults():
    env = {ENV_SWITCH: "0"}
    assert tune_malloc(env) is False
    assert env == {ENV_SWITCH: "0"}


@pytest.mark.skipif(not _glibc(), reason="glibc's mallopt")
def test_thresholds_reach_the_environment_and_stop_the_page_faults():
    """With the thresholds set, frame-sized arrays allocated and freed frame after frame
    come back from the heap: no fresh pages (page faults) after the first frames; the
    variables a worker process reads are set, an explicit setting kept."""
    import resource

    env = {"MALLOC_TRIM_THRESHOLD_": "12345"}
    assert tune_malloc(env) is True
    assert env["MALLOC_MMAP_THRESHOLD_"] == str(MMAP_THRESHOLD_BYTES)
    assert env["MALLOC_TRIM_THRESHOLD_"] == "12345"
    assert TRIM_THRESHOLD_BYTES > 8 * 2**20
    faults = []
    for _ in range(6):
        f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        frames = [np.ones((1024, 1024)) for _ in range(4)]  # 4 x 8 MiB, touched
        del frames
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
    assert sum(faults[3:]) <= MAX_TUNED_FAULTS, faults
