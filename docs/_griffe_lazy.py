"""Griffe extension: the public names a package attaches with ``lazy_loader.attach``.

starbench's package ``__init__`` files export their names through
``__getattr__, __dir__, __all__ = _lazy.attach(__name__, submod_attrs={...})``, which static
analysis cannot follow. This extension reads that call's literal arguments and gives the
package one alias per name (``starbench.processing.process`` ->
``starbench.processing._process.process``) and the names as its ``__all__``, so the API pages
list exactly what ``import starbench.<stage>`` offers.
"""

from __future__ import annotations

import ast
from typing import Any

import griffe


def _attach_call(node: ast.Module) -> ast.Call | None:
    for stmt in node.body:
        value = getattr(stmt, "value", None)
        if (isinstance(stmt, ast.Assign) and isinstance(value, ast.Call)
                and isinstance(value.func, ast.Attribute) and value.func.attr == "attach"):
            return value
    return None


class LazyExports(griffe.Extension):
    """Aliases and ``__all__`` from a module's ``lazy_loader.attach(...)`` call."""

    def on_module_members(self, *, node: ast.AST | griffe.ObjectNode, mod: griffe.Module,
                          agent: Any, **kwargs: Any) -> None:
        if not isinstance(node, ast.Module) or (call := _attach_call(node)) is None:
            return
        args = dict(zip(("package_name", "submodules", "submod_attrs"), call.args, strict=False))
        args.update({kw.arg: kw.value for kw in call.keywords if kw.arg})
        submodules = ast.literal_eval(args["submodules"]) if "submodules" in args else []
        submod_attrs = ast.literal_eval(args["submod_attrs"]) if "submod_attrs" in args else {}
        names = []
        for sub, attrs in submod_attrs.items():
            for name in attrs:
                mod.set_member(name, griffe.Alias(name, f"{mod.path}.{sub}.{name}", parent=mod))
                names.append(name)
        mod.exports = sorted({*names, *submodules})
