"""``starbench bench solve``: how fast ``starbench solve`` answers, whole process and inside one.

The frames are the dataset recipe's (``starbench dataset generate --attitudes random --seed 0``
frame 0, the ``star1000`` scene) written as 16-bit PNG: static, blurred at 5 deg/s about x
(solved with the rate given, as from a gyro), and a star-free frame (the same sensor's noise
and defects, no stars). The pattern database is built (cached) before anything is timed.

- ``process_s``: median wall time of whole ``starbench solve STATIC.png --fov-deg 16 --json``
  processes, interleaved with ``python -c "import numpy"`` (``python_s``, the floor) so that a
  slow moment of the machine hits both alike; one untimed warm-up each (disk cache, numba's
  kernel cache).
- ``first_solve_ms``: the first :func:`~starbench.processing.identification._star_id.solve_image` of
a fresh
  process (its modules imported and the database loaded before the clock starts, so this is
  the first call's own cost: lazy imports inside, compiled kernels loaded), the median over
  ``runs`` processes; ``warm_in_that_process_ms`` the same process's next calls.
- ``inproc_static_ms``, ``inproc_blurred_ms``, ``no_match_ms``: medians over ``repeats`` warm
  calls in this process, detection included (image in memory, database loaded). The blurred
  calls are given the rate a gyro would read, a little different each call
  (:data:`GYRO_NOISE_DEG_S`); ``blurred_over_fft`` is the blurred figure over one 1024^2
  float32 ``rfft2`` + ``irfft2`` (``fft_1024_ms``) timed in the same run.

The in-process figures run with the allocator setting that ``starbench solve`` makes
(:func:`~starbench.eval.cli._solve.keep_freed_memory`: glibc keeps freed memory instead of
returning it, so the frame-sized temporaries do not page-fault anew on every call).
``inproc_static_default_alloc_ms`` is the static figure before that setting is made;
``blurred_identify_ms`` the identification's share of the blurred figure (the rest is the
background, the trail detector and the set-up).
"""

from __future__ import annotations

import json
import math
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["bench_solve", "first_solve_child"]

FOV_DEG = 16.0
BLUR_OMEGA_DEG_S = (5.0, 0.0, 0.0)
#: the blurred calls get the rate as a gyro reads it, different every call: the true rate plus
#: white noise of this rms per axis (deg/s; a MEMS gyro's ~0.005-0.01 deg/s/sqrt(Hz) angle
#: random walk over a 0.2 s exposure), seeded
GYRO_NOISE_DEG_S = 0.01


def _frames(tmp: Path) -> dict:
    """Write static.png, blurred.png and empty.png (16-bit) into ``tmp``."""
    import imageio.v3 as iio
    import numpy as np

    from starbench.eval._frame import make_frame
    from starbench.eval._identify import random_pointing
    from starbench.scenes import load_scene

    ra, dec, roll = random_pointing(0, 0)
    base = load_scene("star1000").replace(ra_deg=ra, dec_deg=dec, roll_deg=roll)
    out = {}
    for name, scene in (("static", base),
                        ("blurred", base.replace(omega_deg_s=BLUR_OMEGA_DEG_S[0], axis="x")),
                        ("empty", base.replace(mag_limit=-1.5))):
        draw = make_frame(scene, (0, 0, 0))
        p = tmp / f"{name}.png"
        iio.imwrite(p, np.clip(np.round(draw.noisy_dn), 0, 65535).astype(np.uint16))
        out[name] = p
    return out


def _db(img_shape):
    """The database ``starbench solve --fov-deg 16`` loads for this frame size."""
    from starbench.eval.cli._solve import DB_FOV_MARGIN

    h, w = img_shape
    fy = math.degrees(2 * math.atan(math.tan(math.radians(FOV_DEG) / 2) * h / w))
    lo, hi = min(FOV_DEG, fy) * (1 - DB_FOV_MARGIN), max(FOV_DEG, fy) * (1 + DB_FOV_MARGIN)
    from starbench.catalog import load_pattern_db

    return load_pattern_db(None, fov_min_deg=round(lo, 2), fov_max_deg=round(hi, 2),
                           mag_limit=6.95)


def first_solve_child(path: str, repeats: int = 5) -> dict:
    """In a fresh process: the first solve_image of the static frame and the warm ones after
    (ms), the modules imported and the database loaded first.

    Parameters
    ----------
    path : str
        The static frame (PNG).
    repeats : int
        Solves in all (the first and ``repeats - 1`` warm ones).

    Returns
    -------
    dict
        ``first_ms`` and ``warm_ms`` (median of the others).

    Raises
    ------
    RuntimeError
        The frame did not solve.
    """
    from starbench.eval.cli._solve import keep_freed_memory, read_image
    from starbench.processing import solve_image

    keep_freed_memory()  # as starbench solve does
    img, _ = read_image(path)
    db = _db(img.shape)
    f_px = (img.shape[1] / 2.0) / math.tan(math.radians(FOV_DEG) / 2.0)
    times = []
    for _ in range(1 + repeats):
        t0 = time.perf_counter()
        idn, _ = solve_image(img, db, focal_length_px=f_px, table=False)
        times.append(1e3 * (time.perf_counter() - t0))
        if idn.status != "solved":
            msg = "bench solve: the static frame did not solve"
            raise RuntimeError(msg)
    return {"first_ms": times[0], "warm_ms": statistics.median(times[1:])}


