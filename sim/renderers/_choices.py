"""Names the command line offers before anything heavy is imported (no numpy here)."""

#: renderers behind :func:`starbench.sim.render`'s ``renderer``
RENDERERS = ("analytic", "mitsuba")
