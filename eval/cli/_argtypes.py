"""argparse types for the command line's counts and seeds (light: no numpy).

Each rejects what its rule does not allow with a message naming the option, the rule and the
value, at parse time (exit 2), before anything runs or is written.
"""

from __future__ import annotations

import argparse

__all__ = ["MAX_COUNT", "count", "finite", "seed"]

# numpy.random.SeedSequence takes any non-negative integer; 2**128 keeps seeds printable and
# far beyond any run count.
_MAX_SEED = 2**128


def _whole(option: str, text: str, rule: str) -> int:
    try:
        value = int(str(text).strip(), 10)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{option} must be a whole number ({rule}), got {text!r}") from None
    return value


#: the most repetitions (runs, frames, repeats) a count option takes by default: every one is
#: a frame rendered and processed, and their rows are held in memory
MAX_COUNT = 10_000


def count(option: str, *, minimum: int = 1, maximum: int | None = MAX_COUNT):
    """An argparse type for a count option: a whole number within ``minimum`` .. ``maximum``.

    Parameters
    ----------
    option : str
        The option's name as typed (``--frames``), named in the error message.
    minimum : int
        The smallest count allowed.
    maximum : int or None
        The largest count allowed (:data:`MAX_COUNT` by default: each is a frame rendered and
        held in memory); None: no upper bound.

    Returns
    -------
    callable
        ``parse(text) -> int``, which raises ``argparse.ArgumentTypeError`` naming the option,
        the rule and the value for anything else.
    """
    rule = f">= {minimum}" if maximum is None else f"within {minimum} .. {maximum}"

    def parse(text: str) -> int:
        value = _whole(option, text, rule)
        if value < minimum or (maximum is not None and value > maximum):
            raise argparse.ArgumentTypeError(f"{option} must be a whole number {rule}, got "
                                             f"{text!r}")
        return value

    parse.__name__ = option.lstrip("-").replace("-", "_")
    return parse


def seed(text: str) -> int:
    """The argparse type of ``--seed``: a whole number in 0 .. 2**128 - 1 (the entropy
    ``numpy.random.SeedSequence`` takes, kept printable).

    Parameters
    ----------
    text : str
        The option's value as typed.

    Returns
    -------
    int
        The seed.

    Raises
    ------
    argparse.ArgumentTypeError
        Not a whole number, or outside 0 .. 2**128 - 1.
    """
    value = _whole("--seed", text, "0 <= seed < 2**128")
    if not 0 <= value < _MAX_SEED:
        raise argparse.ArgumentTypeError(f"--seed must be a whole number with 0 <= seed < "
                                         f"2**128, got {text!r}")
    return value


def finite(option: str, *, gt: float | None = None):
    """An argparse type for a numeric option: any finite number, and > ``gt`` when given.

    NaN and infinities mean nothing to any of starbench's options, so they are refused at
    parse time; the option's own range is checked where the value is used.

    Parameters
    ----------
    option : str
        The option's name as typed (``--omega``), named in the error message.
    gt : float, optional
        The value must be strictly greater than this (None: no bound).

    Returns
    -------
    callable
        ``parse(text) -> float``, which raises ``argparse.ArgumentTypeError`` naming the
        option, the rule and the value.
    """

    def parse(text: str) -> float:
        import math

        try:
            value = float(str(text).strip())
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{option} must be a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(
                f"{option} must be a finite number, got {text!r}")
        if gt is not None and not value > gt:
            raise argparse.ArgumentTypeError(
                f"{option} must be a finite number > {gt:g}, got {text!r}")
        return value

    parse.__name__ = option.lstrip("-").replace("-", "_")
    return parse