def _wall_s(cmd: list[str], cwd: str) -> float:
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         text=True, check=False)
    dt = time.perf_counter() - t0
    if res.returncode != 0:
        msg = f"bench solve: {' '.join(cmd)} exited {res.returncode}: {res.stderr.strip()}"
        raise RuntimeError(msg)
    return dt


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(ts)


def bench_solve(runs: int = 5, repeats: int = 21) -> dict:
    """The figures of the module notes (s and ms, medians), with the ratios that have
    targets: ``process_over_python`` (<= 3), ``first_over_warm`` (<= 2).

    Parameters
    ----------
    runs : int
        Whole processes per figure (>= 1).
    repeats : int
        Solves inside one process (>= 1).

    Returns
    -------
    dict
        The module notes' figures, the frames' ``status`` and the two ratios.

    Raises
    ------
    ValueError
        ``runs`` or ``repeats`` < 1.
    RuntimeError
        A timed process failed.
    """
    if runs < 1 or repeats < 1:
        msg = (f"--runs and --repeats must be >= 1 (processes, calls), got {runs} and "
               f"{repeats}")
        raise ValueError(msg)
    import imageio.v3 as iio
    import numpy as np

    from starbench.eval.bench._startup import starbench_command
    from starbench.processing import solve_image

    with tempfile.TemporaryDirectory(prefix="starbench-bench-solve-") as tmpd:
        tmp = Path(tmpd)
        paths = _frames(tmp)
        imgs = {k: np.asarray(iio.imread(p)) for k, p in paths.items()}
        db = _db(imgs["static"].shape)
        f_px = (imgs["static"].shape[1] / 2.0) / math.tan(math.radians(FOV_DEG) / 2.0)
        status = {}

        ident_ms: dict[str, list[float]] = {}

        def run(name, **kw):
            def call():
                idn, _ = solve_image(imgs[name], db, focal_length_px=f_px, table=False, **kw)
                status[name] = idn.status
                ident_ms.setdefault(name, []).append(idn.solve_ms)
            return call

        default_alloc_ms = _median_ms(run("static"), repeats)
        from starbench.eval.cli._solve import keep_freed_memory

        keep_freed_memory()  # as starbench solve does (module notes)
        static_ms = _median_ms(run("static"), repeats)
        rng = np.random.default_rng(0)

        def gyro_call():
            omega = np.radians(np.asarray(BLUR_OMEGA_DEG_S)
                               + GYRO_NOISE_DEG_S * rng.standard_normal(3))
            run("blurred", omega_rad_s=omega, exposure_s=0.2)()

        blurred_ms = _median_ms(gyro_call, max(3, repeats // 3))
        # the floor the blurred figure is read against on a loaded machine: one 1024^2 float32
        # rfft2 + irfft2 (scipy.fft, one worker), the median over as many calls
        from scipy import fft as sfft

        a = rng.standard_normal((1024, 1024)).astype(np.float32)
        fft_ms = _median_ms(lambda: sfft.irfft2(sfft.rfft2(a, workers=1), s=a.shape, workers=1),
                            max(3, repeats // 3))
        empty_ms = _median_ms(run("empty"), repeats)
        sb = starbench_command()
        cmds = {"python_s": [sys.executable, "-c", "import numpy"],
                "process_s": [*sb, "solve", str(paths["static"]), "--fov-deg", str(FOV_DEG),
                              "--json"]}
        child = [sys.executable, "-c",
                 "import json, sys; from starbench.eval.bench._solve import first_solve_child; "
                 f"print(json.dumps(first_solve_child({str(paths['static'])!r})))"]
        for cmd in cmds.values():
            _wall_s(cmd, tmpd)
        times: dict[str, list[float]] = {k: [] for k in cmds}
        firsts, warms = [], []
        for _ in range(runs):
            for key, cmd in cmds.items():
                times[key].append(_wall_s(cmd, tmpd))
            res = subprocess.run(child, cwd=tmpd, capture_output=True, text=True, check=False)
            if res.returncode != 0:
                msg = f"bench solve: the first-solve process failed: {res.stderr.strip()}"
                raise RuntimeError(msg)
            got = json.loads(res.stdout.strip().splitlines()[-1])
            firsts.append(got["first_ms"])
            warms.append(got["warm_ms"])
    out = {k: round(statistics.median(v), 4) for k, v in times.items()}
    out.update(
        inproc_static_ms=round(static_ms, 2), inproc_blurred_ms=round(blurred_ms, 2),
        fft_1024_ms=round(fft_ms, 2), blurred_over_fft=round(blurred_ms / fft_ms, 2),
        inproc_static_default_alloc_ms=round(default_alloc_ms, 2),
        blurred_identify_ms=round(statistics.median(ident_ms["blurred"]), 2),
        no_match_ms=round(empty_ms, 2), first_solve_ms=round(statistics.median(firsts), 2),
        warm_in_that_process_ms=round(statistics.median(warms), 2),
        status={k: status.get(k) for k in ("static", "blurred", "empty")}, runs=int(runs),
        repeats=int(repeats))
    out["process_over_python"] = round(out["process_s"] / out["python_s"], 2)
    out["first_over_warm"] = round(out["first_solve_ms"] / out["warm_in_that_process_ms"], 2)
    return out
