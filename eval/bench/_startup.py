"""``starbench bench startup``: whole-process start-up time of the command line.

Each figure is the median wall time of ``runs`` fresh processes, measured in one run beside the
floor: ``python -c "import numpy"`` with the same interpreter (no command of ours can start
faster than the array library it is built on).
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["bench_startup", "starbench_command"]


def starbench_command() -> list[str]:
    """The ``starbench`` console script beside this interpreter, else ``python -m``.

    Returns
    -------
    list of str
        The command's argv prefix.
    """
    script = Path(sys.executable).parent / "starbench"
    if script.exists():
        return [str(script)]
    return [sys.executable, "-m", "starbench.eval.cli"]


def _wall_s(cmd: list[str], *, cwd: str | None = None) -> float:
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         text=True, check=False)
    dt = time.perf_counter() - t0
    if res.returncode != 0:
        msg = f"bench startup: {' '.join(cmd)} exited {res.returncode}: {res.stderr.strip()}"
        raise RuntimeError(msg)
    return dt


def bench_startup(runs: int = 5) -> dict:
    """Medians (s) of ``runs`` whole-process runs each of ``starbench --help``, ``starbench
    render`` (default scene, omega 0, into a temporary folder) and ``python -c "import
    numpy"``, interleaved so that a slow moment of the machine hits all three alike. One
    untimed warm-up of each first (disk cache, numba's compiled-kernel cache, the catalogue's
    Parquet cache).

    Parameters
    ----------
    runs : int
        Whole-process runs per command (>= 1).

    Returns
    -------
    dict
        ``help_s``, ``render_s``, ``python_s`` (medians, s), ``help_over_python`` and
        ``runs``.

    Raises
    ------
    ValueError
        ``runs`` < 1.
    RuntimeError
        A command exited with an error.
    """
    if runs < 1:
        msg = f"--runs must be >= 1 (whole-process runs per command), got {runs}"
        raise ValueError(msg)
    sb = starbench_command()
    with tempfile.TemporaryDirectory(prefix="starbench-startup-") as tmp:
        cmds = {
            "python_s": [sys.executable, "-c", "import numpy"],
            "help_s": [*sb, "--help"],
            "render_s": [*sb, "render", "--omega", "0", "--out", str(Path(tmp) / "f.exr")],
        }
        for cmd in cmds.values():
            _wall_s(cmd, cwd=tmp)
        times: dict[str, list[float]] = {k: [] for k in cmds}
        for _ in range(runs):
            for key, cmd in cmds.items():
                times[key].append(_wall_s(cmd, cwd=tmp))
    out = {k: round(statistics.median(v), 4) for k, v in times.items()}
    out["help_over_python"] = round(out["help_s"] / out["python_s"], 2)
    out["runs"] = int(runs)
    return out
