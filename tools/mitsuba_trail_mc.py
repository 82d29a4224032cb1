"""The Monte Carlo error of Mitsuba's trailed lens stars, along and across the track
(docs/optics.md, "The MC error of a trail").

    .venv/bin/python tools/mitsuba_trail_mc.py [--rays 32768] [--replicas 12] [--sampler sobol]

Eight of the bench's stars (the 100 brightest whose 10 deg/s trails about x lie wholly in
star1000_lens's frame, spread from the centre to the edge) are rendered ``--replicas`` times
with one replica each and its own seed; each star's centroid is taken from its window of the
image (the stars are rendered alone, so nothing else is in it), and the spread of one
replica's centroid is split along and across the track. ``--sampler``: the renderer's
scrambled Sobol (scipy's LMS + digital shift), ``owen`` (Owen's nested uniform scrambling of
the same Sobol points, hashed per digit prefix), or ``random`` points.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


def _mix(z):
    """splitmix64's finaliser (Steele, Lea & Flood 2014): a 64-bit hash."""
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


def owen_sobol(n: int, dims: int, seed, bits: int = 32) -> np.ndarray:
    """Sobol points with Owen's nested uniform scrambling (Owen 1995): digit k of each
    coordinate flipped by a random bit that depends on the digits above it (a hash of the
    prefix, the dimension and a seed), plus a uniform jitter below the last digit."""
    from scipy.stats import qmc

    rng = np.random.default_rng(seed)
    m = int(round(math.log2(n)))
    x = np.round(qmc.Sobol(dims, scramble=False, bits=bits).random_base2(m) * 2.0 ** bits)
    x = x.astype(np.uint64)
    keys = rng.integers(0, 2 ** 63, size=dims, dtype=np.uint64)
    out = np.empty((1 << m, dims))
    with np.errstate(over="ignore"):
        for d in range(dims):
            y = x[:, d].copy()
            for k in range(bits):
                prefix = x[:, d] >> np.uint64(bits - k)
                h = _mix(prefix * np.uint64(0x9E3779B97F4A7C15) + keys[d]
                         + np.uint64(k) * np.uint64(0xD1B54A32D192ED03))
                y ^= (h >> np.uint64(63)) << np.uint64(bits - 1 - k)
            out[:, d] = (y.astype(float) + rng.random(len(y))) / 2.0 ** bits
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rays", type=int, default=1 << 15)
    p.add_argument("--replicas", type=int, default=12)
    p.add_argument("--sampler", choices=["sobol", "owen", "random"], default="sobol")
    args = p.parse_args(argv)

    from starbench.scenes import load_scene
    from starbench.sim import field_stars, render
    from starbench.sim.mitsuba import _glass

    if args.sampler != "sobol":
        plain = _glass._samples

        def samples(n, seed, static):
            if static:
                return plain(n, seed, static)
            if args.sampler == "owen":
                return owen_sobol(n, 3, seed)
            return np.random.default_rng(seed).random((n, 3))

        _glass._samples = samples
    base = load_scene("star1000_lens", omega_deg_s=10.0, axis="x", mag_limit=9.0, mode="none")
    stars = field_stars(base.replace(omega_deg_s=0.0))
    lab = render(base, stars).labels
    stars = stars[stars.tyc_id.isin(lab[lab.in_frame_fraction > 0.999].tyc_id)].head(100)
    lab = render(base, stars.reset_index(drop=True)).labels
    r = np.hypot(lab.x_mid_px - 511.5, lab.y_mid_px - 511.5).to_numpy()
    pick = np.argsort(r)[np.linspace(0, len(r) - 1, 8).astype(int)]
    sub = stars.reset_index(drop=True).iloc[pick].reset_index(drop=True)
    lab = lab.iloc[pick].reset_index(drop=True)
    u = np.stack([lab.x_end_px - lab.x_start_px, lab.y_end_px - lab.y_start_px], axis=1)
    u = u.astype(float) / np.linalg.norm(u.astype(float), axis=1, keepdims=True)
    yy, xx = np.mgrid[:base.sensor.height_px, :base.sensor.width_px]
    cen = np.zeros((args.replicas, len(sub), 2))
    t0 = time.perf_counter()
    for rep in range(args.replicas):
        for k in range(len(sub)):
            fr = _glass.render_lens(base, sub.iloc[[k]], rays_per_star=args.rays, replicas=1,
                                    seed=1000 * rep + k)
            img = fr.clean_e.astype(float)
            cen[rep, k] = (img * xx).sum() / img.sum(), (img * yy).sum() / img.sum()
    dt = time.perf_counter() - t0
    dc = cen - cen.mean(axis=0)
    along = (dc * u[None]).sum(axis=-1)
    across = dc[..., 1] * u[None, :, 0] - dc[..., 0] * u[None, :, 1]
    sa, sx = along.std(axis=0, ddof=1), across.std(axis=0, ddof=1)
    for k in range(len(sub)):
        print(f"{sub.tyc_id[k]:>14} {r[pick[k]]:6.1f} px off axis: one replica's centroid sd "
              f"along {sa[k]:.4f}, across {sx[k]:.4f} px")
    print(f"{args.sampler}, {args.rays} rays x {args.replicas} replicas, {dt:.0f} s: along rms "
          f"{math.sqrt(np.mean(sa ** 2)):.4f} (max {sa.max():.4f}), across rms "
          f"{math.sqrt(np.mean(sx ** 2)):.4f} (max {sx.max():.4f}) px; the mean of 8 replicas: "
          f"{math.sqrt(np.mean(sa ** 2 + sx ** 2) / 8):.4f} px rms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
