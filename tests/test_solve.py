"""``starbench solve`` as a tool: any image, saturation from the histogram, hot pixels by shape,
parity, star-free frames, rates given and estimated, WCS output, unreadable files (issues 25
and 26)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

#: a solved static star1000 frame is within this of the truth (boresight; the fit's own sigma
#: is ~0.2 arcsec, the README's measured error a few arcsec)
STATIC_CROSS_ARCSEC = 10.0
#: ... and in roll (sigma_roll ~3 arcsec: a 16 deg field's lever arm)
STATIC_ROLL_ARCSEC = 30.0
#: a blurred frame's attitude (mid-exposure) within this: trail centroids wander along the
#: trail (processing/detection/_trail_detect.py), eval identify's CORRECT_ARCSEC
BLURRED_ARCSEC = 300.0
#: the rate estimated from a frame within this fraction of the truth
RATE_RTOL = 0.1
#: the WCS round trip: the solved and the true WCS agree at every pixel within this many of
#: the solve's own sigma (cross-boresight plus roll times the pixel's angular radius)
WCS_SIGMAS = 5.0
#: tan_wcs against the pinhole projection (px): the two are the same map, in floating point
WCS_PINHOLE_ATOL_PX = 1e-8
FOV_DEG = 16.0  # star1000: 2 atan(7.68 / 54.646) = 15.999 deg


def _frame(i: int, *, seed: int = 0, omega: float = 0.0, axis: str = "z"):
    """(noisy DN float32, sensor-from-ICRS at mid-exposure, scene) of frame i of the dataset
    recipe (random attitude, ``starbench dataset generate --attitudes random --seed 0``)."""
    from scipy.spatial.transform import Rotation

    from starbench.eval._frame import make_frame
    from starbench.eval._identify import random_pointing
    from starbench.scenes import load_scene

    ra, dec, roll = random_pointing(seed, i)
    scene = load_scene("star1000").replace(ra_deg=ra, dec_deg=dec, roll_deg=roll,
                                           omega_deg_s=omega, axis=axis)
    draw = make_frame(scene, (seed, i, 0))
    q = draw.frame.meta["q_icrs_from_sensor_mid"]
    return draw.noisy_dn.astype(np.float32), Rotation.from_quat(q).as_matrix().T, scene


def _err(out, truth):
    from starbench.processing import attitude_error_arcsec
    from starbench.scenes import Pointing
    from starbench.scenes._attitude import sensor_from_icrs

    est = sensor_from_icrs(Pointing(ra_deg=out["ra_deg"], dec_deg=out["dec_deg"],
                                    roll_deg=out["roll_deg"]))
    return attitude_error_arcsec(est, truth)


def _solve(capsys, path, *extra):
    from starbench.eval.cli import main

    code = main(["solve", str(path), "--json", *extra])
    cap = capsys.readouterr()
    return code, (json.loads(cap.out) if code == 0 else None), cap.err


def _png(path, img):
    import imageio.v3 as iio

    iio.imwrite(path, img)
    return path


# --------------------------------------------------------------------------- detection
def test_saturation_from_histogram():
    from starbench.processing.detection._detect import saturation_from_histogram

    rng = np.random.default_rng(0)
    noise = rng.normal(100, 10, (256, 256))
    assert saturation_from_histogram(noise) is None  # float, unclipped
    assert saturation_from_histogram(np.round(noise).astype(np.uint16)) is None
    clipped = np.minimum(np.round(noise + rng.exponential(30, noise.shape)), 180)
    assert saturation_from_histogram(clipped.astype(np.uint16)) == 180.0
    assert saturation_from_histogram(clipped) == 180.0  # float frames too
    # 8-bit: a frame that never reaches 255 is not saturated (the dtype says nothing)
    wide = rng.normal(150, 40, (256, 256))
    assert saturation_from_histogram(np.clip(np.round(wide), 0, 200).astype(np.uint8)) == 200.0
    assert saturation_from_histogram(np.full((64, 64), 255, np.uint8)) is None  # flat
    few = np.round(noise).astype(np.uint8)
    few[:2, 0] = 255  # two stuck pixels: below MIN_SATURATED_PX, not a level
    assert saturation_from_histogram(few) is None


def _stars_and_hot_pixels(seed: int = 1, n_hot: int = 30):
    """A uint8 frame of 12 Gaussian stars (sigma 1 px; the first four clip at 255) and single
    hot pixels, half stuck at 255, half 150 DN above the background; (frame, stars, hot)."""
    rng = np.random.default_rng(seed)
    h = w = 256
    yy, xx = np.mgrid[:h, :w]
    img = rng.normal(20, 3, (h, w))
    stars = rng.uniform(20, w - 20, (12, 2))
    for k, (x, y) in enumerate(stars):
        img += (400 if k < 4 else 120) * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / 2.0)
    hot = rng.integers(10, w - 10, (n_hot, 2))
    half = n_hot // 2
    img[hot[:half, 1], hot[:half, 0]] = 255
    img[hot[half:, 1], hot[half:, 0]] += 150
    return np.clip(np.round(img), 0, 255).astype(np.uint8), stars, hot


def _nearest(det, pts, xcol="x", ycol="y"):
    return np.hypot(det[xcol].to_numpy()[:, None] - pts[:, 0],
                    det[ycol].to_numpy()[:, None] - pts[:, 1]).min(axis=0)


def test_detect_rejects_hot_pixels_saturated_or_not():
    """Hot pixels away from stars, half at the dtype's top: none detected (the dtype's
    saturation no longer exempts them), every star found, the clipped ones flagged."""
    from starbench.processing import detect

    img8, stars, hot = _stars_and_hot_pixels()
    near = np.hypot(hot[:, None, 0] - stars[:, 0], hot[:, None, 1] - stars[:, 1]).min(
        axis=1) < 8
    for y, x in zip(hot[near, 1], hot[near, 0], strict=True):  # keep this test to isolated ones
        img8[y, x] = 20
    det = detect(img8)
    assert np.all(_nearest(det, stars) < 1.0)
    assert np.all(_nearest(det, hot[~near], "x_peak", "y_peak") > 1.5), "a hot pixel detected"
    assert det["saturated"].sum() == 4
    assert len(det) == len(stars)


def test_spike_removal_keeps_a_star_beside_a_hot_pixel():
    """A hot pixel 5 px from a star joins its smoothed component and outshines its peak, so
    detect alone drops the pair as a hot pixel; solve_image's spike removal first
    (remove_spikes) keeps every star."""
    from starbench.processing import background_mesh, detect
    from starbench.processing.identification._trail_rate import remove_spikes

    img8, stars, hot = _stars_and_hot_pixels()
    d_hot = np.hypot(hot[:, None, 0] - stars[:, 0], hot[:, None, 1] - stars[:, 1]).min(axis=1)
    assert np.any(d_hot < 6)  # this draw has hot pixels beside stars
    assert not np.all(_nearest(detect(img8), stars) < 1.0)  # what the removal is for
    f = img8.astype(np.float32)
    bkg = background_mesh(f)
    det = detect(remove_spikes(f, bkg), background=bkg, saturation_level=255)
    assert np.all(_nearest(det, stars) < 1.0)
    assert len(det) == len(stars)


# --------------------------------------------------------------------------- formats, safety
@pytest.mark.slow
def test_solve_8bit_full16_and_mirrored(tmp_path, capsys):
    """One random-attitude frame as 8-bit (DN 255/1023), full-range 16-bit (DN 65535/1023) and
    16-bit PNG: solved; mirrored: no match by default (with a reason), parity -1 with --parity
    any."""
    noisy, truth, _ = _frame(3)
    variants = {
        "u8": np.clip(np.round(noisy * 255 / 1023), 0, 255).astype(np.uint8),
        "full16": np.clip(np.round(noisy * 65535 / 1023), 0, 65535).astype(np.uint16),
        "rgb8": np.repeat(np.clip(np.round(noisy * 255 / 1023), 0, 255).astype(np.uint8)[
            ..., None], 3, axis=2),
        "u16": noisy.astype(np.uint16),
    }
    for name, img in variants.items():
        code, out, err = _solve(capsys, _png(tmp_path / f"{name}.png", img), "--fov-deg",
                                str(FOV_DEG))
        assert code == 0 and out["status"] == "solved", (name, out, err)
        e = _err(out, truth)
        assert e["cross_boresight_arcsec"] < STATIC_CROSS_ARCSEC, (name, e)
        assert e["roll_arcsec"] < STATIC_ROLL_ARCSEC, (name, e)
        assert out["parity"] == 1
    mirrored = _png(tmp_path / "mirror.png", variants["u16"][:, ::-1])
    code, out, _ = _solve(capsys, mirrored, "--fov-deg", str(FOV_DEG))
    assert code == 0 and out["status"] == "no_match" and out["reason"]
    code, out, _ = _solve(capsys, mirrored, "--fov-deg", str(FOV_DEG), "--parity", "any")
    assert out["status"] == "solved" and out["parity"] == -1


@pytest.mark.slow
def test_star_free_frames_give_no_match(tmp_path, capsys):
    """Pure noise (float, 8- and 16-bit), flat frames, a gradient, random dots (Gaussian blobs
    at random places), and a real frame told the wrong field of view: no match, with a reason,
    never a wrong attitude."""
    rng = np.random.default_rng(5)
    h = w = 1024
    yy, xx = np.mgrid[:h, :w]
    frames = {
        "noise_float.fits": rng.normal(50, 8, (h, w)).astype(np.float32),
        "noise_u16.png": np.round(rng.normal(50, 8, (h, w))).astype(np.uint16),
        "noise_u8.png": np.clip(np.round(rng.normal(30, 6, (h, w))), 0, 255).astype(np.uint8),
        "flat_u16.png": np.full((h, w), 1000, np.uint16),
        "flat_noisy_u8.png": np.clip(np.round(rng.normal(128, 1, (h, w))), 0, 255).astype(
            np.uint8),
        "gradient.tiff": np.round(100 + 0.2 * xx + 0.1 * yy + rng.normal(0, 5, (h, w))).astype(
            np.uint16),
    }
    dots = rng.normal(40, 5, (h, w))
    for x, y, a in zip(rng.uniform(10, w - 10, 60), rng.uniform(10, h - 10, 60),
                       rng.uniform(50, 2000, 60), strict=True):
        sl = (slice(int(y) - 6, int(y) + 7), slice(int(x) - 6, int(x) + 7))
        dots[sl] += a * np.exp(-((xx[sl] - x) ** 2 + (yy[sl] - y) ** 2) / 2.0)
    frames["dots.png"] = np.clip(np.round(dots), 0, 65535).astype(np.uint16)
    from astropy.io import fits

    for name, img in frames.items():
        path = tmp_path / name
        if name.endswith(".fits"):
            fits.PrimaryHDU(img).writeto(path)
        elif name.endswith(".tiff"):
            import tifffile

            tifffile.imwrite(path, img)
        else:
            _png(path, img)
        code, out, err = _solve(capsys, path, "--fov-deg", str(FOV_DEG))
        assert code == 0, (name, err)
        assert out["status"] == "no_match" and out["reason"], (name, out)
    noisy, _, _ = _frame(4)
    real = _png(tmp_path / "real.png", noisy.astype(np.uint16))
    code, out, _ = _solve(capsys, real, "--fov-deg", "11.0")
    assert out["status"] == "no_match" and out["reason"], out


# --------------------------------------------------------------------------- rates
@pytest.mark.slow
@pytest.mark.parametrize(("axis", "omega"), [("x", 10.0), ("z", 10.0)])
def test_estimated_rate_of_blurred_frames(axis, omega):
    """The rate estimated from the frame's autocorrelation within RATE_RTOL of the truth,
    the truth within 4 of its own sigma or RATE_RTOL."""
    from starbench.processing.identification._trail_rate import estimate_rates

    noisy, _, scene = _frame(2, omega=omega, axis=axis)
    est = estimate_rates(noisy, focal_length_px=scene.sensor.focal_length_px,
                         exposure_s=scene.sensor.exposure_s)
    assert est, "no rate candidate"
    best = est[0]
    k = "xyz".index(axis)
    assert best.omega_deg_s[k] == pytest.approx(omega, rel=RATE_RTOL), best
    others = [j for j in range(3) if j != k]
    assert np.all(np.abs(best.omega_deg_s[others]) < RATE_RTOL * omega), best
    assert np.all(np.isfinite(best.sigma_deg_s))


def test_static_frame_gives_no_confident_rate():
    """A static frame: no candidate, or none above a fraction of a degree per second's trail
    at the frame's edge (a spurious ridge must not be mistaken for a blur)."""
    from starbench.processing.identification._trail_rate import MIN_TRAIL_PX, estimate_rates

    noisy, _, scene = _frame(0)
    f = scene.sensor.focal_length_px
    t = scene.sensor.exposure_s
    for c in estimate_rates(noisy, focal_length_px=f, exposure_s=t):
        length = t * (f * math.hypot(*c.omega_rad_s[:2]) + 512 * abs(c.omega_rad_s[2]))
        assert length >= MIN_TRAIL_PX  # what the estimator promises for a candidate
        assert c.snr >= 30


