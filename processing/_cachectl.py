"""``cache_info()`` and ``clear_caches()``: every cache of the processing stage, by name.

They hold pure functions of their keys (PSF transfer functions, Wiener filters, filter taps,
master darks, index combinations), so a hit returns what a recomputation would; they exist for
speed, bounded in size, and clearing them changes no result.
"""

from __future__ import annotations

from starbench.sim import master_dark_cached

from ._filters import gauss_taps
from ._process import HOT_EXCESS_CACHE
from .detection._trail_detect import PLAN_CACHE, TEMPLATE_CACHE
from .identification._star_id import index_combos
from .restoration._deconvolve import OTF_CACHE, WIENER_FILTER_CACHE, low_band, tukey_ramp
from .restoration._windowed import gauss_power

__all__ = ["CACHES", "cache_info", "clear_caches"]

#: name -> cache (a BoundedCache or an lru_cache function; both have cache_info/cache_clear)
CACHES = {
    "calibrate.master_dark": master_dark_cached,
    "deconvolve.low_band": low_band,
    "deconvolve.otf": OTF_CACHE,
    "deconvolve.ramp": tukey_ramp,
    "deconvolve.wiener_filter": WIENER_FILTER_CACHE,
    "filters.gauss_taps": gauss_taps,
    "identify.combos": index_combos,
    "process.hot_excess": HOT_EXCESS_CACHE,
    "trail_detect.plan": PLAN_CACHE,
    "trail_detect.template": TEMPLATE_CACHE,
    "windows.gauss_power": gauss_power,
}


def cache_info() -> dict:
    """The size and bound of every processing cache (kernels, OTFs, Wiener filters, taps,
    pattern combinations, master darks).

    Returns
    -------
    dict
        ``{name: {"size": entries held, "maxsize": bound}}``.
    """
    out = {}
    for name, cache in CACHES.items():
        info = cache.cache_info()
        if isinstance(info, dict):
            out[name] = info
        else:  # functools.lru_cache's CacheInfo
            out[name] = {"size": info.currsize, "maxsize": info.maxsize}
    return out


def clear_caches() -> None:
    """Empty every processing cache (results are unchanged; the next calls rebuild them)."""
    for cache in CACHES.values():
        cache.cache_clear()
