"""The one scorer (eval/_score.py) and the one frame recipe (eval/_frame.py), checked against
numbers computed here by other means: shifts in -> errors out, scikit-image's PSNR, numpy's
generator drawn by hand."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from starbench.eval import FrameDraw, clean_dn, make_frame, noise_rng, score
from starbench.scenes import load_scene
from starbench.sim import apply_noise, render


@pytest.fixture(scope="module")
def scene_frame():
    sc = load_scene("star1000", omega_deg_s=5.0, axis="x", mode="none")
    return sc, render(sc)


def _result(det_xy, anchor, image, method="none", readout="global"):
    det = pd.DataFrame(np.asarray(det_xy, float).reshape(-1, 2), columns=["x_px", "y_px"])
    return SimpleNamespace(truth_anchor=anchor, detections=det, image=image, method=method,
                           info={"readout": readout})


def _scored(frame):
    """The scorer's stars: the database's (the sky is rendered fainter) wholly in the frame."""
    lab = frame.labels
    return (lab["in_frame_fraction"].to_numpy() >= 0.999) & lab["in_database"].to_numpy()


@pytest.mark.parametrize("anchor", ["start", "mid"])
def test_a_shift_in_is_the_error_out_at_both_instants(scene_frame, anchor):
    sc, frame = scene_frame
    lab = frame.labels
    shift = np.array([0.3, -0.2])
    det = lab[[f"x_{anchor}_px", f"y_{anchor}_px"]].to_numpy() + shift
    m = score(_result(det, anchor, np.zeros_like(frame.clean_e)), frame, sc).metrics
    assert m["truth_anchor"] == anchor and m["lost"] == 0 and m["false"] == 0
    # (the field holds a 0.1 px double star, TYC 1423-1349-1/2, whose two detections the
    # one-to-one matching may swap: hence the RMS tolerance)
    assert m[f"err_{anchor}_mean_px"] == pytest.approx(0.5, abs=2e-3)
    assert m[f"err_{anchor}_median_px"] == pytest.approx(np.hypot(0.3, 0.2), abs=1e-4)
    assert m[f"err_{anchor}_rms_px"] == pytest.approx(np.hypot(0.3, 0.2), abs=2e-3)
    assert m[f"err_{anchor}_over_1px"] == 0.0
    assert m["centroid_err_px"] == m[f"err_{anchor}_mean_px"]
    # the other instant: the truth moved by the start -> mid half trail, computed here
    other = "mid" if anchor == "start" else "start"
    ok = _scored(frame)
    d = (det - lab[[f"x_{other}_px", f"y_{other}_px"]].to_numpy())[ok]
    assert m[f"err_{other}_mean_px"] == pytest.approx(np.abs(d).sum(axis=1).mean(), rel=1e-6)
    assert m[f"err_{other}_p95_px"] == pytest.approx(np.percentile(np.hypot(*d.T), 95),
                                                     rel=1e-6)
    # 5 deg/s about x over 0.2 s: the half trail is ~32 px, so nothing is within 1 px of it
    assert m[f"err_{other}_over_1px"] == 1.0


def test_lost_stars_count_beyond_one_pixel(scene_frame):
    sc, frame = scene_frame
    lab = frame.labels
    ok = np.flatnonzero(_scored(frame))
    keep = ok[::2]  # every other scored star detected, exactly
    det = lab[["x_mid_px", "y_mid_px"]].to_numpy()[keep]
    m = score(_result(det, "mid", np.zeros_like(frame.clean_e)), frame, sc).metrics
    assert m["n_truth"] == ok.size and m["found"] == keep.size
    assert m["lost"] == ok.size - keep.size
    assert m["err_mid_over_1px"] == pytest.approx((ok.size - keep.size) / ok.size)
    # the found ones are exact (the mean alone hides the lost), but for the 0.1 px double
    # TYC 1423-1349-1/2: a detection on a blend goes to its brighter star (BLEND_RADIUS_PX)
    assert m["err_mid_mean_px"] < 0.3 / keep.size


def test_psnr_has_one_reference_for_every_method(scene_frame):
    from skimage.metrics import peak_signal_noise_ratio

    sc, frame = scene_frame
    ref = clean_dn(frame.clean_e, sc)
    img = ref + np.random.default_rng(1).normal(0, 5.0, ref.shape).astype(np.float32)
    static = clean_dn(render(sc.replace(omega_deg_s=0.0)).clean_e, sc)
    adc = float(sc.sensor.adc_max_dn)
    want = peak_signal_noise_ratio(ref, np.clip(img, 0, adc), data_range=adc)
    want_static = peak_signal_noise_ratio(static, np.clip(img, 0, adc), data_range=adc)
    for anchor, method in (("mid", "adaptthr"), ("start", "wiener")):
        m = score(_result(np.zeros((0, 2)), anchor, img, method=method), frame, sc,
                  static_dn=static).metrics
        assert m["psnr_db"] == pytest.approx(want, abs=1e-3)
        assert m["psnr_static_db"] == pytest.approx(want_static, abs=1e-3)
    assert np.isnan(score(_result(np.zeros((0, 2)), "mid", img), frame, sc)
                    .metrics["psnr_static_db"])


def test_score_refuses_an_unknown_anchor_and_radius(scene_frame):
    sc, frame = scene_frame
    with pytest.raises(ValueError, match="truth_anchor must be one of"):
        score(_result(np.zeros((0, 2)), "centroid", frame.clean_e), frame, sc)
    with pytest.raises(ValueError, match="radius_px must be a finite number > 0 px"):
        score(_result(np.zeros((0, 2)), "mid", frame.clean_e), frame, sc, radius_px=float("nan"))


def test_make_frame_is_the_seed_rule():
    sc = load_scene("star1000", width_px=128, height_px=128, mag_limit=9.0)
    a = make_frame(sc, (3, 1, 4))
    assert isinstance(a, FrameDraw) and a.labels is a.frame.labels
    # by hand: numpy's generator from SeedSequence([3, 1, 4]) and the noise model
    rng = np.random.default_rng(np.random.SeedSequence([3, 1, 4]))
    np.testing.assert_array_equal(a.noisy_dn, apply_noise(a.clean_e, sc, rng))
    np.testing.assert_array_equal(make_frame(sc, (3, 1, 4), frame=a.frame).noisy_dn, a.noisy_dn)
    assert not np.array_equal(make_frame(sc, (3, 1, 5), frame=a.frame).noisy_dn, a.noisy_dn)
    # an int seed is numpy's default_rng(int): frames made before the recipe are unchanged
    np.testing.assert_array_equal(make_frame(sc, 7, frame=a.frame).noisy_dn,
                                  apply_noise(a.clean_e, sc, np.random.default_rng(7)))
    assert noise_rng(5).random() == np.random.default_rng(5).random()
    for bad in (-1, 1.5, "3", (), (1, -2), True):
        with pytest.raises(ValueError, match="seed must be an int >= 0"):
            make_frame(sc, bad, frame=a.frame)


def test_found_over_oracle_and_false_per_frame():
    """The scorer's physical-limit terms: detections exactly at every oracle-detectable star
    (labels' ``oracle_detectable``, computed by the scorer) give found / oracle = 1, one
    more far from every star is one false detection; the database's stars alone are scored
    (n_truth) and the fainter ones counted apart."""
    sc = load_scene("star1000", omega_deg_s=10.0, axis="z")
    frame = render(sc)
    lab = frame.labels
    m0 = score(_result(np.zeros((0, 2)), "mid", np.zeros_like(frame.clean_e)), frame, sc)
    odet = lab["oracle_detectable"].to_numpy(bool) & (lab["in_frame_fraction"] >= 0.999)
    # a star within BLEND_RADIUS_PX of a brighter one is one source with it, counted apart
    assert m0["oracle_detectable"] + m0["oracle_blended"] == odet.sum()
    assert m0["oracle_detectable"] > 40 and m0["found_over_oracle"] == 0.0
    assert m0["n_truth"] == _scored(frame).sum() and m0["n_fainter"] > m0["n_truth"]
    det = np.vstack([lab[["x_mid_px", "y_mid_px"]].to_numpy()[odet], [[3.0, 1000.0]]])
    m = score(_result(det, "mid", np.zeros_like(frame.clean_e)), frame, sc).metrics
    # an unresolved double (two catalogue stars within the matching radius) may give its
    # one detection to the component that is not detectable
    from scipy.spatial import cKDTree

    xy = lab[["x_mid_px", "y_mid_px"]].to_numpy()
    pairs = cKDTree(xy).query_ball_point(xy[odet], 3.0)
    doubles = sum(len(p) > 1 for p in pairs)
    assert m["found_oracle"] >= odet.sum() - doubles and m["false_per_frame"] == 1.0


def test_blended_stars_are_the_brighter_ones_source():
    """``oracle_blended``: oracle-detectable stars with a brighter rendered star within
    BLEND_RADIUS_PX at mid-exposure, counted by brute force over every pair here."""
    from starbench.eval import BLEND_RADIUS_PX

    sc = load_scene("star1000", omega_deg_s=10.0, axis="x")
    frame = render(sc)
    lab = frame.labels
    m = score(_result(np.zeros((0, 2)), "mid", np.zeros_like(frame.clean_e)), frame, sc)
    xy = lab[["x_mid_px", "y_mid_px"]].to_numpy()
    e = lab["electrons"].to_numpy()
    odet = lab["oracle_detectable"].to_numpy(bool) & (lab["in_frame_fraction"] >= 0.999)
    d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
    brighter = (e[None, :] > e[:, None]) | ((e[None, :] == e[:, None])
                                            & (np.arange(len(e))[None, :]
                                               < np.arange(len(e))[:, None]))
    blended = np.any((d <= BLEND_RADIUS_PX) & brighter & ~np.eye(len(e), dtype=bool), axis=1)
    assert m["oracle_blended"] == int((odet & blended).sum())
    assert m["oracle_detectable"] == int((odet & ~blended).sum())
    # the per-star table carries both: the fainter member, and either member of a pair
    np.testing.assert_array_equal(m.stars["blended"].to_numpy(bool), blended)
    near = np.any((d <= BLEND_RADIUS_PX) & ~np.eye(len(e), dtype=bool), axis=1)
    np.testing.assert_array_equal(m.stars["in_blend"].to_numpy(bool), near)
    assert near.sum() > blended.sum() > 0


def test_a_detection_along_a_trail_is_its_star_once(scene_frame):
    """The matching box follows the trail (5 deg/s about x: trails ~64 px along y): a
    detection 20 px along a trail from its mid point finds the star (error 20 px), a second
    on the same trail is false, one 4 px across it (beyond the 3 px radius) is lost + false."""
    from starbench.eval import TRAIL_GATE_FRACTION

    sc, frame = scene_frame
    lab = frame.labels
    ok = _scored(frame)
    length = lab["trail_length_px"].to_numpy()
    assert np.all(TRAIL_GATE_FRACTION * length[ok] > 25.0)
    xy = lab[["x_mid_px", "y_mid_px"]].to_numpy()
    # the most isolated scored star: no other within the box's reach (32 px along)
    d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
    np.fill_diagonal(d, np.inf)
    k = int(np.argmax(np.where(ok, d.min(axis=1), -1.0)))
    assert d[k].min() > 0.5 * length.max() + 3.0 + 20.0
    others = np.delete(np.arange(len(lab)), k)
    base = xy[others]
    # the trail's direction here: along the track from start to end (about x: along y)
    u = (lab[["x_end_px", "y_end_px"]].to_numpy()[k] - lab[["x_start_px", "y_start_px"]]
         .to_numpy()[k])
    u /= np.hypot(*u)
    img = np.zeros_like(frame.clean_e)
    m1 = score(_result(np.vstack([base, xy[k] + 20.0 * u]), "mid", img), frame, sc).metrics
    m2 = score(_result(np.vstack([base, xy[k] + 20.0 * u, xy[k] - 10.0 * u]), "mid", img),
               frame, sc).metrics
    across = np.array([-u[1], u[0]])
    m3 = score(_result(np.vstack([base, xy[k] + 4.0 * across]), "mid", img), frame, sc).metrics
    assert m1["lost"] == 0 and m1["false"] == 0
    assert m1["err_mid_over_1px"] == pytest.approx(1.0 / ok.sum())
    assert m2["lost"] == 0 and m2["false"] == 1
    assert m3["lost"] == 1 and m3["false"] == 1
