"""Defocus end to end: the analytic renderer's thin-lens disk from the CLI (issue 15).

References are closed forms: a uniform disk of radius R has <r^2> = R^2 / 2, and
integrating over a 1 px square pixel adds 1/12 px^2 per axis.
"""

from __future__ import annotations

import numpy as np
import pytest
from _disk_reference import disk_pixels

from starbench.scenes import load_scene
from starbench.sim import read_frame, render


def _window_moments(img, x, y, half):
    j0, i0 = int(round(x)) - half, int(round(y)) - half
    w = np.asarray(img[i0:i0 + 2 * half + 1, j0:j0 + 2 * half + 1], dtype=np.float64)
    yy, xx = np.mgrid[i0:i0 + 2 * half + 1, j0:j0 + 2 * half + 1]
    tot = w.sum()
    xm, ym = (w * xx).sum() / tot, (w * yy).sum() / tot
    r2 = (w * ((xx - xm) ** 2 + (yy - ym) ** 2)).sum() / tot
    return tot, xm, ym, r2


@pytest.mark.parametrize(("sigma_px", "kind"), [(0.0, "pillbox"), (1.0, "gauss_pillbox")])
def test_cli_renders_a_defocused_frame(tmp_path, sigma_px, kind):
    """`starbench render --defocus-um 80 --psf-sigma-px S` writes a frame (it used to be
    refused: the convolution's round-off left -6.6e-12 e- pixels) whose stars are disks of
    the thin lens' radius: <r^2> about the centroid is that of the disk integrated over the
    pixels (computed here by quadrature), or with the Gaussian R^2 / 2 + 2 sigma^2 + 2 / 12
    px^2 (smooth enough for Sheppard's 1/12 px^2 per axis)."""
    from starbench.eval.cli import main

    out = tmp_path / "f.exr"
    rc = main(["render", "--omega", "0", "--defocus-um", "80", "--psf-sigma-px", str(sigma_px),
               "--noise", "none", "--out", str(out)])
    assert rc == 0
    frame, _ = read_frame(out)
    assert frame.meta["scene"]["sensor"]["psf_kind"] == kind
    assert frame.meta["scene"]["sensor"]["defocus_um"] == 80.0
    clean = frame.clean_e
    assert clean.min() >= 0.0
    r = load_scene("star1000", defocus_um=80.0).sensor.pillbox_radius_px
    every = frame.labels
    lab = every[(every.in_frame_fraction > 0.999) & every.in_database]
    lab = lab[(lab.x_mid_px > 20) & (lab.x_mid_px < 1003) & (lab.y_mid_px > 20)
              & (lab.y_mid_px < 1003)]
    # alone in its window: no other star's disk (radius r, a 3 px margin) reaches it
    near = np.hypot(lab.x_mid_px.to_numpy()[:, None] - every.x_mid_px.to_numpy()[None, :],
                    lab.y_mid_px.to_numpy()[:, None] - every.y_mid_px.to_numpy()[None, :])
    lab = lab[(near < 9 + r + 3).sum(axis=1) == 1]
    star = lab.sort_values("electrons").iloc[-1]
    tot, xm, ym, r2 = _window_moments(clean, star.x_mid_px, star.y_mid_px, 9)
    assert tot == pytest.approx(star.electrons, rel=1e-3)
    assert np.hypot(xm - star.x_centroid_px, ym - star.y_centroid_px) < 0.01
    if sigma_px > 0:
        expected = r ** 2 / 2 + 2 * sigma_px ** 2 + 2 / 12
        assert r2 == pytest.approx(expected, rel=0.02)
    else:
        # a sharp disk of ~2 px: Sheppard's correction is off by up to 3 %, so the
        # reference is the pixel-integrated disk itself
        half = 9
        j0, i0 = int(round(star.x_mid_px)) - half, int(round(star.y_mid_px)) - half
        ref = disk_pixels(star.x_mid_px, star.y_mid_px, r, j0, i0, (2 * half + 1,) * 2)
        yy, xx = np.mgrid[i0:i0 + 2 * half + 1, j0:j0 + 2 * half + 1]
        xr, yr = (ref * xx).sum(), (ref * yy).sum()
        r2_ref = (ref * ((xx - xr) ** 2 + (yy - yr) ** 2)).sum()
        # the renderer's disk table has 1/8 px cells whose edge coverage is sampled 8 x 8:
        # its own <r^2> is 0.26 % above R^2 / 2 at this radius
        assert r2 == pytest.approx(r2_ref, rel=5e-3)
        # per pixel, the table's disk edge is placed to 1/64 px (1/8 px cells, 8 x 8
        # samples): a chord of at most 2 r moved by that holds 2 r / 64 / (pi r^2) of the flux
        edge_atol = 2.0 * r / 64.0 / (np.pi * r ** 2)
        np.testing.assert_allclose(clean[i0:i0 + 2 * half + 1, j0:j0 + 2 * half + 1]
                                   / star.electrons, ref, atol=edge_atol)


