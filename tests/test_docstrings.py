"""The public names of each stage carry numpydoc sections, so the API pages (mkdocstrings,
docs/api/) show every parameter and what comes back.

For every function a stage's ``__init__`` exports (and the public methods of its classes):
a ``Parameters`` section when it takes parameters, a ``Returns`` (or ``Yields``) section when
its body returns a value. Exported classes of catalog, sim and eval have a docstring, and a
dataclass with fields an ``Attributes`` or ``Parameters`` section (the configuration
dataclasses of scenes and processing document their fields in comments: not checked here).
The names are read from the packages as a user imports them; the sections from the docstrings
as numpydoc writes them. The same rules hold for the names in every stage module's own
``__all__`` (checked in the module that defines them), which the tools, the benchmarks and
the other stages' modules use without the stage ``__init__`` exporting them.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import re
import textwrap
from pathlib import Path

import pytest

STAGES = ["starbench.catalog", "starbench.scenes", "starbench.sim", "starbench.processing",
          "starbench.eval", "starbench.eval.cli"]
CLASS_STAGES = ["starbench.catalog", "starbench.sim", "starbench.eval"]
ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"catalog": "starbench.catalog", "scenes": "starbench.scenes", "sim": "starbench.sim",
           "processing": "starbench.processing", "eval": "starbench.eval"}

# Modules (or module.qualname) whose docstrings are being written on other branches.
PENDING: set[str] = set()

# Modules whose own ``__all__`` names do not all have their sections yet (the names their
# stage ``__init__`` exports are checked above all the same). An entry leaves this list when
# its module passes: test_not_yet_documented_modules_still_fail says which.
NOT_YET_DOCUMENTED = {
    "starbench.eval._identify", "starbench.eval._trail_bound",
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


def _functions(stage: str, *, home_only: bool = False):
    """(qualified name, function) of the exported functions of ``stage`` (a package or a
    module: the names in its ``__all__``) and its classes' methods; ``home_only``: only the
    names ``stage`` itself defines (a module's re-exports are checked where they live)."""
    pkg = importlib.import_module(stage)
    for name in sorted(pkg.__all__):
        obj = getattr(pkg, name)
        if getattr(obj, "__module__", "") in PENDING:
            continue
        if home_only and getattr(obj, "__module__", None) != stage:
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


def _missing(stage: str, *, home_only: bool = False) -> list[str]:
    out = []
    for qual, func in _functions(stage, home_only=home_only):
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


def _class_problems(stage: str, *, home_only: bool = False) -> list[str]:
    pkg = importlib.import_module(stage)
    bad = []
    for name in sorted(pkg.__all__):
        obj = getattr(pkg, name)
        if not inspect.isclass(obj) or obj.__module__ in PENDING:
            continue
        if home_only and obj.__module__ != stage:
            continue
        if not obj.__doc__ or obj.__doc__.startswith(f"{obj.__name__}("):  # dataclass default
            bad.append(f"{name}: no docstring")
        elif dataclasses.is_dataclass(obj) and [f for f in dataclasses.fields(obj)
                                                if not f.name.startswith("_")]:
            if not _section(obj.__doc__, "Attributes", "Parameters"):
                bad.append(f"{name}: no Attributes/Parameters section")
    return bad


@pytest.mark.parametrize("stage", CLASS_STAGES)
def test_public_classes_document_their_fields(stage):
    bad = _class_problems(stage)
    assert not bad, "\n".join(bad)


def _stage_modules() -> list[str]:
    """Every module of the five stages that has an ``__all__`` (not packages, not
    ``__main__``), named from the source tree."""
    out = []
    for folder, pkg in FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            if path.name in ("__init__.py", "__main__.py") or "__all__" not in path.read_text():
                continue
            out.append(".".join([pkg, *path.relative_to(ROOT / folder).with_suffix("").parts]))
    return out


def _module_problems(module: str) -> list[str]:
    bad = _missing(module, home_only=True)
    if module.split(".")[1] in ("catalog", "sim", "eval"):
        bad += _class_problems(module, home_only=True)
    return bad


@pytest.mark.parametrize("module", [m for m in _stage_modules() if m not in NOT_YET_DOCUMENTED])
def test_module_public_names_have_numpydoc_sections(module):
    """The names in a stage module's own ``__all__``: the same rules as the stage's."""
    bad = _module_problems(module)
    assert not bad, "\n".join(bad)


def test_not_yet_documented_modules_still_fail():
    """NOT_YET_DOCUMENTED names real modules that still miss a section (else: remove them)."""
    known = set(_stage_modules())
    assert NOT_YET_DOCUMENTED <= known, sorted(NOT_YET_DOCUMENTED - known)
    done = sorted(m for m in NOT_YET_DOCUMENTED if not _module_problems(m))
    assert not done, f"documented now, remove from NOT_YET_DOCUMENTED: {done}"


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
