"""The processing stage's caches, each registered by name so that a caller can see and clear
them (:func:`starbench.processing.cache_info`, :func:`starbench.processing.clear_caches`).

They hold pure functions of their keys (PSF transfer functions, Wiener filters, filter taps,
master darks, index combinations), so a hit returns what a recomputation would; they exist for
speed, bounded in size, and clearing them changes no result.
"""

from __future__ import annotations

from collections import OrderedDict

__all__ = ["BoundedCache", "register", "registered"]

_CACHES: dict[str, object] = {}


class BoundedCache:
    """A least-recently-used dict of at most ``maxsize`` entries, with the ``cache_info`` /
    ``cache_clear`` of :func:`functools.lru_cache`."""

    def __init__(self, maxsize: int):
        self.maxsize = int(maxsize)
        self._data: OrderedDict = OrderedDict()

    def get(self, key, build):
        """The value under ``key``, built by ``build()`` (and kept) on a miss."""
        if key in self._data:
            self._data.move_to_end(key)
            return self._data[key]
        value = build()
        self._data[key] = value
        if len(self._data) > self.maxsize:
            self._data.popitem(last=False)
        return value

    def cache_info(self) -> dict:
        return {"size": len(self._data), "maxsize": self.maxsize}

    def cache_clear(self) -> None:
        self._data.clear()


def register(name: str, cache):
    """Register ``cache`` (a :class:`BoundedCache` or an ``lru_cache`` function) as ``name``;
    returns it, so it can wrap a definition."""
    _CACHES[name] = cache
    return cache


def registered() -> dict:
    """{name: cache} of every cache registered so far."""
    return dict(_CACHES)