@pytest.mark.slow
@pytest.mark.parametrize(("axis", "omega"), [("x", 5.0), ("z", 10.0)])
def test_solve_blurred_with_and_without_rate(tmp_path, capsys, axis, omega):
    noisy, truth, scene = _frame(1, omega=omega, axis=axis)
    path = _png(tmp_path / "blur.png", noisy.astype(np.uint16))
    w = ",".join(f"{omega if a == axis else 0.0}" for a in "xyz")
    for extra in (["--omega-deg-s", w], []):
        code, out, err = _solve(capsys, path, "--fov-deg", str(FOV_DEG), "--exposure-s",
                                str(scene.sensor.exposure_s), *extra)
        assert code == 0 and out["status"] == "solved", (extra, out, err)
        assert _err(out, truth)["total_arcsec"] < BLURRED_ARCSEC
        if not extra and out["detector"] == "static":
            continue  # short arcs (roll): the static detector solved it first
        assert out["detector"] == "trail_matched"
        assert out["rate"]["source"] == ("given" if extra else "estimated")
        if not extra:
            k = "xyz".index(axis)
            assert out["rate"]["omega_deg_s"][k] == pytest.approx(omega, rel=RATE_RTOL)
            assert len(out["rate"]["sigma_deg_s"]) == 3


