"""Motion PSF (Eqs. 10, 12) and restoration (Eq. 13): accuracy, tiles, filters, bad inputs."""

from __future__ import annotations

import numpy as np
import pytest
from _starframes import add_star, add_trail, random_positions, window_centroid
from scipy.signal import fftconvolve

from starbench.processing import MotionBlur, WienerFilter, motion_psf, restore
from starbench.scenes import Camera, Rate
from starbench.sim import track_px

F_PX = 54.646e-3 / 15e-6  # Table 1: focal length / pixel pitch
T_S = 0.2  # Table 1 exposure

#: Must show: restoring a noiseless blurred frame with the true PSF recovers the star
CENTROID_ATOL_PX = 0.05
FLUX_RTOL = 0.01
#: Eq. 10's l = r w T against the sampled track: the exact arc differs from the chord/tangent by
#: r (theta - 2 sin(theta/2)) ~ r theta^3 / 24 (< 1e-4 px here) plus the midpoint-rule sampling
LENGTH_RTOL = 1e-3
#: tiled restoration of roll at 10 deg/s: the tile PSF is evaluated at the tile centre, so a
#: star d px away is restored with a trail off by w T d ~ 0.035 d px; the default spacing
#: (16 px here) keeps that below 0.5 px, and the worst star measured 0.18 px
TILED_ROLL_ATOL_PX = 0.25



def _omega(omega_deg_s, axis):
    """The angular velocity (rad/s) of ``omega_deg_s`` about ``axis``."""
    return Rate.from_deg_s(omega_deg_s, axis).omega_rad_s

def _blur_with_kernel(img, psf):
    """Linear convolution with the kernel, aligned on its origin (the Eq. 8 model)."""
    full = fftconvolve(img, psf.kernel)
    oy, ox = psf.origin_rc
    return full[oy:oy + img.shape[0], ox:ox + img.shape[1]]


# ----------------------------------------------------------------------------- PSF
def test_compiled_exact_kernel_equals_the_general_path():
    """The compiled exact-track kernel (one call per restored window) against the general
    numpy path on the same samples: the same sums in another order, so equal to float64
    round-off (1e-12 on kernel values, lengths of ~100 px and moments)."""
    from starbench.processing.restoration import _motion_psf as _psf

    rng = np.random.default_rng(5)
    cx = cy = 511.5
    for i in range(60):
        omega = rng.normal(size=3) * rng.uniform(0.1, 10.0)
        x_a, y_a = rng.uniform(0.0, 1023.0, 2)
        anchor = ("start", "mid", "end")[i % 3]
        fast = motion_psf(omega_rad_s=np.deg2rad(omega), exposure_s=T_S, focal_length_px=F_PX,
                          position_px=(x_a, y_a), principal_point_px=(cx, cy), anchor=anchor)
        w = np.deg2rad(omega)
        v = np.array([(x_a - cx) / F_PX, (y_a - cy) / F_PX, 1.0])
        dv = -np.cross(w, v)
        vel = F_PX * (dv[:2] - v[:2] * dv[2])
        est = float(np.hypot(*vel)) * T_S
        n = max(16, int(np.ceil(16 * max(est, 1.0))))
        t_a = {"start": 0.0, "mid": 0.5, "end": 1.0}[anchor] * T_S
        kernel, origin, ends, length, cen = _psf._general_kernel(
            w, v, vel, est, n, T_S, t_a, "exact", cx, cy, F_PX, x_a, y_a, 0.0)
        assert fast.kernel.shape == kernel.shape
        assert fast.origin_rc == tuple(int(o) for o in origin)
        np.testing.assert_allclose(fast.kernel, kernel, rtol=0, atol=1e-12)
        np.testing.assert_allclose(fast.length_px, length, rtol=1e-12)
        np.testing.assert_allclose(fast.centroid_offset_px, cen, rtol=0, atol=1e-12)
        np.testing.assert_allclose([fast.start_offset_px, fast.end_offset_px], ends,
                                   rtol=0, atol=1e-9)


