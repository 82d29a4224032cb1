"""starbench.eval."""

# Names load on first use (SPEC 1, lazy_loader): `import starbench.X` and the CLI's
# --help stay free of numpy, scipy, pandas and numba until a command needs them.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "paper._crlb": ["crlb_centroid_px"],
        "_match": ["MatchResult", "match_stars"],
        "_metrics": ["psnr"],
    },
)
