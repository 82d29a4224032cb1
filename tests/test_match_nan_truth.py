"""A truth star without a position at the scored instant (a lens scene's track past the end
of its distortion table) is never matched, and the others match as without it."""

import numpy as np

from starbench.eval import match_stars


def test_truth_without_position_is_lost_and_the_rest_match_as_without_it():
    truth = np.array([[10.0, 10.0], [np.nan, np.nan], [50.0, 20.0]])
    det = np.array([[50.4, 20.1], [10.2, 9.9], [80.0, 80.0]])
    m = match_stars(truth, det, radius_px=2.0)
    ref = match_stars(truth[[0, 2]], det, radius_px=2.0)
    assert m.table["found"].tolist() == [True, False, True]
    assert m.table["detected_index"].tolist() == [1, -1, 0]
    assert (m.n_found, m.n_lost, m.n_false) == (2, 1, 1)
    assert m.rms_px == ref.rms_px
    # with trail boxes (per-star half-length and direction), the same
    along = np.array([5.0, 5.0, 5.0])
    u = np.array([[0.0, 1.0]] * 3)
    mt = match_stars(truth, det, radius_px=2.0, along_px=along, direction=u)
    assert mt.table["detected_index"].tolist() == [1, -1, 0]


def test_blend_flags_skip_stars_without_a_position():
    """The scorer's blend flags (the fainter member, either member) treat a star without a
    position as blended with none, and flag the others as they would without it (a lens
    scene's corner track made ``eval limit --scene star1000_lens`` fail here)."""
    from starbench.eval import _score as sc

    xy = np.array([[10.0, 10.0], [np.nan, np.nan], [10.5, 10.0], [40.0, 40.0]])
    e = np.array([100.0, 500.0, 50.0, 10.0])
    keep = [0, 2, 3]
    both = sc._in_blend(xy)
    faint = sc._blended(xy, e)
    assert both.tolist() == [True, False, True, False]
    assert faint.tolist() == [False, False, True, False]
    assert both[keep].tolist() == sc._in_blend(xy[keep]).tolist()
    assert faint[keep].tolist() == sc._blended(xy[keep], e[keep]).tolist()