@pytest.mark.parametrize(("axis", "direction"), [("x", (0.0, 1.0)), ("y", (-1.0, 0.0))])
def test_cross_boresight_trail_is_straight_with_length_f_omega_t(axis, direction):
    omega = 10.0
    psf = motion_psf(omega_rad_s=_omega(omega, axis), exposure_s=T_S, focal_length_px=F_PX,
                     track="linear")
    expected = F_PX * np.deg2rad(omega) * T_S
    assert psf.length_px == pytest.approx(expected, rel=1e-12)
    assert psf.start_offset_px == (0.0, 0.0)
    np.testing.assert_allclose(psf.end_offset_px, np.multiply(direction, expected), atol=1e-9)
    assert psf.kernel.sum() == pytest.approx(1.0, abs=1e-12)
    assert psf.kernel.min() >= 0
    # a straight, uniform line: first moment at half the trail (Eq. 12's 1/l density)
    np.testing.assert_allclose(psf.centroid_offset_px, np.multiply(direction, expected / 2),
                               atol=1e-6)


@pytest.mark.parametrize("track", ["linear", "exact"])
@pytest.mark.parametrize("radius_px", [50.0, 300.0, 700.0])
def test_roll_psf_length_matches_r_omega_t(track, radius_px):
    cx, cy = 511.5, 511.5
    ang = 0.7
    pos = (cx + radius_px * np.cos(ang), cy + radius_px * np.sin(ang))
    omega = 10.0
    psf = motion_psf(omega_rad_s=_omega(omega, "z"), exposure_s=T_S, focal_length_px=F_PX,
                     position_px=pos, principal_point_px=(cx, cy), track=track)
    l_eq10 = radius_px * np.deg2rad(omega) * T_S
    assert psf.length_px == pytest.approx(l_eq10, rel=LENGTH_RTOL)
    # tangent to the circle: the start-to-end chord is perpendicular to the radius
    chord = np.subtract(psf.end_offset_px, psf.start_offset_px)
    radial = np.array([np.cos(ang), np.sin(ang)])
    assert abs(chord @ radial) / np.linalg.norm(chord) < 0.02


def test_psf_anchor_and_exact_track_agree_with_sim_track():
    cam = Camera(640, 480, F_PX)
    pos = (600.0, 40.0)
    omega = np.array([2.0, -3.0, 8.0])
    for anchor, t_a in (("start", 0.0), ("mid", T_S / 2), ("end", T_S)):
        psf = motion_psf(omega_rad_s=np.deg2rad(omega), exposure_s=T_S, focal_length_px=F_PX,
                         position_px=pos, principal_point_px=(cam.cx, cam.cy), anchor=anchor)
        # the star at pos at the anchor time: find its direction and track it with sim
        v_a = cam.unproject(*pos)
        xs, ys = track_px(cam, v_a, np.deg2rad(omega), np.array([-t_a, T_S - t_a]))
        np.testing.assert_allclose(psf.start_offset_px, (xs[0, 0] - pos[0], ys[0, 0] - pos[1]),
                                   atol=1e-9)
        np.testing.assert_allclose(psf.end_offset_px, (xs[0, 1] - pos[0], ys[0, 1] - pos[1]),
                                   atol=1e-9)
        assert psf.anchor_time_s == pytest.approx(t_a)


def test_psf_bad_inputs_name_the_parameter():
    with pytest.raises(ValueError, match="exposure_s must be > 0 s"):
        motion_psf(omega_rad_s=_omega(1.0, "x"), exposure_s=-0.1, focal_length_px=F_PX)
    with pytest.raises(ValueError, match=r"axis must be one of \['x', 'y', 'z'\]"):
        _omega(1.0, "w")
    with pytest.raises(ValueError, match="principal_point_px is required"):
        motion_psf(omega_rad_s=_omega(1.0, "z"), exposure_s=0.1, focal_length_px=F_PX,
                   position_px=(3.0, 4.0))
    with pytest.raises(ValueError, match="3-vector"):
        motion_psf(omega_rad_s=np.deg2rad([1.0, 2.0]), exposure_s=0.1, focal_length_px=F_PX)


