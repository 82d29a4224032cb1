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
    """A type for ``option``: a whole number within ``minimum`` .. ``maximum`` (None: no upper
    bound)."""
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
    """``--seed``: a whole number in 0 .. 2**128 - 1 (numpy's SeedSequence entropy)."""
    value = _whole("--seed", text, "0 <= seed < 2**128")
    if not 0 <= value < _MAX_SEED:
        raise argparse.ArgumentTypeError(f"--seed must be a whole number with 0 <= seed < "
                                         f"2**128, got {text!r}")
    return value


def finite(option: str, *, gt: float | None = None):
    """A type for a numeric ``option``: any finite number (NaN and infinities mean nothing to
    any of starbench's options; the option's own range is checked where it is used), and
    > ``gt`` when given."""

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
