"""A bounded least-recently-used cache with lru_cache's interface, for the processing caches
that are not functions (processing/_cachectl.py lists them all)."""

from __future__ import annotations

from collections import OrderedDict

__all__ = ["BoundedCache"]


class BoundedCache:
    """A least-recently-used dict of at most ``maxsize`` entries, with the ``cache_info`` /
    ``cache_clear`` of :func:`functools.lru_cache`.

    Parameters
    ----------
    maxsize : int
        The most entries kept; the least recently used one is dropped past it.
    """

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
