"""``processing.detect`` against SEP (Source Extractor as a library, Barbary 2016), a detector
we did not write, on the same frames: the default scene with its physical noise, static and
trailed at 1 deg/s about x, three noise draws each.

Both run with the same rule: a background mesh of 64 px boxes median-filtered over 3 x 3
boxes, threshold 5 x the local background rms on the unfiltered frame, components of >= 5 px,
no deblending. Stated tolerances (measured: 90-96 % of SEP's objects matched on static frames,
69-90 % on trails, where the faintest trails break into fragments differently; matched
barycentres agree to ~1e-4 px median; isophotal fluxes to 0.1 % median):
"""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from starbench.eval import make_frame
from starbench.processing import detect
from starbench.scenes import load_scene

sep = pytest.importorskip("sep")

#: fraction of SEP's objects that our detect finds within 1 px, pooled over three frames
MIN_MATCHED = {0.0: 0.9, 1.0: 0.75}
#: median distance between matched isophotal barycentres (px)
MAX_MEDIAN_OFFSET_PX = 0.01
#: median ratio of isophotal fluxes, |ratio - 1|
MAX_FLUX_RATIO_ERR = 0.01


@pytest.mark.parametrize("omega_deg_s", [0.0, 1.0])
def test_detect_agrees_with_sep_extract(omega_deg_s):
    sc = load_scene("star1000", omega_deg_s=omega_deg_s, axis="x")
    n_sep = n_matched = 0
    offsets, ratios = [], []
    for seed in (1, 2, 3):
        img = make_frame(sc, seed).noisy_dn.astype(np.float64)
        ours = detect(img, threshold_sigma=5.0, filter_sigma_px=0.0, min_area_px=5)
        bkg = sep.Background(img, bw=64, bh=64, fw=3, fh=3)
        objs = sep.extract(img - bkg, 5.0, err=bkg.rms(), minarea=5, filter_kernel=None,
                           deblend_cont=1.0, clean=False)
        assert len(objs) > 5 and len(ours) > 5
        dist, idx = cKDTree(ours[["x", "y"]].to_numpy()).query(np.c_[objs["x"], objs["y"]])
        ok = dist < 1.0
        n_sep += len(objs)
        n_matched += int(ok.sum())
        offsets.append(dist[ok])
        ratios.append(ours["flux"].to_numpy()[idx[ok]] / objs["flux"][ok])
    assert n_matched / n_sep >= MIN_MATCHED[omega_deg_s]
    assert np.median(np.concatenate(offsets)) < MAX_MEDIAN_OFFSET_PX
    assert abs(np.median(np.concatenate(ratios)) - 1.0) < MAX_FLUX_RATIO_ERR
