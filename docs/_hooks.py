"""mkdocs hook: a ``starbench`` folder for griffe to read the sources from.

The stages install as ``starbench.catalog`` ... ``starbench.eval`` from top-level folders
(setuptools ``package-dir``; there is no ``starbench/`` folder), which griffe's static finder
cannot map. Before the build, ``build/docs-src/starbench/<stage>`` is made a symlink to each
stage's folder; mkdocs.yml points mkdocstrings at ``build/docs-src``.

The figures stay where the commands write them (``eval/figures/``); the pages link them as
``figures/<name>``, and this hook adds them to the site under that path.
"""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STAGES = ("catalog", "scenes", "sim", "processing", "eval")


def link_sources() -> Path:
    """Create (or refresh) ``build/docs-src/starbench/<stage>`` -> ``<stage>/``."""
    src = ROOT / "build" / "docs-src"
    pkg = src / "starbench"
    pkg.mkdir(parents=True, exist_ok=True)
    for stage in STAGES:
        link = pkg / stage
        if link.is_symlink() or link.exists():
            if link.resolve() == (ROOT / stage).resolve():
                continue
            link.unlink()
        link.symlink_to(ROOT / stage, target_is_directory=True)
    return src


# At import: mkdocs loads this hook while it reads mkdocs.yml, before mkdocstrings resolves its
# `paths`, which must exist by then (on_config alone runs too late on a clean checkout).
link_sources()


def on_config(config, **kwargs):
    link_sources()
    return config


def on_files(files, config, **kwargs):
    from mkdocs.structure.files import File

    for png in sorted((ROOT / "eval" / "figures").glob("*.png")):
        files.append(File.generated(config, f"figures/{png.name}", abs_src_path=str(png)))
    return files
