"""Shared fixtures: an isolated cache dir and the embedded catalogue parsed once."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def _isolated_cache(tmp_path_factory):
    """Keep the parsed-catalogue cache and user dirs inside the test session."""
    root = tmp_path_factory.mktemp("starbench-cache")
    old = {k: os.environ.get(k) for k in ("STARBENCH_CACHE_DIR", "STARBENCH_CATALOG")}
    os.environ["STARBENCH_CACHE_DIR"] = str(root)
    os.environ.pop("STARBENCH_CATALOG", None)
    yield root
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="session")
def tycho2():
    from starbench.catalog import embedded_dir, load_tycho2

    return load_tycho2(embedded_dir())


@pytest.fixture(scope="session")
def star_index(tycho2):
    from starbench.catalog import StarIndex

    return StarIndex(tycho2)


@pytest.fixture(scope="session")
def small_catalog(tmp_path_factory):
    """A folder with the embedded catalogue's first 2,000 main and 200 supplement records:
    for tests of the loader and its cache that need not parse 100k records."""
    import gzip

    from starbench.catalog import embedded_dir

    root = tmp_path_factory.mktemp("small-catalog")
    for name, n in (("tyc2_vt_lt_9.0.dat.gz", 2000), ("suppl_1.dat.gz", 200)):
        with gzip.open(embedded_dir() / name, "rt") as fh:
            lines = [next(fh) for _ in range(n)]
        (root / name[:-3]).write_text("".join(lines))
    return root


@pytest.fixture
def small_scene(tmp_path):
    """A 320 x 320 px crop of the default sensor (V < 8) as a scene TOML path: quick sweeps."""
    from starbench.scenes import load_scene, scene_to_toml

    p = tmp_path / "small.toml"
    p.write_text(scene_to_toml(load_scene("star1000", width_px=320, height_px=320,
                                          mag_limit=8.0)))
    return str(p)
