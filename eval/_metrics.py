"""Image-quality metrics against the noiseless reference frame."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["mean_ci95", "psnr"]


def psnr(clean, test, *, data_range: float = 1023.0) -> float:
    """Peak signal-to-noise ratio of ``test`` against the noiseless frame ``clean``, in dB.

    ``PSNR = 10 log10(data_range^2 / MSE)``, ``MSE = mean((test - clean)^2)`` over all pixels,
    computed in float64. The paper (Table 2) does not state its peak value, so its absolute
    PSNRs are not comparable with ours; only orderings and trends are.

    Parameters
    ----------
    clean, test : array_like
        Same shape, finite, in DN.
    data_range : float
        Peak value in DN. The default, 1023 = 2^10 - 1, is the full scale of the STAR1000's
        10-bit ADC, the default scene; pass ``2**bits - 1`` of the scene's ADC otherwise.

    Returns
    -------
    float
        PSNR in dB; ``inf`` when the frames are identical.
    """
    a = np.asarray(clean, dtype=np.float64)
    b = np.asarray(test, dtype=np.float64)
    if a.shape != b.shape:
        msg = f"clean and test must have the same shape, got {a.shape} and {b.shape}"
        raise ValueError(msg)
    if a.size == 0:
        msg = f"clean and test must not be empty, got shape {a.shape}"
        raise ValueError(msg)
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        msg = "clean and test must contain only finite values, got NaN/inf pixel(s)"
        raise ValueError(msg)
    if isinstance(data_range, bool) or not (
        isinstance(data_range, int | float | np.integer | np.floating)
        and math.isfinite(data_range)
        and data_range > 0
    ):
        msg = f"data_range must be a finite number > 0 DN, got {data_range!r}"
        raise ValueError(msg)
    diff = b - a
    # numpy's pairwise sum over the contiguous float64 buffer: a fixed order, so the same
    # bits with any BLAS thread count (np.vdot splits the sum across BLAS threads).
    sq = np.ascontiguousarray(diff).ravel()
    np.multiply(sq, sq, out=sq)
    mse = float(np.add.reduce(sq)) / diff.size
    if mse == 0.0:
        return math.inf
    return 10.0 * math.log10(float(data_range) ** 2 / mse)


def mean_ci95(values) -> tuple[float, float]:
    """Mean and half-width of the 95 % confidence interval of the mean (Student t, n - 1 dof).

    Non-finite values are left out.

    Parameters
    ----------
    values : array_like
        Samples (one per noise realisation).

    Returns
    -------
    mean : float
        NaN when no value is finite.
    half_width : float
        NaN for fewer than two finite values.
    """
    from scipy import stats

    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan")
    if v.size == 1:
        return float(v[0]), float("nan")
    half = stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size)
    return float(v.mean()), float(half)
