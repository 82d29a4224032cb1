"""Names the command line offers before anything heavy is imported (no numpy here)."""

RENDERERS = ("analytic", "mitsuba")
"""Renderers :func:`starbench.sim.render` takes as ``renderer``."""
