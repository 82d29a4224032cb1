"""The public names of each stage carry numpydoc sections, so the API pages (mkdocstrings,
docs/api/) show every parameter and what comes back.

For every function a stage's ``__init__`` exports (and the public methods of its classes):
a ``Parameters`` section when it takes parameters, a ``Returns`` (or ``Yields``) section when
its body returns a value. Exported classes of catalog, sim and eval have a docstring, and a
dataclass with fields an ``Attributes`` or ``Parameters`` section (the configuration
dataclasses of scenes and processing document their fields in comments: not checked here).
The names are read from the packages as a user imports them; the sections from the docstrings
as numpydoc writes them.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import re
import textwrap

import pytest

STAGES = ["starbench.catalog", "starbench.scenes", "starbench.sim", "starbench.processing",
          "starbench.eval", "starbench.eval.cli"]
CLASS_STAGES = ["starbench.catalog", "starbench.sim", "starbench.eval"]

# Modules (or module.qualname) whose docstrings are being written on other branches.
PENDING = {
    "starbench.sim.renderers._lens_atlas", "starbench.eval._score",
    "starbench.processing.identification._star_id.TrackingPrior.predicted",
}


def _section(doc: str | None, *names: str) -> bool:
    text = inspect.cleandoc(doc or "")
    return any(re.search(rf"^{n}\n-{{{len(n)}}}$", text, re.M) for n in names)


def _returns_value(func) -> bool:
    """Whether the function's own body (not nested functions) returns a value or yields."""
    try:
        src = textwrap.dedent(inspect.getsource(inspect.unwrap(func)))
    except (OSError, TypeError):
        return False
    node = ast.parse(src).body[0]
    stack = list(ast.iter_child_nodes(node))
    while stack:
        n = stack.pop()
        if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda | ast.ClassDef):
            continue
        if isinstance(n, ast.Return) and n.value is not None and not (
                isinstance(n.value, ast.Constant) and n.value.value is None):
            return True
        if isinstance(n, ast.Yield | ast.YieldFrom):
            return True
        stack.extend(ast.iter_child_nodes(n))
    return False


def _params(func) -> list[str]:
    try:
        sig = inspect.signature(func)
    except (TypeError, ValueError):
        return []
    return [p for p in sig.parameters if p not in ("self", "cls")]


def _functions(stage: str):
    """(qualified name, function) of the stage's exported functions and its classes' methods."""
    pkg = importlib.import_module(stage)
    for name in sorted(pkg.__all__):
        obj = getattr(pkg, name)
        if getattr(obj, "__module__", "") in PENDING:
            continue
        if inspect.isfunction(inspect.unwrap(obj)) or hasattr(obj, "cache_info"):
            yield f"{stage}.{name}", obj
        elif inspect.isclass(obj) and obj.__module__.startswith("starbench."):
            for mname, meth in vars(obj).items():
                if mname.startswith("_"):
                    continue
                if isinstance(meth, classmethod | staticmethod):
                    meth = meth.__func__
                if inspect.isfunction(meth) and f"{obj.__module__}.{obj.__qualname__}.{mname}" \
                        not in PENDING:
                    yield f"{stage}.{name}.{mname}", meth


def _missing(stage: str) -> list[str]:
    out = []
    for qual, func in _functions(stage):
        doc = func.__doc__
        if not doc:
            out.append(f"{qual}: no docstring")
            continue
        if _params(func) and not _section(doc, "Parameters"):
            out.append(f"{qual}: no Parameters section")
        if _returns_value(func) and not _section(doc, "Returns", "Yields") and (
                "\n" in doc.strip() or _params(func)):
            # a one-line docstring of a parameterless method says what it returns
            out.append(f"{qual}: no Returns section")
    return out


@pytest.mark.parametrize("stage", STAGES)
def test_public_functions_have_numpydoc_sections(stage):
    missing = _missing(stage)
    assert not missing, "\n".join(missing)


@pytest.mark.parametrize("stage", CLASS_STAGES)
def test_public_classes_document_their_fields(stage):
    pkg = importlib.import_module(stage)
    bad = []
    for name in sorted(pkg.__all__):
        obj = getattr(pkg, name)
        if not inspect.isclass(obj) or obj.__module__ in PENDING:
            continue
        if not obj.__doc__ or obj.__doc__.startswith(f"{obj.__name__}("):  # dataclass default
            bad.append(f"{name}: no docstring")
        elif dataclasses.is_dataclass(obj) and [f for f in dataclasses.fields(obj)
                                                if not f.name.startswith("_")]:
            if not _section(obj.__doc__, "Attributes", "Parameters"):
                bad.append(f"{name}: no Attributes/Parameters section")
    assert not bad, "\n".join(bad)


def test_the_check_sees_a_missing_section():
    """The checks find what they look for (a function without sections fails them)."""
    def f(x):
        """One line."""
        return x

    def g(x):
        """Does a thing.

        Parameters
        ----------
        x : int
        """
        return x

    assert _params(f) and not _section(f.__doc__, "Parameters") and _returns_value(f)
    assert _section(g.__doc__, "Parameters") and not _section(g.__doc__, "Returns")