def test_pillbox_pixels_never_negative():
    """Off-grid pillbox stars: no pixel below 0 (round-off of the CDF differences clipped)."""
    sc = load_scene("star1000", width_px=64, height_px=64, psf_kind="pillbox", defocus_um=80.0,
                    mag_limit=12.0)
    import pandas as pd

    from starbench.catalog import unit_to_radec
    from starbench.scenes import sensor_from_icrs
    from starbench.sim import camera_for

    cam = camera_for(sc)
    xy = np.array([[10.37, 11.91], [30.5, 30.5], [47.123, 20.777], [20.01, 50.99]])
    v = cam.unproject(xy[:, 0], xy[:, 1])
    ra, dec = unit_to_radec(v @ sensor_from_icrs(sc.pointing))
    stars = pd.DataFrame({"tyc_id": list("abcd"), "ra_deg": ra, "dec_deg": dec,
                          "v_mag": [2.0, 3.0, 4.0, 5.0]})
    f = render(sc, stars)
    assert f.clean_e.min() >= 0.0
    assert f.clean_e.sum() == pytest.approx(f.labels.electrons.sum(), rel=1e-6)


def test_centroid_label_is_the_pixel_sampled_centroid_of_a_sharp_disk():
    """A sharp 2 px defocus disk's pixel image has its centroid off the star's position by its
    sub-pixel phase (up to ~0.015 px): the pixel sum of x (f * box) picks up the disk's
    spectrum at integer frequencies. The label x/y_centroid_px is that pixel-sampled centroid:
    it equals the centroid of the disk integrated over the pixels by quadrature here, while
    x/y_start_px stays the geometric position."""
    sc = load_scene("star1000", omega_deg_s=0.0, mode="none", psf_kind="pillbox",
                    defocus_um=80.0, psf_sigma_px=0.0)
    frame = render(sc)
    lab = frame.labels
    biased = 0
    for _, row in lab[lab["in_frame_fraction"] > 0.999].head(12).iterrows():
        x0, y0 = float(row["x_start_px"]), float(row["y_start_px"])
        j0, i0 = int(round(x0)) - 6, int(round(y0)) - 6
        ref = disk_pixels(x0, y0, sc.sensor.pillbox_radius_px, j0, i0, (13, 13))
        yy, xx = np.mgrid[i0:i0 + 13, j0:j0 + 13]
        xr, yr = (ref * xx).sum() / ref.sum(), (ref * yy).sum() / ref.sum()
        assert row["x_centroid_px"] == pytest.approx(xr, abs=2e-3)
        assert row["y_centroid_px"] == pytest.approx(yr, abs=2e-3)
        biased += abs(xr - x0) > 2e-3 or abs(yr - y0) > 2e-3
    assert biased >= 3  # the bias is real, not a few 1e-4 px
