"""Star identification: pattern database, lost in space, tracking, verification, bound, solve.

References used here are independent of the code under test: catalogue star positions
projected with the pinhole camera of ``starbench.sim`` (a different implementation from the
identifier's own projection), scipy's Rotation for attitudes, ``eval.crlb_centroid_px`` (a
single-star Fisher matrix) for the batch Fisher information, and closed forms.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from starbench.catalog._patterndb import (
    build_pattern_db,
    canonical_order,
    load_pattern_db,
    pattern_keys,
)
from starbench.processing import attitude_error_arcsec
from starbench.processing.centroids._psffit import fit_gaussian_batch, gaussian_fisher
from starbench.processing.identification._star_id import (
    TrackingPrior,
    attitude_crlb,
    identify,
    robust_solve,
)

# The default scene: 1024 px, f = 54.646 mm / 15 um.
W_PX = H_PX = 1024
F_PX = 54.646e3 / 15.0
ARCSEC_PER_PX = 180 / math.pi * 3600 / F_PX
#: centroid noise given to synthetic detections (px rms per axis)
CENTROID_SIGMA_PX = 0.15
#: a correct solution from ~50 stars at 0.15 px is within a few arcsec; a wrong one is off by
#: degrees. 30 arcsec (about half a pixel) separates them with a wide margin.
ATTITUDE_ATOL_ARCSEC = 30.0
MAG_LIMIT = 6.95


@pytest.fixture(scope="module")
def db():
    return load_pattern_db(fov_min_deg=15.2, fov_max_deg=16.8, mag_limit=MAG_LIMIT)


def _sensor_from_icrs(rot: Rotation) -> np.ndarray:
    return rot.as_matrix()


def synthetic_detections(tycho2, matrix, rng, *, f_px=F_PX, sigma_px=CENTROID_SIGMA_PX,
                         mirror=False, aspect=1.0):
    """Catalogue stars (V < MAG_LIMIT) in the frame of attitude ``matrix`` with Gaussian
    centroid noise; flux from V (brightest = largest)."""
    from starbench.catalog import radec_to_unit
    from starbench.scenes import Camera

    t = tycho2[tycho2["v_mag"] < MAG_LIMIT]
    u = radec_to_unit(t["ra_deg"].to_numpy(), t["dec_deg"].to_numpy())
    v = u @ np.asarray(matrix).T
    front = v[:, 2] > 0.9
    cam = Camera(W_PX, H_PX, f_px)
    x, y = cam.project(v[front])
    y = cam.cy + (y - cam.cy) / aspect  # pixels taller than wide: fewer rows per angle
    ok = (x >= 0) & (x <= W_PX - 1) & (y >= 0) & (y <= H_PX - 1)
    x, y = x[ok], y[ok]
    if mirror:
        x = (W_PX - 1) - x
    vmag = t["v_mag"].to_numpy()[front][ok]
    tyc = t["tyc_id"].to_numpy().astype(str)[front][ok]
    xy = np.column_stack([x, y]) + rng.normal(0, sigma_px, (x.size, 2))
    flux = 10 ** (-0.4 * vmag) * np.exp(rng.normal(0, 0.1, x.size))
    return xy, flux, tyc


def random_attitude(rng) -> np.ndarray:
    return Rotation.random(random_state=rng).as_matrix()


# --------------------------------------------------------------------------- database
def test_pattern_keys_do_not_depend_on_scale_or_rotation():
    rng = np.random.default_rng(0)
    for _ in range(20):
        p = rng.normal(size=(4, 2))
        rot = Rotation.from_euler("z", rng.uniform(0, 360), degrees=True).as_matrix()[:2, :2]
        q = 3.7 * p @ rot.T + rng.normal(size=2)

        def edges(pts):
            return np.array([[np.linalg.norm(pts[a] - pts[b]) for a, b in
                              [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]]])

        perm = np.array([2, 0, 3, 1])
        r1, big1 = pattern_keys(edges(p))
        r2, big2 = pattern_keys(edges(q[perm]))  # any star order
        np.testing.assert_allclose(r1, r2, rtol=0, atol=1e-12)
        assert big2[0] == pytest.approx(3.7 * big1[0])
        # the canonical order picks the same stars in the same order
        op, oq = canonical_order(p[None])[0], canonical_order(q[perm][None])[0]
        np.testing.assert_array_equal(perm[oq], op)


def test_database_patterns_satisfy_their_rules(tycho2):
    db = build_pattern_db(tycho2, fov_min_deg=20.0, fov_max_deg=20.0, mag_limit=5.0)
    xyz = db.star_xyz
    assert np.all(np.diff(db.pattern_key) >= 0)  # sorted for searchsorted
    assert np.all(np.diff(db.star_v_mag) >= 0)  # brightest first
    v4 = xyz[db.pattern_stars]
    iu = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    ang = np.degrees(np.arccos(np.clip(np.stack([np.sum(v4[:, a] * v4[:, b], 1)
                                                   for a, b in iu], 1), -1, 1)))
    size, sep = db.level_size_deg[0], db.level_separation_deg[0]
    assert ang.max() <= size + 1e-9
    assert ang.min() >= sep - 1e-9  # pattern stars are thinned to this separation
    np.testing.assert_allclose(np.radians(ang.max(axis=1)), db.pattern_largest_rad, rtol=1e-6)
    # every pattern is found under its own key
    q, p = db.lookup(db.pattern_key[:500])
    for i in range(500):
        assert i in set(p[q == i])
    # brute force on a small sample: every 4-subset of pattern stars within the size is a
    # pattern (completeness of the clique enumeration)
    stars = np.unique(db.pattern_stars)
    rng = np.random.default_rng(3)
    centre = xyz[rng.choice(stars)]
    near = stars[xyz[stars] @ centre > math.cos(math.radians(size / 2))]
    import itertools

    have = {tuple(sorted(r)) for r in db.pattern_stars.tolist()}
    for c in itertools.combinations(near[:9], 4):
        vv = xyz[list(c)]
        if np.degrees(np.arccos(np.clip((vv @ vv.T).min(), -1, 1))) <= size:
            assert tuple(sorted(c)) in have


def test_database_cache_roundtrip_and_damage(tmp_path, monkeypatch):
    monkeypatch.setenv("STARBENCH_CACHE_DIR", str(tmp_path))
    t1: dict = {}
    a = load_pattern_db(fov_min_deg=25.0, fov_max_deg=40.0, mag_limit=4.5, timing=t1)
    assert not t1["cached"] and len(a.level_size_deg) == 2
    t2: dict = {}
    b = load_pattern_db(fov_min_deg=25.0, fov_max_deg=40.0, mag_limit=4.5, timing=t2)
    assert t2["cached"] and t2["path"] == t1["path"]
    np.testing.assert_array_equal(a.pattern_key, b.pattern_key)
    np.testing.assert_array_equal(a.pattern_stars, b.pattern_stars)
    # other inputs -> another file
    t3: dict = {}
    load_pattern_db(fov_min_deg=25.0, fov_max_deg=40.0, mag_limit=4.0, timing=t3)
    assert t3["path"] != t1["path"]
    # a damaged file is rebuilt, never trusted (copies first: a and b map the files)
    keys = np.array(a.pattern_key)
    from pathlib import Path

    with open(Path(t1["path"]) / "pattern_key.npy", "wb") as fh:
        fh.write(b"not an npy")
    t4: dict = {}
    c = load_pattern_db(fov_min_deg=25.0, fov_max_deg=40.0, mag_limit=4.5, timing=t4)
    assert not t4["cached"]
    np.testing.assert_array_equal(keys, c.pattern_key)
    # a database built for other inputs under the expected name is rebuilt too (issue 26)
    import json

    meta = Path(t1["path"]) / "meta.json"
    meta.write_text(json.dumps({**json.loads(meta.read_text()), "mag_limit": 4.0}))
    t5: dict = {}
    load_pattern_db(fov_min_deg=25.0, fov_max_deg=40.0, mag_limit=4.5, timing=t5)
    assert not t5["cached"]


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"fov_min_deg": 0.1, "fov_max_deg": 10, "mag_limit": 6}, "fov_min_deg"),
    ({"fov_min_deg": 20, "fov_max_deg": 10, "mag_limit": 6}, "fov_max_deg must be >="),
    ({"fov_min_deg": 10, "fov_max_deg": 20, "mag_limit": float("nan")}, "mag_limit"),
])
def test_database_bad_inputs(kwargs, match):
    with pytest.raises(ValueError, match=match):
        load_pattern_db(**kwargs)


# --------------------------------------------------------------------------- lost in space
#: catalogue stars closer than this are one detection (PSF sigma 1 px): either is correct
TWIN_PX = 3.0


def _assert_ids(db, idn, tyc, matrix):
    wrong = np.flatnonzero(idn.tyc_id != tyc[idn.detection_index])
    pos = {t: i for i, t in enumerate(db.star_tyc)}
    for k in wrong:
        a = db.star_xyz[idn.star_index[k]]
        b = db.star_xyz[pos[tyc[idn.detection_index[k]]]]
        assert math.acos(min(1.0, float(a @ b))) * F_PX < TWIN_PX


def _check(idn, matrix, tyc=None):
    assert idn.status == "solved", idn.info
    e = attitude_error_arcsec(idn.matrix, matrix)
    assert e["total_arcsec"] < ATTITUDE_ATOL_ARCSEC, e
    if tyc is not None:
        assert idn.n_identified >= 10
    return e


def test_lost_in_space_random_attitudes(tycho2, db):
    rng = np.random.default_rng(1)
    for _ in range(15):
        m = random_attitude(rng)
        xy, flux, tyc = synthetic_detections(tycho2, m, rng)
        idn = identify(xy, flux, db, width_px=W_PX, height_px=H_PX, focal_length_px=F_PX)
        _check(idn, m, tyc)
        # every identified star is the one that made the detection, or its unresolved twin
        _assert_ids(db, idn, tyc, m)
        assert idn.false_match_probability < 1e-6
        assert idn.mode == "lost_in_space" and idn.parity == 1


@pytest.mark.parametrize(("drop", "false", "min_rate"), [
    (0.5, 0.0, 0.95), (0.0, 0.5, 0.95), (0.5, 0.5, 0.7)])
def test_false_detections_and_missing_stars(tycho2, db, drop, false, min_rate):
    """Half of the stars removed, and/or false detections added until they are half of the
    list, with fluxes drawn from the real ones (so they compete for the pattern slots).
    Measured (30 frames each): 30/30, 30/30 and 24/30 solved, none wrong. With both, half of
    the database's pattern stars are gone and half of the brightest slots are false, so some
    frames keep no four pattern stars among the brightest 20: no match, never a wrong one."""
    rng = np.random.default_rng(2)
    solved = 0
    wrong = 0
    n = 20
    for _ in range(n):
        m = random_attitude(rng)
        xy, flux, tyc = synthetic_detections(tycho2, m, rng)
        keep = rng.random(len(xy)) >= drop
        xy, flux, tyc = xy[keep], flux[keep], tyc[keep]
        n_false = int(round(false / (1 - false) * len(xy)))
        fxy = rng.uniform(0, W_PX - 1, (n_false, 2))
        fflux = rng.choice(flux, n_false)
        all_xy = np.vstack([xy, fxy])
        all_flux = np.concatenate([flux, fflux])
        is_false = np.r_[np.zeros(len(xy), bool), np.ones(n_false, bool)]
        idn = identify(all_xy, all_flux, db, width_px=W_PX, height_px=H_PX,
                       focal_length_px=F_PX)
        if idn.status != "solved":
            continue
        e = attitude_error_arcsec(idn.matrix, m)
        if e["total_arcsec"] > ATTITUDE_ATOL_ARCSEC:
            wrong += 1
            continue
        solved += 1
        # false detections are (almost) never identified: a random point lies within the
        # 3 px match radius of one of ~60 projected stars with probability ~1.7e-3
        assert is_false[idn.detection_index].sum() <= 1
    assert wrong == 0
    assert solved >= min_rate * n


def test_fov_uncertain_and_pixel_aspect(tycho2, db):
    rng = np.random.default_rng(4)
    for k in range(8):
        m = random_attitude(rng)
        f_true = F_PX * (1 + rng.uniform(-0.05, 0.05))
        aspect = 1.0 if k % 2 == 0 else 1.1
        xy, flux, _ = synthetic_detections(tycho2, m, rng, f_px=f_true, aspect=aspect)
        # the solver is told the nominal focal length and that it is within +-5 %
        idn = identify(xy, flux, db, width_px=W_PX, height_px=H_PX, focal_length_px=F_PX,
                       fov_max_error=0.05, pixel_aspect=aspect)
        _check(idn, m)
        assert idn.focal_length_px == pytest.approx(f_true, rel=2e-4)


def test_mirrored_detections_give_parity_minus_one(tycho2, db):
    rng = np.random.default_rng(5)
    for _ in range(4):
        m = random_attitude(rng)
        xy, flux, _ = synthetic_detections(tycho2, m, rng, mirror=True)
        assert identify(xy, flux, db, width_px=W_PX, height_px=H_PX,
                        focal_length_px=F_PX).status == "no_match"  # parity +1 only
        idn = identify(xy, flux, db, width_px=W_PX, height_px=H_PX, focal_length_px=F_PX,
                       parity=None)
        _check(idn, m)
        assert idn.parity == -1


def test_no_stars_no_match(db):
    rng = np.random.default_rng(6)
    xy = rng.uniform(0, W_PX - 1, (60, 2))
    idn = identify(xy, rng.random(60), db, width_px=W_PX, height_px=H_PX,
                   focal_length_px=F_PX, parity=None)
    assert idn.status == "no_match" and idn.n_identified == 0
    idn = identify(np.zeros((0, 2)), np.zeros(0), db, width_px=W_PX, height_px=H_PX,
                   focal_length_px=F_PX)
    assert idn.status == "no_match"


def test_bad_inputs(db):
    with pytest.raises(ValueError, match="flux must have one value per detection"):
        identify(np.zeros((3, 2)), np.zeros(2), db, width_px=8, height_px=8,
                 focal_length_px=10.0)
    with pytest.raises(ValueError, match="fov_max_error"):
        identify(np.zeros((3, 2)), np.zeros(3), db, width_px=8, height_px=8,
                 focal_length_px=10.0, fov_max_error=0.7)
    with pytest.raises(ValueError, match="focal_length_px"):
        identify(np.zeros((3, 2)), np.zeros(3), db, width_px=8, height_px=8,
                 focal_length_px=-1.0)


# --------------------------------------------------------------------------- tracking
def test_tracking_from_previous_attitude_and_rate(tycho2, db):
    rng = np.random.default_rng(7)
    m0 = random_attitude(rng)
    omega = np.radians([1.0, -0.5, 2.0])  # rad/s, sensor frame
    dt = 0.2
    m1 = Rotation.from_rotvec(-omega * dt).as_matrix() @ m0  # v(t) = R(-w t) v(0)
    xy, flux, tyc = synthetic_detections(tycho2, m1, rng)
    prior = TrackingPrior(matrix=m0, omega_rad_s=tuple(omega), dt_s=dt)
    idn = identify(xy, flux, db, width_px=W_PX, height_px=H_PX, focal_length_px=F_PX,
                   prior=prior)
    _check(idn, m1)
    assert idn.mode == "tracking"
    _assert_ids(db, idn, tyc, m1)
    # a prior far off (rate unknown) falls back to lost in space
    bad = TrackingPrior(matrix=Rotation.from_rotvec([0.2, 0, 0]).as_matrix() @ m0)
    idn = identify(xy, flux, db, width_px=W_PX, height_px=H_PX, focal_length_px=F_PX,
                   prior=bad)
    _check(idn, m1)
    assert idn.mode == "lost_in_space"


# --------------------------------------------------------------------------- attitude, bound
def test_attitude_crlb_matches_monte_carlo():
    """Wahba's weighted solution is efficient: its error covariance over many noise draws
    equals the inverse Fisher information (closed form, Shuster & Oh 1981)."""
    from starbench.processing import solve_attitude

    rng = np.random.default_rng(8)
    n = 40
    xy = rng.uniform(-500, 500, (n, 2))
    b0 = np.column_stack([xy, np.full(n, F_PX)])
    b0 /= np.linalg.norm(b0, axis=1, keepdims=True)
    sig_rad = rng.uniform(0.05, 0.3, n) / F_PX
    bound = attitude_crlb(b0, sig_rad)
    errs = []
    for _ in range(1500):
        # perturb each vector perpendicular to itself, sigma per axis
        e1 = np.cross(b0, [0, 0, 1.0])
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        e2 = np.cross(b0, e1)
        d = (rng.normal(size=(n, 1)) * e1 + rng.normal(size=(n, 1)) * e2) * sig_rad[:, None]
        sol = solve_attitude(b0 + d, b0, weights=1 / sig_rad**2)
        errs.append(Rotation.from_matrix(sol.matrix).as_rotvec())
    errs = np.array(errs) * 180 / math.pi * 3600
    cross = math.sqrt(np.mean(errs[:, 0] ** 2 + errs[:, 1] ** 2))
    roll = math.sqrt(np.mean(errs[:, 2] ** 2))
    # 1500 draws: the RMS is known to ~2-3 %; allow 8 %
    assert cross == pytest.approx(bound["cross_boresight_arcsec"], rel=0.08)
    assert roll == pytest.approx(bound["roll_arcsec"], rel=0.08)


def test_robust_solve_rejects_an_outlier():
    rng = np.random.default_rng(9)
    n = 30
    m = random_attitude(rng)
    ref = rng.normal(size=(n, 3)) * [0.1, 0.1, 0] + [0, 0, 1]
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    body = ref @ m.T + rng.normal(0, 0.1 / F_PX, (n, 3))
    body[3] += [5 / F_PX, 0, 0]  # 5 px off: a blend or a wrong centroid
    w = np.full(n, 1 / 0.1**2)
    sol, used = robust_solve(body, ref, w, np.ones(n, bool), F_PX)
    assert not used[3] and used.sum() == n - 1
    bound = attitude_crlb(body[used], np.full(n - 1, 0.1 / F_PX))
    assert attitude_error_arcsec(sol.matrix, m)["total_arcsec"] < 4 * bound["total_arcsec"]


def test_batch_fisher_matches_single_star_crlb():
    from starbench.eval.paper._crlb import crlb_centroid_px

    gain, read_e, dark_e = 2.0, 10.0, 50.0
    var0 = (read_e**2 + dark_e) / gain**2
    for flux_e, xf in ((500.0, 0.0), (3000.0, 0.3), (20000.0, -0.45)):
        ref = crlb_centroid_px(flux_e=flux_e, psf_sigma_px=1.0, dark_e=dark_e,
                               read_noise_e=read_e, window_px=9, x_frac_px=xf)
        f = gaussian_fisher(np.array([flux_e / gain]), np.array([100.0 + xf]),
                            np.array([50.0]), 10.0, sigma_px=1.0, var0=var0, gain=gain)
        got = math.sqrt(np.linalg.inv(f[0])[0, 0])
        assert got == pytest.approx(ref, rel=1e-6)


def test_batch_psf_fit_is_unbiased_and_near_its_bound():
    from starbench.processing.centroids._psffit import _profile

    rng = np.random.default_rng(10)
    n = 400
    gain, var0 = 4.0, 9.0
    x = rng.uniform(20.0, 80.0, n)
    y = rng.uniform(20.0, 80.0, n)
    flux = rng.uniform(300, 3000, n)
    errs, bounds = [], []
    cc = np.arange(100.0)[None, :]
    for k in range(n):
        gx, _ = _profile(cc, x[k:k + 1], 1.0)
        gy, _ = _profile(cc, y[k:k + 1], 1.0)
        sig = flux[k] * gy[0][:, None] * gx[0][None, :]
        img = 20.0 + sig + rng.normal(0, np.sqrt(var0 + sig / gain))
        if k == 0:
            img[int(y[k]) + 2, int(x[k]) - 2] += 5000.0  # a hot pixel in the window
        r = fit_gaussian_batch(img, [x[k] + 0.4], [y[k] - 0.3], sigma_px=1.0, var0=var0,
                               gain=gain)
        errs.append(r["x"][0] - x[k])
        f = gaussian_fisher(flux[k:k + 1], x[k:k + 1], y[k:k + 1], 20.0, sigma_px=1.0,
                            var0=var0, gain=gain)
        bounds.append(math.sqrt(np.linalg.inv(f[0])[0, 0]))
    errs, bounds = np.array(errs), np.array(bounds)
    assert abs(errs[0]) < 5 * bounds[0]  # the hot pixel was rejected
    z = errs / bounds
    assert abs(z.mean()) < 4 / math.sqrt(n)  # unbiased
    assert 0.85 < z.std() < 1.2  # an ML fit reaches the bound at these fluxes


# --------------------------------------------------------------------------- eval, solve
def test_eval_identify_small_run():
    from starbench.eval._identify import identify_eval

    summary, table = identify_eval(frames=4, progress=False)
    assert summary["correct_rate"] == 1.0 and summary["wrong_rate"] == 0.0
    assert set(table["status"]) == {"correct"}
    assert np.all(table["n_identified"] >= 20)
    assert summary["crlb_ratio"] < 3.0  # 4 frames: a loose check; the bench measures it


def test_eval_identify_with_false_and_missing():
    from starbench.eval._identify import identify_eval

    summary, table = identify_eval(frames=3, false_fraction=0.5, drop_fraction=0.5,
                                   progress=False)
    assert summary["wrong_rate"] == 0.0
    assert summary["correct_rate"] >= 2 / 3
    assert np.all(table["n_detections"] >= 2 * 0.3 * table["n_truth"])


def _render_file(tmp_path, name, scene, fmt, *, mirror=False):
    from starbench.sim import apply_noise, field_stars, render
    from starbench.sim.io._frame_files import write_frame

    frame = render(scene, field_stars(scene))
    noisy = apply_noise(frame.clean_e, scene, np.random.default_rng(0))
    if mirror:
        noisy = noisy[:, ::-1]
    path = tmp_path / f"{name}.{fmt}"
    if fmt == "exr":
        write_frame(path, frame, noisy)
    elif fmt == "fits":
        from astropy.io import fits

        fits.PrimaryHDU(noisy.astype(np.float32)).writeto(path)
    elif fmt == "tiff":
        import tifffile

        tifffile.imwrite(path, np.clip(np.round(noisy * 64), 0, 65535).astype(np.uint16))
    else:
        import imageio.v3 as iio

        iio.imwrite(path, np.clip(np.round(noisy * 64), 0, 65535).astype(np.uint16))
    return path


@pytest.mark.slow
@pytest.mark.parametrize(("fmt", "focal_mm", "mirror"), [
    ("exr", None, False), ("fits", None, True), ("tiff", 87.78, False), ("png", 43.55, False),
])
def test_solve_command_on_rendered_frames(tmp_path, capsys, fmt, focal_mm, mirror):
    """starbench solve on frames of random attitudes and rolls, a mirrored one, and sensors
    with a 10 and a 20 deg field: within 10 arcsec of the truth."""
    import json

    from starbench.eval.cli import main
    from starbench.scenes import attitude_at, load_scene

    rng = np.random.default_rng(11 + len(fmt))
    m = random_attitude(rng)
    from starbench.scenes import pointing_from_rotation

    ra, dec, roll = pointing_from_rotation(m)
    over = {"ra_deg": ra, "dec_deg": dec, "roll_deg": roll}
    if focal_mm is not None:
        over.update(focal_length_mm=focal_mm, mag_limit=7.5 if focal_mm > 60 else 6.5)
    scene = load_scene("star1000").replace(**over)
    path = _render_file(tmp_path, "frame", scene, fmt, mirror=mirror)
    fov = scene.sensor.derived_fov_deg
    argv = ["solve", str(path), "--json"] + (["--parity", "any"] if mirror else [])
    if fmt != "exr":
        argv += ["--fov-deg", f"{fov * 1.03:.4f}", "--fov-max-error-deg",
                 f"{0.05 * fov:.4f}", "--mag-limit", str(scene.mag_limit)]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "solved"
    assert out["parity"] == (-1 if mirror else 1)
    from starbench.scenes import Pointing

    est = Pointing(ra_deg=out["ra_deg"], dec_deg=out["dec_deg"], roll_deg=out["roll_deg"])
    from starbench.scenes._attitude import sensor_from_icrs

    err = attitude_error_arcsec(sensor_from_icrs(est), attitude_at(scene.pointing,
                                                                   scene.motion, 0.0))
    # the boresight within 10 arcsec; the roll within 10 arcsec or 4 x its own estimated
    # sigma (a 10 deg field with ~20 stars has a roll sigma of ~5-15 arcsec: a lever arm of
    # ~350 px at 35 arcsec/px)
    assert err["cross_boresight_arcsec"] < 10.0, (out, err)
    assert err["roll_arcsec"] < max(10.0, 4 * out["sigma_roll_arcsec"]), (out, err)
    assert out["fov_deg"] == pytest.approx(fov, rel=2e-3)


def test_solve_bad_inputs(tmp_path, capsys):
    from starbench.eval.cli import main

    p = tmp_path / "x.jpg"
    p.write_bytes(b"")
    assert main(["solve", str(p)]) == 2
    assert "IMAGE must end in one of" in capsys.readouterr().err
    assert main(["solve", str(tmp_path / "missing.fits")]) == 1  # a file problem: exit 1


def test_parse_fov_range():
    from starbench.eval.cli._identify import parse_fov_range

    assert parse_fov_range("10..30") == (10.0, 30.0)
    assert parse_fov_range("16") == (16.0, 16.0)
    for bad in ("30..10", "a..b", "0..5"):
        with pytest.raises(ValueError, match="--fov-deg"):
            parse_fov_range(bad)


def test_perturb_detections_fractions():
    from starbench.eval._identify import perturb_detections
    from starbench.scenes import load_scene

    det = pd.DataFrame({"x_px": np.arange(100.0), "y_px": np.arange(100.0),
                        "x": np.arange(100.0), "y": np.arange(100.0),
                        "flux": np.linspace(1, 2, 100)})
    out = perturb_detections(det, load_scene("star1000"), false_fraction=0.5,
                             drop_fraction=0.5, rng=np.random.default_rng(0))
    kept = np.isin(out["x_px"], det["x_px"]).sum()
    assert 35 <= kept <= 65
    assert len(out) == pytest.approx(2 * kept, abs=1)


def test_binomial_tail_matches_scipy_stats():
    from scipy.stats import binom

    from starbench.processing.identification._star_id import binomial_sf

    for k, m, p in ((3, 10, 0.01), (10, 60, 0.002), (1, 5, 0.3), (6, 5, 0.1), (0, 5, 0.1),
                    (40, 56, 0.004), (56, 56, 0.01), (2, 300, 0.5), (5, 5, 0.0), (3, 5, 1.0)):
        assert binomial_sf(k, m, p) == pytest.approx(binom.sf(k - 1, m, p), rel=1e-9,
                                                      abs=1e-300)


def test_table3_reports_identification():
    from starbench.eval.paper._table3 import table3

    res = table3(omega_deg_s=5.0, axis="z", seed=0)
    for key in ("identification_blurred", "identification_restored"):
        m = res["summary"][key]
        assert m["id_status"] in ("correct", "wrong", "none")
        assert m["id_status"] == "correct" and m["n_identified"] >= 20


def test_identify_a_dataset(tmp_path, capsys):
    """Datasets: `eval identify --dataset DIR` scores every frame and writes its table; the
    frames are the ones `eval identify` draws itself (same attitude recipe and noise seed)."""
    import json

    from starbench.eval._identify import identify_eval
    from starbench.eval.cli import main

    ds = tmp_path / "ds"
    assert main(["dataset", "generate", "--frames", "2", "--attitudes", "random", "--out",
                 str(ds), "--json"]) == 0
    capsys.readouterr()
    assert main(["eval", "identify", "--dataset", str(ds), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["frames"] == 2 and out["correct_rate"] == 1.0
    table = pd.read_parquet(ds / "identify.parquet")
    _, direct = identify_eval(frames=2, progress=False)
    np.testing.assert_allclose(table["attitude_err_arcsec"], direct["attitude_err_arcsec"],
                               rtol=1e-9)


#: the refit of a saturated star with its clipped pixels dropped: within this many of its
#: static bound (2-D error over the per-axis bound; measured 0.93 on frame 21, 1.85 on frame
#: 36, against 2.6 and 3.7 with them taken as measured) and below this fraction of the error
#: with them taken as measured (measured 0.36 and 0.49)
SATURATED_REFIT_BOUNDS = 2.5
SATURATED_REFIT_GAIN = 0.6


@pytest.mark.parametrize("frame_index", [21])
def test_refit_drops_a_saturated_stars_clipped_pixels(frame_index):
    """Static frame 21 of ``eval identify --attitudes random`` holds a V = 1.09 star whose
    core the ADC clips (32 px; frame 36's V = 1.22 star behaves alike). The master dark
    leaves those pixels ~15 DN below the clip level in the calibrated frame, where the refit
    took them as measured;
    with the raw frame (``raw``) they are dropped and the star's refit error shrinks, near
    its bound (``bound_px``: the Fisher information of the pixel-integrated Gaussian)."""
    from starbench.catalog import star_index_for
    from starbench.eval._frame import make_frame
    from starbench.eval._identify import (
        _refit,
        _sigma_px,
        bound_px,
        calibrated_frame,
        db_for_scene,
        id_options,
        random_pointing,
    )
    from starbench.processing import identify, process
    from starbench.scenes import load_scene
    from starbench.sim import calibration_for, field_stars, render

    base = load_scene("star1000").replace(omega_deg_s=0.0, axis="z")
    ra, dec, roll = random_pointing(0, frame_index)
    sc = base.replace(ra_deg=ra, dec_deg=dec, roll_deg=roll)
    frame = render(sc, field_stars(sc, index=star_index_for(None)), seed=0)
    draw = make_frame(sc, (0, frame_index, 0), frame=frame)
    res = process(draw.noisy_dn, sc.camera, sc.rate, method="none", noise=calibration_for(sc))
    det = res.detections.reset_index(drop=True)
    s = sc.sensor
    dbs = db_for_scene(sc)
    idn = identify(det[["x_px", "y_px"]].to_numpy(float), det["flux"].to_numpy(float), dbs,
                   width_px=s.width_px, height_px=s.height_px,
                   focal_length_px=s.focal_length_px,
                   sigma_px=_sigma_px(det, sc, res.method, True), **id_options(res.method))
    assert idn.status == "solved"
    lab = frame.labels
    k = int(np.argmin(lab["v_mag"].to_numpy()))
    truth = lab.loc[k, ["x_start_px", "y_start_px"]].to_numpy(float)
    raw = np.asarray(draw.noisy_dn)
    assert (raw >= s.adc_max_dn - 0.5).sum() > 20
    cal = calibrated_frame(raw, sc)
    err = {}
    for name, r in (("raw", raw), ("old", None)):
        _, xy = _refit(cal, sc, det, idn, dbs, raw=r)
        err[name] = float(np.min(np.hypot(*(xy - truth).T)))
    bound = float(bound_px(np.array([lab.loc[k, "electrons"] / sc.gain_e_per_dn]),
                           truth[:1], truth[1:], sc)[0])
    assert err["raw"] < SATURATED_REFIT_BOUNDS * bound, (err, bound)
    assert err["raw"] < SATURATED_REFIT_GAIN * err["old"], err