def test_parse_omega():
    from starbench.eval.cli._solve import parse_omega

    assert parse_omega("1,-2.5,0") == (1.0, -2.5, 0.0)
    for bad in ("1,2", "a,b,c", "1,2,nan", "1,2,3,4", "0,0,1e9"):
        with pytest.raises(ValueError, match="--omega-deg-s"):
            parse_omega(bad)


# --------------------------------------------------------------------------- WCS
def test_tan_wcs_is_the_pinhole():
    """astropy.wcs's TAN of tan_wcs maps sky to pixels exactly as the identifier's pinhole
    projection, in both parities and with non-square pixels."""
    from scipy.spatial.transform import Rotation

    from starbench.sim.io._fits import tan_wcs

    a = Rotation.random(random_state=3).as_matrix()
    f, w, h = 3643.0, 1024, 800
    rng = np.random.default_rng(0)
    for parity, aspect in ((1, 1.0), (-1, 1.0), (1, 1.1)):
        wcs = tan_wcs(a, focal_length_px=f, width_px=w, height_px=h, parity=parity,
                      pixel_aspect=aspect)
        b = np.column_stack([rng.uniform(-0.12, 0.12, 200), rng.uniform(-0.1, 0.1, 200),
                             np.ones(200)])
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        x = (w - 1) / 2 + parity * f * b[:, 0] / b[:, 2]
        y = (h - 1) / 2 + f * b[:, 1] / b[:, 2] / aspect
        r = b @ a
        ra = np.degrees(np.arctan2(r[:, 1], r[:, 0]))
        dec = np.degrees(np.arcsin(r[:, 2]))
        px, py = wcs.all_world2pix(ra, dec, 0)
        np.testing.assert_allclose(px, x, rtol=0, atol=WCS_PINHOLE_ATOL_PX)
        np.testing.assert_allclose(py, y, rtol=0, atol=WCS_PINHOLE_ATOL_PX)


