"""Tycho-2 (CDS I/259): strict parser, embedded subset, fetcher, Parquet cache, field queries.

Cite: Høg et al. 2000, A&A 355, L27 (CDS catalogue I/259). The embedded subset is
distributed under the BSD-2-Clause notice in ``data/LICENSE-Tycho2.txt``.
"""

# Names load on first use (SPEC 1, lazy_loader): `import starbench.X` and the CLI's
# --help stay free of numpy, scipy, pandas and numba until a command needs them.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_astrometry": ["epoch_to_jyear", "propagate_radec", "radec_to_unit", "unit_to_radec"],
        "_fetch": [
            "CDS_BASE_URL", "CDS_FILES", "build_subset", "fetch", "known_checksums", "sha256_of",
        ],
        "_load": [
            "CatalogSource", "cache_dir", "embedded_dir", "load_tycho2", "resolve_source",
            "user_catalog_dir",
        ],
        "_parse": [
            "COLUMNS", "CatalogError", "CatalogFormatError", "CatalogWarning", "parse_file",
            "read_records",
        ],
        "_patterndb": [
            "PATTERN_STARS_PER_FOV", "PatternDB", "RATIO_BIN", "STARS_PER_FOV_RANGE",
            "build_pattern_db", "canonical_order", "key_of_bins", "load_pattern_db"
        ],
        "_query": ["StarIndex", "query_field", "star_index_for", "tangent_plane"],
        "_spec": ["Field", "RecordLayout", "SUPPL1_LAYOUT", "TYC2_LAYOUT"],
    },
)
