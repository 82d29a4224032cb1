"""Errors the eval layer raises for bad input (shared by the CLI and the viewer layer)."""

from __future__ import annotations

__all__ = ["UsageError"]


class UsageError(Exception):
    """Bad command-line input: reported on stderr, exit status 2."""
