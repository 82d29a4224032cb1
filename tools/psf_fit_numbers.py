"""The PSF-fit centroid (method 'psf_fit') on a static star1000_lens frame against the labels:
per-star error of the isolated stars, median / max, noise-free and noisy, next to the
thresholded CoG (docs/optics.md). Usage: python tools/psf_fit_numbers.py [--noisy-seed N]"""

from __future__ import annotations

import sys

import numpy as np
from scipy.spatial import cKDTree

from starbench.processing import apply_calibration, centroid, detect, fit_psf_grid
from starbench.scenes import load_scene
from starbench.sim import apply_noise, calibration_for, render


def main(seed: int = 1) -> None:
    scene = load_scene("star1000_lens")
    cam = scene.camera
    fr = render(scene, seed=0)
    lab = fr.labels
    lab = lab[lab["in_frame_fraction"] >= 0.999].reset_index(drop=True)
    txy = lab[["x_centroid_px", "y_centroid_px"]].to_numpy(float)
    mxy = lab[["x_mid_px", "y_mid_px"]].to_numpy(float)
    # isolated: no other star within 12 px (counting every label row, faint ones too)
    allxy = fr.labels[["x_centroid_px", "y_centroid_px"]].to_numpy(float)
    d2, _ = cKDTree(allxy).query(txy, k=2)
    iso = d2[:, 1] > 12.0
    g = scene.gain_e_per_dn
    noisy = apply_noise(fr.clean_e, scene, np.random.default_rng(seed))
    frames = {"noise-free": fr.clean_e / g,
              f"noisy (seed {seed})": apply_calibration(noisy, calibration_for(scene))}
    for name, img in frames.items():
        img = np.asarray(img, dtype=float)
        if name == "noise-free":  # a tiny floor so that detect has a background rms
            img = img + np.random.default_rng(0).normal(0.0, 1e-3, img.shape)
        det = detect(img)
        dxy = det[["x", "y"]].to_numpy(float)
        dist, j = cKDTree(txy).query(dxy)
        keep = (dist < 3.0) & iso[j]
        det, j = det[keep].reset_index(drop=True), j[keep]
        rho = np.hypot(txy[j, 0] - cam.cx, txy[j, 1] - cam.cy)
        for method in ("cog_threshold", "psf_fit"):
            c = centroid(img, det, method, psf=cam.psf)
            e = np.hypot(c["x"].to_numpy() - txy[j, 0], c["y"].to_numpy() - txy[j, 1])
            em = np.hypot(c["x"].to_numpy() - mxy[j, 0], c["y"].to_numpy() - mxy[j, 1])
            # the radial component (+ outward)
            ur = (txy[j] - [cam.cx, cam.cy]) / np.maximum(rho, 1e-9)[:, None]
            er = ((c[["x", "y"]].to_numpy() - mxy[j]) * ur).sum(axis=1)
            ok = np.isfinite(e)
            print(f"{name:18s} {method:14s} n={ok.sum():3d}/{len(e)} |err| vs centroid label "
                  f"median {np.nanmedian(e):.4f} max {np.nanmax(e):.4f} px; vs mid label "
                  f"median {np.nanmedian(em):.4f}; radial mean (vs mid) {np.nanmean(er):+.4f} px")
            print(f"{'':33s} max vs mid label {np.nanmax(em):.4f} px")
            if method == "psf_fit":
                fl = c["flux"].to_numpy() * g / lab["electrons"].to_numpy()[j]
                print(f"{'':33s} flux / label electrons median {np.nanmedian(fl):.4f}")
            if method == "psf_fit" and name != "noise-free":
                # the fit's own sigma (with the shot noise of the scene's gain) vs its error
                f = fit_psf_grid(img, c["x"], c["y"], cam.psf, rms=det["rms"].to_numpy(float),
                                 gain=g)
                ex, ey = f["x"] - mxy[j, 0], f["y"] - mxy[j, 1]
                z = np.r_[ex, ey] / np.r_[f["sigma_px"], f["sigma_px"]]
                print(f"{'':33s} with gain: median |err| {np.nanmedian(np.hypot(ex, ey)):.4f} "
                      f"px; rms(err / fit sigma) {np.sqrt(np.nanmean(z ** 2)):.3f} "
                      f"(median sigma {np.nanmedian(f['sigma_px']):.4f} px)")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 1)
