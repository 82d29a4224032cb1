"""Exact sampling of a discrete distribution with one 64-bit word per draw.

Walker's alias method (Vose's construction): each row's pmf becomes a table of K columns,
each holding a probability and an alias, so a draw is one column choice and one comparison,
no search. The dark-frame noise model (``_noise``) draws every dark pixel's DN this way from
its class's exact output pmf. The words come from numpy's SFC64 generator (Doty-Humphrey's
small fast counting generator) stepped in compiled code, the same words as
``numpy.random.SFC64.random_raw`` (tested), without a Python call per word.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["alias_draw", "build_alias", "pack_alias", "sample_dark", "sample_dark_sfc",
           "sfc64_state"]


@numba.njit(cache=True, nogil=True)
def build_alias(cdf):  # pragma: no cover
    """Walker/Vose alias tables of each row's pmf (exact O(1) sampling, no search).

    Parameters
    ----------
    cdf : numpy.ndarray
        Shape (classes, K): each class's cumulative distribution over the K DN values.

    Returns
    -------
    prob : numpy.ndarray
        Shape (classes, K), float64: the probability of keeping column j.
    alias : numpy.ndarray
        Shape (classes, K), int32: the column taken otherwise.
    """
    nq, k = cdf.shape
    prob = np.empty((nq, k))
    alias = np.empty((nq, k), dtype=np.int32)
    small = np.empty(k, dtype=np.int64)
    large = np.empty(k, dtype=np.int64)
    scaled = np.empty(k)
    for q in range(nq):
        prev = 0.0
        for d in range(k):
            scaled[d] = (cdf[q, d] - prev) * k
            prev = cdf[q, d]
        ns = 0
        nl = 0
        for d in range(k):
            if scaled[d] < 1.0:
                small[ns] = d
                ns += 1
            else:
                large[nl] = d
                nl += 1
        while ns > 0 and nl > 0:
            ns -= 1
            sm = small[ns]
            lg = large[nl - 1]
            prob[q, sm] = scaled[sm]
            alias[q, sm] = lg
            scaled[lg] = (scaled[lg] + scaled[sm]) - 1.0
            if scaled[lg] < 1.0:
                nl -= 1
                small[ns] = lg
                ns += 1
        for i in range(nl):
            prob[q, large[i]] = 1.0
            alias[q, large[i]] = large[i]
        for i in range(ns):
            prob[q, small[i]] = 1.0
            alias[q, small[i]] = small[i]
    return prob, alias


@numba.njit(inline="always")
def alias_draw(row, word, k):  # pragma: no cover
    """One DN from a class's packed alias row (:func:`pack_alias`) and one 64-bit word.

    u = the word's top 53 bits in (0, 1); column j = floor(u K) and the fraction f = u K - j
    decide j (f < prob[j]) or alias[j], both read from ``row[j] = alias[j] + prob[j]`` (one
    load). The largest word rounds to u K = K: the row's guard column.

    Parameters
    ----------
    row : numpy.ndarray
        Shape (K + 1,): one class's packed alias row.
    word : numpy.uint64
        A uniform 64-bit random word.
    k : int
        K, the number of DN values.

    Returns
    -------
    numpy.float32
        The drawn DN, in [0, K).
    """
    # the top 53 bits as a signed integer (the same value; the unsigned conversion is slower)
    x = (np.float64(np.int64(word >> np.uint64(11))) + 0.5) * (k / 9007199254740992.0)
    j = np.int64(x)
    v = row[j]
    a = np.int64(v)
    return np.float32(j if (x - j) < (v - a) else a)


@numba.njit(cache=True, nogil=True)
def sample_dark(dn, raw, order, starts, packed):  # pragma: no cover
    """Alias-method draw of each dark pixel's DN from its class's exact pmf, one word of
    ``raw`` each (:func:`alias_draw`). Pixels are visited class by class (``order`` sorts
    them by dark class, ``starts`` marks where each class begins) so each class's table
    stays cached.

    Parameters
    ----------
    dn : numpy.ndarray
        Per pixel, float32: the drawn DN is written at ``order[n]`` (in place).
    raw : numpy.ndarray
        uint64: one random word per entry of ``order``.
    order : numpy.ndarray
        Integer: pixel indices sorted by dark class.
    starts : numpy.ndarray
        Integer, classes + 1 entries: where each class begins in ``order``.
    packed : numpy.ndarray
        Shape (classes, K + 1): the packed alias rows (:func:`pack_alias`).
    """
    k = packed.shape[1] - 1  # the last column is a guard
    for q in range(starts.size - 1):
        row = packed[q]
        for n in range(starts[q], starts[q + 1]):
            dn[order[n]] = alias_draw(row, raw[n], k)


@numba.njit(inline="always")
def _rotl64(x, k):  # pragma: no cover
    return (x << np.uint64(k)) | (x >> np.uint64(64 - k))


@numba.njit(cache=True, nogil=True)
def sample_dark_sfc(dn, state, order, starts, packed):  # pragma: no cover
    """:func:`sample_dark` with its 64-bit words drawn here, by numpy's SFC64 generator
    (Doty-Humphrey's small fast counting generator) stepped in compiled code from
    ``state`` = SFC64's (a, b, c, counter), which is advanced in place. The same words as
    ``numpy.random.SFC64.random_raw`` from that state (tested), without a call per word.

    Parameters
    ----------
    dn : numpy.ndarray
        Per pixel, float32: the drawn DN is written at ``order[n]`` (in place).
    state : numpy.ndarray
        Shape (4,), uint64: SFC64's (a, b, c, counter), advanced in place.
    order : numpy.ndarray
        Integer: pixel indices sorted by dark class.
    starts : numpy.ndarray
        Integer, classes + 1 entries: where each class begins in ``order``.
    packed : numpy.ndarray
        Shape (classes, K + 1): the packed alias rows (:func:`pack_alias`).
    """
    k = packed.shape[1] - 1  # the last column is a guard
    a, b, c, w = state[0], state[1], state[2], state[3]
    for q in range(starts.size - 1):
        row = packed[q]
        for n in range(starts[q], starts[q + 1]):
            word = a + b + w
            w += np.uint64(1)
            a = b ^ (b >> np.uint64(11))
            b = c + (c << np.uint64(3))
            c = _rotl64(c, 24) + word
            dn[order[n]] = alias_draw(row, word, k)
    state[0], state[1], state[2], state[3] = a, b, c, w


def sfc64_state(rng: np.random.Generator) -> np.ndarray:
    """State (a, b, c, counter) of an SFC64 generator seeded from four words of ``rng``.

    Parameters
    ----------
    rng : numpy.random.Generator
        The caller's generator (advanced by four words).

    Returns
    -------
    numpy.ndarray
        Shape (4,), uint64: the state for :func:`sample_dark_sfc`.
    """
    sfc = np.random.SFC64(rng.bit_generator.random_raw(4))
    return np.array(sfc.state["state"]["state"], dtype=np.uint64)


def pack_alias(prob: np.ndarray, alias: np.ndarray) -> np.ndarray:
    """alias + prob in one float64 (prob < 1; where prob is 1 the alias is the column itself,
    so either choice gives the same outcome). The fraction keeps prob to ~1e-13 for a 10-bit
    ADC (4 ulp of the largest alias, so that alias + prob never rounds up to alias + 1).

    Parameters
    ----------
    prob, alias : numpy.ndarray
        Shape (classes, K): the tables of :func:`build_alias`.

    Returns
    -------
    numpy.ndarray
        Shape (classes, K + 1), float64, read-only: the packed rows and a guard column.
    """
    k = prob.shape[1]
    cap = min(1.0 - 2.0 ** -40, 1.0 - 4.0 * float(np.spacing(np.float64(k))))
    packed = np.empty((prob.shape[0], k + 1))
    packed[:, :k] = alias.astype(np.float64) + np.minimum(prob, cap)
    # guard column: the largest 53-bit word gives u K = K exactly after rounding (p = 2^-53);
    # it reads this column, whose zero fraction selects the alias K - 1 (the top DN)
    packed[:, k] = k - 1
    packed.setflags(write=False)
    return packed