@pytest.mark.slow
def test_wcs_round_trip(tmp_path, capsys):
    """render --out F.fits (true WCS), solve it with --wcs and --fits, compare the two WCS at
    every pixel: within WCS_SIGMAS of the solve's own attitude sigma."""
    from astropy.io import fits
    from astropy.wcs import WCS

    from starbench.eval.cli import main

    frame = tmp_path / "f.fits"
    assert main(["render", "--out", str(frame), "--ra", "83.8", "--dec", "-5.4",
                 "--roll", "30", "--json"]) == 0
    capsys.readouterr()
    wcs_path, fits_path = tmp_path / "s.wcs", tmp_path / "s.fits"
    code, out, err = _solve(capsys, frame, "--fov-deg", str(FOV_DEG), "--wcs", str(wcs_path),
                            "--fits", str(fits_path))
    assert code == 0 and out["status"] == "solved", (out, err)
    import warnings

    from astropy.wcs import FITSFixedWarning

    true = WCS(fits.getheader(frame))
    with warnings.catch_warnings():  # a .wcs file is a header without data: NAXIS = 0
        warnings.simplefilter("ignore", FITSFixedWarning)
        got = WCS(fits.getheader(wcs_path))
    with fits.open(fits_path) as hdul:
        assert hdul[0].data.shape == (1024, 1024)
        assert WCS(hdul[0].header).wcs.compare(got.wcs, tolerance=1e-12)
    yy, xx = np.mgrid[0:1024:4, 0:1024:4]
    ra0, dec0 = true.all_pix2world(xx.ravel(), yy.ravel(), 0)
    ra1, dec0b = got.all_pix2world(xx.ravel(), yy.ravel(), 0)
    from astropy import units as u
    from astropy.coordinates import SkyCoord

    sep = SkyCoord(ra0 * u.deg, dec0 * u.deg).separation(
        SkyCoord(ra1 * u.deg, dec0b * u.deg)).arcsec
    r_rad = np.hypot(xx.ravel() - 511.5, yy.ravel() - 511.5) / 3643.07
    bound = WCS_SIGMAS * (out["sigma_cross_arcsec"] + out["sigma_roll_arcsec"] * r_rad)
    assert np.all(sep <= bound + 0.05), (sep.max(), bound.max())


