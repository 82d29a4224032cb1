"""The candidate pass: where the blurred trails are, for window restoration to open a window at
each. Detection, not restoration (restoration takes the positions it is given)."""

from __future__ import annotations

import numpy as np

__all__ = ["CANDIDATE_ALSO_THRESHOLD_SIGMA", "CANDIDATE_FILTER_SIGMA_PX",
           "CANDIDATE_MIN_AREA_PX", "CANDIDATE_THRESHOLD_SIGMA", "MAX_WINDOWS", "find_candidates"]

#: candidate pass for window restoration: a Gaussian of 2 px
#: (closer to a trail's width-and-length than the 1 px detection filter), 5 sigma of the
#: smoothed noise, components of >= 10 px (a 1024^2 physical-noise frame gives ~300 noise
#: components at 5 sigma and 2 px; most are smaller), strongest ``max_windows`` by SNR
CANDIDATE_THRESHOLD_SIGMA = 6.0
CANDIDATE_FILTER_SIGMA_PX = 2.0
CANDIDATE_MIN_AREA_PX = 10
MAX_WINDOWS = 150
#: the second candidate pass: the blurred frame's own detection threshold (1 px filter)
CANDIDATE_ALSO_THRESHOLD_SIGMA = 5.0


def find_candidates(image, *, threshold_sigma: float = CANDIDATE_THRESHOLD_SIGMA,
                    filter_sigma_px: float = CANDIDATE_FILTER_SIGMA_PX,
                    min_area_px: int = CANDIDATE_MIN_AREA_PX, max_windows: int = MAX_WINDOWS,
                    also_threshold_sigma: float | None = CANDIDATE_ALSO_THRESHOLD_SIGMA,
                    background=None, plain_detections=None):
    """Candidate trails for window restoration: their light centres on the blurred frame.

    The union of two detection passes (:func:`starbench.processing.detect`): one with the
    module's ``CANDIDATE_*`` settings (a 2 px filter, for long faint trails) and, unless
    ``also_threshold_sigma`` is None, the plain pass (1 px filter, the blurred pipeline's own
    detection, so no trail the blurred frame shows goes without a window). Candidates within
    3 px of a stronger one are merged; the ``max_windows`` strongest by SNR are kept.

    Parameters
    ----------
    image : array_like (H, W)
        The blurred frame (DN).
    threshold_sigma, filter_sigma_px, min_area_px : float, float, int
        The candidate pass's detection settings.
    max_windows : int
        Most candidates kept.
    also_threshold_sigma : float or None
        Threshold of the plain pass; None: no plain pass.
    background : Background, optional
        The frame's background mesh, if the caller has it.
    plain_detections : pandas.DataFrame, optional
        The plain pass's result if the caller already has it (same frame, background and
        settings), so it is not computed twice.

    Returns
    -------
    ndarray (n, 2)
        Light centres (x, y) in px; (0, 2) when there are none (no warning: the caller
        decides).
    """
    import warnings

    import pandas as pd

    from ._detect import NoStarsFoundWarning, detect

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NoStarsFoundWarning)
        det = detect(image, threshold_sigma=threshold_sigma, filter_sigma_px=filter_sigma_px,
                     min_area_px=min_area_px, background=background)
        if also_threshold_sigma is not None:
            # the plain detection pass (1 px filter): compact trails the 2 px pass misses
            det2 = plain_detections if plain_detections is not None else detect(
                image, threshold_sigma=also_threshold_sigma, filter_sigma_px=1.0,
                background=background)
            det = pd.concat([det, det2], ignore_index=True) if len(det2) else det
    if len(det) == 0:
        return np.zeros((0, 2))
    det = det.sort_values("snr", ascending=False, ignore_index=True)
    xy = det[["x", "y"]].to_numpy(float)
    if len(xy) > 1:  # one window per trail: drop candidates within 3 px of a stronger one
        from scipy.spatial import cKDTree

        keep = np.ones(len(xy), bool)
        for i, j in sorted(cKDTree(xy).query_pairs(3.0)):
            if keep[i]:
                keep[j] = False
        xy = xy[keep]
    return xy[: int(max_windows)]
