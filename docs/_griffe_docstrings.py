"""Griffe extensions: the docstrings as the API pages should show them.

- ``SphinxRoles``: the docstrings name other objects the numpydoc way (``:func:`score```,
  ``:class:`~starbench.scenes.Calibration```), which mkdocstrings would print literally; each
  role becomes a code span of its target (only the last component after a ``~``, Sphinx's rule).
- ``CommentDocs``: a module constant documented by ``#:`` comment lines right above it (the
  Sphinx autodoc convention the code uses) gets those lines as its docstring, which griffe
  itself reads only from a string after the assignment.
"""

from __future__ import annotations

import re
from functools import lru_cache
from pathlib import Path
from typing import Any

import griffe

_ROLE = re.compile(r":(?:py:)?(?:func|class|data|attr|meth|mod|exc|obj):`(~?)([^`]+)`")


def plain_roles(text: str) -> str:
    """``text`` with every Sphinx role replaced by a code span of its target."""
    def sub(m: re.Match[str]) -> str:
        target = m.group(2).lstrip(".")
        return f"`{target.rsplit('.', 1)[-1] if m.group(1) else target}`"

    return _ROLE.sub(sub, text)


class SphinxRoles(griffe.Extension):
    """Rewrite Sphinx roles in every loaded object's docstring as code spans."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = plain_roles(obj.docstring.value)


@lru_cache(maxsize=256)
def _lines(path: str) -> tuple[str, ...]:
    return tuple(Path(path).read_text(encoding="utf-8").splitlines())


def comment_doc(lines: tuple[str, ...], lineno: int) -> str | None:
    """The ``#:`` lines right above 1-based line ``lineno``, joined, or None."""
    out = []
    i = lineno - 2
    while i >= 0 and lines[i].lstrip().startswith("#:"):
        out.append(lines[i].lstrip()[2:].strip())
        i -= 1
    return " ".join(reversed(out)) or None


class CommentDocs(griffe.Extension):
    """Module attributes without a docstring take the ``#:`` comment above them."""

    def on_attribute_instance(self, *, attr: griffe.Attribute, **kwargs: Any) -> None:
        if attr.docstring is not None or attr.lineno is None or not attr.parent.is_module:
            return
        try:
            text = comment_doc(_lines(str(attr.filepath)), attr.lineno)
        except (OSError, TypeError):
            return
        if text:
            attr.docstring = griffe.Docstring(plain_roles(text), lineno=attr.lineno, parent=attr)