# --------------------------------------------------------------------------- bad files
def test_unreadable_and_odd_images(tmp_path, capsys):
    """Each names the file and exits 1 (unreadable) or 2 (a rule), never a traceback."""
    from astropy.io import fits

    rng = np.random.default_rng(0)
    img = np.round(rng.normal(100, 5, (64, 64))).astype(np.uint16)
    cases = {}
    (tmp_path / "empty.png").write_bytes(b"")
    cases["empty.png"] = (1, "empty file")
    import tifffile

    tifffile.imwrite(tmp_path / "full.tiff", img)
    (tmp_path / "trunc.tiff").write_bytes((tmp_path / "full.tiff").read_bytes()[:300])
    cases["trunc.tiff"] = (1, "trunc.tiff")
    fits.PrimaryHDU(img.astype(np.float32)).writeto(tmp_path / "full.fits")
    raw = (tmp_path / "full.fits").read_bytes()
    (tmp_path / "half.fits").write_bytes(raw[:len(raw) // 2])
    cases["half.fits"] = (1, "half.fits")
    _png(tmp_path / "full.png", img)
    (tmp_path / "trunc.png").write_bytes((tmp_path / "full.png").read_bytes()[:200])
    cases["trunc.png"] = (1, "trunc.png")
    _png(tmp_path / "line.png", np.zeros((1, 65535), np.uint16))
    cases["line.png"] = (2, "image sides must be >= 32 px")
    for name, (code_want, text) in cases.items():
        code, _, err = _solve(capsys, tmp_path / name, "--fov-deg", "16")
        assert code == code_want, (name, err)
        assert text in err and "Traceback" not in err, (name, err)
        assert err.count("\n") == 1, (name, err)  # one line: no multi-line pip hints


def test_exr_reading_is_independent_of_labels_and_odd_metadata(tmp_path, capsys):
    """A valid EXR solves (here: reads) with a corrupt .parquet beside it, and with a
    metadata header that is a JSON list; a truncated EXR names the file."""
    import OpenEXR

    from starbench.eval.cli._solve import read_image

    rng = np.random.default_rng(0)
    img = rng.normal(100, 5, (64, 64)).astype(np.float32)
    p = tmp_path / "f.exr"
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
                       "starbench_meta": "[1, 2]"}, {"noisy_dn": img}) as f:
        f.write(str(p))
    (tmp_path / "f.parquet").write_bytes(b"not parquet")
    got, meta = read_image(p)
    np.testing.assert_array_equal(got, img)
    assert meta["scene"] is None
    code, _, err = _solve(capsys, p)  # no scene in the header: the field of view is asked for
    assert code == 2 and "--fov-deg" in err
    (tmp_path / "t.exr").write_bytes(p.read_bytes()[:100])
    code, _, err = _solve(capsys, tmp_path / "t.exr", "--fov-deg", "16")
    assert code == 1 and "t.exr" in err and "Traceback" not in err


