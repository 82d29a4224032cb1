"""``cache_info()`` and ``clear_caches()``: every cache of the processing stage
(processing/_caches.py), after importing the modules that own them."""

from __future__ import annotations

from . import _calibrate, _deconvolve, _filters, _identify, _windows  # noqa: F401 (registrations)
from ._caches import registered

__all__ = ["cache_info", "clear_caches"]


def cache_info() -> dict:
    """{name: {"size": entries held, "maxsize": bound}} of every processing cache."""
    out = {}
    for name, cache in sorted(registered().items()):
        info = cache.cache_info()
        if isinstance(info, dict):
            out[name] = info
        else:  # functools.lru_cache's CacheInfo
            out[name] = {"size": info.currsize, "maxsize": info.maxsize}
    return out


def clear_caches() -> None:
    """Empty every processing cache (results are unchanged; the next calls rebuild them)."""
    for cache in registered().values():
        cache.cache_clear()
