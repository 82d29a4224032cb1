"""Choosing and loading the Mitsuba 3 variant.

``llvm_ad_mono`` (Dr.Jit's LLVM back end: vectorised, compiled, kernels cached in
``~/.drjit``) is used when an LLVM 19 shared library is found; older LLVMs either abort while
compiling (15: "Cannot select ... fminimum") or are refused (14), so they are never tried.
Otherwise ``scalar_rgb``, which the renderer refuses (its Python sensor needs a wavefront).
``STARBENCH_MITSUBA_VARIANT`` or the ``variant`` argument overrides the choice;
``cuda_ad_mono`` (an NVIDIA GPU) is selectable that way (not tested here). The renderer itself
(``render_mitsuba``) needs a vectorised variant and refuses ``scalar_rgb``.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

log = logging.getLogger("starbench")

__all__ = ["VARIANT_ENV", "LLVM_ENV", "SUPPORTED_VARIANTS", "find_libllvm", "load_mitsuba"]

VARIANT_ENV = "STARBENCH_MITSUBA_VARIANT"
LLVM_ENV = "DRJIT_LIBLLVM_PATH"
SUPPORTED_VARIANTS = ("llvm_ad_mono", "cuda_ad_mono", "scalar_rgb")
# Dr.Jit 1.5 needs LLVM >= 16 in practice; 19 is the version the Debian package provides and
# the one this was tested with.
MIN_LLVM_MAJOR = 16
_LLVM_CANDIDATES = (
    "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1",
    "/usr/lib/x86_64-linux-gnu/libLLVM-19.so",
    "/usr/lib/aarch64-linux-gnu/libLLVM.so.19.1",
    "/usr/lib/llvm-19/lib/libLLVM.so.19.1",
    "/usr/lib/llvm-19/lib/libLLVM-19.so",
)

_loaded: dict = {}


def _llvm_major(path: str) -> int | None:
    """LLVM major version from a library file name (libLLVM.so.19.1, libLLVM-19.so)."""
    name = Path(path).name
    m = re.search(r"libLLVM(?:-(\d+)|\.so\.(\d+))", name)
    if m is None:
        return None
    return int(m.group(1) or m.group(2))


def find_libllvm() -> str | None:
    """Path of a usable LLVM shared library: ``$DRJIT_LIBLLVM_PATH`` if it names one of
    version >= 16, else the first Debian/Ubuntu LLVM 19 path that exists; None if none.

    Returns
    -------
    str or None
        The library's path.
    """
    env = os.environ.get(LLVM_ENV)
    if env:
        major = _llvm_major(os.path.realpath(env)) or _llvm_major(env)
        if Path(env).exists() and (major is None or major >= MIN_LLVM_MAJOR):
            return env
        log.warning("%s=%s is missing or older than LLVM %d; ignoring it", LLVM_ENV, env,
                    MIN_LLVM_MAJOR)
    for cand in _LLVM_CANDIDATES:
        if Path(cand).exists():
            return cand
    return None


def choose_variant(variant: str | None = None) -> str:
    """The variant to use: ``variant``, else ``$STARBENCH_MITSUBA_VARIANT``, else
    ``llvm_ad_mono`` when LLVM >= 16 is found, else ``scalar_rgb``.

    Parameters
    ----------
    variant : str, optional
        The variant asked for, one of ``SUPPORTED_VARIANTS``.

    Returns
    -------
    str
        The variant's name.

    Raises
    ------
    ValueError
        A variant (given or from the environment) outside ``SUPPORTED_VARIANTS``.
    """
    choice = variant or os.environ.get(VARIANT_ENV) or None
    if choice is not None:
        if choice not in SUPPORTED_VARIANTS:
            msg = f"Mitsuba variant must be one of {sorted(SUPPORTED_VARIANTS)}, got {choice!r}"
            raise ValueError(msg)
        return choice
    return "llvm_ad_mono" if find_libllvm() is not None else "scalar_rgb"


def load_mitsuba(variant: str | None = None):
    """Import Mitsuba, select the variant and return ``(mi, dr, variant)``.

    For LLVM variants ``DRJIT_LIBLLVM_PATH`` is set to the library found (before Dr.Jit
    starts its LLVM back end).

    Parameters
    ----------
    variant : str, optional
        The variant (:func:`choose_variant`).

    Returns
    -------
    mi : module
        ``mitsuba``, the variant set.
    dr : module
        ``drjit``.
    variant : str
        The variant's name.

    Raises
    ------
    ImportError
        Mitsuba is not installed, the variant is not in its build, or an LLVM variant is
        asked for without a usable LLVM.
    ValueError
        An unsupported variant name.
    """
    name = choose_variant(variant)
    if name.startswith("llvm"):
        lib = find_libllvm()
        if lib is None:
            msg = (f"Mitsuba variant {name!r} needs LLVM >= {MIN_LLVM_MAJOR} (Debian: apt-get "
                   f"install libllvm19, or set {LLVM_ENV}); none was found")
            raise ImportError(msg)
        os.environ[LLVM_ENV] = lib
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError as exc:
        msg = f"Mitsuba 3 is not installed (pip install 'mitsuba>=3.9'): {exc}"
        raise ImportError(msg) from exc
    if name not in mi.variants():
        msg = f"Mitsuba variant {name!r} is not in this build; available: {sorted(mi.variants())}"
        raise ImportError(msg)
    if mi.variant() != name:
        mi.set_variant(name)
    if name not in _loaded:
        where = f" (LLVM {os.environ.get(LLVM_ENV)})" if name.startswith("llvm") else ""
        log.info("starbench.sim.mitsuba: Mitsuba %s, variant %s%s", mi.__version__, name, where)
        _loaded[name] = True
    return mi, dr, name
