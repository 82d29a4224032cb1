"""The method registries of processing: one lookup rule for every method choice (the error
names the parameter, the allowed values and the value) and every registered name runs."""

import numpy as np
import pandas as pd
import pytest

from starbench.processing import (
    CENTROID_METHODS,
    DENOISE_METHODS,
    PROCESS_METHODS,
    centroid,
    detect,
)
from starbench.processing._registry import Method, Registry
from starbench.scenes import PSFGrid


def _twice(x, *, k=2):
    return k * x


def test_a_method_reads_its_options_from_the_signature():
    m = Method.of("twice", _twice)
    assert dict(m.options) == {"k": 2}
    assert m.pick({"k": 3, "other": 1}) == {"k": 3}
    assert m.func(4, **m.pick({"k": 3})) == 12


def test_the_registry_refuses_an_unknown_name_and_a_repeated_one():
    reg = Registry("kind", [Method.of("b", _twice), Method.of("a", _twice, family="f")])
    assert reg.names == ("b", "a") and reg.family("f") == ("a",) and len(reg) == 2
    with pytest.raises(ValueError, match=r"^kind only takes values from: \['a', 'b'\], got 'c'$"):
        reg.lookup("c")
    with pytest.raises(ValueError, match=r"got \['a'\]"):
        reg.lookup(["a"])  # unhashable: the same message, not a TypeError
    with pytest.raises(ValueError, match="registered twice"):
        Registry("kind", [Method.of("a", _twice), Method.of("a", _twice)])


def test_process_lists_its_branches_in_order():
    assert PROCESS_METHODS == ("none", *DENOISE_METHODS, "richardson_lucy", "wiener",
                               "trail_matched", "trail_fit", "auto")


def test_every_centroid_method_finds_an_isolated_star():
    """Each registered estimator puts a symmetric Gaussian star (sigma 1.2 px at
    (20.3, 17.6)) within 0.05 px of its true centre; an unknown name is refused."""
    yy, xx = np.mgrid[:40, :40]
    img = 10 + 500 * np.exp(-((xx - 20.3) ** 2 + (yy - 17.6) ** 2) / (2 * 1.2 ** 2))
    img = img + np.random.default_rng(0).normal(0, 0.5, img.shape)
    det = detect(img, threshold_sigma=5)
    assert len(det) == 1
    methods = list(CENTROID_METHODS)
    try:
        import sep  # noqa: F401
    except ImportError:
        methods.remove("sep")
    for method in methods:
        c = centroid(img, det, method, psf_sigma_px=1.2, psf=PSFGrid.gaussian(1.2))
        assert isinstance(c, pd.DataFrame)
        assert abs(c["x"].iloc[0] - 20.3) < 0.05 and abs(c["y"].iloc[0] - 17.6) < 0.05, method
    with pytest.raises(ValueError, match=r"method only takes values from: \['cog', "
                                         r"'cog_threshold', 'gauss', 'psf_fit', 'sep'\], "
                                         r"got 'median'"):
        centroid(img, det, "median")
