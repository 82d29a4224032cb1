"""Table 2's method names and option choices: constants only, no numpy (the CLI parser
imports them)."""

#: Table 2's columns in the paper's order; ``"noisy"`` is its "Noise image" column.
PAPER_METHODS: tuple[str, ...] = ("noisy", "fixed", "bayes", "sure", "lowpass", "adaptthr")
#: The baselines the paper's claim compares AdaptThr with.
BASELINES: tuple[str, ...] = ("fixed", "bayes", "sure", "lowpass")
#: Methods run by default: the paper's and the two references beyond it.
DEFAULT_METHODS: tuple[str, ...] = (*PAPER_METHODS, "visu", "matched")
#: Fixed background threshold of Table 2 ("Fixed threshold (Th = 128)"), DN.
PAPER_THRESHOLD_DN = 128.0
PRESEGMENT_CHOICES = ("both", "no", "yes")
SEGMENT_READINGS = ("input", "mask")
SIGMA_SOURCES = ("estimate", "known")