# ----------------------------------------------------------------------------- restore
STARS = [(60.3, 50.7), (150.2, 60.1), (90.8, 140.4), (170.5, 150.9)]


def _static(h=200, w=240, flux=1e4):
    img = np.zeros((h, w))
    for x, y in STARS:
        add_star(img, x, y, flux)
    return img


@pytest.mark.parametrize("anchor", ["start", "mid"])
@pytest.mark.parametrize("method", ["wiener", "richardson_lucy"])
def test_noiseless_restore_with_true_psf_recovers_static_stars(anchor, method):
    psf = motion_psf(omega_rad_s=np.deg2rad([1.5, -1.0, 0.3]), exposure_s=T_S, focal_length_px=F_PX,
                     anchor=anchor)
    static = _static()
    blurred = _blur_with_kernel(static, psf)
    restored = restore(blurred, psf, method=method, max_iter=300)
    assert restored.dtype == np.float32 and restored.shape == static.shape
    for x, y in STARS:
        cx, cy, flux = window_centroid(restored, x, y)
        assert abs(cx - x) <= CENTROID_ATOL_PX and abs(cy - y) <= CENTROID_ATOL_PX
        assert flux == pytest.approx(1e4, rel=FLUX_RTOL)
        # the blurred trail's light centre is at the anchor + centroid_offset_px instead
        bx, by, _ = window_centroid(blurred, x + psf.centroid_offset_px[0],
                                    y + psf.centroid_offset_px[1], half_px=14)
        assert abs(bx - x - psf.centroid_offset_px[0]) < CENTROID_ATOL_PX


def test_noiseless_restore_of_summed_stamps_recovers_exposure_start():
    """Trails made by averaging static stamps along the track (not with our kernel)."""
    psf = motion_psf(omega_rad_s=np.deg2rad([1.5, -1.0, 0.3]), exposure_s=T_S, focal_length_px=F_PX)
    ex, ey = psf.end_offset_px
    t = (np.arange(1000) + 0.5) / 1000
    blurred = np.zeros((200, 240))
    for x, y in STARS:
        add_trail(blurred, x + t * ex, y + t * ey, 1e4)
    restored = restore(blurred, psf)
    for x, y in STARS:  # the exposure-start position, Eq. 12's convention
        cx, cy, flux = window_centroid(restored, x, y)
        assert abs(cx - x) <= CENTROID_ATOL_PX and abs(cy - y) <= CENTROID_ATOL_PX
        assert flux == pytest.approx(1e4, rel=FLUX_RTOL)


def test_wiener_matches_scikit_image_reference():
    from skimage.restoration import wiener as sk_wiener

    k = np.zeros((9, 9))
    k[4, 1:8] = 1.0
    k /= k.sum()
    static = _static()
    blurred = fftconvolve(static, k, mode="same")
    ours = restore(blurred, k, balance=0.01, apodize="none")
    # skimage: conj(H) / (|H|^2 + balance |reg|^2); reg = 1 gives Eq. 13 (clip=False: frames are
    # not in [-1, 1])
    reg = np.zeros_like(k)
    reg[4, 4] = 1.0
    ref = sk_wiener(blurred, k, balance=0.01, reg=reg, clip=False)
    np.testing.assert_allclose(ours, ref, atol=1e-3 * static.max())


def test_default_balance_follows_noise_and_filter_is_reused():
    rng = np.random.default_rng(3)
    psf = motion_psf(omega_rad_s=_omega(2.0, "x"), exposure_s=T_S, focal_length_px=F_PX)
    static = _static()
    blurred = _blur_with_kernel(static, psf)
    quiet = restore(blurred + rng.normal(0, 1.0, blurred.shape), psf)
    loud = restore(blurred + rng.normal(0, 30.0, blurred.shape), psf)
    # more noise -> larger a -> less noise amplification relative to the input noise
    assert np.std(loud[100:, :40]) / 30.0 < np.std(quiet[100:, :40]) / 1.0
    f1 = WienerFilter(psf, (64, 64), balance=0.01)
    f2 = WienerFilter(psf, (64, 64), balance=0.01)
    assert f1.filter is f2.filter  # cached per (PSF, shape, a)


