"""starbench.eval: score processed frames, run sweeps, make and load labelled datasets.

What a user scripts with::

    from starbench.eval import make_frame, score, run_sweep, load_dataset

- :func:`make_frame` (eval/_frame.py): the one frame recipe, scene + seed -> clean frame,
  labels and the noisy read-out;
- :func:`score` (eval/_score.py): the one scorer, used by every sweep, table and figure;
- :func:`run_sweep` with a :class:`RunConfig` (eval/sweep/): ``starbench eval run``;
- :func:`load_dataset` / :func:`generate_dataset` (eval/sweep/_dataset.py): labelled datasets.

Layout: scoring, matching, metrics and the frame recipe at this package's root; ``cli/`` (the
command line), ``sweep/`` (sweeps and datasets), ``paper/`` (the paper's tables and figure),
``bench/`` (timings), ``viz/`` (rerun and plots).
"""

# Names load on first use (SPEC 1, lazy_loader): `import starbench.X` and the CLI's
# --help stay free of numpy, scipy, pandas and numba until a command needs them.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_frame": ["FrameDraw", "make_frame", "noise_rng"],
        "_match": ["MatchResult", "match_stars"],
        "_metrics": ["mean_ci95", "psnr"],
        "_score": ["BLEND_RADIUS_PX", "INSTANTS", "MATCH_RADIUS_PX", "SCORED_FRACTION", "Score",
                   "TRAIL_GATE_FRACTION", "clean_dn", "score"],
        "paper._crlb": ["crlb_centroid_px"],
        "sweep._dataset": ["DatasetConfig", "generate_dataset", "load_dataset"],
        "sweep._runner": ["RunConfig", "run_sweep"],
    },
)