def test_gray_alpha_png_keeps_the_grey_channel(tmp_path):
    from starbench.eval.cli._solve import read_image

    rng = np.random.default_rng(0)
    grey = rng.integers(0, 255, (48, 80), dtype=np.uint8)
    ga = np.stack([grey, np.full_like(grey, 255)], axis=-1)
    got, _ = read_image(_png(tmp_path / "ga.png", ga))
    assert got.shape == (48, 80)
    np.testing.assert_array_equal(got, grey)


def test_solve_option_rules(tmp_path, capsys):
    rng = np.random.default_rng(0)
    p = _png(tmp_path / "n.png", np.round(rng.normal(100, 5, (64, 64))).astype(np.uint16))
    for extra, text in ((["--omega-deg-s", "1,2"], "--omega-deg-s"),
                        (["--omega-deg-s", "1,0,0"], "--exposure-s"),
                        (["--exposure-s", "-1"], "--exposure-s"),
                        (["--parity", "2"], "--parity"),
                        (["--fits", str(tmp_path / "x.png")], "--fits"),
                        (["--wcs", str(tmp_path / "nodir" / "x.wcs")], "--wcs")):
        code, _, err = _solve(capsys, p, "--fov-deg", "16", *extra)
        assert code == 2 and text in err, (extra, err)


#: star-free frames of the small calibration run: the stated bound p_min <= p must hold on at
#: most p of them plus a binomial allowance (60 frames: 3 sigma of Binomial(60, 0.1) is 7)
CAL_FRAMES = {"noise": 40, "dots": 20, "mirrored": 2}
CAL_LEVEL = 0.1
CAL_ALLOWANCE = 7 / 62


