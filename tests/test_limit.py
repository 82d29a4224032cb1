"""``starbench eval limit``: the JSON object, input errors, and numbers that can fail.

The numbers are checked against what the frames allow on their own terms: at omega = 0 the
plain detector ('none') identifies every frame and finds most oracle-detectable stars; the
ratios to the per-star bound are finite and positive; a hand-made error of known size along
and across a known trail direction gives the ratio it must.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from starbench.eval.cli._main import main

#: the keys every point carries (issue 27, deliverable 5)
POINT_KEYS = {"omega_deg_s", "axis", "method", "frames", "found_over_oracle", "found_over_ideal",
              "false_on_defect_per_frame",
              "false_per_frame", "centroid_rms_over_crlb_along",
              "centroid_rms_over_crlb_across", "attitude_rms_over_crlb", "id_correct",
              "id_wrong", "median_ms"}
#: static frames, plain detection: 0.74 of the oracle-detectable stars found on frame 0 (the
#: sky 2 mag deeper than the database holds oracle-detectable stars below the detector's 5
#: sigma threshold); 0.6 leaves room for the second frame and fails if detection is lost
STATIC_FOUND_OVER_ORACLE_MIN = 0.6
#: a hand-made error's ratio to its bound: exact up to the trail direction's finite
#: difference (1 ms of a 5 deg/s track)
RATIO_ATOL = 1e-6

TINY = ["eval", "limit", "--omega", "0", "--axis", "x", "--frames", "2", "--methods",
        "none,trail_matched", "--json"]


@pytest.fixture(scope="module")
def tiny_run():
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(TINY)
    return rc, out.getvalue(), err.getvalue()


def test_json_shape(tiny_run):
    rc, out, _ = tiny_run
    assert rc == 0
    lines = out.strip().splitlines()
    assert len(lines) == 1  # one object, nothing else on stdout
    obj = json.loads(lines[0])
    assert set(obj) == {"points"}
    pts = obj["points"]
    assert [(p["omega_deg_s"], p["axis"], p["method"]) for p in pts] == [
        (0.0, "x", "none"), (0.0, "x", "trail_matched")]
    for p in pts:
        assert POINT_KEYS <= set(p)
        assert p["frames"] == 2
        assert 0.0 <= p["id_correct"] + p["id_wrong"] <= 1.0
        assert p["median_ms"] > 0


def test_static_numbers(tiny_run):
    pts = json.loads(tiny_run[1])["points"]
    p = next(q for q in pts if q["method"] == "none")
    assert p["id_correct"] == 1.0 and p["id_wrong"] == 0.0
    assert p["found_over_oracle"] >= STATIC_FOUND_OVER_ORACLE_MIN
    for q in pts:
        for k in ("centroid_rms_over_crlb_along", "centroid_rms_over_crlb_across",
                  "attitude_rms_over_crlb"):
            assert q[k] is not None and math.isfinite(q[k]) and q[k] > 0, (q, k)


def test_trailed_point():
    """The pure function on one trailed frame: one point per method, ratios finite and
    positive, the matched-filter detector scored at mid-exposure."""
    from starbench.eval._limit import limit_points
    from starbench.scenes import load_scene

    (p,) = limit_points(load_scene("star1000"), omega_deg_s=[5.0], axes=["x"], frames=1,
                        methods=["trail_matched"], progress=False)
    assert (p["omega_deg_s"], p["axis"], p["method"], p["frames"]) == (5.0, "x",
                                                                        "trail_matched", 1)
    assert p["truth_anchor"] == "mid"
    assert p["found_over_oracle"] > 0 and p["n_centroid"] > 0
    for k in ("centroid_rms_over_crlb_along", "centroid_rms_over_crlb_across"):
        assert math.isfinite(p[k]) and p[k] > 0


def test_options_checked_before_work():
    from starbench.eval._limit import check_limit_options

    assert check_limit_options(omega_deg_s=["0", 60], axes=["z"], frames=3,
                               methods=["wiener"]) == ([0.0, 60.0], ["z"], 3, ["wiener"])
    with pytest.raises(ValueError, match="frames must be a whole number within 1 .. 10000"):
        check_limit_options(omega_deg_s=[1], axes=["x"], frames=2.5, methods=["none"])


@pytest.mark.parametrize(("args", "word"), [
    (["--omega", "0,70"], "--omega must be finite within 0 <= omega <= 60 deg/s, got 70"),
    (["--omega", "nan"], "--omega must be finite"),
    (["--omega", "-1"], "got -1"),
    (["--omega", "a"], "--omega must be a comma-separated list of rates in deg/s"),
    (["--omega", ",".join(["1"] * 101)], "--omega must hold 1 .. 100 rates (deg/s), got 101"),
    (["--axis", "x,w"], "--axis must be one or more of x, y, z"),
    (["--frames", "0"], "--frames must be a whole number within 1 .. 10000"),
    (["--frames", "10001"], "--frames must be a whole number within 1 .. 10000"),
    (["--methods", "trail_fit,bogus"], "--methods must be from: adaptthr, auto"),
    (["--methods", "none,bogus"], "--methods must be from: adaptthr, auto"),
])
def test_input_errors(args, word, capsys):
    assert main(["eval", "limit", "--json", *args]) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    assert word in cap.err


def test_ratio_of_known_error():
    """A star at the principal point turning about x trails along y: an error of 1 px in y
    and 0.1 px in x over bounds of 0.5 px along and 0.1 px across is 2 along, 1 across."""
    from starbench.eval._limit import centroid_ratios
    from starbench.scenes import load_scene

    scene = load_scene("star1000").replace(omega_deg_s=5.0, axis="x")
    s = scene.sensor
    cx, cy = (s.width_px - 1) / 2.0, (s.height_px - 1) / 2.0
    labels = pd.DataFrame({"x_mid_px": [cx], "y_mid_px": [cy], "in_frame_fraction": [1.0],
                           "crlb_along_px": [0.5], "crlb_across_px": [0.1],
                           "oracle_snr": [30.0]})
    stars = pd.DataFrame({"found": [True], "x_px": [cx + 0.1], "y_px": [cy + 1.0],
                          "truth_x_px": [cx], "truth_y_px": [cy]})
    r = centroid_ratios(scene, labels, stars, "mid")
    np.testing.assert_allclose(np.abs(r["along"]), [2.0], rtol=0, atol=RATIO_ATOL)
    np.testing.assert_allclose(np.abs(r["across"]), [1.0], rtol=0, atol=RATIO_ATOL)


def test_blend_members_left_out_of_the_headline_ratio():
    """Two stars 1 px apart (one source to the scorer) and one alone: the pair's members are
    marked ``blend`` by centroid_ratios (from the scorer's ``in_blend``) and counted only in
    the ``..._blend`` keys, so a pair whose one detection sits between its stars (10 bounds
    off each) does not enter ``centroid_rms_over_crlb_along`` (2.0 from the lone star)."""
    from starbench.eval._limit import _point, centroid_ratios
    from starbench.scenes import load_scene

    scene = load_scene("star1000").replace(omega_deg_s=5.0, axis="x")
    s = scene.sensor
    cx, cy = (s.width_px - 1) / 2.0, (s.height_px - 1) / 2.0
    x = np.array([cx, cx + 1.0, cx + 100.0])
    labels = pd.DataFrame({"x_mid_px": x, "y_mid_px": [cy] * 3, "in_frame_fraction": [1.0] * 3,
                           "crlb_along_px": [0.05] * 3, "crlb_across_px": [0.05] * 3,
                           "oracle_snr": [30.0] * 3})
    in_blend = np.array([True, True, False])
    stars = pd.DataFrame({"found": [True] * 3, "x_px": [cx + 0.5, cx + 0.5, cx + 100.0],
                          "y_px": [cy, cy, cy + 0.1], "truth_x_px": x,
                          "truth_y_px": [cy] * 3, "in_blend": in_blend})
    r = centroid_ratios(scene, labels, stars, "mid")
    np.testing.assert_array_equal(r["blend"], in_blend)
    rows = [{"status": "correct", "oracle_detectable": 2, "found_oracle": 2, "false": 0,
             "ms": 1.0, **{k: 1.0 for k in ("attitude_err_arcsec", "crlb_total_arcsec",
                                             "attitude_cross_arcsec", "crlb_cross_arcsec",
                                             "attitude_roll_arcsec", "crlb_roll_arcsec")}}]
    p = _point(rows, [r])
    assert p["n_centroid"] == 1 and p["n_centroid_blend"] == 2
    assert abs(p["centroid_rms_over_crlb_along"] - 2.0) < RATIO_ATOL
    assert abs(p["centroid_rms_over_crlb_across_blend"] - 10.0) < RATIO_ATOL


def test_trail_fit_point_beats_the_detector():
    """One frame at 10 deg/s about x, trail_fit and trail_matched: the fit's point carries
    every key, its frame is identified, and its across-trail centroids and attitude are
    nearer their bounds than the detector's it started from (measured on this frame:
    across 0.97 vs 1.27 x the bound; attitude 1.6 vs 7.8 x over two frames)."""
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        rc = main(["eval", "limit", "--omega", "10", "--axis", "x", "--frames", "1",
                   "--methods", "trail_fit,trail_matched", "--json"])
    assert rc == 0
    fit, det = json.loads(out.getvalue())["points"]
    assert (fit["method"], det["method"]) == ("trail_fit", "trail_matched")
    assert POINT_KEYS <= set(fit)
    assert fit["truth_anchor"] == "mid"
    assert fit["id_correct"] == 1.0 and fit["id_wrong"] == 0.0
    assert 0 < fit["centroid_rms_over_crlb_across"] < det["centroid_rms_over_crlb_across"]
    assert 0 < fit["attitude_rms_over_crlb"] < det["attitude_rms_over_crlb"] or (
        det["id_correct"] == 0.0)
    # the fit starts from the detector's detections and drops only second detections
    assert fit["false_per_frame"] <= det["false_per_frame"]