def _roll_frame(h=300, w=360, n=14, seed=1):
    cam = Camera(w, h, F_PX)
    rng = np.random.default_rng(seed)
    xy = random_positions(rng, n, w, h, margin_px=30, min_sep_px=40)
    v0 = cam.unproject(xy[:, 0], xy[:, 1])
    t = (np.arange(300) + 0.5) / 300 * T_S
    tx, ty = track_px(cam, v0, np.deg2rad([0.0, 0.0, 10.0]), t)
    blurred = np.zeros((h, w))
    for k in range(n):
        add_trail(blurred, tx[k], ty[k], 1e4)
    return cam, xy, blurred


def test_tiled_restore_of_roll_beats_blurred_and_single_psf():
    cam, xy, blurred = _roll_frame()
    blur = MotionBlur(omega_rad_s=_omega(10.0, "z"), exposure_s=T_S, focal_length_px=F_PX,
                      principal_point_px=(cam.cx, cam.cy))
    tiled = restore(blurred, blur, balance=1e-3, spatial="tiles")
    corner = blur.psf_at(0.0, 0.0)
    single = restore(blurred, corner, balance=1e-3)
    err_tiled, err_single, err_blur = [], [], []
    for x, y in xy:
        cx, cy, _ = window_centroid(tiled, x, y)
        err_tiled.append(np.hypot(cx - x, cy - y))
        sx, sy, _ = window_centroid(single, x, y)
        err_single.append(np.hypot(sx - x, sy - y))
        p = blur.psf_at(x, y)
        bx, by, _ = window_centroid(blurred, x + p.centroid_offset_px[0],
                                    y + p.centroid_offset_px[1], half_px=8)
        err_blur.append(np.hypot(bx - x, by - y))  # against the exposure start
    assert max(err_tiled) < TILED_ROLL_ATOL_PX
    assert np.median(err_single) > 3 * np.median(err_tiled)
    assert max(err_blur) > 1.0  # the blurred centroids are >1 px from the exposure start


def test_tiles_blend_without_seams():
    cam = Camera(200, 150, F_PX)
    blur = MotionBlur(omega_rad_s=_omega(10.0, "z"), exposure_s=T_S, focal_length_px=F_PX,
                      principal_point_px=(cam.cx, cam.cy))
    flat = np.full((150, 200), 123.0)
    out = restore(flat, blur, tile_px=24, balance=1e-2, spatial="tiles")
    np.testing.assert_allclose(out, 123.0, rtol=1e-5)  # partition of unity: exactly 1


def test_restore_bad_inputs():
    psf = motion_psf(omega_rad_s=_omega(10.0, "x"), exposure_s=T_S, focal_length_px=F_PX)
    with pytest.raises(ValueError, match="image must not be empty"):
        restore(np.zeros((0, 5)), psf)
    img = np.zeros((200, 200))
    img[3, 4] = np.nan
    with pytest.raises(ValueError, match=r"image must be finite.*row 3, col 4"):
        restore(img, psf)
    with pytest.raises(ValueError, match=r"psf shape \(129, 1\) must not exceed the image"):
        restore(np.zeros((64, 64)), psf)
    with pytest.raises(ValueError, match=r"method only takes values from: \['richardson_lucy'"):
        restore(np.zeros((200, 200)), psf, method="lucy")
    with pytest.raises(ValueError, match="balance must be > 0"):
        restore(np.zeros((200, 200)), psf, balance=-1.0)
    with pytest.raises(ValueError, match="image must be a 2-D array"):
        restore(np.zeros(5), psf)