@pytest.mark.slow
def test_false_match_probability_is_calibrated_on_star_free_frames():
    """tools/solve_false_matches.py at a small size (the README's run has 1,220 frames): no
    frame solved, and P(p_min <= 0.1) within 0.1 plus the binomial allowance."""
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("solve_false_matches",
                                                  root / "tools" / "solve_false_matches.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = mod.run(CAL_FRAMES["noise"], CAL_FRAMES["dots"], CAL_FRAMES["mirrored"], seed=3)
    assert sum(res["solved"].values()) == 0, res
    assert res["p_min_fraction"][f"{CAL_LEVEL:g}"] <= CAL_LEVEL + CAL_ALLOWANCE, res
    assert res["p_min_fraction"]["1e-06"] == 0.0, res


# --------------------------------------------------------------------------- fuzz (issue 26)
def _image_bytes(fmt: str, arr) -> bytes:
    import io

    buf = io.BytesIO()
    if fmt == "png":
        import imageio.v3 as iio

        return iio.imwrite("<bytes>", arr, extension=".png")
    if fmt == "tiff":
        import tifffile

        tifffile.imwrite(buf, arr, photometric="rgb" if arr.ndim == 3 else "minisblack")
        return buf.getvalue()
    from astropy.io import fits

    fits.PrimaryHDU(arr).writeto(buf)
    return buf.getvalue()


_FUZZ_DTYPES = {"png": ["uint8", "uint16"], "tiff": ["uint8", "uint16", "float32", "int16"],
                "fits": ["uint8", "int16", "float32", "float64"]}


@pytest.mark.slow
def test_solve_never_tracebacks_on_generated_images(tmp_path, capsys):
    """Hypothesis: PNG / TIFF / FITS images of random shapes (channels too), dtypes and
    contents, whole or cut at a random byte: ``solve`` exits 0 (a result), 1 (unreadable) or
    2 (a rule), with one line on stderr and no traceback; exit 0 only for a whole file."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    from starbench.eval.cli import main

    @settings(max_examples=40, deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(fmt=st.sampled_from(sorted(_FUZZ_DTYPES)), data=st.data())
    def case(fmt, data):
        dtype = data.draw(st.sampled_from(_FUZZ_DTYPES[fmt]))
        h = data.draw(st.sampled_from([1, 7, 32, 40, 64]))
        w = data.draw(st.sampled_from([1, 31, 32, 48, 64]))
        ch = data.draw(st.sampled_from([None, 2, 3, 4] if fmt == "png" else [None, 3]))
        shape = (h, w) if ch is None else (h, w, ch)
        if ch is not None:  # Pillow writes 8-bit colour only; tifffile RGB
            dtype = "uint8"
        seed = data.draw(st.integers(0, 2**16))
        kind = data.draw(st.sampled_from(["noise", "flat", "zeros", "extreme"]))
        rng = np.random.default_rng(seed)
        info = np.iinfo(dtype) if np.dtype(dtype).kind in "ui" else None
        if kind == "noise":
            arr = rng.normal(100, 10, shape)
        elif kind == "flat":
            arr = np.full(shape, 77.0)
        elif kind == "zeros":
            arr = np.zeros(shape)
        else:
            arr = rng.choice([0.0, 1.0, 1e30, -1e30] if info is None else
                             [info.min, info.max], size=shape)
        if info is not None:
            arr = np.clip(arr, info.min, info.max)
        raw = _image_bytes(fmt, arr.astype(dtype))
        cut = data.draw(st.one_of(st.just(len(raw)), st.integers(0, max(len(raw) - 1, 0))))
        path = tmp_path / f"f.{fmt}"
        path.write_bytes(raw[:cut])
        code = main(["solve", str(path), "--fov-deg", "16", "--json"])
        err = capsys.readouterr().err
        assert code in (0, 1, 2), (fmt, dtype, shape, cut, err)
        assert "Traceback" not in err
        if code == 0:
            assert cut == len(raw), (fmt, dtype, shape, cut)
        else:
            assert err.count("\n") == 1 and str(path.name) in err or "--" in err, err

    case()


def test_refine_rate_recovers_a_short_estimate():
    """refine_rate: an estimate 22 % short (the autocorrelation's bias on faint trails) is
    brought back to within 3 % of the true rate on trails drawn as sums of static Gaussian
    stamps along the track (tests/_starframes.add_trail, not the template code), the windows
    given at trail mid-points, including one near the frame's edge (left out) and a second
    piece of the same trail (left out)."""
    from _starframes import add_trail

    from starbench.processing.detection._quickdetect import background_mesh_numpy
    from starbench.processing.identification._trail_rate import RateEstimate, refine_rate

    f_px, t_s, w_deg_s = 3643.0, 0.2, 10.0
    length = f_px * t_s * math.radians(w_deg_s)  # rotation about x: trails along y, 127 px
    rng = np.random.default_rng(3)
    img = np.full((1024, 1024), 100.0)
    mids = [(300.0, 400.0), (700.0, 520.0), (500.0, 700.0), (820.0, 990.0)]
    for x, y in mids:
        ys = y + np.linspace(-length / 2, length / 2, 400)
        add_trail(img, np.full_like(ys, x), ys, 30000.0)
    img = (img + rng.normal(0.0, 5.0, img.shape)).astype(np.float32)
    bkg = background_mesh_numpy(img, mesh_px=64)
    short = 0.78 * math.radians(w_deg_s)
    est = RateEstimate("cross", np.array([short, 0.0, 0.0]), np.array([0.01, 0.0, 0.0]),
                       0.78 * length, 100.0)
    centres = [(820.0, 990.0), (300.0, 400.0), (300.0, 430.0), (700.0, 520.0), (500.0, 700.0)]
    got = refine_rate(img, bkg, est, centres, focal_length_px=f_px, exposure_s=t_s)
    assert np.degrees(got.omega_rad_s[0]) == pytest.approx(w_deg_s, rel=0.03)
    assert abs(got.omega_rad_s[1]) < 0.02 * got.omega_rad_s[0]
